"""`UnionSet`: the union of finitely many sets, ``{x : min_i g_i(x) <= 0}``.

The reachable set over a box of uncertain parameters is such a union of
reachable sets for fixed values (built by `koopreach.reach_union`); any sets
of one dimension can be united directly.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._typing import FloatArray, SeedLike, as_rng, check_count
from .base import Set
from .shift import LevelShift
from .support import Output, as_output

__all__ = ["UnionSet"]


def _common(members: tuple[Set, ...], name: str) -> Any:
    """The attribute `name` shared by all members, or None."""
    first = getattr(members[0], name, None)
    return first if all(getattr(m, name, None) == first for m in members[1:]) else None


class UnionSet(Set):
    """The union of finitely many sets, ``{x : min_i g_i(x) <= 0}``.

    Built by `reach_union` (see the module docstring for what it claims) as
    the union of reachable sets over a sample of parameter values; any sets
    of one dimension can be united directly.

    Parameters
    ----------
    members : sequence of Set
        The sets, at least one, all of the same dimension.
    values : sequence of dict, optional
        The parameter values of each member (by name, in the parameters'
        units), or empty dicts.
    params : dict, optional
        The parameters the union is over, e.g. ``{"Ks1": Interval(4000, 7000)}``.
    supports : dict, optional
        Known supports of the members: for a direction ``tuple(c)``, one
        ``(value, state)`` pair per member (`reach_union` keeps those it
        computed with ``directions``), so that `support` is free there.
    diagnostics : dict, optional
        How the union was built (by `reach_union` with ``directions``):
        ``n_members``, ``rounds``, ``converged``, ``criterion`` ('support'),
        ``history`` (each round's largest unresolved support relative to the
        base set's size), ``excess`` (the last of them) and ``tol``.

    Attributes
    ----------
    members : tuple of Set
    values : tuple of dict
    params : dict
    diagnostics : dict
    t : float or None
        Time (s) of the members when they are reachable sets at one time.
    direction : {'forward', 'backward'} or None
        Their direction, likewise.
    base_set : Set or None
        Their common initial (forward) or target (backward) set, likewise.
    """

    def __init__(self, members: Sequence[Set], values: Sequence[Mapping[str, float]] = (),
                 params: Mapping[str, Any] | None = None,
                 diagnostics: Mapping[str, Any] | None = None, *,
                 supports: Mapping[tuple[float, ...], Sequence[tuple[float, FloatArray]]]
                 | None = None) -> None:
        members = tuple(members)
        if not members or not all(isinstance(m, Set) for m in members):
            raise TypeError("members must be a non-empty sequence of koopreach.Set")
        if len({m.ndim for m in members}) != 1:
            raise ValueError(f"members must share one dimension, got "
                             f"{sorted({m.ndim for m in members})}")
        values = tuple(dict(v) for v in values) or tuple({} for _ in members)
        if len(values) != len(members):
            raise ValueError(f"values must have one dict per member ({len(members)}), "
                             f"got {len(values)}")
        self.members = members
        self.values = values
        self.params = dict(params or {})
        self.diagnostics = dict(diagnostics or {})
        self.ndim = members[0].ndim
        self._supports = {tuple(map(float, c)): list(v) for c, v in (supports or {}).items()}
        self.t, self.direction, self.base_set = (
            _common(members, name) for name in ("t", "direction", "base_set"))

    def __repr__(self) -> str:
        return f"UnionSet({len(self.members)} members, params={self.params!r})"

    def _levels(self, X: FloatArray) -> FloatArray:
        """Member levels at the rows of X, shape (n_members, N)."""
        return np.stack([m.level(X) for m in self.members])

    def level(self, X: ArrayLike) -> FloatArray:
        """Evaluate ``min_i g_i``, the smallest member level; see `Set.level`."""
        return self._levels(self._check_points(X)).min(axis=0)

    def gradient(self, X: ArrayLike) -> FloatArray:
        """Evaluate the gradient of the smallest member level (of the first one on ties).

        ``min_i g_i`` is not differentiable where two members' levels are
        equal; the gradient of one of them is returned there, an element of
        the (Clarke) subdifferential, as for `koopreach.Box`.
        """
        X = self._check_points(X)
        return self._active_gradient(X, np.argmin(self._levels(X), axis=0))

    def level_and_gradient(self, X: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Both from one evaluation of the member levels; see `Set.level_and_gradient`."""
        X = self._check_points(X)
        levels = self._levels(X)
        return levels.min(axis=0), self._active_gradient(X, np.argmin(levels, axis=0))

    def _active_gradient(self, X: FloatArray, active: NDArray[np.intp]) -> FloatArray:
        """The gradient of member ``active[k]`` at each row k of X."""
        G = np.empty_like(X)
        for i, member in enumerate(self.members):
            rows = active == i
            if rows.any():
                G[rows] = member.gradient(X[rows])
        return G

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Return the smallest box holding all the members' boxes; see `Set.bounds`."""
        boxes = [m.bounds() for m in self.members]
        return (np.min([lo for lo, _ in boxes], axis=0), np.max([hi for _, hi in boxes], axis=0))

    def sample(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """Draw states uniformly from the union.

        By rejection from balls around about `COVER_CANDIDATES` states spread
        over the union, at least 64 per member (`covered_rejection`;
        `_candidates`), which cover a thin union far more tightly than its
        `bounds`, where it fills little of them (`Set._covered_sample`);
        else, or where the balls cannot be made to cover it, by rejection in
        `bounds` (`Set.sample`).

        Parameters
        ----------
        n : int
            Number of states, ``>= 0``.
        seed : int, numpy.random.Generator or None
            Seed of the draws.

        Returns
        -------
        ndarray, shape (n, ndim)

        Raises
        ------
        RuntimeError
            If the union fills so little of its proposals that more than
            ``max(1e7, 100 n)`` of them would be needed.
        """
        return self._covered_sample(n, seed, self._candidates)

    def _candidates(self, n: int, rng: np.random.Generator) -> list[FloatArray]:
        """About n states in the union, one group per member: its `anchor_points`, at least 64.

        Equal shares: `covered_rejection` gives each group balls of its own
        radius.
        """
        per_member = max(64, math.ceil(n / len(self.members)))
        return [m.anchor_points(per_member, seed=rng) for m in self.members]

    def sample_boundary(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """Draw states on the union's boundary.

        Boundary states of each member (`Set.boundary_points`, exact for
        reachable sets) are kept where every other member's level is
        positive, i.e. where they lie on the union's boundary; `n` of them
        are chosen at random.  They are not uniform on the boundary.

        Parameters
        ----------
        n : int
            Number of states, ``>= 0``.
        seed : int, numpy.random.Generator or None
            Seed of the samples.

        Returns
        -------
        ndarray, shape (n, ndim)
            The states.

        Raises
        ------
        RuntimeError
            If ten rounds of candidates do not give `n` boundary states.
        """
        n = check_count(n)
        rng = as_rng(seed)
        per_member = max(64, math.ceil(2 * n / len(self.members)))
        kept = [np.empty((0, self.ndim))]
        count = drawn = 0
        for _ in range(10):
            if count >= n:
                break
            if drawn:  # size the next round by the fraction kept so far
                per_member = min(max(per_member, math.ceil(
                    1.2 * (n - count) * drawn / max(count, 1) / len(self.members))), 20 * n)
            candidates = [m.boundary_points(per_member, rng) for m in self.members]
            owner = np.concatenate([np.full(len(X), i) for i, X in enumerate(candidates)])
            X = np.concatenate(candidates)
            outside = np.ones(len(X), bool)
            for i, member in enumerate(self.members):
                rows = owner != i
                outside[rows] &= member.level(X[rows]) > 0
            kept.append(X[outside])
            count += int(outside.sum())
            drawn += len(X)
        if count < n:
            raise RuntimeError(f"found only {count} of {n} boundary states of {self!r}")
        X = np.concatenate(kept)
        return X[rng.choice(len(X), n, replace=False)]

    def maximize(self, out: Output) -> tuple[float, FloatArray]:
        """The largest member value of `out`; see `Set.maximize`."""
        value, state, _ = self._best_member(out)
        return value, state

    def maximize_shifted(self, out: Output, margin: float) -> tuple[float, FloatArray] | None:
        """Over ``{min_i g_i <= margin}``, the union of the members' shifted sets."""
        found = [LevelShift(m, margin).maximize(out) for m in self.members]
        return max(found, key=lambda vs: vs[0])

    def support_witness(self, c: ArrayLike | Callable[[FloatArray], ArrayLike]
                        ) -> tuple[float, FloatArray, dict[str, float]]:
        """The largest member support, its state, and that member's parameter values."""
        value, state, i = self._best_member(as_output(c, self))
        params = {**self.values[i], **(getattr(self.members[i], "params", None) or {})}
        return value, state, params

    def _best_member(self, out: Output) -> tuple[float, FloatArray, int]:
        known = self._supports.get(tuple(out.c.tolist())) if out.linear else None
        found = known or [m.maximize(out) for m in self.members]
        i = int(np.argmax([v for v, _ in found]))
        return float(found[i][0]), found[i][1], i
