"""Batched time integration of many initial states of one vector field.

`flow` is the accurate reference (DOP853 with tight tolerances) used for the
time-domain tube, for the data that eigenfunctions are fitted on, and by the
accuracy checks; `rk4` is the fixed-step baseline the benchmarks compare the
Koopman queries with.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
from scipy.integrate import DOP853

from ..config import defaults

__all__ = ["IntegrationError", "check_size", "flow", "rk4"]

Field = Callable[[np.ndarray], np.ndarray]
#: ``field(t, X)`` of a time-varying system: t (s), X (n, N) -> (n, N).
TimeField = Callable[[float, np.ndarray], np.ndarray]


_MAX_LISTED = 10  # trajectory indices named in an error message


class IntegrationError(RuntimeError):
    """The flow could not be integrated over the requested times.

    Raised when trajectories blow up (finite-time escape, or a rate of
    change too fast for DOP853's step size to follow in floating point): the
    message names them, their initial and last states and the time.

    Attributes
    ----------
    t : float
        Time (s) the integration reached.
    trajectories : tuple of int
        Indices of the trajectories (columns of ``X0``) at fault.
    """

    def __init__(self, message: str, t: float, trajectories: tuple[int, ...]) -> None:
        super().__init__(message)
        self.t = t
        self.trajectories = trajectories

    def __reduce__(self) -> tuple[type, tuple[str, float, tuple[int, ...]]]:
        # Pickled with its attributes: a process pool's worker raising it
        # would otherwise reach the caller as a BrokenProcessPool.
        return type(self), (str(self), self.t, self.trajectories)


def check_size(shape: tuple[int, ...], what: str, names: str, advice: str) -> None:
    """Refuse up front an output of float64 arrays above ``flow.max_output_bytes``.

    Parameters
    ----------
    shape : tuple of int
        Dimensions whose product is the number of float64 values.
    what : str
        What would be allocated, e.g. ``"the trajectories"``.
    names : str
        What the dimensions are, e.g. ``"states x trajectories x times"``.
    advice : str
        What to change to fit.

    Raises
    ------
    ValueError
        If ``8·prod(shape)`` bytes exceed ``flow.max_output_bytes`` of
        `koopreach.config`, with the estimate.
    """
    nbytes = 8 * math.prod(shape)
    limit = defaults["flow.max_output_bytes"]
    if nbytes > limit:
        raise ValueError(
            f"{what} would take {nbytes / 2**30:.3g} GiB ({' x '.join(map(str, shape))} "
            f"{names} x 8 bytes), above koopreach.config.defaults['flow.max_output_bytes'] = "
            f"{limit / 2**30:.3g} GiB; {advice}")


def _fmt(x: np.ndarray) -> str:
    """A short text form of a vector."""
    return "[" + ", ".join(f"{v:.4g}" for v in np.asarray(x).reshape(-1)) + "]"


def _listed(idx: np.ndarray) -> str:
    shown = ", ".join(str(int(j)) for j in idx[:_MAX_LISTED])
    return shown + (f", ... ({idx.size} in all)" if idx.size > _MAX_LISTED else "")


#: A state this large (any coordinate) has escaped: no model's domain reaches it.
_ESCAPED = 1e100


def _blow_up(t: float, X0: np.ndarray, Y: np.ndarray, cols: np.ndarray, rate: np.ndarray
             ) -> IntegrationError:
    """The error for trajectories `cols` (fastest first) that blow up near time t (s)."""
    j = cols[0]
    return IntegrationError(
        f"{cols.size} of {Y.shape[1]} trajectories blow up near t={t:.6g} s (the step size "
        "fell below the floating-point spacing of t there), indices "
        f"{_listed(cols)}: trajectory {j}, from x0={_fmt(X0[:, j])}, is at x={_fmt(Y[:, j])}"
        f" with |dx/dt|/|x| = {rate[j]:.3g} 1/s. Use a horizon shorter than {abs(t):.6g} s "
        "or a smaller set that excludes these initial states",
        float(t), tuple(int(c) for c in cols))


def flow(field: Field | TimeField, X0: np.ndarray, timepts: np.ndarray, *,
         rtol: float = 1e-10, atol: float = 1e-12,
         time_dependent: bool = False) -> np.ndarray:
    """Integrate ``dx/dt = field(x)`` (or ``field(t, x)``) from every column of `X0` at once.

    All N trajectories are stacked into one state of dimension n·N and
    integrated by DOP853, so the step size is set by the fastest trajectory
    and the error control is uniform across them.  The steps and the
    interpolation at `timepts` are those of
    ``scipy.integrate.solve_ivp(..., method="DOP853", t_eval=timepts)``
    (same results), written into one preallocated array.

    Parameters
    ----------
    field : callable
        ``field(X)`` for X of shape (n, N), returning (n, N); with
        `time_dependent`, ``field(t, X)`` with t the time (s).
    X0 : ndarray, shape (n, N)
        Initial states, one per column, finite.
    timepts : array_like, shape (T,) or (N, T)
        Strictly monotone times (s), starting at the initial time;
        decreasing times integrate backward.  Shape (N, T): output times of
        each trajectory (row j for column j of `X0`), non-decreasing along
        each row, all from the common initial time ``timepts.min()``
        forward; each is interpolated in the step that holds it, column by
        column (the road events of `koopreach.analysis.envelope`, whose
        trajectories switch at their own times).
    rtol, atol : float
        Tolerances of DOP853.
    time_dependent : bool, optional
        Call ``field(t, X)`` instead of ``field(X)``.  Default False.

    Returns
    -------
    ndarray, shape (n, N, T)
        The states at `timepts` (for (N, T) times, column j at row j's).

    Raises
    ------
    ValueError
        If `X0` is not a finite (n, N) array, `timepts` is not finite and
        strictly monotone, the output would exceed ``flow.max_output_bytes``
        (`koopreach.config`), or the field returns a non-finite value at a
        finite state below 1e100 in every coordinate (the message names the
        trajectory, state and time).
    IntegrationError
        If trajectories blow up: the step size falls below the spacing of
        floating-point times near a blow-up, or a step lands where a
        coordinate reaches 1e100 and the field overflows (the message names
        the trajectories, their states and the time).
    """
    X0 = np.asarray(X0, float)
    if X0.ndim != 2:
        raise ValueError(f"X0 must have shape (n, N), got {X0.shape}")
    n, N = X0.shape
    bad = np.flatnonzero(~np.isfinite(X0).all(axis=0))
    if bad.size:
        raise ValueError(f"X0 must be finite; trajectories {_listed(bad)} are not, e.g. "
                         f"x0={_fmt(X0[:, bad[0]])}")
    timepts = np.asarray(timepts, float)
    if timepts.ndim == 2:
        return _flow_rows(field, X0, timepts, rtol, atol, time_dependent)
    timepts = timepts.reshape(-1)
    T = timepts.size
    check_size((n, N, T), "the trajectories", "states x trajectories x times",
               "request fewer output times (timepts) or a shorter horizon t, or fewer "
               "initial states")
    if not np.all(np.isfinite(timepts)):
        raise ValueError(f"timepts must be finite, got {timepts[~np.isfinite(timepts)][:3]}")
    if T == 0:
        return np.empty((n, N, 0))
    if T == 1 or np.all(timepts == timepts[0]):
        return np.repeat(X0[:, :, None], T, axis=2)
    steps = np.diff(timepts)
    sign = 1.0 if steps[0] > 0 else -1.0
    if not np.all(sign * steps > 0):
        raise ValueError("timepts must be strictly increasing or strictly decreasing")

    out = np.empty((n * N, T))
    grid = sign * timepts  # increasing
    done = 0
    for solver in _steps(field, X0, timepts[0], timepts[-1], rtol, atol, time_dependent):
        reached = int(np.searchsorted(grid, sign * solver.t, side="right"))
        if reached > done:
            out[:, done:reached] = solver.dense_output()(timepts[done:reached])
            done = reached
        if done == T:
            break
    return out.reshape(n, N, T)


def _steps(field: Field | TimeField, X0: np.ndarray, t0: float, t1: float, rtol: float,
           atol: float, time_dependent: bool) -> Iterator[DOP853]:
    """The DOP853 solver of `flow` after each step from t0 towards t1 (errors raised)."""
    n, N = X0.shape

    def evaluate(t: float, Y: np.ndarray) -> np.ndarray:
        return np.asarray(field(t, Y) if time_dependent else field(Y), float).reshape(n, N)

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        Y = y.reshape(n, N)
        F = evaluate(t, Y)
        if not np.isfinite(F).all():
            bad = np.flatnonzero(~np.isfinite(F).all(axis=0))
            j = bad[0]
            if np.all(np.abs(Y[:, bad]).max(axis=0) >= _ESCAPED):
                # A large step of a loose tolerance can land an escaping
                # trajectory where f overflows before the step size collapses.
                raise IntegrationError(
                    f"{bad.size} of {N} trajectories escape to infinity near t={t:.6g} s, "
                    f"indices {_listed(bad)}: trajectory {j}, from x0={_fmt(X0[:, j])}, is at "
                    f"x={_fmt(Y[:, j])}, where the field overflows. Use a horizon shorter than "
                    f"{abs(t):.6g} s or a smaller set that excludes these initial states",
                    float(t), tuple(int(c) for c in bad))
            raise ValueError(
                f"the vector field is not finite on trajectory {j} (from x0={_fmt(X0[:, j])})"
                f" at t={t:.6g} s: f({_fmt(Y[:, j])}) = {_fmt(F[:, j])}; the update function"
                " must be finite on every state the trajectories visit (check its domain,"
                " e.g. square roots or divisions, or shrink the set)")
        return F.reshape(-1)

    solver = DOP853(rhs, t0, X0.reshape(-1), t1, rtol=rtol, atol=atol)
    while solver.status == "running":
        solver.step()
        if solver.status == "failed":
            # The step size fell below the spacing of t: the trajectories that change
            # fastest relative to their size (|dx/dt| / |x|) force it down.
            Y = solver.y.reshape(n, N)
            F = evaluate(solver.t, Y)
            rate = np.abs(F).max(axis=0) / np.maximum(np.abs(Y).max(axis=0), atol / rtol)
            order = np.argsort(-rate, kind="stable")
            cols = order[rate[order] >= 1e-2 * rate[order[0]]]
            raise _blow_up(solver.t, X0, Y, cols, rate)
        yield solver


def _flow_rows(field: Field | TimeField, X0: np.ndarray, times: np.ndarray, rtol: float,
               atol: float, time_dependent: bool) -> np.ndarray:
    """`flow` with output times per trajectory, times (N, T) (see there)."""
    n, N = X0.shape
    if times.shape[0] != N:
        raise ValueError(f"timepts of shape (N, T) needs N = {N} rows (one per trajectory), "
                         f"got {times.shape}")
    if not np.all(np.isfinite(times)):
        raise ValueError("timepts must be finite")
    if np.any(np.diff(times, axis=1) < 0):
        raise ValueError("timepts of shape (N, T) must be non-decreasing along each row")
    T = times.shape[1]
    check_size((n, N, T), "the trajectories", "states x trajectories x times",
               "request fewer output times (timepts) or fewer initial states")
    out = np.empty((n, N, T))
    if T == 0:
        return out
    t0, t1 = float(times.min()), float(times.max())
    if t1 == t0:
        out[:] = X0[:, :, None]
        return out
    filled = times <= t0
    out[:, filled] = np.repeat(X0[:, :, None], T, axis=2)[:, filled]
    for solver in _steps(field, X0, t0, t1, rtol, atol, time_dependent):
        due = ~filled & (times <= solver.t)
        if due.any():
            rows, cols = np.nonzero(due)
            out[:, rows, cols] = _dense_columns(solver.dense_output(), n, N, rows,
                                                times[rows, cols])
            filled |= due
        if filled.all():
            break
    return out


def _dense_columns(dense: Any, n: int, N: int, cols: np.ndarray, t: np.ndarray
                   ) -> np.ndarray:
    """DOP853's dense output of trajectories `cols` at their own times t: (n, K).

    Scipy's `Dop853DenseOutput` evaluates every component at one time; this
    is its polynomial (same arithmetic) restricted to one trajectory per time.
    """
    x = (t - dense.t_old) / dense.h
    F = dense.F.reshape(dense.F.shape[0], n, N)[:, :, cols]  # (7, n, K)
    y = np.zeros((n, cols.size))
    for i, f in enumerate(reversed(F)):
        y += f
        y *= x if i % 2 == 0 else 1 - x
    return y + dense.y_old.reshape(n, N)[:, cols]


def rk4(field: Field, X0: np.ndarray, t: float, steps: int) -> np.ndarray:
    """Classical fixed-step Runge–Kutta from time 0 to `t` (negative: backward).

    Parameters
    ----------
    field : callable
        ``field(X)`` for X of shape (n, N).
    X0 : ndarray, shape (n, N)
        Initial states.
    t : float
        Final time.
    steps : int
        Number of equal steps.

    Returns
    -------
    ndarray, shape (n, N)
    """
    X = np.array(X0, float)
    h = t / steps
    for _ in range(steps):
        k1 = field(X)
        k2 = field(X + 0.5 * h * k1)
        k3 = field(X + 0.5 * h * k2)
        k4 = field(X + h * k3)
        X = X + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return X
