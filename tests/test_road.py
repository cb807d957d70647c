"""Road events: bump generators, the composed car, and envelopes over uncertain bumps.

Every envelope is checked against DOP853 simulations (rtol 1e-10) of events
on a dense grid of the events' coordinates (h, T = L/v), which include the
box's edges: the truth here, independent of the Koopman fit.
"""

from __future__ import annotations

import control as ct
import numpy as np
import pytest
from scipy.integrate import quad, solve_ivp

import koopreach as kr
from koopreach.koopman.flow import flow
from koopreach.systems.dynamics import vector_field
from koopreach.systems.quarter_car import DEFAULT_PARAMS, _updfcn

KMH = 1 / 3.6
#: The envelope test case: bumps up to 8 cm, 0.5-1 m long, at 30-60 km/h.
H, L, V = kr.Interval(0.0, 0.08), kr.Interval(0.5, 1.0), kr.Interval(30 * KMH, 60 * KMH)
TIMES = np.linspace(0.0, 0.8, 41)


@pytest.fixture(scope="module")
def road() -> kr.BumpRoad:
    return kr.BumpRoad()


@pytest.fixture(scope="module")
def events(road: kr.BumpRoad) -> kr.BumpEvents:
    return kr.BumpEvents(road, H, L, V)


def grid(events: kr.BumpEvents, nh: int = 5, nT: int = 161) -> np.ndarray:
    """Events (h, T) on a grid of the box, edges included."""
    (h0, h1), (T0, T1) = events.box
    hh, TT = np.meshgrid(np.linspace(h0, h1, nh), np.linspace(T0, T1, nT), indexing="ij")
    return np.column_stack([hh.ravel(), TT.ravel()])


# -- the generator ---------------------------------------------------------------
@pytest.mark.parametrize("h, length, v", [(0.08, 0.5, 60 * KMH), (0.03, 1.0, 30 * KMH),
                                          (0.05, 0.7, 12.0)])
def test_profile_has_the_height_and_duration(road, h, length, v):
    """Peak h (rel. 1e-7) and haversine-equivalent duration 2∫r/h = L/v (rel. 1e-9)."""
    t = np.linspace(0.0, 0.5, 200001)
    r = road.profile(t, h, length, v)
    assert r[0] == pytest.approx(0.0, abs=1e-15)
    assert r.min() >= -1e-12 * h
    assert r.max() == pytest.approx(h, rel=1e-7)
    area = quad(lambda s: road.profile(s, h, length, v), 0.0, np.inf, limit=200)[0]
    assert 2 * area / h == pytest.approx(length / v, rel=1e-9)
    k = int(np.argmax(r))  # single peak: rises, then falls
    assert np.all(np.diff(r[:k + 1]) >= 0) and np.all(np.diff(r[k:]) <= 0)


def test_generator_system_reproduces_the_profile(road):
    """The python-control generator's free response is the profile (rtol 1e-9)."""
    z0 = road.initial_state(0.06, 0.8, 40 * KMH)[0]
    t = np.linspace(0.0, 0.4, 401)
    resp = kr.road_car(road).syslist[1]
    sol = solve_ivp(lambda _t, z: resp.updfcn(_t, z, np.zeros(0), resp.params), (0, 0.4), z0,
                    t_eval=t, rtol=1e-12, atol=1e-15, method="DOP853")
    r = resp.outfcn(0.0, sol.y, np.zeros(0), resp.params)[0]
    np.testing.assert_allclose(r, road.profile(t, 0.06, 0.8, 40 * KMH), rtol=0, atol=1e-9 * 0.06)


def test_durations_band_and_linearity_in_height(road):
    lo, hi = road.durations
    assert 0.02 < lo < 0.03 and 0.12 < hi < 0.13
    c1 = road.initial_state(0.02, 0.6, 10.0)
    c2 = road.initial_state(0.06, 0.6, 10.0)
    np.testing.assert_allclose(c2, 3 * c1, rtol=1e-14)


