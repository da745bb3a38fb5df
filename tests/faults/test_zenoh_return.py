"""The Zenoh side goes away and comes back; the flight goes on.

The service's config names a ``connect`` endpoint that nobody listens on at start-up (a router
or peer that is down). Mid-flight a peer appears there and reports a threat, leaves, and a new
peer on the same endpoint reports another one on the path ahead: both arrive over the service's
own retried connection, and the second is avoided.
"""

from __future__ import annotations

import json
import math
import socket
import time
from pathlib import Path

import pytest
import zenoh

from mission_service.adapters.zenoh_bus import zenoh_config
from mission_service.demo import free_port
from tests.flight_harness import Flight, flight

pytestmark = pytest.mark.slow


def _report_until_applied(f: Flight, endpoint: str, threat: dict[str, float | str]) -> None:
    """A peer listening on ``endpoint`` only (it never dials the service) repeats one report
    until the service holds the threat, then leaves."""
    session = zenoh.open(zenoh_config("peer", [endpoint], []))
    key = f"{f.cfg.zenoh.prefix}/threats/{threat['id']}"
    try:
        deadline = time.monotonic() + 20.0
        while not any(t.id == threat["id"] for t in f.service.desk.book.active()):
            assert time.monotonic() < deadline, f"threat {threat['id']} never arrived"
            session.put(key, json.dumps(threat).encode())
            time.sleep(0.25)
    finally:
        session.close()  # type: ignore[no-untyped-call]


def test_threats_flow_once_the_peer_is_back_and_after_it_restarts(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    mission = {"start": [5.0, 5.0], "goal": [30.0, 30.0], "hold_s": 0.5}
    with flight(tmp_path, mission=mission, zenoh={"connect": [endpoint]}) as f:
        f.wait_until("tracking", lambda: f.progress() > 0.15)
        # The first peer appears: its report reaches the service through the service's own
        # connect retries; then it leaves.
        _report_until_applied(f, endpoint, {"id": "far", "x": 5.0, "y": 45.0, "radius_m": 2.0})
        assert f.thread.is_alive()
        # The peer restarts on the same endpoint: a threat on the path ahead.
        plan = f.service.plans[-1]["waypoints"]
        tx, ty = plan[int(len(plan) * 0.7)][:2]
        _report_until_applied(f, endpoint, {"id": "ahead", "x": tx, "y": ty, "radius_m": 5.0})
        code = f.finish()
    assert code == 0
    s = f.summary()
    assert s["reached_goal"] is True
    assert {t["id"] for t in s["threats"]} == {"far", "ahead"}
    assert "ahead" in [r["threat_id"] for r in s["replans"]]
    rows = f.rows()
    version = max(r.plan_version for r in rows)
    flown = [r for r in rows if r.phase in ("track", "hold") and r.plan_version == version]
    assert min(math.hypot(r.x - tx, r.y - ty) for r in flown) >= 5.0
