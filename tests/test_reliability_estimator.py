"""Issue 9, the estimator's part: clear errors, honest warnings, no silent misuse.

Each test failed on the code before the fix (the behaviour it replaced is
named in its docstring).
"""

from __future__ import annotations

import pickle
import warnings

import control as ct
import numpy as np
import pytest

import koopreach as kr

PAPER_BALL = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)


def _cubic(t, x, u, p):
    return -x - x**3


def _scaled_decay(t, x, u, p):
    return -p["a"] * x  # reads a parameter it does not declare, as python-control allows


def _nowhere_zero(t, x, u, p):
    return 1.0 + x**2


def test_one_state_system():
    """Before: ControlDimension from the fitted attributes after the whole fit."""
    sys = ct.nlsys(_cubic, None, states=1, inputs=0, name="cubic")
    reach = kr.KoopmanReach(sys).fit(kr.Ball([0.5], 0.2), 0.5)
    R = reach.forward(kr.Ball([0.5], 0.2), 0.5)
    # Truth: the flow of x' = -x - x³ in closed form, x(t)² = 1/((1 + 1/x0²) e^{2t} - 1).
    x0 = np.array([0.3, 0.7])
    xt = 1.0 / np.sqrt((1.0 + 1.0 / x0**2) * np.exp(2 * 0.5) - 1.0)
    np.testing.assert_allclose(R.level(xt[:, None]), [0.0, 0.0], atol=1e-6)
    assert reach.linearization_.A[0, 0] == pytest.approx(-1.0, abs=1e-6)


def test_failed_operating_point_search_asks_for_xeq():
    """Before: "cannot reshape array of size 1 into shape (2,newaxis)" from a NaN state."""
    sys = ct.nlsys(_nowhere_zero, None, states=1, inputs=0, name="drift")
    with pytest.raises(ValueError, match="pass xeq="):
        kr.KoopmanReach(sys).forward(kr.Ball([0.5], 0.2), 0.5)


def test_undeclared_parameters_are_read_as_python_control_does():
    """Before: params={"a": 2} rejected as unknown although python-control accepts it."""
    sys = ct.nlsys(_scaled_decay, None, states=1, inputs=0, name="decay")
    R = kr.KoopmanReach(sys, params={"a": 2.0}).forward(kr.Ball([1.0], 0.2), 0.5)
    # Exact: the ball scaled by e^{-2t}.
    e = np.exp(-2.0 * 0.5)
    np.testing.assert_allclose(R.level(np.array([[e * 1.2], [e * 0.8], [e]])),
                               [0.0, 0.0, -1.0], atol=1e-7)


def test_parameter_values_are_validated():
    """Before: a negative mass was accepted; NaN gave a reshape error."""
    reach = kr.KoopmanReach(kr.quarter_car())
    with pytest.raises(ValueError, match="mass Ms must be positive"):
        reach.forward(PAPER_BALL, 0.1, params={"Ms": -240.0})
    with pytest.raises(ValueError, match="parameter 'Ms' must be a finite number"):
        reach.forward(PAPER_BALL, 0.1, params={"Ms": float("nan")})
    with pytest.raises(TypeError, match="params must be a dict"):
        reach.forward(PAPER_BALL, 0.1, params=[("Ms", 400.0)])


