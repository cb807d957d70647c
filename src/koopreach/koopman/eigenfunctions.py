r"""Principal Koopman eigenfunctions by a sparse (ℓ1) QP fit, or a ridge solve.

Around a hyperbolic equilibrium x* of ``dx/dt = f(x)`` with linearization
``A = Df(x*)`` and left eigenvectors ``w_iᵀ A = λ_i w_iᵀ``, the principal
eigenfunctions (paper eq. 11–12) are

    φ_i(x) = w_iᵀ (x − x*) + c_iᵀ Υ(x),

with Υ the basis members of degree >= 2, each minus its value and gradient at
x* (``Υ(x*) = 0, DΥ(x*) = 0``).  They satisfy ``∇φ_i · f = λ_i φ_i``, so,
with ``n(x) = f(x) − A(x − x*)``,

    c_iᵀ [DΥ(x) f(x) − λ_i Υ(x)] = −w_iᵀ n(x)         (paper eq. 13)

is linear in c_i and the paper's problem (eq. 14) splits per eigenvalue into
``min ‖R c − s‖²`` on data points ``x_1..x_L``.  Every such problem is built
from one Gram matrix of ``[Υ, DΥ f]`` (`Basis.gram`, accumulated over row
chunks), so the L×M tables are never held.  A complex pair λ = a ± ib is
fitted in real arithmetic: with c = c_r + i c_c and G = DΥ f,

    [G − aΥ,  bΥ] [c_r; c_c] = −Re(wᵀ n),   [−bΥ,  G − aΥ] [c_r; c_c] = −Im(wᵀ n),

and the pair becomes two real coordinates (Re φ, Im φ) that evolve by the
rotation-scaling block ``e^{at} [[cos bt, −sin bt], [sin bt, cos bt]]``.  The
ridge route solves this 2M × 2M real system as the M × M complex Hermitian
one it is the real form of (half the flops and memory); the ℓ1 route keeps
the real form, whose QP penalizes the real and imaginary parts.

Two routes solve each problem (columns scaled to unit norm, ``c̃ = D c``):

* ``route="ridge"`` (default): ``(R̃ᵀR̃ + ρI) c̃ = R̃ᵀs`` by Cholesky, every
  member kept.
* ``route="l1"``, through a qpsolvers backend (``solver``, default OSQP):
  the elastic net ``min ½‖R̃c̃ − s‖² + ½ρ‖c̃‖² + μ Σ_k t_k`` subject to
  ``−t <= c̃ <= t`` — a QP in (c̃, t) whose 2M inequality constraints are what
  make it sparse — solved along the path ``μ = μ_max·10^{-1}, 10^{-2}, …``
  (``μ_max = ‖R̃ᵀs‖_∞``, where c̃ = 0), each solve warm-started from the last.
  At each μ the kept members (the inactive constraints) are refitted by ridge
  (debiasing; members the refit leaves at zero are dropped and refitted once
  more), and the path stops at the first, sparsest, support whose residual is
  within ``1 + sparsity_tol`` of the ridge fit on every member.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.linalg
import scipy.sparse

from .._blas import blas_threads_for
from .._rows import row_max
from ..koopman.basis import Basis, Polynomial
from ..koopman.spectrum import real_rows, spectrum

__all__ = ["Eigenfunctions", "FitReport", "fit_eigenfunctions"]

#: Regularization path of the ℓ1 weight, relative to μ_max (decades).
L1_PATH = tuple(10.0 ** -k for k in range(1, 10))
#: Relative residuals below this are exact: the normal-equations residual
#: ``c̃ᵀH̃c̃ + 2q̃ᵀc̃ + ‖s‖²`` cancels to about √ε of ‖s‖.
RESIDUAL_FLOOR = 1e-7
#: OSQP's absolute and relative tolerances on the ℓ1 route.
QP_EPS = 1e-6
#: A member counts as kept by the QP when |c̃_k| exceeds this fraction of max |c̃|.
KEEP_THRESHOLD = 1e-7
#: Newton's method in `Eigenfunctions.inverse` drops a row whose iterate lies
#: beyond this scaled distance from the basis box's centre (the box is ±1):
#: a pre-image there is no answer (the fitted region ends at 1.25), and such
#: rows, targets without a root near the data, crawled on for all 30 steps
#: (a Duffing set's 3000 far states: 0.68 s, a third of the rows at step 30).
NEWTON_EXTENT = 4.0
#: Consecutive Newton steps beyond `NEWTON_EXTENT` after which a row is dropped
#: (one wild step can come back: on a poor pendulum fit, 30 of 3000 rows that
#: converged inside the fitted region were lost at one step).
NEWTON_FAR_STEPS = 2


@dataclass(frozen=True)
class FitReport:
    """What one `fit_eigenfunctions` call did, per eigenvalue problem (real or pair).

    Attributes
    ----------
    route : str
        ``"ridge"`` or ``"l1"``.
    solver : str
        The qpsolvers backend of the ℓ1 route.
    terms : tuple of int
        Nonlinear members kept (a pair counts its real and imaginary
        coefficients separately, so up to 2M).
    candidates : tuple of int
        Members available (M, or 2M for a pair).
    residual : tuple of float
        Relative training residual ``‖Rc − s‖/‖s‖`` of the returned fit.
    ridge_residual : tuple of float
        The same for the ridge fit on every member.
    l1_weight : tuple of float
        μ/μ_max of the accepted point of the path (0: the ridge fit).
    iterations : tuple of int
        QP solver iterations summed over the path (0 for ridge).
    condition : float
        Largest condition estimate of the scaled design matrices.
    """

    route: str
    solver: str
    terms: tuple[int, ...]
    candidates: tuple[int, ...]
    residual: tuple[float, ...]
    ridge_residual: tuple[float, ...]
    l1_weight: tuple[float, ...]
    iterations: tuple[int, ...]
    condition: float


@dataclass(frozen=True)
class _Solved:
    """One eigenvalue problem's coefficients (unscaled) and its `FitReport` entries."""

    c: np.ndarray
    terms: int
    residual: float
    ridge_residual: float
    l1_weight: float
    iterations: int
    condition: float


