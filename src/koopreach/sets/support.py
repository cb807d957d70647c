r"""Numeric support functions: the largest linear output over a set.

The support function of a set S in the direction c is

    h_S(c) = max_{x ∈ S} cᵀx,

the largest value of the linear output ``cᵀx`` over the set.  The generic
route, used by `koopreach.Set.support` where no closed form is known, scores
boundary samples by ``cᵀx`` and refines the best few, kept apart, by SLSQP
subject to the set's `Set.optimizer_constraints`.  The value is attained by
a state of the set, so it is a lower bound of the exact support; a local
search cannot exclude a better, narrower maximum elsewhere.

The functions here take any object with the `koopreach.Set` methods; they
import nothing of the set types.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import minimize

from .._typing import FloatArray
from ..config import defaults

__all__ = ["best_starts", "direction", "maximize_linear", "size"]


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


def maximize_linear(S: Any, c: FloatArray) -> tuple[float, FloatArray]:
    """``max cᵀx`` subject to ``S.level(x) <= 0`` by SLSQP from boundary samples.

    Parameters
    ----------
    S : Set
        The set.
    c : ndarray, shape (ndim,)
        The direction (validated by `direction`).

    Returns
    -------
    value : float
    state : ndarray, shape (ndim,)
        A state of S attaining `value`.
    """
    X = S.sample_boundary(defaults["support.n_candidates"] // 4, seed=0)
    best = int(np.argmax(X @ c))
    value, state = float(X[best] @ c), X[best]
    for x in best_starts(X, X @ c, size(S)):
        res = minimize(lambda y: (-float(y @ c), -c), x, jac=True, method="SLSQP",
                       options={"ftol": 1e-12, "maxiter": 100}, **S.optimizer_constraints())
        if S.level(res.x)[0] <= 1e-9 and float(res.x @ c) > value:
            value, state = float(res.x @ c), res.x
    return value, state
