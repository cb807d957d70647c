"""Time-domain tube of the nonlinear quarter car (paper Section 6, Figs. 4-5).

10000 initial states drawn uniformly from the ball of radius 0.3 about
(0.5, 0.5, 0, 0) are simulated over [0, 0.5] s and drawn as a gray tube,
projected on the chassis plane (x1 displacement in m, x2 velocity in m/s) and
on the wheel plane (x3, x4), with a few trajectories in cyan and the
projection of the initial set as a dotted red circle.

Run: ``python examples/tube_quarter_car.py --out figures/``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, never a window

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

import koopreach as kr  # noqa: E402

CENTER = (0.5, 0.5, 0.0, 0.0)
RADIUS = 0.3
T_FINAL = 0.5  # s
PLANES = (((0, 1), "chassis", "$x_1$ chassis displacement (m)", "$x_2$ chassis velocity (m/s)"),
          ((2, 3), "wheel", "$x_3$ wheel displacement (m)", "$x_4$ wheel velocity (m/s)"))


def plot_tube(states: np.ndarray, path: Path, n_highlight: int = 20) -> None:
    """Draw the tube on the chassis and wheel planes and save it as a PNG.

    Parameters
    ----------
    states : ndarray, shape (4, n, T)
        Trajectories of the quarter car (m, m/s, m, m/s).
    path : pathlib.Path
        The PNG file to write.
    n_highlight : int, optional
        Number of trajectories drawn in cyan.  Default 20.
    """
    n = states.shape[1]
    highlight = np.linspace(0, n - 1, min(n_highlight, n)).astype(int)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8), layout="constrained")
    angle = np.linspace(0.0, 2.0 * np.pi, 200)
    for ax, ((i, j), part, xlabel, ylabel) in zip(axes, PLANES, strict=True):
        segments = np.stack([states[i], states[j]], axis=-1)  # (n, T, 2)
        ax.add_collection(LineCollection(segments, colors="0.6", linewidths=0.4,
                                         alpha=0.3, label="time-domain tube"))
        ax.add_collection(LineCollection(segments[highlight], colors="c", linewidths=0.9,
                                         label="sample trajectories"))
        ax.plot(CENTER[i] + RADIUS * np.cos(angle), CENTER[j] + RADIUS * np.sin(angle),
                "r:", linewidth=1.5, label="initial set")
        ax.autoscale()
        ax.set(xlabel=xlabel, ylabel=ylabel, title=f"{part}, t in [0, {T_FINAL}] s")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize="small")
    fig.suptitle(f"Quarter car: {n} trajectories from the ball |x - c| <= {RADIUS}, "
                 f"c = {CENTER}")
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> Path:
    """Simulate the tube, save ``tube_quarter_car.png`` and return its path.

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments (default ``sys.argv[1:]``).

    Returns
    -------
    pathlib.Path
        The PNG written.
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None,
                        help="directory for the PNG (default: a new temporary directory)")
    parser.add_argument("--n", type=int, default=10000, help="number of trajectories")
    parser.add_argument("--points", type=int, default=251, help="output times in [0, 0.5] s")
    parser.add_argument("--seed", type=int, default=0, help="seed of the initial states")
    args = parser.parse_args(argv)
    out = Path(tempfile.mkdtemp(prefix="koopreach-")) if args.out is None else args.out
    out.mkdir(parents=True, exist_ok=True)

    start = time.perf_counter()
    tube = kr.simulate_tube(kr.quarter_car(), kr.Ball(CENTER, RADIUS),
                            np.linspace(0.0, T_FINAL, args.points), n=args.n, seed=args.seed)
    print(f"simulated {args.n} trajectories in {time.perf_counter() - start:.2f} s")
    path = out / "tube_quarter_car.png"
    plot_tube(tube.states, path)
    print(f"wrote {path}")
    return path


if __name__ == "__main__":
    main()
