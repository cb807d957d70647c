"""The interpolated union over parameter intervals against exact unions of a linear system.

The system, a damped rotation ``x' = A(a, w) x`` with ``A = [[-a, w], [-w, -a]]``,
has exact Koopman eigenfunctions, and its forward set at t from a ball is the
ball carried by ``e^{At}``: the pre-image of x is ``e^{-At} x = e^{at} R(wt) x``
(R a rotation by wt).  The union over ``w ∈ [w1, w2]`` rotates the ball through an
arc, a band that no finite union of members covers.  Truth: for one interval,
the exact minimum over w of the distance of the pre-image to the ball's centre
(the rotation angle closest to the centre's within the interval's range);
for a box, the minimum over a dense grid (201 × 81 values).  The tolerance on
agreement, 99.9 % of states within ±5 % of the radius of the union's boundary,
is what the fit error of the members allows; the unions of the members alone
fail it by far.
"""

from __future__ import annotations

import warnings

import control as ct
import numpy as np
import pytest
from scipy.stats import ks_2samp
from test_sets import covered_spy
from truth import accurate_flow

import koopreach as kr

S0 = kr.Ball([1.0, 0.0], 0.2)
T = 1.0
W = kr.Interval(1.0, 2.0)
W_BOX, A_BOX = kr.Interval(1.0, 1.5), kr.Interval(0.4, 0.6)


def _rotation(t, x, u, p):
    return np.stack([-p["a"] * x[0] + p["w"] * x[1], -p["w"] * x[0] - p["a"] * x[1]])


def rotation() -> ct.NonlinearIOSystem:
    return ct.nlsys(_rotation, states=2, inputs=0, params={"a": 0.5, "w": 1.5},
                    name="damped_rotation")


def _preimage(X, a, w, sign=1):
    """``e^{-sign A t} x`` for rows of X (exact)."""
    c, s = np.cos(sign * w * T), np.sin(sign * w * T)
    return np.exp(sign * a * T) * np.stack([c * X[:, 0] - s * X[:, 1],
                                            s * X[:, 0] + c * X[:, 1]], axis=1)


def _truth_interval(X, a, sign=1):
    """Exact: min over w in W of |pre-image - c| <= r.  The pre-image has modulus
    e^{sign a T}|x| and angle arg(x) + sign w T, which sweeps an arc (1 rad) as w runs
    over W; the distance to c = (1, 0) is smallest at the arc's angle closest to 0."""
    rho = np.exp(sign * a * T) * np.linalg.norm(X, axis=1)
    phi = np.arctan2(X[:, 1], X[:, 0])
    ends = np.stack([phi + sign * W.lo * T, phi + sign * W.hi * T])
    lo, hi = ends.min(axis=0), ends.max(axis=0)
    holds_zero = 2 * np.pi * np.ceil(lo / (2 * np.pi)) <= hi

    def wrapped(v):
        return np.abs((v + np.pi) % (2 * np.pi) - np.pi)

    angle = np.where(holds_zero, 0.0, np.minimum(wrapped(lo), wrapped(hi)))
    dist = np.sqrt(rho**2 + 1.0 - 2.0 * rho * np.cos(angle))
    return dist <= S0.radius


def _truth_box(X):
    best = np.full(len(X), np.inf)
    for a in np.linspace(A_BOX.lo, A_BOX.hi, 81):
        for w in np.linspace(W_BOX.lo, W_BOX.hi, 201):
            best = np.minimum(best, np.linalg.norm(_preimage(X, a, w) - S0.center, axis=1))
    return best <= S0.radius


def _near_boundary(U, n=2000, seed=3):
    rng = np.random.default_rng(seed)
    B = U.sample_boundary(n, seed=seed)
    normal = U.gradient(B)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    return B + normal * (0.05 * S0.radius * rng.uniform(-1, 1, (n, 1)))


@pytest.fixture(scope="module")
def reach():
    return kr.KoopmanReach(rotation())


