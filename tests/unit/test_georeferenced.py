"""Georeferenced worlds: world <-> WGS84 against pyproj's geodesics and ECEF, DEMs in UTM far
from the central meridian and in EPSG:4326 resampled into the world frame, SRTM ``.hgt``,
``[mission] origin``, lat/lon config positions and the bundled example DEM.

Oracles: ``pyproj.Geod`` (Karney's geodesics), pyproj's ECEF/topocentric pipeline, PROJ's
meridian convergence, and DEMs sampled in the test through pyproj and scipy's bilinear
``RegularGridInterpolator`` in the DEM's own grid.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rasterio
import rasterio.warp
from numpy.typing import NDArray
from pyproj import CRS, Geod, Proj, Transformer
from rasterio.transform import Affine
from scipy.interpolate import RegularGridInterpolator

from mission_service.adapters.geodesy import GeoFrame
from mission_service.adapters.terrain_files import BUNDLED_GEO_TERRAIN, load_terrain
from mission_service.config import config_from_mapping, load_config
from mission_service.core.terrain_gen import fractal_terrain
from mission_service.errors import InputError
from mission_service.mission_setup import load_mission
from mission_service.types import GeoReference

REPO = Path(__file__).resolve().parents[2]
GEOD = Geod(ellps="WGS84")
LATITUDES = [-60.0, 0.0, 30.0, 46.5, 70.0, 85.0, 89.0]


def _around(lat: float, lon: float, n: int, max_m: float, seed: int) -> tuple[Any, ...]:
    """``n`` random points within ``max_m`` of a centre: (lat, lon, azimuth, distance)."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(-180.0, 180.0, n)
    s = rng.uniform(0.0, max_m, n)
    lons, lats, _ = GEOD.fwd(np.full(n, lon), np.full(n, lat), az, s)
    return np.asarray(lats), np.asarray(lons), az, s


# ----------------------------------------------------------------------------- geodesy


@pytest.mark.parametrize("lat0", LATITUDES)
def test_world_is_geodesic_distance_and_azimuth_from_the_origin(lat0: float) -> None:
    frame = GeoFrame(GeoReference(lat0, 11.7))
    lats, lons, az, s = _around(lat0, 11.7, 500, 10_000.0, seed=int(lat0) + 100)
    x, y = frame.to_world(lats, lons)
    err = np.hypot(x - s * np.sin(np.radians(az)), y - s * np.cos(np.radians(az)))
    assert err.max() < 1e-3  # the contract is 0.1 m within 10 km
    back_lat, back_lon = frame.to_wgs84(x, y)
    _, _, dist = GEOD.inv(lons, lats, back_lon, back_lat)
    assert np.max(dist) < 1e-6


@pytest.mark.parametrize("lat0", LATITUDES)
def test_world_agrees_with_ecef_topocentric_east_north(lat0: float) -> None:
    lon0 = -122.3
    frame = GeoFrame(GeoReference(lat0, lon0))
    topocentric = Transformer.from_pipeline(
        "+proj=pipeline +step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={lat0} +lon_0={lon0} +h_0=0"
    )
    lats, lons, _, _ = _around(lat0, lon0, 500, 10_000.0, seed=7)
    east, north, _ = topocentric.transform(lons, lats, np.zeros_like(lats))
    x, y = frame.to_world(lats, lons)
    # The tangent plane and the projection differ by ~rho^3 / (6 R^2): 4 mm at 10 km.
    assert np.max(np.hypot(x - east, y - north)) < 0.1


@pytest.mark.parametrize("lat0", [0.0, 46.5, 70.0, 85.0])
def test_north_east_vectors_turn_by_the_meridian_convergence(lat0: float) -> None:
    frame = GeoFrame(GeoReference(lat0, 11.7))
    lons, lats, _ = GEOD.fwd([11.7] * 3, [lat0] * 3, [45.0, 120.0, -100.0], [8000.0] * 3)
    proj = Proj(frame.crs)
    factors = proj.get_factors(lons, lats)
    for k in range(3):
        x, y = (float(v) for v in frame.to_world(lats[k], lons[k]))
        nx, ny = frame.world_from_north_east(x, y, 1.0, 0.0)
        ex, ey = frame.world_from_north_east(x, y, 0.0, 1.0)
        # True north in world axes: turned from +y by PROJ's meridian convergence.
        assert math.degrees(math.atan2(-nx, ny)) == pytest.approx(
            factors.meridian_convergence[k], abs=1e-6
        )
        assert math.hypot(nx, ny) == pytest.approx(1.0, abs=1e-5)
        assert nx * ex + ny * ey == pytest.approx(0.0, abs=1e-5)  # east stays square to north
        vn, ve = frame.north_east_from_world(x, y, *frame.world_from_north_east(x, y, 3.0, -4.0))
        assert (vn, ve) == pytest.approx((3.0, -4.0), abs=1e-9)


