r"""Envelopes of a car's responses to uncertain road bumps.

An uncertain bump (`BumpEvents`: heights, lengths and speeds, each a number
or a `koopreach.Interval`) is a family of initial states of the composed
car-and-road system of `koopreach.road_car`: the car at rest, the road
generator in the bump's state.  The envelope of an output y over the family
is, at each time t, the largest and smallest value of ``y(s_t(x0))`` over the
events' initial states x0.

`reach_envelope` computes it from the Koopman flow map: the eigenfunctions
are fitted once, for a full-dimensional box around the events
(`BumpEvents.fit_set`; the events themselves are a two-parameter family, the
car at rest, and the flow preserves dimension, so no full-dimensional set
consists of events only), and at each t the output is maximized over the
events' coordinates (h, T) through `ReachableSet.pushforward`: the best local
maxima of a grid of events, then a few rounds of a batched quadratic-model
trust-region search (`_maximize`).  The values are attained by events, so up
to the fit's error they lie inside the exact envelope, which they approach
from inside as the search converges.  `smallest_design` bisects a design
parameter on such envelopes.

`monte_carlo_envelope` is the reference: many events drawn uniformly in
(h, L, v), integrated in batches by DOP853 (`koopreach.koopman.flow.flow`).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import control as ct
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._warnings import AccuracyWarning
from ..estimator.parameters import Interval
from ..estimator.reach import KoopmanReach
from ..estimator.reachable_set import ReachableSet
from ..koopman.flow import flow
from ..sets.convex import Box
from ..systems.dynamics import vector_field
from ..systems.road import BumpRoad, RoadOutput, road_outputs

__all__ = ["BumpEvents", "Envelope", "smallest_design", "monte_carlo_envelope", "reach_envelope"]

FloatArray = NDArray[np.float64]

#: Grid of events per uncertain coordinate that starts the search.
N_GRID = 13
#: Local maxima of the start grid searched from, per output and side.
N_STARTS = 3
#: Rounds of the quadratic-model search, and the largest factor by which its
#: trust region (in coordinates scaled to the unit box) shrinks in one round.
N_ROUNDS = 5
SHRINK = 0.1
#: Events per DOP853 batch in `monte_carlo_envelope` (memory: ~13 arrays of
#: nstates × batch floats inside the solver).
MC_BATCH = 20000
#: Check events of `reach_envelope` and the threshold of its forward check
#: (relative to each output's largest magnitude).
N_CHECK = 32
CHECK_TOL = 1e-3
#: Padding of the fit region around the check trajectories (relative to their extent).
REGION_PAD = 0.25
#: `KoopmanReach` tolerance of its pullback-based check, set out of the way
#: (see `reach_envelope`).
_PULLBACK_TOL = 1e6


def _range(x: float | Interval, name: str, unit: str) -> tuple[float, float]:
    """``(lo, hi)`` of a number or an `Interval`, or ValueError naming `name`."""
    if isinstance(x, Interval):
        return x.lo, x.hi
    if isinstance(x, bool):
        raise ValueError(f"{name} must be a number ({unit}) or a koopreach.Interval, got {x!r}")
    try:
        v = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number ({unit}) or a koopreach.Interval, "
                         f"got {x!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite ({unit}), got {x!r}")
    return v, v


@dataclass(frozen=True)
class BumpEvents:
    """An uncertain bump: heights, lengths and speeds, each a number or an interval.

    The composed system of `koopreach.road_car` starts with the car at rest
    on the road and the generator in the bump's initial state.  That state
    depends on the event through ``(h, T = L/v)`` only, so the events'
    coordinates are the box `box` in ``(h, T)``: T ranges over
    ``[L_lo / v_hi, L_hi / v_lo]``, every value of which some (L, v) of the
    event box attains.

    Parameters
    ----------
    road : BumpRoad
        The generator.
    h : float or Interval
        Bump height (m), ``>= 0``.
    L : float or Interval
        Bump length (m), ``> 0``.
    v : float or Interval
        Speed (m/s), ``> 0``.
    car_states : int
        Number of car states ahead of the road's in the composed system
        (default 4, the quarter car).

    Raises
    ------
    ValueError
        As `BumpRoad.check`, naming the argument, for any corner of the
        event box: a negative height, a speed or length that is not
        positive, a duration L/v the generator's poles do not produce.
    """

    road: BumpRoad
    h: float | Interval
    L: float | Interval
    v: float | Interval
    car_states: int = 4

    def __post_init__(self) -> None:
        if not isinstance(self.road, BumpRoad):
            raise TypeError(f"road must be a BumpRoad, got {type(self.road).__name__}")
        if isinstance(self.car_states, bool) or not isinstance(self.car_states, int) \
                or self.car_states < 1:
            raise ValueError(f"car_states must be a positive integer, got {self.car_states!r}")
        ranges = [_range(self.h, "h", "m"), _range(self.L, "L", "m"),
                  _range(self.v, "v", "m/s")]
        corners = np.array(np.meshgrid(*ranges, indexing="ij")).reshape(3, -1)
        self.road.check(*corners)

    @cached_property
    def ranges(self) -> FloatArray:
        """Rows ``(lo, hi)`` of h (m), L (m) and v (m/s), shape (3, 2)."""
        return np.array([_range(self.h, "h", "m"), _range(self.L, "L", "m"),
                         _range(self.v, "v", "m/s")])

    @cached_property
    def box(self) -> FloatArray:
        """Rows ``(lo, hi)`` of the event coordinates h (m) and T (s), shape (2, 2)."""
        (h0, h1), (L0, L1), (v0, v1) = self.ranges
        return np.array([[h0, h1], [L0 / v1, L1 / v0]])

    @property
    def ndim(self) -> int:
        """State dimension of the composed system."""
        return self.car_states + self.road.nstates

    def states(self, Q: ArrayLike) -> FloatArray:
        """Initial states of the composed system at event coordinates (h, T).

        Parameters
        ----------
        Q : array_like, shape (N, 2)
            Heights (m) and durations (s), inside `box`.

        Returns
        -------
        ndarray, shape (N, ndim)
            Car at rest, generator in the bump's initial state.
        """
        Q = np.atleast_2d(np.asarray(Q, dtype=float))
        X = np.zeros((Q.shape[0], self.ndim))
        X[:, self.car_states:] = self.road.coefficients(Q[:, 0], Q[:, 1])
        return X

    def sample(self, n: int, seed: int | np.random.Generator | None = 0) -> FloatArray:
        """Draw events uniformly in (h, L, v); return their coordinates (h, T).

        Parameters
        ----------
        n : int
            Number of events, ``>= 0``.
        seed : int, Generator or None
            Seed of `numpy.random.default_rng`.

        Returns
        -------
        ndarray, shape (n, 2)
            Heights (m) and durations L/v (s).
        """
        rng = np.random.default_rng(seed)
        P = rng.uniform(self.ranges[:, 0], self.ranges[:, 1], size=(int(n), 3))
        return np.column_stack([P[:, 0], P[:, 1] / P[:, 2]])

    def fit_set(self, car_margin: float = 0.25, road_margin: float = 0.1) -> Box:
        """A full-dimensional box of composed states around the events.

        The base set of `reach_envelope`'s Koopman query (the events
        themselves are not full-dimensional).

        Generator coordinates: the events' range, padded by `road_margin`
        of it; car coordinates: ``±car_margin`` times the largest height (m)
        and, for the velocities, that height over the shortest duration (m/s).

        Parameters
        ----------
        car_margin, road_margin : float
            Relative margins, ``> 0``.

        Returns
        -------
        Box
        """
        if not (car_margin > 0 and road_margin > 0):
            raise ValueError(f"margins must be positive, got car_margin={car_margin!r}, "
                             f"road_margin={road_margin!r}")
        (h0, h1), (T0, T1) = self.box
        if h1 <= 0:
            raise ValueError("h: the events are all flat road (largest height 0 m)")
        Ts = np.linspace(T0, T1, 201)
        C = np.vstack([self.road.coefficients(np.full(Ts.size, hh), Ts) for hh in (h0, h1)])
        lo, hi = C.min(axis=0), C.max(axis=0)
        pad = road_margin * np.maximum(hi - lo, 1e-3 * h1)
        car = np.resize([h1, h1 / T0], self.car_states)
        return Box(np.concatenate([-car_margin * car, lo - pad]),
                   np.concatenate([car_margin * car, hi + pad]))


@dataclass(frozen=True)
class Envelope:
    """Largest and smallest values of outputs over a family of events, over time.

    Attributes
    ----------
    times : ndarray, shape (T,)
        Times (s).
    names : tuple of str
        Output names.
    units : tuple of str
        Output units.
    lower, upper : ndarray, shape (T, m)
        Smallest and largest value of each output at each time.
    argmin, argmax : ndarray, shape (T, m, 2) or None
        Event coordinates (h m, T s) attaining them.
    n_events : int
        Number of events simulated (Monte Carlo) or evaluated at each time
        (Koopman).
    check_error : float or None
        `reach_envelope`'s forward check: largest difference between the
        Koopman flow map and DOP853 on the check events, relative to each
        output's largest magnitude.
    """

    times: FloatArray
    names: tuple[str, ...]
    units: tuple[str, ...]
    lower: FloatArray
    upper: FloatArray
    argmin: FloatArray | None = field(default=None, repr=False)
    argmax: FloatArray | None = field(default=None, repr=False)
    n_events: int = 0
    check_error: float | None = None

    def index(self, name: str) -> int:
        """Column of output `name`."""
        if name not in self.names:
            raise ValueError(f"unknown output {name!r}; known: {list(self.names)}")
        return self.names.index(name)

    def scale(self) -> FloatArray:
        """Largest magnitude of each output's envelope over time, shape (m,)."""
        return np.maximum(np.abs(self.lower).max(axis=0), np.abs(self.upper).max(axis=0))

    def compare(self, reference: Envelope) -> dict[str, FloatArray]:
        """Differences to a reference envelope, relative to its `scale`.

        Returns
        -------
        dict
            ``"error"``: largest ``|self − reference|`` over time and both
            sides, per output; ``"inside"``: largest amount by which this
            envelope lies inside the reference (``reference.upper −
            self.upper`` or ``self.lower − reference.lower``), per output
            (negative when it is outside everywhere).  Shape (m,) each.
        """
        if reference.names != self.names or reference.times.shape != self.times.shape \
                or not np.allclose(reference.times, self.times):
            raise ValueError("the envelopes must have the same outputs and times")
        s = np.maximum(reference.scale(), 1e-300)
        err = np.maximum(np.abs(self.upper - reference.upper).max(axis=0),
                         np.abs(self.lower - reference.lower).max(axis=0)) / s
        inside = np.maximum((reference.upper - self.upper).max(axis=0),
                            (self.lower - reference.lower).max(axis=0)) / s
        return {"error": err, "inside": inside}


