"""Tests of koopreach.sets.projection: exact projections, reachable sets against the truth."""

from __future__ import annotations

import warnings

import control as ct
import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial import ConvexHull, cKDTree

import koopreach as kr
from koopreach import ProjectedSet
from koopreach.koopman.flow import flow
from koopreach.systems.dynamics import vector_field

CENTER = np.array([0.5, 0.5, 0.0, 0.0])
RADIUS = 0.3
T = 0.5  # s


def ellipse_level(E: kr.Ellipsoid, dims: tuple[int, ...], P: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form projected level and gradient of an ellipsoid at the rows of P.

    The projection of ``(x-c)ᵀM(x-c) <= 1`` is ``(p-c_d)ᵀ((M⁻¹)_dd)⁻¹(p-c_d) <= 1``.
    """
    d = list(dims)
    Q = np.linalg.inv(np.linalg.inv(E.matrix)[np.ix_(d, d)])
    D = P - E.center[d]
    return np.einsum("ni,ij,nj->n", D, Q, D) - 1.0, 2.0 * D @ Q


def random_ellipsoid(seed: int, n: int = 4) -> kr.Ellipsoid:
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    return kr.Ellipsoid(rng.standard_normal(n), A @ A.T + 0.3 * np.eye(n))


def around(S: ProjectedSet, n: int, seed: int = 0, widen: float = 0.2) -> np.ndarray:
    """Uniform points in the projection's box widened by `widen` on each side."""
    lo, hi = S.bounds()
    return np.random.default_rng(seed).uniform(lo - widen * (hi - lo), hi + widen * (hi - lo),
                                               (n, S.ndim))


# -- validation ---------------------------------------------------------------

@pytest.mark.parametrize("dims", [(), [], (0, 0), (4,), (-1, 0), (0.5,), ("a",), (True, 2),
                                  None, 3])
def test_invalid_dims(dims):
    with pytest.raises(ValueError, match="dims"):
        ProjectedSet(kr.Ball(CENTER, RADIUS), dims)


def test_invalid_arguments():
    with pytest.raises(TypeError, match="Set"):
        ProjectedSet(np.zeros(3), (0,))
    with pytest.raises(ValueError, match="n_anchors"):
        ProjectedSet(kr.Ball(CENTER, RADIUS), (0,), n_anchors=0)
    disc = kr.Ball(CENTER, RADIUS).projection((0, 1))
    with pytest.raises(ValueError, match="shape"):
        disc.level(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="2-D"):
        kr.Ball(CENTER, RADIUS).projection((0,)).contour()
    with pytest.raises(ValueError, match="resolution"):
        disc.contour(resolution=3)
    with pytest.raises(ValueError, match="resolution must be an integer >= 0, got 1.5"):
        disc.contour(resolution=1.5)  # before: "n must be ..."


def test_projection_method_and_attributes():
    B = kr.Ball(CENTER, RADIUS)
    P = B.projection(np.array([3, 1]))
    assert isinstance(P, ProjectedSet) and isinstance(P, kr.Set)
    assert P.set is B and P.dims == (3, 1) and P.hidden == (0, 2) and P.ndim == 2
    lo, hi = P.bounds()
    np.testing.assert_array_equal(lo, CENTER[[3, 1]] - RADIUS)
    np.testing.assert_array_equal(hi, CENTER[[3, 1]] + RADIUS)
    assert "dims=(3, 1)" in repr(P)


# -- exact projections --------------------------------------------------------

@pytest.mark.parametrize("dims", [(0, 1), (2, 3), (3, 0), (1,), (0, 1, 2)])
def test_ellipsoid_projection_is_exact(dims):
    E = random_ellipsoid(1)
    P = E.projection(dims)
    X = around(P, 2000)
    exact, grad = ellipse_level(E, dims, X)
    g = P.level(X)
    # The minimizer lies in the ellipsoid's box wherever the projected level
    # is below 1; farther out the box bound may raise the minimum (still > 0).
    near = exact < 1.0
    assert near.sum() > 300
    np.testing.assert_allclose(g[near], exact[near], atol=1e-9)
    assert np.all(g >= exact - 1e-9)
    np.testing.assert_array_equal(P.contains(X), exact <= 0)
    np.testing.assert_allclose(P.gradient(X[near]), grad[near], atol=1e-8)


def test_all_coordinates_is_a_permutation():
    E = random_ellipsoid(2, n=3)
    P = E.projection((2, 0, 1))
    X = E.sample(50, seed=1)
    np.testing.assert_allclose(P.level(X[:, [2, 0, 1]]), E.level(X), atol=1e-14)


def test_ball_contour_is_the_circle():
    lines = kr.Ball(CENTER, RADIUS).projection((1, 2)).contour(resolution=100)
    assert len(lines) == 1
    line = lines[0]
    np.testing.assert_array_equal(line[0], line[-1])  # closed
    r = np.linalg.norm(line - CENTER[[1, 2]], axis=1)
    # Linear interpolation along grid edges: O(h²/R), h about 2.4R/99.
    assert np.max(np.abs(r - RADIUS)) < 3e-4
    assert len(line) > 200


def test_ellipsoid_contour_matches_the_closed_form():
    E = random_ellipsoid(3)
    for dims in [(0, 2), (3, 1)]:
        lines = E.projection(dims).contour(resolution=120)
        assert len(lines) == 1
        q = ellipse_level(E, dims, lines[0])[0]
        assert np.max(np.abs(q)) < 1e-3


def test_sampling_lies_inside():
    P = random_ellipsoid(4).projection((0, 3))
    X = P.sample(200, seed=5)
    assert np.all(ellipse_level(P.set, (0, 3), X)[0] <= 1e-9)
    Xb = P.sample_boundary(50, seed=6)
    np.testing.assert_allclose(ellipse_level(P.set, (0, 3), Xb)[0], 0.0, atol=1e-9)


class _WarningBall(kr.Ball):
    """A ball that issues AccuracyWarning on every query with x[1] > 0.5."""

    def level(self, X):
        X = self._check_points(X)
        if np.any(X[:, 1] > 0.5):
            warnings.warn("untrusted", kr.AccuracyWarning, stacklevel=2)
        return super().level(X)


class _Slopeless(kr.Set):
    """The unit ball of R^8 whose gradient is NaN where x[2] > `edge` (a level, no slope)."""

    ndim = 8

    def __init__(self, edge: float = 0.3, anchors: np.ndarray | None = None) -> None:
        self.edge, self.anchors = edge, anchors

    def level(self, X):
        X = self._check_points(X)
        return np.sum(X * X, axis=1) - 1.0

    def gradient(self, X):
        X = self._check_points(X)
        return np.where(X[:, 2:3] > self.edge, np.nan, 2.0 * X)

    def bounds(self):
        return -np.ones(8), np.ones(8)

    def anchor_points(self, n, seed=0):
        return super().anchor_points(n, seed) if self.anchors is None else self.anchors


def test_a_gradient_without_value_stops_the_search_there():
    # Before: numpy's LinAlgError from the Newton step of a NaN Hessian model
    # (six hidden coordinates; a review's untrusted half-car set crashed so).
    P = ProjectedSet(_Slopeless(), [0, 1])
    (curve,) = P.contour(30)
    np.testing.assert_allclose(np.linalg.norm(curve, axis=1), 1.0, atol=2e-3)
    np.testing.assert_array_equal(P.contains([[0.0, 0.0], [0.9, 0.0], [1.1, 0.0]]),
                                  [True, True, False])


def test_a_hessian_model_without_value_takes_a_gradient_step():
    # Starts on the edge of the slopeless part: the gradient is known there,
    # its forward differences are not.  Before: stopped at the start (levels
    # -0.87 and -0.37 for the true minima -1 and -0.5), or numpy's LinAlgError.
    start = np.zeros((1, 8))
    start[0, 2:4] = 0.3, 0.2
    P = ProjectedSet(_Slopeless(anchors=start), [0, 1])
    np.testing.assert_allclose(P.level([[0.0, 0.0], [0.5, 0.5]]), [-1.0, -0.5], atol=1e-9)


def test_a_search_stopped_without_slope_warns_where_it_answers_outside():
    # Most starts lie where the gradient is NaN, and those points stop there:
    # points of the unit disc answered outside, which must not be silent.
    P = ProjectedSet(_Slopeless(edge=0.05), [0, 1])
    angle = np.linspace(0.0, 2.0 * np.pi, 200, endpoint=False)
    points = 0.97 * np.column_stack([np.cos(angle), np.sin(angle)])
    with pytest.warns(kr.AccuracyWarning, match="stopped where the set's gradient is not "
                                                "finite"):
        inside = P.contains(points)
    assert not inside.all()  # the search's limit this test is about


def test_warnings_of_trial_states_are_silenced_and_of_minimizers_raised():
    # Anchors and steps visit x[1] up to 1, but the minimizer has x[1] = 0.
    quiet = _WarningBall([0.0, 0.0, 0.0], 1.0).projection((0,))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_allclose(quiet.level([[0.5], [0.9]]), [0.25 - 1, 0.81 - 1],
                                   atol=1e-12)
    # Minimizer at x[1] = 0.8: the values returned rest on flagged states.
    loud = _WarningBall([0.0, 0.8, 0.0], 1.0).projection((0,))
    with pytest.warns(kr.AccuracyWarning):
        loud.level([[0.5]])


# -- reachable sets -----------------------------------------------------------

@pytest.fixture(scope="module")
def linear_system():
    # Two coupled damped oscillators (eigenvalues -0.20 ± 1.97i, -0.30 ± 3.00i).
    A = np.array([[0, 1, 0, 0], [-4, -0.4, 1, 0], [0, 0, 0, 1], [0.5, 0, -9, -0.6]], float)
    return A, ct.ss(A, np.zeros((4, 1)), np.eye(4), np.zeros((4, 1)))


@pytest.mark.parametrize("direction", ["forward", "backward"])
def test_linear_reachable_set_projects_to_the_exact_ellipse(linear_system, direction):
    A, sys = linear_system
    B = kr.Ball(CENTER, RADIUS)
    reach = kr.KoopmanReach(sys)
    R = getattr(reach, direction)(B, T)
    # x(t) = e^{At} x0: the forward set is {x : |e^{-At} x - c| <= r}, the
    # backward one {x : |e^{At} x - c| <= r}, ellipsoids with a closed form.
    F = expm(-A * T) if direction == "forward" else expm(A * T)
    E = kr.Ellipsoid(np.linalg.solve(F, CENTER), F.T @ F / RADIUS**2)
    for dims in [(0, 1), (2, 3)]:
        P = R.projection(dims)
        exact_lines = E.projection(dims).contour(resolution=40)[0]
        mid = E.center[list(dims)]
        # Points in a ±10 % radial shell around the exact ellipse.
        X = mid + (exact_lines - mid) * np.random.default_rng(0).uniform(
            0.9, 1.1, (exact_lines.shape[0], 1))
        exact, grad = ellipse_level(E, dims, X)
        np.testing.assert_allclose(P.level(X), exact, atol=1e-7)
        np.testing.assert_allclose(P.gradient(X), grad, rtol=1e-5, atol=1e-6)
    q = ellipse_level(E, (0, 1), R.projection((0, 1)).contour(resolution=60)[0])[0]
    assert np.max(np.abs(q)) < 3e-3


def _true_projected_level(field, P: np.ndarray, dims: tuple[int, int], Z: np.ndarray,
                          tau: float) -> np.ndarray:
    """``min_z |s_tau(p ⊕ z) - c|²/r² - 1`` for every row p, with accurate flows.

    The true reachable set is ``{x : g(s_tau(x)) <= 0}`` with ``tau = -t``
    (forward) or ``+t`` (backward) and g the ball's level.  The minimum over
    the hidden coordinates is found by batched Gauss-Newton on the residual
    ``(s_tau(x) - c)/r``, the Jacobian by forward differences of DOP853 flows
    (rtol 1e-10), from the hidden coordinates of the nearest simulated state
    of the set.  It is asserted to converge (gradient of the objective below
    1e-6, so the level is exact to about 1e-12).
    """
    hidden = [i for i in range(4) if i not in dims]
    N, h = P.shape[0], 1e-6
    for _ in range(12):
        X = np.empty((N, 4))
        X[:, list(dims)], X[:, hidden] = P, Z
        Xs = np.concatenate([X] + [X + h * np.eye(4)[j] for j in hidden])
        Y = flow(field, Xs.T, [0.0, tau])[:, :, -1].T.reshape(3, N, 4)
        r = (Y[0] - CENTER) / RADIUS
        J = np.stack([(Y[k + 1] - Y[0]) / (h * RADIUS) for k in range(2)], axis=-1)
        Jr = np.einsum("nki,nk->ni", J, r)
        Z = Z - np.linalg.solve(np.einsum("nki,nkj->nij", J, J), Jr[..., None])[..., 0]
    assert np.max(np.abs(Jr)) < 1e-6
    return np.sum(r * r, axis=1) - 1.0


@pytest.fixture(scope="module")
def quarter_car_sets():
    sys = kr.quarter_car()
    B = kr.Ball(CENTER, RADIUS)
    return vector_field(sys), {"forward": kr.KoopmanReach(sys).forward(B, T),
                               "backward": kr.KoopmanReach(sys).backward(B, T)}


@pytest.mark.parametrize("direction", ["forward", "backward"])
@pytest.mark.parametrize("dims", [(0, 1), (2, 3)])
def test_quarter_car_projection_agrees_with_the_truth(quarter_car_sets, direction, dims):
    """>= 98 % agreement (measured: 100 %) on 150 points near the true projected boundary.

    The points are the convex-hull vertices of 1000 accurately simulated
    states of the set, projected, scaled about their mean by U(0.95, 1.12):
    true levels in about ±0.2, both sides of the boundary.  Their true
    classification is the sign of the exact projected level.
    """
    field, sets = quarter_car_sets
    R = sets[direction]
    tau = T if direction == "forward" else -T
    cloud = flow(field, kr.Ball(CENTER, RADIUS).sample(1000, seed=2).T, [0.0, tau])[:, :, -1].T
    Q = cloud[:, list(dims)]
    rng = np.random.default_rng(1)
    hull = Q[ConvexHull(Q).vertices]
    mid = Q.mean(axis=0)
    P = mid + (hull[rng.integers(0, len(hull), 150)] - mid) * rng.uniform(0.95, 1.12, (150, 1))
    scale = np.ptp(Q, axis=0)
    hidden = [i for i in range(4) if i not in dims]
    Z0 = cloud[cKDTree(Q / scale).query(P / scale)[1]][:, hidden]
    truth = _true_projected_level(field, P, dims, Z0, -tau)
    assert 0.2 < np.mean(truth <= 0) < 0.85

    proj = R.projection(dims)
    g = proj.level(P)
    assert np.mean((g <= 0) == (truth <= 0)) >= 0.98
    np.testing.assert_allclose(g, truth, atol=1e-4)  # measured: <= 3e-6
    np.testing.assert_array_equal(proj.contains(P), g <= 0)
    # Envelope gradient against central differences of the projected level.
    k = P[:5]
    steps = 1e-4 * scale * np.eye(2)
    fd = np.stack([(proj.level(k + e) - proj.level(k - e)) / (2 * e[i])
                   for i, e in enumerate(steps)], axis=1)
    np.testing.assert_allclose(proj.gradient(k), fd, rtol=1e-4, atol=1e-6 / scale.min())


def test_quarter_car_contour_lies_on_the_true_boundary(quarter_car_sets):
    field, sets = quarter_car_sets
    proj = sets["forward"].projection((0, 1))
    lines = proj.contour(resolution=120)
    assert len(lines) == 1
    line = lines[0][::6]
    cloud = flow(field, kr.Ball(CENTER, RADIUS).sample(1000, seed=2).T, [0.0, T])[:, :, -1].T
    scale = np.ptp(cloud[:, :2], axis=0)
    Z0 = cloud[cKDTree(cloud[:, :2] / scale).query(line / scale)[1]][:, 2:]
    truth = _true_projected_level(field, line, (0, 1), Z0, -T)
    # Grid interpolation error only: measured max |level| 1e-4.
    assert np.max(np.abs(truth)) < 1e-3


@pytest.mark.parametrize("direction", ["forward", "backward"])
def test_level_and_gradient_is_level_and_gradient(quarter_car_sets, direction):
    """One pullback gives both; the values equal the separate calls' to 1e-12."""
    R = quarter_car_sets[1][direction]
    X = np.vstack([R.boundary_points(100, seed=3), R.anchor_points(100, seed=4)])
    g, G = R.level_and_gradient(X)
    np.testing.assert_allclose(g, R.level(X), rtol=0, atol=1e-12)
    np.testing.assert_allclose(G, R.gradient(X), rtol=1e-12, atol=1e-12)
    from koopreach.sets.shift import LevelShift
    gs, Gs = LevelShift(R, 0.1).level_and_gradient(X)  # the inner set's one call, shifted
    np.testing.assert_array_equal(gs, g - 0.1)
    np.testing.assert_array_equal(Gs, G)
    E = random_ellipsoid(2)  # the default: the two methods
    Y = np.random.default_rng(1).standard_normal((20, 4))
    gE, GE = E.level_and_gradient(Y)
    np.testing.assert_array_equal(gE, E.level(Y))
    np.testing.assert_array_equal(GE, E.gradient(Y))


def test_cell_counts_and_crossings_match_a_loop_over_cells():
    from koopreach.sets.projection import _block_count, _crossed
    rng = np.random.default_rng(0)
    L = rng.standard_normal((17, 23))
    L[rng.random(L.shape) < 0.1] = np.nan
    known = rng.random(L.shape) < 0.6
    iv, iu = np.array([0, 4, 8, 12, 16]), np.array([0, 4, 8, 12, 16, 20, 22])
    filled = rng.random((iv.size - 1, iu.size - 1)) < 0.3
    count = _block_count(known, iv, iu)
    crossed = _crossed(L, known, filled, iv, iu)
    for a in range(iv.size - 1):
        for b in range(iu.size - 1):
            block = (slice(iv[a], iv[a + 1] + 1), slice(iu[b], iu[b + 1] + 1))
            values = L[block][known[block]]
            assert count[a, b] == known[block].sum()
            out, inside = np.any(values > 0), np.any(values <= 0)
            assert crossed[a, b] == (out and (filled[a, b] or inside))


class _Wavy(kr.Ball):
    """A ball whose level has a ripple in x[1]: full Newton steps overshoot."""

    def level(self, X):
        X = self._check_points(X)
        return super().level(X) + 0.3 * np.sin(25.0 * X[:, 1])

    def gradient(self, X):
        X = self._check_points(X)
        G = super().gradient(X)
        G[:, 1] += 7.5 * np.cos(25.0 * X[:, 1])
        return G

    def quadratic_form(self):
        return None  # not a ball's level: no closed-form minimizer


def test_line_search_takes_the_longest_step_with_sufficient_decrease():
    """As halving from the full step would: checked against that loop, row by row."""
    from koopreach.sets.projection import _ARMIJO, _MAX_HALVINGS
    S = _Wavy([0.0, 0.0], 1.0)
    proj = S.projection((0,))
    rng = np.random.default_rng(3)
    N = 40
    P, Z = rng.uniform(-0.5, 0.5, (N, 1)), rng.uniform(-0.8, 0.8, (N, 1))
    lo, hi = np.array([-1.0]), np.array([1.0])
    X = np.hstack([P, Z])
    g0, G = S.level(X), S.gradient(X)[:, 1:]
    d = -G / 2.0  # the model's curvature of the ball alone: the ripple makes it too long
    Zs, gs, Gz = Z.copy(), g0.copy(), np.full((N, 1), np.nan)
    accept = proj._line_search(P, Zs, gs, Gz, np.arange(N), d, G, lo, hi)
    assert 0 < np.sum(accept & np.isnan(Gz[:, 0])) < N  # some rows took a shorter step
    for r in range(N):
        alpha, want = 1.0, None
        for _ in range(_MAX_HALVINGS):
            zt = np.clip(Z[r] + alpha * d[r], lo, hi)
            gt = S.level(np.r_[P[r], zt])[0]
            if gt <= g0[r] + _ARMIJO * G[r] @ (zt - Z[r]):
                want = (zt, gt, alpha)
                break
            alpha /= 2
        assert accept[r] == (want is not None)
        if want is None:
            assert Zs[r] == Z[r] and gs[r] == g0[r]
            continue
        np.testing.assert_allclose(Zs[r], want[0], rtol=0, atol=1e-15)
        np.testing.assert_allclose(gs[r], want[1], rtol=0, atol=1e-15)
        if want[2] == 1.0:  # the full step brings its gradient
            np.testing.assert_allclose(Gz[r], S.gradient(np.r_[P[r], Zs[r]])[0, 1:], atol=1e-15)
        else:
            assert np.isnan(Gz[r, 0])


class _CountingBall(kr.Ball):
    """A ball that counts the states its level is evaluated at."""

    evaluated = 0

    def level(self, X):
        X = self._check_points(X)
        type(self).evaluated += X.shape[0]
        return super().level(X)


class _NarrowAnchors(kr.Ball):
    """A ball whose anchors lie near its centre: the contour's grid cannot hold it."""

    def anchor_points(self, n, seed=0):
        return kr.Ball(self.center, 1e-3 * self.radius).sample(n, seed=seed)


def test_contour_is_traced_once_and_returned_as_copies():
    proj = _CountingBall([0.0, 0.0, 0.0], 1.0).projection((0, 2))
    first = proj.contour(40)
    count = _CountingBall.evaluated
    first[0][:] = 99.0  # the caller's copy
    second = proj.contour(40)
    assert _CountingBall.evaluated == count  # no new evaluation
    again = _CountingBall([0.0, 0.0, 0.0], 1.0).projection((0, 2)).contour(40)
    assert len(second) == len(again) == 1
    np.testing.assert_array_equal(second[0], again[0])
    proj.contour(41)  # another grid: traced
    assert _CountingBall.evaluated > count


def test_a_cut_contour_warns_on_every_call():
    proj = _NarrowAnchors([0.0, 0.0, 0.0], 1.0).projection((0, 1))
    for _ in range(2):
        with pytest.warns(UserWarning, match="reaches the edge of its grid"):
            proj.contour(20)


def test_a_reachable_set_keeps_its_projections(quarter_car_sets):
    R = quarter_car_sets[1]["forward"]
    P = R.projection((0, 1))
    assert R.projection([0, 1]) is P and R.projection((1, 0)) is not P
    assert R.projection(np.array([2, 3])) is R.projection((2, 3))


def test_a_cached_contour_warns_as_the_first_did():
    """Warnings of the tracing (here from the minimizers, x[1] = 0.8) come on every call."""
    proj = _WarningBall([0.0, 0.8, 0.0], 1.0).projection((0, 2))
    for _ in range(2):
        with pytest.warns(kr.AccuracyWarning, match="untrusted") as seen:
            proj.contour(60)
        # The tracing warned at each of its refinement levels; each distinct
        # warning comes once (before: three times here).
        assert len(seen) == 1


def test_kept_projections_follow_the_bounds_and_are_not_pickled(quarter_car_sets):
    import pickle

    from koopreach.config import defaults
    R = quarter_car_sets[1]["forward"]
    P = R.projection((0, 1))
    P.contour(20)
    pad = defaults["query.bounds_pad"]
    try:
        defaults["query.bounds_pad"] = 2 * pad
        wider = R.projection((0, 1))
        assert wider is not P
        np.testing.assert_array_equal(wider.bounds()[0], R.bounds()[0][:2])
    finally:
        defaults["query.bounds_pad"] = pad
    assert R.projection((0, 1)) is P
    copy = pickle.loads(pickle.dumps(R))
    assert copy._projections == {} and R._projections
    np.testing.assert_array_equal(copy.projection((0, 1)).contour(20)[0], P.contour(20)[0])
