"""The stub on WGS84: its own geodesy against pyproj, GPS_GLOBAL_ORIGIN / HOME_POSITION /
GLOBAL_POSITION_INT over UDP (streamed and on MAV_CMD_REQUEST_MESSAGE), and its own terrain
reader against the service's loader (two independent readers of the same files)."""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from pyproj import Geod, Transformer
from scipy.interpolate import RegularGridInterpolator

from mission_service.adapters.geodesy import GeoFrame
from mission_service.adapters.terrain_files import BUNDLED_GEO_TERRAIN, load_terrain
from mission_service.types import GeoReference
from sitl_stub.autopilot import Autopilot, AutopilotConfig
from sitl_stub.cli import build_link, build_parser
from sitl_stub.dynamics import QuadState, Simulator
from sitl_stub.geodesy import GlobalOrigin, ecef_from_geodetic, geodetic_from_ecef, ned_axes
from sitl_stub.link import SitlLink
from sitl_stub.params import VehicleParams
from sitl_stub.terrain import DemTerrain, GridTerrain, read_terrain
from tests.integration.test_sitl_mavlink import Gcs

GEOD = Geod(ellps="WGS84")
TO_ECEF = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
POINTS = [(46.5, 11.6, 1480.0), (0.0, -179.9, -30.0), (89.9, 45.0, 8000.0), (-71.2, 3.0, 0.0)]


def _topocentric(lat0: float, lon0: float) -> Transformer:
    return Transformer.from_pipeline(
        "+proj=pipeline +step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={lat0} +lon_0={lon0} +h_0=0"
    )


@pytest.mark.parametrize(("lat", "lon", "h"), POINTS)
def test_ecef_both_ways_agree_with_pyproj(lat: float, lon: float, h: float) -> None:
    expected = TO_ECEF.transform(lon, lat, h)
    assert ecef_from_geodetic(lat, lon, h) == pytest.approx(expected, abs=1e-6)
    back = geodetic_from_ecef(*expected)
    assert back[:2] == pytest.approx((lat, lon), abs=1e-11)
    assert back[2] == pytest.approx(h, abs=1e-6)


@pytest.mark.parametrize(("lat", "lon", "h"), POINTS)
def test_ned_axes_are_pyprojs_topocentric_frame(lat: float, lon: float, h: float) -> None:
    topo = _topocentric(lat, lon)
    origin = np.array(ecef_from_geodetic(lat, lon, 0.0))
    north, east, down = (np.array(v) for v in ned_axes(lat, lon))
    rng = np.random.default_rng(1)
    for offset in rng.normal(scale=3000.0, size=(5, 3)):
        point = origin + offset
        lon_p, lat_p, h_p = TO_ECEF.transform(*point, direction="INVERSE")
        e, n, u = topo.transform(lon_p, lat_p, h_p)
        assert (offset @ north, offset @ east, offset @ down) == pytest.approx((n, e, -u), abs=1e-6)


@pytest.mark.parametrize(("lat", "lon", "h"), POINTS[:2] + POINTS[3:])
def test_global_from_local_is_the_tangent_plane_point_and_an_altitude(
    lat: float, lon: float, h: float
) -> None:
    origin = GlobalOrigin(lat, lon, h)
    topo = _topocentric(lat, lon)
    frame = GeoFrame(GeoReference(lat, lon))  # the service's world frame at the same point
    for n, e, d in [(0.0, 0.0, 0.0), (300.0, -450.0, -20.0), (-1000.0, 20.0, 3.5)]:
        got = origin.global_from_local(n, e, d)
        # pyproj: the ECEF point of the tangent plane's (e, n, 0), dropped to the ellipsoid.
        lon_p, lat_p, _ = topo.transform(e, n, 0.0, direction="INVERSE")
        assert got[:2] == pytest.approx((lat_p, lon_p), abs=1e-10)
        assert got[2] == h - d
        # Within 1 km the stub's globe and the service's world frame agree to a centimetre.
        x, y = frame.to_world(got[0], got[1])
        assert math.hypot(float(x) - e, float(y) - n) < 0.01


