"""`PullbackGuess`: one polynomial for a reachable set's pull-back, and how `contains` uses it."""

from __future__ import annotations

import pickle

import control as ct
import numpy as np
import pytest
from scipy.linalg import expm
from truth import accurate_flow, shell

import koopreach as kr
from koopreach.estimator.fitting import initial_states
from koopreach.koopman.guess import FALLBACK_COST, PullbackGuess
from koopreach.systems.dynamics import vector_field

A = np.array([[0.0, 1.0], [-2.0, -0.5]])


@pytest.fixture(scope="module")
def quarter_car_set() -> kr.ReachableSet:
    return kr.KoopmanReach(kr.quarter_car()).forward(kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3), 0.5)


def _fit(R: kr.ReachableSet, n_fit: int, n_held: int, seed: int = 0) -> PullbackGuess:
    rng = np.random.default_rng(seed)
    pairs, held = (R._pairs(initial_states(R.base_set, k, rng)) for k in (n_fit, n_held))
    basis = R.fit.conjugacy.segments[0].ef.basis
    guess = PullbackGuess.fit(type(basis), basis.degree, pairs, held)
    assert guess is not None
    G, boxed = guess(held[0])  # the error is the held-out pairs' largest
    assert guess.error == np.max(np.linalg.norm(G[boxed] - held[1][boxed], axis=1))
    return guess


def test_a_linear_pullback_is_fitted_exactly():
    """x0 = e^{−At} x: the guess is that linear map to 1e-8 where the pairs lie, and says so.

    Exact images of fresh states of the fit's distribution, against their
    pre-images (degree 7 in two states, 36 terms: measured error 1e-9, the
    least squares' rounding, which grows to 5e-6 in the corners of the box,
    far from the pairs).
    """
    t = 0.7
    R = kr.KoopmanReach(ct.nlsys(ct.ss(A, np.zeros((2, 1)), np.eye(2), 0))).forward(
        kr.Ball([1.0, 0.5], 0.4), t)
    guess = _fit(R, 800, 400)
    assert guess.error < 1e-8
    X0 = initial_states(R.base_set, 3000, np.random.default_rng(1))
    X = X0 @ expm(A * t).T  # exact images, not the conjugacy's
    G, boxed = guess(X)
    assert boxed.mean() > 0.99
    np.testing.assert_allclose(G[boxed], X0[boxed], atol=1e-8)
    lo, hi = guess.polynomial.basis.lower, guess.polynomial.basis.upper
    outside = np.array([hi + 0.01 * (hi - lo), lo - 1.0])
    G, boxed = guess(outside)
    assert not boxed.any() and np.isnan(G).all()


def test_the_error_bounds_fresh_pairs(quarter_car_set):
    """On 4000 fresh pairs of the fit's distribution the error stays within twice the held-out one.

    The held-out error is a maximum over 1008 pairs, so fresh pairs may
    exceed it a little (measured: 0.3-0.7 times it).  The guess is as
    accurate as the conjugacy's own inverse guess (within a factor 4 of its
    `Segment.guess_error`; measured 1.3 times).
    """
    guess = _fit(quarter_car_set, 2016, 1008)
    X, X0 = quarter_car_set._pairs(initial_states(quarter_car_set.base_set, 4000,
                                                  np.random.default_rng(7)))
    G, boxed = guess(X)
    assert boxed.mean() > 0.99
    assert np.max(np.linalg.norm(G[boxed] - X0[boxed], axis=1)) <= 2 * guess.error
    assert guess.error <= 4 * quarter_car_set.fit.conjugacy.segments[0].guess_error


