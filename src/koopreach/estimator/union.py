r"""Reachable sets over uncertain parameters: unions over a parameter box.

With parameters θ known only to lie in a box Θ (one `koopreach.Interval`
per uncertain parameter), the reachable set at time t is the union

    R_Θ(t) = ∪_{θ ∈ Θ} R_θ(t)

of the reachable sets for fixed values.  `reach_union` (and
`KoopmanReach.forward` / `KoopmanReach.backward` when a parameter value is
an `Interval`) returns the union over a finite, adaptively chosen sample
``θ_1, …, θ_N`` of Θ, as a `UnionSet` with level function
``min_i g_i(x)``.

What is claimed
---------------
* The result is the union over the finite sample, so (up to the fit error of
  each member, see `KoopmanReach`) it lies inside the true union: refining
  approaches ``R_Θ(t)`` from inside, never from outside.
* The sample starts with the box's corners and centre and is refined by
  bisection: a cell of the box is split into its 2^k halves (k uncertain
  parameters), adding the midpoints of its edges, faces and its centre,
  whenever one of the values new in the last round moved the union's
  boundary outward by more than ``tol`` times the base set's size (half
  the smallest side of its bounds).  Boundary criterion (default): the
  movement is measured on `n_boundary` boundary states of each new member
  (the base set's boundary pushed forward, at every requested time) as the
  first-order distance ``g_U(x) / |∇g_U(x)|`` (state units) outside the
  union ``U`` of the earlier members.  Support criterion (``directions``
  given): the movement is how far the new member's support ``max cᵀx``
  exceeds the union's, divided by ``|c|``, for each direction c; this is
  what output bounds need, and much cheaper.
* Refinement stops when no cell moves the boundary by more than ``tol``;
  the union is then converged in this sense, and `diagnostics` says so.
  This is a convergence test, not a bound: a set that bulges out between
  two sample values and not at the midpoint (a feature narrower than the
  final cells, e.g. an oscillation phase that wraps around) is missed.
  When the member budget runs out first, `koopreach.AccuracyWarning` is
  issued.

Cost: each member is one Koopman fit.  Sets that sweep through the state
space by more than their own thickness need many: the quarter car's forward
set at t = 0.5 s from the ball of radius 0.3 about (0.5, 0.5, 0, 0) moves by
about its own width in x1 as Ks1 runs over [4000, 7000] N/m, and the union
of 33 evenly spaced members agrees with a dense time-domain truth on 99.4 %
of the states within ±5 % of the set's size of its boundary (17 members:
98.3 %).  The support criterion needs only enough members to resolve how
the supports vary with the parameters (3 for this Ks1 range, about 20 for
Kt in [70000, 200000] N/m, whose wheel-hop phase at 0.5 s wraps around).  A
thread-parallel BLAS oversubscribes the cores when several fits run at
once; set ``OMP_NUM_THREADS=1`` for process pools.
"""

from __future__ import annotations

import itertools
import math
import numbers
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._typing import FloatArray, check_count, check_sign, check_times
from .._warnings import AccuracyWarning
from ..config import defaults
from ..executors import run_tasks
from ..sets.union import UnionSet
from .fitting import set_size
from .parameters import split_params

__all__ = ["build_union", "reach_union"]

Cell = tuple[tuple[float, ...], tuple[float, ...]]


def _member(reach: Any, S: Any, ts: FloatArray, sign: int,
            value: dict[str, float], boundary0: FloatArray | None,
            directions: FloatArray | None) -> tuple[list[Any], list]:
    """Reachable sets for one parameter value, and what measures their novelty.

    The work unit of `reach_union`: `reach` is the `KoopmanReach` itself
    (serial runs, sharing its cache) or an unfitted clone (executors).
    Returns the sets at the times `ts` (s) and, per time, either the images
    of the base-set boundary states `boundary0` that the conjugacy mapped
    (boundary criterion) or the supports ``(value, state)`` in each of the
    `directions` (support criterion).
    """
    query = reach.forward if sign > 0 else reach.backward
    sets = query(S, ts, params=value)
    if directions is not None:
        return sets, [[R.support(c, return_state=True) for c in directions] for R in sets]
    measure = []
    for R in sets:
        X, ok = R.pushforward(boundary0)
        measure.append(X[ok])
    return sets, measure


