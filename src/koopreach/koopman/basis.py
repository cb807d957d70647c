"""Polynomial bases on a scaled box: the `Basis` protocol and its Legendre member.

The nonlinear part of each principal eigenfunction is a polynomial in the
state.  Monomials of raw states are badly conditioned (the quarter car's wheel
velocity is ~50× its chassis displacement), so states are scaled to
``s = (x − m)/h ∈ [−1, 1]^n`` on the box that holds the data, and a basis is
the products of univariate polynomials

    ψ_α(s) = Π_j p_{α_j}(s_j),   |α| = Σ_j α_j ≤ d,

over the total-degree multi-indices α (`total_degree_exponents`).  A family
(`Basis` subclass) chooses the univariate polynomials p_k; `LegendreBasis`
(Legendre polynomials, orthogonal on the box) is the default.  Every family
keeps the constant and linear members (p_0 = 1, p_1 = s), so an affine map
of x is a combination of the first ``1 + n`` members (`Basis.fold_affine`);
`koopreach.koopman.eigenfunctions` fits only the members of degree >= 2
(`Basis.nonlinear`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from math import comb

import numpy as np
import scipy.linalg

from .._blas import blas_threads_for, one_blas_thread
from .._rows import row_max

__all__ = ["Basis", "LegendreBasis", "MonomialBasis", "Polynomial", "gram_matrix",
           "total_degree_exponents"]

#: Rows of a batch processed at once by `Basis.derivative_along`,
#: `Basis.along` and `Basis.gram`, as a number of (row, member) entries: bounds the temporaries
#: to a few arrays of this many floats (8 MB each).
CHUNK_ENTRIES = 1 << 20


@lru_cache(maxsize=64)
def _compositions(n: int, k: int) -> np.ndarray:
    """All α in N^n with |α| = k, lexicographically descending (read-only)."""
    if n == 1:
        out = np.array([[k]], dtype=np.int64)
    else:
        out = np.vstack([np.column_stack([np.full(comb(n - 2 + k - a, n - 2), a),
                                          _compositions(n - 1, k - a)])
                         for a in range(k, -1, -1)])
    out.setflags(write=False)
    return out


def total_degree_exponents(n: int, degree: int) -> np.ndarray:
    """Multi-indices α of n variables with total degree ``|α| <= degree``.

    Sorted by total degree, and within one degree lexicographically
    descending (``(1, 0)`` before ``(0, 1)``), so row 0 is the constant and
    rows ``1..n`` are the unit vectors ``e_1..e_n``.  Built degree by degree
    from cached blocks: O(M·n) work for the ``M = C(n + d, d)`` rows, never
    the ``(d + 1)^n`` candidates.

    Parameters
    ----------
    n : int
        Number of variables, >= 1.
    degree : int
        Largest total degree, >= 0.

    Returns
    -------
    ndarray of int, shape (C(n + degree, degree), n)
    """
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if not isinstance(degree, (int, np.integer)) or degree < 0:
        raise ValueError(f"degree must be a non-negative integer, got {degree!r}")
    return np.vstack([_compositions(int(n), k) for k in range(int(degree) + 1)])


def _syrk(Z: np.ndarray, C: np.ndarray | None = None) -> np.ndarray:
    """The upper triangle of ``ZᵀZ`` (+ C), by BLAS syrk: half the work of ``Z.T @ Z``.

    Z in Fortran order (a transposed C-ordered table) is used without a copy.
    """
    C = np.zeros((Z.shape[1], Z.shape[1]), order="F") if C is None else C
    if Z.shape[0] == 0:  # BLAS rejects an empty Z
        return C
    with blas_threads_for(float(Z.shape[0]) * Z.shape[1] ** 2):
        return scipy.linalg.blas.dsyrk(1.0, Z, beta=1.0, c=C, trans=1, overwrite_c=1)


def gram_matrix(Z: np.ndarray) -> np.ndarray:
    """``ZᵀZ`` (M, M) of a table Z (N, M)."""
    return _symmetric(_syrk(Z))


def _symmetric(U: np.ndarray) -> np.ndarray:
    """The symmetric matrix whose upper triangle U holds (syrk fills only that)."""
    return np.triu(U) + np.triu(U, 1).T


def _product(F: list[np.ndarray]) -> np.ndarray:
    """Elementwise product of equal-shape arrays (no stacked copy)."""
    out = F[0].copy()
    for f in F[1:]:
        out *= f
    return out


@dataclass(frozen=True, eq=False)
class Basis(ABC):
    """A total-degree tensor polynomial basis on a box (abstract).

    A subclass supplies the univariate family (`univariate`), whose members
    0 and 1 must be ``1`` and ``s``; everything else (values, Lie
    derivatives, Gram matrices, Jacobians, the affine fold-back, polynomial
    evaluation) is generic.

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
        lower = np.asarray(self.lower, float).reshape(-1)
        upper = np.asarray(self.upper, float).reshape(-1)
        if lower.shape != upper.shape or lower.size == 0:
            raise ValueError(f"lower and upper must be equal-length vectors, got shapes "
                             f"{np.shape(self.lower)} and {np.shape(self.upper)}")
        if not np.all(upper > lower):
            raise ValueError(f"upper must exceed lower, got {lower} and {upper}")
        if not isinstance(self.degree, (int, np.integer)) or self.degree < 1:
            raise ValueError(f"degree must be an integer >= 1, got {self.degree!r}")
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)
        object.__setattr__(self, "exponents", total_degree_exponents(lower.size, self.degree))

    # -- the family ----------------------------------------------------------
    @staticmethod
    @abstractmethod
    def univariate(s: np.ndarray, degree: int) -> tuple[np.ndarray, np.ndarray]:
        """p_k(s) and p'_k(s), k = 0..degree, shape ``(degree + 1,) + s.shape``."""

    @classmethod
    def count(cls, n: int, degree: int) -> int:
        """Basis size ``C(n + degree, degree)`` without building the basis."""
        return comb(n + degree, degree)

    def with_box(self, lower: np.ndarray, upper: np.ndarray, degree: int | None = None
                 ) -> Basis:
        """The same family on another box (and degree, if given)."""
        return type(self)(lower, upper, self.degree if degree is None else degree)

    @classmethod
    def on_data(cls, X: np.ndarray, degree: int, pad: float = 0.05) -> Basis:
        """A basis on the bounding box of states X (N, n), widened by `pad` per side."""
        lo, hi = X.min(axis=0), X.max(axis=0)
        margin = pad * (hi - lo) + 1e-12
        return cls(lo - margin, hi + margin, degree)

    # -- geometry ------------------------------------------------------------
    @property
    def ndim(self) -> int:
        """State dimension n."""
        return self.lower.size

    @property
    def size(self) -> int:
        """Number of basis functions M."""
        return self.exponents.shape[0]

    @property
    def nonlinear(self) -> slice:
        """The members of total degree >= 2 (all but the first ``1 + n``)."""
        return slice(1 + self.ndim, None)

    @property
    def halfwidth(self) -> np.ndarray:
        """h, half the box's side in each coordinate (state units)."""
        return 0.5 * (self.upper - self.lower)

    @property
    def center(self) -> np.ndarray:
        """m, the box's centre (state units)."""
        return 0.5 * (self.upper + self.lower)

    def scale(self, X: np.ndarray) -> np.ndarray:
        """Scaled coordinates s = (x − m)/h of states X (N, n)."""
        return (X - self.center) / self.halfwidth

    def extent(self, X: np.ndarray) -> np.ndarray:
        """``max_j |s_j|`` per row of states X (N, n): at most 1 inside the box, NaN stays NaN."""
        return row_max(np.abs(self.scale(X)))

    # -- evaluation ----------------------------------------------------------
    @cached_property
    def _supports(self) -> tuple[tuple[int, np.ndarray, np.ndarray], ...]:
        """Per coordinate j with members that depend on it: (j, members, their degrees in s_j).

        A member of total degree <= d depends on at most d coordinates, so in
        many dimensions each coordinate touches a small share of the basis
        (15 % at n = 16, d = 3): products over these supports skip the
        factors ``p_0 = 1``.
        """
        E = self.exponents
        out = []
        for j in range(E.shape[1]):
            members = np.flatnonzero(E[:, j])
            if members.size:
                out.append((j, members, E[members, j]))
        return tuple(out)

    def _tables(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Univariate values and derivatives, (d+1, n, N) each (rows along the last axis)."""
        return self.univariate(np.ascontiguousarray(self.scale(X).T), self.degree)

    def _values_rows(self, X: np.ndarray) -> np.ndarray:
        """Basis values, (M, N): members along the first axis, each a contiguous row."""
        P, _ = self._tables(X)
        V = np.ones((self.size, X.shape[0]))
        for j, members, k in self._supports:
            V[members] *= P[k, j]
        return V

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """Basis values Ψ(X), shape (N, M) (a transposed view of a C-ordered (M, N) table)."""
        return self._values_rows(X).T

    def derivative_along(self, X: np.ndarray, FX: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ψ(X) and the Lie derivative ``∂Ψ/∂x · f``, both (N, M), for FX = f(X) (N, n).

        By the product rule one coordinate at a time, on the members that
        depend on it, ``G ← G·p_j + V·f_j p'_j/h_j``, ``V ← V·p_j``: two
        accumulators instead of the n partial derivatives.
        """
        N, M = X.shape[0], self.size
        V, G = np.empty((N, M)), np.empty((N, M))
        rows = max(1, CHUNK_ENTRIES // M)
        for a in range(0, N, rows):
            sl = slice(a, a + rows)
            Vt, Gt = self._lie_rows(X[sl], FX[sl])
            V[sl], G[sl] = Vt.T, Gt.T
        return V, G

    def along(self, X: np.ndarray, FX: np.ndarray, coef: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """``Ψ(X) coef`` and its Lie derivative ``(∂Ψ/∂x · f) coef``, (N, k) each.

        For FX = f(X) (N, n) and coefficients (M, k), by row chunks (no
        Jacobian: one pass of `derivative_along`'s product rule).
        """
        N, k = X.shape[0], coef.shape[1]
        values, lie = np.empty((N, k)), np.empty((N, k))
        rows = max(1, CHUNK_ENTRIES // self.size)
        for a in range(0, N, rows):
            sl = slice(a, a + rows)
            V, G = self._lie_rows(X[sl], FX[sl])
            values[sl], lie[sl] = V.T @ coef, G.T @ coef
        return values, lie

    def _lie_rows(self, X: np.ndarray, FX: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Values and Lie derivatives along FX, (M, N) each (see `derivative_along`)."""
        P, dP = self._tables(X)  # (d+1, n, N)
        V = np.ones((self.size, X.shape[0]))
        G = np.zeros_like(V)
        for j, members, k in self._supports:
            Vj = V[members]
            G[members] = G[members] * P[k, j] + Vj * (dP[k, j] * (FX[:, j] / self.halfwidth[j]))
            V[members] = Vj * P[k, j]
        return V, G

    def gram(self, X: np.ndarray, FX: np.ndarray, Y: np.ndarray, members: slice | None = None,
             affine: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        """Gram matrix of ``Z = [U, G]`` and ``Zᵀ Y``, accumulated over row chunks.

        ``U`` holds the selected members' values and ``G`` their Lie
        derivatives along f (FX = f(X)); the L×M tables are never formed.

        Parameters
        ----------
        X, FX : ndarray (L, n)
            States and f at them.
        Y : ndarray (L, k)
            Right-hand sides.
        members : slice, optional
            Members to use (default all).
        affine : (x0, a0, B), optional
            Subtract an affine function per member: ``U = Ψ − a0 − (x − x0) Bᵀ``
            and ``G = DΨ f − f Bᵀ`` (a0 (M,), B (M, n) for the selected members).

        Returns
        -------
        ndarray (2M, 2M)
            ``ZᵀZ``, blocks ``[[UᵀU, UᵀG], [GᵀU, GᵀG]]``.
        ndarray (2M, k)
            ``ZᵀY``.
        """
        members = members or slice(None)
        M = len(range(*members.indices(self.size)))
        ZZ = np.zeros((2 * M, 2 * M), order="F")
        ZY = np.zeros((2 * M, Y.shape[1]))
        rows = max(1, CHUNK_ENTRIES // self.size)
        for a in range(0, X.shape[0], rows):
            sl = slice(a, a + rows)
            V, G = self._lie_rows(X[sl], FX[sl])  # (M, c): the transposes of U and G
            V, G = V[members], G[members]
            if affine is not None:
                x0, a0, B = affine
                V = V - a0[:, None] - B @ (X[sl] - x0).T
                G = G - B @ FX[sl].T
            Zt = np.concatenate([V, G])  # C-ordered Zᵀ: Z itself in Fortran order, no copy
            ZZ = _syrk(Zt.T, ZZ)
            ZY += Zt @ Y[sl]
        return _symmetric(ZZ), ZY

    def jacobian(self, X: np.ndarray) -> np.ndarray:
        """∂Ψ/∂x (N, M, n) in state units (for small batches: n² products)."""
        P, dP = self._tables(X)
        E = self.exponents
        F = [P[a, j] for j, a in enumerate(E.T)]  # (M, N) factors
        out = np.empty((X.shape[0], self.size, self.ndim))
        for j in range(self.ndim):
            out[:, :, j] = (_product([dP[E[:, j], j]] + F[:j] + F[j + 1:]) / self.halfwidth[j]).T
        return out

    # -- coefficients --------------------------------------------------------
    def fold_affine(self, coef: np.ndarray, linear: np.ndarray, const: np.ndarray,
                    x0: np.ndarray) -> np.ndarray:
        """Coefficients over the whole basis of ``Ψ_nl(x) coef + (x − x0) linear + const``.

        Parameters
        ----------
        coef : ndarray (M − 1 − n, k)
            Coefficients of the nonlinear members (`nonlinear`).
        linear : ndarray (n, k)
            Linear part in state units.
        const : ndarray (k,)
            Constant part.
        x0 : ndarray (n,)
            Expansion point (state units).

        Returns
        -------
        ndarray (M, k)
            Uses ``x_j = m_j ψ_0 + h_j ψ_{e_j}`` (members 0 and 1..n are 1 and s).
        """
        n = self.ndim
        full = np.zeros((self.size, coef.shape[1]))
        full[0] = const + (self.center - x0) @ linear
        full[1:1 + n] = self.halfwidth[:, None] * linear
        full[self.nonlinear] = coef
        return full

    def polynomial(self, coef: np.ndarray) -> Polynomial:
        """The vector polynomial ``x ↦ Ψ(x) @ coef`` (coef of shape (M, k))."""
        return Polynomial(self, np.asarray(coef, float))

    def least_squares(self, X: np.ndarray, Y: np.ndarray) -> Polynomial:
        """The polynomial ``Ψ(x) @ coef`` nearest to values Y at states X, in least squares.

        By the normal equations with a ridge of 1e-12 of the Gram matrix's
        mean diagonal: LAPACK's SVD or QR least squares is an order of
        magnitude slower here, and the fits this serves (inverse guesses)
        only need about 1e-8.

        Parameters
        ----------
        X : ndarray (N, n)
            States (state units), N >= M for a determined fit.
        Y : ndarray (N, k)
            Values of the k components at X.

        Returns
        -------
        Polynomial
            On this basis, coefficients (M, k).
        """
        V = self(X)
        G = gram_matrix(V)
        coef = np.linalg.solve(G + 1e-12 * np.trace(G) / G.shape[0] * np.eye(G.shape[0]),
                               V.T @ Y)
        return self.polynomial(coef)


def _legendre(s: np.ndarray, degree: int) -> tuple[np.ndarray, np.ndarray]:
    """P_k(s) and P'_k(s), k = 0..degree, by the three-term recurrences.

    ``P_{k+1} = ((2k+1) s P_k − k P_{k−1}) / (k+1)`` and
    ``P'_{k+1} = P'_{k−1} + (2k+1) P_k``, each operation into a buffer
    (a fifth to a third faster than the expressions' temporaries, same bits).
    """
    P = np.empty((degree + 1,) + s.shape)
    dP = np.empty_like(P)
    P[0], dP[0] = 1.0, 0.0
    if degree >= 1:
        P[1], dP[1] = s, 1.0
    a, b = np.empty(s.shape), np.empty(s.shape)
    for k in range(1, degree):
        np.multiply(s, 2 * k + 1, out=a)
        a *= P[k]
        np.multiply(P[k - 1], k, out=b)
        a -= b
        np.divide(a, k + 1, out=P[k + 1, ...])  # a view also for 0-d s
        np.multiply(P[k], 2 * k + 1, out=a)
        np.add(dP[k - 1], a, out=dP[k + 1, ...])
    return P, dP


@dataclass(frozen=True, eq=False)
class LegendreBasis(Basis):
    """Products of Legendre polynomials P_k of total degree <= `degree`.

    Orthogonal on the box, hence well conditioned for data spread over it.

    Parameters
    ----------
    lower, upper : ndarray, shape (n,)
        The box mapped onto ``[−1, 1]^n`` (in state units).
    degree : int
        Maximal total degree d >= 1.
    """

    @staticmethod
    def univariate(s: np.ndarray, degree: int) -> tuple[np.ndarray, np.ndarray]:
        """P_k(s) and P'_k(s), k = 0..degree, shape ``(degree + 1,) + s.shape``."""
        return _legendre(s, degree)


@dataclass(frozen=True, eq=False)
class MonomialBasis(Basis):
    """Monomials ``s^α`` of the scaled state (the paper's basis, on the data box).

    Parameters
    ----------
    lower, upper : ndarray, shape (n,)
        The box mapped onto ``[−1, 1]^n`` (in state units).
    degree : int
        Maximal total degree d >= 1.
    """

    @staticmethod
    def univariate(s: np.ndarray, degree: int) -> tuple[np.ndarray, np.ndarray]:
        """s^k and k s^(k−1), k = 0..degree, shape ``(degree + 1,) + s.shape``."""
        P = np.empty((degree + 1,) + s.shape)
        dP = np.empty_like(P)
        P[0], dP[0] = 1.0, 0.0
        for k in range(1, degree + 1):
            P[k] = P[k - 1] * s
            dP[k] = k * P[k - 1]
        return P, dP


@dataclass(frozen=True, eq=False)
class Polynomial:
    """A vector polynomial ``p(x) = Ψ(x) @ coef``, evaluated by a split contraction.

    The coordinates are split in two halves H₁, H₂; each basis member is
    ``ψ_α = a_{α₁}(s_{H₁}) · b_{α₂}(s_{H₂})`` with a, b the products of
    univariate factors over each half.  So ``p_k(x) = Σ_u a_u(x) Σ_v b_v(x) C_k[v, u]``,
    grouped by the degree of the first half's products (`_blocks`) so that
    the contraction costs ``k·M`` multiply-adds per state, as the direct
    route ``Ψ(x) @ coef`` does, without forming the N×M table of basis
    values.  Members whose coefficients are all zero (pruned by a sparse
    fit) are left out.

    Parameters
    ----------
    basis : Basis
        The basis.
    coef : ndarray (M, k)
        Coefficients of the k components.
    """

    basis: Basis
    coef: np.ndarray
    _split: int = field(init=False, repr=False)
    _u: tuple = field(init=False, repr=False)
    _tensor: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        keep = np.any(self.coef != 0.0, axis=1)
        keep[0] = True  # at least one member, so empty halves stay well formed
        E = self.basis.exponents[keep]
        h = (E.shape[1] + 1) // 2
        u1, p = np.unique(E[:, :h], axis=0, return_inverse=True)
        u2, q = np.unique(E[:, h:], axis=0, return_inverse=True)
        # The second half's products in order of degree (see `_blocks`).
        order = np.argsort(u2.sum(axis=1), kind="stable")
        rank = np.empty_like(order)
        rank[order] = np.arange(order.size)
        u2, q = u2[order], rank[q.reshape(-1)]
        k = self.coef.shape[1]
        C = np.zeros((u2.shape[0], k, u1.shape[0]))
        C[q.reshape(-1), :, p.reshape(-1)] = self.coef[keep]
        object.__setattr__(self, "_split", h)
        object.__setattr__(self, "_u", (u1, u2))
        object.__setattr__(self, "_tensor", C.reshape(u2.shape[0], -1))

    @cached_property
    def _blocks(self) -> list[tuple[np.ndarray, int, np.ndarray]]:
        """The contraction grouped by the degree e of the first half's products.

        A member ``a_u · b_v`` exists only when ``|u| + |v| <= d``, so the
        products a_u of degree e meet only the b_v of degree ``<= d − e``:
        with the b_v sorted by degree (as ``_u[1]`` is) these are a prefix of
        length L_e.  Returns ``[(rows_e, L_e, T_e)]`` with rows_e the a_u of
        degree e and ``T_e`` (k·|rows_e|, L_e) the coefficients (a zero row
        appended where that is odd), so the
        contraction costs k·M multiply-adds per row instead of k·U₁·U₂.
        """
        u1, u2 = self._u
        k = self.coef.shape[1]
        d1, d2 = u1.sum(axis=1), u2.sum(axis=1)
        C = self._tensor.reshape(u2.shape[0], k, u1.shape[0])  # (U2, k, U1)
        blocks = []
        for e in np.unique(d1):
            rows = np.flatnonzero(d1 == e)
            L = int(np.sum(d2 <= self.basis.degree - e))
            T = C[:L][:, :, rows].transpose(1, 2, 0).reshape(-1, L)
            # An even number of rows, for the BLAS kernels (`__call__`).
            T = np.vstack([T, np.zeros((T.shape[0] % 2, L))])
            blocks.append((rows, L, np.ascontiguousarray(T)))
        return blocks

    def __call__(self, X: np.ndarray, jacobian: bool = False, chunk: int = 2048
                 ) -> tuple[np.ndarray, np.ndarray | None]:
        """Values (N, k) at states X (N, n) and, if asked, the Jacobian (N, k, n).

        Rows are evaluated `chunk` at a time with the rows along the last
        axis of every temporary (contiguous products; chunks that stay in
        cache), by `_blocks` (k·M multiply-adds per row and value).  The
        inner sums are BLAS products on one thread (threads on these small
        products are up to 100× slower on a loaded machine), with the rows
        as the product's columns.  OpenBLAS sums each column in the same
        order whatever the width only for a left factor of an even number
        of rows and more than one column (otherwise other kernels take some
        columns, 1e-15 apart), so `_blocks` pads each block's coefficients to
        an even number of rows and `_contract` gives a one-row chunk two
        copies of it: a row's value does not depend on the other rows of X
        (bit for bit on OpenBLAS's Haswell kernels, measured; other kernels
        for small products may differ in the last bits).
        """
        with one_blas_thread():
            return self._evaluate(X, jacobian, chunk)

    def _evaluate(self, X: np.ndarray, jacobian: bool, chunk: int
                  ) -> tuple[np.ndarray, np.ndarray | None]:
        N, n = X.shape
        k = self.coef.shape[1]
        blocks = self._blocks
        out = np.empty((N, k))
        D = np.empty((N, k, n)) if jacobian else None
        for a in range(0, N, chunk):
            sl = slice(a, a + chunk)
            # (d+1, n, c): rows last; from contiguous s, which the recurrence
            # walks faster than the transposed view.
            P, dP = self.basis.univariate(np.ascontiguousarray(self.basis.scale(X[sl]).T),
                                          self.basis.degree)
            (A1, dA1), (A2, dA2) = [_half(P, dP, u, j0, jacobian)
                                    for u, j0 in zip(self._u, (0, self._split), strict=True)]
            # The value and the first half's partials share the inner sums over A2.
            first = _contract(blocks, A2, [A1, *dA1], k)
            out[sl] = first[0]
            if jacobian:
                D[sl, :, :self._split] = first[1:].transpose(1, 2, 0)
                for j, dA in enumerate(dA2):
                    D[sl, :, self._split + j] = _contract(blocks, dA, [A1], k)[0]
        if jacobian:
            D /= self.basis.halfwidth
        return out, D


def _contract(blocks: list[tuple[np.ndarray, int, np.ndarray]], A2: np.ndarray,
              A1s: list[np.ndarray], k: int) -> np.ndarray:
    """``Σ_u A1[u] Σ_v A2[v] C[v, :, u]`` for each A1 of `A1s`, shape (len(A1s), c, k).

    Over the degree blocks of `Polynomial`; the inner sums over A2 (BLAS
    products, one row a column) are formed once and serve every A1.
    """
    c = A2.shape[1]
    out = np.zeros((len(A1s), k, c))
    wide = np.repeat(A2, 2, axis=1) if c == 1 else A2  # see `Polynomial.__call__`
    for rows, L, T in blocks:
        B = (T @ wide[:L])[:k * rows.size, :c].reshape(k, rows.size, c)
        for q, A1 in enumerate(A1s):
            out[q] += np.einsum("kuc,uc->kc", B, A1[rows])
    return out.transpose(0, 2, 1)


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
