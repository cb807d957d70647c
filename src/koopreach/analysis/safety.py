r"""Safety checks on reachable sets: support functions and linear output bounds.

The support function of a set S in the direction c is

    h_S(c) = max_{x ∈ S} cᵀx,

the largest value of the linear output ``cᵀx`` over the set; a bound
``cᵀx <= upper`` holds on S exactly when the margin ``upper - h_S(c)`` is
non-negative.  For the quarter car (states x1 chassis displacement m, x2
chassis velocity m/s, x3 wheel displacement m, x4 wheel velocity m/s, road
height r = 0) suspension travel is ``x1 - x3`` (``c = (1, 0, -1, 0)``) and
tyre deflection ``x3 - r`` (``c = (0, 0, 1, 0)``).

`support` is exact for `koopreach.Ball`, `koopreach.Box` and
`koopreach.Ellipsoid`, and numeric otherwise: for a
`koopreach.ReachableSet`, the image ``s(S0)`` of its base set under the
fitted flow map, the maximum of ``cᵀ s(x0)`` is searched over the base set
(it is attained on the base set's boundary, which the flow maps onto the
reachable set's boundary) from many boundary samples, then refined locally
by SLSQP; for other sets (`koopreach.LevelSet`) ``cᵀx`` is maximized by
SLSQP subject to ``g(x) <= 0`` from the best boundary samples.  A
`koopreach.UnionSet` takes the largest support of its members.  The output
may also be any callable ``g(X)`` of the state (shape (N, n) to (N,)),
searched likewise from interior samples too.

These are numeric values for the fitted set.  With ``guarantee=(ε, δ)`` on a
`koopreach.CalibratedSet`, `support` and `check_bounds` return a
`GuaranteedBound` instead: the fitted set's value plus a margin from true
simulations, which a fresh true reachable state (drawn as the set was
calibrated) exceeds with probability at most ε, with confidence 1 − δ; see
`koopreach.estimator.guarantee` and docs/guarantees.md.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import control as ct
import numpy as np
from numpy.typing import ArrayLike

from .._typing import FloatArray, check_sign, check_times
from ..estimator.guarantee import CalibratedSet, check_guarantee, sample_size
from ..estimator.guarantee import statement as guarantee_statement
from ..estimator.parameters import Interval, split_params
from ..estimator.reach import KoopmanReach
from ..estimator.union import reach_union
from ..executors import run_tasks
from ..sets.base import Set
from ..sets.support import Output, as_output

__all__ = ["Bound", "BoundCheck", "DesignPoint", "GuaranteedBound", "check_bounds",
           "design_sweep", "support"]

def support(S: Set, c: ArrayLike | Callable[[FloatArray], ArrayLike],
            return_state: bool = False, guarantee: tuple[float, float] | None = None
            ) -> float | tuple[float, FloatArray] | GuaranteedBound:
    """Largest value of an output, linear ``cᵀx`` or any ``g(x)``, over a set.

    Exact for a linear output on `Ball` (``cᵀx_c + r|c|``), `Box` (the best
    corner) and `Ellipsoid` (``cᵀx_c + sqrt(cᵀM⁻¹c)``).  For a
    `ReachableSet` the flow map is maximized over the base set (over its
    boundary for a linear output, where the maximum is attained; over
    boundary and interior samples for a callable one): the best of 4000
    samples, then SLSQP (central-difference derivatives of the flow map)
    from the best six samples at least a quarter of the set's size apart;
    other sets are searched likewise under ``g(x) <= 0``.  The numeric value
    is a lower bound of the exact support of the (fitted) set, and a local
    search cannot exclude a better, narrower maximum elsewhere.  A
    `UnionSet` gives the largest support of its members; a
    `koopreach.CalibratedSet` ``{L <= margin}`` of a reachable set is the
    image of ``{g <= margin}`` of the base set and is searched so.

    With ``guarantee=(ε, δ)`` (S a `koopreach.CalibratedSet`, which carries
    the true system) the result is a `GuaranteedBound`: the support ``h`` of
    the fitted set ``S.inner`` plus a margin from m = `sample_size` (ε, δ)
    true reachable states drawn as S was calibrated (its own draws, then
    fresh ones), ``margin = max(0, (k+1)-th largest of out(y_i) − h)``.  With
    confidence ``1 − δ`` a fresh state drawn the same way has an output
    above the bound with probability at most ε — whatever the fit and the
    local search missed, since h does not depend on the draws.

    Parameters
    ----------
    S : Set
        The set.
    c : array_like, shape (ndim,), or callable
        The output's coefficients (the output's units per state unit), or a
        function ``g(X)`` mapping states X (N, ndim) to outputs (N,).
    return_state : bool
        Also return a state attaining the maximum (default False; ignored
        with a guarantee, whose result holds the witness).
    guarantee : (epsilon, delta), optional
        Return a `GuaranteedBound` (see above).

    Returns
    -------
    float
        The largest output over S, in the output's units.
    ndarray, shape (ndim,)
        The maximizing state, if `return_state`.
    GuaranteedBound
        With a guarantee, instead.

    Raises
    ------
    TypeError
        If S is not a `koopreach.Set`, or a guarantee is asked of a set that
        is not a `koopreach.CalibratedSet`.
    ValueError
        If c is not a finite vector of the set's dimension, g does not map
        (N, ndim) to (N,), or the guarantee is not a pair in (0, 1).
    """
    if not isinstance(S, Set):
        raise TypeError(f"S must be a koopreach.Set, got {type(S).__name__}")
    out = as_output(c, S)
    if guarantee is not None:
        return _guaranteed(S, out, guarantee)
    return S.support(out, return_state)


@dataclass(frozen=True)
class GuaranteedBound:
    """An upper bound on an output over the true reachable states, with its guarantee.

    Made by ``support(S, c, guarantee=(ε, δ))`` and
    ``check_bounds(S, bounds, guarantee=(ε, δ))``.

    Attributes
    ----------
    value : float
        The bound on the output (its units): ``support + margin``.
    support : float
        The output's largest value over the fitted (uncalibrated) set.
    margin : float
        ``value - support >= 0``, from the true simulations.
    epsilon, delta : float
        The guarantee; see `statement`.
    n_samples : int
        Number of true simulations m.
    statement : str
        The guarantee in one sentence.
    witness : ndarray, shape (n,)
        The simulated true state with the largest output (the closest to
        the bound).
    witness_initial : ndarray, shape (n,)
        Its base-set state (initial for forward sets, target for backward).
    witness_params : dict
        Its parameter values.
    bound : Bound or None
        The bound checked (`check_bounds`), or None (`support`).
    """

    value: float
    support: float
    margin: float
    epsilon: float
    delta: float
    n_samples: int
    statement: str
    witness: FloatArray = field(repr=False)
    witness_initial: FloatArray = field(repr=False)
    witness_params: dict[str, float] = field(default_factory=dict)
    bound: Bound | None = None

    @property
    def slack(self) -> float:
        """``bound.upper - value``: negative when the bound may be violated."""
        if self.bound is None:
            raise ValueError("slack needs a Bound: use check_bounds")
        return self.bound.upper - self.value

    @property
    def satisfied(self) -> bool:
        """Whether the bound holds with the stated guarantee (``slack >= 0``)."""
        return self.slack >= 0


def _guaranteed(S: Set, out: Output, guarantee: Any,
                bound: Bound | None = None) -> GuaranteedBound:
    """The guaranteed bound of `support` (see there) for a calibrated set."""
    eps, delta = check_guarantee(guarantee)
    if not isinstance(S, CalibratedSet):
        raise TypeError("guarantee= needs a koopreach.CalibratedSet (from forward/backward("
                        f"..., guarantee=...) or koopreach.calibrate), got {type(S).__name__}")
    value, _ = S.inner.maximize(out)
    k = S.discard
    m = sample_size(eps, delta, k)
    draws = S.truly_reachable(m)
    Y = draws.states[0]
    Z = out(Y)
    Z = np.where(np.isfinite(Z), Z, np.inf)
    top = float(np.partition(Z, m - 1 - k)[m - 1 - k])
    margin = max(0.0, top - value)
    i = int(np.argmax(Z))
    upper = value + margin
    text = guarantee_statement(S.truth, S.t, epsilon=eps, delta=delta, n_samples=m,
                               discard=k, sample=S.sampling,
                               subject=f"has {out.label} <= {upper:.6g}")
    return GuaranteedBound(upper, value, margin, eps, delta, m, text, Y[i],
                           draws.initial[i], S.truth.params_at(draws.theta[i]), bound)


@dataclass(frozen=True)
class Bound:
    """A bound ``cᵀx <= upper`` on a linear output of the state.

    Parameters
    ----------
    c : array_like, shape (n,)
        The output's coefficients, e.g. ``(1, 0, -1, 0)`` for the quarter
        car's suspension travel ``x1 - x3`` (m).
    upper : float
        The largest admissible output value, in the output's units.
    name : str
        A label for reports (default ``""``).
    """

    c: tuple[float, ...]
    upper: float
    name: str = ""

    def __post_init__(self) -> None:
        c = np.array(self.c, dtype=float) if np.ndim(self.c) == 1 else None
        if c is None or c.size == 0 or not np.all(np.isfinite(c)):
            raise ValueError(f"Bound c must be a non-empty finite 1-D array, got {self.c!r}")
        try:
            finite = math.isfinite(float(self.upper))
        except (TypeError, ValueError):
            finite = False
        if not finite or isinstance(self.upper, bool | str):
            raise ValueError(f"Bound upper must be a finite number, got {self.upper!r}")
        object.__setattr__(self, "c", tuple(c.tolist()))
        object.__setattr__(self, "upper", float(self.upper))

    @classmethod
    def symmetric(cls, c: ArrayLike, limit: float, name: str = "") -> tuple[Bound, Bound]:
        """The two bounds of ``|cᵀx| <= limit``: ``cᵀx <= limit`` and ``-cᵀx <= limit``.

        Parameters
        ----------
        c : array_like, shape (n,)
            The output's coefficients.
        limit : float
            The largest admissible magnitude, ``> 0``, in the output's units.
        name : str
            A label; the bounds are named ``name + " (upper)"`` and ``" (lower)"``.

        Returns
        -------
        tuple of Bound
        """
        if not float(limit) > 0:
            raise ValueError(f"limit must be positive, got {limit!r}")
        c = np.asarray(c, dtype=float)
        return cls(c, limit, f"{name} (upper)".strip()), cls(-c, limit, f"{name} (lower)".strip())


@dataclass(frozen=True)
class BoundCheck:
    """The outcome of `check_bounds` for one bound.

    Attributes
    ----------
    bound : Bound
        The bound checked.
    support : float
        ``max cᵀx`` over the set (the output's units).
    margin : float
        ``upper - support``: negative when the bound is violated.
    witness : ndarray, shape (n,)
        A state of the set attaining `support`.
    witness_params : dict
        Parameter values of the set containing the witness: the member's
        for a `UnionSet`, the set's own ``params`` for a `ReachableSet`,
        else empty.
    """

    bound: Bound
    support: float
    margin: float
    witness: FloatArray = field(repr=False)
    witness_params: dict[str, float] = field(default_factory=dict)

    @property
    def satisfied(self) -> bool:
        """Whether the bound holds on the set (``margin >= 0``)."""
        return self.margin >= 0


def _as_bounds(bounds: Sequence[Bound | tuple], ndim: int) -> list[Bound]:
    """Validate bounds given as `Bound` or ``(c, upper)`` pairs."""
    if isinstance(bounds, Bound):
        bounds = [bounds]
    out = []
    for b in bounds:
        if not isinstance(b, Bound):
            try:
                b = Bound(*b)
            except TypeError:
                raise ValueError(f"a bound must be a Bound or a (c, upper) pair, got "
                                 f"{b!r}") from None
        if len(b.c) != ndim:
            raise ValueError(f"bound {b!r} has {len(b.c)} coefficients, the set {ndim} states")
        out.append(b)
    if not out:
        raise ValueError("bounds must not be empty")
    return out


def check_bounds(S: Set, bounds: Sequence[Bound | tuple],
                 guarantee: tuple[float, float] | None = None
                 ) -> list[BoundCheck] | list[GuaranteedBound]:
    """Margins of linear output bounds ``cᵀx <= upper`` over a set.

    For fixed parameters pass a `ReachableSet`; for `Interval` parameters
    pass the `UnionSet` from `reach_union` (best built with
    ``directions=[b.c for b in bounds]``, which refines the parameter
    sample where the supports, rather than the whole boundary, still grow):
    the maximum over the union is the largest of the member sets' supports.

    Parameters
    ----------
    S : Set
        The set, e.g. a reachable set at one time (a
        `koopreach.CalibratedSet` with a guarantee).
    bounds : sequence of Bound or (c, upper)
        The bounds; a single `Bound` is accepted too.
    guarantee : (epsilon, delta), optional
        Check each bound with the guarantee of `support` (see there).

    Returns
    -------
    list of BoundCheck, or of GuaranteedBound with a guarantee
        One per bound, in order: support, margin (negative = violated),
        witness state and its parameter values; with a guarantee the
        guaranteed bound, its margin and statement, `slack` (negative =
        possibly violated) and the simulated witness.

    Raises
    ------
    TypeError
        If S is not a `koopreach.Set` (a `koopreach.CalibratedSet` with a
        guarantee).
    ValueError
        If a bound is malformed or does not match the set's dimension, or
        the guarantee is not a pair in (0, 1).
    """
    if not isinstance(S, Set):
        raise TypeError(f"S must be a koopreach.Set, got {type(S).__name__}")
    checked = _as_bounds(bounds, S.ndim)
    if guarantee is not None:
        return [_guaranteed(S, Output(np.array(b.c)), guarantee, b) for b in checked]
    checks = []
    for b in checked:
        value, state, params = S.support_witness(np.array(b.c))
        checks.append(BoundCheck(b, value, b.upper - value, state, params))
    return checks


@dataclass(frozen=True)
class DesignPoint:
    """The bound checks of one design in `design_sweep`.

    Attributes
    ----------
    params : dict
        The design's parameter values (the parameters' units).
    times : ndarray, shape (T,)
        The times checked (s).
    checks : list of list of BoundCheck
        ``checks[k][j]``: bound j at time ``times[k]``.
    """

    params: dict[str, float]
    times: FloatArray = field(repr=False)
    checks: list[list[BoundCheck]] = field(repr=False)

    @property
    def margins(self) -> FloatArray:
        """Margins, shape (T, n_bounds), in the outputs' units."""
        return np.array([[ch.margin for ch in row] for row in self.checks])

    @property
    def margin(self) -> float:
        """The smallest margin over all times and bounds."""
        return float(self.margins.min())

    @property
    def satisfied(self) -> bool:
        """Whether every bound holds at every time."""
        return self.margin >= 0