@pytest.mark.parametrize("kwargs, match", [
    ({"h": -0.01, "L": 0.6, "v": 10.0}, r"^h \(bump height"),
    ({"h": 0.05, "L": 0.6, "v": 0.0}, r"^v \(speed"),
    ({"h": 0.05, "L": 0.0, "v": 10.0}, r"^L \(bump length"),
    ({"h": 0.05, "L": 3.0, "v": 10.0}, r"^L=3 m at v=10 m/s .* poles"),
    ({"h": 0.05, "L": 0.1, "v": 10.0}, r"^L=0.1 m at v=10 m/s"),
])
def test_bad_events_name_the_argument(road, kwargs, match):
    with pytest.raises(ValueError, match=match):
        road.initial_state(**kwargs)
    with pytest.raises(ValueError, match=match):
        kr.BumpEvents(road, **{k: kr.Interval(val, val + 0.01) if k == "h" and val >= 0 else val
                               for k, val in kwargs.items()})


def test_bad_event_sets(road):
    with pytest.raises(ValueError, match="h"):
        kr.BumpEvents(road, kr.Interval(-0.02, 0.05), 0.6, 10.0)
    with pytest.raises(ValueError, match="v"):
        kr.BumpEvents(road, 0.05, 0.6, kr.Interval(-1.0, 10.0))
    with pytest.raises(ValueError, match="L="):
        kr.BumpEvents(road, 0.05, kr.Interval(0.5, 2.0), 10.0)
    with pytest.raises(ValueError, match="h must be a number"):
        kr.BumpEvents(road, "high", 0.6, 10.0)
    with pytest.raises(TypeError, match="road"):
        kr.BumpEvents("road", 0.05, 0.6, 10.0)


def test_events_and_generator_must_share_the_poles(road, events):
    # Before: the envelope of another bump than the reported one (a review: a
    # peak road height of 0.052 m for h = 0.05 m, tyre load 1.02 -> 1.12).
    sys, t = kr.road_car(road), np.linspace(0.0, 0.2, 11)
    for call in (lambda: kr.monte_carlo_envelope(sys, events, t, n=10, params={"p1": -12.0}),
                 lambda: kr.reach_envelope(sys, events, t, params={"p1": -12.0})):
        with pytest.raises(ValueError, match=r"poles \(-12.0, -120.0, -600.0\) 1/s"):
            call()
    other = kr.road_car(kr.BumpRoad(poles=(-20.0, -120.0, -600.0)))
    with pytest.raises(ValueError, match="one kr.BumpRoad"):
        kr.monte_carlo_envelope(other, events, t, n=10)
    # A user's composition whose own params override the generator's poles
    # (python-control passes them to every subsystem).
    car, gen = kr.quarter_car(), road.system()
    user = ct.interconnect([car, gen], connections=[[f"{car.name}.r", f"{gen.name}.r"]],
                           outlist=[f"{car.name}.{y}" for y in car.output_labels],
                           outputs=list(car.output_labels), params={"p1": -12.0})
    with pytest.raises(ValueError, match=r"poles \(-12.0, -120.0, -600.0\) 1/s"):
        kr.monte_carlo_envelope(user, events, t, n=10)
    same = kr.monte_carlo_envelope(sys, events, t, n=10, params={"p1": -24.0, "C": 300.0})
    assert np.all(np.isfinite(same.upper))
    for name, bad in (("rtol", -1.0), ("atol", 0.0), ("rtol", "1e-8")):  # scipy only clamped
        with pytest.raises(ValueError, match=f"{name} must be a positive number"):
            kr.monte_carlo_envelope(sys, events, t, n=10, **{name: bad})


@pytest.mark.parametrize("poles", [(-1.0, -2.0), (-24.0, 120.0, -600.0), (-24.0, -30.0, -600.0),
                                   (-24.0, -120.0, np.inf)])
