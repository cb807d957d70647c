"""Plots of reachable sets in the style of the paper's Section 6 and python-control.

`reachable_set_plot` draws the zero-level curves of the projections of one or
several sets on a plane of two states (paper Figs. 4-17): each set in its own
colour with a legend, the initial set of forward sets as a dotted red curve
and the target set of backward sets as a dotted blue one, and optionally the
time-domain tube of `koopreach.simulate_tube` as gray trajectories with some
in cyan.  Like python-control's plotting functions it returns a
`control.ControlPlot` and rejects unknown keywords with TypeError.

The plot reads the sets through attributes only, so that any `Set` can be
drawn: ``t``, ``direction``, ``base_set`` and ``params`` for the legend, the
title and the base set, and ``state_labels``/``state_units`` for the axis
labels (`state_axis_labels`).
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Sequence
from typing import Any

import control as ct
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.lines import Line2D

from ._typing import check_count
from .sets.base import Set
from .systems.quarter_car import STATE_DESCRIPTIONS, STATE_UNITS

__all__ = ["QUARTER_CAR_LABELS", "reachable_set_plot", "state_axis_labels"]

#: Axis labels of the quarter car's states in the paper's notation, with units
#: (``"$x_1$ chassis displacement (m)"``, ...), built from the component's
#: `koopreach.systems.quarter_car.STATE_DESCRIPTIONS` and ``STATE_UNITS``.
QUARTER_CAR_LABELS: tuple[str, ...] = tuple(
    f"{what} ({unit})" for what, unit in zip(STATE_DESCRIPTIONS, STATE_UNITS, strict=True))

#: Colours of the sets: none of them red, blue, cyan or gray, which mark the
#: initial set, the target set, the sample trajectories and the tube.
SET_COLORS: tuple[str, ...] = ("tab:orange", "tab:green", "tab:purple", "tab:brown",
                               "tab:pink", "tab:olive", "black", "goldenrod", "indigo")
#: Fraction of the data's extent added on each side of the axis limits.
_MARGIN = 0.05


def reachable_set_plot(sets: Set | Sequence[Set], dims: Sequence[int] = (0, 1),
                       ax: Axes | None = None,
                       tube: ct.TimeResponseData | np.ndarray | None = None,
                       n_cyan: int = 20, labels: Sequence[str] | None = None,
                       base_set: bool = True, resolution: int = 120,
                       title: str | bool | None = None,
                       state_labels: Sequence[str] | None = None, slices: bool = True,
                       **kwargs: Any) -> ct.ControlPlot:
    """Draw the projections of reachable sets on a plane of two states.

    Each set is drawn as the zero-level curve(s) of its projection
    ``{x[dims] : x in S}`` (`ProjectedSet.contour`), in its own colour.

    Parameters
    ----------
    sets : Set or sequence of Set
        The sets, e.g. the list that ``KoopmanReach.forward(S0, [0.1, 0.3,
        0.5])`` returns; all of one dimension.
    dims : (int, int), optional
        The states on the horizontal and vertical axes (default ``(0, 1)``).
    ax : matplotlib.axes.Axes, optional
        The axes to draw on.  Default as python-control: the current figure's
        axes if it has exactly one, else new axes (on a new figure if the
        current one has several).
    tube : control.TimeResponseData or ndarray, optional
        Trajectories to draw behind the sets: the response of
        `koopreach.simulate_tube` (states of shape (nstates, n, T)), or such
        an array of states.  All are drawn in light gray (their union is the
        simulated tube), `n_cyan` of them, evenly spaced in index, in cyan.
    n_cyan : int, optional
        Number of tube trajectories drawn in cyan (default 20).
    labels : sequence of str, optional
        Legend labels, one per set.  Default for a set with a time ``S.t``
        (a `ReachableSet` or `UnionSet`) ``"t = 0.3 s"``, with the parameters
        ``S.params`` whose values differ between the sets appended (e.g.
        ``"t = 0.5 s, Ks1 = 4000"``); ``"set k"`` otherwise.
    base_set : bool, optional
        Draw the projection of each reachable set's base set ``S.base_set``
        (default True): the initial set of a forward set (``S.direction ==
        "forward"``) dotted red, the target set of a backward set dotted blue.
    resolution : int, optional
        Grid nodes per axis of each contour (default 120); see
        `ProjectedSet.contour`.
    title : str or bool, optional
        Axes title.  Default (None): "Forward reachable sets" (or backward)
        when the axes were created here; False: none.
    state_labels : sequence of str, optional
        Axis labels of all states, indexed by state.  Default: the first
        set's state names and units (`state_axis_labels`: a reachable set
        has its system's, e.g. ``"chassis_pos (m)"``), else the tube's state
        names, else ``"$x_1$"``, ``"$x_2$"``, ...  `QUARTER_CAR_LABELS` gives
        the quarter car's in the paper's notation.
    slices : bool, optional
        Mark the tube's states at the time of each forward set, where that
        time is one of the tube's sample times, as dots in the set's colour
        (default True): they must fill the set's curve.  Needs a
        `TimeResponseData` tube.
    **kwargs
        Further keywords (others raise TypeError):

        colors : sequence of matplotlib colours
            Colours of the sets, cycled (default `SET_COLORS`).
        linewidth : float
            Width of the sets' curves (default 1.8).
        legend_loc : str, int or False
            Matplotlib location of the legend inside the axes; default: outside,
            to the right of the axes (so that it hides no data); False: no legend.
        show_legend : bool
            Whether to draw the legend (default True).
        rcParams : dict
            Matplotlib parameters for the plot; default
            ``control.config.defaults['ctrlplot.rcParams']``.

    Returns
    -------
    control.ControlPlot
        ``cplt.lines`` is a 1-D object array: ``lines[0]`` the sets' Line2D
        (one per set, curves separated by NaN), ``lines[1]`` the base sets'
        Line2D, ``lines[2]`` the tube's LineCollections (gray, cyan),
        ``lines[3]`` the slices' PathCollections.  ``cplt.axes`` is the (1, 1)
        array of the axes, ``cplt.legend`` the legend (or None).

    Raises
    ------
    TypeError
        For an unknown keyword, or `sets` that are not koopreach sets.
    ValueError
        If `dims` is not two valid coordinates, `labels` or `state_labels`
        (or a set's own ``state_labels``/``state_units``) has the wrong
        length, or `tube` has the wrong shape.

    Examples
    --------
    >>> import numpy as np
    >>> import koopreach as kr
    >>> R = kr.KoopmanReach(kr.quarter_car()).forward(
    ...     kr.Ball([0.5, 0.5, 0, 0], 0.3), [0.1, 0.3, 0.5])  # doctest: +SKIP
    >>> tube = kr.simulate_tube(kr.quarter_car(), R[0].base_set,
    ...                         np.linspace(0, 0.5, 101), n=2000)  # doctest: +SKIP
    >>> cplt = kr.reachable_set_plot(R, dims=(0, 1), tube=tube)  # doctest: +SKIP
    """
    colors = kwargs.pop("colors", SET_COLORS)
    colors = [colors] if isinstance(colors, str) else list(colors)
    linewidth = float(kwargs.pop("linewidth", 1.8))
    legend_loc = kwargs.pop("legend_loc", None)
    show_legend = bool(kwargs.pop("show_legend", True)) and legend_loc is not False
    rcParams = kwargs.pop("rcParams", None)
    if kwargs:
        raise TypeError(f"unrecognized keywords: {sorted(kwargs)}")
    if rcParams is None:
        rcParams = ct.config.defaults["ctrlplot.rcParams"]
    if not colors:
        raise ValueError("colors must not be empty")

    sets = [sets] if isinstance(sets, Set) else list(sets)
    if not sets or not all(isinstance(S, Set) for S in sets):
        raise TypeError("sets must be a koopreach.Set or a non-empty sequence of them")
    ndim = sets[0].ndim
    if any(S.ndim != ndim for S in sets):
        raise ValueError(f"the sets must have one dimension, got {[S.ndim for S in sets]}")
    dims = tuple(dims)
    if len(dims) != 2:
        raise ValueError(f"dims must be two coordinates, got {dims!r}")
    projections = [S.projection(dims) for S in sets]  # validates dims
    dims = projections[0].dims
    labels = _set_labels(sets, labels)
    states, times, names = _tube_states(tube, ndim)
    axis_labels = _axis_labels(state_labels, sets, names, ndim)
    n_cyan = check_count(n_cyan, "n_cyan")

    with plt.rc_context(rcParams):
        fig, ax, own_axes = _get_axes(ax)
        previous = ax.dataLim.frozen() if ax.has_data() else None
        extents: list[np.ndarray] = []
        set_lines: list[Line2D] = []
        base_lines: list[Line2D] = []
        tube_lines: list[LineCollection] = []
        slice_points: list[Any] = []
        handles: list[Any] = []

        if states is not None:
            xy = np.stack([states[dims[0]], states[dims[1]]], axis=-1)  # (n, T, 2)
            extents.append(xy.reshape(-1, 2))
            gray = LineCollection(list(xy), colors="0.65", linewidths=0.5, alpha=0.35,
                                  zorder=1, label=f"time-domain tube ({xy.shape[0]} "
                                                  "trajectories)")
            tube_lines.append(ax.add_collection(gray))
            handles.append(Line2D([], [], color="0.65", linewidth=3, alpha=0.6,
                                  label=gray.get_label()))
            if n_cyan:
                pick = np.unique(np.linspace(0, xy.shape[0] - 1, min(n_cyan, xy.shape[0]))
                                 .astype(int))
                cyan = LineCollection(list(xy[pick]), colors="c", linewidths=0.8, zorder=2,
                                      label="sample trajectories")
                tube_lines.append(ax.add_collection(cyan))
                handles.append(Line2D([], [], color="c", linewidth=0.8,
                                      label=cyan.get_label()))

        for k, (S, P, label) in enumerate(zip(sets, projections, labels, strict=True)):
            color = colors[k % len(colors)]
            curves = P.contour(resolution=resolution)
            if not curves:
                warnings.warn(f"{label}: no zero-level curve of the projection was found in "
                              "its bounds; nothing drawn", stacklevel=2)
            xy = _join(curves)
            extents.append(xy)
            line, = ax.plot(xy[:, 0], xy[:, 1], color=color, linewidth=linewidth, zorder=4,
                            label=label)
            set_lines.append(line)
            handles.append(line)
            k_time = _time_index(times, S)
            if slices and states is not None and k_time is not None:
                pts = states[list(dims), :, k_time].T
                slice_points.append(ax.scatter(pts[:, 0], pts[:, 1], s=1.5, color=color,
                                               alpha=0.5, linewidths=0, zorder=3))
        if slice_points:
            handles.append(Line2D([], [], marker="o", markersize=3, linestyle="none",
                                  color="0.3", label="simulated states at each t"))

        if base_set:
            for B, direction in _base_sets(sets):
                forward = direction == "forward"
                xy = _join(B.projection(dims).contour(resolution=resolution))
                extents.append(xy)
                line, = ax.plot(xy[:, 0], xy[:, 1], "r:" if forward else "b:", linewidth=1.5,
                                zorder=5, label="initial set" if forward else "target set")
                base_lines.append(line)
                handles.append(line)

        _set_limits(ax, extents, previous)
        ax.set_xlabel(axis_labels[dims[0]])
        ax.set_ylabel(axis_labels[dims[1]])
        ax.grid(True, alpha=0.3)
        if title is None and own_axes:
            title = _default_title(sets)
        if title:
            ax.set_title(title)
        legend = None
        if show_legend and legend_loc is None:
            legend = ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                               borderaxespad=0.0)
        elif show_legend:
            legend = ax.legend(handles=handles, loc=legend_loc)

    lines = np.empty(4, dtype=object)
    lines[:] = [set_lines, base_lines, tube_lines, slice_points]
    return ct.ControlPlot(lines, np.array([[ax]], dtype=object), fig, legend=legend)


def _get_axes(ax: Axes | None) -> tuple[Any, Axes, bool]:
    """(figure, axes, whether the axes were created here), as python-control does."""
    if ax is not None:
        if not isinstance(ax, Axes):
            raise TypeError(f"ax must be matplotlib Axes, got {type(ax).__name__}")
        return ax.figure, ax, False
    fig = plt.gcf()
    axes = fig.get_axes()
    if len(axes) == 1:
        return fig, axes[0], False
    if axes:
        fig = plt.figure()
    # Constrained layout makes room for the legend outside the axes.
    fig.set_layout_engine("constrained")
    return fig, fig.add_subplot(), True


def _set_labels(sets: list[Set], labels: Sequence[str] | None) -> list[str]:
    """The legend labels: given, or the times (and differing parameters) of timed sets.

    A set is timed when it has a ``t`` attribute (s), as reachable sets have;
    its ``params`` (a dict, default empty) are its parameter values.
    """
    if labels is not None:
        labels = [str(s) for s in labels]
        if len(labels) != len(sets):
            raise ValueError(f"labels must have one entry per set ({len(sets)}), got "
                             f"{len(labels)}")
        return labels
    params = [dict(getattr(S, "params", None) or {}) for S in sets]
    timed = [getattr(S, "t", None) is not None for S in sets]
    keys = sorted({k for p, ok in zip(params, timed, strict=True) if ok for k in p})
    differ = [k for k in keys
              if len({p.get(k) for p, ok in zip(params, timed, strict=True) if ok}) > 1]
    out = []
    for k, (S, p, ok) in enumerate(zip(sets, params, timed, strict=True)):
        if ok:
            parts = [f"t = {S.t:g} s"] + [f"{name} = {p[name]:g}" for name in differ
                                          if name in p]
            out.append(", ".join(parts))
        else:
            out.append(f"set {k}")
    return out


def _tube_states(tube: ct.TimeResponseData | np.ndarray | None, ndim: int
                 ) -> tuple[np.ndarray | None, np.ndarray | None, list[str] | None]:
    """States (nstates, n, T), times (T,) or None, and state names of a tube."""
    if tube is None:
        return None, None, None
    if isinstance(tube, ct.TimeResponseData):
        states = np.asarray(tube.states, dtype=float)
        times = np.asarray(tube.time, dtype=float)
        names = list(tube.state_labels) if tube.state_labels is not None else None
        if states.ndim == 2:  # a single trace
            states = states[:, None, :]
    else:
        states, times, names = np.asarray(tube, dtype=float), None, None
    if states.ndim != 3 or states.shape[0] != ndim or 0 in states.shape:
        raise ValueError(f"tube states must have shape ({ndim}, n, T) with n, T >= 1, "
                         f"got {states.shape}")
    if times is not None and times.shape != (states.shape[2],):
        raise ValueError(f"tube time has shape {times.shape}, its states {states.shape}")
    return states, times, names


def state_axis_labels(S: Set) -> list[str] | None:
    """Axis labels of a set's states, from the names and units the set carries.

    This is the protocol by which `reachable_set_plot` labels its axes; it
    reads attributes only, so any `Set` can take part:

    * ``S.state_labels``: a sequence of str, one name per state (a
      `koopreach.ReachableSet` has its system's ``state_labels``);
    * ``S.state_units``: None, or a sequence with one unit (str, or None or
      ``""`` for none) per state (a reachable set has its system's
      ``state_units`` attribute, e.g. `koopreach.quarter_car`'s ``("m",
      "m/s", "m", "m/s")``; python-control systems have none unless you set
      it, e.g. ``sys.state_units = ("m", "m/s")``).

    Parameters
    ----------
    S : Set
        The set.

    Returns
    -------
    list of str or None
        One label per state, ``"name (unit)"`` or just ``"name"`` where there
        is no unit; python-control's generic names ``x[i]`` become
        ``"$x_{i+1}$"``.  None if the set has no ``state_labels``.

    Raises
    ------
    ValueError
        If ``state_labels`` or ``state_units`` does not have one entry per
        state of the set.

    Examples
    --------
    >>> import koopreach as kr
    >>> state_axis_labels(kr.Ball([0.0, 0.0], 1.0)) is None  # a plain set: no names
    True
    """
    names = getattr(S, "state_labels", None)
    if names is None:
        return None
    names = [str(name) for name in names]
    units = getattr(S, "state_units", None)
    units = [None] * len(names) if units is None else list(units)
    if len(names) != S.ndim or len(units) != S.ndim:
        raise ValueError(f"a set of {S.ndim} states must have one state_labels and one "
                         f"state_units entry per state, got {len(names)} and {len(units)}")
    labels = _named_labels(names)
    return [f"{label} ({unit})" if unit else label
            for label, unit in zip(labels, units, strict=True)]


def _named_labels(names: Sequence[str]) -> list[str]:
    """State names as labels: python-control's generic ``x[i]`` become ``$x_{i+1}$``."""
    return [f"$x_{{{i + 1}}}$" if re.fullmatch(r"x\[\d+\]", name) else name
            for i, name in enumerate(names)]


def _axis_labels(state_labels: Sequence[str] | None, sets: list[Set],
                 names: list[str] | None, ndim: int) -> list[str]:
    """Labels of all states: given, from the sets, from the tube's names, or x_1, x_2, ..."""
    if state_labels is not None:
        state_labels = [str(s) for s in state_labels]
        if len(state_labels) != ndim:
            raise ValueError(f"state_labels must have one entry per state ({ndim}), got "
                             f"{len(state_labels)}")
        return state_labels
    for S in sets:
        labels = state_axis_labels(S)
        if labels is not None:
            return labels
    if names is not None and len(names) == ndim:
        return _named_labels(names)
    return [f"$x_{{{i + 1}}}$" for i in range(ndim)]


def _time_index(times: np.ndarray | None, S: Set) -> int | None:
    """Index of a forward set's time among the tube's sample times, if it is one."""
    t = getattr(S, "t", None)
    if times is None or t is None or getattr(S, "direction", None) != "forward":
        return None
    k = int(np.argmin(np.abs(times - t)))
    return k if abs(times[k] - t) <= 1e-9 * max(1.0, abs(t)) else None


def _base_sets(sets: list[Set]) -> list[tuple[Set, str]]:
    """The distinct base sets (``S.base_set``) of the sets, with their ``S.direction``."""
    out: list[tuple[Set, str]] = []
    for S in sets:
        B, direction = getattr(S, "base_set", None), getattr(S, "direction", None)
        if B is None or direction not in ("forward", "backward"):
            continue
        if not any(C is B or (C == B and d == direction) for C, d in out):
            out.append((B, direction))
    return out


def _join(curves: list[np.ndarray]) -> np.ndarray:
    """One (K, 2) array of the curves, separated by NaN rows, for a single Line2D."""
    if not curves:
        return np.empty((0, 2))
    pieces = []
    for c in curves:
        pieces += [c, np.full((1, 2), np.nan)]
    return np.concatenate(pieces[:-1])


def _set_limits(ax: Axes, extents: list[np.ndarray], previous: Any) -> None:
    """Axis limits holding all the data drawn (and what the axes held before)."""
    pts = np.concatenate([e for e in extents if e.size] or [np.empty((0, 2))])
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.size == 0:
        return
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if previous is not None:
        lo = np.minimum(lo, previous.min)
        hi = np.maximum(hi, previous.max)
    pad = _MARGIN * np.where(hi > lo, hi - lo, np.maximum(np.abs(hi), 1.0))
    ax.set_xlim(lo[0] - pad[0], hi[0] + pad[0])
    ax.set_ylim(lo[1] - pad[1], hi[1] + pad[1])


def _default_title(sets: list[Set]) -> str:
    """A title from the sets' ``direction`` attributes."""
    directions = {getattr(S, "direction", None) for S in sets} - {None}
    if directions == {"forward"}:
        return "Forward reachable sets"
    if directions == {"backward"}:
        return "Backward reachable sets"
    return "Reachable sets" if directions else "Sets"
