"""The daemon against the SITL stub over loopback UDP and Zenoh, in real time: the wiring.

The mission logic is tested in lock-step (``tests/lockstep``); these flights check that the
real sockets, processes and sessions carry it: reports from another process, bad reports only
counted, threats in every phase of a real flight, a tracker re-reporting a far threat. The oracle
is the flight log re-read from CSV, checked here against the terrain and the threat geometry.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path

import pytest
import zenoh

from mission_service.adapters.zenoh_bus import zenoh_config
from mission_service.config import Config
from mission_service.core.metrics import LogRow
from mission_service.core.terrain import Terrain
from tests.flight_harness import Flight, flight

pytestmark = pytest.mark.slow
SHORT = {"start": [5.0, 5.0], "goal": [24.0, 24.0], "hold_s": 1.0}


def _tracked(rows: list[LogRow]) -> list[LogRow]:
    return [r for r in rows if r.phase in ("track", "hold")]


def _check_flight_envelope(rows: list[LogRow], terrain: Terrain, f: Flight) -> None:
    tracked = _tracked(rows)
    assert len(tracked) > 500
    err = max(math.dist((r.x, r.y, r.z), (r.ref_x, r.ref_y, r.ref_z)) for r in tracked)
    assert err <= 0.5, f"max |position - reference| {err:.3f} m"
    lowest = min(r.z - float(terrain.height_at(r.x, r.y)) for r in tracked)
    assert lowest >= f.cfg.mission.clearance_m - 0.1, f"came down to {lowest:.3f} m"
    mpc = f.service.setup.mpc
    assert max(max(abs(r.jx), abs(r.jy), abs(r.jz)) for r in rows) <= mpc.jerk_max_m_s3 + 1e-6
    assert max(max(abs(r.ax), abs(r.ay)) for r in rows) <= mpc.acc_xy_max_m_s2 + 1e-6
    # the z box of eq. 3.6, [acc_z_min, acc_z_max] from the thrust bounds (eq. 3.2)
    assert all(mpc.acc_z_min_m_s2 - 1e-6 <= r.az <= mpc.acc_z_max_m_s2 + 1e-6 for r in rows), (
        min(r.az for r in rows),
        max(r.az for r in rows),
    )
    assert all(0.0 <= r.thrust <= 1.0 for r in rows)


def _landed_at_goal(f: Flight) -> None:
    rows = f.rows()
    assert rows[0].phase == "takeoff" and rows[-1].phase == "land"
    gx, gy = f.cfg.mission.goal or (math.nan, math.nan)
    last = rows[-1]
    assert math.hypot(last.x - gx, last.y - gy) < 0.5
    assert last.z - float(f.terrain.height_at(last.x, last.y)) < 0.2
    assert f.events("disarmed") and f.events("mission_completed")
    assert f.summary()["reached_goal"] is True


def _session(cfg: Config) -> zenoh.Session:
    """A peer of the service's session, returned once the service's liveliness token is seen
    (the routes are up, so a put reaches its subscriber)."""
    session = zenoh.open(zenoh_config("peer", (), cfg.zenoh.listen))
    token = f"{cfg.zenoh.prefix}/vehicles/{cfg.vehicle.id}/alive"
    deadline = time.monotonic() + 10.0
    while not list(session.liveliness().get(token, timeout=0.5)):
        assert time.monotonic() < deadline, "the service's session is not reachable"
    return session


def test_bad_reports_only_count_and_a_far_tracker_at_2_hz_does_not_slow_the_flight(
    tmp_path: Path,
) -> None:
    with flight(tmp_path, mission=SHORT) as f:
        f.wait_until("the track phase", lambda: f.progress() > 0.1)
        session = _session(f.cfg)
        key = f"{f.cfg.zenoh.prefix}/threats"

        def flying() -> bool:
            last = f.service.last
            return f.thread.is_alive() and (
                last is None or last.status.state in ("takeoff", "track")
            )

        try:
            bad = [
                ("b1", b"{not json"),
                ("b2", json.dumps({"id": "b2", "x": "ten", "y": 3.0}).encode()),
                ("b3", b'{"id": "b3", "x": NaN, "y": 3.0}'),
                ("b4", json.dumps({"id": "b4", "x": 20.0, "y": 20.0, "radius_m": -1.0}).encode()),
                ("b5", json.dumps({"id": "b5", "x": 900.0, "y": 900.0, "radius_m": 5.0}).encode()),
            ]
            for key_id, payload in bad:
                session.put(f"{key}/{key_id}", payload)
            k = 0
            while flying():
                k += 1
                report = {"id": "radar", "x": 45.0 + 0.2 * math.sin(k), "y": 5.0, "radius_m": 3.0}
                session.put(f"{key}/radar", json.dumps(report).encode())
                time.sleep(0.5)  # the tracker's own rate, 2 Hz
                assert k < 400
        finally:
            session.close()  # type: ignore[no-untyped-call]
        code = f.finish()
    assert code == 0
    s = f.summary()
    counters = s["status"]["threats"]
    assert sum(counters["rejected"].values()) == 5
    assert counters["accepted"] >= 10
    assert s["replans"] == [] and len(f.service.plans) == 1
    rows = f.rows()
    _check_flight_envelope(rows, f.terrain, f)
    track = [r.t for r in rows if r.phase == "track"]
    planned = f.service.plans[0]["duration_s"]
    assert abs((track[-1] - track[0]) / planned - 1.0) <= 0.15
    _landed_at_goal(f)


def test_threats_added_removed_and_expiring_in_every_phase_over_zenoh(tmp_path: Path) -> None:
    """Take-off: a zone on the route; track: one ahead from another process (the CLI), avoided;
    the hover at the goal: one nearby that expires; the landing: a removal. It ends landed and
    disarmed at the goal, exit 0."""
    with flight(tmp_path, mission=SHORT) as f:
        f.wait_until(
            "the take-off",
            lambda: f.service.last is not None and (f.service.last.status.log_phase == "takeoff"),
        )
        plan = f.service.plans[0]["waypoints"]
        mx, my = plan[len(plan) // 3][:2]
        f.threat_cli("add", "early", str(mx), str(my + 1.0), "--radius-m", "2")
        f.wait_until("tracking", lambda: f.progress() > 0.35)
        plan = f.service.plans[-1]["waypoints"]
        tx, ty = plan[int(len(plan) * 0.7)][:2]
        f.threat_cli("add", "ahead", str(tx), str(ty), "--radius-m", "3")
        f.wait_until(
            "hovering at the goal",
            lambda: f.service.last is not None and (f.service.last.status.state == "hold"),
            120.0,
        )
        gx, gy = f.cfg.mission.goal or (0.0, 0.0)
        f.threat_cli("add", "brief", str(gx - 8.0), str(gy), "--radius-m", "2", "--ttl-s", "1")
        f.wait_until(
            "landing",
            lambda: f.service.last is not None and (f.service.last.status.state == "land"),
            30.0,
        )
        f.threat_cli("remove", "ahead")
        code = f.finish()
    assert code == 0
    kinds = [e["type"] for e in f.service.events]
    assert "threat_expired" in kinds and "threat_removed" in kinds
    assert "evaded" not in kinds
    replanned = [e["threat_id"] for e in f.events("replanned")]
    assert "ahead" in replanned
    rows = f.rows()
    _check_flight_envelope(rows, f.terrain, f)
    version = next(e["version"] for e in f.events("replanned") if e["threat_id"] == "ahead")
    flown = [r for r in _tracked(rows) if r.plan_version >= version]
    assert min(math.hypot(r.x - tx, r.y - ty) for r in flown) >= 3.0
    _landed_at_goal(f)


def test_status_and_state_are_published(tmp_path: Path) -> None:
    """``.../state`` at 5 Hz or more with the contract's fields, ``.../status`` answered."""
    states: list[dict[str, object]] = []
    lock = threading.Lock()
    with flight(tmp_path, mission={"start": [5.0, 5.0], "goal": [12.0, 12.0]}) as f:
        session = _session(f.cfg)
        vehicle = f"{f.cfg.zenoh.prefix}/vehicles/{f.cfg.vehicle.id}"

        def on_state(sample: zenoh.Sample) -> None:
            with lock:
                states.append(json.loads(sample.payload.to_bytes()))

        sub = session.declare_subscriber(f"{vehicle}/state", on_state)
        try:
            f.wait_until("tracking", lambda: f.progress() > 0.2)
            t0 = time.monotonic()
            with lock:
                n0 = len(states)
            time.sleep(2.0)
            with lock:
                rate = (len(states) - n0) / (time.monotonic() - t0)
            replies = list(session.get(f"{vehicle}/status", timeout=2.0))
            assert replies and replies[0].ok is not None
            status = json.loads(replies[0].ok.payload.to_bytes())
        finally:
            sub.undeclare()  # type: ignore[no-untyped-call]
            session.close()  # type: ignore[no-untyped-call]
        assert f.finish() == 0
    assert rate >= 5.0
    last = states[-1]
    for key in ("t", "phase", "position_m", "velocity_m_s", "armed", "plan_version"):
        assert key in last
    assert status["mission"]["id"] == "startup" and status["mission"]["state"] == "track"
    assert status["mission"]["remaining_m"] > 0.0
    # the step's CPU time (one thread) is never more than its wall time, and it is measured
    loop = status["loop"]
    assert 0.0 < loop["step_cpu_us"]["median"] <= loop["step_us"]["median"]
