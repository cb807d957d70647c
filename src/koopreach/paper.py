"""Reproduction of the paper's Section 6: Figures 4-17, eigenvalues and Table 3.

`run` writes into a directory:

* ``figNN_*.png`` — Figures 4-7 (Table 2 parameters; forward and backward
  sets at t = 0.1, 0.3, 0.5 s on the (x1, x2) and (x3, x4) planes, over a
  time-domain tube) and Figures 8-17 (each Table 3 parameter at its two range
  ends and its base value; forward and backward sets at t = 0.5 s on
  (x1, x2), over one tube per parameter value, of ``Settings.n_parameter``
  trajectories);
* ``report.json`` and ``report.md`` — the linearization's eigenvalues against
  the paper's printed ones, the agreement of every set with the ground truth
  measured in the same run, the time of the Koopman route and of the
  time-domain route, and the Table 3 sensitivity with a conclusion computed
  from the numbers.

Ground truth: states in a ±5 % shell around the ball (radius 0.3 about
(0.5, 0.5, 0, 0), the initial or target set) are flowed by
`koopreach.koopman.flow.flow` (DOP853, rtol 1e-10); the image of a shell state is in
the forward (backward) set at time t exactly when the shell state is in the
ball.  ``shell_agreement`` is the fraction of images the Koopman set
classifies so, ``tube_inside`` the fraction of tube states at time t inside
the Koopman set (1 for an exact set).  The drawn curves are checked in the
plane: ``contour_inside`` is the fraction of tube states whose projection is
inside the drawn curve, ``contour_gap`` the largest distance from the curve
to the nearest projected true state (tube states and shell images inside
the set), relative to the extent of those states on each axis; it is of the
order of the spacing of the true states (a few per cent), larger where the
curve overshoots.

The backward tube is made of trajectories from the target set integrated
backward in time.  The time-domain tubes also give a cross-check of Table 3:
the Hausdorff distance between the tube states and shell images at a range
end and at the base value (all images of the same samples).  Table 3's
distances are reported raw (m and m/s as one plane) and scaled (x2 divided
by the body mode's natural frequency, `sensitivity_scale`), each with its
own ranking.  They are `koopreach.sensitivity`'s table; a direction whose
five Figures 8-17 were all made takes it from their sets, the same fits
(``sensitivity.<direction>.source`` in the report says which).

Figures: each set's curve and its tube states at its time (dots) share a
colour, the legend below the axes.  Figures 8-17 add a row with each
parameter value's set and states alone, Figures 5 and 7 a row with each set
sheared so that its width shows (see `_panels`).

Run from the command line as ``koopreach paper --out DIR``.
"""

from __future__ import annotations

import concurrent.futures
import json
import math
import multiprocessing
import os
import time
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.path import Path as PolygonPath
from matplotlib.ticker import MaxNLocator
from PIL import Image
from scipy.spatial import cKDTree

from .analysis.sensitivity import (
    SensitivityTable,
    base_samples,
    hausdorff,
    koopman_cloud,
    sensitivity,
)
from .analysis.tube import simulate_tube
from .estimator.reach import KoopmanReach
from .estimator.reachable_set import ReachableSet
from .executors import run_tasks
from .koopman.flow import flow
from .plot import QUARTER_CAR_LABELS, reachable_set_plot
from .sets.convex import Ball
from .systems.dynamics import vector_field
from .systems.quarter_car import DEFAULT_PARAMS, quarter_car

__all__ = ["FIGURES", "RANGES", "FigureSpec", "Settings", "run", "sensitivity_scale"]

#: The initial (forward) and target (backward) set of Section 6.1.
CENTER: tuple[float, ...] = (0.5, 0.5, 0.0, 0.0)
RADIUS = 0.3
#: Times of Figures 4-7 (s).
TIMES: tuple[float, ...] = (0.1, 0.3, 0.5)
#: Time of Figures 8-17 and of Table 3 (s).
T_PARAMETERS = 0.5
#: Paper Table 3: range ends of the uncertain parameters.
RANGES: Mapping[str, tuple[float, float]] = MappingProxyType({
    "Ks1": (4000.0, 7000.0), "C": (200.0, 400.0), "Mus": (20.0, 80.0),
    "Ms": (300.0, 500.0), "Kt": (70000.0, 200000.0)})
UNITS: Mapping[str, str] = MappingProxyType(
    {"Ks1": "N/m", "C": "N·s/m", "Mus": "kg", "Ms": "kg", "Kt": "N/m"})
#: Eigenvalues printed in Section 6 (upper half plane).
PRINTED_EIGENVALUES: tuple[complex, ...] = (-2.935 + 53.007j, -0.287 + 3.355j)
#: The numeric A of eq. (21), signs restored.
PRINTED_A: tuple[tuple[float, ...], ...] = (
    (0.0, 1.0, 0.0, 0.0), (-12.22, -0.6217, 12.22, 0.6217),
    (0.0, 0.0, 0.0, 1.0), (114.5, 5.823, -2825.0, -5.823))
