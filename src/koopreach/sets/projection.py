r"""Projections of sets onto a few coordinates.

The reachable sets of a four-state system are drawn, as in the paper's
Section 6, on the plane of two states.  The projection of ``S = {x : g(x) <= 0}``
onto the coordinates ``d`` (the hidden ones ``h`` are the rest) is the set of
``p`` such that some state with ``x_d = p`` lies in S; its level function is

.. math::

    g_d(p) = \min_{z \in [l_h, u_h]} g(p \oplus z),

where ``p ⊕ z`` is the state with ``x_d = p`` and ``x_h = z`` and ``[l_h, u_h]``
is the hidden part of ``S.bounds()``.  `ProjectedSet` evaluates it for a batch
of points at once by warm-started, bound-constrained Newton iterations over
the hidden coordinates; by the envelope (Danskin) theorem its gradient is
``∇_d g(p ⊕ z*)`` at the minimizer ``z*``.  `ProjectedSet.contour` traces the
zero level of a two-dimensional projection on an adaptively refined grid.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from functools import cached_property
from typing import Any

import contourpy
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import RegularGridInterpolator
from scipy.spatial import cKDTree

from .._typing import FloatArray, SeedLike, as_rng, check_count
from .._warnings import AccuracyWarning
from ..config import defaults

__all__ = ["HiddenMinimization"]


#: Newton iterations per point, at most.
_MAX_ITER = 30
#: Halvings of the step in the backtracking line search before giving up.
_MAX_HALVINGS = 12
#: Armijo constant of the line search (sufficient decrease).
_ARMIJO = 1e-4
#: A point has converged when the Newton decrement ``Gᵀ|H|⁻¹G``, twice the
#: decrease the quadratic model predicts, is below this: the level is then
#: within about 1e-10 of the local minimum (level functions are order one).
_DECREMENT_TOL = 1e-10
#: Forward-difference step of the Hessian, relative to the hidden box widths.
#: Newton only needs an approximate Hessian; a step well above sqrt(eps)
#: keeps the noise of a numerically inverted level function (reachable sets)
#: from dominating it.
_HESSIAN_STEP = 1e-5
#: Relative floor of the Hessian's absolute eigenvalues (saddle-free Newton).
_EIG_FLOOR = 1e-8
#: `contour` starts from a grid with at least this many nodes per axis and
#: halves its spacing, level by level, in the cells the curve crosses.
_COARSE_NODES = 12
#: Times `contour` widens its grid when the curve reaches the grid's edge.
_MAX_WIDEN = 3


class HiddenMinimization:
    """The search behind `koopreach.ProjectedSet`: minima of a level over hidden coordinates.

    A mixin of `koopreach.Set` (it relies on ``_check_points``); it reads only
    the projected set's `Set` methods, so it works for every set type.
    """

    def __init__(self, set: Any, dims: Sequence[int | str], *, n_anchors: int = 2000,
                 n_starts: int = 4, seed: SeedLike = 0) -> None:
        if not hasattr(set, "level") or not hasattr(set, "ndim"):
            raise TypeError(f"set must be a koopreach.Set, got {type(set).__name__}")
        self._set = set
        self._dims = set.dims_of(dims)
        self._hidden = tuple(i for i in range(set.ndim) if i not in self._dims)
        if check_count(n_anchors) < 1 or check_count(n_starts) < 1:
            raise ValueError(f"n_anchors and n_starts must be positive, got {n_anchors} "
                             f"and {n_starts}")
        self._n_anchors = int(n_anchors)
        self._n_starts = int(n_starts)
        as_rng(seed)  # checked now; the anchors are drawn at the first query
        self._seed = seed
        lo, hi = (np.asarray(b, dtype=float) for b in set.bounds())
        self._lower, self._upper = lo, hi
        # Curves by grid and trust level, with the warnings their tracing
        # issued: `contour` traces each once and repeats its warnings.
        self._curves: dict[tuple[int, int, float, float],
                           tuple[list[FloatArray], list[tuple[type[Warning], str]]]] = {}

    @property
    def set(self) -> Any:
        """The projected set."""
        return self._set

    @property
    def dims(self) -> tuple[int, ...]:
        """The kept coordinates, in the order of the projected axes."""
        return self._dims

    @property
    def hidden(self) -> tuple[int, ...]:
        """The coordinates minimized over."""
        return self._hidden

    @property
    def ndim(self) -> int:
        """The dimension of the projected space, ``len(dims)``."""
        return len(self._dims)

    def __repr__(self) -> str:
        return f"ProjectedSet({self._set!r}, dims={self._dims})"

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Return the kept part of ``set.bounds()``; see `Set.bounds`."""
        d = list(self._dims)
        return self._lower[d].copy(), self._upper[d].copy()

    def level(self, P: ArrayLike) -> FloatArray:
        """Evaluate ``g_d(p) = min_z g(p ⊕ z)``; see `Set.level`.

        Parameters
        ----------
        P : array_like, shape (N, len(dims)) or (len(dims),)
            Points of the projected space, one per row.

        Returns
        -------
        ndarray, shape (N,)
            The projected level: ``<= 0`` inside the projection.
        """
        P = self._check_points(P)
        out = np.full(P.shape[0], np.nan)  # NaN rows stay NaN: outside
        ok = np.all(np.isfinite(P), axis=1)
        out[ok] = self._minimize(P[ok], self._anchor_starts(P[ok]))[0]
        return out

    def gradient(self, P: ArrayLike) -> FloatArray:
        """Evaluate ``∇g_d(p) = ∇_d g(p ⊕ z*)`` (envelope theorem); see `Set.gradient`.

        Exact where the minimizer ``z*`` is unique; where it is not, ``g_d``
        may have a kink and this is one of its one-sided gradients.

        Parameters
        ----------
        P : array_like, shape (N, len(dims)) or (len(dims),)
            Points of the projected space, one per row.

        Returns
        -------
        ndarray, shape (N, len(dims))
            The gradient, one per row.
        """
        P = self._check_points(P)
        out = np.full(P.shape, np.nan)
        ok = np.all(np.isfinite(P), axis=1)
        Z = self._minimize(P[ok], self._anchor_starts(P[ok]))[1]
        out[ok] = self._set.gradient(self._assemble(P[ok], Z))[:, list(self._dims)]
        return out

    def contains(self, P: ArrayLike) -> NDArray[np.bool_]:
        """Test ``g_d(p) <= 0``, stopping each search once a start or step reaches it.

        Parameters
        ----------
        P : array_like, shape (N, len(dims)) or (len(dims),)
            Points of the projected space, one per row.

        Returns
        -------
        ndarray of bool, shape (N,)
            Whether each point lies in the projection.
        """
        P = self._check_points(P)
        out = np.zeros(P.shape[0], bool)
        ok = np.all(np.isfinite(P), axis=1)
        out[ok] = self._minimize(P[ok], self._anchor_starts(P[ok]), target=0.0)[0] <= 0.0
        return out

    def contour(self, resolution: int | tuple[int, int] = 120, *,
                margin: float = 0.1) -> list[FloatArray]:
        r"""Zero-level curves of a two-dimensional projection.

        The level is evaluated on a grid in the principal frame of the
        anchors (points of the set, see the class): with their mean ``m`` and
        covariance ``U diag(σ²) Uᵀ``, the grid's nodes are ``p = m + U diag(σ) w``
        for ``w`` on a rectangular grid over the anchors' extent in ``w``,
        widened by `margin` on each side.  A thin, slanted projection (the
        backward sets of the wheel, paper Fig. 7) is thus as well resolved as
        a round one.  Where the curve meets the edge of the grid, the grid is
        widened by half and evaluated again (up to three times), so that the
        curves are closed.  The curves are traced by `contourpy` (marching
        squares, linear interpolation along cell edges).

        The grid is refined adaptively: a grid of at least 12 nodes per axis
        is evaluated everywhere, then, by halving the spacing, only the nodes
        in cells the curve crosses (a sign change among the known values, or
        a cell holding an anchor whose nodes are all outside); the other nodes
        take the bilinear interpolant of the coarser values, whose sign is
        right there.  The curves equal those of the full grid wherever each
        crossed cell is detected; a part of the set that lies between the
        nodes of a coarse cell and holds no anchor can be missed.

        Parameters
        ----------
        resolution : int or (int, int), optional
            Number of grid nodes along each axis (or along the first and the
            second principal axis), ``>= 4``.  Default 120.
        margin : float, optional
            Widening of the anchors' extent on each side, relative to it,
            ``>= 0``.  Default 0.1.

        Returns
        -------
        list of ndarray, shape (K, 2)
            The curves as points (first coordinate ``dims[0]``); a closed
            curve repeats its first point at its end.  A projection traces
            them once per `resolution`, `margin` and
            ``projection.trust_level`` (like its anchors, they assume the set
            does not change); later calls return copies and issue the
            tracing's warnings again (each distinct one once).

        Raises
        ------
        ValueError
            If the projection is not two-dimensional or an argument is invalid.
        """
        if self.ndim != 2:
            raise ValueError(f"contour needs a 2-D projection, got dims={self._dims}")
        nu, nv = (resolution, resolution) if np.ndim(resolution) == 0 else resolution
        nu, nv = check_count(nu, "resolution"), check_count(nv, "resolution")
        if min(nu, nv) < 4:
            raise ValueError(f"resolution must be at least 4, got {resolution!r}")
        if not margin >= 0:
            raise ValueError(f"margin must be non-negative, got {margin!r}")
        key = (nu, nv, float(margin), float(defaults["projection.trust_level"]))
        if key not in self._curves:
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                curves = self._trace(nu, nv, float(margin))
            # Each distinct warning once: the trace queries the set many times.
            self._curves[key] = curves, list(dict.fromkeys((w.category, str(w.message))
                                                           for w in caught))
        curves, issued = self._curves[key]
        for category, message in issued:
            warnings.warn(message, category, stacklevel=2)
        return [c.copy() for c in curves]

    # -- internals -------------------------------------------------------------
    def _trace(self, nu: int, nv: int, margin: float) -> list[FloatArray]:
        """The curves of `contour` on an nu × nv grid (warns where its edge cuts them)."""
        anchors = self._anchors[0].data * self._scale()  # kept coordinates
        origin = anchors.mean(axis=0)
        var, U = np.linalg.eigh(np.cov(anchors, rowvar=False))
        frame = U * np.sqrt(np.maximum(var, 1e-12 * var.max()) + 1e-300)  # p = m + frame @ w
        W = np.linalg.solve(frame, (anchors - origin).T).T
        lo, hi = W.min(axis=0), W.max(axis=0)
        lo, hi = lo - margin * (hi - lo), hi + margin * (hi - lo)
        for _ in range(_MAX_WIDEN + 1):
            us, vs = np.linspace(lo[0], hi[0], nu), np.linspace(lo[1], hi[1], nv)
            L = self._grid_level(us, vs, origin, frame, W)
            edge = np.concatenate([L[0], L[-1], L[:, 0], L[:, -1]])
            if not np.any(edge <= 0):
                break
            mid, half = (lo + hi) / 2, (hi - lo) / 2
            lo, hi = mid - 1.5 * half, mid + 1.5 * half
        else:
            warnings.warn(f"the zero level of {self!r} reaches the edge of its grid; "
                          "the curves are cut there", stacklevel=2)
        return [origin + c @ frame.T for c in contourpy.contour_generator(us, vs, L).lines(0.0)]

    def _grid_level(self, us: FloatArray, vs: FloatArray, origin: FloatArray,
                    frame: FloatArray, anchors: FloatArray) -> FloatArray:
        """The level at ``origin + frame @ (u, v)`` on the grid ``us × vs``, shape (nv, nu).

        The coarsest grid (every ``2^K``-th node) is evaluated everywhere.
        Then, level by level, the nodes of the next finer grid are evaluated
        in the cells whose known values change sign, in a cell whose edges,
        once evaluated from a neighbour, show a sign its corners do not (the
        curve bulges in between), and in a cell holding one of the `anchors`
        (grid coordinates of points of the set) whose known values are all
        outside (a thin part of the set); the other nodes take the bilinear
        interpolant of the coarser values, whose sign is right there.
        Values on edges the curve crosses are exact (`_minimize`).
        """
        step = 1
        while (min(us.size, vs.size) - 1) / (2 * step) >= _COARSE_NODES - 1:
            step *= 2
        L = np.full((vs.size, us.size), np.nan)
        known = np.zeros(L.shape, bool)
        solved_W: list[FloatArray] = []
        solved_Z: list[FloatArray] = []
        solved_H: list[FloatArray] = []

        def evaluate(rows: NDArray[np.intp], cols: NDArray[np.intp]) -> None:
            W = np.column_stack([us[cols], vs[rows]])
            P = origin + W @ frame.T
            starts, hessians = self._anchor_starts(P, 1 if solved_W else None), None
            if solved_W:
                # Minimizers (and Hessian models) at the nearest solved nodes
                # are the closest starts.
                Ws = np.concatenate(solved_W)
                near = cKDTree(Ws).query(W, k=min(2, Ws.shape[0]))[1].reshape(len(W), -1)
                m = starts.shape[2]
                hessians = np.concatenate([np.concatenate(solved_H)[near],
                                           np.full((len(W), 1, m, m), np.nan)], axis=1)
                starts = np.concatenate([np.concatenate(solved_Z)[near], starts], axis=1)
            L[rows, cols], Z, H = self._minimize(P, starts, hessians=hessians)
            known[rows, cols] = True
            solved_W.append(W)
            solved_Z.append(Z)
            solved_H.append(H)

        iv, iu = _every(vs.size, step), _every(us.size, step)
        evaluate(*(a.ravel() for a in np.meshgrid(iv, iu, indexing="ij")))
        while step > 1:
            step //= 2
            fv, fu = _every(vs.size, step), _every(us.size, step)
            # Bilinear interpolation onto the finer grid (exact on the coarse
            # nodes, so it only fills in the nodes not evaluated yet).
            finer = RegularGridInterpolator((vs[iv], us[iu]), L[np.ix_(iv, iu)])(
                np.stack(np.meshgrid(vs[fv], us[fu], indexing="ij"), axis=-1))
            L[np.ix_(fv, fu)] = np.where(known[np.ix_(fv, fu)], L[np.ix_(fv, fu)], finer)
            on_level = np.zeros(L.shape, bool)
            on_level[np.ix_(fv, fu)] = True
            filled = _cells_with(anchors, vs[iv], us[iu])
            alive = np.ones(filled.shape, bool)  # cells not evaluated throughout yet
            while True:
                crossed = alive & _crossed(L, known, filled, iv, iu)
                if not crossed.any():
                    break
                mask = np.zeros(L.shape, bool)
                for a, b in zip(*np.nonzero(crossed), strict=True):
                    mask[iv[a]:iv[a + 1] + 1, iu[b]:iu[b + 1] + 1] = True
                rows, cols = np.nonzero(mask & on_level & ~known)
                if rows.size == 0:
                    break
                evaluate(rows, cols)
                alive &= _block_count(~mask, iv, iu) > 0
            iv, iu = fv, fu
        return L

    def _assemble(self, P: FloatArray, Z: FloatArray) -> FloatArray:
        """States ``p ⊕ z`` from the kept (N, k) and hidden (N, m) coordinates."""
        X = np.empty((P.shape[0], self._set.ndim))
        X[:, list(self._dims)] = P
        X[:, list(self._hidden)] = Z
        return X

    def _scale(self) -> FloatArray:
        """Widths of the kept box, to compare distances across coordinates."""
        lo, hi = self.bounds()
        return np.where(hi > lo, hi - lo, 1.0)

    @cached_property
    def _anchors(self) -> tuple[cKDTree, FloatArray]:
        """KD-tree of the anchors' kept coordinates (scaled) and their hidden ones."""
        S, n = self._set, self._n_anchors
        rng = as_rng(self._seed)
        X = S.anchor_points(n, seed=rng)
        X = X[np.all(np.isfinite(X), axis=1)]
        if X.shape[0] == 0:
            raise RuntimeError(f"no anchor point of {S!r} was found")
        return cKDTree(X[:, list(self._dims)] / self._scale()), X[:, list(self._hidden)]

    def _anchor_starts(self, P: FloatArray, k: int | None = None) -> FloatArray:
        """Hidden coordinates of the ``k`` anchors nearest to each point, (N, k, m)."""
        if not self._hidden:
            return np.empty((P.shape[0], 1, 0))
        tree, Z = self._anchors
        k = min(self._n_starts if k is None else k, tree.n)
        idx = tree.query(P / self._scale(), k=k)[1].reshape(P.shape[0], k)
        return Z[idx]

    def _quiet(self, method: str, X: FloatArray) -> Any:
        """``set.level``, ``set.gradient`` or both on trial states, warnings silenced."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", AccuracyWarning)
            with np.errstate(all="ignore"):
                return getattr(self._set, method)(X)

    def _quadratic_minimizer(self, P: FloatArray) -> tuple[FloatArray, FloatArray] | None:
        """Closed-form minimizer over the hidden coordinates for a ball or ellipsoid.

        For ``g = (x − c)ᵀM(x − c) − 1`` (a ball: ``M = I/r²``) the minimizer is
        ``z* = c_h − M_hh⁻¹ M_hd (p − c_d)`` and the Hessian in z is ``2 M_hh``;
        no search is needed.  Returns None for sets without such a form
        (`Set.quadratic_form`).
        """
        form = self._set.quadratic_form()
        if form is None:
            return None
        center, M = form
        d, h = list(self._dims), list(self._hidden)
        Mhh = M[np.ix_(h, h)]
        Z = center[h] - (P - center[d]) @ np.linalg.solve(Mhh, M[np.ix_(h, d)]).T
        return Z, np.broadcast_to(2.0 * Mhh, (P.shape[0],) + Mhh.shape).copy()

    def _minimize(self, P: FloatArray, starts: FloatArray, target: float | None = None,
                  hessians: FloatArray | None = None
                  ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Minimize ``g(p ⊕ z)`` over ``z`` in the hidden box, for every row of P.

        Bound-constrained Newton iterations, batched over the points still
        active: the Hessian by forward differences of the gradient at the
        first step (unless the start brings one) and after a failed
        quasi-Newton step, BFGS updates after the others.

        Parameters
        ----------
        P : ndarray, shape (N, k)
            Points of the projected space.
        starts : ndarray, shape (N, K, m)
            Candidate starts; the one of lowest level is refined.
        target : float, optional
            Stop a point's search once its level is ``<= target`` (for
            membership tests).  Default: minimize fully.
        hessians : ndarray, shape (N, K, m, m), optional
            Hessian models at the starts (NaN where unknown), e.g. those of
            neighbouring points' minima: the first step then needs no
            differencing.

        Returns
        -------
        g : ndarray, shape (N,)
            The minimum (the level where the search stopped).
        Z : ndarray, shape (N, m)
            The minimizers.
        H : ndarray, shape (N, m, m)
            The last Hessian models (NaN where none).
        """
        N, K, m = starts.shape
        if N == 0:
            return np.empty(0), np.empty((0, m)), np.empty((0, m, m))
        if m == 0:
            Z = np.empty((N, 0))
            return self._set.level(self._assemble(P, Z)), Z, np.empty((N, 0, 0))
        exact = self._quadratic_minimizer(P)
        if exact is not None:
            Z, H = exact
            return self._set.level(self._assemble(P, Z)), Z, H
        hid = list(self._hidden)
        lo, hi = self._lower[hid], self._upper[hid]
        width = np.where(hi > lo, hi - lo, 1.0)
        starts = np.clip(starts, lo, hi)
        gs = self._quiet("level", self._assemble(np.repeat(P, K, axis=0),
                                                 starts.reshape(N * K, m))).reshape(N, K)
        gs = np.where(np.isnan(gs), np.inf, gs)
        best = np.argmin(gs, axis=1)
        Z = starts[np.arange(N), best]
        g = gs[np.arange(N), best]
        # Hessian models; NaN: to be differenced.
        H = np.full((N, m, m), np.nan) if hessians is None else hessians[np.arange(N), best]
        fresh = np.zeros(N, bool)  # H was differenced at the current point
        Z_prev, G_prev = np.full((N, m), np.nan), np.full((N, m), np.nan)
        active = np.isfinite(g) if target is None else np.isfinite(g) & (g > target)
        h = _HESSIAN_STEP * width
        Gz = np.full((N, m), np.nan)  # ∇_z g at Z where known (from the line search)
        slopeless = np.zeros(N, bool)  # stopped where the gradient is not finite
        for _ in range(_MAX_ITER):
            i = np.flatnonzero(active)
            if i.size == 0:
                break
            need = i[np.isnan(Gz[i, 0])]
            if need.size:
                Gz[need] = self._quiet("gradient", self._assemble(P[need], Z[need]))[:, hid]
            # A point whose gradient is not finite has no descent direction: it
            # stays where it is, and is warned about below if it is outside.
            finite = np.all(np.isfinite(Gz[i]), axis=1)
            active[i[~finite]] = False
            slopeless[i[~finite]] = True
            i = i[finite]
            Graw = Gz[i]
            stepped = np.isfinite(Z_prev[i, 0])  # rows with a previous step
            H[i[stepped]] = _bfgs(H[i[stepped]], Z[i[stepped]] - Z_prev[i[stepped]],
                                  Graw[stepped] - G_prev[i[stepped]])
            fresh[i] = False
            # Variables at a bound whose gradient points out of the box are
            # held there: zero gradient, identity row and column of H.
            held = ((Z[i] <= lo) & (Graw > 0)) | ((Z[i] >= hi) & (Graw < 0))
            G = np.where(held, 0.0, Graw)
            go = ~(_decrement(H[i], G, held) <= _DECREMENT_TOL)
            active[i[~go]] = False
            i, Graw, G, held = i[go], Graw[go], G[go], held[go]
            # Forward differences of the gradient, stepping into the box.
            new = np.flatnonzero(~np.all(np.isfinite(H[i]), axis=(1, 2)))
            if new.size:
                j = i[new]
                sgn = np.where(Z[j] + h <= hi, 1.0, -1.0)  # (n, m)
                Zs = (Z[j][:, None, :] + (sgn * h)[:, :, None] * np.eye(m)).reshape(-1, m)
                Gs = self._quiet("gradient", self._assemble(np.repeat(P[j], m, axis=0), Zs))
                D = (Gs[:, hid].reshape(-1, m, m) - Graw[new][:, None, :]) / (sgn * h)[:, :, None]
                H[j] = 0.5 * (D + np.swapaxes(D, 1, 2))
                fresh[j] = True
                # No curvature where the differenced gradients are not finite:
                # a steepest-descent step of half the smallest box side, which
                # the line search shortens (a failed one stops the point).
                bad = new[~np.all(np.isfinite(H[j]), axis=(1, 2))]
                scale = np.linalg.norm(G[bad], axis=1) / (0.5 * width.min()) + 1e-300
                H[i[bad]] = scale[:, None, None] * np.eye(m)
            d = _newton_direction(H[i], G, held)
            go = ~(-np.sum(G * d, axis=1) <= _DECREMENT_TOL)  # the decrement with this H
            active[i[~go]] = False
            i, Graw, G, d = i[go], Graw[go], G[go], d[go]
            # Steps longer than the box are cut to it (far from the set the
            # quadratic model means little).
            d *= np.minimum(1.0, np.min(width / np.maximum(np.abs(d), 1e-300), axis=1))[:, None]
            Z_prev[i], G_prev[i] = Z[i], Graw
            accept = self._line_search(P[i], Z, g, Gz, i, d, G, lo, hi)
            # Without sufficient decrease along the Newton direction the point
            # is at a minimum to the accuracy of g, unless a quasi-Newton H
            # misled the step: then it is differenced afresh next time.
            stuck = ~accept & fresh[i]
            H[i[~accept]] = np.nan
            active[i[stuck]] = False
            if target is not None:
                active[i] &= g[i] > target
        # One evaluation outside the silenced search: a reachable set warns
        # if the values that decide membership rest on states it cannot be
        # trusted at.
        near = np.flatnonzero(g <= defaults["projection.trust_level"])
        if near.size:
            g[near] = self._set.level(self._assemble(P[near], Z[near]))
        stopped = int(np.count_nonzero(slopeless & (g > 0)))
        if stopped:
            warnings.warn(f"{stopped} of {N} points of {self!r} are answered outside from a "
                          "search over the hidden coordinates that stopped where the set's "
                          "gradient is not finite: their levels are upper bounds of the "
                          "minimum, and some may be inside", AccuracyWarning, stacklevel=3)
        return g, Z, H

    def _line_search(self, P: FloatArray, Z: FloatArray, g: FloatArray, Gz: FloatArray,
                     i: NDArray[np.intp], d: FloatArray, G: FloatArray, lo: FloatArray,
                     hi: FloatArray) -> NDArray[np.bool_]:
        """Armijo backtracking along ``d`` projected on the box; updates Z[i], g[i], Gz[i].

        The full step is tried with the gradient too (`Set.level_and_gradient`):
        it is mostly accepted, and the next Newton step needs the gradient
        there.  For the rows that reject it, the shorter steps ``2^-k d``
        (k < 12) are tried on the level alone, all in one call (the rows are
        few, and a call costs about the same for one row as for hundreds);
        each row takes its longest step with sufficient decrease, as halving
        would, and its Gz becomes unknown (NaN).  Returns, per row of ``i``,
        whether a step was accepted.
        """
        if i.size == 0:
            return np.zeros(0, bool)
        hid = list(self._hidden)
        Z0, g0 = Z[i], g[i]
        Zt = np.clip(Z0 + d, lo, hi)
        gt, Gt = self._quiet("level_and_gradient", self._assemble(P, Zt))
        accept = gt <= g0 + _ARMIJO * np.sum(G * (Zt - Z0), axis=1)
        rows = i[accept]
        Z[rows], g[rows], Gz[rows] = Zt[accept], gt[accept], Gt[accept][:, hid]
        t = np.flatnonzero(~accept)
        if t.size:
            k = _MAX_HALVINGS - 1
            alpha = 0.5 ** np.arange(1, _MAX_HALVINGS)
            Zs = np.clip(Z0[t, None] + alpha[:, None] * d[t, None], lo, hi)  # (T, k, m)
            gs = self._quiet("level", self._assemble(np.repeat(P[t], k, axis=0),
                                                      Zs.reshape(t.size * k, -1))).reshape(-1, k)
            ok = gs <= g0[t, None] + _ARMIJO * np.sum(G[t, None] * (Zs - Z0[t, None]), axis=2)
            found = ok.any(axis=1)
            t, first = t[found], np.argmax(ok[found], axis=1)
            Z[i[t]], g[i[t]], Gz[i[t]] = Zs[found, first], gs[found, first], np.nan
            accept[t] = True
        return accept


