"""Polynomial bases: exponents, values, Lie derivatives, Gram, fold-back, evaluator."""

from __future__ import annotations

from itertools import product
from math import comb

import numpy as np
import pytest
from numpy.polynomial import legendre
from threadpoolctl import threadpool_info

import koopreach.koopman.basis as basis_mod
from koopreach._rows import row_max, row_norm, row_sumsq
from koopreach.koopman.basis import (
    Basis,
    LegendreBasis,
    MonomialBasis,
    gram_matrix,
    total_degree_exponents,
)

FAMILIES = [LegendreBasis, MonomialBasis]


def brute_force_exponents(n: int, d: int) -> np.ndarray:
    rows = [a for a in product(range(d + 1), repeat=n) if sum(a) <= d]
    rows.sort(key=lambda a: (sum(a), tuple(-v for v in a)))
    return np.array(rows, dtype=int).reshape(-1, n)


@pytest.mark.parametrize("n, d", [(1, 4), (2, 5), (3, 3), (4, 5), (6, 3), (5, 0)])
def test_exponents_match_brute_force_order(n, d):
    np.testing.assert_array_equal(total_degree_exponents(n, d), brute_force_exponents(n, d))


def test_exponents_at_large_n_are_complete_and_distinct():
    # (d+1)^n = 4^20 ≈ 1e12 candidates: only an O(M) enumeration gets here.
    E = total_degree_exponents(20, 3)
    assert E.shape == (comb(23, 3), 20)
    assert np.unique(E, axis=0).shape[0] == E.shape[0]
    assert E.sum(axis=1).max() == 3 and np.all(np.diff(E.sum(axis=1)) >= 0)
    np.testing.assert_array_equal(E[1:21], np.eye(20, dtype=int))


@pytest.mark.parametrize("n, d", [(0, 2), (2, -1), (2.5, 2)])
def test_exponents_reject_bad_arguments(n, d):
    with pytest.raises(ValueError, match="n must|degree must"):
        total_degree_exponents(n, d)


