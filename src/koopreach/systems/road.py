r"""Road events: bump generators whose initial state encodes the bump.

A bump driven over at constant speed is, for the car, a road height r(t)
that rises from 0 and returns to 0.  `BumpRoad` generates such profiles as
the free response of a linear system with three distinct, real, stable
poles :math:`p_1 > p_2 > p_3` (s⁻¹),

.. math::

    \dot z = \operatorname{diag}(p)\, z, \qquad r = z_1 + z_2 + z_3, \qquad
    r(t) = \sum_i c_i e^{p_i t},

so the event is carried by the initial state :math:`z(0) = c` alone and the
composed car-and-road system is autonomous with a hyperbolic equilibrium at
the origin.  Profiles start on the road (:math:`\sum_i c_i = 0`); among them
the positive, single-peaked ones form a one-parameter family of shapes, from
the shortest pulse :math:`e^{p_2 t} - e^{p_3 t}` to the longest one just
before a dip appears.  A bump of height h (m) is the profile with peak h; its
duration is that of the haversine bump :math:`h \sin^2(\pi t / T)` with the
same height and area,

.. math::

    T = \frac{2}{h} \int_0^\infty r\,dt = -\frac{2}{h} \sum_i \frac{c_i}{p_i},

and a bump of length L (m) driven over at speed v (m/s) has T = L / v.  The
durations the poles produce lie in a band `BumpRoad.durations` (for poles in
geometric progression its ratio T_max / T_min is about the progression's
ratio); an event outside it raises ValueError naming the length.  The initial
state is linear in h and a smooth (spline-tabulated) function of T.

`road_car` composes a generator with `koopreach.quarter_car`, or two (front
and rear) with `koopreach.half_car`, through `control.interconnect`; the
outputs that matter for suspension design are in `road_outputs`.  Uncertain
events and their envelopes are in `koopreach.analysis.envelope`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import control as ct
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline

from .dynamics import vector_field
from .quarter_car import quarter_car

__all__ = ["DEFAULT_POLES", "GRAVITY", "BumpRoad", "RoadOutput", "road_car", "road_outputs"]

FloatArray = NDArray[np.float64]

#: Default generator poles (s⁻¹): bump durations from 0.025 to 0.125 s, i.e.
#: lengths 0.5–1 m at 30–60 km/h and more.
DEFAULT_POLES: tuple[float, float, float] = (-24.0, -120.0, -600.0)
#: Standard gravity (m/s²), for the static tyre load.
GRAVITY = 9.80665
#: Shape directions tabulated between the shortest and the longest pulse.
_N_TABLE = 801
#: Parameter names of the generator's poles.
POLE_NAMES = ("p1", "p2", "p3")
#: Smallest ratio between consecutive poles (distinct, well separated modes).
_POLE_SEPARATION = 1.5


def _road_update(t: float, z: FloatArray, u: FloatArray, params: Mapping[str, float]
                 ) -> FloatArray:
    """``dz/dt = diag(p) z`` for one state (3,) or a batch (3, N) (m/s)."""
    z = np.asarray(z, dtype=float)
    p = np.array([params[k] for k in POLE_NAMES])
    return p.reshape((3,) + (1,) * (z.ndim - 1)) * z


def _road_output(t: float, z: FloatArray, u: FloatArray, params: Mapping[str, float]
                 ) -> FloatArray:
    """Road height ``r = z1 + z2 + z3`` (m), shape (1,) or (1, N)."""
    return np.sum(np.asarray(z, dtype=float), axis=0, keepdims=True)


@dataclass(frozen=True)
class BumpRoad:
    """Generator of smooth bump profiles from three distinct stable real poles.

    Parameters
    ----------
    poles : tuple of 3 float
        Poles (s⁻¹), negative, distinct, each at least 1.5 times the
        previous one in magnitude; sorted internally from slowest to fastest.
        Default `DEFAULT_POLES` (durations 0.025–0.125 s).
    name : str
        Name of the generator system (default ``"road"``).

    Raises
    ------
    ValueError
        If there are not three poles, or one is not negative and finite, or
        two are closer than the factor 1.5.
    """

    poles: tuple[float, float, float] = DEFAULT_POLES
    name: str = "road"
    _table: tuple[CubicSpline, float, float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        try:
            p = np.array(self.poles, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"poles must be three numbers (1/s), got {self.poles!r}") from None
        if p.shape != (3,) or not np.all(np.isfinite(p)) or np.any(p >= 0):
            raise ValueError(f"poles must be three negative finite numbers (1/s), "
                             f"got {self.poles!r}")
        p = -np.sort(-p)  # slowest first
        if np.any(p[1:] / p[:-1] < _POLE_SEPARATION):
            raise ValueError(f"poles must be distinct, each at least {_POLE_SEPARATION} times "
                             f"the previous in magnitude, got {self.poles!r}")
        object.__setattr__(self, "poles", tuple(p.tolist()))
        object.__setattr__(self, "_table", self._tabulate(p))

    # -- the family of profiles ------------------------------------------------
    @staticmethod
    def _peak(c: FloatArray, p: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Peak times (s) and heights of profiles ``Σ c_i e^{p_i t}``, rows of c.

        Newton's method on ``r'(t) = 0`` from the maximum on a fine grid.
        """
        grid = np.linspace(0.0, 12.0 / -p[0], 1201)
        R = np.exp(np.outer(grid, p)) @ c.T  # (grid, N)
        t = grid[np.argmax(R, axis=0)]
        for _ in range(30):
            E = np.exp(np.outer(t, p))
            d1 = np.sum(c * p * E, axis=1)
            d2 = np.sum(c * p**2 * E, axis=1)
            step = d1 / d2
            t = t - step
            if np.all(np.abs(step) <= 1e-15 * np.maximum(t, 1e-300)):
                break
        return t, np.sum(c * np.exp(np.outer(t, p)), axis=1)

    def _tabulate(self, p: FloatArray) -> tuple[CubicSpline, float, float]:
        """Spline of the unit-height coefficients against the duration.

        Profiles ``c = cos θ u + sin θ w`` with ``u = (1, 0, -1)``,
        ``w = (0, 1, -1)`` start on the road; θ = π/2 is the shortest pulse.
        Decreasing θ lengthens the pulse until the profile's derivative
        gets a double zero (beyond it the profile dips): that θ is found by
        bisection on the sign pattern of ``r'`` on a fine grid.
        """
        u, w = np.array([1.0, 0.0, -1.0]), np.array([0.0, 1.0, -1.0])
        grid = np.linspace(0.0, 40.0 / -p[0], 8001)
        E = np.exp(np.outer(grid, p))

        def single_peak(theta: float) -> bool:
            c = math.cos(theta) * u + math.sin(theta) * w
            r = E @ c
            d = np.diff(r)
            k = int(np.argmax(r))
            return bool(r[k] > 0 and np.all(r >= -1e-12 * r[k]) and np.all(d[:k] >= 0)
                        and np.all(d[k:] <= 0))

        lo, hi = -math.pi / 2, math.pi / 2  # lo: c = -w, a negative pulse; hi: the shortest
        for _ in range(45):
            mid = 0.5 * (lo + hi)
            if single_peak(mid):
                hi = mid
            else:
                lo = mid
        # Stay a little inside the long end, where r' has a double zero (a plateau).
        thetas = np.linspace(hi + 1e-3 * (math.pi / 2 - hi), math.pi / 2, _N_TABLE)
        C = np.cos(thetas)[:, None] * u + np.sin(thetas)[:, None] * w
        _, peak = self._peak(C, p)
        C = C / peak[:, None]
        T = -2.0 * np.sum(C / p, axis=1)
        order = np.argsort(T)
        if np.any(np.diff(T[order]) <= 0):
            raise RuntimeError(f"bump durations are not monotone in the shape for poles {p}")
        return CubicSpline(T[order], C[order], axis=0), float(T[order][0]), float(T[order][-1])

    @property
    def durations(self) -> tuple[float, float]:
        """The band ``(T_min, T_max)`` of bump durations (s) the poles produce."""
        return self._table[1], self._table[2]

    @property
    def nstates(self) -> int:
        """Number of generator states (3)."""
        return 3

    def system(self, name: str | None = None) -> ct.NonlinearIOSystem:
        """The generator as a `control.NonlinearIOSystem` without inputs.

        The dynamics are linear, ``dz/dt = diag(p) z``; the update function
        broadcasts over batches of states.

        Parameters
        ----------
        name : str, optional
            System name (default this generator's `name`).

        Returns
        -------
        control.NonlinearIOSystem
            States ``z1..z3`` (m), output ``r`` road height (m),
            parameters ``p1, p2, p3`` the poles (1/s).
        """
        return ct.nlsys(_road_update, _road_output, inputs=0, outputs=["r"],
                        states=[f"z{i + 1}" for i in range(self.nstates)],
                        params=dict(zip(POLE_NAMES, self.poles, strict=True)),
                        name=self.name if name is None else name)

    def check(self, h: ArrayLike, L: ArrayLike, v: ArrayLike) -> tuple[FloatArray, ...]:
        """Validate heights, lengths and speeds; return them and the durations.

        Parameters
        ----------
        h, L, v : array_like
            Heights (m, ``>= 0``), lengths (m, ``> 0``), speeds (m/s,
            ``> 0``), broadcast together.

        Returns
        -------
        h, L, v, T : ndarray
            Broadcast float arrays; T = L / v (s).

        Raises
        ------
        ValueError
            Naming the argument: a negative or non-finite height, a length or
            speed that is not positive, or a duration L / v outside
            `durations` (the length does not match the generator's poles).
        """
        h, L, v = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (h, L, v)))
        for name, a, unit in (("h", h, "m"), ("L", L, "m"), ("v", v, "m/s")):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} must be finite ({unit}), got {a.tolist()}")
        if np.any(h < 0):
            raise ValueError(f"h (bump height, m) must be non-negative, got {h.min():g}")
        if np.any(v <= 0):
            raise ValueError(f"v (speed, m/s) must be positive, got {v.min():g}")
        if np.any(L <= 0):
            raise ValueError(f"L (bump length, m) must be positive, got {L.min():g}")
        T = L / v
        lo, hi = self.durations
        bad = (T < lo * (1 - 1e-12)) | (T > hi * (1 + 1e-12))
        if np.any(bad):
            i = np.flatnonzero(bad.reshape(-1))[0]
            raise ValueError(
                f"L={L.reshape(-1)[i]:g} m at v={v.reshape(-1)[i]:g} m/s is a bump of duration "
                f"{T.reshape(-1)[i]:.4g} s, which the generator's poles {self.poles} 1/s do not "
                f"produce: durations L/v must lie in [{lo:.4g}, {hi:.4g}] s")
        return h, L, v, T

    def coefficients(self, h: ArrayLike, T: ArrayLike) -> FloatArray:
        """Initial generator states ``c`` (m) for heights h (m) and durations T (s).

        No validation (see `check`); T must lie in `durations`.

        Returns
        -------
        ndarray, shape (N, 3)
        """
        h = np.asarray(h, dtype=float).reshape(-1, 1)
        T = np.asarray(T, dtype=float).reshape(-1)
        lo, hi = self.durations
        return h * self._table[0](np.clip(T, lo, hi))

    def initial_state(self, h: ArrayLike, L: ArrayLike, v: ArrayLike) -> FloatArray:
        """Validated initial generator states (m) of bumps (h m, L m, v m/s).

        Returns
        -------
        ndarray, shape (N, 3)
        """
        h, _, _, T = self.check(h, L, v)
        return self.coefficients(h, T)

    def profile(self, t: ArrayLike, h: float, L: float, v: float) -> FloatArray:
        """Road height r(t) (m) of one bump at times t (s >= 0).

        Returns
        -------
        ndarray, shape of t
        """
        c = self.initial_state(h, L, v)[0]
        t = np.asarray(t, dtype=float)
        return np.exp(t[..., None] * np.array(self.poles)) @ c


