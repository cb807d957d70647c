"""Samplers shared by the set types: uniform directions, balls, rejection."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.linalg
from scipy.spatial import cKDTree

from .._typing import FloatArray

__all__ = ["COVER_BELOW_FILL", "COVER_CANDIDATES", "COVER_PILOT", "covered_rejection",
           "rejection", "unit_ball", "unit_vectors"]


#: Smallest and largest batch of proposals in rejection sampling.
_MIN_BATCH = 1024
_MAX_BATCH = 2**18
#: Rejection sampling gives up when more proposals than
#: ``max(_MAX_DRAWS, _MAX_DRAWS_PER_POINT * n)`` would be needed.
_MAX_DRAWS = 10**7
_MAX_DRAWS_PER_POINT = 100
#: Candidate states the samplers of unions and shifted sets give `covered_rejection`,
#: which they use only when the set fills less than COVER_BELOW_FILL of its
#: bounds, measured on COVER_PILOT uniform draws there.
COVER_CANDIDATES = 2000
COVER_BELOW_FILL = 0.1
COVER_PILOT = 1024
#: `covered_rejection`'s first ball radius, in median distances from a
#: candidate to its nearest neighbour (whitened); its growth per retry, and
#: the number of tries (the first and `_COVER_TRIES − 1` restarts).
_COVER_RADIUS = 4.5
_COVER_GROWTH = 1.5
_COVER_TRIES = 4
#: An accepted state farther than this share of the radius from every net
#: centre says the balls may cut the set: the radius grows, the draw restarts.
_COVER_EDGE = 0.9


class _Uncovered(Exception):
    """An accepted state lies near the edge of the balls of `covered_rejection`."""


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



def covered_rejection(n: int, candidates: FloatArray, contains: Callable[[FloatArray], np.ndarray],
                      bounds: tuple[FloatArray, FloatArray], rng: np.random.Generator,
                      what: str) -> FloatArray | None:
    """``n`` states uniform in a set, by rejection from balls around candidate states in it.

    For a thin or curved set, its bounding box is mostly empty (99 % of the
    box of a union of the quarter car's forward sets over ``Ks1``), and
    rejection there costs a hundred queries per state.  Here proposals are
    uniform in the union of balls of radius ρ around a net of the
    candidates (no two centres within ρ/2; coordinates whitened by the
    candidates' covariance): a ball drawn at random, a point uniform in it,
    kept when it lies in `bounds` and then with probability ``1/c``, c the
    balls that hold it (which makes the kept points uniform on the balls'
    union within `bounds`); then kept where the set `contains` it.  The
    result is uniform on the set within `bounds` where the balls cover the
    set.  They may not: an accepted state farther than ``_COVER_EDGE·ρ``
    from every centre means the set reaches the balls' edge, so ρ grows by
    ``_COVER_GROWTH`` and the draw starts over, at most ``_COVER_TRIES − 1``
    times.  Like `bounds` itself, this is a sample's test: a sliver of the
    set that no accepted state reveals is missed.

    Parameters
    ----------
    n : int
        Number of states.
    candidates : ndarray (K, ndim)
        States in or near the set, spread over it (non-finite rows dropped).
    contains : callable
        The set's membership test of rows (N, ndim).
    bounds : (lower, upper)
        The set's box (`Set.bounds`).
    rng : numpy.random.Generator
        The draws.
    what : str
        The set, for `rejection`'s error.

    Returns
    -------
    ndarray (n, ndim) or None
        None when the candidates cannot make balls (fewer than ``2(ndim + 1)``,
        or degenerate), when the balls still reach the set's edge after the
        last try, or when they would need more proposals than `rejection`
        allows: the caller samples its bounds instead.
    """
    C = candidates[np.all(np.isfinite(candidates), axis=1)]
    ndim = C.shape[1]
    if C.shape[0] < 2 * (ndim + 1):
        return None
    centre = C.mean(axis=0)
    cov = np.atleast_2d(np.cov(C.T))
    try:
        L = np.linalg.cholesky(cov + 1e-12 * np.trace(cov) * np.eye(ndim))
    except np.linalg.LinAlgError:
        return None
    W = scipy.linalg.solve_triangular(L, (C - centre).T, lower=True).T
    spacing = float(np.median(cKDTree(W).query(W, k=2)[0][:, 1]))
    if not spacing > 0.0:
        return None
    lower, upper = bounds
    rho = _COVER_RADIUS * spacing
    for attempt in range(_COVER_TRIES):
        if attempt:
            rho *= _COVER_GROWTH
        net = cKDTree(_net(W, 0.5 * rho, rng))

        def propose(batch: int, net: cKDTree = net, rho: float = rho) -> FloatArray:
            Z = net.data[rng.integers(net.n, size=batch)] + rho * unit_ball(rng, batch, ndim)
            X = centre + Z @ L.T
            keep = np.flatnonzero(np.all((X >= lower) & (X <= upper), axis=1))
            count = np.maximum(net.query_ball_point(Z[keep], rho, return_length=True), 1)
            keep = keep[rng.random(keep.size) * count < 1.0]
            keep = keep[contains(X[keep])]
            if keep.size and net.query(Z[keep])[0].max() > _COVER_EDGE * rho:
                raise _Uncovered
            return X[keep]

        try:
            return rejection(n, ndim, propose, what)
        except _Uncovered:
            continue
        except RuntimeError:  # the balls hold the set too loosely: its bounds may not
            return None
    return None


def _net(W: FloatArray, delta: float, rng: np.random.Generator) -> FloatArray:
    """A subset of the rows of W, no two within `delta`, every row within `delta` of one."""
    tree = cKDTree(W)
    covered = np.zeros(W.shape[0], bool)
    taken = []
    for i in rng.permutation(W.shape[0]):
        if not covered[i]:
            taken.append(i)
            covered[tree.query_ball_point(W[i], delta)] = True
    return W[taken]
