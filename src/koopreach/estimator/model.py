"""The system at one parameter value: vector field, equilibrium and spectrum."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import control as ct
import numpy as np
from scipy.integrate import solve_ivp

from .._typing import FloatArray
from ..koopman.spectrum import spectrum
from ..systems.dynamics import VectorField, vector_field

__all__ = ["Model", "make_model"]


@dataclass(frozen=True, eq=False)
class Model:
    """Vector field, hyperbolic equilibrium and spectrum for one parameter value.

    Attributes
    ----------
    field : VectorField
        ``f(x)`` with the inputs held at their equilibrium value.
    xeq : ndarray (n,)
        The equilibrium.
    A : ndarray (n, n)
        ``Df(xeq)``.
    eigenvalues : ndarray (n,) complex
        Eigenvalues of A, conjugate pairs adjacent.
    left_eigenvectors : ndarray (n, n) complex
        Column i: left eigenvector of ``eigenvalues[i]``.
    """

    field: VectorField
    xeq: FloatArray
    A: FloatArray
    eigenvalues: np.ndarray
    left_eigenvectors: np.ndarray


def _is_equilibrium(F: VectorField, x: FloatArray) -> bool:
    with np.errstate(all="ignore"):
        fx, J = F(x), F.jacobian(x)
    return bool(np.all(np.isfinite(fx)) and np.all(np.isfinite(J)) and np.linalg.norm(fx)
                <= 1e-10 * max(1.0, np.linalg.norm(J) * max(1.0, np.linalg.norm(x))))


def _operating_point(sys: ct.NonlinearIOSystem, F: VectorField, ueq: FloatArray,
                     params: Mapping[str, float], starts: list[FloatArray]) -> FloatArray:
    """An equilibrium by `control.find_operating_point` from each start in turn."""
    for x0 in starts:
        try:
            op = ct.find_operating_point(sys, x0, ueq, params=dict(params))
        except Exception:  # python-control's own failures (e.g. algebraic loops)
            continue
        states = getattr(op, "states", None)
        if states is None:
            continue
        x = np.asarray(states, float).reshape(-1)
        if x.shape == (sys.nstates,) and np.all(np.isfinite(x)) and _is_equilibrium(F, x):
            return x
    raise ValueError(
        f"no equilibrium of {sys.name!r} was found from {[s.tolist() for s in starts]} "
        "(control.find_operating_point failed); pass xeq=, the hyperbolic equilibrium "
        "the sets are analysed around")


#: `_attractor`: the longest simulation (in time scales: s over the slowest
#: rate ``min |λ(Df(start))|`` where that is below 1 /s) and the most field
#: evaluations spent looking for the equilibrium a state settles at (a
#: state that does not settle, on a limit cycle say, costs at most these:
#: 0.04-0.05 s for a two-state Van der Pol oscillator).
_SETTLE_TIME, _SETTLE_EVALUATIONS = 1e4, 1000
#: `_attractor`'s simulation stops where the Newton-like distance estimate
#: ``|Df(start)⁻¹ f(x)|`` is below this times ``max(1, |x|)``: as close to
#: the equilibrium on every time scale (slow and stiff fields alike), from
#: where Newton's method takes it there.
_SETTLE_DISTANCE = 1e-3
#: Failures of a user's field or of the linear algebra on a trial state.
_FAILURES = (np.linalg.LinAlgError, ValueError, ArithmeticError)


def _stable(F: VectorField, x: FloatArray, sign: int) -> bool:
    """Whether every eigenvalue of ``sign·Df(x)`` has a negative real part."""
    return bool(np.all((sign * np.linalg.eigvals(F.jacobian(x))).real < 0))


def _polished(F: VectorField, x: FloatArray, reach: float) -> FloatArray | None:
    """The equilibrium Newton's method finds from x within `reach` of it (state units), or None."""
    y = np.asarray(x, float)
    try:
        with np.errstate(all="ignore"):
            for _ in range(30):
                step = np.linalg.solve(F.jacobian(y), F(y))
                y = y - step
                if not np.linalg.norm(step) > 1e-12 * max(1.0, float(np.linalg.norm(y))):
                    break
    except _FAILURES:
        return None
    # Newton's method may jump to another root: only one next to x is x's.
    if not (np.all(np.isfinite(y)) and np.linalg.norm(y - x) <= reach and _is_equilibrium(F, y)):
        return None
    return y


def _attractor(F: VectorField, start: FloatArray, sign: int) -> FloatArray | None:
    """The equilibrium `start` settles at under ``dx/dt = sign·f(x)``, if stable there; or None.

    The state is simulated (LSODA: the approach to an equilibrium is stiff
    when its time scales differ) until it is near an equilibrium on every
    time scale (`_SETTLE_DISTANCE`), then polished by Newton's method.  None
    when it does not settle within `_SETTLE_TIME` time scales and
    `_SETTLE_EVALUATIONS` evaluations, escapes, meets a failure of the field,
    or settles where the equilibrium is not stable under ``sign·f``.
    """
    start = np.asarray(start, float)
    count = 0
    try:
        with np.errstate(all="ignore"):
            J0 = F.jacobian(start)
            slowest = float(np.min(np.abs(np.linalg.eigvals(J0))))
    except _FAILURES:
        return None
    if not (np.all(np.isfinite(J0)) and slowest > 0):
        return None

    def rhs(t: float, x: FloatArray) -> FloatArray:
        nonlocal count
        count += 1
        if count > _SETTLE_EVALUATIONS:
            raise _Unsettled
        return sign * F(x)

    def settled(t: float, x: FloatArray) -> float:
        distance = float(np.linalg.norm(np.linalg.solve(J0, F(x))))
        return distance - _SETTLE_DISTANCE * max(1.0, float(np.linalg.norm(x)))

    def escaped(t: float, x: FloatArray) -> float:
        return 1e6 * (1.0 + float(np.linalg.norm(start))) - float(np.linalg.norm(x))

    settled.terminal = escaped.terminal = True  # type: ignore[attr-defined]
    x = start
    try:
        with np.errstate(all="ignore"):
            if settled(0.0, start) > 0:  # a start already at rest has no event to fire
                horizon = _SETTLE_TIME / min(1.0, slowest)
                sol = solve_ivp(rhs, (0.0, horizon), start, method="LSODA", rtol=1e-6,
                                atol=1e-9, events=(settled, escaped))
                if sol.status != 1 or sol.t_events[0].size == 0:
                    return None
                x = sol.y[:, -1]
    except (_Unsettled, *_FAILURES):
        return None
    y = _polished(F, x, 1e-2 * max(1.0, float(np.linalg.norm(x))))
    return y if y is not None and _stable(F, y, sign) else None


