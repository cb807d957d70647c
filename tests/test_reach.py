"""KoopmanReach against exact answers (linear systems) and accurate flows."""

from __future__ import annotations

import dataclasses
import warnings

import control as ct
import numpy as np
import pytest
import qpsolvers
import scipy.linalg
from truth import accurate_flow, agreement, shell

import koopreach as kr
from koopreach.estimator.fitting import set_size
from koopreach.systems.dynamics import vector_field

PAPER_BALL = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)
TIMES = [0.1, 0.3, 0.5]


def _duffing(t, x, u, p):
    return np.array([x[1], -p["k"] * x[0] - p["k3"] * x[0] ** 3 - p["c"] * x[1]])


def _duffing_pointwise(t, x, u, p):
    # float() rejects batches: this model only works point by point.
    return [float(x[1]), -float(x[0]) - 2.0 * float(x[0]) ** 3 - 0.3 * float(x[1])]


def duffing(k3: float = 2.0) -> ct.NonlinearIOSystem:
    return ct.nlsys(_duffing, states=2, inputs=0, params={"k": 1.0, "k3": k3, "c": 0.3},
                    name="duffing")


def _skyhook(t, x, u, p):
    return -p["csky"] * u[0] - p["kp"] * u[1]


def closed_loop() -> ct.InterconnectedSystem:
    car = kr.quarter_car(active=True, name="car")
    ctrl = ct.nlsys(None, _skyhook, inputs=["v", "z"], outputs=["F"],
                    params={"csky": 1500.0, "kp": 2000.0}, name="ctrl")
    with pytest.warns(UserWarning, match="Unused output"):
        return ct.interconnect([car, ctrl], connections=[
            ["car.F", "ctrl.F"], ["ctrl.v", "car.chassis_vel"], ["ctrl.z", "car.chassis_pos"]],
            inplist=["car.r"], outlist=["car.chassis_pos"])


# -- linear systems: eigenfunctions and sets are exact -----------------------------------

A_LIN = np.array([[0.0, 1.0, 0.0], [-4.0, -0.4, 1.0], [0.0, 0.0, -1.5]])


@pytest.mark.parametrize("direction", ["forward", "backward"])
def test_linear_sets_are_exact_ellipsoids(direction):
    sys = ct.ss(A_LIN, np.zeros((3, 1)), np.eye(3), 0)
    S = kr.Ball([1.0, 0.5, -0.5], 0.4)
    reach = kr.KoopmanReach(sys)
    t = 0.7
    R = getattr(reach, direction)(S, t)
    # Closed form: forward {x : |e^{-At}x − c|² <= r²}, backward with e^{+At}.
    E = scipy.linalg.expm(-A_LIN * t if direction == "forward" else A_LIN * t)
    X = R.bounds()[0] + np.random.default_rng(0).random((2000, 3)) * (
        R.bounds()[1] - R.bounds()[0])
    exact = S.level(X @ E.T)
    np.testing.assert_allclose(R.level(X), exact, atol=1e-7)
    # The nonlinear part of every eigenfunction vanishes (tolerance 1e-8 of
    # the linear part).
    for C in reach.coef_:
        assert np.abs(C[1 + 3:]).max() <= 1e-8 * np.abs(C[1:4]).max()


def test_linear_modes_route_is_exact():
    sys = ct.ss(A_LIN, np.zeros((3, 1)), np.eye(3), 0)
    S = kr.Ball([1.0, 0.5, -0.5], 0.4)
    R = kr.KoopmanReach(sys, method="modes", order=2).forward(S, 0.5)
    E = scipy.linalg.expm(-A_LIN * 0.5)
    X = S.center + np.random.default_rng(1).normal(scale=0.5, size=(500, 3))
    np.testing.assert_allclose(R.level(X), S.level(X @ E.T), atol=1e-6)


def test_eigenvalues_are_the_linearizations():
    sys = kr.quarter_car()
    reach = kr.KoopmanReach(sys).fit(PAPER_BALL, 0.1)
    lin = np.linalg.eigvals(sys.linearize(np.zeros(4), 0).A)
    np.testing.assert_allclose(np.sort_complex(reach.eigenvalues_), np.sort_complex(lin),
                               rtol=1e-6)
    W = reach.left_eigenvectors_
    A = reach.linearization_.A
    np.testing.assert_allclose(W.T @ A, np.diag(reach.eigenvalues_) @ W.T, atol=1e-8)