def _bfgs(H: FloatArray, s: FloatArray, y: FloatArray) -> FloatArray:
    """BFGS update of the Hessian models H (N, m, m) by steps s and gradient changes y.

    ``H + y yᵀ/(yᵀs) - H s sᵀ H/(sᵀH s)``; NaN (difference afresh) where the
    curvature condition fails (also for a zero step or an unknown H).
    """
    Hs = np.einsum("nij,nj->ni", H, s)
    sHs = np.sum(s * Hs, axis=1)
    ys = np.sum(y * s, axis=1)
    with np.errstate(all="ignore"):
        out = (H + np.einsum("ni,nj->nij", y, y) / ys[:, None, None]
               - np.einsum("ni,nj->nij", Hs, Hs) / sHs[:, None, None])
    good = (sHs > 0) & (ys > 0)
    return np.where(good[:, None, None], out, np.nan)


def _decrement(H: FloatArray, G: FloatArray, held: NDArray[np.bool_]) -> FloatArray:
    """Newton decrement ``Gᵀ |H|⁻¹ G`` (inf where H is unknown), shape (N,)."""
    dec = np.full(G.shape[0], np.inf)
    known = np.all(np.isfinite(H), axis=(1, 2))
    if known.any():
        d = _newton_direction(H[known], G[known], held[known])
        dec[known] = -np.sum(G[known] * d, axis=1)
    return dec


