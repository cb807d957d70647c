"""A fit as arrays and JSON: what `ReachableSet.save` writes and `koopreach.load` reads."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..koopman.basis import Basis, LegendreBasis, MonomialBasis
from ..koopman.conjugacy import Conjugacy, Segment
from ..koopman.eigenfunctions import Eigenfunctions
from ..koopman.modes import ModeExpansion
from .diagnostics import FitDiagnostics
from .fitting import Fit

__all__ = ["fit_from_record", "fit_record"]


#: The basis families a file may name, by their ``kind``.
BASES = {cls.__name__: cls for cls in (LegendreBasis, MonomialBasis)}


def _basis_record(basis: Basis, prefix: str, arrays: dict[str, np.ndarray]) -> dict:
    arrays[f"{prefix}.lower"], arrays[f"{prefix}.upper"] = basis.lower, basis.upper
    return {"kind": type(basis).__name__, "degree": int(basis.degree)}


def _basis(meta: dict, prefix: str, arrays: Any) -> Basis:
    if meta["kind"] not in BASES:
        raise ValueError(f"unknown basis kind {meta['kind']!r} in the file; known: "
                         f"{sorted(BASES)}")
    return BASES[meta["kind"]](arrays[f"{prefix}.lower"], arrays[f"{prefix}.upper"],
                               meta["degree"])


def _ef_record(ef: Eigenfunctions, prefix: str, arrays: dict[str, np.ndarray]) -> dict:
    arrays[f"{prefix}.xeq"], arrays[f"{prefix}.eigenvalues"] = ef.xeq, ef.eigenvalues
    arrays[f"{prefix}.kinds"], arrays[f"{prefix}.coef"] = ef.kinds, ef.coef
    return {"basis": _basis_record(ef.basis, f"{prefix}.basis", arrays)}


def _ef(meta: dict, prefix: str, arrays: Any) -> Eigenfunctions:
    basis = _basis(meta["basis"], f"{prefix}.basis", arrays)
    return Eigenfunctions(arrays[f"{prefix}.xeq"], arrays[f"{prefix}.eigenvalues"],
                          arrays[f"{prefix}.kinds"], basis, arrays[f"{prefix}.coef"])


def fit_record(fit: Fit, prefix: str, arrays: dict[str, np.ndarray]) -> dict:
    """JSON description of `fit` (its base set excluded); arrays added under `prefix`."""
    segments = []
    for k, seg in enumerate(fit.conjugacy.segments):
        p = f"{prefix}.seg{k}"
        arrays[f"{p}.inverse.coef"], arrays[f"{p}.chord"] = seg.inverse.coef, seg.chord
        segments.append({"start": seg.start, "stop": seg.stop,
                         "ef": _ef_record(seg.ef, f"{p}.ef", arrays),
                         "inverse": _basis_record(seg.inverse.basis, f"{p}.inverse.basis",
                                                  arrays),
                         "start_box": None if seg.start_box is None else _basis_record(
                             seg.start_box, f"{p}.start_box", arrays),
                         "guess_error": seg.guess_error,
                         "chord_errors": list(seg.chord_errors),
                         "guess_residuals": list(seg.guess_residuals)})
    arrays[f"{prefix}.times"], arrays[f"{prefix}.slices"] = fit.times, fit.slices
    d = fit.diagnostics
    arrays[f"{prefix}.region.lower"], arrays[f"{prefix}.region.upper"] = d.region
    modes = None
    if fit.modes is not None:
        arrays[f"{prefix}.modes.exponents"] = fit.modes.exponents
        arrays[f"{prefix}.modes.zeta"] = fit.modes.zeta
        modes = {"sign": fit.modes.sign}
    return {"sign": fit.sign, "segments": segments, "modes": modes,
            "diagnostics": {k: v for k, v in d.to_dict().items() if k != "region"}}


def fit_from_record(meta: dict, prefix: str, arrays: Any, base_set: Any) -> Fit:
    """The `Fit` described by `fit_record`, over `base_set`."""
    segments = []
    for k, sm in enumerate(meta["segments"]):
        p = f"{prefix}.seg{k}"
        inverse = _basis(sm["inverse"], f"{p}.inverse.basis", arrays).polynomial(
            arrays[f"{p}.inverse.coef"])
        # Records written before these fields existed lack them: no start
        # box, unknown guess error (every row is polished), unknown guess
        # residuals (no row is settled "inside").
        box = sm.get("start_box")
        segments.append(Segment(sm["start"], sm["stop"], _ef(sm["ef"], f"{p}.ef", arrays),
                                inverse, arrays[f"{p}.chord"],
                                None if box is None else _basis(box, f"{p}.start_box", arrays),
                                sm.get("guess_error"), tuple(sm.get("chord_errors", ())),
                                tuple(sm.get("guess_residuals", ()))))
    d = meta["diagnostics"]
    diagnostics = FitDiagnostics(d["degree"], d["n_segments"], d["residual"],
                                 d["condition_number"], d["boundary_error"],
                                 (arrays[f"{prefix}.region.lower"],
                                  arrays[f"{prefix}.region.upper"]), d["horizon"])
    modes = None
    if meta["modes"] is not None:
        modes = ModeExpansion(segments[0].ef, arrays[f"{prefix}.modes.exponents"],
                              arrays[f"{prefix}.modes.zeta"], meta["modes"]["sign"])
    return Fit(base_set, meta["sign"], Conjugacy(meta["sign"], tuple(segments)),
               arrays[f"{prefix}.times"], arrays[f"{prefix}.slices"], diagnostics, modes)
