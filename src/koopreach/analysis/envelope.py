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
events' coordinates (`BumpEvents.coordinates`: (h, T), or (h, L, v) for a
half car, whose rear wheel meets the bump later) through the fitted flow map
(`BumpEvents.images`): the best local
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
import numbers
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import control as ct
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._warnings import AccuracyWarning
from ..estimator.reach import KoopmanReach
from ..estimator.reachable_set import ReachableSet
from ..sets.convex import Box
from ..systems.dynamics import vector_field
from ..systems.road import POLE_NAMES, RoadOutput, road_outputs
from .events import BumpEvents, _times

__all__ = ["Envelope", "smallest_design", "monte_carlo_envelope", "reach_envelope"]

FloatArray = NDArray[np.float64]

#: Grid of events per uncertain coordinate that starts the search.
N_GRID = 13
#: The same with a rear wheel, per coordinate (h, L, v; v uniform in the
#: delay τ = wheelbase / v): the response is close to linear in h, and the
#: rear wheel's is sharp in τ, whose extremes after the rear impact are
#: about 1 ms wide (the tyre's fast mode); 193 delays over 0.16-0.31 s (30-60
#: km/h on a 2.6 m wheelbase) space them 0.8 ms apart.
N_GRID_DELAYED = (3, 5, 193)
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
    argmin, argmax : ndarray, shape (T, m, k) or None
        Event coordinates (`BumpEvents.coordinates`) attaining them.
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


def _check_events(sys: ct.NonlinearIOSystem, events: BumpEvents,
                  params: Mapping[str, float] | None) -> None:
    """Refuse events that do not match the composed system of `koopreach.road_car`.

    The events' initial states put each bump into its road generator for the
    poles of ``events.road``: a generator with other poles (its own, or
    overridden by `params`) would play another bump than the one reported.
    """
    if events.ndim != sys.nstates:
        raise ValueError(f"events have {events.ndim} states, sys {sys.nstates}")
    parts = getattr(sys, "syslist", None)
    if not parts:
        return  # a user's own composition: the state count is all there is to check
    car, generators = parts[0], len(parts) - 1
    if events.car_states != car.nstates:
        raise ValueError(f"car_states={events.car_states} does not match the car's "
                         f"{car.nstates} states")
    if (events.wheelbase is None) != (generators == 1):
        raise ValueError(f"wheelbase={events.wheelbase!r}: a car with {generators} road "
                         "generator(s) needs " + ("no wheelbase" if generators == 1 else
                                                  "the distance between its axles (m)"))
    p = car.params
    if events.wheelbase is not None and {"a", "b"} <= p.keys() \
            and not math.isclose(events.wheelbase, p["a"] + p["b"], rel_tol=1e-9):
        raise ValueError(f"wheelbase={events.wheelbase!r} m differs from the car's a + b = "
                         f"{p['a'] + p['b']:g} m")
    for gen in parts[1:]:
        if not set(POLE_NAMES) <= gen.params.keys():
            continue  # not a koopreach road generator
        # As the simulation reads them: the generator's own, the composition's, the call's.
        merged = {**gen.params, **(sys.params or {}), **(params or {})}
        poles = tuple(float(merged[name]) for name in POLE_NAMES)
        if poles != tuple(events.road.poles):
            raise ValueError(f"the road generator {gen.name!r} has poles {poles} 1/s (with the "
                             f"system's and params={dict(params or {})!r}), but the events' "
                             f"bumps are set up for their road's poles {events.road.poles} 1/s; "
                             "make the car and the events from one kr.BumpRoad(poles=...) "
                             "instead")


def _outputs(sys: ct.NonlinearIOSystem, outputs: Sequence[RoadOutput] | None,
             params: Mapping[str, float] | None) -> tuple[RoadOutput, ...]:
    outs = road_outputs(sys, params) if outputs is None else tuple(outputs)
    if not outs or not all(isinstance(o, RoadOutput) for o in outs):
        raise TypeError("outputs must be a non-empty sequence of RoadOutput")
    return outs


def _free(events: BumpEvents) -> NDArray[np.bool_]:
    """Mask of the uncertain event coordinates (an interval of positive width)."""
    lo, hi = events.box[:, 0], events.box[:, 1]
    return hi > lo * (1 + 1e-12) + 1e-300


