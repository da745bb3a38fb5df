"""Terrain files -> :class:`Terrain`. Every failure is an :class:`InputError` naming the file.

Formats (INTERFACE.md, "Terrain and obstacles" and "Georeferenced worlds"):

- ``.npy`` / ``.npz``: array ``elevation`` or ``heights`` indexed ``[iy, ix]``, row 0 south,
  NaN no-data, optional scalars ``dx``, ``dy`` (metres). Read here, header first.
- ``.asc`` (ESRI ASCII grid): header lines ``ncols``, ``nrows``, ``xllcorner|xllcenter``,
  ``yllcorner|yllcenter``, ``cellsize`` (or ``dx`` and ``dy``), optional ``NODATA_value``, then
  ``nrows`` rows of ``ncols`` numbers, the north row first; cell sizes in metres. Read here; with
  a ``.prj`` beside it (its CRS) it is a georeferenced raster and goes to GDAL like the rest.
- Anything else is opened with rasterio (GDAL): GeoTIFF (any CRS, tiled, BigTIFF, COG), SRTM
  ``.hgt``, VRT mosaics, ... The first band is the height, its no-data value becomes NaN.
  A raster with a geographic or projected CRS is **georeferenced**: the world frame is the
  local plane of :mod:`mission_service.adapters.geodesy` at the centre of its south-west cell
  (or at ``origin``), and the raster is resampled into it (GDAL's bilinear warper, exact
  transformation, NaN outside the raster) on a grid that starts at the origin, with the cell
  sizes the raster has at its centre in metres. A raster without a CRS (or with a local one)
  keeps its grid: the cell sizes of its geotransform, else the arguments, else 1 m.

Rows stored north first are flipped so that row 0 is the south edge. ``origin`` georeferences a
terrain that has no CRS (its south-west cell centre is there) and moves the world origin of one
that has (the grid then covers the raster east and north of it).

Bounds, checked from the header before anything is decoded: at most ``max_cells`` cells (the
file's grid and the resampled one); a ``.npz`` member's declared size must be what its header
says and within deflate's 1032:1 ratio of its compressed size; numeric dtypes only; cell sizes
within [``MIN_CELL_M``, ``MAX_CELL_M``].
"""

from __future__ import annotations

import io
import logging
import math
import struct
import warnings
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from tokenize import TokenError
from typing import IO, Any

import numpy as np
import rasterio
import rasterio.errors
import rasterio.warp
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError, ProjError
from rasterio._err import CPLE_BaseError  # GDAL's errors (not in rasterio.errors)
from rasterio.transform import Affine

from mission_service.adapters.geodesy import WGS84, GeoFrame
from mission_service.core.terrain import Terrain
from mission_service.errors import InputError
from mission_service.types import DEFAULT_MAX_CELLS, FloatArray, GeoReference

logging.getLogger("rasterio").addHandler(logging.NullHandler())  # GDAL notes never hit stderr

BUNDLED_TERRAIN = Path(__file__).resolve().parent.parent / "data" / "terrain_50.npz"
"""The 50 x 50 m fractal arena shipped for the demo (seed 7 of core.terrain_gen)."""

BUNDLED_GEO_TERRAIN = Path(__file__).resolve().parent.parent / "data" / "dem_utm32n.tif"
"""A 128 x 128 m fractal DEM in UTM zone 32N, 2 deg east of its central meridian (scripts/)."""

MIN_CELL_M = 0.01
"""The smallest cell size accepted (1 cm): below it a route build would never end."""

MAX_CELL_M = 10_000.0
"""The largest cell size accepted (10 km)."""

NPY_MAX_HEADER_BYTES = 10_000
"""numpy's own limit on a ``.npy`` header (``max_header_size``); longer is refused unread."""

DEFLATE_MAX_RATIO = 1032
"""Deflate cannot inflate more than 1032:1; a member that claims more is malformed."""

_ASC_KEYS = frozenset(
    [
        "ncols",
        "nrows",
        "xllcorner",
        "xllcenter",
        "yllcorner",
        "yllcenter",
        "cellsize",
        "dx",
        "dy",
        "nodata_value",
    ]
)
_ASC_CHUNK_BYTES = 1 << 22
_ASC_MAX_VALUE_BYTES = 64
"""An ``.asc`` value with its separator takes at most this many bytes (a longer file is not
the grid its header declares)."""


