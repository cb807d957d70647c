r"""Forward and backward reachable sets from the Koopman spectrum.

For a set ``S = {x : g(x) <= 0}`` (paper Section 4):

* backward reachable set at time t (eq. 15): ``{x : g(s_t(x)) <= 0}``;
* forward reachable set at time t (eq. 16): ``{x : g(s_{−t}(x)) <= 0}``.

`KoopmanReach` evaluates ``s_{±t}`` through the eigenfunction conjugacy
(`koopreach.conjugacy`), so the level function of the reachable set is
``g(Φ⁻¹(e^{∓Λt} Φ(x)))`` — g is never truncated — or, with
``method="modes"``, by the paper's Koopman-mode expansion (eq. 17–19,
`koopreach.modes`).

The eigenfunctions are fitted where the query needs them (the paper's step 1,
"select the data set"): on trajectories of an inflated copy of the query set
over the horizon, in the query's direction of time.  Their accuracy is
checked on separate trajectories from the set's boundary; the fit is refined
(degree, then segments of the horizon) until the estimated boundary error
meets ``tol``, and `AccuracyWarning` is issued when it cannot.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import control as ct
import numpy as np
import qpsolvers

from .._warnings import AccuracyWarning
from ..analysis.params import Interval
from ..koopman.basis import LegendreBasis
from ..koopman.conjugacy import Conjugacy, Segment
from ..koopman.eigenfunctions import fit_eigenfunctions, spectrum
from ..koopman.flow import flow
from ..koopman.modes import ModeExpansion, fit_modes
from ..sets.base import Set
from ..systems.dynamics import VectorField, vector_field

__all__ = ["KoopmanReach", "ReachableSet"]

#: Relative width of the shell of initial states around the set's boundary
#: that the data trajectories start from (the data region's margin).
MARGIN = 0.12
#: Estimated mean boundary error (relative to the set's size) above which a
#: set is reported as untrustworthy: about 1 % of the points of a ±5 % shell
#: around the boundary misclassified.
WARN_FACTOR = 4.0


def _set_size(S: Set) -> float:
    """Characteristic radius of a set: half the smallest side of its bounds."""
    lo, hi = S.bounds()
    return float(0.5 * np.min(hi - lo))


def _known_params(sys: ct.InputOutputSystem) -> set[str]:
    """Parameter names a system declares, its subsystems' included."""
    names = set(getattr(sys, "params", {}) or {})
    for sub in getattr(sys, "syslist", []):
        names |= _known_params(sub)
    return names


def _params_key(params: Mapping[str, Any]) -> tuple:
    return tuple(sorted((k, float(v)) for k, v in params.items()))


@dataclass(frozen=True, eq=False)
class _Model:
    """Vector field, equilibrium and spectrum for one parameter value."""

    field: VectorField
    xeq: np.ndarray
    A: np.ndarray
    eigenvalues: np.ndarray
    left_eigenvectors: np.ndarray


@dataclass(frozen=True, eq=False)
class _Fit:
    """A fitted tube: conjugacy (or modes), data slices and diagnostics."""

    base_set: Set
    sign: int
    conjugacy: Conjugacy
    times: np.ndarray  # elapsed-time grid of the data trajectories (s)
    slices: np.ndarray  # (T, 2, n) bounds of the data at each grid time
    diagnostics: dict
    modes: ModeExpansion | None = None


