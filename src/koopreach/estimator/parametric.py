r"""`ParametricUnion`: the union over a parameter box, interpolated between fitted values.

For parameters θ in a box Θ, mapped onto the unit box ``u ∈ [0, 1]^k``, the
reachable set at time t is ``R_Θ(t) = {x : min_θ g(s^θ_{∓t}(x)) <= 0}``
(g the base set's level, ``s^θ_{∓t}`` the flow map back to the base set's
time).  The pre-image ``s^θ_{∓t}(x)`` is smooth in θ, so it is
interpolated from reachable sets fitted on a regular grid of nodes θ_j:

    P(x, u) = Σ_j w_j(u) s^{θ_j}_{∓t}(x),

with ``w_j`` the tensor product of local cubic Lagrange weights (the four
nodes nearest to u along each axis; fewer when an axis has fewer nodes).
The level of the union is

    g_Θ(x) = min_{u ∈ [0, 1]^k} g(P(x, u)),

minimized on a grid of ``u`` (`SUBDIVISIONS` points per cell and axis)
and then by `SEARCH_STEPS` rounds of parabolic steps along each axis.  A
union of the members alone (`koopreach.UnionSet`) misses every state that
is reachable only for parameter values between the nodes, so it errs
inward; the interpolated union errs by the interpolation error, of either
sign.  `koopreach.reach_union` chooses the grid: it doubles the nodes along
an axis until the leave-one-out error of the interpolation there is below a
tolerance.
"""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._typing import FloatArray, SeedLike, as_rng, check_count
from .._warnings import AccuracyWarning
from ..config import defaults
from ..sets.base import Set
from ..sets.shift import LevelShift
from ..sets.support import Output, as_output
from ..sets.union import UnionSet

__all__ = ["ParametricUnion", "lagrange_weights"]

#: Grid points per cell and axis of the search over u, by the number of
#: intervals (the nodes alone for larger boxes, whose grids have many cells).
SUBDIVISIONS = {1: 8, 2: 2}
#: Rounds of the local search after the grid search: per axis, the two
#: neighbours at distance h and the vertex of the parabola through the three
#: values; h starts at the grid's spacing and shrinks by `SHRINK` per round.
SEARCH_STEPS = 8
SHRINK = 4.0
#: Stencils (order, shift), in order of preference: the centred cubic, then,
#: where it rests on a pre-image outside a member's fitted region, shifted
#: cubics, quadratics and the cell's corners; each holds the point's cell.
STENCILS = ((4, 0), (4, 1), (4, -1), (3, 0), (3, 1), (2, 0))
#: Local search: rows whose best grid level is below ``-REFINE_LEVEL`` are
#: well inside and not refined; cells within `REFINE_LEVEL` of a row's best
#: grid level, and at most `CLOSE_LEVEL`, are searched (besides those its
#: pre-images may pass through, `ParametricUnion._may_enter`).
REFINE_LEVEL = 0.25
CLOSE_LEVEL = 1.0
#: Newton steps of `ParametricUnion.sample_boundary`'s projection: where two
#: minimizing parameter values trade places the level has a kink and Newton
#: cycles; such rows are dropped (most converge in 4-6 steps).
NEWTON_STEPS = 12
#: Rows mapped at once (bounds the (members, rows, n) pre-image array).
CHUNK_ROWS = 16384
#: Start of the query warning of a union whose grid did not converge (a
#: `warnings.filterwarnings` message pattern: `CalibratedSet` silences it).
UNCONVERGED_QUERY = "query states at or near the .* union .* did not converge"


