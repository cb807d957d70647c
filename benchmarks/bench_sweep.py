"""Parameter sweeps serially, on a process pool and on a Dask local cluster.

The sweep is paper Table 3's sensitivity study (`koopreach.analysis.sensitivity`):
the quarter car's forward (or backward) reachable set at t = 0.5 s from the
ball of radius 0.3 about (0.5, 0.5, 0, 0), at the base parameter values and
at both ends of the five ranges — 11 Koopman fits, one work unit each —
projected on (x1, x2).  It is run serially, on
``ProcessPoolExecutor(--workers)`` and on a
``distributed.LocalCluster(n_workers=--workers, processes=True)`` client's
executor; the tables must agree (they are printed once) and the times and
speed-ups are printed.  ``--truth`` adds the same study with the accurate
time-domain flow (``method="simulation"``) and the largest difference.

Each process is limited to one BLAS thread (set before NumPy loads) so that
parallel fits do not oversubscribe the cores; Dask workers do this
themselves.

Run: ``python benchmarks/bench_sweep.py [--direction backward] [--workers 2] [--truth]``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import importlib  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402

import koopreach as kr  # noqa: E402

#: Paper Table 3: lower and upper limits (N/m, N·s/m, kg, kg, N/m).
RANGES = {"Ks1": (4000.0, 7000.0), "C": (200.0, 400.0), "Mus": (20.0, 80.0),
          "Ms": (300.0, 500.0), "Kt": (70000.0, 200000.0)}
S0 = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)
T = 0.5  # s


def timed(run: Callable[[], kr.SensitivityTable]) -> tuple[float, kr.SensitivityTable]:
    """Wall-clock time of one sweep.

    Parameters
    ----------
    run : callable
        The sweep, without arguments.

    Returns
    -------
    seconds : float
    table : SensitivityTable
    """
    start = time.perf_counter()
    table = run()
    return time.perf_counter() - start, table


def largest_difference(a: kr.SensitivityTable, b: kr.SensitivityTable) -> float:
    """Largest absolute difference of the Hausdorff distances of two tables.

    Parameters
    ----------
    a, b : SensitivityTable
        Tables of the same parameters.

    Returns
    -------
    float
        In the plane's units.
    """
    return max(abs(r[k] - s[k]) for r, s in zip(a, b, strict=True)
               for k in ("hausdorff_lower", "hausdorff_upper"))


def main(argv: list[str] | None = None) -> None:
    """Run the sweeps and print the table, the timings and the speed-ups.

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments (default: ``sys.argv[1:]``).
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--direction", choices=("forward", "backward"), default="forward")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--samples", type=int, default=20000,
                        help="interior and boundary samples of the ball, each")
    parser.add_argument("--truth", action="store_true",
                        help="also run the time-domain ground truth")
    args = parser.parse_args(argv)
    car = kr.quarter_car()

    def sweep(executor: object = None, method: str = "koopman") -> kr.SensitivityTable:
        return kr.sensitivity(car, S0, T, RANGES, args.direction, method=method,
                              n_samples=args.samples, executor=executor, progress=False)

    times = {}
    times["serial"], table = timed(sweep)
    with ProcessPoolExecutor(args.workers) as pool:
        list(pool.map(abs, range(args.workers)))  # workers up before the clock starts
        times[f"process pool ({args.workers})"], pooled = timed(lambda: sweep(pool))
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        client.run(importlib.import_module, "koopreach")  # workers up and importing done
        times[f"dask local cluster ({args.workers})"], dasked = timed(
            lambda: sweep(client.get_executor()))
    print(f"Table 3 sensitivity, {args.direction} reachable sets at t = {T} s, "
          f"projection on (x1, x2), Hausdorff distances in the plane's units:")
    print(table)
    print(f"largest difference to serial: process pool {largest_difference(pooled, table):.1e},"
          f" dask {largest_difference(dasked, table):.1e}")
    if args.truth:
        seconds, truth = timed(lambda: sweep(method="simulation"))
        print(f"\ntime-domain ground truth (accurate flow of the same samples, {seconds:.1f} s "
              "serial):")
        print(truth)
        print(f"largest difference Koopman - truth: {largest_difference(table, truth):.1e}")
    print(f"\n{'executor':<26} {'time (s)':>9} {'speed-up':>9}")
    for name, seconds in times.items():
        print(f"{name:<26} {seconds:9.2f} {times['serial'] / seconds:9.2f}")


if __name__ == "__main__":
    main()
