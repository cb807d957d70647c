"""States of a set's bounds far from the data: answers against DOP853, and the checks behind them.

A set's `bounds()` box holds much more than its tube of data.  There the
inverse guesses extrapolate and Φ can fold (take at a far state the value of
a state of the data), so an unchecked "inside" answer can be wrong with no
warning.  Each test here failed before those checks: 14 (10 with the
`PullbackGuess`) of 5000 states wrong on the backward set, 3 on the
four-segment forward set, all "inside" and all silent.  The truth is DOP853
at rtol 1e-10 (tests/truth.py) from each state over the set's time.
"""

from __future__ import annotations

import warnings

import control as ct
import numpy as np
import pytest
from truth import accurate_flow

import koopreach as kr
from koopreach.koopman.conjugacy import Segment
from koopreach.koopman.guess import PullbackGuess
from koopreach.systems.dynamics import vector_field


def _duffing(t, x, u, p):
    return np.array([x[1], -x[0] - p["k3"] * x[0] ** 3 - 0.3 * x[1]])


DUFFING = ct.nlsys(_duffing, states=2, inputs=0, params={"k3": 2.0}, name="duffing")


def _box_truth(R: kr.ReachableSet, n: int = 5000) -> tuple[np.ndarray, np.ndarray]:
    """n states uniform in R's bounds and whether their true pre-image lies in the base set."""
    lo, hi = R.bounds()
    U = np.random.default_rng(3).uniform(lo, hi, (n, R.ndim))
    sign = -1.0 if R.direction == "forward" else 1.0
    with np.errstate(all="ignore"):
        X0 = accurate_flow(vector_field(DUFFING), U, [sign * R.t])[0]
    finite = np.all(np.isfinite(X0), axis=1)
    inside = np.zeros(n, bool)
    inside[finite] = R.base_set.contains(X0[finite])
    return U, inside


def _route(monkeypatch: pytest.MonkeyPatch, route: str) -> None:
    """``pullback``: the first `contains` fits the set's `PullbackGuess`; else never."""
    monkeypatch.setitem(kr.config.defaults, "query.pullback_guess",
                        1e-9 if route == "pullback" else 0)


@pytest.mark.parametrize("route", ["inverse", "pullback"])
def test_backward_set_box_states_agree_with_dop853(monkeypatch, route):
    """Backward set at 2 s of a ball, one segment: no state of its bounds is misjudged.

    Failed before: a target off the data had its inverse guess (or its
    pull-back guess) in the ball while its polished pre-image lies at 1.4
    radii, and the guess's held-out error (7e-3) allowed no doubt.  Now an
    "inside" guess must map back onto its target (Φ, or the guess's forward
    polynomial) as closely as on held-out states.
    """
    _route(monkeypatch, route)
    R = kr.KoopmanReach(DUFFING).backward(kr.Ball([0.3, 0.2], 0.2), 2.0)
    U, truth = _box_truth(R)
    with warnings.catch_warnings():
        warnings.simplefilter("error", kr.AccuracyWarning)
        got = R.contains(U)
    assert 2000 < truth.sum() < 3000
    np.testing.assert_array_equal(got, truth)
    np.testing.assert_array_equal(R.level(U) <= 0, truth)


