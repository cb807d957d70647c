"""Calibrated outer sets: containment, volume ratio and cost, with peers.

Cases: the paper's (quarter car, Table 2; ball centre (0.5, 0.5, 0, 0),
radius 0.3; forward at 0.1, 0.3, 0.5 s) and a held-back system, the Duffing
oscillator x'' = -x - 0.5 x' - x³ (ball centre (1, 0), radius 0.3, forward
at 2 s), fitted by no test.  Guarantee ε = 1e-3, δ = 1e-6 (m = 13 809
boundary draws).  For each set:

* containment: the fraction of 2·10⁴ fresh true reachable states (base-set
  boundary states drawn on another seed, flowed by DOP853 at rtol 1e-10)
  inside the calibrated set, and of 2·10⁴ fresh states from uniform
  interior draws; and the same for the uncalibrated set;
* volume ratio: vol(calibrated) / vol(true).  Uniform samples in a box
  around the calibration states; a sample is truly in iff its accurate
  pull-back flow lands in the ball.  The ratio is the ratio of the two
  counts on the same samples.  Both systems have constant divergence
  (linear damping), so the true volume is also exactly vol(ball)·e^{t·div f}
  (Liouville); the calibrated set's Monte Carlo volume over that is the
  second ratio printed;
* cost: calibration time over fit time (one fit and one calibration serve
  all times of a case), both in this process.

The paper case is also calibrated backward (target the same ball; fresh
states flowed backward; the true volume is vol(ball)·e^{-t·div f}).

``--peers`` adds immrax (optional extra ``[peers]``): the interval
reachable box of its Jacobian-based embedding system (one box from the
initial ball's bounding box) at each time — containment of the same fresh
states, volume ratio box/true (inf: the embedding diverged), and time.

``--promise`` measures instead what the default (uncalibrated) set
promises: states uniform in radius within ±5 % of the ball's radius are
flowed accurately (DOP853, rtol 1e-10) to t; for those the set misclassifies
it prints how far their true pre-image is from the sphere, relative to the
radius (the largest and the 99th percentile), on the cases of
docs/method.md §6.

``--union`` measures the union over Ks1 in [4000, 7000] N/m at 0.5 s
(paper ball, forward): 2000 states within ±5 % of the ball's radius of the
union's boundary, truth "pre-image in the ball for one of 241 evenly spaced
Ks1 values or a member's" (DOP853, rtol 1e-10): false negatives and
positives of the default (interpolated) union and of its members alone;
then the calibrated union's containment of 2·10⁴ fresh states (boundary
state and Ks1 uniform, independently).

Run: ``python benchmarks/bench_guarantee.py [--peers] [--n-box 40000] [--promise | --union]``.
"""

from __future__ import annotations

import argparse
import math
import time

import control as ct
import numpy as np

import koopreach as kr
from koopreach.koopman.flow import flow
from koopreach.systems.dynamics import vector_field

EPS, DELTA = 1e-3, 1e-6
N_FRESH = 20000


def _duffing(t, x, u, p):
    return np.array([x[1], -x[0] - 0.5 * x[1] - x[0] ** 3])


def duffing() -> ct.NonlinearIOSystem:
    return ct.nlsys(_duffing, states=2, inputs=0, name="duffing_held_back")