def _times(t: float | Sequence[float]) -> FloatArray:
    ts = np.atleast_1d(np.asarray(t, dtype=float))
    if ts.ndim != 1 or ts.size < 1 or not np.all(np.isfinite(ts)) or np.any(ts < 0) \
            or np.any(np.diff(ts) <= 0):
        raise ValueError(f"t must be increasing non-negative times (s), got {t!r}")
    return ts


def _outputs(sys: ct.NonlinearIOSystem, outputs: Sequence[RoadOutput] | None,
             params: Mapping[str, float] | None) -> tuple[RoadOutput, ...]:
    outs = road_outputs(sys, params) if outputs is None else tuple(outputs)
    if not outs or not all(isinstance(o, RoadOutput) for o in outs):
        raise TypeError("outputs must be a non-empty sequence of RoadOutput")
    return outs


def _scaled_box(events: BumpEvents) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The uncertain coordinates: mask, lower ends and widths of the (h, T) box."""
    lo, hi = events.box[:, 0], events.box[:, 1]
    free = hi > lo * (1 + 1e-12) + 1e-300
    return free, lo, np.where(free, hi - lo, 0.0)


def _quadratic_terms(U: FloatArray) -> FloatArray:
    """Monomials 1, u_i, u_i u_j (i <= j) of rows U (..., d): shape (..., K)."""
    d = U.shape[-1]
    cols = [np.ones(U.shape[:-1])] + [U[..., i] for i in range(d)]
    cols += [U[..., i] * U[..., j] for i in range(d) for j in range(i, d)]
    return np.stack(cols, axis=-1)


def _maximize(values: Callable[[FloatArray], FloatArray], U0: FloatArray, F0: FloatArray
              ) -> tuple[FloatArray, FloatArray]:
    """Maximize J objectives over the unit box [0, 1]^d, batched, from starts U0.

    ``values(U)`` takes points U (J, P, d) — P points per objective — and
    returns their objective values (J, P) (−inf where undefined).  Each
    round evaluates, in one call, a 3^d stencil of half-width δ around the
    current best point of every objective and the maximizer of the previous
    round's model; it fits a quadratic to the stencil by least squares and
    maximizes it on a fine grid of the stencil's box ``[u ± δ] ∩ [0, 1]^d``;
    δ becomes twice the last move (the best point's, or the model's
    proposal), within ``[SHRINK δ, δ]``.

    Returns
    -------
    U, F : ndarray, shapes (J, d) and (J,)
        The best points found and their values (never worse than the starts).
    """
    J, d = U0.shape
    U, F = U0.copy(), F0.copy()
    if d == 0:
        return U, F
    stencil = np.array(np.meshgrid(*[[-1.0, 0.0, 1.0]] * d, indexing="ij")).reshape(d, -1).T
    fine = np.array(np.meshgrid(*[np.linspace(-1.0, 1.0, 41 if d <= 2 else 11)] * d,
                                indexing="ij")).reshape(d, -1).T
    delta = np.full(J, 0.5 / (N_GRID - 1))
    cand = U.copy()
    rows = np.arange(J)
    for _ in range(N_ROUNDS + 1):
        S = np.concatenate([np.clip(U[:, None, :] + delta[:, None, None] * stencil, 0.0, 1.0),
                            cand[:, None, :]], axis=1)  # (J, 3^d + 1, d)
        FS = values(S)
        allU = np.concatenate([S, U[:, None, :]], axis=1)
        allF = np.concatenate([FS, F[:, None]], axis=1)
        k = np.argmax(allF, axis=1)
        center = U
        U, F = allU[rows, k], allF[rows, k]
        # Quadratic model of the stencil in local coordinates (u - center) / δ.
        local = (S[:, :-1] - center[:, None, :]) / delta[:, None, None]
        A = _quadratic_terms(local)
        G = np.clip(center[:, None, :] + delta[:, None, None] * fine, 0.0, 1.0)
        M = _quadratic_terms((G - center[:, None, :]) / delta[:, None, None])
        ok = np.isfinite(FS[:, :-1])
        cand = U.copy()
        for j in range(J):
            if ok[j].sum() >= A.shape[2]:
                coef = np.linalg.lstsq(A[j, ok[j]], FS[j, :-1][ok[j]], rcond=None)[0]
                cand[j] = G[j, int(np.argmax(M[j] @ coef))]
        # Trust region: twice the last move (or the model's proposed one),
        # between SHRINK and 1 times the current size.
        move = np.maximum(np.abs(U - center).max(axis=1), np.abs(cand - U).max(axis=1))
        delta = np.clip(2.0 * move, SHRINK * delta, delta)
    return U, F


def _extremes(R: ReachableSet, events: BumpEvents, outputs: Sequence[RoadOutput],
              n_grid: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Smallest and largest output values over the events at R's time.

    Returns ``(lower, upper, argmin, argmax)``: shapes (m,), (m,), (m, 2), (m, 2).
    """
    free, lo, width = _scaled_box(events)
    d = int(free.sum())
    m = len(outputs)

    def coords(U: FloatArray) -> FloatArray:
        Q = np.broadcast_to(lo, U.shape[:-1] + (2,)).copy()
        Q[..., free] += U * width[free]
        return Q

    def evaluate(U: FloatArray) -> FloatArray:
        """Signed values (J = 2m, P): rows 0..m-1 maximize y, rows m..2m-1 maximize −y."""
        J, P, _ = U.shape
        X, ok = R.pushforward(events.states(coords(U).reshape(-1, 2)))
        Y = np.stack([o(X) for o in outputs])  # (m, J P)
        Y = np.where(ok, Y, np.nan).reshape(m, J, P)
        rows = np.arange(J)
        signed = np.where(rows[:, None] < m, Y[rows % m, rows], -Y[rows % m, rows])
        return np.where(np.isfinite(signed), signed, -np.inf)

    grid = np.array(np.meshgrid(*[np.linspace(0.0, 1.0, n_grid)] * d,
                                indexing="ij")).reshape(d, -1).T if d else np.zeros((1, 0))
    F = evaluate(np.broadcast_to(grid, (2 * m,) + grid.shape))
    if not np.all(np.isfinite(F).any(axis=1)):
        raise RuntimeError(f"the flow map of {R!r} failed on every event of the start grid")
    J = 2 * m
    starts = _grid_maxima(F, n_grid, d)  # (J, N_STARTS) grid indices
    U0 = grid[starts].reshape(J * N_STARTS, d)
    F0 = np.take_along_axis(F, starts, axis=1).reshape(-1)

    def evaluate_starts(U: FloatArray) -> FloatArray:
        """`evaluate` for N_STARTS searches per objective (rows grouped by objective)."""
        P = U.shape[1]
        V = evaluate(U.reshape(J, N_STARTS * P, d))
        return V.reshape(J * N_STARTS, P)

    U, F = _maximize(evaluate_starts, U0, F0)
    best = np.argmax(F.reshape(J, N_STARTS), axis=1)
    U = U.reshape(J, N_STARTS, d)[np.arange(J), best]
    F = F.reshape(J, N_STARTS)[np.arange(J), best]
    Q = coords(U)
    return -F[m:], F[:m], Q[m:], Q[:m]