@pytest.fixture
def gcs() -> Iterator[Gcs]:
    station = Gcs()
    yield station
    station.close()


def _stub(gcs: Gcs, origin: GlobalOrigin | None, start_ned: tuple[float, float, float]) -> Any:
    params = VehicleParams()
    sim = Simulator(params, state=QuadState(position_ned_m=np.array(start_ned)))
    ap = Autopilot(AutopilotConfig(), params)
    return SitlLink(sim, ap, f"udpout:127.0.0.1:{gcs.port}", speed=4.0, origin=origin).start()


def test_global_messages_match_the_local_position(gcs: Gcs) -> None:
    origin = GlobalOrigin(46.4988549, 11.5999466, 1488.08)
    with _stub(gcs, origin, (12.0, -7.0, 0.0)):
        gpo = gcs.wait("GPS_GLOBAL_ORIGIN")
        assert (gpo.latitude, gpo.longitude, gpo.altitude) == (464988549, 115999466, 1488080)
        home = gcs.wait("HOME_POSITION")
        assert (home.latitude, home.longitude, home.altitude) == (464988549, 115999466, 1488080)
        assert (home.x, home.y, home.z) == (0.0, 0.0, 0.0)
        local = gcs.wait("LOCAL_POSITION_NED")
        glob = gcs.wait("GLOBAL_POSITION_INT")
        # pyproj's answer for the local point: 12 m north, 7 m west of the origin, 0 m up.
        lon_p, lat_p, _ = _topocentric(origin.lat_deg, origin.lon_deg).transform(
            local.y, local.x, 0.0, direction="INVERSE"
        )
        _, _, off = GEOD.inv(lon_p, lat_p, glob.lon * 1e-7, glob.lat * 1e-7)
        assert off < 0.02  # the 1e-7 deg quantum is 1.1 cm
        assert glob.alt == round((origin.alt_amsl_m - local.z) * 1000)
        assert glob.relative_alt == round(-local.z * 1000)
        assert (glob.vx, glob.vy, glob.vz) == (0, 0, 0)


def test_request_message_acks_then_sends_and_intervals_apply(gcs: Gcs) -> None:
    with _stub(gcs, GlobalOrigin(10.0, 20.0, 5.0), (0.0, 0.0, 0.0)):
        gcs.wait("HEARTBEAT")
        gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 242, -1)  # HOME_POSITION off
        assert gcs.ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL).result == mavlink.MAV_RESULT_ACCEPTED
        gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 242)
        seen = []
        for msg in gcs.messages(3.0):
            if msg.get_type() in ("COMMAND_ACK", "HOME_POSITION"):
                seen.append(msg.get_type())
            if "HOME_POSITION" in seen:
                break
        assert seen[:2] == ["COMMAND_ACK", "HOME_POSITION"]
        gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 12345)
        assert gcs.ack(mavlink.MAV_CMD_REQUEST_MESSAGE).result == mavlink.MAV_RESULT_DENIED


def test_without_an_origin_there_is_no_global_position(gcs: Gcs) -> None:
    with _stub(gcs, None, (0.0, 0.0, 0.0)):
        kinds = {m.get_type() for m in gcs.messages(1.5)}
        assert "LOCAL_POSITION_NED" in kinds
        assert not kinds & {"GLOBAL_POSITION_INT", "HOME_POSITION", "GPS_GLOBAL_ORIGIN"}
        gcs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 33)
        assert gcs.ack(mavlink.MAV_CMD_REQUEST_MESSAGE).result == mavlink.MAV_RESULT_DENIED


# ----------------------------------------------------------------------------- terrain