class ReachableSet(Set):
    """A forward or backward reachable set ``{x : level(x) <= 0}``.

    Obtained from `KoopmanReach.forward` or `KoopmanReach.backward`.  It is a
    `koopreach.Set` (sampling, containment), so it can be the initial or
    target set of another query.

    Attributes
    ----------
    base_set : Set
        The initial (forward) or target (backward) set.
    t : float
        Time (s).
    direction : {'forward', 'backward'}
    method : {'flow', 'modes'}
    diagnostics : dict
        The fit's diagnostics (see `KoopmanReach`).
    """

    def __init__(self, fit: _Fit, t: float, method: str, params: Mapping[str, float]):
        self._fit = fit
        self.base_set = fit.base_set
        self.t = float(t)
        self.direction = "forward" if fit.sign > 0 else "backward"
        self.method = method
        self.params = dict(params)
        self.diagnostics = fit.diagnostics

    def __repr__(self) -> str:
        return (f"ReachableSet({self.direction}, t={self.t:g}, base_set={self.base_set!r}, "
                f"method={self.method!r})")

    @property
    def ndim(self) -> int:
        """State dimension."""
        return self.base_set.ndim

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Box holding the set: the data trajectories' extent at time t, padded."""
        times, slices = self._fit.times, self._fit.slices
        k = np.searchsorted(times, self.t)
        ks = sorted({max(k - 1, 0), min(k, times.size - 1)})
        lo = slices[ks, 0].min(axis=0)
        hi = slices[ks, 1].max(axis=0)
        pad = 0.05 * (hi - lo)
        return lo - pad, hi + pad

    def pullback(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States of the base set's time that flow to (or from) X.

        Returns ``(X0, ok)``: X0 (N, n) the image of X under ``s_{−t}``
        (forward) or ``s_t`` (backward); ok marks rows whose Newton solve
        converged inside the fitted region.
        """
        X = self._check_points(X)
        X0, ok, _ = self._fit.conjugacy.pullback(X, self.t)
        return X0, ok

    def pushforward(self, X0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Images at this set's time of base-set states X0 (N, n).

        ``s_t(X0)`` (forward) or ``s_{−t}(X0)`` (backward) through the fitted
        conjugacy; the boundary of the base set maps onto this set's
        boundary.  Returns ``(X, ok)`` as `pullback`.
        """
        X0 = self._check_points(X0)
        return self._fit.conjugacy.pushforward(X0, self.t)

    def level(self, X: np.ndarray) -> np.ndarray:
        """Level function, <= 0 inside, for states X (N, n)."""
        X = self._check_points(X)
        if self.method == "modes":
            return self._fit.modes.level(X, self.t)
        X0, ok, _ = self._fit.conjugacy.pullback(X, self.t)
        g = self.base_set.level(X0)
        self._check_trust(X, g, ok)
        return g

    def gradient(self, X: np.ndarray) -> np.ndarray:
        """Gradient of `level` (N, n), by the chain rule through the flow map."""
        X = self._check_points(X)
        if self.method == "modes":
            return self._fit.modes.gradient(X, self.t)
        X0, _, J = self._fit.conjugacy.pullback(X, self.t, jacobian=True)
        return np.einsum("ki,kij->kj", self.base_set.gradient(X0), J)

    def plot(self, *args: Any, **kwargs: Any) -> ct.ControlPlot:
        """Plot this set's projection; see `koopreach.reachable_set_plot`.

        Returns
        -------
        control.ControlPlot
        """
        from ..plot import reachable_set_plot  # plot imports sets: import at use

        return reachable_set_plot(self, *args, **kwargs)

    def _check_trust(self, X: np.ndarray, g: np.ndarray, ok: np.ndarray) -> None:
        lo, hi = self.bounds()
        near = (g <= 0.25) & np.all((X >= lo) & (X <= hi), axis=1)
        bad = near & ~ok
        if bad.any():
            warnings.warn(
                f"{int(bad.sum())} of {X.shape[0]} query states at or near the "
                f"{self.direction} set (t={self.t:g}) left the fitted region or the "
                "eigenfunction inverse did not converge; their level values are "
                "extrapolated", AccuracyWarning, stacklevel=3)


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
        `control.find_operating_point` started from the origin.
    ueq : array_like, optional
        Constant input (default zeros).
    params : dict, optional
        Parameter values overriding ``sys.params``.
    degree : int, optional
        Total degree of the eigenfunctions' polynomial basis.  Default: chosen
        by the refinement (lower first, then higher) from the state dimension.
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
        whose error stays above ``4·tol`` after refinement issues
        `AccuracyWarning`.
    max_segments : int
        Largest number of horizon segments in the refinement (default 16).
    n_trajectories : int, optional
        Data trajectories per fit (default from the basis size).
    seed : int
        Seed of the data sampling.

    Attributes
    ----------
    eigenvalues_ : ndarray (n,) complex
        Eigenvalues of the linearization (conjugate pairs adjacent).
    left_eigenvectors_ : ndarray (n, n) complex
        Column i: left eigenvector of ``eigenvalues_[i]``.
    linearization_ : control.StateSpace
        The linearization at the equilibrium.
    xeq_ : ndarray (n,)
        The equilibrium.
    coef_ : list of ndarray
        Basis coefficients of the last fit, one (M, n) array per segment.
    degree_ : int
        Basis degree of the last fit.
    n_segments_ : int
        Number of horizon segments of the last fit.
    residual_ : float
        Relative PDE residual ``RMS(∇φ·f − λφ)/RMS(λφ)`` of the last fit on
        held-out data points (largest over coordinates and segments).
    condition_number_ : float
        Condition number of the last fit's scaled design matrix (largest).
    boundary_error_ : float
        Mean distance between the boundary states and their images through the
        fitted flow map and back, relative to the set's size.
    region_ : tuple of ndarray
        Bounds (lower, upper) of all data of the last fit.
    """

    def __init__(self, sys: ct.NonlinearIOSystem, xeq: np.ndarray | None = None,
                 ueq: np.ndarray | None = None, params: Mapping[str, float] | None = None, *,
                 degree: int | None = None, region: Set | None = None, method: str = "flow",
                 order: int = 4, solver: str = "osqp", tol: float = 2.5e-4,
                 max_segments: int = 16, n_trajectories: int | None = None, seed: int = 0):
        if not isinstance(sys, ct.NonlinearIOSystem):
            raise TypeError(f"sys must be a control.NonlinearIOSystem, got {type(sys).__name__}")
        if method not in ("flow", "modes"):
            raise ValueError(f"method must be 'flow' or 'modes', got {method!r}")
        if solver not in qpsolvers.available_solvers:
            raise ValueError(
                f"solver {solver!r} is not an installed qpsolvers backend; "
                f"available: {qpsolvers.available_solvers}")
        if degree is not None and (not isinstance(degree, int) or degree < 2):
            raise ValueError(f"degree must be an integer >= 2, got {degree!r}")
        if not isinstance(order, int) or order < 1:
            raise ValueError(f"order must be a positive integer, got {order!r}")
        if not (tol > 0 and math.isfinite(tol)):
            raise ValueError(f"tol must be positive, got {tol!r}")
        if not isinstance(max_segments, int) or max_segments < 1:
            raise ValueError(f"max_segments must be a positive integer, got {max_segments!r}")
        if n_trajectories is not None and (not isinstance(n_trajectories, int)
                                           or n_trajectories < 10):
            raise ValueError(f"n_trajectories must be an integer >= 10, got {n_trajectories!r}")
        if region is not None and not isinstance(region, Set):
            raise TypeError(f"region must be a koopreach.Set, got {type(region).__name__}")
        self.sys = sys
        self.xeq = xeq
        self.ueq = ueq
        self.params = dict(params or {})
        self.degree = degree
        self.region = region
        self.method = method
        self.order = order
        self.solver = solver
        self.tol = tol
        self.max_segments = max_segments
        self.n_trajectories = n_trajectories
        self.seed = seed
        self._models: dict[tuple, _Model] = {}
        self._fits: list[tuple[tuple, _Fit]] = []

    # -- model ---------------------------------------------------------------
    def _model(self, params: Mapping[str, float] | None) -> _Model:
        merged = {**self.params, **(params or {})}
        unknown = sorted(set(merged) - _known_params(self.sys))
        if unknown:
            raise ValueError(f"unknown parameter {unknown[0]!r} for system {self.sys.name!r}; "
                             f"known: {sorted(_known_params(self.sys))}")
        key = _params_key(merged)
        if key in self._models:
            return self._models[key]
        n = self.sys.nstates
        ueq = np.zeros(self.sys.ninputs) if self.ueq is None else np.asarray(self.ueq, float)
        if ueq.shape != (self.sys.ninputs,):
            raise ValueError(f"ueq must have shape ({self.sys.ninputs},), got {ueq.shape}")
        F = vector_field(self.sys, ueq, merged)
        if self.xeq is not None:
            xeq = np.asarray(self.xeq, float).reshape(-1)
            if xeq.shape != (n,):
                raise ValueError(f"xeq must have shape ({n},), got {np.shape(self.xeq)}")
        elif np.linalg.norm(F(np.zeros(n))) <= 1e-10 * max(1.0, np.linalg.norm(
                F.jacobian(np.zeros(n)))):
            xeq = np.zeros(n)
        else:
            op = ct.find_operating_point(self.sys, np.zeros(n), ueq, params=merged)
            xeq = np.asarray(op.states, float).reshape(-1)
        A = F.jacobian(xeq)
        resid = np.linalg.norm(F(xeq))
        if resid > 1e-8 * max(1.0, np.linalg.norm(A) * max(1.0, np.linalg.norm(xeq))):
            raise ValueError(f"xeq={xeq.tolist()} is not an equilibrium: |f(xeq, ueq)| = "
                             f"{resid:.3g}")
        lam, W, _ = spectrum(A)
        model = _Model(F, xeq, A, lam, W)
        self._models[key] = model
        return model

    # -- fitting ---------------------------------------------------------------
    def _degrees(self, n: int) -> list[int]:
        if self.degree is not None:
            return [self.degree]
        # Past four states the degree stays at 3 and the refinement bisects the
        # horizon instead: degree 5 would multiply the basis by (n+5)(n+4)/20
        # (7.8× at n = 8), two segments of degree 3 only double the cost.
        return {1: [9, 13], 2: [7, 11]}.get(n, [5, 7] if n <= 4 else [3])

    def fit(self, initial_set: Set, t: float | Sequence[float], direction: str = "forward",
            params: Mapping[str, float] | None = None) -> KoopmanReach:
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

        Returns
        -------
        self
        """
        self._query(initial_set, t, self._sign(direction), params)
        return self

    @staticmethod
    def _sign(direction: str) -> int:
        if direction not in ("forward", "backward"):
            raise ValueError(f"direction must be 'forward' or 'backward', got {direction!r}")
        return 1 if direction == "forward" else -1

    @staticmethod
    def _times(t: float | Sequence[float]) -> np.ndarray:
        ts = np.atleast_1d(np.asarray(t, float))
        if ts.ndim != 1 or ts.size == 0 or not np.all(np.isfinite(ts)) or np.any(ts < 0):
            raise ValueError(f"t must be a non-negative time or 1-D array of times, got {t!r}")
        return ts

    def _get_fit(self, S: Set, ts: np.ndarray, sign: int,
                 params: Mapping[str, float] | None) -> _Fit:
        if not isinstance(S, Set):
            raise TypeError(f"the set must be a koopreach.Set, got {type(S).__name__}")
        if S.ndim != self.sys.nstates:
            raise ValueError(f"the set has dimension {S.ndim}, the system {self.sys.nstates} "
                             "states")
        model = self._model(params)
        horizon = float(ts.max())
        key = (sign, _params_key({**self.params, **(params or {})}))
        for k, fit in self._fits:
            if k == key and (fit.base_set is S or fit.base_set == S) and \
                    fit.conjugacy.horizon >= horizon:
                self._publish(model, fit)
                return fit
        fit = self._fit_tube(model, S, sign, max(horizon, 1e-9))
        self._fits.append((key, fit))
        self._publish(model, fit)
        return fit

    def _publish(self, model: _Model, fit: _Fit) -> None:
        """Set the fitted attributes (scikit-learn style) from `fit`."""
        self.xeq_ = model.xeq
        self.eigenvalues_ = model.eigenvalues
        self.left_eigenvectors_ = model.left_eigenvectors
        B = np.zeros((model.A.shape[0], 0))
        self.linearization_ = ct.ss(model.A, B, np.eye(model.A.shape[0]), np.zeros((
            model.A.shape[0], 0)))
        segs = fit.conjugacy.segments
        self.coef_ = [s.ef.coef for s in segs]
        d = fit.diagnostics
        self.degree_ = d["degree"]
        self.n_segments_ = len(segs)
        self.residual_ = d["residual"]
        self.condition_number_ = d["condition_number"]
        self.boundary_error_ = d["boundary_error"]
        self.region_ = d["region"]

    def _fit_tube(self, model: _Model, S: Set, sign: int, horizon: float) -> _Fit:
        """Sample, flow and fit a tube from S over ``[0, horizon]`` (s)."""
        n = model.xeq.size
        rng = np.random.default_rng(self.seed)
        degrees = self._degrees(n)
        M = math.comb(n + max(degrees), n)  # basis size at the highest degree
        n_traj = self.n_trajectories or int(min(max(300, 2 * M), 1500))
        R = _set_size(S)
        # Initial states: 70 % in a shell around the boundary (the sign of the
        # level there decides membership), 30 % inside.
        nb = int(0.7 * n_traj)
        Xb = S.sample_boundary(nb, seed=rng)
        normal = S.gradient(Xb)
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        # The shell's width along each normal scales with the set's extent in
        # that direction (support function of the ellipsoid inscribed in the
        # bounds), so elongated sets get a margin in every coordinate.
        lo, hi = S.bounds()
        width = np.sqrt(((0.5 * (hi - lo)) ** 2 * normal ** 2).sum(axis=1, keepdims=True))
        Xb = Xb + normal * (MARGIN * width * rng.uniform(-1.0, 1.0, (nb, 1)))
        X0 = np.vstack([Xb, S.sample(n_traj - nb, seed=rng)])
        Xv = S.sample_boundary(256, seed=rng)
        omega = float(np.max(np.abs(model.eigenvalues.imag), initial=0.0))
        rate = float(np.max(np.abs(model.eigenvalues)))
        nt = int(max(33, math.ceil(horizon * max(omega, rate) / (2 * math.pi) * 16) + 1))
        times = np.linspace(0.0, horizon, nt)
        traj = flow(model.field, np.vstack([X0, Xv]).T, sign * times,
                    rtol=1e-10, atol=1e-12).transpose(2, 1, 0)  # (T, traj, n)
        data, valid = traj[:, :n_traj], traj[:, n_traj:]
        if not np.all(np.isfinite(traj)):
            raise ValueError("trajectories from the set diverge within the horizon; "
                             "shorten t or shrink the set")
        slices = np.stack([data.min(axis=1), data.max(axis=1)], axis=1)
        fit_data = None if self.region is None else self.region.sample(25 * M, seed=rng)
        tube = _Tube(model, data, valid, times, sign, fit_data)
        # Refinement: raise the degree on one segment, then bisect the
        # segments whose own error is largest until the composed boundary
        # error meets tol (a fixed region admits one segment only).
        best = None
        for deg in degrees:
            segs = [self._fit_segment(tube, 0, times.size - 1, deg, rng)]
            best = _better(best, self._assess(tube, segs, S, R, deg))
            if best[1]["boundary_error"] <= self.tol:
                break
        history = [best[1]["boundary_error"]]
        while (best[1]["boundary_error"] > self.tol and fit_data is None
               and len(segs) < self.max_segments
               # stop when three bisections did not gain 20 %: more will not help
               and not (len(history) > 3 and history[-1] > 0.8 * history[-4])):
            k = int(np.argmax([sg.local_error for sg in segs]))
            a, b = segs[k].grid
            if b - a < 2:
                break
            m = (a + b) // 2
            segs[k:k + 1] = [self._fit_segment(tube, a, m, deg, rng),
                             self._fit_segment(tube, m, b, deg, rng)]
            best = _better(best, self._assess(tube, segs, S, R, deg))
            history.append(best[1]["boundary_error"])
        conj, info = best
        allX = data.reshape(-1, n) if fit_data is None else fit_data
        info["region"] = (allX.min(axis=0), allX.max(axis=0))
        info["horizon"] = horizon
        if info["boundary_error"] > WARN_FACTOR * self.tol:
            warnings.warn(
                f"the eigenfunction fit cannot be trusted: mean boundary error "
                f"{info['boundary_error']:.2e} of the set's size over t <= {horizon:g} s "
                f"(target {self.tol:.1e}; degree {info['degree']}, {info['n_segments']} "
                f"segment(s), PDE residual {info['residual']:.2e}; the tube reaches "
                f"|x| up to {np.round(np.abs(data).max(axis=(0, 1)), 3).tolist()}); expect about "
                f"{100 * min(1.0, info['boundary_error'] / 0.1):.1f} % of the states in a "
                "±5 % shell around the boundary to be misclassified",
                AccuracyWarning, stacklevel=4)
        modes = None
        if self.method == "modes":
            modes = fit_modes(conj.segments[0].ef, S, X0, sign, self.order)
        return _Fit(S, sign, conj, times, slices, info, modes)

    def _fit_segment(self, tube: _Tube, a: int, b: int, degree: int,
                     rng: np.random.Generator) -> _Piece:
        """Fit one segment on the tube's data between grid indices a < b."""
        n = tube.model.xeq.size
        if tube.fit_data is not None:
            X = tube.fit_data
        else:
            X = tube.data[max(a - 1, 0):b + 2].reshape(-1, n)
            # About 25 data points per basis function are plenty for the fit.
            M = LegendreBasis.count(n, degree)
            if X.shape[0] > 25 * M:
                X = X[rng.choice(X.shape[0], 25 * M, replace=False)]
        FX = tube.model.field(X.T).T
        hold = rng.random(X.shape[0]) < 0.15
        ef, report = fit_eigenfunctions(tube.model.A, tube.model.xeq, X[~hold], FX[~hold],
                                        LegendreBasis.on_data(X, degree), solver=self.solver)
        cond = report.condition
        seg = Segment.fit(float(tube.times[a]), float(tube.times[b]), ef, X)
        # The segment's own error: validation states at its end mapped back
        # over its length, against their true states at its start, in units
        # of the spread of those states (≈ relative radial error on a ball).
        Y, _, _ = seg.flow(tube.valid[b], -tube.sign * (seg.stop - seg.start))
        spread = tube.valid[a].std(axis=0) + 1e-300
        local = float(np.mean(np.linalg.norm((Y - tube.valid[a]) / spread, axis=1))) / 2
        return _Piece(seg, (a, b), float(np.max(ef.residual(X[hold], FX[hold]))), cond,
                      local if np.isfinite(local) else np.inf)

    @staticmethod
    def _assess(tube: _Tube, pieces: list[_Piece], S: Set, R: float,
                degree: int) -> tuple[Conjugacy, dict]:
        conj = Conjugacy(tube.sign, tuple(p.segment for p in pieces))
        info = {"degree": degree, "n_segments": len(pieces),
                "residual": max(p.residual for p in pieces),
                "condition_number": max(p.condition for p in pieces),
                "boundary_error": _boundary_error(conj, S, tube.valid, tube.times, R)}
        return conj, info

    # -- queries ---------------------------------------------------------------
    def forward(self, initial_set: Set, t: float | Sequence[float],
                params: Mapping[str, Any] | None = None) -> Set | list[Set]:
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

        Returns
        -------
        ReachableSet or UnionSet, or a list of them when t is an array.
        """
        return self._query(initial_set, t, 1, params)

    def backward(self, target_set: Set, t: float | Sequence[float],
                 params: Mapping[str, Any] | None = None) -> Set | list[Set]:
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

        Returns
        -------
        ReachableSet or UnionSet, or a list of them when t is an array.
        """
        return self._query(target_set, t, -1, params)

    def _query(self, S: Set, t: float | Sequence[float], sign: int,
               params: Mapping[str, Any] | None) -> Set | list[Set]:
        ts = self._times(t)
        merged = {**self.params, **(params or {})}
        if any(isinstance(v, Interval) for v in merged.values()):
            from ..estimator.union import union_query  # not at the top: union imports this module

            sets = union_query(self, S, ts, sign, merged)
            return sets if np.ndim(t) else sets[0]
        fit = self._get_fit(S, ts, sign, params)
        sets = [ReachableSet(fit, tk, self.method, merged) for tk in ts]
        return sets if np.ndim(t) else sets[0]


@dataclass(frozen=True, eq=False)
class _Tube:
    """Trajectories a fit is made from: data (T, L, n), validation (T, V, n)."""

    model: _Model
    data: np.ndarray
    valid: np.ndarray
    times: np.ndarray
    sign: int
    fit_data: np.ndarray | None  # explicit region samples instead of the tube


@dataclass(frozen=True, eq=False)
class _Piece:
    """A fitted segment with its grid indices and diagnostics."""

    segment: Segment
    grid: tuple[int, int]
    residual: float
    condition: float
    local_error: float


def _better(best: tuple | None, cand: tuple) -> tuple:
    """The fit with the smaller boundary error."""
    if best is None or cand[1]["boundary_error"] < best[1]["boundary_error"]:
        return cand
    return best


def _boundary_error(conj: Conjugacy, S: Set, valid: np.ndarray, times: np.ndarray,
                    R: float) -> float:
    """Mean relative distance from ∂S of boundary states pulled back from t.

    Boundary states flowed accurately to time t and pulled back by the
    conjugacy should land on ∂S; the distance ``|g|/|∇g|`` of where they land,
    over the set's size R, is what decides membership near the boundary.  The
    largest mean over t at a quarter, half, three quarters and all of the
    horizon is returned; a state that fails to map back counts as R.
    """
    worst = 0.0
    for k in sorted({(times.size - 1) * j // 4 for j in range(1, 5)}):
        X0, ok, _ = conj.pullback(valid[k], times[k])
        dist = np.abs(S.level(X0)) / np.maximum(np.linalg.norm(S.gradient(X0), axis=1), 1e-300)
        dist = np.where(ok & np.isfinite(dist), dist, R)
        worst = max(worst, float(np.mean(dist)) / R)
    return worst