def _design_point(sys: ct.NonlinearIOSystem, S0: Set, ts: FloatArray, sign: int,
                  bounds: list[Bound], value: dict[str, float],
                  uncertain: dict[str, Interval], tol: float,
                  reach_options: dict[str, Any]) -> DesignPoint:
    """The work unit of `design_sweep`: check the bounds for one design value."""
    reach = KoopmanReach(sys, **reach_options)
    params = {**reach.params, **value, **uncertain}
    direction = "forward" if sign > 0 else "backward"
    if uncertain:
        sets = reach_union(reach, S0, ts, params, direction, tol=tol,
                           directions=[b.c for b in bounds], progress=False)
    else:
        sets = (reach.forward if sign > 0 else reach.backward)(S0, ts, params=params)
    return DesignPoint(value, ts, [check_bounds(R, bounds) for R in sets])


def design_sweep(sys: ct.NonlinearIOSystem, initial_set: Set, t: float | Sequence[float],
                 bounds: Sequence[Bound | tuple], design: Mapping[str, Sequence[float]],
                 uncertain: Mapping[str, Interval] | None = None,
                 direction: str = "forward", *, tol: float | None = None,
                 reach_options: Mapping[str, Any] | None = None, executor: Any = None,
                 progress: bool = True) -> list[DesignPoint]:
    """Check output bounds on the reachable sets for every value of a design grid.

    For each combination of design values (the Cartesian product of the
    grids, the last parameter varying fastest), the reachable sets at the
    times `t` are computed for that design — over the union of the
    `uncertain` intervals if any (`reach_union` refined on the bounds'
    supports) — and `check_bounds` gives the margins.  Each design is one
    work unit, so `executor` runs designs in parallel.

    Parameters
    ----------
    sys : control.NonlinearIOSystem
        The system; it must pickle to use a process pool or Dask.
    initial_set : Set
        Initial (forward) or target (backward) set.
    t : float or array_like
        Time(s) at which the bounds must hold (s).
    bounds : sequence of Bound or (c, upper)
        The output bounds.
    design : dict of sequence of float
        Design parameters and the values to try (the parameters' units).
    uncertain : dict of Interval, optional
        Parameters known only to lie in an interval; the bounds must hold
        for all of them.
    direction : {'forward', 'backward'}
        Forward or backward reachable sets.
    tol : float
        Convergence tolerance of the unions (see `reach_union`).
    reach_options : dict, optional
        Keyword arguments of `KoopmanReach` (e.g. ``{"degree": 5}``).
    executor : concurrent.futures.Executor, optional
        Runs the designs in parallel; None (default): serially.  The results
        are the same either way (up to rounding, see `koopreach.executors`).
    progress : bool
        Show a progress bar over the designs (default True).

    Returns
    -------
    list of DesignPoint
        One per design, in grid order.

    Raises
    ------
    TypeError
        If `reach_options` has an unknown keyword or `design` is not a mapping.
    ValueError
        If a grid is empty, a value in `uncertain` is not an `Interval`, a
        parameter is both in `design` and in `uncertain`, or a parameter
        name or other argument is invalid.
    """
    if not isinstance(design, Mapping) or not design:
        raise TypeError("design must be a non-empty dict of parameter grids")
    grids = {name: [float(v) for v in np.atleast_1d(values)] for name, values in design.items()}
    if not all(grids.values()):
        raise ValueError(f"every design grid must have at least one value, got {design!r}")
    fixed, uncertain = split_params(uncertain)
    if fixed:
        raise ValueError(f"uncertain values must be Interval, got {fixed!r}")
    both = sorted(set(grids) & set(uncertain))
    if both:
        # The interval would override the design value (and the point report it).
        raise ValueError(f"parameter {both[0]!r} is both designed ({grids[both[0]]}) and "
                         f"uncertain ({uncertain[both[0]]!r}); give it in one of them")
    reach_options = dict(reach_options or {})
    KoopmanReach(sys, **reach_options)  # validates the options here
    sign = check_sign(direction)
    ts = check_times(t)
    bounds = _as_bounds(bounds, sys.nstates)
    tasks = [(sys, initial_set, ts, sign, bounds, dict(zip(grids, combo, strict=True)),
              uncertain, tol, reach_options)
             for combo in itertools.product(*grids.values())]
    return run_tasks(_design_point, tasks, executor, progress, desc="designs")
