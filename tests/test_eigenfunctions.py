"""Spectrum and eigenfunction fit against exact answers (linear and conjugate-linear systems)."""

from __future__ import annotations

import control as ct
import numpy as np
import pytest
import scipy.linalg

import koopreach as kr
from koopreach.koopman.basis import LegendreBasis, MonomialBasis
from koopreach.koopman.eigenfunctions import fit_eigenfunctions
from koopreach.koopman.spectrum import real_rows, spectrum

ROUTES = ["ridge", "l1"]

# A real matrix with eigenvalues −1 ± 2i, −3, −0.7 (no resonance λ_i = Σ k_j λ_j
# with 2 <= |k| <= 3), in non-trivial eigen-coordinates.
_T = np.array([[1.0, 0.3, -0.2, 0.1], [0.2, 1.0, 0.4, -0.3], [-0.1, 0.5, 1.0, 0.2],
               [0.3, -0.2, 0.1, 1.0]])
A4 = _T @ np.array([[-1.0, 2.0, 0, 0], [-2.0, -1.0, 0, 0], [0, 0, -3.0, 0],
                    [0, 0, 0, -0.7]]) @ np.linalg.inv(_T)


def _g(X: np.ndarray) -> np.ndarray:
    """Polynomial change of coordinates y = g(x), with a polynomial inverse."""
    x1, x2, x3, x4 = X.T
    return np.column_stack([x1, x2, x3 + x1 ** 2, x4 + x1 * x2])


def _f_conjugate(X: np.ndarray) -> np.ndarray:
    """f = Dg⁻¹ A g: the flow is conjugate to y' = A4 y, so φ = wᵀ g(x) exactly."""
    x1, x2 = X[:, 0], X[:, 1]
    Y = _g(X) @ A4.T
    out = Y.copy()
    out[:, 2] = Y[:, 2] - 2 * x1 * Y[:, 0]
    out[:, 3] = Y[:, 3] - x2 * Y[:, 0] - x1 * Y[:, 1]
    return out


def _data(n: int, seed: int = 0, L: int = 1500) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-0.6, 0.9, (L, n))  # a box off-centre from x* = 0


# -- spectrum -------------------------------------------------------------------------------

def test_spectrum_orders_pairs_and_gives_left_eigenvectors():
    lam, W, kinds = spectrum(A4)
    np.testing.assert_allclose(sorted(lam.real), [-3.0, -1.0, -1.0, -0.7], atol=1e-12)
    assert kinds.tolist() == [0, 1, 2, 0]  # sorted by real part: −3, pair, −0.7
    assert lam[1] == np.conj(lam[2]) and lam[1].imag > 0
    np.testing.assert_allclose(W.T @ A4, np.diag(lam) @ W.T, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(W, axis=0), 1.0, rtol=1e-12)
    # real_rows: linear part of the real coordinates (Re φ, Im φ of the pair).
    T = real_rows(W, kinds)
    np.testing.assert_allclose(T[:, 1] + 1j * T[:, 2], W[:, 1], atol=1e-15)


@pytest.mark.parametrize("A, match", [
    (np.array([[0.0, 1.0], [-1.0, 0.0]]), "not hyperbolic"),
    (np.array([[-1.0, 1.0], [0.0, -1.0]]), "not diagonalizable"),
])
def test_spectrum_rejects(A, match):
    with pytest.raises(ValueError, match=match):
        spectrum(A)


# -- exact answers --------------------------------------------------------------------------

@pytest.mark.parametrize("route", ROUTES)
def test_linear_system_gives_the_linear_eigenfunctions(route):
    X = _data(4)
    basis = LegendreBasis.on_data(X, 3)
    ef, report = fit_eigenfunctions(A4, np.zeros(4), X, X @ A4.T, basis, route=route)
    lam, W, kinds = spectrum(A4)
    Xt = _data(4, seed=1, L=300)
    np.testing.assert_allclose(ef(Xt), Xt @ real_rows(W, kinds), atol=1e-12)
    assert np.abs(ef.coef[basis.nonlinear]).max() <= 1e-12
    assert report.terms == (0, 0, 0) if route == "l1" else True