# -- accuracy against accurate flows ------------------------------------------------------

@pytest.mark.parametrize("direction", ["forward", "backward"])
def test_paper_scenario_agreement(direction):
    """Table 2, ball (0.5, 0.5, 0, 0) r = 0.3: >= 99.5 % of a ±5 % shell."""
    sys = kr.quarter_car()
    reach = kr.KoopmanReach(sys)
    sets = getattr(reach, direction)(PAPER_BALL, TIMES)
    agree = agreement(sets, vector_field(sys), PAPER_BALL.center, 0.3, TIMES, direction)
    assert min(agree) >= 0.995, agree
    assert reach.boundary_error_ < reach.tol


@pytest.mark.parametrize("direction", ["forward", "backward"])
def test_duffing_agreement(direction):
    """Damped cubic oscillator: >= 99 % of a ±5 % shell at t = 1, 2, 4 s."""
    sys = duffing()
    S = kr.Ball([1.0, 0.5], 0.3)
    ts = [1.0, 2.0, 4.0]
    sets = getattr(kr.KoopmanReach(sys), direction)(S, ts)
    agree = agreement(sets, vector_field(sys), S.center, 0.3, ts, direction)
    assert min(agree) >= 0.99, agree


def _quadratic3(t, x, u, params):
    return np.stack([-x[0] + 0.5 * x[1] ** 2, -2.0 * x[1] + x[0] * x[2],
                     -3.0 * x[2] + 0.2 * x[0] ** 2])


def test_a_tighter_tol_buys_the_shell_agreement_it_promises():
    """A held-out 3-state system whose default fit sits between tol and the warning.

    docs/limitations.md: a boundary error ε misclassifies about ε/0.1 of a ±5 %
    shell; the default stops below tol = 2.5e-4 (about 0.25 %, no warning),
    ``tol=1e-4`` must reach 99.9 %.
    """
    sys = ct.nlsys(_quadratic3, None, states=3, inputs=0, name="quadratic3")
    S = kr.Ball([1.0, -1.0, 1.0], 0.6)
    default = kr.KoopmanReach(sys)
    loose = default.forward(S, 1.5)
    tight = kr.KoopmanReach(sys, tol=1e-4)
    R = tight.forward(S, 1.5)
    assert tight.boundary_error_ < 1e-4 <= default.boundary_error_ < default.tol
    X0, inside = shell(S.center, 0.6, 20000)
    Y = accurate_flow(vector_field(sys), X0, [1.5])[-1]
    agree = [float(np.mean(A.contains(Y) == inside)) for A in (loose, R)]
    # The default's error as its boundary error predicts (0.22 %), the tight one's within 0.1 %.
    assert agree[0] >= 1.0 - 2.0 * default.boundary_error_ / 0.1, agree
    assert agree[1] >= 0.999, agree


def test_closed_loop_agreement():
    """ct.interconnect of the active quarter car and a skyhook/position feedback."""
    sys = closed_loop()
    reach = kr.KoopmanReach(sys)
    sets = reach.forward(PAPER_BALL, TIMES)
    agree = agreement(sets, vector_field(sys), PAPER_BALL.center, 0.3, TIMES, "forward")
    assert min(agree) >= 0.99, agree


def test_pointwise_user_system_matches_broadcasting_twin():
    S = kr.Ball([1.0, 0.5], 0.3)
    pointwise = ct.nlsys(_duffing_pointwise, states=2, inputs=0)
    assert not vector_field(pointwise).broadcasts
    a = kr.KoopmanReach(pointwise).forward(S, 1.0)
    b = kr.KoopmanReach(duffing()).forward(S, 1.0)
    X, _ = shell(S.center, 0.3, 400)
    Y = b.pushforward(X)[0]
    np.testing.assert_allclose(a.level(Y), b.level(Y), atol=1e-4)


@pytest.mark.slow
def test_forward_then_backward_recovers_the_set():
    sys = kr.quarter_car()
    reach = kr.KoopmanReach(sys)
    F = reach.forward(PAPER_BALL, 0.3)
    B = reach.backward(F, 0.3)
    X, inside = shell(PAPER_BALL.center, 0.3, 4000)
    assert np.mean(B.contains(X) == inside) >= 0.99


def test_pushforward_is_inverse_of_pullback():
    R = kr.KoopmanReach(kr.quarter_car()).forward(PAPER_BALL, 0.5)
    X0 = PAPER_BALL.sample_boundary(300, seed=3)
    X, ok = R.pushforward(X0)
    assert ok.all()
    np.testing.assert_allclose(R.pullback(X)[0], X0, atol=1e-7)
    np.testing.assert_allclose(R.level(X), 0.0, atol=1e-6)