#: The paper's conclusion "Ks1 and Kt have a significantly larger impact than
#: C, Ms, Mus" is taken to hold when the smaller sensitivity of Ks1 and Kt is
#: at least this many times the largest of C, Ms and Mus.
CLAIM_FACTOR = 2.0
#: Parameters within this fraction of the largest sensitivity dominate.
DOMINANT_FRACTION = 0.5
#: Palette size of the PNGs.
PNG_COLORS = 128
#: Half-width of the shell of test states, relative to the radius.
SHELL_WIDTH = 0.05
#: Marker size of the tube states at each set's time (points²).
DOT_SIZE = 4.0
#: Grid nodes per axis of the sets' curves (`koopreach.ProjectedSet.contour`).
CONTOUR_RESOLUTION = 60
#: Tube trajectories drawn in gray per figure, evenly spaced in index (all of
#: them are simulated and give the dots and the checks).  Agg's cost is the
#: stroked length: 10 000 trajectories of 201 points took about 2 s a figure,
#: 2000 about 0.25-0.5 s, 1000 half that.
TUBE_DRAWN = 1000
#: Opacity of each drawn tube trajectory: a pixel crossed by k of them has
#: opacity 1 − (1 − α)^k, so this α makes 1000 about as dense as 2000 at the
#: plots' 0.35 where the tube is dense (where few trajectories cross, a
#: pixel is lighter on average).
TUBE_ALPHA = 1.0 - (1.0 - 0.35) ** 2
#: What the reproduction takes where the paper is ambiguous or inconsistent.
NOTES: tuple[str, ...] = (
    "Section 6.2 compares Mus = 60 kg with 20 kg and 100 kg, Table 3 gives the range "
    "20-80 kg: the Table 3 range is used.",
    "The ball's centre is given as (0.5, 0.5); its wheel coordinates are taken as 0, "
    "(0.5, 0.5, 0, 0).",
    "Eq. (4) swaps Ks1 and Ks2 against eq. (2) and Table 2; koopreach follows eq. (2) and "
    "Table 2 (docs/quarter_car.md).",
    "The paper fits on the box [-1, 1]^4 with a polynomial basis of order 3 and expands the "
    "set in eigenfunction products of order 4 (Koopman modes); koopreach fits on the query's "
    "tube (degree 5-7) and composes the set's level function with the fitted flow map "
    "(docs/method.md).",
    "On (x3, x4) the sets are thin ellipses (the ball's 0.3 m/s of wheel velocity is small "
    "against the wheel-hop mode's 48 rad/s x 0.3 m): Figures 5 and 7 add a row with each set "
    "sheared (x4 minus its least-squares line in x3) on axes fitted to it.",
    "The Hausdorff distances of Table 3 mix m and m/s; the report gives them raw and scaled "
    "(x2 divided by the body mode's natural frequency), with a ranking from each.",
)
_DIRECTIONS = ("forward", "backward")
_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass(frozen=True)
class FigureSpec:
    """One figure of the paper.

    Attributes
    ----------
    number : int
        The paper's figure number.
    direction : {'forward', 'backward'}
    dims : (int, int)
        The states on the axes.
    parameter : str or None
        The Table 3 parameter varied, or None for the Table 2 values.
    """

    number: int
    direction: str
    dims: tuple[int, int]
    parameter: str | None = None

    @property
    def filename(self) -> str:
        """The PNG's name, e.g. ``fig04_forward_x1x2.png``."""
        plane = f"x{self.dims[0] + 1}x{self.dims[1] + 1}"
        what = f"_{self.parameter}" if self.parameter else ""
        return f"fig{self.number:02d}_{self.direction}{what}_{plane}.png"


#: Figures 4-17 in the paper's order.
FIGURES: tuple[FigureSpec, ...] = (
    FigureSpec(4, "forward", (0, 1)), FigureSpec(5, "forward", (2, 3)),
    FigureSpec(6, "backward", (0, 1)), FigureSpec(7, "backward", (2, 3)),
    *(FigureSpec(8 + 2 * i + j, direction, (0, 1), name)
      for i, name in enumerate(RANGES) for j, direction in enumerate(_DIRECTIONS)))


