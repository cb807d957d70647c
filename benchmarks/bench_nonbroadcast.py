"""A user's non-broadcasting update function against the broadcasting one.

The paper scenario (quarter car, Table 2; ball centre (0.5, 0.5, 0, 0),
radius 0.3): `koopreach.KoopmanReach` fits and answers forward sets at
0.1, 0.3 and 0.5 s, then ``contains`` on N shell points at 0.5 s.  The same
model is written twice: `koopreach.quarter_car` (broadcasts over a batch of
states) and a scalar-style update function written the way a python-control
user would (``float()`` of each state, a list returned), which cannot take a
batch and is evaluated point by point by `koopreach.systems.dynamics`.  The
script prints both wall times (fit + query), their ratio, and the agreement
of the two fits' answers (they must be the same sets).

Run: ``python benchmarks/bench_nonbroadcast.py [--n 20000] [--repeat 2]``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Mapping

import control as ct
import numpy as np

import koopreach as kr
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
    parser.add_argument("--repeat", type=int, default=2, help="runs each; the best is kept")
    args = parser.parse_args(argv)
    if args.n < 1 or args.repeat < 1:
        parser.error("--n and --repeat must be positive")

    fast, slow = kr.quarter_car(), scalar_quarter_car()
    assert vector_field(fast).broadcasts and not vector_field(slow).broadcasts
    rng = np.random.default_rng(1)
    d = rng.normal(size=(args.n, 4))
    X = [0.5, 0.5, 0.0, 0.0] + 0.3 * rng.uniform(0.9, 1.1, (args.n, 1)) * d / np.linalg.norm(
        d, axis=1, keepdims=True)
    t_fast, in_fast = min(run(fast, X) for _ in range(args.repeat))
    t_slow, in_slow = min(run(slow, X) for _ in range(args.repeat))
    print(f"quarter car, forward sets at 0.1, 0.3, 0.5 s + contains on {args.n} states "
          f"(best of {args.repeat})")
    print(f"broadcasting update function:     {t_fast:7.2f} s")
    print(f"non-broadcasting update function: {t_slow:7.2f} s")
    print(f"ratio non-broadcasting / broadcasting: {t_slow / t_fast:.2f}x")
    print(f"answers identical on {100 * np.mean(in_fast == in_slow):.3f} % of the states")


if __name__ == "__main__":
    main()
