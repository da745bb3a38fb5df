"""Make the bundled georeferenced example DEM, ``mission_service/data/dem_utm32n.tif``.

A 128 x 128 fractal terrain of 1 m cells (``core.terrain_gen``, seed 12, 15 m of relief on a
1480 m base, metres above mean sea level) written as a float32 GeoTIFF in UTM zone 32N
(EPSG:32632), its north-west corner at a whole-metre easting/northing near 46.5 N 11.6 E:
about 2.6 deg east of the zone's central meridian (9 E), where the UTM grid is turned 1.9 deg
from true north, so that the loader must resample it into the world frame. Deterministic:
running it again writes the same heights and georeferencing.

    python scripts/make_geo_dem.py [OUT.tif]
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import rasterio
from pyproj import Transformer
from rasterio.transform import Affine

from mission_service.core.terrain_gen import fractal_terrain

SIZE = 128
CELL_M = 1.0
SEED = 12
RELIEF_M = 15.0
BASE_AMSL_M = 1480.0
CRS = "EPSG:32632"
NEAR_LAT_LON = (46.5, 11.6)
NODATA = -9999.0
OUT = Path(__file__).resolve().parents[1] / "mission_service" / "data" / "dem_utm32n.tif"


def write_dem(out: Path) -> Path:
    """Write the DEM to ``out`` (GeoTIFF, deflate with the floating-point predictor)."""
    heights = fractal_terrain(SIZE, SEED, cell_m=CELL_M, relief_m=RELIEF_M).heights_m + BASE_AMSL_M
    east, north = Transformer.from_crs("EPSG:4326", CRS, always_xy=True).transform(
        NEAR_LAT_LON[1], NEAR_LAT_LON[0]
    )
    transform = Affine(CELL_M, 0.0, round(east), 0.0, -CELL_M, round(north))
    profile = {
        "driver": "GTiff",
        "width": SIZE,
        "height": SIZE,
        "count": 1,
        "dtype": "float32",
        "crs": CRS,
        "transform": transform,
        "nodata": NODATA,
        "compress": "deflate",
        "predictor": 3,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    with rasterio.open(out, "w", **profile) as ds:
        ds.write(heights[::-1].astype(np.float32), 1)  # row 0 south -> the north row first
    return out


def main(argv: list[str]) -> int:
    """Entry point: write to ``argv[0]`` or the bundled path."""
    out = write_dem(Path(argv[0]) if argv else OUT)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
