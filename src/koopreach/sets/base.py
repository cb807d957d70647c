"""Initial and target sets given by a level function.

Section 4 of the paper describes a set as ``S = {z : g(z) <= 0}`` with ``g``
in C¹; the reachable sets are obtained by fitting ``g`` with Koopman
eigenfunctions.  Every set here is such a sublevel set: it evaluates ``g``
and its gradient on batches of points, tests membership, gives a bounding
box and draws points uniformly from its interior or on its boundary
``g = 0``.

Points are rows: a batch ``X`` has shape ``(N, ndim)``; a single point of
shape ``(ndim,)`` is treated as ``(1, ndim)``.  The objects are immutable:
their arrays are read-only copies of the arguments.
"""

from __future__ import annotations

import abc
import dataclasses
import operator
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_triangular

if TYPE_CHECKING:
    from ..sets.projection import ProjectedSet

__all__ = ["Set", "Ball", "Box", "Ellipsoid", "LevelSet"]

FloatArray = NDArray[np.float64]
#: Anything `numpy.random.default_rng` accepts; a Generator is used as is.
SeedLike = int | np.random.Generator | None

#: Smallest and largest batch of proposals in rejection sampling.
_MIN_BATCH = 1024
_MAX_BATCH = 2**18
#: Rejection sampling gives up when more proposals than
#: ``max(_MAX_DRAWS, _MAX_DRAWS_PER_POINT * n)`` would be needed.
_MAX_DRAWS = 10**7
_MAX_DRAWS_PER_POINT = 100
#: Newton projection onto ``g = 0``: tolerance (relative to ``max(1, |g(x0)|)``),
#: iterations per round, rounds of redrawing the points that failed.
_BOUNDARY_TOL = 1e-12
_NEWTON_ITERS = 60
_NEWTON_ROUNDS = 10
#: Central-difference step relative to the width of the bounding box; eps^(1/3)
#: balances truncation (O(h²)) and rounding (O(eps/h)) errors.
_FD_STEP = float(np.finfo(float).eps) ** (1 / 3)


def _readonly(a: FloatArray) -> FloatArray:
    a.flags.writeable = False
    return a


def _as_vector(value: ArrayLike, name: str) -> FloatArray:
    """A read-only float copy of a non-empty finite 1-D array, or ValueError."""
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a 1-D array of numbers, got {value!r}") from None
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    return _readonly(a)


def _check_count(n: int) -> int:
    try:
        n = operator.index(n)
    except TypeError:
        raise ValueError(f"n must be a non-negative integer, got {n!r}") from None
    if n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n}")
    return n


def _unit_vectors(rng: np.random.Generator, n: int, ndim: int) -> FloatArray:
    """``n`` points uniform on the unit sphere (normalized Gaussians)."""
    U = rng.standard_normal((n, ndim))
    return U / np.linalg.norm(U, axis=1, keepdims=True)


def _unit_ball(rng: np.random.Generator, n: int, ndim: int) -> FloatArray:
    """``n`` points uniform in the unit ball: radius U^(1/ndim) makes the
    radial density proportional to ``r^(ndim-1)``."""
    radii = rng.uniform(size=(n, 1)) ** (1.0 / ndim)
    return radii * _unit_vectors(rng, n, ndim)