def test_stub_grid_reader_matches_the_written_arrays(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    heights = rng.normal(size=(7, 9)) * 3.0
    oracle = RegularGridInterpolator((np.arange(7) * 0.5, np.arange(9) * 2.0), heights)
    np.savez(tmp_path / "t.npz", elevation=heights, dx=2.0, dy=0.5)
    np.save(tmp_path / "t.npy", heights)
    rows = "\n".join(" ".join(repr(float(v)) for v in row) for row in heights[::-1])
    (tmp_path / "t.asc").write_text(
        f"ncols 9\nnrows 7\nxllcorner 0\nyllcorner 0\ndx 2\ndy 0.5\n{rows}\n"
    )
    pts = rng.uniform([0, 0], [16, 3], size=(50, 2))
    for name in ("t.npz", "t.asc"):
        terrain = read_terrain(tmp_path / name)
        assert isinstance(terrain, GridTerrain)
        got = [terrain.height_at(x, y) for x, y in pts]
        np.testing.assert_allclose(got, oracle(pts[:, ::-1]), atol=1e-9)
    npy = read_terrain(tmp_path / "t.npy")
    assert isinstance(npy, GridTerrain) and npy.height_at(3.0, 2.0) == heights[2, 3]


def test_stub_dem_agrees_with_the_service_world(tmp_path: Path) -> None:
    """Two independent readers: the stub samples the UTM DEM at WGS84 points, the service
    resamples it into its world frame; at every world cell they agree to a millimetre."""
    dem = read_terrain(BUNDLED_GEO_TERRAIN)
    assert isinstance(dem, DemTerrain)
    world = load_terrain(BUNDLED_GEO_TERRAIN)
    assert world.geo is not None
    frame = GeoFrame(world.geo)
    rng = np.random.default_rng(2)
    iy, ix = np.nonzero(world.valid)
    pick = rng.choice(iy.size, size=200, replace=False)
    x, y = world.cell_centre_m(ix[pick], iy[pick])
    lat, lon = frame.to_wgs84(x, y)
    stub = np.array([dem.height_at_wgs84(a, o) for a, o in zip(lat, lon, strict=True)])
    np.testing.assert_allclose(stub, world.heights_m[iy[pick], ix[pick]], atol=1e-3)


def test_stub_cli_on_a_georeferenced_dem_rests_on_it() -> None:
    world = load_terrain(BUNDLED_GEO_TERRAIN)
    assert world.geo is not None
    frame = GeoFrame(world.geo)
    lat, lon = (float(v) for v in frame.to_wgs84(20.0, 30.0))
    alt = float(world.height_at(20.0, 30.0))
    args = ["--mavlink", "udpout:127.0.0.1:9", "--terrain", str(BUNDLED_GEO_TERRAIN)]
    link = build_link(
        build_parser().parse_args([*args, "--origin", f"{lat},{lon},{alt}", "--start", "5,-3"])
    )
    try:
        n, e, d = link.sim.state.position_ned_m
        above = float(world.height_at(25.0, 27.0)) - alt  # ENU start (5, -3) from (20, 30)
        assert (n, e) == (-3.0, 5.0) and d == pytest.approx(-above, abs=2e-3)
    finally:
        link.stop()


TERRAIN = ("--terrain", str(BUNDLED_GEO_TERRAIN))


@pytest.mark.parametrize(
    "extra",
    [
        [],  # a georeferenced DEM needs --origin
        ["--origin", "46.5,11.6,1480", "--home", "1,1"],  # ... and not --home
        ["--origin", "95,11.6,1480"],
        ["--origin", "46.5,11.6"],
    ],
)
def test_stub_cli_refuses_bad_georeferencing_in_one_line(extra: list[str]) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "sitl_stub", "--mavlink", "udpout:127.0.0.1:9", *TERRAIN, *extra],
        capture_output=True,
        text=True,
        timeout=30,
        check=False,
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sitl-stub: ") and "Traceback" not in proc.stderr