def _box(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    lo = rng.uniform(-2.0, 0.0, n)
    hi = lo + rng.uniform(0.5, 3.0, n)
    X = lo + rng.random((50, n)) * (hi - lo)
    return lo, hi, X


def test_legendre_values_are_products_of_numpy_legendre():
    lo, hi, X = _box(3)
    B = LegendreBasis(lo, hi, 4)
    S = B.scale(X)
    V = B(X)
    for k, alpha in enumerate(B.exponents):
        expect = np.prod([legendre.legval(S[:, j], np.eye(5)[a]) for j, a in enumerate(alpha)],
                         axis=0)
        np.testing.assert_allclose(V[:, k], expect, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("degree", [1, 2, 5, 9])
def test_legendre_recurrence_gives_numpy_values_and_derivatives(degree):
    # On a strided view: the recurrence does not assume contiguous input.
    s = np.random.default_rng(4).uniform(-1.3, 1.3, (257, 3)).T
    P, dP = basis_mod._legendre(s, degree)
    for k in range(degree + 1):
        e = np.eye(degree + 1)[k]
        np.testing.assert_allclose(P[k], legendre.legval(s, e), rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(dP[k], legendre.legval(s, legendre.legder(e)),
                                   rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("shape", [(), (5,), (3, 257)])
def test_legendre_recurrence_keeps_the_expressions_bits(shape):
    # The buffered recurrence performs the expressions' operations in order.
    s = np.random.default_rng(6).uniform(-1.3, 1.3, shape)
    s = s.T if s.ndim == 2 else s
    P, dP = basis_mod._legendre(s, 9)
    for k in range(1, 9):
        np.testing.assert_array_equal(P[k + 1], ((2 * k + 1) * s * P[k] - k * P[k - 1]) / (k + 1))
        np.testing.assert_array_equal(dP[k + 1], dP[k - 1] + (2 * k + 1) * P[k])


def test_row_max_is_numpy_max_along_rows():
    rng = np.random.default_rng(5)
    for shape in [(1000, 4), (7, 16), (5, 1), (0, 3)]:
        A = rng.normal(size=shape)
        if A.size:
            A[0, -1] = np.nan  # propagates, as in max
        out = row_max(A)
        np.testing.assert_array_equal(out, A.max(axis=1, initial=-np.inf))
        if A.size:
            assert not np.shares_memory(out, A)


def test_row_sums_of_squares_are_numpy_sums_along_rows():
    """Bit for bit below eight columns (numpy adds them in order); to rounding above."""
    rng = np.random.default_rng(6)
    for shape in [(1000, 4), (9, 7), (5, 1), (0, 3), (300, 16)]:
        A = rng.normal(size=shape) * 10.0 ** rng.uniform(-3, 3, shape)
        if A.size:
            A[0, -1] = np.nan
        check = (np.testing.assert_array_equal if shape[1] < 8 else
                 lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-15))
        check(row_sumsq(A), np.sum(A * A, axis=1))
        check(row_norm(A), np.linalg.norm(A, axis=1))


def test_monomial_values_are_powers_of_scaled_states():
    lo, hi, X = _box(3)
    B = MonomialBasis(lo, hi, 3)
    expect = np.prod(B.scale(X)[:, None, :] ** B.exponents[None], axis=2)
    np.testing.assert_allclose(B(X), expect, rtol=1e-12)


@pytest.mark.parametrize("family", FAMILIES)
def test_lie_derivative_matches_jacobian_and_finite_differences(family, monkeypatch):
    lo, hi, X = _box(4, seed=1)
    FX = np.random.default_rng(2).normal(size=X.shape)
    B = family(lo, hi, 4)
    monkeypatch.setattr(basis_mod, "CHUNK_ENTRIES", 7 * B.size)  # several row chunks
    V, G = B.derivative_along(X, FX)
    np.testing.assert_allclose(V, B(X), rtol=1e-13)
    J = B.jacobian(X)
    np.testing.assert_allclose(G, np.einsum("kmj,kj->km", J, FX), rtol=1e-10, atol=1e-12)
    h = 1e-6
    fd = (B(X + h * FX) - B(X - h * FX)) / (2 * h)
    np.testing.assert_allclose(G, fd, rtol=1e-6, atol=1e-6)


def test_gram_matches_explicit_tables(monkeypatch):
    lo, hi, X = _box(3, seed=3)
    rng = np.random.default_rng(4)
    FX, Y = rng.normal(size=X.shape), rng.normal(size=(X.shape[0], 2))
    B = LegendreBasis(lo, hi, 3)
    monkeypatch.setattr(basis_mod, "CHUNK_ENTRIES", 9 * B.size)
    nl = B.nonlinear
    x0 = 0.5 * (lo + hi)
    a0 = rng.normal(size=B.size - 4)
    Bm = rng.normal(size=(B.size - 4, 3))
    ZZ, ZY = B.gram(X, FX, Y, members=nl, affine=(x0, a0, Bm))
    V, G = B.derivative_along(X, FX)
    U = V[:, nl] - a0 - (X - x0) @ Bm.T
    GU = G[:, nl] - FX @ Bm.T
    Z = np.hstack([U, GU])
    np.testing.assert_allclose(ZZ, Z.T @ Z, rtol=1e-11, atol=1e-10)
    np.testing.assert_allclose(ZY, Z.T @ Y, rtol=1e-11, atol=1e-10)


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("n", [1, 5, 12])
def test_polynomial_evaluator_matches_basis_times_coef(family, n):
    lo, hi, X = _box(n, seed=5)
    B = family(lo, hi, 3)
    coef = np.random.default_rng(6).normal(size=(B.size, 3))
    coef[2:min(30, B.size - 1)] = 0.0  # pruned members (a sparse fit) must not change it
    poly = B.polynomial(coef)
    val, jac = poly(X, jacobian=True, chunk=17)
    np.testing.assert_allclose(poly(X, chunk=17)[0], val, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(val, B(X) @ coef, rtol=1e-11, atol=1e-11)
    np.testing.assert_allclose(jac, np.einsum("kmj,mi->kij", B.jacobian(X), coef),
                               rtol=1e-10, atol=1e-10)


def _blas_architectures() -> set[str]:
    """The OpenBLAS kernel families numpy and scipy run on (threadpoolctl)."""
    return {str(i.get("architecture")) for i in threadpool_info() if i["user_api"] == "blas"}


@pytest.mark.parametrize("n, degree, k", [(1, 9, 1), (2, 7, 2), (3, 7, 3), (4, 5, 4),
                                           (5, 3, 5), (7, 3, 7), (5, 3, 2), (8, 3, 8)])
def test_a_rows_value_does_not_depend_on_the_batch(n, degree, k):
    """`Polynomial`: bit for bit the same value and Jacobian of a row in any batch and chunk.

    The inner sums are BLAS products, whose kernels differ for a one-column
    product and for a left factor of an odd number of rows (found by review:
    odd state dimensions gave last-bit differences at batch sizes 2, 3, 5,
    9, 33 and 2049).  Against the whole batch of 3000 rows: single rows,
    small batches, a shuffled batch, chunks of 1, 7 and 2049.  Bit for bit
    on the OpenBLAS kernels this was measured on (Haswell, which OpenBLAS
    also runs on AMD Zen); to 1e-13 on others, whose kernels for small
    products may sum in another order.
    """
    if _blas_architectures() <= {"Haswell", "Zen"}:
        same = np.array_equal
    else:
        def same(a, b):
            return np.allclose(a, b, rtol=1e-13, atol=1e-13)
    lo, hi, X = _box(n, seed=7)
    X = np.vstack([X] * (3000 // X.shape[0] + 1))[:3000] * np.linspace(0.9, 1.0, 3000)[:, None]
    B = LegendreBasis(lo, hi, degree)
    poly = B.polynomial(np.random.default_rng(8).normal(size=(B.size, k)))
    ref, jac = poly(X, jacobian=True)
    for size in (1, 2, 3, 5, 9, 33, 2049):
        for a in (0, 1, 1000):
            v, J = poly(X[a:a + size], jacobian=True)
            assert same(v, ref[a:a + size]) and same(J, jac[a:a + size])
    order = np.random.default_rng(9).permutation(3000)
    v, J = poly(X[order], jacobian=True)
    assert same(v, ref[order]) and same(J, jac[order])
    for chunk in (1, 7, 2049):
        v, J = poly(X, jacobian=True, chunk=chunk)
        assert same(v, ref) and same(J, jac)


@pytest.mark.parametrize("family", FAMILIES)
def test_fold_affine_reproduces_the_affine_part(family):
    lo, hi, X = _box(3, seed=7)
    B = family(lo, hi, 3)
    rng = np.random.default_rng(8)
    coef = rng.normal(size=(B.size - 4, 2))
    lin, const, x0 = rng.normal(size=(3, 2)), rng.normal(size=2), rng.normal(size=3)
    full = B.fold_affine(coef, lin, const, x0)
    expect = B(X)[:, B.nonlinear] @ coef + (X - x0) @ lin + const
    np.testing.assert_allclose(B(X) @ full, expect, rtol=1e-11, atol=1e-11)


def test_factories_keep_the_family():
    lo, hi, X = _box(3)
    for family in FAMILIES:
        B = family.on_data(X, 3)
        assert isinstance(B, family) and isinstance(B, Basis)
        assert B.size == family.count(3, 3) == comb(6, 3)
        np.testing.assert_allclose(np.abs(B.scale(X)).max(axis=0), 1 / 1.1, rtol=1e-9)
        C = B.with_box(lo - 1, hi + 1, degree=4)
        assert type(C) is family and C.degree == 4 and C.size == comb(7, 3)


def test_basis_is_abstract_and_validates():
    with pytest.raises(TypeError):
        Basis(np.zeros(2), np.ones(2), 2)
    with pytest.raises(ValueError, match="upper must exceed lower"):
        LegendreBasis(np.ones(2), np.ones(2), 2)
    with pytest.raises(ValueError, match="degree"):
        LegendreBasis(np.zeros(2), np.ones(2), 0)
    with pytest.raises(ValueError, match="equal-length"):
        LegendreBasis(np.zeros(2), np.ones(3), 2)


def test_gram_matrix_is_the_full_symmetric_product():
    Z = np.random.default_rng(7).normal(size=(50, 9))
    for table in (Z, np.asfortranarray(Z)):  # C order, and a transposed (M, N) table
        np.testing.assert_allclose(gram_matrix(table), Z.T @ Z, rtol=1e-13, atol=1e-12)
    np.testing.assert_array_equal(gram_matrix(np.zeros((0, 3))), np.zeros((3, 3)))


@pytest.mark.parametrize("family", FAMILIES)
def test_along_is_values_and_jacobian_times_f(family, monkeypatch):
    monkeypatch.setattr(basis_mod, "CHUNK_ENTRIES", 40)  # several row chunks
    lo, hi, X = _box(5, seed=8)
    B = family(lo, hi, 3)
    rng = np.random.default_rng(9)
    coef, FX = rng.normal(size=(B.size, 2)), rng.normal(size=X.shape)
    values, lie = B.along(X, FX, coef)
    np.testing.assert_allclose(values, B(X) @ coef, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(lie, np.einsum("kmj,kj,mi->ki", B.jacobian(X), FX, coef),
                               rtol=1e-11, atol=1e-11)
