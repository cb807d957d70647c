"""Membership of shell states in the paper's forward set against simulating them.

The paper scenario (quarter car, Table 2; ball S of centre (0.5, 0.5, 0, 0)
and radius 0.3; forward set at t = 0.5 s).  N initial states are drawn in a
±5 % radial shell around the ball's boundary and flowed to t by DOP853 at
rtol 1e-10 (atol 1e-12): those images are the query states, and the truth is
"its pre-image lies in the ball".  Each method answers "is this state in the
forward set?" for all N query states:

* Koopman, **fit + query**: a fresh `KoopmanReach(sys).forward(S, t)` (the
  fit) and ``contains`` on the N states (the query: the set's first one,
  which from 60 480 states on includes fitting its `PullbackGuess`; a second
  query, with the guess kept, is printed beside it);
* **DOP853** (the headline baseline): ONE `scipy.integrate.solve_ivp` call
  on the flattened batch of all N states, backward over t, at the loosest
  rtol of 1e-3, 1e-4, …, 1e-10 (atol = 1e-3·rtol, scipy's default ratio)
  whose agreement with the truth reaches Koopman's;
* **RK4** (second baseline): fixed-step classical Runge–Kutta on the batch,
  the number of steps doubled from 5 until it reaches Koopman's agreement.

The rtol and step searches run once per candidate (each size starts from
the previous size's match and checks that the next looser candidate fails);
the matched ones, the fit and the query are timed as the best of
``--repeat`` runs, in wall and in CPU time, and the ratios
``baseline time / Koopman time`` come from this one process.  The last block
times ``contains`` on ``--big`` states drawn uniformly in the set's
``bounds()`` (time, and peak memory by `tracemalloc` in a separate run; the
agreement on the first 20 000 of them against the same DOP853 truth) and, on
the same states, ``method="modes"``.

Run: ``python benchmarks/bench_membership.py [--sizes 20000 200000] [--big 1000000]``.
"""

from __future__ import annotations

import argparse
import os
import pickle
import time
import tracemalloc
from collections.abc import Callable
from typing import Any

import numpy as np

import koopreach as kr
from koopreach.koopman.conjugacy import Conjugacy
from koopreach.koopman.flow import flow, rk4
from koopreach.systems.dynamics import vector_field

CENTER = np.array([0.5, 0.5, 0.0, 0.0])
RADIUS = 0.3
RTOLS = [10.0 ** -k for k in range(3, 11)]


def best_of(repeat: int, run: Callable[[], Any]) -> tuple[float, float, Any]:
    """Smallest wall and CPU times (s) of `repeat` calls of `run`, and its last result.

    CPU time (`time.process_time`, all threads of this process) is the fairer
    figure on a shared machine: it does not count the time other processes
    hold the cores.
    """
    wall, cpu, out = np.inf, np.inf, None
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        out = run()
        wall = min(wall, time.perf_counter() - w)
        cpu = min(cpu, time.process_time() - c)
    return wall, cpu, out


def first_query(repeat: int, R: kr.ReachableSet, Y: np.ndarray) -> tuple[float, float, Any]:
    """`best_of` ``R.contains(Y)``, each run on a fresh copy of R, the last one kept as R.

    A reachable set fits and keeps a `PullbackGuess` at its first large
    query; the copies (unpickled, so without it) time that first query with
    the guess's fit, as a design loop that queries each new set once pays it.
    """
    wall, cpu, out = np.inf, np.inf, None
    for _ in range(repeat):
        fresh = pickle.loads(pickle.dumps(R))
        w, c = time.perf_counter(), time.process_time()
        out = fresh.contains(Y)
        wall = min(wall, time.perf_counter() - w)
        cpu = min(cpu, time.process_time() - c)
    R.__dict__.update(fresh.__dict__)
    return wall, cpu, out


def in_ball(X: np.ndarray) -> np.ndarray:
    """Membership (N,) of states X (N, 4) in the initial ball (False where not finite)."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.linalg.norm(X - CENTER, axis=1) <= RADIUS


def shell(n: int, rng: np.random.Generator, width: float = 0.05) -> np.ndarray:
    """n states uniformly in direction, radius uniform in ±width of the ball's."""
    d = rng.normal(size=(n, 4))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return CENTER + d * RADIUS * rng.uniform(1 - width, 1 + width, (n, 1))


