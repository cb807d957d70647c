"""Design loop: the softest suspension spring that keeps the travel bounded for every tyre.

The quarter car starts anywhere in the paper's initial set, the ball of
radius 0.3 about (0.5, 0.5, 0, 0) (x1 chassis displacement m, x2 chassis
velocity m/s, x3 wheel displacement m, x4 wheel velocity m/s), and the
tyre stiffness Kt is only known to lie in [70 000, 200 000] N/m (paper
Table 3's range).  Requirement: half a second later the suspension travel
has settled to |x1 - x3| <= 0.2 m, whatever the initial state and Kt.

For each linear spring stiffness Ks1 on a grid, `koopreach.design_sweep`
computes the forward reachable set at t = 0.5 s over the union of Kt values
(refined on the two bounds' supports) and the margins
``0.2 - max ±(x1 - x3)``; the smallest Ks1 with both margins non-negative
is the design.  A soft spring has not brought the chassis back yet (upper
bound violated), a very stiff one overshoots (lower bound violated).  The
margins versus Ks1 are plotted.  They are those of the union over the
sampled Kt values, refined until a new value would raise a support by less
than ``tol`` times the ball's radius: the worst Kt lies inside the interval
(the wheel-hop phase at 0.5 s varies with Kt), which the refinement finds.

Run: ``python examples/design_loop.py --out figures/`` (``--quick`` for a
coarse grid, ``--workers 2`` for a process pool).
"""

from __future__ import annotations

import argparse
import os

# One BLAS thread per process: parallel fits would otherwise oversubscribe the cores.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import tempfile  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

import matplotlib  # noqa: E402

matplotlib.use("Agg")  # files only, never a window

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import koopreach as kr  # noqa: E402

CENTER = (0.5, 0.5, 0.0, 0.0)
RADIUS = 0.3
T_CHECK = 0.5  # s
LIMIT = 0.2  # m, bound on |x1 - x3|
KT_RANGE = kr.Interval(70000.0, 200000.0)  # N/m
TRAVEL = (1.0, 0.0, -1.0, 0.0)  # x1 - x3


def plot_margins(points: list[kr.DesignPoint], chosen: float | None, path: Path) -> None:
    """Plot the margins of both travel bounds versus Ks1 and save a PNG.

    Parameters
    ----------
    points : list of DesignPoint
        The results of `koopreach.design_sweep`, one per Ks1 (N/m).
    chosen : float or None
        The selected Ks1 (N/m), marked; None if no design is feasible.
    path : pathlib.Path
        The PNG file to write.
    """
    ks1 = np.array([p.params["Ks1"] for p in points])
    margins = np.array([p.margins[0] for p in points])  # (designs, 2): one time
    fig, ax = plt.subplots(figsize=(7, 4.5), layout="constrained")
    ax.axhline(0.0, color="k", linewidth=0.8)
    ax.plot(ks1, margins[:, 0], "o-", label=f"$x_1 - x_3 \\leq {LIMIT}$ m")
    ax.plot(ks1, margins[:, 1], "s-", label=f"$x_1 - x_3 \\geq -{LIMIT}$ m")
    ax.plot(ks1, margins.min(axis=1), "k--", linewidth=1, label="worst margin")
    ax.fill_between(ks1, 0, 1, where=margins.min(axis=1) >= 0, color="g", alpha=0.12,
                    transform=ax.get_xaxis_transform(), label="feasible")
    if chosen is not None:
        ax.axvline(chosen, color="g", linestyle=":", label=f"chosen $K_{{s1}}$ = {chosen:g} N/m")
    ax.set_xlabel("$K_{s1}$ linear suspension stiffness (N/m)")
    ax.set_ylabel(f"margin at t = {T_CHECK} s (m)")
    ax.set_title(f"Suspension travel over all $K_t$ in [{KT_RANGE.lo:g}, {KT_RANGE.hi:g}] N/m")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    """Run the design loop from the command line."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(tempfile.gettempdir()),
                        help="directory for design_loop.png (default: the temp dir)")
    parser.add_argument("--quick", action="store_true",
                        help="coarse Ks1 grid and union tolerance (about 20 s)")
    parser.add_argument("--workers", type=int, default=0,
                        help="process-pool workers (default 0: serial)")
    args = parser.parse_args()
    if args.quick:
        grid, tol = np.array([6000.0, 7000.0, 8000.0]), 0.05
    else:
        grid, tol = np.arange(5000.0, 9001.0, 500.0), 0.01
    system = kr.quarter_car()
    bounds = kr.Bound.symmetric(TRAVEL, LIMIT, "suspension travel")
    start = time.perf_counter()
    executor = ProcessPoolExecutor(args.workers) if args.workers > 0 else None
    try:
        points = kr.design_sweep(system, kr.Ball(CENTER, RADIUS), T_CHECK, bounds,
                                 {"Ks1": grid}, {"Kt": KT_RANGE}, tol=tol, executor=executor)
    finally:
        if executor is not None:
            executor.shutdown()
    elapsed = time.perf_counter() - start
    print(f"{'Ks1 (N/m)':>10} {'upper margin (m)':>17} {'lower margin (m)':>17} worst Kt (N/m)")
    for p in points:
        checks = p.checks[0]
        worst = min(checks, key=lambda c: c.margin).witness_params["Kt"]
        print(f"{p.params['Ks1']:10.0f} {checks[0].margin:17.4f} {checks[1].margin:17.4f} "
              f"{worst:14.0f}")
    feasible = [p.params["Ks1"] for p in points if p.satisfied]
    chosen = min(feasible) if feasible else None
    print(f"smallest feasible Ks1: {chosen} N/m ({len(points)} designs, {elapsed:.1f} s)")
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "design_loop.png"
    plot_margins(points, chosen, path)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