def test_bad_poles(poles):
    with pytest.raises(ValueError, match="poles"):
        kr.BumpRoad(poles)


# -- the composed system -----------------------------------------------------------
def test_road_car_is_the_quarter_car_driven_by_the_road(road):
    sys = kr.road_car(road, params={"C": 800.0})
    assert sys.nstates == 7 and sys.ninputs == 0
    F = vector_field(sys)
    rng = np.random.default_rng(3)
    X = rng.normal(scale=0.05, size=(7, 6))
    params = {**DEFAULT_PARAMS, "C": 800.0}
    r = X[4:].sum(axis=0)
    expected = np.vstack([_updfcn(0.0, X[:4], r[None], params), np.array(road.poles)[:, None]
                          * X[4:]])
    np.testing.assert_allclose(F(X), expected, rtol=1e-13, atol=1e-13)
    # hyperbolic equilibrium at the origin: the car's eigenvalues and the poles
    lam = np.sort_complex(np.linalg.eigvals(F.jacobian(np.zeros(7))))
    car = vector_field(kr.quarter_car({"C": 800.0}))
    want = np.sort_complex(np.r_[np.linalg.eigvals(car.jacobian(np.zeros(4))), road.poles])
    np.testing.assert_allclose(lam, want, rtol=1e-7)


def test_road_car_arguments(road):
    with pytest.raises(TypeError, match="road"):
        kr.road_car("bump")
    with pytest.raises(ValueError, match="params"):
        kr.road_car(road, kr.quarter_car(), params={"C": 1.0})
    active = kr.road_car(road, kr.quarter_car(active=True))
    assert active.input_labels == ["F"]


def test_outputs(road):
    sys = kr.road_car(road)
    travel, tyre, accel = kr.road_outputs(sys, {"C": 500.0})
    X = np.random.default_rng(0).normal(scale=0.2, size=(5, 7))  # large: cubic spring matters
    np.testing.assert_allclose(travel(X), X[:, 0] - X[:, 2], rtol=1e-15)
    p = {**DEFAULT_PARAMS, "C": 500.0}
    static = (p["Ms"] + p["Mus"]) * kr.systems.road.GRAVITY
    np.testing.assert_allclose(tyre(X), p["Kt"] * (X[:, 2] - X[:, 4:].sum(axis=1)) / static,
                               rtol=1e-13)
    d = X[:, 0] - X[:, 2]
    want = -(p["C"] * (X[:, 1] - X[:, 3]) + p["Ks1"] * d + p["Ks2"] * d**3) / p["Ms"]
    np.testing.assert_allclose(accel(X), want, rtol=1e-13)
    assert accel.c is None and travel.c is not None


# -- envelopes -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sys(road: kr.BumpRoad):
    return kr.road_car(road)


@pytest.fixture(scope="module")
def envelope(sys, events) -> kr.Envelope:
    return kr.reach_envelope(sys, events, TIMES)


@pytest.fixture(scope="module")
def truth(sys, events) -> kr.Envelope:
    return kr.monte_carlo_envelope(sys, events, TIMES, coords=grid(events), rtol=1e-10,
                                   atol=1e-14)


def test_monte_carlo_envelope_matches_a_direct_solve(sys, events):
    """One event through `monte_carlo_envelope` against solve_ivp of the car alone."""
    q = np.array([[0.05, 0.07]])
    env = kr.monte_carlo_envelope(sys, events, TIMES, coords=q, rtol=1e-10, atol=1e-14)
    c = events.road.coefficients(q[:, 0], q[:, 1])[0]

    def rhs(t, x):
        r = np.exp(np.array(events.road.poles) * t) @ c
        return _updfcn(t, x, np.array([r]), DEFAULT_PARAMS)

    sol = solve_ivp(rhs, (0, TIMES[-1]), np.zeros(4), t_eval=TIMES, rtol=1e-11, atol=1e-14,
                    method="DOP853")
    np.testing.assert_allclose(env.upper[:, 0], sol.y[0] - sol.y[2], rtol=0, atol=1e-9)
    np.testing.assert_allclose(env.upper, env.lower, rtol=0, atol=0)


