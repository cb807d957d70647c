"""ReachableSet's own answers: uniform sampling, volume, repr, names."""

from __future__ import annotations

import warnings

import control as ct
import numpy as np
import pytest
from scipy import stats

import koopreach as kr


def _cubic(t, x, u, p):
    return -x - x**3


def _flow_1d(x0: np.ndarray, t: float) -> np.ndarray:
    """Exact flow of x' = -x - x³: x(t)² = 1/((1 + 1/x0²) e^{2t} - 1)."""
    return np.sign(x0) / np.sqrt((1.0 + 1.0 / x0**2) * np.exp(2 * t) - 1.0)


@pytest.fixture(scope="module")
def cubic_set():
    sys = ct.nlsys(_cubic, None, states=1, inputs=0, name="cubic")
    return kr.KoopmanReach(sys).forward(kr.Ball([0.8], 0.5), 0.4)


def test_samples_are_uniform_on_a_nonlinear_image(cubic_set):
    # The set is the interval [s_t(0.3), s_t(1.3)]; the flow map compresses
    # it unevenly, so images of uniform base states are far from uniform.
    lo, hi = _flow_1d(np.array([0.3, 1.3]), 0.4)
    X = cubic_set.sample(4000, seed=1)[:, 0]
    assert X.min() >= lo - 1e-6 and X.max() <= hi + 1e-6
    uniform = stats.kstest(X, stats.uniform(lo, hi - lo).cdf)
    assert uniform.pvalue > 1e-3, uniform
    naive = _flow_1d(kr.Ball([0.8], 0.5).sample(4000, seed=1)[:, 0], 0.4)
    assert stats.kstest(naive, stats.uniform(lo, hi - lo).cdf).pvalue < 1e-6  # test has power


def test_zero_samples_are_an_empty_array(cubic_set):
    """As `Ball.sample(0)`; it raised "need at least one array to concatenate" (review)."""
    assert cubic_set.sample(0).shape == (0, 1)


def test_infinite_and_huge_states_are_outside_without_numpy_warnings(cubic_set):
    """Review: ``contains([[inf, 0]])`` warned "invalid value in multiply" (the slack probe
    ran on the first query row), and huge pre-images "overflow in multiply"."""
    X = np.array([[np.inf], [-np.inf], [1e300], [-1e300], [np.nan]])
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        assert not cubic_set.contains(X).any()
        assert np.isnan(cubic_set.level(X)).all()


def test_the_untrusted_warning_counts_the_inside_answers(cubic_set):
    """Review: two states far outside were answered inside, warned only as "extrapolated"."""
    X = cubic_set.sample(2, seed=2)
    with pytest.warns(kr.AccuracyWarning, match=r"\(1 inside, 1 outside\) may be wrong"):
        cubic_set._check_trust(X, np.array([-0.5, 0.05]), np.zeros(2, bool),
                               np.zeros(2, bool), 2)


def test_volume_matches_the_exact_interval(cubic_set):
    lo, hi = _flow_1d(np.array([0.3, 1.3]), 0.4)
    vol, err = cubic_set.volume(20_000, seed=0)
    assert abs(vol - (hi - lo)) <= 4 * err + 1e-9 and err > 0


def test_repr_and_state_names():
    R = kr.KoopmanReach(kr.quarter_car()).forward(kr.Ball([0.5, 0.5, 0, 0], 0.3), 0.1,
                                                  params={"Ks1": 6000.0})
    assert "Ks1" in repr(R) and "6000" in repr(R)
    assert R.state_labels == tuple(kr.quarter_car().state_labels)
    by_name = R.projection(("chassis_pos", "wheel_pos"))
    assert by_name.dims == (0, 2)
    with pytest.raises(ValueError, match="unknown state name 'pos'"):
        R.projection(("pos", "wheel_pos"))
    assert R.pushforward(np.array([[0.5, 0.5, 0.0, 0.0]]))[0][0] in R


