r"""`ReachableSet`: a forward or backward reachable set as a level set.

For a base set ``S = {x : g(x) <= 0}`` (paper Section 4) the backward
reachable set at time t is ``{x : g(s_t(x)) <= 0}`` (eq. 15) and the forward
one ``{x : g(s_{−t}(x)) <= 0}`` (eq. 16).  The flow map comes from the
fitted conjugacy, so the level is ``g(Φ⁻¹(e^{∓Λt} Φ(x)))`` — g is never
truncated — or, with ``method="modes"``, the paper's Koopman-mode expansion.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import control as ct
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import minimize

from .._blas import one_blas_thread
from .._typing import FloatArray, SeedLike, as_rng, check_count
from .._warnings import AccuracyWarning
from ..config import defaults
from ..koopman.conjugacy import CHUNK_ROWS, Pullback, Settle
from ..koopman.guess import PullbackGuess
from ..sets.base import ProjectedSet, Set
from ..sets.shift import LevelShift
from ..sets.support import Output, best_starts, size
from .fitting import Fit, initial_states
from .records import fit_from_record, fit_record

__all__ = ["ReachableSet"]

#: Largest batch of proposals of `ReachableSet.sample` (bounds its memory).
_MAX_PROPOSALS = 2**17
#: Pairs per basis term that a `PullbackGuess` is fitted on, and checked on.
_GUESS_PAIRS = (16, 8)


def _every_row(X0: FloatArray) -> NDArray[np.bool_]:
    """Every pre-image's chain is fold-checked (`ReachableSet.pullback`'s ``trusted_only``)."""
    return np.ones(X0.shape[0], bool)


class ReachableSet(Set):
    """A forward or backward reachable set ``{x : level(x) <= 0}``.

    Obtained from `KoopmanReach.forward` or `KoopmanReach.backward`.  It is a
    `koopreach.Set` (sampling, containment, support, projection), so it can
    be the initial or target set of another query.

    What it promises: membership is decided by the fitted flow map, whose
    validated boundary error (`diagnostics.boundary_error`, the mean distance
    from the base set's boundary of accurately flowed boundary states pulled
    back, relative to the set's size) is at most ``tol``, or at most
    ``fit.warn_factor·tol`` (4·tol) where the refinement could not reach
    ``tol``; states misclassified by such a set lie within about that
    distance of the true boundary.  Above that it is `untrusted`: an
    `AccuracyWarning` says so whenever such a set is made (a fit reused by
    later queries included) and whenever it is loaded.  It is not an outer
    approximation: ask for ``guarantee=`` for one.

    Attributes
    ----------
    base_set : Set
        The initial (forward) or target (backward) set.
    t : float
        Time (s).
    direction : {'forward', 'backward'}
    method : {'flow', 'modes'}
    params : dict
        The parameter values it was computed for.
    diagnostics : FitDiagnostics
        The diagnostics of the fit behind it.
    untrusted : str or None
        The `AccuracyWarning` text of a fit whose boundary error exceeds
        ``fit.warn_factor·tol``: its answers cannot be trusted.  None
        otherwise.
    """

    def __init__(self, fit: Fit, t: float, method: str, params: Mapping[str, float],
                 state_labels: tuple[str, ...] | None = None,
                 state_units: tuple[str, ...] | None = None, *,
                 untrusted: str | None = None) -> None:
        self._fit = fit
        self.base_set = fit.base_set
        self.t = float(t)
        self.direction = "forward" if fit.sign > 0 else "backward"
        self.method = method
        self.params = dict(params)
        self.diagnostics = fit.diagnostics
        self.untrusted = untrusted
        self._labels = state_labels
        self._units = state_units
        self._projections: dict[tuple, ProjectedSet] = {}

    def __repr__(self) -> str:
        params = f", params={self.params!r}" if self.params else ""
        return (f"ReachableSet({self.direction}, t={self.t:g}, base_set={self.base_set!r}, "
                f"method={self.method!r}{params})")

    @property
    def ndim(self) -> int:
        """State dimension."""
        return self.base_set.ndim

    @property
    def state_labels(self) -> tuple[str, ...] | None:
        """The system's state names."""
        return self._labels

    @property
    def state_units(self) -> tuple[str, ...] | None:
        """The states' units, where the system declares them."""
        return self._units

    @property
    def fit(self) -> Fit:
        """The immutable fit behind this set."""
        return self._fit

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Box around the set: the data trajectories' extent at time t, padded.

        A sample's extent (``query.bounds_pad`` of it on each side), not a
        bound: it can miss a sliver of the set (docs/limitations.md).
        """
        times, slices = self._fit.times, self._fit.slices
        k = np.searchsorted(times, self.t)
        ks = sorted({max(k - 1, 0), min(k, times.size - 1)})
        lo = slices[ks, 0].min(axis=0)
        hi = slices[ks, 1].max(axis=0)
        pad = defaults["query.bounds_pad"] * (hi - lo)
        return lo - pad, hi + pad

    def projection(self, dims: Sequence[int | str]) -> ProjectedSet:
        """Project the set onto `dims`; see `Set.projection`.

        A reachable set does not change, so its projection onto given
        coordinates is made once and kept (for its `bounds`, which follow
        ``query.bounds_pad``): its anchors and curves
        (`ProjectedSet.contour`) serve every later plot of the set.  The
        kept projections are not pickled.
        """
        dims = self.dims_of(dims)
        key = (dims, *(b.tobytes() for b in self.bounds()))
        if key not in self._projections:
            self._projections[key] = super().projection(dims)
        return self._projections[key]

    def __getstate__(self) -> dict[str, Any]:
        state = {**self.__dict__, "_projections": {}}
        for derived in ("_guess", "_queried"):  # refitted by later queries
            state.pop(derived, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update({"_projections": {}, **state})  # older pickles have none

    def pullback(self, X: ArrayLike, jacobian: bool = False, *,
                 trusted_only: bool = False) -> tuple[FloatArray, ...]:
        """States of the base set's time that flow to (or from) X.

        Returns ``(X0, ok)``: X0 (N, n) the image of X under ``s_{−t}``
        (forward) or ``s_t`` (backward); ok marks rows whose Newton solve
        converged inside the fitted region and, for X0 in the base set (for
        every row with ``trusted_only=True``), whose chain passed only where
        the fit was validated; a row whose chain folded (docs/method.md §4,
        "Folds") has X0 NaN and is not ok.  With ``jacobian=True``,
        ``(X0, ok, J)`` with J (N, n, n) the derivative ``∂X0/∂X``.

        ``trusted_only`` is for callers that combine the pre-images of ok
        rows (`ParametricUnion`): every chain is checked for folds (two
        folded pre-images outside the base set can interpolate to one inside
        it; one evaluation of each segment's inverse guess per row), and a
        row outside a segment's fitted region, never ok, is not solved
        (NaN) instead of being extrapolated by Newton's method.
        """
        X = self._check_points(X)
        inside = _every_row if trusted_only else self._inside
        p = self._fit.conjugacy.trace(X, self.t, jacobian=jacobian, inside=inside,
                                      region_only=trusted_only)
        X0 = p.states
        X0[p.folded] = np.nan  # a union interpolating pre-images must not see them inside
        return (X0, p.ok, p.jacobian) if jacobian else (X0, p.ok)

    def pushforward(self, X0: ArrayLike) -> tuple[FloatArray, np.ndarray]:
        """Images at this set's time of base-set states X0 (N, n).

        ``s_t(X0)`` (forward) or ``s_{−t}(X0)`` (backward) through the fitted
        conjugacy; the boundary of the base set maps onto this set's
        boundary.  Returns ``(X, ok)`` as `pullback`.
        """
        X0 = self._check_points(X0)
        return self._fit.conjugacy.pushforward(X0, self.t)

    def level(self, X: ArrayLike) -> FloatArray:
        """Level function, <= 0 inside, for states X (N, n).

        The level is NaN (outside) where the state is outside by a test
        that gives no value: where its pull-back leaves the region the data
        trajectories start from (a segment's start box, `Conjugacy.trace`;
        far states, without a warning: the data cover the tube), and where
        the fitted pre-image lies in the base set but its chain passed where
        the eigenfunctions fold (docs/method.md §4, "Folds"; with an
        `AccuracyWarning`); with ``method='modes'``, where the expansion
        says inside but the state's pre-image leaves the region the modes
        were fitted on.
        """
        X = self._check_points(X)
        if self.method == "modes":
            # A state whose pre-image leaves the modes' fitted region is not
            # reachable (the data cover the tube): an "inside" value there is
            # the expansion's extrapolation (43 % false "inside" far away), so
            # it becomes NaN, outside; values saying "outside" are kept.
            g, trusted = self._fit.modes.evaluate(X, self.t)
            return np.where(trusted | (g > 0), g, np.nan)
        return self._answer(X, self._fit.conjugacy.trace(X, self.t, inside=self._inside))

    def contains(self, X: ArrayLike) -> NDArray[np.bool_]:
        """Test membership, ``level(x) <= 0``, deciding most states without Newton's method.

        The pre-image's inverse guess lies within the segment's
        `Segment.guess_error` of the polished pre-image, as measured on
        held-out states.  A state whose guess has a base-set level farther
        from 0 than `Set.level_slack` over ``query.guess_safety`` (10) times
        that error has the sign of the polished level, and is decided without
        polishing; only the others are polished.  So the answer is
        ``level(X) <= 0`` wherever the guess error stays within ten times the
        held-out one.  An "inside" guess must also map back onto its target
        as closely as on held-out states (the guess may extrapolate far from
        the data), and every inside answer's chain is checked for folds of
        Φ; a state that folds is outside, with an `AccuracyWarning`
        (docs/method.md §4).  Base sets without a `level_slack` polish every
        state; ``method='modes'`` evaluates `level`.

        Once its queries reach ``query.pullback_guess`` (20) states per pair
        of a `PullbackGuess` (24 pairs per basis term: 60 480 states at
        degree 5 in four states, in one query or several) the set fits its
        pull-back at t as one polynomial and keeps it: the states inside
        its box are decided by the same rule from that one evaluation, with
        its own held-out error, instead of from Φ and the inverse guess;
        only the others take the route above (docs/method.md, "One
        polynomial for a large query"; its inside decisions are checked by
        the guess's forward map).  Both routes give ``level(X) <= 0``
        wherever their errors stay within ten times the measured ones, so a
        state's answer changes when the guess is fitted only where one of
        them does not (or where Newton's method itself did not converge).

        Parameters
        ----------
        X : array_like, shape (N, ndim) or (ndim,)
            States, one per row.

        Returns
        -------
        ndarray of bool, shape (N,)
        """
        X = self._check_points(X)
        if self.method == "modes":
            return self.level(X) <= 0.0
        settle = self._settle()
        guess = None if settle is None else self._pullback_guess(X.shape[0], settle)
        if guess is None:
            p = self._fit.conjugacy.trace(X, self.t, settle=settle, inside=self._inside)
            return self._answer(X, p) <= 0.0
        # A decided row is trusted (ok): its state lies in the pairs' box,
        # and the guess's sign is far from the boundary next to its error;
        # an "inside" guess is also verified (see `PullbackGuess`).
        g, ok = np.empty(X.shape[0]), np.ones(X.shape[0], bool)
        rest = np.ones(X.shape[0], bool)
        with one_blas_thread():  # once, not per polynomial evaluation
            for a in range(0, X.shape[0], CHUNK_ROWS):  # temporaries of a chunk, as `trace`'s
                part = X[a:a + CHUNK_ROWS]
                X0, boxed = guess(part)
                rows = np.flatnonzero(boxed)
                decided, inside = settle(X0[rows], guess.error)
                check = np.flatnonzero(decided & inside)
                decided[check] = guess.verified(part[rows[check]], X0[rows[check]])
                done = rows[decided]
                g[a + done], rest[a + done] = self._base_level(X0[done]), False
        p = self._fit.conjugacy.trace(X[rest], self.t, settle=settle, inside=self._inside)
        folded = np.zeros(X.shape[0], bool)
        g[rest], ok[rest], folded[rest] = self._base_level(p.states), p.ok, p.folded
        return self._finish(X, g, ok, folded, stacklevel=3) <= 0.0

    def _settle(self) -> Settle | None:
        """``contains``'s rule: rows decided from pre-images known to within a radius.

        ``settle(Y, radius)`` gives the rows of pre-images Y whose base-set
        level is farther from 0 than `Set.level_slack` of ``query.guess_safety``
        times the radius, and which of them are inside; None without a slack
        (or with the safety 0): every row is polished.
        """
        safety = float(defaults["query.guess_safety"])
        base = self.base_set
        if not (safety > 0 and base.level_slack(np.zeros((0, base.ndim)), 0.0) is not None):
            return None

        def settle(Y: FloatArray, radius: float) -> tuple[NDArray, NDArray]:
            # NaN guesses are polished; huge ones (far states) overflow to inf.
            with np.errstate(invalid="ignore", over="ignore"):
                g = base.level(Y)
                return np.abs(g) > base.level_slack(Y, safety * radius), g <= 0.0

        return settle

    def _pullback_guess(self, n_states: int, settle: Settle) -> PullbackGuess | None:
        """The set's `PullbackGuess` for a query of `n_states` states, or None.

        Fitted once the set's queries (this one included) reach
        ``query.pullback_guess`` states per pair it is fitted and checked on
        (`_GUESS_PAIRS` per basis term, each pushed forward by Newton's
        method), so that it pays for itself; then kept while the setting is
        above 0.  Its degree is the one of least expected cost
        (`PullbackGuess.cheapest`), at most the conjugacy's.  None before
        then, at t = 0 (no map to guess), and for good when its fit failed or
        it would `settle` fewer than half of its held-out states.
        """
        per_pair = defaults["query.pullback_guess"]
        segments = [seg for seg in self._fit.conjugacy.segments if seg.start < self.t]
        if per_pair <= 0 or not segments:
            return None
        if "_guess" in self.__dict__:
            return self._guess
        self._queried = self.__dict__.get("_queried", 0) + n_states
        terms = max(seg.ef.basis.size for seg in segments)
        n_fit, n_held = (k * terms for k in _GUESS_PAIRS)
        if self._queried < per_pair * (n_fit + n_held):
            return None
        rng = np.random.default_rng(0)  # the same guess for the same set
        pairs, held = (self._pairs(initial_states(self.base_set, k, rng)) for k in (n_fit, n_held))
        guess = None
        if min(len(pairs[0]) / n_fit, len(held[0]) / n_held) >= 0.5:
            guess = PullbackGuess.cheapest(type(segments[0].ef.basis),
                                           max(seg.ef.basis.degree for seg in segments),
                                           pairs, held, lambda G, e: settle(G, e)[0])
        self._guess = guess
        return guess

    def _pairs(self, X0: FloatArray) -> tuple[FloatArray, FloatArray]:
        """States at t of base-set states X0 and their pre-images, rows that mapped only."""
        X, ok = self._fit.conjugacy.pushforward(X0, self.t)
        return X[ok], X0[ok]

    def gradient(self, X: ArrayLike) -> FloatArray:
        """Gradient of `level` (N, n), by the chain rule through the flow map."""
        X = self._check_points(X)
        if self.method == "modes":
            return self._fit.modes.gradient(X, self.t)
        return self._pulled_gradient(X)[1]

    def level_and_gradient(self, X: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """`level` and `gradient` from one pullback (the one `gradient` makes)."""
        X = self._check_points(X)
        if self.method == "modes":
            return super().level_and_gradient(X)
        p, G = self._pulled_gradient(X)
        return self._answer(X, p), G

    def _pulled_gradient(self, X: FloatArray) -> tuple[Pullback, FloatArray]:
        """The pull-back of X, and ∇g = ∇g_S(X0)ᵀ ∂X0/∂X (chain rule)."""
        p = self._fit.conjugacy.trace(X, self.t, jacobian=True, inside=self._inside)
        return p, np.einsum("ki,kij->kj", self.base_set.gradient(p.states), p.jacobian)

    def _inside(self, X0: FloatArray) -> NDArray[np.bool_]:
        """Pre-images in the base set: their chains are checked for folds (`Conjugacy.trace`)."""
        return self._base_level(X0) <= 0.0

    def _answer(self, X: FloatArray, p: Pullback) -> FloatArray:
        """The level of states X from their pull-back p; see `_finish`."""
        return self._finish(X, self._base_level(p.states), p.ok, p.folded)

    def _base_level(self, X0: FloatArray) -> FloatArray:
        """The base set's level at pre-images X0, overflow to inf (outside) without a warning.

        The pre-images of far states can be huge.
        """
        with np.errstate(over="ignore", invalid="ignore"):
            return self.base_set.level(X0)

    def _finish(self, X: FloatArray, g: FloatArray, ok: np.ndarray, folded: np.ndarray,
                stacklevel: int = 4) -> FloatArray:
        """Levels g of states X, NaN (outside) where they folded; warns at the user's call.

        `stacklevel` is the user's frame counted from this one (3 when a
        query calls it, 4 through `_answer`); `_check_trust` adds its own.
        """
        g[folded] = np.nan
        self._check_trust(X, g, ok, folded, stacklevel + 1)
        return g

    def sample(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """Draw states uniformly from the set, by rejection from the flow map's images.

        Uniform base-set states x0 pushed forward have the density
        ``q(x) = |det ∂s⁻¹/∂x| / vol(S0)`` on the set (change of variables);
        a proposal is kept with probability ``w/w̄``, ``w = 1/|det ∂s⁻¹/∂x|``,
        which makes the kept states uniform.  The bound ``w̄`` is the
        largest ``w`` of a pilot batch of ``max(4n, 1024)`` proposals, raised
        by 25 %; the draw is exactly uniform where it holds (a state whose
        ``w`` exceeds it raises the bound, and the batch is redrawn).
        Proposals whose flow map failed are dropped.  The base set's own
        `sample` must be uniform (true for `Ball`, `Box`, `Ellipsoid` and
        rejection samplers).  With ``method='modes'`` the set is sampled by
        rejection in `bounds` instead (its level is not a flow map's).

        Parameters
        ----------
        n : int
            Number of states, ``>= 0``.
        seed : int, numpy.random.Generator or None
            Seed of the draws.

        Returns
        -------
        ndarray, shape (n, ndim)
        """
        n = check_count(n)
        if self.method == "modes":
            return super().sample(n, seed=seed)
        return self._image_sample(n, self.base_set, seed)

    def sample_shifted(self, n: int, margin: float, seed: SeedLike = 0) -> FloatArray | None:
        """States uniform in ``{level <= margin}``: images of the base set's ``{g <= margin}``.

        As `sample`, from `LevelShift` ``(base_set, margin)``'s uniform
        samples; None with ``method='modes'`` (its level is not a flow map's).
        """
        n = check_count(n)
        if self.method == "modes":
            return None
        return self._image_sample(n, LevelShift(self.base_set, margin), seed)

    def _image_sample(self, n: int, base: Set, seed: SeedLike) -> FloatArray:
        """n states uniform in the image of `base` under the flow map (see `sample`)."""
        if n == 0:
            return np.empty((0, self.ndim))
        rng = as_rng(seed)

        def propose(m: int) -> tuple[FloatArray, FloatArray]:
            X, ok = self.pushforward(base.sample(m, seed=rng))
            X = X[ok]
            _, ok2, J = self._fit.conjugacy.pullback(X, self.t, jacobian=True)
            with np.errstate(all="ignore"):
                w = 1.0 / np.abs(np.linalg.det(J))
            keep = ok2 & np.isfinite(w)
            return X[keep], w[keep]

        X, w = propose(max(4 * n, 1024))
        if len(X) == 0:
            raise RuntimeError(f"the flow map of {self!r} failed on every proposal")
        bound = 1.25 * w.max()
        chunks, count = [], 0
        while count < n:
            if w.max() > bound:  # the pilot's bound was too low: raise it, redraw
                bound, chunks, count = 1.25 * w.max(), [], 0
            kept = X[rng.random(len(X)) * bound < w]
            chunks.append(kept)
            count += len(kept)
            if count < n:
                X, w = propose(int(min(_MAX_PROPOSALS, max(1024, 1.2 * (n - count) * bound
                                                               / w.mean()))))
        return np.concatenate(chunks)[:n]

    def boundary_points(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """The base set's boundary samples pushed forward (rows that failed dropped)."""
        X, ok = self.pushforward(self.base_set.sample_boundary(n, seed=seed))
        return X[ok]

    def anchor_points(self, n: int, seed: SeedLike = 0) -> FloatArray:
        """Images of interior and boundary samples of the base set (rows that failed dropped)."""
        rng = as_rng(seed)
        base = self.base_set
        X0 = np.vstack([base.sample(n - n // 2, seed=rng), base.sample_boundary(n // 2, seed=rng)])
        X, ok = self.pushforward(X0)
        return X[ok & np.all(np.isfinite(X), axis=1)]

    def maximize(self, out: Output) -> tuple[float, FloatArray]:
        """The largest output over the set, searched over the base set through the flow map.

        The output of ``s(x0)`` is maximized over x0 in the base set (over its
        boundary for a linear output, where the maximum is attained, since the
        flow maps the base set's boundary onto this set's; over boundary and
        interior samples for a callable one): the best of
        ``support.n_candidates`` samples, refined by SLSQP (central-difference
        derivatives of the flow map) from the best ``support.n_starts``
        samples kept apart.  A lower bound of the fitted set's support; a
        local search cannot exclude a narrower maximum elsewhere.
        """
        return self._image_maximum(out, self.base_set)

    def maximize_shifted(self, out: Output, margin: float) -> tuple[float, FloatArray]:
        """Over ``{level <= margin}``: the image of the base set's ``{g <= margin}``."""
        return self._image_maximum(out, LevelShift(self.base_set, margin))

    def _image_maximum(self, out: Output, base: Set) -> tuple[float, FloatArray]:
        X0 = base.sample_boundary(defaults["support.n_candidates"], seed=0)
        if not out.linear:
            X0 = np.vstack([X0, base.sample(defaults["support.n_candidates"], seed=1)])
        X, ok = self.pushforward(X0)
        X0, X = X0[ok], X[ok]
        if len(X) == 0:
            raise RuntimeError(f"the flow map of {self!r} failed on every boundary sample")
        values = out(X)
        best = int(np.argmax(values))
        value, state = float(values[best]), X[best]
        step = defaults["support.fd_step"] * size(base)
        n = base.ndim

        def objective(x0: FloatArray) -> tuple[float, FloatArray]:
            """``-out(s(x0))`` and its central-difference gradient, in one pushforward."""
            P = np.vstack([x0, x0 + step * np.eye(n), x0 - step * np.eye(n)])
            Y = out(self.pushforward(P)[0])
            return -Y[0], -(Y[1:n + 1] - Y[n + 1:]) / (2 * step)

        for x0 in best_starts(X0, values, size(base)):
            res = minimize(objective, x0, jac=True, method="SLSQP",
                           options={"ftol": 1e-12, "maxiter": 100},
                           **base.optimizer_constraints())
            Y, ok1 = self.pushforward(res.x)
            if ok1[0] and base.level(res.x)[0] <= 1e-9 and float(out(Y)[0]) > value:
                value, state = float(out(Y)[0]), Y[0]
        return value, state

    def to_record(self, prefix: str, arrays: dict[str, FloatArray]) -> dict[str, Any]:
        """The fitted flow map and base set for `Set.save`; see `Set.to_record`."""
        return {"kind": "ReachableSet", "t": self.t, "method": self.method,
                "params": {k: float(v) for k, v in self.params.items()},
                "state_labels": self.state_labels,
                "state_units": self.state_units,
                "untrusted": self.untrusted,
                "fit": fit_record(self._fit, f"{prefix}.fit", arrays),
                "base": self.base_set.to_record(f"{prefix}.base", arrays)}

    @classmethod
    def from_record(cls, meta: dict[str, Any], prefix: str, arrays: Any,
                    load: Any) -> ReachableSet:
        """Rebuild from `to_record`'s output; see `Set.from_record`.

        An `untrusted` set says so again, with an `AccuracyWarning` (files
        written before sets recorded it load as trusted).
        """
        base = load(meta["base"], f"{prefix}.base", arrays)
        fit = fit_from_record(meta["fit"], f"{prefix}.fit", arrays, base)
        labels, units = meta["state_labels"], meta["state_units"]
        untrusted = meta.get("untrusted")
        if untrusted:
            warnings.warn(f"a loaded {('forward' if fit.sign > 0 else 'backward')} set "
                          f"(t={float(meta['t']):g}): {untrusted}", AccuracyWarning,
                          stacklevel=4)
        return cls(fit, meta["t"], meta["method"], meta["params"],
                   None if labels is None else tuple(labels),
                   None if units is None else tuple(units), untrusted=untrusted)

    def plot(self, *args: Any, **kwargs: Any) -> ct.ControlPlot:
        """Plot this set's projection; see `koopreach.reachable_set_plot`.

        Returns
        -------
        control.ControlPlot
        """
        # The one upward import of the package, as python-control's
        # TimeResponseData.plot: plotting builds on the sets, not the reverse.
        from ..plot import reachable_set_plot

        return reachable_set_plot(self, *args, **kwargs)

    def _check_trust(self, X: FloatArray, g: FloatArray, ok: np.ndarray,
                     folded: np.ndarray, stacklevel: int) -> None:
        if folded.any():
            warnings.warn(
                f"{int(folded.sum())} of {X.shape[0]} query states have a fitted pre-image in "
                f"the base set but pass where the eigenfunctions of the {self.direction} set "
                f"(t={self.t:g}) were not validated (they fold there, mapping as states of "
                "the data do); they are taken as outside, which holds where the data "
                "trajectories cover the tube.  Query closer to the set, or refit with a "
                "shorter horizon (see docs/limitations.md)", AccuracyWarning,
                stacklevel=stacklevel)
        bad = self._untrusted_near(X, g, ok)
        if bad.any():
            inside = int(np.sum(g[bad] <= 0.0))
            warnings.warn(
                f"{int(bad.sum())} of {X.shape[0]} query states at or near the "
                f"{self.direction} set (t={self.t:g}) left the fitted region or the "
                "eigenfunction inverse did not converge; their level values are "
                f"extrapolated, and their answers ({inside} inside, "
                f"{int(bad.sum()) - inside} outside) may be wrong either way.  Query closer "
                "to the set, or refit with a larger set or a longer horizon (see "
                "docs/limitations.md)", AccuracyWarning, stacklevel=stacklevel)
