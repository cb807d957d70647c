"""The conjugacy's flow map: row independence, chunking and trust, against accurate flows."""

from __future__ import annotations

import dataclasses

import control as ct
import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from paper_fit import PAPER_BALL, T, paper_fit, start_states
from truth import accurate_flow, shell

import koopreach as kr
from koopreach.koopman.basis import LegendreBasis
from koopreach.koopman.conjugacy import Conjugacy
from koopreach.systems.dynamics import vector_field


def _duffing(t, x, u, p):
    return np.array([x[1], -x[0] - p["k3"] * x[0] ** 3 - 0.3 * x[1]])


def _finite(X: np.ndarray) -> np.ndarray:
    """X with NaN and huge entries (blown-up or rejected rows) set to 1e6: far outside."""
    return np.clip(np.nan_to_num(X, nan=1e6), -1e6, 1e6)


@pytest.fixture(scope="module")
def paper() -> tuple[Conjugacy, np.ndarray, np.ndarray]:
    """The hand-fitted conjugacy (`paper_fit`), 3000 shell states mapped to t = 0.5 s
    by DOP853 (rtol 1e-10), and their pre-images (the truth)."""
    pre, _ = shell(PAPER_BALL.center, 0.3, 3000, seed=4)
    F = vector_field(kr.quarter_car())
    return paper_fit()[1], accurate_flow(F, pre, [T])[0], pre


def test_pullback_matches_the_accurate_flow(paper):
    """The fixture is a good flow map: pre-images within 1e-5 of the truth."""
    conj, Y, pre = paper
    X0, ok, _ = conj.pullback(Y, T)
    assert ok.all()
    np.testing.assert_allclose(X0, pre, rtol=0, atol=1e-5)


@settings(max_examples=25, deadline=None)
@given(st.data())
def test_rows_do_not_depend_on_the_rest_of_the_batch(paper, data):
    """Issue 9.1: mixing in far rows, shuffling and chunking change no row's answer.

    Bitwise for the states and flags, except for the last-bit rounding of BLAS
    matrix products on batches of other shapes: tolerance 1e-12 (state units,
    the states are O(1)); the bug moved rows by up to 1e-2.
    """
    conj, Y, _ = paper
    rows = data.draw(st.lists(st.integers(0, Y.shape[0] - 1), min_size=1, max_size=300,
                              unique=True))
    far = data.draw(st.lists(st.lists(st.floats(-1e4, 1e4), min_size=4, max_size=4),
                             max_size=5))
    far = np.array(far, float).reshape(-1, 4)
    chunk = data.draw(st.integers(1, 400))
    batch = np.vstack([Y[rows], far])
    order = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1))).permutation(
        batch.shape[0])
    X0, ok, _ = conj.pullback(batch[order], T, chunk=chunk)
    back = np.empty_like(order)
    back[order] = np.arange(order.size)
    X0, ok = X0[back][:len(rows)], ok[back][:len(rows)]
    ref, ref_ok, _ = conj.pullback(Y, T)
    np.testing.assert_array_equal(ok, ref_ok[rows])
    np.testing.assert_allclose(X0, ref[rows], rtol=0, atol=1e-12)


def test_chunked_pullback_is_identical_and_bounded(paper):
    """Chunks of any size give the same states, Jacobians and flags."""
    conj, Y, _ = paper
    X0, ok, J = conj.pullback(Y, T, jacobian=True)
    for chunk in (1, 7, 1000):
        X1, ok1, J1 = conj.pullback(Y, T, jacobian=True, chunk=chunk)
        np.testing.assert_array_equal(ok1, ok)
        np.testing.assert_allclose(X1, X0, rtol=0, atol=1e-12)
        np.testing.assert_allclose(J1, J, rtol=1e-10, atol=0)
    with pytest.raises(ValueError, match="chunk"):
        conj.pullback(Y, T, chunk=0)


