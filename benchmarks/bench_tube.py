"""Batched `simulate_tube` against a loop of `control.input_output_response`.

The quarter-car tube of paper Section 6 (ball of radius 0.3 about
(0.5, 0.5, 0, 0), t in [0, 0.5] s).  The batched run covers all ``--n``
initial states; the loop runs on the first ``--loop-n`` of the same states and
is extrapolated linearly to ``--n`` (each trajectory is an independent solve,
so its cost is linear in the number of states).  The loop is timed twice: with
the tube's own solver and tolerances (equal accuracy), and with
python-control's default solver settings (RK45, rtol 1e-3, atol 1e-6).

Run: ``python benchmarks/bench_tube.py [--n 10000] [--loop-n 200]``.

The batched run spends most of its time in SciPy's Runge-Kutta linear
algebra on the stacked (4 n)-vector; on a busy machine multithreaded OpenBLAS
slows it down several-fold, so ``OPENBLAS_NUM_THREADS=1`` gives steadier
(and here faster) timings.
"""

from __future__ import annotations

import argparse
import time

import control as ct
import numpy as np

import koopreach as kr
from koopreach.analysis.tube import ATOL, RTOL


def max_relative_difference(a: np.ndarray, b: np.ndarray) -> float:
    """Largest |a - b| relative to each state's peak |b| along its trajectory.

    Parameters
    ----------
    a, b : ndarray, shape (nstates, N, T)
        Two sets of trajectories; `b` is the reference.

    Returns
    -------
    float
    """
    scale = np.abs(b).max(axis=2, keepdims=True)
    return float((np.abs(a - b) / scale).max())


def time_loop(sys: ct.NonlinearIOSystem, X0: np.ndarray, timepts: np.ndarray,
              **solver: object) -> tuple[float, np.ndarray]:
    """Time one `control.input_output_response` call per initial state.

    Parameters
    ----------
    sys : control.NonlinearIOSystem
        The system, simulated with zero input.
    X0 : ndarray, shape (nstates, N)
        Initial states, one per column.
    timepts : ndarray, shape (T,)
        Output times (s).
    **solver
        Solver keywords passed to `control.input_output_response`.

    Returns
    -------
    seconds : float
        Wall-clock time of the loop.
    states : ndarray, shape (nstates, N, T)
    """
    states = np.empty((X0.shape[0], X0.shape[1], timepts.size))
    start = time.perf_counter()
    for j in range(X0.shape[1]):
        resp = ct.input_output_response(sys, timepts, 0.0, X0=X0[:, j], **solver)
        states[:, j] = resp.states
    return time.perf_counter() - start, states


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark and print timings, speed-up and accuracy.

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments (default ``sys.argv[1:]``).
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=10000, help="states in the batched tube")
    parser.add_argument("--loop-n", type=int, default=200,
                        help="states simulated one by one (a subset of the tube's)")
    parser.add_argument("--points", type=int, default=51, help="output times in [0, 0.5] s")
    parser.add_argument("--seed", type=int, default=0, help="seed of the initial states")
    parser.add_argument("--repeat", type=int, default=3,
                        help="batched runs; the best is compared with the loop")
    args = parser.parse_args(argv)
    if not 0 < args.loop_n <= args.n:
        parser.error("--loop-n must be in [1, --n]")
    if args.repeat < 1:
        parser.error("--repeat must be positive")

    car = kr.quarter_car()
    ball = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)
    timepts = np.linspace(0.0, 0.5, args.points)

    runs = []
    for _ in range(args.repeat):
        start = time.perf_counter()
        tube = kr.simulate_tube(car, ball, timepts, n=args.n, seed=args.seed)
        runs.append(time.perf_counter() - start)
    t_batch = min(runs)
    print(f"quarter car, n = {args.n} initial states, {args.points} output times in "
          f"[0, 0.5] s")
    print(f"batched simulate_tube (DOP853, rtol {RTOL:g}, atol {ATOL:g}): best of "
          f"{args.repeat} {t_batch:.3f} s (all: {', '.join(f'{t:.3f}' for t in runs)}) "
          f"= {1e3 * t_batch / args.n:.4f} ms per trajectory")

    batch_subset = tube.states[:, :args.loop_n]
    X0 = batch_subset[:, :, 0]
    loops = {
        "same solver and tolerances": dict(solve_ivp_method="DOP853",
                                           solve_ivp_kwargs={"rtol": RTOL, "atol": ATOL}),
        "python-control defaults": {},
    }
    for label, solver in loops.items():
        t_loop, states = time_loop(car, X0, timepts, **solver)
        per = t_loop / args.loop_n
        t_extrapolated = per * args.n
        print(f"loop of input_output_response ({label}): {args.loop_n} states in "
              f"{t_loop:.3f} s = {1e3 * per:.3f} ms per trajectory; extrapolated to "
              f"n = {args.n}: {t_extrapolated:.1f} s; speed-up {t_extrapolated / t_batch:.0f}x")
        print(f"    max relative difference on the {args.loop_n} common states: "
              f"{max_relative_difference(batch_subset, states):.2e}")


if __name__ == "__main__":
    main()