def lagrange_weights(u: FloatArray, nodes: FloatArray, order: int = 4, shift: int = 0
                     ) -> tuple[np.ndarray, FloatArray]:
    """Local Lagrange interpolation weights at points u over sorted 1-D nodes.

    Parameters
    ----------
    u : ndarray, shape (N,)
        Points inside ``[nodes[0], nodes[-1]]``.
    nodes : ndarray, shape (m,)
        Increasing node coordinates.
    order : int
        Stencil size: the `order` consecutive nodes nearest to each point
        (all of them when there are fewer), i.e. polynomials of degree
        ``order - 1``.
    shift : int
        Move the stencil by this many nodes (kept inside the nodes).  The
        centred stencil starts ``(order - 1) // 2`` nodes below the point's
        cell; it still holds the cell for shifts from ``-(order // 2 - 1)``
        (order >= 2) to ``(order - 1) // 2``.

    Returns
    -------
    idx : ndarray of int, shape (N, p)
        The stencil's node indices, ``p = min(order, m)``.
    weights : ndarray, shape (N, p)
        ``Σ_j weights[:, j] f(nodes[idx[:, j]])`` interpolates f at u; the
        weights sum to one and are exact for polynomials of degree < p.
    """
    m = nodes.size
    p = min(order, m)
    cell = np.clip(np.searchsorted(nodes, u, side="right") - 1, 0, m - 2) if m > 1 \
        else np.zeros(u.shape, int)
    lo = np.clip(cell - (p - 1) // 2 + shift, 0, m - p)
    idx = lo[:, None] + np.arange(p)
    xs = nodes[idx]
    W = np.ones(idx.shape)
    for a in range(p):
        for b in range(p):
            if a != b:
                W[:, a] *= (u - xs[:, b]) / (xs[:, a] - xs[:, b])
    return idx, W


class ParametricUnion(UnionSet):
    """The union of reachable sets over a parameter box, interpolated between fitted values.

    Built by `KoopmanReach.forward` / `backward` with `Interval` parameter
    values (see the module docstring for the construction and
    `docs/method.md` for what it claims).  Its `members` are the reachable
    sets fitted at the nodes of a regular grid of the box; membership
    interpolates their flow maps between the nodes, so parameter values
    between them count.  Membership always uses the members' fitted flow
    maps (their conjugacy, as ``method="flow"``), whatever their `method`;
    `bounds` is the box around the members' own, which holds the sets
    between the nodes when those move less than its padding between two
    nodes.

    Parameters
    ----------
    members : sequence of ReachableSet
        The sets at the grid nodes in C order (last axis fastest), one
        direction and time.
    grid : sequence of int
        Nodes per parameter axis, each >= 2; their product is the number of
        members.  Nodes are evenly spaced over each interval, ends included.
    values : sequence of dict
        Each member's parameter values (by name, in the parameters' units).
    params : dict
        The parameters the union is over: the intervals and fixed values.
    names : sequence of str
        The interval parameters, in the order of the grid's axes.
    diagnostics : dict, optional
        How the grid was chosen (see `build_grid_union`).

    Attributes
    ----------
    grid : tuple of int
    names : tuple of str
    """

    def __init__(self, members: Sequence[Any], grid: Sequence[int],
                 values: Sequence[Mapping[str, float]], params: Mapping[str, Any],
                 names: Sequence[str], diagnostics: Mapping[str, Any] | None = None) -> None:
        super().__init__(members, values, params, diagnostics)
        self.grid = tuple(int(g) for g in grid)
        self.names = tuple(names)
        if len(self.grid) != len(self.names) or min(self.grid, default=0) < 2 \
                or int(np.prod(self.grid)) != len(self.members):
            raise ValueError(f"grid {self.grid} over {self.names} does not match "
                             f"{len(self.members)} members")
        if self.t is None or self.direction is None:
            raise ValueError("members must be reachable sets of one direction and time")
        self._nodes = tuple(np.linspace(0.0, 1.0, g) for g in self.grid)
        self._point_weights: dict[tuple[float, ...], tuple[np.ndarray, FloatArray]] = {}

    def __repr__(self) -> str:
        return (f"ParametricUnion({self.direction}, t={self.t:g}, grid={self.grid}, "
                f"params={self.params!r})")

    # -- interpolation -------------------------------------------------------------------
    def _plan(self, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Which stencil each row uses in each cell, and whether it is trusted.

        A stencil's nodes depend on the cell alone, so this is settled once
        per batch of rows: in each cell (flat index, C order), the first of
        `STENCILS` whose members' pre-images of the row (``ok``, shape
        (members, N)) are all inside their fitted regions; the cell's corners
        (the last) when none is, untrusted.  Returns ``(choice, trusted)``,
        shapes (cells, N).
        """
        axes = [np.arange(g - 1) for g in self.grid]
        centres = np.array([[(c + 0.5) / (g - 1) for c, g in zip(cell, self.grid, strict=True)]
                            for cell in itertools.product(*axes)])
        N = ok.shape[1]
        choice = np.full((len(centres), N), len(STENCILS) - 1, np.int8)
        trusted = np.zeros((len(centres), N), bool)
        for q in reversed(range(len(STENCILS))):
            idx, _ = self._tensor(centres, *STENCILS[q])
            good = np.stack([np.all(ok[nodes], axis=0) for nodes in idx])
            choice[good] = q
            trusted |= good
        return choice, trusted

    def _stencil(self, U: FloatArray, plan: tuple[np.ndarray, np.ndarray] | None = None
                 ) -> tuple[np.ndarray, FloatArray, np.ndarray]:
        """Member indices (N, q), weights (N, q) and trust (N,) interpolating at unit points U.

        The centred tensor cubic stencil, or, with a `plan` (`_plan`), the
        stencil it chose for each row in the cell of its point.
        """
        if plan is None:
            idx, W = self._tensor(U, *STENCILS[0])
            return idx, W, np.ones(U.shape[0], bool)
        cell = self._cell_index(U)
        rows = np.arange(U.shape[0])
        choice, trusted = plan[0][cell, rows], plan[1][cell, rows]
        width = 4 ** len(self.grid)
        idx, W = np.zeros((U.shape[0], width), int), np.zeros((U.shape[0], width))
        for q in np.unique(choice):
            sel = np.flatnonzero(choice == q)
            i, w = self._tensor(U[sel], *STENCILS[q])
            idx[sel, :i.shape[1]], W[sel, :w.shape[1]] = i, w
        return idx, W, trusted

    def _cell_index(self, U: FloatArray) -> np.ndarray:
        """Flat (C order) index of the cell holding each unit point U (N, k); the upper
        cell on a face, the last one at u = 1."""
        cells = np.array(self.grid) - 1
        multi = np.clip((U * cells).astype(int), 0, cells - 1)
        return np.ravel_multi_index(tuple(multi.T), tuple(cells))

    def _tensor(self, U: FloatArray, order: int, shift: int) -> tuple[np.ndarray, FloatArray]:
        """Tensor product of the axes' Lagrange stencils of `order` nodes, shifted alike."""
        idx = np.zeros((U.shape[0], 1), int)
        W = np.ones((U.shape[0], 1))
        for axis, nodes in enumerate(self._nodes):
            i, w = lagrange_weights(U[:, axis], nodes, order, shift)
            idx = (idx[:, :, None] * nodes.size + i[:, None, :]).reshape(U.shape[0], -1)
            W = (W[:, :, None] * w[:, None, :]).reshape(U.shape[0], -1)
        return idx, W

    def _at(self, P: FloatArray, U: FloatArray,
            plan: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[FloatArray, np.ndarray]:
        """Interpolated rows ``Σ w_j P[j]`` (N, n) at unit points U, and their trust."""
        idx, W, trusted = self._stencil(U, plan)
        rows = np.arange(P.shape[1])[:, None]
        # Padding and exact zeros carry no weight, even against a NaN pre-image.
        terms = np.where((W != 0)[:, :, None], P[idx, rows], 0.0)
        return np.einsum("nq,nqd->nd", W, terms), trusted

    def pullback(self, X: ArrayLike) -> tuple[FloatArray, np.ndarray]:
        """Every member's pre-images of X: ``(P, ok)``, shapes (M, N, n) and (M, N).

        Every row's chain is checked for folds, not only those of pre-images
        in the base set: two folded pre-images outside it can interpolate to
        one inside (seen on a Duffing union over k at 3 s: 26 of 3000 states
        of its bounds, up to 3.5 radii out, answered inside).  Only the
        pre-images of ok rows are used, so rows outside a member's fitted
        region are not solved (NaN; `ReachableSet.pullback`'s ``trusted_only``).
        """
        X = self._check_points(X)
        pairs = [m.pullback(X, trusted_only=True) for m in self.members]
        return np.stack([p for p, _ in pairs]), np.stack([ok for _, ok in pairs])

    def _base_level(self, Y: FloatArray) -> FloatArray:
        """The base set's level, +inf where the interpolated pre-image is not finite.

        Far states' pre-images can be huge: their level overflows to inf,
        outside, without a warning.
        """
        finite = np.all(np.isfinite(Y), axis=1)
        g = np.full(Y.shape[0], np.inf)
        with np.errstate(over="ignore", invalid="ignore"):
            g[finite] = self.base_set.level(Y[finite])
        return g

    def _minimize(self, P: FloatArray, plan: tuple[np.ndarray, np.ndarray],
                  sign_only: bool = False) -> tuple[FloatArray, FloatArray]:
        """``min_u g(P(x, u))`` per row of the pre-images P, and the minimizing u (N, k).

        A grid search (`_search_grid`) keeps each cell's best point; then,
        for rows whose best is above ``-REFINE_LEVEL`` (those below are well
        inside), a local search runs in every cell that may hold the minimum:
        its best grid level is within `REFINE_LEVEL` of the row's best (and at
        most `CLOSE_LEVEL`), or the box around its corners' pre-images,
        widened by half its extent on each side (room for the cubic between
        them), meets the base set's bounds.  In other cells the level stays
        far above the minimum.  With `sign_only` (membership), rows already
        inside are not refined: the search only lowers their level.

        Only the cells the `plan` trusts for a row count: in a cell whose
        every stencil has a member's pre-image of the row outside that
        member's fitted region, the interpolated pre-image is extrapolation
        (it answered states far outside "inside").  The data cover each
        member's tube, so the row is outside the members there; a row
        without a trusted cell has level +inf, outside, as a reachable set's
        state whose pull-back leaves the fitted region is.
        """
        N, k = P.shape[1], len(self.grid)
        trusted = plan[1]
        cells = list(itertools.product(*(range(g - 1) for g in self.grid)))
        cell_best, cell_u = np.full((len(cells), N), np.inf), np.zeros((len(cells), N, k))
        finite = np.all(np.isfinite(P), axis=2)  # (members, N)
        P0 = np.where(finite[:, :, None], P, 0.0)
        for point in itertools.product(*self._search_grid()):
            g = self._base_level(self._at_point(P0, finite, plan, np.array(point)))
            for c in self._cells_of(np.array(point)):
                better = trusted[c] & (g < cell_best[c])
                cell_best[c, better], cell_u[c, better] = g[better], point
        best = cell_best.min(axis=0)
        # Rows already well inside need no better level; for the others, the
        # trusted cells near their best and those the pre-images may pass through.
        close = cell_best <= np.minimum(best + REFINE_LEVEL, CLOSE_LEVEL)
        inside = 0.0 if sign_only else -REFINE_LEVEL
        near = (close | self._may_enter(P, cells)) & (best > inside) & trusted
        pair_cell, pair_row = np.nonzero(near)
        U = cell_u[cell_best.argmin(axis=0), np.arange(N)]
        if not pair_row.size:
            return best, U
        lo = np.array(cells, float)[pair_cell] / (np.array(self.grid) - 1)
        hi = lo + 1.0 / (np.array(self.grid) - 1)
        g0, u0 = self._local_search(P[:, pair_row], (plan[0][:, pair_row], plan[1][:, pair_row]),
                                    cell_best[pair_cell, pair_row], cell_u[pair_cell, pair_row],
                                    lo, hi)
        order = np.lexsort((g0, pair_row))
        first = order[np.r_[True, pair_row[order][1:] != pair_row[order][:-1]]]
        rows = pair_row[first]
        better = g0[first] < best[rows]
        best[rows[better]], U[rows[better]] = g0[first][better], u0[first][better]
        return best, U

    def _cells_of(self, point: FloatArray) -> list[int]:
        """Flat indices of the cells holding a unit point (several on their faces)."""
        per_axis = []
        for u, g in zip(point, self.grid, strict=True):
            m = g - 1
            below, above = int(np.ceil(u * m)) - 1, int(np.floor(u * m))
            per_axis.append(sorted({c for c in (below, above) if 0 <= c < m}))
        cells = tuple(g - 1 for g in self.grid)
        return [int(np.ravel_multi_index(cell, cells)) for cell in itertools.product(*per_axis)]

    def _may_enter(self, P: FloatArray, cells: list[tuple[int, ...]]) -> np.ndarray:
        """Cells (cells, N) whose widened corner box of pre-images meets the base set's bounds."""
        lo_b, hi_b = self.base_set.bounds()
        out = np.zeros((len(cells), P.shape[1]), bool)
        for c, cell in enumerate(cells):
            corners = [int(np.ravel_multi_index(np.add(cell, d), self.grid))
                       for d in itertools.product((0, 1), repeat=len(cell))]
            Q = P[corners]
            lo, hi = Q.min(axis=0), Q.max(axis=0)
            pad = 0.5 * (hi - lo)
            with np.errstate(invalid="ignore"):
                out[c] = np.all((lo - pad <= hi_b) & (hi + pad >= lo_b), axis=1)
        return out

    def _local_search(self, P: FloatArray, plan: tuple[np.ndarray, np.ndarray], g0: FloatArray,
                      u0: FloatArray, lo: FloatArray, hi: FloatArray
                      ) -> tuple[FloatArray, FloatArray]:
        """`SEARCH_STEPS` rounds of parabolic steps along each axis, inside the boxes [lo, hi]."""
        g0, u0 = g0.copy(), u0.copy()
        h = np.array([1.0 / (len(a) - 1) for a in self._search_grid()])
        for _ in range(SEARCH_STEPS):
            for axis in range(u0.shape[1]):
                trial = []
                for offset in (-h[axis], h[axis]):
                    u = u0.copy()
                    u[:, axis] = np.clip(u[:, axis] + offset, lo[:, axis], hi[:, axis])
                    trial.append((self._base_level(self._at(P, u, plan)[0]), u))
                (gm, _), (gp, _) = trial
                # Vertex of the parabola through the three values (a Newton step
                # on the level along the axis), kept within the bracket.
                with np.errstate(divide="ignore", invalid="ignore"):
                    step = 0.5 * h[axis] * (gm - gp) / (gm - 2.0 * g0 + gp)
                step = np.clip(np.nan_to_num(step, nan=0.0, posinf=0.0, neginf=0.0),
                               -h[axis], h[axis])
                u = u0.copy()
                u[:, axis] = np.clip(u[:, axis] + step, lo[:, axis], hi[:, axis])
                trial.append((self._base_level(self._at(P, u, plan)[0]), u))
                for g, u in trial:
                    better = g < g0
                    g0[better], u0[better] = g[better], u[better]
            h /= SHRINK
        return g0, u0

    def _search_grid(self) -> list[FloatArray]:
        """The grid search's points along each axis of the unit box (ends and nodes included)."""
        per_cell = SUBDIVISIONS.get(len(self.grid), 1)
        return [np.linspace(0.0, 1.0, per_cell * (g - 1) + 1) for g in self.grid]

    def _at_point(self, P0: FloatArray, finite: NDArray[np.bool_],
                  plan: tuple[np.ndarray, np.ndarray], point: FloatArray) -> FloatArray:
        """`_at` for one unit point shared by every row, NaN where a used pre-image is not finite.

        P0 holds the pre-images with the non-finite ones (``~finite``,
        shape (members, N)) zeroed.  Each row's member weights are its
        plan's stencil's at the point (`_stencil_weights`); exact zeros (at
        nodes) carry no weight, even against NaN.
        """
        used, table = self._stencil_weights(tuple(point))
        Wrow = table[plan[0][self._cell_index(point[None])[0]]]  # (N, used members)
        Y = Wrow[:, 0, None] * P0[used[0]]
        for j in range(1, used.size):
            Y += Wrow[:, j, None] * P0[used[j]]
        Y[np.any((Wrow != 0) & ~finite[used].T, axis=1)] = np.nan
        return Y

    def _stencil_weights(self, point: tuple[float, ...]) -> tuple[np.ndarray, FloatArray]:
        """The members some stencil uses at one unit point, and their weights per stencil.

        Shapes (p,) and (len(STENCILS), p), p the members with a nonzero
        weight in any stencil (at most a few per axis, whatever the grid);
        kept per point.
        """
        if point not in self._point_weights:
            table = np.zeros((len(STENCILS), len(self.members)))
            for q, stencil in enumerate(STENCILS):
                idx, W = self._tensor(np.array([point]), *stencil)
                table[q, idx[0]] = W[0]
            used = np.flatnonzero(np.any(table != 0, axis=0))
            self._point_weights[point] = (used, table[:, used])
        return self._point_weights[point]

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_point_weights": {}}  # a cache: rebuilt on demand

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update({"_point_weights": {}, **state})  # older pickles have none

    def _solve(self, X: FloatArray, sign_only: bool = False
               ) -> tuple[FloatArray, np.ndarray, FloatArray, np.ndarray, np.ndarray]:
        """Level, trust flag and the stencil (members, weights) at the minimizing u of
        every row of X, chunk by chunk (levels at or below 0 only bounded, with
        `sign_only`: `_minimize`)."""
        N, width = X.shape[0], 4 ** len(self.grid)
        g, trusted, held = np.empty(N), np.empty(N, bool), np.empty(N, bool)
        idx, W = np.empty((N, width), int), np.empty((N, width))
        for a in range(0, N, CHUNK_ROWS):
            sl = slice(a, a + CHUNK_ROWS)
            P, ok = self.pullback(X[sl])
            plan = self._plan(ok)
            g[sl], U = self._minimize(P, plan, sign_only)
            idx[sl], W[sl], trusted[sl] = self._stencil(U, plan)
            held[sl] = self._members_floor(P, ok, g[sl], idx[sl], W[sl], trusted[sl])
        return g, trusted, idx, W, held

    def _members_floor(self, P: FloatArray, ok: NDArray[np.bool_], g: FloatArray,
                       idx: NDArray[np.intp], W: FloatArray, trusted: NDArray[np.bool_]
                       ) -> NDArray[np.bool_]:
        """Lower the levels g (N,) to the members' own, where a member's pre-image is trusted.

        A state that a member holds is in the union, but the minimum over the
        parameters misses it where every stencil of the member's cells rests
        on another member's untrusted pre-image (review: a pendulum union
        over k and c that did not converge answered 270 of 2860 states
        outside, up to 0.81 radii deep in the base set, 269 of them held by a
        member).  Such rows take that member alone as their stencil (idx, W),
        in place; those it holds (level <= 0) are trusted, and returned: a
        trusted member's inside answer is not in doubt, whatever the grid.
        """
        M, N, n = P.shape
        own = np.full((M, N), np.inf)
        own[ok] = self._base_level(P[ok])
        j = own.argmin(axis=0)
        rows = np.flatnonzero(own[j, np.arange(N)] < g)
        g[rows] = own[j[rows], rows]
        idx[rows], W[rows] = 0, 0.0
        idx[rows, 0], W[rows, 0] = j[rows], 1.0
        held = np.zeros(N, bool)
        held[rows] = g[rows] <= 0.0
        trusted[held] = True
        return held

    def level(self, X: ArrayLike) -> FloatArray:
        """Evaluate ``min_u g(P(x, u))``, the interpolated union's level; see `Set.level`.

        The minimum runs over the parameter cells whose stencils the
        members' pre-images of the state trust (`_minimize`), and is floored
        by the members' own levels where their pre-images are trusted: +inf
        (outside) for a state with neither.  Warns (`AccuracyWarning`) for
        states at or near the set whose minimizing stencil is untrusted, and,
        when the grid did not converge, for every state answered inside or
        near the set that no trusted member holds.
        """
        return self._level(X)

    def contains(self, X: ArrayLike) -> NDArray[np.bool_]:
        """Test membership, ``level(x) <= 0``; see `Set.contains`.

        Its warnings point at the caller's line, as `level`'s do.  States
        the grid search already finds inside skip the local search, which
        could only lower their level.
        """
        return self._level(X, sign_only=True) <= 0.0

    def _level(self, X: ArrayLike, sign_only: bool = False) -> FloatArray:
        """`level`, warning at the frame of the caller of `level` or `contains`."""
        X = self._check_points(X)
        g, trusted, _, _, held = self._solve(X, sign_only)
        self._check_trust(X, g, trusted, held, stacklevel=4)
        return g

    def gradient(self, X: ArrayLike) -> FloatArray:
        """Gradient at the minimizing parameters: ``∇g(P*)ᵀ Σ_j w_j(u*) ∂s^{θ_j}/∂x``.

        The envelope theorem: u* minimizes the level, so its own variation
        with x does not contribute (at an interior minimum).
        """
        X = self._check_points(X)
        _, _, idx, W, _ = self._solve(X)
        return self._gradient_at(X, idx, W)

    def level_and_gradient(self, X: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Both from one search over the parameters; see `Set.level_and_gradient`."""
        X = self._check_points(X)
        g, trusted, idx, W, held = self._solve(X)
        self._check_trust(X, g, trusted, held, stacklevel=3)
        return g, self._gradient_at(X, idx, W)

    def _check_trust(self, X: FloatArray, g: FloatArray, trusted: NDArray[np.bool_],
                     held: NDArray[np.bool_], stacklevel: int) -> None:
        """Warn for states at or near the set whose level rests on an untrusted pre-image,
        and, where the grid did not converge, for those a trusted member does not hold.

        The second message carries no count: the same text from the same
        line is shown once (`sample_boundary` and plots query the set many
        times).  `stacklevel` counts from the warning to the user's frame.
        """
        bad = self._untrusted_near(X, g, trusted)
        if bad.any():
            warnings.warn(
                f"{int(bad.sum())} of {X.shape[0]} query states at or near the {self.direction} "
                f"union (t={self.t:g}) rest on a pre-image outside a member's fitted region; "
                "their level values are extrapolated.  Narrow the interval or query closer to "
                "the set (see docs/limitations.md)", AccuracyWarning, stacklevel=stacklevel)
        if self.diagnostics.get("converged", True):
            return
        # The leave-one-out error that stopped the grid can understate the
        # interpolation's error between nodes by far (a Duffing union over
        # k ∈ [0.5, 2] at 1 s: "3.86e-3", with samples 1.78 radii out), so
        # every answer near the set is unchecked, not only the untrusted ones.
        if self._untrusted_near(X, g, held).any():
            warnings.warn(
                f"query states at or near the {self.direction} union (t={self.t:g}) are "
                f"answered by an interpolation between {len(self.members)} members that did "
                f"not converge (leave-one-out error {self.diagnostics.get('error', np.inf):.3g} "
                f"of the base set's size, tol {self.diagnostics.get('tol', np.nan):g}; between "
                "the members it can be far larger): they may be misclassified.  Narrow the "
                "interval, raise max_members=, or ask for guarantee= (see "
                "docs/limitations.md)", AccuracyWarning, stacklevel=stacklevel)

    def _gradient_at(self, X: FloatArray, idx: NDArray[np.intp], W: FloatArray) -> FloatArray:
        """``∇g(P*)ᵀ Σ_j w_j ∂s^{θ_j}/∂x`` from the stencils (idx, W) of `_solve`."""
        N, n = X.shape
        P, J = np.zeros((N, n)), np.zeros((N, n, n))
        for j in np.unique(idx[W != 0]):
            rows, col = np.nonzero((idx == j) & (W != 0))
            Xj, _, Jj = self.members[j].pullback(X[rows], jacobian=True)
            P[rows] += W[rows, col, None] * Xj
            J[rows] += W[rows, col, None, None] * Jj
        return np.einsum("ki,kij->kj", self.base_set.gradient(P), J)

    def parameters_at(self, U: ArrayLike) -> list[dict[str, float]]:
        """The parameter values (by name) at unit-box points U (N, k).

        Raises
        ------
        ValueError
            If U does not have one column per interval parameter.
        """
        U = np.atleast_2d(np.asarray(U, float))
        if U.ndim != 2 or U.shape[1] != len(self.names):
            raise ValueError(f"U must have shape (N, {len(self.names)}): one unit-box "
                             f"coordinate per interval parameter {list(self.names)}, got "
                             f"shape {U.shape}")
        fixed = {n: float(v) for n, v in self.params.items() if n not in self.names}
        return [{**fixed, **{n: float(self.params[n].at(x))
                             for n, x in zip(self.names, u, strict=True)}} for u in U]

    # -- boundary and support ----------------------------------------------------------
    def _pushforward(self, X0: FloatArray) -> FloatArray:
        """Every member's images of base-set states X0, shape (M, N, n)."""
        return np.stack([m.pushforward(X0)[0] for m in self.members])

    def _images(self, X0: FloatArray, U: FloatArray) -> FloatArray:
        """Base-set states X0 carried to this set's time at parameter points U (interpolated)."""
        return self._at(self._pushforward(X0), U)[0]

    def _candidates(self, n: int, rng: np.random.Generator) -> list[FloatArray]:
        """n base-set states, half on its boundary, carried to time t at random parameters.

        Parameter points as in `sample_boundary`: uniform in the box, a
        quarter on its faces for several intervals.
        """
        base = self.base_set
        X0 = np.vstack([base.sample_boundary(n // 2, seed=rng), base.sample(n - n // 2, seed=rng)])
        return [self._images(X0, self._parameter_points(n, rng))]

    def _parameter_points(self, n: int, rng: np.random.Generator) -> FloatArray:
        """n unit parameter points, uniform, a quarter on the box's faces when k > 1."""
        k = len(self.grid)
        U = rng.random((n, k))
        if k > 1:  # a box's union bulges on its faces
            face = rng.integers(k, size=n // 4)
            U[np.arange(n // 4), face] = rng.integers(2, size=n // 4)
        return U

    def sample_boundary(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """Draw states on the union's boundary.

        Base-set boundary states are carried to time t at parameter values
        drawn uniformly in the box (for a box of several intervals, a quarter
        of them on its faces; after the first round, half of them at the
        base-set states that gave boundary states, with their parameter
        values jittered) through the interpolated flow maps; those that no
        other parameter value holds well inside (union level above -0.05) are
        Newton-projected onto the union's level 0 (`Set._project`,
        `NEWTON_STEPS` steps at most).  They are not uniform on the boundary.

        Parameters
        ----------
        n : int
            Number of states, ``>= 0``.
        seed : int, numpy.random.Generator or None
            Seed of the samples.

        Returns
        -------
        ndarray, shape (n, ndim)

        Raises
        ------
        RuntimeError
            If ten rounds of candidates do not give `n` boundary states.
        """
        n = check_count(n)
        rng = as_rng(seed)
        k = len(self.grid)
        base = self.base_set
        kept, count, batch = [np.empty((0, self.ndim))], 0, max(64, 2 * n)
        hits_b, hits_u = np.empty((0, self.ndim)), np.empty((0, k))
        for _ in range(10):
            if count >= n:
                break
            B, U = base.sample_boundary(batch, seed=rng), self._parameter_points(batch, rng)
            if len(hits_u):  # half at the pairs that gave boundary states, u jittered
                half = batch // 2
                pick = rng.integers(len(hits_u), size=half)
                B[-half:] = hits_b[pick]
                U[-half:] = np.clip(hits_u[pick] + rng.normal(scale=0.05, size=(half, k)), 0, 1)
            X = self._images(B, U)
            finite = np.all(np.isfinite(X), axis=1)
            X, B, U = X[finite], B[finite], U[finite]
            near = self._solve(X)[0] > -0.05
            hits_b, hits_u = np.vstack([hits_b, B[near]]), np.vstack([hits_u, U[near]])
            X = self._project(X[near], iterations=NEWTON_STEPS)
            kept.append(X)
            count += len(X)
            # Grow at most fourfold: the resampled half hits far more often.
            batch = min(20 * n, 4 * batch,
                        max(batch, int(1.5 * (n - count) * batch / max(len(X), 1))))
        if count < n:
            raise RuntimeError(f"found only {count} of {n} boundary states of {self!r}")
        X = np.concatenate(kept)
        return X[rng.choice(len(X), n, replace=False)]

    def boundary_points(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """States on the union's boundary (`sample_boundary`)."""
        return self.sample_boundary(n, seed=seed)

    def maximize(self, out: Output) -> tuple[float, FloatArray]:
        """The largest output: the members' maxima and interpolated images between them."""
        value, state, _ = self._best(out, self.base_set, [m.maximize(out) for m in self.members])
        return value, state

    def maximize_shifted(self, out: Output, margin: float) -> tuple[float, FloatArray]:
        """Over ``{level <= margin}``: the same search from the base set's ``{g <= margin}``."""
        value, state, _ = self._best(out, LevelShift(self.base_set, margin),
                                     [m.maximize_shifted(out, margin) for m in self.members])
        return value, state

    def support_witness(self, c: ArrayLike | Callable[[FloatArray], ArrayLike]
                        ) -> tuple[float, FloatArray, dict[str, float]]:
        """The largest output, its state, and the parameter values where it is reached."""
        out = as_output(c, self)
        return self._best(out, self.base_set, [m.maximize(out) for m in self.members])

    def _best(self, out: Output, base: Set, found: list[tuple[float, FloatArray]]
              ) -> tuple[float, FloatArray, dict[str, float]]:
        """Best of the members' maxima `found` and of interpolated images on the search grid.

        The images of `base`'s boundary samples (and interior ones for a
        callable output) are interpolated at every point of `_search_grid`.
        A lower bound of the fitted union's support, like the members' own.
        """
        i = int(np.argmax([v for v, _ in found]))
        value, state = float(found[i][0]), found[i][1]
        params = {**self.values[i], **(getattr(self.members[i], "params", None) or {})}
        X0 = base.sample_boundary(defaults["support.n_candidates"], seed=0)
        if not out.linear:
            X0 = np.vstack([X0, base.sample(defaults["support.n_candidates"], seed=1)])
        Y = self._pushforward(X0)
        for point in itertools.product(*self._search_grid()):
            u = np.broadcast_to(np.array(point), (X0.shape[0], len(self.grid)))
            X = self._at(Y, u)[0]
            finite = np.all(np.isfinite(X), axis=1)
            if not finite.any():
                continue
            v = np.where(finite, out(np.where(finite[:, None], X, 0.0)), -np.inf)
            best = int(np.argmax(v))
            if v[best] > value:
                value, state, params = float(v[best]), X[best], self.parameters_at(point)[0]
        return value, state, params