def test_gradient_matches_finite_differences():
    R = kr.KoopmanReach(kr.quarter_car()).backward(PAPER_BALL, 0.3)
    X = R.pushforward(PAPER_BALL.sample(20, seed=4))[0]
    G = R.gradient(X)
    for j in range(4):
        h = 1e-6 * max(1.0, float(np.abs(X[:, j]).max()))
        step = np.zeros(4)
        step[j] = h
        fd = (R.level(X + step) - R.level(X - step)) / (2 * h)
        np.testing.assert_allclose(G[:, j], fd, rtol=1e-4, atol=1e-6)


# -- the API ------------------------------------------------------------------------------

def test_issue_one_liner():
    X = np.array([[0.0, 0.0, 0.0, 0.0], [0.1, -1.0, 0.0, 0.0]])
    out = kr.KoopmanReach(kr.quarter_car()).forward(kr.Ball([0.5, 0.5, 0, 0], 0.3),
                                                     0.5).contains(X)
    assert out.dtype == bool and out.shape == (2,)


def test_time_array_gives_one_set_per_time_from_one_fit(fit_counter):
    reach = kr.KoopmanReach(kr.quarter_car())
    calls = fit_counter
    sets = reach.forward(PAPER_BALL, TIMES)
    assert [S.t for S in sets] == TIMES and len(calls) == 1
    reach.forward(PAPER_BALL, 0.2)  # inside the fitted horizon: cached
    reach.forward(kr.Ball([0.5, 0.5, 0, 0], 0.3), 0.4)  # an equal set: cached
    assert len(calls) == 1
    reach.backward(PAPER_BALL, 0.2)
    assert len(calls) == 2


def test_accuracy_warning_when_the_fit_cannot_be_trusted():
    # A degree-2 basis on one segment cannot represent the strongly cubic
    # suspension's eigenfunctions: the set must come with a warning.
    sys = kr.quarter_car(params={"Ks2": 20000.0})
    reach = kr.KoopmanReach(sys, degree=2, max_segments=1)
    with pytest.warns(kr.AccuracyWarning, match="boundary error"):
        reach.forward(PAPER_BALL, 0.5)


def test_every_set_of_an_untrusted_fit_warns_and_says_so(tmp_path):
    """An untrusted fit warns for each set made from it, reused or loaded, and the set says so.

    Before: a later query served by the cached fit (t within its horizon)
    returned its set with no warning, and a loaded set was silent.
    """
    import json

    reach = kr.KoopmanReach(kr.quarter_car(params={"Ks2": 20000.0}), degree=2, max_segments=1)
    with pytest.warns(kr.AccuracyWarning, match="boundary error"):
        R = reach.forward(PAPER_BALL, 0.5)
    assert R.untrusted is not None and "cannot be trusted" in R.untrusted
    with pytest.warns(kr.AccuracyWarning, match="boundary error") as seen:
        again = reach.forward(PAPER_BALL, 0.25)  # the same fit, reused
    assert again.fit is R.fit and again.untrusted == R.untrusted
    assert [w.filename for w in seen] == [__file__]  # the user's line, not reach.py's
    path = tmp_path / "untrusted.npz"
    R.save(path)
    with pytest.warns(kr.AccuracyWarning, match="a loaded forward set .* cannot be trusted"):
        loaded = kr.load(path)
    assert loaded.untrusted == R.untrusted
    # A file written before sets recorded it loads as trusted, silently.
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(str(arrays["meta"]))
    del meta["set"]["untrusted"]
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "old.npz", **arrays)
    assert kr.load(tmp_path / "old.npz").untrusted is None
    assert kr.KoopmanReach(kr.quarter_car()).forward(PAPER_BALL, 0.5).untrusted is None


def test_paper_region_warns():
    # The paper's fixed data region [-1, 1]^4 misses the wheel velocities
    # (tens of m/s) that the tube reaches.
    reach = kr.KoopmanReach(kr.quarter_car(), region=kr.Box(-np.ones(4), np.ones(4)))
    with pytest.warns(kr.AccuracyWarning):
        reach.forward(PAPER_BALL, 0.5)


