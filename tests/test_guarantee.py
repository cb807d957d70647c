"""Calibrated outer sets and guaranteed bounds against independent simulations.

The system here, a reversed Van der Pol oscillator (stable focus at the
origin), is fitted by no other test.  Truth: `truth.accurate_flow`
(solve_ivp DOP853, rtol 1e-10, written without koopreach's integrator).
The guarantees are checked at ε = 1e-2, δ = 1e-6 on 20 000 fresh states
drawn independently of the calibration (other seeds): the observed fraction
outside must be at most ε.  With probability 1 - δ the true fraction is at
most ε, and it is typically about 1/m (m = 1375 draws), so the test margin is
wide; a broken calibration (e.g. the uncalibrated set, which misses about
half of the boundary states) fails it by far.
"""

from __future__ import annotations

import math

import control as ct
import numpy as np
import pytest
from scipy.stats import binom, ks_2samp
from truth import accurate_flow

import koopreach as kr
from koopreach.estimator.guarantee import check_guarantee, sample_size

EPS, DELTA = 1e-2, 1e-6
S0 = kr.Ball([0.6, 0.4], 0.25)
T = 1.5
N_FRESH = 20000


def _vdp(t, x, u, p):
    # Reversed Van der Pol: the limit cycle becomes unstable, the origin a stable focus.
    return np.array([-x[1], x[0] - p["mu"] * (1.0 - x[0] ** 2) * x[1]])


def vdp() -> ct.NonlinearIOSystem:
    return ct.nlsys(_vdp, states=2, inputs=0, params={"mu": 1.0}, name="vdp_reversed")


def _field(mu):
    """The true vector field on (2, N) states; mu a number or one value per column."""
    return lambda X: _vdp(0.0, X, None, {"mu": mu})


@pytest.fixture(scope="module")
def reach():
    return kr.KoopmanReach(vdp())


def _fresh(sign, sample, mu=1.0, seed=11, n=N_FRESH):
    """Fresh truly reachable states: base-set states carried by the true flow over T."""
    X0 = S0.sample_boundary(n, seed=seed) if sample == "boundary" else S0.sample(n, seed=seed)
    return accurate_flow(_field(mu), X0, [sign * T])[-1]


# -- the sample size -------------------------------------------------------------------------
@pytest.mark.parametrize("eps, delta, k", [(1e-2, 1e-6, 0), (1e-3, 1e-6, 0), (0.05, 1e-3, 3),
                                           (1e-2, 1e-9, 10)])
def test_sample_size_is_the_smallest_binomial_one(eps, delta, k):
    m = sample_size(eps, delta, k)

    def tail(m):  # P(Binomial(m, eps) <= k), summed here without scipy
        return sum(math.comb(m, i) * eps**i * (1 - eps) ** (m - i) for i in range(k + 1))

    assert tail(m) <= delta < tail(m - 1)
    assert binom.cdf(k, m, eps) == pytest.approx(tail(m), rel=1e-9)
    if k == 0:
        assert m == math.ceil(math.log(delta) / math.log1p(-eps))
    assert sample_size(1e-3, 1e-6) == 13809


# -- calibrated sets vs fresh simulations ----------------------------------------------------
@pytest.mark.parametrize("direction, sample", [("forward", "boundary"), ("forward", "uniform"),
                                               ("backward", "boundary")])
def test_calibrated_set_contains_fresh_states(reach, direction, sample):
    sign = 1 if direction == "forward" else -1
    R = getattr(reach, direction)(S0, T)
    C = kr.calibrate(reach, R, epsilon=EPS, delta=DELTA, sample=sample)
    assert isinstance(C, kr.CalibratedSet) and C.inner is R
    assert C.n_samples == sample_size(EPS, DELTA) and C.t == T and C.direction == direction
    # The calibration draws are true states: the independent integrator agrees.
    Y = accurate_flow(_field(1.0), C.draws.initial, [sign * T])[-1]
    assert np.max(np.abs(Y - C.draws.states[0])) < 1e-8
    assert C.margin == pytest.approx(np.max(R.level(Y)), abs=1e-9)
    fresh = _fresh(sign, sample)
    missed = np.mean(~C.contains(fresh))
    assert missed <= EPS
    assert np.all(C.contains(C.draws.states[0]))
    if sample == "boundary":
        # Without the margin, the fit's error (of either sign) leaves many boundary
        # states outside: what the calibration is for.
        assert np.mean(~R.contains(fresh)) > 20 * max(missed, 1 / N_FRESH)
    assert f"t = {T:g} s" in C.statement and f"{C.n_samples} calibration draws" in C.statement
    assert ("boundary" in C.statement) == (sample == "boundary")


