"""Faults during a whole flight: a lossy link, an autopilot reboot, a pilot takeover, a failing
and an overrunning MPC step. Each drives the real service against the SITL stub over loopback.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mission_service.core.controller import ControlCommand, FlightController
from mission_service.mission_setup import MissionSetup
from mission_service.planner_worker import PlannerWorker, PlanResult
from sitl_stub.relay import Impairment
from tests.faults.conftest import PX4_POSCTL, GroundStation
from tests.flight_harness import flight

pytestmark = pytest.mark.slow
SHORT = {"start": [5.0, 5.0], "goal": [30.0, 30.0]}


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


def test_autopilot_reboot_mid_flight_ends_mission(tmp_path: Path) -> None:
    with flight(tmp_path, mission=SHORT, relay_seed=3) as f:
        f.wait_until("the track phase", lambda: f.progress() > 0.3)
        t_restart = f.service.now()
        f.restart_stub()  # boots again at t = 0 (time_boot_ms goes back by ~20 s)
        code = f.finish(60.0)
    assert code == 3
    reboot = f.events("autopilot_reboot")
    assert len(reboot) == 1 and reboot[0]["t"] > t_restart
    # It stopped commanding: no setpoint (log row) after the reboot was seen.
    assert max(r.t for r in f.rows()) <= reboot[0]["t"]


def test_pilot_takeover_is_detected_and_ends_mission(tmp_path: Path, gcs: GroundStation) -> None:
    with flight(tmp_path, mission=SHORT, relay_seed=4) as f:
        assert f.relay is not None
        f.wait_until("the track phase", lambda: f.progress() > 0.3)
        addr = f.relay.stub_addr
        assert addr is not None
        t_takeover = f.service.now()
        gcs.set_px4_mode(addr, PX4_POSCTL)
        code = f.finish(30.0)
    assert code == 3
    changed = f.events("mode_changed")
    assert len(changed) == 1
    assert (changed[0]["custom_mode"] >> 16) & 0xFF == PX4_POSCTL
    # Detected within one heartbeat (1 Hz) plus a supervisor period, then no more setpoints.
    assert changed[0]["t"] - t_takeover < 1.5
    assert max(r.t for r in f.rows()) <= changed[0]["t"]


class FlakyController(FlightController):
    """The real controller, except that steps ``raise_at`` raise and step ``slow_at`` sleeps
    ``slow_s`` (an overrun of the control deadline)."""

    def __init__(self, inner: FlightController, raise_at: range, slow_at: int, slow_s: float):
        self.__dict__.update(inner.__dict__)
        self.calls = 0
        self.raise_at = raise_at
        self.slow_at = slow_at
        self.slow_s = slow_s

    def step(
        self,
        t_s: float,
        position_m: np.ndarray,
        velocity_m_s: np.ndarray,
        trajectory: Any,
        attitude_q: np.ndarray | None = None,
    ) -> ControlCommand:
        self.calls += 1
        if self.calls in self.raise_at:
            raise RuntimeError("injected MPC failure")
        if self.calls == self.slow_at:
            time.sleep(self.slow_s)
        return super().step(t_s, position_m, velocity_m_s, trajectory, attitude_q)


def test_failing_and_overrunning_mpc_falls_back_and_mission_completes(tmp_path: Path) -> None:
    made: list[FlakyController] = []

    def factory(setup: MissionSetup) -> FlightController:
        made.append(FlakyController(setup.controller(), range(900, 905), 1200, 0.1))
        return made[0]

    with flight(tmp_path, mission=SHORT, controller_factory=factory) as f:
        code = f.finish()
    assert code == 0
    loop = f.summary()["loop"]
    assert loop["errors"] == 5
    assert loop["fallbacks"] >= 5
    assert loop["overruns"] >= 1
    assert f.summary()["reached_goal"] is True
    # The loop never died: it ticked on to the landing, long after the injected faults.
    assert made[0].calls > 1300
    assert _max_error_m(f) <= 0.5


class SlowWorker(PlannerWorker):
    """The real planner worker, its answers held back ``DELAY_S`` in the parent: a search as
    slow as a 1024 x 1024 one under load."""

    DELAY_S = 4.0

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._held: list[tuple[float, PlanResult]] = []

    def poll(self) -> list[PlanResult]:
        now = time.monotonic()
        self._held += [(now + self.DELAY_S, r) for r in super().poll()]
        ready = [r for due, r in self._held if due <= now]
        self._held = [(due, r) for due, r in self._held if due > now]
        return ready


def test_a_slow_replan_after_braking_waits_instead_of_landing_short(tmp_path: Path) -> None:
    """A threat just ahead makes the vehicle brake; the new plan takes longer than the brake
    and the hold together. It must wait (blocked) for it, then fly on to the goal."""
    with flight(tmp_path, mission=SHORT, worker_factory=SlowWorker) as f:
        f.wait_until("tracking", lambda: f.progress() > 0.3)
        loop = f.service.loop
        assert loop is not None and loop.reference is not None
        ahead = loop.reference.sample(f.service.now() + 1.5)[0]
        f.threat_cli("add", "near", str(ahead[0]), str(ahead[1]), "--radius-m", "2")
        f.wait_until("braking", lambda: bool(f.events("braking")), 10.0)
        code = f.finish()
    assert code == 0
    s = f.summary()
    assert s["reached_goal"] is True
    gx, gy = f.cfg.mission.goal
    landing = [r for r in f.rows() if r.phase == "land"]
    assert landing and all(math.hypot(r.x - gx, r.y - gy) < 0.5 for r in landing)