def _boundary_excess(new: list[list[FloatArray]], reference: list[list[Any]]
                     ) -> FloatArray:
    """Largest outward distance (state units) of each new member's boundary from a union.

    ``new[j][k]`` are the boundary states of the j-th new member at the k-th
    time, ``reference[i][k]`` the i-th member of the union at that time.
    The distance of a state outside the union is ``g / |∇g|`` of the
    smallest member level ``g``; the largest over the states and times is
    returned per new member.
    """
    worst = np.zeros(len(new))
    for k in range(len(new[0])):
        owner = np.concatenate([np.full(len(b[k]), j) for j, b in enumerate(new)])
        X = np.concatenate([b[k] for b in new])
        union = UnionSet([sets[k] for sets in reference])
        g = union.level(X)
        out = g > 0
        if out.any():
            dist = g[out] / np.maximum(np.linalg.norm(union.gradient(X[out]), axis=1), 1e-300)
            np.maximum.at(worst, owner[out], dist)
    return worst


def _support_scores(cells: list[Cell], supports: dict[tuple[float, ...], list],
                    directions: FloatArray) -> list[float]:
    """Support criterion: how much each cell may still add to the union's supports.

    ``supports[u][k][d]`` is the ``(value, state)`` support at parameter
    point u, time k, direction d; values are divided by ``|c_d|`` (distances
    along c_d).  For a cell, the unresolved variation ``e`` is how far the
    value at its centre is from the mean of its corners (the multilinear
    interpolation there), and the possible gain ``max over the cell's points
    + e - (largest value over all points)``.  The cell's score is the
    largest over times and directions of ``min(e, gain)`` (state units): it
    needs refining only when the values are not resolved there *and* could
    exceed the current maximum.
    """
    norms = np.maximum(np.linalg.norm(directions, axis=1), 1e-300)
    V = {u: np.array([[h for h, _ in row] for row in rows]) / norms
         for u, rows in supports.items()}  # (times, directions)
    top = np.max(list(V.values()), axis=0)
    scores = []
    for cell in cells:
        corners = np.array([V[u] for u in _corners(cell)])
        centre = V[_centre(cell)]
        e = np.abs(centre - corners.mean(axis=0))
        gain = np.maximum(corners.max(axis=0), centre) + e - top
        scores.append(float(np.max(np.minimum(e, gain), initial=0.0)))
    return scores


def _corners(cell: Cell) -> list[tuple[float, ...]]:
    """The 2^k corners of a cell ``(lo, hi)`` of the unit parameter box."""
    lo, hi = cell
    return list(itertools.product(*zip(lo, hi, strict=True)))


def _centre(cell: Cell) -> tuple[float, ...]:
    """The centre of a cell."""
    lo, hi = cell
    return tuple((a + b) / 2 for a, b in zip(lo, hi, strict=True))


def _halves(cell: Cell) -> list[Cell]:
    """The 2^k cells of a cell halved along every axis."""
    lo, hi = cell
    mid = _centre(cell)
    pieces = [((a, m), (m, b)) for a, m, b in zip(lo, mid, hi, strict=True)]
    return [(tuple(p[0] for p in choice), tuple(p[1] for p in choice))
            for choice in itertools.product(*pieces)]


def _in_cell(u: tuple[float, ...], cell: Cell) -> bool:
    """Whether the point u lies in the closed cell."""
    lo, hi = cell
    return all(a <= x <= b for x, a, b in zip(u, lo, hi, strict=True))