def test_truth_helpers_agree():
    """The two truths (exact arc, dense grid) agree where the box has one value of a."""
    X = np.random.default_rng(0).uniform(-1.2, 1.2, (4000, 2))
    best = np.full(len(X), np.inf)
    for w in np.linspace(W.lo, W.hi, 4001):
        best = np.minimum(best, np.linalg.norm(_preimage(X, 0.5, w) - S0.center, axis=1))
    dense = best <= S0.radius
    exact = _truth_interval(X, 0.5)
    assert 0.01 < exact.mean() < 0.5 and np.mean(dense == exact) >= 0.9995


def test_union_over_one_interval_matches_the_exact_union(reach):
    U = reach.forward(S0, T, params={"w": W})
    assert isinstance(U, kr.ParametricUnion) and U.diagnostics["converged"]
    X = _near_boundary(U)
    truth = _truth_interval(X, 0.5)
    assert 0.2 < truth.mean() < 0.8
    pred = U.contains(X)
    assert np.mean(pred == truth) >= 0.999
    alone = kr.UnionSet(U.members).contains(X)
    assert np.mean(alone == truth) < 0.97 and not np.any(alone & ~truth & ~pred)


def test_a_union_query_shows_its_progress_unless_asked_not_to(reach, capsys):
    """``progress=False`` (forward, backward, fit) draws no bar; the default draws one."""
    U = reach.forward(S0, T, params={"w": W}, progress=False)
    reach.fit(S0, T, "backward", params={"w": W}, progress=False)
    assert capsys.readouterr().err == ""
    again = reach.forward(S0, T, params={"w": W})
    assert "union over w" in capsys.readouterr().err
    X = _near_boundary(U)
    assert np.array_equal(U.contains(X), again.contains(X))


def test_union_backward(reach):
    U = reach.backward(S0, T, params={"w": W})
    X = _near_boundary(U)
    truth = _truth_interval(X, 0.5, sign=-1)
    assert 0.2 < truth.mean() < 0.8
    assert np.mean(U.contains(X) == truth) >= 0.999


def test_union_over_a_box(reach):
    U = reach.forward(S0, T, params={"w": W_BOX, "a": A_BOX})
    assert U.names == ("w", "a") and len(U.grid) == 2 and U.diagnostics["converged"]
    assert len(U.members) == int(np.prod(U.grid))
    X = _near_boundary(U, n=1000)
    truth = _truth_box(X)
    assert 0.2 < truth.mean() < 0.8
    assert np.mean(U.contains(X) == truth) >= 0.998


def test_support_between_members(reach):
    """The support in a direction is reached between the nodes: the interpolated
    union finds it (exactly: the largest cᵀx over the rotated balls), the members
    alone fall short."""
    U = reach.forward(S0, T, params={"w": W})
    c = np.array([0.3, -1.0])
    ws = np.linspace(W.lo, W.hi, 20001)
    centres = np.exp(-0.5 * T) * np.stack([np.cos(ws * T), -np.sin(ws * T)], axis=1)  # e^{At} c
    exact = np.max(centres @ c) + np.exp(-0.5 * T) * S0.radius * np.linalg.norm(c)
    value, state, params = U.support_witness(c)
    assert value == pytest.approx(exact, abs=2e-3 * np.linalg.norm(c))
    assert set(params) == {"w"} and W.lo <= params["w"] <= W.hi
    assert U.members[0].support(c) < value - 1e-3 and U.members[-1].support(c) < value - 1e-3


def test_shifted_set_and_degenerate_requests(reach):
    """A calibrated union's support searches between members too (it fell back to
    the members' before); zero boundary samples is an empty array."""
    U = reach.forward(S0, T, params={"w": W})
    c = np.array([0.3, -1.0])
    members = max(m.support(c) for m in U.members)
    shifted = kr.LevelShift(U, 0.0).support(c)
    assert shifted == pytest.approx(U.support(c), abs=1e-9) and shifted > members + 1e-4
    assert U.sample_boundary(0).shape == (0, 2)


