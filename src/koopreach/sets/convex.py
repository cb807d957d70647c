"""Convex sets with closed forms: `Ball`, `Box` and `Ellipsoid`.

Each answers the generic questions of `koopreach.Set` exactly where it can:
uniform samplers, support functions, volumes and (balls, ellipsoids) the
quadratic form that gives closed-form projections.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_triangular

from .._rows import row_norm, row_sumsq
from .._typing import FloatArray, SeedLike, as_rng, as_vector, check_count, readonly
from .base import Set
from .sampling import rejection, unit_ball, unit_vectors
from .support import Output

__all__ = ["Ball", "Box", "Ellipsoid"]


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

    def to_record(self, prefix: str, arrays: dict[str, FloatArray]) -> dict[str, Any]:
        """The set's defining arrays (its constructor fields) for `Set.save`."""
        for f in dataclasses.fields(self):
            if f.init:
                arrays[f"{prefix}.{f.name}"] = np.asarray(getattr(self, f.name), float)
        return {"kind": type(self).__name__}

    @classmethod
    def from_record(cls, meta: dict[str, Any], prefix: str, arrays: Any, load: Any) -> Set:
        """Rebuild from `to_record`'s output; see `Set.from_record`."""
        return cls(**{f.name: arrays[f"{prefix}.{f.name}"] for f in dataclasses.fields(cls)
                      if f.init})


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

    uniform_boundary = True  # exact samplers, uniform in surface area

    center: FloatArray
    radius: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", as_vector(self.center, "center"))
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
        # Scaled before squaring: radii near the float limits neither under-
        # nor overflow (r² of 1e-170 is 0, of 1e300 inf).
        D = (self._check_points(X) - self.center) / self.radius
        return row_sumsq(D) - 1.0

    def gradient(self, X: ArrayLike) -> FloatArray:
        """Evaluate ``∇g(x) = 2 (x - c) / r²``; see `Set.gradient`."""
        return 2.0 * ((self._check_points(X) - self.center) / self.radius) / self.radius

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Return the tight box ``c ± r``; see `Set.bounds`."""
        return self.center - self.radius, self.center + self.radius

    def maximize(self, out: Output) -> tuple[float, FloatArray]:
        """Exact for ``cᵀx``: ``cᵀx_c + r|c|`` at ``x_c + r c/|c|``; see `Set.maximize`."""
        if not out.linear:
            return super().maximize(out)
        c = out.c
        norm = float(np.linalg.norm(c))
        u = c / norm if norm > 0 else np.zeros_like(c)
        return float(c @ self.center) + self.radius * norm, self.center + self.radius * u

    def level_slack(self, X: ArrayLike, radius: float) -> FloatArray | None:
        """``2|D| s + s²`` with ``D = (x − c)/r``, ``s = ρ/r`` (tight); see `Set.level_slack`.

        Scaled by r first, as `level` is, so that huge radii do not overflow.
        """
        if type(self).level is not Ball.level:
            return super().level_slack(X, radius)
        D = (self._check_points(X) - self.center) / self.radius
        s = radius / self.radius
        return 2.0 * s * row_norm(D) + s * s

    def quadratic_form(self) -> tuple[FloatArray, FloatArray] | None:
        """``(c, I/r²)``; None for a subclass that redefines the level."""
        if type(self).level is not Ball.level:
            return None
        return self.center, np.eye(self.ndim) / self.radius**2

    def volume(self, n: int = 100_000, seed: SeedLike = 0) -> tuple[float, float]:
        """Exact volume ``π^(k/2) r^k / Γ(k/2 + 1)`` and standard error 0; see `Set.volume`."""
        k = self.ndim
        return float(math.pi ** (k / 2) * self.radius**k / math.gamma(k / 2 + 1)), 0.0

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
        rng = as_rng(seed)
        return self.center + self.radius * unit_ball(rng, check_count(n), self.ndim)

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
        rng = as_rng(seed)
        return self.center + self.radius * unit_vectors(rng, check_count(n), self.ndim)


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

    uniform_boundary = True  # exact samplers, uniform in surface area

    lower: FloatArray
    upper: FloatArray

    def __post_init__(self) -> None:
        lower = as_vector(self.lower, "lower")
        upper = as_vector(self.upper, "upper")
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

    def level_slack(self, X: ArrayLike, radius: float) -> FloatArray | None:
        """``ρ / min_i h_i``: g is Lipschitz with that constant; see `Set.level_slack`.

        None for a subclass that redefines the level.
        """
        if type(self).level is not Box.level:
            return super().level_slack(X, radius)
        half = (self.upper - self.lower) / 2
        return np.full(self._check_points(X).shape[0], radius / float(half.min()))

    def contains(self, X: ArrayLike) -> NDArray[np.bool_]:
        """Test ``lower <= x <= upper`` exactly; see `Set.contains`."""
        X = self._check_points(X)
        return np.all((X >= self.lower) & (X <= self.upper), axis=1)

    def maximize(self, out: Output) -> tuple[float, FloatArray]:
        """Exact for ``cᵀx``: the best corner; see `Set.maximize`."""
        if not out.linear:
            return super().maximize(out)
        c = out.c
        x = np.where(c > 0, self.upper, np.where(c < 0, self.lower, (self.lower + self.upper) / 2))
        return float(c @ x), x

    def optimizer_constraints(self) -> dict[str, Any]:
        """The box as SLSQP bounds; see `Set.optimizer_constraints`."""
        return {"bounds": list(zip(self.lower, self.upper, strict=True))}

    def volume(self, n: int = 100_000, seed: SeedLike = 0) -> tuple[float, float]:
        """Exact volume, the product of the sides, and standard error 0; see `Set.volume`."""
        return float(np.prod(self.upper - self.lower)), 0.0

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
        rng = as_rng(seed)
        return rng.uniform(self.lower, self.upper, size=(check_count(n), self.ndim))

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
        n = check_count(n)
        rng = as_rng(seed)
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

    uniform_boundary = True  # exact samplers, uniform in surface area

    center: FloatArray
    matrix: FloatArray
    _chol: FloatArray = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        center = as_vector(self.center, "center")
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
        object.__setattr__(self, "matrix", readonly(M))
        object.__setattr__(self, "_chol", readonly(L))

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

    def maximize(self, out: Output) -> tuple[float, FloatArray]:
        """Exact for ``cᵀx``: ``cᵀx_c + sqrt(cᵀM⁻¹c)``; see `Set.maximize`."""
        if not out.linear:
            return super().maximize(out)
        c = out.c
        w = np.linalg.solve(self.matrix, c)  # M⁻¹c
        q = math.sqrt(max(float(c @ w), 0.0))
        return float(c @ self.center) + q, self.center + (w / q if q > 0 else 0.0)

    def quadratic_form(self) -> tuple[FloatArray, FloatArray] | None:
        """``(c, M)``; None for a subclass that redefines the level."""
        if type(self).level is not Ellipsoid.level:
            return None
        return self.center, self.matrix

    def volume(self, n: int = 100_000, seed: SeedLike = 0) -> tuple[float, float]:
        """Exact volume ``V_ball(1) / sqrt(det M)`` and standard error 0; see `Set.volume`."""
        k = self.ndim
        unit = math.pi ** (k / 2) / math.gamma(k / 2 + 1)
        return float(unit / np.prod(np.diag(self._chol))), 0.0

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
        rng = as_rng(seed)
        return self._from_unit(unit_ball(rng, check_count(n), self.ndim))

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
        n = check_count(n)
        rng = as_rng(seed)
        stretch_max = np.linalg.norm(self._chol, 2)

        def propose(batch: int) -> FloatArray:
            U = unit_vectors(rng, batch, self.ndim)
            stretch = np.linalg.norm(U @ self._chol.T, axis=1)
            return self._from_unit(U[rng.uniform(size=batch) * stretch_max < stretch])

        return rejection(n, self.ndim, propose, f"the boundary of {self!r}")