def test_envelope_against_simulated_grid(envelope, truth):
    """Within 1e-4 of the grid truth, and never inside it by more than 1e-6.

    Both relative to each output's largest magnitude over time.  The grid
    (5 heights × 161 durations) is itself inside the exact envelope by up to
    3e-5, so the Koopman envelope may exceed it by that much.
    """
    cmp_ = envelope.compare(truth)
    assert np.all(cmp_["error"] <= 1e-4), cmp_
    assert np.all(cmp_["inside"] <= 1e-6), cmp_
    assert envelope.check_error <= 1e-4


def test_envelope_is_attained(sys, events, envelope):
    """The events found by the search, simulated by DOP853, give the envelope (1e-5 rel.)."""
    Q = np.concatenate([envelope.argmax.reshape(-1, 2), envelope.argmin.reshape(-1, 2)])
    X = flow(vector_field(sys), events.states(Q).T, TIMES, rtol=1e-10,
             atol=1e-14).transpose(2, 1, 0)  # (T, 2 T m, n)
    outs = kr.road_outputs(sys)
    T, m = envelope.upper.shape
    k = np.arange(T)
    scale = envelope.scale()
    for j, o in enumerate(outs):
        Y = np.stack([o(X[i]) for i in range(T)])  # (T, 2 T m)
        hi = Y[k, k * m + j]
        lo = Y[k, T * m + k * m + j]
        np.testing.assert_allclose(hi, envelope.upper[:, j], rtol=0, atol=1e-5 * scale[j])
        np.testing.assert_allclose(lo, envelope.lower[:, j], rtol=0, atol=1e-5 * scale[j])


def test_random_events_stay_inside(sys, events, envelope):
    """No random event leaves the envelope (by more than 1e-5 of the scale)."""
    mc = kr.monte_carlo_envelope(sys, events, TIMES, n=3000, seed=7)
    s = envelope.scale()
    assert np.all(mc.upper <= envelope.upper + 1e-5 * s)
    assert np.all(mc.lower >= envelope.lower - 1e-5 * s)


def test_fixed_height_and_speed(sys, road):
    """One uncertain coordinate (T through L only): against a 1-D grid of events."""
    ev = kr.BumpEvents(road, 0.05, kr.Interval(0.5, 1.0), 12.0)
    ts = TIMES[:21]
    env = kr.reach_envelope(sys, ev, ts)
    (h0, _), (T0, T1) = ev.box
    Q = np.column_stack([np.full(401, h0), np.linspace(T0, T1, 401)])
    truth = kr.monte_carlo_envelope(sys, ev, ts, coords=Q, rtol=1e-10, atol=1e-14)
    cmp_ = env.compare(truth)
    assert np.all(cmp_["error"] <= 1e-4) and np.all(cmp_["inside"] <= 1e-6), cmp_


def test_envelope_arguments(sys, events, road):
    with pytest.raises(ValueError, match="t must"):
        kr.reach_envelope(sys, events, [0.2, 0.1])
    with pytest.raises(ValueError, match="states"):
        kr.reach_envelope(kr.road_car(road, kr.quarter_car()), kr.BumpEvents(road, H, L, V, 5),
                          TIMES)
    with pytest.raises(ValueError, match="coords"):
        kr.monte_carlo_envelope(sys, events, TIMES, coords=[[0.2, 0.05]])
    with pytest.raises(ValueError, match="start at 0"):
        kr.monte_carlo_envelope(sys, events, TIMES[1:], n=10)


