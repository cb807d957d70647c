r"""`KoopmanReach`: reachable sets of a python-control system from its Koopman spectrum.

For a set ``S = {x : g(x) <= 0}`` (paper Section 4) the estimator fits the
principal eigenfunctions where the query needs them (`koopreach.estimator.fitting`)
and returns `ReachableSet` objects whose level is ``g(Φ⁻¹(e^{∓Λt} Φ(x)))``
(or the paper's mode expansion with ``method="modes"``).  Fits are immutable
`Fit` results cached by every setting that changes them; parameter values
given as `koopreach.Interval` give the union over the interval
(`koopreach.estimator.union`).
"""

from __future__ import annotations

import math
import numbers
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import control as ct
import numpy as np
from numpy.typing import ArrayLike

from .._blas import one_blas_thread
from .._typing import FloatArray, check_count, check_sign, check_times
from .._warnings import AccuracyWarning
from ..config import fit_settings
from ..koopman.basis import Basis, LegendreBasis
from ..koopman.eigenfunctions import check_solver
from ..sets.base import Set
from ..systems.dynamics import check_param_names
from .fitting import Fit, FitOptions, fit_tube, untrusted_message
from .guarantee import apply_guarantee, check_guarantee
from .model import Model, make_model
from .parameters import Interval, params_key
from .reachable_set import ReachableSet
from .union import build_union

__all__ = ["KoopmanReach"]


