"""Validation of a vehicle component's physical parameters, shared by its constructor and
its update function (python-control passes run-time parameter overrides only there)."""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from functools import lru_cache

import numpy as np

__all__ = ["check_params", "check_values", "check_variant", "stack_rows"]


def check_values(params: Mapping[str, object], names: Mapping[str, float],
                 positive: Mapping[str, str]) -> dict[str, object]:
    """The entries `names` of `params` as floats: finite, those in `positive` > 0, others >= 0.

    A value may also be an array (one value per state of a batch, which the
    update functions broadcast).  Other entries (parameters of other
    subsystems of an interconnection, which python-control passes to every
    subsystem) are ignored.

    Parameters
    ----------
    params : dict
        Parameter values by name.
    names : dict
        The component's parameters (its defaults); only their names are used.
    positive : dict
        Names that must be strictly positive, each with the noun of its
        message (``"mass"``, ``"parameter"``).

    Raises
    ------
    ValueError
        Naming the parameter and its value.
    """
    values = tuple(params[name] for name in names)
    if all(type(v) in (float, int) for v in values):
        # The usual case, on every call of an update function: the same plain
        # scalars again, validated once (the result is built afresh).
        _valid_scalars(values, tuple(names), tuple(positive.items()))
        return {name: float(v) for name, v in zip(names, values, strict=True)}
    return dict(zip(names, _check(values, tuple(names), tuple(positive.items())),
                    strict=True))


@lru_cache(maxsize=256)
def _valid_scalars(values: tuple[float, ...], names: tuple[str, ...],
                   positive: tuple[tuple[str, str], ...]) -> None:
    """`_check` of plain floats and ints, remembered when they pass (a failure raises)."""
    _check(values, names, positive)


def _check(values: tuple[object, ...], names: tuple[str, ...],
           positive: tuple[tuple[str, str], ...]) -> tuple[object, ...]:
    """The values as floats (or float arrays), validated as `check_values` says."""
    nouns = dict(positive)
    out: list[object] = []
    for name, value in zip(names, values, strict=True):
        if isinstance(value, (bool, np.bool_)):  # a real number to numpy, not to a user
            raise ValueError(f"parameter {name} must be a real number, got {value!r}")
        if isinstance(value, numbers.Real):
            v: object = float(value)
            finite, is_positive, non_negative = math.isfinite(v), v > 0.0, v >= 0.0
        else:
            try:
                arr = np.asarray(value, dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"parameter {name} must be a real number, got "
                                 f"{value!r}") from None
            finite = bool(np.all(np.isfinite(arr)))
            is_positive, non_negative = bool(np.all(arr > 0.0)), bool(np.all(arr >= 0.0))
            v = float(arr) if arr.ndim == 0 else arr
        if not finite:
            raise ValueError(f"parameter {name} must be finite, got {value}")
        if name in nouns and not is_positive:
            raise ValueError(f"{nouns[name]} {name} must be positive, got {value}")
        if not non_negative:
            raise ValueError(f"parameter {name} must be non-negative, got {value}")
        out.append(v)
    return tuple(out)


def stack_rows(*rows: object) -> np.ndarray:
    """The rows (arrays or scalars) stacked into one array, broadcast to a common shape.

    The update functions' return value: `numpy.array` when the rows already
    share one shape (every batch call, ~1 µs), else broadcast first.
    """
    try:
        return np.array(rows, dtype=float)
    except ValueError:  # ragged: rows of different shapes
        return np.stack(np.broadcast_arrays(*rows)).astype(float, copy=False)


def check_params(params: Mapping[str, object] | None, defaults: Mapping[str, float],
                 positive: Mapping[str, str], model: str) -> dict[str, object]:
    """The `defaults` overridden by `params`, validated (unknown names rejected).

    Parameters
    ----------
    params : dict or None
        Overrides, by name.
    defaults : dict
        The component's parameters and default values.
    positive : dict
        As for `check_values`.
    model : str
        The component's name for messages (``"quarter-car"``).
    """
    params = dict(params or {})
    unknown = sorted(set(params) - set(defaults))
    if unknown:
        raise ValueError(
            f"unknown {model} parameter(s) {unknown}; known: {sorted(defaults)}")
    checked = check_values({**defaults, **params}, defaults, positive)
    for name, value in checked.items():
        if np.ndim(value) != 0:  # arrays (one value per state) belong to a query's params=
            raise ValueError(f"parameter {name} of a {model} model must be one number, got "
                             f"{params[name]!r}; pass values per state as a query's params=")
    return checked


def check_variant(active: object, name: object) -> None:
    """Raise TypeError unless a component's `active` is a bool and its `name` a string or None.

    (Any truthy value would otherwise add the actuator inputs, and
    python-control's own error for a non-string name names neither.)
    """
    if not isinstance(active, bool | np.bool_):
        raise TypeError(f"active must be True or False, got {active!r}")
    if name is not None and not isinstance(name, str):  # None: python-control names it
        raise TypeError(f"name must be a string, got {name!r}")