@dataclass(frozen=True)
class Settings:
    """Sample sizes of a run.

    Attributes
    ----------
    n : int
        Trajectories of the tubes of Figures 4-7.
    n_parameter : int
        Trajectories of each tube of Figures 8-17 (one per parameter value).
    n_shell : int
        Shell test states of Figures 4-7 (per direction).
    n_shell_parameter : int
        Shell test states per parameter value of Figures 8-17.
    n_sensitivity : int
        Interior and boundary samples of `koopreach.sensitivity`, each.
    n_times : int
        Output times of the tubes over [0, 0.5] s.
    """

    n: int = 10000
    n_parameter: int = 2000
    n_shell: int = 10000
    n_shell_parameter: int = 2000
    n_sensitivity: int = 5000
    n_times: int = 201

    @classmethod
    def for_run(cls, n: int = 10000, quick: bool = False) -> Settings:
        """The settings of a run with `n` trajectories per tube of Figures 4-7.

        Parameters
        ----------
        n : int
            Trajectories of the fixed-parameter tubes, >= 10; those of
            Figures 8-17 are ``n // 5`` (at least 10).
        quick : bool
            Smaller shells, sensitivity samples and time grids: a smoke run.

        Returns
        -------
        Settings
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 10:
            raise ValueError(f"n must be an integer >= 10, got {n!r}")
        if quick:
            return cls(n, max(10, n // 5), 2000, 1000, 1000, 101)
        return cls(n, max(10, n // 5))


def run(out: str | Path, settings: Settings | None = None,
        figures: Sequence[int] | None = None, jobs: int = 1,
        progress: bool = True) -> dict[str, Any]:
    """Reproduce the paper's Section 6 into the directory `out`.

    Parameters
    ----------
    out : str or Path
        Directory for the figures and reports (created if missing).
    settings : Settings, optional
        Sample sizes (default ``Settings()``: 10 000 trajectories per tube of
        Figures 4-7, 2 000 per parameter value of Figures 8-17).
    figures : sequence of int, optional
        Paper figure numbers to make (default all, 4-17).  The eigenvalues and
        the Table 3 sensitivity are always computed.
    jobs : int
        Worker processes (default 1: everything in this process).  Workers are
        spawned with one BLAS thread each.
    progress : bool
        Show tqdm progress bars (default True).

    Returns
    -------
    dict
        The report, as written to ``report.json``.

    Raises
    ------
    ValueError
        If a figure number is not one of 4-17 or `jobs` is not positive.
    """
    start = time.perf_counter()
    settings = settings or Settings()
    numbers = [f.number for f in FIGURES]
    wanted = numbers if figures is None else sorted(set(figures))
    if not set(wanted) <= set(numbers) or not wanted:
        raise ValueError(f"figures must be among {numbers[0]}-{numbers[-1]}, got {figures!r}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ValueError(f"jobs must be a positive integer, got {jobs!r}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)

    groups: dict[tuple[str, bool], list[FigureSpec]] = {}
    for spec in FIGURES:
        if spec.number in wanted:
            groups.setdefault((spec.direction, spec.parameter is None), []).append(spec)
    # Heaviest first, so that the workers finish together.
    tasks = sorted(((tuple(specs), settings, str(out)) for specs in groups.values()),
                   key=lambda task: task[0][0].parameter is None)
    with _workers(jobs) as executor:
        t0 = time.perf_counter()
        results = run_tasks(_figure_group, tasks, executor, progress, desc="figures")
        figures_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        table3 = {d: _table3(d, results, settings, executor, progress) for d in _DIRECTIONS}
        sensitivity_s = time.perf_counter() - t0

    figs = sorted((f for group in results for f in group["figures"]),
                  key=lambda f: f["figure"])
    report = {
        "settings": {**asdict(settings), "jobs": jobs, "center": list(CENTER),
                     "radius": RADIUS, "times": list(TIMES), "t_parameters": T_PARAMETERS,
                     "sensitivity_scale": list(sensitivity_scale())},
        "eigenvalues": _eigenvalues(),
        "figures": figs,
        "agreement": _worst(figs),
        "timing": _timing(results, figures_s, sensitivity_s),
        "sensitivity": _sensitivity_report(table3, results),
        "notes": list(NOTES),
    }
    report["timing"]["total_s"] = time.perf_counter() - start
    (out / "report.json").write_text(json.dumps(report, indent=2) + "\n")
    (out / "report.md").write_text(_markdown(report))
    return report


def _table3(direction: str, results: list[dict[str, Any]], settings: Settings,
            executor: concurrent.futures.Executor | None, progress: bool) -> dict[str, Any]:
    """Table 3 in one direction: from the figure group that made all its Figures 8-17.

    Those figures fit the quarter car at both ends of every range of Table 3,
    as `koopreach.sensitivity` does (same options, samples and time), and
    their group builds the table from its sets (`SensitivityTable.from_clouds`,
    in the worker); otherwise `sensitivity` fits them.  Returns
    ``{"rows": [...], "source": "figures" or "sensitivity"}``.
    """
    for g in results:
        if g["direction"] == direction and g["table3"] is not None:
            return {"rows": g["table3"], "source": "figures"}
    table = sensitivity(quarter_car(), Ball(CENTER, RADIUS), T_PARAMETERS, RANGES,
                        direction=direction, n_samples=settings.n_sensitivity,
                        executor=executor, progress=progress, scale=sensitivity_scale())
    return {"rows": [dict(row) for row in table], "source": "sensitivity"}


@contextmanager
def _workers(jobs: int) -> Iterator[concurrent.futures.Executor | None]:
    """A pool of `jobs` fresh worker processes (None for one job), one BLAS thread each.

    The work is many small vector operations: BLAS threads of several
    processes only compete for the cores (twice the CPU time measured with
    two workers on two cores).  A thread count already set in the
    environment is kept.
    """
    if jobs == 1:
        yield None
        return
    saved = {name: os.environ.get(name) for name in _THREAD_VARIABLES}
    for name in _THREAD_VARIABLES:
        os.environ.setdefault(name, "1")  # inherited by the spawned workers
    try:
        with concurrent.futures.ProcessPoolExecutor(
                jobs, mp_context=multiprocessing.get_context("spawn")) as executor:
            yield executor
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


# -- one group of figures (a work unit) ----------------------------------------------------
@dataclass(eq=False)
class _Case:
    """The sets of one parameter value, its tube, and the ground truth at the sets' times."""

    value: dict[str, float]
    sets: list[ReachableSet]
    tube: np.ndarray  # (4, n, T)
    ends: list[np.ndarray]  # tube states at each set's time, (n, 4)
    truths: list[np.ndarray]  # tube states and shell images inside the set, (m, 4)
    checks: list[dict[str, Any]]


def _figure_group(specs: tuple[FigureSpec, ...], settings: Settings, out: str
                  ) -> dict[str, Any]:
    """Sets, tubes, truth and figures of one direction: Table 2 values, or Table 3 ranges.

    For the ranges, the base value's case is computed once and shared by the
    direction's figures.
    """
    direction = specs[0].direction
    fixed = specs[0].parameter is None
    if fixed:
        values, times = [{}], TIMES
        n, n_shell = settings.n, settings.n_shell
    else:
        values = [{}] + [{s.parameter: v} for s in specs for v in RANGES[s.parameter]]
        times = (T_PARAMETERS,)
        n, n_shell = settings.n_parameter, settings.n_shell_parameter
    timing: dict[str, float] = {}
    cases = [_case(direction, value, times, n, n_shell, settings.n_times, timing)
             for value in values]
    result: dict[str, Any] = {"direction": direction, "timing": timing, "figures": [],
                              "time_domain_hausdorff": {},  # [raw, scaled] per parameter
                              "table3": None}  # rows, when every range end is here
    if {s.parameter for s in specs} == set(RANGES):
        # Table 3 from these cases' sets: the fits `sensitivity` would make again.
        with _timed(timing, "table3"):
            X0 = base_samples(Ball(CENTER, RADIUS), settings.n_sensitivity)
            clouds = {tuple(c.value.items())[0] if c.value else (): koopman_cloud(c.sets[0], X0)
                      for c in cases}
            result["table3"] = [dict(row) for row in SensitivityTable.from_clouds(
                clouds, RANGES, DEFAULT_PARAMS, sensitivity_scale())]
    for i, spec in enumerate(specs):
        if fixed:
            shown = cases
        else:
            # Time-domain sensitivity from the same runs: all clouds are images
            # of the same tube and shell samples.
            shown = [cases[1 + 2 * i], cases[0], cases[2 + 2 * i]]
            base = shown[1].truths[0][:, :2]
            result["time_domain_hausdorff"][spec.parameter] = [
                [hausdorff(c.truths[0][:, :2] / scale, base / scale)
                 for c in (shown[0], shown[2])] for scale in (1.0, sensitivity_scale())]
        result["figures"].append(_draw(spec, shown, Path(out), n))
    return result


