"""Tensor Legendre polynomial basis on a scaled box.

The nonlinear part of each principal eigenfunction is a polynomial in the
state.  Monomials of raw states are badly conditioned (the quarter car's wheel
velocity is ~50× its chassis displacement), so states are scaled to
``s = (x − m)/h ∈ [−1, 1]^n`` on the box that holds the data, and the basis is
the products of Legendre polynomials

    ψ_α(s) = Π_j P_{α_j}(s_j),   |α| = Σ_j α_j ≤ d,

which are orthogonal on that box.  The constant and linear members are kept
here; `koopreach.eigenfunctions` removes the affine part at the equilibrium.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import product

import numpy as np

__all__ = ["LegendreBasis"]


def _exponents(n: int, degree: int) -> np.ndarray:
    """Multi-indices of total degree <= `degree`, sorted by degree."""
    rows = [a for a in product(range(degree + 1), repeat=n) if sum(a) <= degree]
    rows.sort(key=lambda a: (sum(a), tuple(-v for v in a)))
    return np.array(rows, dtype=int).reshape(-1, n)


def _legendre(s: np.ndarray, degree: int) -> tuple[np.ndarray, np.ndarray]:
    """P_k(s) and P'_k(s), k = 0..degree, by the three-term recurrences.

    Returns arrays of shape ``s.shape + (degree + 1,)``.
    """
    P = np.empty(s.shape + (degree + 1,))
    dP = np.empty_like(P)
    P[..., 0], dP[..., 0] = 1.0, 0.0
    if degree >= 1:
        P[..., 1], dP[..., 1] = s, 1.0
    for k in range(1, degree):
        P[..., k + 1] = ((2 * k + 1) * s * P[..., k] - k * P[..., k - 1]) / (k + 1)
        dP[..., k + 1] = dP[..., k - 1] + (2 * k + 1) * P[..., k]
    return P, dP


def _product(F: list[np.ndarray]) -> np.ndarray:
    """Elementwise product of equal-shape arrays (no stacked copy)."""
    out = F[0].copy()
    for f in F[1:]:
        out *= f
    return out


@dataclass(frozen=True, eq=False)
class LegendreBasis:
    """Products of Legendre polynomials of total degree <= `degree`.

    Parameters
    ----------
    lower, upper : ndarray, shape (n,)
        The box mapped onto ``[−1, 1]^n`` (in state units).
    degree : int
        Maximal total degree d >= 1.
    """

    lower: np.ndarray
    upper: np.ndarray
    degree: int
    exponents: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        lower = np.asarray(self.lower, float)
        upper = np.asarray(self.upper, float)
        if not np.all(upper > lower):
            raise ValueError(f"upper must exceed lower, got {lower} and {upper}")
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)
        object.__setattr__(self, "exponents", _exponents(lower.size, self.degree))

    @property
    def size(self) -> int:
        """Number of basis functions M."""
        return self.exponents.shape[0]

    @property
    def halfwidth(self) -> np.ndarray:
        """h, half the box's side in each coordinate (state units)."""
        return 0.5 * (self.upper - self.lower)

    def scale(self, X: np.ndarray) -> np.ndarray:
        """Scaled coordinates s = (x − m)/h of states X (N, n)."""
        return (X - 0.5 * (self.upper + self.lower)) / self.halfwidth

    def _factors(self, X: np.ndarray, derivative: bool
                 ) -> tuple[list[np.ndarray], list[np.ndarray] | None]:
        """Per-coordinate factors P_{α_j}(s_j) (and P'), each (N, M)."""
        P, dP = _legendre(self.scale(X), self.degree)  # (N, n, d+1)
        F = [P[:, j, a] for j, a in enumerate(self.exponents.T)]
        dF = [dP[:, j, a] for j, a in enumerate(self.exponents.T)] if derivative else None
        return F, dF

    def _partials(self, F: list[np.ndarray], dF: list[np.ndarray]) -> list[np.ndarray]:
        """∂ψ_α/∂x_j for each j, (N, M) each, by prefix and suffix products."""
        n = len(F)
        prefix = [None, F[0]]
        for j in range(1, n - 1):
            prefix.append(prefix[-1] * F[j])
        out: list[np.ndarray] = [None] * n
        suffix = None
        for j in reversed(range(n)):
            part = dF[j] * (1.0 / self.halfwidth[j])
            if prefix[j] is not None:
                part *= prefix[j]
            if suffix is not None:
                part *= suffix
            out[j] = part
            suffix = F[j] if suffix is None else suffix * F[j]
        return out

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """Basis values Ψ(X), shape (N, M)."""
        return _product(self._factors(X, False)[0])

    def derivative_along(self, X: np.ndarray, FX: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ψ(X) and the Lie derivative ∂Ψ/∂x · f, both (N, M), for FX = f(X) (N, n)."""
        F, dF = self._factors(X, True)
        V = _product(F)
        G = sum(Dj * FX[:, j:j + 1] for j, Dj in enumerate(self._partials(F, dF)))
        return V, G

    def jacobian(self, X: np.ndarray) -> np.ndarray:
        """∂Ψ/∂x (N, M, n) in state units."""
        F, dF = self._factors(X, True)
        return np.stack(self._partials(F, dF), axis=-1)

    def evaluate(self, X: np.ndarray, coef: np.ndarray, jacobian: bool = False,
                 chunk: int = 4096) -> tuple[np.ndarray, np.ndarray | None]:
        """``Ψ(X) @ coef`` (N, k) and, if asked, its Jacobian (N, k, n).

        Contracts with `coef` chunk by chunk, so the (N, M, n) tensor of basis
        derivatives is never formed.
        """
        N, n = X.shape
        out = np.empty((N, coef.shape[1]))
        D = np.empty((N, coef.shape[1], n)) if jacobian else None
        for a in range(0, N, chunk):
            F, dF = self._factors(X[a:a + chunk], jacobian)
            out[a:a + chunk] = _product(F) @ coef
            if jacobian:
                for j, Pj in enumerate(self._partials(F, dF)):
                    D[a:a + chunk, :, j] = Pj @ coef
        return out, D