def test_guarantee_keyword_calibrates_every_time(reach):
    sets = reach.forward(S0, [0.5, T], guarantee=(EPS, DELTA))
    assert [type(C) for C in sets] == [kr.CalibratedSet] * 2
    assert [C.t for C in sets] == [0.5, T]
    # One set of draws flowed to both times.
    assert np.array_equal(sets[0].draws.initial, sets[1].draws.initial)
    for C in sets:
        assert C.epsilon == EPS and C.delta == DELTA and C.sampling == "boundary"
        Y = accurate_flow(_field(1.0), S0.sample_boundary(5000, seed=3), [C.t])[-1]
        assert np.mean(~C.contains(Y)) <= EPS
    back = reach.backward(S0, T, guarantee=(EPS, DELTA))
    assert back.direction == "backward" and back.calibration["epsilon"] == EPS


MU = kr.Interval(0.7, 1.3)


@pytest.fixture(scope="module")
def union(reach):
    return reach.forward(S0, T, params={"mu": MU}, guarantee=(EPS, DELTA))


def test_union_guarantee_covers_the_interval(union):
    C = union
    assert isinstance(C.inner, kr.UnionSet) and C.truth.intervals == {"mu": MU}
    draws = C.draws.theta[:, 0]
    assert 0.7 <= draws.min() and draws.max() <= 1.3 and np.ptp(draws) > 0.5
    # The draws flowed each at its own mu: check a few against separate solves.
    for j in range(3):
        y = accurate_flow(_field(draws[j]), C.draws.initial[j:j + 1], [T])[-1, 0]
        assert np.max(np.abs(y - C.draws.states[0, j])) < 1e-8
    rng = np.random.default_rng(21)
    mus = rng.uniform(0.7, 1.3, N_FRESH)
    fresh = accurate_flow(_field(mus), S0.sample_boundary(N_FRESH, seed=22), [T])[-1]
    assert np.mean(~C.contains(fresh)) <= EPS
    assert "mu uniform in [0.7, 1.3]" in C.statement


@pytest.fixture(scope="module")
def near_union(union):
    """2000 states within ±5 % of the radius of the union's boundary, and the truth:
    pre-image in the ball for one of 241 evenly spaced mu or a member's (a coarser grid
    is itself an inner approximation of the union)."""
    U = union.inner
    rng = np.random.default_rng(2)
    B = U.sample_boundary(2000, seed=2)
    normal = U.gradient(B)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    X = B + normal * (0.05 * S0.radius * rng.uniform(-1, 1, (len(B), 1)))
    grid = np.unique(np.concatenate([np.linspace(MU.lo, MU.hi, 241),
                                     [v["mu"] for v in U.values]]))
    truth = np.zeros(len(X), bool)
    for mu in grid:
        truth |= S0.contains(accurate_flow(_field(mu), X, [-T])[-1])
    assert 0.3 < truth.mean() < 0.99
    return X, truth


def test_calibrated_union_is_outer_near_the_boundary(union, near_union):
    X, truth = near_union
    pred = union.contains(X)
    assert np.sum(truth & ~pred) <= np.sum(~truth & pred)  # false negatives <= positives
    assert np.mean(pred == truth) >= 0.997


