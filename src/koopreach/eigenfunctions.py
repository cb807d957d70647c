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

import numpy as np
import qpsolvers
import scipy.linalg
import scipy.sparse

from .basis import LegendreBasis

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
        i, j = np.unravel_index(np.argmin(np.abs(lam[:, None] - lam[None, :])
                                          + np.eye(lam.size) * np.inf), (lam.size,) * 2)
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


def _qp_least_squares(R: np.ndarray, s: np.ndarray, regularization: float,
                      solver: str) -> np.ndarray:
    """argmin ½‖R c − s‖² + ½ρ‖D c‖² through qpsolvers, D the column norms of R.

    The Hessian ``H = R̃ᵀR̃ + ρI`` of the column-normalized problem is nearly
    singular (the data admit near-eigenfunctions besides the principal ones),
    which stalls first-order QP solvers such as OSQP.  The QP is therefore
    posed in the variable ``y = Lᵀc̃`` with ``H = L Lᵀ`` (Cholesky), where its
    Hessian is the identity; ρ is raised tenfold until H factors.
    """
    d = np.linalg.norm(R, axis=0)
    d[d == 0.0] = 1.0
    Rn = R / d
    H = Rn.T @ Rn
    q = -Rn.T @ s
    rho = regularization
    while True:
        try:
            L = scipy.linalg.cholesky(H + rho * np.eye(H.shape[0]), lower=True)
            break
        except np.linalg.LinAlgError:
            rho *= 10.0
    qy = scipy.linalg.solve_triangular(L, q, lower=True)
    kwargs = {"eps_abs": 1e-13, "eps_rel": 1e-13, "polish": False} if solver == "osqp" else {}
    y = qpsolvers.solve_qp(scipy.sparse.identity(qy.size, format="csc"), qy,
                           solver=solver, **kwargs)
    if y is None or not np.all(np.isfinite(y)):
        raise RuntimeError(f"the QP solver {solver!r} returned no solution")
    return scipy.linalg.solve_triangular(L.T, y, lower=False) / d