def test_evolution_is_the_linear_flow_in_eigenfunction_coordinates():
    """E(t) in closed form, for a real eigenvalue, a pair and a real one (kinds 0, 1, 2, 0):
    ``Φ(e^{At} x) = E(t) Φ(x)`` for the linear system (exact), and expm of the generator,
    for scalar times and one time per row, negative ones included."""
    X = _data(4)
    ef, _ = fit_eigenfunctions(A4, np.zeros(4), X, X @ A4.T, LegendreBasis.on_data(X, 3))
    assert ef.kinds.tolist() == [0, 1, 2, 0]
    Xt = _data(4, seed=2, L=50)
    ts = np.array([-0.4, 0.0, 0.3, 1.7])
    for t, Et in zip(ts, ef.evolution(ts), strict=True):
        for E in (ef.evolution(float(t)), Et):
            np.testing.assert_allclose(E, scipy.linalg.expm(ef.generator() * t), atol=1e-13)
            np.testing.assert_allclose(ef(Xt @ scipy.linalg.expm(A4 * t).T), ef(Xt) @ E.T,
                                       atol=1e-11)


@pytest.mark.parametrize("route", ROUTES)
@pytest.mark.parametrize("family", [LegendreBasis, MonomialBasis])
def test_conjugate_linear_system_gives_the_exact_eigenfunctions(route, family):
    X = _data(4)
    FX = _f_conjugate(X)
    basis = family.on_data(X, 3)
    ef, report = fit_eigenfunctions(A4, np.zeros(4), X, FX, basis, route=route)
    lam, W, kinds = spectrum(A4)
    Xt = _data(4, seed=2, L=400)
    exact = _g(Xt) @ real_rows(W, kinds)
    np.testing.assert_allclose(ef(Xt), exact, atol=1e-9 * np.abs(exact).max())
    np.testing.assert_allclose(ef.residual(Xt, _f_conjugate(Xt)), 0.0, atol=1e-8)
    if route == "l1" and family is LegendreBasis:
        # The nonlinear part of wᵀ g is w₃ x1² + w₄ x1 x2: after removing the
        # affine part, the members P2(s1) and P1(s1)P1(s2) only — the ℓ1 QP
        # keeps exactly those (a pair counts Re and Im coefficients).
        assert report.terms == (2, 4, 2), report.terms
        assert all(it > 0 for it in report.iterations)
        nonzero = np.flatnonzero(np.any(ef.coef[basis.nonlinear] != 0.0, axis=1))
        kept = basis.exponents[basis.nonlinear][nonzero]
        assert sorted(map(tuple, kept)) == [(1, 1, 0, 0), (2, 0, 0, 0)]


def test_second_order_system_with_known_eigenfunction():
    # x1' = μ x1, x2' = λ (x2 − x1²): φ1 = x1, φ2 = x2 − λ/(λ − 2μ) x1².
    mu, lam = -1.0, -2.5
    X = np.random.default_rng(3).uniform([-1.0, -0.5], [1.5, 1.0], (800, 2))
    FX = np.column_stack([mu * X[:, 0], lam * (X[:, 1] - X[:, 0] ** 2)])
    A = np.diag([mu, lam])
    for route in ROUTES:
        ef, _ = fit_eigenfunctions(A, np.zeros(2), X, FX, LegendreBasis.on_data(X, 4),
                                   route=route)
        P = ef(X)
        b = lam / (lam - 2 * mu)
        # spectrum orders −2.5 first; unit left eigenvectors up to sign.
        np.testing.assert_allclose(np.abs(P[:, 0]), np.abs(X[:, 1] - b * X[:, 0] ** 2),
                                   atol=1e-10)
        np.testing.assert_allclose(np.abs(P[:, 1]), np.abs(X[:, 0]), atol=1e-10)


# -- the two routes on a non-polynomial eigenfunction ---------------------------------------

def _duffing(X: np.ndarray) -> np.ndarray:
    return np.column_stack([X[:, 1], -X[:, 0] - 2.0 * X[:, 0] ** 3 - 0.3 * X[:, 1]])


