r"""Sensitivity of reachable sets to parameters (paper Section 6.2, Table 3).

For each uncertain parameter, the reachable set at time t is computed at
the two ends of its range and at the base value (the system's own
``params``), all other parameters at their base values, and projected onto
a plane of two states (the paper: chassis displacement x1 and velocity x2).
The sensitivity of the parameter is the Hausdorff distance between the
projection at an end of the range and the projection at the base value —
the larger of the two ends.

Hausdorff distances between projections are computed from filled point
clouds: a reachable set is the image of its base set under the flow map,
so mapping uniform interior samples and boundary samples of the base set
(`koopreach.ReachableSet.pushforward`, or the accurate flow for
``method="simulation"``) and dropping the hidden coordinates gives points
filling the projection, including its outer boundary.  The Hausdorff
distance of two filled regions is then approximated by that of the clouds,
through nearest-neighbour distances (`scipy.spatial.cKDTree`).  Its error is
of the order of the sample spacing near the regions' boundaries (with the
default 20 000 + 20 000 samples, about 0.5 % of a projection's diameter);
both clouds are images of the same base-set samples, which keeps the noise
in the difference small.  Distances are in the plane's units (for the
quarter car's (x1, x2): m and m/s treated as one Euclidean plane), so a
ranking of the parameters can depend on the units; ``scale=`` adds the
distance with each coordinate divided by a stated scale.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

import control as ct
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from .._typing import check_sign
from .._warnings import AccuracyWarning
from ..estimator.parameters import Interval
from ..estimator.reach import KoopmanReach
from ..estimator.reachable_set import ReachableSet
from ..executors import run_tasks
from ..koopman.flow import flow
from ..sets.base import Set
from ..systems.dynamics import vector_field

__all__ = ["SensitivityTable", "base_samples", "hausdorff", "koopman_cloud", "sensitivity"]

#: Largest fraction of base-set samples the fitted flow map may fail on
#: before a cloud is reported as untrustworthy.
MAX_LOST = 0.01


def hausdorff(A: ArrayLike, B: ArrayLike) -> float:
    """Hausdorff distance between two finite point sets.

    ``max(max_a min_b |a - b|, max_b min_a |a - b|)`` through k-d trees.

    Parameters
    ----------
    A, B : array_like, shape (N, d) and (M, d)
        The points, one per row, in the same units.

    Returns
    -------
    float
        The distance, in the points' units.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    return float(max(cKDTree(B).query(A)[0].max(), cKDTree(A).query(B)[0].max()))


def base_samples(S: Set, n_samples: int, seed: int = 0) -> NDArray[np.float64]:
    """The states whose images fill a projection: interior, then boundary samples of S.

    Parameters
    ----------
    S : Set
        The initial (forward) or target (backward) set.
    n_samples : int
        Interior and boundary samples, each.
    seed : int
        Seed of the interior samples; the boundary's is ``seed + 1``.

    Returns
    -------
    ndarray, shape (2 n_samples, S.ndim)
    """
    return np.vstack([S.sample(n_samples, seed=seed), S.sample_boundary(n_samples, seed=seed + 1)])


def koopman_cloud(R: ReachableSet, X0: ArrayLike, plane: tuple[int, int] = (0, 1)
                  ) -> NDArray[np.float64]:
    """The cloud of `sensitivity` from a fitted set: R's images of X0 on `plane`.

    Rows the fitted flow map fails on are dropped; `AccuracyWarning` when
    they exceed `MAX_LOST` of X0.

    Parameters
    ----------
    R : ReachableSet
        The set (its time and parameter values are the cloud's).
    X0 : array_like, shape (N, n)
        Base-set states, e.g. `base_samples`.
    plane : tuple of int
        The two state indices kept.

    Returns
    -------
    ndarray, shape (M, 2)
    """
    X, ok = R.pushforward(X0)
    lost = 1.0 - float(ok.mean())
    if lost > MAX_LOST:
        warnings.warn(f"the fitted flow map failed on {100 * lost:.1f} % of the samples of "
                      f"the {R.direction} set at t={R.t:g} for {R.params}", AccuracyWarning,
                      stacklevel=2)
    return X[ok][:, list(plane)]


def _cloud(sys: ct.NonlinearIOSystem, reach_options: dict[str, Any], S: Set, t: float,
           sign: int, value: dict[str, float], plane: tuple[int, int], n_samples: int,
           seed: int, method: str) -> NDArray[np.float64]:
    """The work unit of `sensitivity`: the projected filled cloud for one parameter value."""
    X0 = base_samples(S, n_samples, seed)
    if method == "koopman":
        reach = KoopmanReach(sys, **reach_options)
        return koopman_cloud((reach.forward if sign > 0 else reach.backward)(S, t, params=value),
                             X0, plane)
    params = {**reach_options.get("params", {}), **value}
    field = vector_field(sys, reach_options.get("ueq"), params)
    X = flow(field, X0.T, [0.0, sign * t])[:, :, -1].T
    return X[:, list(plane)]


