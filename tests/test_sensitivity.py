"""Parameter sensitivity (paper Table 3): Hausdorff distances of projections, Koopman vs truth."""

from __future__ import annotations

import control as ct
import numpy as np
import pytest

import koopreach as kr
from koopreach.analysis.sensitivity import hausdorff

S0 = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)


@pytest.fixture(scope="module")
def car():
    return kr.quarter_car()


def test_hausdorff_of_point_sets():
    A = np.random.default_rng(0).uniform(size=(500, 2))
    assert hausdorff(A, A) == 0.0
    assert hausdorff(A, A + [0.3, 0.4]) == pytest.approx(0.5)
    # Directed distances differ; the larger counts.
    B = np.vstack([A, [[3.0, 0.5]]])
    assert hausdorff(A, B) == hausdorff(B, A) == pytest.approx(
        np.min(np.linalg.norm(A - [3.0, 0.5], axis=1)))


@pytest.mark.parametrize("direction, ranges", [
    ("forward", {"Ks1": (4000, 7000), "Mus": kr.Interval(20, 80)}),
    ("backward", {"Ks1": (4000, 7000)})])
def test_sensitivity_matches_time_domain(car, direction, ranges):
    rows = kr.sensitivity(car, S0, 0.5, ranges, direction, n_samples=4000, progress=False)
    truth = kr.sensitivity(car, S0, 0.5, ranges, direction, method="simulation",
                           n_samples=4000, progress=False)
    assert [r["parameter"] for r in rows] == list(ranges)
    for r, t in zip(rows, truth, strict=True):
        assert (r["lower"], r["base"], r["upper"]) == (t["lower"], t["base"], t["upper"])
        for key in ("hausdorff_lower", "hausdorff_upper"):
            assert r[key] == pytest.approx(t[key], rel=1e-3, abs=1e-5)
        assert r["hausdorff"] == max(r["hausdorff_lower"], r["hausdorff_upper"])
    assert rows[0]["base"] == 5700.0
    if direction == "forward":
        # Forward, the spring moves the chassis set far more than the wheel mass.
        assert rows[0]["hausdorff"] > 10 * rows[1]["hausdorff"]


def test_one_fit_per_distinct_value(car, fit_counter):
    calls = fit_counter
    rows = kr.sensitivity(car, S0, 0.2, {"Ks1": (4000, 7000), "C": (290, 400)},
                          plane=(2, 3), n_samples=500, progress=False)
    assert len(calls) == 4  # the base, Ks1 at both ends, C at its upper end
    assert rows[1]["hausdorff_lower"] == 0.0 and rows[1]["hausdorff_upper"] > 0.0
    text = str(rows)
    assert isinstance(rows, kr.SensitivityTable) and text.count("\n") == 3
    assert text.startswith("| parameter |") and "| Ks1 | 4000 | 5700 | 7000 |" in text


def test_base_values_follow_reach_options(car):
    rows = kr.sensitivity(car, S0, 0.2, {"Ks1": (4000, 7000)}, n_samples=200,
                          reach_options={"params": {"Ks1": 4000.0}}, progress=False)
    assert rows[0]["base"] == 4000.0 and rows[0]["hausdorff_lower"] == 0.0


