"""States of a set's bounds far from the data: answers against DOP853, and the checks behind them.

A set's `bounds()` box holds much more than its tube of data.  There the
inverse guesses extrapolate and Φ can fold (take at a far state the value of
a state of the data), so an unchecked "inside" answer can be wrong with no
warning.  The end-to-end tests here failed before those checks: 14 (10 on
the `PullbackGuess` route, all of them states outside the guess's box, which
the conjugacy decides) of 5000 states wrong on the Duffing backward set, 3 on
its four-segment forward set, 87 on cubic damping's forward set at 10 s (48
of them from the `PullbackGuess`), 832 on its backward set of a box; all
"inside" and all silent.  The truth is DOP853 at rtol 1e-10 (tests/truth.py)
from each state over the set's time, or RK4 with 2000 steps per second where
some state escapes.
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


def _box_truth(R: kr.ReachableSet, n: int = 5000, field: ct.NonlinearIOSystem = DUFFING
               ) -> tuple[np.ndarray, np.ndarray]:
    """n states uniform in R's bounds and whether their true pre-image (under `field`) is in
    the base set."""
    lo, hi = R.bounds()
    U = np.random.default_rng(3).uniform(lo, hi, (n, R.ndim))
    sign = -1.0 if R.direction == "forward" else 1.0
    X0 = _flowed(vector_field(field), U, sign * R.t)
    finite = np.all(np.isfinite(X0), axis=1)
    inside = np.zeros(n, bool)
    inside[finite] = R.base_set.contains(X0[finite])
    return U, inside


def _flowed(f, U: np.ndarray, t: float) -> np.ndarray:
    """`accurate_flow` of rows U over t; where some state escapes (DOP853 fails on the
    batch), classical RK4 with 2000 steps per second instead, escaped states NaN."""
    try:
        with np.errstate(all="ignore"):
            return accurate_flow(f, U, [t])[0]
    except AssertionError:
        steps = int(np.ceil(2000 * abs(t)))
        h, Y = t / steps, U.T.copy()
        with np.errstate(all="ignore"):
            for _ in range(steps):
                k1 = f(Y)
                k2 = f(Y + 0.5 * h * k1)
                k3 = f(Y + 0.5 * h * k2)
                k4 = f(Y + h * k3)
                Y = Y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return np.where(np.isfinite(Y.T), Y.T, np.nan)


def _route(monkeypatch: pytest.MonkeyPatch, route: str) -> None:
    """``pullback``: the first `contains` fits the set's `PullbackGuess`; else never."""
    monkeypatch.setitem(kr.config.defaults, "query.pullback_guess",
                        1e-9 if route == "pullback" else 0)


@pytest.mark.parametrize("route", ["inverse", "pullback"])
def test_backward_set_box_states_agree_with_dop853(monkeypatch, route):
    """Backward set at 2 s of a ball, one segment: no state of its bounds is misjudged.

    Failed before: a target off the data had its inverse guess in the ball
    while its polished pre-image lies at 1.4 radii, and the guess's held-out
    error (7e-3) allowed no doubt.  Now an "inside" guess must map back onto
    its target through Φ as closely as on held-out states.  (On the
    ``pullback`` route these states lie outside the `PullbackGuess`'s box:
    the conjugacy decides them too.)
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
    with pytest.warns(kr.AccuracyWarning, match="fold") as seen:
        got = R.contains(U)
    np.testing.assert_array_equal(got, truth)
    with pytest.warns(kr.AccuracyWarning, match="fold") as more:
        g = R.level(U)
    np.testing.assert_array_equal(g <= 0, truth)
    assert {w.filename for w in [*seen, *more]
            if issubclass(w.category, kr.AccuracyWarning)} == {__file__}  # the user's line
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
    guesses outside the forward map's box never pass; at every degree from
    2 to the conjugacy's (`PullbackGuess.cheapest` may choose any).  The
    check resolves what the forward map resolves: where its round trip is
    larger than the guess's error (degree 4 here: 1.6e-4 against 3.4e-5, and
    9 % of the guesses moved by 10 errors passed), the guesses are moved by
    10 round trips.
    """
    R = kr.KoopmanReach(DUFFING).forward(kr.Ball([1.0, 0.5], 0.3), 1.0)
    rng = np.random.default_rng(2)
    fit, held = (R._pairs(kr.Ball([1.0, 0.5], 0.3).sample(k, seed=rng)) for k in (2000, 1000))
    seg = R.fit.conjugacy.segments[0]
    X, X0 = held
    direction = rng.normal(size=X.shape)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    for degree in range(2, seg.ef.basis.degree + 1):
        guess = PullbackGuess.fit(type(seg.ef.basis), degree, fit, held)
        G = guess(X)[0]
        assert guess.verified(X, G).mean() == 1.0
        moved = G + 10 * max(guess.error, guess.round_trip) * direction
        assert not guess.verified(X, moved).any()
        assert not guess.verified(X, np.full_like(G, 1e3)).any()


def _cubic_damping(t, x, u, p):
    return np.array([x[1], -x[0] - 0.2 * x[1] - x[1] ** 3])