def test_default_union_does_not_miss_systematically(union, near_union):
    """Issue 11 item 2: the interpolated union errs in neither direction more often."""
    X, truth = near_union
    pred = union.inner.contains(X)
    fn, fp = np.sum(truth & ~pred), np.sum(~truth & pred)
    assert fn <= fp and np.mean(pred == truth) >= 0.999, (fn, fp)
    # Its members alone (the union over the nodes) miss what lies between them.
    alone = kr.UnionSet(union.inner.members).contains(X)
    assert np.sum(truth & ~alone) > 20 * max(fn, 1)


# -- guaranteed bounds -----------------------------------------------------------------------
C_OUT = np.array([1.0, -0.5])


@pytest.fixture(scope="module")
def calibrated(reach):
    return reach.forward(S0, T, guarantee=(EPS, DELTA))


def test_guaranteed_support_holds_on_fresh_states(calibrated):
    C = calibrated
    g = kr.support(C, C_OUT, guarantee=(EPS, DELTA))
    assert isinstance(g, kr.GuaranteedBound)
    assert g.support == pytest.approx(kr.support(C.inner, C_OUT), abs=1e-12)
    assert g.margin >= 0 and g.value == g.support + g.margin
    assert g.n_samples == C.n_samples and "<= " in g.statement
    fresh = _fresh(1, "boundary", seed=31)
    assert np.mean(fresh @ C_OUT > g.value) <= EPS
    # The witness is a true reachable state with its base-set state.
    y = accurate_flow(_field(1.0), g.witness_initial[None], [T])[-1, 0]
    assert np.max(np.abs(y - g.witness)) < 1e-8 and abs(S0.level(g.witness_initial)[0]) < 1e-9
    assert float(g.witness @ C_OUT) == pytest.approx(np.max(C.draws.states[0] @ C_OUT))
    # A stricter guarantee draws more states, beyond the calibration's.
    strict = kr.support(C, C_OUT, guarantee=(2e-3, DELTA))
    assert strict.n_samples == sample_size(2e-3, DELTA) > C.n_samples
    assert strict.value >= g.value - 1e-12


def test_guaranteed_check_bounds(calibrated):
    h = kr.support(calibrated, C_OUT, guarantee=(EPS, DELTA)).value
    checks = kr.check_bounds(calibrated, [kr.Bound(C_OUT, h + 0.01, "ok"), (C_OUT, h - 0.01)],
                             guarantee=(EPS, DELTA))
    assert [c.satisfied for c in checks] == [True, False]
    assert checks[0].slack == pytest.approx(0.01) and checks[1].slack == pytest.approx(-0.01)
    assert checks[0].bound.name == "ok" and checks[0].value == pytest.approx(h)
    plain = kr.check_bounds(calibrated, [(C_OUT, h)])
    assert isinstance(plain[0], kr.BoundCheck)
    # The calibrated set's own support: the image of the shifted base level set.
    X = calibrated.sample_boundary(4000, seed=2)
    assert np.max(np.abs(calibrated.level(X))) < 1e-8
    assert plain[0].support >= np.max(X @ C_OUT) - 1e-9


def test_callable_output_support(reach, calibrated):
    # Exact answers on a ball: max of -|x - a|² is -(|a - c| - r)² for a outside,
    # 0 at x = a for a inside (an interior maximum).
    ball = kr.Ball([1.0, -2.0, 0.5], 0.7)
    for a, exact in ((np.array([3.0, -1.0, 0.0]), -(np.linalg.norm([2.0, 1.0, -0.5]) - 0.7) ** 2),
                     (np.array([1.2, -2.1, 0.4]), 0.0)):
        h, x = kr.support(ball, lambda X, a=a: -np.sum((X - a) ** 2, axis=1), return_state=True)
        assert h == pytest.approx(exact, abs=1e-6) and ball.level(x)[0] <= 1e-9
    # On a reachable set, against the true image of dense base-set samples.
    R = calibrated.inner

    def out(X):
        return X[:, 0] ** 2 + X[:, 1]

    h = kr.support(R, out)
    X0 = np.vstack([S0.sample_boundary(20000, seed=4), S0.sample(20000, seed=5)])
    truth = np.max(out(accurate_flow(_field(1.0), X0, [T])[-1]))
    assert abs(h - truth) <= 1e-3 * abs(truth) + 1e-4
    g = kr.support(calibrated, out, guarantee=(EPS, DELTA))
    assert g.support == pytest.approx(h) and g.value >= truth - 1e-3 * abs(truth)
    assert kr.support(R, lambda X: X @ C_OUT) == pytest.approx(kr.support(R, C_OUT), abs=1e-6)


