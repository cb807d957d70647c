"""`load`: sets saved without pickle, as a portable ``.npz`` of arrays plus JSON metadata.

`Set.save` writes what a set type can say about itself in arrays
(`Set.to_record`): balls, boxes and ellipsoids their defining arrays, a
`ReachableSet` its fitted flow map (every segment's eigenfunction and
inverse coefficients, basis boxes, chords), the data's extent, diagnostics
and base set.  `load` rebuilds the set in any process, without the system,
and it answers `level` and `contains` bitwise-identically.  The file is read
by ``numpy.load(path, allow_pickle=False)``: key ``"meta"`` holds the JSON
description, the other keys the arrays it names.  A set defined by code
(`LevelSet`, a user's subclass without `to_record`) cannot be saved:
`save` raises TypeError.
"""

from __future__ import annotations

import json
import os
import zipfile
from typing import Any

import numpy as np

from ..sets.base import FORMAT
from ..sets.convex import Ball, Box, Ellipsoid
from .reachable_set import ReachableSet

__all__ = ["load"]

#: The set types a file may name, by their ``kind``.
KINDS = {cls.__name__: cls for cls in (Ball, Box, Ellipsoid, ReachableSet)}


def from_record(meta: dict, prefix: str, arrays: Any) -> Any:
    """The set described by a `Set.to_record` record (nested base sets included)."""
    kind = meta.get("kind")
    if kind not in KINDS:
        raise ValueError(f"unknown set kind {kind!r} in the file; known: {sorted(KINDS)}")
    return KINDS[kind].from_record(meta, prefix, arrays, from_record)


def load(path: str | os.PathLike) -> Any:
    """Read a set written by `Set.save` (e.g. ``R.save("forward.npz")``).

    Parameters
    ----------
    path : str or path-like
        The ``.npz`` file.

    Returns
    -------
    Set
        The set, answering `level` and `contains` exactly as the saved one.

    Raises
    ------
    ValueError
        If the file is not a koopreach set file of this format.
    """
    try:
        archive = np.load(path, allow_pickle=False)
    except (ValueError, zipfile.BadZipFile, EOFError) as exc:  # numpy's message names neither
        raise ValueError(f"{os.fspath(path)!r} is not a koopreach set file ({exc})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ValueError(f"{os.fspath(path)!r} is not a koopreach set file (an .npy array, "
                         "not an .npz archive)")
    with archive as data:
        if "meta" not in data.files:
            raise ValueError(f"{os.fspath(path)!r} is not a koopreach set file (no 'meta')")
        meta = json.loads(str(data["meta"]))
        if meta.get("format") != FORMAT:
            raise ValueError(f"{os.fspath(path)!r} has format {meta.get('format')!r}, "
                             f"expected {FORMAT!r}")
        arrays = {k: data[k] for k in data.files}
    return from_record(meta["set"], "set", arrays)