def _column_norms(H: np.ndarray) -> np.ndarray:
    """The column norms ``sqrt(diag H)`` of R that scale it to unit columns (1 for null columns).

    ``H = RᵀR`` is formed by blocks (``GᵀG − 2a·UᵀG + a²·UᵀU``), so a column
    that is null (a member that solves the PDE's linear part exactly: at a
    resonance ``λ_i = Σ_j k_j λ_j``, e.g. ``x₁²`` for the eigenvalues −1 and
    −2) can get a diagonal that rounding makes slightly negative.
    """
    diag = np.diag(H).real
    d = np.sqrt(np.where(diag > 0.0, diag, 0.0))
    d[d == 0.0] = 1.0
    return d


def _ridge(Hn: np.ndarray, qn: np.ndarray, rho: float) -> tuple[np.ndarray, float]:
    """argmin ½c̃ᴴH̃c̃ + Re q̃ᴴc̃ + ½ρ‖c̃‖² by Cholesky (ρ raised tenfold until it factors).

    H̃ is real symmetric or complex Hermitian (`_ridge_pair`).

    Returns the minimizer and a condition estimate of the scaled R (the spread
    of the Cholesky diagonal, a lower bound).
    """
    m = Hn.shape[0]
    if m == 0:
        return np.zeros(0), 1.0
    with blas_threads_for((4 if np.iscomplexobj(Hn) else 1) * m ** 3 / 3):
        while True:
            try:
                L = np.linalg.cholesky(Hn + rho * np.eye(m))
                break
            except np.linalg.LinAlgError:
                rho *= 10.0
        c = scipy.linalg.cho_solve((L, True), -qn)
    diag = np.abs(np.diag(L))
    return c, float(diag.max() / max(diag.min(), 1e-300))


def _residual(Hn: np.ndarray, qn: np.ndarray, ss: float, c: np.ndarray) -> float:
    """Relative residual ``‖R̃c̃ − s‖/‖s‖`` from the normal equations (real or Hermitian)."""
    if np.iscomplexobj(Hn):
        r2 = float(np.real(np.vdot(c, Hn @ c) + 2.0 * np.vdot(qn, c)) + ss)
    else:
        r2 = float(c @ Hn @ c + 2.0 * qn @ c + ss)
    return float(np.sqrt(max(r2, 0.0) / ss)) if ss > 0 else 0.0


