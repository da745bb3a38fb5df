"""Terrain files -> :class:`Terrain`. Every failure is an :class:`InputError` naming the file.

Formats (INTERFACE.md):

- ``.npy`` / ``.npz``: array ``elevation`` or ``heights`` indexed ``[iy, ix]``, row 0 south,
  NaN no-data, optional scalars ``dx``, ``dy``.
- ``.asc`` (ESRI ASCII grid): header lines ``ncols``, ``nrows``, ``xllcorner|xllcenter``,
  ``yllcorner|yllcenter``, ``cellsize`` (or ``dx`` and ``dy``), optional ``NODATA_value``, then
  ``nrows`` rows of ``ncols`` numbers, the north row first. Cell sizes are metres.
- ``.tif`` / ``.tiff`` (GeoTIFF, :mod:`mission_service.adapters.geotiff`): ModelPixelScaleTag
  gives the cell sizes; north row first; a geographic raster (GTModelTypeGeoKey 2) has its
  degrees converted to metres at its centre latitude (:func:`degrees_to_metres`). A TIFF
  without ModelPixelScaleTag takes its cell sizes from the arguments, else 1 m.

Both ``.asc`` and ``.tif`` are flipped so that row 0 is the south edge; their no-data value
becomes NaN. The origin is the centre of the south-west cell (the world offsets are dropped).
"""

from __future__ import annotations

import math
import zipfile
from pathlib import Path

import numpy as np

from mission_service.adapters.geotiff import read_geotiff
from mission_service.core.terrain import Terrain
from mission_service.errors import InputError
from mission_service.types import FloatArray

BUNDLED_TERRAIN = Path(__file__).resolve().parent.parent / "data" / "terrain_50.npz"
"""The 50 x 50 m fractal arena shipped for the demo (seed 7 of core.terrain_gen)."""

WGS84_A_M = 6_378_137.0
"""WGS84 semi-major axis."""
WGS84_F = 1.0 / 298.257223563
"""WGS84 flattening."""

_Loaded = tuple[FloatArray, float | None, float | None]


def degrees_to_metres(
    scale_x_deg: float, scale_y_deg: float, latitude_deg: float
) -> tuple[float, float]:
    """Cell sizes in degrees -> metres at ``latitude_deg`` on the WGS84 ellipsoid.

    With ``e2 = f (2 - f)`` and ``w = 1 - e2 sin^2(phi)``: the meridional radius of curvature
    ``M = a (1 - e2) / w^(3/2)`` and the prime-vertical one ``N = a / sqrt(w)``, so
    ``dy = scale_y * pi/180 * M`` and ``dx = scale_x * pi/180 * N cos(phi)`` (at 45 deg,
    1 deg of latitude is 111 132 m and 1 deg of longitude 78 847 m).
    """
    phi = math.radians(latitude_deg)
    e2 = WGS84_F * (2.0 - WGS84_F)
    w = 1.0 - e2 * math.sin(phi) ** 2
    meridional = WGS84_A_M * (1.0 - e2) / w**1.5
    prime_vertical = WGS84_A_M / math.sqrt(w)
    return (
        math.radians(scale_x_deg) * prime_vertical * math.cos(phi),
        math.radians(scale_y_deg) * meridional,
    )


def _load_numpy(path: Path) -> _Loaded:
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
    elif suffix == ".asc":
        heights, file_dx, file_dy = _load_ascii_grid(path)
    elif suffix in (".tif", ".tiff"):
        heights, file_dx, file_dy = _load_geotiff(path)
    else:
        raise InputError(f"{path}: unknown terrain format '{suffix}' (use .npy, .npz, .asc, .tif)")
    dx = dx_m if dx_m is not None else (file_dx if file_dx is not None else 1.0)
    dy = dy_m if dy_m is not None else (file_dy if file_dy is not None else dx)
    try:
        return Terrain(heights_m=heights, dx_m=dx, dy_m=dy)
    except InputError as err:
        raise InputError(f"{path}: {err}") from None


def _load_ascii_grid(path: Path) -> _Loaded:
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"{path}: not an ESRI ASCII grid ({err})") from None
    tokens = text.split()
    header: dict[str, str] = {}
    k = 0
    while k + 1 < len(tokens) and tokens[k][:1].isalpha():
        header[tokens[k].lower()] = tokens[k + 1]
        k += 2
    try:
        ncols, nrows = int(header["ncols"]), int(header["nrows"])
        if "cellsize" in header:
            dx = dy = float(header["cellsize"])
        else:
            dx, dy = float(header["dx"]), float(header["dy"])
        nodata = float(header["nodata_value"]) if "nodata_value" in header else None
        values = np.array([float(t) for t in tokens[k:]], dtype=np.float64)
    except KeyError as err:
        raise InputError(f"{path}: ESRI ASCII grid header lacks {err.args[0]}") from None
    except ValueError as err:
        raise InputError(f"{path}: not an ESRI ASCII grid ({err})") from None
    if not any(key in header for key in ("xllcorner", "xllcenter")) or not any(
        key in header for key in ("yllcorner", "yllcenter")
    ):
        raise InputError(f"{path}: ESRI ASCII grid header lacks xll*/yll* corner or centre")
    if ncols < 1 or nrows < 1 or values.size != ncols * nrows:
        raise InputError(f"{path}: ESRI ASCII grid of {nrows} x {ncols} holds {values.size} values")
    grid = values.reshape(nrows, ncols)
    if nodata is not None:
        grid[grid == nodata] = np.nan
    return grid[::-1].copy(), dx, dy


def _load_geotiff(path: Path) -> _Loaded:
    tiff = read_geotiff(path)
    heights = tiff.pixels[::-1].copy()
    if tiff.pixel_scale is None:
        return heights, None, None
    scale_x, scale_y = tiff.pixel_scale
    if not (scale_x > 0 and scale_y > 0):
        raise InputError(
            f"{path}: ModelPixelScaleTag ({scale_x}, {scale_y}) is not a positive cell size"
        )
    if tiff.model_type in (None, 1):
        return heights, scale_x * tiff.linear_unit_m, scale_y * tiff.linear_unit_m
    if tiff.model_type != 2:
        raise InputError(f"{path}: unsupported GTModelTypeGeoKey {tiff.model_type}")
    if tiff.tiepoint is None:
        raise InputError(f"{path}: geographic GeoTIFF without ModelTiepointTag")
    _, tie_j, _, tie_y = tiff.tiepoint
    rows = tiff.pixels.shape[0]
    centre_j = (rows - 1) / 2.0 if tiff.pixel_is_point else rows / 2.0
    latitude = tie_y - (centre_j - tie_j) * scale_y
    if not -90.0 < latitude < 90.0:
        raise InputError(f"{path}: centre latitude {latitude} deg is not on the globe")
    dx, dy = degrees_to_metres(scale_x, scale_y, latitude)
    return heights, dx, dy
