"""Uncertain parameters: Interval, fit caching over parameter values, unions over intervals."""

from __future__ import annotations

import dataclasses
import warnings

import control as ct
import numpy as np
import pytest
from truth import accurate_flow

import koopreach as kr
from koopreach.estimator.parameters import reach_spec, split_params
from koopreach.executors import run_tasks

SHELL = 0.05
CENTER = np.array([0.5, 0.5, 0.0, 0.0])
S0 = kr.Ball(CENTER, 0.3)


# -- Interval ---------------------------------------------------------------------------
def test_interval_values():
    iv = kr.Interval(4000, 7000)
    assert (iv.lo, iv.hi, iv.width) == (4000.0, 7000.0, 3000.0)
    assert iv.at(0.0) == 4000.0 and iv.at(1.0) == 7000.0 and iv.at(0.5) == 5500.0
    assert iv == kr.Interval(4000.0, 7000.0) and hash(iv) == hash(kr.Interval(4000.0, 7000.0))
    with pytest.raises(dataclasses.FrozenInstanceError):
        iv.lo = 0.0


@pytest.mark.parametrize("lo, hi", [(7000, 4000), (5, 5), (1.0, -1.0)])
def test_interval_empty_or_reversed(lo, hi):
    with pytest.raises(ValueError, match=r"Interval\(.*\) is empty or reversed"):
        kr.Interval(lo, hi)


@pytest.mark.parametrize("lo, hi", [(np.nan, 1.0), (0.0, np.inf), ("0", 1.0), (True, 2.0),
                                    (None, 1.0)])
def test_interval_not_finite_numbers(lo, hi):
    with pytest.raises(ValueError, match="Interval (lo|hi) must be a finite real number"):
        kr.Interval(lo, hi)


def test_split_params():
    fixed, intervals = split_params({"Ks1": kr.Interval(1, 2), "C": 300.0})
    assert fixed == {"C": 300.0} and intervals == {"Ks1": kr.Interval(1, 2)}


# -- per-value sets and caching -----------------------------------------------------------
def test_per_value_fits_are_cached(fit_counter):
    reach = kr.KoopmanReach(kr.quarter_car())
    a = reach.forward(S0, 0.2, params={"Ks1": 5000.0})
    reach.forward(S0, 0.2, params={"Ks1": 5000.0})
    reach.forward(S0, [0.1, 0.2], params={"Ks1": 5000})  # same value, shorter horizon
    assert len(fit_counter) == 1
    b = reach.forward(S0, 0.2, params={"Ks1": 6000.0})
    reach.backward(S0, 0.2, params={"Ks1": 6000.0})
    assert len(fit_counter) == 3 and len(reach._fits) == 3
    assert a.params["Ks1"] == 5000.0 and b.params["Ks1"] == 6000.0
    # Different parameter values give different sets.
    X = b.pushforward(S0.sample_boundary(50))[0]
    assert np.max(np.abs(a.level(X))) > 1e-3


def test_unknown_parameter_name_raises():
    reach = kr.KoopmanReach(kr.quarter_car())
    with pytest.raises(ValueError, match="unknown parameter 'Kss'"):
        reach.forward(S0, 0.2, params={"Kss": 5000.0})
    with pytest.raises(ValueError, match="unknown parameter 'Kss'"):
        kr.reach_union(reach, S0, 0.2, {"Kss": kr.Interval(1, 2)}, progress=False)
    with pytest.raises(ValueError, match="unknown parameter 'Kss'"):
        reach.forward(S0, 0.2, params={"Kss": kr.Interval(1, 2)})


def _decay(t, x, u, params):
    return -params["a"] * x + 0.1 * x**3


def test_unknown_parameter_name_of_a_plain_nlsys():
    sys = ct.nlsys(_decay, None, states=1, inputs=0, outputs=1, params={"a": 1.0})
    reach = kr.KoopmanReach(sys)
    with pytest.raises(ValueError, match="unknown parameter 'b'"):
        reach.forward(kr.Ball([0.3], 0.1), 0.5, params={"b": 2.0})