def road_car(road: BumpRoad | None = None, car: ct.NonlinearIOSystem | None = None,
             params: Mapping[str, float] | None = None,
             name: str = "road_car") -> ct.InterconnectedSystem:
    """A car driving over a generated road: `control.interconnect` of car and road.

    A car with one road input ``r`` (`koopreach.quarter_car`) gets one
    generator.  A car with a front and a rear road input ``rf``, ``rr``
    (`koopreach.half_car`) gets two copies of it, ``front_road`` and
    ``rear_road``: the front one carries the bump from t = 0, the rear one
    starts at rest and takes the same initial state when the rear wheel
    reaches the bump, a delay wheelbase / speed later (the reset of
    `koopreach.BumpEvents` with ``wheelbase``; see docs/road_events.md).

    Parameters
    ----------
    road : BumpRoad, optional
        The road generator (default ``BumpRoad()``).
    car : control.NonlinearIOSystem, optional
        A car with a road-height input ``r``, or inputs ``rf`` and ``rr``;
        default ``koopreach.quarter_car(params)``.
    params : dict, optional
        Quarter-car parameters when `car` is not given.
    name : str
        Name of the composed system.

    Returns
    -------
    control.InterconnectedSystem
        States: the car's (first), then the road's (front, then rear);
        outputs: the car's outputs and ``r`` (or ``rf``, ``rr``) (m); inputs:
        the car's inputs other than the road heights.

    Raises
    ------
    TypeError
        If `road` is not a `BumpRoad`.
    ValueError
        If `car` has neither an input ``r`` nor inputs ``rf`` and ``rr``, or
        `params` is given with `car`.
    """
    road = BumpRoad() if road is None else road
    if not isinstance(road, BumpRoad):
        raise TypeError(f"road must be a BumpRoad, got {type(road).__name__}")
    if car is None:
        car = quarter_car(params)
    elif params is not None:
        raise ValueError("params applies to the default quarter car; pass a configured car "
                         "or params, not both")
    labels = list(car.input_labels)
    if "r" in labels:
        wheels = {"r": road.system()}
    elif "rf" in labels and "rr" in labels:
        wheels = {"rf": road.system("front_road"), "rr": road.system("rear_road")}
    else:
        raise ValueError(f"car must have a road input 'r' or inputs 'rf' and 'rr', got inputs "
                         f"{labels}")
    others = [u for u in labels if u not in wheels]
    return ct.interconnect(
        [car, *wheels.values()],
        connections=[[f"{car.name}.{u}", f"{g.name}.r"] for u, g in wheels.items()],
        inplist=[f"{car.name}.{u}" for u in others], inputs=others,
        outlist=[f"{car.name}.{y}" for y in car.output_labels]
        + [f"{g.name}.r" for g in wheels.values()],
        outputs=list(car.output_labels) + list(wheels), name=name)