def _quadratic_terms(U: FloatArray) -> FloatArray:
    """Monomials 1, u_i, u_i u_j (i <= j) of rows U (..., d): shape (..., K)."""
    d = U.shape[-1]
    cols = [np.ones(U.shape[:-1])] + [U[..., i] for i in range(d)]
    cols += [U[..., i] * U[..., j] for i in range(d) for j in range(i, d)]
    return np.stack(cols, axis=-1)


def _maximize(values: Callable[[FloatArray], FloatArray], U0: FloatArray, F0: FloatArray,
              spacing: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Maximize J objectives over the unit box [0, 1]^d, batched, from starts U0.

    ``values(U)`` takes points U (J, P, d) — P points per objective — and
    returns their objective values (J, P) (−inf where undefined).  Each
    round evaluates, in one call, a 3^d stencil of half-width δ around the
    current best point of every objective and the maximizer of the previous
    round's model; it fits a quadratic to the stencil by least squares and
    maximizes it on a fine grid of the stencil's box ``[u ± δ] ∩ [0, 1]^d``;
    δ becomes twice the last move (the best point's, or the model's
    proposal), within ``[SHRINK δ, δ]``.  δ is per axis, ``s · spacing / 2``
    with one factor s per objective, starting at 1: half the start grid's
    spacing along each axis (`spacing`, shape (d,)).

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
    half = 0.5 * np.asarray(spacing, dtype=float)  # δ per axis at s = 1
    s = np.ones(J)
    cand = U.copy()
    rows = np.arange(J)
    for _ in range(N_ROUNDS + 1):
        delta = s[:, None, None] * half  # (J, 1, d)
        S = np.concatenate([np.clip(U[:, None, :] + delta * stencil, 0.0, 1.0),
                            cand[:, None, :]], axis=1)  # (J, 3^d + 1, d)
        FS = values(S)
        allU = np.concatenate([S, U[:, None, :]], axis=1)
        allF = np.concatenate([FS, F[:, None]], axis=1)
        k = np.argmax(allF, axis=1)
        center = U
        U, F = allU[rows, k], allF[rows, k]
        # Quadratic model of the stencil in local coordinates (u - center) / δ.
        local = (S[:, :-1] - center[:, None, :]) / delta
        A = _quadratic_terms(local)
        G = np.clip(center[:, None, :] + delta * fine, 0.0, 1.0)
        M = _quadratic_terms((G - center[:, None, :]) / delta)
        ok = np.isfinite(FS[:, :-1])
        cand = U.copy()
        for j in range(J):
            if ok[j].sum() >= A.shape[2]:
                coef = np.linalg.lstsq(A[j, ok[j]], FS[j, :-1][ok[j]], rcond=None)[0]
                cand[j] = G[j, int(np.argmax(M[j] @ coef))]
        # Trust region: twice the last move (or the model's proposed one),
        # between SHRINK and 1 times the current size.
        move = np.maximum(np.abs(U - center) / half, np.abs(cand - U) / half).max(axis=1)
        s = np.clip(2.0 * move, SHRINK * s, s)
    return U, F


def _extremes(R: ReachableSet, events: BumpEvents, outputs: Sequence[RoadOutput],
              n_grid: tuple[int, ...], previous: FloatArray | None = None
              ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """Smallest and largest output values over the events at R's time.

    Each objective is searched from the N_STARTS best local maxima of the
    start grid and, when given, from its optimum at the previous time
    (`previous`, search coordinates (2m, d)): extremes move continuously in
    time between events, and a narrow ridge the grid straddles (the rear
    impact of a half car) is followed from where it was found.

    Returns ``(lower, upper, argmin, argmax, optima)``: shapes (m,), (m,),
    (m, k), (m, k) for k event coordinates, and the optima's search
    coordinates (2m, d) for the next time.
    """
    free = _free(events)
    d = int(free.sum())
    m = len(outputs)

    def coords(U: FloatArray) -> FloatArray:
        full = np.zeros(U.shape[:-1] + free.shape)
        full[..., free] = U
        return events.at(full)

    def values(U: FloatArray) -> FloatArray:
        """Outputs (m, P) at points U (P, d); NaN where the flow map failed."""
        X, ok = events.images(R, coords(U))
        return np.where(ok, np.stack([o(X) for o in outputs]), np.nan)

    def finite(F: FloatArray) -> FloatArray:
        return np.where(np.isfinite(F), F, -np.inf)

    def evaluate(U: FloatArray) -> FloatArray:
        """Signed values (J = 2m, P) at points U (J, P, d): rows 0..m-1 maximize y,
        rows m..2m-1 maximize −y, each at its own points; failures are −inf."""
        J, P, _ = U.shape
        Y = values(U.reshape(J * P, d)).reshape(m, J, P)
        rows = np.arange(J)
        return finite(np.where(rows < m, 1.0, -1.0)[:, None] * Y[rows % m, rows])

    shape = tuple(k for k, f in zip(n_grid, free, strict=True) if f)
    grid = np.array(np.meshgrid(*[np.linspace(0.0, 1.0, k) for k in shape],
                                indexing="ij")).reshape(d, -1).T if d else np.zeros((1, 0))
    Y = values(grid)  # every objective on the same grid: one evaluation
    F = finite(np.concatenate([Y, -Y]))
    if not np.all(np.isfinite(F).any(axis=1)):
        raise RuntimeError(f"the flow map of {R!r} failed on every event of the start grid")
    J = 2 * m
    starts = _grid_maxima(F, shape)  # (J, N_STARTS) grid indices
    U0 = grid[starts]  # (J, N_STARTS, d)
    F0 = np.take_along_axis(F, starts, axis=1)
    if previous is not None:
        U0 = np.concatenate([U0, previous[:, None, :]], axis=1)
        F0 = np.concatenate([F0, evaluate(previous[:, None, :])], axis=1)
    n_starts = U0.shape[1]

    def evaluate_starts(U: FloatArray) -> FloatArray:
        """`evaluate` for n_starts searches per objective (rows grouped by objective)."""
        P = U.shape[1]
        V = evaluate(U.reshape(J, n_starts * P, d))
        return V.reshape(J * n_starts, P)

    U, F = _maximize(evaluate_starts, U0.reshape(-1, d), F0.reshape(-1),
                     1.0 / (np.array(shape) - 1.0))
    best = np.argmax(F.reshape(J, n_starts), axis=1)
    U = U.reshape(J, n_starts, d)[np.arange(J), best]
    F = F.reshape(J, n_starts)[np.arange(J), best]
    Q = coords(U)
    return -F[m:], F[:m], Q[m:], Q[:m], U


def _grid_shape(events: BumpEvents, n_grid: int | Sequence[int] | None) -> tuple[int, ...]:
    """Start-grid points per event coordinate (see `reach_envelope`'s `n_grid`)."""
    k = len(events.coordinates)
    if n_grid is None:
        return (N_GRID,) * k if events.wheelbase is None else N_GRID_DELAYED
    shape = (n_grid,) * k if isinstance(n_grid, numbers.Integral) else tuple(n_grid)
    if len(shape) != k or not all(isinstance(m, numbers.Integral) and not isinstance(m, bool)
                                  and m >= 3 for m in shape):
        raise ValueError(f"n_grid must be an integer >= 3 or {k} of them (one per coordinate "
                         f"{events.coordinates}), got {n_grid!r}")
    return tuple(int(m) for m in shape)


def _grid_maxima(F: FloatArray, shape: tuple[int, ...]) -> NDArray[np.int64]:
    """Indices of the N_STARTS best local maxima of each row of F on the start grid.

    F (J, prod(shape)): values on the grid of that shape (C order).  A point is a local
    maximum when no neighbour (3^d − 1 of them) is larger; rows with fewer
    local maxima are filled with their best points.
    """
    J, d = F.shape[0], len(shape)
    if d == 0:
        return np.zeros((J, N_STARTS), dtype=np.int64)
    G = F.reshape((J,) + shape)
    padded = np.pad(G, [(0, 0)] + [(1, 1)] * d, constant_values=-np.inf)
    is_max = np.ones_like(G, dtype=bool)
    for shift in np.ndindex(*(3,) * d):
        window = tuple([slice(None)] + [slice(s, s + k) for s, k in zip(shift, shape,
                                                                     strict=True)])
        is_max &= G >= padded[window]
    score = np.where(is_max.reshape(J, -1), F, -np.inf)
    order = np.argsort(-score, axis=1, kind="stable")[:, :N_STARTS]
    fallback = np.argsort(-F, axis=1, kind="stable")[:, :N_STARTS]
    found = np.isfinite(np.take_along_axis(score, order, axis=1))
    return np.where(found, order, fallback)


def _corners_and_sample(events: BumpEvents, n: int, seed: int) -> FloatArray:
    """Event coordinates: the corners and centre of the events' box, then random events."""
    box = events.box
    corners = np.array(np.meshgrid(*box, indexing="ij")).reshape(len(box), -1).T
    fixed = np.vstack([corners, box.mean(axis=1)])
    return np.vstack([fixed, events.sample(max(n - len(fixed), 0), seed=seed)])


def reach_envelope(sys: ct.NonlinearIOSystem, events: BumpEvents, t: float | Sequence[float],
                   outputs: Sequence[RoadOutput] | None = None,
                   params: Mapping[str, float] | None = None, *, degree: int = 3,
                   n_trajectories: int = 300, n_grid: int | Sequence[int] | None = None,
                   n_check: int = N_CHECK,
                   check_tol: float = CHECK_TOL, seed: int = 0) -> Envelope:
    """Envelopes of outputs over uncertain bumps, from the Koopman flow map.

    Steps: (1) `n_check` events (the corners and centre of the events' box
    and random ones) are integrated by DOP853 (rtol 1e-10;
    `BumpEvents.trajectories`, which resets the rear generator of a half
    car when its wheel meets the bump): their extent,
    with the fit set's, padded by 25 %, is the region the eigenfunctions are
    fitted on (`KoopmanReach` with ``region``); (2) ``KoopmanReach.forward``
    of `BumpEvents.fit_set` gives the flow maps at all t; (3) the same
    events mapped by them (`BumpEvents.images`) are compared with their DOP853 trajectories, and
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
    n_grid : int or sequence of int, optional
        Events per coordinate of the start grid (``>= 3``), one number or
        one per coordinate (`BumpEvents.coordinates`); default 13 each, or
        `N_GRID_DELAYED` (3, 5, 193) in (h, L, v) for a car with a rear wheel.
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
    _check_events(sys, events, params)
    grid_shape = _grid_shape(events, n_grid)
    if not isinstance(n_check, int) or n_check < 5:
        raise ValueError(f"n_check must be an integer >= 5, got {n_check!r}")
    if not check_tol > 0:
        raise ValueError(f"check_tol must be positive, got {check_tol!r}")
    outs = _outputs(sys, outputs, params)
    S = events.fit_set()
    # (1) reference trajectories of the check events, and the fit region
    Qc = _corners_and_sample(events, n_check, seed)
    grid = np.union1d(ts, [0.0])
    ref = events.trajectories(vector_field(sys, params=params), Qc, grid)  # (T, N, n)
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
    scale = np.zeros(len(outs))
    worst = np.zeros(len(outs))
    for k, R in enumerate(sets):
        X, ok = events.images(R, Qc)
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
    rows, optima = [], None
    for R in sets:  # each time's search also starts from the previous time's optima
        *row, optima = _extremes(R, events, outs, grid_shape, optima)
        rows.append(row)
    lower, upper, amin, amax = (np.array(a) for a in zip(*rows, strict=True))
    free = _free(events)
    d = int(free.sum())
    n_start = math.prod(k for k, f in zip(grid_shape, free, strict=True) if f)
    n_eval = n_start + (N_ROUNDS + 1) * (3**d + 1) * 2 * len(outs) * (N_STARTS + 1) if d \
        else 1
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
    coords : array_like, shape (N, k), optional
        Simulate these events (`BumpEvents.coordinates`, e.g. a grid of
        `BumpEvents.box`) instead of n random ones.
    rtol, atol : float
        DOP853 tolerances (defaults 1e-8, 1e-12 m).
    batch : int
        Events per integration.

    Returns
    -------
    Envelope
        With ``argmin``/``argmax`` the coordinates of the extreme events.
    """
    ts = _times(t)
    if ts[0] != 0.0:
        raise ValueError(f"t must start at 0, got {ts[0]!r}")
    _check_events(sys, events, params)
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be a positive integer, got {batch!r}")
    for name, tol in (("rtol", rtol), ("atol", atol)):
        # scipy would only clamp a bad tolerance, with a UserWarning.
        if isinstance(tol, bool) or not isinstance(tol, numbers.Real) \
                or not (0 < tol < math.inf):
            raise ValueError(f"{name} must be a positive number, got {tol!r}")
    outs = _outputs(sys, outputs, params)
    field_ = vector_field(sys, params=params)
    if coords is None:
        Q = events.sample(n, seed=seed)
    else:
        Q = events.check_coordinates(coords)
        n = Q.shape[0]
    m, T = len(outs), ts.size
    lower, upper = np.full((T, m), np.inf), np.full((T, m), -np.inf)
    amin, amax = (np.zeros((T, m, Q.shape[1])) for _ in range(2))
    for start in range(0, n, batch):
        Qb = Q[start:start + batch]
        X = events.trajectories(field_, Qb, ts, rtol=rtol, atol=atol).reshape(-1, sys.nstates)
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