def _build(reach: Any, S: Any, ts: FloatArray, sign: int, params: Mapping[str, Any],
           tol: float, max_members: int, n_boundary: int, directions: FloatArray | None,
           executor: Any, progress: bool) -> list[UnionSet]:
    """The adaptive union (see the module docstring), one `UnionSet` per time."""
    fixed, intervals = split_params(params)
    if not intervals:
        raise ValueError("params has no Interval value: use KoopmanReach.forward or "
                         "backward for fixed parameter values")
    names = list(intervals)
    k = len(names)
    if max_members < 2**k + 1:
        raise ValueError(f"max_members must be at least the {2**k + 1} corners and centre "
                         f"of the box of {k} interval(s), got {max_members}")
    boundary0 = None if directions is not None else S.sample_boundary(n_boundary,
                                                                      seed=reach.seed)
    size = set_size(S)
    owner = reach if executor is None else reach.clone()
    members: dict[tuple[float, ...], tuple[list[Any], list]] = {}

    def value(u: tuple[float, ...]) -> dict[str, float]:
        """The parameter values at the point u of the unit box."""
        return {**fixed, **{n: intervals[n].at(x) for n, x in zip(names, u, strict=True)}}

    def evaluate(points: list[tuple[float, ...]]) -> None:
        """Fit the members at `points` (one work unit each) and store them."""
        tasks = [(owner, S, ts, sign, value(u), boundary0, directions) for u in points]
        results = run_tasks(_member, tasks, executor, progress,
                            desc=f"union over {', '.join(names)}")
        members.update(zip(points, results, strict=True))

    root: Cell = ((0.0,) * k, (1.0,) * k)
    evaluate(_corners(root) + [_centre(root)])
    new = [_centre(root)]
    pending = [root]
    history: list[float] = []
    converged = True
    while True:
        scores = _cell_scores(pending, new, members, directions)
        history.append(max(scores) / size)
        pending = [half for cell, score in zip(pending, scores, strict=True) if score > tol * size
                   for half in _halves(cell)]
        if not pending:
            break
        new = list(dict.fromkeys(u for cell in pending for u in _corners(cell) + [_centre(cell)]
                                 if u not in members))
        if len(members) + len(new) > max_members:
            converged = False
            warnings.warn(
                f"the union over {names} did not converge within {max_members} parameter "
                f"values: the last refinement moved its boundary by {history[-1]:.2e} of the "
                f"set's size (tol {tol:.1e}); it may be missing states near its boundary.  "
                "Try a narrower interval, max_members=, directions= (support refinement) "
                "or guarantee= for an outer set (see docs/limitations.md)",
                AccuracyWarning, stacklevel=4)
            break
        evaluate(new)
    diagnostics = {"n_members": len(members), "rounds": len(history), "converged": converged,
                   "excess": history[-1], "history": history, "tol": tol,
                   "criterion": "boundary" if directions is None else "support"}
    return _per_time(members, [value(u) for u in members], ts.size, params, diagnostics,
                     directions)


def _cell_scores(pending: list[Cell], new: list[tuple[float, ...]],
                 members: Mapping[tuple[float, ...], tuple[list[Any], list]],
                 directions: FloatArray | None) -> list[float]:
    """How far each pending cell may still move the union (state units)."""
    if directions is not None:
        return _support_scores(pending, {u: m[1] for u, m in members.items()}, directions)
    old = [u for u in members if u not in new]
    gain = _boundary_excess([members[u][1] for u in new], [members[u][0] for u in old])
    excess = dict(zip(new, gain, strict=True))
    return [max(excess[u] for u in new if _in_cell(u, cell)) for cell in pending]


def _per_time(members: Mapping[tuple[float, ...], tuple[list[Any], list]],
              values: list[dict[str, float]], n_times: int, params: Mapping[str, Any],
              diagnostics: dict[str, Any], directions: FloatArray | None) -> list[UnionSet]:
    """One `UnionSet` per time from the members' sets (and supports, if refined on them)."""
    points = list(members)
    unions = []
    for i in range(n_times):
        supports = None if directions is None else {
            tuple(c.tolist()): [members[u][1][i][d] for u in points]
            for d, c in enumerate(directions)}
        unions.append(UnionSet([members[u][0][i] for u in points], values, params, diagnostics,
                               supports=supports))
    return unions


