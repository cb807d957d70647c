"""The set protocol: a closed set ``{x : g(x) <= 0}`` and its generic answers.

Section 4 of the paper describes a set as ``S = {z : g(z) <= 0}`` with ``g``
in C¹; the reachable sets are obtained by fitting ``g`` with Koopman
eigenfunctions.  Every set here is such a sublevel set: it evaluates ``g``
and its gradient on batches of points, tests membership, gives a bounding
box and draws points uniformly from its interior or on its boundary
``g = 0``.  `Set` also answers the questions the rest of the package asks
of a set (support, boundary and anchor points, closed-form projections,
volume) with generic defaults that a set type overrides where it knows
better, so that nothing outside a set type branches on its class.

Points are rows: a batch ``X`` has shape ``(N, ndim)``; a single point of
shape ``(ndim,)`` is treated as ``(1, ndim)``.  The objects are immutable:
their arrays are read-only copies of the arguments.
"""

from __future__ import annotations

import abc
import json
import operator
import os
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._rows import row_norm
from .._typing import FloatArray, SeedLike, as_rng, check_count
from ..config import defaults
from .projection import HiddenMinimization
from .sampling import COVER_BELOW_FILL, COVER_CANDIDATES, COVER_PILOT, covered_rejection, rejection
from .support import Output, as_output, maximize_output

__all__ = ["Set", "ProjectedSet"]

#: Newton projection onto ``g = 0``: tolerance (relative to ``max(1, |g(x0)|)``),
#: iterations per round, rounds of redrawing the points that failed.
_BOUNDARY_TOL = 1e-12
_NEWTON_ITERS = 60
_NEWTON_ROUNDS = 10
#: Format tag of the files `Set.save` writes.
FORMAT = "koopreach.set/1"
#: States per batch of `Set.volume` (bounds its memory).
_VOLUME_CHUNK = 2**16