def test_the_cheapest_guess_has_the_least_expected_cost(quarter_car_set):
    """`cheapest` is the argmin of ``M_d + (1 − s_d)·FALLBACK_COST·M`` over the degrees.

    Each degree fitted and measured directly by `fit`.  On the paper's
    forward set the conjugacy's degree 5 is not the cheapest (measured:
    degree 3, error 1.1e-5, which settles 99.6 % of the held-out states).
    """
    R = quarter_car_set
    rng = np.random.default_rng(0)
    pairs, held = (R._pairs(initial_states(R.base_set, k, rng)) for k in (2016, 1008))
    basis = R.fit.conjugacy.segments[0].ef.basis
    settle = R._settle()  # contains's rule

    def settles(G, error):
        return settle(G, error)[0]

    costs = {}
    for d in range(1, basis.degree + 1):
        guess = PullbackGuess.fit(type(basis), d, pairs, held)
        share = np.mean(settles(guess(held[0])[0], guess.error))
        costs[d] = guess.polynomial.basis.size + (1 - share) * FALLBACK_COST * basis.size
    chosen = PullbackGuess.cheapest(type(basis), basis.degree, pairs, held, settles)
    assert chosen.polynomial.basis.degree == min(costs, key=costs.get) < basis.degree
    assert chosen.forward.basis.degree == chosen.polynomial.basis.degree


def test_a_cheaper_guess_answers_as_the_conjugacy_does(monkeypatch, quarter_car_set):
    """The chosen guess's answers on 20 000 shell states: those of the route without it.

    And the truth's (DOP853 at rtol 1e-10) on at least 99.99 % of them
    (measured: all but one, a state the route without the guess misses
    too).  The guess is of a lower degree than the conjugacy (see above),
    so its answers come from another polynomial with its own error.
    """
    S = quarter_car_set.base_set
    X0, inside = shell(S.center, S.radius, 20000, seed=5)
    Y = accurate_flow(vector_field(kr.quarter_car()), X0, [0.5])[0]
    monkeypatch.setitem(kr.config.defaults, "query.pullback_guess", 0)
    plain = kr.KoopmanReach(kr.quarter_car()).forward(S, 0.5).contains(Y)
    monkeypatch.setitem(kr.config.defaults, "query.pullback_guess", 1e-9)
    R = kr.KoopmanReach(kr.quarter_car()).forward(S, 0.5)
    guessed = R.contains(Y)
    assert R._guess.polynomial.basis.degree < R.fit.conjugacy.segments[0].ef.basis.degree
    np.testing.assert_array_equal(guessed, plain)
    assert np.mean(guessed == inside) >= 0.9999


def test_a_linear_flow_gets_an_affine_guess(monkeypatch):
    """x0 = e^{−At} x is affine: the cheapest guess has degree 1, and answers exactly.

    On 20 000 exact images of shell states (e^{At} x0): every answer is the
    truth's.
    """
    t = 0.7
    monkeypatch.setitem(kr.config.defaults, "query.pullback_guess", 1e-9)
    R = kr.KoopmanReach(ct.nlsys(ct.ss(A, np.zeros((2, 1)), np.eye(2), 0))).forward(
        kr.Ball([1.0, 0.5], 0.4), t)
    X0, inside = shell([1.0, 0.5], 0.4, 20000, seed=2)
    np.testing.assert_array_equal(R.contains(X0 @ expm(A * t).T), inside)
    assert R._guess.polynomial.basis.degree == 1
    assert R._guess.error < 1e-8