@dataclass(frozen=True, eq=False)
class Eigenfunctions:
    """n principal eigenfunctions in real coordinates.

    ``Φ(x) = Ψ(x) C + (x − x*) L + k``: Ψ the Legendre basis members of degree
    >= 2, L and k the affine part (the linearization's left eigenvectors,
    corrected so that Φ − Wᵀ(x − x*) vanishes to second order at x*).

    Attributes
    ----------
    xeq : ndarray (n,)
        Equilibrium x*.
    eigenvalues : ndarray (n,) complex
        λ_i, conjugate pairs adjacent.
    kinds : ndarray (n,) int
        0: real eigenvalue; 1, 2: real and imaginary part of a pair.
    basis : LegendreBasis
        The polynomial basis (its members of degree >= 2 are used).
    coef, lin, const : ndarray
        C (M, n), L (n, n), k (n,).
    """

    xeq: np.ndarray
    eigenvalues: np.ndarray
    kinds: np.ndarray
    basis: LegendreBasis
    coef: np.ndarray
    lin: np.ndarray
    const: np.ndarray

    @property
    def _nonlinear(self) -> slice:
        return slice(1 + self.xeq.size, None)

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """Φ(X) for states X (N, n): real coordinates (N, n)."""
        V = self.basis(X)[:, self._nonlinear]
        return V @ self.coef + (X - self.xeq) @ self.lin + self.const

    def values_and_jacobian(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Φ(X) (N, n) and DΦ(X) (N, n, n) with ``DΦ[k, i, j] = ∂φ_i/∂x_j``."""
        V, J = self.basis.values_and_jacobian(X)
        nl = self._nonlinear
        P = V[:, nl] @ self.coef + (X - self.xeq) @ self.lin + self.const
        D = np.einsum("mi,kmj->kij", self.coef, J[:, nl]) + self.lin.T
        return P, D

    def evolution(self, t: float) -> np.ndarray:
        """E(t) (n, n) with ``Φ(s_t(x)) = E(t) Φ(x)`` in real coordinates."""
        n = self.xeq.size
        E = np.zeros((n, n))
        i = 0
        while i < n:
            lam = self.eigenvalues[i]
            if self.kinds[i] == 0:
                E[i, i] = np.exp(lam.real * t)
                i += 1
            else:
                a, b = lam.real, lam.imag
                r = np.exp(a * t)
                E[i:i + 2, i:i + 2] = r * np.array([[np.cos(b * t), -np.sin(b * t)],
                                                    [np.sin(b * t), np.cos(b * t)]])
                i += 2
        return E

    def generator(self) -> np.ndarray:
        """Λ in real coordinates: ``dΦ/dt = Λ_r Φ`` along trajectories."""
        n = self.xeq.size
        G = np.zeros((n, n))
        i = 0
        while i < n:
            lam = self.eigenvalues[i]
            if self.kinds[i] == 0:
                G[i, i] = lam.real
                i += 1
            else:
                G[i:i + 2, i:i + 2] = [[lam.real, -lam.imag], [lam.imag, lam.real]]
                i += 2
        return G

    def residual(self, X: np.ndarray, FX: np.ndarray) -> np.ndarray:
        """Relative PDE residual per coordinate: RMS(∇φ·f − Λφ) / RMS(Λφ)."""
        P, D = self.values_and_jacobian(X)
        lhs = np.einsum("kij,kj->ki", D, FX)
        rhs = P @ self.generator().T
        return np.sqrt(np.mean((lhs - rhs) ** 2, axis=0) / np.mean(rhs ** 2, axis=0))

    def inverse(self, P: np.ndarray, guess: np.ndarray, *, tol: float = 1e-11,
                max_iter: int = 40) -> tuple[np.ndarray, np.ndarray]:
        """Solve Φ(y) = P row by row by damped Newton from `guess`.

        Returns ``(Y, converged)``: Y (N, n) and a boolean mask of the rows
        whose residual fell below ``tol`` times the scale of P.
        """
        Y = np.array(guess, float)
        scale = np.maximum(np.abs(P).max(axis=1, initial=0.0), 1e-300)[:, None]
        active = np.ones(Y.shape[0], bool)
        res = np.full(Y.shape[0], np.inf)
        for _ in range(max_iter):
            idx = np.flatnonzero(active)
            if idx.size == 0:
                break
            Pk, Dk = self.values_and_jacobian(Y[idx])
            r = (Pk - P[idx]) / scale[idx]
            rn = np.abs(r).max(axis=1)
            res[idx] = rn
            done = rn < tol
            active[idx[done]] = False
            idx, r, Dk, rn = idx[~done], r[~done], Dk[~done], rn[~done]
            if idx.size == 0:
                break
            try:
                step = np.linalg.solve(Dk, (r * scale[idx])[..., None])[..., 0]
            except np.linalg.LinAlgError:  # a singular Jacobian somewhere in the batch
                step = (np.linalg.pinv(Dk) @ (r * scale[idx])[..., None])[..., 0]
            # Backtracking: halve the step where the residual would grow.
            t = np.ones(idx.size)
            for _ in range(8):
                Ytry = Y[idx] - t[:, None] * step
                rtry = np.abs(self(Ytry) - P[idx]).max(axis=1) / scale[idx, 0]
                worse = ~(rtry < rn)
                if not worse.any():
                    break
                t[worse] *= 0.5
            Y[idx] = Y[idx] - t[:, None] * step
        return Y, res < tol * 10


def fit_eigenfunctions(A: np.ndarray, xeq: np.ndarray, X: np.ndarray, FX: np.ndarray,
                       degree: int,
                       lower: np.ndarray, upper: np.ndarray, *, solver: str = "osqp",
                       regularization: float = 1e-12) -> Eigenfunctions:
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
    """
    n = xeq.size
    lam, W, kinds = spectrum(A)
    basis = LegendreBasis(lower, upper, degree)
    nl = slice(1 + n, None)
    # Affine part of each member at x*: Υ = Ψ − Ψ(x*) − DΨ(x*)(x − x*).
    V0, J0 = basis.values_and_jacobian(xeq[None, :])
    a0, B = V0[0, nl], J0[0, nl]  # (M,), (M, n)
    V, G = basis.derivative_along(X, FX)
    dX = X - xeq
    U = V[:, nl] - a0 - dX @ B.T
    GU = G[:, nl] - FX @ B.T
    N = FX - dX @ A.T  # nonlinear part of f
    T = _real_rows(W, kinds)
    M = U.shape[1]
    C = np.zeros((M, n))
    i = 0
    while i < n:
        w = W[:, i]
        s = -(N @ w)
        if kinds[i] == 0:
            C[:, i] = _qp_least_squares(GU - lam[i].real * U, s.real, regularization, solver)
            i += 1
            continue
        a, b = lam[i].real, lam[i].imag
        R = np.block([[GU - a * U, b * U], [-b * U, GU - a * U]])
        c = _qp_least_squares(R, np.concatenate([s.real, s.imag]), regularization, solver)
        C[:, i], C[:, i + 1] = c[:M], c[M:]
        i += 2
    lin = T - B.T @ C
    const = -a0 @ C
    return Eigenfunctions(xeq, lam, kinds, basis, C, lin, const)
