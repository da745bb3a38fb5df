"""The stub's own terrain: what its plant stands on, read independently of the service.

Formats: ``.npy`` / ``.npz`` (``elevation`` or ``heights`` ``[iy, ix]``, row 0 south, optional
``dx``, ``dy``), ESRI ASCII ``.asc`` (north row first) and any raster GDAL reads (rasterio).
A raster with a geographic or projected CRS is a :class:`DemTerrain`, sampled at WGS84 points
(pyproj into its CRS, bilinear between its pixel centres); every other terrain is a
:class:`GridTerrain` in the grid's own metres, cell ``(ix, iy)`` centred at ``(ix dx, iy dy)``.
No-data cells (NaN, the raster's nodata) take the highest valid height.
"""

from __future__ import annotations

import math
import warnings
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sitl_stub.errors import StubInputError

FloatGrid = NDArray[np.float64]
MAX_CELLS = 4096 * 4096
"""The largest terrain the stub loads."""


def _filled(heights: FloatGrid) -> FloatGrid:
    grid = np.asarray(heights, dtype=np.float64)
    if grid.ndim != 2 or min(grid.shape) < 2 or grid.size > MAX_CELLS:
        raise StubInputError(f"heights must be a 2-D grid of 2 x 2 to 4096^2, got {grid.shape}")
    finite = np.isfinite(grid)
    if not finite.any():
        raise StubInputError("the terrain has no valid height")
    return np.where(finite, grid, float(grid[finite].max()))


def _bilinear(h: FloatGrid, fx: float, fy: float) -> float:
    """``H = (1-u)(1-v) h00 + u (1-v) h10 + (1-u) v h01 + u v h11`` at fractional cell
    coordinates ``(fx, fy)`` of ``h[iy, ix]``, clamped to the grid."""
    ny, nx = h.shape
    fx = min(max(fx, 0.0), nx - 1.0)
    fy = min(max(fy, 0.0), ny - 1.0)
    ix, iy = min(int(fx), nx - 2), min(int(fy), ny - 2)
    u, v = fx - ix, fy - iy
    return float(
        (1 - u) * (1 - v) * h[iy, ix]
        + u * (1 - v) * h[iy, ix + 1]
        + (1 - u) * v * h[iy + 1, ix]
        + u * v * h[iy + 1, ix + 1]
    )


class GridTerrain:
    """A height grid in its own metres (row 0 south)."""

    def __init__(self, heights: FloatGrid, dx_m: float, dy_m: float) -> None:
        if not (0.01 <= dx_m <= 10_000.0 and 0.01 <= dy_m <= 10_000.0):
            raise StubInputError(f"cell sizes {dx_m} x {dy_m} m are not in [0.01, 10000] m")
        self.heights = _filled(heights)
        self.dx_m, self.dy_m = dx_m, dy_m

    def contains(self, x_m: float, y_m: float) -> bool:
        """True on the grid's cell-centre rectangle."""
        ny, nx = (int(n) for n in self.heights.shape)
        return 0.0 <= x_m <= (nx - 1) * self.dx_m and 0.0 <= y_m <= (ny - 1) * self.dy_m

    def height_at(self, x_m: float, y_m: float) -> float:
        """Bilinear height at a grid point (clamped to the edge)."""
        return _bilinear(self.heights, x_m / self.dx_m, y_m / self.dy_m)


class DemTerrain:
    """A georeferenced raster, sampled at WGS84 points."""

    def __init__(self, file_rows: FloatGrid, transform: Any, crs: Any) -> None:
        from pyproj import CRS, Transformer

        self.heights = _filled(file_rows)  # row 0 is the file's first row
        self._inverse = ~transform
        self._to_crs = Transformer.from_crs(
            CRS.from_epsg(4326), CRS.from_wkt(crs.to_wkt()), always_xy=True
        )

    def height_at_wgs84(self, lat_deg: float, lon_deg: float) -> float:
        """Bilinear height at a WGS84 point (clamped to the raster)."""
        x, y = self._to_crs.transform(lon_deg, lat_deg)
        col, row = self._inverse @ (x, y)
        return _bilinear(self.heights, col - 0.5, row - 0.5)  # pixel centres at +0.5


