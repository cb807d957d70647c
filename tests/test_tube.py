"""Time-domain tube: shapes, seeding, accuracy, non-broadcasting and interconnected systems."""

import math

import control as ct
import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from koopreach.analysis.tube import simulate_tube
from koopreach.systems.quarter_car import STATE_NAMES, quarter_car


class Box:
    """Uniform samples of an axis-aligned box (stands in for any sampleable set)."""

    def __init__(self, lo, hi):
        self.lo, self.hi = np.asarray(lo, float), np.asarray(hi, float)
        self.ndim = self.lo.size

    def sample(self, n, seed=0):
        return np.random.default_rng(seed).uniform(self.lo, self.hi, (n, self.ndim))


CAR_SET = Box([0.2, 0.2, -0.3, -0.3], [0.8, 0.8, 0.3, 0.3])
T = np.linspace(0.0, 0.5, 26)


def reference(rhs, x0, timepts):
    """Independent per-trajectory solve, far tighter than simulate_tube."""
    sol = solve_ivp(rhs, (timepts[0], timepts[-1]), x0, method="DOP853", t_eval=timepts,
                    rtol=1e-12, atol=1e-14)
    assert sol.success
    return sol.y


def assert_accurate(states, refs):
    """Error below 1e-6 of each state's peak magnitude along each trajectory."""
    for x, ref in zip(states, refs, strict=True):
        scale = np.abs(ref).max(axis=1, keepdims=True)
        assert np.all(np.abs(x - ref) <= 1e-6 * scale)


def pendulum(broadcasting):
    """Damped pendulum with output y = sin(θ) + ω²; `math` makes it scalar-only."""
    sin = np.sin if broadcasting else math.sin

    def upd(t, x, u, p):
        return np.array([x[1], -p["g"] * sin(x[0]) - p["b"] * x[1] + u[0]])

    def out(t, x, u, p):
        return np.array([sin(x[0]) + x[1] ** 2])

    return ct.nlsys(upd, out, states=2, inputs=1, outputs=1, params={"g": 9.81, "b": 0.5},
                    name="pendulum")


def test_shapes_and_metadata():
    r = simulate_tube(quarter_car(), CAR_SET, T, n=30)
    assert isinstance(r, ct.TimeResponseData)
    assert r.time.shape == (26,)
    assert r.states.shape == (4, 30, 26)
    assert r.outputs.shape == (4, 30, 26)
    assert r.inputs.shape == (1, 30, 26)
    assert r.ntraces == 30 and len(r.trace_labels) == 30
    assert r.state_labels == list(STATE_NAMES) and r.input_labels == ["r"]
    assert r.sysname == "quarter_car" and r.params["Ms"] == 466.5
    np.testing.assert_array_equal(r.time, T)
    np.testing.assert_array_equal(r.outputs, r.states)
    np.testing.assert_array_equal(r.inputs, 0.0)
    np.testing.assert_array_equal(r.states[:, :, 0], CAR_SET.sample(30, seed=0).T)


def test_siso_single_trace_is_not_squeezed():
    r = simulate_tube(pendulum(True), Box([-1, -1], [1, 1]), T, n=1)
    assert r.states.shape == (2, 1, 26)
    assert r.outputs.shape == (1, 1, 26)
    assert r.inputs.shape == (1, 1, 26)


def test_single_time_point():
    r = simulate_tube(quarter_car(), CAR_SET, [0.0], n=5)
    assert r.states.shape == (4, 5, 1)
    np.testing.assert_array_equal(r.states[:, :, 0], CAR_SET.sample(5).T)


def test_seeding():
    a = simulate_tube(quarter_car(), CAR_SET, T, n=20, seed=7)
    b = simulate_tube(quarter_car(), CAR_SET, T, n=20, seed=7)
    c = simulate_tube(quarter_car(), CAR_SET, T, n=20, seed=8)
    np.testing.assert_array_equal(a.states, b.states)
    assert not np.allclose(a.states[:, :, 0], c.states[:, :, 0])


@pytest.mark.parametrize("road", [None, 0.05])
def test_accuracy_against_per_trajectory_solve(road):
    car = quarter_car(params={"Ks2": 5e4})  # strong cubic term: truly nonlinear
    timepts = np.linspace(0.0, 2.0, 41)
    r = simulate_tube(car, CAR_SET, timepts, n=200, seed=1,
                      inputs=None if road is None else [road])
    u = [0.0 if road is None else road]
    picks = range(0, 200, 40)
    refs = [reference(lambda t, x: car._rhs(t, x, u), r.states[:, j, 0], timepts)
            for j in picks]
    assert_accurate([r.states[:, j] for j in picks], refs)
    np.testing.assert_array_equal(r.inputs, u[0])