def test_contains_polishes_the_states_the_guess_cannot_decide(monkeypatch, quarter_car_set):
    """States within 1e-7-1e-3 (relative) of the boundary get the polished level's sign.

    Images of base-set boundary states moved radially by ±δ·r, δ log-uniform
    in [1e-8, 1e-3]: many closer to the boundary than the guess's error
    times ``query.guess_safety``, so the guess must hand them on.
    The answers equal ``level(X) <= 0`` state by state where that level is
    farther from 0 than Newton's own tolerance (1e-7); the guess decides
    only the farther ones (some, not all); a guess that claimed no error
    would misjudge some of them (checked with error 0).
    """
    monkeypatch.setitem(kr.config.defaults, "query.pullback_guess", 1e-9)
    R = kr.KoopmanReach(kr.quarter_car()).forward(quarter_car_set.base_set, 0.5)
    S = R.base_set
    rng = np.random.default_rng(2)
    edge = S.sample_boundary(4000, seed=rng)
    delta = 10.0 ** rng.uniform(-8, -3, (4000, 1)) * rng.choice([-1.0, 1.0], (4000, 1))
    X, ok = R.pushforward(S.center + (edge - S.center) * (1 + delta))
    X = X[ok]
    level = R.level(X)
    polished = level <= 0
    # Newton's method stops at a relative residual of 1e-9: levels within 1e-7
    # of 0 (δ below about 1e-7) have no reliable sign, polished or not.
    sure = np.abs(level) > 1e-7
    assert sure.mean() > 0.5
    np.testing.assert_array_equal(R.contains(X)[sure], polished[sure])
    guess = R._guess
    assert guess is not None
    G, boxed = guess(X)
    decided = boxed & (np.abs(S.level(G)) > S.level_slack(G, 10 * guess.error))
    assert 0.05 < decided.mean() < 0.95
    assert np.all((S.level(G[decided]) <= 0) == polished[decided])
    blind = sure & boxed & ((S.level(G) <= 0) != polished)
    assert blind.any()  # an error-free guess would decide these wrongly


def test_the_guess_is_fitted_once_queries_add_up_and_is_not_pickled(monkeypatch):
    """Below ``query.pullback_guess`` states per pair (over all queries) no guess; then one.

    It is kept; with the setting 0 never; an unpickled set starts counting afresh.
    """
    R = kr.KoopmanReach(kr.quarter_car()).forward(kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3), 0.5)
    X = R.boundary_points(2000)
    pairs = 24 * R.fit.conjugacy.segments[0].ef.basis.size
    monkeypatch.setitem(kr.config.defaults, "query.pullback_guess", 0)
    assert R._pullback_guess(10**9, lambda G, r: np.ones(len(G), bool)) is None
    assert "_guess" not in R.__dict__
    # A threshold of 2000 − 0.5 states: reached at 2000, not at 1500.
    monkeypatch.setitem(kr.config.defaults, "query.pullback_guess", (X.shape[0] - 0.5) / pairs)
    R = kr.KoopmanReach(kr.quarter_car()).forward(R.base_set, 0.5)  # a fresh count
    first = R.contains(X[:1500])
    assert "_guess" not in R.__dict__
    clone = pickle.loads(pickle.dumps(R))
    rest = R.contains(X[1500:])  # 2000 states in all: fitted in this query
    guess = R._guess
    assert isinstance(guess, PullbackGuess)
    R.contains(X[:10])
    assert R._guess is guess
    assert "_queried" not in clone.__dict__
    np.testing.assert_array_equal(clone.contains(X[1500:]), rest)
    assert "_guess" not in clone.__dict__  # 500 states since unpickling
    clone = pickle.loads(pickle.dumps(R))
    assert "_guess" not in clone.__dict__
    np.testing.assert_array_equal(clone.contains(X), np.concatenate([first, rest]))
    assert isinstance(clone._guess, PullbackGuess)


def test_far_states_in_the_box_are_decided_as_the_flow_decides(quarter_car_set):
    """20 000 states uniform in the guess's box, most far from the set: no wrong decision.

    There the guess extrapolates (its distance to the polished pre-image
    reaches several state units in the box's corners), so what is checked
    is that it never lands a far state inside the base set, or a state of
    the set outside it: every state it decides agrees with DOP853 (rtol
    1e-10) flowing the state back.  Measured on 10⁵ states each for the
    forward and backward sets, with Mus = 60 and 20 kg: none wrong.
    """
    from koopreach.koopman.flow import flow
    from koopreach.systems.dynamics import vector_field

    R = quarter_car_set
    guess = _fit(R, 2016, 1008)
    lo, hi = guess.polynomial.basis.lower, guess.polynomial.basis.upper
    X = lo + np.random.default_rng(5).random((20_000, 4)) * (hi - lo)
    G, boxed = guess(X)
    S = R.base_set
    decided = boxed & (np.abs(S.level(G)) > S.level_slack(G, 10 * guess.error))
    assert decided.mean() > 0.99
    truth = S.contains(flow(vector_field(kr.quarter_car()), X.T, np.array([0.0, -R.t]),
                            rtol=1e-10, atol=1e-12)[:, :, -1].T)
    assert 0 < truth.sum() < 0.1 * truth.size
    np.testing.assert_array_equal((S.level(G) <= 0)[decided], truth[decided])