def _grid_maxima(F: FloatArray, n_grid: int, d: int) -> NDArray[np.int64]:
    """Indices of the N_STARTS best local maxima of each row of F on the start grid.

    F (J, n_grid^d): values on the grid (C order).  A point is a local
    maximum when no neighbour (3^d − 1 of them) is larger; rows with fewer
    local maxima are filled with their best points.
    """
    J = F.shape[0]
    if d == 0:
        return np.zeros((J, N_STARTS), dtype=np.int64)
    G = F.reshape((J,) + (n_grid,) * d)
    padded = np.pad(G, [(0, 0)] + [(1, 1)] * d, constant_values=-np.inf)
    is_max = np.ones_like(G, dtype=bool)
    for shift in np.ndindex(*(3,) * d):
        window = tuple([slice(None)] + [slice(s, s + n_grid) for s in shift])
        is_max &= G >= padded[window]
    score = np.where(is_max.reshape(J, -1), F, -np.inf)
    order = np.argsort(-score, axis=1, kind="stable")[:, :N_STARTS]
    fallback = np.argsort(-F, axis=1, kind="stable")[:, :N_STARTS]
    found = np.isfinite(np.take_along_axis(score, order, axis=1))
    return np.where(found, order, fallback)


def _corners_and_sample(events: BumpEvents, n: int, seed: int) -> FloatArray:
    """Event coordinates: the corners and centre of the (h, T) box, then random events."""
    (h0, h1), (T0, T1) = events.box
    fixed = np.array([[a, b] for a in (h0, h1) for b in (T0, T1)] + [[(h0 + h1) / 2,
                                                                      (T0 + T1) / 2]])
    return np.vstack([fixed, events.sample(max(n - len(fixed), 0), seed=seed)])


