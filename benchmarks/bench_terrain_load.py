"""Terrain loading benchmark: ``load_terrain`` per format against what a user writes today.

For each size (square grids of fractal heights, float32 on disk, deflate where it applies):

* ``npz``: ``load_terrain`` (headers checked first, then the members read) vs ``np.load`` of
  the array plus ``Terrain(...)``;
* ``asc``: ``load_terrain`` (header first, values parsed a chunk at a time) vs
  ``np.loadtxt(skiprows=6)`` plus ``Terrain(...)``;
* ``tif``: a GeoTIFF without CRS: ``load_terrain`` vs ``rasterio.open(...).read(1)`` plus
  ``Terrain(...)``;
* ``utm``: the same heights as a UTM 32N GeoTIFF 2.8 deg east of the central meridian,
  ``load_terrain`` (resampled into the world frame by GDAL's warper) vs the same read without
  resampling (what ignoring the 1.9 deg grid convergence costs nothing for) and vs a resampling
  written with pyproj and scipy (every world cell transformed, ``map_coordinates`` order 1).

Reported: median and p95 wall time (ms) of ``--repeats`` interleaved runs, and ratios to the
plain read. Usage: ``python benchmarks/bench_terrain_load.py [--out DIR] [--sizes 512 2048]``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import rasterio
from _common import format_table, time_interleaved, write_json
from pyproj import Transformer
from rasterio.transform import Affine
from scipy.ndimage import map_coordinates

from mission_service.adapters.geodesy import GeoFrame
from mission_service.adapters.terrain_files import load_terrain
from mission_service.core.terrain import Terrain
from mission_service.core.terrain_gen import fractal_terrain


def _write(folder: Path, n: int) -> dict[str, Path]:
    heights = fractal_terrain(n, 3, cell_m=5.0, relief_m=200.0).heights_m.astype(np.float32)
    paths = {k: folder / f"dem{n}.{k}" for k in ("npz", "asc")}
    np.savez_compressed(paths["npz"], elevation=heights, dx=5.0, dy=5.0)
    with paths["asc"].open("w") as f:
        f.write(f"ncols {n}\nnrows {n}\nxllcorner 0\nyllcorner 0\ncellsize 5\nNODATA_value -1\n")
        np.savetxt(f, heights[::-1], fmt="%.3f")
    east, north = Transformer.from_crs("EPSG:4326", "EPSG:32632", always_xy=True).transform(
        11.8, 46.5
    )
    for key, crs, t in (
        ("tif", None, Affine(5.0, 0, 0, 0, -5.0, n * 5.0)),
        ("utm", "EPSG:32632", Affine(5.0, 0, round(east), 0, -5.0, round(north))),
    ):
        paths[key] = folder / f"dem{n}_{key}.tif"
        with rasterio.open(
            paths[key],
            "w",
            driver="GTiff",
            width=n,
            height=n,
            count=1,
            dtype="float32",
            crs=crs,
            transform=t,
            compress="deflate",
            predictor=3,
            tiled=True,
        ) as ds:
            ds.write(heights[::-1], 1)
    return paths


def _rasterio_read(path: Path) -> Terrain:
    with rasterio.open(path) as ds:
        rows = ds.read(1).astype(np.float64)
    return Terrain(heights_m=rows[::-1], dx_m=5.0, dy_m=5.0)


def _pyproj_scipy_resample(path: Path, like: Terrain) -> Terrain:
    """World cells -> UTM with pyproj, then order-1 spline (bilinear) in the raster's grid."""
    assert like.geo is not None
    with rasterio.open(path) as ds:
        rows = ds.read(1).astype(np.float64)
        inverse = ~ds.transform
    frame = GeoFrame(like.geo)
    to_utm = Transformer.from_crs(frame.crs, "EPSG:32632", always_xy=True)
    ix, iy = np.meshgrid(np.arange(like.nx), np.arange(like.ny))
    e, n = to_utm.transform(ix * like.dx_m, iy * like.dy_m)
    col, row = inverse @ (e, n)
    out = map_coordinates(rows, [row - 0.5, col - 0.5], order=1, cval=np.nan)
    return Terrain(heights_m=out, dx_m=like.dx_m, dy_m=like.dy_m, geo=like.geo)


def _asc_loadtxt(path: Path) -> Terrain:
    return Terrain(heights_m=np.loadtxt(path, skiprows=6)[::-1], dx_m=5.0, dy_m=5.0)


def _npz_load(path: Path) -> Terrain:
    with np.load(path) as z:
        return Terrain(heights_m=z["elevation"], dx_m=float(z["dx"]), dy_m=float(z["dy"]))


def _cases(p: dict[str, Path], world: Terrain) -> dict[str, Callable[[], Any]]:
    return {
        "npz load_terrain": lambda: load_terrain(p["npz"]),
        "npz np.load": lambda: _npz_load(p["npz"]),
        "asc load_terrain": lambda: load_terrain(p["asc"]),
        "asc np.loadtxt": lambda: _asc_loadtxt(p["asc"]),
        "tif load_terrain": lambda: load_terrain(p["tif"]),
        "tif rasterio read": lambda: _rasterio_read(p["tif"]),
        "utm load_terrain (resampled)": lambda: load_terrain(p["utm"]),
        "utm rasterio read (not resampled)": lambda: _rasterio_read(p["utm"]),
        "utm pyproj + scipy resampling": lambda: _pyproj_scipy_resample(p["utm"], world),
    }


def main(argv: list[str]) -> int:
    """Entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/bench"))
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 2048])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args(argv)
    rows: list[dict[str, object]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.sizes:
            p = _write(Path(tmp), n)
            cases = _cases(p, load_terrain(p["utm"]))
            stats = time_interleaved(cases, repeats=args.repeats)
            base = {k.split()[0]: v.median_ms for k, v in stats.items() if "load_terrain" in k}
            for name, s in stats.items():
                rows.append(
                    {
                        "size": f"{n}x{n}",
                        "case": name,
                        "median_ms": round(s.median_ms, 1),
                        "p95_ms": round(s.p95_ms, 1),
                        "vs_load_terrain": round(s.median_ms / base[name.split()[0]], 2),
                    }
                )
    print(format_table(rows))
    write_json(args.out, "bench_terrain_load", {"rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