def test_query_far_outside_is_outside():
    R = kr.KoopmanReach(kr.quarter_car()).forward(PAPER_BALL, 0.5)
    assert not R.contains(np.array([[5.0, 5.0, 1.0, 1.0]]))[0]


def test_non_origin_equilibrium_found():
    # Shifted Duffing: equilibrium at x = (1, 0) from a constant input.
    def f(t, x, u, p):
        z = x[0] - 1.0
        return np.array([x[1], -z - 2.0 * z ** 3 - 0.3 * x[1] + u[0]])
    sys = ct.nlsys(f, states=2, inputs=1)
    reach = kr.KoopmanReach(sys).fit(kr.Ball([1.5, 0.0], 0.2), 1.0)
    np.testing.assert_allclose(reach.xeq_, [1.0, 0.0], atol=1e-8)


def _double_well(t, x, u, p):
    return np.array([x[1], x[0] - x[0] ** 3 - 0.5 * x[1]])


def test_a_set_in_one_well_gets_that_well_not_the_saddle_between():
    """Double-well oscillator: wells at x = ±1, a saddle at the origin.

    Before: the origin (an equilibrium) was taken, and a ball in the right
    well's basin got 85 % shell agreement at 1.5 s with an AccuracyWarning
    (52 % for a ball centred on the well, 98.3 % in the other well).  Now
    the stable equilibrium the set's centre settles at is taken, per set
    (the same estimator serves both wells), and the sets agree with DOP853
    (tests/truth.py) on at least 99.9 % of a ±5 % shell, without a warning.
    A ball around the saddle keeps it (99.90 % of 2·10⁴ shell states before
    and after).
    """
    sys = ct.nlsys(_double_well, states=2, inputs=0, name="double_well")
    reach = kr.KoopmanReach(sys)
    for center, well in (([1.2, 0.2], 1.0), ([-1.3, -0.1], -1.0), ([1.0, 0.0], 1.0),
                         ([0.1, 0.0], 0.0)):
        R = reach.forward(kr.Ball(center, 0.2), 1.5)
        np.testing.assert_allclose(reach.xeq_, [well, 0.0], atol=1e-9)
        # python-control's linearize differences with a 1e-6 step: 3e-6 off.
        np.testing.assert_allclose(reach.linearization_.A,
                                   [[0, 1], [1 - 3 * well ** 2, -0.5]], atol=1e-5)
        assert agreement([R], vector_field(sys), np.array(center), 0.2, [1.5], "forward",
                         n=4000)[0] >= 0.999


def _source_and_node(t, x, u, p):
    return np.array([x[0] * (1 - x[0] ** 2), x[1] * (1 - x[1] ** 2)])


def test_a_backward_set_keeps_the_source_its_tube_runs_into():
    """A source at the origin, a stable node at (1, 1): backward sets near the source.

    The backward tube runs under −f, for which the source is stable: it is
    kept, whichever node the set's centre settles at forward in time (a
    first version of the rule took (1, 1) and agreed on 50-59 %).
    """
    sys = ct.nlsys(_source_and_node, states=2, inputs=0)
    for center in ([0.1, 0.1], [0.3, 0.3]):
        reach = kr.KoopmanReach(sys)
        R = reach.backward(kr.Ball(center, 0.2), 1.0)
        np.testing.assert_array_equal(reach.xeq_, [0.0, 0.0])
        assert agreement([R], vector_field(sys), np.array(center), 0.2, [1.0], "backward",
                         n=4000)[0] >= 0.999


def test_a_backward_set_around_a_well_keeps_the_well():
    """Double well, a backward set whose ball holds the right well.

    The saddle at the origin is not stable for −f, and the well is a source
    for −f, so no settling point exists: the equilibrium within the set's
    bounds is found by Newton's method from its centre (a first version of
    the rule kept the saddle: 92.5 % and an AccuracyWarning).
    """
    sys = ct.nlsys(_double_well, states=2, inputs=0, name="double_well")
    reach = kr.KoopmanReach(sys)
    R = reach.backward(kr.Ball([1.1, 0.1], 0.15), 0.3)
    np.testing.assert_allclose(reach.xeq_, [1.0, 0.0], atol=1e-12)
    assert agreement([R], vector_field(sys), np.array([1.1, 0.1]), 0.15, [0.3], "backward",
                     n=4000)[0] >= 0.999


def _logistic(t, x, u, p):
    return x * (1 - x)


