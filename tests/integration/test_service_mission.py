"""The daemon against the SITL stub over loopback UDP and Zenoh: whole missions, in real time.

The oracle is the flight log itself, re-read from CSV and checked here against the terrain and
the threat geometry, not the summary's own numbers.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import pytest
import zenoh

from mission_service.adapters.zenoh_bus import zenoh_config
from mission_service.config import Config
from mission_service.core.metrics import LogRow
from mission_service.core.mission import Phase
from mission_service.core.terrain import Terrain
from tests.flight_harness import flight

pytestmark = pytest.mark.slow


def _tracked(rows: list[LogRow]) -> list[LogRow]:
    return [r for r in rows if r.phase in ("track", "hold")]


def _check_flight_envelope(rows: list[LogRow], terrain: Terrain, clearance_m: float) -> None:
    tracked = _tracked(rows)
    assert len(tracked) > 500
    err = max(math.dist((r.x, r.y, r.z), (r.ref_x, r.ref_y, r.ref_z)) for r in tracked)
    assert err <= 0.5, f"max |position - reference| {err:.3f} m"
    lowest = min(r.z - float(terrain.height_at(r.x, r.y)) for r in tracked)
    assert lowest >= clearance_m - 0.1, f"came down to {lowest:.3f} m above the terrain"
    assert max(max(abs(r.jx), abs(r.jy), abs(r.jz)) for r in rows) <= 70.0 + 1e-6
    assert max(max(abs(r.ax), abs(r.ay)) for r in rows) <= 20.0 + 1e-6
    assert all(0.0 <= r.thrust <= 1.0 for r in rows)


def test_full_mission_reaches_goal_within_limits(tmp_path: Path) -> None:
    with flight(tmp_path) as f:
        code = f.finish()
    assert code == 0
    rows = f.rows()
    _check_flight_envelope(rows, f.terrain, f.cfg.mission.clearance_m)
    phases = [r.phase for r in rows]
    assert phases[0] == "takeoff" and phases[-1] == "land"
    gx, gy = f.cfg.mission.goal
    last_hold = [r for r in rows if r.phase == "hold"][-1]
    assert math.hypot(last_hold.x - gx, last_hold.y - gy) < 0.5
    assert f.summary()["reached_goal"] is True
    # It landed: the last rows are on the terrain.
    assert rows[-1].z - float(f.terrain.height_at(rows[-1].x, rows[-1].y)) < 0.2


def _publish_raw(cfg: Config, items: list[tuple[str, bytes]]) -> None:
    session = zenoh.open(zenoh_config("peer", (), cfg.zenoh.listen))
    try:
        time.sleep(0.5)  # let the peers' routes settle; the subscriber is declared already
        for key_id, payload in items:
            session.put(f"{cfg.zenoh.prefix}/threats/{key_id}", payload)
    finally:
        session.close()  # type: ignore[no-untyped-call]


def test_threat_from_another_process_is_avoided_and_bad_reports_only_count(tmp_path: Path) -> None:
    radius = 6.0
    with flight(tmp_path) as f:
        f.wait_until("the track phase", lambda: f.progress() > 0.25)
        bad = [
            ("b1", b"{not json"),
            ("b2", json.dumps({"id": "b2", "x": "ten", "y": 3.0}).encode()),
            ("b3", b'{"id": "b3", "x": NaN, "y": 3.0}'),
            ("b4", json.dumps({"id": "b4", "x": 20.0, "y": 20.0, "radius_m": -1.0}).encode()),
            ("b5", json.dumps({"id": "b5", "x": 900.0, "y": 900.0, "radius_m": 5.0}).encode()),
        ]
        _publish_raw(f.cfg, bad)
        f.wait_until("five rejections", lambda: f.service.book.counters().received >= 5, 10.0)
        assert f.service.book.active() == ()
        assert f.service.counters.replans_requested == 0
        # A threat on the path still ahead, from a separate process.
        plan = f.service.plans[0]["waypoints"]
        tx, ty = plan[int(len(plan) * 0.65)][:2]
        f.threat_cli("add", "t1", str(tx), str(ty), "--radius-m", str(radius))
        code = f.finish()
    assert code == 0
    s = f.summary()
    counters = s["status"]["threats"]
    assert counters["accepted"] == 1
    assert sum(counters["rejected"].values()) == 5
    assert [r["threat_id"] for r in s["replans"]] == ["t1"]
    latency_ms = s["replans"][0]["latency_ms"]
    assert 0.0 < latency_ms < 2000.0
    rows = f.rows()
    _check_flight_envelope(rows, f.terrain, f.cfg.mission.clearance_m)
    new_version = max(r.plan_version for r in rows)
    assert new_version > 0
    flown_new = [r for r in _tracked(rows) if r.plan_version == new_version]
    closest = min(math.hypot(r.x - tx, r.y - ty) for r in flown_new)
    assert closest >= radius, f"came within {closest:.2f} m of the threat centre"
    assert s["reached_goal"] is True


def test_threat_blocking_every_path_holds_then_resumes(tmp_path: Path) -> None:
    with flight(tmp_path) as f:
        f.wait_until("the track phase", lambda: f.progress() > 0.2)
        gx, gy = f.cfg.mission.goal
        f.threat_cli("add", "wall", str(gx), str(gy), "--radius-m", "8")
        loop = f.service.loop
        assert loop is not None
        f.wait_until("holding", lambda: loop.mission.blocked, 10.0)
        time.sleep(3.0)  # hold for a while: the vehicle must come to rest
        held_at = loop.last_position_m
        assert held_at is not None and loop.mission.phase is Phase.TRACK
        f.threat_cli("remove", "wall")
        f.wait_until("resuming", lambda: not loop.mission.blocked, 10.0)
        code = f.finish()
    assert code == 0
    s = f.summary()
    assert any(e["type"] == "no_path" for e in s["events"])
    assert s["reached_goal"] is True
    rows = f.rows()
    _check_flight_envelope(rows, f.terrain, f.cfg.mission.clearance_m)
    # While blocked the log says hold and the vehicle is nearly still by the end of it.
    blocked_rows = [r for r in rows if r.phase == "hold" and math.hypot(r.x - gx, r.y - gy) > 5]
    assert blocked_rows, "no hold rows away from the goal"
    assert math.hypot(blocked_rows[-1].vx, blocked_rows[-1].vy) < 0.2
