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
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import control as ct
import numpy as np

__all__ = ["VectorField", "vector_field"]

#: ``fn(X, U) -> Y`` on batches: X (nstates, N), U (ninputs, N), Y (k, N).
BatchFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _pointwise(fn: Callable, t: float, params: dict, nout: int) -> BatchFn:
    def call(X: np.ndarray, U: np.ndarray) -> np.ndarray:
        out = np.empty((nout, X.shape[1]))
        for j in range(X.shape[1]):
            out[:, j] = np.asarray(fn(t, X[:, j], U[:, j], params), float).reshape(-1)
        return out

    return call


def _batched(fn: Callable, t: float, params: dict, nout: int, nstates: int,
             ninputs: int) -> tuple[BatchFn, bool]:
    """Wrap ``fn(t, x, u, params)``; return (batch function, broadcasts)."""
    pointwise = _pointwise(fn, t, params, nout)

    def batch(X: np.ndarray, U: np.ndarray) -> np.ndarray:
        N = X.shape[1]
        return np.asarray(fn(t, X, U, params), float).reshape(nout, N)

    # Distinct probe states (and inputs): a function that silently mixes
    # columns, or returns a wrong shape, is caught here.
    rng = np.random.default_rng(12345)
    X = rng.uniform(-1.0, 1.0, (nstates, 3))
    U = rng.uniform(-1.0, 1.0, (ninputs, 3))
    try:
        with np.errstate(all="ignore"):
            ok = np.allclose(batch(X, U), pointwise(X, U), rtol=1e-10, atol=1e-12,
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
        return _Node(lambda X, U: A @ X + B @ U, lambda X, U: C @ X + D @ U, True)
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
        rhs, rhs_ok = (lambda X, U: np.zeros((0, X.shape[1]))), True
    if sys.outfcn is None:
        out, out_ok = (lambda X, U: X), True
    else:
        out, out_ok = _batched(sys.outfcn, t, local, p, n, m)
    return _Node(rhs, out, rhs_ok and out_ok)


def _interconnected(sys: ct.InterconnectedSystem, params: Mapping, t: float) -> _Node:
    """Batched twin of ``InterconnectedSystem._rhs`` (same fixed-point loop)."""
    glob = {**sys.params, **params}
    nodes = [_node(s, glob, t) for s in sys.syslist]
    subs = sys.syslist
    sidx = np.cumsum([0] + [s.nstates for s in subs])
    iidx = np.cumsum([0] + [s.ninputs for s in subs])
    cmap, imap, omap = sys.connect_map, sys.input_map, sys.output_map
    noutputs = cmap.shape[1]

    def static_io(X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ext = imap @ U
        ulist = ext.copy()
        for _ in range(len(subs) + 1):
            ylist = np.concatenate(
                [nd.out(X[sidx[k]:sidx[k + 1]], ulist[iidx[k]:iidx[k + 1]])
                 for k, nd in enumerate(nodes)] or [np.zeros((0, X.shape[1]))])
            new = cmap @ ylist[:noutputs] + ext
            if np.array_equal(new, ulist):
                return ulist, np.concatenate([ylist, ulist])
            ulist = new
        raise RuntimeError("algebraic loop detected")

    def rhs(X: np.ndarray, U: np.ndarray) -> np.ndarray:
        ulist, _ = static_io(X, U)
        return np.concatenate(
            [nd.rhs(X[sidx[k]:sidx[k + 1]], ulist[iidx[k]:iidx[k + 1]])
             for k, nd in enumerate(nodes)])

    def out(X: np.ndarray, U: np.ndarray) -> np.ndarray:
        return omap @ static_io(X, U)[1]

    return _Node(rhs, out, all(nd.broadcasts for nd in nodes))


@dataclass(frozen=True)
class VectorField:
    """The autonomous vector field ``f(x) = updfcn(t, x, u, params)``, batched.

    Parameters
    ----------
    sys : control.NonlinearIOSystem
        The system (inputs held at `u`, time held at `t`).
    u : ndarray, shape (ninputs,)
        The constant input.
    params : dict
        Parameter values overriding ``sys.params``.
    broadcasts : bool
        True when the update function accepted a batch of states; False when
        it is evaluated point by point (correct, slower).
    """

    sys: ct.NonlinearIOSystem
    u: np.ndarray
    params: dict
    broadcasts: bool
    _rhs: BatchFn = field(repr=False, compare=False)
    _out: BatchFn = field(repr=False, compare=False)

    @property
    def nstates(self) -> int:
        """Number of states n."""
        return self.sys.nstates

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """Evaluate f on states X of shape (n, N) (or (n,)); same shape out."""
        X = np.asarray(X, float)
        flat = X.ndim == 1
        X2 = X.reshape(self.nstates, -1)
        U = np.broadcast_to(self.u[:, None], (self.u.size, X2.shape[1]))
        F = self._rhs(X2, U)
        return F.reshape(-1) if flat else F

    def output(self, X: np.ndarray) -> np.ndarray:
        """Evaluate the system's outputs on states X (n, N); shape (noutputs, N)."""
        X2 = np.asarray(X, float).reshape(self.nstates, -1)
        U = np.broadcast_to(self.u[:, None], (self.u.size, X2.shape[1]))
        return np.asarray(self._out(X2, U), float).reshape(-1, X2.shape[1])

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


def vector_field(sys: ct.NonlinearIOSystem, u: np.ndarray | None = None,
                 params: Mapping | None = None, t: float = 0.0) -> VectorField:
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
        Time at which the update function is evaluated (koopreach treats the
        system as autonomous).  Default 0.

    Returns
    -------
    VectorField
    """
    if not isinstance(sys, ct.NonlinearIOSystem):
        raise TypeError(
            f"sys must be a control.NonlinearIOSystem, got {type(sys).__name__}")
    if not sys.isctime():
        raise ValueError(f"sys must be continuous time, got dt={sys.dt}")
    u = np.zeros(sys.ninputs) if u is None else np.asarray(u, float).reshape(-1)
    if u.size != sys.ninputs:
        raise ValueError(f"u must have {sys.ninputs} entries, got shape {np.shape(u)}")
    params = dict(params or {})
    node = _node(sys, params, float(t))
    return VectorField(sys, u, params, node.broadcasts, node.rhs, node.out)