def test_bad_arguments_name_themselves():
    """Before: LinAlgError (NaN xeq), IndexError (region), a silently random seed."""
    qc = kr.quarter_car()
    with pytest.raises(ValueError, match="xeq must be finite"):
        kr.KoopmanReach(qc, xeq=[np.nan, 0, 0, 0]).forward(PAPER_BALL, 0.1)
    with pytest.raises(ValueError, match="region has dimension 2"):
        kr.KoopmanReach(qc, region=kr.Box([-1, -1], [1, 1]))
    for seed in (None, -1, 1.5, True):
        with pytest.raises(ValueError, match="seed must be an integer >= 0"):
            kr.KoopmanReach(qc, seed=seed)
    reach = kr.KoopmanReach(qc)
    reach.seed = -1  # a setting reassigned after construction is checked at the fit
    with pytest.raises(ValueError, match="seed must be an integer >= 0, got -1"):
        reach.forward(PAPER_BALL, 0.1)
    # Before: numpy's "expected non-negative integer", naming neither.
    S = kr.Ball([0.1, 0.0], 0.1)
    for draw in (lambda: S.sample(5, seed=-1), lambda: S.sample_boundary(5, seed=-1),
                 lambda: kr.simulate_tube(ct.nlsys(lambda t, x, u, p: -x, None, states=2,
                                                   inputs=0), S, [0.0, 1.0], n=5, seed=-1)):
        with pytest.raises(ValueError, match=r"seed must be None, a non-negative integer or a "
                                             r"numpy.random.Generator, got -1"):
            draw()
    # Before: "1" was read as 1 s and True as 1 s.
    for t in ("1", True, ["0.5"], [0.5, True]):
        with pytest.raises(ValueError, match="t must be a non-negative time"):
            kr.KoopmanReach(qc).forward(PAPER_BALL, t)
    from fractions import Fraction

    from koopreach._typing import check_times
    for t in (np.array(0.5), [np.array(0.5), np.float32(1.0)], Fraction(1, 2), (0.1, 0.2)):
        assert check_times(t).dtype == float


def test_extreme_ball_radii():
    """Before: r = 1e-170 made the centre "outside" (NaN); r = 1e300 raised OverflowError."""
    tiny = kr.Ball([0.0, 0.0], 1e-170)
    assert [0.0, 0.0] in tiny
    assert tiny.level([0.0, 2e-170])[0] == pytest.approx(3.0)
    huge = kr.Ball([0.0], 1e300)
    assert huge.level([[0.0], [1e300]]).tolist() == [-1.0, 0.0]
    assert np.all(np.isfinite(huge.gradient([[1e299]])))


def test_projection_of_a_nan_row_is_outside():
    """Before: ValueError from cKDTree for the whole batch."""
    P = kr.Ball([0.0, 0.0, 0.0], 1.0).projection((0, 1))
    assert P.contains(np.array([[np.nan, 0.0], [0.1, 0.1]])).tolist() == [False, True]
    assert np.isnan(P.level([[np.nan, 0.0]])[0])


def test_changed_settings_refit(fit_counter):
    """Before: changing tol (or seed, degree) after a fit was silently ignored."""
    sys = ct.nlsys(_cubic, None, states=1, inputs=0, name="cubic")
    reach = kr.KoopmanReach(sys)
    S = kr.Ball([0.5], 0.2)
    first = reach.forward(S, 0.5)
    reach.forward(S, 0.5)
    assert len(fit_counter) == 1  # a cache hit
    reach.seed = 1
    second = reach.forward(S, 0.5)
    assert len(fit_counter) == 2
    assert first.fit is not second.fit and reach.fit_ is second.fit
    kr.config.defaults["fit.n_validation"] = 128
    try:
        reach.forward(S, 0.5)
    finally:
        kr.config.reset_defaults()
    assert len(fit_counter) == 3
    # Each set keeps its own diagnostics, whatever ran after it.
    assert isinstance(first.diagnostics, kr.FitDiagnostics)
    assert first.diagnostics is first.fit.diagnostics


def test_fitted_estimator_pickles():
    """Before: pickling failed on a closure of the vector field."""
    reach = kr.KoopmanReach(kr.quarter_car())
    R = reach.forward(PAPER_BALL, 0.3)
    X = PAPER_BALL.sample(200, seed=4) * [1.0, 3.0, 1.0, 10.0]
    copy = pickle.loads(pickle.dumps(reach))
    np.testing.assert_array_equal(copy.forward(PAPER_BALL, 0.3).level(X), R.level(X))
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(R)).level(X), R.level(X))