def _interval(name: str, rng: Any) -> Interval:
    """The range of parameter `name` as an `Interval`, or a ValueError naming it."""
    if isinstance(rng, Interval):
        return rng
    if isinstance(rng, str | bytes) or np.ndim(rng) != 1 or len(rng) != 2:
        raise ValueError(f"the range of parameter {name!r} must be an Interval or a "
                         f"(lower, upper) pair, got {rng!r}")
    try:
        return Interval(*rng)
    except ValueError as err:
        raise ValueError(f"the range of parameter {name!r}: {err}") from None


class SensitivityTable(list):
    """The rows of `sensitivity`, one dict per parameter; prints as a Markdown table.

    Each row has ``parameter``, ``lower``, ``base``, ``upper`` (the
    parameter's units), ``hausdorff_lower``, ``hausdorff_upper`` and
    ``hausdorff`` (their maximum, the plane's units); with ``scale=``, also
    ``scale`` and ``hausdorff_scaled_lower``, ``hausdorff_scaled_upper``,
    ``hausdorff_scaled`` (the same with each coordinate divided by its scale).
    """

    @classmethod
    def from_clouds(cls, clouds: Mapping[tuple, ArrayLike],
                    ranges: Mapping[str, Interval | tuple[float, float]],
                    base: Mapping[str, float], scale: ArrayLike | None = None
                    ) -> SensitivityTable:
        """The table from projected clouds, as `sensitivity` makes it.

        Parameters
        ----------
        clouds : dict
            ``()`` -> the base value's cloud (M, 2), and ``(name, value)`` ->
            the cloud with parameter `name` at `value` (the others at base),
            for each end of each range that differs from its base value;
            other keys are ignored.  The clouds should be images of the
            same base-set samples (`base_samples`, `koopman_cloud`).
        ranges : dict
            Parameter name -> `Interval` or ``(lower, upper)``.
        base : dict
            The base value of every parameter of `ranges`.
        scale : (float, float), optional
            As in `sensitivity`.

        Returns
        -------
        SensitivityTable
            One row per parameter, in the order of `ranges`.

        Raises
        ------
        KeyError
            If the base cloud or a range end's cloud is missing.
        """
        scale = None if scale is None else np.asarray(scale, dtype=float)
        table = cls()
        for name, rng in ranges.items():
            iv = _interval(name, rng)
            ends = [clouds[()] if v == base[name] else clouds[(name, v)] for v in (iv.lo, iv.hi)]
            d = [hausdorff(end, clouds[()]) for end in ends]
            row = {"parameter": name, "lower": iv.lo, "base": float(base[name]), "upper": iv.hi,
                   "hausdorff_lower": d[0], "hausdorff_upper": d[1], "hausdorff": max(d)}
            if scale is not None:
                d = [hausdorff(np.asarray(end) / scale, np.asarray(clouds[()]) / scale)
                     for end in ends]
                row.update({"scale": scale.tolist(), "hausdorff_scaled_lower": d[0],
                            "hausdorff_scaled_upper": d[1], "hausdorff_scaled": max(d)})
            table.append(row)
        return table

    def __str__(self) -> str:
        """The rows as a Markdown table, distances to four decimals."""
        scaled = bool(self) and "hausdorff_scaled" in self[0]
        lines = ["| parameter | lower | base | upper | d_H lower | d_H upper | d_H |"
                 + (" d_H scaled |" if scaled else ""),
                 "|---|---:|---:|---:|---:|---:|---:|" + ("---:|" if scaled else "")]
        for r in self:
            lines.append(f"| {r['parameter']} | {r['lower']:g} | {r['base']:g} | "
                         f"{r['upper']:g} | {r['hausdorff_lower']:.4f} | "
                         f"{r['hausdorff_upper']:.4f} | {r['hausdorff']:.4f} |"
                         + (f" {r['hausdorff_scaled']:.4f} |" if scaled else ""))
        return "\n".join(lines)


