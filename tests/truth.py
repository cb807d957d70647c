"""Independent ground truth for reachable-set tests.

Points in a thin shell around a ball's boundary are mapped by an accurate
flow (per-batch DOP853 at rtol 1e-10, `scipy.integrate.solve_ivp`, written
here without koopreach's own integrator); a mapped point is in the forward
(backward) reachable set iff its pre-image is in the ball.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from scipy.integrate import solve_ivp


def shell(center: np.ndarray, radius: float, n: int, seed: int = 1,
          width: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Points uniform in radius between (1 ± width)·radius; and which are inside."""
    rng = np.random.default_rng(seed)
    center = np.asarray(center, float)
    d = rng.normal(size=(n, center.size))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rad = radius * rng.uniform(1 - width, 1 + width, (n, 1))
    return center + d * rad, rad[:, 0] <= radius


def accurate_flow(f: Callable[[np.ndarray], np.ndarray], X0: np.ndarray,
                  times: Sequence[float]) -> np.ndarray:
    """States (len(times), N, n) of dx/dt = f(x) from rows X0 at signed times.

    ``f`` maps (n, N) to (n, N).  Tolerances rtol 1e-10, atol 1e-12.
    """
    N, n = X0.shape
    times = np.asarray(times, float)
    sol = solve_ivp(lambda _t, y: f(y.reshape(n, N)).reshape(-1), (0.0, times[-1]),
                    X0.T.reshape(-1), method="DOP853", t_eval=times, rtol=1e-10, atol=1e-12)
    assert sol.success, sol.message
    return sol.y.reshape(n, N, times.size).transpose(2, 1, 0)


def agreement(sets: Sequence, f: Callable[[np.ndarray], np.ndarray], center: np.ndarray,
              radius: float, ts: Sequence[float], direction: str, n: int = 20000
              ) -> list[float]:
    """Fraction of shell points classified as the truth, one per time."""
    X0, inside = shell(center, radius, n)
    sign = 1.0 if direction == "forward" else -1.0
    Y = accurate_flow(f, X0, sign * np.asarray(ts, float))
    return [float(np.mean(S.contains(Y[k]) == inside)) for k, S in enumerate(sets)]
