"""The lock-step plant (``tests/lockstep_stub.py``): the landed state it sends and the true
ground it stands on, against the terrain's own bilinear height."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from tests.lockstep_stub import lockstep_flight


@pytest.mark.parametrize("offset_m", [0.8, -0.8])
def test_the_plant_stands_on_the_offset_ground_and_says_on_ground(offset_m: float) -> None:
    f = lockstep_flight(landed_state=True, ground_offset_m=offset_m)
    plant = f.plant
    plant.advance(0.0, 2.0)
    tel = plant.telemetry
    assert tel.landed_state == mavlink2.MAV_LANDED_STATE_ON_GROUND
    assert tel.position_ned_m is not None
    assert tel.position_ned_m[2] == pytest.approx(-offset_m, abs=1e-6)  # float32; origin on DEM
    x, y, z = plant.true_position_enu_m()
    dem = float(f.setup.terrain.height_at(x, y))
    assert z == pytest.approx(dem + offset_m, abs=1e-9)
    assert plant.true_ground_z_m() == pytest.approx(dem + offset_m, abs=1e-9)


def test_without_landed_state_the_plant_sends_none() -> None:
    f = lockstep_flight()
    f.plant.advance(0.0, 2.0)
    assert f.plant.telemetry.landed_state == 0
    assert f.plant.telemetry.position_ned_m is not None