def reach_union(reach: Any, S0: Any, t: float | Sequence[float],
                params: Mapping[str, Any], direction: str = "forward", *,
                tol: float | None = None, directions: ArrayLike | None = None,
                max_members: int | None = None, n_boundary: int | None = None,
                executor: Any = None, progress: bool = True) -> UnionSet | list[UnionSet]:
    """Union of the reachable sets over parameter intervals.

    See the module docstring for the construction and what it claims.
    ``reach.forward(S0, t, params={"Ks1": Interval(4000, 7000)})`` is the
    same with the default options, serially (with a progress bar per round).

    Parameters
    ----------
    reach : KoopmanReach
        The system and fit options.  Serially its fits are cached and reused;
        with an executor the fits are made in the workers (by copies of
        `reach`, see `KoopmanReach.clone`) and not cached here.
    S0 : Set
        The initial (forward) or target (backward) set.
    t : float or array_like
        Time(s), s >= 0; one union per time, over one sample of parameter
        values refined for all times at once.
    params : dict
        Parameter values by name: at least one `Interval` (several form a
        box), the others fixed numbers, in the parameters' units.
    direction : {'forward', 'backward'}
        Forward or backward reachable sets.
    tol : float
        Convergence tolerance: the outward movement of the boundary (or of
        the supports), relative to the size of `S0` (half the smallest side
        of its bounds), below which a cell of the parameter box is not
        refined (default 0.01).
    directions : array_like, shape (m, n), optional
        Refine on the supports ``max cᵀx`` in these directions instead of the
        whole boundary (support criterion): enough for output bounds
        (`koopreach.check_bounds`), and usually far fewer parameter values.
        The supports are kept, so `koopreach.support` on the result is free.
    max_members : int
        Largest number of parameter values (default 128).
    n_boundary : int
        Boundary states per member measuring the movement (default 600).
    executor : concurrent.futures.Executor, optional
        Runs the fits of each refinement round in parallel (see
        `koopreach.executors.run_tasks`); None (default) runs them serially.
        The results are the same either way (up to rounding, see
        `koopreach.executors`), unless `reach` already caches a fit of `S0`
        over a longer horizon, which a serial run reuses.
    progress : bool
        Show a progress bar per refinement round (default True).

    Returns
    -------
    UnionSet, or a list of them when t is an array.

    Raises
    ------
    TypeError
        If `reach` is not a `KoopmanReach` or `params` not a mapping.
    ValueError
        If `params` has no `Interval`, an unknown parameter name (raised by
        the fit), or an option is out of range.
    """
    if not (callable(getattr(reach, "forward", None)) and callable(getattr(reach, "clone", None))):
        raise TypeError(f"reach must be a koopreach.KoopmanReach, got {type(reach).__name__}")
    tol = defaults["union.tol"] if tol is None else tol
    max_members = defaults["union.max_members"] if max_members is None else max_members
    n_boundary = defaults["union.n_boundary"] if n_boundary is None else n_boundary
    if not isinstance(params, Mapping):
        raise TypeError(f"params must be a dict of parameter values, got "
                        f"{type(params).__name__}")
    if isinstance(tol, bool) or not (isinstance(tol, numbers.Real) and tol > 0
                                     and math.isfinite(tol)):
        raise ValueError(f"tol must be a positive number, got {tol!r}")
    check_count(max_members, "max_members", 2)
    check_count(n_boundary, "n_boundary", 16)
    if directions is not None:
        directions = np.array(directions, dtype=float, ndmin=2)
        if directions.ndim != 2 or directions.shape[1] != S0.ndim or directions.shape[0] == 0 \
                or not np.all(np.isfinite(directions)):
            raise ValueError(f"directions must be a finite (m, {S0.ndim}) array, got "
                             f"shape {directions.shape}")
    sets = _build(reach, S0, check_times(t), check_sign(direction), reach._merged(params),
                  float(tol), max_members, n_boundary, directions, executor, progress)
    return sets if np.ndim(t) else sets[0]



def build_union(reach: Any, S: Any, ts: FloatArray, sign: int,
                params: Mapping[str, Any]) -> list[UnionSet]:
    """`KoopmanReach` queries with `Interval` parameter values: the default `reach_union`.

    Parameters
    ----------
    reach : KoopmanReach
        The querying object.
    S : Set
        Initial (``sign = 1``) or target (``sign = -1``) set.
    ts : ndarray, shape (T,)
        Times (s), validated.
    sign : int
        +1 forward, -1 backward.
    params : dict
        The query's parameter values merged over the constructor's, some of
        them intervals.

    Returns
    -------
    list of UnionSet
        One per time.
    """
    return _build(reach, S, ts, sign, params, defaults["union.tol"],
                  defaults["union.max_members"], defaults["union.n_boundary"], None, None, True)