def _newton_direction(H: FloatArray, G: FloatArray, held: NDArray[np.bool_]) -> FloatArray:
    """Saddle-free Newton direction ``-|H_f|⁻¹ G`` on the free variables, (N, m).

    ``|H_f|`` has the absolute eigenvalues of the Hessian restricted to the
    free variables (floored relative to the largest), so the direction
    descends wherever ``G ≠ 0``; held variables get zero.
    """
    m = G.shape[1]
    free = ~held
    mask = free[:, :, None] & free[:, None, :]
    Hf = np.where(mask, H, 0.0) + np.where(held, 1.0, 0.0)[:, :, None] * np.eye(m)
    lam, V = np.linalg.eigh(Hf)
    lam = np.abs(lam)
    lam = np.maximum(lam, _EIG_FLOOR * lam.max(axis=1, keepdims=True) + 1e-300)
    d = -np.einsum("nij,nj->ni", V, np.einsum("nji,nj->ni", V, G) / lam)
    return np.where(held, 0.0, d)


def _crossed(L: FloatArray, known: NDArray[np.bool_], filled: NDArray[np.bool_],
             iv: NDArray[np.intp], iu: NDArray[np.intp]) -> NDArray[np.bool_]:
    """Cells of the grid ``iv × iu`` (node indices of L) the zero level crosses.

    A cell is crossed when some of its known values (its nodes and those on
    its edges and inside, at any level; NaN ignored) are ``<= 0`` and others
    ``> 0``, or when it holds a point of the set (`filled`) and its known
    values are all ``> 0``.
    """
    outside = _block_count(known & (L > 0), iv, iu) > 0
    inside = _block_count(known & (L <= 0), iv, iu) > 0
    return outside & (filled | inside)


