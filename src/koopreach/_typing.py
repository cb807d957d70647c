"""Array types and argument checks shared by every layer (imports nothing of koopreach)."""

from __future__ import annotations

import numbers
import operator
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["FloatArray", "SeedLike", "as_rng", "as_vector", "check_count", "check_sign",
           "check_times", "readonly"]

FloatArray = NDArray[np.float64]
#: Anything `numpy.random.default_rng` accepts but a bool (`as_rng`); a Generator is used as is.
SeedLike = int | np.random.Generator | None


def as_rng(seed: object, name: str = "seed") -> np.random.Generator:
    """`numpy.random.default_rng` of `seed`, or ValueError naming `name` and the value.

    Parameters
    ----------
    seed : None, int >= 0, numpy.random.Generator, or what else `default_rng` takes
        A Generator is used as is (its stream goes on).  ``bool`` is refused.
    name : str
        The argument's name, for the message.

    Returns
    -------
    numpy.random.Generator
    """
    if isinstance(seed, np.random.Generator):
        return seed
    if not isinstance(seed, bool | np.bool_):
        try:
            return np.random.default_rng(seed)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            pass
    raise ValueError(f"{name} must be None, a non-negative integer or a "
                     f"numpy.random.Generator, got {seed!r}")


def check_count(n: object, name: str = "n", least: int = 0) -> int:
    """Return `n` as an int ``>= least``, or raise ValueError naming `name`.

    Parameters
    ----------
    n : object
        The value to check (an integer; ``bool`` is refused).
    name : str
        The argument's name, for the message.
    least : int
        Smallest value allowed.

    Returns
    -------
    int
    """
    if isinstance(n, bool | np.bool_):
        raise ValueError(f"{name} must be an integer >= {least}, got {n!r}")
    try:
        value = operator.index(n)
    except TypeError:
        raise ValueError(f"{name} must be an integer >= {least}, got {n!r}") from None
    if value < least:
        raise ValueError(f"{name} must be an integer >= {least}, got {value}")
    return value


def readonly(a: FloatArray) -> FloatArray:
    """Mark `a` read-only and return it (the immutable sets' arrays)."""
    a.flags.writeable = False
    return a


def as_vector(value: ArrayLike, name: str) -> FloatArray:
    """A read-only float copy of a non-empty finite 1-D array, or ValueError naming `name`."""
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a 1-D array of numbers, got {value!r}") from None
    if a.ndim != 1 or a.size == 0:
        raise ValueError(f"{name} must be a non-empty 1-D array, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    return readonly(a)


def check_sign(direction: str) -> int:
    """+1 for ``'forward'``, −1 for ``'backward'``, else ValueError naming `direction`."""
    if direction not in ("forward", "backward"):
        raise ValueError(f"direction must be 'forward' or 'backward', got {direction!r}")
    return 1 if direction == "forward" else -1


def check_times(t: float | Sequence[float]) -> FloatArray:
    """Times as a 1-D array of finite non-negative values (s), else ValueError naming `t`.

    Real numbers only: a string (``"1"``) or a bool, alone or in a list, is
    refused, not converted.
    """
    try:
        # Element by element as objects: numpy would turn [0.5, True] into floats.
        for v in np.asarray(t, dtype=object).ravel():
            v = v.item() if isinstance(v, np.ndarray) and v.ndim == 0 else v
            if isinstance(v, bool | np.bool_) or not isinstance(v, numbers.Real):
                raise TypeError
        ts = np.atleast_1d(np.asarray(t, float))
    except (TypeError, ValueError):
        raise ValueError(f"t must be a non-negative time or 1-D array of times, got "
                         f"{t!r}") from None
    if ts.ndim != 1 or ts.size == 0 or not np.all(np.isfinite(ts)) or np.any(ts < 0):
        raise ValueError(f"t must be a non-negative time or 1-D array of times, got {t!r}")
    return ts
