"""What a fit reports about itself: `FitDiagnostics`, carried by every set it serves."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .._typing import FloatArray

__all__ = ["FitDiagnostics"]


@dataclass(frozen=True, eq=False)
class FitDiagnostics:
    """Diagnostics of one eigenfunction fit (immutable).

    Attributes
    ----------
    degree : int
        Total degree of the eigenfunctions' basis.
    n_segments : int
        Number of horizon segments.
    residual : float
        Relative PDE residual ``RMS(∇φ·f − λφ)/RMS(λφ)`` on held-out data
        (largest over coordinates and segments).
    condition_number : float
        Condition number of the scaled design matrix (largest).
    boundary_error : float
        Mean distance from the base set's boundary of validation states
        pulled back by the fitted flow map, relative to the set's size.
    region : tuple of ndarray
        Bounds (lower, upper) of all data of the fit (state units).
    horizon : float
        Largest time the fit covers (s).
    """

    degree: int
    n_segments: int
    residual: float
    condition_number: float
    boundary_error: float
    region: tuple[FloatArray, FloatArray]
    horizon: float

    def __getitem__(self, name: str) -> Any:
        """Field by name, as for the dict diagnostics of earlier versions."""
        try:
            return getattr(self, name)
        except AttributeError:
            raise KeyError(name) from None

    def to_dict(self) -> dict[str, Any]:
        """The fields as plain Python values (lists for the region), e.g. for JSON."""
        d = asdict(self)
        d["region"] = [np.asarray(r, float).tolist() for r in self.region]
        return d
