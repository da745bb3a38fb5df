"""What the autopilot and the link do to a mission, in lock-step: a pilot takeover, a reboot, a
telemetry gap short and long, impossible telemetry, a failing MPC, a planner that dies or hangs,
and a stop. Oracles: the stub autopilot's own mode and arming, the setpoints it received, the
stub's true state and the terrain.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import replace
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mission_service.core.controller import ControlCommand, FlightController
from mission_service.core.director_io import Fly, PlannerFailed, PlannerReady, Return, Stop
from mission_service.core.planning import RouteCache
from tests.lockstep_stub import LockstepFlight, lockstep_flight

SHORT = {"start": [5.0, 5.0], "goal": [25.0, 25.0]}
PX4_POSCTL = 3 << 16


def _tracking(mission: dict[str, Any] | None = None, **kw: Any) -> LockstepFlight:
    f = lockstep_flight(mission=mission or SHORT, **kw)
    f.fly()
    f.until(lambda: f.phase() == "track" and f.progress() > 0.3, 90.0, "tracking")
    return f


def _landed_at_goal(f: LockstepFlight) -> None:
    p = f.plant.true_position_enu_m()
    gx, gy = f.setup.cfg.mission.goal or (math.nan, math.nan)
    assert math.hypot(p[0] - gx, p[1] - gy) < 0.5, p
    assert abs(p[2] - float(f.setup.terrain.height_at(p[0], p[1]))) < 0.05
    assert not f.plant.autopilot.armed


def test_a_pilot_takeover_ends_the_mission_and_stops_the_stream() -> None:
    f = _tracking()
    t_takeover = f.run.t_s
    f.plant.autopilot.set_mode(
        f.plant.sim.t_s, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_POSCTL
    )
    changed = f.until_event("mode_changed", 5.0)
    assert changed.t_s - t_takeover <= 1.0 + 2 * f.setup.mpc.period_s  # one heartbeat period
    assert (changed.get("custom_mode") >> 16) & 0xFF == 3
    assert f.run.events_of("mission_ended")
    sent = f.plant.setpoints
    f.run.run_for(3.0)
    assert f.plant.setpoints == sent, "setpoints went on after the takeover"
    assert f.plant.autopilot.mode.name == "POSCTL"
    f.run.submit(Fly((10.0, 10.0), "later", command_id=3))
    f.run.step()
    reply = next(r for r in f.run.replies if r.command_id == 3)
    assert not reply.accepted and "pilot" in reply.reason


def test_an_autopilot_reboot_ends_the_mission() -> None:
    f = _tracking()
    f.plant.reboot()
    f.until_event("autopilot_reboot", 5.0)
    sent = f.plant.setpoints
    f.run.run_for(2.0)
    assert f.plant.setpoints == sent
    assert f.director.stage.value in ("passive", "idle")


def test_a_short_gap_is_flown_on_the_prediction() -> None:
    f = _tracking()
    bridged_before = f.counters().bridged
    t0 = f.run.t_s
    f.plant.drop_telemetry_until_s = t0 + 0.2
    f.plant.drop_setpoints_until_s = t0 + 0.2
    f.run.run_for(1.0)
    assert f.run.events_of("link_lost") == []
    assert f.counters().bridged > bridged_before
    times = [r.t for r in f.run.rows if t0 - 0.1 <= r.t <= t0 + 0.6]
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert max(gaps) <= f.setup.mpc.period_s + 1e-9, "a row was skipped during the short gap"
    f.until_event("mission_completed", 120.0)
    _landed_at_goal(f)


def test_a_long_gap_stops_the_stream_and_resumes_from_where_the_vehicle_is() -> None:
    f = _tracking(mavlink={"resume_after_link_loss": True})
    t_cut = f.run.t_s
    f.plant.drop_telemetry_until_s = t_cut + 2.0
    f.plant.drop_setpoints_until_s = t_cut + 2.0
    lost = f.until_event("link_lost", 2.0)
    link_loss_s = f.setup.cfg.mavlink.link_loss_s
    period = f.setup.mpc.period_s
    # The last sample arrived at most one telemetry period before the cut.
    assert link_loss_s <= lost.t_s - t_cut + 0.02 <= link_loss_s + 0.02 + 2 * period
    last_row = max(r.t for r in f.run.rows if r.t <= lost.t_s)
    assert last_row <= lost.t_s
    f.until(lambda: f.run.t_s >= t_cut + 2.0, 3.0, "the end of the gap")
    assert not [r for r in f.run.rows if lost.t_s < r.t < t_cut + 2.0]
    assert f.plant.autopilot.mode.name == "AUTO.LAND"  # the stub's own failsafe took over
    restored = f.until_event("link_restored", 3.0)
    assert restored.get("armed") is True and 1.5 < restored.get("down_s") < 2.5
    f.until_event("resumed", 5.0)
    assert any(p.reason == "link_restored" for p in f.run.plans) or f.until_event("replanned", 10.0)
    t_resumed = f.run.events_of("resumed")[0].t_s
    f.until_event("mission_completed", 120.0)
    tracked = [r for r in f.run.rows if r.phase == "track" and r.t > t_resumed + 1.0]
    assert tracked
    err = max(math.dist((r.x, r.y, r.z), (r.ref_x, r.ref_y, r.ref_z)) for r in tracked)
    assert err <= 0.5, err
    terrain = f.setup.terrain
    lowest = min(r.z - float(terrain.height_at(r.x, r.y)) for r in tracked)
    assert lowest >= f.setup.cfg.mission.clearance_m - 0.1
    _landed_at_goal(f)


def test_a_long_gap_without_resume_stays_passive_and_the_autopilot_lands() -> None:
    f = _tracking()
    t_cut = f.run.t_s
    f.plant.drop_telemetry_until_s = t_cut + 2.0
    f.plant.drop_setpoints_until_s = t_cut + 2.0
    f.until_event("link_restored", 5.0)
    ended = f.run.events_of("mission_ended")
    assert ended and "resume_after_link_loss" in ended[0].get("reason")
    sent = f.plant.setpoints
    f.until(lambda: not f.plant.autopilot.armed, 60.0, "the autopilot's own landing")
    assert f.plant.setpoints == sent, "a setpoint went out after the loss"
    f.run.run_for(1.5)  # the next heartbeat says disarmed
    assert f.director.stage.value == "idle"


def test_impossible_telemetry_is_stale_state_never_a_number_in_the_log() -> None:
    f = _tracking()
    t0 = f.run.t_s
    bad = {"n": 0}

    def tamper(msg: Any) -> Any:
        if t0 + 0.5 <= f.run.t_s < t0 + 0.7:
            bad["n"] += 1
            msg.x = math.nan if bad["n"] % 2 else msg.x + 80.0  # NaN, then a teleport
        return msg

    f.plant.tamper = tamper
    f.run.run_for(2.0)
    assert bad["n"] >= 8
    assert f.counters().rejected_samples >= bad["n"]
    rows = [r for r in f.run.rows if r.t >= t0]
    assert all(math.isfinite(r.x) and math.isfinite(r.vx) for r in rows)
    assert max(abs(r.x - r.ref_x) for r in rows) < 0.5
    assert f.run.events_of("link_lost") == []
    f.until_event("mission_completed", 120.0)
    _landed_at_goal(f)


class _Flaky(FlightController):
    """The real controller, except that steps ``raise_at`` raise."""

    def __init__(self, inner: FlightController, raise_at: range) -> None:
        self.__dict__.update(inner.__dict__)
        self.calls = 0
        self.raise_at = raise_at

    def step(self, *args: Any, **kwargs: Any) -> ControlCommand:
        self.calls += 1
        if self.calls in self.raise_at:
            raise RuntimeError("injected MPC failure")
        return super().step(*args, **kwargs)


def test_a_failing_mpc_step_sends_the_brake_and_the_mission_completes() -> None:
    probe = lockstep_flight(mission=SHORT)
    flaky = _Flaky(probe.setup.controller(), range(600, 605))
    f = lockstep_flight(mission=SHORT, controller=flaky)
    f.fly()
    f.until_event("mission_completed", 120.0)
    counters = f.counters()
    assert counters.errors == 5 and counters.fallbacks >= 5
    assert flaky.calls > 1000
    _landed_at_goal(f)


def test_a_hung_planner_holds_the_vehicle_is_restarted_and_the_mission_completes() -> None:
    f = _tracking()
    f.planner.hang = True
    plan = f.run.plans[-1].waypoints_m
    tx, ty = plan[int(len(plan) * 0.7)][:2]
    f.threat("t1", float(tx), float(ty), 2.0)
    timeout = f.until_event("planner_timeout", 10.0)
    assert timeout.get("waited_s") >= f.setup.cfg.mission.plan_timeout_s
    assert f.director.phase.blocked
    f.until_event("planner_ready", 5.0)
    f.until_event("replanned", 5.0)
    f.until_event("mission_completed", 120.0)
    _landed_at_goal(f)


def test_a_dead_planner_holds_until_it_is_back() -> None:
    f = _tracking()
    f.run.submit(PlannerFailed("exit code -9"))
    f.run.run_for(3.0)
    assert f.director.phase.blocked
    assert np.linalg.norm(f.plant.true_velocity_enu_m_s()) < 0.3
    f.run.submit(PlannerReady())
    f.until_event("replanned", 5.0)
    f.until_event("mission_completed", 120.0)
    _landed_at_goal(f)


def test_a_plan_that_would_fly_underground_is_never_flown_and_is_asked_for_again() -> None:
    """A planner answering on a terrain 30 m too low (a fault upstream): the director refuses to
    switch the reference in, brakes and asks again; once the planner answers on the right
    terrain the return completes. Oracle: the stub's true height above its own ground."""
    f = _tracking()
    good = f.planner.routes
    low = replace(f.setup.terrain, heights_m=f.setup.terrain.heights_m - 30.0)
    f.planner.routes = RouteCache(low, f.setup.route)
    f.run.submit(Return(command_id=7))
    f.until_event("join_refused", 5.0)
    f.planner.routes = good
    lowest = math.inf
    while f.phase() != "land":  # until the landing at the take-off point begins
        f.run.step()
        p = f.plant.true_position_enu_m()
        lowest = min(lowest, p[2] - float(f.setup.terrain.height_at(p[0], p[1])))
        assert f.run.t_s < 150.0, "the return did not reach its landing"
    assert lowest > 1.0, lowest
    f.until_event("mission_completed", 30.0)
    p = f.plant.true_position_enu_m()
    assert math.hypot(p[0] - 5.0, p[1] - 5.0) < 0.5, p
    assert f.counters().joins_refused >= 1


def test_a_stop_hands_the_vehicle_to_the_autopilots_hold_and_finishes() -> None:
    f = _tracking()
    f.run.submit(Stop())
    f.until(lambda: f.run.last is not None and f.run.last.finished, 5.0, "finished")
    hold = f.run.events_of("hold_commanded")
    assert hold and hold[0].get("result") == mavlink2.MAV_RESULT_ACCEPTED
    assert f.plant.autopilot.mode.name == "AUTO.LOITER" and f.plant.autopilot.armed
    sent = f.plant.setpoints
    f.run.run_for(1.0)
    assert f.plant.setpoints == sent
