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
from functools import cached_property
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

    Returns arrays of shape ``(degree + 1,) + s.shape`` (degree first, so each
    step of the recurrence writes a contiguous block).
    """
    P = np.empty((degree + 1,) + s.shape)
    dP = np.empty_like(P)
    P[0], dP[0] = 1.0, 0.0
    if degree >= 1:
        P[1], dP[1] = s, 1.0
    for k in range(1, degree):
        P[k + 1] = ((2 * k + 1) * s * P[k] - k * P[k - 1]) / (k + 1)
        dP[k + 1] = dP[k - 1] + (2 * k + 1) * P[k]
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
        P, dP = _legendre(self.scale(X).T, self.degree)  # (d+1, n, N)
        F = [P[a, j].T for j, a in enumerate(self.exponents.T)]
        dF = [dP[a, j].T for j, a in enumerate(self.exponents.T)] if derivative else None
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

    def polynomial(self, coef: np.ndarray) -> Polynomial:
        """The vector polynomial ``x ↦ Ψ(x) @ coef`` (coef of shape (M, k))."""
        return Polynomial(self, np.asarray(coef, float))


@dataclass(frozen=True, eq=False)
class Polynomial:
    """A vector polynomial ``p(x) = Ψ(x) @ coef``, evaluated by a split contraction.

    The coordinates are split in two halves H₁, H₂; each basis member is
    ``ψ_α = a_{α₁}(s_{H₁}) · b_{α₂}(s_{H₂})`` with a, b the products of Legendre
    factors over each half.  So ``p_k(x) = Σ_u a_u(x) Σ_v b_v(x) C_k[v, u]``:
    a small matrix product and a row-wise dot product, instead of forming
    the N×M table of basis values — about an order of magnitude faster for
    the large batches of the set queries.

    Parameters
    ----------
    basis : LegendreBasis
        The basis.
    coef : ndarray (M, k)
        Coefficients of the k components.
    """

    basis: LegendreBasis
    coef: np.ndarray
    _split: int = field(init=False, repr=False)
    _u: tuple = field(init=False, repr=False)
    _tensor: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        E = self.basis.exponents
        h = (E.shape[1] + 1) // 2
        u1, p = np.unique(E[:, :h], axis=0, return_inverse=True)
        u2, q = np.unique(E[:, h:], axis=0, return_inverse=True)
        k = self.coef.shape[1]
        C = np.zeros((u2.shape[0], k, u1.shape[0]))
        C[q.reshape(-1), :, p.reshape(-1)] = self.coef
        object.__setattr__(self, "_split", h)
        object.__setattr__(self, "_u", (u1, u2))
        object.__setattr__(self, "_tensor", C.reshape(u2.shape[0], -1))

    @cached_property
    def _blocks(self) -> tuple[np.ndarray, list[tuple[np.ndarray, int, np.ndarray]]]:
        """The contraction grouped by the degree e of the first half's products.

        A member ``a_u · b_v`` exists only when ``|u| + |v| <= d``, so the
        products a_u of degree e meet only the b_v of degree ``<= d − e``:
        with the b_v sorted by degree (order ``o2``) these are a prefix of
        length L_e.  Returns ``(o2, [(rows_e, L_e, T_e)])`` with rows_e the
        a_u of degree e and ``T_e`` (k·|rows_e|, L_e) the coefficients, so the
        contraction costs k·M multiply-adds per row instead of k·U₁·U₂.
        """
        u1, u2 = self._u
        k = self.coef.shape[1]
        d1, d2 = u1.sum(axis=1), u2.sum(axis=1)
        o2 = np.argsort(d2, kind="stable")
        C = self._tensor.reshape(u2.shape[0], k, u1.shape[0])[o2]  # (U2 sorted, k, U1)
        blocks = []
        for e in np.unique(d1):
            rows = np.flatnonzero(d1 == e)
            L = int(np.sum(d2 <= self.basis.degree - e))
            T = np.ascontiguousarray(C[:L][:, :, rows].transpose(1, 2, 0).reshape(-1, L))
            blocks.append((rows, L, T))
        return o2, blocks

    def __call__(self, X: np.ndarray, jacobian: bool = False, chunk: int = 2048
                 ) -> tuple[np.ndarray, np.ndarray | None]:
        """Values (N, k) at states X (N, n) and, if asked, the Jacobian (N, k, n).

        Rows are evaluated `chunk` at a time with the rows along the last
        axis of every temporary (contiguous products; chunks that stay in
        cache), by `_blocks` (k·M multiply-adds per row and value).  The
        contractions are `numpy.einsum` loops, not BLAS: BLAS threads on
        these small products are up to 100× slower on a loaded machine, and
        every operation is per row, so a row's value does not depend on the
        other rows of X.
        """
        N, n = X.shape
        k = self.coef.shape[1]
        o2, blocks = self._blocks
        out = np.empty((N, k))
        D = np.empty((N, k, n)) if jacobian else None
        for a in range(0, N, chunk):
            sl = slice(a, a + chunk)
            P, dP = _legendre(self.basis.scale(X[sl]).T, self.basis.degree)  # (d+1, n, c)
            (A1, dA1), (A2, dA2) = [_half(P, dP, u, j0, jacobian)
                                    for u, j0 in zip(self._u, (0, self._split), strict=True)]
            A2, dA2 = A2[o2], [dA[o2] for dA in dA2]
            out[sl] = _contract(blocks, A2, A1, k)
            if jacobian:
                for j, dA in enumerate(dA1):
                    D[sl, :, j] = _contract(blocks, A2, dA, k)
                for j, dA in enumerate(dA2):
                    D[sl, :, self._split + j] = _contract(blocks, dA, A1, k)
        if jacobian:
            D /= self.basis.halfwidth
        return out, D


def _contract(blocks: list[tuple[np.ndarray, int, np.ndarray]], A2: np.ndarray,
              A1: np.ndarray, k: int) -> np.ndarray:
    """``Σ_u A1[u] Σ_v A2[v] C[v, :, u]`` (c, k) over the degree blocks of `Polynomial`."""
    out = np.zeros((k, A1.shape[1]))
    for rows, L, T in blocks:
        B = np.einsum("mv,vc->mc", T, A2[:L]).reshape(k, rows.size, -1)
        out += np.einsum("kuc,uc->kc", B, A1[rows])
    return out.T


def _half(P: np.ndarray, dP: np.ndarray, u: np.ndarray, j0: int, derivative: bool
          ) -> tuple[np.ndarray, list[np.ndarray]]:
    """Products over one half of the coordinates and their partials (scaled units).

    Rows along the last axis: (U, c) for the U multi-indices of the half.
    """
    F = [P[u[:, j], j0 + j] for j in range(u.shape[1])]
    if not F:
        return np.ones((1, P.shape[2])), []
    A = _product(F)
    if not derivative:
        return A, []
    dA = []
    for j in range(len(F)):
        dA.append(_product([dP[u[:, j], j0 + j]] + F[:j] + F[j + 1:]))
    return A, dA