# -- the design question -------------------------------------------------------------
@pytest.mark.slow
def test_smallest_damping_keeping_tyre_contact(sys, events):
    """Smallest C with the tyre load below the static load for every bump, by simulation.

    The answer C* (bracket 5 %) holds on the grid of events at C*, and fails
    on it at the bracket's lower end C*/1.05.  (The notebook searches the
    wider bracket [2000, 4000] N·s/m on a finer time grid.)
    """
    ts = np.linspace(0.0, 0.4, 41)
    C, env = kr.smallest_design(sys, events, ts, "C", 3000.0, 3600.0, rtol=0.05)
    assert 3000.0 < C <= 3600.0
    assert env.upper.max() < 1.0

    def worst(c: float) -> float:
        outs = [o for o in kr.road_outputs(sys, {"C": c}) if o.name == "tyre_load"]
        mc = kr.monte_carlo_envelope(sys, events, ts, outputs=outs, params={"C": c},
                                     coords=grid(events, 3, 121), rtol=1e-10, atol=1e-14)
        return float(mc.upper.max())

    assert worst(C) < 1.0
    assert worst(C / 1.05) >= 1.0


# -- the half car's rear wheel (docs/road_events.md) ----------------------------------
@pytest.mark.parametrize("order", [8, 20])
def test_pade_delayed_road_misses_the_rear_bump(road, order):
    """A Padé delay of the road output is far from the exact delayed bump (as documented).

    2.7 m wheelbase at 60 km/h (τ = 0.162 s), 8 cm bump of 0.5 m (T = 0.03 s):
    the largest error over 1 s is above 40 % of the height at orders 8 and 20.
    """
    v, h, length = 60 * KMH, 0.08, 0.5
    tau = 2.7 / v
    t = np.linspace(0.0, 1.0, 4001)
    c = road.initial_state(h, length, v)[0]
    p = np.array(road.poles)
    exact = np.where(t >= tau, np.exp(np.outer(np.clip(t - tau, 0, None), p)) @ c, 0.0)
    pade = ct.tf2ss(ct.tf(*ct.pade(tau, order)))
    A, B, C, D = (np.asarray(M, dtype=float) for M in (pade.A, pade.B, pade.C, pade.D))
    assert np.all(np.linalg.eigvals(A).real < 0)  # stable: the composition stays hyperbolic

    def rhs(_t, y):
        return np.r_[p * y[:3], A @ y[3:] + B[:, 0] * y[:3].sum()]

    sol = solve_ivp(rhs, (0.0, 1.0), np.r_[c, np.zeros(A.shape[0])], t_eval=t,
                    method="DOP853", rtol=1e-10, atol=1e-14)
    delayed = (C @ sol.y[3:])[0] + D[0, 0] * sol.y[:3].sum(axis=0)
    assert np.abs(delayed - exact).max() / h > 0.4


# -- the half car: front and rear generator, the rear reset at τ = wheelbase / v -------
@pytest.fixture(scope="module")
def half() -> ct.InterconnectedSystem:
    return kr.road_car(kr.BumpRoad(), kr.half_car())


@pytest.fixture(scope="module")
def half_events(road) -> kr.BumpEvents:
    p = kr.half_car().params
    return kr.BumpEvents(road, H, L, V, car_states=8, wheelbase=p["a"] + p["b"])


def test_half_car_road_car_and_outputs(half):
    """Two generators behind the half car; the outputs are the axle quantities."""
    assert half.nstates == 14 and half.ninputs == 0
    assert list(half.output_labels[-2:]) == ["rf", "rr"]
    outs = {o.name: o for o in kr.road_outputs(half)}
    assert list(outs) == ["front_travel", "rear_travel", "front_tyre_load", "rear_tyre_load",
                          "body_acceleration", "pitch_acceleration"]
    p = kr.half_car().params
    X = np.random.default_rng(1).normal(scale=0.01, size=(5, 14))
    z, th, zf, zr = X[:, :4].T
    rf, rr = X[:, 8:11].sum(axis=1), X[:, 11:14].sum(axis=1)
    np.testing.assert_allclose(outs["front_travel"](X), z + p["a"] * th - zf, rtol=1e-13)
    np.testing.assert_allclose(outs["rear_travel"](X), z - p["b"] * th - zr, rtol=1e-13)
    static_r = (p["M"] * p["a"] / (p["a"] + p["b"]) + p["mr"]) * 9.80665
    np.testing.assert_allclose(outs["rear_tyre_load"](X), p["Ktr"] * (zr - rr) / static_r,
                               rtol=1e-12)
    want = np.stack([kr.half_car().updfcn(0, x[:8], np.array([a, b]), p)
                     for x, a, b in zip(X, rf, rr, strict=True)])
    np.testing.assert_allclose(outs["body_acceleration"](X), want[:, 4], rtol=1e-12)
    np.testing.assert_allclose(outs["pitch_acceleration"](X), want[:, 5], rtol=1e-12)


