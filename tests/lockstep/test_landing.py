"""Landings on a ground that is not where the terrain model says, in lock-step: the stub's true
ground a metre above or below the DEM the service plans with. Oracles: the stub's true state
(its touchdown speed, where it rests, its arming) and the DEM."""

from __future__ import annotations

import math

import pytest

from tests.lockstep_stub import lockstep_flight

SHORT = {"start": [5.0, 5.0], "goal": [20.0, 20.0]}


@pytest.mark.parametrize(
    ("offset_m", "flavour", "landed_state"),
    [
        (-0.8, "px4", True),
        (0.8, "px4", True),
        (-0.8, "px4", False),
        (0.8, "px4", False),
        (0.8, "ardupilot", True),
        (-0.8, "ardupilot", True),
    ],
)
def test_the_landing_ends_on_the_real_ground_whatever_the_dem_says(
    offset_m: float, flavour: str, landed_state: bool
) -> None:
    """With the autopilot's land detector (EXTENDED_SYS_STATE) or without it (then the
    director's own touchdown detection and the terrain model)."""
    f = lockstep_flight(
        mission=SHORT,
        mavlink={"autopilot": flavour},
        ground_offset_m=offset_m,
        landed_state=landed_state,
    )
    if flavour == "ardupilot":
        f.plant.autopilot.params["GUID_OPTIONS"].value = 8.0  # what the service sets at start-up
    f.fly()
    f.until(lambda: f.phase() == "land", 90.0, "the landing")
    t_land = f.run.t_s
    touchdown_speed = math.nan
    prev_vz = 0.0
    while not f.run.events_of("mission_completed"):
        was_down = f.plant.sim.state.on_ground
        f.run.step()
        if not was_down and f.plant.sim.state.on_ground and math.isnan(touchdown_speed):
            touchdown_speed = abs(prev_vz)  # the physics zeroes it at the contact itself
        prev_vz = float(f.plant.true_velocity_enu_m_s()[2])
        assert f.run.t_s < t_land + 90.0, "not landed and disarmed within 90 s"
    assert touchdown_speed <= 1.0, f"touched down at {touchdown_speed:.2f} m/s"
    p = f.plant.true_position_enu_m()
    dem = float(f.setup.terrain.height_at(p[0], p[1]))
    assert abs(p[2] - (dem + offset_m)) < 0.05, "it is not resting on the real ground"
    assert math.hypot(p[0] - 20.0, p[1] - 20.0) < 0.5
    assert not f.plant.autopilot.armed
    assert f.run.events_of("land_handover") == []