@dataclass(frozen=True, eq=False)
class _Grid:
    heights: FloatArray
    """Row 0 south, NaN for no data."""
    dx_m: float | None
    dy_m: float | None
    geo: GeoReference | None = None


def load_terrain(
    path: Path,
    *,
    dx_m: float | None = None,
    dy_m: float | None = None,
    origin: GeoReference | None = None,
    max_cells: int = DEFAULT_MAX_CELLS,
) -> Terrain:
    """Load a terrain file; ``dx_m``/``dy_m`` override or supply the cell sizes (default 1 m).

    ``origin`` georeferences it (see the module docstring); ``max_cells`` bounds its size.
    """
    if not path.is_file():
        raise InputError(f"{path}: no such terrain file")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npy":
            grid = _Grid(_read_npy(path, max_cells), None, None)
        elif suffix == ".npz":
            grid = _read_npz(path, max_cells)
        elif suffix == ".asc" and not path.with_suffix(".prj").is_file():
            grid = _read_ascii_grid(path, max_cells)
        else:
            grid = _read_raster(path, max_cells, origin)
    except InputError as err:
        raise InputError(f"{path}: {err}") from None
    if grid.geo is not None and (dx_m is not None or dy_m is not None):
        raise InputError(f"{path}: georeferenced (its CRS gives the cell sizes): drop --dx/--dy")
    dx = dx_m if dx_m is not None else (grid.dx_m if grid.dx_m is not None else 1.0)
    dy = dy_m if dy_m is not None else (grid.dy_m if grid.dy_m is not None else dx)
    if not (MIN_CELL_M <= dx <= MAX_CELL_M and MIN_CELL_M <= dy <= MAX_CELL_M):
        raise InputError(
            f"{path}: cell size dx={dx} m, dy={dy} m: each must be positive and within "
            f"[{MIN_CELL_M}, {MAX_CELL_M:g}] m"
        )
    geo = grid.geo if grid.geo is not None else origin
    try:
        return Terrain(heights_m=grid.heights, dx_m=dx, dy_m=dy, geo=geo)
    except InputError as err:
        raise InputError(f"{path}: {err}") from None


def _check_cells(shape: tuple[int, ...], max_cells: int, what: str) -> None:
    if any(n < 0 for n in shape):
        raise InputError(f"{what} has a negative dimension {shape}")
    cells = math.prod(shape)
    if cells > max_cells:
        dims = " x ".join(str(n) for n in shape)
        raise InputError(f"{what} of {dims} = {cells} cells exceeds max_cells = {max_cells}")


# --------------------------------------------------------------------------- .npy / .npz


def _npy_header(head: bytes) -> tuple[tuple[int, ...], bool, np.dtype[Any], int]:
    """``(shape, fortran_order, dtype, data offset)`` from the first bytes of a ``.npy``."""
    stream = io.BytesIO(head)
    try:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(
                stream, max_header_size=NPY_MAX_HEADER_BYTES
            )
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(
                stream, max_header_size=NPY_MAX_HEADER_BYTES
            )
        else:
            raise InputError(f"npy format version {version} is not read (only 1.0 and 2.0)")
    except (ValueError, EOFError, SyntaxError, TypeError, struct.error, TokenError) as err:
        raise InputError(f"not a .npy array ({_one_line(err)})") from None
    if dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None:
        raise InputError(f"heights of dtype {dtype} are not plain numbers")
    if dtype.kind not in "iuf":
        raise InputError(f"heights of dtype {dtype} are not integers or floats")
    return tuple(int(n) for n in shape), bool(fortran), dtype, stream.tell()