def _case(direction: str, value: dict[str, float], times: Sequence[float], n: int,
          n_shell: int, n_times: int, timing: dict[str, float]) -> _Case:
    """Fit, tube and ground truth for one parameter value; adds to `timing`."""
    sys, S = quarter_car(), Ball(CENTER, RADIUS)
    sign = 1.0 if direction == "forward" else -1.0
    timepts = np.linspace(0.0, max(times), n_times)
    reach = KoopmanReach(sys)
    with _timed(timing, "koopman_fit"):
        sets = getattr(reach, direction)(S, list(times), params=value)
    fit = {"degree": reach.degree_, "n_segments": reach.n_segments_,
           "boundary_error": reach.boundary_error_, "residual": reach.residual_}
    with _timed(timing, "tube"):
        if direction == "forward":
            tube = simulate_tube(sys, S, timepts, n=n, params=value).states
        else:
            tube = flow(vector_field(sys, params=value), S.sample(n, seed=0).T, -timepts)
    with _timed(timing, "truth"):
        X0, inside = _shell(S, n_shell)
        Y = flow(vector_field(sys, params=value), X0.T, sign * np.array([0.0, *times]))
    case = _Case(value, sets, tube, [], [], [])
    for k, R in enumerate(sets):
        end = tube[:, :, int(np.argmin(np.abs(timepts - R.t)))].T
        images = Y[:, :, k + 1].T
        case.ends.append(end)
        case.truths.append(np.vstack([end, images[inside]]))
        wrong = int(np.sum(R.contains(images) != inside))
        case.checks.append({"t": float(R.t), **fit,
                            "shell_agreement": 1.0 - wrong / n_shell,
                            "shell_misclassified": wrong, "n_shell": int(n_shell),
                            "tube_inside": float(np.mean(R.contains(end)))})
    return case


@contextmanager
def _timed(timing: dict[str, float], key: str) -> Iterator[None]:
    """Add the wall and CPU time of the block to ``timing[key + "_s"]`` and ``"_cpu_s"``."""
    wall, cpu = time.perf_counter(), time.process_time()
    yield
    timing[f"{key}_s"] = timing.get(f"{key}_s", 0.0) + time.perf_counter() - wall
    timing[f"{key}_cpu_s"] = timing.get(f"{key}_cpu_s", 0.0) + time.process_time() - cpu


