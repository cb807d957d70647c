"""Support functions and output bounds: closed forms; reachable sets and unions vs truth."""

from __future__ import annotations

import numpy as np
import pytest
from truth import accurate_flow

import koopreach as kr
from koopreach.systems.dynamics import vector_field

CENTER = np.array([0.5, 0.5, 0.0, 0.0])
RADIUS = 0.3
S0 = kr.Ball(CENTER, RADIUS)
TRAVEL = (1.0, 0.0, -1.0, 0.0)  # suspension travel x1 - x3 (m)


@pytest.fixture(scope="module")
def car():
    return kr.quarter_car()


@pytest.fixture(scope="module")
def reach(car):
    return kr.KoopmanReach(car)


# -- closed forms ---------------------------------------------------------------------------
@pytest.mark.parametrize("S", [kr.Ball([1.0, -2.0, 0.5], 0.7),
                               kr.Box([-1.0, 0.0, 2.0], [0.5, 3.0, 2.5]),
                               kr.Ellipsoid([0.2, 0.1, -0.3], [[4.0, 1.0, 0.0],
                                                              [1.0, 2.0, 0.3],
                                                              [0.0, 0.3, 1.0]])])
def test_closed_form_support(S):
    c = np.array([0.3, -1.2, 0.8])
    h, x = kr.support(S, c, return_state=True)
    assert abs(float(c @ x) - h) < 1e-12 and S.level(x)[0] < 1e-12
    # No sample of the set does better, and the best samples come close.
    X = np.vstack([S.sample(20000, seed=1), S.sample_boundary(20000, seed=2)])
    assert np.max(X @ c) <= h + 1e-12 and np.max(X @ c) > h - 0.01 * np.ptp(X @ c)
    assert S.support(c) == h  # the Set method delegates


def test_box_support_with_zero_coefficient():
    h, x = kr.support(kr.Box([0.0, 0.0], [1.0, 2.0]), [1.0, 0.0], return_state=True)
    assert h == 1.0 and x.tolist() == [1.0, 1.0]


def test_level_set_support_matches_ellipsoid():
    E = kr.Ellipsoid([0.2, -0.4], [[3.0, 0.5], [0.5, 1.0]])
    L = kr.LevelSet(E.level, 2, E.bounds())
    for c in ([1.0, 0.0], [-0.6, 0.8], [2.0, 3.0]):
        assert kr.support(L, c) == pytest.approx(kr.support(E, c), rel=1e-7)