def test_one_aggregated_warning_per_query_and_no_runtime_warning(monkeypatch):
    """Before: one AccuracyWarning per fit and per level call (47 in one query)."""
    sys = ct.nlsys(_duffing, None, states=2, inputs=0, params={"k3": 1.0}, name="duffing")
    # An unreachable tol makes every member fit of the union warn, and a
    # member budget of 5 makes the union itself warn: six problems, one call.
    monkeypatch.setitem(kr.config.defaults, "union.max_members", 5)
    reach = kr.KoopmanReach(sys, tol=1e-12, max_segments=1, degree=5)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reach.forward(kr.Ball([1.0, 0.5], 0.3), 1.0, params={"k3": kr.Interval(0.5, 1.5)})
    accuracy = [w for w in caught if issubclass(w.category, kr.AccuracyWarning)]
    runtime = [w for w in caught if issubclass(w.category, RuntimeWarning)]
    assert len(accuracy) == 1 and not runtime, [str(w.message)[:80] for w in caught]
    message = str(accuracy[0].message)
    assert "accuracy problems in this query" in message and "docs/limitations.md" in message


def _duffing(t, x, u, p):
    return np.stack([x[1], -x[0] - 0.5 * x[1] - p["k3"] * x[0] ** 3])


def _time_varying(t, x, u, p):
    return -(1.0 + t) * x


def _escape(t, x, u, p):
    return x**3 - 0.1 * x  # finite-time escape from |x| > 0.32


def test_time_varying_systems_are_refused():
    """Before: the field was frozen at t = 0 (57 % agreement, no word)."""
    sys = ct.nlsys(_time_varying, None, states=1, inputs=0, name="ramp")
    with pytest.raises(ValueError, match="depends on time|autonomous"):
        kr.KoopmanReach(sys).forward(kr.Ball([1.0], 0.2), 0.5)


def test_blow_up_during_the_fit_names_the_fit():
    """Before: a raw "integration failed: Required step size..." from scipy."""
    sys = ct.nlsys(_escape, None, states=1, inputs=0, name="escape")
    with pytest.raises(kr.IntegrationError, match="forward fit"):
        kr.KoopmanReach(sys).forward(kr.Ball([0.8], 0.2), 5.0)
    # Data and validation trajectories share one solve: the message says which
    # indices are which (trajectory 162 is a data trajectory).
    with pytest.raises(kr.IntegrationError, match=r"the data \(indices 0-299\) and "
                       r"validation \(indices 300-555\) trajectories.*indices 162"):
        kr.KoopmanReach(ct.nlsys(lambda t, x, u, p: np.stack([-x[0] + x[0] ** 3, -x[1]]),
                                 None, states=2, inputs=0)).forward(kr.Ball([1.0, 0.0], 0.1),
                                                                    3.0)


def test_blow_up_in_a_union_member_names_its_parameters():
    """Review: a union whose member's fit blew up did not say which parameter value."""
    sys = ct.nlsys(lambda t, x, u, p: np.stack([-x[0] + p["a"] * x[0] ** 3]), None,
                   states=1, inputs=0, params={"a": 1.0})
    with pytest.raises(kr.IntegrationError, match=r"the union's member at \{'a': [0-9.]+\}: "
                       r".*forward fit"):
        kr.KoopmanReach(sys).forward(kr.Ball([0.8], 0.2), 5.0,
                                     params={"a": kr.Interval(0.5, 1.5)}, progress=False)


def test_changed_equilibrium_is_not_served_from_the_cache():
    reach = kr.KoopmanReach(kr.quarter_car())
    reach.forward(PAPER_BALL, 0.1)
    reach.xeq = [0.1, 0.0, 0.0, 0.0]  # not an equilibrium: must be checked, not reused
    with pytest.raises(ValueError, match="is not an equilibrium"):
        reach.forward(PAPER_BALL, 0.1)