def _chunked_flow(field, X0: np.ndarray, times: list[float]) -> np.ndarray:
    """Accurate DOP853 (rtol 1e-10) states (T, N, n) at signed times, in cache-sized batches."""
    step = max(1, 8192 // X0.shape[1])
    out = [flow(field, X0[i:i + step].T, [0.0, *times]) for i in range(0, len(X0), step)]
    return np.concatenate(out, axis=1).transpose(2, 1, 0)[1:]


def _ball_volume(S: kr.Ball) -> float:
    n = S.ndim
    return math.pi ** (n / 2) / math.gamma(n / 2 + 1) * S.radius**n


def _volume_ratios(C: kr.CalibratedSet, field, S: kr.Ball, div: float, n_box: int,
                   rng: np.random.Generator, sign: int) -> tuple[float, float]:
    """vol(C)/vol(true): on shared box samples (pull-back truth), and against Liouville.

    sign is +1 for a forward set (pulled back by -t), -1 for a backward one.
    """
    Y = C.draws.states[0]
    lo, hi = Y.min(axis=0), Y.max(axis=0)
    pad = 0.03 * (hi - lo)
    lo, hi = lo - pad, hi + pad
    X = rng.uniform(lo, hi, (n_box, S.ndim))
    inside_c = C.contains(X)
    X0 = _chunked_flow(field, X, [-sign * C.t])[-1]
    truly = S.contains(X0)
    box = float(np.prod(hi - lo))
    exact = _ball_volume(S) * math.exp(sign * div * C.t)
    return inside_c.sum() / truly.sum(), box * inside_c.mean() / exact


def _immrax_boxes(sys_fn, S: kr.Ball, times: list[float]) -> tuple[list, float]:
    """immrax boxes at the times from the ball's bounding box, and the time taken.

    The Jacobian-based embedding (`immrax.jacemb`, tighter than the natural
    one on these systems), Tsit5 at a fixed step of 2e-4 s, in double precision.
    """
    import immrax as irx
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)

    class Plant(irx.System):
        def __init__(self) -> None:
            self.evolution = "continuous"
            self.xlen = S.ndim

        def f(self, t, x):
            return sys_fn(x)

    lo, hi = S.bounds()
    emb = irx.jacemb(Plant())
    t0 = time.perf_counter()
    boxes = []
    for tk in times:
        x0 = irx.i2ut(irx.interval(jnp.array(lo), jnp.array(hi)))
        dt = max(2e-4, tk / 4000)  # immrax saves every step, up to diffrax's 4096
        ys = np.asarray(emb.compute_trajectory(0.0, tk, x0, dt=dt).to_convenience().ys)
        final = irx.ut2i(jnp.array(ys[-1]))
        box_lo, box_hi = np.asarray(final.lower), np.asarray(final.upper)
        if not (np.all(np.isfinite(ys[-1])) and np.all(box_lo <= box_hi)):
            box_lo, box_hi = np.full(S.ndim, -np.inf), np.full(S.ndim, np.inf)  # diverged
        boxes.append((box_lo, box_hi))
    return boxes, time.perf_counter() - t0


def run_case(name: str, sys: ct.NonlinearIOSystem, S: kr.Ball, times: list[float], div: float,
             jax_field, args: argparse.Namespace, direction: str = "forward") -> list[dict]:
    field = vector_field(sys)
    reach = kr.KoopmanReach(sys)
    sign = 1 if direction == "forward" else -1
    t0 = time.perf_counter()
    sets = getattr(reach, direction)(S, times)
    fit = time.perf_counter() - t0
    t0 = time.perf_counter()
    calibrated = kr.calibrate(reach, sets, epsilon=EPS, delta=DELTA)
    cost = time.perf_counter() - t0
    signed = [sign * t for t in times]
    fresh_b = _chunked_flow(field, S.sample_boundary(N_FRESH, seed=101), signed)
    fresh_u = _chunked_flow(field, S.sample(N_FRESH, seed=102), signed)
    rng = np.random.default_rng(7)
    rows = []
    for k, C in enumerate(calibrated):
        ratio, liouville = _volume_ratios(C, field, S, div, args.n_box, rng, sign)
        rows.append({"case": name, "t": C.t, "method": f"koopreach calibrated, {direction}",
                     "contain_b": np.mean(C.contains(fresh_b[k])),
                     "contain_u": np.mean(C.contains(fresh_u[k])), "volume": ratio,
                     "liouville": liouville, "time": fit + cost, "cost": cost / fit,
                     "margin": C.margin})
        rows.append({"case": name, "t": C.t, "method": f"koopreach uncalibrated, {direction}",
                     "contain_b": np.mean(C.inner.contains(fresh_b[k])),
                     "contain_u": np.mean(C.inner.contains(fresh_u[k])), "volume": math.nan,
                     "liouville": math.nan, "time": fit, "cost": math.nan, "margin": 0.0})
    if args.peers and direction == "forward":
        boxes, dt = _immrax_boxes(jax_field, S, times)
        for k, (lo, hi) in enumerate(boxes):
            def inbox(Y, lo=lo, hi=hi):
                return np.all((Y >= lo) & (Y <= hi), axis=1)
            exact = _ball_volume(S) * math.exp(div * times[k])
            vol = float(np.prod(hi - lo)) / exact
            rows.append({"case": name, "t": times[k], "method": "immrax interval box",
                         "contain_b": np.mean(inbox(fresh_b[k])),
                         "contain_u": np.mean(inbox(fresh_u[k])), "volume": vol,
                         "liouville": vol, "time": dt, "cost": math.nan, "margin": math.nan})
    return rows