def test_a_failed_pre_image_spoils_only_its_stencils(reach, monkeypatch):
    """Member 0 returning NaN pre-images (a failed flow map) must not reach rows whose
    stencils give it no weight: their levels stay as they were."""
    U = reach.forward(S0, T, params={"w": W})
    X = _near_boundary(U, n=400)
    before = U.level(X)
    _, _, idx, weights, _ = U._solve(X)
    # Minimizers in the upper half (of 9 nodes): their stencils hold nodes >= 3 only,
    # and no cubic stencil of the cells there holds node 0.
    far = np.all((idx >= 3) | (weights == 0), axis=1)
    bad = U.members[0]
    real = type(bad).pullback

    def nan_pullback(self, Y, jacobian=False, **kw):
        out = real(self, Y, jacobian, **kw)
        if self is bad:
            out = (np.full_like(out[0], np.nan), np.zeros_like(out[1]), *out[2:])
        return out

    monkeypatch.setattr(type(bad), "pullback", nan_pullback)
    after = U.level(X)
    assert far.sum() > 100
    np.testing.assert_allclose(after[far], before[far], rtol=0, atol=1e-12)


def test_untrusted_cells_answer_no_state_inside(reach, monkeypatch):
    """Review: where every stencil of a cell had a member's pre-image outside its fitted
    region, the interpolated (extrapolated) pre-image answered states far outside the
    union inside (Brusselator over b ∈ [1.4, 1.6]: 86 of 1500 states of its bounds).
    With every member's pre-images flagged untrusted, no state is inside."""
    U = reach.forward(S0, T, params={"w": W})
    X = U.sample(200, seed=1)
    assert U.contains(X).all()
    real = type(U.members[0]).pullback

    def untrusted(self, Y, jacobian=False, **kw):
        out = real(self, Y, jacobian, **kw)
        return (out[0], np.zeros_like(out[1]), *out[2:])

    monkeypatch.setattr(type(U.members[0]), "pullback", untrusted)
    assert np.all(U.level(X) == np.inf)


def test_a_state_a_trusted_member_holds_is_in_the_union(reach, monkeypatch):
    """Review: a pendulum union over k and c that did not converge answered 270 of 2860
    states outside, up to 0.81 radii deep in the base set; 269 of them were held by a
    member alone, but every stencil of that member's cells rested on another member's
    untrusted pre-image.  With every member but one untrusted, the union holds exactly
    what that member holds (all its cells are untrusted: the minimum over the
    parameters alone answers +inf everywhere)."""
    U = reach.forward(S0, T, params={"w": W})
    keep = U.members[4]
    X = np.vstack([keep.sample(150, seed=2), _near_boundary(U, n=300)])
    expected = keep.contains(X)
    real = type(keep).pullback

    def others_untrusted(self, Y, jacobian=False, **kw):
        out = real(self, Y, jacobian, **kw)
        return out if self is keep else (out[0], np.zeros_like(out[1]), *out[2:])

    monkeypatch.setattr(type(keep), "pullback", others_untrusted)
    assert 100 < expected.sum() < len(X)
    # The member's "outside" answers near the set stay uncertain (every cell is
    # untrusted) and are warned; its "inside" answers are not in doubt.
    with pytest.warns(kr.AccuracyWarning, match="rest on a pre-image outside") as caught:
        g = U.level(X)
    assert f"{np.sum(~expected & (g <= kr.config.defaults['query.trust_level']))} of" in str(
        caught[0].message)
    np.testing.assert_array_equal(g <= 0, expected)
    np.testing.assert_allclose(g[expected], keep.level(X[expected]), rtol=0, atol=1e-12)
    G = U.gradient(X[expected])
    np.testing.assert_allclose(G, keep.gradient(X[expected]), rtol=0, atol=1e-9)


def _duffing(t, x, u, p):
    return np.array([x[1], -p["k"] * x[0] - x[0] ** 3 - 0.3 * x[1]])