CUBIC = ct.nlsys(_cubic_damping, states=2, inputs=0, name="cubic_damping")


def test_forward_polynomial_rejects_extrapolated_pullback_guesses(monkeypatch):
    """Cubic damping, forward set at 10 s (three segments), on the `PullbackGuess` route.

    Without `PullbackGuess.verified` 48 states of its bounds, far outside,
    are decided inside from the guess (87 wrong before any check).  With it
    every answer matches DOP853.
    """
    _route(monkeypatch, "pullback")
    R = kr.KoopmanReach(CUBIC).forward(kr.Ball([1.5, 0.0], 0.3), 10.0)
    U, truth = _box_truth(R, field=CUBIC)
    got = R.contains(U)
    assert R.__dict__.get("_guess") is not None
    np.testing.assert_array_equal(got, truth)


def test_folds_past_the_query_state_are_found():
    """Cubic damping, backward set at 1.5 s of a box (five segments): folds along the chain.

    About half of its folded states pass the check at the query state and
    fold at a later segment's start (measured 688-791 folded, none truly
    inside; 380 at the query state alone; rows whose Newton iterates leave
    the basis box are not ok before any fold check).  11 answers of 5000
    stay wrong, 9 of them silent: fit error inside the fitted region, not a
    fold (docs/limitations.md); there were 832, and 33-40 before Newton's
    method dropped far rows (`NEWTON_EXTENT`).
    """
    R = kr.KoopmanReach(CUBIC).backward(kr.Box([0.2, -0.2], [0.6, 0.2]), 1.5)
    U, truth = _box_truth(R, field=CUBIC)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always", kr.AccuracyWarning)
        got = R.contains(U)
    assert any("fold" in str(w.message) for w in seen)
    folded = R.fit.conjugacy.trace(U, R.t, inside=R._inside).folded
    assert folded.sum() >= 650 and not np.any(folded & truth)
    assert np.sum(got != truth) <= 20


def test_states_of_the_set_sit_well_inside_the_fold_radius():
    """A margin for `FOLD_FACTOR`: the inverse guess finds every state of the set's tube.

    Images of 4000 states in and around the base set (±5 % shell), at every
    segment's input, on the quarter car and the four-segment Duffing set:
    ``|inverse(Φ(x)) − x|`` stays below a quarter of `Segment.fold_radius`
    (measured up to 0.12 of it; 1.2 guess errors on other systems).
    """
    sets = [kr.KoopmanReach(kr.quarter_car()).forward(kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3), 0.5),
            kr.KoopmanReach(DUFFING).forward(kr.Ball([1.0, 0.5], 0.3), 5.0)]
    for R in sets:
        S = R.base_set
        rng = np.random.default_rng(4)
        X0 = np.vstack([S.sample(2000, seed=rng), S.center + (S.sample_boundary(
            2000, seed=rng) - S.center) * rng.uniform(0.95, 1.05, (2000, 1))])
        for seg in R.fit.conjugacy.segments:
            X, ok = R.fit.conjugacy.pushforward(X0, seg.stop)
            far = np.linalg.norm(seg.inverse(seg.ef(X[ok]))[0] - X[ok], axis=1)
            assert far.max() <= 0.25 * seg.fold_radius


def test_fold_check_rows_line_up_with_start_box_rejections():
    """With start boxes rejecting rows at each segment, chunks of 1 and of all rows agree.

    The five-segment backward set of cubic damping, start boxes from 400
    base-set states pushed to each segment's start.

    The fold check finds each row's chain states among the rows still live
    at every map; rejected rows shift those positions.
    """
    from koopreach.koopman.conjugacy import Conjugacy

    R = kr.KoopmanReach(CUBIC).backward(kr.Box([0.2, -0.2], [0.6, 0.2]), 1.5)
    conj = R.fit.conjugacy
    X0 = R.base_set.sample(400, seed=5)
    boxed = Conjugacy(conj.sign, tuple(
        seg.with_start_states(conj.pushforward(X0, seg.start)[0]) for seg in conj.segments))
    U, _ = _box_truth(R, n=600, field=CUBIC)
    whole = boxed.trace(U, R.t, inside=R._inside)
    single = boxed.trace(U, R.t, inside=R._inside, chunk=1)
    assert 20 < np.sum(~whole.reached) < 580 and whole.folded.any()
    np.testing.assert_array_equal(whole.folded, single.folded)
    np.testing.assert_array_equal(whole.ok, single.ok)


