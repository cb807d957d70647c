"""Quarter-car model: equations, signs, batching, linearization, validation."""

import control as ct
import numpy as np
import pytest

import koopreach as kr
from koopreach.systems.dynamics import vector_field
from koopreach.systems.parameters import check_values
from koopreach.systems.quarter_car import DEFAULT_PARAMS, STATE_NAMES, quarter_car

TABLE2 = {"Ms": 466.5, "C": 290.0, "Ks1": 5700.0, "Ks2": 100.0, "Mus": 60.0, "Kt": 135000.0}


def eq4_by_hand(x, r=0.0, force=0.0, Ms=466.5, C=290.0, Ks1=5700.0, Ks2=100.0, Mus=60.0,
                Kt=135000.0):
    """Paper eq. (4) with Ks1 linear and Ks2 cubic as in eq. (2), one state."""
    x1, x2, x3, x4 = x
    return np.array([
        x2,
        (-C * (x2 - x4) - Ks1 * (x1 - x3) - Ks2 * (x1 - x3) ** 3 + force) / Ms,
        x4,
        (C * (x2 - x4) + Ks1 * (x1 - x3) + Ks2 * (x1 - x3) ** 3 - Kt * (x3 - r) - force) / Mus,
    ])


def a_matrix(Ms=466.5, C=290.0, Ks1=5700.0, Mus=60.0, Kt=135000.0, **_):
    """Corrected eq. (20): the Jacobian of eq. (4) at the origin."""
    return np.array([
        [0.0, 1.0, 0.0, 0.0],
        [-Ks1 / Ms, -C / Ms, Ks1 / Ms, C / Ms],
        [0.0, 0.0, 0.0, 1.0],
        [Ks1 / Mus, C / Mus, -(Ks1 + Kt) / Mus, -C / Mus],
    ])


def sorted_eigs(A):
    ev = np.linalg.eigvals(A)
    return ev[np.lexsort((ev.imag, ev.real))]


def test_defaults_and_signals():
    assert dict(DEFAULT_PARAMS) == TABLE2
    sys = quarter_car()
    assert sys.params == TABLE2
    assert sys.state_labels == list(STATE_NAMES)
    assert sys.output_labels == list(STATE_NAMES)
    assert sys.input_labels == ["r"]
    assert quarter_car(active=True).input_labels == ["r", "F"]
    assert quarter_car(name="car").name == "car"


@pytest.mark.parametrize("active", [False, True])
def test_rhs_matches_eq4(active):
    rng = np.random.default_rng(1)
    sys = quarter_car(active=active)
    for _ in range(20):
        x = rng.uniform(-1.0, 1.0, 4)
        u = rng.uniform(-0.1, 0.1, 2) * [1.0, 1000.0]
        expected = eq4_by_hand(x, r=u[0], force=u[1] if active else 0.0)
        got = sys._rhs(0.0, x, u[: sys.ninputs])
        np.testing.assert_allclose(got, expected, rtol=1e-12, atol=0.0)


def test_params_override():
    p = {"Ms": 300.0, "Ks1": 4000.0, "Ks2": 2500.0, "Mus": 20.0}
    sys = quarter_car(params=p)
    assert sys.params == {**TABLE2, **p}
    x = np.array([0.3, -0.2, 0.1, 0.4])
    np.testing.assert_allclose(sys._rhs(0.0, x, [0.05]), eq4_by_hand(x, r=0.05, **p),
                               rtol=1e-12)
    # Call-time params (python-control's mechanism) override construction ones.
    np.testing.assert_allclose(sys.dynamics(0.0, x, [0.0], params={"C": 400.0}),
                               eq4_by_hand(x, C=400.0, **p), rtol=1e-12)


def test_input_signs():
    zero = np.zeros(4)
    # Road rising under the wheel compresses the tyre: wheel pushed up only.
    f = quarter_car()._rhs(0.0, zero, [0.01])
    assert f[3] == pytest.approx(135000.0 * 0.01 / 60.0) and f[:3].tolist() == [0, 0, 0]
    # Actuator force F > 0 pushes the chassis up and the wheel down.
    f = quarter_car(active=True)._rhs(0.0, zero, [0.0, 100.0])
    assert f[1] == pytest.approx(100.0 / 466.5) and f[3] == pytest.approx(-100.0 / 60.0)
    assert f[0] == 0.0 and f[2] == 0.0
    # Chassis above the wheel stretches the spring: chassis pulled down, wheel up.
    f = quarter_car()._rhs(0.0, np.array([0.1, 0.0, 0.0, 0.0]), [0.0])
    assert f[1] < 0.0 < f[3]


