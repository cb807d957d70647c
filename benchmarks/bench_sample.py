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
from collections.abc import Callable

import numpy as np

import koopreach as kr

BALL = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)


def fit_and_query(make: Callable[[], kr.Set], X: np.ndarray | None = None
                  ) -> tuple[kr.Set, np.ndarray, float]:
    """The set `make` builds, the query states X (default 2·10⁴ uniform in its bounds),
    and the seconds to build the set and query them."""
    start = time.perf_counter()
    S = make()
    if X is None:
        lo, hi = S.bounds()
        X = lo + np.random.default_rng(0).random((20_000, 4)) * (hi - lo)
    S.contains(X)
    return S, X, time.perf_counter() - start


def sample_row(name: str, S: kr.Set, n_box: int, unit: float, own: float | None = None
               ) -> None:
    """Print ``sample(4000)`` of S beside rejection in its bounds (from n_box states,
    scaled), against the unit and, if given, the set's own build + query (own)."""
    start = time.perf_counter()
    new = S.sample(4000, seed=1)
    t_new = time.perf_counter() - start
    start = time.perf_counter()
    kr.Set.sample(S, n_box, seed=1)
    t_box = (time.perf_counter() - start) * 4000 / n_box
    extra = "" if own is None else f", {t_new / own:.2f}x its own build + query"
    print(f"{name}: sample(4000) {t_new:.2f} s = {t_new / unit:.2f}x the unit{extra} "
          f"({100 * S.contains(new).mean():.2f} % inside); rejection in bounds() "
          f"{t_box:.1f} s (from {n_box} states) = {t_box / unit:.0f}x")


def main() -> None:
    R, _, unit = fit_and_query(lambda: kr.KoopmanReach(kr.quarter_car()).backward(
        BALL, 0.5, params={"Mus": 20.0}))
    print(f"backward set at Mus = 20 kg: fit + query of 2e4 states {unit:.2f} s (the unit)")
    sample_row("flow-map rejection", R, 100, unit)

    reach = kr.KoopmanReach(kr.quarter_car())
    _, X, unit = fit_and_query(lambda: reach.forward(BALL, 0.5))
    U, _, own = fit_and_query(lambda: reach.forward(
        BALL, 0.5, params={"Ks1": kr.Interval(4000.0, 7000.0)}, progress=False), X)
    C = reach.forward(BALL, 0.5, guarantee=(1e-3, 1e-6))
    print(f"forward set at 0.5 s: fit + query of 2e4 states {unit:.2f} s (the unit); the "
          f"union over Ks1, build + the same query {own:.2f} s")
    sample_row("union over Ks1", U, 1000, unit, own)
    sample_row("calibrated set", C, 4000, unit)


if __name__ == "__main__":
    main()
