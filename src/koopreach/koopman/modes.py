r"""The paper's Koopman-mode route (eq. 17–19).

The set's level function is expanded in products of principal
eigenfunctions, ``ĝ(x) = Σ_k ζ_k Π_i φ_i(x)^{k_i}`` over multi-indices of
total order ``|k| <= p`` (eq. 17; the modes ζ by least squares on states near
the set).  Each product is itself an eigenfunction with eigenvalue ``k·λ``,
so the reachable sets follow without inverting Φ:

    backward (eq. 18):  Σ_k ζ_k e^{(k·λ) t} Π_i φ_i(x)^{k_i} <= 0,
    forward  (eq. 19):  Σ_k ζ_k e^{−(k·λ) t} Π_i φ_i(x)^{k_i} <= 0.

The truncation of g is the price: a ball is quadratic in x but not a
polynomial in Φ, and in the forward direction ``e^{−(k·λ)t}`` amplifies the
truncation error of the fast stable modes.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..koopman.basis import total_degree_exponents
from ..koopman.eigenfunctions import Eigenfunctions

__all__ = ["ModeExpansion", "fit_modes"]


def _complex(ef: Eigenfunctions, P: np.ndarray) -> np.ndarray:
    """Complex eigenfunction values (…, n) from real coordinates (…, n) along axis -1.

    A pair's coordinates (Re φ, Im φ) become (φ, φ̄); real ones stay.
    """
    out = P.astype(complex)
    for i in np.flatnonzero(ef.kinds == 1):
        z = P[..., i] + 1j * P[..., i + 1]
        out[..., i], out[..., i + 1] = z, np.conj(z)
    return out


@dataclass(frozen=True, eq=False)
class ModeExpansion:
    """Koopman modes ζ of a set's level function.

    Attributes
    ----------
    ef : Eigenfunctions
        The principal eigenfunctions.
    exponents : ndarray (K, n) int
        Multi-indices k of the products.
    zeta : ndarray (K,) complex
        Koopman modes.
    sign : int
        +1 forward (eq. 19), −1 backward (eq. 18).
    """

    ef: Eigenfunctions
    exponents: np.ndarray
    zeta: np.ndarray
    sign: int

    def _weights(self, t: float) -> np.ndarray:
        return self.zeta * np.exp(-self.sign * (self.exponents @ self.ef.eigenvalues) * t)

    def level(self, X: np.ndarray, t: float) -> np.ndarray:
        """Approximate level ``Σ_k ζ_k e^{∓(k·λ)t} Π φ_i^{k_i}`` at X (N, n)."""
        phi = _complex(self.ef, self.ef(X))
        return np.real(_products(phi, self.exponents) @ self._weights(t))

    def gradient(self, X: np.ndarray, t: float) -> np.ndarray:
        """Gradient (N, n) of `level`."""
        P, D = self.ef.values_and_jacobian(X)
        phi = _complex(self.ef, P)
        dphi = _complex(self.ef, np.moveaxis(D, 1, 2))  # (N, n_x, n_φ)
        w = self._weights(t)
        G = np.zeros(X.shape, complex)
        for i in range(phi.shape[1]):
            k = self.exponents.copy()
            ki = k[:, i].copy()
            k[:, i] = np.maximum(ki - 1, 0)
            dgam = _products(phi, k) * ki  # ∂γ_k/∂φ_i
            G += (dgam @ w)[:, None] * dphi[:, :, i]
        return np.real(G)


def _products(phi: np.ndarray, exponents: np.ndarray) -> np.ndarray:
    """Γ (N, K): products Π_i φ_i^{k_i}."""
    return np.prod(phi[:, None, :] ** exponents[None, :, :], axis=2)


def fit_modes(ef: Eigenfunctions, level: Callable[[np.ndarray], np.ndarray], X: np.ndarray,
              sign: int, order: int) -> ModeExpansion:
    """Least-squares Koopman modes (eq. 17) of a set's level function on states X (L, n)."""
    exps = total_degree_exponents(X.shape[1], order)
    G = _products(_complex(ef, ef(X)), exps)
    zeta = np.linalg.lstsq(G, level(X).astype(complex), rcond=None)[0]
    return ModeExpansion(ef, exps, zeta, sign)