def test_a_backward_set_around_a_stable_point_gets_that_point_not_the_source():
    """Logistic x' = x(1 − x): a source at 0, a stable point at 1, a backward set around 1.

    The source is kept for backward sets whose tube runs into it, but this
    set holds the stable point, whose repelling basin (under −f) its tube
    never leaves: the equilibrium within its bounds is its own.  Before: the
    source, 77.7 % of 3001 states in [0, 3] and an AccuracyWarning; now
    agreement with DOP853 on at least 99.9 % of a ±5 % shell, no warning
    (the suite turns one into an error; checked here all the same).
    """
    sys = ct.nlsys(_logistic, states=1, inputs=0, name="logistic")
    reach = kr.KoopmanReach(sys)
    with warnings.catch_warnings():
        warnings.simplefilter("error", kr.AccuracyWarning)
        R = reach.backward(kr.Ball([1.0], 0.2), 1.0)
    np.testing.assert_allclose(reach.xeq_, [1.0], atol=1e-12)
    assert agreement([R], vector_field(sys), np.array([1.0]), 0.2, [1.0], "backward",
                     n=4000)[0] >= 0.999


def _saddle(t, x, u, p):
    return np.array([x[0] - x[0] ** 3 + 0.2 * x[1] ** 2, -x[1] + 0.5 * x[0] ** 2])


def _pendulum(t, x, u, p):
    return np.array([x[1], -9.81 * np.sin(x[0]) - 0.5 * x[1]])


@pytest.mark.parametrize("f, center, radius, t", [
    (_saddle, [0.0, 0.5], 0.2, 1.0),  # across a saddle's stable manifold
    (_pendulum, [2.5, 0.0], 0.4, 1.0),  # swinging from near the top
])
def test_contains_answers_as_level_where_chord_steps_diverge(f, center, radius, t):
    """``contains`` is ``level <= 0`` where the chord steps of the inverse guess diverge.

    Independent review (round 2, thirteenth session): on these sets the
    inverse guess is poor (held-out error 0.14–0.51) and its chord steps
    make it worse; `contains` started Newton's method from the last chord
    step, which converged to another root of Φ(y) = p, far outside, while
    `level` (from the guess) found the pre-image: 119 and 737 of 4000 shell
    states answered outside although inside, silently.  Now every answer is
    the level's, and at least 99.8 % agree with DOP853 (measured 99.92 % and
    99.83 %; the fits' boundary errors are within ``4·tol``, about 1 % of
    the shell).
    """
    sys = ct.nlsys(f, states=2, inputs=0)
    R = kr.KoopmanReach(sys).forward(kr.Ball(center, radius), t)
    X0, _ = shell(np.array(center), radius, 4000)
    X = accurate_flow(vector_field(sys), X0, [t])[0]
    np.testing.assert_array_equal(R.contains(X), R.level(X) <= 0)
    assert agreement([R], vector_field(sys), np.array(center), radius, [t], "forward",
                     n=4000)[0] >= 0.998


def test_newton_starts_from_the_guess_after_chord_steps_that_seemed_to_help():
    """Chord steps whose held-out errors shrink, but which diverge on some rows.

    The saddle set of the test above, its segments' chord errors set to
    shrink (half, then a quarter of the guess error), so the chord steps are
    taken: rows they leave undecided must still be polished from the
    inverse guess, not from where the steps took them.  Every answer is the
    level's (starting Newton's method from the last chord step, 116 of 4000
    were not).
    """
    sys = ct.nlsys(_saddle, states=2, inputs=0)
    R = kr.KoopmanReach(sys).forward(kr.Ball([0.0, 0.5], 0.2), 1.0)
    conj = R._fit.conjugacy
    segments = tuple(dataclasses.replace(s, chord_errors=(s.guess_error / 2, s.guess_error / 4))
                     for s in conj.segments)
    R._fit = dataclasses.replace(R._fit, conjugacy=dataclasses.replace(conj, segments=segments))
    X0, _ = shell(np.array([0.0, 0.5]), 0.2, 4000)
    X = accurate_flow(vector_field(sys), X0, [1.0])[0]
    np.testing.assert_array_equal(R.contains(X), R.level(X) <= 0)


class _Field:
    """A stand-in `VectorField` on one state: ``eps·(x − x³)``, failing below `floor`."""

    def __init__(self, eps: float, floor: float = -np.inf) -> None:
        self.eps, self.floor = eps, floor

    def __call__(self, x):
        if np.any(np.asarray(x) < self.floor):
            raise ValueError("math domain error")
        return self.eps * (x - x ** 3)

    def jacobian(self, x):
        return np.atleast_2d(self.eps * (1 - 3 * np.asarray(x, float) ** 2))


