"""Samplers shared by the set types: uniform directions, balls, rejection."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .._typing import FloatArray

__all__ = ["rejection", "unit_ball", "unit_vectors"]


#: Smallest and largest batch of proposals in rejection sampling.
_MIN_BATCH = 1024
_MAX_BATCH = 2**18
#: Rejection sampling gives up when more proposals than
#: ``max(_MAX_DRAWS, _MAX_DRAWS_PER_POINT * n)`` would be needed.
_MAX_DRAWS = 10**7
_MAX_DRAWS_PER_POINT = 100
def unit_vectors(rng: np.random.Generator, n: int, ndim: int) -> FloatArray:
    """``n`` points uniform on the unit sphere (normalized Gaussians)."""
    U = rng.standard_normal((n, ndim))
    return U / np.linalg.norm(U, axis=1, keepdims=True)


def unit_ball(rng: np.random.Generator, n: int, ndim: int) -> FloatArray:
    """``n`` points uniform in the unit ball: radius U^(1/ndim) makes the
    radial density proportional to ``r^(ndim-1)``."""
    radii = rng.uniform(size=(n, 1)) ** (1.0 / ndim)
    return radii * unit_vectors(rng, n, ndim)


def rejection(n: int, ndim: int, propose: Callable[[int], FloatArray], what: str) -> FloatArray:
    """Collect ``n`` accepted points from ``propose(batch)`` in batches.

    ``propose(batch)`` draws ``batch`` proposals and returns the accepted
    ones.  Batch sizes follow the acceptance rate observed so far; the
    estimate ``(accepted + 1) / (drawn + 1)`` is optimistic, so the
    RuntimeError is raised only when even it predicts too many proposals.
    """
    chunks = [np.empty((0, ndim))]
    count = drawn = 0
    budget = max(_MAX_DRAWS, _MAX_DRAWS_PER_POINT * n)
    while count < n:
        rate = (count + 1) / (drawn + 1)
        if drawn + (n - count) / rate > budget:
            raise RuntimeError(
                f"rejection sampling of {what} is hopeless: {count} of {drawn} proposals "
                f"accepted, about {(n - count) / rate:.3g} more would be needed")
        batch = int(min(_MAX_BATCH, max(_MIN_BATCH, 1.1 * (n - count) / rate)))
        accepted = propose(batch)
        chunks.append(accepted)
        count += len(accepted)
        drawn += batch
    return np.concatenate(chunks)[:n]

