"""Half-car model: equations, independent simulation, linearization, validation, sets."""

from __future__ import annotations

import control as ct
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from truth import agreement

import koopreach as kr
from koopreach.systems.dynamics import vector_field
from koopreach.systems.half_car import DEFAULT_PARAMS, STATE_NAMES, half_car

P = dict(DEFAULT_PARAMS)
#: The half-car analogue of the paper's scenario: a ball of radius 0.3 around
#: heave 0.5 m and heave velocity 0.5 m/s.
BALL = kr.Ball([0.5, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0], 0.3)


def rhs_by_hand(x, r=(0.0, 0.0), force=(0.0, 0.0), p=P):
    """Newton–Euler for the body (heave, pitch) and the two wheels, one state.

    Written from the corner forces: the spring/damper/actuator force on the
    body at each axle, then the resultant and the moment about the centre of
    gravity.
    """
    z, th, zf, zr, vz, vth, vf, vr = x
    corners = [(p["a"], zf, vf, p["Kf"], p["Kf3"], p["Cf"], force[0]),
               (-p["b"], zr, vr, p["Kr"], p["Kr3"], p["Cr"], force[1])]
    on_body = []
    for arm, zw, vw, k, k3, c, u in corners:
        d = (z + arm * th) - zw
        on_body.append(-(k * d + k3 * d ** 3 + c * ((vz + arm * vth) - vw)) + u)
    acc_z = sum(on_body) / p["M"]
    acc_th = (p["a"] * on_body[0] - p["b"] * on_body[1]) / p["I"]
    acc_f = (-on_body[0] - p["Ktf"] * (zf - r[0])) / p["mf"]
    acc_r = (-on_body[1] - p["Ktr"] * (zr - r[1])) / p["mr"]
    return np.array([vz, vth, vf, vr, acc_z, acc_th, acc_f, acc_r])


def a_matrix(p=P):
    """Analytic linearization at rest: x' = [[0, I], [−M⁻¹K, −M⁻¹C]] x."""
    a, b = p["a"], p["b"]
    # Generalized coordinates q = (z, θ, zf, zr); corner deflections D q.
    D = np.array([[1.0, a, -1.0, 0.0], [1.0, -b, 0.0, -1.0]])
    K = D.T @ np.diag([p["Kf"], p["Kr"]]) @ D + np.diag([0, 0, p["Ktf"], p["Ktr"]])
    C = D.T @ np.diag([p["Cf"], p["Cr"]]) @ D
    Minv = np.diag(1.0 / np.array([p["M"], p["I"], p["mf"], p["mr"]]))
    return np.block([[np.zeros((4, 4)), np.eye(4)], [-Minv @ K, -Minv @ C]])


def test_defaults_and_signals():
    sys = half_car()
    assert sys.nstates == 8 and sys.state_labels == list(STATE_NAMES)
    assert sys.input_labels == ["rf", "rr"]
    assert half_car(active=True).input_labels == ["rf", "rr", "Ff", "Fr"]
    assert half_car(name="hc").name == "hc"
    assert sys.params == P and P["M"] == 2 * 466.5
    assert kr.half_car is half_car


@pytest.mark.parametrize("active", [False, True])
def test_rhs_matches_hand_written_newton_euler(active):
    sys = half_car(params={"Kf3": 3000.0, "Kr3": 5000.0, "a": 1.1}, active=active)
    p = {**P, "Kf3": 3000.0, "Kr3": 5000.0, "a": 1.1}
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = rng.uniform(-0.5, 0.5, 8)
        u = rng.uniform(-0.1, 0.1, 4) * [1, 1, 5000, 5000]
        got = sys._rhs(0.0, x, u[: sys.ninputs])
        expect = rhs_by_hand(x, u[:2], u[2:] if active else (0.0, 0.0), p)
        np.testing.assert_allclose(got, expect, rtol=1e-12, atol=1e-12)


def test_batch_equals_pointwise():
    F = vector_field(half_car(params={"Kf3": 1e4}))
    assert F.broadcasts
    X = np.random.default_rng(1).uniform(-0.4, 0.4, (8, 50))
    np.testing.assert_allclose(F(X), np.column_stack([F(x) for x in X.T]), rtol=1e-13)


