"""Whole missions in lock-step: the flight director, the stub's pure autopilot and physics, one
fake clock. The oracles are the stub's true state (its physics, not what the service saw), the
terrain's bilinear height and the stub autopilot's own mode and arming state.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mission_service.core.director_io import Fly
from mission_service.core.metrics import LogRow
from tests.lockstep_stub import LockstepFlight, lockstep_flight

SHORT = {"start": [5.0, 5.0], "goal": [25.0, 25.0]}


def _tracked(rows: list[LogRow]) -> list[LogRow]:
    return [r for r in rows if r.phase in ("track", "hold")]


def _envelope(f: LockstepFlight) -> None:
    """Every row within Table 3.1's jerk, the MPC's acceleration boxes, the clearance, thrust."""
    rows = f.run.rows
    mpc = f.setup.mpc
    tracked = _tracked(rows)
    assert len(tracked) > 300
    err = max(math.dist((r.x, r.y, r.z), (r.ref_x, r.ref_y, r.ref_z)) for r in tracked)
    assert err <= 0.3, f"max |position - reference| {err:.3f} m"
    terrain = f.setup.terrain
    lowest = min(r.z - float(terrain.height_at(r.x, r.y)) for r in tracked)
    assert lowest >= f.setup.cfg.mission.clearance_m - 0.1, lowest
    assert max(max(abs(r.jx), abs(r.jy), abs(r.jz)) for r in rows) <= 70.0 + 1e-6
    assert max(max(abs(r.ax), abs(r.ay)) for r in rows) <= mpc.acc_xy_max_m_s2 + 1e-6
    assert all(mpc.acc_z_min_m_s2 - 1e-6 <= r.az <= mpc.acc_z_max_m_s2 + 1e-6 for r in rows)
    assert all(0.0 <= r.thrust <= 1.0 for r in rows)


def _landed_at_goal(f: LockstepFlight, tolerance_m: float = 0.5) -> None:
    p = f.plant.true_position_enu_m()
    gx, gy = f.setup.cfg.mission.goal or (math.nan, math.nan)
    assert math.hypot(p[0] - gx, p[1] - gy) < tolerance_m, p
    ground = float(f.setup.terrain.height_at(p[0], p[1]))
    assert abs(p[2] - ground) < 0.05, (p[2], ground)
    assert f.plant.autopilot.armed is False


def test_a_mission_takes_off_tracks_hovers_lands_and_disarms_at_the_goal() -> None:
    f = lockstep_flight(mission=SHORT)
    f.fly()
    f.until_event("mission_completed", 120.0)
    kinds = f.run.kinds()
    for kind in ("mission_accepted", "engaged", "mission_started", "disarmed"):
        assert kind in kinds
    assert [e.get("phase") for e in f.run.events_of("phase")] == ["track", "hold", "land", "landed"]
    _envelope(f)
    _landed_at_goal(f)
    phases = [r.phase for r in f.run.rows]
    assert phases[0] == "takeoff" and phases[-1] == "land"
    # The hover at the goal lasts hold_s.
    hold = [r.t for r in f.run.rows if r.phase == "hold"]
    assert hold[-1] - hold[0] == pytest.approx(f.setup.cfg.mission.hold_s, abs=0.05)
    # Disarmed, it stops streaming: nothing is sent to a disarmed autopilot.
    sent = f.plant.setpoints
    f.run.run_for(2.0)
    assert f.plant.setpoints == sent
    assert f.director.stage.value == "idle"


def test_ardupilot_guided_flies_the_mission() -> None:
    f = lockstep_flight(mission=SHORT, mavlink={"autopilot": "ardupilot"})
    f.plant.autopilot.params["GUID_OPTIONS"].value = 8.0  # what the service sets at start-up
    f.fly()
    f.until_event("mission_completed", 120.0)
    assert f.plant.autopilot.mode.name in ("GUIDED", "LAND")
    _envelope(f)
    _landed_at_goal(f)


def test_an_autopilot_armed_on_the_ground_is_not_armed_again() -> None:
    f = lockstep_flight(mission=SHORT)
    f.plant.autopilot.arm(0.0, True, False)  # a ground station armed it
    f.fly()
    engaged = f.until_event("engaged", 10.0)
    assert engaged.get("already_armed") is True
    f.until_event("mission_completed", 120.0)
    _landed_at_goal(f)


@pytest.mark.parametrize("boot_yaw_enu_deg", [120.0, -45.0])
def test_the_take_off_heading_is_kept_when_no_yaw_is_configured(boot_yaw_enu_deg: float) -> None:
    f = lockstep_flight(mission=SHORT, yaw_enu_deg=boot_yaw_enu_deg)
    f.fly()
    worst = 0.0
    while not f.run.events_of("mission_completed"):
        f.run.step()
        if f.phase() in ("track", "hold"):
            q = f.plant.sim.state.attitude_q
            yaw_ned = math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))
            yaw_enu = math.degrees(math.pi / 2 - yaw_ned)
            worst = max(worst, abs((yaw_enu - boot_yaw_enu_deg + 180.0) % 360.0 - 180.0))
        assert f.run.t_s < 120.0
    assert worst < 5.0, f"heading wandered {worst:.1f} deg from the take-off heading"


def test_a_second_mission_after_the_first_one_lands() -> None:
    f = lockstep_flight(mission=SHORT)
    f.fly()
    f.until_event("mission_completed", 120.0)
    f.run.submit(Fly((10.0, 30.0), "second", command_id=7))
    f.until_event("mission_completed", 120.0)
    replies = [r for r in f.run.replies if r.command_id == 7]
    assert replies and replies[0].accepted and replies[0].mission_id == "second"
    p = f.plant.true_position_enu_m()
    assert math.hypot(p[0] - 10.0, p[1] - 30.0) < 0.5
    assert np.isclose(p[2], float(f.setup.terrain.height_at(p[0], p[1])), atol=0.05)
