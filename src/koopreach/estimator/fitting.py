"""Fitting the eigenfunctions on a tube of trajectories from a set (paper step 1).

The data are trajectories of an inflated copy of the query set over the
horizon, in the query's direction of time; accuracy is checked on separate
trajectories from the set's boundary.  The fit is refined (degree, then
segments of the horizon) until the validated boundary error meets ``tol``.
`fit_tube` is the whole procedure; the steps are the functions below it.
The tunables are ``fit.*`` in `koopreach.config.defaults`.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._typing import FloatArray
from ..config import defaults
from ..koopman.basis import Basis
from ..koopman.conjugacy import Conjugacy, Segment
from ..koopman.eigenfunctions import fit_eigenfunctions
from ..koopman.flow import IntegrationError, flow
from ..koopman.modes import ModeExpansion, fit_modes
from .diagnostics import FitDiagnostics
from .model import Model

__all__ = ["Fit", "FitOptions", "fit_tube", "set_size"]

_DIRECTION = {1: "forward", -1: "backward"}


def set_size(S: Any) -> float:
    """Characteristic radius of a set: its smallest semi-axis, or half its bounds' smallest side.

    The semi-axis ``1/sqrt(λ_max(M))`` where the level is quadratic
    (`Set.quadratic_form`: balls, ellipsoids); half the smallest side of
    ``S.bounds()`` for other sets.  A rotated thin ellipsoid's bounds are
    wide in every direction (semi-axes 0.4 and 0.02 rotated by 0.6 rad: half
    sides 0.23 and 0.33), which hid a boundary error 11 times its shell's.
    """
    form = S.quadratic_form()
    if form is not None:
        return float(1.0 / np.sqrt(np.linalg.eigvalsh(form[1]).max()))
    lo, hi = S.bounds()
    return float(0.5 * np.min(hi - lo))


@dataclass(frozen=True)
class FitOptions:
    """Every setting that changes a fit (the estimator's constructor arguments).

    See `koopreach.KoopmanReach` for their meaning; fits are cached by this
    object and the ``fit.*`` settings of `koopreach.config.defaults`.
    """

    basis: type[Basis]
    degree: int | None
    region: Any
    method: str
    order: int
    solver: str
    tol: float
    max_segments: int
    n_trajectories: int | None
    seed: int


@dataclass(frozen=True, eq=False)
class Fit:
    """A fitted tube: conjugacy (and modes), the data's extent, and diagnostics.

    Attributes
    ----------
    base_set : Set
        The set the tube starts from.
    sign : int
        +1 forward, −1 backward.
    conjugacy : Conjugacy
        The fitted flow map.
    times : ndarray (T,)
        Elapsed-time grid of the data trajectories (s).
    slices : ndarray (T, 2, n)
        Bounds of the data at each grid time.
    diagnostics : FitDiagnostics
    modes : ModeExpansion or None
        The paper's mode expansion when ``method='modes'``.
    """

    base_set: Any
    sign: int
    conjugacy: Conjugacy
    times: FloatArray
    slices: FloatArray
    diagnostics: FitDiagnostics
    modes: ModeExpansion | None = None


@dataclass(frozen=True, eq=False)
class _Tube:
    """Trajectories a fit is made from: data (T, L, n), validation (T, V, n)."""

    model: Model
    data: FloatArray
    valid: FloatArray
    times: FloatArray
    sign: int
    fit_data: FloatArray | None  # explicit region samples instead of the tube


@dataclass(frozen=True, eq=False)
class _Piece:
    """A fitted segment with its grid indices and diagnostics."""

    segment: Segment
    grid: tuple[int, int]
    residual: float
    condition: float
    local_error: float


def degrees(n: int, degree: int | None) -> tuple[int, ...]:
    """The degree ladder of the refinement for n states (``fit.degrees``)."""
    if degree is not None:
        return (degree,)
    return tuple(defaults["fit.degrees"].get(n, defaults["fit.degrees_large"]))


def basis_size(basis: type[Basis], n: int, degree: int) -> int:
    """Number of terms of the basis family for n states at `degree`."""
    return basis.count(n, degree)


def initial_states(S: Any, n_traj: int, rng: np.random.Generator) -> FloatArray:
    """Data initial states: a shell around the boundary, and states inside.

    ``fit.boundary_fraction`` of them lie in the shell, of half-width
    ``fit.shell_margin``.  The shell's width along each normal scales with the set's extent in that
    direction (support function of the ellipsoid inscribed in the bounds),
    so elongated sets get a margin in every coordinate.
    """
    nb = int(defaults["fit.boundary_fraction"] * n_traj)
    Xb = S.sample_boundary(nb, seed=rng)
    normal = S.gradient(Xb)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    lo, hi = S.bounds()
    width = np.sqrt(((0.5 * (hi - lo)) ** 2 * normal ** 2).sum(axis=1, keepdims=True))
    Xb = Xb + normal * (defaults["fit.shell_margin"] * width * rng.uniform(-1.0, 1.0, (nb, 1)))
    return np.vstack([Xb, S.sample(n_traj - nb, seed=rng)])


def time_grid(model: Model, horizon: float) -> FloatArray:
    """Data time grid: ``fit.timepts`` points at least, and per period of the fastest mode."""
    least, per_period = defaults["fit.timepts"]
    omega = float(np.max(np.abs(model.eigenvalues.imag), initial=0.0))
    rate = float(np.max(np.abs(model.eigenvalues)))
    nt = int(max(least, math.ceil(horizon * max(omega, rate) / (2 * math.pi) * per_period) + 1))
    return np.linspace(0.0, horizon, nt)


def fit_tube(model: Model, S: Any, sign: int, horizon: float, options: FitOptions) -> Fit:
    """Sample, flow and fit a tube from S over ``[0, horizon]`` (s).

    Parameters
    ----------
    model : Model
        The system at the fit's parameter value.
    S : Set
        The base set.
    sign : int
        +1 forward, −1 backward.
    horizon : float
        Largest time (s), > 0.
    options : FitOptions
        The estimator's settings.

    Returns
    -------
    Fit
        Its diagnostics say how far it can be trusted; the caller warns.
    """
    n = model.xeq.size
    rng = np.random.default_rng(options.seed)
    ladder = degrees(n, options.degree)
    largest = basis_size(options.basis, n, max(ladder))
    # Sized for the first degree, which most fits stop at: `_refine` adds
    # trajectories when it climbs to a larger basis.
    X0 = initial_states(S, _n_trajectories(options, n, ladder[0]), rng)
    Xv = S.sample_boundary(defaults["fit.n_validation"], seed=rng)
    times = time_grid(model, horizon)
    # The validation trajectories measure the flow map's error and must be
    # accurate.  The fit needs f only at the data states, so the data
    # trajectories need not be.  For a broadcasting field they ride along in
    # the validation's solve all the same: at a few hundred states DOP853's
    # cost is per step, not per state (one solve costs 80 % of two on the
    # quarter car).  A field evaluated state by state costs per state: its
    # data get their own, looser solve.
    rtol, atol = defaults["fit.flow_tolerances"]
    scale = min(1.0, 1e-4 * options.tol / rtol)  # the flow's error far below tol
    tight = (rtol * scale, atol * scale)
    L = X0.shape[0]
    if model.field.broadcasts:
        both = _trajectories(model, np.vstack([X0, Xv]), sign * times, tight, S, horizon,
                             f"data (indices 0-{L - 1}) and validation (indices {L}-"
                             f"{L + Xv.shape[0] - 1}) trajectories")
        data, valid = both[:, :L], both[:, L:]
    else:
        data = _trajectories(model, X0, sign * times, defaults["fit.data_tolerances"], S,
                             horizon)
        valid = _trajectories(model, Xv, sign * times, tight, S, horizon,
                              "validation trajectories")
    # Probe states only see t at a few values: check the states the fit uses.
    model.field.require_autonomous(data[::max(1, times.size // 4), ::8].reshape(-1, n).T)
    region = options.region
    fit_data = None if region is None else region.sample(_n_points(largest), seed=rng)
    tube = _Tube(model, data, valid, times, sign, fit_data)
    conj, info, tube = _refine(tube, S, ladder, options, rng)
    conj = _with_guess_errors(conj, tube)
    data = tube.data
    slices = np.stack([data.min(axis=1), data.max(axis=1)], axis=1)
    allX = data.reshape(-1, n) if fit_data is None else fit_data
    diagnostics = FitDiagnostics(info["degree"], info["n_segments"], info["residual"],
                                 info["condition_number"], info["boundary_error"],
                                 (allX.min(axis=0), allX.max(axis=0)), horizon)
    modes = None
    if options.method == "modes":
        modes = fit_modes(conj.segments[0].ef, S.level, X0, sign, options.order)
    return Fit(S, sign, conj, times, slices, diagnostics, modes)


def _trajectories(model: Model, X0: FloatArray, timepts: FloatArray,
                  tolerances: tuple[float, float], S: Any, horizon: float,
                  what: str = "data trajectories") -> FloatArray:
    """States (T, N, n) of the trajectories from X0 (N, n) at `timepts` (s).

    `what` names them in the error message (whose indices are rows of X0).
    """
    rtol, atol = tolerances
    try:
        return flow(model.field, X0.T, timepts, rtol=rtol, atol=atol).transpose(2, 1, 0)
    except IntegrationError as exc:
        direction = _DIRECTION[1 if timepts[-1] >= timepts[0] else -1]
        raise IntegrationError(f"the {what} of the {direction} fit from "
                               f"{S!r} over t <= {horizon:g} s cannot be integrated (they "
                               "start in the set and in a shell around its boundary, "
                               f"fit.shell_margin): {exc}", exc.t, exc.trajectories) from exc


def _with_guess_errors(conj: Conjugacy, tube: _Tube) -> Conjugacy:
    """The chosen conjugacy with each segment's inverse-guess errors measured.

    On held-out states: the validation states at every ((b − a) // 4)-th grid
    time of the segment ``[times[a], times[b]]``, and at its end.  Only the
    segments the refinement kept are measured, not every candidate.
    """
    n = tube.model.xeq.size
    segments = []
    for seg in conj.segments:
        a, b = (int(k) for k in np.searchsorted(tube.times, [seg.start, seg.stop]))
        picked = sorted({*range(a, b + 1, max(1, (b - a) // 4)), b})
        segments.append(seg.with_guess_error(tube.valid[picked].reshape(-1, n)))
    return dataclasses.replace(conj, segments=tuple(segments))


def _n_trajectories(options: FitOptions, n: int, degree: int) -> int:
    """Data trajectories for a basis of `degree` (``fit.trajectories``, or the user's number)."""
    if options.n_trajectories:
        return options.n_trajectories
    low, high, per_term = defaults["fit.trajectories"]
    return int(min(max(low, per_term * basis_size(options.basis, n, degree)), high))


def _n_points(terms: int) -> int:
    """States of one segment's least squares for a basis of `terms` (``fit.points_per_term``).

    A single number (the setting's former form) is that many per term.
    """
    setting = defaults["fit.points_per_term"]
    if isinstance(setting, numbers.Integral):
        return int(setting) * terms
    many, few, cap = setting
    return int(max(few * terms, min(many * terms, cap)))


def _grown(tube: _Tube, S: Any, count: int, rng: np.random.Generator) -> _Tube:
    """The tube with data trajectories added from new initial states, up to `count`."""
    have = tube.data.shape[1]
    if tube.fit_data is not None or count <= have:
        return tube
    more = _trajectories(tube.model, initial_states(S, count - have, rng),
                         tube.sign * tube.times, defaults["fit.data_tolerances"], S,
                         float(tube.times[-1]))
    return dataclasses.replace(tube, data=np.concatenate([tube.data, more], axis=1))


def _refine(tube: _Tube, S: Any, ladder: tuple[int, ...], options: FitOptions,
            rng: np.random.Generator) -> tuple[Conjugacy, dict[str, Any], _Tube]:
    """Climb the degree ladder on one segment, bisecting the worst segments, until ``tol``.

    At each degree one segment is fitted first.  The horizon is bisected at
    that degree before the next is tried when the next degree's basis is
    more than ``fit.bisect_first_growth`` times larger (two segments cost
    about twice one; degree 3 → 5 at n = 8 costs 7.8× the terms), and always
    at the last degree.  A fixed region admits one segment only.  Each degree
    gets the data trajectories its basis asks for (``fit.trajectories``):
    the tube grows as the ladder climbs.  Returns the best conjugacy, its
    diagnostics and the tube as grown.
    """
    R = set_size(S)
    n = tube.model.xeq.size
    best = None
    for i, deg in enumerate(ladder):
        tube = _grown(tube, S, _n_trajectories(options, n, deg), rng)
        segs = [_fit_segment(tube, 0, tube.times.size - 1, deg, options, rng)]
        here = _assess(tube, segs, S, R, deg)
        if here[1]["boundary_error"] > options.tol and (
                i + 1 == len(ladder) or basis_size(options.basis, n, ladder[i + 1])
                > defaults["fit.bisect_first_growth"] * basis_size(options.basis, n, deg)):
            here = _bisect(tube, S, R, segs, deg, here, options, rng)
        best = _better(best, here)
        if best[1]["boundary_error"] <= options.tol:
            break
    return (*best, tube)


def _bisect(tube: _Tube, S: Any, R: float, segs: list[_Piece], deg: int, best: tuple,
            options: FitOptions, rng: np.random.Generator) -> tuple[Conjugacy, dict[str, Any]]:
    """Bisect the segment with the largest own error until ``tol``, at degree `deg`.

    Stops when three bisections did not gain ``1 − fit.bisection_gain``: more
    will not help.
    """
    history = [best[1]["boundary_error"]]
    gain = defaults["fit.bisection_gain"]
    while (best[1]["boundary_error"] > options.tol and tube.fit_data is None
           and len(segs) < options.max_segments
           and not (len(history) > 3 and history[-1] > gain * history[-4])):
        k = int(np.argmax([sg.local_error for sg in segs]))
        a, b = segs[k].grid
        if b - a < 2:
            break
        m = (a + b) // 2
        segs[k:k + 1] = [_fit_segment(tube, a, m, deg, options, rng),
                         _fit_segment(tube, m, b, deg, options, rng)]
        best = _better(best, _assess(tube, segs, S, R, deg))
        history.append(best[1]["boundary_error"])
    return best


def _fit_segment(tube: _Tube, a: int, b: int, degree: int, options: FitOptions,
                 rng: np.random.Generator) -> _Piece:
    """Fit one segment on the tube's data between grid indices a < b."""
    n = tube.model.xeq.size
    if tube.fit_data is not None:
        X = tube.fit_data
    else:
        X = tube.data[max(a - 1, 0):b + 2].reshape(-1, n)
        most = _n_points(basis_size(options.basis, n, degree))
        if X.shape[0] > most:
            X = X[rng.choice(X.shape[0], most, replace=False)]
    FX = tube.model.field(X.T).T
    hold = rng.random(X.shape[0]) < defaults["fit.holdout"]
    ef, report = fit_eigenfunctions(tube.model.A, tube.model.xeq, X[~hold], FX[~hold],
                                    options.basis.on_data(X, degree),
                                    route=defaults["fit.route"], solver=options.solver)
    cond = report.condition
    seg = Segment.fit(float(tube.times[a]), float(tube.times[b]), ef, X)
    # The segment's own error: validation states at its end mapped back over
    # its length, against their true states at its start, in units of the
    # spread of those states (≈ relative radial error on a ball).
    Y, _, _ = seg.flow(tube.valid[b], -tube.sign * (seg.stop - seg.start))
    spread = tube.valid[a].std(axis=0) + 1e-300
    local = float(np.mean(np.linalg.norm((Y - tube.valid[a]) / spread, axis=1))) / 2
    return _Piece(seg, (a, b), float(np.max(ef.residual(X[hold], FX[hold]))), cond,
                  local if np.isfinite(local) else np.inf)


def _assess(tube: _Tube, pieces: list[_Piece], S: Any, R: float,
            degree: int) -> tuple[Conjugacy, dict[str, Any]]:
    conj = Conjugacy(tube.sign, tuple(p.segment for p in pieces))
    info = {"degree": degree, "n_segments": len(pieces),
            "residual": max(p.residual for p in pieces),
            "condition_number": max(p.condition for p in pieces),
            "boundary_error": _boundary_error(conj, S, tube.valid, tube.times, R)}
    return conj, info


def _better(best: tuple | None, cand: tuple) -> tuple:
    """The fit with the smaller boundary error."""
    if best is None or cand[1]["boundary_error"] < best[1]["boundary_error"]:
        return cand
    return best


def _boundary_error(conj: Conjugacy, S: Any, valid: FloatArray, times: FloatArray,
                    R: float) -> float:
    """Mean relative distance from ∂S of boundary states pulled back from t.

    Boundary states flowed accurately to time t and pulled back by the
    conjugacy should land on ∂S; the distance ``|g|/|∇g|`` of where they land,
    over the set's size R, is what decides membership near the boundary.  The
    largest mean over t at a quarter, half, three quarters and all of the
    horizon is returned; a state that fails to map back counts as R.
    """
    worst = 0.0
    for k in sorted({(times.size - 1) * j // 4 for j in range(1, 5)}):
        X0, ok, _ = conj.pullback(valid[k], times[k])
        dist = np.abs(S.level(X0)) / np.maximum(np.linalg.norm(S.gradient(X0), axis=1), 1e-300)
        dist = np.where(ok & np.isfinite(dist), dist, R)
        worst = max(worst, float(np.mean(dist)) / R)
    return worst


def untrusted_message(d: FitDiagnostics, tol: float, data_extent: FloatArray) -> str | None:
    """The `AccuracyWarning` text for a fit whose boundary error exceeds ``warn_factor·tol``."""
    if d.boundary_error <= defaults["fit.warn_factor"] * tol:
        return None
    return (f"the eigenfunction fit cannot be trusted: mean boundary error "
            f"{d.boundary_error:.2e} of the set's size over t <= {d.horizon:g} s "
            f"(target {tol:.1e}; degree {d.degree}, {d.n_segments} segment(s), PDE residual "
            f"{d.residual:.2e}; the tube reaches |x| up to "
            f"{np.round(data_extent, 3).tolist()}); expect about "
            f"{100 * min(1.0, d.boundary_error / 0.1):.1f} % of the states in a ±5 % shell "
            "around the boundary to be misclassified.  Try a shorter horizon, a smaller set, "
            "a higher degree=, a looser tol=, or another xeq= (see docs/limitations.md)")