def test_simulation_matches_independent_solve_ivp():
    # A 5 cm cosine bump under the front wheel, under the rear wheel 0.1 s
    # later, with stiff cubic springs: python-control's response against
    # SciPy's DOP853 on the hand-written right-hand side, both at rtol 1e-10.
    p = {**P, "Kf3": 2e4, "Kr3": 2e4}
    sys = half_car(params=p)
    T = np.linspace(0.0, 1.0, 2001)

    def road(t):
        lag = np.array([t, t - 0.1])
        return np.where((lag > 0) & (lag < 0.4), 0.025 * (1 - np.cos(2 * np.pi * lag / 0.4)),
                        0.0)

    U = np.array([road(t) for t in T]).T
    x0 = np.array([0.02, -0.01, 0.0, 0.0, 0.1, 0.05, 0.0, 0.0])
    resp = ct.input_output_response(sys, T, U, x0, solve_ivp_method="DOP853",
                                    solve_ivp_kwargs={"rtol": 1e-10, "atol": 1e-12})
    ref = solve_ivp(lambda t, x: rhs_by_hand(x, road(t), p=p), (0.0, 1.0), x0,
                    method="DOP853", t_eval=T, rtol=1e-10, atol=1e-12, max_step=0.002)
    # python-control interpolates U linearly between the 0.5 ms samples:
    # agreement to 1e-5 of each state's range.
    scale = np.ptp(ref.y, axis=1, keepdims=True)
    err = np.abs(np.asarray(resp.states) - ref.y) / scale
    assert err.max() < 1e-5, err.max()


def test_static_equilibrium_on_a_raised_road():
    # Road 5 cm up under both wheels: at rest with everything 5 cm up (and
    # zero pitch) every force balances.
    x = np.array([0.05, 0.0, 0.05, 0.05, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(half_car()._rhs(0.0, x, [0.05, 0.05]), 0.0, atol=1e-12)


def test_linearization_is_the_analytic_a():
    for p in [P, {**P, "a": 1.0, "b": 1.6, "Kr": 8000.0, "Cf": 400.0}]:
        sys = half_car(params=p)
        lin = sys.linearize(np.zeros(8), np.zeros(2))
        np.testing.assert_allclose(lin.A, a_matrix({**P, **p}), rtol=1e-6, atol=1e-6)
    F = vector_field(half_car())
    np.testing.assert_allclose(F.jacobian(np.zeros(8)), a_matrix(), rtol=1e-7, atol=1e-6)
    # Hyperbolic: four damped oscillations (heave, pitch, two wheel hops).
    ev = np.linalg.eigvals(a_matrix())
    assert np.all(ev.real < 0) and np.count_nonzero(ev.imag > 0) == 4


@pytest.mark.parametrize("params, match", [
    ({"M": 0.0}, "parameter M must be positive"),
    ({"a": -1.0}, "parameter a must be positive"),
    ({"Kf3": -1.0}, "parameter Kf3 must be non-negative"),
    ({"Cr": np.inf}, "parameter Cr must be finite"),
    ({"Ktf": "stiff"}, "parameter Ktf must be a real number"),
    ({"M": True}, "parameter M must be a real number"),
    ({"M": [900.0, 1000.0]}, "parameter M of a half-car model must be one number"),
    ({"Kt": 1.0}, r"unknown half-car parameter\(s\) \['Kt'\]"),
])
def test_bad_params(params, match):
    with pytest.raises(ValueError, match=match):
        half_car(params=params)


@pytest.mark.parametrize("direction", ["forward", "backward"])
def test_reachable_sets_agree_with_accurate_flow(monkeypatch, direction):
    """>= 99.5 % of 20 000 states in a ±5 % shell classified as the DOP853 truth."""
    sys = half_car()
    reach = kr.KoopmanReach(sys)
    ts = [0.1, 0.3, 0.5]
    sets = getattr(reach, direction)(BALL, ts)
    agree = agreement(sets, vector_field(sys), BALL.center, 0.3, ts, direction)
    assert min(agree) >= 0.995, agree
    assert reach.boundary_error_ < reach.tol
    # contains settles most states from the guess and its chord steps (measured:
    # 2.7 % polished forward, 0.7 % backward, at 0.5 s), with the polished level's answers.
    from koopreach.koopman.eigenfunctions import Eigenfunctions

    R = sets[-1]
    X = R.pushforward(BALL.center + (BALL.sample_boundary(5000, seed=2) - BALL.center)
                      * np.random.default_rng(2).uniform(0.95, 1.05, (5000, 1)))[0]
    polished: list[int] = []
    inverse = Eigenfunctions.inverse
    monkeypatch.setattr(Eigenfunctions, "inverse", lambda self, P, *a, **k: (
        polished.append(len(P)), inverse(self, P, *a, **k))[1])
    inside = R.contains(X)
    monkeypatch.undo()
    assert sum(polished) < 0.1 * len(X)
    np.testing.assert_array_equal(inside, R.level(X) <= 0)


def test_run_time_parameters_are_validated():
    # python-control passes params= overrides only to the update function.
    with pytest.raises(ValueError, match="parameter M must be positive"):
        kr.KoopmanReach(half_car()).forward(BALL, 0.1, params={"M": -10.0})
