"""Terrain files -> :class:`Terrain`. Every failure is an :class:`InputError` naming the file.

Formats (INTERFACE.md): ``.npy`` / ``.npz`` (array ``elevation`` or ``heights`` indexed
``[iy, ix]``, row 0 south, NaN no-data, optional scalars ``dx``, ``dy``).
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from mission_service.core.terrain import Terrain
from mission_service.errors import InputError
from mission_service.types import FloatArray

BUNDLED_TERRAIN = Path(__file__).resolve().parent.parent / "data" / "terrain_50.npz"
"""The 50 x 50 m fractal arena shipped for the demo (seed 7 of core.terrain_gen)."""


def _load_numpy(path: Path) -> tuple[FloatArray, float | None, float | None]:
    try:
        loaded = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise InputError(f"{path}: not a terrain file ({err})") from None
    if isinstance(loaded, np.ndarray):
        return np.asarray(loaded, dtype=np.float64), None, None
    with loaded as npz:
        key = next((k for k in ("elevation", "heights") if k in npz.files), None)
        if key is None:
            raise InputError(f"{path}: no array named 'elevation' or 'heights'")
        heights = np.asarray(npz[key])
        cell = {k: float(np.asarray(npz[k]).reshape(())) for k in ("dx", "dy") if k in npz.files}
    if not np.issubdtype(heights.dtype, np.number):
        raise InputError(f"{path}: heights are not numbers")
    return heights.astype(np.float64), cell.get("dx"), cell.get("dy")


def load_terrain(path: Path, *, dx_m: float | None = None, dy_m: float | None = None) -> Terrain:
    """Load a terrain file; ``dx_m``/``dy_m`` override or supply the cell sizes (default 1 m)."""
    if not path.is_file():
        raise InputError(f"{path}: no such terrain file")
    suffix = path.suffix.lower()
    if suffix in (".npy", ".npz"):
        heights, file_dx, file_dy = _load_numpy(path)
    else:
        raise InputError(f"{path}: unknown terrain format '{suffix}' (use .npy, .npz, .asc, .tif)")
    dx = dx_m if dx_m is not None else (file_dx if file_dx is not None else 1.0)
    dy = dy_m if dy_m is not None else (file_dy if file_dy is not None else dx)
    try:
        return Terrain(heights_m=heights, dx_m=dx, dy_m=dy)
    except InputError as err:
        raise InputError(f"{path}: {err}") from None
