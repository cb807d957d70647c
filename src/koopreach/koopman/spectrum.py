"""Eigenvalues and left eigenvectors of a linearization, in real coordinates.

The principal eigenfunctions (`koopreach.koopman.eigenfunctions`) are built
on the spectrum of ``A = Df(x*)``: `spectrum` orders the eigenvalues with
each conjugate pair adjacent and checks the method's assumptions
(hyperbolic, diagonalizable); `real_rows` gives the real linear part of each
real coordinate (Re φ, Im φ of a pair).
"""

from __future__ import annotations

import numpy as np

__all__ = ["real_rows", "spectrum"]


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


def real_rows(W: np.ndarray, kinds: np.ndarray) -> np.ndarray:
    """T (n, n): column i is Re w or Im w, the linear part of coordinate i.

    Column i of W for ``kinds[i] == 2`` holds conj(w), hence the sign.
    """
    return np.where(kinds == 2, -W.imag, W.real)