def test_duffing_far_row_changes_no_answer():
    """Issue 9.1, the reported case: Duffing (k3 = 1) forward set at 2 s.

    5000 shell states of the ball (1, 0.5), r = 0.3, against DOP853 rtol 1e-10:
    appending the row (10, 10) made 1199 of them wrong (0 alone) on the old
    batch-wide tolerance.  Now the answers and levels are identical, and the
    far row itself is outside.
    """
    sys = ct.nlsys(_duffing, states=2, inputs=0, params={"k3": 1.0}, name="duffing")
    S = kr.Ball([1.0, 0.5], 0.3)
    R = kr.KoopmanReach(sys).forward(S, 2.0)
    X0, inside = shell(S.center, 0.3, 5000)
    Y = accurate_flow(vector_field(sys), X0, [2.0])[0]
    alone = R.level(Y)
    mixed = R.level(np.vstack([Y, [[10.0, 10.0]]]))
    np.testing.assert_array_equal(mixed[:-1], alone)
    assert mixed[-1] > 0
    assert np.sum((alone <= 0) != inside) <= 5  # 99.9 % of the shell


def test_start_box_rejects_only_states_outside_the_set(paper):
    """Cheap rejection: no reached row changes, no state of the set is rejected.

    Uniform states in the box of the tube at t = 0.5 s, against DOP853 rtol
    1e-10 pulled back to the ball.  With the Φ-box of the start states most
    far states are rejected after one evaluation of Φ (their states NaN);
    every rejected state is truly outside the ball's forward set.
    """
    conj, Y, _ = paper
    rng = np.random.default_rng(5)
    lo, hi = Y.min(axis=0), Y.max(axis=0)
    U = rng.uniform(lo, hi, (4000, 4))
    with np.errstate(all="ignore"):
        truth = PAPER_BALL.contains(_finite(
            accurate_flow(vector_field(kr.quarter_car()), U, [-T])[0]))
    tight = Conjugacy(conj.sign, (conj.segments[0].with_start_states(start_states()),))
    loose, fast = conj.trace(U, T), tight.trace(U, T)
    assert not np.any(truth & ~fast.reached)
    assert np.mean(~fast.reached) >= 0.8
    assert np.all(np.isnan(fast.states[~fast.reached]))
    np.testing.assert_array_equal(fast.ok, loose.ok & fast.reached)
    kept = fast.reached
    np.testing.assert_array_equal(fast.states[kept], loose.states[kept])
    inside = fast.ok & PAPER_BALL.contains(_finite(fast.states))
    assert np.mean(inside == truth) >= 0.999


@pytest.mark.parametrize(("n", "degree"), [(1, 9), (2, 7), (3, 4), (4, 5), (5, 3)])
def test_polynomial_blocks_match_the_dense_basis(n, degree):
    """The blocked split contraction against ``Ψ(X) @ C`` and ``∂Ψ/∂x`` (rtol 1e-12).

    Rows beyond the box too (scaled up to ±1.5), chunks of 1 and 7 rows.
    """
    rng = np.random.default_rng(n * 10 + degree)
    basis = LegendreBasis(-rng.uniform(1, 2, n), rng.uniform(1, 2, n), degree)
    C = rng.normal(size=(basis.size, 3))
    X = rng.uniform(1.5 * basis.lower, 1.5 * basis.upper, (40, n))
    poly = basis.polynomial(C)
    dense = basis(X) @ C
    jac = np.einsum("kmj,mi->kij", basis.jacobian(X), C)
    for chunk in (1, 7, 2048):
        values, D = poly(X, jacobian=True, chunk=chunk)
        np.testing.assert_allclose(values, dense, rtol=1e-12, atol=1e-12 * np.abs(dense).max())
        np.testing.assert_allclose(D, jac, rtol=1e-12, atol=1e-12 * np.abs(jac).max())


def test_per_row_times_are_the_scalar_pushforward(paper):
    """`pushforward` with one elapsed time per row gives the one-time call's rows, and
    `Eigenfunctions.evolution` of an array of times is expm of each."""
    conj = paper[0]
    X0 = PAPER_BALL.sample(300, seed=4)
    t = np.repeat([0.0, 0.1, 0.37, T], 75)
    Y, ok = conj.pushforward(X0, t)
    for tk in np.unique(t):
        rows = t == tk
        Yk, okk = conj.pushforward(X0[rows], float(tk))
        np.testing.assert_allclose(Y[rows], Yk, rtol=0, atol=1e-12)
        assert np.array_equal(ok[rows], okk)
    ef = conj.segments[0].ef
    for tk in (-0.3, 0.0, 0.2):
        expm = scipy.linalg.expm(ef.generator() * tk)
        np.testing.assert_allclose(ef.evolution(np.array([tk]))[0], expm, rtol=0, atol=1e-12)
        np.testing.assert_allclose(ef.evolution(tk), expm, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="one finite elapsed time"):
        conj.pushforward(X0, -t)