def test_sensitivity_bad_inputs(car):
    ok = {"Ks1": (4000, 7000)}
    with pytest.raises(TypeError, match="unexpected keyword argument 'samples'"):
        kr.sensitivity(car, S0, 0.5, ok, samples=10)
    with pytest.raises(TypeError, match="unexpected keyword argument 'degre'"):
        kr.sensitivity(car, S0, 0.5, ok, reach_options={"degre": 3})
    with pytest.raises(TypeError, match="non-empty dict"):
        kr.sensitivity(car, S0, 0.5, {})
    with pytest.raises(ValueError, match="'Kss' has no base value"):
        kr.sensitivity(car, S0, 0.5, {"Kss": (1, 2)})
    with pytest.raises(ValueError, match="empty or reversed"):
        kr.sensitivity(car, S0, 0.5, {"Ks1": (7000, 4000)})
    # Issue 9 item 10: a range that is not a pair names the parameter (was TypeError).
    for rng in (5000.0, (4000.0,), (4000, 5000, 6000), "4000-7000"):
        with pytest.raises(ValueError, match=r"range of parameter 'Ks1' must be an Interval "
                                             r"or a \(lower, upper\) pair"):
            kr.sensitivity(car, S0, 0.5, {"Ks1": rng})
    with pytest.raises(ValueError, match="range of parameter .Kt.: Interval hi must be"):
        kr.sensitivity(car, S0, 0.5, {"Kt": (1e5, float("inf"))})
    for plane in [(0, 0), (0, 4), (1,), (0.0, 1.0)]:
        with pytest.raises(ValueError, match="plane"):
            kr.sensitivity(car, S0, 0.5, ok, plane=plane)
    with pytest.raises(ValueError, match="method"):
        kr.sensitivity(car, S0, 0.5, ok, method="exact")
    with pytest.raises(ValueError, match="positive time"):
        kr.sensitivity(car, S0, 0.0, ok)
    with pytest.raises(ValueError, match="positive time"):
        kr.sensitivity(car, S0, [0.5], ok)
    with pytest.raises(ValueError, match="n_samples"):
        kr.sensitivity(car, S0, 0.5, ok, n_samples=5)
    with pytest.raises(ValueError, match="direction"):
        kr.sensitivity(car, S0, 0.5, ok, "sideways")


def test_scaled_distances_of_a_decoupled_linear_system():
    """Exact answer: x1' = -a x1, x2' = -b x2 maps the unit disc to the ellipse of semi-axes
    (exp(-a t), exp(-b t)); for two such ellipses sharing one semi-axis the Hausdorff distance
    is the difference of the other, in the scaled plane too."""
    def decay(t, x, u, params):
        return np.stack([-params["a"] * x[0], -params["b"] * x[1]])

    sys = ct.nlsys(decay, None, states=2, inputs=0, params={"a": 1.0, "b": 0.2})
    ranges = {"a": (0.5, 2.0), "b": (0.1, 0.3)}
    scale = (1.0, 0.01)
    rows = kr.sensitivity(sys, kr.Ball([0.0, 0.0], 1.0), 1.0, ranges, method="simulation",
                          n_samples=4000, progress=False, scale=scale)
    for r in rows:
        k = 0 if r["parameter"] == "a" else 1
        base = np.exp(-r["base"])
        for end in ("lower", "upper"):
            exact = abs(np.exp(-r[end]) - base)
            assert r[f"hausdorff_{end}"] == pytest.approx(exact, rel=1e-3)
            assert r[f"hausdorff_scaled_{end}"] == pytest.approx(exact / scale[k], rel=1e-3)
        assert r["scale"] == list(scale)
    # The units decide the ranking: a moves the sets more in the raw plane, b in the scaled one.
    assert rows[0]["hausdorff"] > rows[1]["hausdorff"]
    assert rows[0]["hausdorff_scaled"] < rows[1]["hausdorff_scaled"]
    assert "d_H scaled" in str(rows)
    with pytest.raises(ValueError, match="scale"):
        kr.sensitivity(sys, kr.Ball([0.0, 0.0], 1.0), 1.0, ranges, progress=False,
                       scale=(1.0, 0.0))


def test_koopman_cloud_drops_and_reports_failed_samples(car):
    """Rows the fitted flow map fails on are dropped; past MAX_LOST of them it warns."""
    from koopreach.analysis.sensitivity import MAX_LOST, base_samples, koopman_cloud
    S = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)
    R = kr.KoopmanReach(car).forward(S, 0.5)
    X0 = base_samples(S, 200, seed=2)
    X, ok = R.pushforward(X0)
    assert ok.all()
    np.testing.assert_array_equal(koopman_cloud(R, X0, (2, 3)), X[:, [2, 3]])
    far = np.vstack([X0, X0 + 50.0])  # half of them far outside the fitted region
    _, ok_far = R.pushforward(far)
    assert np.mean(~ok_far) > MAX_LOST
    with pytest.warns(kr.AccuracyWarning, match=r"failed on \d+\.\d % of the samples"):
        cloud = koopman_cloud(R, far)
    assert cloud.shape == (int(ok_far.sum()), 2)
