"""Cost of a union over a parameter interval against one fit plus query, in one run.

Case of issues 10 and 11: the quarter car's forward set at 0.5 s from the
paper's ball, united over ``Ks1 ∈ [4000, 7000]`` N/m (`KoopmanReach.forward`
with a `koopreach.Interval`).  Rows: one fit + a membership query of 2·10⁴
states (the unit), the adaptive union (members and time), and the same
union's membership query.  Agreement with a dense grid of 241 values of Ks1
flowed accurately is measured on 2000 states near the union's boundary
(``--agreement``, slower).  Also printed: the best of five more queries of the
same states, and ``sample_boundary(600)``.

    python benchmarks/bench_union.py [--agreement]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import koopreach as kr
from koopreach.koopman.flow import flow
from koopreach.systems.dynamics import vector_field

BALL = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agreement", action="store_true",
                        help="also measure agreement with a dense-grid union (slower)")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    start = time.perf_counter()
    R = kr.KoopmanReach(kr.quarter_car()).forward(BALL, 0.5)
    lo, hi = R.bounds()
    X = lo + rng.random((20_000, 4)) * (hi - lo)
    R.contains(X)
    unit = time.perf_counter() - start
    start = time.perf_counter()
    U = kr.KoopmanReach(kr.quarter_car()).forward(BALL, 0.5,
                                                  params={"Ks1": kr.Interval(4000, 7000)})
    t_union = time.perf_counter() - start
    start = time.perf_counter()
    U.contains(X)
    t_query = time.perf_counter() - start
    repeats = []
    for _ in range(5):
        start = time.perf_counter()
        U.contains(X)
        repeats.append(time.perf_counter() - start)
    start = time.perf_counter()
    U.sample_boundary(600, seed=1)
    t_boundary = time.perf_counter() - start
    print(f"fit + query of 2e4 states: {unit:.2f} s (the unit)")
    print(f"union over Ks1 in [4000, 7000]: {U.diagnostics['n_members']} members, "
          f"{t_union:.2f} s = {t_union / unit:.1f}x the unit; its query of the same states "
          f"{t_query:.2f} s (best of 5 more: {min(repeats):.3f} s); together "
          f"{(t_union + t_query) / unit:.1f}x; sample_boundary(600) {t_boundary:.2f} s")
    if args.agreement:
        B = U.sample_boundary(2000, seed=1)
        normal = U.gradient(B)
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        scale = 0.5 * (U.bounds()[1] - U.bounds()[0])
        Xs = B + normal * scale * 0.02 * rng.uniform(-1, 1, (len(B), 1))
        # A grid of values is itself an inner approximation of the union: 61
        # values called 11 of these states unreachable that 241 values reach.
        truth = np.zeros(len(Xs), bool)
        for ks1 in np.linspace(4000, 7000, 241):
            F = vector_field(kr.quarter_car({"Ks1": ks1}))
            X0 = flow(F, Xs.T, np.array([0.0, -0.5]))[:, :, -1].T
            truth |= BALL.contains(X0)
        rows = (("interpolated union", U), ("its members alone (kr.UnionSet)",
                                            kr.UnionSet(U.members)))
        for name, V in rows:
            pred = V.contains(Xs)
            print(f"{name}: agreement with a 241-value dense union on 2000 near-boundary "
                  f"states {100 * np.mean(pred == truth):.2f} % (false negatives "
                  f"{int(np.sum(truth & ~pred))}, false positives {int(np.sum(~truth & pred))})")


if __name__ == "__main__":
    main()