def test_the_settling_point_is_where_the_state_flows_on_every_time_scale():
    """A slow field (rates 1e-5 /s) settles at the well it flows to, and a failing field is None.

    Before: the rest test was absolute, so every state of the slow field was
    "at rest", and Newton's method from 0.55 jumped to the well at −1.  A
    field raising where it is evaluated made `_attractor` raise.
    """
    from koopreach.estimator.model import _attractor

    for eps in (1.0, 1e-5):
        np.testing.assert_allclose(_attractor(_Field(eps), np.array([0.55]), 1), [1.0])
        np.testing.assert_allclose(_attractor(_Field(eps), np.array([0.55]), -1), [0.0],
                                   atol=1e-12)  # the source, stable for −f
    assert _attractor(_Field(1.0, floor=1.0), np.array([0.55]), 1) is None


def _escape(t, x, u, p):
    return np.array([x[0] + x[0] ** 3, -x[1]])


def _three(t, x, u, p):
    return np.array([x[0] * (x[0] - 1) * (x[0] - 2), -x[1]])


def _badly_scaled(t, x, u, p):
    return np.array([-1e6 * x[0] + x[1], -1e-3 * x[1]])


def test_the_default_equilibrium_needs_a_stable_settling_point():
    """Where the centre settles nowhere or at an unstable equilibrium, none is taken from it.

    x₁' = x₁ + x₁³ escapes: the origin stands.  x₁' = x₁(x₁ − 1)(x₁ − 2) has
    an unstable origin, a stable point at 1 and an unstable one at 2: a set
    flowing to 1 gets 1; a centre at rest at 2 settles at no stable point,
    and a set around 2 gets 2, the equilibrium within its bounds.  A badly
    scaled stable system settles at its origin (within the simulation's
    tolerance, then polished by Newton's method).
    """
    from koopreach.estimator.model import _attractor, make_model

    def default(f, lo, hi):
        box = (np.array(lo, float), np.array(hi, float))
        return make_model(ct.nlsys(f, states=2, inputs=0), None, np.zeros(0), {}, box).xeq

    np.testing.assert_array_equal(default(_escape, [0.4, 0.4], [0.6, 0.6]), [0, 0])
    np.testing.assert_allclose(default(_three, [1.3, -0.1], [1.5, 0.1]), [1, 0], atol=1e-12)
    np.testing.assert_allclose(default(_three, [1.9, -0.1], [2.1, 0.1]), [2, 0], atol=1e-12)
    three = vector_field(ct.nlsys(_three, states=2, inputs=0))
    assert _attractor(three, np.array([2.0, 0.0]), 1) is None
    scaled = vector_field(ct.nlsys(_badly_scaled, states=2, inputs=0))
    np.testing.assert_allclose(_attractor(scaled, np.array([1.0, 1.0]), 1), [0.0, 0.0],
                               atol=1e-12)


def test_a_stable_origin_is_kept_for_backward_sets_without_a_search(monkeypatch):
    """The paper's backward sets: the stable origin stands, and no settling point is sought.

    (A first version searched under −f for every backward set of a stable
    origin: about 0.08 s per quarter-car fit, 1 s of the paper job.)
    """
    import koopreach.estimator.model as model

    def refuse(*args):
        raise AssertionError("searched for a settling point")

    monkeypatch.setattr(model, "_attractor", refuse)
    box = tuple(np.asarray(b, float) for b in PAPER_BALL.bounds())
    for sign in (1, -1):
        m = model.make_model(kr.quarter_car(), None, np.zeros(1), {}, box, sign)
        np.testing.assert_array_equal(m.xeq, np.zeros(4))


@pytest.mark.parametrize("A, match", [
    (np.array([[0.0, 1.0], [-1.0, 0.0]]), "not hyperbolic"),
    (np.array([[-1.0, 1.0], [0.0, -1.0]]), "not diagonalizable"),
])
def test_bad_linearizations(A, match):
    sys = ct.ss(A, np.zeros((2, 1)), np.eye(2), 0)
    with pytest.raises(ValueError, match=match):
        kr.KoopmanReach(sys).forward(kr.Ball([1.0, 0.0], 0.1), 1.0)


