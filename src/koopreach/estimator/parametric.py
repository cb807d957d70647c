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
sign.  `build_grid_union` chooses the grid: it doubles the nodes along an
axis until the leave-one-out error of the interpolation there is below a
tolerance.
"""

from __future__ import annotations

import itertools
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._typing import FloatArray, SeedLike, check_count
from .._warnings import AccuracyWarning
from ..config import defaults
from ..sets.support import Output, as_output
from ..sets.union import UnionSet
from .fitting import set_size

__all__ = ["ParametricUnion", "lagrange_weights"]

#: Grid points per cell of the coarse search over u, for one interval; for a
#: box (whose grid already has (points per axis)^k points) the nodes alone.
SUBDIVISIONS = 4
#: Rounds of the local search after the grid search: per axis, the two
#: neighbours at distance h and the vertex of the parabola through the three
#: values; h shrinks fourfold per round.
SEARCH_STEPS = 8
#: Stencils (order, shift), in order of preference: the centred cubic, then,
#: where it rests on a pre-image outside a member's fitted region, shifted
#: cubics, quadratics and the cell's corners; each holds the point's cell.
STENCILS = ((4, 0), (4, 1), (4, -1), (3, 0), (3, 1), (2, 0))
#: Rows whose best level on the search grid exceeds this are not refined.
REFINE_LEVEL = 1.0
#: Newton steps of `ParametricUnion.sample_boundary`'s projection: where two
#: minimizing parameter values trade places the level has a kink and Newton
#: cycles; such rows are dropped (most converge in 4-6 steps).
NEWTON_STEPS = 12
#: Rows mapped at once (bounds the (members, rows, n) pre-image array).
CHUNK_ROWS = 16384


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
        Move the stencil by this many nodes (kept inside the nodes); a
        stencil shifted by at most ``(order - 1) // 2`` down or ``order // 2``
        up still holds the point's cell.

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
    between them count.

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
        self._lo = np.array([params[n].lo for n in self.names])
        self._width = np.array([params[n].width for n in self.names])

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
        cell = np.zeros(U.shape[0], int)
        for axis, g in enumerate(self.grid):
            cell = cell * (g - 1) + np.clip((U[:, axis] * (g - 1)).astype(int), 0, g - 2)
        rows = np.arange(U.shape[0])
        choice, trusted = plan[0][cell, rows], plan[1][cell, rows]
        width = 4 ** len(self.grid)
        idx, W = np.zeros((U.shape[0], width), int), np.zeros((U.shape[0], width))
        for q in np.unique(choice):
            sel = np.flatnonzero(choice == q)
            i, w = self._tensor(U[sel], *STENCILS[q])
            idx[sel, :i.shape[1]], W[sel, :w.shape[1]] = i, w
        return idx, W, trusted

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
        return np.einsum("nq,nqd->nd", W, P[idx, rows]), trusted

    def pullback(self, X: ArrayLike) -> tuple[FloatArray, np.ndarray]:
        """Every member's pre-images of X: ``(P, ok)``, shapes (M, N, n) and (M, N)."""
        X = self._check_points(X)
        pairs = [m.pullback(X) for m in self.members]
        return np.stack([p for p, _ in pairs]), np.stack([ok for _, ok in pairs])

    def _base_level(self, Y: FloatArray) -> FloatArray:
        """The base set's level, +inf where the interpolated pre-image is not finite."""
        finite = np.all(np.isfinite(Y), axis=1)
        g = np.full(Y.shape[0], np.inf)
        g[finite] = self.base_set.level(Y[finite])
        return g

    def _minimize(self, P: FloatArray, plan: tuple[np.ndarray, np.ndarray]
                  ) -> tuple[FloatArray, FloatArray]:
        """``min_u g(P(x, u))`` per row of the pre-images P, and the minimizing u (N, k).

        A grid search, then parabolic steps along each axis for the rows whose
        best level is at most `REFINE_LEVEL` (the others are far outside: sign and rough
        size are all that matters there).
        """
        N, k = P.shape[1], len(self.grid)
        axes = self._search_grid()
        best, U = np.full(N, np.inf), np.zeros((N, k))
        for point in itertools.product(*axes):
            g = self._base_level(self._at_point(P, plan, np.array(point)))
            better = g < best
            best[better], U[better] = g[better], point
        rows = np.flatnonzero(best <= REFINE_LEVEL)
        P, g0, u0 = P[:, rows], best[rows], U[rows]
        plan = (plan[0][:, rows], plan[1][:, rows])
        h = np.array([1.0 / (len(a) - 1) for a in axes])
        for _ in range(SEARCH_STEPS):
            for axis in range(k):
                trial = []
                for offset in (-h[axis], h[axis]):
                    u = u0.copy()
                    u[:, axis] = np.clip(u[:, axis] + offset, 0.0, 1.0)
                    trial.append((self._base_level(self._at(P, u, plan)[0]), u))
                (gm, um), (gp, up) = trial
                # Vertex of the parabola through the three values (a Newton step
                # on the level along the axis), kept within the bracket.
                with np.errstate(divide="ignore", invalid="ignore"):
                    step = 0.5 * h[axis] * (gm - gp) / (gm - 2.0 * g0 + gp)
                step = np.clip(np.nan_to_num(step, nan=0.0, posinf=0.0, neginf=0.0),
                               -h[axis], h[axis])
                u = u0.copy()
                u[:, axis] = np.clip(u[:, axis] + step, 0.0, 1.0)
                trial.append((self._base_level(self._at(P, u, plan)[0]), u))
                for g, u in trial:
                    better = g < g0
                    g0[better], u0[better] = g[better], u[better]
            h /= 4
        best[rows], U[rows] = g0, u0
        return best, U

    def _search_grid(self) -> list[FloatArray]:
        """The coarse search's points along each axis of the unit box."""
        per_cell = SUBDIVISIONS if len(self.grid) == 1 else 1
        return [np.linspace(0.0, 1.0, per_cell * (g - 1) + 1) for g in self.grid]

    def _at_point(self, P: FloatArray, plan: tuple[np.ndarray, np.ndarray],
                  point: FloatArray) -> FloatArray:
        """`_at` for one unit point shared by every row: one stencil per choice of the plan."""
        cell = 0
        for u, g in zip(point, self.grid, strict=True):
            cell = cell * (g - 1) + min(int(u * (g - 1)), g - 2)
        choice = plan[0][cell]
        Y = np.empty(P.shape[1:])
        for q in np.unique(choice):
            sel = choice == q
            idx, W = self._tensor(point[None], *STENCILS[q])
            Y[sel] = np.tensordot(W[0], P[idx[0]][:, sel], axes=1)
        return Y

    def _solve(self, X: FloatArray) -> tuple[FloatArray, FloatArray, np.ndarray]:
        """Level, minimizing u and the trust flag of every row of X, chunk by chunk."""
        N = X.shape[0]
        g, U, trusted = np.empty(N), np.empty((N, len(self.grid))), np.empty(N, bool)
        for a in range(0, N, CHUNK_ROWS):
            sl = slice(a, a + CHUNK_ROWS)
            P, ok = self.pullback(X[sl])
            plan = self._plan(ok)
            g[sl], U[sl] = self._minimize(P, plan)
            trusted[sl] = self._stencil(U[sl], plan)[2]
        return g, U, trusted

    def level(self, X: ArrayLike) -> FloatArray:
        """Evaluate ``min_u g(P(x, u))``, the interpolated union's level; see `Set.level`.

        Warns (`AccuracyWarning`) for states at or near the set whose level
        rests on a pre-image outside a member's fitted region.
        """
        X = self._check_points(X)
        g, _, trusted = self._solve(X)
        lo, hi = self.bounds()
        near = (g <= defaults["query.trust_level"]) & np.all((X >= lo) & (X <= hi), axis=1)
        bad = near & ~trusted
        if bad.any():
            warnings.warn(
                f"{int(bad.sum())} of {X.shape[0]} query states at or near the {self.direction} "
                f"union (t={self.t:g}) rest on a pre-image outside a member's fitted region; "
                "their level values are extrapolated.  Narrow the interval or query closer to "
                "the set (see docs/limitations.md)", AccuracyWarning, stacklevel=2)
        return g

    def gradient(self, X: ArrayLike) -> FloatArray:
        """Gradient at the minimizing parameters: ``∇g(P*)ᵀ Σ_j w_j(u*) ∂s^{θ_j}/∂x``.

        The envelope theorem: u* minimizes the level, so its own variation
        with x does not contribute (at an interior minimum).
        """
        X = self._check_points(X)
        _, U, _ = self._solve(X)
        idx, W, _ = self._stencil(U, self._plan(self.pullback(X)[1]))
        N, n = X.shape
        P, J = np.zeros((N, n)), np.zeros((N, n, n))
        for j in np.unique(idx[W != 0]):
            rows, col = np.nonzero((idx == j) & (W != 0))
            Xj, _, Jj = self.members[j].pullback(X[rows], jacobian=True)
            P[rows] += W[rows, col, None] * Xj
            J[rows] += W[rows, col, None, None] * Jj
        return np.einsum("ki,kij->kj", self.base_set.gradient(P), J)

    def parameters_at(self, U: ArrayLike) -> list[dict[str, float]]:
        """The parameter values (by name) at unit-box points U (N, k)."""
        U = np.atleast_2d(np.asarray(U, float))
        fixed = {n: float(v) for n, v in self.params.items() if n not in self.names}
        return [{**fixed, **dict(zip(self.names, map(float, self._lo + u * self._width),
                                     strict=True))} for u in U]

    # -- boundary and support ----------------------------------------------------------
    def _images(self, X0: FloatArray, U: FloatArray) -> FloatArray:
        """Base-set states X0 carried to this set's time at parameter points U (interpolated)."""
        Y = np.stack([m.pushforward(X0)[0] for m in self.members])
        return self._at(Y, U)[0]

    def sample_boundary(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """Draw states on the union's boundary.

        Base-set boundary states are carried to time t at parameter values
        drawn uniformly in the box (for a box of several intervals, a quarter
        of them on its faces; after the first round, half of the pairs of
        base-set state and parameter values near those that gave boundary
        states) through the interpolated flow maps;
        those
        that no other parameter value holds well inside (union level above
        -0.05) are Newton-projected onto the union's level 0 (`Set._project`,
        `NEWTON_STEPS` steps at most).
        They are not uniform on the boundary.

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
        rng = np.random.default_rng(seed)
        k = len(self.grid)
        base = self.base_set
        scale = 0.05 * set_size(base)
        kept, count, batch = [], 0, max(64, 2 * n)
        hits_b, hits_u = np.empty((0, self.ndim)), np.empty((0, k))
        for _ in range(10):
            if count >= n:
                break
            B, U = base.sample_boundary(batch, seed=rng), rng.random((batch, k))
            if k > 1:  # a quarter on the box's faces, where a box's union bulges
                face = rng.integers(k, size=batch // 4)
                U[np.arange(batch // 4), face] = rng.integers(2, size=batch // 4)
            if len(hits_u):  # half near the pairs that gave boundary states
                half = batch // 2
                pick = rng.integers(len(hits_u), size=half)
                near_b = base._project(hits_b[pick] + rng.normal(scale=scale,
                                                                 size=(half, self.ndim)))
                m = len(near_b)
                B[-m:] = near_b
                U[-m:] = np.clip(hits_u[pick[:m]] + rng.normal(scale=0.05, size=(m, k)), 0, 1)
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
        value, state, _ = self._best(out)
        return value, state

    def support_witness(self, c: ArrayLike | Callable[[FloatArray], ArrayLike]
                        ) -> tuple[float, FloatArray, dict[str, float]]:
        """The largest output, its state, and the parameter values where it is reached."""
        return self._best(as_output(c, self))

    def _best(self, out: Output) -> tuple[float, FloatArray, dict[str, float]]:
        """Best of the members' maxima and of interpolated images on a grid of u between them.

        A lower bound of the fitted union's support, like the members' own.
        """
        value, state, i = self._best_member(out)
        params = {**self.values[i], **(getattr(self.members[i], "params", None) or {})}
        X0 = self.base_set.sample_boundary(defaults["support.n_candidates"], seed=0)
        if not out.linear:
            X0 = np.vstack([X0, self.base_set.sample(defaults["support.n_candidates"], seed=1)])
        Y = np.stack([m.pushforward(X0)[0] for m in self.members])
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