def test_no_guess_at_time_zero_or_when_it_would_decide_too_little(monkeypatch):
    """t = 0 has no map to guess; a guess deciding under half its held-out states is dropped.

    With ``query.guess_safety`` 10⁶ the rule's slack swallows every
    held-out state: the guess is dropped for good (no refit at the next
    query), and the answers are those of the route without it.  Turning the
    setting to 0 stops a kept guess being used.
    """
    monkeypatch.setitem(kr.config.defaults, "query.pullback_guess", 1e-9)
    K = kr.KoopmanReach(kr.quarter_car())
    S = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)
    X = S.sample(200, seed=1) * 1.3 - 0.15
    np.testing.assert_array_equal(K.forward(S, 0.0).contains(X), S.contains(X))
    R = K.forward(S, 0.5)
    monkeypatch.setitem(kr.config.defaults, "query.guess_safety", 1e6)
    Y = R.boundary_points(500)
    inside = R.contains(Y)
    assert "_guess" in R.__dict__ and R._guess is None
    fits = []
    monkeypatch.setattr(PullbackGuess, "cheapest", classmethod(lambda *a: fits.append(a)))
    np.testing.assert_array_equal(R.contains(Y), inside)
    assert fits == []
    monkeypatch.undo()
    monkeypatch.setitem(kr.config.defaults, "query.pullback_guess", 1e-9)
    R = K.forward(S, 0.5)
    R.contains(Y)
    assert R._guess is not None
    monkeypatch.setitem(kr.config.defaults, "query.pullback_guess", 0)
    assert R._pullback_guess(10**9, lambda G, r: np.ones(len(G), bool)) is None


def test_a_guess_over_several_segments_decides_as_the_flow_does(monkeypatch):
    """The backward set with Mus = 20 kg spans two segments: decided states agree with DOP853.

    2·10⁴ states in a ±5 % shell around the set (images of the target's
    boundary samples moved radially): the guess over both segments decides
    most of them (measured: 98 % at degree 7, error 3e-5), each as DOP853 (rtol 1e-10) does.
    """
    from koopreach.koopman.flow import flow
    from koopreach.systems.dynamics import vector_field

    sys = kr.quarter_car({"Mus": 20.0})
    S = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)
    R = kr.KoopmanReach(sys).backward(S, 0.5)
    assert R.diagnostics.n_segments >= 2
    M = max(seg.ef.basis.size for seg in R.fit.conjugacy.segments)
    guess = _fit(R, 16 * M, 8 * M)
    rng = np.random.default_rng(4)
    edge = S.sample_boundary(20_000, seed=rng)
    X, ok = R.pushforward(S.center + (edge - S.center) * rng.uniform(0.95, 1.05, (20_000, 1)))
    X = X[ok]
    G, boxed = guess(X)
    decided = boxed & (np.abs(S.level(G)) > S.level_slack(G, 10 * guess.error))
    assert decided.mean() > 0.5
    truth = S.contains(flow(vector_field(sys), X.T, np.array([0.0, R.t]), rtol=1e-10,
                            atol=1e-12)[:, :, -1].T)
    np.testing.assert_array_equal((S.level(G) <= 0)[decided], truth[decided])