@pytest.mark.parametrize("ueq, match", [
    ([np.nan], r"ueq must be finite, got \[nan\]"),
    ("x", "ueq must be real numbers, got 'x'"),
    ([0.0, 1.0], r"ueq must have shape \(1,\)"),
])
def test_bad_ueq_is_named(ueq, match):
    """Review: ``ueq=[nan]`` said no equilibrium was found, ``ueq="x"`` a bare float error."""
    with pytest.raises(ValueError, match=match):
        kr.KoopmanReach(kr.quarter_car(), ueq=ueq).forward(PAPER_BALL, 0.1)


def test_not_an_equilibrium():
    with pytest.raises(ValueError, match="not an equilibrium"):
        kr.KoopmanReach(kr.quarter_car(), xeq=[0.1, 0, 0, 0]).forward(PAPER_BALL, 0.1)


@pytest.mark.parametrize("kwargs, exc, match", [
    ({"method": "grid"}, ValueError, "method"),
    ({"solver": "nosuchsolver"}, ValueError, "solver"),
    ({"degree": 1}, ValueError, "degree"),
    ({"tol": -1.0}, ValueError, "tol"),
    ({"max_segments": 0}, ValueError, "max_segments"),
    ({"region": "box"}, TypeError, "region"),
    ({"bogus": 1}, TypeError, "bogus"),
])
def test_bad_constructor_arguments(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        kr.KoopmanReach(kr.quarter_car(), **kwargs)


def test_bad_query_arguments():
    reach = kr.KoopmanReach(kr.quarter_car())
    with pytest.raises(ValueError, match="t must be"):
        reach.forward(PAPER_BALL, -0.1)
    with pytest.raises(ValueError, match="dimension"):
        reach.forward(kr.Ball([0.0, 0.0], 0.1), 0.1)
    with pytest.raises(TypeError, match="koopreach.Set"):
        reach.forward([0.5, 0.5, 0, 0], 0.1)
    with pytest.raises(ValueError, match="unknown parameter 'Kx'"):
        reach.forward(PAPER_BALL, 0.1, params={"Kx": 1.0})
    with pytest.raises(TypeError):
        kr.KoopmanReach("not a system")


# qpsolvers hands unconstrained QPs of some backends to SciPy and says so.
@pytest.mark.filterwarnings("ignore:QP is unconstrained")
@pytest.mark.parametrize("solver", qpsolvers.available_solvers)
def test_every_installed_qp_backend_gives_the_same_fit(solver):
    S = kr.Ball([1.0, 0.5], 0.3)
    ref = kr.KoopmanReach(duffing()).fit(S, 1.0)
    other = kr.KoopmanReach(duffing(), solver=solver).fit(S, 1.0)
    for a, b in zip(ref.coef_, other.coef_, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9 * np.abs(a).max())


def test_empty_batch():
    R = kr.KoopmanReach(kr.quarter_car()).forward(PAPER_BALL, 0.5)
    assert R.level(np.zeros((0, 4))).shape == (0,)
    assert R.gradient(np.zeros((0, 4))).shape == (0, 4)



def test_a_higher_degree_gets_the_data_its_basis_asks_for(monkeypatch):
    """The tube grows with the degree ladder: each degree fits on ``2·M`` trajectories.

    The data trajectories are sized for the first degree (``fit.trajectories``:
    max(300, 2·126) = 300 for the quarter car at degree 5); a tol no fit
    meets climbs to degree 7 (330 terms), whose segments, bisected, must see
    660.  Before, a fit sized for the largest degree held 660 from the start,
    and sizing for the first alone left degree 7 with 300.
    """
    import koopreach.estimator.fitting as fitting

    seen: list[tuple[int, int]] = []
    rows: list[tuple[int, int]] = []
    original, segment_fit = fitting._fit_segment, fitting.Segment.fit

    def counting(tube, a, b, degree, options, rng):
        seen.append((degree, tube.data.shape[1]))
        return original(tube, a, b, degree, options, rng)

    def recording(start, stop, ef, X, **kwargs):
        rows.append((ef.basis.degree, X.shape[0]))
        return segment_fit(start, stop, ef, X, **kwargs)

    monkeypatch.setattr(fitting, "_fit_segment", counting)
    monkeypatch.setattr(fitting.Segment, "fit", recording)
    reach = kr.KoopmanReach(kr.quarter_car(), tol=1e-12, max_segments=2)
    with pytest.warns(kr.AccuracyWarning):
        reach.forward(kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3), 0.5)
    assert seen[0] == (5, 300)
    assert {d for d, _ in seen} == {5, 7} and len(seen) >= 3
    assert all(count == 660 for d, count in seen if d == 7)
    # ``fit.points_per_term`` (25, 12, 8000): 25 per term up to 8000 states.
    assert {r for d, r in rows if d == 5} == {25 * 126}
    assert {r for d, r in rows if d == 7} == {8000}


