"""Queries of states far from a set: Newton's method with and without its far-row exit.

`Eigenfunctions.inverse` drops a row whose Newton iterate lies beyond
`NEWTON_EXTENT` (4) in the basis box's scaled coordinates: no answer lies
there (the fitted region ends at 1.25), and such rows crawled outward for all
30 steps.  For five held-out sets, 3000 states uniform in the set's bounds
widened by 50 % on each side and 1000 of its boundary states are pulled back
with the exit and without it (``NEWTON_EXTENT = inf``), in this one process:
time of `contains`, rows whose pre-image is ``ok`` (lost or gained) and the
largest difference of the ``ok`` pre-images.

Run: ``python benchmarks/bench_far.py``.
"""

from __future__ import annotations

import pickle
import time
import warnings

import control as ct
import numpy as np

import koopreach as kr
from koopreach.koopman import eigenfunctions


def _duffing(t, x, u, p):
    return np.array([x[1], -p["k"] * x[0] - x[0] ** 3 - 0.3 * x[1]])


def _pendulum(t, x, u, p):
    return np.array([x[1], -np.sin(x[0]) - 0.4 * x[1]])


def _lorenz(t, x, u, p):
    return np.array([10 * (x[1] - x[0]), x[0] * (0.5 - x[2]) - x[1],
                     x[0] * x[1] - 8 / 3 * x[2]])


CASES = [
    ("Duffing k=0.5, forward 3 s", ct.nlsys(_duffing, states=2, inputs=0, params={"k": 0.5}),
     "forward", kr.Ball([1.0, 0.0], 0.3), 3.0),
    ("Duffing k=1, backward 1 s of a box",
     ct.nlsys(_duffing, states=2, inputs=0, params={"k": 1.0}), "backward",
     kr.Box([-1, -1], [1, 1]), 1.0),
    ("pendulum, forward 1 s", ct.nlsys(_pendulum, states=2, inputs=0), "forward",
     kr.Ball([2.5, 0.0], 0.4), 1.0),
    ("Lorenz rho=0.5, forward 0.5 s", ct.nlsys(_lorenz, states=3, inputs=0), "forward",
     kr.Ball([1.0, 1.0, 1.0], 0.5), 0.5),
    ("quarter car Mus=20 kg, backward 0.5 s", kr.quarter_car({"Mus": 20}), "backward",
     kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3), 0.5),
]


def main() -> None:
    warnings.simplefilter("ignore", kr.AccuracyWarning)
    print(f"{'case':40s} {'contains s (no exit -> exit)':>30s} {'ok rows':>13s} "
          f"{'lost':>5s} {'max |dX0| on ok':>16s}")
    for name, sys, direction, S, t in CASES:
        R = getattr(kr.KoopmanReach(sys), direction)(S, t)
        lo, hi = R.bounds()
        c, h = (lo + hi) / 2, (hi - lo) / 2
        rng = np.random.default_rng(3)
        X = np.vstack([c + 1.5 * h * (2 * rng.random((3000, lo.size)) - 1),
                       R.sample_boundary(1000)])
        out = []
        for limit in (np.inf, eigenfunctions.NEWTON_EXTENT):
            eigenfunctions.NEWTON_EXTENT = limit
            copy = pickle.loads(pickle.dumps(R))  # no state kept between the routes
            t0 = time.perf_counter()
            copy.contains(X)
            elapsed = time.perf_counter() - t0
            out.append((elapsed, *copy.pullback(X)))
        (t0_, Y0, ok0), (t1_, Y1, ok1) = out
        both = ok0 & ok1
        diff = float(np.max(np.abs(Y0[both] - Y1[both]), initial=0.0))
        print(f"{name:40s} {t0_:13.3f} -> {t1_:.3f} ({t0_ / t1_:.1f}x) "
              f"{ok0.sum():6d}->{ok1.sum():<6d} {np.sum(ok0 & ~ok1):5d} {diff:16.1e}")


if __name__ == "__main__":
    main()
