"""Issue 9 items 3 and 14 in `koopreach.systems.dynamics`: time dependence and pickling.

Truths: the update functions called directly by python-control
(``sys._rhs``, ``sys._out``), and the exact derivatives of the test fields.
"""

from __future__ import annotations

import pickle
from copy import deepcopy

import control as ct
import numpy as np
import pytest

import koopreach as kr
from koopreach.systems.dynamics import vector_field

RNG = np.random.default_rng(7)
X_CAR = RNG.uniform(-1.0, 1.0, (4, 50))


def _decay_tv(t, x, u, p):
    """x' = -(1 + t) x: time-varying."""
    return -(1.0 + t) * x


def _switch_far(t, x, u, p):
    """x' = -x, plus t where x > 50: time-varying only far from the probe states."""
    return -x + t * (x > 50.0)


def _scalar_car(t, x, u, p):
    """The quarter car written state by state (``float()`` refuses a batch)."""
    x1, x2, x3, x4 = (float(v) for v in x)
    d = x1 - x3
    f = p["C"] * (x2 - x4) + p["Ks1"] * d + p["Ks2"] * d ** 3
    return [x2, -f / p["Ms"], x4, (f - p["Kt"] * (x3 - float(u[0]))) / p["Mus"]]


def _mutating(t, x, u, p):
    """Writes into its argument (legal for python-control, which passes a copy)."""
    x *= -2.0
    return float(x[0])


def _closed_loop() -> ct.InterconnectedSystem:
    car = kr.quarter_car(active=True)
    # Skyhook-style damping through a first-order filter (a StateSpace subsystem).
    ctrl = ct.ss([[-50.0]], [[50.0]], [[-800.0]], [[0.0]], inputs=["v"], outputs=["F"],
                 name="ctrl")
    return ct.interconnect([car, ctrl], connections=[["ctrl.v", "quarter_car.chassis_vel"],
                                                     ["quarter_car.F", "ctrl.F"]],
                           inplist=["quarter_car.r"], outlist=["quarter_car.chassis_pos"],
                           name="closed_loop", check_unused=False)


def test_autonomous_systems_are_detected_as_such():
    assert vector_field(kr.quarter_car()).autonomous
    assert vector_field(_closed_loop()).autonomous
    assert vector_field(ct.ss([[0, 1], [-2, -1]], [[0], [1]], [[1, 0]], 0)).autonomous
    vector_field(kr.quarter_car(), require_autonomous=True)  # no error


def test_time_varying_field_is_detected_and_refused():
    sys = ct.nlsys(_decay_tv, None, states=1, inputs=0, name="decay_tv")
    F = vector_field(sys)
    assert not F.autonomous
    with pytest.raises(ValueError, match=r"'decay_tv' depends on time t.*autonomous"):
        vector_field(sys, require_autonomous=True)
    # The field at t: exactly -(1 + t) x, at any time, through VectorField.at.
    X = np.array([[0.3, -1.2]])
    for t in (0.0, *kr.config.defaults["dynamics.time_probes"]):
        np.testing.assert_array_equal(F.at(t, X), -(1.0 + t) * X)
    np.testing.assert_array_equal(F(X), -X)  # at its own t = 0
    np.testing.assert_array_equal(vector_field(sys, t=2.0)(X), -3.0 * X)


def test_time_dependence_on_the_data_states():
    sys = ct.nlsys(_switch_far, None, states=1, inputs=0, name="switch_far")
    F = vector_field(sys)
    assert F.autonomous  # the probe states (|x| <= 10) do not reach x > 50
    F.require_autonomous(np.array([[1.0, 20.0]]))
    with pytest.raises(ValueError, match=r"'switch_far' depends on time t: at x=\[60\.\]"):
        F.require_autonomous(np.array([[1.0, 60.0]]))


def test_time_varying_interconnection_is_detected():
    tv = ct.nlsys(_decay_tv, None, states=1, inputs=0, outputs=1, name="tv")
    sys = ct.interconnect([tv, kr.quarter_car(name="car")], inplist=["car.r"],
                          outlist=["car.chassis_pos", "tv.y[0]"], name="loop_tv",
                          check_unused=False)
    assert not vector_field(sys).autonomous