def read_terrain(path: Path) -> GridTerrain | DemTerrain:
    """The terrain in a file; StubInputError (naming it) when it is not one."""
    if not path.is_file():
        raise StubInputError(f"--terrain {path}: no such file")
    try:
        suffix = path.suffix.lower()
        if suffix in (".npy", ".npz"):
            return _read_numpy(path)
        if suffix == ".asc" and not path.with_suffix(".prj").is_file():
            return _read_ascii(path)
        return _read_raster(path)
    except StubInputError as err:
        raise StubInputError(f"--terrain {path}: {err}") from None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        raise StubInputError(f"--terrain {path}: not a terrain ({err})") from None


def _read_numpy(path: Path) -> GridTerrain:
    loaded = np.load(path, allow_pickle=False)
    if isinstance(loaded, np.ndarray):
        return GridTerrain(_numeric(loaded), 1.0, 1.0)
    with loaded:
        key = next((k for k in ("elevation", "heights") if k in loaded.files), None)
        if key is None:
            raise StubInputError("no array named 'elevation' or 'heights'")
        dx = float(loaded["dx"]) if "dx" in loaded.files else 1.0
        dy = float(loaded["dy"]) if "dy" in loaded.files else dx
        return GridTerrain(_numeric(loaded[key]), dx, dy)


def _numeric(array: NDArray[Any]) -> FloatGrid:
    if array.dtype.kind not in "iuf":
        raise StubInputError(f"heights of dtype {array.dtype} are not numbers")
    return array.astype(np.float64)


def _read_ascii(path: Path) -> GridTerrain:
    lines = path.read_text(encoding="ascii").splitlines()
    header: dict[str, float] = {}
    keys = {"ncols", "nrows", "xllcorner", "xllcenter", "yllcorner", "yllcenter", "cellsize"}
    keys |= {"dx", "dy", "nodata_value"}
    while lines and (words := lines[0].split()) and words[0].lower() in keys:
        header[words[0].lower()] = float(words[1])
        lines.pop(0)
    ncols, nrows = int(header["ncols"]), int(header["nrows"])
    if ncols * nrows > MAX_CELLS:
        raise StubInputError(f"{nrows} x {ncols} cells is more than the stub loads")
    values = np.array(" ".join(lines).split(), dtype=np.float64)
    if values.size != ncols * nrows:
        raise StubInputError(f"{values.size} values for {nrows} x {ncols} cells")
    grid = values.reshape(nrows, ncols)[::-1]
    if "nodata_value" in header:
        grid = np.where(grid == header["nodata_value"], np.nan, grid)
    dx = header.get("cellsize", header.get("dx", math.nan))
    return GridTerrain(grid, dx, header.get("cellsize", header.get("dy", dx)))


def _read_raster(path: Path) -> GridTerrain | DemTerrain:
    import rasterio
    import rasterio.errors
    from rasterio._err import CPLE_BaseError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
            with rasterio.open(path) as ds:
                if ds.width * ds.height > MAX_CELLS:
                    raise StubInputError(f"{ds.height} x {ds.width} cells is more than it loads")
                rows = np.ma.filled(ds.read(1, masked=True).astype(np.float64), np.nan)
                t, crs = ds.transform, ds.crs
    except (rasterio.errors.RasterioError, CPLE_BaseError) as err:
        raise StubInputError(f"not a raster GDAL reads ({err})") from None
    if crs is not None and (crs.is_geographic or crs.is_projected):
        return DemTerrain(rows, t, crs)
    if t.b != 0 or t.d != 0:
        raise StubInputError("a rotated grid without a CRS")
    rows = rows[::-1] if t.e < 0 or t.is_identity else rows  # north row first
    return GridTerrain(rows[:, ::-1] if t.a < 0 else rows, abs(t.a), abs(t.e))
