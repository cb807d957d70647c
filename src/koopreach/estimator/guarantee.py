r"""Calibrated outer reachable sets with a stated statistical guarantee.

A Koopman reachable set ``R = {x : L(x) <= 0}`` is an approximation: its
boundary is off the true one by the fit error, in either direction.
`calibrate` turns it into ``C = {x : L(x) <= margin}`` with a guarantee
that holds whatever the fit error, from fresh simulations of the true
system (the scenario approach of Campi & Garatti, SIAM J. Optim. 2008 and,
with discarded draws, J. Optim. Theory Appl. 2011, here with one decision
variable — the level — where it is the distribution-free order-statistics
bound of split conformal prediction):

1. draw ``m`` states ``x0_i`` of the base set, independently of each other
   and of the fit — uniformly on its boundary (``sample="boundary"``, the
   default) or uniformly in it (``sample="uniform"``) — and, for each
   `koopreach.Interval` parameter, ``θ_i`` uniformly in its interval;
2. flow them accurately by the true vector field at ``θ_i``
   (`koopreach.koopman.flow.flow`, DOP853 at rtol `RTOL`): forward over t
   for a forward set, backward over t for a backward set, so that
   ``y_i = s_{±t}^{θ_i}(x0_i)`` is a truly reachable state (forward: reached
   from ``x0_i``; backward: reaching ``x0_i`` of the target at time t);
3. ``margin`` is the ``(k+1)``-th largest of the levels ``L(y_i)``
   (k = `discard`, default 0: the largest).

**Guarantee.**  Let ``V = P(L(y) > margin)`` be the probability that a fresh
state ``y`` drawn as in 1–2 lies outside C (a random variable through the
calibration draws).  If ``m`` and ``k`` satisfy

    Σ_{i=0}^{k} C(m, i) ε^i (1 − ε)^{m−i} <= δ,

then ``P(V > ε) <= δ``: with confidence at least ``1 − δ`` over the
calibration draws, C contains a fresh state drawn the same way with
probability at least ``1 − ε``.  `sample_size` gives the smallest such
``m`` (k = 0: ``m = ⌈ln δ / ln(1 − ε)⌉ ≈ ln(1/δ)/ε``; 13 809 for ε = 10⁻³,
δ = 10⁻⁶).  The bound holds conditionally on the fitted set for every
distribution of the states (ties and atoms only make it conservative);
it needs the ``m`` draws independent of each other and of the fit, which the
separate random stream (`numpy.random.SeedSequence` of ``(seed, 1)``, the
fit using ``seed`` itself) provides, and it treats the DOP853 flow as the
true flow.  It is a statement about the stated distribution of ``y``, not
about every reachable state: a reachable set of measure below ε (under that
distribution) may be missed.
"""

from __future__ import annotations

import contextlib
import math
import numbers
import warnings
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import control as ct
import numpy as np
from numpy.typing import ArrayLike
from scipy.stats import binom

from .._typing import FloatArray, check_count
from .._warnings import AccuracyWarning
from ..koopman.flow import flow
from ..sets.base import Set
from ..sets.shift import LevelShift
from ..systems.dynamics import vector_field
from .parameters import Interval, split_params
from .parametric import UNCONVERGED_QUERY

__all__ = ["CalibratedSet", "LevelShift", "TrueReach", "apply_guarantee", "calibrate",
           "check_guarantee", "sample_size"]


#: Tolerances of the DOP853 flows treated as the true flow.
RTOL = 1e-10
ATOL = 1e-12
#: State components per DOP853 solve: the draws are flowed in batches of
#: ``CHUNK // n`` states.  Fewer, larger solves spend less in the solver's
#: per-step Python work: the 13 809 quarter-car draws of ε = 1e-3, δ = 1e-6
#: calibrated in 0.67-0.86 s in one solve, against 1.0-1.2 s in batches of
#: 4096 states and 1.4-1.5 s of 2048 (best of 3, same process; the stage
#: arrays are 0.4 MB each).
CHUNK = 65536
#: Ways of drawing the base-set states.
SAMPLES = ("boundary", "uniform")
#: Second entry of the seed sequence of calibration draws (the fit uses the seed alone).
STREAM = 1