class KoopmanReach:
    """Reachable sets of a python-control system from its Koopman spectrum.

    Parameters
    ----------
    sys : control.NonlinearIOSystem
        Continuous-time system (`control.InterconnectedSystem`, a user's
        `control.nlsys`, `control.StateSpace` included).  Inputs are held at
        `ueq`.
    xeq : array_like, optional
        Hyperbolic equilibrium.  Default: the origin if it is one, else
        `control.find_operating_point` started from the origin, then from the
        query set's centre.  Where that equilibrium lies outside the set's
        bounds, or none is found, an equilibrium within the bounds is taken;
        failing that, where it is not stable either (nor, for backward sets,
        a source, into which their tube runs), the one the set's centre
        settles at in that direction if it is stable there — the set lies in
        its basin, where its eigenfunctions hold (a double-well oscillator's
        set in one well: the origin between the wells is a saddle;
        docs/method.md §1).
        ValueError (asking for `xeq`) when all fail.
    ueq : array_like, optional
        Constant input (default zeros).
    params : dict, optional
        Parameter values overriding ``sys.params``.
    degree : int, optional
        Total degree of the eigenfunctions' polynomial basis.  Default: chosen
        by the refinement (``fit.degrees`` of `koopreach.config.defaults`).
    basis : type, optional
        The polynomial basis family of the eigenfunctions, a subclass of
        `koopreach.koopman.basis.Basis` (default `LegendreBasis`, orthogonal
        on the data's box; `MonomialBasis` is the other member).
    region : Set, optional
        Fit on uniform samples of this set (e.g. the paper's ``Box(-1, 1)``)
        instead of on the query's tube; one segment only.
    method : {'flow', 'modes'}
        ``'flow'`` (default): level ``g(Φ⁻¹(e^{∓Λt}Φ(x)))``; ``'modes'``: the
        paper's expansion of g in products of eigenfunctions (eq. 17–19).
    order : int
        Total order of the eigenfunction products for ``method='modes'``
        (default 4, the paper's).
    solver : str
        qpsolvers backend for the fit (default ``'osqp'``).
    tol : float
        Target mean boundary error of the fit, relative to the set's size
        (default 2.5e-4: about 0.25 % of a ±5 % shell misclassified).  A fit
        whose error stays above ``fit.warn_factor·tol`` (4·tol) after
        refinement issues `AccuracyWarning`.
    max_segments : int
        Largest number of horizon segments in the refinement (default 16).
    n_trajectories : int, optional
        Data trajectories per fit (default from the basis size).
    seed : int
        Seed of the data sampling (a non-negative integer, so that fits are
        reproducible).

    Attributes
    ----------
    fit_ : Fit
        The fit behind the most recent `fit` call or query (immutable; every
        set carries its own as ``R.fit`` and ``R.diagnostics``).
    eigenvalues_ : ndarray (n,) complex
        Eigenvalues of the linearization (conjugate pairs adjacent).
    left_eigenvectors_ : ndarray (n, n) complex
        Column i: left eigenvector of ``eigenvalues_[i]``.
    linearization_ : control.StateSpace
        python-control's linearization of `sys` at the equilibrium and `ueq`.
    xeq_ : ndarray (n,)
        The equilibrium.
    coef_ : list of ndarray
        Basis coefficients of ``fit_``, one (M, n) array per segment.
    degree_, n_segments_, residual_, condition_number_, boundary_error_, region_
        The fields of ``fit_.diagnostics`` (see `FitDiagnostics`).

    Notes
    -----
    Changing a setting (``reach.tol = 1e-3``) or `koopreach.config.defaults`
    after a fit makes the next query fit anew: the cache is keyed by every
    setting.  A fitted estimator pickles when its system does.
    """

    def __init__(self, sys: ct.NonlinearIOSystem, xeq: ArrayLike | None = None,
                 ueq: ArrayLike | None = None, params: Mapping[str, float] | None = None, *,
                 degree: int | None = None, basis: type[Basis] = LegendreBasis,
                 region: Set | None = None, method: str = "flow",
                 order: int = 4, solver: str = "osqp", tol: float = 2.5e-4,
                 max_segments: int = 16, n_trajectories: int | None = None, seed: int = 0):
        if not isinstance(sys, ct.NonlinearIOSystem):
            raise TypeError(f"sys must be a control.NonlinearIOSystem, got {type(sys).__name__}")
        if not sys.isctime():
            raise ValueError(f"sys must be continuous time, got dt={sys.dt}")
        if method not in ("flow", "modes"):
            raise ValueError(f"method must be 'flow' or 'modes', got {method!r}")
        check_solver(solver)
        if not (isinstance(basis, type) and issubclass(basis, Basis)):
            raise TypeError(f"basis must be a koopreach.koopman.basis.Basis subclass, got "
                            f"{basis!r}")
        if degree is not None and (not isinstance(degree, int) or degree < 2):
            raise ValueError(f"degree must be an integer >= 2, got {degree!r}")
        if not isinstance(order, int) or order < 1:
            raise ValueError(f"order must be a positive integer, got {order!r}")
        if not (isinstance(tol, numbers.Real) and tol > 0 and math.isfinite(tol)):
            raise ValueError(f"tol must be positive, got {tol!r}")
        if not isinstance(max_segments, int) or max_segments < 1:
            raise ValueError(f"max_segments must be a positive integer, got {max_segments!r}")
        if n_trajectories is not None and (not isinstance(n_trajectories, int)
                                           or n_trajectories < 10):
            raise ValueError(f"n_trajectories must be an integer >= 10, got {n_trajectories!r}")
        if region is not None and not isinstance(region, Set):
            raise TypeError(f"region must be a koopreach.Set, got {type(region).__name__}")
        if region is not None and region.ndim != sys.nstates:
            raise ValueError(f"region has dimension {region.ndim}, the system {sys.nstates} "
                             "states")
        check_count(seed, "seed")  # an integer, so that fits are reproducible
        self.sys = sys
        self.xeq = xeq
        self.ueq = ueq
        self.params = dict(params or {})
        self.degree = degree
        self.basis = basis
        self.region = region
        self.method = method
        self.order = order
        self.solver = solver
        self.tol = tol
        self.max_segments = max_segments
        self.n_trajectories = n_trajectories
        self.seed = int(seed)
        self._models: dict[tuple, Model] = {}
        self._fits: list[tuple[tuple, Fit]] = []

    def get_params(self) -> dict[str, Any]:
        """The constructor arguments, by name (as scikit-learn's estimators)."""
        return {"sys": self.sys, "xeq": self.xeq, "ueq": self.ueq, "params": self.params,
                "degree": self.degree, "basis": self.basis, "region": self.region,
                "method": self.method, "order": self.order, "solver": self.solver, "tol": self.tol,
                "max_segments": self.max_segments, "n_trajectories": self.n_trajectories,
                "seed": self.seed}

    def clone(self) -> KoopmanReach:
        """An unfitted copy with the same settings (what worker processes receive)."""
        return type(self)(**self.get_params())

    def __getstate__(self) -> dict[str, Any]:
        # Vector fields may hold closures of the user's system: a pickled
        # estimator keeps its settings and fits, and rebuilds its models.
        state = self.__dict__.copy()
        state["_models"] = {}
        return state

    # -- model -----------------------------------------------------------------
    def _merged(self, params: Mapping[str, Any] | None) -> dict[str, Any]:
        """The constructor's parameters overridden by `params`, checked."""
        if params is not None and not isinstance(params, Mapping):
            raise TypeError(f"params must be a dict of parameter values, got "
                            f"{type(params).__name__}")
        merged = {**self.params, **(params or {})}
        check_param_names(self.sys, merged)
        for name, value in merged.items():
            if isinstance(value, Interval):
                continue
            if isinstance(value, bool) or not isinstance(value, numbers.Real) \
                    or not math.isfinite(value):
                raise ValueError(f"parameter {name!r} must be a finite number or a "
                                 f"koopreach.Interval, got {value!r}")
        return merged

    def _model_key(self, merged: Mapping[str, float]) -> tuple:
        """The parameter values, equilibrium and input a model (and its fits) depend on."""
        def frozen(a: Any) -> tuple | None:
            return None if a is None else tuple(np.asarray(a, float).reshape(-1).tolist())

        return params_key(merged), frozen(self.xeq), frozen(self._ueq())

    def _model(self, merged: Mapping[str, float],
               bounds: tuple[FloatArray, FloatArray] | None = None, sign: int = 1) -> Model:
        # Without xeq the equilibrium may depend on the set and the direction
        # (the one the set's centre settles at, see `make_model`): both are
        # part of the key.
        key = self._model_key(merged)
        if self.xeq is None and bounds is not None:
            key = (*key, sign, tuple(np.concatenate(bounds).tolist()))
        if key not in self._models:
            self._models[key] = make_model(self.sys, self.xeq, self._ueq(), merged, bounds,
                                           sign)
        return self._models[key]

    def _ueq(self) -> FloatArray:
        """The constant input `ueq` (zeros by default), validated."""
        if self.ueq is None:
            return np.zeros(self.sys.ninputs)
        try:
            ueq = np.asarray(self.ueq, float)
        except (TypeError, ValueError):
            raise ValueError(f"ueq must be real numbers, got {self.ueq!r}") from None
        if ueq.shape != (self.sys.ninputs,):
            raise ValueError(f"ueq must have shape ({self.sys.ninputs},), got {ueq.shape}")
        if not np.all(np.isfinite(ueq)):
            raise ValueError(f"ueq must be finite, got {ueq.tolist()}")
        return ueq

    # -- fitting ---------------------------------------------------------------
    def _options(self) -> FitOptions:
        # Settings may be reassigned after construction (``reach.seed = 3``).
        return FitOptions(self.basis, self.degree, self.region, self.method, self.order,
                          self.solver, float(self.tol), self.max_segments, self.n_trajectories,
                          check_count(self.seed, "seed"))

    def fit(self, initial_set: Set, t: float | Sequence[float], direction: str = "forward",
            params: Mapping[str, float] | None = None, progress: bool = True
            ) -> KoopmanReach:
        """Fit the eigenfunctions for reachable sets of `initial_set` up to time t.

        Queries call this themselves; calling it first only moves the cost.

        Parameters
        ----------
        initial_set : Set
            Initial (forward) or target (backward) set.
        t : float or array_like
            Time(s) in s; the fit covers up to the largest.
        direction : {'forward', 'backward'}
        params : dict, optional
            Parameter values for this fit (override the constructor's); a
            `koopreach.Interval` value fits every member of the union.
        progress : bool, optional
            Show a progress bar over a union's refinement rounds.  Default True.

        Returns
        -------
        self
        """
        self._query(initial_set, t, check_sign(direction), params, progress=progress)
        return self

    def _get_fit(self, S: Set, ts: FloatArray, sign: int, merged: Mapping[str, float]
                 ) -> tuple[Fit, str | None]:
        """The fit for S up to ``max(ts)`` (cached or made), and its untrusted message.

        The message (`untrusted_message`) is warned each time, whether the
        fit is made or reused: every set made from it is untrusted.
        """
        if not isinstance(S, Set):
            raise TypeError(f"the set must be a koopreach.Set, got {type(S).__name__}")
        if S.ndim != self.sys.nstates:
            raise ValueError(f"the set has dimension {S.ndim}, the system {self.sys.nstates} "
                             "states")
        bounds = tuple(np.asarray(b, float) for b in S.bounds())
        model = self._model(merged, bounds, sign)
        horizon = float(ts.max())
        key = (sign, self._model_key(merged), self._options(), fit_settings())
        for k, fit in self._fits:
            if k == key and (fit.base_set is S or fit.base_set == S) and \
                    fit.conjugacy.horizon >= horizon:
                break
        else:
            # Failures show in the diagnostics instead.  One BLAS thread: a
            # fit's products are small, and its large ones take the caller's
            # threads back (`koopreach._blas`).
            with np.errstate(all="ignore"), one_blas_thread():
                fit = fit_tube(model, S, sign, max(horizon, 1e-9), self._options())
            self._fits.append((key, fit))
        message = untrusted_message(fit.diagnostics, self.tol,
                                    np.abs(np.asarray(fit.slices)).max(axis=(0, 1)))
        if message:
            warnings.warn(message, AccuracyWarning, stacklevel=2)
        self.fit_ = fit
        self._last_query = (bounds, sign)
        self.xeq_ = model.xeq
        self.eigenvalues_ = model.eigenvalues
        self.left_eigenvectors_ = model.left_eigenvectors
        self._last_params = dict(merged)
        return fit, message

    @property
    def linearization_(self) -> ct.StateSpace:
        """python-control's linearization at the equilibrium of the last fit.

        python-control cannot build a one-state system without inputs
        (``ControlDimension``); that case gets a single zero input column.
        """
        merged = self._last_params
        # Estimators pickled before the equilibrium depended on the set have
        # no _last_query: their model is the parameters' alone.
        model = self._model(merged, *getattr(self, "_last_query", ()))
        ueq = self._ueq()
        if self.sys.nstates == 1 and self.sys.ninputs == 0:
            n = self.sys.noutputs
            C = model.field.output(model.xeq[:, None] + np.array([[1e-6, -1e-6]]))
            return ct.ss(model.A, np.zeros((1, 1)), (C[:, :1] - C[:, 1:]) / 2e-6,
                         np.zeros((n, 1)))
        return ct.linearize(self.sys, model.xeq, ueq, params=dict(merged))

    coef_ = property(lambda self: [s.ef.coef for s in self.fit_.conjugacy.segments],
                     doc="Basis coefficients of ``fit_``, one (M, n) array per segment.")
    degree_ = property(lambda self: self.fit_.diagnostics.degree, doc="See `FitDiagnostics`.")
    n_segments_ = property(lambda self: self.fit_.diagnostics.n_segments,
                           doc="See `FitDiagnostics`.")
    residual_ = property(lambda self: self.fit_.diagnostics.residual,
                         doc="See `FitDiagnostics`.")
    condition_number_ = property(lambda self: self.fit_.diagnostics.condition_number,
                                 doc="See `FitDiagnostics`.")
    boundary_error_ = property(lambda self: self.fit_.diagnostics.boundary_error,
                               doc="See `FitDiagnostics`.")
    region_ = property(lambda self: self.fit_.diagnostics.region, doc="See `FitDiagnostics`.")

    # -- queries ---------------------------------------------------------------
    def forward(self, initial_set: Set, t: float | Sequence[float],
                params: Mapping[str, Any] | None = None,
                guarantee: tuple[float, float] | None = None,
                progress: bool = True) -> Set | list[Set]:
        """Forward reachable set(s) of `initial_set` at time(s) t.

        ``{x : g(s_{−t}(x)) <= 0}``: the states reached at time t from the set.

        Parameters
        ----------
        initial_set : Set
            Initial set, ``g <= 0`` inside.
        t : float or array_like
            Time(s), s >= 0.  One fit serves all times.
        params : dict, optional
            Parameter values for this query.  A `koopreach.Interval` value (or
            several: a box) gives the union over it, a `koopreach.UnionSet`.
        guarantee : (epsilon, delta), optional
            Return calibrated outer sets (`koopreach.CalibratedSet`, see
            `koopreach.estimator.guarantee`): with confidence ``1 - delta``
            a fresh true reachable state, drawn from the set's boundary (and
            the intervals) as its ``statement`` says, lies outside with
            probability at most ``epsilon``.  Both in (0, 1).
        progress : bool, optional
            Show a progress bar over a union's refinement rounds (`Interval`
            parameter values; `koopreach.reach_union`).  Default True.

        Returns
        -------
        ReachableSet or UnionSet (CalibratedSet with a guarantee), or a list
        of them when t is an array.
        """
        return self._query(initial_set, t, 1, params, guarantee, progress)

    def backward(self, target_set: Set, t: float | Sequence[float],
                 params: Mapping[str, Any] | None = None,
                 guarantee: tuple[float, float] | None = None,
                 progress: bool = True) -> Set | list[Set]:
        """Backward reachable set(s) of `target_set` at time(s) t.

        ``{x : g(s_t(x)) <= 0}``: the states that reach the set after time t.

        Parameters
        ----------
        target_set : Set
            Target set, ``g <= 0`` inside.
        t : float or array_like
            Time(s), s >= 0.
        params : dict, optional
            Parameter values for this query.  A `koopreach.Interval` value (or
            several: a box) gives the union over it, a `koopreach.UnionSet`.
        guarantee : (epsilon, delta), optional
            Return calibrated outer sets (`koopreach.CalibratedSet`, see
            `koopreach.estimator.guarantee`): with confidence ``1 - delta``
            a fresh true reachable state, drawn from the set's boundary (and
            the intervals) as its ``statement`` says, lies outside with
            probability at most ``epsilon``.  Both in (0, 1).
        progress : bool, optional
            Show a progress bar over a union's refinement rounds (`Interval`
            parameter values; `koopreach.reach_union`).  Default True.

        Returns
        -------
        ReachableSet or UnionSet (CalibratedSet with a guarantee), or a list
        of them when t is an array.
        """
        return self._query(target_set, t, -1, params, guarantee, progress)

    def _query(self, S: Set, t: float | Sequence[float], sign: int,
               params: Mapping[str, Any] | None,
               guarantee: tuple[float, float] | None = None, progress: bool = True
               ) -> Set | list[Set]:
        ts = check_times(t)
        if guarantee is not None:
            check_guarantee(guarantee)
        merged = self._merged(params)
        with _AggregatedWarnings():
            if any(isinstance(v, Interval) for v in merged.values()):
                sets = build_union(self, S, ts, sign, merged, progress)
            else:
                fit, untrusted = self._get_fit(S, ts, sign, merged)
                labels = tuple(self.sys.state_labels)
                units = getattr(self.sys, "state_units", None)
                sets = [ReachableSet(fit, tk, self.method, merged, labels, units,
                                     untrusted=untrusted) for tk in ts]
            sets = apply_guarantee(self, sets, guarantee)
        return sets if np.ndim(t) else sets[0]


#: Distinct messages quoted by an aggregated `AccuracyWarning`.
_SHOWN = 3


class _AggregatedWarnings(warnings.catch_warnings):
    """Collect the `AccuracyWarning` of a query and issue them as one, aggregated."""

    def __init__(self) -> None:
        super().__init__(record=True)

    def __enter__(self) -> list:
        self._caught = super().__enter__()
        warnings.simplefilter("always", AccuracyWarning)
        return self._caught

    def __exit__(self, *exc: object) -> None:
        super().__exit__(*exc)
        ours = [w for w in self._caught if issubclass(w.category, AccuracyWarning)]
        for w in self._caught:
            if not issubclass(w.category, AccuracyWarning):
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        if ours and exc[0] is None:
            messages = list(dict.fromkeys(str(w.message) for w in ours))
            text = messages[0] if len(messages) == 1 else (
                f"{len(messages)} accuracy problems in this query; the first "
                f"{min(len(messages), _SHOWN)}:\n- " + "\n- ".join(messages[:_SHOWN]))
            # __exit__, _query, forward (or fit), the caller.
            warnings.warn(text, AccuracyWarning, stacklevel=4)