@pytest.mark.parametrize("lat0", [46.5, 80.0])
def test_a_geodesic_zone_is_inside_its_world_disk(lat0: float) -> None:
    frame = GeoFrame(GeoReference(lat0, 11.7))
    centre_lon, centre_lat, _ = GEOD.fwd(11.7, lat0, 60.0, 9000.0)
    radius = 150.0
    zone = frame.zone_to_world(centre_lat, centre_lon, radius)
    az = np.linspace(0.0, 360.0, 3600, endpoint=False)
    lons, lats, _ = GEOD.fwd(
        np.full(az.size, centre_lon), np.full(az.size, centre_lat), az, np.full(az.size, radius)
    )
    x, y = frame.to_world(lats, lons)
    assert np.all(np.hypot(x - zone.x_m, y - zone.y_m) < zone.radius_m)
    assert zone.radius_m - radius < 0.01


def test_georeference_refuses_points_off_the_globe() -> None:
    for lat, lon in ((90.0, 0.0), (-91.0, 0.0), (0.0, 181.0), (math.nan, 0.0)):
        with pytest.raises(InputError, match="origin"):
            GeoReference(lat, lon)


# ----------------------------------------------------------------------------- DEMs

CELL_M = 5.0
SIZE = 96
UTM32N = CRS.from_epsg(32632)


def _utm_dem(tmp_path: Path, *, nodata_hole: bool = False) -> tuple[Path, NDArray[np.float64]]:
    """A fractal DEM in UTM 32N at 46.5 N 11.8 E (2.8 deg east of the central meridian)."""
    heights = fractal_terrain(SIZE, 5, cell_m=CELL_M, relief_m=60.0).heights_m + 900.0
    if nodata_hole:
        heights[40:44, 50:53] = -9999.0
    east, north = Transformer.from_crs("EPSG:4326", UTM32N, always_xy=True).transform(11.8, 46.5)
    path = tmp_path / "utm.tif"
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=SIZE,
        height=SIZE,
        count=1,
        dtype="float64",
        crs=UTM32N,
        transform=Affine(CELL_M, 0.0, round(east), 0.0, -CELL_M, round(north)),
        nodata=-9999.0,
    ) as ds:
        ds.write(heights[::-1], 1)
    return path, heights


def dem_sampler(path: Path) -> Any:
    """``f(lat, lon) -> height``: the DEM file's own grid, bilinear between pixel centres."""
    with rasterio.open(path) as ds:
        rows = ds.read(1).astype(np.float64)
        t, crs, nodata = ds.transform, ds.crs, ds.nodata
    rows[rows == nodata] = np.nan
    interp = RegularGridInterpolator(
        (np.arange(rows.shape[0]) + 0.5, np.arange(rows.shape[1]) + 0.5),
        rows,
        bounds_error=False,
    )
    to_crs = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    inverse = ~t

    def sample(lat: Any, lon: Any) -> NDArray[np.float64]:
        cx, cy = to_crs.transform(lon, lat)
        col, row = inverse @ (np.asarray(cx), np.asarray(cy))
        return np.asarray(interp(np.c_[np.ravel(row), np.ravel(col)]))

    return sample


def _assert_world_heights_match_dem(terrain: Any, dem: Path, atol_m: float) -> int:
    """Every valid world cell equals the DEM sampled at its WGS84 point; returns their count."""
    iy, ix = np.nonzero(terrain.valid)
    x, y = terrain.cell_centre_m(ix, iy)
    aeqd = CRS.from_proj4(
        f"+proj=aeqd +lat_0={terrain.geo.lat_deg} +lon_0={terrain.geo.lon_deg} +ellps=WGS84"
    )
    lon, lat = Transformer.from_crs(aeqd, "EPSG:4326", always_xy=True).transform(x, y)
    expected = dem_sampler(dem)(lat, lon)
    inside = np.isfinite(expected)
    assert inside.mean() > 0.97  # the few others sit in the outer half-pixel of the raster
    np.testing.assert_allclose(terrain.heights_m[iy, ix][inside], expected[inside], atol=atol_m)
    return int(inside.sum())


