"""Two services, each with its own SITL stub, on one loopback Zenoh network, in real time: the
trajectories cross the wire (advanced publisher and subscriber), the lower priority gives way.

The mission logic is tested in lock-step (``tests/lockstep/test_fleet.py``); this flight checks
the wiring. Oracle: the two flight logs re-read from CSV, paired by their ``unix_time`` column.
"""

from __future__ import annotations

import math
import threading
from pathlib import Path

import numpy as np
import pytest

from mission_service.adapters.flight_log import read_flight_log
from mission_service.adapters.zenoh_bus import send_command
from tests.flight_harness import Flight, flight

pytestmark = pytest.mark.slow
ALPHA = {"start": [10.0, 10.0], "goal": None, "hold_s": 1.0}
BRAVO = {"start": [30.0, 10.0], "goal": None, "hold_s": 1.0}


def _fly(f: Flight, goal: list[float], replies: dict[str, dict[str, object]]) -> None:
    replies[f.cfg.vehicle.id] = send_command(
        f.cfg.zenoh, f.cfg.vehicle.id, {"command": "fly", "goal": goal, "mission_id": "cross"}
    )


def test_two_services_keep_their_separation_and_the_lower_priority_gives_way(
    tmp_path: Path,
) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    with flight(
        tmp_path / "a", mission=ALPHA, vehicle={"id": "alpha"}, fleet={"priority": 1}, stay=True
    ) as fa:
        connect = {"connect": list(fa.cfg.zenoh.listen)}
        with flight(
            tmp_path / "b",
            mission=BRAVO,
            vehicle={"id": "bravo"},
            fleet={"priority": 0},
            zenoh=connect,
            stay=True,
        ) as fb:
            for f in (fa, fb):
                f.wait_until("telemetry", lambda f=f: f.service.last is not None
                             and f.service.last.status.position_m is not None, 30.0)  # fmt: skip
            fb.wait_until("alpha's trajectory", lambda: bool(fb.service.fleet.peers()), 10.0)
            replies: dict[str, dict[str, object]] = {}
            senders = [
                threading.Thread(target=_fly, args=(fa, [30.0, 30.0], replies)),
                threading.Thread(target=_fly, args=(fb, [10.0, 30.0], replies)),
            ]
            for s in senders:
                s.start()
            for s in senders:
                s.join(10.0)
            assert all(r.get("accepted") for r in replies.values()), replies
            for f in (fa, fb):
                f.wait_until("completion", lambda f=f: bool(f.events("mission_completed")), 60.0)
    logs = [read_flight_log(d / "cross" / "flight.csv") for d in (tmp_path / "a", tmp_path / "b")]
    t_b = np.array([r.unix_time for r in logs[1]])
    xy_b = np.array([[r.x, r.y] for r in logs[1]])
    closest = math.inf
    for r in logs[0]:
        if t_b[0] <= r.unix_time <= t_b[-1]:
            bx = float(np.interp(r.unix_time, t_b, xy_b[:, 0]))
            by = float(np.interp(r.unix_time, t_b, xy_b[:, 1]))
            closest = min(closest, math.hypot(r.x - bx, r.y - by))
    assert closest >= 5.0, closest
    assert [e for e in fb.events("deconflict") if e.get("track") == "alpha"]
    assert not fa.events("deconflict")
