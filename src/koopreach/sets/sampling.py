"""Samplers shared by the set types: uniform directions, balls, rejection."""

from __future__ import annotations

from collections.abc import Callable, Sequence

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
COVER_PILOT = 256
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


def covered_rejection(n: int, candidates: Sequence[FloatArray],
                      contains: Callable[[FloatArray], np.ndarray],
                      bounds: tuple[FloatArray, FloatArray], rng: np.random.Generator,
                      what: str) -> FloatArray | None:
    """``n`` states uniform in a set, by rejection from balls around candidate states in it.

    For a thin or curved set, its bounding box is mostly empty (99 % of the
    box of a union of the quarter car's forward sets over ``Ks1``), and
    rejection there costs a hundred queries per state.  Here proposals are
    uniform in a union of balls, in coordinates whitened by the candidates'
    covariance: for each group of candidates (a union's member, say) balls
    of one radius ρ_g, ``_COVER_RADIUS`` times the group's median spacing,
    around a net of the group (no two centres within ρ_g/2), so that a
    small member's dense candidates do not set a large one's radius.  A
    centre is drawn with probability proportional to its ball's volume, a
    point uniform in that ball, kept when it lies in `bounds` and then with
    probability ``1/c``, c the balls that hold it (which makes the kept
    points uniform on the balls' union within `bounds`); then kept where the
    set `contains` it.  The result is uniform on the set within `bounds`
    where the balls cover the set.  They may not: an accepted state farther
    than ``_COVER_EDGE·ρ_g`` from every centre of every group g means the set
    reaches the balls' edge, so every ρ_g grows by ``_COVER_GROWTH`` and the
    draw starts over, at most ``_COVER_TRIES − 1`` times.  Like `bounds`
    itself, this is a sample's test: a sliver of the set that no accepted
    state reveals is missed.

    Parameters
    ----------
    n : int
        Number of states.
    candidates : sequence of ndarray (K_g, ndim)
        Groups of states in or near the set, together spread over it
        (non-finite rows dropped).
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
        None when the candidates cannot make balls (fewer than ``2(ndim + 1)``
        in all, a group of fewer than two distinct states, or degenerate),
        when the balls still reach the set's edge after the last try, or when
        they would need more proposals than `rejection` allows: the caller
        samples its bounds instead.
    """
    groups = [C[np.all(np.isfinite(C), axis=1)] for C in candidates]
    allC = np.vstack(groups)
    ndim = allC.shape[1]
    if allC.shape[0] < 2 * (ndim + 1) or min(len(C) for C in groups) < 2:
        return None
    centre = allC.mean(axis=0)
    cov = np.atleast_2d(np.cov(allC.T))
    try:
        L = np.linalg.cholesky(cov + 1e-12 * np.trace(cov) * np.eye(ndim))
    except np.linalg.LinAlgError:
        return None
    Ws = [scipy.linalg.solve_triangular(L, (C - centre).T, lower=True).T for C in groups]
    rho = np.array([_COVER_RADIUS * float(np.median(cKDTree(W).query(W, k=2)[0][:, 1]))
                    for W in Ws])
    if not np.all(rho > 0.0):
        return None
    for attempt in range(_COVER_TRIES):
        if attempt:
            rho = rho * _COVER_GROWTH
        nets = [cKDTree(_net(W, 0.5 * r, rng)) for W, r in zip(Ws, rho, strict=True)]
        try:
            return rejection(n, ndim, _ball_proposals(nets, rho, centre, L, bounds, contains,
                                                      rng), what)
        except _Uncovered:
            continue
        except RuntimeError:  # the balls hold the set too loosely: its bounds may not
            return None
    return None


def _ball_proposals(nets: list[cKDTree], rho: FloatArray, centre: FloatArray, L: FloatArray,
                    bounds: tuple[FloatArray, FloatArray],
                    contains: Callable[[FloatArray], np.ndarray], rng: np.random.Generator
                    ) -> Callable[[int], FloatArray]:
    """`covered_rejection`'s ``propose(batch)`` over the balls of radius rho[g] around nets[g]."""
    ndim = centre.size
    sizes = np.array([net.n for net in nets])
    share = sizes * rho ** ndim  # each group's balls' total volume
    share = share / share.sum()
    lower, upper = bounds

    def propose(batch: int) -> FloatArray:
        g = rng.choice(len(nets), size=batch, p=share)
        Z = np.empty((batch, ndim))
        for k, net in enumerate(nets):
            rows = np.flatnonzero(g == k)
            Z[rows] = net.data[rng.integers(net.n, size=rows.size)] \
                + rho[k] * unit_ball(rng, rows.size, ndim)
        X = centre + Z @ L.T
        keep = np.flatnonzero(np.all((X >= lower) & (X <= upper), axis=1))
        count = sum(net.query_ball_point(Z[keep], r, return_length=True)
                    for net, r in zip(nets, rho, strict=True))
        keep = keep[rng.random(keep.size) * np.maximum(count, 1) < 1.0]
        keep = keep[contains(X[keep])]
        inner = np.zeros(keep.size, bool)
        for net, r in zip(nets, rho, strict=True):
            inner |= net.query(Z[keep])[0] <= _COVER_EDGE * r
        if not inner.all():
            raise _Uncovered
        return X[keep]

    return propose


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