def _ridge_pair(D1: np.ndarray, D2: np.ndarray, q: np.ndarray, ss: float, rho: float
                ) -> _Solved:
    """The ridge solve of a pair problem as an M × M complex Hermitian system.

    The pair's real normal matrix ``[[D1, D2], [D2ᵀ, D1]]`` (D1 symmetric, D2
    antisymmetric) and right side ``[q_r; q_c]`` are the real form of
    ``H = D1 − i D2`` and ``q = q_r + i q_c``: ``H c = −q`` with
    ``c = c_r + i c_c`` is the same system, factored in half the flops and
    memory of the 2M × 2M real one.  Both halves share the column scaling
    (``diag D1``) and ρ, so the solution is the real route's up to rounding;
    the condition estimate is the complex factor's diagonal spread.
    """
    d = _column_norms(D1)
    m = d.size
    Hn = (D1 - 1j * D2) / np.outer(d, d)
    qn = (q[:m] + 1j * q[m:]) / d
    c, cond = _ridge(Hn, qn, rho)
    r = _residual(Hn, qn, ss, c)
    real = np.concatenate([c.real / d, c.imag / d])
    return _Solved(real, int(np.count_nonzero(real)), r, r, 0.0, 0, cond)


def _refit(Hn: np.ndarray, qn: np.ndarray, rho: float, keep: np.ndarray) -> np.ndarray:
    """Ridge on the members `keep` only (the others zero): the debiasing step."""
    c = np.zeros(qn.size)
    c[keep] = _ridge(Hn[np.ix_(keep, keep)], qn[keep], rho)[0]
    return c


def _elastic_net(Hn: np.ndarray, qn: np.ndarray, mu: float, rho: float, solver: str,
                 warm: np.ndarray | None) -> tuple[np.ndarray, int]:
    """The ℓ1 QP in (c̃, t): min ½c̃ᵀ(H̃ + ρI)c̃ + q̃ᵀc̃ + μ1ᵀt, −t <= c̃ <= t."""
    m = qn.size
    eye = scipy.sparse.identity(m, format="csc")
    P = scipy.sparse.block_diag([scipy.sparse.csc_matrix(Hn + rho * np.eye(m)),
                                 scipy.sparse.csc_matrix((m, m))], format="csc")
    G = scipy.sparse.bmat([[eye, -eye], [-eye, -eye]], format="csc")
    import qpsolvers  # only for this route: see `check_solver`

    problem = qpsolvers.Problem(P, np.concatenate([qn, np.full(m, mu)]), G, np.zeros(2 * m))
    kwargs = {}
    if solver == "osqp":
        # The support is what the QP decides (the kept members are refitted by
        # ridge), so moderate tolerances suffice; polishing makes zeros exact.
        kwargs = {"eps_abs": QP_EPS, "eps_rel": QP_EPS, "max_iter": 20000, "polishing": True,
                  "raise_error": False}
    x0 = None if warm is None else np.concatenate([warm, np.abs(warm)])
    sol = qpsolvers.solve_problem(problem, solver=solver, initvals=x0, **kwargs)
    if sol.x is None or not np.all(np.isfinite(sol.x)):
        raise RuntimeError(f"the QP solver {solver!r} returned no solution (μ = {mu:.3g})")
    info = (sol.extras or {}).get("info")
    return sol.x[:m], int(getattr(info, "iter", 0))