def check_guarantee(guarantee: Any) -> tuple[float, float]:
    """Validate a ``guarantee=(epsilon, delta)`` argument.

    Parameters
    ----------
    guarantee : pair of float
        ``epsilon``: the largest admissible probability that a fresh state
        lies outside; ``delta``: the largest admissible probability that the
        calibration itself fails.  Both in ``(0, 1)``.

    Returns
    -------
    tuple of float
        ``(epsilon, delta)``.

    Raises
    ------
    ValueError
        If `guarantee` is not a pair of real numbers in ``(0, 1)``.
    """
    try:
        eps, delta = guarantee
    except (TypeError, ValueError):
        raise ValueError(f"guarantee must be a pair (epsilon, delta) of numbers in (0, 1), "
                         f"got {guarantee!r}") from None
    for name, v in (("epsilon", eps), ("delta", delta)):
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not 0.0 < v < 1.0:
            raise ValueError(f"guarantee {name} must be a number in (0, 1), got {v!r} in "
                             f"guarantee={guarantee!r}")
    return float(eps), float(delta)


def _check_discard(discard: Any) -> int:
    if isinstance(discard, bool) or not isinstance(discard, numbers.Integral) or discard < 0:
        raise ValueError(f"discard must be a non-negative integer, got {discard!r}")
    return int(discard)


def sample_size(epsilon: float, delta: float, discard: int = 0) -> int:
    """Smallest number of calibration draws for a guarantee ``(epsilon, delta)``.

    The smallest ``m`` with ``Σ_{i<=k} C(m, i) ε^i (1−ε)^{m−i} <= δ``
    (k = `discard`): the binomial probability that at most k of m draws fall
    in a region of probability ε.

    Parameters
    ----------
    epsilon, delta : float
        In ``(0, 1)``.
    discard : int
        Number k of the largest levels discarded (default 0).

    Returns
    -------
    int
        ``m``; for k = 0, ``⌈ln δ / ln(1 − ε)⌉``.
    """
    eps, delta = check_guarantee((epsilon, delta))
    k = _check_discard(discard)
    lo = max(k + 1, math.ceil(math.log(delta) / math.log1p(-eps)))
    if binom.cdf(k, lo, eps) <= delta:
        return lo
    hi = max(lo + 1, math.ceil(2.0 / eps * (math.log(1.0 / delta) + k)) + k)
    while binom.cdf(k, hi, eps) > delta:  # the 2/ε bound suffices; guard anyway
        hi *= 2
    while hi - lo > 1:  # binom.cdf(k, m, ε) decreases in m: bisection
        mid = (lo + hi) // 2
        if binom.cdf(k, mid, eps) <= delta:
            hi = mid
        else:
            lo = mid
    return hi


@dataclass(frozen=True)
class Draws:
    """Truly reachable states from one set of calibration draws.

    Attributes
    ----------
    initial : ndarray, shape (m, n)
        The base-set states ``x0_i``.
    theta : ndarray, shape (m, k)
        The interval parameters' values ``θ_i`` (columns in `TrueReach.names`).
    states : ndarray, shape (T, m, n)
        Their true images ``s_{±t}^{θ_i}(x0_i)`` at each time.
    """

    initial: FloatArray = field(repr=False)
    theta: FloatArray = field(repr=False)
    states: FloatArray = field(repr=False)


