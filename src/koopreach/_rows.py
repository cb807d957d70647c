"""Row-wise reductions of (N, n) arrays shared by every layer (imports nothing of koopreach)."""

from __future__ import annotations

import numpy as np

from ._typing import FloatArray

__all__ = ["row_max", "row_norm", "row_sumsq"]


def row_max(A: FloatArray) -> FloatArray:
    """The largest entry of each row of A (N, n), n >= 1, as ``A.max(axis=1)``.

    By n − 1 element-wise maxima of columns: numpy reduces a C-ordered
    (N, n) array along its short last axis one row at a time, about 15×
    slower at n = 4 (10 against 0.6 ms for 2·10⁵ rows).  NaN propagates as
    in ``max``; the result is a new array.
    """
    out = A[:, 0].copy()
    for j in range(1, A.shape[1]):
        np.maximum(out, A[:, j], out=out)
    return out


def row_sumsq(A: FloatArray) -> FloatArray:
    """The sum of squares of each row of A (N, n), n >= 1, as ``np.sum(A * A, axis=1)``.

    Column by column, for the reason of `row_max` (4.6 against 0.8 ms for
    2·10⁵ rows at n = 4); the same sums in the same order below eight
    columns, where numpy adds a row's entries one after the other.
    """
    out = A[:, 0] * A[:, 0]
    for j in range(1, A.shape[1]):
        out += A[:, j] * A[:, j]
    return out


def row_norm(A: FloatArray) -> FloatArray:
    """The Euclidean norm of each row of A (N, n), as ``np.linalg.norm(A, axis=1)``."""
    return np.sqrt(row_sumsq(A))
