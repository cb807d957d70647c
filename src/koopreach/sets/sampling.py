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
#: `covered_rejection`'s ball radius, in median distances from a candidate to
#: its nearest neighbour (whitened), and its edge: an accepted state farther
#: than ``_COVER_EDGE`` radii from every centre makes a centre of a new layer
#: of balls, at most ``_COVER_LAYERS`` of them.
_COVER_RADIUS = 2.5
_COVER_EDGE = 0.8
_COVER_SCOUTS = 32
_COVER_LAYERS = 40
#: Each step of its intensity aims at this many times the states still wanted
#: (a few too many are drawn; too few cost a small further step).
_COVER_STEP = 1.03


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
                      bounds: tuple[FloatArray, FloatArray], rng: np.random.Generator
                      ) -> FloatArray | None:
    """``n`` states uniform in a set, by rejection from balls around candidate states in it.

    For a thin or curved set, its bounding box is mostly empty (99 % of the
    box of a union of the quarter car's forward sets over ``Ks1``), and
    rejection there costs a hundred queries per state.  Here proposals come
    from balls around the candidates, in coordinates whitened by their
    covariance: each group of candidates (a union's member, say) gets balls
    of one radius ρ_g, ``_COVER_RADIUS`` times the group's median spacing,
    so that a small member's dense candidates do not set a large one's.

    The proposals are a Poisson process of one intensity λ on the balls'
    union: each ball B draws Poisson(λ|B|) points uniform in it, and a point
    is kept only by the ball nearest to it in the distance ``‖z − c‖/ρ``,
    which holds it whenever any ball does.  Thinned by `bounds` and by the
    set's `contains`, they are a Poisson process of intensity λ on the set
    within the balls: given their number, independent and uniform there.
    λ grows in steps until ``n`` are kept; ``n`` of them, at random, are
    returned.

    The balls may not cover the set.  An accepted state farther than
    ``_COVER_EDGE·ρ`` from every centre says the set reaches past them: such
    states become the centres of a new layer of balls, which draws at the λ
    reached so far and keeps only points outside the earlier layers (so the
    intensity stays λ on the grown union), at most ``_COVER_LAYERS`` times.
    Like `bounds` itself, this is a sample's test: a part of the set that no
    accepted state reveals is missed.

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

    Returns
    -------
    ndarray (n, ndim) or None
        None when the candidates cannot make balls (fewer than ``2(ndim + 1)``
        in all, a group of fewer than two distinct states, or degenerate),
        when the set still reaches past the last layer, or when the balls
        would need more proposals than `rejection` allows: the caller samples
        its bounds instead.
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
    lower, upper = bounds
    layers = [_Balls(Ws, rho)]
    kept: list[FloatArray] = [np.empty((0, ndim))]
    budget = max(_MAX_DRAWS, _MAX_DRAWS_PER_POINT * n)
    lam = drawn = count = 0

    def draw(k: int, intensity: float, scout: float = 1.0) -> FloatArray:
        """Layer k's accepted states (whitened) at ``scout·intensity``, outside the earlier
        layers; each kept with probability 1/scout (a Poisson process of `intensity`)."""
        nonlocal drawn, count
        proposals = rng.poisson(scout * intensity * layers[k].volume)
        drawn += proposals
        Z = layers[k].propose(rng, proposals)
        for earlier in layers[:k]:
            Z = Z[earlier.distance(Z)[0] > 1.0]
        X = centre + Z @ L.T
        inside = np.flatnonzero(np.all((X >= lower) & (X <= upper), axis=1))
        inside = inside[contains(X[inside])]
        keep = inside[rng.random(inside.size) * scout < 1.0]
        kept.append(X[keep])
        count += keep.size
        return Z[inside]

    def edge(Z: FloatArray) -> dict[int, FloatArray]:
        """States of Z past ``_COVER_EDGE`` radii from every centre, by their nearest group."""
        r, g = np.full(Z.shape[0], np.inf), np.zeros(Z.shape[0], int)
        for balls in layers:
            rb, gb = balls.distance(Z)
            closer = rb < r
            r[closer], g[closer] = rb[closer], gb[closer]
        far = r > _COVER_EDGE
        return {k: Z[far & (g == k)] for k in np.unique(g[far])}

    while count < n:
        total = sum(balls.volume for balls in layers)
        rate = (count + 1) / (lam * total + 1)  # accepted per proposal, optimistic
        if drawn + (n - count) / rate > budget:
            return None
        step = min(_MAX_BATCH, max(_MIN_BATCH, _COVER_STEP * (n - count) / rate)) / total
        new = np.vstack([draw(k, step) for k in range(len(layers))])
        lam += step
        past = edge(new)
        while past:
            if len(layers) + len(past) > _COVER_LAYERS:
                return None
            found = []
            for g, Z in past.items():  # a layer per group, scouted at its balls' size
                layers.append(_Balls([Z if k == g else Z[:0] for k in range(len(Ws))], rho))
                scout = max(1.0, _COVER_SCOUTS / (lam * rho[g] ** ndim))
                found.append(draw(len(layers) - 1, lam, scout))
            past = edge(np.vstack(found))
    X = np.concatenate(kept)
    return X[rng.permutation(X.shape[0])[:n]]


class _Balls:
    """One layer of `covered_rejection`'s balls: centres per group, one radius per group."""

    def __init__(self, centres: Sequence[FloatArray], rho: FloatArray) -> None:
        self.trees = [cKDTree(C) for C in centres]
        self.rho = rho
        self.share = np.array([len(C) for C in centres]) * rho ** centres[0].shape[1]
        self.volume = float(self.share.sum())  # in units of the unit ball's volume
        self.share = self.share / self.volume

    def distance(self, Z: FloatArray) -> tuple[FloatArray, np.ndarray]:
        """Each row's least ``‖z − c‖/ρ`` over the centres (inf past 1) and its group."""
        r, g, _ = self._nearest(Z)
        return r, g

    def _nearest(self, Z: FloatArray) -> tuple[FloatArray, np.ndarray, np.ndarray]:
        """`distance`, with the index of the nearest centre in its group."""
        r = np.full((len(self.trees), Z.shape[0]), np.inf)
        j = np.zeros((len(self.trees), Z.shape[0]), int)
        for k, tree in enumerate(self.trees):
            if tree.n and Z.shape[0]:
                d, j[k] = tree.query(Z, distance_upper_bound=self.rho[k] * (1 + 1e-12))
                r[k] = d / self.rho[k]
        g = r.argmin(axis=0)
        rows = np.arange(Z.shape[0])
        return r[g, rows], g, j[g, rows]

    def propose(self, rng: np.random.Generator, count: int) -> FloatArray:
        """`count` draws from the balls by volume, each kept by its nearest ball only:
        uniform on their union."""
        ndim = self.trees[0].m
        g = rng.choice(len(self.trees), size=count, p=self.share)
        i = np.zeros(count, int)
        Z = np.empty((count, ndim))
        for k, tree in enumerate(self.trees):
            rows = np.flatnonzero(g == k)
            if rows.size:
                i[rows] = rng.integers(tree.n, size=rows.size)
                Z[rows] = tree.data[i[rows]] + self.rho[k] * unit_ball(rng, rows.size, ndim)
        _, near, j = self._nearest(Z)
        return Z[(near == g) & (j == i)]
