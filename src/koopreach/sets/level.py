"""`LevelSet`: the set of a user-supplied level function."""

from __future__ import annotations

import operator
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._typing import FloatArray, as_vector
from .base import Set

__all__ = ["LevelSet"]

#: Central-difference step relative to the width of the bounding box; eps^(1/3)
#: balances truncation (O(h²)) and rounding (O(eps/h)) errors.
_FD_STEP = float(np.finfo(float).eps) ** (1 / 3)


class LevelSet(Set):
    """The set ``{x : g(x) <= 0}`` of a user-supplied level function.

    Parameters
    ----------
    g : callable
        ``g(X)`` for ``X`` of shape ``(N, ndim)`` returns shape ``(N,)``:
        C¹, ``<= 0`` exactly on the set.  Checked on ``ndim + 1`` probe
        points in ``bounds``: the shape, and that rows are evaluated independently.
    ndim : int
        The dimension of the space, ``>= 1``.
    bounds : tuple of array_like
        ``(lower, upper)``, each of shape ``(ndim,)``, finite with
        ``lower < upper``: a box containing the set.  `sample` draws from it
        by rejection, and it sets the finite-difference steps.
    gradient : callable, optional
        ``gradient(X)`` for ``X`` of shape ``(N, ndim)`` returns ``∇g``, shape
        ``(N, ndim)``.  By default central differences with the step
        ``eps^(1/3) (upper_i - lower_i)`` in coordinate ``i``, all points and
        coordinates in one call of ``g`` with ``2 N ndim`` rows.

    Notes
    -----
    Equality is identity: two level functions cannot be compared.
    """

    def __init__(self, g: Callable[[FloatArray], ArrayLike], ndim: int,
                 bounds: tuple[ArrayLike, ArrayLike],
                 gradient: Callable[[FloatArray], ArrayLike] | None = None) -> None:
        if not callable(g):
            raise TypeError(f"g must be callable, got {g!r}")
        if gradient is not None and not callable(gradient):
            raise TypeError(f"gradient must be callable or None, got {gradient!r}")
        try:
            ndim = operator.index(ndim)
        except TypeError:
            raise ValueError(f"ndim must be a positive integer, got {ndim!r}") from None
        if ndim < 1:
            raise ValueError(f"ndim must be a positive integer, got {ndim}")
        try:
            lower, upper = bounds
        except (TypeError, ValueError):
            raise ValueError(f"bounds must be a pair (lower, upper), got {bounds!r}") from None
        lower = as_vector(lower, "bounds[0] (lower)")
        upper = as_vector(upper, "bounds[1] (upper)")
        if lower.shape != (ndim,) or upper.shape != (ndim,):
            raise ValueError(f"bounds must be two arrays of shape ({ndim},), got "
                             f"{lower.shape} and {upper.shape}")
        if not np.all(upper > lower):
            raise ValueError(f"bounds must have lower < upper in every coordinate, got "
                             f"({lower.tolist()}, {upper.tolist()})")
        for name, value in (("g", g), ("ndim", ndim), ("_lower", lower), ("_upper", upper),
                            ("_grad", gradient)):
            object.__setattr__(self, name, value)
        # ndim + 1 distinct probe points (never a square array): a g that
        # reduces over the wrong axis or mixes rows is caught here.
        probe = lower + (upper - lower) * np.linspace(0.25, 0.75, ndim + 1)[:, None]
        values = self.level(probe)
        rowwise = np.concatenate([self.level(x) for x in probe])
        if not np.allclose(values, rowwise, rtol=1e-10, atol=1e-12, equal_nan=True):
            raise ValueError("g must evaluate each row of X independently: g(X) differs from "
                             "its values on the single rows")
        if gradient is not None:
            self.gradient(probe)

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"{type(self).__name__} is immutable")

    def __repr__(self) -> str:
        grad = "finite differences" if self._grad is None else _name(self._grad)
        return (f"LevelSet(g={_name(self.g)}, ndim={self.ndim}, "
                f"bounds=({self._lower.tolist()}, {self._upper.tolist()}), gradient={grad})")

    def level(self, X: ArrayLike) -> FloatArray:
        """Evaluate the user's ``g``; see `Set.level`.

        Raises
        ------
        ValueError
            If ``g`` does not return shape ``(N,)``.
        """
        X = self._check_points(X)
        values = np.asarray(self.g(X), dtype=float)
        if values.shape != (X.shape[0],):
            raise ValueError(f"g must map X of shape (N, {self.ndim}) to shape (N,), got "
                             f"{values.shape} for X of shape {X.shape}")
        return values

    def gradient(self, X: ArrayLike) -> FloatArray:
        """Evaluate the user's gradient, or central differences of ``g``; see `Set.gradient`.

        Raises
        ------
        ValueError
            If the user's gradient does not return shape ``(N, ndim)``.
        """
        X = self._check_points(X)
        N, d = X.shape
        if self._grad is not None:
            G = np.asarray(self._grad(X), dtype=float)
            if G.shape != X.shape:
                raise ValueError(f"gradient must map X of shape (N, {d}) to shape (N, {d}), "
                                 f"got {G.shape} for X of shape {X.shape}")
            return G
        steps = np.diag(_FD_STEP * (self._upper - self._lower))  # row i: h_i e_i
        Xp = (X[:, None, :] + steps).reshape(N * d, d)
        Xm = (X[:, None, :] - steps).reshape(N * d, d)
        g = self.level(np.concatenate([Xp, Xm]))
        # Divide by the steps actually taken, (x + h) - (x - h), not 2h.
        dx = np.einsum("nii->ni", (Xp - Xm).reshape(N, d, d))
        return (g[: N * d] - g[N * d:]).reshape(N, d) / dx

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Return the box given as ``bounds``; see `Set.bounds`."""
        return self._lower, self._upper


def _name(fn: Callable[..., Any]) -> str:
    return getattr(fn, "__qualname__", repr(fn))