def _duffing_k3(t, x, u, p):
    return np.array([x[1], -x[0] - p["k3"] * x[0] ** 3 - p["c"] * x[1]])


def promise(n: int) -> None:
    """Distances of misclassified shell states from the true boundary (see the docstring)."""
    car = kr.quarter_car()
    stiff = kr.quarter_car({"Ks2": 20000.0})
    duff = ct.nlsys(_duffing_k3, states=2, inputs=0, params={"k3": 1.0, "c": 0.3},
                    name="duffing")
    cases = [("paper", car, kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3), "forward", [0.1, 0.3, 0.5]),
             ("paper", car, kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3), "backward", [0.1, 0.3, 0.5]),
             ("Ks2 = 20,000", stiff, kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3), "forward",
              [0.1, 0.3, 0.5]),
             ("Ks2 = 20,000", stiff, kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3), "backward",
              [0.1, 0.3, 0.5]),
             ("Duffing k3 = 1, c = 0.3", duff, kr.Ball([1.0, 0.0], 0.3), "forward", [1, 2, 4]),
             ("Duffing k3 = 1, c = 0.3", duff, kr.Ball([1.0, 0.0], 0.3), "backward", [1, 2, 4])]
    print("| system | direction | t (s) | misclassified | largest distance / radius | "
          "99th percentile / radius | boundary error |")
    print("|---|---|---|---|---|---|---|")
    for name, sys, S, direction, times in cases:
        rng = np.random.default_rng(1)
        d = rng.normal(size=(n, S.ndim))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        rho = rng.uniform(0.95, 1.05, n)  # pre-image radius / radius
        X0 = S.center + d * (S.radius * rho[:, None])
        sign = 1 if direction == "forward" else -1
        Y = _chunked_flow(vector_field(sys), X0, [sign * t for t in times])
        reach = kr.KoopmanReach(sys)
        sets = getattr(reach, direction)(S, times)
        for k, R in enumerate(sets):
            wrong = R.contains(Y[k]) != (rho <= 1.0)
            dist = np.abs(rho[wrong] - 1.0)
            big = f"{100 * dist.max():.3f} %" if wrong.any() else "-"
            p99 = f"{100 * np.percentile(dist, 99):.3f} %" if wrong.any() else "-"
            print(f"| {name} | {direction} | {times[k]:g} | {int(wrong.sum())} of {n} | {big} "
                  f"| {p99} | {reach.boundary_error_:.1e} |")


def union(n: int = 2000) -> None:
    """The union's misses against a dense grid, and the calibrated union (see the docstring)."""
    car = kr.quarter_car()
    S = kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3)
    reach = kr.KoopmanReach(car)
    t0 = time.perf_counter()
    U = reach.forward(S, 0.5, params={"Ks1": kr.Interval(4000, 7000)})
    build = time.perf_counter() - t0
    rng = np.random.default_rng(2)
    B = U.sample_boundary(n, seed=1)
    normal = U.gradient(B)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    X = B + normal * (0.05 * S.radius * rng.uniform(-1, 1, (n, 1)))
    # 241 values: a coarser grid is itself an inner approximation of the union.
    grid = np.unique(np.concatenate([np.linspace(4000, 7000, 241),
                                     [v["Ks1"] for v in U.values]]))
    truth = np.zeros(n, bool)
    for ks1 in grid:
        X0 = _chunked_flow(vector_field(car, params={"Ks1": ks1}), X, [-0.5])[-1]
        truth |= S.contains(X0)
    for name, V in (("interpolated union", U), ("its members alone", kr.UnionSet(U.members))):
        pred = V.contains(X)
        print(f"{name} over Ks1 in [4000, 7000] at 0.5 s: {U.diagnostics['n_members']} members "
              f"({build:.1f} s); of {n} states near its boundary {int(truth.sum())} truly in; "
              f"false negatives {int(np.sum(truth & ~pred))}, false positives "
              f"{int(np.sum(~truth & pred))}, agreement {100 * np.mean(pred == truth):.2f} %")
    t0 = time.perf_counter()
    C = kr.calibrate(reach, U, epsilon=EPS, delta=DELTA)
    cost = time.perf_counter() - t0
    ks1 = np.random.default_rng(5).uniform(4000, 7000, N_FRESH)
    X0 = S.sample_boundary(N_FRESH, seed=6)
    Y = _chunked_ks1_flow(car, X0, ks1, 0.5)
    print(f"calibrated union (eps {EPS:g}, delta {DELTA:g}; margin {C.margin:.3g}, "
          f"calibration {cost:.1f} s): contains {100 * np.mean(C.contains(Y)):.3f} % of "
          f"{N_FRESH} fresh states (the uncalibrated union: {100 * np.mean(U.contains(Y)):.3f} %)")