def test_folded_pre_images_do_not_interpolate_to_inside():
    """Review: on a Duffing oscillator's union over k at 3 s, members' pre-images of
    states far outside were wrong roots of Φ(y) = p (folds; not checked, being
    outside the ball), and interpolating two of them landed inside the ball: 27 of
    4000 states around the set, all more than 1.1 radii out for every k, answered
    inside with no warning.  Every chain of a union's pullback is now fold-checked.
    Truth: DOP853 at rtol 1e-10 for 11 values of k; the states checked are those
    whose pre-image misses the ball by 10 % of its radius for all of them (a union
    of pre-images between grid values moves by less than that)."""
    S = kr.Ball([1.0, 0.0], 0.3)
    k = kr.Interval(0.5, 0.6)
    U = kr.KoopmanReach(ct.nlsys(_duffing, states=2, inputs=0, params={"k": 1.0})).forward(
        S, 3.0, params={"k": k}, progress=False)
    X = np.array([-0.95, -0.37]) + np.array([1.27, 1.77]) * np.random.default_rng(1).random(
        (4000, 2))
    near = np.inf
    for value in np.linspace(k.lo, k.hi, 11):
        def f(Y, value=value):
            return _duffing(0.0, Y, None, {"k": value})
        X0 = accurate_flow(f, X, [-3.0])[0]
        near = np.minimum(near, np.linalg.norm(X0 - S.center, axis=1))
    far = near > 1.1 * S.radius
    assert 2000 < far.sum() < 4000
    with warnings.catch_warnings():
        warnings.simplefilter("error", kr.AccuracyWarning)
        assert not U.contains(X[far]).any()


def test_parameters_at_names_the_shape_it_needs(reach):
    """Review: states passed instead of unit points gave "zip() argument 2 is longer"."""
    U = reach.forward(S0, T, params={"w": W})
    assert U.parameters_at([[0.5]]) == [{"w": 1.5}]
    with pytest.raises(ValueError, match=r"U must have shape \(N, 1\)"):
        U.parameters_at([[1.0, 0.0]])


def test_level_and_gradient_of_unions_is_level_and_gradient(reach):
    """One evaluation of both, equal to the separate calls (parametric and member unions)."""
    U = reach.forward(S0, T, params={"w": W})
    X = _near_boundary(U, n=300)
    for S in (U, kr.UnionSet(U.members)):
        g, G = S.level_and_gradient(X)
        np.testing.assert_allclose(g, S.level(X), rtol=0, atol=1e-12)
        np.testing.assert_allclose(G, S.gradient(X), rtol=1e-12, atol=1e-12)
    B = U.sample_boundary(50, seed=4)  # the Newton projection, now on level_and_gradient
    assert len(B) == 50
    np.testing.assert_allclose(U.level(B), 0.0, atol=1e-12)  # its tolerance, levels of order 1


def _exact_band(n_proposals=400_000, seed=9):
    """States uniform on the exact union over W (rejection from a box holding it)."""
    X = np.random.default_rng(seed).uniform(-1.0, 1.0, (n_proposals, 2))
    return X[_truth_interval(X, 0.5)]


def _polar(X):
    return np.arctan2(X[:, 1], X[:, 0]), np.linalg.norm(X, axis=1)


def test_union_samples_are_uniform_on_the_exact_band(reach, monkeypatch):
    """`sample` proposes from balls around the union's images, not its bounds (made to:
    the band fills more than `COVER_BELOW_FILL` of them): its samples match states
    uniform on the exact band in angle and radius (two-sample Kolmogorov–Smirnov, p > 1e-3)."""
    U = reach.forward(S0, T, params={"w": W})
    found = covered_spy(monkeypatch)
    X = U.sample(2000, seed=2)
    assert found[0] is not None and U.contains(X).all()
    truth = _exact_band()
    assert len(truth) > 5000
    for got, want in zip(_polar(X), _polar(truth), strict=True):
        assert ks_2samp(got, want).pvalue > 1e-3


