"""A user's non-broadcasting update function against the broadcasting one.

The paper scenario (quarter car, Table 2; ball centre (0.5, 0.5, 0, 0),
radius 0.3): `koopreach.KoopmanReach` fits and answers forward sets at
0.1, 0.3 and 0.5 s, then ``contains`` on N shell points at 0.5 s.  The same
model is written twice: `koopreach.quarter_car` (broadcasts over a batch of
states) and a scalar-style update function written the way a python-control
user would (``float()`` of each state, a list returned), which cannot take a
batch and is evaluated point by point by `koopreach.systems.dynamics`.  The
script prints the wall times (fit + query) of the broadcasting model, of the
scalar-style model with today's point-by-point loop, and of the same model
with the loop koopreach had before (one column at a time, an array
conversion per state; patched in for that row only), their ratios to the
broadcasting model, and the agreement of the fits' answers (they must be the
same sets).  The runs are interleaved and the best of ``--repeat`` kept, so
a busy machine disturbs all rows alike.

Run: ``python benchmarks/bench_nonbroadcast.py [--n 20000] [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Mapping
from unittest import mock

import control as ct
import numpy as np

import koopreach as kr
from koopreach.systems import dynamics
from koopreach.systems.dynamics import vector_field


def scalar_updfcn(t: float, x: np.ndarray, u: np.ndarray,
                  p: Mapping[str, float]) -> list[float]:
    """Paper eq. (4), one state at a time (``float()`` rejects a batch).

    Parameters
    ----------
    t : float
        Time (s), unused.
    x : ndarray, shape (4,)
        State (m, m/s, m, m/s).
    u : ndarray, shape (1,)
        Road height (m).
    p : dict
        Table 2 parameters.

    Returns
    -------
    list of float
        Time derivatives (m/s, m/s², m/s, m/s²).
    """
    x1, x2, x3, x4 = (float(v) for v in x)
    d = x1 - x3
    f_susp = p["C"] * (x2 - x4) + p["Ks1"] * d + p["Ks2"] * d ** 3
    return [x2, -f_susp / p["Ms"], x4, (f_susp - p["Kt"] * (x3 - float(u[0]))) / p["Mus"]]


def scalar_quarter_car() -> ct.NonlinearIOSystem:
    """The quarter car of `koopreach.quarter_car` with `scalar_updfcn`."""
    car = kr.quarter_car()
    return ct.nlsys(scalar_updfcn, None, inputs=["r"], outputs=list(car.state_labels),
                    states=list(car.state_labels), params=dict(car.params),
                    name="scalar_quarter_car")


def old_loop(self: dynamics._Pointwise, t: float, X: np.ndarray, U: np.ndarray
             ) -> np.ndarray:
    """The point-by-point loop of koopreach before this benchmark (the baseline row)."""
    out = np.empty((self.nout, X.shape[1]))
    for j in range(X.shape[1]):
        out[:, j] = np.asarray(self.fn(t, X[:, j], U[:, j], self.params), float).reshape(-1)
    return out


def run(sys: ct.NonlinearIOSystem, X: np.ndarray) -> tuple[float, np.ndarray]:
    """Fit + query wall time (s) of the forward sets, and the answers at 0.5 s.

    Parameters
    ----------
    sys : control.NonlinearIOSystem
        The system.
    X : ndarray, shape (N, 4)
        Query states.

    Returns
    -------
    seconds : float
    inside : ndarray of bool, shape (N,)
    """
    start = time.perf_counter()
    sets = kr.KoopmanReach(sys).forward(kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3), [0.1, 0.3, 0.5])
    inside = sets[-1].contains(X)
    return time.perf_counter() - start, inside


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark and print both times and their ratio.

    Parameters
    ----------
    argv : list of str, optional
        Command-line arguments (default ``sys.argv[1:]``).
    """
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20000, help="query states")
    parser.add_argument("--repeat", type=int, default=3, help="runs each; the best is kept")
    args = parser.parse_args(argv)
    if args.n < 1 or args.repeat < 1:
        parser.error("--n and --repeat must be positive")

    fast, slow = kr.quarter_car(), scalar_quarter_car()
    assert vector_field(fast).broadcasts and not vector_field(slow).broadcasts
    rng = np.random.default_rng(1)
    d = rng.normal(size=(args.n, 4))
    X = [0.5, 0.5, 0.0, 0.0] + 0.3 * rng.uniform(0.9, 1.1, (args.n, 1)) * d / np.linalg.norm(
        d, axis=1, keepdims=True)
    times: dict[str, list[float]] = {"fast": [], "slow": [], "old": []}
    answers = {}
    for _ in range(args.repeat):
        for key, sys in (("fast", fast), ("slow", slow), ("old", slow)):
            if key == "old":
                with mock.patch.object(dynamics._Pointwise, "__call__", old_loop):
                    seconds, answers[key] = run(sys, X)
            else:
                seconds, answers[key] = run(sys, X)
            times[key].append(seconds)
    best = {key: min(v) for key, v in times.items()}
    print(f"quarter car, forward sets at 0.1, 0.3, 0.5 s + contains on {args.n} states "
          f"(best of {args.repeat}, fit + query)")
    print(f"broadcasting update function:                 {best['fast']:7.2f} s")
    print(f"non-broadcasting, today's point-by-point loop: {best['slow']:7.2f} s   "
          f"ratio {best['slow'] / best['fast']:.2f}x")
    print(f"non-broadcasting, the former loop (baseline):  {best['old']:7.2f} s   "
          f"ratio {best['old'] / best['fast']:.2f}x")
    for key in ("slow", "old"):
        print(f"answers of the {key} run identical to the broadcasting run's on "
              f"{100 * np.mean(answers[key] == answers['fast']):.3f} % of the states")

if __name__ == "__main__":
    main()
