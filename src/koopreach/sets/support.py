r"""Numeric support functions: the largest output (linear or not) over a set.

The support function of a set S in the direction c is

    h_S(c) = max_{x ∈ S} cᵀx,

the largest value of the linear output ``cᵀx`` over the set.  The generic
route, used by `koopreach.Set.support` where no closed form is known, scores
boundary samples by ``cᵀx`` and refines the best few, kept apart, by SLSQP
subject to the set's `Set.optimizer_constraints`.  The value is attained by
a state of the set, so it is a lower bound of the exact support; a local
search cannot exclude a better, narrower maximum elsewhere.

The same search maximizes a callable output ``g(x)`` (e.g. the quarter car's
body acceleration), from interior samples too.  The functions here take any
object with the `koopreach.Set` methods; they import nothing of the set types.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import minimize

from .._typing import FloatArray
from ..config import defaults

__all__ = ["Output", "as_output", "best_starts", "direction", "maximize_output", "size"]


def direction(c: ArrayLike, ndim: int) -> FloatArray:
    """``c`` as a finite float vector of shape (ndim,), or ValueError naming `c`."""
    try:
        c = np.array(c, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"c must be an array of {ndim} numbers, got {c!r}") from None
    if c.shape != (ndim,) or not np.all(np.isfinite(c)):
        raise ValueError(f"c must be a finite array of shape ({ndim},), got {c!r}")
    return c


def size(S: Any) -> float:
    """Half the largest side of the set's bounds (a length scale for steps)."""
    lo, hi = S.bounds()
    return float(0.5 * np.max(hi - lo))


def best_starts(X: FloatArray, scores: FloatArray, scale: float) -> FloatArray:
    """The best-scoring rows of X, greedily kept apart by ``support.start_separation·scale``."""
    chosen: list[FloatArray] = []
    separation = defaults["support.start_separation"] * scale
    for i in np.argsort(-scores):
        if all(np.linalg.norm(X[i] - x) >= separation for x in chosen):
            chosen.append(X[i])
            if len(chosen) == defaults["support.n_starts"]:
                break
    return np.array(chosen)


@dataclass(frozen=True, eq=False)
class Output:
    """A scalar output of the state: linear ``cᵀx`` (`c` set) or a callable ``g(X)``."""

    c: FloatArray | None
    g: Callable[[FloatArray], ArrayLike] | None = None

    @property
    def linear(self) -> bool:
        """Whether the output is ``cᵀx``."""
        return self.c is not None

    @property
    def label(self) -> str:
        """The output in words, for statements."""
        return f"c^T x (c = {self.c.tolist()})" if self.linear else "g(x)"

    def __call__(self, X: FloatArray) -> FloatArray:
        """Output values (N,) at the states X (N, n)."""
        if self.linear:
            return X @ self.c
        return np.asarray(self.g(X), dtype=float).reshape(-1)

    def value_and_gradient(self, x: FloatArray, step: float) -> tuple[float, FloatArray]:
        """Output at x (n,) and its gradient (exact, or central differences of `step`)."""
        if self.linear:
            return float(x @ self.c), self.c
        n = x.size
        Y = self(np.vstack([x, x + step * np.eye(n), x - step * np.eye(n)]))
        return float(Y[0]), (Y[1:n + 1] - Y[n + 1:]) / (2 * step)


def as_output(c: ArrayLike | Callable[[FloatArray], ArrayLike], S: Any) -> Output:
    """An `Output` from a linear output's coefficients or a callable ``g``, validated on S.

    Raises
    ------
    ValueError
        If c is not a finite vector of the set's dimension, or g does not map
        states (N, ndim) to values (N,) on probes of the set's bounds.
    """
    if isinstance(c, Output):
        return c
    if not callable(c):
        return Output(direction(c, S.ndim))
    lo, hi = S.bounds()
    probe = np.vstack([lo, hi, (lo + hi) / 2])
    shape = np.shape(c(probe))
    if shape != (3,):
        raise ValueError(f"the output g must map states of shape (N, {S.ndim}) to values of "
                         f"shape (N,), got shape {shape} for N = 3")
    return Output(None, c)


def maximize_output(S: Any, out: Output) -> tuple[float, FloatArray]:
    """The largest output subject to ``S.level(x) <= 0``, by SLSQP from samples of S.

    A linear output is largest on the boundary; a callable one is searched
    from interior samples too.

    Parameters
    ----------
    S : Set
        The set.
    out : Output
        The output.

    Returns
    -------
    value : float
    state : ndarray, shape (ndim,)
        A state of S attaining `value`.
    """
    m = defaults["support.n_candidates"] // 4
    X = S.sample_boundary(m, seed=0)
    if not out.linear:
        X = np.vstack([X, S.sample(m, seed=1)])
    values = out(X)
    best = int(np.argmax(values))
    value, state = float(values[best]), X[best]
    step = defaults["support.fd_step"] * size(S)

    def objective(y: FloatArray) -> tuple[float, FloatArray]:
        v, g = out.value_and_gradient(y, step)
        return -v, -g

    for x in best_starts(X, values, size(S)):
        res = minimize(objective, x, jac=True, method="SLSQP",
                       options={"ftol": 1e-12, "maxiter": 100}, **S.optimizer_constraints())
        if S.level(res.x)[0] <= 1e-9 and float(out(res.x[None])[0]) > value:
            value, state = float(out(res.x[None])[0]), res.x
    return value, state