def test_guess_error_bounds_the_inverse_guess_on_fresh_states(paper):
    """`Segment.guess_error`, measured on held-out states, bounds the guess on others.

    Measured on 2000 boundary states of the tube (independent of the data),
    it bounds the distance of the unpolished guess from the polished
    pre-image of 3000 fresh shell states at t = 0.5 s within a factor 3
    (`query.guess_safety` is 10; measured: 1.2).
    """
    conj, Y, pre = paper
    seg = conj.segments[0]
    check = accurate_flow(vector_field(kr.quarter_car()), PAPER_BALL.sample_boundary(
        400, seed=8), np.linspace(0.0, T, 5)).reshape(-1, 4)
    seg = seg.with_guess_error(check)
    assert 0 < seg.guess_error < 1e-4
    P = seg.ef(Y) @ seg.ef.evolution(-T).T
    guess = seg.inverse(P)[0]
    polished, ok, _ = conj.pullback(Y, T)
    assert ok.all()
    assert np.max(np.linalg.norm(guess - polished, axis=1)) <= 3 * seg.guess_error
    with pytest.raises(ValueError, match="settle"):
        conj.trace(Y, T, jacobian=True, settle=lambda Y, r: (np.ones(len(Y), bool),) * 2)


def test_settled_rows_keep_the_guess_and_the_rest_are_polished(paper):
    """`trace(settle=)`: settled rows are the inverse guess, the others the polished map.

    A settle that accepts every other row from the guess and none after the
    chord steps: the accepted rows are within the guess error of the
    polished ones and keep ``ok``; the others, polished from their chord
    steps instead of the guess, match the polished map to 1e-7 (both meet
    Newton's relative residual 1e-9 in Φ; measured 2·10⁻⁸ apart in states);
    the settle sees the guess error, then the chord errors; a
    segment without a guess error polishes every row.  Rows decided
    "inside" keep the guess only where Φ maps it onto its target within the
    held-out residual: 99 % of these shell states do (the others are
    polished), and none when that residual is unknown (an older record's
    segment).
    """
    conj, Y, _ = paper
    seg = conj.segments[0]
    check = accurate_flow(vector_field(kr.quarter_car()), PAPER_BALL.sample_boundary(
        400, seed=8), np.linspace(0.0, T, 5)).reshape(-1, 4)
    measured = seg.with_guess_error(check)
    assert len(measured.chord_errors) == 2
    assert measured.chord_errors[-1] < measured.guess_error
    guessed = Conjugacy(conj.sign, (measured,))
    seen = []

    def every_other(states: np.ndarray, radius: float, inside: bool = False
                    ) -> tuple[np.ndarray, np.ndarray]:
        seen.append(radius)
        first = radius == measured.guess_error
        return (np.arange(len(states)) % 2 == 0) & first, np.full(len(states), inside)

    full = conj.trace(Y, T)
    part = guessed.trace(Y, T, settle=every_other)
    assert seen == [measured.guess_error, *measured.chord_errors]
    odd = np.arange(len(Y)) % 2 == 1
    np.testing.assert_allclose(part.states[odd], full.states[odd], rtol=0, atol=1e-7)
    np.testing.assert_array_equal(part.ok, full.ok)
    gap = np.linalg.norm(part.states[~odd] - full.states[~odd], axis=1)
    assert 0 < gap.max() <= 3 * measured.guess_error
    seen.clear()
    np.testing.assert_array_equal(conj.trace(Y, T, settle=every_other).states, full.states)
    assert not seen  # no guess error: nothing is settled

    def inside(states: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        return every_other(states, radius, inside=True)

    checked = guessed.trace(Y, T, settle=inside).states
    kept = np.all(checked == part.states, axis=1)
    assert np.mean(kept[~odd]) >= 0.99  # measured: 4 of 1500 polished
    np.testing.assert_allclose(checked[~kept], full.states[~kept], rtol=0, atol=1e-7)
    unknown = Conjugacy(conj.sign, (dataclasses.replace(measured, guess_residuals=()),))
    np.testing.assert_allclose(unknown.trace(Y, T, settle=inside).states, full.states,
                               rtol=0, atol=1e-7)
