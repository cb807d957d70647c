"""Uncertain parameters: intervals of values, and how they are split from fixed ones.

`Interval` is a parameter value known only to lie in ``[lo, hi]``; passing
one to `KoopmanReach.forward` or `KoopmanReach.backward` (or to
`koopreach.reach_union`) gives the union of the reachable sets over the
interval, a `koopreach.UnionSet`.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = ["Interval", "params_key", "reach_spec", "split_params"]



@dataclass(frozen=True)
class Interval:
    """An uncertain parameter value: any number in the closed interval ``[lo, hi]``.

    Immutable and hashable.  The units are those of the parameter it stands
    for (e.g. N/m for the quarter car's ``Ks1``).

    Parameters
    ----------
    lo : float
        Lower end, finite.
    hi : float
        Upper end, finite and ``> lo`` (a fixed value is a plain float, not
        an interval).

    Raises
    ------
    ValueError
        If an end is not a finite real number, or ``hi <= lo`` (empty,
        reversed or degenerate interval).
    """

    lo: float
    hi: float

    def __post_init__(self) -> None:
        for name in ("lo", "hi"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) \
                    or not math.isfinite(value):
                raise ValueError(f"Interval {name} must be a finite real number, "
                                 f"got {value!r}")
            object.__setattr__(self, name, float(value))
        if not self.hi > self.lo:
            raise ValueError(f"Interval({self.lo!r}, {self.hi!r}) is empty or reversed: "
                             "it needs lo < hi (use a plain float for a fixed value)")

    @property
    def width(self) -> float:
        """The length ``hi - lo``, in the parameter's units."""
        return self.hi - self.lo

    def at(self, u: float) -> float:
        """Return the point ``lo + u (hi - lo)`` of the interval.

        Computed as ``(1 - u) lo + u hi``, which gives ``lo`` and ``hi``
        exactly at ``u = 0`` and ``u = 1``.

        Parameters
        ----------
        u : float
            Relative position, ``0 <= u <= 1``.

        Returns
        -------
        float
            The parameter value, in the parameter's units.
        """
        return (1.0 - u) * self.lo + u * self.hi


def split_params(params: Mapping[str, Any] | None) -> tuple[dict[str, Any], dict[str, Interval]]:
    """Separate fixed parameter values from `Interval` ones.

    Parameters
    ----------
    params : dict or None
        Parameter values by name; each a number or an `Interval`.

    Returns
    -------
    fixed : dict
        The entries that are not intervals.
    intervals : dict
        The `Interval` entries, in the order of `params`.
    """
    fixed: dict[str, Any] = {}
    intervals: dict[str, Interval] = {}
    for name, value in (params or {}).items():
        (intervals if isinstance(value, Interval) else fixed)[name] = value
    return fixed, intervals


def reach_spec(reach: Any) -> dict[str, Any]:
    """The constructor arguments of a `koopreach.KoopmanReach`, to rebuild it elsewhere.

    ``KoopmanReach(**reach_spec(reach))`` is a copy without the fitted
    caches, which makes the same fits (they are seeded by ``reach.seed``);
    the same as ``reach.get_params()``.

    Parameters
    ----------
    reach : KoopmanReach
        The object to describe.

    Returns
    -------
    dict
        Constructor argument names and values.
    """
    return reach.get_params()


def params_key(params: Mapping[str, Any]) -> tuple:
    """A hashable key of parameter values (intervals by their ends)."""
    return tuple(sorted((k, (v.lo, v.hi) if isinstance(v, Interval) else float(v))
                        for k, v in params.items()))
