"""Batched time integration of many initial states of one vector field.

`flow` is the accurate reference (DOP853 with tight tolerances) used for the
time-domain tube, for the data that eigenfunctions are fitted on, and by the
accuracy checks; `rk4` is the fixed-step baseline the benchmarks compare the
Koopman queries with.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.integrate import solve_ivp

__all__ = ["flow", "rk4"]

Field = Callable[[np.ndarray], np.ndarray]


def flow(field: Field, X0: np.ndarray, timepts: np.ndarray, *, rtol: float = 1e-10,
         atol: float = 1e-12) -> np.ndarray:
    """Integrate ``dx/dt = field(x)`` from every column of `X0` at once.

    All N trajectories are stacked into one state of dimension n·N and
    integrated by DOP853, so the step size is set by the fastest trajectory
    and the error control is uniform across them.

    Parameters
    ----------
    field : callable
        ``field(X)`` for X of shape (n, N), returning (n, N).
    X0 : ndarray, shape (n, N)
        Initial states, one per column.
    timepts : array_like, shape (T,)
        Monotone times, starting at the initial time; decreasing times
        integrate backward.
    rtol, atol : float
        Tolerances of DOP853.

    Returns
    -------
    ndarray, shape (n, N, T)
        The states at `timepts`.
    """
    X0 = np.asarray(X0, float)
    n, N = X0.shape
    timepts = np.asarray(timepts, float).reshape(-1)
    if timepts.size == 1 or np.all(timepts == timepts[0]):
        return np.repeat(X0[:, :, None], timepts.size, axis=2)

    def rhs(_t: float, y: np.ndarray) -> np.ndarray:
        return field(y.reshape(n, N)).reshape(-1)

    sol = solve_ivp(rhs, (timepts[0], timepts[-1]), X0.reshape(-1), method="DOP853",
                    t_eval=timepts, rtol=rtol, atol=atol)
    if not sol.success:
        raise RuntimeError(f"integration failed: {sol.message}")
    return sol.y.reshape(n, N, timepts.size)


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