def reach_envelope(sys: ct.NonlinearIOSystem, events: BumpEvents, t: float | Sequence[float],
                   outputs: Sequence[RoadOutput] | None = None,
                   params: Mapping[str, float] | None = None, *, degree: int = 3,
                   n_trajectories: int = 300, n_grid: int = N_GRID, n_check: int = N_CHECK,
                   check_tol: float = CHECK_TOL, seed: int = 0) -> Envelope:
    """Envelopes of outputs over uncertain bumps, from the Koopman flow map.

    Steps: (1) `n_check` events (the corners and centre of the (h, T) box
    and random ones) are integrated by DOP853 (rtol 1e-10): their extent,
    with the fit set's, padded by 25 %, is the region the eigenfunctions are
    fitted on (`KoopmanReach` with ``region``); (2) ``KoopmanReach.forward``
    of `BumpEvents.fit_set` gives the flow maps at all t; (3) the same
    events pushed forward are compared with their DOP853 trajectories, and
    `koopreach.AccuracyWarning` is issued when the largest difference of an
    output exceeds `check_tol` times the output's largest magnitude; (4) at
    each t each output is maximized and minimized over the events (`_maximize`).

    `KoopmanReach`'s own accuracy check pulls states back in time, which the
    generator's fast poles make meaningless (a pole at −600 1/s amplifies
    rounding by e^{600 t}); its tolerance is set so that it does not steer
    the fit, and the forward check (3) replaces it.

    Parameters
    ----------
    sys : control.NonlinearIOSystem
        The composed system of `koopreach.road_car`.
    events : BumpEvents
        The uncertain bump.
    t : float or array_like
        Increasing times (s), ``>= 0``.
    outputs : sequence of RoadOutput, optional
        Default `koopreach.road_outputs` (suspension travel, tyre load,
        body acceleration).
    params : dict, optional
        Parameter overrides (e.g. ``{"C": 600.0}``), for the fit and the
        default outputs.
    degree : int
        Degree of the eigenfunctions' polynomial basis (default 3).
    n_trajectories : int
        Trajectories from the fit set (`KoopmanReach`; default 300).
    n_grid : int
        Events per uncertain coordinate of the start grid (default 13).
    n_check : int
        Events of the region estimate and the forward check (default 32).
    check_tol : float
        Threshold of the forward check, relative to each output's largest
        magnitude (default 1e-3).
    seed : int
        Seed of the random check events and of the fit.

    Returns
    -------
    Envelope
        ``n_events``: events evaluated at each time; ``check_error``: the
        forward check's largest relative output error.

    Raises
    ------
    ValueError
        If the events do not match `sys` or an argument is invalid.
    """
    ts = _times(t)
    if events.ndim != sys.nstates:
        raise ValueError(f"events have {events.ndim} states, sys {sys.nstates}")
    if not isinstance(n_grid, int) or n_grid < 3:
        raise ValueError(f"n_grid must be an integer >= 3, got {n_grid!r}")
    if not isinstance(n_check, int) or n_check < 5:
        raise ValueError(f"n_check must be an integer >= 5, got {n_check!r}")
    if not check_tol > 0:
        raise ValueError(f"check_tol must be positive, got {check_tol!r}")
    outs = _outputs(sys, outputs, params)
    S = events.fit_set()
    # (1) reference trajectories of the check events, and the fit region
    Qc = _corners_and_sample(events, n_check, seed)
    grid = np.union1d(ts, [0.0])
    ref = flow(vector_field(sys, params=params), events.states(Qc).T, grid,
               rtol=1e-10, atol=1e-14).transpose(2, 1, 0)  # (T, N, n)
    lo = np.minimum(ref.min(axis=(0, 1)), S.lower)
    hi = np.maximum(ref.max(axis=(0, 1)), S.upper)
    region = Box(lo - REGION_PAD * (hi - lo), hi + REGION_PAD * (hi - lo))
    # (2) the fit; see the docstring for the tolerance
    reach = KoopmanReach(sys, params=params, degree=degree, region=region,
                         tol=_PULLBACK_TOL, n_trajectories=n_trajectories, seed=seed)
    with np.errstate(over="ignore", invalid="ignore"):  # the pullback check overflows
        sets = reach.forward(S, ts)
    # (3) forward check
    ref = ref[np.searchsorted(grid, ts)]
    X0c = events.states(Qc)
    scale = np.zeros(len(outs))
    worst = np.zeros(len(outs))
    for k, R in enumerate(sets):
        X, ok = R.pushforward(X0c)
        Yk = np.stack([o(X) for o in outs])
        Yr = np.stack([o(ref[k]) for o in outs])
        scale = np.maximum(scale, np.abs(Yr).max(axis=1))
        worst = np.maximum(worst, np.where(ok, np.abs(Yk - Yr), np.inf).max(axis=1))
    check = float(np.max(worst / np.maximum(scale, 1e-300)))
    if not check <= check_tol:
        warnings.warn(
            f"the Koopman flow map differs from DOP853 on {n_check} check events by up to "
            f"{check:.2e} of an output's largest magnitude (threshold {check_tol:.1e}); raise "
            "degree or n_trajectories, or narrow the event box (see docs/limitations.md)",
            AccuracyWarning, stacklevel=2)
    # (4) extremes at each time
    rows = [_extremes(R, events, outs, n_grid) for R in sets]
    lower, upper, amin, amax = (np.array(a) for a in zip(*rows, strict=True))
    d = int(_scaled_box(events)[0].sum())
    n_eval = n_grid**d + (N_ROUNDS + 1) * (3**d + 1) * 2 * len(outs) * N_STARTS if d else 1
    return Envelope(ts, tuple(o.name for o in outs), tuple(o.unit for o in outs), lower, upper,
                    amin, amax, n_eval, check)