def _shell(S: Ball, n: int, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """States uniform in radius within ±`SHELL_WIDTH` of the ball's surface; which are in it."""
    rng = np.random.default_rng(seed)
    scale = rng.uniform(1.0 - SHELL_WIDTH, 1.0 + SHELL_WIDTH, (n, 1))
    X = S.center + (S.sample_boundary(n, seed=rng) - S.center) * scale
    return X, scale[:, 0] <= 1.0


def _draw(spec: FigureSpec, cases: list[_Case], out: Path, n: int) -> dict[str, Any]:
    """Draw and save one figure; check its curves against the true states.

    Each set's curve and its tube states at its time (the dots) share a
    colour, and the legend shows both.  Figures 5, 7 and 8-17 have a lower
    row with each set alone (`_panels`).
    """
    dims = list(spec.dims)
    sets = [S for c in cases for S in c.sets]
    ends = [e for c in cases for e in c.ends]
    truths = [t for c in cases for t in c.truths]
    forward = spec.direction == "forward"
    plane = "chassis plane (x1, x2)" if dims == [0, 1] else "wheel plane (x3, x4)"
    if spec.parameter is None:
        labels = [f"t = {S.t:g} s" for S in sets]
        values = [{} for _ in sets]
        title = f"Figure {spec.number}: {spec.direction} reachable sets, {plane}"
    else:
        p = spec.parameter
        values = [{p: c.value.get(p, DEFAULT_PARAMS[p])} for c in cases]
        labels = [f"{p} = {v[p]:g} {UNITS[p]} ({end})"
                  for v, end in zip(values, ("lower", "base", "upper"), strict=True)]
        title = (f"Figure {spec.number}: {spec.direction} reachable sets at "
                 f"t = {T_PARAMETERS:g} s for three values of {p}")
    # A row of panels, one per set, where the sets overlap (Figures 8-17) or
    # are slivers on the tube's scale (Figures 5 and 7).
    shear = dims == [2, 3]
    row = spec.parameter is not None or shear
    fig = Figure(figsize=(10.0, 9.8 if row else 7.2), dpi=100, layout="constrained")
    top, bottom = fig.subfigures(2, 1, height_ratios=(2.3, 1.0)) if row else (fig, None)
    ax = top.add_subplot()
    timing: dict[str, float] = {}
    drawn = [_drawn(c.tube, len(cases)) for c in cases]
    with _timed(timing, "koopman_curves"):
        cplt = reachable_set_plot(sets, dims=spec.dims, ax=ax,
                                  tube=np.concatenate(drawn, axis=1),
                                  labels=labels, title=False, state_labels=QUARTER_CAR_LABELS,
                                  slices=False, base_set=False, resolution=CONTOUR_RESOLUTION,
                                  show_legend=False)
    gray = cplt.lines[2][0]
    gray.set_antialiased(False)  # ~10⁵ segments, drawn faster
    gray.set_alpha(TUBE_ALPHA)
    tube_handles = [Line2D([], [], color="0.65", linewidth=3, alpha=0.6,
                           label=f"time-domain tube ({n} trajectories"
                                 + (" per value" if spec.parameter else "")
                                 + (f", {drawn[0].shape[1]} drawn)"
                                    if drawn[0].shape[1] < n else ")")),
                    Line2D([], [], color="c", linewidth=0.8, label="sample trajectories")]
    set_handles = _dots(ax, cplt.lines[0], ends, dims)
    # The projection of the ball on any plane is the disc of its radius.
    angle = np.linspace(0.0, 2.0 * np.pi, 200)
    base, = ax.plot(CENTER[dims[0]] + RADIUS * np.cos(angle),
                    CENTER[dims[1]] + RADIUS * np.sin(angle), "r:" if forward else "b:",
                    linewidth=1.5, zorder=5, label="initial set" if forward else "target set")
    for limits, set_limits, c in ((ax.get_xlim(), ax.set_xlim, CENTER[dims[0]]),
                                  (ax.get_ylim(), ax.set_ylim, CENTER[dims[1]])):
        set_limits(min(limits[0], c - 1.05 * RADIUS), max(limits[1], c + 1.05 * RADIUS))
    top.suptitle(title, fontsize=15)
    top.legend(handles=[*tube_handles, *set_handles, base], loc="outside lower center",
               ncols=3, fontsize=10, frameon=False,
               title="curves: Koopman sets; dots: tube states at each set's t")
    if bottom is not None:
        _panels(bottom, cplt.lines[0], ends, dims, shear)
    with _timed(timing, "render"):
        _save_png(fig, out / spec.filename)
    checks = [ch for c in cases for ch in c.checks]
    rows = [{**check, "params": value, **_curve_checks(line, end[:, dims], truth[:, dims])}
            for check, value, line, end, truth in zip(checks, values, cplt.lines[0], ends,
                                                      truths, strict=True)]
    return {"figure": spec.number, "file": spec.filename, "direction": spec.direction,
            "plane": [f"x{d + 1}" for d in dims], "parameter": spec.parameter,
            "trajectories_per_tube": n, "sets": rows,
            "timing": timing}


def _drawn(tube: np.ndarray, n_cases: int) -> np.ndarray:
    """The tube trajectories (states (n, N, T)) drawn for one of `n_cases` cases."""
    k = max(1, math.ceil(TUBE_DRAWN / n_cases))
    if tube.shape[1] <= k:
        return tube
    return tube[:, np.linspace(0, tube.shape[1] - 1, k).astype(int)]


def _dots(ax: Any, lines: list[Line2D], ends: list[np.ndarray], dims: list[int]
          ) -> list[Line2D]:
    """Draw each set's tube states in its curve's colour; legend handles showing both.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        The axes holding the sets' curves.
    lines : list of Line2D
        The sets' curves.
    ends : list of ndarray, shape (n, 4)
        Each set's tube states at its time.
    dims : [int, int]
        The plane.

    Returns
    -------
    list of Line2D
        One legend handle per set: its curve's colour, line width and label,
        with a dot marker of the same colour.
    """
    handles = []
    for line, end in zip(lines, ends, strict=True):
        color = line.get_color()
        ax.scatter(end[:, dims[0]], end[:, dims[1]], s=DOT_SIZE, color=color, alpha=0.6,
                   linewidths=0, zorder=3)
        handles.append(Line2D([], [], color=color, linewidth=line.get_linewidth(),
                              marker="o", markersize=5, markeredgewidth=0,
                              label=line.get_label()))
    return handles


def _panels(fig: Any, lines: list[Line2D], ends: list[np.ndarray], dims: list[int],
            shear: bool) -> None:
    """A row of panels, one per set: its curve and its tube states, alone.

    Figures 8-17 (``shear=False``): on common axes, so that each parameter
    value's states can be matched to its curve.  Figures 5 and 7
    (``shear=True``): the sets on the wheel plane are thin ellipses along
    slanted lines; each panel draws its set in the coordinates
    ``(x3, x4 - (a x3 + b))``, ``a x3 + b`` the least-squares line of x4 in
    x3 through the set's tube states.  The shear keeps inside and outside (it
    is linear and invertible) and decorrelates the two coordinates, so that
    on axes fitted to each panel a thin ellipse shows as a round one.
    """
    fig.suptitle("Each set magnified: $x_4$ minus the least-squares line a $x_3$ + b through "
                 "its tube states (a shear), axes fitted to each set" if shear else
                 "Each parameter value alone: its set and its tube states", fontsize=11)
    panels = np.atleast_1d(fig.subplots(1, len(lines), sharex=not shear, sharey=not shear))
    for ax, line, end in zip(panels, lines, ends, strict=True):
        x, y = end[:, dims[0]], end[:, dims[1]]
        a, b = np.polyfit(x, y, 1) if shear else (0.0, 0.0)
        curve = np.asarray(line.get_xydata(), float)
        color = line.get_color()
        ax.plot(curve[:, 0], curve[:, 1] - (a * curve[:, 0] + b), color=color,
                linewidth=line.get_linewidth())
        ax.scatter(x, y - (a * x + b), s=DOT_SIZE, color=color, alpha=0.6, linewidths=0)
        ax.set_title(line.get_label(), color=color, fontsize=11)
        ax.set_xlabel(QUARTER_CAR_LABELS[dims[0]])
        ax.xaxis.set_major_locator(MaxNLocator(4))
        ax.grid(True, alpha=0.3)
        if shear:
            ax.set_ylabel(f"$x_4$ − ({a:.3g} $x_3$ {'+' if b >= 0 else '−'} {abs(b):.2g}) "
                          "(m/s)")
    if not shear:
        panels[0].set_ylabel(QUARTER_CAR_LABELS[dims[1]])


def _save_png(fig: Figure, path: Path) -> None:
    """Render `fig` with Agg and save it as a PNG of `PNG_COLORS` palette colours.

    The tube's thousands of translucent lines make a full-colour PNG four to
    five times larger, with no visible difference; the octree palette keeps
    the pure colours of the curves (e.g. the blue target set).  Pillow's
    ``optimize`` is left off: it made the files 4 % smaller at 0.16 CPU-s a
    figure, six times the default compression's time.
    """
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    rgb = np.asarray(canvas.buffer_rgba())[..., :3]
    image = Image.fromarray(rgb).quantize(colors=PNG_COLORS, method=Image.Quantize.FASTOCTREE)
    image.save(path)


def _curve_checks(line: Line2D, points: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Tube states inside the drawn curve, and the curve's largest gap to the true states."""
    xy = np.asarray(line.get_xydata(), float)
    breaks = np.flatnonzero(np.isnan(xy[:, 0]))
    inside = np.zeros(points.shape[0], bool)
    for curve in np.split(xy, breaks):
        curve = curve[np.isfinite(curve[:, 0])]
        if curve.shape[0] >= 3:
            inside |= PolygonPath(curve).contains_points(points)
    xy = xy[np.isfinite(xy[:, 0])]
    scale = np.ptp(truth, axis=0)
    gap = float(cKDTree(truth / scale).query(xy / scale)[0].max()) if xy.size else math.inf
    return {"contour_inside": float(inside.mean()), "contour_gap": gap}


# -- report ----------------------------------------------------------------------------
def _upper(eigenvalues: np.ndarray) -> list[list[float]]:
    """[re, im] of the eigenvalues with im >= 0, fastest first."""
    lam = sorted((complex(v) for v in eigenvalues if v.imag >= 0), key=lambda v: -abs(v))
    return [[v.real, v.imag] for v in lam]


def _eigenvalues() -> dict[str, Any]:
    """The linearization's eigenvalues against the paper's printed ones."""
    A = vector_field(quarter_car()).jacobian(np.zeros(4))
    printed_a = np.array(PRINTED_A)
    table2 = np.linalg.eigvals(A)
    implied = {"from 114.5 = Ks1/Mus": DEFAULT_PARAMS["Ks1"] / 114.5,
               "from 5.823 = C/Mus": DEFAULT_PARAMS["C"] / 5.823,
               "from 2825 = (Ks1 + Kt)/Mus": (DEFAULT_PARAMS["Ks1"] + DEFAULT_PARAMS["Kt"])
               / 2825.0}
    mus = float(np.mean(list(implied.values())))
    return {
        "table2": _upper(table2),
        "printed_in_paper": [[v.real, v.imag] for v in PRINTED_EIGENVALUES],
        "printed_A": _upper(np.linalg.eigvals(printed_a)),
        "table2_Mus_implied_by_printed_A": _upper(np.linalg.eigvals(
            vector_field(quarter_car({"Mus": round(mus, 1)})).jacobian(np.zeros(4)))),
        "Mus_implied_by_printed_A": implied,
        "Mus_implied_mean": mus,
        "max_difference_table2_vs_printed": _max_gap(table2, PRINTED_EIGENVALUES),
        "max_difference_printed_A_vs_printed": _max_gap(np.linalg.eigvals(printed_a),
                                                        PRINTED_EIGENVALUES),
    }


def _max_gap(eigenvalues: np.ndarray, printed: Sequence[complex]) -> float:
    """Largest distance of a printed eigenvalue to the nearest of `eigenvalues`."""
    return float(max(np.min(np.abs(eigenvalues - p)) for p in printed))


def sensitivity_scale() -> tuple[float, float]:
    """Scales of (x1, x2) for the scaled sensitivity: (1 m, |λ_body| · 1 m) = (1, 3.43).

    Dividing the chassis velocity x2 (m/s) by the natural frequency |λ| of
    the body mode of Table 2's linearization (the slow pair, -0.286 ± 3.41i:
    3.43 rad/s) gives the amplitude of the chassis displacement (m) of a body
    oscillation with that velocity, so that both coordinates are in metres.

    Returns
    -------
    (float, float)
        The scales of x1 (m) and x2 (m/s).
    """
    lam = np.linalg.eigvals(vector_field(quarter_car()).jacobian(np.zeros(4)))
    return 1.0, float(np.min(np.abs(lam)))


def _worst(figs: list[dict[str, Any]]) -> dict[str, Any]:
    """The worst value of each check over all sets, and where it occurs."""
    worst: dict[str, Any] = {}
    for key, pick in (("shell_agreement", min), ("tube_inside", min),
                      ("contour_inside", min), ("contour_gap", max)):
        fig, row = pick(((f, r) for f in figs for r in f["sets"]), key=lambda fr: fr[1][key])
        fixed = [r[key] for f in figs if f["parameter"] is None for r in f["sets"]]
        worst[key] = {"value": row[key], "figure": fig["figure"], "t": row["t"],
                      "params": row["params"],
                      "worst_fixed_parameters": pick(fixed) if fixed else None}
    return worst


def _timing(results: list[dict[str, Any]], figures_s: float, sensitivity_s: float
            ) -> dict[str, Any]:
    """Koopman route against time-domain route, and the steps' wall times."""
    parts = [g["timing"] for g in results] + [f["timing"] for g in results
                                              for f in g["figures"]]
    timing = {key: float(sum(p.get(key, 0.0) for p in parts))
              for key in sorted({k for p in parts for k in p})}
    for clock in ("s", "cpu_s"):
        timing[f"koopman_route_{clock}"] = (timing[f"koopman_fit_{clock}"]
                                           + timing[f"koopman_curves_{clock}"])
        timing[f"time_domain_route_{clock}"] = timing[f"tube_{clock}"]
    return {**timing, "figures_wall_s": figures_s, "sensitivity_wall_s": sensitivity_s}


def _sensitivity_report(table3: dict[str, dict[str, Any]],
                        results: list[dict[str, Any]]) -> dict[str, Any]:
    """Table 3 rows, the time-domain cross-check and the conclusions computed from them.

    Each direction is ranked twice: by the raw distance (m and m/s as one
    plane) and by the scaled one (`sensitivity_scale`, both in m); the
    paper's claim is evaluated on each.
    """
    cross = {(g["direction"], p): d for g in results
             for p, d in g["time_domain_hausdorff"].items()}
    report: dict[str, Any] = {}
    sentences = []
    for direction, table in table3.items():
        rows = table["rows"]
        for row in rows:
            d = cross.get((direction, row["parameter"]))
            row["time_domain_hausdorff"] = None if d is None else max(d[0])
            row["time_domain_hausdorff_scaled"] = None if d is None else max(d[1])
        report[direction] = {"rows": rows, "source": table["source"]}
        parts = []
        for kind, key in (("raw", "hausdorff"), ("scaled", "hausdorff_scaled")):
            d = {row["parameter"]: row[key] for row in rows}
            td = {row["parameter"]: row["time_domain_" + key] for row in rows}
            ranking = sorted(d, key=d.get, reverse=True)
            td_ranking = (sorted(td, key=td.get, reverse=True)
                          if None not in td.values() else None)
            ratio = min(d["Ks1"], d["Kt"]) / max(d["C"], d["Ms"], d["Mus"])
            dominant = [p for p in ranking if d[p] >= DOMINANT_FRACTION * d[ranking[0]]]
            suffix = "" if kind == "raw" else "_scaled"
            report[direction].update({
                "ranking" + suffix: ranking, "time_domain_ranking" + suffix: td_ranking,
                "dominant" + suffix: dominant, "claim_ratio" + suffix: ratio,
                "claim_holds" + suffix: bool(ratio >= CLAIM_FACTOR)})
            text = (f"{kind}: " + " > ".join(f"{p} ({d[p]:.3g})" for p in ranking)
                    + f" (dominant: {', '.join(dominant)}; min(Ks1, Kt) / max(C, Ms, Mus) = "
                    f"{ratio:.2f}")
            if td_ranking is not None:
                text += "; the time-domain tubes rank them " + (
                    "the same way" if td_ranking == ranking else " > ".join(td_ranking))
            parts.append(text + ")")
        sentences.append(f"{direction.capitalize()}, " + "; ".join(parts) + ".")
    holds = all(report[d]["claim_holds"] for d in table3)
    holds_scaled = all(report[d]["claim_holds_scaled"] for d in table3)
    sentences.append(
        "The paper's conclusion holds in both distances." if holds and holds_scaled else
        "The paper's conclusion does not hold for these sets, in either distance."
        if not holds and not holds_scaled else
        "The paper's conclusion holds in the " + ("raw" if holds else "scaled")
        + " distance only.")
    report["claim"] = ("Ks1 and Kt have a significantly larger impact on (x1, x2) than C, "
                       f"Ms and Mus (taken as: min(Ks1, Kt) >= {CLAIM_FACTOR:g} x "
                       "max(C, Ms, Mus) in Hausdorff distance, in both directions)")
    report["claim_holds"] = holds
    report["claim_holds_scaled"] = holds_scaled
    report["conclusion"] = " ".join(sentences)
    return report


def _markdown(report: dict[str, Any]) -> str:
    """The human-readable report."""
    s, ev, tm, sens = (report[k] for k in ("settings", "eigenvalues", "timing", "sensitivity"))
    scale = s["sensitivity_scale"]

    def pairs(values: list[list[float]], digits: int = 4) -> str:
        return ", ".join(f"{re:.{digits}g} ± {im:.{digits}g}i" for re, im in values)

    lines = [
        "# koopreach paper reproduction report",
        "",
        "Kumar, Umathe & Kelkar, *A Koopman Reachability Approach for Uncertainty Analysis in "
        "Ground Vehicle Systems*, Machines 2024, 12, 753, Section 6.",
        "",
        f"Initial/target set: ball of radius {s['radius']:g} about {tuple(s['center'])}. "
        f"Tubes: {s['n']} trajectories (Figures 4-7), {s['n_parameter']} per parameter value "
        f"(Figures 8-17), {s['n_times']} output times over [0, 0.5] s; shell test states: "
        f"{s['n_shell']} per direction (Figures 4-7), {s['n_shell_parameter']} per parameter "
        f"value; sensitivity samples: {s['n_sensitivity']} interior + {s['n_sensitivity']} "
        f"boundary; worker processes: {s['jobs']}.",
        "",
        "## Eigenvalues of the linearization at the origin",
        "",
        "| source | eigenvalues |",
        "|---|---|",
        f"| printed in Section 6 | {pairs(ev['printed_in_paper'])} |",
        f"| eq. (21) as printed (signs restored) | {pairs(ev['printed_A'])} |",
        f"| Table 2 (Mus = 60 kg), used here | {pairs(ev['table2'])} |",
        f"| Table 2 with Mus = {ev['Mus_implied_mean']:.1f} kg | "
        f"{pairs(ev['table2_Mus_implied_by_printed_A'])} |",
        "",
        "The printed eigenvalues are not those of Table 2 (largest distance "
        f"{ev['max_difference_table2_vs_printed']:.3g}) nor exactly those of the printed A "
        f"(largest distance {ev['max_difference_printed_A_vs_printed']:.3g}).  The wheel row "
        "of the printed A implies Mus = " + ", ".join(
            f"{v:.2f} kg ({k})" for k, v in ev["Mus_implied_by_printed_A"].items())
        + ", not Table 2's 60 kg.  See docs/quarter_car.md.",
        "",
        "## Agreement with the ground truth",
        "",
        "shell: fraction of the shell states' images classified as the truth (pre-image in "
        "the ball), and the number misclassified; gap: largest distance of the drawn curve "
        "to the projected true states, relative to their extent (an upper bound of any "
        "overshoot, of the order of the states' spacing: a few per cent, more where a thin "
        "part of the set holds few of them); degree and segments of the eigenfunction fit.",
        "",
        "| figure | set | shell | misclassified | gap | degree | segments |",
        "|---|---|---:|---:|---:|---:|---:|",
    ]
    for f in report["figures"]:
        for r in f["sets"]:
            what = ", ".join([f"t = {r['t']:g} s"] + [f"{k} = {v:g}" for k, v in
                                                      r["params"].items()])
            lines.append(f"| {f['figure']} ({f['direction']}, {'/'.join(f['plane'])}) | "
                         f"{what} | {100 * r['shell_agreement']:.2f} % | "
                         f"{r['shell_misclassified']} of {r['n_shell']} | "
                         f"{100 * r['contour_gap']:.1f} % | {r['degree']} | "
                         f"{r['n_segments']} |")
    w = report["agreement"]
    lines += ["", "Tube states at t inside the Koopman set (`tube_inside`) and inside the "
              "drawn curve (`contour_inside`), per set in report.json: worst "
              f"{100 * w['tube_inside']['value']:.2f} % and "
              f"{100 * w['contour_inside']['value']:.2f} % over all sets.", ""]
    lines += ["Worst: " + "; ".join(
        f"{k} {100 * v['value']:.2f} % (figure {v['figure']}, t = {v['t']:g} s"
        + "".join(f", {p} = {x:g}" for p, x in v["params"].items()) + ")"
        for k, v in w.items()) + ".", ""]
    steps = (("Koopman: eigenfunction fits", "koopman_fit"),
             ("Koopman: projected curves of the sets", "koopman_curves"),
             ("**Koopman route**", "koopman_route"),
             ("**time-domain route**: the tubes (`simulate_tube` forward, "
              "`koopreach.koopman.flow.flow` backward)", "time_domain_route"),
             ("ground truth of the checks (shell flows)", "truth"),
             ("drawing and saving the figures", "render"))
    lines += ["## Time", "",
              "Summed over the figures' work units; wall times exceed CPU times when the "
              "machine is shared (other processes, or several workers on few cores).", "",
              "| step | wall (s) | CPU (s) |", "|---|---:|---:|"]
    lines += [f"| {label} | {tm[key + '_s']:.1f} | {tm[key + '_cpu_s']:.1f} |"
              for label, key in steps]
    lines += [
        "",
        "Koopman route / time-domain route: "
        f"{tm['koopman_route_cpu_s'] / tm['time_domain_route_cpu_s']:.2f} (CPU).  The paper "
        "reports the Koopman route taking about half the time of its time-domain simulation; "
        "here the tubes are batched (all trajectories integrated as one state), and they give "
        "sampled states only, where the Koopman route gives each set's level function and "
        "its projected boundary.",
        "",
        f"Wall time of the job: figures {tm['figures_wall_s']:.1f} s, then Table 3 "
        f"{tm['sensitivity_wall_s']:.1f} s (a direction whose five Figures 8-17 were all "
        "made takes its Table 3 from their sets, within the figures' time; any other is "
        f"computed by `koopreach.sensitivity`, with its own fits), total {tm['total_s']:.1f} s.",
        "",
        "## Sensitivity (Table 3)",
        "",
        "Hausdorff distance d_H between the projection on (x1, x2) at a range end and at the "
        "base value, t = 0.5 s (`koopreach.sensitivity`, Koopman flow map); `time domain`: "
        "the same distance between the tubes' states and shell images (fewer samples, a "
        "coarser estimate).  raw: m and m/s as one plane, so the ranking depends on the "
        f"units; scaled: x2 divided by {scale[1]:.3g} rad/s, the natural frequency of the "
        "body mode (so that both coordinates are in m: x2/|λ| is the displacement amplitude "
        "of a body oscillation of velocity x2).  Rankings below say which distance they "
        "come from.",
        "",
    ]
    for direction in _DIRECTIONS:
        lines += [f"**{direction}**", "",
                  "| parameter | lower | base | upper | d_H lower | d_H upper | d_H raw | "
                  "d_H scaled | time domain raw | time domain scaled |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for r in sens[direction]["rows"]:
            td = [r["time_domain_hausdorff"], r["time_domain_hausdorff_scaled"]]
            lines.append(f"| {r['parameter']} ({UNITS[r['parameter']]}) | {r['lower']:g} | "
                         f"{r['base']:g} | {r['upper']:g} | {r['hausdorff_lower']:.4f} | "
                         f"{r['hausdorff_upper']:.4f} | {r['hausdorff']:.4f} | "
                         f"{r['hausdorff_scaled']:.4f} | "
                         + " | ".join("-" if v is None else f"{v:.4f}" for v in td) + " |")
        lines.append("")
    lines += [f"Paper's claim: {sens['claim']}.", "", f"Result: {sens['conclusion']}", ""]
    lines += ["## Notes", ""] + [f"* {note}" for note in report["notes"]] + [""]
    lines += ["## Figures", ""] + [f"![Figure {f['figure']}]({f['file']})"
                                   for f in report["figures"]] + [""]
    return "\n".join(lines)