@dataclass(frozen=True)
class RoadOutput:
    """An output of the composed state that matters for suspension design.

    Attributes
    ----------
    name : str
        Label.
    unit : str
        Unit of the values.
    fn : callable
        ``fn(X)`` for states X (N, n) returns values (N,).
    c : ndarray or None
        Coefficients when the output is linear, ``fn(X) = X @ c``.
    """

    name: str
    unit: str
    fn: Callable[[FloatArray], FloatArray] = field(repr=False)
    c: FloatArray | None = field(default=None, repr=False)

    def __call__(self, X: ArrayLike) -> FloatArray:
        """Values at states X (N, n) (or (n,)); shape (N,)."""
        return np.asarray(self.fn(np.atleast_2d(np.asarray(X, dtype=float))), dtype=float)


def _linear(c: FloatArray) -> Callable[[FloatArray], FloatArray]:
    def fn(X: FloatArray) -> FloatArray:
        return X @ c

    return fn


def road_outputs(sys: ct.InterconnectedSystem,
                 params: Mapping[str, float] | None = None) -> tuple[RoadOutput, ...]:
    """Suspension travel, relative dynamic tyre load and body acceleration.

    Quarter car (states x1 chassis, x3 wheel displacement, m, first) and
    road height ``r = Σ z_i`` (m):

    * ``suspension_travel = x1 - x3`` (m), positive in extension;
    * ``tyre_load = Kt (x3 - r) / ((Ms + Mus) g)`` (1), the loss of tyre load
      relative to the static load: the tyre leaves the road where it reaches 1;
    * ``body_acceleration = dx2/dt`` (m/s²) from the car's update function,
      nonlinear through the cubic spring.

    Half car (heave z, pitch θ, wheels z_f, z_r first; front and rear road
    heights r_f, r_r), each axle as the quarter car's, the static load of an
    axle being its share of the body, ``M g b/(a+b)`` at the front and
    ``M g a/(a+b)`` at the rear, plus its wheel's weight:

    * ``front_travel = z + aθ - z_f``, ``rear_travel = z - bθ - z_r`` (m);
    * ``front_tyre_load = Ktf (z_f - r_f) / ((M b/(a+b) + mf) g)`` and
      ``rear_tyre_load`` likewise (1);
    * ``body_acceleration = d²z/dt²`` (m/s²) and ``pitch_acceleration =
      d²θ/dt²`` (rad/s²), from the update function.

    Parameters
    ----------
    sys : control.InterconnectedSystem
        From `road_car` with the quarter or the half car.
    params : dict, optional
        Car parameter overrides used for the analysis (as passed to
        `koopreach.KoopmanReach`).

    Returns
    -------
    tuple of RoadOutput
    """
    car = sys.syslist[0]
    p = {**car.params, **(params or {})}
    n = sys.nstates
    field_ = vector_field(sys, params=params)

    def coefficients(*entries: tuple[int | slice, float]) -> FloatArray:
        c = np.zeros(n)
        for k, value in entries:
            c[k] = value
        return c

    def rate(k: int) -> Callable[[FloatArray], FloatArray]:
        def fn(X: FloatArray) -> FloatArray:
            return field_(X.T)[k]

        return fn

    def linear(name: str, unit: str, c: FloatArray) -> RoadOutput:
        return RoadOutput(name, unit, _linear(c), c)

    nroad = sys.syslist[1].nstates
    if len(sys.syslist) == 2:  # the quarter car and its road
        road = slice(car.nstates, car.nstates + nroad)
        tyre = coefficients((2, 1.0), (road, -1.0)) * p["Kt"] / ((p["Ms"] + p["Mus"]) * GRAVITY)
        return (linear("suspension_travel", "m", coefficients((0, 1.0), (2, -1.0))),
                linear("tyre_load", "1", tyre),
                RoadOutput("body_acceleration", "m/s²", rate(1)))
    front = slice(car.nstates, car.nstates + nroad)
    rear = slice(car.nstates + nroad, car.nstates + 2 * nroad)
    a, b = p["a"], p["b"]
    static_f = (p["M"] * b / (a + b) + p["mf"]) * GRAVITY
    static_r = (p["M"] * a / (a + b) + p["mr"]) * GRAVITY
    return (linear("front_travel", "m", coefficients((0, 1.0), (1, a), (2, -1.0))),
            linear("rear_travel", "m", coefficients((0, 1.0), (1, -b), (3, -1.0))),
            linear("front_tyre_load", "1", coefficients((2, 1.0), (front, -1.0)) * p["Ktf"]
                   / static_f),
            linear("rear_tyre_load", "1", coefficients((3, 1.0), (rear, -1.0)) * p["Ktr"]
                   / static_r),
            RoadOutput("body_acceleration", "m/s²", rate(4)),
            RoadOutput("pitch_acceleration", "rad/s²", rate(5)))