def _rejection(n: int, ndim: int, propose: Callable[[int], FloatArray], what: str) -> FloatArray:
    """Collect ``n`` accepted points from ``propose(batch)`` in batches.

    ``propose(batch)`` draws ``batch`` proposals and returns the accepted
    ones.  Batch sizes follow the acceptance rate observed so far; the
    estimate ``(accepted + 1) / (drawn + 1)`` is optimistic, so the
    RuntimeError is raised only when even it predicts too many proposals.
    """
    chunks = [np.empty((0, ndim))]
    count = drawn = 0
    budget = max(_MAX_DRAWS, _MAX_DRAWS_PER_POINT * n)
    while count < n:
        rate = (count + 1) / (drawn + 1)
        if drawn + (n - count) / rate > budget:
            raise RuntimeError(
                f"rejection sampling of {what} is hopeless: {count} of {drawn} proposals "
                f"accepted, about {(n - count) / rate:.3g} more would be needed")
        batch = int(min(_MAX_BATCH, max(_MIN_BATCH, 1.1 * (n - count) / rate)))
        accepted = propose(batch)
        chunks.append(accepted)
        count += len(accepted)
        drawn += batch
    return np.concatenate(chunks)[:n]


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
            If ``X`` has another shape.
        """
        X = np.asarray(X, dtype=float)
        if X.ndim == 1 and X.shape[0] == self.ndim:
            return X.reshape(1, self.ndim)
        if X.ndim != 2 or X.shape[1] != self.ndim:
            raise ValueError(
                f"X must have shape (N, {self.ndim}) or ({self.ndim},), got {X.shape}")
        return X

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

    def projection(self, dims: Sequence[int]) -> ProjectedSet:
        """Project the set onto the coordinates `dims`.

        Parameters
        ----------
        dims : sequence of int
            The coordinates kept, distinct, in ``[0, ndim)``, in the order of
            the projected axes.

        Returns
        -------
        ProjectedSet
            ``{x[dims] : x in the set}``, level ``min over the other coordinates of g``.
        """
        from ..sets.projection import ProjectedSet  # projection imports this module

        return ProjectedSet(self, dims)

    def support(self, c: ArrayLike, return_state: bool = False
                ) -> float | tuple[float, FloatArray]:
        """Largest value of the linear output ``cᵀx`` over the set.

        See `koopreach.safety.support` (exact for balls, boxes and
        ellipsoids, numeric otherwise).

        Parameters
        ----------
        c : array_like, shape (ndim,)
            The output's coefficients.
        return_state : bool
            Also return a maximizing state (default False).

        Returns
        -------
        float, or (float, ndarray of shape (ndim,)) if `return_state`
        """
        from ..analysis.safety import support  # safety imports this module

        return support(self, c, return_state)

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
        n = _check_count(n)
        rng = np.random.default_rng(seed)
        lower, upper = (np.asarray(b, dtype=float) for b in self.bounds())
        if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
            raise ValueError(f"bounds() must be finite to sample, got ({lower}, {upper})")

        def propose(batch: int) -> FloatArray:
            X = rng.uniform(lower, upper, size=(batch, self.ndim))
            return X[self.contains(X)]

        return _rejection(n, self.ndim, propose, f"{self!r} in its bounds()")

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
        n = _check_count(n)
        rng = np.random.default_rng(seed)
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

    def _project(self, X: FloatArray) -> FloatArray:
        """Newton-project the rows of ``X`` onto ``g = 0``; drop the failures."""
        X = X.copy()
        g = self.level(X)
        tol = _BOUNDARY_TOL * np.maximum(1.0, np.abs(g))
        # Written as "not converged" so that NaN values stay active; steps that
        # divide by a zero gradient give non-finite points, which never pass
        # the test and are dropped.
        active = ~(np.abs(g) <= tol)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for _ in range(_NEWTON_ITERS):
                idx = np.flatnonzero(active)
                if idx.size == 0:
                    break
                G = self.gradient(X[idx])
                X[idx] -= (g[idx] / np.sum(G * G, axis=1))[:, None] * G
                g[idx] = self.level(X[idx])
                active[idx] = ~(np.abs(g[idx]) <= tol[idx])
        return X[~active & np.all(np.isfinite(X), axis=1)]


class _ArrayFields:
    """Value equality, hashing and a readable repr for frozen dataclasses of arrays."""

    def _values(self) -> tuple[Any, ...]:
        return tuple(getattr(self, f.name) for f in dataclasses.fields(self) if f.compare)

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(np.array_equal(a, b) for a, b in zip(self._values(), other._values(),
                                                        strict=True))

    def __hash__(self) -> int:
        # + 0.0 turns -0.0 into 0.0, which compares equal to it.
        return hash((type(self), *((np.asarray(v, dtype=float) + 0.0).tobytes()
                                   for v in self._values())))

    def __repr__(self) -> str:
        args = ", ".join(f"{f.name}={np.asarray(getattr(self, f.name)).tolist()}"
                         for f in dataclasses.fields(self) if f.repr)
        return f"{type(self).__name__}({args})"


@dataclass(frozen=True, eq=False, repr=False)
class Ball(_ArrayFields, Set):
    """The closed Euclidean ball ``|x - c| <= r``.

    The level function is the paper's ``|x - c|² - r²`` divided by ``r²``,

        g(x) = (|x - c|² - r²) / r²,   ∇g(x) = 2 (x - c) / r²,

    dimensionless, so that tolerances and fit errors do not depend on the
    scale of the ball; ``g = -1`` at the centre.  Interior and boundary
    samples are exactly uniform.

    Parameters
    ----------
    center : array_like, shape (ndim,)
        The centre ``c``, finite.
    radius : float
        The radius ``r``, positive and finite.
    """

    center: FloatArray
    radius: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _as_vector(self.center, "center"))
        try:
            radius = float(self.radius)
        except (TypeError, ValueError):
            raise ValueError(f"radius must be a number, got {self.radius!r}") from None
        if not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"radius must be positive and finite, got {radius}")
        object.__setattr__(self, "radius", radius)

    @property
    def ndim(self) -> int:
        """The dimension of the space."""
        return self.center.shape[0]

    def level(self, X: ArrayLike) -> FloatArray:
        """Evaluate ``g(x) = (|x - c|² - r²) / r²``; see `Set.level`."""
        D = self._check_points(X) - self.center
        return np.sum(D * D, axis=1) / self.radius**2 - 1.0

    def gradient(self, X: ArrayLike) -> FloatArray:
        """Evaluate ``∇g(x) = 2 (x - c) / r²``; see `Set.gradient`."""
        return 2.0 * (self._check_points(X) - self.center) / self.radius**2

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Return the tight box ``c ± r``; see `Set.bounds`."""
        return self.center - self.radius, self.center + self.radius

    def sample(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """Draw points uniformly from the ball: direction × ``r U^(1/ndim)``.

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
        """
        rng = np.random.default_rng(seed)
        return self.center + self.radius * _unit_ball(rng, _check_count(n), self.ndim)

    def sample_boundary(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """Draw points uniformly on the sphere ``|x - c| = r`` (normalized Gaussians).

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
        """
        rng = np.random.default_rng(seed)
        return self.center + self.radius * _unit_vectors(rng, _check_count(n), self.ndim)


@dataclass(frozen=True, eq=False, repr=False)
class Box(_ArrayFields, Set):
    """The closed axis-aligned box ``lower <= x <= upper``.

    With midpoint ``m = (lower + upper) / 2`` and half-widths
    ``h = (upper - lower) / 2`` the level function is

        g(x) = max_i |x_i - m_i| / h_i - 1,

    dimensionless and equal to 0 exactly on the faces.  It is Lipschitz and
    piecewise linear but not C¹: its kinks lie on the sets where the
    maximum is attained twice (the "diagonals", including the faces' edges)
    and on the hyperplanes ``x_i = m_i``.  `gradient` returns the gradient
    ``sign(x_k - m_k) e_k / h_k`` of the active piece ``k`` (the first
    maximizer), which is the gradient almost everywhere and an element of
    the subdifferential elsewhere.  Wrap a smooth approximation in
    `LevelSet` if a C¹ function is needed.  `contains` compares with
    ``lower`` and ``upper`` directly, so membership is exact.  Interior and
    boundary samples are exactly uniform.

    Parameters
    ----------
    lower : array_like, shape (ndim,)
        The lower corner, finite.
    upper : array_like, shape (ndim,)
        The upper corner, finite and ``> lower`` in every coordinate.
    """

    lower: FloatArray
    upper: FloatArray

    def __post_init__(self) -> None:
        lower = _as_vector(self.lower, "lower")
        upper = _as_vector(self.upper, "upper")
        if upper.shape != lower.shape:
            raise ValueError(
                f"upper must have the shape of lower {lower.shape}, got {upper.shape}")
        if not np.all(upper > lower):
            raise ValueError(f"upper must exceed lower in every coordinate, got "
                             f"lower={lower.tolist()}, upper={upper.tolist()}")
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)

    @property
    def ndim(self) -> int:
        """The dimension of the space."""
        return self.lower.shape[0]

    def _scaled(self, X: ArrayLike) -> FloatArray:
        """``(x - m) / h`` for the rows of ``X``."""
        half = (self.upper - self.lower) / 2
        return (self._check_points(X) - (self.lower + half)) / half

    def level(self, X: ArrayLike) -> FloatArray:
        """Evaluate ``g(x) = max_i |x_i - m_i| / h_i - 1``; see `Set.level`."""
        return np.max(np.abs(self._scaled(X)), axis=1) - 1.0

    def gradient(self, X: ArrayLike) -> FloatArray:
        """Evaluate the gradient of the active piece of ``g``; see `Set.gradient`."""
        S = self._scaled(X)
        rows = np.arange(S.shape[0])
        k = np.argmax(np.abs(S), axis=1)
        G = np.zeros_like(S)
        G[rows, k] = np.sign(S[rows, k]) * 2 / (self.upper - self.lower)[k]
        return G

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Return the box itself; see `Set.bounds`."""
        return self.lower, self.upper

    def contains(self, X: ArrayLike) -> NDArray[np.bool_]:
        """Test ``lower <= x <= upper`` exactly; see `Set.contains`."""
        X = self._check_points(X)
        return np.all((X >= self.lower) & (X <= self.upper), axis=1)

    def sample(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """Draw points uniformly from the box.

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
        """
        rng = np.random.default_rng(seed)
        return rng.uniform(self.lower, self.upper, size=(_check_count(n), self.ndim))

    def sample_boundary(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """Draw points uniformly on the surface of the box.

        A pair of opposite faces is chosen with probability proportional to
        its area, one of the two with probability 1/2, and a point uniformly
        on it.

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
        """
        n = _check_count(n)
        rng = np.random.default_rng(seed)
        widths = self.upper - self.lower
        areas = np.array([np.prod(np.delete(widths, i)) for i in range(self.ndim)])
        axis = rng.choice(self.ndim, size=n, p=areas / areas.sum())
        on_upper = rng.integers(0, 2, size=n).astype(bool)
        X = rng.uniform(self.lower, self.upper, size=(n, self.ndim))
        X[np.arange(n), axis] = np.where(on_upper, self.upper[axis], self.lower[axis])
        return X


@dataclass(frozen=True, eq=False, repr=False)
class Ellipsoid(_ArrayFields, Set):
    """The closed ellipsoid ``(x - c)ᵀ M (x - c) <= 1``.

    The level function and its gradient are

        g(x) = (x - c)ᵀ M (x - c) - 1,   ∇g(x) = 2 M (x - c),

    with ``M`` symmetric positive definite.  With the Cholesky factor
    ``M = L Lᵀ`` the map ``u -> c + L⁻ᵀ u`` carries the unit ball onto the
    ellipsoid; being linear it preserves uniformity, which gives exact
    interior samples.  Boundary samples are exactly uniform in surface area:
    points ``u`` uniform on the unit sphere are mapped and kept with
    probability ``|L u| / ‖L‖₂``, the ratio by which the map stretches
    the area element at ``u`` (Nanson's formula), relative to its maximum.

    Parameters
    ----------
    center : array_like, shape (ndim,)
        The centre ``c``, finite.
    matrix : array_like, shape (ndim, ndim)
        The shape matrix ``M``, finite, symmetric up to a relative tolerance
        of 1e-10 (it is stored symmetrized) and positive definite.
    """

    center: FloatArray
    matrix: FloatArray
    _chol: FloatArray = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        center = _as_vector(self.center, "center")
        M = np.array(self.matrix, dtype=float)
        n = center.shape[0]
        if M.shape != (n, n):
            raise ValueError(f"matrix must have shape ({n}, {n}) to match center, got {M.shape}")
        if not np.all(np.isfinite(M)):
            raise ValueError(f"matrix must be finite, got {M.tolist()}")
        if np.max(np.abs(M - M.T)) > 1e-10 * np.max(np.abs(M)):
            raise ValueError(f"matrix must be symmetric, got {M.tolist()}")
        M = (M + M.T) / 2
        try:
            L = np.linalg.cholesky(M)
        except np.linalg.LinAlgError:
            raise ValueError(f"matrix must be positive definite, got {M.tolist()}") from None
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "matrix", _readonly(M))
        object.__setattr__(self, "_chol", _readonly(L))

    @property
    def ndim(self) -> int:
        """The dimension of the space."""
        return self.center.shape[0]

    def _from_unit(self, U: FloatArray) -> FloatArray:
        """Map rows ``u`` of the unit ball to ``c + L⁻ᵀ u``."""
        return self.center + solve_triangular(self._chol.T, U.T, lower=False).T

    def level(self, X: ArrayLike) -> FloatArray:
        """Evaluate ``g(x) = (x - c)ᵀ M (x - c) - 1``; see `Set.level`."""
        D = self._check_points(X) - self.center
        return np.einsum("ni,ij,nj->n", D, self.matrix, D) - 1.0

    def gradient(self, X: ArrayLike) -> FloatArray:
        """Evaluate ``∇g(x) = 2 M (x - c)``; see `Set.gradient`."""
        return 2.0 * (self._check_points(X) - self.center) @ self.matrix

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Return the tight box ``c ± sqrt(diag(M⁻¹))``; see `Set.bounds`."""
        # diag(M⁻¹) = diag(L⁻ᵀ L⁻¹): the squared column norms of L⁻¹.
        Linv = solve_triangular(self._chol, np.eye(self.ndim), lower=True)
        half = np.sqrt(np.sum(Linv**2, axis=0))
        return self.center - half, self.center + half

    def sample(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """Draw points uniformly from the ellipsoid, the unit ball mapped by ``L⁻ᵀ``.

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
        """
        rng = np.random.default_rng(seed)
        return self._from_unit(_unit_ball(rng, _check_count(n), self.ndim))

    def sample_boundary(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """Draw points uniformly in surface area on the ellipsoid's boundary.

        Rejection of the mapped unit sphere, see the class docstring; the
        acceptance rate is at least ``1 / sqrt(cond(M))``.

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
            If ``M`` is so ill-conditioned that the rejection is hopeless.
        """
        n = _check_count(n)
        rng = np.random.default_rng(seed)
        stretch_max = np.linalg.norm(self._chol, 2)

        def propose(batch: int) -> FloatArray:
            U = _unit_vectors(rng, batch, self.ndim)
            stretch = np.linalg.norm(U @ self._chol.T, axis=1)
            return self._from_unit(U[rng.uniform(size=batch) * stretch_max < stretch])

        return _rejection(n, self.ndim, propose, f"the boundary of {self!r}")


class LevelSet(Set):
    """The set ``{x : g(x) <= 0}`` of a user-supplied level function.

    Parameters
    ----------
    g : callable
        ``g(X)`` for ``X`` of shape ``(N, ndim)`` returns shape ``(N,)``:
        C¹, ``<= 0`` exactly on the set.  Checked on ``ndim + 1`` probe
        points in ``bounds``: the shape, and that rows are evaluated independently.
    ndim : int
        The dimension of the space, ``>= 1``.
    bounds : tuple of array_like
        ``(lower, upper)``, each of shape ``(ndim,)``, finite with
        ``lower < upper``: a box containing the set.  `sample` draws from it
        by rejection, and it sets the finite-difference steps.
    gradient : callable, optional
        ``gradient(X)`` for ``X`` of shape ``(N, ndim)`` returns ``∇g``, shape
        ``(N, ndim)``.  By default central differences with the step
        ``eps^(1/3) (upper_i - lower_i)`` in coordinate ``i``, all points and
        coordinates in one call of ``g`` with ``2 N ndim`` rows.

    Notes
    -----
    Equality is identity: two level functions cannot be compared.
    """

    def __init__(self, g: Callable[[FloatArray], ArrayLike], ndim: int,
                 bounds: tuple[ArrayLike, ArrayLike],
                 gradient: Callable[[FloatArray], ArrayLike] | None = None) -> None:
        if not callable(g):
            raise TypeError(f"g must be callable, got {g!r}")
        if gradient is not None and not callable(gradient):
            raise TypeError(f"gradient must be callable or None, got {gradient!r}")
        try:
            ndim = operator.index(ndim)
        except TypeError:
            raise ValueError(f"ndim must be a positive integer, got {ndim!r}") from None
        if ndim < 1:
            raise ValueError(f"ndim must be a positive integer, got {ndim}")
        try:
            lower, upper = bounds
        except (TypeError, ValueError):
            raise ValueError(f"bounds must be a pair (lower, upper), got {bounds!r}") from None
        lower = _as_vector(lower, "bounds[0] (lower)")
        upper = _as_vector(upper, "bounds[1] (upper)")
        if lower.shape != (ndim,) or upper.shape != (ndim,):
            raise ValueError(f"bounds must be two arrays of shape ({ndim},), got "
                             f"{lower.shape} and {upper.shape}")
        if not np.all(upper > lower):
            raise ValueError(f"bounds must have lower < upper in every coordinate, got "
                             f"({lower.tolist()}, {upper.tolist()})")
        for name, value in (("g", g), ("ndim", ndim), ("_lower", lower), ("_upper", upper),
                            ("_grad", gradient)):
            object.__setattr__(self, name, value)
        # ndim + 1 distinct probe points (never a square array): a g that
        # reduces over the wrong axis or mixes rows is caught here.
        probe = lower + (upper - lower) * np.linspace(0.25, 0.75, ndim + 1)[:, None]
        values = self.level(probe)
        rowwise = np.concatenate([self.level(x) for x in probe])
        if not np.allclose(values, rowwise, rtol=1e-10, atol=1e-12, equal_nan=True):
            raise ValueError("g must evaluate each row of X independently: g(X) differs from "
                             "its values on the single rows")
        if gradient is not None:
            self.gradient(probe)

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"{type(self).__name__} is immutable")

    def __repr__(self) -> str:
        grad = "finite differences" if self._grad is None else _name(self._grad)
        return (f"LevelSet(g={_name(self.g)}, ndim={self.ndim}, "
                f"bounds=({self._lower.tolist()}, {self._upper.tolist()}), gradient={grad})")

    def level(self, X: ArrayLike) -> FloatArray:
        """Evaluate the user's ``g``; see `Set.level`.

        Raises
        ------
        ValueError
            If ``g`` does not return shape ``(N,)``.
        """
        X = self._check_points(X)
        values = np.asarray(self.g(X), dtype=float)
        if values.shape != (X.shape[0],):
            raise ValueError(f"g must map X of shape (N, {self.ndim}) to shape (N,), got "
                             f"{values.shape} for X of shape {X.shape}")
        return values

    def gradient(self, X: ArrayLike) -> FloatArray:
        """Evaluate the user's gradient, or central differences of ``g``; see `Set.gradient`.

        Raises
        ------
        ValueError
            If the user's gradient does not return shape ``(N, ndim)``.
        """
        X = self._check_points(X)
        N, d = X.shape
        if self._grad is not None:
            G = np.asarray(self._grad(X), dtype=float)
            if G.shape != X.shape:
                raise ValueError(f"gradient must map X of shape (N, {d}) to shape (N, {d}), "
                                 f"got {G.shape} for X of shape {X.shape}")
            return G
        steps = np.diag(_FD_STEP * (self._upper - self._lower))  # row i: h_i e_i
        Xp = (X[:, None, :] + steps).reshape(N * d, d)
        Xm = (X[:, None, :] - steps).reshape(N * d, d)
        g = self.level(np.concatenate([Xp, Xm]))
        # Divide by the steps actually taken, (x + h) - (x - h), not 2h.
        dx = np.einsum("nii->ni", (Xp - Xm).reshape(N, d, d))
        return (g[: N * d] - g[N * d:]).reshape(N, d) / dx

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Return the box given as ``bounds``; see `Set.bounds`."""
        return self._lower, self._upper


def _name(fn: Callable[..., Any]) -> str:
    return getattr(fn, "__qualname__", repr(fn))