def _npy_array(stream: IO[bytes], max_cells: int, what: str, declared: int | None) -> FloatArray:
    """One ``.npy`` array from a stream, its header checked before its data is read.

    ``declared`` is the stream's total size when known (a file, a zip member): it must be
    exactly the header's size plus the data's.
    """
    head = stream.read(NPY_MAX_HEADER_BYTES + 128)
    shape, fortran, dtype, offset = _npy_header(head)
    _check_cells(shape, max_cells, what)
    nbytes = math.prod(shape) * dtype.itemsize
    if declared is not None and declared != offset + nbytes:
        raise InputError(
            f"{what} declares {declared} bytes, its header {offset + nbytes} "
            f"({' x '.join(map(str, shape))} of {dtype})"
        )
    data = head[offset:] + stream.read(max(nbytes - (len(head) - offset), 0))
    if len(data) < nbytes:
        raise InputError(f"{what} is truncated ({len(data)} of {nbytes} data bytes)")
    flat = np.frombuffer(data[:nbytes], dtype=dtype)
    return flat.reshape(shape, order="F" if fortran else "C").astype(np.float64)


def _read_npy(path: Path, max_cells: int) -> FloatArray:
    try:
        with path.open("rb") as f:
            heights = _npy_array(f, max_cells, "array", path.stat().st_size)
    except OSError as err:
        raise InputError(f"cannot read: {err.strerror}") from None
    if heights.ndim != 2:
        raise InputError(f"heights must be a 2-D grid, got shape {heights.shape}")
    return heights


def _npz_member(zf: zipfile.ZipFile, info: zipfile.ZipInfo, max_cells: int) -> FloatArray:
    what = f"member {info.filename}"
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise InputError(f"{what}: compression {info.compress_type} is not read (stored, deflate)")
    ratio = 1 if info.compress_type == zipfile.ZIP_STORED else DEFLATE_MAX_RATIO
    limit = info.compress_size * ratio
    if info.file_size > limit:
        raise InputError(
            f"{what} declares {info.file_size} bytes from {info.compress_size} compressed"
        )
    with zf.open(info) as member:
        return _npy_array(member, max_cells, what, info.file_size)


def _read_npz(path: Path, max_cells: int) -> _Grid:
    try:
        with zipfile.ZipFile(path) as zf:
            members = {i.filename.removesuffix(".npy"): i for i in zf.infolist()}
            key = next((k for k in ("elevation", "heights") if k in members), None)
            if key is None:
                raise InputError("no array named 'elevation' or 'heights'")
            heights = _npz_member(zf, members[key], max_cells)
            cell = {}
            for name in ("dx", "dy"):
                if name in members:
                    value = _npz_member(zf, members[name], 1)
                    if value.size != 1:
                        raise InputError(f"'{name}' must be one number, got shape {value.shape}")
                    cell[name] = float(value.reshape(()))
    except (OSError, zipfile.BadZipFile, zlib.error, EOFError, RuntimeError) as err:
        raise InputError(f"not a terrain file ({_one_line(err)})") from None
    except (ValueError, NotImplementedError) as err:  # zipfile's own malformed-entry errors
        raise InputError(f"not a terrain file ({_one_line(err)})") from None
    if heights.ndim != 2:
        raise InputError(f"'{key}' must be a 2-D grid, got shape {heights.shape}")
    return _Grid(heights, cell.get("dx"), cell.get("dy"))


# --------------------------------------------------------------------------- .asc


def _read_ascii_grid(path: Path, max_cells: int) -> _Grid:
    """The header is the leading ``key value`` lines with a known key (``nan`` is a value)."""
    try:
        with path.open("rb") as f:
            size = path.stat().st_size
            header, data_start = _ascii_header(f.read(4096))
            ncols, nrows, dx, dy, nodata = _ascii_fields(header)
            _check_cells((nrows, ncols), max_cells, "ESRI ASCII grid")
            if size - data_start > ncols * nrows * _ASC_MAX_VALUE_BYTES:
                raise InputError(f"{size} bytes is more than {nrows} x {ncols} numbers take")
            f.seek(data_start)
            values = _ascii_values(f, ncols * nrows)
    except OSError as err:
        raise InputError(f"cannot read: {err.strerror}") from None
    grid = values.reshape(nrows, ncols)
    if nodata is not None:
        grid[grid == nodata] = np.nan
    return _Grid(grid[::-1].copy(), dx, dy)