def test_union_sweep_never_refits(fit_counter):
    reach = kr.KoopmanReach(kr.quarter_car())
    U = kr.reach_union(reach, S0, 0.2, {"Ks1": kr.Interval(5600, 5800)}, progress=False)
    n = U.diagnostics["n_members"]
    values = [v["Ks1"] for v in U.values]
    assert len(fit_counter) == n == len(set(values)) >= 3
    assert {5600.0, 5700.0, 5800.0} <= set(values)
    # The same union again, through the KoopmanReach hook, and a member value
    # as a fixed parameter: all served from the cache.
    V = reach.forward(S0, 0.2, params={"Ks1": kr.Interval(5600, 5800)})
    reach.forward(S0, 0.2, params={"Ks1": 5700.0})
    assert len(fit_counter) == n
    assert isinstance(V, kr.UnionSet) and [v["Ks1"] for v in V.values] == values


def test_union_set_basics():
    reach = kr.KoopmanReach(kr.quarter_car())
    U = reach.forward(S0, [0.1, 0.2], params={"Ks1": kr.Interval(5600, 5800), "C": 300.0})
    assert isinstance(U, list) and len(U) == 2
    u = U[1]
    assert u.t == 0.2 and u.direction == "forward" and u.base_set == S0
    assert u.params == {"Ks1": kr.Interval(5600, 5800), "C": 300.0}
    assert all(v["C"] == 300.0 for v in u.values)
    assert u.diagnostics["converged"] and u.diagnostics["criterion"] == "interpolation"
    assert isinstance(u, kr.ParametricUnion) and u.grid == (5,)
    X = np.vstack([m.pushforward(S0.sample(200, seed=3))[0] for m in u.members])
    levels = np.stack([m.level(X) for m in u.members])
    # The minimum over the whole interval is at most the members' (its nodes).
    assert np.all(u.level(X) <= levels.min(axis=0) + 1e-12)
    assert np.all(u.contains(X))
    lo, hi = u.bounds()
    assert np.all(X >= lo) and np.all(X <= hi)
    B = u.sample_boundary(300, seed=1)
    assert B.shape == (300, 4) and np.max(np.abs(u.level(B))) < 1e-6
    # The gradient (envelope theorem) against central differences of the level.
    G = u.gradient(B[:20])
    h = 1e-6
    for i in range(4):
        e = np.zeros(4)
        e[i] = h
        fd = (u.level(B[:20] + e) - u.level(B[:20] - e)) / (2 * h)
        np.testing.assert_allclose(G[:, i], fd, rtol=1e-4, atol=1e-4 * np.abs(G).max())


def test_union_bad_inputs():
    reach = kr.KoopmanReach(kr.quarter_car())
    iv = {"Ks1": kr.Interval(5600, 5800)}
    with pytest.raises(ValueError, match="no Interval"):
        kr.reach_union(reach, S0, 0.2, {"Ks1": 5600.0})
    with pytest.raises(TypeError, match="KoopmanReach"):
        kr.reach_union(kr.quarter_car(), S0, 0.2, iv)
    with pytest.raises(TypeError, match="dict"):
        kr.reach_union(reach, S0, 0.2, [("Ks1", kr.Interval(1, 2))])
    with pytest.raises(ValueError, match="tol"):
        kr.reach_union(reach, S0, 0.2, iv, tol=-1.0)
    with pytest.raises(ValueError, match="max_members"):
        kr.reach_union(reach, S0, 0.2, {**iv, "Kt": kr.Interval(1e5, 2e5)}, max_members=4)
    with pytest.raises(ValueError, match="directions"):
        kr.reach_union(reach, S0, 0.2, iv, directions=[[1.0, 0.0]])
    with pytest.raises(ValueError, match="direction must be"):
        kr.reach_union(reach, S0, 0.2, iv, direction="sideways")
    with pytest.raises(TypeError, match="unexpected keyword"):
        kr.reach_union(reach, S0, 0.2, iv, tolerance=0.1)
    with pytest.raises(TypeError, match="non-empty sequence"):
        kr.UnionSet([])
    with pytest.raises(ValueError, match="one dimension"):
        kr.UnionSet([S0, kr.Ball([0.0], 1.0)])