def monte_carlo_envelope(sys: ct.NonlinearIOSystem, events: BumpEvents,
                         t: float | Sequence[float], n: int = 100_000,
                         outputs: Sequence[RoadOutput] | None = None,
                         params: Mapping[str, float] | None = None, *, seed: int = 0,
                         coords: ArrayLike | None = None, rtol: float = 1e-8,
                         atol: float = 1e-12, batch: int = MC_BATCH) -> Envelope:
    """Envelopes of outputs over n random bumps, each simulated by DOP853.

    Events are drawn uniformly in (h, L, v) and integrated in batches of
    `batch` with `koopreach.koopman.flow.flow`.

    Parameters
    ----------
    sys : control.NonlinearIOSystem
        The composed system of `koopreach.road_car`.
    events : BumpEvents
        The uncertain bump.
    t : float or array_like
        Increasing times (s) starting at 0.
    n : int
        Number of events (default 10⁵).
    outputs : sequence of RoadOutput, optional
        Default `koopreach.road_outputs`.
    params : dict, optional
        Parameter overrides.
    seed : int
        Seed of the events.
    coords : array_like, shape (N, 2), optional
        Simulate these events (h m, T s; e.g. a grid of `BumpEvents.box`)
        instead of n random ones.
    rtol, atol : float
        DOP853 tolerances (defaults 1e-8, 1e-12 m).
    batch : int
        Events per integration.

    Returns
    -------
    Envelope
        With ``argmin``/``argmax`` the coordinates (h, T) of the extreme events.
    """
    ts = _times(t)
    if ts[0] != 0.0:
        raise ValueError(f"t must start at 0, got {ts[0]!r}")
    if events.ndim != sys.nstates:
        raise ValueError(f"events have {events.ndim} states, sys {sys.nstates}")
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be a positive integer, got {batch!r}")
    outs = _outputs(sys, outputs, params)
    field_ = vector_field(sys, params=params)
    if coords is None:
        Q = events.sample(n, seed=seed)
    else:
        Q = np.atleast_2d(np.asarray(coords, dtype=float))
        lo, hi = events.box[:, 0], events.box[:, 1]
        if Q.ndim != 2 or Q.shape[1] != 2 or np.any(Q < lo * (1 - 1e-12)) \
                or np.any(Q > hi * (1 + 1e-12)):
            raise ValueError(f"coords must be events (h, T) of shape (N, 2) inside the box "
                             f"{events.box.tolist()}")
        n = Q.shape[0]
    m, T = len(outs), ts.size
    lower, upper = np.full((T, m), np.inf), np.full((T, m), -np.inf)
    amin, amax = np.zeros((T, m, 2)), np.zeros((T, m, 2))
    for start in range(0, n, batch):
        Qb = Q[start:start + batch]
        traj = flow(field_, events.states(Qb).T, ts, rtol=rtol, atol=atol)  # (n, N, T)
        X = traj.transpose(2, 1, 0).reshape(-1, sys.nstates)
        Y = np.stack([o(X) for o in outs], axis=-1).reshape(T, Qb.shape[0], m)
        kmin, kmax = Y.argmin(axis=1), Y.argmax(axis=1)
        ymin = np.take_along_axis(Y, kmin[:, None, :], axis=1)[:, 0]
        ymax = np.take_along_axis(Y, kmax[:, None, :], axis=1)[:, 0]
        better_min, better_max = ymin < lower, ymax > upper
        lower = np.where(better_min, ymin, lower)
        upper = np.where(better_max, ymax, upper)
        amin = np.where(better_min[..., None], Qb[kmin], amin)
        amax = np.where(better_max[..., None], Qb[kmax], amax)
    return Envelope(ts, tuple(o.name for o in outs), tuple(o.unit for o in outs), lower, upper,
                    amin, amax, n)


