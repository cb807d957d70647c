"""Time-domain tube: many trajectories from an initial set, in one batch.

This is the paper's "time-domain simulation" (Section 6): thousands of
initial states sampled from the initial set are integrated and drawn as a gray
tube, the reference the Koopman reachable sets are compared with.  All
trajectories are integrated together as one stacked state by
`koopreach.koopman.flow.flow`, so the cost is a few hundred vectorized
evaluations of the vector field instead of one ODE solve per initial state.
Backward tubes (``direction="backward"``) integrate from the target set
toward negative times, the time-domain counterpart of backward reachable
sets.  The update and output functions are evaluated at the true time, so
time-varying systems are simulated correctly.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from typing import Protocol

import control as ct
import numpy as np

from ..koopman.flow import check_size, flow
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
                  inputs: np.ndarray | None = None,
                  direction: str = "forward") -> ct.TimeResponseData:
    """Simulate trajectories from `n` random initial states of `initial_set`.

    Parameters
    ----------
    sys : control.NonlinearIOSystem
        Continuous-time system, e.g. `koopreach.quarter_car`; interconnected
        systems, `control.StateSpace` and time-varying update functions
        included.  Its update function need not broadcast (it is then called
        state by state, more slowly).
    initial_set : set
        Set of initial states with ``initial_set.sample(n, seed=seed)``
        returning an (n, nstates) array of uniform samples and
        ``initial_set.ndim == sys.nstates``, e.g. `koopreach.Ball`; for a
        backward tube, the target set.
    timepts : array_like, shape (T,)
        Strictly increasing durations (s) at which to return the states,
        starting at 0 (the initial states).  A backward tube returns the
        states at times ``-timepts``.
    n : int, optional
        Number of trajectories.  Default 10000, as in the paper.
    seed : int, optional
        Seed of the sampling of the initial states.  Default 0.
    params : dict, optional
        Parameter values overriding ``sys.params``.
    inputs : array_like, shape (ninputs,), optional
        Constant input held over the whole simulation (units of the system's
        inputs, e.g. road height in m for the quarter car).  Default zeros.
    direction : {'forward', 'backward'}, optional
        Integrate forward in time (default), or backward from the set at
        t = 0, as for `koopreach.KoopmanReach.backward`.

    Returns
    -------
    control.TimeResponseData
        Multi-trace response with ``time`` of shape (T,) (``timepts``, or
        ``-timepts`` running backward from 0 for a backward tube), ``states``
        of shape (nstates, n, T), ``outputs`` of shape (noutputs, n, T) and
        ``inputs`` of shape (ninputs, n, T); trace ``j`` (label
        ``"trace[j]"``) starts at the ``j``-th sampled initial state.
        Squeezing is off, so these shapes hold for SISO systems and for
        ``n = 1`` too.

    Raises
    ------
    TypeError
        If `n` is not an integer or `sys` is not a nonlinear I/O system.
    ValueError
        If `n` is not positive, `timepts` is not a strictly increasing 1-D
        array of finite times starting at 0, `direction` is unknown, the
        dimension of `initial_set` differs from ``sys.nstates``, `inputs` has
        the wrong size, `params` names a parameter `sys` does not read
        (`koopreach.systems.dynamics.check_param_names`), the response would take more than
        ``flow.max_output_bytes`` of `koopreach.config`, or the vector field is not
        finite on a visited state.
    koopreach.koopman.flow.IntegrationError
        If trajectories diverge within the horizon (the message names them).

    Notes
    -----
    The states are integrated by DOP853 (relative tolerance 1e-10, absolute
    1e-12 on the stacked state).  At `timepts` their error is below 1e-6 of
    each state's peak magnitude along its trajectory (about 2e-10 for the
    quarter car, against per-trajectory solves at relative tolerance 1e-12).
    The update and output functions are called with the true time t (s),
    as `control.input_output_response` does; outputs are computed from the
    states by the system's output function, batched where it broadcasts.
    """
    if not isinstance(n, numbers.Integral) or isinstance(n, bool):
        raise TypeError(f"n must be an integer, got {n!r}")
    if n < 1:
        raise ValueError(f"n must be positive, got {n}")
    if direction not in ("forward", "backward"):
        raise ValueError(f"direction must be 'forward' or 'backward', got {direction!r}")
    timepts = np.asarray(timepts, dtype=float)
    if timepts.ndim != 1 or timepts.size == 0:
        raise ValueError(f"timepts must be a non-empty 1-D array, got shape {timepts.shape}")
    if not np.all(np.isfinite(timepts)):
        raise ValueError("timepts must be finite")
    if timepts[0] != 0.0:
        raise ValueError(f"timepts must start at 0, got {timepts[0]}")
    if np.any(np.diff(timepts) <= 0.0):
        hint = (" (for a backward tube pass direction='backward' with increasing timepts)"
                if np.all(np.diff(timepts) < 0.0) else "")
        raise ValueError(f"timepts must be strictly increasing{hint}")
    if not isinstance(sys, ct.NonlinearIOSystem):
        raise TypeError(
            f"sys must be a control.NonlinearIOSystem, got {type(sys).__name__}")
    if initial_set.ndim != sys.nstates:
        raise ValueError(f"initial_set has dimension {initial_set.ndim}, "
                         f"but {sys.name} has {sys.nstates} states")
    u = np.zeros(sys.ninputs) if inputs is None else np.asarray(inputs, dtype=float)
    if u.shape != (sys.ninputs,):
        raise ValueError(f"inputs must have shape ({sys.ninputs},), got {u.shape}")
    nx, ny, T = sys.nstates, sys.noutputs, timepts.size
    check_size((nx + ny + sys.ninputs, n, T), "the tube",
               "(states + outputs + inputs) x trajectories x times",
               "request fewer timepts, a shorter horizon or a smaller n")
    params = dict(params or {})
    field = vector_field(sys, u, params)

    X0 = np.asarray(initial_set.sample(n, seed=seed), dtype=float)
    if X0.shape != (n, sys.nstates):
        raise ValueError(f"initial_set.sample returned shape {X0.shape}, "
                         f"expected ({n}, {sys.nstates})")
    times = timepts if direction == "forward" else 0.0 - timepts  # no -0.0
    states = flow(field.at, X0.T, times, rtol=RTOL, atol=ATOL, time_dependent=True)
    outputs = np.empty((ny, n, T))
    for k, tk in enumerate(times):
        outputs[:, :, k] = field.output(states[:, :, k], tk)
    U = np.broadcast_to(u[:, None, None], (sys.ninputs, n, T))

    title = ("Time-domain tube" if direction == "forward" else "Backward time-domain tube")
    return ct.TimeResponseData(
        time=times, outputs=outputs, states=states, inputs=U, issiso=sys.issiso(),
        output_labels=sys.output_labels, state_labels=sys.state_labels,
        input_labels=sys.input_labels, title=f"{title} of {sys.name}",
        sysname=sys.name, params={**sys.params, **params}, multi_trace=True,
        trace_labels=[f"trace[{j}]" for j in range(n)], squeeze=False, plot_inputs=False)
