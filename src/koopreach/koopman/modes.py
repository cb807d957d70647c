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
from typing import Any

import numpy as np

from ..koopman.basis import LegendreBasis, total_degree_exponents
from ..koopman.conjugacy import REGION_LIMIT
from ..koopman.eigenfunctions import Eigenfunctions

__all__ = ["ModeExpansion", "fit_modes"]

#: Rows evaluated at once: the temporaries are a few (K, CHUNK_ROWS) complex
#: arrays (K = 70 products at order 4 in 4 states: 1.1 MB each).
CHUNK_ROWS = 1024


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
    phi_box : LegendreBasis
        Box of Φ (real coordinates) on the states the modes were fitted on,
        padded 5 %, as a degree-1 basis for its scaled coordinates: the
        expansion ĝ is a polynomial in Φ fitted there and extrapolates
        beyond it.
    """

    ef: Eigenfunctions
    exponents: np.ndarray
    zeta: np.ndarray
    sign: int
    phi_box: LegendreBasis

    def _weights(self, t: float) -> np.ndarray:
        return self.zeta * np.exp(-self.sign * (self.exponents @ self.ef.eigenvalues) * t)

    def level(self, X: np.ndarray, t: float) -> np.ndarray:
        """Approximate level ``Σ_k ζ_k e^{∓(k·λ)t} Π φ_i^{k_i}`` at X (N, n)."""
        return self.evaluate(X, t)[0]

    def evaluate(self, X: np.ndarray, t: float, *, chunk: int = CHUNK_ROWS
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Level at X (N, n) and where it can be trusted, `chunk` rows at a time.

        Returns ``(level, trusted)``.  A row is trusted when X is inside the
        eigenfunctions' fitted region (scaled coordinates within
        REGION_LIMIT) and ``Φ(s_{∓t}(x)) = E(∓t) Φ(x)`` — where ĝ is
        evaluated, exact given Φ(x) — lies in `phi_box` within REGION_LIMIT
        of its scaled coordinates.  An untrusted row's pre-image is not
        where the modes were fitted (in and around the base set), so it is
        outside the reachable set whatever its extrapolated level says.

        Memory: a few (K, chunk) complex arrays, never (N, K, n).
        """
        if not isinstance(chunk, (int, np.integer)) or chunk < 1:
            raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
        N = X.shape[0]
        w = self._weights(t)
        E = self.ef.evolution(-self.sign * t)
        g = np.empty(N)
        trusted = np.empty(N, bool)
        with np.errstate(all="ignore"):  # far rows overflow; they are untrusted
            for a in range(0, N, chunk):
                sl = slice(a, a + chunk)
                P = self.ef(X[sl])
                g[sl] = np.real(np.einsum("k,kc->c", w, _products(_complex(self.ef, P),
                                                                 self.exponents)))
                trusted[sl] = (
                    (self.ef.basis.extent(X[sl]) <= REGION_LIMIT)
                    & (self.phi_box.extent(P @ E.T) <= REGION_LIMIT))
        return g, trusted

    def gradient(self, X: np.ndarray, t: float, *, chunk: int = CHUNK_ROWS) -> np.ndarray:
        """Gradient (N, n) of `level`, `chunk` rows at a time."""
        w = self._weights(t)
        out = np.empty(X.shape)
        for a in range(0, X.shape[0], chunk):
            sl = slice(a, a + chunk)
            P, D = self.ef.values_and_jacobian(X[sl])
            phi = _complex(self.ef, P)
            dphi = _complex(self.ef, np.moveaxis(D, 1, 2))  # (c, n_x, n_φ)
            G = np.zeros(P.shape, complex)
            for i in range(phi.shape[1]):
                k = self.exponents.copy()
                ki = k[:, i].copy()
                k[:, i] = np.maximum(ki - 1, 0)
                dgam = (w * ki) @ _products(phi, k)  # Σ_k w_k ∂γ_k/∂φ_i, (c,)
                G += dgam[:, None] * dphi[:, :, i]
            out[sl] = np.real(G)
        return out


def _products(phi: np.ndarray, exponents: np.ndarray) -> np.ndarray:
    """Γ (K, N): products Π_i φ_i^{k_i} of phi (N, n), by tables of powers."""
    order = int(exponents.max(initial=0))
    powers = np.empty((order + 1,) + phi.T.shape, complex)  # (p+1, n, N)
    powers[0] = 1.0
    for p in range(1, order + 1):
        powers[p] = powers[p - 1] * phi.T
    out = powers[exponents[:, 0], 0].copy()
    for i in range(1, exponents.shape[1]):
        out *= powers[exponents[:, i], i]
    return out


def fit_modes(ef: Eigenfunctions, level: Callable[[np.ndarray], np.ndarray] | Any,
              X: np.ndarray, sign: int, order: int) -> ModeExpansion:
    """Least-squares Koopman modes (eq. 17) of a set's level function on states X (L, n).

    Parameters
    ----------
    ef : Eigenfunctions
        The principal eigenfunctions.
    level : callable or Set
        The base set's level function g, ``(L, n) -> (L,)``, or a set whose
        `level` method it is.
    X : ndarray (L, n)
        States in and around the base set.
    sign : int
        +1 forward, −1 backward.
    order : int
        Largest total order of the products.
    """
    g = getattr(level, "level", level)
    exps = total_degree_exponents(X.shape[1], order)
    P = ef(X)
    G = _products(_complex(ef, P), exps).T
    zeta = np.linalg.lstsq(G, np.asarray(g(X)).astype(complex), rcond=None)[0]
    lo, hi = P.min(axis=0), P.max(axis=0)
    pad = 0.05 * (hi - lo) + 1e-12
    return ModeExpansion(ef, exps, zeta, sign, LegendreBasis(lo - pad, hi + pad, 1))