@pytest.mark.parametrize("share", [0.97, 1 / 3])
def test_union_samples_stay_uniform_when_the_candidates_miss_part_of_it(reach, monkeypatch,
                                                                          share):
    """Candidates from part of the parameter interval only: the union reaches past the
    balls around them, which `covered_rejection` sees in its accepted states.  It widens
    them (a net per try): with 97 % of the interval they come to cover the band; with a
    third, three widenings do not, and the samples come from the bounds.  Either way
    they stay uniform on the whole band."""
    import koopreach.sets.sampling as sampling

    U = reach.forward(S0, T, params={"w": W})
    real = type(U)._parameter_points
    monkeypatch.setattr(type(U), "_parameter_points",
                        lambda self, n, rng: real(self, n, rng) * share)
    found, nets, net = covered_spy(monkeypatch), [], sampling._net
    monkeypatch.setattr(sampling, "_net", lambda *a: nets.append(1) or net(*a))
    X = U.sample(2000, seed=2)
    if share > 0.5:
        assert found[0] is not None and len(nets) >= 2
    else:
        assert found[0] is None and len(nets) == sampling._COVER_TRIES
    truth = _exact_band()
    for got, want in zip(_polar(X), _polar(truth), strict=True):
        assert ks_2samp(got, want).pvalue > 1e-3


@pytest.mark.parametrize("params", [{"w": W}, {"w": W_BOX, "a": A_BOX}], ids=["interval", "box"])
def test_the_grid_search_interpolates_as_the_per_row_route(reach, params):
    """Two routes to the interpolated pre-images at one parameter point: the grid search's
    (`_at_point`: each row's member weights from a table per stencil, kept per point) and
    the per-row one (`_at`: Lagrange weights per row), with some pre-images failed (NaN
    rows, as a failed solve leaves them) and a plan of mixed stencils: the same values to
    1e-14, NaN on the same rows.  The table is cached, not pickled (review: pickles made
    before it existed must still answer)."""
    import itertools

    U = reach.forward(S0, T, params=params)
    X = np.vstack([U.sample(300, seed=1), _near_boundary(U, n=300)])
    P, ok = U.pullback(X)
    P[1, ::7] = np.nan  # failed pre-images of one member: its stencils are untrusted
    ok[1, ::7] = False
    plan = U._plan(ok)
    assert len(np.unique(plan[0])) > 1
    finite = np.all(np.isfinite(P), axis=2)
    P0 = np.where(finite[:, :, None], P, 0.0)
    for point in itertools.product(*U._search_grid()):
        point = np.array(point)
        fast = U._at_point(P0, finite, plan, point)
        slow = U._at(P, np.tile(point, (len(X), 1)), plan)[0]
        np.testing.assert_array_equal(np.isnan(fast), np.isnan(slow))
        np.testing.assert_allclose(fast, slow, rtol=0, atol=1e-14, equal_nan=True)
    import pickle

    state = pickle.loads(pickle.dumps(U)).__dict__
    assert U._point_weights and state["_point_weights"] == {}
    del state["_point_weights"]  # as in a pickle made before the cache
    old = type(U).__new__(type(U))
    old.__setstate__(state)
    np.testing.assert_array_equal(old.level(X), U.level(X))


@pytest.mark.parametrize("params", [{"w": W}, {"w": W_BOX, "a": A_BOX}], ids=["interval", "box"])
def test_membership_skips_the_search_only_where_it_cannot_change_the_answer(reach, params,
                                                                           monkeypatch):
    """Two routes to membership: `contains` (the local search skipped for states the grid
    search already finds inside) and ``level <= 0`` (every state near the set refined):
    the same answers on states near the union's boundary, while the first refines
    fewer (fails if the skip changes an answer here, or never happens).  On this union
    the grid search alone already decides these answers: a skip of states up to 0.25
    above the level 0 passes too, so the safety of the threshold 0 rests on the
    search only lowering levels."""
    U = reach.forward(S0, T, params=params)
    X = _near_boundary(U, n=600)
    searched, real = [], type(U)._local_search
    monkeypatch.setattr(type(U), "_local_search",
                        lambda self, P, *a: searched.append(P.shape[1]) or real(self, P, *a))
    inside = U.contains(X)
    by_contains, searched[:] = sum(searched), []
    np.testing.assert_array_equal(inside, U.level(X) <= 0.0)
    assert 0.2 < inside.mean() < 0.8 and by_contains < sum(searched)