def test_utm_dem_far_from_its_meridian_is_resampled_into_true_north(tmp_path: Path) -> None:
    path, heights = _utm_dem(tmp_path)
    terrain = load_terrain(path)
    # The world origin is the centre of the south-west cell.
    with rasterio.open(path) as ds:
        sw_e, sw_n = ds.transform @ (0.5, SIZE - 0.5)
    lon, lat = Transformer.from_crs(UTM32N, "EPSG:4326", always_xy=True).transform(sw_e, sw_n)
    assert terrain.geo is not None
    assert (terrain.geo.lat_deg, terrain.geo.lon_deg) == pytest.approx((lat, lon), abs=1e-12)
    assert float(terrain.heights_m[0, 0]) == pytest.approx(heights[0, 0], abs=1e-6)
    # The premise: the UTM grid is turned by more than 1.9 deg there, 3.3 cells over the DEM.
    convergence = Proj(UTM32N).get_factors(lon, lat).meridian_convergence
    assert abs(convergence) > 1.9
    # World cells are the DEM's metres on the ground (UTM's scale factor taken out).
    k = Proj(UTM32N).get_factors(lon, lat).meridional_scale
    assert terrain.dx_m == pytest.approx(CELL_M / k, rel=1e-5)
    _assert_world_heights_match_dem(terrain, path, atol_m=1e-3)


def test_nodata_stays_impassable_after_resampling(tmp_path: Path) -> None:
    path, _ = _utm_dem(tmp_path, nodata_hole=True)
    terrain = load_terrain(path)
    frame = GeoFrame(terrain.geo)  # type: ignore[arg-type]
    with rasterio.open(path) as ds:
        hole_e, hole_n = ds.transform @ (51.5, SIZE - 42.0)
    lon, lat = Transformer.from_crs(UTM32N, "EPSG:4326", always_xy=True).transform(hole_e, hole_n)
    ix, iy = terrain.cell_of(*frame.to_world(lat, lon))
    assert not terrain.valid[iy, ix]


def test_geographic_dem_is_resampled_with_metre_cells(tmp_path: Path) -> None:
    utm, _ = _utm_dem(tmp_path)
    geographic = to_epsg4326(utm, tmp_path / "geo.tif")
    terrain = load_terrain(geographic)
    with rasterio.open(geographic) as ds:
        step_lon, step_lat = ds.transform.a, -ds.transform.e
        centre_lon, centre_lat = ds.transform @ (ds.width / 2, ds.height / 2)
    # One cell's lengths at the centre latitude: the geodesic lengths of its sides.
    lon0, lat0 = centre_lon, centre_lat
    _, _, dx = GEOD.inv(lon0 - step_lon / 2, lat0, lon0 + step_lon / 2, lat0)
    _, _, dy = GEOD.inv(lon0, lat0 - step_lat / 2, lon0, lat0 + step_lat / 2)
    assert (terrain.dx_m, terrain.dy_m) == pytest.approx((dx, dy), rel=1e-6)
    # From degrees, GDAL's warper lands within a few mm of the exact bilinear (1 mm rms).
    _assert_world_heights_match_dem(terrain, geographic, atol_m=0.01)


def to_epsg4326(src_path: Path, out: Path) -> Path:
    """The same DEM as a geographic raster, warped by GDAL at about the same resolution."""
    with rasterio.open(src_path) as src:
        transform, width, height = rasterio.warp.calculate_default_transform(
            src.crs, "EPSG:4326", src.width, src.height, *src.bounds
        )
        profile = {**src.profile, "crs": "EPSG:4326", "transform": transform}
        with rasterio.open(out, "w", **{**profile, "width": width, "height": height}) as dst:
            rasterio.warp.reproject(
                rasterio.band(src, 1),
                rasterio.band(dst, 1),
                resampling=rasterio.warp.Resampling.bilinear,
            )
    return out


def test_srtm_hgt_tile_is_georeferenced_at_its_south_west_cell(tmp_path: Path) -> None:
    heights = (fractal_terrain(1201, 9, relief_m=800.0).heights_m + 200.0).astype(">i2")
    heights[600, 600] = -32768  # SRTM's void
    path = tmp_path / "N46E011.hgt"
    path.write_bytes(heights[::-1].tobytes())
    terrain = load_terrain(path)
    assert terrain.geo is not None
    # SRTM pixel centres lie on whole degrees: the south-west one is at 46 N 11 E.
    assert (terrain.geo.lat_deg, terrain.geo.lon_deg) == pytest.approx((46.0, 11.0), abs=1e-9)
    assert float(terrain.heights_m[0, 0]) == pytest.approx(float(heights[0, 0]), abs=1e-6)
    assert int(np.count_nonzero(~terrain.valid)) > 0


def test_ascii_grid_with_a_prj_is_georeferenced(tmp_path: Path) -> None:
    path = tmp_path / "dem.asc"
    path.write_text(
        "ncols 4\nnrows 3\nxllcorner 700000\nyllcorner 5150000\ncellsize 10\n"
        "1 2 3 4\n5 6 7 8\n9 10 11 12\n"
    )
    path.with_suffix(".prj").write_text(UTM32N.to_wkt(version="WKT1_ESRI"))
    terrain = load_terrain(path)
    lon, lat = Transformer.from_crs(UTM32N, "EPSG:4326", always_xy=True).transform(
        700005.0, 5150005.0
    )
    assert terrain.geo is not None
    assert (terrain.geo.lat_deg, terrain.geo.lon_deg) == pytest.approx((lat, lon), abs=1e-12)
    assert float(terrain.heights_m[0, 0]) == pytest.approx(9.0)