def test_modes_route_is_right_away_from_the_set():
    """Issue 9.2. Before: 43 % of uniform states in bounds() came back inside (true 0.6 %)."""
    from koopreach.koopman.flow import flow
    from koopreach.systems.dynamics import vector_field

    ball = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)
    R = kr.KoopmanReach(kr.quarter_car(), method="modes").forward(ball, 0.5)
    lo, hi = R.bounds()
    X = lo + np.random.default_rng(0).random((5000, 4)) * (hi - lo)
    X0 = flow(vector_field(kr.quarter_car()), X.T, np.array([0.0, -0.5]))[:, :, -1].T
    truth = ball.contains(X0)
    # Tolerance: 0.2 % of the states (the route's own error near the boundary).
    assert np.mean(R.contains(X) == truth) >= 0.998


def _counted_rows(monkeypatch: pytest.MonkeyPatch, owner: type, method: str) -> list[int]:
    """Record the rows of the first array argument of every call of ``owner.method``."""
    rows: list[int] = []
    original = getattr(owner, method)

    def counting(self, X, *args, **kwargs):
        rows.append(X.shape[0])
        return original(self, X, *args, **kwargs)

    monkeypatch.setattr(owner, method, counting)
    return rows


def _polished_rows(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Count the rows Newton's method polishes (calls of `Eigenfunctions.inverse`)."""
    from koopreach.koopman.eigenfunctions import Eigenfunctions

    return _counted_rows(monkeypatch, Eigenfunctions, "inverse")


def _traced_rows(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Count the rows `Conjugacy.trace` maps (those a pull-back guess did not decide)."""
    from koopreach.koopman.conjugacy import Conjugacy

    return _counted_rows(monkeypatch, Conjugacy, "trace")


def _force_pullback_guess(monkeypatch: pytest.MonkeyPatch, guess: str) -> None:
    """``guess="pullback"``: the first `contains` fits the set's `PullbackGuess`; else never."""
    monkeypatch.setitem(kr.config.defaults, "query.pullback_guess",
                        1e-9 if guess == "pullback" else 0)


@pytest.mark.parametrize("guess", ["inverse", "pullback"])
@pytest.mark.parametrize(("direction", "base"), [
    ("forward", kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)),
    ("backward", kr.Box([0.3, 0.3, -0.2, -0.2], [0.7, 0.7, 0.2, 0.2]))])
def test_contains_decides_from_the_guess_as_the_polished_level_does(
        monkeypatch, direction, base, guess):
    """`contains` skips Newton's method for most states and gives ``level <= 0`` on each.

    2·10⁴ states in a ±5 % shell around the set (its base set's boundary
    samples pushed to t, moved radially), where a wrong decision would show:
    the answers equal ``level(X) <= 0`` state by state and agree with DOP853
    (rtol 1e-10) on ≥ 99.9 %; fewer than 2 % of the states are polished
    (measured: none, forward and backward).  With ``query.guess_safety``
    0 every state is polished, with the same answers.  4000 states anywhere
    in twice the set's bounds agree with DOP853 on ≥ 99.9 %.  With
    ``guess="pullback"`` the set's one-polynomial `PullbackGuess` (fitted at
    the first query, of the far states) decides, and fewer than 2 % of the
    shell states reach the conjugacy's own guess (measured: none forward,
    none backward).
    """
    from koopreach.koopman.flow import flow
    from koopreach.systems.dynamics import vector_field

    _force_pullback_guess(monkeypatch, guess)
    t = 0.4
    R = getattr(kr.KoopmanReach(kr.quarter_car()), direction)(base, t)
    rng = np.random.default_rng(3)
    edge = base.sample_boundary(20_000, seed=rng)
    mid = 0.5 * np.add(*base.bounds())
    X0 = mid + (edge - mid) * rng.uniform(0.95, 1.05, (20_000, 1))
    X, ok = R.pushforward(X0)
    X = X[ok]
    field = vector_field(kr.quarter_car())
    sign = -1.0 if direction == "forward" else 1.0

    def truth_of(Y: np.ndarray) -> np.ndarray:
        return base.contains(flow(field, Y.T, np.array([0.0, sign * t]), rtol=1e-10,
                                  atol=1e-12)[:, :, -1].T)

    truth = truth_of(X)
    # States anywhere in the set's bounds, widened 2x (most far from the set,
    # where the guess extrapolates and start boxes reject): against DOP853.
    lo, hi = R.bounds()
    far = (lo + hi) / 2 + (hi - lo) * rng.uniform(-1.0, 1.0, (4000, 4))
    with warnings.catch_warnings():  # some far states leave the fitted region
        warnings.simplefilter("ignore", kr.AccuracyWarning)
        answer = R.contains(far)
    assert np.mean(answer == truth_of(far)) >= 0.999
    assert (R.__dict__.get("_guess") is not None) == (guess == "pullback")
    polished, traced = _polished_rows(monkeypatch), _traced_rows(monkeypatch)
    inside = R.contains(X)
    assert sum(polished) < 0.02 * len(X)
    if guess == "pullback":
        assert sum(traced) < 0.02 * len(X)
    np.testing.assert_array_equal(inside, R.level(X) <= 0)
    assert np.mean(inside == truth) >= 0.999
    monkeypatch.setitem(kr.config.defaults, "query.guess_safety", 0.0)
    polished.clear()
    np.testing.assert_array_equal(R.contains(X), inside)
    assert sum(polished) == len(X)


@pytest.mark.parametrize("guess", ["inverse", "pullback"])
def test_contains_of_a_linear_system_is_exact(monkeypatch, guess):
    """A linear system's forward set of a ball is an exact ellipsoid; contains agrees off ±1e-9.

    Uniform states in the set's bounds (of which those whose target or guess
    lies outside the data's boxes, where the guess error was not measured,
    are polished: 14 %); of states in a ±5 % shell around the set fewer
    than 1 % are polished (measured: none).  With ``guess="pullback"`` the
    set's `PullbackGuess` decides from the first query on.
    """
    _force_pullback_guess(monkeypatch, guess)
    A = np.array([[0.0, 1.0], [-2.0, -0.5]])
    sys = ct.ss(A, np.zeros((2, 1)), np.eye(2), 0)
    S = kr.Ball([1.0, 0.5], 0.4)
    t = 0.7
    R = kr.KoopmanReach(ct.nlsys(sys)).forward(S, t)
    lo, hi = R.bounds()
    X = lo + np.random.default_rng(4).random((20_000, 2)) * (hi - lo)
    from scipy.linalg import expm
    g = S.level(X @ expm(-A * t).T)
    sure = np.abs(g) > 1e-9
    np.testing.assert_array_equal(R.contains(X)[sure], (g <= 0)[sure])
    edge = S.sample_boundary(5000, seed=1)
    near = R.pushforward(S.center + (edge - S.center)
                         * np.random.default_rng(5).uniform(0.95, 1.05, (5000, 1)))[0]
    polished = _polished_rows(monkeypatch)
    inside = R.contains(near)
    assert sum(polished) < 0.01 * len(near)
    np.testing.assert_array_equal(inside, S.contains(near @ expm(-A * t).T))
    assert (R.__dict__.get("_guess") is not None) == (guess == "pullback")


@pytest.mark.parametrize("margin", [0.44, -0.36])
def test_shifted_samples_of_a_linear_system_are_exact_images(margin):
    """A linear system's ``{level <= margin}`` is e^{At} of the ball of radius
    ``r·sqrt(1 + margin)``: its samples (`LevelShift.sample` through
    `ReachableSet.sample_shifted`) mapped back by e^{-At} are uniform in that ball, radii
    with CDF (ρ/r')² and angles uniform (Kolmogorov–Smirnov against both, p > 1e-3)."""
    from scipy.linalg import expm
    from scipy.stats import kstest

    from koopreach.sets.shift import LevelShift

    A = np.array([[0.0, 1.0], [-2.0, -0.5]])
    S, t = kr.Ball([1.0, 0.5], 0.4), 0.7
    R = kr.KoopmanReach(ct.nlsys(ct.ss(A, np.zeros((2, 1)), np.eye(2), 0))).forward(S, t)
    X = LevelShift(R, margin).sample(3000, seed=2)
    D = X @ expm(-A * t).T - S.center
    rho = np.linalg.norm(D, axis=1) / (S.radius * np.sqrt(1.0 + margin))
    assert rho.max() <= 1.0 + 1e-9
    assert kstest(rho**2, "uniform").pvalue > 1e-3
    assert kstest((np.arctan2(D[:, 1], D[:, 0]) + np.pi) / (2 * np.pi), "uniform").pvalue > 1e-3