def test_params_override():
    timepts = np.linspace(0.0, 1.0, 11)
    r = simulate_tube(quarter_car(), CAR_SET, timepts, n=5, params={"Mus": 49.8})
    twin = quarter_car(params={"Mus": 49.8})
    refs = [reference(lambda t, x: twin._rhs(t, x, [0.0]), r.states[:, j, 0], timepts)
            for j in range(5)]
    assert_accurate(list(r.states.transpose(1, 0, 2)), refs)
    assert r.params["Mus"] == 49.8


def test_non_broadcasting_system_matches_broadcasting_twin():
    box = Box([-1.0, -1.0], [1.0, 1.0])
    loop = simulate_tube(pendulum(False), box, T, n=15, inputs=[0.3])
    vec = simulate_tube(pendulum(True), box, T, n=15, inputs=[0.3])
    np.testing.assert_allclose(loop.states, vec.states, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(loop.outputs, vec.outputs, rtol=1e-12, atol=1e-14)
    # Outputs come from the output function, state by state.
    sys = pendulum(False)
    for j in (0, 7):
        for k in (0, 13, 25):
            np.testing.assert_allclose(loop.outputs[:, j, k],
                                       sys.output(0.0, loop.states[:, j, k], [0.3]),
                                       rtol=1e-14)


def test_interconnected_system():
    sky = ct.nlsys(None, lambda t, x, u, p: -p["c_sky"] * np.asarray(u)[:1],
                   inputs=["chassis_vel"], outputs=["F"], params={"c_sky": 1500.0},
                   name="skyhook")
    cl = ct.interconnect([quarter_car(active=True), sky], inputs=["r"],
                         outputs=list(STATE_NAMES), name="skyhook_loop")
    r = simulate_tube(cl, CAR_SET, T, n=50)
    assert r.states.shape == (4, 50, 26) and r.outputs.shape == (4, 50, 26)
    refs = [reference(lambda t, x: cl._rhs(t, x, [0.0]), r.states[:, j, 0], T)
            for j in (0, 25, 49)]
    assert_accurate([r.states[:, j] for j in (0, 25, 49)], refs)
    np.testing.assert_allclose(r.outputs, r.states, rtol=1e-14)


def test_state_space_system():
    lin = ct.linearize(quarter_car(), np.zeros(4), np.zeros(1))
    r = simulate_tube(lin, CAR_SET, T, n=10)
    A = np.asarray(lin.A)
    refs = [np.column_stack([expm(A * t) @ r.states[:, j, 0] for t in T]) for j in range(10)]
    assert_accurate(list(r.states.transpose(1, 0, 2)), refs)


@pytest.mark.parametrize("kwargs, exc, match", [
    ({"n": 0}, ValueError, "positive"),
    ({"n": -3}, ValueError, "positive"),
    ({"n": 2.5}, TypeError, "integer"),
    ({"n": True}, TypeError, "integer"),
    ({"timepts": [[0.0, 0.1]]}, ValueError, "1-D"),
    ({"timepts": []}, ValueError, "1-D"),
    ({"timepts": [0.1, 0.2]}, ValueError, "start at 0"),
    ({"timepts": [0.0, 0.2, 0.2]}, ValueError, "increasing"),
    ({"timepts": [0.0, -0.1]}, ValueError, "increasing"),
    ({"timepts": [0.0, np.nan]}, ValueError, "finite"),
    ({"initial_set": Box([0, 0], [1, 1])}, ValueError, "dimension 2.*4 states"),
    ({"inputs": [0.0, 1.0]}, ValueError, r"shape \(1,\)"),
    ({"sys": ct.tf([1], [1, 1])}, TypeError, "NonlinearIOSystem"),
    ({"sys": ct.nlsys(lambda t, x, u, p: x, None, states=4, inputs=1, dt=0.1)}, ValueError,
     "continuous"),
    ({"rtol": 1e-3}, TypeError, "rtol"),
    # python-control would ignore a misspelt name and simulate the defaults.
    ({"params": {"Kss": 5000.0}}, ValueError, "unknown parameter 'Kss'.*quarter_car"),
])
def test_bad_arguments(kwargs, exc, match):
    args = {"sys": quarter_car(), "initial_set": CAR_SET, "timepts": T, "n": 4, **kwargs}
    with pytest.raises(exc, match=match):
        simulate_tube(**args)


def test_bad_sampler_shape():
    class Wrong(Box):
        def sample(self, n, seed=0):
            return super().sample(n, seed).T

    with pytest.raises(ValueError, match="sample returned shape"):
        simulate_tube(quarter_car(), Wrong([0] * 4, [1] * 4), T, n=3)
