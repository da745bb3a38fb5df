"""A georeferenced mission over real UDP and Zenoh: the bundled UTM DEM, the stub placed on WGS84
with ``--origin`` (its own geodesy), the goal and a threat given only as lat/lon. Oracles: the
stub's own global position (GLOBAL_POSITION_INT, computed by the stub) and pyproj's geodesics."""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest
from pyproj import Geod

from mission_service.adapters.geodesy import GeoFrame
from mission_service.adapters.terrain_files import load_terrain
from tests.flight_harness import flight

pytestmark = pytest.mark.slow
DEM = Path(__file__).resolve().parents[2] / "mission_service" / "data" / "dem_utm32n.tif"
GEOD = Geod(ellps="WGS84")


def test_a_lat_lon_mission_lands_at_its_goal_and_keeps_a_lat_lon_threats_radius(
    tmp_path: Path,
) -> None:
    geo_ref = load_terrain(DEM).geo
    assert geo_ref is not None
    frame = GeoFrame(geo_ref)
    (slat, slon), (glat, glon) = (
        tuple(float(v) for v in frame.to_wgs84(x, y)) for x, y in ((12.0, 12.0), (40.0, 38.0))
    )
    mission = {
        "terrain": str(DEM),
        "start": {"lat": slat, "lon": slon},
        "goal": {"lat": glat, "lon": glon},
    }
    fixes: list[tuple[float, float, float]] = []
    with flight(tmp_path, mission=mission) as f:
        f.wait_until("tracking", lambda: f.progress() > 0.2, 90.0)
        plan = f.service.plans[-1]
        assert "waypoints_wgs84" in plan
        tlat, tlon, _ = plan["waypoints_wgs84"][len(plan["waypoints_wgs84"]) * 2 // 3]
        f.threat_cli("add", "t1", repr(tlat), repr(tlon), "--radius-m", "3", "--wgs84")
        f.wait_until("the replan", lambda: bool(f.events("replanned")), 10.0)
        t_switch = time.monotonic()
        while f.thread.is_alive():
            link = f.service.link
            fix = link.snapshot().global_position if link is not None else None
            if fix is not None and time.monotonic() > t_switch + 0.5:
                fixes.append(fix)
            time.sleep(0.05)
        code = f.finish()
    assert code == 0
    assert len(fixes) > 100
    closest = min(GEOD.inv(tlon, tlat, lon, lat)[2] for lat, lon, _ in fixes)
    assert closest >= 3.0, f"came within {closest:.2f} m of the threat (geodesic)"
    lat, lon, _ = fixes[-1]
    landed_off = GEOD.inv(glon, glat, lon, lat)[2]
    assert landed_off < 1.5, f"landed {landed_off:.2f} m from the goal (geodesic)"
    s = f.summary()
    assert s["reached_goal"] is True
    assert any(e["type"] == "autopilot_origin" for e in s["events"])
    assert math.isfinite(s["max_error_m"]) and s["max_error_m"] <= 0.5
