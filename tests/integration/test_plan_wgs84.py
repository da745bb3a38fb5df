"""``plan --wgs84`` and ``plan --geojson`` on the bundled UTM DEM and the same DEM in EPSG:4326
(issue 12's done-when): the same path cost within 3 %, waypoint altitudes equal to the DEM
sampled through pyproj plus the clearance, and a lat/lon zone's radius kept by geodesic
distance (``pyproj.Geod``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pyproj import Geod

from mission_service.adapters.terrain_files import BUNDLED_GEO_TERRAIN
from mission_service.cli import main
from tests.faults.test_bad_files import _cli
from tests.unit.test_georeferenced import dem_sampler, to_epsg4326

GEOD = Geod(ellps="WGS84")
START = "46.4989628,11.6001029"
GOAL = "46.4997545,11.6013796"
ZONE = (46.4993, 11.6007, 15.0)
CLEARANCE_M = 2.5


def _plan(tmp_path: Path, terrain: Path, name: str) -> tuple[dict[str, Any], dict[str, Any]]:
    out, geojson = tmp_path / f"{name}.json", tmp_path / f"{name}.geojson"
    code = main(
        [
            "plan",
            "--terrain",
            str(terrain),
            "--wgs84",
            "--start",
            START,
            "--goal",
            GOAL,
            "--no-fly",
            ",".join(map(str, ZONE)),
            "--clearance-m",
            str(CLEARANCE_M),
            "--json",
            str(out),
            "--geojson",
            str(geojson),
        ]
    )
    assert code == 0
    return json.loads(out.read_text()), json.loads(geojson.read_text())


@pytest.fixture(scope="module")
def plans(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Any, Any]]:
    tmp = tmp_path_factory.mktemp("wgs84")
    geographic = to_epsg4326(BUNDLED_GEO_TERRAIN, tmp / "dem_4326.tif")
    return {
        "utm": _plan(tmp, BUNDLED_GEO_TERRAIN, "utm"),
        "epsg4326": _plan(tmp, geographic, "epsg4326"),
    }


def test_utm_and_geographic_dems_give_the_same_cost(plans: dict[str, Any]) -> None:
    utm, geo = plans["utm"][0], plans["epsg4326"][0]
    assert geo["cost"] == pytest.approx(utm["cost"], rel=0.03)
    assert geo["length_m"] == pytest.approx(utm["length_m"], rel=0.03)


@pytest.mark.parametrize("which", ["utm", "epsg4326"])
def test_waypoint_altitudes_are_the_dem_plus_clearance(plans: dict[str, Any], which: str) -> None:
    doc = plans[which][0]
    wgs84 = np.array(doc["waypoints_wgs84"])
    assert len(wgs84) == len(doc["waypoints"])
    np.testing.assert_array_equal(wgs84[:, 2], np.array(doc["waypoints"])[:, 2])  # z is AMSL
    dem = dem_sampler(BUNDLED_GEO_TERRAIN)(wgs84[:, 0], wgs84[:, 1])
    np.testing.assert_allclose(wgs84[:, 2], dem + CLEARANCE_M, atol=0.3)


@pytest.mark.parametrize("which", ["utm", "epsg4326"])
def test_every_waypoint_keeps_the_zone_radius(plans: dict[str, Any], which: str) -> None:
    wgs84 = np.array(plans[which][0]["waypoints_wgs84"])
    lat, lon, radius = ZONE
    _, _, dist = GEOD.inv(
        np.full(len(wgs84), lon), np.full(len(wgs84), lat), wgs84[:, 1], wgs84[:, 0]
    )
    assert np.min(dist) >= radius
    assert np.min(dist) < radius + 3.0  # the path does go round the zone, close to it
    start = [float(v) for v in START.split(",")]
    _, _, off = GEOD.inv(start[1], start[0], wgs84[0, 1], wgs84[0, 0])
    assert off < 1.0  # snapped to the nearest cell centre (1 m cells)


def _signed_area(ring: list[list[float]]) -> float:
    xy = np.array(ring)
    return 0.5 * float(np.sum(xy[:-1, 0] * xy[1:, 1] - xy[1:, 0] * xy[:-1, 1]))


def test_geojson_is_rfc_7946(plans: dict[str, Any]) -> None:
    doc, geojson = plans["utm"]
    assert geojson["type"] == "FeatureCollection"
    lines = [f for f in geojson["features"] if f["geometry"]["type"] == "LineString"]
    polygons = [f for f in geojson["features"] if f["geometry"]["type"] == "Polygon"]
    assert len(lines) == 1 and len(polygons) == 1
    # Positions are [lon, lat, alt]: the plan's waypoints_wgs84 with the first two swapped.
    expected = [[lon, lat, alt] for lat, lon, alt in doc["waypoints_wgs84"]]
    assert lines[0]["geometry"]["coordinates"] == expected
    assert lines[0]["properties"]["cost"] == doc["cost"]
    ring = polygons[0]["geometry"]["coordinates"][0]
    assert ring[0] == ring[-1]  # closed
    assert _signed_area(ring) > 0  # exterior ring counter-clockwise (right-hand rule)
    lat, lon, radius = ZONE
    lons, lats = np.array(ring)[:, 0], np.array(ring)[:, 1]
    _, _, dist = GEOD.inv(np.full(len(ring), lon), np.full(len(ring), lat), lons, lats)
    np.testing.assert_allclose(dist, radius, atol=0.01)


def test_wgs84_needs_a_georeferenced_world(tmp_path: Path) -> None:
    path = tmp_path / "flat.npz"
    np.savez(path, elevation=np.zeros((20, 20)))
    proc = _cli("plan", "--terrain", str(path), "--wgs84", "--start", START, "--goal", GOAL)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "not georeferenced" in proc.stderr
    # --origin georeferences it: the south-west cell centre is at the origin.
    lon, lat, _ = GEOD.fwd(11.6, 46.5, 45.0, 10.0 * 2**0.5)
    proc = _cli(
        "plan",
        "--terrain",
        str(path),
        "--origin",
        "46.5,11.6",
        "--wgs84",
        "--start",
        "46.5,11.6",
        "--goal",
        f"{lat},{lon}",
        "--json",
        "-",
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["waypoints"][-1][:2] == pytest.approx([10.0, 10.0])
    assert doc["waypoints_wgs84"][-1][:2] == pytest.approx([lat, lon], abs=1e-6)


def test_bad_lat_lon_is_one_line(tmp_path: Path) -> None:
    proc = _cli(
        "plan",
        "--terrain",
        str(BUNDLED_GEO_TERRAIN),
        "--wgs84",
        "--start",
        "95,11.6",
        "--goal",
        GOAL,
    )
    assert proc.returncode == 2 and "--start" in proc.stderr and "Traceback" not in proc.stderr
