"""A lossy link during a whole real-time flight: the service against the SITL stub through a
seeded loopback relay. (The mission-logic faults - a reboot, a pilot takeover, a failing MPC, a
slow planner - are flown in lock-step in ``tests/lockstep``.)
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from sitl_stub.relay import Impairment
from tests.flight_harness import flight

pytestmark = pytest.mark.slow
SHORT = {"start": [5.0, 5.0], "goal": [20.0, 20.0], "hold_s": 0.5}


def _max_error_m(f: Any) -> float:
    tracked = [r for r in f.rows() if r.phase in ("track", "hold")]
    assert len(tracked) > 300
    return max(math.dist((r.x, r.y, r.z), (r.ref_x, r.ref_y, r.ref_z)) for r in tracked)


def test_lossy_link_mission_completes_within_one_metre(tmp_path: Path) -> None:
    lossy = Impairment(drop=0.2, duplicate=0.05, reorder=0.05, latency_s=0.02, jitter_s=0.005)
    with flight(tmp_path, mission=SHORT, relay_seed=7) as f:
        assert f.relay is not None
        f.relay.impair(up=lossy, down=lossy)
        code = f.finish()
    assert code == 0
    c = f.relay.counters
    for d in (c.up, c.down):  # the faults really happened, both ways
        assert 0.15 < d.dropped / d.received < 0.25
        assert d.duplicated > 0 and d.reordered > 0
    assert _max_error_m(f) <= 1.0
    s = f.summary()
    assert s["reached_goal"] is True
    # Reordered telemetry is dropped as stale, never taken for a reboot; > 256 messages went by,
    # so the MAVLink sequence number wrapped many times.
    assert f.service.link is not None
    assert f.service.link.snapshot().reboots == 0
    assert f.service.link.counters.stale_telemetry > 0
    assert f.service.link.counters.received > 10 * 256
