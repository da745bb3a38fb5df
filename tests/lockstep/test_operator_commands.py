"""Operator commands handed to the flight director in lock-step: a new goal in the air, hold and
resume, land here, return, the refusals (nothing changes then), and a vehicle taken over in the
air. Oracles: the stub's true position, the terrain, the stub autopilot's arming, and the
replies' own words against what the vehicle then did."""

from __future__ import annotations

import math

import numpy as np

from mission_service.core.director_io import CommandReply, Fly, Hold, Land, Resume, Return, TakeOver
from tests.lockstep_stub import LockstepFlight, lockstep_flight

SHORT = {"start": [5.0, 5.0], "goal": [25.0, 25.0]}


def _tracking(**kw: object) -> LockstepFlight:
    f = lockstep_flight(mission=SHORT, **kw)  # type: ignore[arg-type]
    f.fly()
    f.until(lambda: f.phase() == "track" and f.progress() > 0.25, 90.0, "tracking")
    return f


def _reply(f: LockstepFlight, command_id: int, timeout_s: float = 2.0) -> CommandReply:
    f.until(lambda: any(r.command_id == command_id for r in f.run.replies), timeout_s, "a reply")
    return next(r for r in f.run.replies if r.command_id == command_id)


def _on_ground_at(f: LockstepFlight, xy: tuple[float, float], tolerance_m: float) -> None:
    p = f.plant.true_position_enu_m()
    assert math.hypot(p[0] - xy[0], p[1] - xy[1]) < tolerance_m, (p, xy)
    assert abs(p[2] - float(f.setup.terrain.height_at(p[0], p[1]))) < 0.05
    assert not f.plant.autopilot.armed


def test_a_new_goal_in_the_air_is_flown_without_landing_in_between() -> None:
    f = _tracking()
    f.run.submit(Fly((40.0, 10.0), "second", command_id=5))
    reply = _reply(f, 5)
    assert reply.accepted and reply.mission_id == "second"
    ended = f.run.events_of("mission_ended")
    assert ended and ended[-1].get("mission_id") == "startup"
    lowest = math.inf
    while not f.run.events_of("mission_completed"):
        f.run.step()
        if f.phase() == "track":
            p = f.plant.true_position_enu_m()
            lowest = min(lowest, p[2] - float(f.setup.terrain.height_at(p[0], p[1])))
        assert f.run.t_s < 150.0
    assert lowest >= f.setup.cfg.mission.clearance_m - 0.15, "it came down between the goals"
    completed = f.run.events_of("mission_completed")[-1]
    assert completed.get("mission_id") == "second"
    _on_ground_at(f, (40.0, 10.0), 0.5)
    # The new goal was flown from the reference being flown: no jump in the logged reference.
    refs = np.array([[r.ref_x, r.ref_y, r.ref_z] for r in f.run.rows if r.phase == "track"])
    step = np.linalg.norm(np.diff(refs, axis=0), axis=1).max()
    assert step <= 1.5 * f.setup.route.limits.speed_m_s * f.setup.mpc.period_s


def test_hold_brakes_to_a_hover_and_resume_goes_on_to_the_goal() -> None:
    f = _tracking()
    f.run.submit(Hold(command_id=6))
    assert _reply(f, 6).accepted
    f.run.run_for(4.0)
    assert np.linalg.norm(f.plant.true_velocity_enu_m_s()) < 0.15
    held = f.plant.true_position_enu_m()
    f.run.run_for(3.0)
    assert np.linalg.norm(f.plant.true_position_enu_m() - held) < 0.1  # it stays
    assert f.run.last is not None and f.run.last.status.state == "hold"
    f.run.submit(Resume(command_id=7))
    assert _reply(f, 7).accepted
    f.until_event("mission_completed", 120.0)
    _on_ground_at(f, (25.0, 25.0), 0.5)
    # One mission: started once, its resume an event of its own.
    assert [e.get("reason") for e in f.run.events_of("mission_started")] == ["takeoff"]
    assert len(f.run.events_of("mission_resumed")) == 1


def test_a_resume_refused_for_a_busy_planner_leaves_the_vehicle_holding() -> None:
    """The reply is due within 1 s; a plan slower than that refuses the resume ("planner
    busy"), and a refusal changes nothing: the vehicle stays in its hold until a resume that
    is answered in time."""
    f = _tracking()
    f.run.submit(Hold(command_id=6))
    assert _reply(f, 6).accepted
    f.run.run_for(4.0)
    held = f.plant.true_position_enu_m()
    f.planner.latency_s = 1.5
    f.run.submit(Resume(command_id=7))
    reply = _reply(f, 7)
    assert not reply.accepted and "planner busy" in reply.reason
    f.run.run_for(4.0)
    assert np.linalg.norm(f.plant.true_position_enu_m() - held) < 0.1
    assert f.run.last is not None and f.run.last.status.state == "hold"
    f.planner.latency_s = 0.03
    f.run.submit(Resume(command_id=8))
    assert _reply(f, 8).accepted
    f.until_event("mission_completed", 120.0)
    _on_ground_at(f, (25.0, 25.0), 0.5)