def test_origin_georeferences_a_numpy_terrain_and_moves_a_dems(tmp_path: Path) -> None:
    heights = fractal_terrain(20, 1).heights_m
    np.savez(tmp_path / "t.npz", elevation=heights, dx=2.0)
    ref = GeoReference(46.5, 11.7)
    terrain = load_terrain(tmp_path / "t.npz", origin=ref)
    assert terrain.geo == ref
    np.testing.assert_array_equal(terrain.heights_m, heights)
    # On a DEM the origin becomes the world's (0, 0); the grid covers the DEM east/north of it.
    path, _ = _utm_dem(tmp_path)
    whole = load_terrain(path)
    inner = GeoFrame(whole.geo).to_wgs84(150.0, 120.0)  # type: ignore[arg-type]
    moved = load_terrain(path, origin=GeoReference(float(inner[0]), float(inner[1])))
    assert moved.nx < whole.nx and moved.ny < whole.ny
    assert float(moved.heights_m[0, 0]) == pytest.approx(
        float(dem_sampler(path)(*inner)[0]), abs=0.02
    )
    _assert_world_heights_match_dem(moved, path, atol_m=1e-3)
    with pytest.raises(InputError, match="georeferenced"):
        load_terrain(path, dx_m=2.0)


# ----------------------------------------------------------------------------- config


def test_lat_lon_mission_positions_resolve_to_world_metres() -> None:
    setup = load_mission(load_config(REPO / "configs" / "georeferenced.toml"))
    assert setup.geo is not None
    cfg = load_config(REPO / "configs" / "georeferenced.toml")
    origin = setup.geo.ref
    for given, world in (
        (cfg.mission.start_given, setup.cfg.mission.start),
        (cfg.mission.goal_given, setup.cfg.mission.goal),
    ):
        az, _, s = GEOD.inv(origin.lon_deg, origin.lat_deg, given.lon, given.lat)  # type: ignore[union-attr]
        expected = (s * math.sin(math.radians(az)), s * math.cos(math.radians(az)))
        assert world == pytest.approx(expected, abs=1e-3)
    assert setup.cfg.mission.home_xy == setup.cfg.mission.start


def test_lat_lon_needs_a_georeferenced_world(tmp_path: Path) -> None:
    np.savez(tmp_path / "t.npz", elevation=np.zeros((20, 20)))
    cfg = config_from_mapping(
        {"mission": {"terrain": str(tmp_path / "t.npz"), "goal": {"lat": 46.5, "lon": 11.7}}}
    )
    with pytest.raises(InputError, match=r"mission\.goal: .*not georeferenced"):
        load_mission(cfg)
    with pytest.raises(InputError, match=r"mission\.goal"):
        _ = cfg.mission.goal  # unresolved: only load_mission makes world metres of it
    origin = {"lat": 46.5, "lon": 11.7}
    goal_lon, goal_lat, _ = GEOD.fwd(11.7, 46.5, 45.0, 15.0 * math.sqrt(2))
    cfg = config_from_mapping(
        {
            "mission": {
                "terrain": str(tmp_path / "t.npz"),
                "origin": origin,
                "goal": {"lat": goal_lat, "lon": goal_lon},
            }
        }
    )
    assert load_mission(cfg).cfg.mission.goal == pytest.approx((15.0, 15.0), abs=1e-6)


# ----------------------------------------------------------------------------- bundled DEM


def test_bundled_dem_is_what_its_script_makes(tmp_path: Path) -> None:
    out = tmp_path / "dem.tif"
    subprocess.run(
        [sys.executable, str(REPO / "scripts" / "make_geo_dem.py"), str(out)], check=True
    )
    with rasterio.open(out) as made, rasterio.open(BUNDLED_GEO_TERRAIN) as bundled:
        assert made.crs == bundled.crs == CRS.from_epsg(32632)
        assert made.transform == bundled.transform
        np.testing.assert_array_equal(made.read(1), bundled.read(1))
        centre = bundled.transform @ (bundled.width / 2, bundled.height / 2)
    lon, lat = Transformer.from_crs(UTM32N, "EPSG:4326", always_xy=True).transform(*centre)
    assert abs(Proj(UTM32N).get_factors(lon, lat).meridian_convergence) > 1.8
    assert Affine.identity() != made.transform
