"""Cost of ``sample(4000)`` against one fit plus query, in one run.

Case of issue 10: ``sample(4000)`` of the quarter car's backward set at
0.5 s from the paper's ball with ``Mus = 20`` kg.  Rows: one fit + a
membership query of 2·10⁴ states (the unit), the Jacobian-weighted rejection
from flow-map images (`ReachableSet.sample`), and the generic rejection in
`bounds()` it replaced (`Set.sample`), timed on fewer states and scaled.

Then two more sets, each beside the rejection in `bounds()` it used before:
the forward union over ``Ks1 ∈ [4000, 7000]`` N/m at 0.5 s
(`ParametricUnion`, by rejection from balls around states spread over it,
`koopreach.sets.sampling.covered_rejection`; a second unit is the union's own
build plus a query of the same 2·10⁴ states) and the calibrated forward set
at 0.5 s (``guarantee=(1e-3, 1e-6)``, through the images of its base set's
shifted set, `ReachableSet.sample_shifted`; before, its `sample` raised
TypeError, shadowed by an attribute).

    python benchmarks/bench_sample.py
"""

from __future__ import annotations

import time

import numpy as np

import koopreach as kr

BALL = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)


def main() -> None:
    start = time.perf_counter()
    R = kr.KoopmanReach(kr.quarter_car()).backward(BALL, 0.5, params={"Mus": 20.0})
    lo, hi = R.bounds()
    X = lo + np.random.default_rng(0).random((20_000, 4)) * (hi - lo)
    R.contains(X)
    unit = time.perf_counter() - start
    start = time.perf_counter()
    new = R.sample(4000, seed=1)
    t_new = time.perf_counter() - start
    n_old = 100
    start = time.perf_counter()
    kr.Set.sample(R, n_old, seed=1)
    t_old = (time.perf_counter() - start) * 4000 / n_old
    inside = R.contains(new).mean()
    print(f"fit + query of 2e4 states: {unit:.2f} s (the unit)")
    print(f"sample(4000), flow-map rejection: {t_new:.2f} s = {t_new / unit:.2f}x the unit "
          f"({100 * inside:.2f} % inside)")
    print(f"sample(4000), rejection in bounds(): {t_old:.1f} s (from {n_old} states) = "
          f"{t_old / unit:.0f}x the unit")

    reach = kr.KoopmanReach(kr.quarter_car())
    start = time.perf_counter()
    R = reach.forward(BALL, 0.5)
    lo, hi = R.bounds()
    X = lo + np.random.default_rng(0).random((20_000, 4)) * (hi - lo)
    R.contains(X)
    unit = time.perf_counter() - start
    start = time.perf_counter()
    U = reach.forward(BALL, 0.5, params={"Ks1": kr.Interval(4000.0, 7000.0)}, progress=False)
    U.contains(X)
    own = time.perf_counter() - start
    C = reach.forward(BALL, 0.5, guarantee=(1e-3, 1e-6))
    print(f"forward set at 0.5 s: fit + query of 2e4 states {unit:.2f} s (the unit); the "
          f"union over Ks1, build + the same query {own:.2f} s")
    for name, S, n_box in (("union over Ks1", U, 1000), ("calibrated set", C, 4000)):
        start = time.perf_counter()
        new = S.sample(4000, seed=1)
        t_new = time.perf_counter() - start
        start = time.perf_counter()
        kr.Set.sample(S, n_box, seed=1)
        t_box = (time.perf_counter() - start) * 4000 / n_box
        extra = f", {t_new / own:.2f}x its own build + query" if S is U else ""
        print(f"{name}: sample(4000) {t_new:.2f} s = {t_new / unit:.1f}x the unit{extra} "
              f"({100 * S.contains(new).mean():.2f} % inside); rejection in bounds() "
              f"{t_box:.1f} s (from {n_box} states) = {t_box / unit:.0f}x")


if __name__ == "__main__":
    main()