def test_delayed_trajectories_match_the_half_car_on_the_delayed_road(half, half_events):
    """`BumpEvents.trajectories` (batched, with the rear reset) against the half car
    alone driven by r(t) in front and r(t − τ) behind (solve_ivp, per event)."""
    Q = np.array([[0.08, 0.5, 60 * KMH], [0.03, 1.0, 30 * KMH], [0.05, 0.7, 12.0]])
    ts = np.linspace(0.0, 0.6, 31)
    X = half_events.trajectories(vector_field(half), Q, ts)
    car, road = kr.half_car(), half_events.road
    p = np.array(road.poles)
    for j, (h, length, v) in enumerate(Q):
        c = road.initial_state(h, length, v)[0]
        tau = half_events.wheelbase / v

        def rhs(t, x, c=c, tau=tau):
            r = np.array([np.exp(p * t) @ c, np.exp(p * (t - tau)) @ c if t >= tau else 0.0])
            return car.updfcn(t, x, r, car.params)

        # two pieces: the rear road has a kink at τ
        a = solve_ivp(rhs, (0, tau), np.zeros(8), t_eval=ts[ts < tau], method="DOP853",
                      rtol=1e-11, atol=1e-14, dense_output=True)
        b = solve_ivp(rhs, (tau, ts[-1]), a.sol(tau), t_eval=ts[ts >= tau], method="DOP853",
                      rtol=1e-11, atol=1e-14)
        want = np.hstack([a.y, b.y]).T
        np.testing.assert_allclose(X[:, j, :8], want, rtol=0, atol=1e-9)
        late = ts >= tau  # at t = τ the rear generator has been reset
        np.testing.assert_allclose(X[late, j, 11:14],
                                   np.exp(np.outer(ts[late] - tau, p)) * c, rtol=0, atol=1e-11)
        assert np.all(X[~late, j, 11:14] == 0)


def test_half_car_event_arguments(road, half_events):
    for bad in (0.0, -1.0, float("nan"), True):
        with pytest.raises(ValueError, match="wheelbase"):
            kr.BumpEvents(road, H, L, V, car_states=8, wheelbase=bad)
    assert half_events.coordinates == ("h", "L", "v") and half_events.ndim == 14
    # the fit set holds the events' initial states (rear generator at rest) and resets
    ev = kr.BumpEvents(road, kr.Interval(0.03, 0.08), L, V, car_states=8, wheelbase=2.6)
    Q = ev.sample(200, seed=2)
    assert ev.fit_set().contains(ev.states(Q)).all()
    assert ev.fit_set().contains(ev.reset(ev.states(Q), Q)).all()
    np.testing.assert_allclose(half_events.box, [[H.lo, H.hi], [L.lo, L.hi], [V.lo, V.hi]])
    with pytest.raises(ValueError, match=r"coords must be events \('h', 'L', 'v'\)"):
        half_events.check_coordinates([[0.05, 0.07]])
    half, quarter = kr.road_car(road, kr.half_car()), kr.road_car(road)
    with pytest.raises(ValueError, match="n_grid"):
        kr.reach_envelope(half, half_events, [0.1], n_grid=(3, 9))
    # events that do not match the system, even where the state counts agree
    for sys, ev, match in (
            (half, kr.BumpEvents(road, H, L, V, car_states=8), "states"),
            (half, kr.BumpEvents(road, H, L, V, car_states=11), "car_states"),
            (half, kr.BumpEvents(road, H, L, V, car_states=8, wheelbase=100.0), "wheelbase"),
            (quarter, kr.BumpEvents(road, H, L, V, car_states=1, wheelbase=2.6), "car_states")):
        with pytest.raises(ValueError, match=match):
            kr.monte_carlo_envelope(sys, ev, [0.0, 0.1], n=5)
    with pytest.raises(ValueError, match="wheelbase"):
        kr.BumpEvents(road, H, L, V).reset(np.zeros((1, 7)), [[0.05, 0.07]])
    # at t = τ exactly the rear generator has been reset
    v = half_events.wheelbase / 0.25
    X = half_events.trajectories(vector_field(half), [[0.08, 0.6, v]], [0.0, 0.1, 0.25, 0.3])
    np.testing.assert_array_equal(X[2, 0, 11:14], half_events.coefficients([[0.08, 0.6, v]])[0])
    assert np.all(X[:2, 0, 11:14] == 0)
    with pytest.raises(ValueError, match="t must"):
        half_events.trajectories(vector_field(half), [[0.08, 0.6, v]], [0.2, 0.1])