def test_support_bad_inputs():
    with pytest.raises(ValueError, match=r"shape \(2,\)"):
        kr.support(kr.Ball([0.0, 0.0], 1.0), [1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="finite"):
        kr.support(kr.Ball([0.0, 0.0], 1.0), [np.nan, 0.0])
    with pytest.raises(ValueError, match="numbers"):
        kr.support(kr.Ball([0.0, 0.0], 1.0), ["a", "b"])
    with pytest.raises(TypeError, match="koopreach.Set"):
        kr.support([[0.0, 0.0]], [1.0, 0.0])


# -- reachable sets vs time-domain truth ---------------------------------------------------
def _true_support(field, c, sign, t, n=10000):
    """max cᵀ s(x0) over the sphere: dense samples, then batched shrinking-cap refinement."""
    c = np.asarray(c)
    rng = np.random.default_rng(5)
    U = rng.normal(size=(n, 4))
    best, value = None, -np.inf
    for spread in (None, 0.1, 0.02, 0.004):
        if spread is not None:
            U = best + spread * rng.normal(size=(1000, 4))
        U = U / np.linalg.norm(U, axis=1, keepdims=True)
        Y = accurate_flow(field, CENTER + RADIUS * U, [sign * t])[-1]
        i = int(np.argmax(Y @ c))
        if Y[i] @ c > value:
            best, value = U[i], float(Y[i] @ c)
    return value


@pytest.mark.parametrize("direction, c", [("forward", TRAVEL), ("forward", (0, 0, 1, 0)),
                                          ("backward", TRAVEL), ("backward", (0, 1, 0, 0))])
def test_reachable_set_support_vs_truth(car, reach, direction, c):
    sign = 1 if direction == "forward" else -1
    R = (reach.forward if sign > 0 else reach.backward)(S0, 0.5)
    h, x = kr.support(R, c, return_state=True)
    truth = _true_support(vector_field(car), c, sign, 0.5)
    assert abs(h - truth) <= 0.01 * abs(truth)
    # The witness is in the set: its accurate pre-image is on the ball's boundary.
    x0 = accurate_flow(vector_field(car), x[None, :], [-sign * 0.5])[-1, 0]
    assert abs(np.linalg.norm(x0 - CENTER) - RADIUS) < 1e-4
    assert float(np.dot(c, x)) == pytest.approx(h)


# -- bounds -------------------------------------------------------------------------------------
def test_bound_validation():
    b = kr.Bound([1, 0, -1, 0], 0.2, "travel")
    assert b.c == TRAVEL and b.upper == 0.2
    up, down = kr.Bound.symmetric(TRAVEL, 0.1, "travel")
    assert up.c == TRAVEL and down.c == (-1.0, 0.0, 1.0, 0.0) and up.upper == down.upper == 0.1
    assert (up.name, down.name) == ("travel (upper)", "travel (lower)")
    with pytest.raises(ValueError, match="finite 1-D"):
        kr.Bound([[1, 0]], 1.0)
    with pytest.raises(ValueError, match="finite 1-D"):
        kr.Bound([], 1.0)
    for upper in (np.inf, "x", True):  # before, "x" gave numpy's message alone
        with pytest.raises(ValueError, match="upper must be a finite number"):
            kr.Bound([1.0], upper)
    with pytest.raises(ValueError, match="limit must be positive"):
        kr.Bound.symmetric([1.0], -0.1)


def test_check_bounds_on_a_ball():
    checks = kr.check_bounds(S0, [kr.Bound(TRAVEL, 1.0, "travel"), ((0, 0, 1, 0), 0.2)])
    h = 0.5 + RADIUS * np.sqrt(2)
    assert checks[0].support == pytest.approx(h) and checks[0].margin == pytest.approx(1 - h)
    assert checks[0].satisfied and not checks[1].satisfied
    assert checks[1].margin == pytest.approx(-0.1) and checks[1].witness_params == {}
    assert kr.check_bounds(S0, kr.Bound(TRAVEL, 1.0))[0].support == checks[0].support
    with pytest.raises(ValueError, match="3 coefficients"):
        kr.check_bounds(S0, [((1, 0, 0), 1.0)])
    with pytest.raises(ValueError, match=r"Bound or a \(c, upper\) pair"):
        kr.check_bounds(S0, [(TRAVEL,)])
    with pytest.raises(ValueError, match="must not be empty"):
        kr.check_bounds(S0, [])
    with pytest.raises(TypeError, match="koopreach.Set"):
        kr.check_bounds("S0", [(TRAVEL, 1.0)])


def test_interval_bound_vs_dense_truth(car):
    """max of x1 - x3 at 0.5 s over Kt in an interval: the wheel-hop phase puts the
    worst Kt inside the interval, which the support criterion must find."""
    reach = kr.KoopmanReach(car, params={"Ks1": 4000.0})
    bounds = [kr.Bound(TRAVEL, 0.4, "travel")]
    U = kr.reach_union(reach, S0, 0.5, {"Kt": kr.Interval(70000, 100000)},
                       directions=[b.c for b in bounds], progress=False)
    assert U.diagnostics["converged"] and U.diagnostics["criterion"] == "support"
    (check,) = kr.check_bounds(U, bounds)
    worst = check.witness_params["Kt"]
    assert 70000 < worst < 100000 and check.witness_params["Ks1"] == 4000.0
    assert check.support == max(kr.support(m, TRAVEL) for m in U.members)
    # Truth: boundary samples flowed for a dense grid of Kt (all at once), then
    # the best two values refined.
    grid = np.unique(np.concatenate([np.linspace(70000, 100000, 31),
                                     [v["Kt"] for v in U.values]]))
    X0 = S0.sample_boundary(1000, seed=9)
    params = {**car.params, "Ks1": 4000.0, "Kt": np.repeat(grid, len(X0))}

    def field(Y):
        return car.updfcn(0.0, Y, np.zeros((1, Y.shape[1])), params)

    Y = accurate_flow(field, np.tile(X0, (len(grid), 1)), [0.5])[-1]
    per_value = (Y @ np.array(TRAVEL)).reshape(len(grid), -1).max(axis=1)
    assert per_value.max() > max(per_value[0], per_value[-1]) + 0.02  # an interior worst case
    truth = max(_true_support(vector_field(car, params={"Ks1": 4000.0, "Kt": kt}), TRAVEL, 1,
                              0.5) for kt in grid[np.argsort(per_value)[-2:]])
    assert abs(check.support - truth) <= 0.01 * truth
    assert check.margin == pytest.approx(0.4 - check.support)


def test_design_sweep_matches_check_bounds(car, reach):
    bounds = kr.Bound.symmetric(TRAVEL, 0.3, "travel")
    points = kr.design_sweep(car, S0, [0.3, 0.5], bounds, {"Ks1": [5700.0, 7000.0]},
                             progress=False)
    assert [p.params for p in points] == [{"Ks1": 5700.0}, {"Ks1": 7000.0}]
    assert points[0].margins.shape == (2, 2) and points[0].times.tolist() == [0.3, 0.5]
    R = reach.forward(S0, 0.5)
    direct = [c.margin for c in kr.check_bounds(R, bounds)]
    np.testing.assert_allclose(points[0].margins[1], direct, rtol=1e-9)
    assert points[0].margin == points[0].margins.min()
    assert points[0].satisfied == (points[0].margin >= 0)


def test_design_sweep_bad_inputs(car):
    bounds = [(TRAVEL, 0.3)]
    with pytest.raises(TypeError, match="unexpected keyword argument 'degre'"):
        kr.design_sweep(car, S0, 0.5, bounds, {"Ks1": [5000.0]},
                        reach_options={"degre": 5})
    with pytest.raises(TypeError, match="unexpected keyword"):
        kr.design_sweep(car, S0, 0.5, bounds, {"Ks1": [5000.0]}, workers=2)
    with pytest.raises(TypeError, match="non-empty dict"):
        kr.design_sweep(car, S0, 0.5, bounds, [5000.0])
    with pytest.raises(ValueError, match="at least one value"):
        kr.design_sweep(car, S0, 0.5, bounds, {"Ks1": []})
    with pytest.raises(ValueError, match="must be Interval"):
        kr.design_sweep(car, S0, 0.5, bounds, {"Ks1": [5000.0]}, uncertain={"Kt": 1e5})
    # Before: the interval silently overrode the design value the point reports.
    with pytest.raises(ValueError, match="parameter 'Ks1' is both designed"):
        kr.design_sweep(car, S0, 0.5, bounds, {"Ks1": [5000.0]},
                        uncertain={"Ks1": kr.Interval(4000.0, 6000.0)}, progress=False)
    with pytest.raises(ValueError, match="direction must be"):
        kr.design_sweep(car, S0, 0.5, bounds, {"Ks1": [5000.0]}, direction="up")
    with pytest.raises(ValueError, match="unknown parameter 'Kss'"):
        kr.design_sweep(car, S0, 0.5, bounds, {"Kss": [5000.0]}, progress=False)
