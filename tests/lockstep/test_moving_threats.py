"""Moving threats against the flight director in lock-step: the TRUE track (the stub's
physics) keeps the disk's radius from the disk's TRUE position at every instant.

Oracle: the analytic disk centre ``c(t) = c0 + v (t - t0)`` against the stub's true positions
sampled at every physics step of the control period's end (plain geometry, nothing of the
director's check).
"""

from __future__ import annotations

import math

import numpy as np

from mission_service.core.spacetime import MovingDisk
from tests.lockstep_stub import LockstepFlight, lockstep_flight

SHORT = {"start": [5.0, 5.0], "goal": [25.0, 25.0]}


def _arrival(f: LockstepFlight, xy: np.ndarray) -> float:
    """When the reference flown now passes nearest ``xy``."""
    ref = f.director.reference
    assert ref is not None
    ts = np.linspace(f.run.t_s, ref.t_end_s, 2000)
    p = np.array([ref.sample(float(t))[0][:2] for t in ts])
    return float(ts[int(np.argmin(np.hypot(*(p - xy).T)))])


def _fly_to_completion(f: LockstepFlight, disk: MovingDisk, limit_s: float) -> float:
    """Step to the end of the mission; the closest true approach to the disk's true centre."""
    closest = math.inf
    while not f.run.events_of("mission_completed"):
        f.run.step()
        p = f.plant.true_position_enu_m()[:2]
        c = disk.centre_at(f.run.t_s)[0]
        closest = min(closest, math.hypot(p[0] - c[0], p[1] - c[1]))
        assert f.run.t_s < limit_s, "the mission did not complete"
    return closest


def _crossing(
    f: LockstepFlight, fraction: float, speed_m_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """A start point and velocity for a disk that crosses the path at ``fraction`` of the plan
    at right angles, there exactly when the reference would be."""
    plan = f.run.plans[-1].waypoints_m[:, :2]
    k = int(len(plan) * fraction)
    point = plan[k]
    direction = plan[min(k + 1, len(plan) - 1)] - plan[max(k - 1, 0)]
    direction = direction / np.hypot(*direction)
    across = np.array([direction[1], -direction[0]]) * speed_m_s
    t_meet = _arrival(f, point)
    return point - across * (t_meet - f.run.t_s), across


def _tracking_with_a_crossing_threat(
    threat_id: str, speed_m_s: float, radius: float
) -> tuple[LockstepFlight, MovingDisk]:
    """The short mission tracking past 15 %, then a disk reported crossing its path at 60 % at
    ``speed_m_s``; the flight and the disk's true motion."""
    f = lockstep_flight(mission=SHORT)
    f.fly()
    f.until(lambda: f.phase() == "track" and f.progress() > 0.15, 60.0, "tracking")
    c0, v = _crossing(f, 0.6, speed_m_s)
    x, y, vx, vy = float(c0[0]), float(c0[1]), float(v[0]), float(v[1])
    f.threat(threat_id, x, y, radius, velocity_m_s=(vx, vy))
    return f, MovingDisk.constant(threat_id, x, y, vx, vy, f.run.t_s, radius)


def test_a_threat_crossing_at_1_m_s_is_kept_clear_at_every_instant() -> None:
    radius = 3.0
    f, truth = _tracking_with_a_crossing_threat("mover", 1.0, radius)
    closest = _fly_to_completion(f, truth, 150.0)
    answers = [e.get("answer") for e in f.run.events_of("deconflict")]
    assert answers and answers[0] in ("wait", "slow", "hurry"), answers
    assert closest >= radius, closest
    p = f.plant.true_position_enu_m()
    assert math.hypot(p[0] - 25.0, p[1] - 25.0) < 0.5


def test_a_slow_threat_that_no_timing_clears_is_flown_around() -> None:
    """At 0.2 m/s the disk stays on the path longer than any wait: a replan around what it
    sweeps (or a hold) is the answer, and the truth still keeps the radius."""
    radius = 3.0
    f, truth = _tracking_with_a_crossing_threat("slow", 0.2, radius)
    closest = _fly_to_completion(f, truth, 150.0)
    answers = [e.get("answer") for e in f.run.events_of("deconflict")]
    assert answers and answers[0] in ("replan", "hold"), answers
    assert closest >= radius, closest


def test_a_threat_coming_head_on_over_the_goal_is_waited_out_in_a_hold() -> None:
    """The disk comes down the path from beyond the goal: no timing clears it and no path
    reaches a goal inside what it sweeps, so the vehicle holds; once the disk has passed the
    goal a path around it is flown. The truth keeps the radius throughout."""
    f = lockstep_flight(mission=SHORT)
    f.fly()
    f.until(lambda: f.phase() == "track" and f.progress() > 0.15, 60.0, "tracking")
    radius = 3.0
    v = -0.5 * np.array([1.0, 1.0]) / math.sqrt(2.0)
    f.threat("head", 27.0, 27.0, radius, velocity_m_s=(float(v[0]), float(v[1])))
    truth = MovingDisk.constant("head", 27.0, 27.0, float(v[0]), float(v[1]), f.run.t_s, radius)
    closest = _fly_to_completion(f, truth, 150.0)
    answers = [e.get("answer") for e in f.run.events_of("deconflict")]
    assert "hold" in answers, answers
    assert closest >= radius, closest
    p = f.plant.true_position_enu_m()
    assert math.hypot(p[0] - 25.0, p[1] - 25.0) < 0.5


def test_a_threat_reaching_the_take_off_point_during_the_climb_is_left_by_a_planned_path() -> None:
    """The disk comes along the ground toward where the vehicle climbs: the vehicle must leave
    before the disk arrives rather than meet it inside the margin when the climb ends; the truth
    keeps the radius and the mission completes."""
    f = lockstep_flight(mission={"start": [8.0, 8.0], "goal": [25.0, 25.0]})
    f.fly()
    f.until(lambda: f.phase() == "takeoff", 30.0, "taking off")
    radius = 3.0
    f.threat("climb", 1.0, 8.0, radius, velocity_m_s=(1.0, 0.0))
    truth = MovingDisk.constant("climb", 1.0, 8.0, 1.0, 0.0, f.run.t_s, radius)
    closest = _fly_to_completion(f, truth, 150.0)
    assert closest >= radius, closest
    p = f.plant.true_position_enu_m()
    assert math.hypot(p[0] - 25.0, p[1] - 25.0) < 0.5
