"""A user's own Set subclass works everywhere: the docs/user_sets.md example, executed.

Truth: the system is linear, so the forward set at t is exactly
``{x : g(e^{-At} x) <= 0}`` and the backward one ``{x : g(e^{At} x) <= 0}``;
the support of the forward image is ``max over the triangle's vertices of
cᵀ e^{At} v`` (a linear image of a polytope attains it at a vertex).
"""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.linalg  # noqa: E402

DOC = Path(__file__).parents[1] / "docs" / "user_sets.md"


@pytest.fixture(scope="module")
def example() -> dict:
    code = re.search(r"```python\n(.*?)```", DOC.read_text(), re.S).group(1)
    namespace: dict = {}
    exec(compile(code, str(DOC), "exec"), namespace)  # the docs' own code, as a user runs it
    return namespace


def test_forward_and_backward_sets_are_exact(example):
    tri, A = example["triangle"], example["A"]
    rng = np.random.default_rng(3)
    for R, sign in ((example["forward"], -1), (example["backward"], 1)):
        lo, hi = R.bounds()
        X = lo + rng.random((4000, 2)) * (hi - lo)
        exact = tri.level(X @ scipy.linalg.expm(sign * A * 0.8).T)
        np.testing.assert_allclose(R.level(X), exact, atol=1e-7)
        # contains decides through the example's level_slack (no Newton) alike.
        sure = np.abs(exact) > 1e-7
        np.testing.assert_array_equal(R.contains(X)[sure], (exact <= 0)[sure])


def test_support_is_the_best_vertex_image(example):
    A = example["A"]
    vertices = np.array([[0.8, 0.3], [0.8, 1.0], [1.5, 0.3]])  # the triangle's corners
    exact = np.max(vertices @ scipy.linalg.expm(A * 0.8).T @ np.array([0.0, 1.0]))
    assert example["top"] == pytest.approx(exact, abs=1e-6)


def test_projection_matches_the_image_interval(example):
    A = example["A"]
    vertices = np.array([[0.8, 0.3], [0.8, 1.0], [1.5, 0.3]])
    x1 = (vertices @ scipy.linalg.expm(A * 0.8).T)[:, 0]
    lo, hi = x1.min(), x1.max()
    P = np.linspace(lo - 0.05, hi + 0.05, 201)[:, None]
    inside = example["sliver"].contains(P)
    margin = 1e-3 * (hi - lo)  # the search's tolerance near the interval's ends
    clear = (P[:, 0] < lo - margin) | (P[:, 0] > hi + margin) | \
        ((P[:, 0] > lo + margin) & (P[:, 0] < hi - margin))
    np.testing.assert_array_equal(inside[clear], ((P[:, 0] >= lo) & (P[:, 0] <= hi))[clear])


def test_plot_and_membership_operators(example):
    import control as ct

    assert isinstance(example["plot"], ct.ControlPlot)
    R = example["forward"]
    inside = R.pushforward(np.array([[1.0, 0.5]]))[0][0]  # image of an interior state
    assert inside in R
    assert np.array([10.0, 10.0]) not in R
