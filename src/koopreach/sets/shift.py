"""`LevelShift`: the sublevel set ``{x : S.level(x) <= margin}`` of another set.

Calibrated outer sets (`koopreach.CalibratedSet`) are such shifts of a
reachable set's level; a positive margin grows the set, a negative one
shrinks it.
"""

from __future__ import annotations

import math
import numbers

import numpy as np
from numpy.typing import ArrayLike

from .._typing import FloatArray, SeedLike, as_rng, check_count
from .base import Set
from .support import Output, maximize_output

__all__ = ["LevelShift"]


class LevelShift(Set):
    """A sublevel set of another set's level function: ``{x : S.level(x) <= margin}``.

    Parameters
    ----------
    inner : Set
        The set whose level function is shifted.
    margin : float
        The level bounding the set (in the level's units; may be negative,
        ``+inf`` for the whole space).
    """

    def __init__(self, inner: Set, margin: float) -> None:
        if not isinstance(inner, Set):
            raise TypeError(f"inner must be a koopreach.Set, got {type(inner).__name__}")
        if not isinstance(margin, numbers.Real) or math.isnan(margin):
            raise ValueError(f"margin must be a number, got {margin!r}")
        self.inner = inner
        self.margin = float(margin)
        self.ndim = inner.ndim
        self._bounds: tuple[FloatArray, FloatArray] | None = None

    def __repr__(self) -> str:
        return f"LevelShift({self.inner!r}, margin={self.margin:.3g})"

    def level(self, X: ArrayLike) -> FloatArray:
        """Evaluate ``S.level(x) - margin``; see `Set.level`."""
        return self.inner.level(self._check_points(X)) - self.margin

    def gradient(self, X: ArrayLike) -> FloatArray:
        """Evaluate the gradient, that of the inner set's level; see `Set.gradient`."""
        return self.inner.gradient(self._check_points(X))

    def level_and_gradient(self, X: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Both from the inner set's `Set.level_and_gradient`."""
        g, G = self.inner.level_and_gradient(self._check_points(X))
        return g - self.margin, G

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Return the inner bounds, padded by twice the first-order distance to the shifted level.

        Computed once (the set is immutable): it pushes boundary states of a
        reachable inner set forward, and samplers and searches ask often.

        For ``margin <= 0`` the set lies inside the inner one and its bounds
        serve.  Otherwise each side is moved out by ``2 margin / min |∇g|``
        over 256 inner boundary states (the first-order distance between the
        levels 0 and margin, doubled for curvature).
        """
        if self._bounds is None:
            lo, hi = self.inner.bounds()
            if self.margin > 0:
                if not math.isfinite(self.margin):
                    raise ValueError(f"{self!r} is the whole space: it has no bounds")
                grad = np.linalg.norm(self.inner.gradient(self.inner.boundary_points(256)),
                                      axis=1)
                pad = 2.0 * self.margin / max(float(grad.min()), 1e-300)
                lo, hi = lo - pad, hi + pad
            self._bounds = (lo, hi)
        lo, hi = self._bounds
        return lo.copy(), hi.copy()

    def maximize(self, out: Output) -> tuple[float, FloatArray]:
        """The largest output over ``{S.level <= margin}``: the inner set's route if it has one.

        A reachable set's shifted set is the image of its base set's
        ``{g <= margin}`` and is searched so (`Set.maximize_shifted`).
        """
        if self.margin == math.inf:
            return math.inf, np.full(self.ndim, np.nan)
        found = self.inner.maximize_shifted(out, self.margin)
        return found if found is not None else maximize_output(self, out)

    def sample(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """Draw states uniformly from the set.

        The inner set's exact route where it has one (`Set.sample_shifted`:
        a reachable set pushes its base set's shifted set forward).  Else by
        rejection from balls around the inner set's `Set.anchor_points`
        (`covered_rejection`) where the set fills little of its `bounds`
        (`Set._covered_sample`), or in `bounds`.

        Parameters
        ----------
        n : int
            Number of states, ``>= 0``.
        seed : int, numpy.random.Generator or None
            Seed of the draws.

        Returns
        -------
        ndarray, shape (n, ndim)

        Raises
        ------
        RuntimeError
            If the set fills so little of its proposals that more than
            ``max(1e7, 100 n)`` of them would be needed.
        """
        found = self.inner.sample_shifted(n, self.margin, seed=seed)
        if found is not None:
            return found
        return self._covered_sample(n, seed,
                                    lambda k, rng: [self.inner.anchor_points(k, seed=rng)])

    def sample_boundary(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """Draw states on the boundary ``S.level = margin``.

        Boundary states of the inner set (`Set.boundary_points`:
        pushed-forward base-set boundary states for a reachable set) are
        moved along the gradient by Newton steps onto the shifted level; not
        uniform in surface area.

        Parameters
        ----------
        n : int
            Number of states, ``>= 0``.
        seed : int, numpy.random.Generator or None
            Seed of the samples.

        Returns
        -------
        ndarray, shape (n, ndim)

        Raises
        ------
        RuntimeError
            If ten rounds do not give n states.
        """
        n = check_count(n)
        rng = as_rng(seed)
        chunks, count = [np.empty((0, self.ndim))], 0
        for _ in range(10):
            if count >= n:
                break
            X = self.inner.boundary_points(n - count, rng)
            X = X if self.margin == 0 else self._project(X)
            chunks.append(X)
            count += len(X)
        if count < n:
            raise RuntimeError(f"found only {count} of {n} boundary states of {self!r}")
        return np.concatenate(chunks)[:n]
