"""Tests of koopreach.plot.reachable_set_plot (Agg backend, files only)."""

from __future__ import annotations

import control as ct
import matplotlib

matplotlib.use("Agg")

import matplotlib.image  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

import koopreach as kr  # noqa: E402
from koopreach.plot import QUARTER_CAR_LABELS  # noqa: E402

CENTER = np.array([0.5, 0.5, 0.0, 0.0])
RADIUS = 0.3
TIMES = [0.1, 0.3, 0.5]
RES = 40  # coarse contours keep the tests fast


@pytest.fixture(autouse=True)
def close_figures():
    yield
    plt.close("all")


@pytest.fixture(scope="module")
def linear():
    A = np.array([[0, 1, 0, 0], [-4, -0.4, 1, 0], [0, 0, 0, 1], [0.5, 0, -9, -0.6]], float)
    sys = ct.ss(A, np.zeros((4, 1)), np.eye(4), np.zeros((4, 1)))
    B = kr.Ball(CENTER, RADIUS)
    return sys, B, kr.KoopmanReach(sys).forward(B, TIMES)


@pytest.fixture(scope="module")
def quarter_car():
    sys = kr.quarter_car()
    B = kr.Ball(CENTER, RADIUS)
    sets = kr.KoopmanReach(sys).forward(B, TIMES)
    tube = kr.simulate_tube(sys, B, np.linspace(0.0, 0.5, 101), n=300)
    return sets, tube


def _extent(artists) -> tuple[np.ndarray, np.ndarray]:
    pts = []
    for a in artists:
        if isinstance(a, LineCollection):
            pts += [s for s in a.get_segments()]
        else:
            pts.append(np.asarray(a.get_xydata()))
    pts = np.concatenate(pts)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    return pts.min(axis=0), pts.max(axis=0)


def test_returns_control_plot_with_labelled_curves(linear):
    _, _, sets = linear
    cplt = kr.reachable_set_plot(sets, resolution=RES)
    assert isinstance(cplt, ct.ControlPlot)
    assert cplt.lines.shape == (4,) and cplt.axes.shape == (1, 1)
    set_lines, base_lines, tube_lines, slices = cplt.lines
    assert [line.get_label() for line in set_lines] == ["t = 0.1 s", "t = 0.3 s", "t = 0.5 s"]
    assert len({line.get_color() for line in set_lines}) == 3
    assert all(np.isfinite(line.get_xydata()).all(axis=1).sum() > 50 for line in set_lines)
    # The initial set's projection: a dotted red circle of the ball's radius.
    (base,) = base_lines
    assert base.get_label() == "initial set" and base.get_linestyle() == ":"
    assert matplotlib.colors.same_color(base.get_color(), "r")
    r = np.linalg.norm(base.get_xydata() - CENTER[:2], axis=1)
    np.testing.assert_allclose(r, RADIUS, atol=2e-3)
    assert tube_lines == [] and slices == []
    texts = [t.get_text() for t in cplt.legend.get_texts()]
    assert texts == ["t = 0.1 s", "t = 0.3 s", "t = 0.5 s", "initial set"]
    ax = cplt.axes[0, 0]
    assert ax.get_title() == "Forward reachable sets"
    assert ax.get_xlabel() == "$x_{1}$" and ax.get_ylabel() == "$x_{2}$"
    assert cplt.figure is ax.figure


def test_draws_on_the_given_axes_and_keeps_its_data_visible(linear):
    _, _, sets = linear
    fig, (left, right) = plt.subplots(1, 2)
    right.plot([-5.0, 3.0], [4.0, -6.0])
    cplt = kr.reachable_set_plot(sets[2], dims=(2, 3), ax=right, resolution=RES,
                                 labels=["final"], base_set=False, title=False,
                                 state_labels=["a", "b", "c", "d"], legend_loc="upper right")
    assert cplt.axes[0, 0] is right and cplt.figure is fig
    assert right.get_title() == "" and not left.has_data()
    assert [line.get_label() for line in cplt.lines[0]] == ["final"]
    assert cplt.lines[1] == []
    assert (right.get_xlabel(), right.get_ylabel()) == ("c", "d")
    assert right.get_xlim()[0] < -5 and right.get_xlim()[1] > 3
    assert right.get_ylim()[0] < -6 and right.get_ylim()[1] > 4