def test_union_budget_warns():
    reach = kr.KoopmanReach(kr.quarter_car())
    with pytest.warns(kr.AccuracyWarning, match="did not converge within 5"):
        U = kr.reach_union(reach, S0, 0.5, {"Ks1": kr.Interval(4000, 7000)}, max_members=5,
                           tol=1e-6, progress=False)
    assert not U.diagnostics["converged"] and U.diagnostics["n_members"] == 5
    # Its queries warn again, for the states at or near it (review: a Duffing union
    # whose quoted error was ~400x too small answered 47 of 600 of its own samples
    # up to 1.78 radii out inside, and its queries did not warn).
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kr.AccuracyWarning)  # its projection queries too
        X = U.sample_boundary(50, seed=1)
    with pytest.warns(kr.AccuracyWarning,
                      match=r"query states at or near the forward union .* did not converge"
                      ) as caught:
        U.contains(X)
    assert caught[0].filename == __file__  # the user's line, not koopreach's
    with pytest.warns(kr.AccuracyWarning, match="did not converge") as caught:
        U.level(X)
    assert caught[0].filename == __file__
    far = U.members[0].bounds()[1] + 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("error", kr.AccuracyWarning)
        assert not U.contains(far[None]).any()
    # Review: a calibrated set around it repeated the warning (and its advice to
    # ask for guarantee=) at every query; its margin covers that error.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kr.AccuracyWarning)
        C = kr.calibrate(reach, U, epsilon=0.05, delta=1e-2)
    with warnings.catch_warnings():
        warnings.simplefilter("error", kr.AccuracyWarning)
        C.contains(X)


def _truth_union(sys, X, t, name, grid, sign):
    """Whether each row of X is in the union over `grid`: its accurate pre-image in S0."""
    N = len(X)
    params = {**sys.params, name: np.repeat(grid, N)}

    def field(Y):
        return sys.updfcn(0.0, Y, np.zeros((sys.ninputs, Y.shape[1])), params)

    X0 = accurate_flow(field, np.tile(X, (len(grid), 1)), [-sign * t])[-1]
    return S0.contains(X0).reshape(len(grid), N).any(axis=0)


def test_union_agrees_with_dense_time_domain_union():
    sys = kr.quarter_car()
    reach = kr.KoopmanReach(sys)
    U = kr.reach_union(reach, S0, 0.5, {"Ks1": kr.Interval(5000, 6500)}, tol=0.02,
                       progress=False)
    assert U.diagnostics["converged"] and U.diagnostics["error"] <= 0.02
    # States within ±5 % of the set's size of the union's boundary.
    rng = np.random.default_rng(2)
    B = U.sample_boundary(1000, seed=1)
    normal = U.gradient(B)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    X = B + normal * (SHELL * 0.3 * rng.uniform(-1, 1, (len(B), 1)))
    grid = np.unique(np.concatenate([np.linspace(5000, 6500, 31), [v["Ks1"] for v in U.values]]))
    truth = _truth_union(sys, X, 0.5, "Ks1", grid, 1)
    assert 0.05 < truth.mean() < 0.95
    assert np.mean(U.contains(X) == truth) >= 0.99


# -- work over parameter values -------------------------------------------------------------
def _square_warn(x: float) -> float:
    if x < 0:
        warnings.warn(f"negative {x}", kr.AccuracyWarning, stacklevel=2)
    return x * x


def test_run_tasks_serial_order_and_warnings():
    assert run_tasks(_square_warn, [(3.0,), (1.0,), (2.0,)], progress=False) == [9.0, 1.0, 4.0]
    with pytest.warns(kr.AccuracyWarning, match="negative -2.0"):
        assert run_tasks(_square_warn, [(1.0,), (-2.0,)], progress=False) == [1.0, 4.0]
    with pytest.raises(TypeError, match="concurrent.futures.Executor"):
        run_tasks(_square_warn, [(1.0,)], executor=object())


def test_reach_spec_rebuilds_the_same_fits():
    reach = kr.KoopmanReach(kr.quarter_car(), params={"C": 300.0}, degree=5, seed=3)
    spec = reach_spec(reach)
    assert spec["params"] == {"C": 300.0} and spec["degree"] == 5 and spec["seed"] == 3
    copy = kr.KoopmanReach(**spec)
    X0 = S0.sample(100)
    a = reach.forward(S0, 0.2).pushforward(X0)[0]
    b = copy.forward(S0, 0.2).pushforward(X0)[0]
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_fit_accepts_intervals(fit_counter):
    reach = kr.KoopmanReach(kr.quarter_car())
    assert reach.fit(S0, 0.3, params={"C": kr.Interval(280.0, 300.0)}) is reach
    n_fits = len(fit_counter)
    assert n_fits >= 2
    reach.forward(S0, 0.3, params={"C": kr.Interval(280.0, 300.0)})  # all members cached
    assert len(fit_counter) == n_fits