def test_land_lands_where_the_vehicle_is() -> None:
    f = _tracking()
    here = f.plant.true_position_enu_m()
    v = f.plant.true_velocity_enu_m_s()
    f.run.submit(Land(command_id=8))
    assert _reply(f, 8).accepted
    f.until_event("mission_completed", 60.0)
    # Where the braked descent put it: within the braking distance of where it was told.
    stop_m = float(np.linalg.norm(v[:2])) ** 2 / (2 * 0.25 * f.setup.route.limits.acc_xy_max_m_s2)
    _on_ground_at(f, (float(here[0]), float(here[1])), stop_m + 0.5)


def test_return_flies_back_to_the_take_off_point_and_lands_there() -> None:
    f = _tracking()
    f.run.submit(Return(command_id=9))
    assert _reply(f, 9).accepted
    f.until(lambda: f.run.last is not None and f.run.last.status.state == "return", 2.0, "return")
    f.until_event("mission_completed", 150.0)
    _on_ground_at(f, (5.0, 5.0), 0.5)
    assert len(f.run.events_of("returning")) == 1
    assert len(f.run.events_of("mission_started")) == 1


def test_refusals_say_why_and_change_nothing() -> None:
    f = lockstep_flight(mission=SHORT)
    f.until(lambda: f.plant.telemetry.position_ned_m is not None, 5.0, "telemetry")
    for cid, command in ((20, Hold(20)), (21, Resume(21)), (22, Land(22)), (23, Return(23))):
        f.run.submit(command)
        reply = _reply(f, cid)
        assert not reply.accepted and "no mission" in reply.reason
    f.run.submit(Fly((500.0, 5.0), "far", command_id=24))
    assert "off the terrain" in _reply(f, 24).reason
    f.threat("over-goal", 25.0, 25.0, 3.0)
    f.run.submit(Fly((25.0, 25.0), "zoned", command_id=25))
    assert "no-fly zone" in _reply(f, 25).reason
    ring = [
        (40 + 4 * math.cos(k * math.pi / 4), 40 + 4 * math.sin(k * math.pi / 4)) for k in range(8)
    ]
    for k, (x, y) in enumerate(ring):
        f.threat(f"ring-{k}", x, y, 1.5)
    f.run.submit(Fly((40.0, 40.0), "walled", command_id=26))
    assert "unreachable" in _reply(f, 26).reason
    assert f.director.stage.value == "idle" and not f.plant.autopilot.armed
    assert f.plant.setpoints == 0 and f.run.events_of("mission_accepted") == []
    # In flight, a refused goal leaves the mission as it was.
    f.run.remove("over-goal")
    f.fly(mission_id="first")
    f.until(lambda: f.phase() == "track" and f.progress() > 0.25, 90.0, "tracking")
    f.run.submit(Fly((40.0, 40.0), "walled-2", command_id=27))
    assert not _reply(f, 27).accepted
    assert f.director.mission is not None and f.director.mission.mission_id == "first"
    f.until_event("mission_completed", 120.0)
    _on_ground_at(f, (25.0, 25.0), 0.5)


def test_commands_are_refused_while_the_link_is_down() -> None:
    f = _tracking(mavlink={"resume_after_link_loss": True})
    t0 = f.run.t_s
    f.plant.drop_telemetry_until_s = t0 + 2.0
    f.plant.drop_setpoints_until_s = t0 + 2.0
    f.until_event("link_lost", 2.0)
    f.run.submit(Hold(command_id=30))
    reply = _reply(f, 30)
    assert not reply.accepted and "link" in reply.reason


def test_a_vehicle_armed_in_the_air_is_taken_over_where_it_is_then_flown() -> None:
    f = lockstep_flight(mission=SHORT, start_xy=(10.0, 12.0), start_height_m=4.0, armed_in_air=True)
    f.run.run_for(0.5)  # it hovers in the autopilot's own hold
    before = f.plant.true_position_enu_m()
    f.run.submit(TakeOver())
    f.until_event("took_over", 5.0)
    t_control = f.run.t_s
    worst = 0.0
    while f.run.t_s < t_control + 3.0:
        f.run.step()
        worst = max(worst, float(np.linalg.norm(f.plant.true_position_enu_m() - before)))
    assert worst < 1.5, f"moved {worst:.2f} m in its first 3 s under control"
    assert f.run.events_of("mission_started") == [] or all(
        e.get("reason") != "takeoff" for e in f.run.events_of("mission_started")
    )
    f.run.submit(Fly((25.0, 25.0), "after-takeover", command_id=31))
    assert _reply(f, 31).accepted
    f.until_event("mission_completed", 120.0)
    _on_ground_at(f, (25.0, 25.0), 0.5)