def test_l1_route_is_sparse_and_agrees_with_ridge():
    X = np.random.default_rng(4).uniform([-0.4, -0.6], [0.7, 0.5], (3000, 2))
    A = np.array([[0.0, 1.0], [-1.0, -0.3]])
    basis = LegendreBasis.on_data(X, 11)
    ridge, rr = fit_eigenfunctions(A, np.zeros(2), X, _duffing(X), basis, route="ridge")
    l1, rl = fit_eigenfunctions(A, np.zeros(2), X, _duffing(X), basis, route="l1",
                                sparsity_tol=0.5)
    # ℓ1 active: members dropped (exact zeros), at most 50 % more residual.
    # (Few are dropped: the Legendre coefficients of a non-polynomial
    # eigenfunction are dense; total degree is already a good truncation.)
    assert rl.terms[0] < rl.candidates[0] == 2 * (basis.size - 3)
    assert rl.l1_weight[0] > 0 and rl.iterations[0] > 0
    assert rl.residual[0] <= 1.5 * rr.residual[0] + 1e-12
    assert rr.terms[0] == rr.candidates[0]
    # Held-out PDE residual: both fits are eigenfunctions to < 1e-3.  (Not
    # pointwise equal: away from x* the data leave near-solutions, products
    # with near-invariants, which the two regularizers resolve differently.)
    Xt = np.random.default_rng(5).uniform([-0.4, -0.6], [0.7, 0.5], (500, 2))
    held = [np.max(ef.residual(Xt, _duffing(Xt))) for ef in (ridge, l1)]
    assert max(held) < 1e-3 and held[1] <= 1.5 * held[0], held


def test_pair_ridge_as_hermitian_system_equals_the_real_block_solve():
    # Two routes to one answer: the M × M Hermitian solve of a pair problem and
    # the 2M × 2M real one it is the real form of ([[D1, D2], [D2ᵀ, D1]]).
    from koopreach.koopman import eigenfunctions as ef_mod

    rng = np.random.default_rng(7)
    m = 30
    R = rng.normal(size=(200, m)) + 1j * rng.normal(size=(200, m))
    R[:, 3] *= 1e3  # unequal columns, so that the halves' scaling is exercised
    Rr = np.block([[R.real, -R.imag], [R.imag, R.real]])  # real form of R
    sr = rng.normal(size=400)  # a target R c cannot reach: the residual is not 0
    H = R.conj().T @ R
    D1, D2 = H.real, -H.imag
    np.testing.assert_allclose(np.block([[D1, D2], [D2.T, D1]]), Rr.T @ Rr, atol=1e-6)
    q, ss = -Rr.T @ sr, float(sr @ sr)
    pair = ef_mod._ridge_pair(D1, D2, q, ss, 1e-10)
    real = ef_mod._solve_problem(np.block([[D1, D2], [D2.T, D1]]), q, ss, 1e-10, "ridge",
                                 "osqp", 0.05)
    np.testing.assert_allclose(pair.c, real.c, rtol=1e-9, atol=1e-12 * np.abs(real.c).max())
    assert 0.5 < real.residual < 1.0  # 200 complex rows, 30 unknowns
    assert pair.residual == pytest.approx(real.residual, rel=1e-8)
    assert pair.terms == real.terms == 2 * m
    assert np.isfinite(pair.condition) and pair.condition >= 1.0


def test_fit_rejects_bad_arguments():
    X = _data(4, L=200)
    basis = LegendreBasis.on_data(X, 3)
    with pytest.raises(ValueError, match="route"):
        fit_eigenfunctions(A4, np.zeros(4), X, X @ A4.T, basis, route="lasso")
    with pytest.raises(ValueError, match="solver"):
        fit_eigenfunctions(A4, np.zeros(4), X, X @ A4.T, basis, route="l1", solver="nope")
    with pytest.raises(TypeError, match="basis"):
        fit_eigenfunctions(A4, np.zeros(4), X, X @ A4.T, 3)
    with pytest.raises(ValueError, match="degree"):
        fit_eigenfunctions(A4, np.zeros(4), X, X @ A4.T, LegendreBasis.on_data(X, 1))


def test_estimator_takes_the_l1_route_from_config(monkeypatch):
    # kr.config.defaults["fit.route"] = "l1": the estimator's fit is the
    # sparse QP; on a linear system every nonlinear member is dropped
    # (exact zeros, where ridge leaves round-off), and the set is the exact one.
    monkeypatch.setitem(kr.config.defaults, "fit.route", "l1")
    sys = ct.ss(A4, np.zeros((4, 1)), np.eye(4), 0)
    S = kr.Ball([0.5, 0.2, -0.3, 0.1], 0.3)
    reach = kr.KoopmanReach(sys)
    R = reach.forward(S, 0.5)
    for C in reach.coef_:
        assert np.all(C[5:] == 0.0)
    E = scipy.linalg.expm(-A4 * 0.5)
    X = S.center + np.random.default_rng(6).normal(scale=0.3, size=(500, 4)) @ \
        scipy.linalg.expm(A4 * 0.5).T
    np.testing.assert_allclose(R.level(X), S.level(X @ E.T), atol=1e-7)