@pytest.mark.parametrize("route", ["inverse", "pullback"])
def test_folded_chain_is_outside_and_warned(monkeypatch, route):
    """Forward set at 5 s of a ball, four segments: Φ folds off the tube.

    Three states of the bounds have a converged chain to the ball's
    boundary although their true pre-images lie three radii away: the last
    segment's Φ gives them the value of states of the data 0.13 away.  Their
    inverse guess finds those states, so they are flagged, taken as outside
    (level NaN, not ``ok`` in `pullback`), and an `AccuracyWarning` says so.
    Every answer matches DOP853; no state truly inside is flagged.
    """
    _route(monkeypatch, route)
    R = kr.KoopmanReach(DUFFING).forward(kr.Ball([1.0, 0.5], 0.3), 5.0)
    assert R.diagnostics.n_segments >= 3
    U, truth = _box_truth(R)
    with pytest.warns(kr.AccuracyWarning, match="fold"):
        got = R.contains(U)
    np.testing.assert_array_equal(got, truth)
    with pytest.warns(kr.AccuracyWarning, match="fold"):
        g = R.level(U)
    np.testing.assert_array_equal(g <= 0, truth)
    folded = R.fit.conjugacy.trace(U, R.t, inside=lambda X0: R.base_set.level(X0) <= 0).folded
    assert 1 <= folded.sum() <= 10
    assert not np.any(folded & truth)
    assert np.all(np.isnan(g[folded]))
    _, ok = R.pullback(U)  # what unions and users see: folded rows are not ok
    assert not ok[folded].any()


def test_linear_segments_never_fold():
    """On a linear system Φ is exact: no state of the set is flagged, in its bounds or near it.

    20 000 states uniform in the bounds (their answers, exact from expm,
    all right) and the images of a ±5 % shell; a state given another
    state's Φ is flagged.
    """
    A = np.array([[0.0, 1.0], [-2.0, -0.5]])
    sys = ct.ss(A, np.zeros((2, 1)), np.eye(2), 0)
    S = kr.Ball([1.0, 0.0], 0.3)
    R = kr.KoopmanReach(ct.nlsys(sys)).forward(S, 1.0)
    lo, hi = R.bounds()
    U = np.random.default_rng(0).uniform(lo, hi, (20_000, 2))
    inside = R.fit.conjugacy.trace(U, 1.0, inside=lambda X0: S.level(X0) <= 0)
    assert not inside.folded.any()
    from scipy.linalg import expm
    truth = S.contains(U @ expm(-A).T)
    assert truth.sum() > 1000
    np.testing.assert_array_equal(R.contains(U), truth)
    edge = S.sample_boundary(2000, seed=1)
    X = R.pushforward(S.center + (edge - S.center)
                      * np.random.default_rng(5).uniform(0.95, 1.05, (2000, 1)))[0]
    seg = R.fit.conjugacy.segments[0]
    assert not seg.folded(X, seg.ef(X)).any()
    assert seg.folded(X + 2 * seg.fold_radius, seg.ef(X)).all()


def test_fold_check_needs_a_known_guess_error():
    """A segment of an older record (no guess error) flags nothing: nothing to compare with."""
    R = kr.KoopmanReach(DUFFING).forward(kr.Ball([1.0, 0.5], 0.3), 1.0)
    seg = R.fit.conjugacy.segments[0]
    old = Segment(seg.start, seg.stop, seg.ef, seg.inverse, seg.chord)
    X = np.random.default_rng(1).uniform(-3.0, 3.0, (500, 2))
    assert not old.folded(X, seg.ef(X) + 1.0).any()


def test_pullback_guess_verifies_by_its_forward_map():
    """`PullbackGuess.verified`: true guesses pass, guesses moved by 10 errors fail.

    On the forward set's own pairs (held out from the guess's fit), and
    guesses outside the forward map's box never pass.
    """
    R = kr.KoopmanReach(DUFFING).forward(kr.Ball([1.0, 0.5], 0.3), 1.0)
    rng = np.random.default_rng(2)
    fit, held = (R._pairs(kr.Ball([1.0, 0.5], 0.3).sample(k, seed=rng)) for k in (2000, 1000))
    seg = R.fit.conjugacy.segments[0]
    guess = PullbackGuess.fit(type(seg.ef.basis), seg.ef.basis.degree, fit, held)
    X, X0 = held
    G = guess(X)[0]
    assert guess.verified(X, G).mean() == 1.0
    direction = rng.normal(size=X.shape)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    assert not guess.verified(X, G + 10 * guess.error * direction).any()
    assert not guess.verified(X, np.full_like(G, 1e3)).any()
