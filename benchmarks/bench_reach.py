"""Koopman set queries against fixed-step RK4 at matched accuracy.

The paper scenario (quarter car, Table 2; ball centre (0.5, 0.5, 0, 0),
radius 0.3; t = 0.5 s): N points in a ±5 % shell around the ball are flowed
to t by DOP853 (rtol 1e-10), the truth being "pre-image in the ball".  For
each Koopman route the script prints the fit time, the query time
(``contains`` on the N mapped points) and the agreement with the truth; then
it raises the number of RK4 steps (mapping the same points back to time 0,
batched) until RK4 agrees with the truth at least as well as the default
route, and prints the ratio of RK4's time to the default route's query time.

Run: ``python benchmarks/bench_reach.py [--n 60000] [--direction forward]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import koopreach as kr
from koopreach.koopman.flow import flow, rk4
from koopreach.systems.dynamics import vector_field


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=60000, help="shell points")
    parser.add_argument("--t", type=float, default=0.5, help="time (s)")
    parser.add_argument("--direction", choices=["forward", "backward"], default="forward")
    args = parser.parse_args()

    sys = kr.quarter_car()
    S = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)
    field = vector_field(sys)
    sign = 1.0 if args.direction == "forward" else -1.0
    rng = np.random.default_rng(1)
    d = rng.normal(size=(args.n, 4))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    X0 = S.center + d * 0.3 * rng.uniform(0.95, 1.05, (args.n, 1))
    inside = np.linalg.norm(X0 - S.center, axis=1) <= 0.3
    Y = flow(field, X0.T, [0.0, sign * args.t])[:, :, -1].T
    print(f"paper scenario, {args.direction} set at t = {args.t} s, {args.n} shell points")

    results = {}
    for method in ("flow", "modes"):
        reach = kr.KoopmanReach(sys, method=method)
        t0 = time.perf_counter()
        reach.fit(S, args.t, args.direction)
        fit_time = time.perf_counter() - t0
        R = getattr(reach, args.direction)(S, args.t)
        t0 = time.perf_counter()
        agree = float(np.mean(R.contains(Y) == inside))
        query = time.perf_counter() - t0
        results[method] = (fit_time, query, agree)
        print(f"  koopman {method:5s}: fit {fit_time:6.2f} s  query {query:6.3f} s  "
              f"agreement {100 * agree:.3f} %  (degree {reach.degree_}, "
              f"{reach.n_segments_} segment(s))")

    target = results["flow"][2]
    steps = 5
    while True:
        t0 = time.perf_counter()
        with np.errstate(all="ignore"):  # too few steps are unstable: that is the point
            Xb = rk4(field, Y.T, -sign * args.t, steps).T
        rk_time = time.perf_counter() - t0
        agree = float(np.mean((np.linalg.norm(Xb - S.center, axis=1) <= 0.3) == inside))
        print(f"  rk4 {steps:5d} steps: {rk_time:6.3f} s  agreement {100 * agree:.3f} %")
        if agree >= target or steps >= 20000:
            break
        steps *= 2
    fit_time, query, _ = results["flow"]
    print(f"ratio rk4 / koopman query (default route): {rk_time / query:.1f}x")
    print(f"ratio rk4 / koopman fit + query:           {rk_time / (fit_time + query):.1f}x")


if __name__ == "__main__":
    main()