def _solve_problem(H: np.ndarray, q: np.ndarray, ss: float, rho: float, route: str,
                   solver: str, sparsity_tol: float) -> _Solved:
    """One eigenvalue problem ``min ½cᵀHc + qᵀc`` (+ regularization) by the chosen route."""
    d = _column_norms(H)
    Hn = H / np.outer(d, d)
    qn = q / d
    c_full, cond = _ridge(Hn, qn, rho)
    r_full = _residual(Hn, qn, ss, c_full)
    m = qn.size
    mu_max = float(np.abs(qn).max(initial=0.0))
    if route == "ridge" or mu_max == 0.0:
        c = c_full if mu_max > 0.0 else np.zeros(m)
        return _Solved(c / d, int(np.count_nonzero(c)), r_full, r_full, 0.0, 0, cond)
    warm, iters = None, 0
    for rel in L1_PATH:
        x, it = _elastic_net(Hn, qn, rel * mu_max, rho, solver, warm)
        warm, iters = x, iters + it
        keep = np.abs(x) > KEEP_THRESHOLD * np.abs(x).max(initial=0.0)
        c = _refit(Hn, qn, rho, keep)
        # Lasso supports of correlated members overshoot; members the debiased
        # fit leaves at (numerically) zero are dropped and the rest refitted.
        small = keep & (np.abs(c) <= KEEP_THRESHOLD * np.abs(c).max(initial=0.0))
        if small.any():
            keep &= ~small
            c = _refit(Hn, qn, rho, keep)
        r = _residual(Hn, qn, ss, c)
        if r <= (1.0 + sparsity_tol) * r_full + RESIDUAL_FLOOR:
            return _Solved(c / d, int(keep.sum()), r, r_full, rel, iters, cond)
    return _Solved(c_full / d, m, r_full, r_full, 0.0, iters, cond)


