r"""Reachable sets over uncertain parameters: unions over a parameter box.

With parameters θ known only to lie in a box Θ (one `koopreach.Interval`
per uncertain parameter), the reachable set at time t is the union

    R_Θ(t) = ∪_{θ ∈ Θ} R_θ(t) = {x : min_θ g(s^θ_{∓t}(x)) <= 0}.

`reach_union` (and `KoopmanReach.forward` / `KoopmanReach.backward` when a
parameter value is an `Interval`) builds one of two approximations.

Interpolated union (default): a `ParametricUnion`
----------------------------------------------------
Reachable sets are fitted at the nodes of a regular grid of Θ (5 nodes per
interval at first: 5^k members for a box of k intervals), and the flow maps
back to the base set, smooth in θ, are interpolated between them (local
cubic Lagrange, see `koopreach.estimator.parametric`); the level ``min_θ`` is minimized over the
whole box, so parameter values between the nodes count.  An axis's nodes
are doubled (2m - 1 nodes from m) until the leave-one-out error of the
interpolation along it, the distance between a node's base-set boundary
states and their pre-images interpolated from the other nodes, is at most
``tol`` times the base set's size (half the smallest side of its bounds).

* What is claimed: the misclassified states are those whose membership is
  decided within the fit error of one member plus the interpolation error;
  the error has either sign, so the union is neither inner nor outer
  (measured: on the quarter car over ``Ks1 ∈ [4000, 7000]`` N/m, forward
  0.5 s, 5 members give 99.9 % agreement with a 241-value dense union near
  the boundary, false negatives no more frequent than false positives).  Ask
  for ``guarantee=`` for an outer set.
* When the budget of members runs out first, `koopreach.AccuracyWarning` is
  issued, and the union's level warns where it rests on a pre-image outside
  a member's fitted region.
* Not claimed: a set that changes faster in θ than the grid resolves, e.g.
  an oscillation whose phase wraps around within a cell, is interpolated
  wrongly where the leave-one-out test does not see it.

Support criterion (``directions`` given): a `UnionSet`
------------------------------------------------------
The members are chosen by bisection of the box where a support ``max cᵀx``
in one of the `directions` is not yet resolved (see `_support_scores`).
What output bounds need, and cheap: 3 members for the Ks1 range above,
about 20 for Kt in [70000, 200000] N/m, whose wheel-hop phase at 0.5 s
wraps around.  Its membership is the members' alone, so it lies inside the
true union.

Cost: each member is one Koopman fit.  A thread-parallel BLAS
oversubscribes the cores when several fits run at once; set
``OMP_NUM_THREADS=1`` for process pools.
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
from ..koopman.flow import IntegrationError
from ..sets.union import UnionSet
from .fitting import set_size
from .parameters import split_params
from .parametric import ParametricUnion, lagrange_weights

__all__ = ["build_union", "reach_union"]

Cell = tuple[tuple[float, ...], tuple[float, ...]]


def _value_at(fixed: Mapping[str, float], intervals: Mapping[str, Any],
              u: Sequence[float]) -> dict[str, float]:
    """The parameter values at the point u of the unit box over the `intervals`."""
    return {**fixed, **{n: iv.at(x) for (n, iv), x in zip(intervals.items(), u, strict=True)}}


def _member(reach: Any, S: Any, ts: FloatArray, sign: int, value: dict[str, float],
            directions: FloatArray | None) -> tuple[list[Any], list]:
    """Reachable sets for one parameter value, and their supports when refining on them.

    The work unit of `reach_union`: `reach` is the `KoopmanReach` itself
    (serial runs, sharing its cache) or an unfitted clone (executors).
    Returns the sets at the times `ts` (s) and, per time, the supports
    ``(value, state)`` in each of the `directions` (support criterion; an
    empty list otherwise).
    """
    query = reach.forward if sign > 0 else reach.backward
    try:
        sets = query(S, ts, params=value)
    except IntegrationError as err:  # say which member of the union failed
        raise IntegrationError(f"the union's member at {value}: {err}", err.t,
                               err.trajectories) from err
    if directions is None:
        return sets, []
    return sets, [[R.support(c, return_state=True) for c in directions] for R in sets]


def _loo_error(sets: Mapping[tuple[float, ...], list[Any]], grid: Sequence[int], axis: int,
               boundary0: FloatArray) -> float:
    """Largest leave-one-out error of the pre-images' interpolation along one axis.

    For every node interior to `axis`, the base-set boundary states
    `boundary0` are carried to each time by that node's member, pulled back
    by the others on its line along `axis`, and interpolated (local cubic
    Lagrange, `lagrange_weights`) at the node's parameter value without it.
    The error is the distance from the states they started from, in the base
    set's coordinates; the largest over nodes, states and times is returned.
    Leaving a node out doubles the spacing there, so this overstates the
    error of the full grid (about 16-fold for a cubic).
    """
    nodes = [np.arange(g) / (g - 1) for g in grid]

    def key(p: tuple[int, ...]) -> tuple[float, ...]:
        return tuple(float(nodes[a][p[a]]) for a in range(len(grid)))

    worst = 0.0
    for point in itertools.product(*(range(g) for g in grid)):
        i = point[axis]
        if i in (0, grid[axis] - 1):
            continue
        others = [j for j in range(grid[axis]) if j != i]
        idx, W = lagrange_weights(np.array([nodes[axis][i]]), nodes[axis][others])
        line = [key(point[:axis] + (others[j],) + point[axis + 1:]) for j in idx[0]]
        for k, R in enumerate(sets[key(point)]):
            Y, ok = R.pushforward(boundary0)
            Y, B = Y[ok], boundary0[ok]
            if not len(Y):
                return np.inf
            with np.errstate(over="ignore", invalid="ignore"):  # far pre-images: inf
                Q = sum(w * sets[u][k].pullback(Y)[0] for w, u in zip(W[0], line, strict=True))
                err = np.linalg.norm(Q - B, axis=1)
            worst = max(worst, float(np.max(np.where(np.isfinite(err), err, np.inf))))
    return worst


def _build_grid(reach: Any, S: Any, ts: FloatArray, sign: int, params: Mapping[str, Any],
                tol: float, max_members: int, n_boundary: int, executor: Any,
                progress: bool) -> list[ParametricUnion]:
    """The interpolated union (see the module docstring), one `ParametricUnion` per time."""
    fixed, intervals = split_params(params)
    names = list(intervals)
    k = len(names)
    grid = [5] * k
    if max_members < int(np.prod(grid)):
        raise ValueError(f"max_members must be at least the {int(np.prod(grid))} nodes of "
                         f"the first grid over {k} interval(s), got {max_members}")
    boundary0 = S.sample_boundary(n_boundary, seed=reach.seed)
    size = set_size(S)
    owner = reach if executor is None else reach.clone()
    sets: dict[tuple[float, ...], list[Any]] = {}

    def points(grid: Sequence[int]) -> list[tuple[float, ...]]:
        """The grid's nodes in the unit box, C order (dyadic, so exact as keys)."""
        return [tuple(float(j / (g - 1)) for j, g in zip(p, grid, strict=True))
                for p in itertools.product(*(range(g) for g in grid))]

    def evaluate(new: list[tuple[float, ...]]) -> None:
        """Fit the members at the `new` points (one work unit each) and store them."""
        tasks = [(owner, S, ts, sign, _value_at(fixed, intervals, u), None) for u in new]
        results = run_tasks(_member, tasks, executor, progress,
                            desc=f"union over {', '.join(names)}")
        sets.update((u, r[0]) for u, r in zip(new, results, strict=True))

    evaluate(points(grid))
    open_axes = set(range(k))
    history: list[float] = []
    converged = True
    while open_axes:
        errors = {a: _loo_error(sets, grid, a, boundary0) / size for a in sorted(open_axes)}
        history.append(max(errors.values()))
        open_axes = {a for a, e in errors.items() if e > tol}
        if not open_axes:
            break
        finer = [2 * g - 1 if a in open_axes else g for a, g in enumerate(grid)]
        if int(np.prod(finer)) > max_members:
            converged = False
            warnings.warn(
                f"the union over {names} did not converge within {max_members} parameter "
                f"values (its next refinement needs {int(np.prod(finer))}): interpolating "
                f"between {int(np.prod(grid))} of them errs by "
                f"{history[-1]:.2e} of the base set's size (tol {tol:.1e}), so it may miss "
                "or add states near its boundary.  Try a narrower interval, max_members=, "
                "or guarantee= for an outer set (see docs/limitations.md)",
                AccuracyWarning, stacklevel=4)
            break
        grid = finer
        evaluate([u for u in points(grid) if u not in sets])
    nodes = points(grid)
    diagnostics = {"n_members": len(nodes), "grid": tuple(grid), "rounds": len(history),
                   "converged": converged, "error": history[-1], "history": history,
                   "tol": tol, "criterion": "interpolation"}
    values = [_value_at(fixed, intervals, u) for u in nodes]
    return [ParametricUnion([sets[u][i] for u in nodes], grid, values, params, names,
                            diagnostics) for i in range(ts.size)]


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


