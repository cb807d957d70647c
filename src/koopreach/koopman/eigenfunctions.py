r"""Principal Koopman eigenfunctions by a QP-regularized least-squares fit.

Around a hyperbolic equilibrium x* of ``dx/dt = f(x)`` with linearization
``A = Df(x*)`` and left eigenvectors ``w_iᵀ A = λ_i w_iᵀ``, the principal
eigenfunctions (paper eq. 11–12) are

    φ_i(x) = w_iᵀ (x − x*) + c_iᵀ Υ(x),

with Υ a polynomial basis that vanishes with its gradient at x*
(``h(x*) = 0, Dh(x*) = 0``; here ``c_i = Uᵀ w_i`` in the paper's notation).
They satisfy ``∇φ_i · f = λ_i φ_i``, so, with ``n(x) = f(x) − A(x − x*)``,

    c_iᵀ [DΥ(x) f(x) − λ_i Υ(x)] = −w_iᵀ n(x)         (paper eq. 13)

is linear in c_i and the paper's problem (eq. 14) splits per eigenvalue.  On
data points ``x_1..x_L`` it is the least-squares problem ``min ‖R c − s‖²``;
we add a small Tikhonov term and solve

    min_c ½ ‖R̃ c̃ − s‖² + ½ ρ ‖c̃‖²,     R̃ = R D⁻¹ (unit columns), c = D⁻¹ c̃,

as a quadratic program through qpsolvers (OSQP by default, polished so the
answer is the exact minimizer).  A complex pair λ = a ± ib is fitted in real
arithmetic: with c = c_r + i c_c and G = DΥ f,

    [G − aΥ,  bΥ] [c_r; c_c] = −Re(wᵀ n),   [−bΥ,  G − aΥ] [c_r; c_c] = −Im(wᵀ n),

and the pair becomes two real coordinates (Re φ, Im φ) that evolve by the
rotation-scaling block ``e^{at} [[cos bt, −sin bt], [sin bt, cos bt]]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import qpsolvers
import scipy.linalg
import scipy.sparse

from ..koopman.basis import LegendreBasis, Polynomial

__all__ = ["Eigenfunctions", "fit_eigenfunctions", "spectrum"]


def spectrum(A: np.ndarray, *, hyperbolic_tol: float = 1e-9,
             max_condition: float = 1e8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigenvalues and left eigenvectors of A in the real-coordinate order.

    Returns ``(eigenvalues, W, kinds)``: `eigenvalues` (n,) complex with each
    conjugate pair adjacent (positive imaginary part first), ``W`` (n, n)
    complex whose column i is the left eigenvector of eigenvalue i, and `kinds`
    (n,) with 0 for a real eigenvalue, 1 and 2 for the Re and Im coordinates of
    a pair.

    Raises
    ------
    ValueError
        If A is not hyperbolic (an eigenvalue with ``|Re λ| <= tol·max|λ|``,
        the paper's Assumption 1) or not diagonalizable (ill-conditioned
        eigenvector matrix); the message names the eigenvalue.
    """
    lam, V = np.linalg.eig(A.T)  # Aᵀ v = λ v  ⇔  vᵀ A = λ vᵀ
    scale = max(np.max(np.abs(lam)), 1.0)
    for val in lam:
        if abs(val.real) <= hyperbolic_tol * scale:
            raise ValueError(
                f"the linearization is not hyperbolic: eigenvalue {val:.6g} lies on the "
                "imaginary axis (Assumption 1 of the method)")
    cond = np.linalg.cond(V)
    if not np.isfinite(cond) or cond > max_condition:
        gaps = np.abs(lam[:, None] - lam[None, :])
        np.fill_diagonal(gaps, np.inf)
        i = np.unravel_index(np.argmin(gaps), gaps.shape)[0]
        raise ValueError(
            f"the linearization is not diagonalizable: eigenvalue {lam[i]:.6g} is repeated "
            f"(eigenvector condition number {cond:.3g})")
    order = np.lexsort((-lam.imag, lam.real))
    out_lam, out_w, kinds = [], [], []
    for k in order:
        if lam[k].imag < 0 and np.any(np.isclose(lam, lam[k].conjugate(), rtol=1e-10)):
            continue  # represented by its conjugate
        if abs(lam[k].imag) > 1e-12 * scale:
            w = V[:, k] / np.linalg.norm(V[:, k])
            out_lam += [lam[k], lam[k].conjugate()]
            out_w += [w, w.conjugate()]
            kinds += [1, 2]
        else:
            w = np.real(V[:, k])
            out_lam.append(complex(lam[k].real))
            out_w.append(w / np.linalg.norm(w))
            kinds.append(0)
    return np.array(out_lam), np.array(out_w).T, np.array(kinds)