def test_backward_sets_have_a_dotted_blue_target(linear):
    sys, B, _ = linear
    sets = kr.KoopmanReach(sys).backward(B, [0.2, 0.4])
    cplt = kr.reachable_set_plot(sets, resolution=RES, show_legend=False)
    (base,) = cplt.lines[1]
    assert base.get_label() == "target set"
    assert matplotlib.colors.same_color(base.get_color(), "b")
    assert cplt.legend is None
    assert cplt.axes[0, 0].get_title() == "Backward reachable sets"


def test_labels_name_the_parameters_that_differ():
    def oscillator(t, x, u, params):  # a damped linear oscillator of stiffness k
        return np.stack([x[1], -params["k"] * x[0] - params["c"] * x[1]])

    sys = ct.nlsys(oscillator, None, states=2, inputs=0, params={"k": 1.0, "c": 0.5})
    reach = kr.KoopmanReach(sys)
    B = kr.Ball([0.5, 0.5], RADIUS)
    sets = [reach.forward(B, 0.5, params={"k": 1.0, "c": 0.5}),
            reach.forward(B, 0.5, params={"k": 3.0, "c": 0.5})]
    cplt = kr.reachable_set_plot(sets, resolution=24)
    assert [line.get_label() for line in cplt.lines[0]] == ["t = 0.5 s, k = 1",
                                                            "t = 0.5 s, k = 3"]
    assert len(cplt.lines[1]) == 1  # one base set, drawn once


def test_tube_overlay_quarter_car(quarter_car, tmp_path):
    sets, tube = quarter_car
    cplt = kr.reachable_set_plot(sets, tube=tube, n_cyan=7, resolution=RES)
    set_lines, base_lines, (gray, cyan), slices = cplt.lines
    assert len(gray.get_segments()) == 300 and len(cyan.get_segments()) == 7
    ax = cplt.axes[0, 0]
    # Labelled with the system's state names and units (from the sets), not x_1, x_2.
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("chassis_pos (m)", "chassis_vel (m/s)")
    # A plain set (no names) over the tube: the tube's state names, without units.
    plain = kr.reachable_set_plot(kr.Ball(CENTER, RADIUS), tube=tube, resolution=RES,
                                  ax=plt.figure().add_subplot())
    assert plain.axes[0, 0].get_xlabel() == "chassis_pos"
    # The tube's states at t = 0.1, 0.3, 0.5 s (sample times) are marked, and
    # lie in the projections they are drawn in.
    assert len(slices) == 3
    for S, dots in zip(sets, slices, strict=True):
        pts = dots.get_offsets()
        assert len(pts) == 300
        assert np.mean(S.projection((0, 1)).contains(pts)) >= 0.99
    # Nothing clipped: the limits hold every curve and trajectory.
    lo, hi = _extent(set_lines + base_lines + [gray])
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    assert x0 < lo[0] and x1 > hi[0] and y0 < lo[1] and y1 > hi[1]
    texts = [t.get_text() for t in cplt.legend.get_texts()]
    assert texts[:2] == ["time-domain tube (300 trajectories)", "sample trajectories"]
    path = tmp_path / "forward.png"
    cplt.figure.savefig(path, dpi=80)
    image = matplotlib.image.imread(path)
    assert image.shape[0] > 200 and len(np.unique(image.reshape(-1, image.shape[-1]),
                                                  axis=0)) > 50


class _Named(kr.Ball):
    """A plain set carrying state names and units, as the label protocol reads them."""

    def __init__(self, center, radius, state_labels, state_units=None):
        super().__init__(center, radius)
        self._names, self._units = state_labels, state_units

    @property
    def state_labels(self):
        return self._names

    @property
    def state_units(self):
        return self._units