def smallest_design(sys: ct.NonlinearIOSystem, events: BumpEvents, t: float | Sequence[float],
                    name: str, lo: float, hi: float, output: str = "tyre_load",
                    limit: float = 1.0, *, rtol: float = 0.01,
                    params: Mapping[str, float] | None = None,
                    **options: object) -> tuple[float, Envelope]:
    """Smallest value of a parameter keeping an output below a limit for every event.

    Bisection on ``[lo, hi]`` for the smallest value at which the largest
    upper envelope of `output` over the times `t` (`reach_envelope`) is
    below `limit`; the margin is assumed to change sign once on the
    interval (checked at both ends).

    Parameters
    ----------
    sys : control.NonlinearIOSystem
        The composed system of `koopreach.road_car`.
    events : BumpEvents
        The uncertain bump.
    t : float or array_like
        Times (s) at which the bound must hold.
    name : str
        The parameter, e.g. ``"C"`` (damping, N·s/m).
    lo, hi : float
        Search interval, in the parameter's units; the bound must fail at
        `lo` and hold at `hi`.
    output : str
        Output name (default ``"tyre_load"``: the tyre keeps contact while
        it stays below 1).
    limit : float
        The bound, in the output's units (default 1).
    rtol : float
        Relative width of the final bracket (default 0.01).
    params : dict, optional
        Other parameter overrides.
    **options
        Keyword arguments of `reach_envelope`.

    Returns
    -------
    value : float
        The upper end of the final bracket: the bound holds there.
    envelope : Envelope
        The envelope at `value`.

    Raises
    ------
    ValueError
        If the bound does not fail at `lo` or does not hold at `hi`, or an
        argument is invalid.
    """
    if not (0 < lo < hi and math.isfinite(hi)):
        raise ValueError(f"need 0 < lo < hi, got lo={lo!r}, hi={hi!r}")
    if not 0 < rtol < 1:
        raise ValueError(f"rtol must lie in (0, 1), got {rtol!r}")

    def run(value: float) -> tuple[float, Envelope]:
        p = {**(params or {}), name: value}
        outs = [o for o in road_outputs(sys, p) if o.name == output]
        if not outs:
            raise ValueError(f"unknown output {output!r}; known: "
                             f"{[o.name for o in road_outputs(sys, p)]}")
        env = reach_envelope(sys, events, t, outs, p, **options)
        return float(env.upper.max()), env

    top_lo, _ = run(lo)
    top_hi, env_hi = run(hi)
    if not top_lo >= limit:
        raise ValueError(f"the bound already holds at {name}={lo:g} (largest {output} "
                         f"{top_lo:.4g} < {limit:g}); lower lo")
    if not top_hi < limit:
        raise ValueError(f"the bound fails at {name}={hi:g} (largest {output} {top_hi:.4g} "
                         f">= {limit:g}); raise hi")
    while hi - lo > rtol * hi:
        mid = math.sqrt(lo * hi)
        top, env = run(mid)
        if top < limit:
            hi, env_hi = mid, env
        else:
            lo = mid
    return hi, env_hi
