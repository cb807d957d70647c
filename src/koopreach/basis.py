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

    def _tables(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-coordinate factors P_{α_j}(s_j), P'_{α_j}(s_j): (n, N, M) each."""
        P, dP = _legendre(self.scale(X), self.degree)  # (N, n, d+1)
        j = np.arange(X.shape[1])
        F = P[:, j[:, None], self.exponents.T]  # (N, n, M)
        dF = dP[:, j[:, None], self.exponents.T]
        return np.moveaxis(F, 1, 0), np.moveaxis(dF, 1, 0)

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """Basis values Ψ(X), shape (N, M)."""
        F, _ = self._tables(X)
        return np.prod(F, axis=0)

    def values_and_jacobian(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ψ(X) of shape (N, M) and ∂Ψ/∂x of shape (N, M, n), in state units."""
        F, dF = self._tables(X)
        n = X.shape[1]
        V = np.prod(F, axis=0)
        J = np.empty(V.shape + (n,))
        for j in range(n):
            others = np.prod(np.delete(F, j, axis=0), axis=0) if n > 1 else 1.0
            J[..., j] = dF[j] * others / self.halfwidth[j]
        return V, J

    def derivative_along(self, X: np.ndarray, FX: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ψ(X) and the Lie derivative ∂Ψ/∂x · f, both (N, M), for FX = f(X) (N, n)."""
        F, dF = self._tables(X)
        n = X.shape[1]
        V = np.prod(F, axis=0)
        G = np.zeros_like(V)
        for j in range(n):
            others = np.prod(np.delete(F, j, axis=0), axis=0) if n > 1 else 1.0
            G += dF[j] * others * (FX[:, j:j + 1] / self.halfwidth[j])
        return V, G