@dataclass(frozen=True, eq=False)
class TrueReach:
    """The true system behind a reachable set: draws truly reachable states.

    Attributes
    ----------
    sys : control.NonlinearIOSystem
    ueq : ndarray, shape (ninputs,)
        Constant input.
    fixed : dict
        Fixed parameter values.
    intervals : dict of Interval
        Uncertain parameters, drawn uniformly.
    base_set : Set
        Initial (forward) or target (backward) set.
    sign : int
        +1 forward, -1 backward.
    """

    sys: ct.NonlinearIOSystem
    ueq: FloatArray
    fixed: dict[str, Any]
    intervals: dict[str, Interval]
    base_set: Set
    sign: int

    @property
    def names(self) -> list[str]:
        """Names of the interval parameters, in the columns of `Draws.theta`."""
        return list(self.intervals)

    def params_at(self, theta: FloatArray) -> dict[str, float]:
        """All parameter values at one draw's ``θ`` (shape (k,))."""
        return {**self.fixed, **{n: float(v) for n, v in zip(self.names, theta, strict=True)}}

    def draw(self, m: int, sample: str, times: FloatArray, rng: np.random.Generator) -> Draws:
        """Draw m truly reachable states at the times (s, >= 0, increasing).

        Parameters
        ----------
        m : int
            Number of draws.
        sample : {'boundary', 'uniform'}
            How the base-set states are drawn (`Set.sample_boundary`, `Set.sample`).
        times : ndarray, shape (T,)
            Times (s), increasing.
        rng : numpy.random.Generator
            The draws' random stream.

        Returns
        -------
        Draws
        """
        S = self.base_set
        X0 = S.sample_boundary(m, seed=rng) if sample == "boundary" else S.sample(m, seed=rng)
        ivs = list(self.intervals.values())
        theta = np.column_stack([iv.at(rng.uniform(size=m)) for iv in ivs]) if ivs \
            else np.zeros((m, 0))
        grid = np.concatenate([[0.0], times]) * self.sign
        step = max(1, CHUNK // X0.shape[1])
        Y = np.concatenate([
            flow(self._field(X0[i:i + step], theta[i:i + step]), X0[i:i + step].T, grid,
                 rtol=RTOL, atol=ATOL) for i in range(0, m, step)], axis=1)
        return Draws(X0, theta, Y.transpose(2, 1, 0)[1:])

    def _field(self, X0: FloatArray, theta: FloatArray) -> Callable[[FloatArray], FloatArray]:
        """The true vector field on (n, m) batches, column j at parameters ``θ_j``."""
        if not self.intervals:
            return vector_field(self.sys, self.ueq, self.fixed)
        m, n = X0.shape
        points = [vector_field(self.sys, self.ueq, self.params_at(th)) for th in theta[:3]]
        batched = self._broadcast_field(m, theta)
        if batched is not None:
            try:
                with np.errstate(all="ignore"):
                    F = batched(X0.T)
                ok = F.shape == (n, m) and all(
                    np.allclose(F[:, j], P(X0[j]), rtol=1e-10, atol=1e-12)
                    for j, P in enumerate(points))
            except Exception:  # any failure of the array-parameter call: loop instead
                ok = False
            if ok:
                return batched
        # Correct but slow: one vector field per draw, evaluated column by column.
        fields = points + [vector_field(self.sys, self.ueq, self.params_at(th))
                           for th in theta[3:]]

        def looped(X: FloatArray) -> FloatArray:
            return np.column_stack([F(X[:, j]) for j, F in enumerate(fields)])

        return looped

    def _broadcast_field(self, m: int, theta: FloatArray
                         ) -> Callable[[FloatArray], FloatArray] | None:
        """The update function called once with array-valued parameters, if it may work."""
        sys = self.sys
        if isinstance(sys, ct.InterconnectedSystem | ct.StateSpace) or sys.updfcn is None:
            return None
        params = {**sys.params, **self.fixed,
                  **{name: theta[:, i] for i, name in enumerate(self.names)}}
        U = np.broadcast_to(self.ueq[:, None], (self.ueq.size, m))
        n = sys.nstates

        def batched(X: FloatArray) -> FloatArray:
            return np.asarray(sys.updfcn(0.0, X, U, params), float).reshape(n, m)

        return batched


def _distribution(S: Set, sample: str) -> str:
    """Words for how base-set states are drawn."""
    if sample == "uniform":
        return f"uniformly (in volume) in {S!r}"
    if S.uniform_boundary:
        return f"uniformly (in surface area) on the boundary of {S!r}"
    return (f"on the boundary of {S!r} by {type(S).__name__}.sample_boundary (Newton "
            "projection of uniform interior states, not uniform in surface area)")


def statement(truth: TrueReach, t: float, *, epsilon: float, delta: float, n_samples: int,
              discard: int, sample: str, subject: str) -> str:
    """The guarantee of a calibration, as one sentence.

    Parameters
    ----------
    truth : TrueReach
        The system, base set and direction.
    t : float
        Time (s).
    epsilon, delta : float
        The guarantee.
    n_samples, discard : int
        The number of calibration draws and of discarded largest scores.
    sample : {'boundary', 'uniform'}
    subject : str
        What holds for the fresh state, e.g. ``"lies in the set"``.

    Returns
    -------
    str
    """
    theta = "" if not truth.intervals else (
        ", with " + ", ".join(f"{n} uniform in [{iv.lo:g}, {iv.hi:g}]"
                              for n, iv in truth.intervals.items()) + " independently")
    if truth.sign > 0:
        state = (f"the state y = s_t(x0) reached at t = {t:g} s from x0 drawn "
                 f"{_distribution(truth.base_set, sample)}{theta}")
    else:
        state = (f"the state y = s_{{-t}}(x0) that reaches x0 at t = {t:g} s, x0 drawn "
                 f"{_distribution(truth.base_set, sample)}{theta}")
    dropped = "none" if discard == 0 else f"the largest {discard}"
    return (f"With confidence at least 1 - {delta:.3g} over the {n_samples} calibration "
            f"draws ({dropped} of their scores discarded), a fresh state drawn "
            f"independently the same way {subject} with probability at least 1 - "
            f"{epsilon:.3g}; the fresh state is {state}, s the true flow (DOP853, rtol "
            f"{RTOL:g}).")


@contextlib.contextmanager
def _calibrated_inner() -> Iterator[None]:
    """Silence an unconverged inner union's per-query warning (`CalibratedSet.level`)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=UNCONVERGED_QUERY, category=AccuracyWarning)
        yield


class CalibratedSet(LevelShift):
    """A calibrated outer reachable set ``{x : level(x) <= margin}``; see the module docstring.

    Made by `calibrate` (or ``forward/backward(..., guarantee=(ε, δ))``).

    Attributes
    ----------
    inner : Set
        The uncalibrated set (a `ReachableSet` or `koopreach.UnionSet`).
    margin : float
        The calibrated level (the inner level's units).
    epsilon, delta : float
        The guarantee: with confidence at least ``1 − delta`` a fresh state
        drawn as stated lies outside with probability at most ``epsilon``.
    n_samples : int
        Number of calibration draws m.
    discard : int
        Number k of largest levels discarded.
    sampling : {'boundary', 'uniform'}
        How the base-set states were drawn (the ``sample`` argument; not
        ``sample``, which is the set's `sample` method).
    statement : str
        The guarantee in one sentence.
    truth : TrueReach
        The true system, for further guarantees (`koopreach.support`).
    draws : Draws
        The calibration draws at this set's time (``states`` of shape (1, m, n)).
    seed : int
        Seed of the calibration stream.
    t, direction, base_set, params, diagnostics
        The inner set's.
    calibration : dict
        ``margin``, ``epsilon``, ``delta``, ``n_samples``, ``discard`` and
        ``sample``, for reports.
    """

    def __init__(self, inner: Set, margin: float, *, epsilon: float, delta: float,
                 discard: int, sample: str, truth: TrueReach, draws: Draws,
                 seed: int) -> None:
        super().__init__(inner, margin)
        self.epsilon, self.delta = check_guarantee((epsilon, delta))
        self.discard = _check_discard(discard)
        self.sampling = sample
        self.truth = truth
        self.draws = draws
        self.seed = seed
        self.n_samples = draws.initial.shape[0]
        self.t = float(inner.t)
        self.direction = inner.direction
        self.base_set = inner.base_set
        self.params = dict(getattr(inner, "params", {}) or {})
        self.statement = statement(truth, self.t, epsilon=self.epsilon, delta=self.delta,
                                   n_samples=self.n_samples, discard=self.discard,
                                   sample=sample, subject="lies in this set")
        self.diagnostics = getattr(inner, "diagnostics", None)
        self.calibration = {"margin": self.margin, "epsilon": self.epsilon,
                            "delta": self.delta, "n_samples": self.n_samples,
                            "discard": self.discard, "sample": sample}

    def __repr__(self) -> str:
        return (f"CalibratedSet({self.inner!r}, margin={self.margin:.3g}, "
                f"guarantee=({self.epsilon:g}, {self.delta:g}), sample={self.sampling!r})")

    def level(self, X: ArrayLike) -> FloatArray:
        """Evaluate the inner level minus the margin; see `LevelShift.level`.

        An inner union whose grid did not converge warns at every query that
        its answers may be misclassified; the calibration's margin covers
        that error, so that warning is not repeated here.
        """
        with _calibrated_inner():
            return super().level(X)

    def level_and_gradient(self, X: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Both from the inner set's; see `level`."""
        with _calibrated_inner():
            return super().level_and_gradient(X)

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Return the shifted inner bounds (`LevelShift.bounds`) grown to hold every draw."""
        lo, hi = super().bounds()
        Y = self.draws.states[0]
        return np.minimum(lo, Y.min(axis=0)), np.maximum(hi, Y.max(axis=0))

    def truly_reachable(self, m: int, seed: int = 0) -> Draws:
        """Draws of truly reachable states at this set's time, as calibrated.

        The first ``min(m, n_samples)`` are the calibration draws; more are
        drawn on a further independent stream (``(seed, STREAM, 1 + seed)``
        of the calibration seed).

        Parameters
        ----------
        m : int
            Number of states.
        seed : int
            Selects the further stream (default 0).

        Returns
        -------
        Draws
        """
        d = self.draws
        if m <= self.n_samples:
            return Draws(d.initial[:m], d.theta[:m], d.states[:, :m])
        rng = np.random.default_rng([self.seed, STREAM, 1 + check_count(seed, "seed")])
        more = self.truth.draw(m - self.n_samples, self.sampling, np.array([self.t]), rng)
        return Draws(np.vstack([d.initial, more.initial]), np.vstack([d.theta, more.theta]),
                     np.concatenate([d.states, more.states], axis=1))


def _truth(reach: Any, S: Set) -> TrueReach:
    """The true system behind a reachable set or union made by `reach`."""
    if not isinstance(getattr(S, "base_set", None), Set) or getattr(S, "t", None) is None \
            or getattr(S, "direction", None) not in ("forward", "backward"):
        raise TypeError(f"can only calibrate reachable sets (ReachableSet or UnionSet at one "
                        f"time) of a KoopmanReach, got {S!r}")
    fixed, intervals = split_params(getattr(S, "params", None) or reach.params)
    ueq = np.zeros(reach.sys.ninputs) if reach.ueq is None else np.asarray(reach.ueq, float)
    sign = 1 if S.direction == "forward" else -1
    return TrueReach(reach.sys, ueq, fixed, intervals, S.base_set, sign)


def calibrate(reach: Any, sets: Set | Sequence[Set], *, epsilon: float, delta: float,
              sample: str = "boundary", discard: int = 0, seed: int | None = None
              ) -> CalibratedSet | list[CalibratedSet]:
    """Calibrated outer sets ``{level <= margin}`` with the guarantee of the module docstring.

    All the sets are calibrated from one set of draws flowed once to all
    their times; each set's guarantee holds on its own (for all of them at
    once, with confidence ``1 − T·delta`` for T sets, by the union bound).

    Parameters
    ----------
    reach : KoopmanReach
        The object that made the sets (its system, input and parameters are
        the truth).
    sets : ReachableSet or UnionSet, or a sequence of them
        Reachable sets of one base set, direction and parameters, e.g. the
        list from ``reach.forward(S0, [0.1, 0.3, 0.5])``.
    epsilon, delta : float
        The guarantee, in ``(0, 1)``.
    sample : {'boundary', 'uniform'}
        Draw the base-set states on its boundary (default) or in it.
    discard : int
        Number k of the largest levels discarded (default 0); a larger k
        needs more draws (`sample_size`) but tolerates k outliers.
    seed : int, optional
        Seed of the calibration draws; default ``reach.seed``.  The draws
        use the stream ``SeedSequence((seed, 1))``, independent of the fit's
        ``default_rng(reach.seed)``.

    Returns
    -------
    CalibratedSet, or a list of them for a sequence.

    Raises
    ------
    TypeError
        If `reach` is not a `KoopmanReach` or a set is not a reachable set.
    ValueError
        If the guarantee, `sample` or `discard` is invalid, or the sets do
        not share their base set, direction and parameters.
    """
    if not (hasattr(reach, "sys") and callable(getattr(reach, "forward", None))):
        raise TypeError(f"reach must be a koopreach.KoopmanReach, got {type(reach).__name__}")
    eps, delta = check_guarantee((epsilon, delta))
    if sample not in SAMPLES:
        raise ValueError(f"sample must be one of {SAMPLES}, got {sample!r}")
    k = _check_discard(discard)
    seed = reach.seed if seed is None else seed
    seed = check_count(seed, "seed")
    single = isinstance(sets, Set)
    group = [sets] if single else list(sets)
    if not group:
        raise ValueError("sets must not be empty")
    truths = [_truth(reach, S) for S in group]
    first = truths[0]
    for S, tr in zip(group, truths, strict=True):
        if not (tr.base_set == first.base_set and tr.sign == first.sign
                and _same(tr.fixed, first.fixed) and tr.intervals == first.intervals):
            raise ValueError(f"the sets must share base set, direction and parameters; {S!r} "
                             f"differs from {group[0]!r}")
    m = sample_size(eps, delta, k)
    times = np.unique([float(S.t) for S in group])
    draws = first.draw(m, sample, times, np.random.default_rng([int(seed), STREAM]))
    out = []
    for S in group:
        i = int(np.searchsorted(times, float(S.t)))
        own = Draws(draws.initial, draws.theta, draws.states[i:i + 1])
        out.append(CalibratedSet(S, _margin(S, own.states[0], k), epsilon=eps, delta=delta,
                                 discard=k, sample=sample, truth=first, draws=own,
                                 seed=int(seed)))
    return out[0] if single else out


def _same(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    return a.keys() == b.keys() and all(float(a[n]) == float(b[n]) for n in a)


def _margin(S: Set, Y: FloatArray, k: int) -> float:
    """The (k+1)-th largest level of S at the true states Y; non-finite levels count as +inf."""
    with warnings.catch_warnings():
        # States whose inverse fails are scored +inf below, which is what the
        # warning would say; it is replaced by the warning on an infinite margin.
        warnings.simplefilter("ignore", AccuracyWarning)
        L = S.level(Y)
    L = np.where(np.isfinite(L), L, np.inf)
    margin = float(np.partition(L, L.size - 1 - k)[L.size - 1 - k])
    if not math.isfinite(margin):
        warnings.warn(f"calibration of {S!r}: more than {k} of {L.size} true reachable states "
                      "have no finite level (the fit's inverse failed on them), so the "
                      "calibrated set is the whole space.  Try a shorter horizon, a smaller "
                      "set, discard= or a higher degree= (see docs/limitations.md)",
                      AccuracyWarning, stacklevel=3)
    return margin


def apply_guarantee(reach: Any, sets: list[Set], guarantee: Any) -> list[Set]:
    """The plumbing of ``forward/backward(..., guarantee=...)``: calibrate the query's sets.

    Parameters
    ----------
    reach : KoopmanReach
        The querying object.
    sets : list of Set
        The query's sets (one per time).
    guarantee : pair of float or None
        ``(epsilon, delta)``; None returns `sets` unchanged.

    Returns
    -------
    list of Set
        `CalibratedSet` objects (default options of `calibrate`), or `sets`.
    """
    if guarantee is None:
        return sets
    eps, delta = check_guarantee(guarantee)
    return calibrate(reach, sets, epsilon=eps, delta=delta)

