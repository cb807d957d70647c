"""Tests of koopreach.sets.base: level functions, membership, samplers, validation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

import koopreach as kr
from koopreach import Ball, Box, Ellipsoid, LevelSet, LevelShift, Set, UnionSet
from koopreach.sets.sampling import COVER_PILOT

FAST = settings(max_examples=40, deadline=None)

dims = st.integers(1, 5)
seeds = st.integers(0, 2**32 - 1)
radii = st.floats(1e-3, 1e3)


def random_spd(rng: np.random.Generator, n: int) -> np.ndarray:
    A = rng.standard_normal((n, n))
    return A @ A.T + 0.1 * np.eye(n)


def ball_as_levelset(center: np.ndarray, radius: float, **kwargs: object) -> LevelSet:
    def g(X: np.ndarray) -> np.ndarray:
        return np.sum((X - center) ** 2, axis=1) - radius**2

    return LevelSet(g, len(center), (center - radius, center + radius), **kwargs)


def central_differences(s: Set, X: np.ndarray, h: float = 1e-6) -> np.ndarray:
    E = h * np.eye(s.ndim)
    return np.stack([(s.level(X + e) - s.level(X - e)) / (2 * h) for e in E], axis=1)


def within_3_sigma(count: int, n: int, p: float) -> bool:
    return abs(count - n * p) <= 3 * np.sqrt(n * p * (1 - p))


class Annulus(Set):
    """A minimal implementer of the contract: only ndim, level, gradient, bounds."""

    ndim = 2

    def level(self, X: np.ndarray) -> np.ndarray:
        X = self._check_points(X)
        r2 = np.sum(X**2, axis=1)
        return (r2 - 1.0) * (r2 - 4.0)

    def gradient(self, X: np.ndarray) -> np.ndarray:
        X = self._check_points(X)
        r2 = np.sum(X**2, axis=1, keepdims=True)
        return 2 * X * (2 * r2 - 5.0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.full(2, -2.0), np.full(2, 2.0)


def example_sets() -> list[Set]:
    rng = np.random.default_rng(7)
    return [
        Ball([0.5, 0.5, 0.0, 0.0], 0.3),
        Box([-1.0, 0.0, 2.0], [1.0, 0.5, 5.0]),
        Ellipsoid([1.0, -2.0, 0.5], random_spd(rng, 3)),
        ball_as_levelset(np.array([0.5, -0.5]), 2.0),
        Annulus(),
    ]


SETS = example_sets()
IDS = [type(s).__name__ for s in SETS]


# --- membership ----------------------------------------------------------------------------

@FAST
@given(n=dims, seed=seeds, radius=radii)
def test_ball_contains_matches_definition(n: int, seed: int, radius: float) -> None:
    rng = np.random.default_rng(seed)
    c = rng.normal(0, 10, n)
    X = c + rng.uniform(-2 * radius, 2 * radius, (500, n))
    ball = Ball(c, radius)
    np.testing.assert_array_equal(ball.contains(X), np.linalg.norm(X - c, axis=1) <= radius)
    assert ball.level(c) == pytest.approx(-1.0)


@FAST
@given(n=dims, seed=seeds)
def test_box_contains_matches_definition(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    lower = rng.normal(0, 10, n)
    upper = lower + rng.uniform(1e-3, 10, n)
    X = rng.uniform(lower - 1, upper + 1, (500, n))
    box = Box(lower, upper)
    inside = np.all((lower <= X) & (X <= upper), axis=1)
    np.testing.assert_array_equal(box.contains(X), inside)
    np.testing.assert_array_equal(box.level(X) <= 0, inside)


def test_box_contains_is_exact_on_the_faces() -> None:
    box = Box([0.1, 0.2], [0.7, 0.3])
    corners = np.array([[0.1, 0.2], [0.7, 0.3], [0.1, 0.3]])
    assert box.contains(corners).all()
    assert not box.contains(np.nextafter(corners[0], -np.inf)).any()
    assert not box.contains(np.nextafter(corners[1], np.inf)).any()


@FAST
@given(n=dims, seed=seeds)
def test_ellipsoid_contains_matches_definition(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    c, M = rng.normal(0, 3, n), random_spd(rng, n)
    e = Ellipsoid(c, M)
    lower, upper = e.bounds()
    X = rng.uniform(lower - 0.5, upper + 0.5, (500, n))
    quadratic = np.array([(x - c) @ M @ (x - c) for x in X])
    np.testing.assert_array_equal(e.contains(X), quadratic <= 1)


# --- gradients -----------------------------------------------------------------------------

@FAST
@given(n=dims, seed=seeds, radius=st.floats(0.1, 10))
def test_ball_and_ellipsoid_gradients_match_finite_differences(n: int, seed: int,
                                                               radius: float) -> None:
    rng = np.random.default_rng(seed)
    c = rng.normal(0, 1, n)
    X = c + rng.uniform(-radius, radius, (20, n))
    ball = Ball(c, radius)
    np.testing.assert_allclose(ball.gradient(X), central_differences(ball, X, 1e-6 * radius),
                               rtol=1e-6, atol=1e-6 / radius)
    e = Ellipsoid(c, random_spd(rng, n))
    np.testing.assert_allclose(e.gradient(X), central_differences(e, X), rtol=1e-6, atol=1e-5)


def test_box_gradient_is_the_active_piece() -> None:
    box = Box([0.0, 0.0], [2.0, 4.0])  # midpoint (1, 2), half-widths (1, 2)
    X = np.random.default_rng(0).uniform([-1, -1], [3, 5], (200, 2))
    S = np.abs((X - [1.0, 2.0]) / [1.0, 2.0])
    away_from_kinks = np.abs(S[:, 0] - S[:, 1]) > 1e-3
    np.testing.assert_allclose(box.gradient(X)[away_from_kinks],
                               central_differences(box, X[away_from_kinks], 1e-7), atol=1e-6)
    np.testing.assert_array_equal(box.gradient([1.0, 2.0]), [[0.0, 0.0]])  # a subgradient
    np.testing.assert_array_equal(box.gradient([3.0, 2.5]), [[1.0, 0.0]])
    np.testing.assert_array_equal(box.gradient([1.5, -1.0]), [[0.0, -0.5]])


def test_levelset_gradients() -> None:
    c = np.array([0.5, -0.5, 1.0])
    X = np.random.default_rng(1).uniform(-2, 2, (50, 3))
    fd = ball_as_levelset(c, 2.0)
    np.testing.assert_allclose(fd.gradient(X), 2 * (X - c), rtol=1e-8, atol=1e-8)
    given_grad = ball_as_levelset(c, 2.0, gradient=lambda X: 2 * (X - c))
    np.testing.assert_array_equal(given_grad.gradient(X), 2 * (X - c))


def test_annulus_gradient_matches_finite_differences() -> None:
    X = np.random.default_rng(2).uniform(-2, 2, (50, 2))
    np.testing.assert_allclose(Annulus().gradient(X), central_differences(Annulus(), X),
                               rtol=1e-6, atol=1e-6)


# --- samplers ------------------------------------------------------------------------------

@pytest.mark.parametrize("s", SETS, ids=IDS)
def test_samples_lie_in_the_set_and_on_the_boundary(s: Set) -> None:
    X = s.sample(2000, seed=3)
    assert X.shape == (2000, s.ndim)
    assert s.contains(X).all()
    lower, upper = s.bounds()
    assert np.all((lower <= X) & (X <= upper))
    B = s.sample_boundary(500, seed=4)
    assert B.shape == (500, s.ndim)
    assert np.abs(s.level(B)).max() < 1e-9


@pytest.mark.parametrize("s", SETS, ids=IDS)
def test_seeding_is_reproducible(s: Set) -> None:
    for draw in (s.sample, s.sample_boundary):
        np.testing.assert_array_equal(draw(50, seed=11), draw(50, seed=11))
        np.testing.assert_array_equal(draw(50), draw(50, seed=0))
        assert not np.array_equal(draw(50, seed=11), draw(50, seed=12))
        np.testing.assert_array_equal(draw(50, seed=np.random.default_rng(5)),
                                      draw(50, seed=5))


@pytest.mark.parametrize("s", SETS, ids=IDS)
def test_zero_samples(s: Set) -> None:
    assert s.sample(0).shape == (0, s.ndim)
    assert s.sample_boundary(0).shape == (0, s.ndim)


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_ball_samples_are_uniform(n: int) -> None:
    """Half the volume of a ball lies within r / 2^(1/n) of its centre."""
    c, r, N = np.arange(n, dtype=float), 0.7, 4000
    for s in (Ball(c, r), ball_as_levelset(c, r)):
        X = s.sample(N, seed=n)
        inner = np.linalg.norm(X - c, axis=1) <= r / 2 ** (1 / n)
        assert within_3_sigma(inner.sum(), N, 0.5), type(s).__name__


def test_ellipsoid_samples_are_uniform() -> None:
    """The Cholesky factor maps the samples back to a uniform unit ball."""
    rng = np.random.default_rng(8)
    n, N = 3, 4000
    c, M = rng.normal(0, 1, n), random_spd(rng, n)
    e = Ellipsoid(c, M)
    U = (e.sample(N, seed=9) - c) @ np.linalg.cholesky(M)
    assert within_3_sigma(int(np.sum(np.linalg.norm(U, axis=1) <= 2 ** (-1 / n))), N, 0.5)
    octant = np.all(U > 0, axis=1)
    assert within_3_sigma(int(octant.sum()), N, 1 / 8)


def test_box_samples_are_uniform() -> None:
    lower, upper, N = np.array([-1.0, 0.0, 2.0]), np.array([1.0, 0.5, 5.0]), 4000
    X = Box(lower, upper).sample(N, seed=10)
    se = (upper - lower) / np.sqrt(12 * N)
    assert np.all(np.abs(X.mean(axis=0) - (lower + upper) / 2) <= 3 * se)
    assert within_3_sigma(int(np.sum(X[:, 2] < 2.75)), N, 0.25)


def test_box_boundary_is_uniform_on_the_surface() -> None:
    lower, upper, N = np.array([0.0, 0.0, 0.0]), np.array([1.0, 2.0, 3.0]), 6000
    B = Box(lower, upper).sample_boundary(N, seed=12)
    areas = {0: 6.0, 1: 3.0, 2: 2.0}  # each face normal to axis i
    for i, area in areas.items():
        for side in (lower[i], upper[i]):
            on_face = int(np.sum(B[:, i] == side))
            assert within_3_sigma(on_face, N, area / (2 * sum(areas.values())))
    on_top = B[B[:, 2] == 3.0]
    assert np.all(np.abs(on_top[:, :2].mean(axis=0) - [0.5, 1.0]) < 0.1)


def test_ball_boundary_is_uniform() -> None:
    """On a sphere in R³ each coordinate is uniform in [-r, r] (Archimedes)."""
    N, r = 4000, 2.0
    B = Ball([1.0, 0.0, -1.0], r).sample_boundary(N, seed=13)
    np.testing.assert_allclose(np.linalg.norm(B - [1.0, 0.0, -1.0], axis=1), r, rtol=1e-14)
    assert within_3_sigma(int(np.sum(B[:, 2] + 1.0 > r / 2)), N, 1 / 4)


def test_ellipsoid_boundary_is_uniform_in_arc_length() -> None:
    a, b, N = 3.0, 1.0, 6000
    e = Ellipsoid([0.0, 0.0], np.diag([1 / a**2, 1 / b**2]))
    B = e.sample_boundary(N, seed=14)
    assert np.abs(e.level(B)).max() < 1e-12

    def speed(t: float) -> float:
        return float(np.hypot(a * np.sin(t), b * np.cos(t)))

    # |x| > a/2 on the arcs |cos t| > 1/2; the mapped sphere would give 2/3 here.
    p = 4 * quad(speed, 0, np.pi / 3)[0] / (4 * quad(speed, 0, np.pi / 2)[0])
    assert abs(p - 2 / 3) > 0.05
    assert within_3_sigma(int(np.sum(np.abs(B[:, 0]) > a / 2)), N, p)


def test_ellipsoid_bounds_are_tight() -> None:
    rng = np.random.default_rng(15)
    c, M = rng.normal(0, 1, 3), random_spd(rng, 3)
    lower, upper = Ellipsoid(c, M).bounds()
    half = np.sqrt(np.diag(np.linalg.inv(M)))
    np.testing.assert_allclose(lower, c - half, rtol=1e-12)
    np.testing.assert_allclose(upper, c + half, rtol=1e-12)


def test_levelset_of_a_ball_is_the_ball() -> None:
    c, r = np.array([0.5, 0.5, 0.0, 0.0]), 0.3
    ball, ls = Ball(c, r), ball_as_levelset(c, r)
    X = np.random.default_rng(16).uniform(c - 2 * r, c + 2 * r, (5000, 4))
    np.testing.assert_array_equal(ls.contains(X), ball.contains(X))
    B = ls.sample_boundary(1000, seed=17)
    np.testing.assert_allclose(np.linalg.norm(B - c, axis=1), r, rtol=1e-10)
    np.testing.assert_allclose(ls.gradient(X[:100]) / r**2, ball.gradient(X[:100]),
                               rtol=1e-7, atol=1e-7)


def test_hopeless_rejection_raises() -> None:
    tiny = LevelSet(lambda X: np.sum(X**2, axis=1) - 1e-10, 2, ([-1.0, -1.0], [1.0, 1.0]))
    with pytest.raises(RuntimeError, match="hopeless"):
        tiny.sample(100)


def test_failed_projection_raises() -> None:
    # g has no zero: every interior point is "in", no boundary exists.
    flat = LevelSet(lambda X: -1.0 - 0.0 * X[:, 0], 1, ([0.0], [1.0]),
                    gradient=lambda X: np.zeros_like(X))
    with pytest.raises(RuntimeError, match="Newton"):
        flat.sample_boundary(3)


# --- shapes and validation -----------------------------------------------------------------

@pytest.mark.parametrize("s", SETS, ids=IDS)
def test_single_point_and_bad_shapes(s: Set) -> None:
    x = s.sample(1)[0]
    assert s.level(x).shape == (1,)
    assert s.contains(x).shape == (1,)
    assert s.gradient(x).shape == (1, s.ndim)
    assert s.level(x.tolist()).shape == (1,)
    for bad in (np.zeros(s.ndim + 1), np.zeros((3, s.ndim + 1)), np.zeros((2, 3, s.ndim)),
                np.float64(1.0)):
        for method in (s.level, s.gradient, s.contains):
            with pytest.raises(ValueError, match=r"X must have shape .*got \("):
                method(bad)
    x = s.sample(1)[0]
    for method in (s.level, s.gradient, s.contains):  # before: numpy's message alone
        with pytest.raises(ValueError, match="X must be an array of numbers, got 'ab'"):
            method("ab")
        # Before: read as numbers by numpy.
        for bad in ([str(v) for v in x], [True] * s.ndim):
            with pytest.raises(ValueError, match="X must be an array of numbers"):
                method(bad)


@pytest.mark.parametrize("s", SETS, ids=IDS)
@pytest.mark.parametrize("n", [-1, 2.5, "3"])
def test_bad_sample_counts(s: Set, n: object) -> None:
    for draw in (s.sample, s.sample_boundary):
        with pytest.raises(ValueError, match="n must"):
            draw(n)


@pytest.mark.parametrize("seed", [-1, True, 1.5, "3"])
def test_bad_seeds_name_themselves(seed: object) -> None:
    # Before: numpy's "expected non-negative integer" (or a TypeError), naming neither.
    a, b = Ball([0.0, 0.0], 1.0), Ball([1.5, 0.0], 1.0)
    sets = [*SETS, UnionSet([a, b]), LevelShift(a, 0.1)]
    draws = [f for s in sets for f in (lambda s=s: s.sample(5, seed=seed),
                                        lambda s=s: s.sample_boundary(5, seed=seed))]
    # The Monte Carlo volume (balls, boxes and ellipsoids know theirs exactly).
    draws += [lambda s=s: s.volume(100, seed=seed) for s in sets
              if type(s).volume is Set.volume]
    draws += [lambda: kr.ProjectedSet(Ball([0.0, 0.0, 0.0], 1.0), [0, 1], seed=seed),
              lambda: kr.BumpEvents(kr.BumpRoad(), kr.Interval(0.0, 0.08), 0.5, 10.0
                                    ).sample(5, seed=seed)]
    for draw in draws:
        with pytest.raises(ValueError, match="seed must be None, a non-negative integer or "
                                             "a numpy.random.Generator, got"):
            draw()


def test_seeds_numpy_takes_are_taken() -> None:
    ball = Ball([0.0, 0.0], 1.0)
    same = ball.sample(5, seed=3)
    for seed in (np.int64(3), np.random.SeedSequence(3), np.random.default_rng(3)):
        np.testing.assert_array_equal(ball.sample(5, seed=seed), same)


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"center": [0.0], "radius": 0.0}, "radius"),
    ({"center": [0.0], "radius": -1.0}, "radius"),
    ({"center": [0.0], "radius": np.inf}, "radius"),
    ({"center": [0.0], "radius": np.nan}, "radius"),
    ({"center": [0.0], "radius": [1.0, 2.0]}, "radius"),
    ({"center": [0.0], "radius": "big"}, "radius"),
    ({"center": [[0.0, 1.0]], "radius": 1.0}, "center"),
    ({"center": [], "radius": 1.0}, "center"),
    ({"center": [np.nan, 0.0], "radius": 1.0}, "center"),
    ({"center": 0.0, "radius": 1.0}, "center"),
])
def test_ball_rejects_bad_arguments(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        Ball(**kwargs)


@pytest.mark.parametrize(("lower", "upper", "name"), [
    ([0.0, 1.0], [1.0, 0.5], "upper"),
    ([0.0, 1.0], [1.0, 1.0], "upper"),
    ([np.nan, 0.0], [1.0, 1.0], "lower"),
    ([0.0, 0.0], [1.0, np.inf], "upper"),
    ([0.0, 0.0], [1.0, 1.0, 1.0], "upper"),
    ([[0.0, 0.0]], [[1.0, 1.0]], "lower"),
    ([], [], "lower"),
])
def test_box_rejects_bad_arguments(lower: list, upper: list, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        Box(lower, upper)


@pytest.mark.parametrize(("center", "matrix", "name"), [
    ([0.0, 0.0], [[1.0, 0.5], [0.0, 1.0]], "matrix must be symmetric"),
    ([0.0, 0.0], [[1.0, 2.0], [2.0, 1.0]], "matrix must be positive definite"),
    ([0.0, 0.0], [[1.0, 0.0], [0.0, 0.0]], "matrix must be positive definite"),
    ([0.0, 0.0], np.eye(3), "matrix must have shape"),
    ([0.0, 0.0], [[1.0, np.nan], [np.nan, 1.0]], "matrix must be finite"),
    ([0.0, np.inf], np.eye(2), "center"),
])
def test_ellipsoid_rejects_bad_arguments(center: list, matrix: list, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        Ellipsoid(center, matrix)


def test_ellipsoid_symmetrizes_within_tolerance() -> None:
    M = np.array([[2.0, 0.5], [0.5 + 1e-13, 1.0]])
    e = Ellipsoid([0.0, 0.0], M)
    np.testing.assert_array_equal(e.matrix, e.matrix.T)


def square_sum(X: np.ndarray) -> np.ndarray:
    return np.sum(X**2, axis=1) - 1.0


BOX2 = ([-1.0, -1.0], [1.0, 1.0])


@pytest.mark.parametrize(("args", "kwargs", "name"), [
    ((lambda X: X**2, 2, BOX2), {}, "g must map"),
    ((lambda X: np.sum(X**2), 2, BOX2), {}, "g must map"),
    ((lambda x: x[0] ** 2 + x[1] ** 2 - 1, 2, BOX2), {}, "g must"),
    ((lambda X: square_sum(X) + X[::-1, 0], 2, BOX2), {}, "g must evaluate each row"),
    ((square_sum, 2, BOX2), {"gradient": lambda X: X[:, 0]}, "gradient must map"),
    ((square_sum, 0, ([], [])), {}, "ndim"),
    ((square_sum, 2.0, BOX2), {}, "ndim"),
    ((square_sum, 2, ([-1.0, -1.0],)), {}, "bounds"),
    ((square_sum, 2, ([-1.0], [1.0])), {}, "bounds"),
    ((square_sum, 2, ([1.0, -1.0], [1.0, 1.0])), {}, "bounds"),
    ((square_sum, 2, ([-np.inf, -1.0], [1.0, 1.0])), {}, "bounds"),
])
def test_levelset_rejects_bad_arguments(args: tuple, kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        LevelSet(*args, **kwargs)


def test_levelset_rejects_non_callables_and_unknown_keywords() -> None:
    with pytest.raises(TypeError, match="g must be callable"):
        LevelSet(1.0, 2, BOX2)
    with pytest.raises(TypeError, match="gradient must be callable"):
        LevelSet(square_sum, 2, BOX2, gradient=np.zeros(2))
    with pytest.raises(TypeError, match="radus"):
        Ball([0.0], radus=1.0)
    with pytest.raises(TypeError, match="grad"):
        LevelSet(square_sum, 2, BOX2, grad=None)


def test_abstract_base_cannot_be_instantiated() -> None:
    with pytest.raises(TypeError, match="abstract"):
        Set()


# --- immutability, equality, repr ----------------------------------------------------------

def test_sets_are_immutable_copies() -> None:
    c, M = np.array([0.0, 1.0]), np.array([[2.0, 0.0], [0.0, 1.0]])
    ball, e, box = Ball(c, 1.0), Ellipsoid(c, M), Box(c, c + 1)
    c[0] = 5.0
    M[0, 0] = 5.0
    assert ball.center[0] == 0.0 and e.matrix[0, 0] == 2.0 and box.lower[0] == 0.0
    for a in (ball.center, e.center, e.matrix, box.lower, box.upper, *box.bounds()):
        with pytest.raises(ValueError, match="read-only"):
            a[0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        ball.radius = 2.0  # type: ignore[misc]
    ls = ball_as_levelset(np.zeros(2), 1.0)
    with pytest.raises(AttributeError, match="immutable"):
        ls.ndim = 3  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        ls.bounds()[0][0] = 1.0


def test_equality_and_hash() -> None:
    assert Ball([0.0, 1.0], 2) == Ball(np.array([0, 1]), 2.0)
    assert hash(Ball([0.0, 1.0], 2)) == hash(Ball([-0.0, 1.0], 2.0))
    assert Ball([0.0, 1.0], 2) != Ball([0.0, 1.0], 3)
    assert Ball([0.0], 1.0) != Box([-1.0], [1.0])
    assert Box([0.0], [1.0]) == Box([0.0], [1.0])
    assert len({Ellipsoid([0.0], [[1.0]]), Ellipsoid([0.0], [[1.0]])}) == 1
    ls = ball_as_levelset(np.zeros(2), 1.0)
    assert ls == ls and ls != ball_as_levelset(np.zeros(2), 1.0)


def test_repr() -> None:
    assert repr(Ball([0, 1], 2)) == "Ball(center=[0.0, 1.0], radius=2.0)"
    assert repr(Box([0], [1])) == "Box(lower=[0.0], upper=[1.0])"
    assert repr(Ellipsoid([0], [[4]])) == "Ellipsoid(center=[0.0], matrix=[[4.0]])"
    assert repr(LevelSet(square_sum, 2, BOX2)) == (
        "LevelSet(g=square_sum, ndim=2, bounds=([-1.0, -1.0], [1.0, 1.0]), "
        "gradient=finite differences)")



@pytest.mark.parametrize("S", [
    Ball([0.5, -1.0, 2.0], 0.7),
    Ellipsoid([0.0, 1.0], [[2.0, 0.3], [0.3, 1.0]]),
    Box([0.0, -1.0, 0.5], [1.0, 1.0, 0.6])])
def test_level_slack_bounds_the_level_change_within_the_radius(S):
    """``|g(x') − g(x)| <= level_slack(x, ρ)`` for |x' − x| = ρ; nearly attained for a quadratic.

    10 radii from 1e-6 to the set's size, 400 states in twice the bounds
    each, random displacements of length ρ (rounding allowance 1e-12
    relative); along the gradient a quadratic level changes by ≥ 90 % of
    the bound at ρ = 1e-4.
    """
    rng = np.random.default_rng(0)
    lo, hi = S.bounds()
    mid, half = (lo + hi) / 2, (hi - lo) / 2
    for r in np.geomspace(1e-6, half.min(), 10):
        X = mid + half * rng.uniform(-2, 2, (400, S.ndim))
        d = rng.normal(size=X.shape)
        d *= r / np.linalg.norm(d, axis=1, keepdims=True)
        change = np.abs(S.level(X + d) - S.level(X))
        assert np.all(change <= S.level_slack(X, r) * (1 + 1e-12) + 1e-15)
    if S.quadratic_form() is not None:
        G = S.gradient(X)
        u = G / np.linalg.norm(G, axis=1, keepdims=True)
        change = np.abs(S.level(X + 1e-4 * u) - S.level(X))
        assert np.all(change >= 0.9 * S.level_slack(X, 1e-4))


def test_level_slack_is_unknown_for_a_level_function():
    S = LevelSet(lambda X: np.sum(X**4, axis=1) - 1.0, 2, ([-1.0, -1.0], [1.0, 1.0]))
    assert S.level_slack(np.zeros((3, 2)), 0.1) is None


def test_level_slack_of_a_redefined_level_or_a_huge_ball():
    """A subclass that rescales the level gets no inherited slack; r = 1e200 does not overflow."""

    class Steep(Box):
        def level(self, X):
            return 100.0 * Box.level(self, X)

    class SteepBall(Ball):
        def level(self, X):
            return 100.0 * Ball.level(self, X)

    assert Steep([0.0], [1.0]).level_slack(np.zeros((2, 1)), 0.01) is None
    assert SteepBall([0.0], 1.0).level_slack(np.zeros((2, 1)), 0.01) is None
    huge = Ball([0.0, 0.0], 1e200)
    np.testing.assert_allclose(huge.level_slack(np.array([[1e200, 0.0]]), 1e198),
                               [2e-2 + 1e-4], rtol=1e-12)


def _lens(r: float, d: float) -> float:
    """Area shared by two discs of radius r whose centres are d apart (d < 2r)."""
    return 2 * r**2 * np.arccos(d / (2 * r)) - 0.5 * d * np.sqrt(4 * r**2 - d**2)


def covered_spy(monkeypatch: pytest.MonkeyPatch, fill: float = 1.0) -> list:
    """Record what `covered_rejection` returns to `Set._covered_sample`, which uses it
    for every set filling less than `fill` of its bounds (1: always)."""
    import koopreach.sets.base as base

    found, real = [], base.covered_rejection
    monkeypatch.setattr(base, "COVER_BELOW_FILL", fill)
    monkeypatch.setattr(base, "covered_rejection",
                        lambda *a, **k: found.append(real(*a, **k)) or found[-1])
    return found


def test_union_samples_are_uniform_on_the_union(monkeypatch: pytest.MonkeyPatch) -> None:
    """`UnionSet.sample` draws from balls around its members' states (`covered_rejection`;
    this union fills 13 % of its bounds, so it is made to): the share of samples in each
    part of a union of two overlapping discs and a separate small one equals the part's
    exact share of the area (within 4.5 standard deviations of a binomial count, 8000
    samples)."""
    from koopreach import UnionSet

    a, b, c = Ball([0.0, 0.0], 0.5), Ball([0.5, 0.0], 0.5), Ball([3.0, 2.0], 0.2)
    U = UnionSet([a, b, c])
    found = covered_spy(monkeypatch)
    X = U.sample(8000, seed=4)
    assert found and found[0] is not None  # the balls, not the bounds, gave the samples
    assert U.contains(X).all()
    both = _lens(0.5, 0.5)
    area = 2 * np.pi * 0.25 - both + np.pi * 0.04
    ina, inb, inc = a.contains(X), b.contains(X), c.contains(X)
    for share, exact in [((ina & inb).mean(), both / area),
                         ((ina & ~inb).mean(), (np.pi * 0.25 - both) / area),
                         (inc.mean(), np.pi * 0.04 / area)]:
        assert abs(share - exact) <= 4.5 * np.sqrt(exact * (1 - exact) / len(X))
    np.testing.assert_array_equal(U.sample(50, seed=4), U.sample(50, seed=4))
    assert U.sample(0).shape == (0, 2)


def test_union_samples_of_a_member_without_candidates(monkeypatch: pytest.MonkeyPatch
                                                      ) -> None:
    """Candidates from one of two overlapping discs only: the other's part beyond it lies
    past the balls around them, which `covered_rejection` sees in its accepted states
    (it widens them, or falls back to the bounds).  The share of samples there is its
    exact share of the area (4.5 binomial standard deviations, 8000 samples)."""
    from koopreach import UnionSet

    a, b = Ball([0.0, 0.0], 0.5), Ball([0.6, 0.0], 0.5)
    U = UnionSet([a, b])
    monkeypatch.setattr(UnionSet, "_candidates", lambda self, n, rng: [a.sample(n, seed=rng)])
    found = covered_spy(monkeypatch)
    X = U.sample(8000, seed=5)
    assert len(found) == 1 and U.contains(X).all()
    area = 2 * np.pi * 0.25 - _lens(0.5, 0.6)
    exact = (np.pi * 0.25 - _lens(0.5, 0.6)) / area
    share = (b.contains(X) & ~a.contains(X)).mean()
    assert abs(share - exact) <= 4.5 * np.sqrt(exact * (1 - exact) / len(X))


def test_union_samples_of_intervals_keep_their_exact_lengths(monkeypatch: pytest.MonkeyPatch
                                                              ) -> None:
    """Review (of a sampler tried and reverted): balls of a few spacings cover only part of
    a 1-D interval between candidates (82 % at 2.5 spacings), and a union of intervals
    then lost a sixth of its gaps' samples (z = 6).  Here each member's share of 8000
    samples of three intervals (two overlapping, one tiny and far) is its exact share
    of the length, within 4.5 binomial standard deviations, whichever route gave them
    (the balls were tried: as the draw goes, they cover the intervals, or reach their
    edge and the bounds are sampled)."""
    from koopreach import UnionSet

    members = [Ball([0.0], 1.0), Ball([1.5], 0.5), Ball([10.0], 0.01)]
    U = UnionSet(members)
    found = covered_spy(monkeypatch)
    X = U.sample(8000, seed=6)
    assert len(found) == 1 and U.contains(X).all()
    length = 3.0 + 0.02
    for part, exact in [(members[0].contains(X), 2.0 / length),
                        (members[1].contains(X) & ~members[0].contains(X), 1.0 / length),
                        (members[2].contains(X), 0.02 / length)]:
        assert abs(part.mean() - exact) <= 4.5 * np.sqrt(exact * (1 - exact) / len(X))


def test_a_set_that_fills_its_bounds_samples_them(monkeypatch: pytest.MonkeyPatch) -> None:
    """Review: a shifted ball took 1 s from the balls against 2 ms from its bounds (and
    `maximize_shifted` samples one per member): sets filling more than
    `COVER_BELOW_FILL` of their bounds sample them directly, bit for bit."""
    from koopreach import UnionSet
    from koopreach.sets.shift import LevelShift

    found = covered_spy(monkeypatch, fill=0.1)
    for S in (LevelShift(Ball(np.zeros(4), 0.5), 0.1), UnionSet([Ball([0.0, 0.0], 1.0)])):
        rng = np.random.default_rng(3)
        rng.uniform(size=(COVER_PILOT, S.ndim))  # the pilot's draws
        np.testing.assert_array_equal(S.sample(500, seed=3), Set.sample(S, 500, seed=rng))
    assert not found


def test_covered_rejection_falls_back_without_enough_candidates() -> None:
    """Too few candidates to make balls: None, and the union samples its bounds."""
    from koopreach import UnionSet
    from koopreach.sets.sampling import covered_rejection

    rng = np.random.default_rng(0)
    ball = Ball([0.0, 0.0], 1.0)
    assert covered_rejection(10, [np.zeros((3, 2))], ball.contains, ball.bounds(), rng,
                             "ball") is None
    assert covered_rejection(10, [ball.sample(50), np.ones((1, 2))], ball.contains,
                             ball.bounds(), rng, "ball") is None  # a group without a spacing
    [X] = UnionSet([ball])._candidates(10, rng)
    assert ball.contains(X).all() and len(X) >= 10


def test_union_samples_of_members_of_very_different_sizes(monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    """Review: with one ball radius for all candidates, a small member's dense ones set it,
    too fine for a large member (a unit disc with a disc of radius 0.01 far away fell
    back to bounds it fills to 1e-5: RuntimeError, hopeless), and a long thin diagonal
    ellipse's did so for a disc far along its axis.  Each member's candidates now get
    balls of their own radius: the small or far member's share of the samples is its
    share of the area (4.5 binomial standard deviations), and the tiny one samples."""
    from koopreach import Ellipsoid, UnionSet

    found = covered_spy(monkeypatch, fill=0.1)
    R = np.array([[1.0, -1.0], [1.0, 1.0]]) / np.sqrt(2)
    thin = Ellipsoid([0.0, 0.0], R @ np.diag([1 / 10**2, 1 / 0.01**2]) @ R.T)
    for members, exact in [([Ball([0.0, 0.0], 1.0), Ball([30.0, 30.0], 0.1)], 0.01 / 1.01),
                           ([thin, Ball([100.0, 100.0], 1.0)], 1 / 1.1)]:
        U = UnionSet(members)
        X = U.sample(8000, seed=1)
        share = members[1].contains(X).mean()
        assert abs(share - exact) <= 4.5 * np.sqrt(exact * (1 - exact) / len(X))
    far = UnionSet([Ball([0.0, 0.0], 1.0), Ball([300.0, 300.0], 0.01)])
    assert far.contains(far.sample(2000, seed=1)).all()
    assert len(found) == 3 and all(f is not None for f in found)