def _build_support(reach: Any, S: Any, ts: FloatArray, sign: int,
                   params: Mapping[str, Any], tol: float, max_members: int,
                   directions: FloatArray, executor: Any, progress: bool) -> list[UnionSet]:
    """The union refined on supports (see the module docstring), one `UnionSet` per time."""
    fixed, intervals = split_params(params)
    names = list(intervals)
    k = len(names)
    if max_members < 2**k + 1:
        raise ValueError(f"max_members must be at least the {2**k + 1} corners and centre "
                         f"of the box of {k} interval(s), got {max_members}")
    size = set_size(S)
    owner = reach if executor is None else reach.clone()
    members: dict[tuple[float, ...], tuple[list[Any], list]] = {}

    def evaluate(points: list[tuple[float, ...]]) -> None:
        """Fit the members at `points` (one work unit each) and store them."""
        tasks = [(owner, S, ts, sign, _value_at(fixed, intervals, u), directions) for u in points]
        results = run_tasks(_member, tasks, executor, progress,
                            desc=f"union over {', '.join(names)}")
        members.update(zip(points, results, strict=True))

    root: Cell = ((0.0,) * k, (1.0,) * k)
    evaluate(_corners(root) + [_centre(root)])
    pending = [root]
    history: list[float] = []
    converged = True
    while True:
        scores = _support_scores(pending, {u: m[1] for u, m in members.items()}, directions)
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
                f"values (its next refinement needs {len(members) + len(new)}): the last "
                f"refinement moved its supports by {history[-1]:.2e} of the "
                f"set's size (tol {tol:.1e}); its bounds may be too low.  Try a narrower "
                "interval, max_members=, or guarantee= (see docs/limitations.md)",
                AccuracyWarning, stacklevel=4)
            break
        evaluate(new)
    diagnostics = {"n_members": len(members), "rounds": len(history), "converged": converged,
                   "excess": history[-1], "history": history, "tol": tol,
                   "criterion": "support"}
    points = list(members)
    values = [_value_at(fixed, intervals, u) for u in points]
    return [UnionSet([members[u][0][i] for u in points], values, params, diagnostics,
                     supports={tuple(c.tolist()): [members[u][1][i][d] for u in points]
                               for d, c in enumerate(directions)})
            for i in range(ts.size)]