@pytest.mark.parametrize("active", [False, True])
def test_batch_equals_columns(active):
    rng = np.random.default_rng(2)
    sys = quarter_car(active=active)
    X = rng.uniform(-1.0, 1.0, (4, 7))
    U = rng.uniform(-0.1, 0.1, (sys.ninputs, 7))
    # The update function itself (sys._rhs flattens its result).
    f = sys.updfcn
    batch = f(0.0, X, U, sys.params)
    assert batch.shape == (4, 7)
    columns = np.column_stack([f(0.0, X[:, j], U[:, j], sys.params) for j in range(7)])
    assert columns.shape == (4, 7)
    np.testing.assert_array_equal(batch, columns)
    # A constant input vector broadcasts over the batch of states.
    np.testing.assert_array_equal(
        f(0.0, X, U[:, 0], sys.params),
        np.column_stack([f(0.0, X[:, j], U[:, 0], sys.params) for j in range(7)]))


def test_vector_field_broadcasts():
    assert vector_field(quarter_car()).broadcasts
    assert vector_field(quarter_car(active=True)).broadcasts


@pytest.mark.parametrize("params", [{}, {"Ms": 300.0, "C": 400.0, "Mus": 20.0, "Kt": 7e4}])
def test_linearization_matches_formula(params):
    sys = quarter_car(params=params)
    lin = ct.linearize(sys, np.zeros(4), np.zeros(1))
    A = a_matrix(**{**TABLE2, **params})
    np.testing.assert_allclose(lin.A, A, rtol=1e-6, atol=1e-6)
    # Road input enters only through the tyre spring.
    p = {**TABLE2, **params}
    np.testing.assert_allclose(lin.B, [[0.0], [0.0], [0.0], [p["Kt"] / p["Mus"]]], rtol=1e-6)
    np.testing.assert_allclose(sorted_eigs(lin.A), sorted_eigs(A), rtol=1e-6)


def test_eigenvalues_table2_and_paper_discrepancies():
    """The figures documented in the module docstring and docs/quarter_car.md."""
    A = a_matrix(**TABLE2)
    np.testing.assert_allclose(sorted_eigs(A), [-2.441 - 48.34j, -2.441 + 48.34j,
                                                -0.2863 - 3.414j, -0.2863 + 3.414j],
                               rtol=2e-4)
    # Eq. (21) as printed (signs restored).
    printed = np.array([[0.0, 1.0, 0.0, 0.0], [-12.22, -0.6217, 12.22, 0.6217],
                        [0.0, 0.0, 0.0, 1.0], [114.5, 5.823, -2825.0, -5.823]])
    np.testing.assert_allclose(sorted_eigs(printed), [-2.936 - 53.04j, -2.936 + 53.04j,
                                                      -0.2863 - 3.414j, -0.2863 + 3.414j],
                               rtol=2e-4)
    # Its chassis row is Table 2's; its wheel row implies Mus = 49.8 kg, not 60 kg.
    np.testing.assert_allclose(printed[1], A[1], rtol=5e-4)
    np.testing.assert_allclose([5700 / 114.5, 290 / 5.823, 140700 / 2825.0], 49.8, rtol=1e-3)
    np.testing.assert_allclose(printed[3], a_matrix(**{**TABLE2, "Mus": 49.8})[3], rtol=1e-3)
    assert not np.allclose(printed[3], A[3], rtol=0.1)
    # The printed eigenvalues -2.935 ± 53.007i, -0.287 ± 3.355i match neither.
    paper = np.array([-2.935 - 53.007j, -2.935 + 53.007j, -0.287 - 3.355j, -0.287 + 3.355j])
    assert not np.allclose(sorted_eigs(printed), paper, rtol=1e-3)
    assert not np.allclose(sorted_eigs(A), paper, rtol=1e-3)


@pytest.mark.parametrize("params, match", [
    ({"Mass": 400.0}, "Mass"),
    ({"ks1": 5700.0}, "ks1"),
    ({"Ms": 0.0}, "Ms.*0.0"),
    ({"Ms": -466.5}, "Ms.*-466.5"),
    ({"Mus": 0.0}, "Mus.*0.0"),
    ({"Mus": -1.0}, "Mus.*-1.0"),
    ({"Ms": float("nan")}, "Ms.*nan"),
    ({"Kt": float("inf")}, "Kt.*inf"),
    ({"C": -1.0}, "C.*-1.0"),
    ({"Ks1": -5700.0}, "Ks1"),
    ({"Ks2": float("nan")}, "Ks2"),
    ({"Kt": -1.0}, "Kt"),
    ({"C": "stiff"}, "C.*stiff"),
    ({"Ms": True}, "Ms must be a real number"),
    ({"Ms": [466.5, 500.0]}, "Ms of a quarter-car model must be one number"),
])
def test_bad_params(params, match):
    with pytest.raises(ValueError, match=match):
        quarter_car(params=params)


