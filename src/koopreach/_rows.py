"""Row-wise reductions of (N, n) arrays shared by every layer (imports nothing of koopreach)."""

from __future__ import annotations

import numpy as np

from ._typing import FloatArray

__all__ = ["row_max"]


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
