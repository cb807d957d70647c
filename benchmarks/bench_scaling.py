"""Cost of a Koopman reachable set against the state dimension n.

Cases: chains of k masses (n = 2k states; unit masses, linear-plus-cubic
springs to the wall and between neighbours, dampers) and the half car
(`koopreach.half_car`, 8 states), each the forward set at t = 0.5 s of a ball
of radius 0.3 around "first position 0.5, first velocity 0.5" (the paper's
ball, moved to n dimensions).  Every case runs in its own process, so its
peak memory (max RSS) is its own.  For each case the script prints

* the fit time, the query time (``contains`` on N shell states) and the
  agreement with the truth (states uniform in a ±5 % radial shell around the
  ball, flowed to t by DOP853 at rtol 1e-10; truth: pre-image in the ball);
* the basis degree and size, segments and boundary error of the fit;
* matched simulation: ONE batched DOP853 solve over the flattened batch
  mapping the N states back to time 0, at the loosest rtol (1e-1, 1e-2, …)
  whose agreement reaches the Koopman set's, and fixed-step batched RK4 with
  the fewest steps (4, 8, 16, …) that does;
* the ratios fit + query over DOP853, and query over DOP853.

Then a power law ``time ≈ c·n^p`` is fitted by least squares in log-log to
the chains' fit + query times.

``--routes`` compares the two routes of the eigenfunction fit (ridge and the
ℓ1 QP through OSQP) on the same tube data, one segment of degree 3 (half
car, chain of 4 masses) or 5 (quarter car): members kept, training and
held-out PDE residual, OSQP iterations, fit time, and the agreement of the
resulting forward set on the same shell.

``--stiff`` adds the half car with 50× stiffer cubic springs
(``Kf3 = Kr3 = 5000`` N/m³), whose refinement climbs to degree 5 (1287
terms, several segments): minutes.

Run: ``OPENBLAS_NUM_THREADS=1 python benchmarks/bench_scaling.py [--chains 1 2 4 6 8]
[--n 8000] [--stiff]``.  On a shared machine set ``OPENBLAS_NUM_THREADS=1``: OpenBLAS's
threads spin against other processes and make small factorizations 100×
slower.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import control as ct
import numpy as np

import koopreach as kr
from koopreach.koopman.basis import LegendreBasis
from koopreach.koopman.conjugacy import Conjugacy, Segment
from koopreach.koopman.eigenfunctions import fit_eigenfunctions
from koopreach.koopman.flow import flow, rk4
from koopreach.systems.dynamics import vector_field

CHAIN = {"m": 1.0, "k": 4.0, "k3": 1.0, "c": 0.5}


def _chain_rhs(t: float, x: np.ndarray, u: np.ndarray, p: dict) -> np.ndarray:
    """k masses in a line, wall — spring — m1 — spring — m2 … (broadcasts over columns)."""
    x = np.asarray(x, float)
    k = x.shape[0] // 2
    q, v = x[:k], x[k:]
    zero = np.zeros_like(q[:1])
    d = np.concatenate([q[:1], q[1:] - q[:-1]])  # spring i joins mass i−1 (or wall) to i
    dv = np.concatenate([v[:1], v[1:] - v[:-1]])
    f = p["k"] * d + p["k3"] * d ** 3 + p["c"] * dv  # tension of spring i
    acc = (-f + np.concatenate([f[1:], zero])) / p["m"]
    return np.concatenate([v, acc])


def chain(k: int) -> ct.NonlinearIOSystem:
    """Chain of k masses, n = 2k states (positions, then velocities)."""
    return ct.nlsys(_chain_rhs, None, states=2 * k, inputs=0, outputs=2 * k,
                    params=dict(CHAIN), name=f"chain{k}")


def _system(name: str) -> ct.NonlinearIOSystem:
    if name == "half_car":
        return kr.half_car()
    if name == "half_car_stiff":  # cubic springs 50× stiffer: the refinement climbs to degree 5
        return kr.half_car(params={"Kf3": 5000.0, "Kr3": 5000.0})
    if name == "quarter_car":
        return kr.quarter_car()
    return chain(int(name[5:]))


def _shell(field, n: int, N: int, t: float
           ) -> tuple[kr.Ball, np.ndarray, np.ndarray]:
    """The ball, N shell states flowed to t (DOP853 rtol 1e-10), and the truth."""
    center = np.zeros(n)
    center[0], center[n // 2] = 0.5, 0.5
    rng = np.random.default_rng(1)
    d = rng.normal(size=(N, n))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    X0 = center + d * 0.3 * rng.uniform(0.95, 1.05, (N, 1))
    inside = np.linalg.norm(X0 - center, axis=1) <= 0.3
    return kr.Ball(center, 0.3), flow(field, X0.T, [0.0, t])[:, :, -1].T, inside


def _routes(name: str, N: int, t: float) -> None:
    """Ridge against the ℓ1 QP on the same data (one segment)."""
    sys_ = _system(name)
    n = sys_.nstates
    field = vector_field(sys_)
    S, Y, inside = _shell(field, n, N, t)
    degree = 5 if n == 4 else 3
    M = LegendreBasis.count(n, degree)
    rng = np.random.default_rng(0)
    X0 = np.vstack([S.sample_boundary(700, seed=rng) * 1.0, S.sample(300, seed=rng)])
    X0[:700] = S.center + (X0[:700] - S.center) * rng.uniform(0.88, 1.12, (700, 1))
    traj = flow(field, X0.T, np.linspace(0.0, t, 33)).transpose(2, 1, 0).reshape(-1, n)
    X = traj[rng.choice(traj.shape[0], min(traj.shape[0], 25 * M), replace=False)]
    hold = rng.random(X.shape[0]) < 0.15
    FX = field(X.T).T
    A = field.jacobian(np.zeros(n))
    basis = LegendreBasis.on_data(X, degree)
    print(f"{name}: degree {degree}, M = {M}, {int((~hold).sum())} data points")
    for route in ("ridge", "l1"):
        t0 = time.perf_counter()
        ef, rep = fit_eigenfunctions(A, np.zeros(n), X[~hold], FX[~hold], basis, route=route)
        fit = time.perf_counter() - t0
        conj = Conjugacy(1, (Segment.fit(0.0, t, ef, X),))
        t0 = time.perf_counter()
        X0b, _, _ = conj.pullback(Y, t)
        query = time.perf_counter() - t0
        agree = float(np.mean((S.level(X0b) <= 0) == inside))
        held = float(np.max(ef.residual(X[hold], FX[hold])))
        print(f"  {route:5s}: fit {fit:6.2f} s  query {query:5.2f} s  kept "
              f"{sum(rep.terms)}/{sum(rep.candidates)}  train residual "
              f"{max(rep.residual):.2e} (ridge {max(rep.ridge_residual):.2e})  held-out "
              f"{held:.2e}  OSQP iterations {rep.iterations}  mu/mu_max {rep.l1_weight}  "
              f"agreement {100 * agree:.3f} %")


def _case(name: str, N: int, t: float) -> dict:
    sys_ = _system(name)
    n = sys_.nstates
    field = vector_field(sys_)
    S, Y, inside = _shell(field, n, N, t)
    center = S.center

    reach = kr.KoopmanReach(sys_)
    t0 = time.perf_counter()
    reach.fit(S, t)
    fit = time.perf_counter() - t0
    R = reach.forward(S, t)
    t0 = time.perf_counter()
    agree = float(np.mean(R.contains(Y) == inside))
    query = time.perf_counter() - t0

    def agreement(Xb: np.ndarray) -> float:
        return float(np.mean((np.linalg.norm(Xb - center, axis=1) <= 0.3) == inside))

    dop = None
    for rtol in 10.0 ** -np.arange(1, 11):
        t0 = time.perf_counter()
        Xb = flow(field, Y.T, [0.0, -t], rtol=rtol, atol=1e-3 * rtol)[:, :, -1].T
        elapsed = time.perf_counter() - t0
        if agreement(Xb) >= agree:
            dop = (float(rtol), elapsed)
            break
    rk = None
    steps = 4
    while steps <= 4096:
        t0 = time.perf_counter()
        with np.errstate(all="ignore"):  # too few steps are unstable: that is the point
            Xb = rk4(field, Y.T, -t, steps).T
        elapsed = time.perf_counter() - t0
        if agreement(Xb) >= agree:
            rk = (steps, elapsed)
            break
        steps *= 2
    return {"case": name, "n": n, "degree": reach.degree_, "M": int(reach.coef_[0].shape[0]),
            "segments": reach.n_segments_,
            "boundary_error": reach.boundary_error_, "fit": fit, "query": query,
            "agreement": agree, "dop853": dop, "rk4": rk,
            "max_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chains", type=int, nargs="+", default=[1, 2, 3, 4, 5, 6, 7, 8],
                        help="numbers of masses k (n = 2k)")
    parser.add_argument("--n", type=int, default=8000, help="shell states")
    parser.add_argument("--t", type=float, default=0.5, help="time (s)")
    parser.add_argument("--stiff", action="store_true",
                        help="add the stiff half car (Kf3 = Kr3 = 5000 N/m³; minutes)")
    parser.add_argument("--routes", action="store_true",
                        help="compare the ridge and l1 routes of the fit instead")
    parser.add_argument("--case", help=argparse.SUPPRESS)  # child process: one case
    args = parser.parse_args()
    if args.routes:
        for name in ("quarter_car", "half_car", "chain4"):
            _routes(name, args.n, args.t)
        return
    if args.case:
        print(json.dumps(_case(args.case, args.n, args.t)))
        return
    print(f"forward set at t = {args.t} s, {args.n} shell states; one process per case")
    print(f"{'case':>9} {'n':>3} {'deg':>3} {'M':>5} {'seg':>3} {'fit s':>7} {'query s':>7} "
          f"{'agree %':>8} {'DOP853 rtol':>11} {'DOP s':>6} {'RK4 steps':>9} {'RK4 s':>6} "
          f"{'(fit+q)/DOP':>11} {'q/DOP':>6} {'GB':>5}")
    rows = []
    for case in [f"chain{k}" for k in args.chains] + ["half_car"] + (
            ["half_car_stiff"] if args.stiff else []):
        out = subprocess.run([sys.executable, __file__, "--case", case, "--n", str(args.n),
                              "--t", str(args.t)], capture_output=True, text=True, check=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        rows.append(r)
        dop = r["dop853"] or (float("nan"), float("nan"))
        rk = r["rk4"] or (0, float("nan"))
        print(f"{r['case']:>9} {r['n']:>3} {r['degree']:>3} {r['M']:>5} {r['segments']:>3} "
              f"{r['fit']:>7.2f} {r['query']:>7.3f} {100 * r['agreement']:>8.3f} "
              f"{dop[0]:>11.0e} {dop[1]:>6.3f} {rk[0]:>9d} {rk[1]:>6.3f} "
              f"{(r['fit'] + r['query']) / dop[1]:>11.1f} {r['query'] / dop[1]:>6.2f} "
              f"{r['max_rss_gb']:>5.2f}", flush=True)
    chains = [r for r in rows if r["case"].startswith("chain") and r["n"] >= 4]
    if len(chains) >= 2:
        n = np.log([r["n"] for r in chains])
        T = np.log([r["fit"] + r["query"] for r in chains])
        p, c = np.polyfit(n, T, 1)
        print(f"growth law (chains, n >= 4): fit + query ≈ {np.exp(c):.3g} s · n^{p:.2f}")


if __name__ == "__main__":
    main()