def _chunked_ks1_flow(car: ct.NonlinearIOSystem, X0: np.ndarray, ks1: np.ndarray,
                      t: float) -> np.ndarray:
    """Accurate states at t of the rows of X0, each flowed with its own Ks1 (broadcast)."""
    out = []
    step = 2048
    for i in range(0, len(X0), step):
        params = {**car.params, "Ks1": ks1[i:i + step]}

        def field(Y, params=params):
            return car.updfcn(0.0, Y, np.zeros((1, Y.shape[1])), params)

        out.append(flow(field, X0[i:i + step].T, [0.0, t])[:, :, -1].T)
    return np.vstack(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-box", type=int, default=40000, help="box samples per volume")
    parser.add_argument("--peers", action="store_true", help="add immrax (extra [peers])")
    parser.add_argument("--promise", action="store_true",
                        help="measure the default set's misclassification distances instead")
    parser.add_argument("--n-shell", type=int, default=20000, help="shell states (--promise)")
    parser.add_argument("--union", action="store_true",
                        help="measure the union over Ks1 and its calibration instead")
    args = parser.parse_args()
    if args.promise:
        promise(args.n_shell)
        return
    if args.union:
        union()
        return

    car = kr.quarter_car()
    p = car.params
    div_car = -p["C"] / p["Ms"] - p["C"] / p["Mus"]

    def car_jax(x):
        import jax.numpy as jnp

        d = x[0] - x[2]
        f = p["C"] * (x[1] - x[3]) + p["Ks1"] * d + p["Ks2"] * d**3
        return jnp.array([x[1], -f / p["Ms"], x[3], (f - p["Kt"] * x[2]) / p["Mus"]])

    def duffing_jax(x):
        import jax.numpy as jnp

        return jnp.array([x[1], -x[0] - 0.5 * x[1] - x[0] ** 3])

    rows = run_case("paper (quarter car)", car, kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3),
                    [0.1, 0.3, 0.5], div_car, car_jax, args)
    rows += run_case("paper (quarter car)", car, kr.Ball([0.5, 0.5, 0.0, 0.0], 0.3),
                     [0.1, 0.3, 0.5], div_car, car_jax, args, direction="backward")
    rows += run_case("Duffing (held back)", duffing(), kr.Ball([1.0, 0.0], 0.3), [2.0], -0.5,
                     duffing_jax, args)
    print(f"guarantee eps = {EPS:g}, delta = {DELTA:g}: m = "
          f"{kr.estimator.guarantee.sample_size(EPS, DELTA)} boundary draws; "
          f"{N_FRESH} fresh states per column")
    print("| case | t (s) | method | contains fresh boundary states | contains fresh interior "
          "states | volume / true (pull-back MC) | volume / true (Liouville) | time (s) | "
          "calibration / fit |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['case']} | {r['t']:g} | {r['method']} | {100 * r['contain_b']:.3f} % | "
              f"{100 * r['contain_u']:.3f} % | {r['volume']:.4f} | {r['liouville']:.3f} | "
              f"{r['time']:.2f} | {r['cost']:.2f} |")


if __name__ == "__main__":
    main()
