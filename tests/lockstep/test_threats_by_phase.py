"""Threats against the flight director in lock-step, in every phase of a mission.

Oracles: the stub's true position against each threat's disk (plain geometry here), the phase
and stage the director reports, and the plan requests the in-process planner received.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mission_service.core.metrics import LogRow
from tests.lockstep_stub import LockstepFlight, lockstep_flight

SHORT = {"start": [5.0, 5.0], "goal": [25.0, 25.0]}


def _landed_at_goal(f: LockstepFlight) -> None:
    p = f.plant.true_position_enu_m()
    gx, gy = f.setup.cfg.mission.goal or (math.nan, math.nan)
    assert math.hypot(p[0] - gx, p[1] - gy) < 0.5, p
    assert abs(p[2] - float(f.setup.terrain.height_at(p[0], p[1]))) < 0.05
    assert not f.plant.autopilot.armed


def _track_duration_s(rows: list[LogRow]) -> float:
    track = [r.t for r in rows if r.phase == "track"]
    return track[-1] - track[0]


def _point_ahead(f: LockstepFlight, fraction: float) -> tuple[float, float]:
    plan = f.run.plans[-1].waypoints_m
    x, y = plan[int(len(plan) * fraction)][:2]
    return float(x), float(y)


def _min_distance_after(f: LockstepFlight, t_s: float, xy: tuple[float, float]) -> float:
    return min(math.hypot(r.x - xy[0], r.y - xy[1]) for r in f.run.rows if r.t >= t_s)


def test_a_threat_on_the_path_is_avoided_and_the_mission_completes() -> None:
    f = lockstep_flight(mission=SHORT)
    f.fly()
    f.until(lambda: f.phase() == "track" and f.progress() > 0.2, 60.0, "tracking")
    tx, ty = _point_ahead(f, 0.65)
    f.threat("t1", tx, ty, 3.0)
    replanned = f.until_event("replanned", 5.0)
    assert replanned.get("threat_id") == "t1"
    assert 0.0 < replanned.get("latency_ms") < 200.0
    # From the switch on, the true track keeps the radius (the zone is radius + margin).
    truth = []
    while not f.run.events_of("mission_completed"):
        f.run.step()
        truth.append(f.plant.true_position_enu_m()[:2])
        assert f.run.t_s < 120.0
    closest = min(math.hypot(p[0] - tx, p[1] - ty) for p in truth)
    assert closest >= 3.0, closest
    _landed_at_goal(f)


@pytest.mark.parametrize("phase", ["takeoff", "track", "hold", "land"])
def test_threats_added_removed_and_expiring_in_any_phase_end_landed_at_the_goal(phase: str) -> None:
    """A zone that does not cover the vehicle never disturbs the hover at the goal or the
    landing (no replan), and replans from the current state while taking off or tracking."""
    f = lockstep_flight(mission=SHORT)
    f.fly()
    f.until(lambda: f.phase() == phase, 90.0, phase)
    requests_before = len(f.planner.requests)
    plan = f.run.plans[-1].waypoints_m
    mid = plan[len(plan) // 2][:2]
    f.threat("mid", float(mid[0]), float(mid[1]) + 0.5, 2.5)  # on the path
    f.threat("brief", 40.0, 8.0, 3.0, ttl_s=1.0)  # far away, expires
    f.run.run_for(0.5)
    f.run.remove("mid")
    f.until_event("mission_completed", 150.0)
    _landed_at_goal(f)
    new_requests = len(f.planner.requests) - requests_before
    if phase in ("hold", "land"):
        assert new_requests == 0, "a zone away from the vehicle replanned the hover or landing"
    else:
        assert new_requests >= 1
    assert f.run.events_of("evaded") == []


def test_a_far_threat_re_reported_at_2_hz_does_not_slow_the_mission() -> None:
    base = lockstep_flight(mission=SHORT)
    base.fly()
    base.until_event("mission_completed", 120.0)
    f = lockstep_flight(mission=SHORT)
    f.fly()
    rng = np.random.default_rng(3)
    k = 0
    while not f.run.events_of("mission_completed"):
        if f.phase() in ("takeoff", "track", "hold") and f.run.t_s >= 0.5 * k:
            k += 1
            dx, dy = rng.normal(0.0, 0.3, 2)
            f.threat("radar-7", 42.0 + dx, 8.0 + dy, 3.0)
        f.run.step()
        assert f.run.t_s < 150.0
    assert k > 20
    assert len(f.planner.requests) == 1, "the far threat replanned"
    ratio = _track_duration_s(f.run.rows) / _track_duration_s(base.run.rows)
    assert abs(ratio - 1.0) <= 0.15, ratio
    _landed_at_goal(f)


def test_a_zone_ahead_is_checked_every_tick_while_its_replan_is_outstanding() -> None:
    """A zone 8 s ahead and a planner that needs 10 s: the vehicle brakes the tick the zone comes
    within the brake look-ahead (not when it is reported), never enters it, then flies on."""
    f = lockstep_flight(mission={"start": [5.0, 5.0], "goal": [45.0, 45.0], "plan_timeout_s": 20.0})
    f.fly()
    f.until(lambda: f.phase() == "track" and f.progress() > 0.15, 60.0, "tracking")
    f.planner.latency_s = 10.0
    ref = f.director.reference
    assert ref is not None
    t_report = f.run.t_s
    centre = ref.sample(t_report + 8.0)[0][:2]
    zone_r = 1.0 + f.setup.cfg.mission.threat_margin_m
    ts = np.arange(t_report, t_report + 8.0, 0.005)
    inside = [t for t in ts if math.dist(ref.sample(float(t))[0][:2], centre) < zone_r]
    t_entry = float(inside[0])
    f.threat("ahead", float(centre[0]), float(centre[1]), 1.0)
    braking = f.until_event("braking", 10.0)
    lookahead = f.director.params.brake_lookahead_s
    period = f.setup.mpc.period_s
    assert t_entry - lookahead - period - 0.01 <= braking.t_s <= t_entry - lookahead + 0.01
    assert braking.t_s - t_report > 1.0
    f.until_event("mission_completed", 150.0)
    closest = _min_distance_after(f, t_report, (float(centre[0]), float(centre[1])))
    assert closest >= zone_r - f.setup.route.limits.tracking_bound_m, closest
    _landed_at_goal(f)


def test_a_slow_replan_after_braking_waits_instead_of_landing_short() -> None:
    f = lockstep_flight(mission={**SHORT, "plan_timeout_s": 10.0})
    f.fly()
    f.until(lambda: f.phase() == "track" and f.progress() > 0.3, 60.0, "tracking")
    f.planner.latency_s = 4.0
    ref = f.director.reference
    assert ref is not None
    ahead = ref.sample(f.run.t_s + 2.5)[0]  # close ahead, but not over the vehicle
    f.threat("near", float(ahead[0]), float(ahead[1]), 1.0)
    f.until_event("braking", 2.0)
    f.until_event("mission_completed", 120.0)
    landing = [r for r in f.run.rows if r.phase == "land"]
    gx, gy = SHORT["goal"]
    assert landing and all(math.hypot(r.x - gx, r.y - gy) < 0.5 for r in landing)


def test_a_late_answer_is_blended_from_the_reference_being_flown() -> None:
    """Answers arriving after their switch time are joined without a jump in the reference."""
    f = lockstep_flight(mission={"start": [5.0, 5.0], "goal": [45.0, 45.0]})
    f.fly()
    f.until(lambda: f.phase() == "track" and f.progress() > 0.2, 60.0, "tracking")
    f.planner.latency_s = 0.3
    tx, ty = _point_ahead(f, 0.7)
    f.threat("t1", tx, ty, 3.0)
    f.until_event("replanned", 5.0)
    assert f.counters().replans_late >= 1
    refs = np.array([[r.ref_x, r.ref_y, r.ref_z] for r in f.run.rows if r.phase == "track"])
    steps = np.linalg.norm(np.diff(refs, axis=0), axis=1)
    v_max = f.setup.route.limits.speed_m_s * 1.5
    assert steps.max() <= v_max * f.setup.mpc.period_s, steps.max()
    f.until_event("mission_completed", 120.0)
    _landed_at_goal(f)


def test_every_path_blocked_holds_in_place_then_resumes_when_the_threat_goes() -> None:
    f = lockstep_flight(mission=SHORT)
    f.fly()
    f.until(lambda: f.phase() == "track" and f.progress() > 0.2, 60.0, "tracking")
    gx, gy = SHORT["goal"]
    f.threat("wall", gx, gy, 6.0)
    f.until_event("no_path", 5.0)
    f.run.run_for(4.0)
    assert f.director.phase.blocked and f.phase() == "track"
    assert np.linalg.norm(f.plant.true_velocity_enu_m_s()[:2]) < 0.2
    held = f.plant.true_position_enu_m()
    assert math.hypot(held[0] - gx, held[1] - gy) > 6.0
    f.run.remove("wall")
    f.until(lambda: not f.director.phase.blocked, 5.0, "resuming")
    f.until_event("mission_completed", 120.0)
    _landed_at_goal(f)


def test_a_zone_over_the_vehicle_hovering_at_the_goal_is_left_and_the_landing_waits() -> None:
    f = lockstep_flight(mission=SHORT)
    f.fly()
    f.until(lambda: f.phase() == "hold", 90.0, "the hover at the goal")
    gx, gy = SHORT["goal"]
    f.threat("over", gx + 1.0, gy, 4.0)
    evaded = f.until_event("evaded", 30.0)
    p = f.plant.true_position_enu_m()
    zone_r = 4.0 + f.setup.cfg.mission.threat_margin_m
    assert math.hypot(p[0] - gx - 1.0, p[1] - gy) >= zone_r - 0.3
    f.run.run_for(3.0)
    assert f.phase() == "pause", "it must hold outside while the zone covers the goal"
    assert evaded.t_s > 0
    f.run.remove("over")
    f.until_event("mission_completed", 90.0)
    _landed_at_goal(f)


def test_a_longer_detour_reported_during_the_hover_never_moves_the_reference() -> None:
    f = lockstep_flight(mission=SHORT)
    f.fly()
    f.until(lambda: f.phase() == "hold", 90.0, "the hover at the goal")
    plan = f.run.plans[-1].waypoints_m
    mid = plan[len(plan) // 2][:2]
    t0 = f.run.t_s
    f.threat("detour", float(mid[0]), float(mid[1]), 5.0)
    f.until(lambda: f.phase() in ("land", "landed"), 10.0, "the landing")
    held = [r for r in f.run.rows if r.t >= t0 and r.phase == "hold"]
    refs = np.array([[r.ref_x, r.ref_y] for r in held])
    assert np.ptp(refs, axis=0).max() < 1e-6
    f.until_event("mission_completed", 60.0)
    _landed_at_goal(f)