def _real_rows(W: np.ndarray, kinds: np.ndarray) -> np.ndarray:
    """T (n, n): column i is Re w or Im w, the linear part of coordinate i.

    Column i of W for ``kinds[i] == 2`` holds conj(w), hence the sign.
    """
    return np.where(kinds == 2, -W.imag, W.real)


def _qp_least_squares(H: np.ndarray, q: np.ndarray, regularization: float,
                      solver: str) -> tuple[np.ndarray, float]:
    """argmin ½cᵀHc + qᵀc + ½ρ‖Dc‖² through qpsolvers, ``D² = diag(H)``.

    ``H = RᵀR`` and ``q = −Rᵀs`` are the normal equations of ``min ½‖Rc − s‖²``.
    The column-normalized Hessian is nearly singular (the data admit
    near-eigenfunctions besides the principal ones), which stalls first-order
    QP solvers such as OSQP, so the QP is posed in ``y = Lᵀc̃`` with
    ``H̃ + ρI = L Lᵀ`` (Cholesky), where its Hessian is the identity; ρ is
    raised tenfold until the factorization succeeds.

    Returns the minimizer and an estimate of the condition number of the
    normalized R (the spread of the Cholesky diagonal, a lower bound).
    """
    d = np.sqrt(np.diag(H)).copy()
    d[d == 0.0] = 1.0
    Hn = H / np.outer(d, d)
    qn = q / d
    rho = regularization
    while True:
        try:
            L = np.linalg.cholesky(Hn + rho * np.eye(Hn.shape[0]))
            break
        except np.linalg.LinAlgError:
            rho *= 10.0
    qy = scipy.linalg.solve_triangular(L, qn, lower=True)
    kwargs = {"eps_abs": 1e-13, "eps_rel": 1e-13, "raise_error": False} if solver == "osqp" \
        else {}
    y = qpsolvers.solve_qp(scipy.sparse.identity(qy.size, format="csc"), qy,
                           solver=solver, **kwargs)
    if y is None or not np.all(np.isfinite(y)):
        raise RuntimeError(f"the QP solver {solver!r} returned no solution")
    diag = np.abs(np.diag(L))
    cond = float(diag.max() / max(diag.min(), 1e-300))
    return scipy.linalg.solve_triangular(L.T, y, lower=False) / d, cond


