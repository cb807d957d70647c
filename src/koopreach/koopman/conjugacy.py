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

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..koopman.basis import LegendreBasis, Polynomial
from ..koopman.eigenfunctions import Eigenfunctions

__all__ = ["Conjugacy", "Segment"]

#: A point is inside a segment's fitted region when its scaled coordinates
#: (the basis box is ±1 on the data plus 5 %) stay within this bound: a
#: polynomial fit extrapolates a little beyond its data, not far.
REGION_LIMIT = 1.25
#: Rows mapped at once by `Conjugacy.pullback` and `Conjugacy.pushforward`.
CHUNK_ROWS = 1 << 15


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
        (Legendre basis on the box of Φ(data)): the initial guess of Newton's
        method, which then only polishes it (most rows need no step at all).
    chord : ndarray (n, n)
        Inverse of the mean Jacobian of Φ on the data, for chord steps.
    """

    start: float
    stop: float
    ef: Eigenfunctions
    inverse: Polynomial
    chord: np.ndarray

    @classmethod
    def fit(cls, start: float, stop: float, ef: Eigenfunctions, X: np.ndarray) -> Segment:
        """Add the least-squares inverse guess of `ef` on data X (L, n)."""
        P = ef(X)
        lo, hi = P.min(axis=0), P.max(axis=0)
        pad = 0.05 * (hi - lo) + 1e-12
        basis = LegendreBasis(lo - pad, hi + pad, ef.basis.degree)
        V = basis(P)
        G = V.T @ V
        # Normal equations with a tiny ridge: LAPACK's SVD/QR least squares is
        # an order of magnitude slower here and the guess only needs ~1e-8.
        coef = np.linalg.solve(G + 1e-12 * np.trace(G) / G.shape[0] * np.eye(G.shape[0]),
                               V.T @ X)
        chord = np.linalg.inv(ef.values_and_jacobian(X[::10])[1].mean(axis=0))
        return cls(start, stop, ef, basis.polynomial(coef), chord)

    def flow(self, X: np.ndarray, tau: float, jacobian: bool = False
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Map states X (N, n) by the flow over signed time `tau`.

        Returns ``(Y, ok, J)``: Y (N, n); ok, the rows that converged and
        stayed in the fitted region; J (N, n, n) = ∂Y/∂X when asked.
        """
        E = self.ef.evolution(tau)
        if jacobian:
            P, D = self.ef.values_and_jacobian(X)
        else:
            P, D = self.ef(X), None
        Pt = P @ E.T
        Y, conv = self.ef.inverse(Pt, self.inverse(Pt)[0], chord=self.chord)
        inside = (np.abs(self.ef.basis.scale(X)).max(axis=1) <= REGION_LIMIT) & (
            np.abs(self.ef.basis.scale(Y)).max(axis=1) <= REGION_LIMIT)
        J = None
        if jacobian:
            _, DY = self.ef.values_and_jacobian(Y)
            J = np.linalg.solve(DY, E @ D)
        return Y, conv & inside, J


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
        Returns ``(X0, ok, J)`` as `Segment.flow`, composed over segments.
        Rows are mapped `chunk` at a time (the temporaries stay a few
        ``(chunk, n, n)`` arrays); each row's answer is independent of the
        others and of `chunk`.
        """
        self._check_time(t)
        return self._chunked(X, chunk, jacobian, lambda Xc: self._pullback(Xc, t, jacobian))

    def pushforward(self, X0: np.ndarray, t: float, *, chunk: int = CHUNK_ROWS
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Map base-set states to elapsed time `t` (the inverse of `pullback`).

        ``s_t`` for a forward tube, ``s_{−t}`` for a backward one.  Returns
        ``(X, ok)``; rows are mapped `chunk` at a time.
        """
        self._check_time(t)
        Y, ok, _ = self._chunked(X0, chunk, False, lambda Xc: self._pushforward(Xc, t))
        return Y, ok

    def _check_time(self, t: float) -> None:
        if t > self.horizon * (1 + 1e-12):
            raise ValueError(f"t={t} exceeds the fitted horizon {self.horizon}")

    @staticmethod
    def _chunked(X: np.ndarray, chunk: int, jacobian: bool,
                 run: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray | None]]
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Apply `run` to row chunks of X (N, n), filling preallocated outputs."""
        if not isinstance(chunk, (int, np.integer)) or chunk < 1:
            raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
        X = np.asarray(X, float)
        N, n = X.shape
        Y = np.empty((N, n))
        ok = np.empty(N, bool)
        J = np.empty((N, n, n)) if jacobian else None
        for a in range(0, N, chunk):
            sl = slice(a, a + chunk)
            Y[sl], ok[sl], Jc = run(X[sl])
            if jacobian:
                J[sl] = Jc
        return Y, ok, J

    def _pullback(self, X: np.ndarray, t: float, jacobian: bool
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        Y = X
        ok = np.ones(Y.shape[0], bool)
        J = np.broadcast_to(np.eye(Y.shape[1]), (Y.shape[0],) + (Y.shape[1],) * 2) \
            if jacobian else None
        for seg in reversed(self.segments):
            if seg.start >= t:
                continue
            dt = min(t, seg.stop) - seg.start
            Y, ok_k, Jk = seg.flow(Y, -self.sign * dt, jacobian)
            ok &= ok_k
            if jacobian:
                J = Jk @ J
        return Y, ok, J

    def _pushforward(self, X0: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray, None]:
        Y = X0
        ok = np.ones(Y.shape[0], bool)
        for seg in self.segments:
            if seg.start >= t:
                break
            Y, ok_k, _ = seg.flow(Y, self.sign * (min(t, seg.stop) - seg.start))
            ok &= ok_k
        return Y, ok, None