# -- validation ------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [(0.0, 0.1), (0.1, 1.0), (1.5, 0.1), (0.1,), "ab", 0.1,
                                 (True, 0.1), (0.1, float("nan")), (0.1, 0.1, 0.1)])
def test_bad_guarantee(reach, bad):
    with pytest.raises(ValueError, match="guarantee"):
        check_guarantee(bad)
    with pytest.raises(ValueError, match="guarantee"):
        reach.forward(S0, T, guarantee=bad)


def test_bad_calibration_arguments(reach, calibrated):
    R = calibrated.inner
    with pytest.raises(ValueError, match="sample must be one of"):
        kr.calibrate(reach, R, epsilon=EPS, delta=DELTA, sample="grid")
    with pytest.raises(ValueError, match="discard must be"):
        kr.calibrate(reach, R, epsilon=EPS, delta=DELTA, discard=-1)
    with pytest.raises(ValueError, match="guarantee epsilon"):
        kr.calibrate(reach, R, epsilon=2.0, delta=DELTA)
    for seed in (0.5, -1, True):  # before: -1 reached numpy, which named neither
        with pytest.raises(ValueError, match="seed must be an integer >= 0"):
            kr.calibrate(reach, R, epsilon=EPS, delta=DELTA, seed=seed)
    with pytest.raises(ValueError, match="seed must be an integer >= 0, got -1"):
        calibrated.truly_reachable(calibrated.n_samples + 1, seed=-1)
    with pytest.raises(TypeError, match="KoopmanReach"):
        kr.calibrate(object(), R, epsilon=EPS, delta=DELTA)
    with pytest.raises(TypeError, match="can only calibrate reachable sets"):
        kr.calibrate(reach, S0, epsilon=EPS, delta=DELTA)
    other = reach.forward(kr.Ball([0.5, 0.5], 0.2), T)
    with pytest.raises(ValueError, match="share base set"):
        kr.calibrate(reach, [R, other], epsilon=EPS, delta=DELTA)
    with pytest.raises(TypeError, match="CalibratedSet"):
        kr.support(R, C_OUT, guarantee=(EPS, DELTA))
    with pytest.raises(ValueError, match="guarantee"):
        kr.check_bounds(calibrated, [(C_OUT, 1.0)], guarantee=(EPS, 0.0))
    with pytest.raises(ValueError, match=r"shape \(N,\)"):
        kr.support(S0, lambda X: X)
    with pytest.raises(ValueError, match="slack needs a Bound"):
        _ = kr.support(calibrated, C_OUT, guarantee=(EPS, DELTA)).slack


def test_a_calibrated_set_samples_and_projects(calibrated):
    """Its `sample` was shadowed by the attribute naming how the calibration drew
    (``C.sample == 'boundary'``: "'str' object is not callable" from `sample`,
    `anchor_points` and projections).  Now `sampling` names that, and `sample` pushes
    the base set's shifted set forward (`ReachableSet.sample_shifted`): uniform like
    rejection in the bounds (two-sample Kolmogorov–Smirnov per coordinate, p > 1e-3)."""
    C = calibrated
    assert C.sampling == "boundary" and C.calibration["sample"] == "boundary"
    X = C.sample(2000, seed=1)
    assert X.shape == (2000, 2) and C.contains(X).all()
    np.testing.assert_array_equal(X, C.inner.sample_shifted(2000, C.margin, seed=1))
    Y = kr.Set.sample(C, 2000, seed=2)  # rejection in bounds: the reference
    for j in range(2):
        assert ks_2samp(X[:, j], Y[:, j]).pvalue > 1e-3
    assert C.projection([0]).level(np.array([[C.inner.base_set.center[0]]])).shape == (1,)
