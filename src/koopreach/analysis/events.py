r"""Uncertain road bumps as initial states of a car driven by bump generators.

`BumpEvents` holds an uncertain bump (heights, lengths and speeds, each a
number or a `koopreach.Interval`) and maps it to the composed system of
`koopreach.road_car`: its event coordinates and their box, the initial states
(the car at rest, the generator in the bump's state), and, for a half car
whose rear wheel meets the bump τ = wheelbase / v after the front one, the
reset of the rear generator at τ.  It gives the events' states at times t
two ways: simulated (`BumpEvents.trajectories`, DOP853) and through a fitted
flow map (`BumpEvents.images`).  The envelopes over the events are in
`koopreach.analysis.envelope`.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._typing import as_rng
from ..estimator.parameters import Interval
from ..estimator.reachable_set import ReachableSet
from ..koopman.flow import flow
from ..sets.convex import Box
from ..systems.road import BumpRoad

__all__ = ["BumpEvents"]

FloatArray = NDArray[np.float64]


def _times(t: float | Sequence[float]) -> FloatArray:
    ts = np.atleast_1d(np.asarray(t, dtype=float))
    if ts.ndim != 1 or ts.size < 1 or not np.all(np.isfinite(ts)) or np.any(ts < 0) \
            or np.any(np.diff(ts) <= 0):
        raise ValueError(f"t must be increasing non-negative times (s), got {t!r}")
    return ts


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
        rng = as_rng(seed)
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

        Generator coordinates: the events' range (for the rear generator,
        with its rest state 0 too), padded by `road_margin` of it; car
        coordinates: ``±car_margin`` times the largest height (m) and, for
        the velocities, that height over the shortest duration (m/s) (the
        quarter car's states alternate position and velocity; with a
        wheelbase the car's positions come first).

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
        ranges = [(C.min(axis=0), C.max(axis=0))]
        if self.wheelbase is not None:  # the rear generator: at rest, then reset to c
            ranges.append((np.minimum(ranges[0][0], 0.0), np.maximum(ranges[0][1], 0.0)))
        scales = [h1, h1 / T0]
        car = np.resize(scales, self.car_states) if self.wheelbase is None \
            else np.repeat(scales, [self.car_states - self.car_states // 2,
                                    self.car_states // 2])
        lower, upper = [-car_margin * car], [car_margin * car]
        for lo, hi in ranges:
            pad = road_margin * np.maximum(hi - lo, 1e-3 * h1)
            lower.append(lo - pad)
            upper.append(hi + pad)
        return Box(np.concatenate(lower), np.concatenate(upper))
