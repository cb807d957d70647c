"""Batched evaluation of a python-control system's vector field.

Every algorithm in koopreach evaluates ``f(x) = updfcn(t, x, u, params)`` on
many states at once, with the inputs held fixed.  `vector_field` turns any
`control.NonlinearIOSystem` (an `InterconnectedSystem` and a `StateSpace`
too) into a callable on arrays of shape ``(nstates, N)``.

Whether a user's update function broadcasts over a batch of states is
detected, never assumed: the batch result on a few probe states is compared
with point-by-point calls, and the system falls back to a Python loop where
they differ or the batch call fails.  Interconnected systems are evaluated
subsystem by subsystem, so a loop closed with `control.interconnect` around
a broadcasting plant is itself batched.

A `VectorField` pickles whenever its system does.  python-control's own
`InterconnectedSystem` and `StateSpace` (and `LinearICSystem`) do not: their
constructors store local closures as update and output functions.  Importing
this module registers picklers for these three classes (`copyreg`) that
store everything else and rebuild the closures as module-level callables with
the same results, so interconnected and linear systems can be sent to
process pools too; `copy.deepcopy` of them then rebinds those functions to the
copy.
"""

from __future__ import annotations

import copyreg
import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import control as ct
import numpy as np

from ..config import defaults

__all__ = ["VectorField", "check_param_names", "known_params", "vector_field"]

#: ``fn(t, X, U) -> Y`` on batches: t (s), X (nstates, N), U (ninputs, N), Y (k, N).
BatchFn = Callable[[float, np.ndarray, np.ndarray], np.ndarray]



class _OwnFunction:
    """The update or output closure of a python-control constructor, picklable.

    Same results as the closure it stands for: ``A x + B u`` (``C x + D u``)
    for a `StateSpace`, ``_rhs`` (``_out``) after ``_update_params`` for an
    `InterconnectedSystem`.
    """

    def __init__(self, sys: ct.NonlinearIOSystem, which: str) -> None:
        self.sys, self.which = sys, which

    def __call__(self, t: float, x: np.ndarray, u: np.ndarray, params: dict) -> np.ndarray:
        sys = self.sys
        if isinstance(sys, ct.StateSpace):
            A, B = (sys.A, sys.B) if self.which == "updfcn" else (sys.C, sys.D)
            return A @ np.atleast_1d(x) + B @ np.atleast_1d(u)
        sys._update_params(params)
        return (sys._rhs if self.which == "updfcn" else sys._out)(t, x, u)


def _rebuild_system(cls: type, state: dict) -> ct.NonlinearIOSystem:
    """Unpickle a system reduced by `_reduce_system`."""
    sys = cls.__new__(cls)
    sys.__dict__.update(state)
    sys.updfcn = _OwnFunction(sys, "updfcn")
    sys.outfcn = _OwnFunction(sys, "outfcn")
    return sys


def _reduce_system(sys: ct.NonlinearIOSystem) -> tuple[Callable, tuple[type, dict]]:
    """Pickle a python-control system without its constructor's closures."""
    state = {k: v for k, v in sys.__dict__.items() if k not in ("updfcn", "outfcn")}
    return _rebuild_system, (type(sys), state)


for _cls in (ct.InterconnectedSystem, ct.StateSpace, ct.LinearICSystem):
    copyreg.pickle(_cls, _reduce_system)


