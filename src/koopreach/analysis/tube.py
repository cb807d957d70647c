"""Time-domain tube: many trajectories from an initial set, in one batch.

This is the paper's "time-domain simulation" (Section 6): thousands of
initial states sampled from the initial set are integrated and drawn as a gray
tube, the reference the Koopman reachable sets are compared with.  All
trajectories are integrated together as one stacked state by
`koopreach.flow.flow`, so the cost is a few hundred vectorized evaluations of
the vector field instead of one ODE solve per initial state.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from typing import Protocol

import control as ct
import numpy as np

from ..koopman.flow import flow
from ..systems.dynamics import vector_field

__all__ = ["simulate_tube"]

# DOP853 tolerances on the stacked state.  Its error norm is the RMS over all
# trajectories, so they are set well below the 1e-6 relative accuracy
# promised per trajectory (verified against per-trajectory solves at 1e-12).
#: Relative tolerance of the tube integration.
RTOL = 1e-10
#: Absolute tolerance of the tube integration.
ATOL = 1e-12


class SampleableSet(Protocol):
    """Any set with uniform sampling, e.g. `koopreach.Ball`."""

    ndim: int

    def sample(self, n: int, seed: int = 0) -> np.ndarray:
        """Return n points of the set, shape (n, ndim)."""


def simulate_tube(sys: ct.NonlinearIOSystem, initial_set: SampleableSet,
                  timepts: np.ndarray, n: int = 10000, seed: int = 0,
                  params: Mapping[str, float] | None = None,
                  inputs: np.ndarray | None = None) -> ct.TimeResponseData:
    """Simulate trajectories from `n` random initial states of `initial_set`.

    Parameters
    ----------
    sys : control.NonlinearIOSystem
        Continuous-time system, e.g. `koopreach.quarter_car`; interconnected
        systems and `control.StateSpace` included.  Its update function need
        not broadcast (it is then called state by state, more slowly).
    initial_set : set
        Set of initial states with ``initial_set.sample(n, seed=seed)``
        returning an (n, nstates) array of uniform samples and
        ``initial_set.ndim == sys.nstates``, e.g. `koopreach.Ball`.
    timepts : array_like, shape (T,)
        Strictly increasing times (s) at which to return the states; the
        initial states are at ``timepts[0]``, which must be 0.
    n : int, optional
        Number of trajectories.  Default 10000, as in the paper.
    seed : int, optional
        Seed of the sampling of the initial states.  Default 0.
    params : dict, optional
        Parameter values overriding ``sys.params``.
    inputs : array_like, shape (ninputs,), optional
        Constant input held over the whole simulation (units of the system's
        inputs, e.g. road height in m for the quarter car).  Default zeros.

    Returns
    -------
    control.TimeResponseData
        Multi-trace response with ``time`` of shape (T,), ``states`` of shape
        (nstates, n, T), ``outputs`` of shape (noutputs, n, T) and ``inputs``
        of shape (ninputs, n, T); trace ``j`` (label ``"trace[j]"``) starts at
        the ``j``-th sampled initial state.  Squeezing is off, so these shapes hold for SISO
        systems and for ``n = 1`` too.

    Raises
    ------
    TypeError
        If `n` is not an integer or `sys` is not a nonlinear I/O system.
    ValueError
        If `n` is not positive, `timepts` is not a strictly increasing 1-D
        array of finite times starting at 0, the dimension of `initial_set`
        differs from ``sys.nstates``, or `inputs` has the wrong size.

    Notes
    -----
    The states are integrated by DOP853 (relative tolerance 1e-10, absolute
    1e-12 on the stacked state).  At `timepts` their error is below 1e-6 of
    each state's peak magnitude along its trajectory (about 2e-10 for the
    quarter car, against per-trajectory solves at relative tolerance 1e-12).
    The system is treated as autonomous: its update and output functions
    are evaluated with t = 0.  Outputs are computed from the states by the
    system's output function, batched where it broadcasts.
    """
    if not isinstance(n, numbers.Integral) or isinstance(n, bool):
        raise TypeError(f"n must be an integer, got {n!r}")
    if n < 1:
        raise ValueError(f"n must be positive, got {n}")
    timepts = np.asarray(timepts, dtype=float)
    if timepts.ndim != 1 or timepts.size == 0:
        raise ValueError(f"timepts must be a non-empty 1-D array, got shape {timepts.shape}")
    if not np.all(np.isfinite(timepts)):
        raise ValueError("timepts must be finite")
    if timepts[0] != 0.0:
        raise ValueError(f"timepts must start at 0, got {timepts[0]}")
    if np.any(np.diff(timepts) <= 0.0):
        raise ValueError("timepts must be strictly increasing")
    if not isinstance(sys, ct.NonlinearIOSystem):
        raise TypeError(
            f"sys must be a control.NonlinearIOSystem, got {type(sys).__name__}")
    if initial_set.ndim != sys.nstates:
        raise ValueError(f"initial_set has dimension {initial_set.ndim}, "
                         f"but {sys.name} has {sys.nstates} states")
    u = np.zeros(sys.ninputs) if inputs is None else np.asarray(inputs, dtype=float)
    if u.shape != (sys.ninputs,):
        raise ValueError(f"inputs must have shape ({sys.ninputs},), got {u.shape}")
    params = dict(params or {})
    field = vector_field(sys, u, params)

    X0 = np.asarray(initial_set.sample(n, seed=seed), dtype=float)
    if X0.shape != (n, sys.nstates):
        raise ValueError(f"initial_set.sample returned shape {X0.shape}, "
                         f"expected ({n}, {sys.nstates})")
    states = flow(field, X0.T, timepts, rtol=RTOL, atol=ATOL)

    # One batched call of the output map on all (trace, time) pairs at once.
    nx, T = sys.nstates, timepts.size
    U = np.broadcast_to(u[:, None, None], (sys.ninputs, n, T))
    outputs = field.output(states.reshape(nx, n * T)).reshape(sys.noutputs, n, T)

    return ct.TimeResponseData(
        time=timepts, outputs=outputs, states=states, inputs=U, issiso=sys.issiso(),
        output_labels=sys.output_labels, state_labels=sys.state_labels,
        input_labels=sys.input_labels, title=f"Time-domain tube of {sys.name}",
        sysname=sys.name, params={**sys.params, **params}, multi_trace=True,
        trace_labels=[f"trace[{j}]" for j in range(n)], squeeze=False, plot_inputs=False)