def _block_count(B: NDArray[np.bool_], iv: NDArray[np.intp], iu: NDArray[np.intp]
                 ) -> NDArray[np.intp]:
    """True entries of B in each cell ``[iv[a], iv[a+1]] × [iu[b], iu[b+1]]`` (bounds included).

    By the summed-area table of B: one pass, whatever the number of cells.
    """
    S = np.zeros((B.shape[0] + 1, B.shape[1] + 1), np.intp)
    np.cumsum(np.cumsum(B, axis=0), axis=1, out=S[1:, 1:])
    r0, r1, c0, c1 = iv[:-1, None], iv[1:, None] + 1, iu[None, :-1], iu[None, 1:] + 1
    return S[r1, c1] - S[r0, c1] - S[r1, c0] + S[r0, c0]


def _cells_with(points: FloatArray, ys: FloatArray, xs: FloatArray) -> NDArray[np.bool_]:
    """Cells of the grid ``ys × xs`` holding at least one of the points (x, y)."""
    cells = np.zeros((ys.size - 1, xs.size - 1), bool)
    inside = ((points[:, 0] >= xs[0]) & (points[:, 0] <= xs[-1])
              & (points[:, 1] >= ys[0]) & (points[:, 1] <= ys[-1]))
    a = np.clip(np.searchsorted(ys, points[inside, 1], side="right") - 1, 0, ys.size - 2)
    b = np.clip(np.searchsorted(xs, points[inside, 0], side="right") - 1, 0, xs.size - 2)
    cells[a, b] = True
    return cells


def _every(n: int, step: int) -> NDArray[np.intp]:
    """Every `step`-th index of ``range(n)`` and the last one: nested for steps 2^k."""
    return np.unique(np.append(np.arange(0, n, step), n - 1))