class Set(abc.ABC):
    """A closed set ``S = {x : g(x) <= 0}`` given by a level function ``g``.

    To implement a new set, subclass `Set` and provide:

    ndim : int
        The dimension of the space, as an attribute or a property.
    level(X) -> ndarray, shape (N,)
        The level function ``g`` at the rows of ``X``: ``g <= 0`` exactly on
        the set, ``g = 0`` on its boundary, C¹ (or at least Lipschitz, see
        `Box`).  The scale of ``g`` matters: `sample_boundary` projects to
        ``|g| <= 1e-12`` and Koopman fits approximate ``g`` in the sup norm,
        so a dimensionless ``g`` of order one on the set is best.
    gradient(X) -> ndarray, shape (N, ndim)
        The gradient of ``g`` at the rows of ``X``.
    bounds() -> (lower, upper)
        A box containing the set, two finite arrays of shape ``(ndim,)``.

    Both ``level`` and ``gradient`` should start with ``X =
    self._check_points(X)`` so that every set validates and reshapes its
    input in the same way.

    The base class derives from these `contains`, `sample` (rejection in
    ``bounds()``, so a tight box is faster) and `sample_boundary` (Newton
    projection onto ``g = 0``).  Override `sample` and `sample_boundary`
    where exact samplers are known, as `Ball`, `Box` and `Ellipsoid` do.
    Subclasses should be immutable.
    """

    ndim: int
    #: Whether `sample_boundary` is uniform in surface area (exact samplers).
    uniform_boundary: bool = False

    @abc.abstractmethod
    def level(self, X: ArrayLike) -> FloatArray:
        """Evaluate the level function ``g``.

        Parameters
        ----------
        X : array_like, shape (N, ndim) or (ndim,)
            Points, one per row.

        Returns
        -------
        ndarray, shape (N,)
            ``g`` at the points; ``<= 0`` inside the set.
        """

    @abc.abstractmethod
    def gradient(self, X: ArrayLike) -> FloatArray:
        """Evaluate the gradient of the level function ``g``.

        Parameters
        ----------
        X : array_like, shape (N, ndim) or (ndim,)
            Points, one per row.

        Returns
        -------
        ndarray, shape (N, ndim)
            ``∇g`` at the points, one per row.
        """

    def level_and_gradient(self, X: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Evaluate the level function ``g`` and its gradient together.

        The default calls `level` and `gradient`; a set whose two share their
        costly part (a `koopreach.ReachableSet`'s flow map) overrides it.  A
        subclass that changes `level` or `gradient` of such a set type must
        override this method too (or restore the default by calling both).

        Parameters
        ----------
        X : array_like, shape (N, ndim) or (ndim,)
            Points, one per row.

        Returns
        -------
        g : ndarray, shape (N,)
            As `level`.
        G : ndarray, shape (N, ndim)
            As `gradient`.
        """
        return self.level(X), self.gradient(X)

    @abc.abstractmethod
    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Return a box containing the set.

        Returns
        -------
        lower, upper : ndarray, shape (ndim,)
            Finite corners of the box.
        """

    def _check_points(self, X: ArrayLike) -> FloatArray:
        """Return ``X`` as a float array of shape ``(N, ndim)``.

        Parameters
        ----------
        X : array_like, shape (N, ndim) or (ndim,)
            Points, one per row; a 1-D array is a single point.

        Returns
        -------
        ndarray, shape (N, ndim)
            The points (not a copy when ``X`` already is such an array).

        Raises
        ------
        ValueError
            If ``X`` has another shape or is not numeric.
        """
        raw = np.asarray(X)
        # numpy would read "0.1" and True as numbers; koopreach refuses them
        # (as it refuses t="1").
        if raw.dtype.kind in "bUS":
            raise ValueError(f"X must be an array of numbers, got {X!r:.80} ({raw.dtype})")
        try:
            X = raw.astype(float, copy=False)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"X must be an array of numbers, got {X!r:.80}: {exc}") from None
        if X.ndim == 1 and X.shape[0] == self.ndim:
            return X.reshape(1, self.ndim)
        if X.ndim != 2 or X.shape[1] != self.ndim:
            raise ValueError(
                f"X must have shape (N, {self.ndim}) or ({self.ndim},), got {X.shape}")
        return X

    def _untrusted_near(self, X: FloatArray, g: FloatArray, ok: NDArray[np.bool_]
                        ) -> NDArray[np.bool_]:
        """Rows of X not `ok` answered inside, or at or near the set inside `bounds`.

        Near: level <= ``query.trust_level``.  Where a fitted set's level
        decides membership but rests on an untrusted evaluation: the states
        its `AccuracyWarning` counts.  An untrusted inside answer counts
        wherever it is (`bounds` is a sample's extent, not a bound).
        """
        lo, hi = self.bounds()
        with np.errstate(invalid="ignore"):
            near = (g <= 0.0) | ((g <= defaults["query.trust_level"])
                                 & np.all((X >= lo) & (X <= hi), axis=1))
        return near & ~ok

    def contains(self, X: ArrayLike) -> NDArray[np.bool_]:
        """Test membership, ``g(x) <= 0``.

        Parameters
        ----------
        X : array_like, shape (N, ndim) or (ndim,)
            Points, one per row.

        Returns
        -------
        ndarray of bool, shape (N,)
            Whether each point lies in the (closed) set; False where ``g`` is NaN.
        """
        return self.level(X) <= 0.0

    def __contains__(self, x: ArrayLike) -> bool:
        """``x in S`` for one state x of shape ``(ndim,)``; see `contains`."""
        x = np.asarray(x, dtype=float)
        if x.shape != (self.ndim,):
            raise ValueError(f"x in S needs one state of shape ({self.ndim},), got {x.shape}; "
                             "use S.contains(X) for a batch")
        return bool(self.contains(x)[0])

    @property
    def state_labels(self) -> tuple[str, ...] | None:
        """Names of the coordinates (a system's state names), or None when unnamed."""
        return None

    @property
    def state_units(self) -> tuple[str, ...] | None:
        """Units of the coordinates (e.g. ``"m"``, ``"m/s"``), or None when unknown."""
        return None

    def dims_of(self, dims: Sequence[int | str]) -> tuple[int, ...]:
        """Coordinate indices of `dims`, given as integers or as `state_labels` names.

        Parameters
        ----------
        dims : sequence of int or str
            Distinct coordinates, in ``[0, ndim)`` or named.

        Returns
        -------
        tuple of int

        Raises
        ------
        ValueError
            If an entry is not a valid index or a known name, or repeats.
        """
        if isinstance(dims, str | int | np.integer):
            raise ValueError(f"dims must be a sequence of integers or state names, got {dims!r}")
        try:
            items = list(dims)
        except TypeError:
            raise ValueError(f"dims must be a sequence of integers, got {dims!r}") from None
        labels = self.state_labels
        out = []
        for d in items:
            if isinstance(d, str):
                if labels is None or d not in labels:
                    raise ValueError(f"dims: unknown state name {d!r} (state names: {labels})")
                out.append(labels.index(d))
                continue
            if isinstance(d, bool | np.bool_):
                raise ValueError(f"dims must hold integers or state names, got {d!r} in "
                                 f"{dims!r}")
            try:
                out.append(operator.index(d))
            except TypeError:
                raise ValueError(f"dims must hold integers or state names, got {d!r} in "
                                 f"{dims!r}") from None
        if not out:
            raise ValueError("dims must not be empty")
        if len(set(out)) != len(out):
            raise ValueError(f"dims must not repeat coordinates, got {out}")
        if min(out) < 0 or max(out) >= self.ndim:
            raise ValueError(f"dims must lie in [0, {self.ndim}) for a set of dimension "
                             f"{self.ndim}, got {out}")
        return tuple(out)

    def projection(self, dims: Sequence[int | str]) -> ProjectedSet:
        """Project the set onto the coordinates `dims`.

        Parameters
        ----------
        dims : sequence of int or str
            The coordinates kept, distinct, in ``[0, ndim)`` or by state
            name (`state_labels`), in the order of the projected axes.

        Returns
        -------
        ProjectedSet
            ``{x[dims] : x in the set}``, level ``min over the other coordinates of g``.
        """
        return ProjectedSet(self, self.dims_of(dims))

    def support(self, c: ArrayLike | Callable[[FloatArray], ArrayLike],
                return_state: bool = False) -> float | tuple[float, FloatArray]:
        """Largest value of an output over the set: linear ``cᵀx`` or any ``g(x)``.

        The default maximizes the output subject to ``g(x) <= 0`` by SLSQP
        from the best samples (`koopreach.sets.support`): a lower bound of
        the exact support, which a local search cannot prove global.  Set
        types with a closed form (`Ball`, `Box`, `Ellipsoid`, linear outputs)
        override `maximize`, and reachable sets search over their base set.

        Parameters
        ----------
        c : array_like, shape (ndim,), or callable
            The output's coefficients (output units per state unit), or a
            function mapping states (N, ndim) to outputs (N,).
        return_state : bool
            Also return a maximizing state (default False).

        Returns
        -------
        float, or (float, ndarray of shape (ndim,)) if `return_state`
        """
        value, state = self.maximize(as_output(c, self))
        return (value, state) if return_state else value

    def maximize(self, out: Output) -> tuple[float, FloatArray]:
        """The largest value of `out` over the set and a state attaining it (see `support`)."""
        return maximize_output(self, out)

    def maximize_shifted(self, out: Output, margin: float) -> tuple[float, FloatArray] | None:
        """`maximize` over ``{level <= margin}`` where the set knows a better route, else None.

        Reachable sets search their base set's ``{g <= margin}``; the default
        has no better route than the generic search over the shifted set.
        """
        return None

    def sample_shifted(self, n: int, margin: float, seed: SeedLike = 0) -> FloatArray | None:
        """`sample` of ``{level <= margin}`` where the set knows an exact route, else None.

        Reachable sets push their base set's ``{g <= margin}`` forward; the
        default has no such route (`LevelShift.sample` then draws by itself).
        """
        return None

    def support_witness(self, c: ArrayLike | Callable[[FloatArray], ArrayLike]
                        ) -> tuple[float, FloatArray, dict[str, float]]:
        """The support in direction c, a state attaining it, and its parameter values.

        The parameter values are those the attaining state was reached with
        (a reachable set's ``params``, a union's member's); empty for a
        plain set.

        Parameters
        ----------
        c : array_like, shape (ndim,)
            The output's coefficients.

        Returns
        -------
        value : float
        state : ndarray, shape (ndim,)
        params : dict
        """
        value, state = self.maximize(as_output(c, self))
        return value, state, dict(getattr(self, "params", None) or {})

    def optimizer_constraints(self) -> dict[str, Any]:
        """Keyword arguments of `scipy.optimize.minimize` (SLSQP) keeping a state in the set.

        The default is the constraint ``g(x) <= 0``; a box returns bounds.
        """
        return {"constraints": [{"type": "ineq", "fun": lambda x: -self.level(x),
                                 "jac": lambda x: -self.gradient(x)}]}

    def boundary_points(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """States on the boundary, as cheaply as the set allows (not necessarily uniform).

        The default is `sample_boundary`; a reachable set pushes its base
        set's boundary forward instead, and may return fewer than `n` rows
        (those whose flow map failed are dropped).

        Parameters
        ----------
        n : int
            Number of states, ``>= 0``.
        seed : int, numpy.random.Generator or None
            Seed of the samples.

        Returns
        -------
        ndarray, shape (m, ndim), m <= n
        """
        return self.sample_boundary(n, seed=seed)

    def anchor_points(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """States inside the set that start searches (projections), not necessarily uniform.

        The default is `sample`; a reachable set maps interior and boundary
        states of its base set instead.

        Parameters
        ----------
        n : int
            Number of states, ``>= 1``.
        seed : int, numpy.random.Generator or None
            Seed of the samples.

        Returns
        -------
        ndarray, shape (m, ndim), m <= n
        """
        return np.asarray(self.sample(n, seed=seed), dtype=float)

    def level_slack(self, X: ArrayLike, radius: float) -> FloatArray | None:
        """A bound on how far the level can change within `radius` of each state.

        ``|g(x') − g(x)| <= slack(x)`` for every ``x'`` with ``|x' − x| <= radius``
        (Euclidean norm, state units).  A membership query that knows its
        states only to within `radius` (the inverse guess of a flow map) then
        decides the rows with ``|g(x)| > slack(x)`` without refining them.
        The default holds for a quadratic level (`quadratic_form`):
        ``2 |M(x − c)| ρ + ‖M‖₂ ρ²`` (tight for a ball); None where no bound
        is known (every row is refined).  A set type that knows a bound (a
        Lipschitz constant of its level) may override it.

        Parameters
        ----------
        X : array_like, shape (N, ndim) or (ndim,)
            Points, one per row.
        radius : float
            The uncertainty ρ >= 0 of each point (state units).

        Returns
        -------
        ndarray, shape (N,), or None
        """
        form = self.quadratic_form()
        if form is None:
            return None
        c, M = form
        D = self._check_points(X) - c
        return (2.0 * radius * row_norm(D @ M)
                + float(np.linalg.norm(M, 2)) * radius**2)

    def quadratic_form(self) -> tuple[FloatArray, FloatArray] | None:
        """``(c, M)`` when the level is exactly ``(x − c)ᵀM(x − c) − 1``, else None.

        Projections use it for a closed-form minimizer over the hidden
        coordinates.  The default is None (no closed form).
        """
        return None

    def to_record(self, prefix: str, arrays: dict[str, FloatArray]) -> dict[str, Any]:
        """Describe the set for `save`: JSON metadata, its arrays added to `arrays`.

        Set types defined by arrays override this and the classmethod
        `from_record`; the default raises TypeError (a level function that is
        code cannot be saved without pickle).

        Parameters
        ----------
        prefix : str
            Prefix of the keys of this set's arrays.
        arrays : dict
            Arrays of the file, to add to.

        Returns
        -------
        dict
            JSON-serializable metadata with the set's ``kind``.
        """
        raise TypeError(f"cannot save a set of type {type(self).__name__}: it is not "
                        "described by arrays (Ball, Box, Ellipsoid and ReachableSet are)")

    @classmethod
    def from_record(cls, meta: dict[str, Any], prefix: str, arrays: Any,
                    load: Callable[[dict, str, Any], Set]) -> Set:
        """Rebuild a set from `to_record`'s output; `load` rebuilds nested sets."""
        raise TypeError(f"{cls.__name__} cannot be loaded from a file")

    def save(self, path: str | os.PathLike) -> None:
        """Write the set to `path`, a portable ``.npz`` (no pickle); read it with `koopreach.load`.

        Parameters
        ----------
        path : str or path-like
            The file (numpy adds ``.npz`` when missing).

        Raises
        ------
        TypeError
            If the set (or its base set) is defined by code, not by arrays.
        """
        arrays: dict[str, FloatArray] = {}
        meta = {"format": FORMAT, "set": self.to_record("set", arrays)}
        np.savez(path, meta=np.array(json.dumps(meta)), **arrays)

    def volume(self, n: int = 100_000, seed: SeedLike = 0) -> tuple[float, float]:
        """Monte Carlo estimate of the set's volume and its standard error.

        ``n`` uniform states in ``bounds()``; with the fraction ``p`` inside
        and the box volume ``V``, the estimate is ``pV`` and its standard
        error ``V sqrt(p(1 − p)/n)`` (binomial).  Sets with a closed form
        override it (standard error 0).

        Parameters
        ----------
        n : int
            Number of states, ``>= 1`` (default 100 000).
        seed : int, numpy.random.Generator or None
            Seed of the states.

        Returns
        -------
        volume, standard_error : float
            In the product of the coordinates' units.
        """
        n = check_count(n, "n", 1)
        rng = as_rng(seed)
        lower, upper = (np.asarray(b, dtype=float) for b in self.bounds())
        box = float(np.prod(upper - lower))
        inside = 0
        for a in range(0, n, _VOLUME_CHUNK):  # chunks bound the memory
            m = min(_VOLUME_CHUNK, n - a)
            inside += int(np.count_nonzero(self.contains(rng.uniform(lower, upper,
                                                                      (m, self.ndim)))))
        p = inside / n
        return p * box, box * float(np.sqrt(p * (1.0 - p) / n))

    def sample(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """Draw points uniformly from the set.

        The default is rejection sampling: uniform proposals in ``bounds()``
        are kept where `contains` holds, in vectorized batches.

        Parameters
        ----------
        n : int
            Number of points, ``>= 0``.
        seed : int, numpy.random.Generator or None
            Seed of `numpy.random.default_rng`; the same seed gives the same points.

        Returns
        -------
        ndarray, shape (n, ndim)
            The points.

        Raises
        ------
        RuntimeError
            If the set fills so little of ``bounds()`` that more than
            ``max(1e7, 100 n)`` proposals would be needed.
        """
        n = check_count(n)
        rng = as_rng(seed)
        lower, upper = self._sampling_bounds()

        def propose(batch: int) -> FloatArray:
            X = rng.uniform(lower, upper, size=(batch, self.ndim))
            return X[self.contains(X)]

        return rejection(n, self.ndim, propose, f"{self!r} in its bounds()")

    def _covered_sample(self, n: int, seed: SeedLike,
                        candidates: Callable[[int, np.random.Generator], list[FloatArray]]
                        ) -> FloatArray:
        """`sample` by rejection from balls around ``candidates(COVER_CANDIDATES, rng)``.

        The candidates come in groups, each with balls of its own radius
        (`covered_rejection`).  Used only where the set fills less than
        ``COVER_BELOW_FILL`` of its `bounds` (a pilot of ``COVER_PILOT``
        uniform draws there): a fuller box is cheaper to sample directly (a
        shifted ball: 2 ms against 1 s).  By rejection in `bounds`
        (`Set.sample`) there, and where the balls cannot be made to cover
        the set.
        """
        n = check_count(n)
        if n == 0:
            return np.empty((0, self.ndim))
        rng = as_rng(seed)
        lower, upper = self._sampling_bounds()
        found = None
        pilot = rng.uniform(lower, upper, (COVER_PILOT, self.ndim))
        if np.mean(self.contains(pilot)) < COVER_BELOW_FILL:
            found = covered_rejection(n, candidates(COVER_CANDIDATES, rng), self.contains,
                                      (lower, upper), rng, repr(self))
        return Set.sample(self, n, seed=rng) if found is None else found

    def _sampling_bounds(self) -> tuple[FloatArray, FloatArray]:
        """`bounds` as float arrays; ValueError where they are not finite (nothing to sample)."""
        lower, upper = (np.asarray(b, dtype=float) for b in self.bounds())
        if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
            raise ValueError(f"bounds() must be finite to sample, got ({lower}, {upper})")
        return lower, upper

    def sample_boundary(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """Draw points on the boundary ``g = 0``.

        The default draws interior points with `sample` and moves each along
        the gradient by Newton steps ``x <- x - g(x) ∇g(x) / |∇g(x)|²`` until
        ``|g(x)| <= 1e-12 max(1, |g(x0)|)``; points where this fails (a
        vanishing gradient, no convergence) are redrawn.  The result lies on
        ``g = 0`` but is not uniform on the boundary for a general ``g``: its
        density depends on how the gradient lines carry interior points
        outward.  For a non-convex ``g`` a step may also land on a distant
        part of ``g = 0``.

        Parameters
        ----------
        n : int
            Number of points, ``>= 0``.
        seed : int, numpy.random.Generator or None
            Seed of `numpy.random.default_rng`; the same seed gives the same points.

        Returns
        -------
        ndarray, shape (n, ndim)
            The points.

        Raises
        ------
        RuntimeError
            If the projection keeps failing, or `sample` does.
        """
        n = check_count(n)
        rng = as_rng(seed)
        chunks = [np.empty((0, self.ndim))]
        count = 0
        for _ in range(_NEWTON_ROUNDS):
            if count >= n:
                break
            projected = self._project(self.sample(n - count, seed=rng))
            chunks.append(projected)
            count += len(projected)
        if count < n:
            raise RuntimeError(
                f"Newton projection onto g = 0 failed for {n - count} of {n} points of {self!r}")
        return np.concatenate(chunks)[:n]

    def _project(self, X: FloatArray, iterations: int = _NEWTON_ITERS) -> FloatArray:
        """Newton-project the rows of ``X`` onto ``g = 0`` (at most `iterations` steps); drop
        the failures."""
        X = X.copy()
        g, G = self.level_and_gradient(X)  # each step's gradient comes with its level
        tol = _BOUNDARY_TOL * np.maximum(1.0, np.abs(g))
        # Written as "not converged" so that NaN values stay active; steps that
        # divide by a zero gradient give non-finite points, which never pass
        # the test and are dropped.
        active = ~(np.abs(g) <= tol)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for _ in range(iterations):
                idx = np.flatnonzero(active)
                if idx.size == 0:
                    break
                X[idx] -= (g[idx] / np.sum(G[idx] * G[idx], axis=1))[:, None] * G[idx]
                g[idx], G[idx] = self.level_and_gradient(X[idx])
                active[idx] = ~(np.abs(g[idx]) <= tol[idx])
        return X[~active & np.all(np.isfinite(X), axis=1)]


class ProjectedSet(HiddenMinimization, Set):
    r"""The projection of a set onto some of its coordinates.

    A point ``p`` (shape ``(len(dims),)``) is inside when some state ``x`` of
    `set` has ``x[dims] = p``.  The level function is the minimum of the
    set's level over the hidden coordinates ``z`` (those not in `dims`),
    within the hidden part ``[l_h, u_h]`` of ``set.bounds()``:

    .. math::

        g_d(p) = \min_{l_h \le z \le u_h} g(p \oplus z), \qquad
        \nabla g_d(p) = \nabla_d g(p \oplus z^*(p)),

    the gradient by the envelope theorem at the minimizer ``z*``.  Both are
    exact for a convex ``g`` (an ellipsoid's projection is the ellipse
    ``(p - c_d)ᵀ ((M⁻¹)_{dd})⁻¹ (p - c_d) <= 1``) up to the tolerance below.

    The minimum is found for all query points at once.  Starting points are
    the hidden coordinates of points of the set (anchors) nearest to ``p`` in
    the projected plane (a `scipy.spatial.cKDTree` on coordinates scaled by
    the box): the set's `Set.anchor_points` (for a `ReachableSet`, images of
    interior and boundary samples of its base set under its flow map, which
    lie in the set by construction; for other sets, `Set.sample`).  Where the
    set has a `Set.quadratic_form` (balls, ellipsoids) the minimizer is in
    closed form instead.  The best of
    `n_starts` starts (lowest level) is refined by bound-constrained Newton
    steps (Hessian by forward differences of ``∇g`` at the first step, BFGS
    updates after; absolute eigenvalues so that every step descends;
    variables held at a bound where the gradient pushes outward) with an
    Armijo backtracking line search, until the Newton decrement is below
    1e-10.  The result is a local minimum; a point of a
    fibre ``{z : p ⊕ z ∈ S}`` with several components may be classified by a
    component that is not the lowest, but never as inside when no start
    reaches ``g <= 0``.

    `AccuracyWarning` of a reachable set is silenced on the trial states of
    the search; ``g`` is evaluated once more, warnings enabled, at the
    minimizers whose level is ``<= 0.1`` (the ±5 % shell of a ball-shaped set,
    where membership is decided), so it is issued when such a value rests on
    untrusted states.

    Parameters
    ----------
    set : Set
        The set to project, of dimension ``set.ndim``.
    dims : sequence of int or str
        The coordinates kept, in the order of the projected axes: distinct
        integers in ``[0, set.ndim)`` or state names (`Set.state_labels`), at
        least one.
    n_anchors : int, optional
        Number of anchor points (default 2000): more gives closer starts.
    n_starts : int, optional
        Anchors screened per query point (default 4).
    seed : int, numpy.random.Generator or None, optional
        Seed of the anchor sampling (default 0).

    Attributes
    ----------
    set : Set
        The projected set.
    dims : tuple of int
        The kept coordinates.
    hidden : tuple of int
        The coordinates minimized over, in increasing order.

    Raises
    ------
    ValueError
        If `dims` is empty, has repeated entries, non-integers or entries
        outside ``[0, set.ndim)``, or `n_anchors` or `n_starts` is not positive.
    TypeError
        If `set` is not a `Set`.

    Examples
    --------
    >>> import koopreach as kr
    >>> disc = kr.Ball([0.0, 0.0, 0.0], 1.0).projection((0, 2))
    >>> disc.contains([[0.6, 0.6], [0.8, 0.8]]).tolist()
    [True, False]
    """