def sensitivity(sys: ct.NonlinearIOSystem, initial_set: Set, t: float,
                ranges: Mapping[str, Interval | tuple[float, float]],
                direction: str = "forward", plane: tuple[int, int] = (0, 1), *,
                method: str = "koopman", n_samples: int = 20000, seed: int = 0,
                reach_options: Mapping[str, Any] | None = None, executor: Any = None,
                progress: bool = True, scale: ArrayLike | None = None) -> SensitivityTable:
    """Hausdorff distance of projected reachable sets at the ends of parameter ranges.

    See the module docstring for the procedure and its accuracy.  One work
    unit per distinct parameter value (the base value once, two per
    parameter), so `executor` runs them in parallel; the results do not
    depend on it (up to rounding, see `koopreach.executors`).

    Parameters
    ----------
    sys : control.NonlinearIOSystem
        The system; its ``params`` (overridden by ``reach_options["params"]``)
        are the base values.  It must pickle to use a process pool or Dask.
    initial_set : Set
        The initial (forward) or target (backward) set.
    t : float
        Time (s), > 0.
    ranges : dict
        Parameter name -> `Interval` or ``(lower, upper)`` pair, in the
        parameter's units, e.g. paper Table 3's ``{"Ks1": (4000, 7000)}``.
    direction : {'forward', 'backward'}
        Forward or backward reachable sets.
    plane : tuple of int
        The two state indices projected onto (default (0, 1): x1, x2).
    method : {'koopman', 'simulation'}
        ``'koopman'`` (default): map the samples by the fitted Koopman flow
        map (`KoopmanReach`); ``'simulation'``: by the accurate DOP853 flow of
        the system, the time-domain ground truth.
    n_samples : int
        Interior and boundary samples of the base set, each (default 20 000).
    seed : int
        Seed of the samples (default 0).
    reach_options : dict, optional
        Keyword arguments of `KoopmanReach` (e.g. ``{"degree": 5}``);
        ``params`` and ``ueq`` also apply to ``method='simulation'``.
    executor : concurrent.futures.Executor, optional
        Runs the work units in parallel; None (default): serially.
    progress : bool
        Show a progress bar (default True).
    scale : (float, float), optional
        Scales of the plane's two coordinates, in their units (e.g. for the
        quarter car's (x1, x2), ``(1.0, 3.43)``: x2 divided by the body
        mode's natural frequency, 3.43 rad/s, so that both are in m).  If
        given, the rows also hold the distances between the clouds with each
        coordinate divided by its scale (``hausdorff_scaled*``), from the
        same samples.

    Returns
    -------
    SensitivityTable
        One row per parameter, in the order of `ranges`.

    Raises
    ------
    TypeError
        If `reach_options` has an unknown keyword or `ranges` is not a mapping.
    ValueError
        If a parameter has no base value, a range is not an `Interval` or a
        (lower, upper) pair of finite numbers (e.g. a scalar), is empty or
        reversed (the message names the parameter), or another argument is
        out of range.
    """
    if not isinstance(ranges, Mapping) or not ranges:
        raise TypeError("ranges must be a non-empty dict of parameter ranges")
    if method not in ("koopman", "simulation"):
        raise ValueError(f"method must be 'koopman' or 'simulation', got {method!r}")
    if isinstance(n_samples, bool) or not isinstance(n_samples, int) or n_samples < 10:
        raise ValueError(f"n_samples must be an integer >= 10, got {n_samples!r}")
    if isinstance(t, bool) or not np.isscalar(t) or not float(t) > 0 or not np.isfinite(t):
        raise ValueError(f"t must be a positive time (s), got {t!r}")
    plane = tuple(plane)
    if len(plane) != 2 or not all(isinstance(i, int | np.integer) and 0 <= i < sys.nstates
                                  for i in plane) or plane[0] == plane[1]:
        raise ValueError(f"plane must be two distinct state indices in [0, {sys.nstates}), "
                         f"got {plane!r}")
    if scale is not None:
        scale = np.asarray(scale, dtype=float)
        if scale.shape != (2,) or not np.all(np.isfinite(scale) & (scale > 0)):
            raise ValueError(f"scale must be two positive finite numbers, got {scale!r}")
    reach_options = dict(reach_options or {})
    probe = KoopmanReach(sys, **reach_options)  # validates the options here
    sign = check_sign(direction)
    base = {**sys.params, **probe.params}
    intervals = {}
    for name, rng in ranges.items():
        if name not in base:
            raise ValueError(f"parameter {name!r} has no base value: {sys.name!r} has "
                             f"parameters {sorted(base)}")
        intervals[name] = _interval(name, rng)
    values: dict[tuple, dict[str, float]] = {(): {}}
    for name, iv in intervals.items():
        for v in (iv.lo, iv.hi):
            if v != base[name]:
                values[(name, v)] = {name: v}
    tasks = [(sys, reach_options, initial_set, float(t), sign, value, plane, n_samples, seed,
              method) for value in values.values()]
    clouds = dict(zip(values, run_tasks(_cloud, tasks, executor, progress,
                                        desc=f"sensitivity ({method})"), strict=True))
    return SensitivityTable.from_clouds(clouds, intervals, base, scale)