def _build(reach: Any, S: Any, ts: FloatArray, sign: int, params: Mapping[str, Any],
           tol: float | None, max_members: int, n_boundary: int,
           directions: FloatArray | None, executor: Any, progress: bool) -> list[UnionSet]:
    """Either union: interpolated (no `directions`) or refined on supports."""
    if not split_params(params)[1]:
        raise ValueError("params has no Interval value: use KoopmanReach.forward or "
                         "backward for fixed parameter values")
    if directions is None:
        return _build_grid(reach, S, ts, sign, params,
                           defaults["union.tol"] if tol is None else tol, max_members,
                           n_boundary, executor, progress)
    return _build_support(reach, S, ts, sign, params,
                          defaults["union.support_tol"] if tol is None else tol, max_members,
                          directions, executor, progress)


def reach_union(reach: Any, S0: Any, t: float | Sequence[float],
                params: Mapping[str, Any], direction: str = "forward", *,
                tol: float | None = None, directions: ArrayLike | None = None,
                max_members: int | None = None, n_boundary: int | None = None,
                executor: Any = None, progress: bool = True) -> UnionSet | list[UnionSet]:
    """Union of the reachable sets over parameter intervals.

    See the module docstring for the constructions and what they claim.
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
        Time(s), s >= 0; one union per time, over one set of parameter
        values refined for all times at once.
    params : dict
        Parameter values by name: at least one `Interval` (several form a
        box), the others fixed numbers, in the parameters' units.
    direction : {'forward', 'backward'}
        Forward or backward reachable sets.
    tol : float
        Convergence tolerance, relative to the size of `S0` (half the
        smallest side of its bounds).  Interpolated union: the largest
        leave-one-out error of the interpolated pre-images (default
        ``union.tol``, 1e-3).  Support criterion: how far a cell of the box
        may still raise a support (default ``union.support_tol``, 0.01).
    directions : array_like, shape (m, n), optional
        Refine on the supports ``max cᵀx`` in these directions instead
        (support criterion): enough for output bounds
        (`koopreach.check_bounds`), and usually fewer parameter values.  The
        result is then a plain `UnionSet` of the members, which keeps the
        supports, so `koopreach.support` on it is free; its membership is
        the members' and misses states between them.
    max_members : int
        Largest number of parameter values (default 128).
    n_boundary : int
        Base-set boundary states measuring the interpolation error
        (default 600).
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
    ParametricUnion or UnionSet (with `directions`), or a list of them when
    t is an array.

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
    max_members = defaults["union.max_members"] if max_members is None else max_members
    n_boundary = defaults["union.n_boundary"] if n_boundary is None else n_boundary
    if not isinstance(params, Mapping):
        raise TypeError(f"params must be a dict of parameter values, got "
                        f"{type(params).__name__}")
    if tol is not None and (isinstance(tol, bool) or not (
            isinstance(tol, numbers.Real) and tol > 0 and math.isfinite(tol))):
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
                  None if tol is None else float(tol), max_members, n_boundary, directions,
                  executor, progress)
    return sets if np.ndim(t) else sets[0]


def build_union(reach: Any, S: Any, ts: FloatArray, sign: int,
                params: Mapping[str, Any], progress: bool = True) -> list[UnionSet]:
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
    progress : bool
        Show a progress bar per refinement round.

    Returns
    -------
    list of ParametricUnion
        One per time.
    """
    return _build(reach, S, ts, sign, params, None, defaults["union.max_members"],
                  defaults["union.n_boundary"], None, None, progress)