def _ascii_header(head: bytes) -> tuple[dict[str, str], int]:
    header: dict[str, str] = {}
    pos = 0
    for line in head.splitlines(keepends=True):
        words = line.split()
        try:
            key = words[0].decode("ascii").lower() if words else ""
        except UnicodeDecodeError:
            break
        if key not in _ASC_KEYS or len(words) != 2:
            break
        header[key] = words[1].decode("ascii", errors="replace")
        pos += len(line)
    return header, pos


def _ascii_fields(header: dict[str, str]) -> tuple[int, int, float, float, float | None]:
    try:
        ncols, nrows = int(header["ncols"]), int(header["nrows"])
        if "cellsize" in header:
            dx = dy = float(header["cellsize"])
        else:
            dx, dy = float(header["dx"]), float(header["dy"])
        nodata = float(header["nodata_value"]) if "nodata_value" in header else None
    except KeyError as err:
        raise InputError(f"ESRI ASCII grid header lacks {err.args[0]}") from None
    except ValueError as err:
        raise InputError(f"not an ESRI ASCII grid header ({err})") from None
    if not (
        {"xllcorner", "xllcenter"} & header.keys() and {"yllcorner", "yllcenter"} & header.keys()
    ):
        raise InputError("ESRI ASCII grid header lacks xll*/yll* corner or centre")
    if ncols < 1 or nrows < 1:
        raise InputError(f"ESRI ASCII grid of {nrows} x {ncols} cells")
    return ncols, nrows, dx, dy, nodata


def _ascii_values(f: IO[bytes], count: int) -> FloatArray:
    """``count`` whitespace-separated numbers, parsed a chunk at a time."""
    out = np.empty(count, dtype=np.float64)
    n = 0
    tail = b""
    while True:
        chunk = f.read(_ASC_CHUNK_BYTES)
        text = tail + chunk
        if chunk:
            cut = max(text.rfind(b" "), text.rfind(b"\n"), text.rfind(b"\t"), text.rfind(b"\r"))
            text, tail = (text[: cut + 1], text[cut + 1 :]) if cut >= 0 else (b"", text)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error", DeprecationWarning)  # numpy < 2.3: a bad token
                values = np.fromstring(text.decode("ascii"), dtype=np.float64, sep=" ")
        except (ValueError, DeprecationWarning, UnicodeDecodeError) as err:
            raise InputError(f"not an ESRI ASCII grid ({_one_line(err)})") from None
        if n + values.size > count:
            raise InputError(f"ESRI ASCII grid holds more than the {count} values of its header")
        out[n : n + values.size] = values
        n += values.size
        if not chunk:
            break
    if n != count:
        raise InputError(f"ESRI ASCII grid of {count} cells holds {n} values")
    return out


# --------------------------------------------------------------------------- rasters (GDAL)