@dataclass(frozen=True, eq=False)
class Eigenfunctions:
    """n principal eigenfunctions in real coordinates.

    ``Φ(x) = Ψ(x) C``: Ψ the whole basis (its constant and linear
    members carry the affine part ``Wᵀ(x − x*)``, corrected so that the rest
    vanishes to second order at x*).

    Attributes
    ----------
    xeq : ndarray (n,)
        Equilibrium x*.
    eigenvalues : ndarray (n,) complex
        λ_i, conjugate pairs adjacent.
    kinds : ndarray (n,) int
        0: real eigenvalue; 1, 2: real and imaginary part of a pair.
    basis : Basis
        The polynomial basis.
    coef : ndarray (M, n)
        Coefficients C of the real coordinates.
    """

    xeq: np.ndarray
    eigenvalues: np.ndarray
    kinds: np.ndarray
    basis: Basis
    coef: np.ndarray

    @cached_property
    def _poly(self) -> Polynomial:
        return self.basis.polynomial(self.coef)

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """Φ(X) for states X (N, n): real coordinates (N, n)."""
        return self._poly(X)[0]

    def values_and_jacobian(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Φ(X) (N, n) and DΦ(X) (N, n, n) with ``DΦ[k, i, j] = ∂φ_i/∂x_j``."""
        return self._poly(X, jacobian=True)

    def evolution(self, t: float | np.ndarray) -> np.ndarray:
        """E(t) (n, n) with ``Φ(s_t(x)) = E(t) Φ(x)`` in real coordinates.

        For times t of shape (N,), the N matrices (N, n, n).  In closed form
        (``expm(Λ_r t)`` without its cost, which small queries felt): Λ_r is
        block diagonal, ``e^{λt}`` for a real eigenvalue and
        ``e^{at} [[cos bt, −sin bt], [sin bt, cos bt]]`` for a pair a ± ib.
        """
        if np.ndim(t) == 0:
            return self.evolution(np.array([float(t)]))[0]
        t = np.asarray(t, float).reshape(-1)
        n = self.xeq.size
        E = np.zeros((t.size, n, n))
        for i in range(n):
            lam = self.eigenvalues[i]
            if self.kinds[i] == 0:
                E[:, i, i] = np.exp(lam.real * t)
            elif self.kinds[i] == 1:
                decay, angle = np.exp(lam.real * t), lam.imag * t
                E[:, i, i] = E[:, i + 1, i + 1] = decay * np.cos(angle)
                E[:, i, i + 1] = -decay * np.sin(angle)
                E[:, i + 1, i] = decay * np.sin(angle)
        return E

    def generator(self) -> np.ndarray:
        """Λ in real coordinates: ``dΦ/dt = Λ_r Φ`` along trajectories."""
        n = self.xeq.size
        G = np.zeros((n, n))
        for i in range(n):
            lam = self.eigenvalues[i]
            G[i, i] = lam.real
            if self.kinds[i] == 1:
                G[i, i + 1], G[i + 1, i] = -lam.imag, lam.imag
        return G

    def residual(self, X: np.ndarray, FX: np.ndarray) -> np.ndarray:
        """Relative PDE residual per coordinate: RMS(∇φ·f − Λφ) / RMS(Λφ)."""
        P, lhs = self.basis.along(X, FX, self.coef)
        rhs = P @ self.generator().T
        return np.sqrt(np.mean((lhs - rhs) ** 2, axis=0) / np.mean(rhs ** 2, axis=0))

    def mismatch(self, Y: np.ndarray, P: np.ndarray) -> np.ndarray:
        """Relative residual of ``Φ(y) = p`` per row, the measure `inverse` settles rows by.

        ``max_i |φ_i(y) − p_i| / max(max_i |p_i|, φ̄)`` for states Y (N, n)
        and targets P (N, n); see `inverse` for φ̄.
        """
        with np.errstate(all="ignore"):
            return row_max(np.abs(self(Y) - P)) / self._scale(P)

    def _scale(self, P: np.ndarray) -> np.ndarray:
        """Each row's scale ``max(max_i |p_i|, φ̄)`` for the relative residual of `inverse`."""
        # φ̄: rows 1..n of the coefficients are the linear members s_j, so
        # Σ_j |C[1+j, i]| is coordinate i's linear change over the unit box.
        n = self.xeq.size
        floor = float(np.abs(self.coef[1:1 + n]).sum(axis=0).max()) + 1e-300
        return np.maximum(row_max(np.abs(P)), floor)

    def inverse(self, P: np.ndarray, guess: np.ndarray, *, chord: np.ndarray | None = None,
                tol: float = 1e-9, max_iter: int = 30) -> tuple[np.ndarray, np.ndarray]:
        """Solve Φ(y) = P row by row: chord steps, then damped Newton.

        From a good `guess`, a few chord steps ``y ← y − (Φ(y) − p) J̄⁻ᵀ`` with
        a fixed matrix (``chord`` = J̄⁻¹, e.g. the inverse of the mean Jacobian
        on the data) converge at the cost of evaluating Φ only; rows they do
        not settle get full Newton steps.  A row leaves the iteration when a
        step does not lower its residual, or when its iterates lie beyond
        `NEWTON_EXTENT` in the basis box's scaled coordinates for
        `NEWTON_FAR_STEPS` steps in a row (no answer there: the fitted region
        ends at 1.25).

        Every row is solved on its own: its tolerance is relative to its own
        scale ``max(max_i |p_i|, φ̄)``, with φ̄ the largest change of a
        coordinate of Φ's linear part across the basis box (a property of the
        eigenfunctions, not of the batch), and every step decision is taken
        per row, so a row's answer does not depend on the other rows of P (up
        to the last-bit rounding of BLAS products on batches of other sizes).

        Parameters
        ----------
        P : ndarray (N, n)
            Targets, real coordinates of Φ.
        guess : ndarray (N, n)
            Initial states (state units).
        chord : ndarray (n, n), optional
            J̄⁻¹ for the chord steps (none when omitted).
        tol : float
            Relative residual ``max_i |φ_i(y) − p_i| / scale`` of a settled row.
        max_iter : int
            Largest number of Newton steps.

        Returns
        -------
        Y : ndarray (N, n)
            The solutions (state units).
        converged : ndarray (N,) bool
            Rows whose relative residual is at most ``10·tol`` and whose Y is finite.
        """
        with np.errstate(all="ignore"):  # diverging rows overflow; they are flagged
            return self._inverse(P, guess, chord, tol, max_iter)

    def _inverse(self, P: np.ndarray, guess: np.ndarray, chord: np.ndarray | None,
                 tol: float, max_iter: int) -> tuple[np.ndarray, np.ndarray]:
        Y = np.array(guess, float)
        scale = self._scale(P)
        R = self(Y) - P
        r = row_max(np.abs(R)) / scale
        idx = np.flatnonzero(~(r <= tol))  # NaN residuals are unsettled too
        for _ in range(4 if chord is not None else 0):
            if idx.size == 0:
                break
            Yt = Y[idx] - R[idx] @ chord.T
            Rt = self(Yt) - P[idx]
            rt = row_max(np.abs(Rt)) / scale[idx]
            good = rt < 0.5 * r[idx]  # keep only clearly contracting steps
            g = idx[good]
            Y[g], R[g], r[g] = Yt[good], Rt[good], rt[good]
            # A row whose step did not contract keeps its state and would
            # repeat the same step: it goes on to Newton.
            idx = idx[good & (rt > tol)]
        idx = np.flatnonzero(~(r <= tol))
        if idx.size:
            Pk, Dk = self.values_and_jacobian(Y[idx])
        far = np.zeros(Y.shape[0], int)  # consecutive steps beyond NEWTON_EXTENT
        for _ in range(max_iter):
            if idx.size == 0:
                break
            step = _solve(Dk, Pk - P[idx])
            damp = np.ones(idx.size)
            todo = np.arange(idx.size)
            Yn, Pn, Dn, rn = Y[idx], Pk, Dk, r[idx]
            for _ in range(6):  # halve the step where the residual would grow
                Yt = Y[idx[todo]] - damp[todo, None] * step[todo]
                Pt, Dt = self.values_and_jacobian(Yt)
                rt = row_max(np.abs(Pt - P[idx[todo]])) / scale[idx[todo]]
                good = rt < r[idx[todo]]
                g = todo[good]
                Yn[g], Pn[g], Dn[g], rn[g] = Yt[good], Pt[good], Dt[good], rt[good]
                todo = todo[~good]
                if todo.size == 0:
                    break
                damp[todo] *= 0.5
            Y[idx], r[idx] = Yn, rn
            # A row that did not improve would repeat the same step: it has
            # stalled and leaves the iteration (decided per row).  So does a
            # row whose iterates stay far outside the basis box: its target
            # has no root near the data, and it would crawl on for every step.
            moved = np.ones(idx.size, bool)
            moved[todo] = False
            far[idx] = np.where(self.basis.extent(Yn) > NEWTON_EXTENT, far[idx] + 1, 0)
            keep = moved & (rn > tol) & (far[idx] < NEWTON_FAR_STEPS)
            idx, Pk, Dk = idx[keep], Pn[keep], Dn[keep]
        return Y, (r <= tol * 10) & np.all(np.isfinite(Y), axis=1)


def _solve(D: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Batched D⁻¹ r, with a pseudo-inverse for the singular Jacobians only.

    LAPACK refuses a whole batch for one singular matrix; the batch is then
    halved until the singular matrices are alone, so every row gets the same
    answer whatever else is in the batch.
    """
    try:
        return np.linalg.solve(D, r[..., None])[..., 0]
    except np.linalg.LinAlgError:
        if D.shape[0] == 1:
            return (np.linalg.pinv(D) @ r[..., None])[..., 0]
        h = D.shape[0] // 2
        return np.concatenate([_solve(D[:h], r[:h]), _solve(D[h:], r[h:])])


def check_solver(solver: str) -> None:
    """Raise ValueError unless `solver` names an installed qpsolvers backend.

    OSQP, the default, is a core dependency and passes without importing
    qpsolvers: that import (0.7 s, most of it its backends') would otherwise
    be part of every ``import koopreach``, for the ℓ1 route alone.
    """
    if solver == "osqp":
        return
    import qpsolvers

    if solver not in qpsolvers.available_solvers:
        raise ValueError(f"solver {solver!r} is not an installed qpsolvers backend; "
                         f"available: {qpsolvers.available_solvers}")


def fit_eigenfunctions(A: np.ndarray, xeq: np.ndarray, X: np.ndarray, FX: np.ndarray,
                       basis: Basis, *, route: str = "ridge", solver: str = "osqp",
                       regularization: float = 1e-12, sparsity_tol: float = 0.05
                       ) -> tuple[Eigenfunctions, FitReport]:
    """Fit the principal eigenfunctions on data X (L, n) with FX = f(X).

    Parameters
    ----------
    A : ndarray (n, n)
        Linearization at `xeq`.
    xeq : ndarray (n,)
        Equilibrium (state units).
    X, FX : ndarray (L, n)
        Data states and f at them.
    basis : Basis
        Polynomial basis (box and degree >= 2) the eigenfunctions are expanded in.
    route : {'ridge', 'l1'}
        Cholesky on every member, or the sparse ℓ1 QP path (module docstring).
    solver : str
        qpsolvers backend of the ℓ1 route.
    regularization : float
        ρ, relative to the unit-normalized columns.
    sparsity_tol : float
        Relative residual increase accepted for a sparser support (QP route).

    Returns
    -------
    Eigenfunctions
        The fitted eigenfunctions.
    FitReport
        Terms kept, residuals, QP iterations and condition, per eigenvalue problem.
    """
    if route not in ("ridge", "l1"):
        raise ValueError(f"route must be 'ridge' or 'l1', got {route!r}")
    if route == "l1":
        check_solver(solver)
    if not isinstance(basis, Basis):
        raise TypeError(f"basis must be a koopreach Basis, got {type(basis).__name__}")
    if basis.degree < 2:
        raise ValueError(f"basis degree must be >= 2, got {basis.degree}")
    n = xeq.size
    lam, W, kinds = spectrum(A)
    nl = basis.nonlinear
    # Affine part of each member at x*: Υ = Ψ − Ψ(x*) − DΨ(x*)(x − x*).
    a0, B = basis(xeq[None, :])[0, nl], basis.jacobian(xeq[None, :])[0, nl]  # (M,), (M, n)
    N = FX - (X - xeq) @ A.T  # nonlinear part of f
    ZZ, ZN = basis.gram(X, FX, N, members=nl, affine=(xeq, a0, B))
    NN = N.T @ N
    M = a0.size
    UU, UG, GG = ZZ[:M, :M], ZZ[:M, M:], ZZ[M:, M:]
    UN, GN = ZN[:M], ZN[M:]
    C = np.zeros((M, n))
    solved = []
    i = 0
    while i < n:
        w = W[:, i]
        ss = float(np.real(np.conj(w) @ NN @ w))
        a = lam[i].real
        KK = GG - a * (UG + UG.T) + a * a * UU  # KᵀK, K = G − aU
        Ks = -(GN - a * UN) @ w  # Kᵀs with s = −N w
        if kinds[i] == 0:
            sol = _solve_problem(KK, -Ks.real, ss, regularization, route, solver,
                                 sparsity_tol)
            C[:, i] = sol.c
            i += 1
        else:
            # R = [[K, bU], [−bU, K]]; RᵀR and Rᵀs by blocks.
            b = lam[i].imag
            KU = UG.T - a * UU  # KᵀU
            D1 = KK + b * b * UU
            D2 = b * (KU - KU.T)
            Us = -UN @ w
            q = -np.concatenate([Ks.real - b * Us.imag, b * Us.real + Ks.imag])
            if route == "ridge":
                sol = _ridge_pair(D1, D2, q, ss, regularization)
            else:  # the ℓ1 QP penalizes the real and imaginary parts: real form
                sol = _solve_problem(np.block([[D1, D2], [D2.T, D1]]), q, ss,
                                     regularization, route, solver, sparsity_tol)
            C[:, i], C[:, i + 1] = sol.c[:M], sol.c[M:]
            i += 2
        solved.append(sol)
    # Φ(x) = Ψ_nl C + (x − x*) L + k with L, k from the affine correction.
    full = basis.fold_affine(C, real_rows(W, kinds) - B.T @ C, -a0 @ C, xeq)
    report = FitReport(route, solver, tuple(s.terms for s in solved),
                       tuple(s.c.size for s in solved), tuple(s.residual for s in solved),
                       tuple(s.ridge_residual for s in solved),
                       tuple(s.l1_weight for s in solved), tuple(s.iterations for s in solved),
                       max(s.condition for s in solved))
    return Eigenfunctions(xeq, lam, kinds, basis, full), report
