"""Envelopes over uncertain bumps: Koopman (`reach_envelope`) against Monte Carlo.

Case: the quarter car over bumps of height 0–8 cm, length 0.5–1 m, at
30–60 km/h (`BumpRoad` defaults), outputs suspension travel, tyre load and
body acceleration at 81 times in [0, 0.8] s.

Truth: DOP853 (rtol 1e-10) of the events on a 9 × 321 grid of the event
coordinates (h, T = L/v), edges included.  Errors are the largest
``|envelope − truth|`` over time and both sides, relative to each output's
largest magnitude; "inside" is how far an envelope lies inside the truth.

Rows, all in this process:

* Koopman: `reach_envelope` (fit, forward check, search), one run.
* Monte Carlo: events uniform in (h, L, v); the headline baseline is ONE
  batched adaptive DOP853 `solve_ivp` over the flattened batch
  (`koopreach.koopman.flow.flow`), at rtol 1e-6 (the loosest whose
  integration error, ~1e-6 of the scale, is far below the sampling error);
  fixed-step RK4 (1 ms, stable for the −600 1/s pole) is the second row, on
  at most 10⁴ events.
* Grid: DOP853 on a 5 × 161 grid of (h, T) — a baseline that knows the
  events reduce to (h, T).

Run: ``python benchmarks/bench_envelope.py [--n 100000] [--half-car]``.

``--half-car``: `koopreach.half_car` with a front and a rear generator (the
rear reset when the rear wheel meets the bump, τ = wheelbase / v), the same
bumps, 31 times in [0, 0.6] s; truth on a 4 × 11 × 121 grid of (h, L, v);
no RK4 row (its loop has no reset).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: see bench_tube.py

import argparse  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import koopreach as kr  # noqa: E402
from koopreach.koopman.flow import rk4  # noqa: E402
from koopreach.systems.dynamics import vector_field  # noqa: E402

KMH = 1 / 3.6


def grid(events: kr.BumpEvents, *counts: int) -> np.ndarray:
    """Events on a grid of the box (one count per coordinate), edges included."""
    axes = [np.linspace(lo, hi, k) for (lo, hi), k in zip(events.box, counts, strict=True)]
    return np.array(np.meshgrid(*axes, indexing="ij")).reshape(len(axes), -1).T


def rk4_envelope(sys, events: kr.BumpEvents, ts: np.ndarray, n: int, dt: float,
                 seed: int) -> kr.Envelope:
    """Monte Carlo envelope with fixed-step RK4 (step <= dt s) between the output times."""
    outs = kr.road_outputs(sys)
    field = vector_field(sys)
    Q = events.sample(n, seed=seed)
    X = events.states(Q).T
    lower = np.empty((ts.size, len(outs)))
    upper = np.empty_like(lower)
    for k, t in enumerate(ts):
        if k:
            steps = int(np.ceil((t - ts[k - 1]) / dt))
            X = rk4(field, X, t - ts[k - 1], steps)
        Y = np.stack([o(X.T) for o in outs], axis=1)
        lower[k], upper[k] = Y.min(axis=0), Y.max(axis=0)
    return kr.Envelope(ts, tuple(o.name for o in outs), tuple(o.unit for o in outs), lower, upper,
                       n_events=n)


def row(label: str, seconds: float, env: kr.Envelope, truth: kr.Envelope,
        koopman_seconds: float) -> float:
    """Print one row; return the envelope's error relative to the truth (worst output)."""
    c = env.compare(truth)
    print(f"{label:<34s} {seconds:8.2f} s  {seconds / koopman_seconds:7.1f}x   error "
          f"{100 * c['error'].max():8.4f} %   inside {100 * c['inside'].max():8.4f} %")
    return float(c["error"].max())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=100_000, help="largest Monte Carlo sample")
    parser.add_argument("--half-car", action="store_true",
                        help="the half car (front and rear wheel, rear reset at wheelbase/v)")
    args = parser.parse_args()
    road = kr.BumpRoad()
    h, length, v = kr.Interval(0.0, 0.08), kr.Interval(0.5, 1.0), kr.Interval(30 * KMH, 60 * KMH)
    if args.half_car:
        car = kr.half_car()
        sys = kr.road_car(road, car)
        events = kr.BumpEvents(road, h, length, v, car_states=8,
                               wheelbase=car.params["a"] + car.params["b"])
        ts = np.linspace(0.0, 0.6, 31)
        truth_grid, coarse = (4, 11, 121), (3, 9, 49)
    else:
        sys = kr.road_car(road)
        events = kr.BumpEvents(road, h, length, v)
        ts = np.linspace(0.0, 0.8, 81)
        truth_grid, coarse = (9, 321), (5, 161)

    start = time.perf_counter()
    truth = kr.monte_carlo_envelope(sys, events, ts, coords=grid(events, *truth_grid),
                                    rtol=1e-10, atol=1e-14)
    print(f"truth: {truth.n_events} grid events, DOP853 rtol 1e-10, "
          f"{time.perf_counter() - start:.1f} s")

    start = time.perf_counter()
    env = kr.reach_envelope(sys, events, ts)
    tk = time.perf_counter() - start
    print(f"\n{'':<34s} {'time':>10s}  {'vs Koopman':>8s}")
    err_k = row(f"Koopman reach_envelope ({env.n_events}/t)", tk, env, truth, tk)
    print(f"  (forward check: {env.check_error:.1e} of the output scale)")

    sizes = [n for n in (1000, 10_000, 100_000) if n < args.n] + [args.n]
    errors, seconds = [], []
    for n in sizes:
        start = time.perf_counter()
        mc = kr.monte_carlo_envelope(sys, events, ts, n=n, seed=1, rtol=1e-6, atol=1e-10,
                                     batch=n)
        seconds.append(time.perf_counter() - start)
        errors.append(row(f"Monte Carlo DOP853 n={n}", seconds[-1], mc, truth, tk))
    n_rk4 = min(args.n, 10_000)  # keeps the run under ~2 min; cost is linear in n
    if not args.half_car:  # (rk4_envelope has no rear reset)
        start = time.perf_counter()
        mc = rk4_envelope(sys, events, ts, n_rk4, dt=1e-3, seed=1)
        row(f"Monte Carlo RK4 dt=1 ms n={n_rk4}", time.perf_counter() - start, mc, truth, tk)

    start = time.perf_counter()
    g = kr.monte_carlo_envelope(sys, events, ts, coords=grid(events, *coarse), rtol=1e-6,
                                atol=1e-10)
    row(f"grid in {events.coordinates} DOP853 n={g.n_events}", time.perf_counter() - start, g,
        truth, tk)

    # Monte Carlo of matching accuracy, extrapolated: error ~ a n^(-b) fitted to
    # the DOP853 rows, time linear in n from the largest run.
    b, log_a = np.polyfit(np.log(sizes), np.log(errors), 1)
    print(f"\nMonte Carlo error ~ n^{b:.2f} (fit to n = {sizes})")
    for target, label in ((0.01, "1 % (the issue's target)"), (err_k, "the Koopman error")):
        n_needed = math.exp((math.log(target) - log_a) / b)
        t_needed = seconds[-1] * n_needed / sizes[-1]
        print(f"  to reach {label}: n ≈ {n_needed:.1e} events, ≈ {t_needed:.1e} s "
              f"= {t_needed / tk:.1e} × Koopman")


if __name__ == "__main__":
    main()
