"""The Koopman-mode route (eq. 17-19): trust mask, chunked evaluation, gradient."""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from paper_fit import PAPER_BALL, T, paper_fit, start_states
from truth import accurate_flow, shell

import koopreach as kr
from koopreach.koopman.modes import ModeExpansion, fit_modes
from koopreach.systems.dynamics import vector_field


@pytest.fixture(scope="module")
def modes() -> ModeExpansion:
    """Order-4 modes of the paper ball's level on states in and around it (forward)."""
    ef, _ = paper_fit()
    X = np.vstack([start_states(), PAPER_BALL.sample(700, seed=2)])
    return fit_modes(ef, PAPER_BALL.level, X, 1, 4)


def test_trust_mask_removes_the_false_insides(modes):
    """Issue 9.2: uniform states in the tube's box at t = 0.5 s.

    Truth: DOP853 rtol 1e-10 back to t = 0.  The raw expansion calls far
    states inside (it extrapolates ĝ); the trusted rows decide correctly, and
    no state of the set is untrusted.
    """
    Y = accurate_flow(vector_field(kr.quarter_car()), start_states(), [T])[0]
    lo, hi = Y.min(axis=0), Y.max(axis=0)
    U = np.random.default_rng(6).uniform(lo, hi, (4000, 4))
    with np.errstate(all="ignore"):
        back = accurate_flow(vector_field(kr.quarter_car()), U, [-T])[0]
        truth = np.linalg.norm(np.nan_to_num(back, nan=1e6) - PAPER_BALL.center,
                               axis=1) <= PAPER_BALL.radius
    g, trusted = modes.evaluate(U, T)
    assert np.mean((g <= 0) == truth) < 0.9  # what the route said before
    assert not np.any(truth & ~trusted)
    assert np.mean(((g <= 0) & trusted) == truth) >= 0.995


def test_chunks_give_the_same_answer_and_bounded_memory(modes):
    """Any chunk size, same values (rtol 1e-12); 1e5 states stay far below (N, K, n)."""
    X, _ = shell(PAPER_BALL.center, 0.3, 1000, seed=7)
    g, trusted = modes.evaluate(X, T)
    for chunk in (1, 7, 999):
        g1, t1 = modes.evaluate(X, T, chunk=chunk)
        np.testing.assert_allclose(g1, g, rtol=1e-12, atol=1e-14)
        np.testing.assert_array_equal(t1, trusted)
    big = np.repeat(X, 100, axis=0)
    tracemalloc.start()
    modes.level(big, T)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    # (N, K, n) complex would be 1e5 · 70 · 4 · 16 B = 448 MB.
    assert peak < 40e6, peak
    with pytest.raises(ValueError, match="chunk"):
        modes.evaluate(X, T, chunk=0)


def test_gradient_matches_central_differences(modes):
    """`gradient` against central differences of `level` (h = 1e-6, rtol 1e-5)."""
    X, _ = shell(PAPER_BALL.center, 0.3, 50, seed=8)
    G = modes.gradient(X, T, chunk=16)
    h = 1e-6
    fd = np.stack([(modes.level(X + h * e, T) - modes.level(X - h * e, T)) / (2 * h)
                   for e in np.eye(4)], axis=1)
    np.testing.assert_allclose(G, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


def test_fit_modes_accepts_a_set_or_its_level(modes):
    """A Set and its bound `level` give the same modes."""
    ef, _ = paper_fit()
    X = np.vstack([start_states(), PAPER_BALL.sample(700, seed=2)])
    np.testing.assert_array_equal(fit_modes(ef, PAPER_BALL, X, 1, 4).zeta, modes.zeta)