def test_union_answers_a_state_folded_in_a_member_outside():
    """A union over k3 ∈ [1.95, 2.05] of the 5 s Duffing set: folded pre-images are NaN.

    A member whose chain folds gives `pullback` NaN (and not ok), so the
    union does not interpolate a pre-image in the ball from it.  Against
    DOP853 at 11 values of k3: the union answers every such state of its
    bounds as the dense grid does (before, one folded state, truly at level
    +5.5 at best, was inside).
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kr.AccuracyWarning)
        Un = kr.KoopmanReach(DUFFING).forward(
            kr.Ball([1.0, 0.5], 0.3), 5.0, params={"k3": kr.Interval(1.95, 2.05)})
        lo, hi = Un.bounds()
        U = np.random.default_rng(3).uniform(lo, hi, (5000, 2))
        folded = np.zeros(len(U), bool)
        for m in Un.members:
            folded |= m.fit.conjugacy.trace(U, m.t, inside=m._inside).folded
        F = U[folded]
        got = Un.contains(F)
    assert F.shape[0] >= 1
    truth = np.zeros(F.shape[0], bool)
    for k3 in np.linspace(1.95, 2.05, 11):
        sys = ct.nlsys(_duffing, states=2, inputs=0, params={"k3": k3})
        with np.errstate(all="ignore"):
            Y = accurate_flow(vector_field(sys), F, [-5.0])[0]
        finite = np.all(np.isfinite(Y), axis=1)
        truth[finite] |= Un.base_set.contains(Y[finite])
    np.testing.assert_array_equal(got, truth)


def _duffing_soft(t, x, u, p):
    return np.array([x[1], -0.5 * x[0] - 0.5 * x[1] - x[0] ** 3])


def test_an_untrusted_inside_answer_warns_wherever_it_is(monkeypatch):
    """Inside answers far outside the set come with a warning, also beyond `bounds()`.

    Found by review: a Duffing oscillator's forward set at 0.5 s (fit error
    1.9e-5, no warning) answered 4 of 6000 states around it inside, 2 to 6.7
    radii out (401 at 1 s, up to 4.4 radii).  Their evaluations were flagged
    (outside the fitted region), but the query's warning counted only
    flagged states within `bounds()`, which is a sample's extent: the query
    said nothing.  Now every flagged inside answer counts.  Since Newton's
    method drops rows whose iterates leave the basis box (`NEWTON_EXTENT`)
    these states are answered outside; without that exit the warning is
    checked on them.
    """
    from koopreach.koopman import eigenfunctions

    t = 0.5
    sys = ct.nlsys(_duffing_soft, states=2, inputs=0, name="duffing")
    R = kr.KoopmanReach(sys).forward(kr.Ball([1.0, 0.0], 0.3), t)
    rng = np.random.default_rng(14)
    U = np.c_[rng.uniform(-0.2, 1.2, 6000), rng.uniform(-1.8, -0.2, 6000)]
    pre = _flowed(vector_field(sys), U, -t)
    far = ~(np.linalg.norm(pre - [1.0, 0.0], axis=1) <= 0.3 * 1.05)  # NaN: escaped, far
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", kr.AccuracyWarning)
        assert not (R.contains(U) & far).any()
    with monkeypatch.context() as m:
        m.setattr(eigenfunctions, "NEWTON_EXTENT", np.inf)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", kr.AccuracyWarning)
            wrong = R.contains(U) & far
    assert wrong.any()  # the case the review found (measured 4)
    assert any("extrapolated" in str(w.message) for w in caught)


def test_newton_leaves_far_rows_alone(monkeypatch):
    """Newton's method drops rows whose iterate is far outside the basis box
    (`NEWTON_EXTENT`): a pendulum's 3000 states around its set at 1 s took 1.3 s, most
    of it rows crawling outward for all 30 steps.  Two routes, with and without the
    exit: the same pre-images on every `ok` row, at most 1 in 1000 rows losing `ok`, and
    every answer that changes matching DOP853 (at rtol 1e-10); fewer evaluations of Φ."""
    from koopreach.koopman import eigenfunctions

    pendulum = ct.nlsys(lambda t, x, u, p: np.array([x[1], -np.sin(x[0]) - 0.4 * x[1]]),
                        states=2, inputs=0)
    R = kr.KoopmanReach(pendulum).forward(kr.Ball([2.5, 0.0], 0.4), 1.0)
    lo, hi = R.bounds()
    X = np.random.default_rng(3).uniform(lo - (hi - lo) / 4, hi + (hi - lo) / 4, (3000, 2))
    rows = []
    real = eigenfunctions.Eigenfunctions.values_and_jacobian

    def counted(self, Y):
        rows.append(len(Y))
        return real(self, Y)

    monkeypatch.setattr(eigenfunctions.Eigenfunctions, "values_and_jacobian", counted)
    out = {}
    for limit in (np.inf, eigenfunctions.NEWTON_EXTENT):
        monkeypatch.setattr(eigenfunctions, "NEWTON_EXTENT", limit)
        rows.clear()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", kr.AccuracyWarning)
            out[limit] = (*R.pullback(X), R.contains(X), sum(rows))
    (Y0, ok0, a0, n0), (Y1, ok1, a1, n1) = out.values()
    both = ok0 & ok1
    np.testing.assert_array_equal(Y0[both], Y1[both])
    assert np.sum(ok0 & ~ok1) <= 3 and not np.any(ok1 & ~ok0)
    changed = np.flatnonzero(a0 != a1)
    truth = R.base_set.contains(_flowed(vector_field(pendulum), X[changed], -1.0))
    np.testing.assert_array_equal(a1[changed], truth)
    assert n1 < 0.8 * n0