@dataclass(frozen=True, eq=False)
class Eigenfunctions:
    """n principal eigenfunctions in real coordinates.

    ``Φ(x) = Ψ(x) C``: Ψ the whole Legendre basis (its constant and linear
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
    basis : LegendreBasis
        The polynomial basis.
    coef : ndarray (M, n)
        Coefficients C of the real coordinates.
    """

    xeq: np.ndarray
    eigenvalues: np.ndarray
    kinds: np.ndarray
    basis: LegendreBasis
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

    def evolution(self, t: float) -> np.ndarray:
        """E(t) (n, n) with ``Φ(s_t(x)) = E(t) Φ(x)`` in real coordinates."""
        return scipy.linalg.expm(self.generator() * t)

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
        P, D = self.values_and_jacobian(X)
        lhs = np.einsum("kij,kj->ki", D, FX)
        rhs = P @ self.generator().T
        return np.sqrt(np.mean((lhs - rhs) ** 2, axis=0) / np.mean(rhs ** 2, axis=0))

    def inverse(self, P: np.ndarray, guess: np.ndarray, *, chord: np.ndarray | None = None,
                tol: float = 1e-9, max_iter: int = 30) -> tuple[np.ndarray, np.ndarray]:
        """Solve Φ(y) = P row by row: chord steps, then damped Newton.

        From a good `guess`, a few chord steps ``y ← y − (Φ(y) − p) J̄⁻ᵀ`` with
        a fixed matrix (``chord`` = J̄⁻¹, e.g. the inverse of the mean Jacobian
        on the data) converge at the cost of evaluating Φ only; rows they do
        not settle get full Newton steps.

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
        n = P.shape[1]
        # φ̄: rows 1..n of the coefficients are the linear members s_j, so
        # Σ_j |C[1+j, i]| is coordinate i's linear change over the unit box.
        floor = float(np.abs(self.coef[1:1 + n]).sum(axis=0).max()) + 1e-300
        scale = np.maximum(np.abs(P).max(axis=1, initial=0.0), floor)
        R = self(Y) - P
        r = np.abs(R).max(axis=1) / scale
        idx = np.flatnonzero(~(r <= tol))  # NaN residuals are unsettled too
        for _ in range(4 if chord is not None else 0):
            if idx.size == 0:
                break
            Yt = Y[idx] - R[idx] @ chord.T
            Rt = self(Yt) - P[idx]
            rt = np.abs(Rt).max(axis=1) / scale[idx]
            good = rt < 0.5 * r[idx]  # keep only clearly contracting steps
            g = idx[good]
            Y[g], R[g], r[g] = Yt[good], Rt[good], rt[good]
            # A row whose step did not contract keeps its state and would
            # repeat the same step: it goes on to Newton.
            idx = idx[good & (rt > tol)]
        idx = np.flatnonzero(~(r <= tol))
        if idx.size:
            Pk, Dk = self.values_and_jacobian(Y[idx])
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
                rt = np.abs(Pt - P[idx[todo]]).max(axis=1) / scale[idx[todo]]
                good = rt < r[idx[todo]]
                g = todo[good]
                Yn[g], Pn[g], Dn[g], rn[g] = Yt[good], Pt[good], Dt[good], rt[good]
                todo = todo[~good]
                if todo.size == 0:
                    break
                damp[todo] *= 0.5
            Y[idx], r[idx] = Yn, rn
            # A row that did not improve would repeat the same step: it has
            # stalled and leaves the iteration (decided per row).
            moved = np.ones(idx.size, bool)
            moved[todo] = False
            keep = moved & (rn > tol)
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


def fit_eigenfunctions(A: np.ndarray, xeq: np.ndarray, X: np.ndarray, FX: np.ndarray,
                       degree: int,
                       lower: np.ndarray, upper: np.ndarray, *, solver: str = "osqp",
                       regularization: float = 1e-12) -> tuple[Eigenfunctions, float]:
    """Fit the principal eigenfunctions on data X (L, n) with FX = f(X).

    Parameters
    ----------
    A : ndarray (n, n)
        Linearization at `xeq`.
    xeq : ndarray (n,)
        Equilibrium.
    X, FX : ndarray (L, n)
        Data states and f at them.
    degree : int
        Total degree of the polynomial basis (>= 2).
    lower, upper : ndarray (n,)
        Box on which the basis is scaled.
    solver : str
        qpsolvers backend name.
    regularization : float
        ρ, relative to the unit-normalized columns.

    Returns
    -------
    Eigenfunctions
        The fitted eigenfunctions.
    float
        The largest condition number of the per-eigenvalue design matrices.
    """
    n = xeq.size
    lam, W, kinds = spectrum(A)
    basis = LegendreBasis(lower, upper, degree)
    nl = slice(1 + n, None)
    # Affine part of each member at x*: Υ = Ψ − Ψ(x*) − DΨ(x*)(x − x*).
    a0, B = basis(xeq[None, :])[0, nl], basis.jacobian(xeq[None, :])[0, nl]  # (M,), (M, n)
    V, G = basis.derivative_along(X, FX)
    dX = X - xeq
    U = V[:, nl] - a0 - dX @ B.T
    GU = G[:, nl] - FX @ B.T
    N = FX - dX @ A.T  # nonlinear part of f
    T = _real_rows(W, kinds)
    M = U.shape[1]
    C = np.zeros((M, n))
    conds = []
    UU = U.T @ U
    i = 0
    while i < n:
        w = W[:, i]
        s = -(N @ w)
        if kinds[i] == 0:
            K = GU - lam[i].real * U
            C[:, i], cond = _qp_least_squares(K.T @ K, -K.T @ s.real, regularization, solver)
            conds.append(cond)
            i += 1
            continue
        # R = [[K, bU], [−bU, K]] with K = G − aU; RᵀR and Rᵀs by blocks.
        a, b = lam[i].real, lam[i].imag
        K = GU - a * U
        KK, KU = K.T @ K, K.T @ U
        D1 = KK + b * b * UU
        D2 = b * (KU - KU.T)
        H = np.block([[D1, D2], [D2.T, D1]])
        q = -np.concatenate([K.T @ s.real - b * (U.T @ s.imag),
                             b * (U.T @ s.real) + K.T @ s.imag])
        c, cond = _qp_least_squares(H, q, regularization, solver)
        conds.append(cond)
        C[:, i], C[:, i + 1] = c[:M], c[M:]
        i += 2
    # Φ(x) = Ψ_nl C + (x − x*) L + k, with L, k from the affine correction;
    # x_j = m_j ψ_0 + h_j ψ_{e_j} folds the affine part into the basis.
    lin = T - B.T @ C
    const = -a0 @ C
    mid = 0.5 * (basis.lower + basis.upper)
    full = np.zeros((basis.size, n))
    full[0] = const + (mid - xeq) @ lin
    full[1:1 + n] = basis.halfwidth[:, None] * lin
    full[nl] = C
    return Eigenfunctions(xeq, lam, kinds, basis, full), max(conds)