def test_axis_labels_follow_the_sets_names_and_units():
    S = _Named([0.0, 0.0, 0.0], 1.0, ("pos", "x[1]", "angle"), ("m", "m/s", None))
    assert kr.plot.state_axis_labels(S) == ["pos (m)", "$x_{2}$ (m/s)", "angle"]
    assert kr.plot.state_axis_labels(_Named([0.0], 1.0, ("pos",))) == ["pos"]
    assert kr.plot.state_axis_labels(kr.Ball([0.0, 0.0], 1.0)) is None
    cplt = kr.reachable_set_plot(S, dims=(2, 0), resolution=24)
    ax = cplt.axes[0, 0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("angle", "pos (m)")
    # An explicit argument wins; a plain set falls back on x_1, x_2.
    cplt = kr.reachable_set_plot(S, state_labels=["a", "b", "c"], resolution=24, ax=plt.figure()
                                 .add_subplot())
    assert cplt.axes[0, 0].get_xlabel() == "a"
    cplt = kr.reachable_set_plot(kr.Ball([0.0, 0.0], 1.0), resolution=24,
                                 ax=plt.figure().add_subplot())
    assert cplt.axes[0, 0].get_ylabel() == "$x_{2}$"


@pytest.mark.parametrize("names, units", [(("pos",), None), (("pos", "vel"), ("m",))])
def test_axis_labels_reject_a_wrong_count(names, units):
    with pytest.raises(ValueError, match="state_labels"):
        kr.plot.state_axis_labels(_Named([0.0, 0.0], 1.0, names, units))


def test_quarter_car_carries_its_units():
    sys = kr.quarter_car()
    assert sys.state_units == ("m", "m/s", "m", "m/s")
    assert QUARTER_CAR_LABELS[1] == "$x_2$ chassis velocity (m/s)"


def test_a_users_system_is_labelled_with_its_state_names():
    def pendulum(t, x, u, params):  # damped pendulum, angle (rad) and rate (rad/s)
        return np.stack([x[1], -np.sin(x[0]) - 0.5 * x[1]])

    sys = ct.nlsys(pendulum, None, states=["angle", "rate"], inputs=0)
    sys.state_units = ("rad", "rad/s")
    R = kr.KoopmanReach(sys).forward(kr.Ball([0.3, 0.0], 0.1), 0.5)
    cplt = kr.reachable_set_plot(R, resolution=24)
    ax = cplt.axes[0, 0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("angle (rad)", "rate (rad/s)")


def test_sets_are_read_by_their_attributes_not_their_class():
    """A set of any class with t, direction, base_set and params is drawn as a reachable set."""
    class Timed(kr.Ball):
        pass

    target = kr.Ball([0.0, 0.0], 0.5)
    sets = []
    for k in (1.0, 2.0):
        S = Timed([0.0, 0.0], 0.5 * k)
        S.t, S.direction, S.base_set, S.params = 0.2, "backward", target, {"k": k}
        sets.append(S)
    cplt = kr.reachable_set_plot(sets, resolution=24)
    assert [line.get_label() for line in cplt.lines[0]] == ["t = 0.2 s, k = 1",
                                                            "t = 0.2 s, k = 2"]
    (base,) = cplt.lines[1]
    assert base.get_label() == "target set"
    assert cplt.axes[0, 0].get_title() == "Backward reachable sets"


def test_tube_as_array_without_cyan(quarter_car):
    sets, tube = quarter_car
    cplt = kr.reachable_set_plot(sets[0], dims=(2, 3), tube=tube.states[:, :50], n_cyan=0,
                                 resolution=RES, base_set=False)
    (gray,) = cplt.lines[2]
    assert len(gray.get_segments()) == 50
    assert cplt.lines[3] == []  # no times: no slices
    # The quarter car's set carries its state names and the component's units.
    assert cplt.axes[0, 0].get_xlabel() == "wheel_pos (m)"
    assert cplt.axes[0, 0].get_ylabel() == "wheel_vel (m/s)"


@pytest.mark.parametrize("kwargs, error, match", [
    ({"colour": "r"}, TypeError, "unrecognized"),
    ({"dims": (0,)}, ValueError, "dims"),
    ({"dims": (0, 4)}, ValueError, "dims"),
    ({"dims": (1, 1)}, ValueError, "dims"),
    ({"labels": ["a"]}, ValueError, "labels"),
    ({"state_labels": ["a", "b"]}, ValueError, "state_labels"),
    ({"tube": np.zeros((3, 5, 2))}, ValueError, "tube"),
    ({"ax": "axes"}, TypeError, "ax"),
    ({"n_cyan": -1}, ValueError, "n_cyan must be an integer >= 0, got -1"),
])
def test_invalid_arguments(linear, kwargs, error, match):
    _, _, sets = linear
    with pytest.raises(error, match=match):
        kr.reachable_set_plot(sets, resolution=RES, **kwargs)


def test_rejects_non_sets():
    with pytest.raises(TypeError, match="koopreach.Set"):
        kr.reachable_set_plot([np.zeros(4)])


def test_reachable_set_plot_method(tmp_path):
    R = kr.KoopmanReach(kr.quarter_car()).forward(kr.Ball([0.5, 0.5, 0, 0], 0.3), 0.3)
    cplt = R.plot(dims=(0, 1))
    assert isinstance(cplt, ct.ControlPlot)
    cplt.figure.savefig(tmp_path / "set.png")
    assert (tmp_path / "set.png").stat().st_size > 1000