@pytest.mark.parametrize("make", [quarter_car, kr.half_car])
def test_bad_variant_arguments(make):
    # Before: any truthy value added the actuator inputs; a non-string name
    # raised python-control's message, naming neither.
    for active in ("yes", 1, None):
        with pytest.raises(TypeError, match=f"active must be True or False, got {active!r}"):
            make(active=active)
    with pytest.raises(TypeError, match="name must be a string, got 3"):
        make(name=3)
    assert make(name=None).name.startswith("sys[")  # python-control names it


def test_run_time_params_are_checked_on_every_call():
    """The update function's check remembers valid scalars, never a rejection.

    Truth: eq. (4) by hand (`a_matrix` plus the cubic term) for per-state
    array parameters, which bypass the memory.
    """
    sys = quarter_car()
    x = np.array([0.2, 0.1, -0.1, 0.3])
    for _ in range(2):  # the second call would hit a remembered answer
        with pytest.raises(ValueError, match="Ms.*-1.0"):
            sys.dynamics(0.0, x, [0.0], params={"Ms": -1.0})
    assert type(check_values({"C": 400}, {"C": 0}, {})["C"]) is float  # ints come out float
    X = np.array([[0.2, 0.3], [0.1, 0.0], [-0.1, 0.05], [0.3, -0.2]])
    Ks1 = np.array([4000.0, 7000.0])  # one stiffness per state of the batch
    got = sys.updfcn(0.0, X, np.zeros((1, 2)), {**DEFAULT_PARAMS, "Ks1": Ks1})
    for j in range(2):
        d = X[0, j] - X[2, j]
        want = a_matrix(Ks1=Ks1[j]) @ X[:, j]
        cubic = DEFAULT_PARAMS["Ks2"] * d ** 3
        want[1] -= cubic / DEFAULT_PARAMS["Ms"]
        want[3] += cubic / DEFAULT_PARAMS["Mus"]
        np.testing.assert_allclose(got[:, j], want, rtol=1e-12)
    with pytest.raises(ValueError, match="Ks1 must be non-negative"):
        sys.updfcn(0.0, X, np.zeros((1, 2)), {**DEFAULT_PARAMS, "Ks1": -Ks1})
    # A returned value is the caller's own: editing it cannot reach later calls.
    given = {"C": (1.0, 2.0), "Ms": 2.0, "Mus": 60}
    first = check_values(given, {"C": 0, "Ms": 0, "Mus": 0}, {"Ms": "mass", "Mus": "mass"})
    first["C"][:] = -7.0
    again = check_values(given, {"C": 0, "Ms": 0, "Mus": 0}, {"Ms": "mass", "Mus": "mass"})
    np.testing.assert_array_equal(again["C"], [1.0, 2.0])
    check_values({"C": 0.0}, {"C": 0}, {})
    assert np.copysign(1.0, check_values({"C": -0.0}, {"C": 0}, {})["C"]) == -1.0  # not +0.0


def test_zero_damping_and_cubic_allowed():
    sys = quarter_car(params={"C": 0.0, "Ks2": 0.0})
    x = np.array([0.2, 0.1, -0.1, 0.3])
    np.testing.assert_allclose(sys._rhs(0.0, x, [0.0]), a_matrix(C=0.0) @ x, rtol=1e-12)


def skyhook(c_sky=1500.0):
    """Static skyhook damper F = -c_sky·v_s (c_sky in N·s/m)."""
    return ct.nlsys(None, lambda t, x, u, p: -p["c_sky"] * np.asarray(u)[:1],
                    inputs=["chassis_vel"], outputs=["F"], params={"c_sky": c_sky},
                    name="skyhook")


def test_skyhook_closed_loop():
    car = quarter_car(active=True)
    cl = ct.interconnect([car, skyhook()], inputs=["r"], outputs=list(STATE_NAMES))
    assert cl.nstates == 4 and cl.ninputs == 1
    field = vector_field(cl, u=[0.02])
    assert field.broadcasts
    rng = np.random.default_rng(3)
    X = rng.uniform(-1.0, 1.0, (4, 9))
    F = field(X)
    for j in range(9):
        np.testing.assert_allclose(F[:, j], cl._rhs(0.0, X[:, j], [0.02]), rtol=1e-12,
                                   atol=1e-12)
        np.testing.assert_allclose(F[:, j], eq4_by_hand(X[:, j], r=0.02,
                                                        force=-1500.0 * X[1, j]),
                                   rtol=1e-12, atol=1e-12)
    # Skyhook adds c_sky/Ms to the chassis damping only.
    lin = ct.linearize(cl, np.zeros(4), np.zeros(1))
    A = a_matrix()
    A[1, 1] -= 1500.0 / 466.5
    A[3, 1] += 1500.0 / 60.0
    np.testing.assert_allclose(lin.A, A, rtol=1e-6, atol=1e-6)
