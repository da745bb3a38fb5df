"""Link loss mid-flight, through the seeded relay: a short gap is bridged, a long one stops the
setpoint stream (the autopilot's failsafe takes over) and, when the link returns, either resumes
the mission from where the vehicle is or stays passive and exits 3.

Oracles: the relay's own counters and clock, the flight log re-read from CSV, the stub's log of
its true state and mode (``--log``), and the terrain.
"""

from __future__ import annotations

import csv
import itertools
import math
import time
from pathlib import Path

import pytest

from tests.flight_harness import flight

pytestmark = pytest.mark.slow
SHORT = {"start": [5.0, 5.0], "goal": [26.0, 26.0], "hold_s": 0.5}


def _stub_modes(path: Path) -> list[tuple[float, str]]:
    with path.open() as fh:
        return [(float(r["t"]), r["mode"]) for r in csv.DictReader(fh)]


def test_short_gap_is_bridged_and_long_gap_resumes_from_here(tmp_path: Path) -> None:
    stub_log = tmp_path / "stub.csv"
    with flight(
        tmp_path,
        mission=SHORT,
        mavlink={"resume_after_link_loss": True},
        relay_seed=1,
        stub_args=("--log", str(stub_log)),
    ) as f:
        assert f.relay is not None
        f.wait_until("the track phase", lambda: f.progress() > 0.25)

        def bridged() -> int:
            last = f.service.last
            return 0 if last is None else last.counters.bridged

        bridged_before = bridged()
        t_gap = f.service.now()
        f.relay.pause()
        time.sleep(0.2)  # < state_timeout_s = 0.3
        f.relay.resume()
        time.sleep(0.5)
        assert bridged() > bridged_before
        assert f.events("link_lost") == []
        # The long gap: 2 s, both directions.
        f.wait_until("more track", lambda: f.progress() > 0.45)
        t_cut = f.service.now()
        f.relay.pause()
        f.wait_until("link_lost", lambda: bool(f.events("link_lost")), 5.0)
        lost = f.events("link_lost")[0]
        time.sleep(max(0.0, 2.0 - (f.service.now() - t_cut)))
        f.relay.resume()
        f.wait_until("resumed", lambda: bool(f.events("resumed")), 15.0)
        code = f.finish()
    assert code == 0
    rows = f.rows()
    # Short gap: rows keep coming at the loop rate through it (flown on the prediction).
    # (The bridging itself is asserted above: ``bridged`` grew and no link_lost. This VM pauses
    # whole processes for up to ~170 ms - a bare C nanosleep loop shows it - so a row gap is only
    # a stop of the stream when it is longer than that; and most of the 40 ticks are there.)
    around = [r.t for r in rows if t_gap - 0.2 <= r.t <= t_gap + 0.6]
    assert max(b - a for a, b in itertools.pairwise(around)) < 0.25
    assert len(around) >= 0.6 * 0.8 * f.cfg.mpc.rate_hz
    # Long gap: streaming stopped within link_loss_s (+ one supervisor period) of the cut ...
    assert lost["t"] - t_cut <= 0.5 + 0.15
    after_cut = [r.t for r in rows if r.t > t_cut]
    silent = [b - a for a, b in itertools.pairwise(after_cut)]
    assert max(silent) >= 2.0 - 0.5 - 0.3, "the service kept streaming through the outage"
    last_before = max(r.t for r in rows if r.t <= t_cut + 0.6)
    assert last_before <= t_cut + 0.5 + 0.05
    restored = f.events("link_restored")[0]
    assert restored["armed"] is True and 1.5 < restored["down_s"] < 3.5
    # ... the stub's own failsafe took over (offboard lost for COM_OF_LOSS_T = 1 s) ...
    modes = {m for _, m in _stub_modes(stub_log)}
    assert "AUTO.LAND" in modes
    # ... and the mission resumed from there, replanned (reason link_restored), to the goal.
    assert any(p["reason"] == "link_restored" for p in f.service.plans)
    s = f.summary()
    assert s["reached_goal"] is True
    tracked = [r for r in rows if r.phase == "track" and r.t > restored["t"] + 1.0]
    assert tracked, "no tracking after the resume"
    err = max(math.dist((r.x, r.y, r.z), (r.ref_x, r.ref_y, r.ref_z)) for r in tracked)
    assert err <= 0.5, f"max |position - reference| after the resume {err:.3f} m"
    lowest = min(r.z - float(f.terrain.height_at(r.x, r.y)) for r in tracked)
    assert lowest >= f.cfg.mission.clearance_m - 0.1


def test_long_gap_without_resume_stays_passive_and_exits_3(tmp_path: Path) -> None:
    stub_log = tmp_path / "stub.csv"
    with flight(tmp_path, mission=SHORT, relay_seed=2, stub_args=("--log", str(stub_log))) as f:
        assert f.relay is not None
        f.wait_until("the track phase", lambda: f.progress() > 0.3)
        t_cut = f.service.now()
        f.relay.pause()
        time.sleep(2.0)
        f.relay.resume()
        code = f.finish(30.0)
    assert code == 3
    events = [e["type"] for e in f.summary()["events"]]
    assert events.index("link_lost") < events.index("link_restored")
    restored = f.events("link_restored")[0]
    assert restored["resume"] is False
    # Passive: not one setpoint (log row) after the loss was seen.
    rows = f.rows()
    assert max(r.t for r in rows) <= t_cut + 0.5 + 0.05
    # The autopilot kept the vehicle: its failsafe landed it (the stub's true mode log).
    modes = _stub_modes(stub_log)
    assert modes[-1][1] == "AUTO.LAND"