def peak_mb(run: Callable[[], Any]) -> float:
    """Peak memory (MB) that numpy and Python allocate during `run`."""
    tracemalloc.start()
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    run()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return (peak - base) / 1e6


def pull_dop853(field: Callable, Y: np.ndarray, t: float, rtol: float) -> np.ndarray:
    """States (N, 4) at time 0 of Y (N, 4) at t: one batched DOP853 solve, atol 1e-3·rtol."""
    with np.errstate(over="ignore", invalid="ignore"):  # loose tolerances may blow up
        return flow(field, Y.T, [0.0, -t], rtol=rtol, atol=1e-3 * rtol)[:, :, -1].T


def pull_rk4(field: Callable, Y: np.ndarray, t: float, steps: int) -> np.ndarray:
    """States (N, 4) at time 0 of Y (N, 4) at t by `steps` fixed RK4 steps."""
    with np.errstate(over="ignore", invalid="ignore"):  # too few steps are unstable
        return rk4(field, Y.T, -t, steps).T


def membership(sys: Any, S: kr.Set, t: float, n: int, repeat: int,
               rng: np.random.Generator, start: tuple[int, int]) -> tuple[int, int]:
    """Print the fit + query and query-alone ratios for n shell states.

    `start` = (index into RTOLS, RK4 steps) where the searches begin; the
    searches step back (looser) first until a candidate fails, so the match
    is the loosest.  Returns the matched (index, steps) to seed the next size.
    """
    field = vector_field(sys)
    X0 = shell(n, rng)
    truth = in_ball(X0)
    Y = flow(field, X0.T, [0.0, t])[:, :, -1].T

    def fit() -> kr.Set:
        return kr.KoopmanReach(sys).forward(S, t)

    fit_w, fit_c, R = best_of(repeat, fit)
    q_w, q_c, inside = first_query(repeat, R, Y)
    target = float(np.mean(inside == truth))
    print(f"\n{n} shell states: Koopman agreement {100 * target:.4f} %  "
          f"(fit {fit_w:.3f} s wall / {fit_c:.3f} s CPU, query {q_w:.3f} / {q_c:.3f})")
    if R.__dict__.get("_guess") is not None:
        again_w, again_c, _ = best_of(repeat, lambda: R.contains(Y))
        print(f"  the set's PullbackGuess (error {R._guess.error:.2g}) was fitted in that query;"
              f" a second query with it kept: {again_w:.3f} s wall / {again_c:.3f} s CPU")

    def dop(i: int) -> bool:
        w, c, Xb = best_of(1, lambda: pull_dop853(field, Y, t, RTOLS[i]))
        agree = float(np.mean(in_ball(Xb) == truth))
        print(f"  DOP853 rtol {RTOLS[i]:.0e}: {w:7.3f} s wall / {c:7.3f} s CPU  "
              f"agreement {100 * agree:.4f} %")
        return agree >= target

    def rk(steps: int) -> bool:
        w, c, Xb = best_of(1, lambda: pull_rk4(field, Y, t, steps))
        agree = float(np.mean(in_ball(Xb) == truth))
        print(f"  RK4 {steps:5d} steps: {w:7.3f} s wall / {c:7.3f} s CPU  "
              f"agreement {100 * agree:.4f} %")
        return agree >= target

    i = loosest(dop, start[0], 0, len(RTOLS) - 1, lambda k: k + 1, lambda k: k - 1)
    steps = loosest(rk, start[1], 5, 20480, lambda k: 2 * k, lambda k: k // 2)
    dop_w, dop_c, _ = best_of(repeat, lambda: pull_dop853(field, Y, t, RTOLS[i]))
    rk_w, rk_c, _ = best_of(repeat, lambda: pull_rk4(field, Y, t, steps))
    for name, w, c in ((f"DOP853 rtol {RTOLS[i]:.0e}", dop_w, dop_c),
                       (f"RK4 {steps} steps", rk_w, rk_c)):
        print(f"  ratio {name:17s} / Koopman fit + query: {w / (fit_w + q_w):6.2f}x wall, "
              f"{c / (fit_c + q_c):6.2f}x CPU;  / query alone: {w / q_w:6.2f}x wall, "
              f"{c / q_c:6.2f}x CPU  ({w:.3f} s wall, {c:.3f} s CPU)")
    return i, steps


def loosest(matches: Callable[[int], bool], k: int, lo: int, hi: int,
            tighter: Callable[[int], int], looser: Callable[[int], int]) -> int:
    """The loosest candidate that `matches`, searched from k (candidates lo..hi)."""
    if matches(k):
        while k != lo and matches(looser(k)):
            k = looser(k)
        return k
    while k != hi:
        k = tighter(k)
        if matches(k):
            return k
    return k


def big_contains(sys: Any, S: kr.Set, t: float, n: int, rng: np.random.Generator) -> None:
    """Time and peak memory of ``contains`` on n states uniform in the set's bounds.

    Besides ``R.contains`` as the estimator wires it, two koopman-layer
    routes the estimator can call (on the same fit, reached through its
    private ``_fit``): the conjugacy's `trace` with the first segment's
    start-state Φ-box (`Segment.with_start_states`, start states drawn as the
    fit draws its data: 70 % in a ±12 % shell, 30 % inside) — in only where
    ``ok`` and ``g <= 0`` — and the modes' trusted `evaluate`.
    """
    field = vector_field(sys)
    for method in ("flow", "modes"):
        R = kr.KoopmanReach(sys, method=method).forward(S, t)
        lo, hi = R.bounds()
        X = rng.uniform(lo, hi, (n, 4))
        truth = in_ball(pull_dop853(field, X[:20000], t, 1e-10))
        for name, run in routes(R, S, X, t, rng).items():
            seconds, cpu, inside = best_of(1, run)
            agree = float(np.mean(inside[:20000] == truth))
            mem = peak_mb(run)
            print(f"\ncontains on {n} states uniform in bounds(), {name}: {seconds:.2f} s "
                  f"wall, {cpu:.2f} s CPU, "
                  f"peak {mem:.0f} MB, agreement {100 * agree:.3f} % (first 20000: "
                  f"{100 * truth.mean():.2f} % truly inside, "
                  f"{100 * inside[:20000].mean():.2f} % answered inside)")


def routes(R: Any, S: kr.Ball, X: np.ndarray, t: float, rng: np.random.Generator
           ) -> dict[str, Callable[[], np.ndarray]]:
    """Membership routes of `big_contains` for the fitted set R, on states X."""
    out = {f"R.contains, method={R.method!r}": lambda: R.contains(X)}
    if not hasattr(Conjugacy, "trace"):  # koopreach before these routes (BEFORE numbers)
        return out
    if R.method == "flow":
        conj = R._fit.conjugacy
        X0 = np.vstack([shell(700, rng, width=0.12), S.sample(300, seed=rng)])
        tight = Conjugacy(conj.sign, (conj.segments[0].with_start_states(X0),)
                          + conj.segments[1:])

        def traced() -> np.ndarray:
            p = tight.trace(X, t)
            inside = p.ok.copy()
            inside[p.ok] = S.level(p.states[p.ok]) <= 0
            return inside

        out["Conjugacy.trace + start box (estimator to wire)"] = traced
    else:
        def trusted() -> np.ndarray:
            g, ok = R._fit.modes.evaluate(X, t)
            return (g <= 0) & ok

        out["ModeExpansion.evaluate + trust (estimator to wire)"] = trusted
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[20000, 200000],
                        help="numbers of shell states")
    parser.add_argument("--big", type=int, default=1000000,
                        help="states of the contains timing (0: skip)")
    parser.add_argument("--t", type=float, default=0.5, help="time (s)")
    parser.add_argument("--repeat", type=int, default=3, help="best of this many runs")
    args = parser.parse_args()
    sys = kr.quarter_car()
    S = kr.Ball(CENTER, RADIUS)
    rng = np.random.default_rng(1)
    print(f"paper scenario: quarter car, forward set of {S} at t = {args.t} s; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    start = (0, 5)
    for n in args.sizes:
        start = membership(sys, S, args.t, n, args.repeat, rng, start)
    if args.big:
        big_contains(sys, S, args.t, args.big, rng)
    print(f"\nload average at the end: {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