@pytest.mark.parametrize("make", [kr.quarter_car, _closed_loop], ids=["car", "interconnected"])
def test_vector_field_pickles_and_evaluates_identically(make):
    sys = make()
    X = RNG.uniform(-1.0, 1.0, (sys.nstates, 50))
    F = vector_field(sys, u=np.full(sys.ninputs, 0.01))
    G = pickle.loads(pickle.dumps(F))
    assert G.broadcasts == F.broadcasts and G.autonomous
    np.testing.assert_array_equal(G(X), F(X))
    np.testing.assert_array_equal(G.output(X), F.output(X))
    np.testing.assert_array_equal(G.jacobian(X[:, 0]), F.jacobian(X[:, 0]))
    # Both equal python-control's own evaluation, state by state, and so does the
    # unpickled system's (its rebuilt update function).
    for j in range(0, X.shape[1], 7):
        for system in (sys, G.sys):
            np.testing.assert_allclose(G(X)[:, j], system._rhs(0.0, X[:, j], F.u),
                                       rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(G.output(X)[:, j], system._out(0.0, X[:, j], F.u),
                                       rtol=1e-12, atol=1e-12)


def test_python_control_linear_systems_pickle():
    ss = ct.ss([[0.0, 1.0], [-2.0, -0.5]], [[0.0], [1.0]], [[1.0, 0.0]], [[0.1]], name="lin")
    loop = ct.interconnect([ss, ct.ss([[-1.0]], [[1.0]], [[2.0]], [[0.0]], name="k")],
                           connections=[["k.u[0]", "lin.y[0]"]], inplist=["lin.u[0]"],
                           outlist=["k.y[0]"], name="lin_loop")
    x, u = np.array([0.3, -0.2, 0.7]), np.array([0.4])
    for sys, state in ((ss, x[:2]), (loop, x), (_closed_loop(), np.r_[x, 0.1, -0.3])):
        u_sys = u[:sys.ninputs]
        for copy in (pickle.loads(pickle.dumps(sys)), deepcopy(sys), sys.copy()):
            assert type(copy) is type(sys)
            np.testing.assert_array_equal(copy._rhs(0.0, state, u_sys),
                                          sys._rhs(0.0, state, u_sys))
            np.testing.assert_array_equal(copy._out(0.0, state, u_sys),
                                          sys._out(0.0, state, u_sys))
            np.testing.assert_array_equal(vector_field(copy, u_sys)(state),
                                          vector_field(sys, u_sys)(state))


def test_non_broadcasting_field_pickles_and_matches_broadcasting_one():
    car = kr.quarter_car()
    scalar = ct.nlsys(_scalar_car, None, inputs=["r"], states=4, params=dict(car.params),
                      name="scalar_car")
    F = vector_field(scalar, u=[0.01])
    assert not F.broadcasts
    G = pickle.loads(pickle.dumps(F))
    np.testing.assert_allclose(G(X_CAR), vector_field(car, u=[0.01])(X_CAR), rtol=1e-13,
                               atol=1e-13)


def test_pointwise_calls_cannot_corrupt_the_batch():
    sys = ct.nlsys(_mutating, None, states=1, inputs=0, name="mutating")
    F = vector_field(sys)
    X = np.array([[1.0, 2.0, 3.0]])
    before = X.copy()
    np.testing.assert_array_equal(F(X), -2.0 * before)
    np.testing.assert_array_equal(X, before)


def test_vector_field_bad_time():
    with pytest.raises(ValueError, match="t must be a finite time"):
        vector_field(kr.quarter_car(), t=np.nan)


def test_vector_field_refuses_parameters_the_system_does_not_declare():
    car = kr.quarter_car()
    with pytest.raises(ValueError, match="unknown parameter 'Kss' for system 'quarter_car'"):
        vector_field(car, params={"Kss": 1.0})
    # An interconnection declares its subsystems' parameters ...
    loop = ct.interconnect([car, ct.nlsys(None, lambda t, x, u, p: p["k"] * u,
                                          inputs=1, outputs=1, params={"k": 1.0},
                                          name="gain")],
                           inplist=["gain.u[0]"], inputs=1,
                           outlist=[f"quarter_car.{y}" for y in car.output_labels], outputs=4,
                           connections=[["quarter_car.r", "gain.y[0]"]])
    F = vector_field(loop, params={"Ks1": 6000.0, "k": 0.5})
    assert F.params == {"Ks1": 6000.0, "k": 0.5}
    with pytest.raises(ValueError, match="unknown parameter 'Kss'"):
        vector_field(loop, params={"Kss": 1.0})
    # ... and a system that declares none reads any, as python-control does,
    # also inside an interconnection (python-control passes every parameter
    # to every subsystem): a skyhook controller reading an undeclared gain.
    free = ct.nlsys(lambda t, x, u, p: -p.get("a", 1.0) * x, None, states=1, inputs=0,
                    outputs=1)
    assert vector_field(free, params={"a": 2.0})(np.array([[1.0]]))[0, 0] == -2.0
    active = kr.quarter_car(active=True)
    sky = ct.nlsys(None, lambda t, x, u, p: -p.get("c_sky", 1500.0) * np.asarray(u)[:1],
                   inputs=["chassis_vel"], outputs=["F"], name="skyhook")
    loop = ct.interconnect([active, sky], inputs=["r"], outputs=active.output_labels)
    X = np.array([[0.05], [0.3], [0.0], [0.0]])
    F = vector_field(loop, params={"c_sky": 6000.0})(X)
    assert F[1, 0] != vector_field(loop)(X)[1, 0]  # the gain reaches the controller
    np.testing.assert_allclose(F[:, 0], loop.updfcn(0.0, X[:, 0], [0.0], {"c_sky": 6000.0}))
    # A state-space part reads no parameter: the names stay checked.
    lag = ct.ss([[-10.0]], [[10.0]], [[1.0]], [[0.0]], inputs=["chassis_vel"],
                outputs=["F"], name="lag")
    lagged = ct.interconnect([active, lag], inputs=["r"], outputs=active.output_labels)
    with pytest.raises(ValueError, match="unknown parameter 'c_sky'"):
        vector_field(lagged, params={"c_sky": 1.0})


def test_fitted_koopman_reach_pickles(fit_counter):
    # Issue 9 item 14: the fitted estimator (its vector fields, and the linearization_
    # StateSpace) pickles; the copy answers bit for bit as the original.
    S = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)
    reach = kr.KoopmanReach(kr.quarter_car())
    R = reach.forward(S, 0.3)
    copy = pickle.loads(pickle.dumps(reach))
    X = S.sample(2000, seed=3) * 1.05
    R2 = copy.forward(S, 0.3)
    assert fit_counter == [1]  # served from the unpickled fit, no refit
    np.testing.assert_array_equal(R2.level(X), R.level(X))
    np.testing.assert_array_equal(copy.linearization_.A, reach.linearization_.A)
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(R)).level(X), R.level(X))


def test_data_trajectories_share_the_validation_solve_only_when_the_field_broadcasts(
        monkeypatch):
    """A broadcasting field: data and validation in one accurate DOP853 solve (its cost
    is per step).  A field evaluated state by state: the data get their own solve at
    ``fit.data_tolerances`` (its cost is per state evaluation)."""
    import koopreach.estimator.fitting as fitting

    original = fitting._trajectories
    for model, solves in ((kr.quarter_car(), [(556, 1e-8)]),
                          (ct.nlsys(_scalar_car, None, inputs=["r"], states=4,
                                    params=dict(kr.quarter_car().params)),
                           [(300, 1e-4), (256, 1e-8)])):
        seen = []

        def recording(m, X0, timepts, tolerances, *args, seen=seen):
            seen.append((X0.shape[0], tolerances[0]))
            return original(m, X0, timepts, tolerances, *args)

        monkeypatch.setattr(fitting, "_trajectories", recording)
        kr.KoopmanReach(model).forward(kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3), 0.5)
        assert seen == solves