@pytest.mark.slow
def test_half_car_envelope_against_simulated_grid(half, half_events):
    """The half car's envelopes, from both sides, against independent simulations.

    From below: DOP853 of a 4 × 11 × 121 grid of events (h, L, v), edges
    included and none of them a point of the search's start grid (3 × 5 × 193)
    but its corners; the envelope is never inside it by more than 1e-3 of each
    output's scale (the issue asks 0.5 %; 1e-7 is measured here, 7e-5 on the
    benchmark's 31 times, at the rear impact, whose timing makes the response
    sharp in v).  From above: the events the
    search returns, simulated by DOP853, attain the envelope (1e-5 of the
    scale), so it is not above the exact one; against the grid it is within
    1 % (the grid misses the narrow extremes after the rear impact).  The
    forward check of the flow map through the rear reset is asserted at 1e-6
    (1e-7 measured), and 2000 random events stay inside (1e-5 of the scale)."""
    ts = np.linspace(0.0, 0.6, 16)
    env = kr.reach_envelope(half, half_events, ts)
    assert env.check_error <= 1e-6
    (h0, h1), (L0, L1), (v0, v1) = half_events.box
    G = np.array(np.meshgrid(np.linspace(h0, h1, 4), np.linspace(L0, L1, 11),
                             np.linspace(v0, v1, 121), indexing="ij")).reshape(3, -1).T
    truth = kr.monte_carlo_envelope(half, half_events, ts, coords=G, rtol=1e-10, atol=1e-14)
    cmp_ = env.compare(truth)
    assert np.all(cmp_["inside"] <= 1e-3) and np.all(cmp_["error"] <= 1e-2), cmp_
    s = env.scale()
    T, m = env.upper.shape
    Q = np.concatenate([env.argmax.reshape(-1, 3), env.argmin.reshape(-1, 3)])
    X = half_events.trajectories(vector_field(half), Q, ts)  # (T, 2 T m, n)
    k = np.arange(T)
    for j, o in enumerate(kr.road_outputs(half)):
        Y = np.stack([o(X[i]) for i in range(T)])
        np.testing.assert_allclose(Y[k, k * m + j], env.upper[:, j], rtol=0, atol=1e-5 * s[j])
        np.testing.assert_allclose(Y[k, T * m + k * m + j], env.lower[:, j], rtol=0,
                                   atol=1e-5 * s[j])
    mc = kr.monte_carlo_envelope(half, half_events, ts, n=2000, seed=3)
    assert np.all(mc.upper <= env.upper + 1e-5 * s)
    assert np.all(mc.lower >= env.lower - 1e-5 * s)