class _Unsettled(Exception):
    """`_attractor`'s simulation spent its evaluations without settling."""


def make_model(sys: ct.NonlinearIOSystem, xeq: object, ueq: FloatArray,
               params: Mapping[str, float],
               bounds: tuple[FloatArray, FloatArray] | None = None, sign: int = 1) -> Model:
    """The `Model` of `sys` at `params`, its equilibrium found or checked.

    Parameters
    ----------
    sys : control.NonlinearIOSystem
        The system.
    xeq : array_like or None
        The equilibrium, or None to take the origin if it is one, else search
        with `control.find_operating_point` from the origin and from the
        query set's centre.  Where that equilibrium lies outside the set's
        `bounds` (or none is found), an equilibrium within the bounds that
        Newton's method finds from the centre is taken.  Failing that, where
        it is not stable either (nor, for backward sets, a source: stable for
        ``sign·f``), the one the centre settles at under ``sign·f`` when it
        is stable there: the set lies in its basin, where its eigenfunctions
        hold (a double-well oscillator's forward set in one well, whose
        origin is a saddle; docs/method.md §1).
    ueq : ndarray (ninputs,)
        The constant input.
    params : dict
        Parameter values (validated by the caller).
    bounds : (ndarray (n,), ndarray (n,)), optional
        The query set's bounds: its centre starts the searches.
    sign : int, optional
        +1 for forward sets, −1 for backward ones (whose tube runs under −f).

    Returns
    -------
    Model

    Raises
    ------
    ValueError
        If the system depends on time, `xeq` has the wrong shape, is not
        finite or not an equilibrium, no equilibrium is found, or the
        linearization is not hyperbolic or not diagonalizable.
    """
    n = sys.nstates
    # koopreach's sets are those of an autonomous flow: refuse f(t, x) clearly.
    F = vector_field(sys, ueq, params, require_autonomous=True)
    if xeq is not None:
        x = np.asarray(xeq, float).reshape(-1)
        if x.shape != (n,):
            raise ValueError(f"xeq must have shape ({n},), got {np.shape(xeq)}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"xeq must be finite, got {x.tolist()}")
        if not _is_equilibrium(F, x):
            raise ValueError(f"xeq={x.tolist()} is not an equilibrium: |f(xeq, ueq)| = "
                             f"{np.linalg.norm(F(x)):.3g}")
    else:
        x = _default_equilibrium(sys, F, ueq, params, bounds, sign)
    A = F.jacobian(x)
    if not np.all(np.isfinite(A)):
        raise ValueError(f"the Jacobian of {sys.name!r} at xeq={x.tolist()} is not finite")
    lam, W, _ = spectrum(A)
    return Model(F, x, A, lam, W)


def _default_equilibrium(sys: ct.NonlinearIOSystem, F: VectorField, ueq: FloatArray,
                         params: Mapping[str, float],
                         bounds: tuple[FloatArray, FloatArray] | None, sign: int) -> FloatArray:
    """`make_model`'s equilibrium when none is given (see its `xeq`)."""
    n = sys.nstates
    start = None if bounds is None else 0.5 * (np.asarray(bounds[0], float)
                                               + np.asarray(bounds[1], float))
    x, failure = None, None
    if _is_equilibrium(F, np.zeros(n)):
        x = np.zeros(n)
    else:
        starts = [np.zeros(n)] + ([start] if start is not None else [])
        try:
            x = _operating_point(sys, F, ueq, params, starts)
        except ValueError as exc:
            failure = exc
    # An equilibrium within the set's bounds is the set's own, stable or not
    # (a set around a saddle): kept, or found by Newton's method from the
    # centre, first (the logistic x' = x(1 − x) has a source at 0 and a
    # backward set around its stable point 1, which the source's
    # eigenfunctions cannot reach: 77.7 % with a warning).  Outside the bounds
    # a stable equilibrium is kept for either direction (its basin holds the
    # backward tube too), and a source for backward sets (whose tube runs
    # into it).  Elsewhere a saddle's eigenfunctions do not reach the set.
    def within(y: FloatArray) -> bool:
        return bool(np.all((bounds[0] <= y) & (y <= bounds[1])))

    def kept(y: FloatArray) -> bool:
        re = np.linalg.eigvals(F.jacobian(y)).real  # one Jacobian for both directions
        return bool(np.all(re < 0) or np.all(sign * re < 0))

    if bounds is not None and (x is None or not within(x)):
        own = _polished(F, start, float(np.linalg.norm(bounds[1] - bounds[0])))
        if own is not None and within(own):
            return own
    if bounds is not None and (x is None or not (within(x) or kept(x))):
        settled = _attractor(F, start, sign)
        if settled is not None:
            return settled
    if x is None:
        raise failure  # type: ignore[misc]
    return x
