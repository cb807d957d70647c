r"""Piecewise Koopman conjugacy of the flow along a tube of trajectories.

On a region where the principal eigenfunctions Φ hold, the flow is conjugate
to the linear one: ``Φ(s_τ(x)) = E(τ) Φ(x)`` with ``E(τ) = e^{Λτ}`` in real
coordinates, so

    s_τ(x) = Φ⁻¹(E(τ) Φ(x)),

with Φ⁻¹ by Newton's method.  A polynomial Φ is accurate on a bounded region
only; when one region for the whole horizon ``[0, T]`` would need too high a
degree (strongly nonlinear systems over long horizons), the horizon is cut
into segments ``0 = τ_0 < … < τ_K = T``, each with eigenfunctions fitted on
the part of the tube it spans, and the flow map is the composition of the
segments' conjugacies.  With one segment this is exactly the paper's
construction.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .._blas import one_blas_thread
from .._rows import row_norm
from ..koopman.basis import Basis, LegendreBasis, Polynomial
from ..koopman.eigenfunctions import Eigenfunctions

__all__ = ["Conjugacy", "Pullback", "Segment"]

#: A point is inside a segment's fitted region when its scaled coordinates
#: (the basis box is ±1 on the data plus 5 %) stay within this bound: a
#: polynomial fit extrapolates a little beyond its data, not far.
REGION_LIMIT = 1.25
#: Rows mapped at once by `Conjugacy.pullback` and `Conjugacy.pushforward`.
CHUNK_ROWS = 1 << 15
#: Chord steps a settling map tries after the inverse guess (`Segment.chord_errors`).
SETTLE_CHORDS = 2
#: A state x of a pull-back's chain is where its segment was validated when
#: ``|inverse(Φ(x)) − x|`` is at most this many times the larger of
#: `Segment.guess_error` and 1e-6 times the size of the fitted region
#: (`Segment.fold_radius`, `Conjugacy.trace` with ``inside=``); the floor
#: keeps an exact guess (a linear system's) from flagging rounding errors.
FOLD_FACTOR = 10.0
#: ``settle(Y, radius) -> (decided, inside)``: of pre-images Y (N, n), each
#: known to within `radius` (state units), the rows whose answer needs no
#: polishing, and the rows whose answer is "inside" (see `Conjugacy.trace`).
Settle = Callable[[np.ndarray, float], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True, eq=False)
class Segment:
    """Eigenfunctions fitted on the part of the tube at times ``[start, stop]``.

    Attributes
    ----------
    start, stop : float
        Elapsed time from the base set (s), ``0 <= start < stop``.
    ef : Eigenfunctions
        The eigenfunctions on this segment's region.
    inverse : Polynomial
        Least-squares polynomial ``x ≈ inverse(Φ(x))`` on the segment's data
        (the eigenfunctions' basis family on the box of Φ(data)): the initial guess of Newton's
        method, which then only polishes it (most rows need no step at all).
    chord : ndarray (n, n)
        Inverse of the mean Jacobian of Φ on the data, for chord steps.
    start_box : Basis or None
        The box of Φ on the states of the data trajectories at time `start`
        (padded 5 %), as a degree-1 basis for its scaled coordinates: where
        every pre-image at `start` must have its Φ (see `map`).  None: the
        box of Φ on all the segment's data (the inverse's basis box).
    guess_error : float or None
        Largest distance ``|inverse(Φ(x)) − x|`` (state units) of the inverse
        guess on held-out states of the segment (`with_guess_error`; the fit
        uses its validation states, on trajectories from the base set's
        boundary): an estimate of how far an unpolished pre-image inside the
        data's boxes is from the polished one.  None: unknown (every row is
        polished).
    chord_errors : tuple of float
        The same after each of up to `SETTLE_CHORDS` chord steps from the
        guess (``y ← y − (Φ(y) − p) chordᵀ``), measured alike: rows a caller
        cannot settle from the guess get these steps and a second (third)
        chance, while the error shrinks, before Newton's method (which starts
        from the guess).
    guess_residuals : tuple of float
        The largest relative residual of Φ (`Eigenfunctions.mismatch`) at
        the guess, then after each chord step, on the same held-out states.
        A row settled as "inside" must match its target as closely (see
        `Conjugacy.trace`); empty: unknown (no row is settled inside).
    """

    start: float
    stop: float
    ef: Eigenfunctions
    inverse: Polynomial
    chord: np.ndarray
    start_box: Basis | None = None
    guess_error: float | None = None
    chord_errors: tuple[float, ...] = ()
    guess_residuals: tuple[float, ...] = ()

    @classmethod
    def fit(cls, start: float, stop: float, ef: Eigenfunctions, X: np.ndarray, *,
            start_states: np.ndarray | None = None) -> Segment:
        """Add the least-squares inverse guess of `ef` on data X (L, n).

        Parameters
        ----------
        start, stop : float
            Elapsed times (s) the segment covers.
        ef : Eigenfunctions
            The segment's eigenfunctions.
        X : ndarray (L, n)
            The segment's data states.
        start_states : ndarray (K, n), optional
            The data trajectories' states at time `start` (for the first
            segment: their initial states, in and around the base set).
            Their Φ-box lets `map` reject most far states after one
            evaluation of Φ; without it the box of Φ on X is used.
        """
        P = ef(X)
        inverse = ef.basis.on_data(P, ef.basis.degree).least_squares(P, X)  # on Φ's box
        chord = np.linalg.inv(ef.values_and_jacobian(X[::10])[1].mean(axis=0))
        seg = cls(start, stop, ef, inverse, chord)
        return seg if start_states is None else seg.with_start_states(start_states)

    def with_start_states(self, X0: np.ndarray) -> Segment:
        """This segment with `start_box` the padded Φ-box of the start states X0 (K, n)."""
        P0 = self.ef(np.asarray(X0, float))
        lo, hi = P0.min(axis=0), P0.max(axis=0)
        pad = 0.05 * (hi - lo) + 1e-12
        return dataclasses.replace(self, start_box=LegendreBasis(lo - pad, hi + pad, 1))

    def with_guess_error(self, X: np.ndarray) -> Segment:
        """This segment with `guess_error`, `chord_errors` and `guess_residuals` measured.

        On held-out states X (K, n).

        Rows outside the fitted region are ignored (queries there are
        polished, see `map`); with none left the errors are unknown (None).
        """
        X = np.asarray(X, float)
        X = X[self.in_region(X)]
        unknown = dataclasses.replace(self, guess_error=None, chord_errors=(),
                                      guess_residuals=())
        if X.shape[0] == 0:
            return unknown
        worst, residuals = [], []
        with np.errstate(all="ignore"):
            P = self.ef(X)
            Y = self.inverse(P)[0]
            for k in range(SETTLE_CHORDS + 1):
                if k:
                    Y = self._chord(Y, P)
                worst.append(float(np.max(row_norm(Y - X))))
                residuals.append(float(np.max(self.ef.mismatch(Y, P))))
        if not all(np.isfinite([*worst, *residuals])):
            return unknown
        return dataclasses.replace(self, guess_error=worst[0], chord_errors=tuple(worst[1:]),
                                   guess_residuals=tuple(residuals))

    def _chord(self, Y: np.ndarray, P: np.ndarray) -> np.ndarray:
        """One chord step ``y ← y − (Φ(y) − p) chordᵀ`` towards Φ(y) = p, row by row."""
        return Y - (self.ef(Y) - P) @ self.chord.T

    def flow(self, X: np.ndarray, tau: float, jacobian: bool = False
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Map states X (N, n) by the flow over signed time `tau`.

        Returns ``(Y, ok, J)``: Y (N, n); ok, the rows that converged and
        stayed in the fitted region; J (N, n, n) = ∂Y/∂X when asked.  See
        `map` for the rows that are not inverted.
        """
        Y, ok, _, J = self.map(X, tau, jacobian)
        return Y, ok, J

    def in_region(self, X: np.ndarray) -> np.ndarray:
        """Rows of X (N, n) inside the fitted region (scaled coordinates within REGION_LIMIT)."""
        return self.ef.basis.extent(X) <= REGION_LIMIT

    def map(self, X: np.ndarray, tau: float, jacobian: bool = False, *, to_start: bool = False
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """`flow` with the rows that provably leave the fitted region.

        Returns ``(Y, ok, reached, J)``.  ``reached`` is False where X lies
        outside the fitted region, or where X lies inside it but its target
        ``p = E(τ) Φ(x)`` lies outside `start_box` (when `to_start`: the map
        ends at the segment's start, as in a pullback) or else the inverse
        guess's basis box, beyond REGION_LIMIT in its scaled coordinates.
        Φ(x) is trusted there (x is in the region), and p is exact, so the
        true image s_τ(x) has Φ outside everything the data's Φ reaches:
        s_τ(x) is not where the data trajectories are (this assumes, as the
        fit does, that the data cover the tube).  Such rows are not
        inverted when there is a `start_box`: their Y is NaN (no further
        evaluation); ok is False.  Without a `start_box` every row is
        inverted all the same (its Y extrapolates where it leaves the region,
        flagged by ok) and ok is the state region's test alone.  With a
        `start_box`, ``ok`` implies ``reached``; only rows that are not ``ok``
        can be NaN.
        """
        return self._map(X, self.ef.evolution(tau), jacobian, to_start)[:4]

    def _map(self, X: np.ndarray, E: np.ndarray, jacobian: bool, to_start: bool,
             settle: Settle | None = None, region_only: bool = False
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
        """`map` with the evolution matrix E = E(τ) (n, n) given, or one per row (N, n, n).

        Returns `map`'s ``(Y, ok, reached, J)`` and Φ(X) (N, n).  With
        `settle` (and a known `guess_error`), the rows of the inverse guess Y
        that ``settle(Y, guess_error)`` decides keep the guess: they are not
        polished by Newton's method (see `Conjugacy.trace`).  With
        `region_only`, rows outside the fitted region are not solved: NaN.
        """
        with np.errstate(all="ignore"):  # far rows overflow; they are flagged
            if jacobian:
                P, D = self.ef.values_and_jacobian(X)
            else:
                P, D = self.ef(X), None
            Pt = P @ E.T if E.ndim == 2 else np.einsum("kij,kj->ki", E, P)
            tight = to_start and self.start_box is not None
            box = self.start_box if tight else self.inverse.basis
            in_x = self.in_region(X)
            spread = box.extent(Pt)  # the target's scaled extent in box
            reached = in_x & (spread <= REGION_LIMIT)
            if not tight:
                Y = self.inverse(Pt)[0]
            else:
                Y = np.full(X.shape, np.nan)
                Y[reached] = self.inverse(Pt[reached])[0]
        # Without the start box every row is inverted: far rows keep the values
        # the eigenfunctions extrapolate to (exact for a linear system), flagged.
        # The state region (not the Φ-box of a few hundred trajectories, which
        # in many dimensions misses states the region holds) decides trust.
        solve = reached.copy() if tight else in_x.copy() if region_only \
            else np.ones(X.shape[0], bool)
        if region_only and not tight:
            Y[~in_x] = np.nan
        ok = np.zeros(X.shape[0], bool)
        if settle is not None and self.guess_error is not None and not jacobian:
            # Only where the guess error was measured: X in the fitted region
            # (`reached` holds that), its target and the guess inside the
            # data's boxes (no extrapolation allowance); others are polished.
            # Rows the guess does not settle get chord steps and another try,
            # while the held-out error shrinks along them.  Newton's method
            # starts from the inverse guess all the same, as it does without
            # `settle`: chord steps that diverge (held-out errors growing from
            # 0.27 to 0.58 across a saddle's stable manifold) led it to another
            # root of Φ(y) = p, answered outside although `level` said inside.
            # So the steps go to Yr; only the rows they settle keep them.
            with np.errstate(all="ignore"):
                if tight:  # `spread` was measured in the start box
                    spread = self.inverse.basis.extent(Pt)
                rows = np.flatnonzero(solve & reached & (spread <= 1.0))
                Yr = Y[rows]
                radii = (self.guess_error, *self.chord_errors)
                for k, radius in enumerate(radii):
                    if k and not radius < radii[k - 1]:
                        break
                    if k:
                        Yr = self._chord(Yr, Pt[rows])
                    boxed = self.ef.basis.extent(Yr) <= 1.0
                    decided, inside = settle(Yr, radius)
                    done = boxed & np.asarray(decided, bool)
                    # An "inside" guess may be an extrapolation of the inverse
                    # away from the data (whose held-out error says nothing of
                    # it) landing in the base set: it is kept only where Φ
                    # maps it onto its target as closely as on held-out states.
                    check = np.flatnonzero(done & np.asarray(inside, bool))
                    if check.size:
                        limit = (self.guess_residuals[k] if k < len(self.guess_residuals)
                                 else -np.inf)
                        done[check] = self.ef.mismatch(Yr[check], Pt[rows[check]]) <= limit
                    Y[rows[done]] = Yr[done]
                    ok[rows[done]], solve[rows[done]] = True, False
                    rows, Yr = rows[~done], Yr[~done]
                    if rows.size == 0:
                        break
        if solve.any():
            Y[solve], ok[solve] = self.ef.inverse(Pt[solve], Y[solve], chord=self.chord)
        ok &= (reached if tight else in_x) & self.in_region(Y)
        J = None
        if jacobian:
            with np.errstate(all="ignore"):
                _, DY = self.ef.values_and_jacobian(Y)
            J = np.linalg.solve(DY, E @ D)
        return Y, ok, reached, J, P

    @property
    def fold_radius(self) -> float | None:
        """How far (state units) `folded` lets the inverse guess of a state's Φ be from it.

        `FOLD_FACTOR` times the larger of `guess_error` and 1e-6 times the
        size of the fitted region (the norm of its box's half-widths); None
        when the guess error is unknown.
        """
        if self.guess_error is None:
            return None
        floor = 1e-6 * float(np.linalg.norm(self.ef.basis.halfwidth))
        return FOLD_FACTOR * max(self.guess_error, floor)

    def folded(self, X: np.ndarray, P: np.ndarray) -> np.ndarray:
        """Rows of states X (N, n), with Φ(X) = P, that are not where this segment was validated.

        Those whose inverse guess ``inverse(P)`` lies farther than
        `fold_radius` from X.  On held-out states of the data it lies within
        `guess_error`; away from the data Φ can take a state's value at
        another state of the data (a fold of the fitted eigenfunctions:
        Φ(x) = Φ(z) for x ≠ z), where the inverse guess finds z.  None
        flagged when the guess error is unknown.
        """
        radius = self.fold_radius
        if radius is None or X.shape[0] == 0:
            return np.zeros(X.shape[0], bool)
        with np.errstate(all="ignore"):
            far = row_norm(self.inverse(P)[0] - X)
        return ~(far <= radius)


@dataclass(frozen=True, eq=False)
class Conjugacy:
    """The flow map along a tube, as a composition of segment conjugacies.

    Attributes
    ----------
    sign : int
        +1 when the tube runs forward in time from the base set (forward
        reachable sets), −1 when it runs backward (backward sets).
    segments : tuple of Segment
        Consecutive segments covering ``[0, horizon]``.
    """

    sign: int
    segments: tuple[Segment, ...]

    @property
    def horizon(self) -> float:
        """Largest elapsed time covered (s)."""
        return self.segments[-1].stop

    def pullback(self, X: np.ndarray, t: float, jacobian: bool = False, *,
                 chunk: int = CHUNK_ROWS) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Map states at elapsed time `t` back to the base set's time.

        For a forward tube this is ``s_{−t}``; for a backward tube ``s_{+t}``.
        Returns ``(X0, ok, J)`` as `Segment.flow`, composed over segments;
        `trace` also says which rows provably left the fitted region.
        """
        p = self.trace(X, t, jacobian, chunk=chunk)
        return p.states, p.ok, p.jacobian

    def trace(self, X: np.ndarray, t: float, jacobian: bool = False, *,
              chunk: int = CHUNK_ROWS, settle: Settle | None = None,
              inside: Callable[[np.ndarray], np.ndarray] | None = None,
              region_only: bool = False) -> Pullback:
        """`pullback` with the rows that were not reached from the base set.

        A row is not reached when, at a segment with a `Segment.start_box`,
        its target leaves that box (`Segment.map`): its pre-image is outside
        the region the data trajectories start from, which contains the base
        set (the data start in and on a shell around it).  So an unreached
        row is outside the reachable set, whatever the extrapolated
        ``states`` give.  Segments without a start box reach every row.

        Rows are mapped `chunk` at a time (the temporaries stay a few
        ``(chunk, n, n)`` arrays); each row's answer is independent of the
        others and of `chunk`.

        `settle` lets a caller that only needs a yes/no answer about the
        pre-image skip Newton's method: in the last map (onto the base set's
        time), the rows of the inverse guess Y that ``settle(Y, guess_error)``
        decides keep the guess, which lies within the segment's
        `Segment.guess_error` of the polished pre-image (as measured on
        held-out states; the caller adds its own safety factor); the others
        get up to `SETTLE_CHORDS` chord steps, each followed by
        ``settle(Y, chord_errors[k])``, while those errors shrink; the rest
        are polished by Newton's method from the guess, as without `settle`
        (from a chord step that diverged it can converge to another root of
        Φ(y) = p).

        The held-out error holds near the data only.  A target away from the
        data can have a guess that lands in the base set although its
        polished pre-image lies far outside (seen on a backward set of a
        Duffing oscillator: 14 of 5000 states of its bounds).  So a row
        decided "inside" keeps its guess only where Φ maps the guess onto
        its target within `Segment.guess_residuals` (one more evaluation of
        Φ, on those rows only); the others go on as undecided.  Rows decided
        "outside" need no such check where the data cover the tube: there a
        state of the set has its target near the data, where the held-out
        error holds.  Settled ``states`` are only that accurate, and their
        ``ok`` says they stayed in the fitted region.  Not with `jacobian`.

        `inside` marks the pre-images (N, n) -> (N,) bool whose answer is
        "inside the base set" (a caller's level <= 0).  Their chains are
        checked: every state the chain passed through must be where its
        segment was validated (`Segment.folded`; one evaluation of the
        inverse guess per segment, on those rows only).  Away from the data
        Φ can fold, giving a state the value of another state of the data,
        and then a consistent, converged chain to a pre-image in the base
        set although the state's true pre-image lies far outside (seen on a
        Duffing oscillator's forward set at 5 s, four segments: 3 of 5000
        states of its bounds).  Such rows are ``folded`` (and not ``ok``).

        `region_only` is for callers that use the pre-images of ``ok`` rows
        only (a union's interpolation): a row whose state lies outside a
        segment's fitted region, which can never be ``ok``, is not solved by
        Newton's method and gets a NaN pre-image.
        """
        self._check_time(t)
        if not isinstance(chunk, (int, np.integer)) or chunk < 1:
            raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
        if settle is not None and jacobian:
            raise ValueError("settle= needs jacobian=False: a settled row is not polished")
        X = np.asarray(X, float)
        N, n = X.shape
        out = Pullback(np.empty((N, n)), np.empty(N, bool),
                       np.empty((N, n, n)) if jacobian else None, np.empty(N, bool),
                       np.zeros(N, bool))
        steps = [(seg, seg.ef.evolution(-self.sign * (min(t, seg.stop) - seg.start)))
                 for seg in reversed(self.segments) if seg.start < t]
        with one_blas_thread():
            for a in range(0, N, chunk):
                sl = slice(a, a + chunk)
                Y, ok, J, reached, folded = self._pullback(X[sl], steps, jacobian, settle,
                                                           inside, region_only)
                out.states[sl], out.ok[sl], out.reached[sl] = Y, ok, reached
                out.folded[sl] = folded
                if jacobian:
                    out.jacobian[sl] = J
        return out

    def pushforward(self, X0: np.ndarray, t: float | np.ndarray, *, chunk: int = CHUNK_ROWS
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Map base-set states to elapsed time `t` (the inverse of `pullback`).

        ``s_t`` for a forward tube, ``s_{−t}`` for a backward one.  Returns
        ``(X, ok)``; rows are mapped `chunk` at a time.  `t` may hold one
        elapsed time per row (shape (N,), each in ``[0, horizon]``).
        """
        if not isinstance(chunk, (int, np.integer)) or chunk < 1:
            raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
        X0 = np.asarray(X0, float)
        with one_blas_thread():
            if np.ndim(t) != 0:
                return self._pushforward_rows(X0, np.asarray(t, float), chunk)
            self._check_time(t)
            Y, ok = np.empty(X0.shape), np.empty(X0.shape[0], bool)
            steps = [(seg, seg.ef.evolution(self.sign * (min(t, seg.stop) - seg.start)))
                     for seg in self.segments if seg.start < t]
            for a in range(0, X0.shape[0], chunk):
                sl = slice(a, a + chunk)
                Y[sl], ok[sl] = self._pushforward(X0[sl], steps)
            return Y, ok

    def _pushforward_rows(self, X0: np.ndarray, t: np.ndarray, chunk: int
                          ) -> tuple[np.ndarray, np.ndarray]:
        """`pushforward` with elapsed times t (N,): each segment maps the rows that reach it."""
        if t.shape != (X0.shape[0],) or not np.all(np.isfinite(t)) or np.any(t < 0):
            raise ValueError(f"t must be one finite elapsed time >= 0 per row, shape "
                             f"({X0.shape[0]},), got shape {t.shape}, smallest "
                             f"{np.min(t, initial=np.inf):g}")
        self._check_time(float(t.max(initial=0.0)))
        Y, ok = X0.copy(), np.ones(X0.shape[0], bool)
        for seg in self.segments:
            rows = np.flatnonzero(t > seg.start)
            for a in range(0, rows.size, chunk):
                r = rows[a:a + chunk]
                E = seg.ef.evolution(self.sign * (np.minimum(t[r], seg.stop) - seg.start))
                Y[r], ok_k = seg._map(Y[r], E, False, False)[:2]
                ok[r] &= ok_k
        return Y, ok

    def _check_time(self, t: float) -> None:
        if t > self.horizon * (1 + 1e-12):
            raise ValueError(f"t={t} exceeds the fitted horizon {self.horizon}")

    @staticmethod
    def _pullback(X: np.ndarray, steps: list[tuple[Segment, np.ndarray]], jacobian: bool,
                  settle: Settle | None = None,
                  inside: Callable[[np.ndarray], np.ndarray] | None = None,
                  region_only: bool = False
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray, np.ndarray]:
        """Compose the segments' maps, latest first, over the (segment, E) `steps`.

        `settle` applies to the last map only: the earlier ones feed the next
        segment and are always polished.  Returns ``(Y, ok, J, reached,
        folded)``; see `Conjugacy.trace` for `inside` and `region_only`.
        """
        N, n = X.shape
        Y = X.copy()
        ok = np.ones(N, bool)
        reached = np.ones(N, bool)
        J = np.tile(np.eye(n), (N, 1, 1)) if jacobian else None
        chain = []  # each map's segment, rows, input states and their Φ
        for i, (seg, E) in enumerate(steps):
            live = np.flatnonzero(reached)  # rows a start box rejected are settled: outside
            Yk, ok_k, reached_k, Jk, Pk = seg._map(Y[live], E, jacobian, True,
                                                   settle if i + 1 == len(steps) else None,
                                                   region_only)
            if inside is not None:
                chain.append((seg, live, Y[live], Pk))
            Y[live] = Yk
            if seg.start_box is not None:
                reached[live] = reached_k
            ok[live] &= ok_k
            if jacobian:
                J[live] = Jk @ J[live]
        ok &= reached
        folded = np.zeros(N, bool)
        if inside is not None:
            rows = np.flatnonzero(ok)
            with np.errstate(invalid="ignore"):
                rows = rows[np.asarray(inside(Y[rows]), bool)]
            for seg, live, Xk, Pk in chain:  # `ok` rows were live in every map
                at = np.searchsorted(live, rows)
                folded[rows[seg.folded(Xk[at], Pk[at])]] = True
            ok &= ~folded
        return Y, ok, J, reached, folded

    @staticmethod
    def _pushforward(X0: np.ndarray, steps: list[tuple[Segment, np.ndarray]]
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Compose the segments' maps, earliest first, over the (segment, E) `steps`."""
        Y = X0
        ok = np.ones(Y.shape[0], bool)
        for seg, E in steps:
            Y, ok_k = seg._map(Y, E, False, False)[:2]
            ok &= ok_k
        return Y, ok


class Pullback(NamedTuple):
    """States mapped back to the base set's time, by `Conjugacy.trace`.

    Attributes
    ----------
    states : ndarray (N, n)
        The pre-images (state units); extrapolated where not ``ok`` (NaN, not
        solved, where a `Conjugacy.trace` with ``region_only`` left them).
    ok : ndarray (N,) bool
        Rows whose every Newton solve converged inside the fitted region
        (for a row a `settle` accepted: whose guess lies inside it), and
        which did not fold.
    jacobian : ndarray (N, n, n) or None
        ∂states/∂X when asked.
    reached : ndarray (N,) bool
        False for rows a segment's start box rejected (see
        `Conjugacy.trace`): they are outside the reachable set.
    folded : ndarray (N,) bool
        Rows marked `inside` whose chain passed through a state where its
        segment was not validated (see `Conjugacy.trace`); all False without
        `inside`.
    """

    states: np.ndarray
    ok: np.ndarray
    jacobian: np.ndarray | None
    reached: np.ndarray
    folded: np.ndarray