class _Pointwise:
    """``fn(t, x, u, params)`` called state by state on a batch (any update function).

    The states and inputs are copied once per call into rows (so a function
    that writes into its arguments cannot corrupt the caller's batch) and the
    N results are converted to one array at the end, the least Python work
    per state a scalar-only function allows.
    """

    def __init__(self, fn: Callable, params: dict, nout: int) -> None:
        self.fn, self.params, self.nout = fn, params, nout

    def __call__(self, t: float, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        N = X.shape[1]
        fn, params = self.fn, self.params
        rows = [fn(t, x, u, params) for x, u in zip(np.array(X.T), np.array(U.T), strict=True)]
        out = np.asarray(rows, float).reshape(N, -1) if N else np.empty((0, self.nout))
        if out.shape[1] != self.nout:
            raise ValueError(f"{getattr(fn, '__name__', fn)!r} returned {out.shape[1]} values "
                             f"per state, expected {self.nout}")
        return out.T


class _Broadcast:
    """``fn(t, X, U, params)`` called once on the whole batch (a broadcasting function)."""

    def __init__(self, fn: Callable, params: dict, nout: int) -> None:
        self.fn, self.params, self.nout = fn, params, nout

    def __call__(self, t: float, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        return np.asarray(self.fn(t, X, U, self.params), float).reshape(self.nout, X.shape[1])


class _Linear:
    """``A @ X + B @ U`` (a `control.StateSpace`'s update or output map)."""

    def __init__(self, A: np.ndarray, B: np.ndarray) -> None:
        self.A, self.B = A, B

    def __call__(self, t: float, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        return self.A @ X + self.B @ U


def _no_states(t: float, X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """The update map of a system without states: shape (0, N)."""
    return np.zeros((0, X.shape[1]))


def _states_out(t: float, X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """The output map of a system without an output function: its states."""
    return X


def _batched(fn: Callable, t: float, params: dict, nout: int, nstates: int,
             ninputs: int) -> tuple[BatchFn, bool]:
    """Wrap ``fn(t, x, u, params)``; return (batch function, broadcasts)."""
    pointwise = _Pointwise(fn, params, nout)
    batch = _Broadcast(fn, params, nout)
    # Distinct probe states (and inputs): a function that silently mixes
    # columns, or returns a wrong shape, is caught here.
    rng = np.random.default_rng(12345)
    X = rng.uniform(-1.0, 1.0, (nstates, 3))
    U = rng.uniform(-1.0, 1.0, (ninputs, 3))
    try:
        with np.errstate(all="ignore"):
            ok = np.allclose(batch(t, X, U), pointwise(t, X, U), rtol=1e-10, atol=1e-12,
                             equal_nan=True)
    except Exception:  # any failure of the batch call means: loop instead
        ok = False
    return (batch if ok else pointwise), ok


@dataclass
class _Node:
    rhs: BatchFn
    out: BatchFn
    broadcasts: bool


def _node(sys: ct.InputOutputSystem, params: Mapping, t: float) -> _Node:
    if isinstance(sys, ct.StateSpace):
        A, B, C, D = (np.asarray(m, float) for m in (sys.A, sys.B, sys.C, sys.D))
        return _Node(_Linear(A, B), _Linear(C, D), True)
    if isinstance(sys, ct.InterconnectedSystem):
        return _interconnected(sys, params, t)
    if not isinstance(sys, ct.NonlinearIOSystem):
        raise TypeError(
            f"sys must be a control.NonlinearIOSystem or StateSpace, got {type(sys).__name__}")
    local = {**sys.params, **params}
    n, m, p = sys.nstates, sys.ninputs, sys.noutputs
    if sys.nstates and sys.updfcn is not None:
        rhs, rhs_ok = _batched(sys.updfcn, t, local, n, n, m)
    else:
        rhs, rhs_ok = _no_states, True
    if sys.outfcn is None:
        out, out_ok = _states_out, True
    else:
        out, out_ok = _batched(sys.outfcn, t, local, p, n, m)
    return _Node(rhs, out, rhs_ok and out_ok)


class _Interconnected:
    """Batched twin of ``InterconnectedSystem._rhs`` and ``_out`` (same fixed-point loop)."""

    def __init__(self, sys: ct.InterconnectedSystem, nodes: list[_Node]) -> None:
        self.name = sys.name
        self.nodes = nodes
        self.sidx = np.cumsum([0] + [s.nstates for s in sys.syslist])
        self.iidx = np.cumsum([0] + [s.ninputs for s in sys.syslist])
        self.cmap, self.imap, self.omap = sys.connect_map, sys.input_map, sys.output_map
        self.noutputs = self.cmap.shape[1]

    def _static_io(self, t: float, X: np.ndarray, U: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        sidx, iidx = self.sidx, self.iidx
        ext = self.imap @ U
        ulist = ext.copy()
        for _ in range(len(self.nodes) + 1):
            ylist = np.concatenate(
                [nd.out(t, X[sidx[k]:sidx[k + 1]], ulist[iidx[k]:iidx[k + 1]])
                 for k, nd in enumerate(self.nodes)] or [np.zeros((0, X.shape[1]))])
            new = self.cmap @ ylist[:self.noutputs] + ext
            if np.array_equal(new, ulist):
                return ulist, np.concatenate([ylist, ulist])
            ulist = new
        raise RuntimeError(f"algebraic loop detected in {self.name!r}: its static "
                           "signals did not settle")

    def rhs(self, t: float, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """The stacked subsystem state derivatives."""
        ulist, _ = self._static_io(t, X, U)
        sidx, iidx = self.sidx, self.iidx
        return np.concatenate(
            [nd.rhs(t, X[sidx[k]:sidx[k + 1]], ulist[iidx[k]:iidx[k + 1]])
             for k, nd in enumerate(self.nodes)])

    def out(self, t: float, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """The interconnection's outputs."""
        return self.omap @ self._static_io(t, X, U)[1]


def _interconnected(sys: ct.InterconnectedSystem, params: Mapping, t: float) -> _Node:
    glob = {**sys.params, **params}
    ic = _Interconnected(sys, [_node(s, glob, t) for s in sys.syslist])
    return _Node(ic.rhs, ic.out, all(nd.broadcasts for nd in ic.nodes))


@dataclass(frozen=True)
class VectorField:
    """The vector field ``f(x) = updfcn(t, x, u, params)``, batched.

    Calling it evaluates f at its own time `t` (koopreach's estimators treat
    systems as autonomous); `at` evaluates at any time, for time-domain
    simulation.  It pickles whenever the system does (its update and output
    functions are module-level functions), so fitted estimators can be sent
    to worker processes.

    Parameters
    ----------
    sys : control.NonlinearIOSystem
        The system (inputs held at `u`).
    u : ndarray, shape (ninputs,)
        The constant input.
    params : dict
        Parameter values overriding ``sys.params``.
    broadcasts : bool
        True when the update function accepted a batch of states; False when
        it is evaluated point by point (correct, slower).
    t : float
        Time (s) at which ``field(X)`` evaluates the update function.
    """

    sys: ct.NonlinearIOSystem
    u: np.ndarray
    params: dict
    broadcasts: bool
    t: float
    _rhs: BatchFn = field(repr=False, compare=False)
    _out: BatchFn = field(repr=False, compare=False)

    @property
    def nstates(self) -> int:
        """Number of states n."""
        return self.sys.nstates

    def _inputs(self, N: int) -> np.ndarray:
        return np.broadcast_to(self.u[:, None], (self.u.size, N))

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """Evaluate f at time `t` on states X of shape (n, N) (or (n,)); same shape out."""
        return self.at(self.t, X)

    def at(self, t: float, X: np.ndarray) -> np.ndarray:
        """Evaluate the update function at time t (s) on states X (n, N) or (n,).

        Parameters
        ----------
        t : float
            Time (s).
        X : ndarray, shape (n, N) or (n,)
            States.

        Returns
        -------
        ndarray, the shape of X
            The state derivatives.
        """
        X = np.asarray(X, float)
        X2 = X.reshape(self.nstates, -1)
        F = self._rhs(float(t), X2, self._inputs(X2.shape[1]))
        return F.reshape(-1) if X.ndim == 1 else F

    def output(self, X: np.ndarray, t: float | None = None) -> np.ndarray:
        """Evaluate the system's outputs on states X.

        Parameters
        ----------
        X : ndarray, shape (n, N) or (n,)
            States.
        t : float, optional
            Time (s) passed to the output function.  Default: the field's own `t`.

        Returns
        -------
        ndarray, shape (noutputs, N)
            The outputs, in the units of the system's outputs.
        """
        X2 = np.asarray(X, float).reshape(self.nstates, -1)
        when = self.t if t is None else float(t)
        return np.asarray(self._out(when, X2, self._inputs(X2.shape[1])),
                          float).reshape(-1, X2.shape[1])

    def jacobian(self, x: np.ndarray, rel_step: float = 1e-5) -> np.ndarray:
        """Jacobian Df(x), shape (n, n), by central differences in one batch.

        The truncation error is O(h²) with ``h = rel_step·max(1, |x_j|)``, far
        below the O(h) of one-sided differences.
        """
        x = np.asarray(x, float).reshape(-1)
        n = x.size
        h = rel_step * np.maximum(1.0, np.abs(x))
        E = np.diag(h)
        F = self(np.concatenate([x[:, None] + E, x[:, None] - E], axis=1))
        return (F[:, :n] - F[:, n:]) / (2.0 * h)

    @functools.cached_property
    def autonomous(self) -> bool:
        """Whether the update function does not depend on time, on probe states.

        f is evaluated at `t` and at ``t + dynamics.time_probes``
        (`koopreach.config`) on 16 states spread over [-10, 10]^n; it is
        autonomous if all values agree to ``dynamics.time_rtol``.  Computed
        once, on first access.  To check on the states a computation actually
        uses, call `require_autonomous` with them.
        """
        return self._time_dependence(None) is None

    def require_autonomous(self, X: np.ndarray | None = None) -> None:
        """Raise ValueError if the update function depends on time t.

        Parameters
        ----------
        X : ndarray, shape (n, N), optional
            States to check on (e.g. the data states of a fit), in addition to
            the probe states of `autonomous`.

        Raises
        ------
        ValueError
            If f differs between `t` and one of ``t + dynamics.time_probes``
            (`koopreach.config`) on one of the states, naming the system, the state and the times.
        """
        if X is None and self.autonomous:
            return
        found = self._time_dependence(X)
        if found is not None:
            raise ValueError(
                f"the update function of {self.sys.name!r} depends on time t: {found}; "
                "koopreach treats systems as autonomous (time-invariant), so its reachable "
                "sets would be wrong; for time-domain simulation use simulate_tube, which "
                "integrates f(t, x)")

    def _time_dependence(self, X: np.ndarray | None) -> str | None:
        """A description of where f depends on t, or None if it does not."""
        rng = np.random.default_rng(2024)
        P = rng.uniform(-1.0, 1.0, (self.nstates, 8))
        states = [P, 10.0 * P]
        if X is not None:
            states.append(np.asarray(X, float).reshape(self.nstates, -1))
        S = np.concatenate(states, axis=1)
        with np.errstate(all="ignore"):
            F0 = self.at(self.t, S)
            scale = defaults["dynamics.time_rtol"] * (
                np.abs(F0) + np.nanmax(np.abs(F0), initial=0.0, where=np.isfinite(F0)))
            for dt in defaults["dynamics.time_probes"]:
                t1 = self.t + dt
                try:
                    F1 = self.at(t1, S)
                except Exception as err:  # an error at another time is a dependence on t
                    return f"it raises {type(err).__name__} ({err}) at t={t1:g} s"
                same = (np.abs(F1 - F0) <= scale) | (np.isnan(F1) & np.isnan(F0)) | (F1 == F0)
                bad = np.flatnonzero(~same.all(axis=0))
                if bad.size:
                    j = bad[0]
                    def text(v: np.ndarray) -> str:
                        return np.array2string(v, precision=4, separator=", ")

                    return (f"at x={text(S[:, j])}, f={text(F0[:, j])} at t={self.t:g} s but "
                            f"{text(F1[:, j])} at t={t1:g} s")
        return None


def known_params(sys: ct.InputOutputSystem) -> set[str] | None:
    """Parameter names `sys` reads, its subsystems' included; None if it may read any.

    python-control passes every parameter to every subsystem of an
    interconnection, and a system that declares no parameters (``params``
    empty) may read any name its functions ask for; a `control.StateSpace`
    reads none.
    """
    subsystems = getattr(sys, "syslist", None)
    if subsystems is not None:
        names = set(getattr(sys, "params", {}) or {})
        for sub in subsystems:
            more = known_params(sub)
            if more is None:
                return None
            names |= more
        return names
    if isinstance(sys, ct.StateSpace):
        return set()
    return set(sys.params) if getattr(sys, "params", None) else None


def check_param_names(sys: ct.InputOutputSystem, params: Mapping) -> None:
    """Raise ValueError if `params` names a parameter `sys` cannot read (`known_params`).

    python-control would silently ignore a misspelt name; koopreach refuses
    it, so that a typo does not give the default parameters' answer.  A
    system with a part that declares no parameters accepts any name, as
    python-control does.
    """
    declared = known_params(sys)
    unknown = [] if declared is None else sorted(set(params) - declared)
    if unknown:
        raise ValueError(f"unknown parameter {unknown[0]!r} for system {sys.name!r}; "
                         f"known: {sorted(declared)}")


def vector_field(sys: ct.NonlinearIOSystem, u: np.ndarray | None = None,
                 params: Mapping | None = None, t: float = 0.0, *,
                 require_autonomous: bool = False) -> VectorField:
    """Return the batched vector field of `sys` with inputs held at `u`.

    Parameters
    ----------
    sys : control.NonlinearIOSystem
        Continuous-time system; `control.InterconnectedSystem` and
        `control.StateSpace` included.
    u : array_like, optional
        Constant input, shape (ninputs,).  Default zeros.
    params : dict, optional
        Parameter values overriding the system's own ``params``.
    t : float, optional
        Time (s) at which ``field(X)`` evaluates the update function
        (`VectorField.at` evaluates at any time).  Default 0.
    require_autonomous : bool, optional
        If True, raise ValueError when the update function depends on t
        (see `VectorField.autonomous`).  Default False.

    Returns
    -------
    VectorField

    Raises
    ------
    TypeError
        If `sys` is not a `control.NonlinearIOSystem`.
    ValueError
        If `sys` is discrete time, `u` has the wrong size, `t` is not finite,
        `params` names a parameter `sys` does not declare
        (`check_param_names`), or `require_autonomous` is set and f depends
        on t.
    """
    if not isinstance(sys, ct.NonlinearIOSystem):
        raise TypeError(
            f"sys must be a control.NonlinearIOSystem, got {type(sys).__name__}")
    if not sys.isctime():
        raise ValueError(f"sys must be continuous time, got dt={sys.dt}")
    u = np.zeros(sys.ninputs) if u is None else np.asarray(u, float).reshape(-1)
    if u.size != sys.ninputs:
        raise ValueError(f"u must have {sys.ninputs} entries, got shape {np.shape(u)}")
    if not np.isfinite(t):
        raise ValueError(f"t must be a finite time (s), got {t!r}")
    params = dict(params or {})
    check_param_names(sys, params)
    node = _node(sys, params, float(t))
    F = VectorField(sys, u, params, node.broadcasts, float(t), node.rhs, node.out)
    if require_autonomous:
        F.require_autonomous()
    return F
