"""Issue 9 items 3, 4, 5, 9 and issue 14's backward tube in `koopreach.simulate_tube`.

Truths: exact solutions (x' = -(1 + t) x with output x cos t; a linear system
through the matrix exponential) and per-trajectory `solve_ivp` at rtol 1e-12.
"""

from __future__ import annotations

import control as ct
import numpy as np
import pytest
from guards import deadline
from scipy.integrate import solve_ivp
from scipy.linalg import expm

import koopreach as kr
from koopreach.koopman.flow import IntegrationError

T = np.linspace(0.0, 1.0, 21)
S0 = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)


def _decay_tv(t, x, u, p):
    """x' = -(1 + t) x + u."""
    return -(1.0 + t) * x + u


def _cos_out(t, x, u, p):
    """y = x cos(t)."""
    return x * np.cos(t)


def _square(t, x, u, p):
    """x' = x^2: blows up at t = 1 / x0."""
    return x ** 2


def _sqrt(t, x, u, p):
    """x' = -1, y' = sqrt(x): not finite for x < 0."""
    with np.errstate(invalid="ignore"):
        return np.array([-np.ones_like(x[0]), np.sqrt(x[0])])


def _time_varying() -> ct.NonlinearIOSystem:
    return ct.nlsys(_decay_tv, _cos_out, states=1, inputs=1, outputs=1, name="decay_tv")


@pytest.mark.parametrize("direction, sign", [("forward", 1.0), ("backward", -1.0)])
def test_time_varying_system_is_integrated_with_t(direction, sign):
    r = kr.simulate_tube(_time_varying(), kr.Box([0.5], [1.5]), T, n=8, direction=direction)
    x0 = r.states[:, :, :1]
    t = sign * T
    # Exact: x(t) = x0 exp(-(t + t^2/2)); y = x cos t.  DOP853 at rtol 1e-10.
    np.testing.assert_allclose(r.states, x0 * np.exp(-(t + t ** 2 / 2)), rtol=1e-8)
    np.testing.assert_allclose(r.outputs, r.states * np.cos(t), rtol=1e-12)
    np.testing.assert_array_equal(r.time, t)


def test_backward_tube_matches_per_trajectory_solves():
    car = kr.quarter_car()
    timepts = np.linspace(0.0, 0.5, 26)
    r = kr.simulate_tube(car, S0, timepts, n=20, seed=3, direction="backward")
    assert r.time[0] == 0.0 and np.signbit(r.time[0]) == np.False_  # 0, not -0
    np.testing.assert_array_equal(r.time, -timepts)
    np.testing.assert_array_equal(r.states[:, :, 0], S0.sample(20, seed=3).T)
    assert r.title == "Backward time-domain tube of quarter_car"
    for j in range(0, 20, 4):
        ref = solve_ivp(lambda t, x: car._rhs(t, x, [0.0]), (0.0, -0.5), r.states[:, j, 0],
                        method="DOP853", t_eval=-timepts, rtol=1e-12, atol=1e-14).y
        scale = np.abs(ref).max(axis=1, keepdims=True)
        assert np.all(np.abs(r.states[:, j] - ref) <= 1e-6 * scale)


def test_backward_tube_of_a_linear_system_is_exact():
    A = np.array([[0.0, 1.0], [-4.0, -0.4]])
    sys = ct.ss(A, np.zeros((2, 1)), np.eye(2), np.zeros((2, 1)), name="osc")
    r = kr.simulate_tube(sys, kr.Box([-1, -1], [1, 1]), T, n=6, direction="backward")
    for k, t in enumerate(T):
        np.testing.assert_allclose(r.states[:, :, k], expm(-A * t) @ r.states[:, :, 0],
                                   rtol=1e-8, atol=1e-10)


def test_backward_tube_arguments():
    with pytest.raises(ValueError, match="direction='backward' with increasing timepts"):
        kr.simulate_tube(kr.quarter_car(), S0, -T, n=2)
    with pytest.raises(ValueError, match="direction must be 'forward' or 'backward'"):
        kr.simulate_tube(kr.quarter_car(), S0, T, n=2, direction="reverse")


def test_nan_field_in_tube_raises_instead_of_hanging():
    sys = ct.nlsys(_sqrt, None, states=2, inputs=0, name="sqrt")
    with deadline(60), pytest.raises(ValueError,
                                     match=r"not finite on trajectory \d+ .* at t=0 s"):
        kr.simulate_tube(sys, kr.Box([-1, -1], [1, 1]), T, n=10)


def test_blow_up_in_tube_is_named():
    sys = ct.nlsys(_square, None, states=1, inputs=0, name="square")
    with pytest.raises(IntegrationError, match="blow up") as err:
        kr.simulate_tube(sys, kr.Box([0.5], [3.0]), T, n=10)
    X0 = kr.Box([0.5], [3.0]).sample(10, seed=0)[:, 0]
    # The first to blow up is the largest initial state, at 1 / x0.
    assert err.value.trajectories[0] == int(np.argmax(X0))
    assert err.value.t == pytest.approx(1.0 / X0.max(), abs=1e-6)


def test_tube_size_is_refused_up_front(monkeypatch):
    monkeypatch.setitem(kr.config.defaults, "flow.max_output_bytes", 10 ** 6)
    # (4 states + 4 outputs + 1 input) x 1000 x 26 x 8 bytes = 1.87 MB > 1 MB.
    with pytest.raises(ValueError, match=r"the tube would take 0.00174 GiB \(9 x 1000 x 26"):
        kr.simulate_tube(kr.quarter_car(), S0, np.linspace(0.0, 0.5, 26), n=1000)
    assert kr.simulate_tube(kr.quarter_car(), S0, np.linspace(0.0, 0.5, 26),
                            n=500).states.shape == (4, 500, 26)