def test_data_states_per_term(monkeypatch):
    """``fit.points_per_term``: 25 per term up to 8000 states, never fewer than 12 per
    term (the 16-state chain's 969 terms: 11 628); the former single number still works."""
    from koopreach.estimator.fitting import _n_points

    assert [_n_points(m) for m in (126, 330, 495, 969)] == [3150, 8000, 8000, 11628]
    monkeypatch.setitem(kr.config.defaults, "fit.points_per_term", 25)
    assert _n_points(969) == 25 * 969


def _brusselator(t: float, x: np.ndarray, u: np.ndarray, params: dict) -> np.ndarray:
    """Brusselator a = 1, b = 1.5: a stable focus at (1, 1.5)."""
    x1, x2 = x[0], x[1]
    return np.array([1.0 - 2.5 * x1 + x1 * x1 * x2, 1.5 * x1 - x1 * x1 * x2])


@pytest.mark.parametrize("direction", ["forward", "backward"])
def test_a_thin_rotated_ellipsoid_is_measured_across_its_thin_side(direction):
    """Review finding: semi-axes 0.4 and 0.02 rotated by 0.6 rad, t = 1 s.

    The boundary error was relative to half the smallest side of the bounds
    (0.23, not 0.02): the fit stopped at 2.5e-4 "of the size" and 114 of
    6000 states of the ±5 % radial shell (1.9 %) were wrong, with no
    warning (backward 0.67 %).  Held to 99.9 % of the shell against DOP853
    (rtol 1e-10), or to a warning.
    """
    sys = ct.nlsys(_brusselator, None, states=2, inputs=0, name="brusselator")
    c, th = np.array([1.3, 1.5]), 0.6
    Q = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    E = kr.Ellipsoid(c, Q @ np.diag([1 / 0.4**2, 1 / 0.02**2]) @ Q.T)
    assert set_size(E) == pytest.approx(0.02, rel=1e-12)
    rng = np.random.default_rng(5)
    s = rng.uniform(0.95, 1.05, 6000)
    X0 = c + s[:, None] * (E.sample_boundary(6000, seed=7) - c)
    sign = 1.0 if direction == "forward" else -1.0
    Y = accurate_flow(lambda X: _brusselator(0.0, X, None, {}), X0, [0.0, sign * 1.0])[-1]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        R = getattr(kr.KoopmanReach(sys), direction)(E, 1.0)
        agree = np.mean(R.contains(Y) == (s <= 1.0))
    warned = any(issubclass(w.category, kr.AccuracyWarning) for w in caught)
    assert warned or agree >= 0.999, agree


@pytest.mark.parametrize("direction", ["forward", "backward"])
def test_a_resonant_linearization_fits(direction):
    """Review finding: x₁' = −x₁, x₂' = −2x₂ + x₁² (λ₂ = 2λ₁) crashed in the Cholesky solve.

    The member x₁² solves the PDE's linear part exactly, so its column of
    K = G − λU is null and rounding made its Gram diagonal negative: a NaN
    column scale.  The eigenfunction (``x₂ + x₁² log x₁``) is smooth on the
    data, which stay away from x₁ = 0.  Measured 99.96 % (forward) and
    99.98 % (backward) of 5000 shell states; held to 99.9 % against DOP853
    (rtol 1e-10), or to a warning.
    """
    def f(X: np.ndarray) -> np.ndarray:
        return np.array([-X[0], -2.0 * X[1] + X[0] ** 2])

    sys = ct.nlsys(lambda t, x, u, p: f(x), None, states=2, inputs=0, name="resonant")
    c = np.array([1.0, 0.0])
    X0, inside = shell(c, 0.5, 5000)
    sign = 1.0 if direction == "forward" else -1.0
    Y = accurate_flow(f, X0, [0.0, sign * 1.0])[-1]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        R = getattr(kr.KoopmanReach(sys), direction)(kr.Ball(c, 0.5), 1.0)
        agree = np.mean(R.contains(Y) == inside)
    warned = any(issubclass(w.category, kr.AccuracyWarning) for w in caught)
    assert warned or agree >= 0.999, agree
