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
    on the road and the generator in the bump's initial state.  For a car
    with one road input (the quarter car) that state depends on the event
    through ``(h, T = L/v)`` only, so the events' coordinates are the box
    `box` in ``(h, T)``: T ranges over ``[L_lo / v_hi, L_hi / v_lo]``, every
    value of which some (L, v) of the event box attains.

    With a `wheelbase` (the half car: front and rear generator) the rear
    wheel meets the bump ``τ = wheelbase / v`` after the front one: the rear
    generator starts at rest and is reset to the bump's initial state at
    t = τ (exact, since the rear road is the front one delayed by τ; see
    docs/road_events.md).  The response then depends on (h, T, τ), and the
    coordinates are the event box itself, ``(h, L, v)``.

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
        (default 4, the quarter car; 8 for the half car).
    wheelbase : float, optional
        Distance between the axles (m), ``> 0``, for a car with a front and
        a rear generator (``a + b`` of `koopreach.half_car`).

    Raises
    ------
    ValueError
        As `BumpRoad.check`, naming the argument, for any corner of the
        event box: a negative height, a speed or length that is not
        positive, a duration L/v the generator's poles do not produce; or a
        wheelbase that is not a positive number.
    """

    road: BumpRoad
    h: float | Interval
    L: float | Interval
    v: float | Interval
    car_states: int = 4
    wheelbase: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.road, BumpRoad):
            raise TypeError(f"road must be a BumpRoad, got {type(self.road).__name__}")
        if isinstance(self.car_states, bool) or not isinstance(self.car_states, int) \
                or self.car_states < 1:
            raise ValueError(f"car_states must be a positive integer, got {self.car_states!r}")
        if self.wheelbase is not None and (
                isinstance(self.wheelbase, bool) or not isinstance(self.wheelbase, numbers.Real)
                or not (math.isfinite(self.wheelbase) and self.wheelbase > 0)):
            raise ValueError(f"wheelbase must be a positive distance (m), got "
                             f"{self.wheelbase!r}")
        ranges = [_range(self.h, "h", "m"), _range(self.L, "L", "m"),
                  _range(self.v, "v", "m/s")]
        corners = np.array(np.meshgrid(*ranges, indexing="ij")).reshape(3, -1)
        self.road.check(*corners)

    @cached_property
    def ranges(self) -> FloatArray:
        """Rows ``(lo, hi)`` of h (m), L (m) and v (m/s), shape (3, 2)."""
        return np.array([_range(self.h, "h", "m"), _range(self.L, "L", "m"),
                         _range(self.v, "v", "m/s")])

    @property
    def coordinates(self) -> tuple[str, ...]:
        """Names of the event coordinates: ``("h", "T")``; ``("h", "L", "v")`` with a wheelbase."""
        return ("h", "T") if self.wheelbase is None else ("h", "L", "v")

    @cached_property
    def box(self) -> FloatArray:
        """Rows ``(lo, hi)`` of the event coordinates (h m, T s; or h, L m, v m/s)."""
        if self.wheelbase is not None:
            return self.ranges
        (h0, h1), (L0, L1), (v0, v1) = self.ranges
        return np.array([[h0, h1], [L0 / v1, L1 / v0]])

    @property
    def ndim(self) -> int:
        """State dimension of the composed system."""
        return self.car_states + self.road.nstates * (1 if self.wheelbase is None else 2)

    @property
    def front(self) -> slice:
        """Columns of the (front) generator in the composed state."""
        return slice(self.car_states, self.car_states + self.road.nstates)

    @property
    def rear(self) -> slice | None:
        """Columns of the rear generator, or None without a wheelbase."""
        if self.wheelbase is None:
            return None
        return slice(self.front.stop, self.front.stop + self.road.nstates)

    def at(self, U: ArrayLike) -> FloatArray:
        """Event coordinates at points U (..., d) of the unit cube, the search's variables.

        Linear in each coordinate, except the speed of a car with a rear
        wheel, which is uniform in the delay ``τ = wheelbase / v`` (in
        ``1/v``): the rear impact moves by equal times between grid points.
        """
        U = np.asarray(U, dtype=float)
        lo, hi = self.box[:, 0], self.box[:, 1]
        Q = lo + U * (hi - lo)
        if self.wheelbase is not None:
            Q[..., 2] = 1.0 / (1.0 / lo[2] + U[..., 2] * (1.0 / hi[2] - 1.0 / lo[2]))
        return Q

    def coefficients(self, Q: ArrayLike) -> FloatArray:
        """The bump's generator state ``c(h, T)`` (m) at event coordinates Q, shape (N, 3)."""
        Q = np.atleast_2d(np.asarray(Q, dtype=float))
        T = Q[:, 1] if self.wheelbase is None else Q[:, 1] / Q[:, 2]
        return self.road.coefficients(Q[:, 0], T)

    def delays(self, Q: ArrayLike) -> FloatArray | None:
        """Delays ``τ = wheelbase / v`` (s) of the rear wheel, shape (N,); None without one."""
        if self.wheelbase is None:
            return None
        return self.wheelbase / np.atleast_2d(np.asarray(Q, dtype=float))[:, 2]

    def states(self, Q: ArrayLike) -> FloatArray:
        """Initial states of the composed system at event coordinates Q.

        Parameters
        ----------
        Q : array_like, shape (N, d)
            Event coordinates (`coordinates`), inside `box`.

        Returns
        -------
        ndarray, shape (N, ndim)
            Car at rest, front generator in the bump's initial state, the
            rear generator (if any) at rest.
        """
        C = self.coefficients(Q)
        X = np.zeros((C.shape[0], self.ndim))
        X[:, self.front] = C
        return X

    def reset(self, X: FloatArray, Q: ArrayLike) -> FloatArray:
        """States X (N, ndim) with the rear generator set to the bump's c(Q): the rear impact."""
        if self.rear is None:
            raise ValueError("reset needs events with a wheelbase (a rear generator)")
        X = np.array(X, dtype=float)
        X[:, self.rear] = self.coefficients(Q)
        return X

    def sample(self, n: int, seed: int | np.random.Generator | None = 0) -> FloatArray:
        """Draw events uniformly in (h, L, v); return their coordinates.

        Parameters
        ----------
        n : int
            Number of events, ``>= 0``.
        seed : int, Generator or None
            Seed of `numpy.random.default_rng`.

        Returns
        -------
        ndarray, shape (n, d)
            Heights (m) and durations L/v (s); or (h, L, v) with a wheelbase.
        """
        rng = np.random.default_rng(seed)
        P = rng.uniform(self.ranges[:, 0], self.ranges[:, 1], size=(int(n), 3))
        return P if self.wheelbase is not None else np.column_stack([P[:, 0], P[:, 1] / P[:, 2]])

    def check_coordinates(self, Q: ArrayLike, name: str = "coords") -> FloatArray:
        """Validate event coordinates (N, d) inside `box`; return them as an array."""
        Q = np.atleast_2d(np.asarray(Q, dtype=float))
        lo, hi = self.box[:, 0], self.box[:, 1]
        d = lo.size
        if Q.ndim != 2 or Q.shape[1] != d or np.any(Q < lo * (1 - 1e-12)) \
                or np.any(Q > hi * (1 + 1e-12)):
            raise ValueError(f"{name} must be events {self.coordinates} of shape (N, {d}) "
                             f"inside the box {self.box.tolist()}")
        return Q

    def trajectories(self, field: Callable[[FloatArray], FloatArray], Q: ArrayLike,
                     t: ArrayLike, *, rtol: float = 1e-10, atol: float = 1e-14) -> FloatArray:
        """States of events Q at times t (s, increasing, from 0), by DOP853.

        Without a wheelbase one batched integration; with one, two: the
        front wheel's phase from 0 to each event's τ, then the rear
        generator reset (`reset`) and the phase from τ on, each batched with
        per-event output times (`koopreach.koopman.flow.flow`).

        Parameters
        ----------
        field : callable
            The composed system's vector field on (n, N) batches.
        Q : array_like, shape (N, d)
            Event coordinates.
        t : array_like, shape (T,)
            Times (s), increasing, ``t[0] >= 0``.
        rtol, atol : float
            DOP853 tolerances.

        Returns
        -------
        ndarray, shape (T, N, ndim)
        """
        Q = np.atleast_2d(np.asarray(Q, dtype=float))
        ts = _times(t)
        X0 = self.states(Q)
        tau = self.delays(Q)
        if tau is None:
            grid = np.union1d([0.0], ts)
            X = flow(field, X0.T, grid, rtol=rtol, atol=atol).transpose(2, 1, 0)
            return X[np.searchsorted(grid, ts)]
        early = ts[None, :] < tau[:, None]  # (N, T); at t = τ the rear is reset
        # Phase 1 to min(t, τ), with τ itself last; phase 2 in time since τ.
        first = np.column_stack([np.minimum(ts[None, :], tau[:, None]), tau])
        X1 = flow(field, X0.T, np.column_stack([np.zeros(tau.size), first]), rtol=rtol,
                  atol=atol)[:, :, 1:]  # (n, N, T + 1)
        Xr = self.reset(X1[:, :, -1].T, Q)
        since = np.column_stack([np.zeros(tau.size), np.maximum(ts[None, :] - tau[:, None], 0)])
        X2 = flow(field, Xr.T, since, rtol=rtol, atol=atol)[:, :, 1:]
        return np.where(early[None], X1[:, :, :-1], X2).transpose(2, 1, 0)

    def images(self, R: ReachableSet, Q: FloatArray) -> tuple[FloatArray, np.ndarray]:
        """States at R's time of events Q through R's fitted flow map: ``(X, ok)``.

        Without a wheelbase ``R.pushforward(states(Q))``.  With one, the
        composition ``s_{t−τ}(reset(s_τ(x0)))`` for events with τ <= t (two
        pushforwards with per-event times); it needs a fit with one segment
        over the fitted region (``KoopmanReach(region=...)``, as
        `reach_envelope` makes), whose flow map holds for any start state in
        the region.
        """
        X0 = self.states(Q)
        tau = self.delays(Q)
        if tau is None:
            return R.pushforward(X0)
        conj = R.fit.conjugacy
        if len(conj.segments) != 1 or conj.sign != 1:
            raise ValueError("delayed events need a forward fit with one segment over a region "
                             "(KoopmanReach(region=...), as reach_envelope makes)")
        X, ok = conj.pushforward(X0, np.minimum(R.t, tau))
        late = np.flatnonzero(tau <= R.t)
        if late.size:
            X[late], ok_late = conj.pushforward(self.reset(X[late], Q[late]), R.t - tau[late])
            ok[late] &= ok_late
        return X, ok

    def fit_set(self, car_margin: float = 0.25, road_margin: float = 0.1) -> Box:
        """A full-dimensional box of composed states around the events.

        The base set of `reach_envelope`'s Koopman query (the events
        themselves are not full-dimensional).

        Generator coordinates (front and rear alike): the events' range,
        padded by `road_margin` of it; car coordinates: ``±car_margin`` times
        the largest height (m) and, for the velocities, that height over the
        shortest duration (m/s) (the quarter car's states alternate position
        and velocity; with a wheelbase the car's positions come first).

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
        (h0, h1), (L0, L1), (v0, v1) = self.ranges
        T0, T1 = L0 / v1, L1 / v0
        if h1 <= 0:
            raise ValueError("h: the events are all flat road (largest height 0 m)")
        Ts = np.linspace(T0, T1, 201)
        C = np.vstack([self.road.coefficients(np.full(Ts.size, hh), Ts) for hh in (h0, h1)])
        lo, hi = C.min(axis=0), C.max(axis=0)
        pad = road_margin * np.maximum(hi - lo, 1e-3 * h1)
        scales = [h1, h1 / T0]
        car = np.resize(scales, self.car_states) if self.wheelbase is None \
            else np.repeat(scales, [self.car_states - self.car_states // 2,
                                    self.car_states // 2])
        gens = 1 if self.wheelbase is None else 2
        return Box(np.concatenate([-car_margin * car] + [lo - pad] * gens),
                   np.concatenate([car_margin * car] + [hi + pad] * gens))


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


def _check_events(sys: ct.NonlinearIOSystem, events: BumpEvents) -> None:
    """Refuse events that do not match the composed system of `koopreach.road_car`."""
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
    _check_events(sys, events)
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
    _check_events(sys, events)
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    if not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch must be a positive integer, got {batch!r}")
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