@contextmanager
def _gdal_errors() -> Iterator[None]:
    """GDAL's and PROJ's failures as one-line InputErrors; their warnings silenced."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
            yield
    except (rasterio.errors.RasterioError, CPLE_BaseError, CRSError, ProjError, OSError) as err:
        raise InputError(f"not a terrain raster GDAL reads ({_one_line(err)})") from None
    except (ValueError, MemoryError, OverflowError) as err:
        raise InputError(f"malformed raster ({_one_line(err)})") from None


def _read_raster(path: Path, max_cells: int, origin: GeoReference | None) -> _Grid:
    with _gdal_errors(), rasterio.open(path) as ds:
        _check_cells((ds.height, ds.width), max_cells, "raster")
        if ds.count != 1:
            raise InputError(f"raster has {ds.count} bands; a terrain has one (heights)")
        if not np.issubdtype(np.dtype(ds.dtypes[0]), np.number) or "complex" in ds.dtypes[0]:
            raise InputError(f"raster band of type {ds.dtypes[0]} is not heights")
        crs = None if ds.crs is None else CRS.from_wkt(ds.crs.to_wkt())
        if crs is not None and (crs.is_geographic or crs.is_projected):
            if ds.transform.is_identity:
                raise InputError("raster has a CRS but no geotransform")
            return _resample(ds, crs, max_cells, origin)
        return _plain_raster(ds)


def _plain_raster(ds: Any) -> _Grid:
    """A raster with no CRS (or a local one): its own grid, flipped to row 0 south."""
    heights = np.ma.filled(ds.read(1, masked=True).astype(np.float64), np.nan)
    t: Affine = ds.transform
    if t.is_identity:
        return _Grid(heights[::-1].copy(), None, None)
    if t.b != 0 or t.d != 0:
        raise InputError(f"raster grid is rotated ({t.b}, {t.d}) and has no CRS")
    unit = 1.0 if ds.crs is None else float(ds.crs.units_factor[1])
    if t.a < 0:
        heights = heights[:, ::-1]
    if t.e < 0:
        heights = heights[::-1]
    return _Grid(heights.copy(), abs(t.a) * unit, abs(t.e) * unit)


def _resample(ds: Any, crs: CRS, max_cells: int, origin: GeoReference | None) -> _Grid:
    """A georeferenced raster on the world grid (see the module docstring)."""
    t: Affine = ds.transform
    w, h = ds.width, ds.height
    if origin is None:
        corners = [t @ (c, r) for c in (0.5, w - 0.5) for r in (0.5, h - 0.5)]
        sw = min(corners, key=lambda p: p[0] + p[1])
        lon, lat = Transformer.from_crs(crs, WGS84, always_xy=True).transform(*sw)
        origin = GeoReference(float(lat), float(lon))
    frame = GeoFrame(origin)
    to_world = Transformer.from_crs(crs, frame.crs, always_xy=True)
    # Cell sizes: the world lengths of one pixel step along a row and a column at the centre.
    cols = np.array([w / 2 - 0.5, w / 2 + 0.5, w / 2, w / 2])
    rows = np.array([h / 2, h / 2, h / 2 - 0.5, h / 2 + 0.5])
    cx, cy = to_world.transform(*(t @ (cols, rows)))
    dx = float(np.hypot(cx[1] - cx[0], cy[1] - cy[0]))
    dy = float(np.hypot(cx[3] - cx[2], cy[3] - cy[2]))
    # The world grid spans the raster's pixel centres east and north of the origin.
    edge_c = np.concatenate([np.arange(w), np.arange(w), np.zeros(h), np.full(h, w - 1)]) + 0.5
    edge_r = np.concatenate([np.zeros(w), np.full(w, h - 1), np.arange(h), np.arange(h)]) + 0.5
    bx, by = to_world.transform(*(t @ (edge_c, edge_r)))
    if not (np.all(np.isfinite(bx)) and np.all(np.isfinite(by)) and dx > 0 and dy > 0):
        raise InputError("raster footprint does not transform to the world frame")
    if not (MIN_CELL_M <= dx <= MAX_CELL_M and MIN_CELL_M <= dy <= MAX_CELL_M):
        raise InputError(f"cell size {dx:.4g} x {dy:.4g} m is outside [{MIN_CELL_M}, 10000] m")
    nx = math.floor(float(np.max(bx)) / dx + 1e-9) + 1
    ny = math.floor(float(np.max(by)) / dy + 1e-9) + 1
    if nx < 2 or ny < 2:
        raise InputError("raster has no 2 x 2 world cells east and north of the origin")
    _check_cells((ny, nx), max_cells, "world grid")
    north_up = np.full((ny, nx), np.nan, dtype=np.float64)
    rasterio.warp.reproject(
        source=rasterio.band(ds, 1),
        destination=north_up,
        src_transform=t,
        src_crs=ds.crs,
        src_nodata=ds.nodata,
        dst_transform=Affine(dx, 0.0, -dx / 2, 0.0, -dy, (ny - 1) * dy + dy / 2),
        dst_crs=frame.crs.to_wkt(),
        dst_nodata=np.nan,
        resampling=rasterio.warp.Resampling.bilinear,
        tolerance=0.0,  # the exact transformation at every cell, not GDAL's approximation
        XSCALE=1,  # plain bilinear between the 4 pixel centres around each point (GDAL
        YSCALE=1,  # otherwise widens the kernel where a chunk's window is larger, as rotated)
    )
    return _Grid(north_up[::-1].copy(), dx, dy, origin)


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__
