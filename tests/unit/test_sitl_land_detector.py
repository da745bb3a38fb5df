"""The stub's land detectors, alone and closed-loop with the physics and the autopilot.

The oracles are PX4's and ArduCopter's published rules (thresholds from their parameters and
constants, stage times from LNDMC_TRIG_TIME and LAND_DETECTOR_TRIGGER_SEC) applied by hand, and
the physics' own ground contact (which the detectors must *not* use)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl_stub.autopilot import (
    LAND_VEL_I_1_S2,
    VEL_P_1_S,
    Autopilot,
    AutopilotConfig,
    Flavour,
    px4_custom_mode,
)
from sitl_stub.dynamics import QuadState, Simulator
from sitl_stub.land_detector import (
    ArduCopterLandDetector,
    Hysteresis,
    LandInputs,
    Px4LandDetector,
    Px4LandParams,
)
from sitl_stub.params import GRAVITY_M_S2, VehicleParams

DT = 0.004
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
ON_GROUND = mavlink.MAV_LANDED_STATE_ON_GROUND
IN_AIR = mavlink.MAV_LANDED_STATE_IN_AIR
LANDING = mavlink.MAV_LANDED_STATE_LANDING
LEVEL_Q = np.array([1.0, 0.0, 0.0, 0.0])
PX4 = Px4LandParams()
STAGE_S = PX4.trig_time_s / 3.0


class Loop:
    """Autopilot + physics at 250 Hz; ``step(thrust)`` streams a level rate setpoint first."""

    def __init__(self, flavour: Flavour, state: QuadState | None = None, **vehicle: float) -> None:
        self.params = VehicleParams(**{"hover_thrust": 0.5, "drag_1_s": 0.0, **vehicle})
        self.sim = Simulator(self.params, state=state if state is not None else QuadState())
        self.ap = Autopilot(AutopilotConfig(flavour=flavour), self.params)

    @property
    def t(self) -> float:
        return self.sim.t_s

    def step(self, thrust: float | None = None, q: np.ndarray | None = None) -> None:
        if thrust is not None:
            mask, target = (128, LEVEL_Q) if q is None else (7, q)
            self.ap.attitude_target(self.t, mask, target, np.zeros(3), thrust)
        control = self.ap.update(self.t, self.sim.state)
        self.sim.step(control.thrust_norm, control.body_rates_frd_rad_s, DT)

    def run(self, seconds: float, thrust: float | None = None) -> None:
        for _ in range(round(seconds / DT)):
            self.step(thrust)

    def until(self, cond: object, limit_s: float, thrust: float | None = None) -> float:
        """Step until ``cond()``; the time it took."""
        t0 = self.t
        while not cond():  # type: ignore[operator]
            assert self.t - t0 < limit_s, "timed out"
            self.step(thrust)
        return self.t - t0

    def _ground_contact(self) -> bool:
        return bool(self.ap._px4_detector.ground_contact)

    def engage(self, thrust: float) -> None:
        """Stream for 1.2 s, then OFFBOARD (PX4) or GUIDED, then arm."""
        custom = px4_custom_mode(6) if self.ap.config.flavour is Flavour.PX4 else 4
        if self.ap.config.flavour is Flavour.ARDUPILOT:
            assert self.ap.set_mode(self.t, CUSTOM, custom) == ACCEPTED
        self.run(1.2, thrust)
        assert self.ap.set_mode(self.t, CUSTOM, custom) == ACCEPTED
        assert self.ap.arm(self.t, True, False) == ACCEPTED


def _inputs(t: float, thrust: float, vz: float = 0.0, **kw: object) -> LandInputs:
    values: dict[str, object] = {
        "t_s": t,
        "armed": True,
        "thrust": thrust,
        "velocity_ned_m_s": np.array([0.0, 0.0, vz]),
        "body_rates_frd_rad_s": np.zeros(3),
        "climb_rate_control": False,
        "descending": False,
        **kw,
    }
    return LandInputs(**values)  # type: ignore[arg-type]


def test_hysteresis_is_delayed_to_true_and_immediate_to_false() -> None:
    h = Hysteresis(False)
    assert not h.update(True, 0.0, 0.5)
    assert not h.update(True, 0.49, 0.5)
    assert h.update(True, 0.5, 0.5)
    assert not h.update(False, 0.51, 0.5)
    assert not h.update(True, 0.6, 0.5) and h.update(True, 1.1, 0.5)


def test_px4_stages_take_a_third_of_the_trigger_time_each() -> None:
    det = Px4LandDetector()
    t = 0.0
    while det.landed:  # armed with thrust above minimal: in the air at once
        det.update(_inputs(t, 0.3), PX4)
        t += DT
    assert t == pytest.approx(DT)
    stamps: dict[str, float] = {}
    t0 = t
    while not det.landed:
        det.update(_inputs(t, 0.05), PX4)
        for name in ("ground_contact", "maybe_landed", "landed"):
            if getattr(det, name) and name not in stamps:
                stamps[name] = t - t0
        t += DT
    for k, name in enumerate(("ground_contact", "maybe_landed", "landed")):
        assert stamps[name] == pytest.approx((k + 1) * STAGE_S, abs=(k + 1) * DT)


@pytest.mark.parametrize(
    ("thrust", "vz", "vn", "contact", "landed"),
    [
        # ground contact needs u <= 0.12 + 0.3 (0.5 - 0.12) = 0.234; maybe u <= 0.08 + 0.01
        (0.23, 0.0, 0.0, True, False),
        (0.24, 0.0, 0.0, False, False),
        (0.085, 0.0, 0.0, True, True),
        (0.095, 0.0, 0.0, True, False),
        (0.05, 0.3, 0.0, False, False),  # still descending faster than LNDMC_Z_VEL_MAX
        (0.05, 0.0, 1.6, False, False),  # sliding faster than LNDMC_XY_VEL_MAX
    ],
)
def test_px4_thresholds_in_offboard(
    thrust: float, vz: float, vn: float, contact: bool, landed: bool
) -> None:
    det = Px4LandDetector()
    det.update(_inputs(0.0, 0.5), PX4)  # takes off
    for k in range(500):  # 2 s
        velocity = np.array([vn, 0.0, vz])
        det.update(_inputs(DT * (k + 1), thrust, velocity_ned_m_s=velocity), PX4)
    assert (det.ground_contact, det.landed) == (contact, landed)


def test_px4_with_climb_rate_control_needs_a_commanded_descent() -> None:
    det = Px4LandDetector()
    det.update(_inputs(0.0, 0.5), PX4)
    for k in range(500):
        det.update(_inputs(DT * (k + 1), 0.15, climb_rate_control=True), PX4)
    assert not det.ground_contact  # a hold that happens to have low thrust is not a landing
    for k in range(500):
        x = _inputs(2.0 + DT * k, 0.15, climb_rate_control=True, descending=True)
        det.update(x, PX4)
    # with climb-rate control the minimal thrust is 0.12 + 0.1 (0.5 - 0.12) = 0.158
    assert det.ground_contact and det.landed


def test_px4_disarmed_is_landed() -> None:
    det = Px4LandDetector()
    det.update(_inputs(0.0, 0.5), PX4)
    assert not det.landed
    t = DT
    while not det.landed:
        det.update(_inputs(t, 0.5, armed=False), PX4)
        t += DT
    assert t <= 3 * STAGE_S + 2 * DT


def test_ardupilot_lands_after_one_second_at_the_lower_limit_and_clears_above_half_hover() -> None:
    det = ArduCopterLandDetector()
    hover = 0.35
    det.update(_inputs(0.0, 0.5), hover)
    assert not det.landed  # 0.5 > hover / 2
    t = DT
    # 0.125 * 0.35 = 0.04375: just above it never lands
    for _ in range(500):
        det.update(_inputs(t, 0.045), hover)
        t += DT
    assert not det.landed and not det.maybe_landed
    t0 = t
    maybe_at = math.nan
    while not det.landed:
        det.update(_inputs(t, 0.04), hover)
        if det.maybe_landed and math.isnan(maybe_at):
            maybe_at = t - t0
        t += DT
    assert t - DT - t0 == pytest.approx(1.0, abs=DT)
    assert maybe_at == pytest.approx(0.2, abs=DT)
    det.update(_inputs(t, 0.17), hover)
    assert det.landed  # not above 0.35 / 2
    det.update(_inputs(t + DT, 0.18), hover)
    assert not det.landed


def test_ardupilot_waits_for_the_touchdown_jolt_to_settle() -> None:
    """A stop from 0.5 m/s in one 4 ms step: the 1 Hz filter's response to the velocity step,
    ``a_f(t) = 0.5 alpha / dt exp(-(t - t0) / tau)``, tau = 1 / (2 pi), must fall under
    1 m/s^2 before the 1 s count starts."""
    det = ArduCopterLandDetector()
    hover = 0.5
    det.update(_inputs(0.0, 0.5, vz=0.5), hover)
    det.update(_inputs(DT, 0.01, vz=0.5), hover)
    t = 2 * DT
    t0 = t
    while not det.landed:
        det.update(_inputs(t, 0.01, vz=0.0), hover)
        t += DT
    tau = 1.0 / (2.0 * math.pi)
    alpha = DT / (DT + tau)
    peak = 0.5 / DT * alpha
    settle = tau * math.log(peak / 1.0)
    assert t - DT - t0 == pytest.approx(settle + 1.0, abs=3 * DT)


def test_px4_resting_on_the_ground_at_high_thrust_is_in_the_air_and_disarm_is_refused() -> None:
    """The issue's case: on the ground with the motors near hover (a DEM 0.15 m too low), the
    physics has ground contact, PX4 does not call it landed and refuses the disarm."""
    loop = Loop(Flavour.PX4)
    loop.engage(0.3)
    loop.run(1.0, 0.45)
    assert loop.sim.state.on_ground
    assert not loop.ap.landed and loop.ap.landed_state == IN_AIR
    assert loop.ap.arm(loop.t, False, False) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert (mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed") in (
        loop.ap.pop_status_texts()
    )
    # Below the ground-contact threshold but above MPC_MANTHR_MIN + 0.01: ground contact,
    # still no disarm.
    loop.run(2.0, 0.2)
    assert loop.ap._px4_detector.ground_contact and not loop.ap.maybe_landed
    assert loop.ap.arm(loop.t, False, False) != ACCEPTED
    # At idle: maybe-landed one stage later (disarm allowed), landed after another.
    t_maybe = loop.until(lambda: loop.ap.maybe_landed, 5.0, 0.0)
    assert t_maybe == pytest.approx(STAGE_S, abs=3 * DT)
    t_landed = t_maybe + loop.until(lambda: loop.ap.landed, 5.0, 0.0)
    assert t_landed == pytest.approx(2 * STAGE_S, abs=4 * DT)
    assert loop.ap.landed_state == ON_GROUND
    # COM_DISARM_LAND (2 s) after the landing it disarms itself.
    t_disarm = t_landed + loop.until(lambda: not loop.ap.armed, 5.0, 0.0)
    assert t_disarm == pytest.approx(t_landed + 2.0, abs=2 * DT)
    assert any("landing detected" in text for _, text in loop.ap.pop_status_texts())


def test_px4_disarm_is_accepted_once_maybe_landed() -> None:
    loop = Loop(Flavour.PX4)
    loop.engage(0.3)
    loop.run(0.5, 0.6)  # lifts off
    loop.run(0.5, 0.0)
    loop.until(lambda: loop.sim.state.on_ground, 5.0, 0.0)
    loop.until(lambda: loop.ap.maybe_landed, 5.0, 0.0)
    assert not loop.ap.landed
    assert loop.ap.arm(loop.t, False, False) == ACCEPTED


def test_px4_falling_with_idle_thrust_is_not_landed() -> None:
    loop = Loop(Flavour.PX4, QuadState(position_ned_m=np.array([0.0, 0.0, -200.0])))
    loop.engage(0.5)
    loop.run(1.0, 0.5)
    for _ in range(round(2.0 / DT)):
        loop.step(0.02)
        assert not loop.ap.landed and not loop.sim.state.on_ground


def test_px4_land_mode_winds_the_thrust_down_and_disarms() -> None:
    """AUTO.LAND: after touchdown (v = 0) the PI descent law commands
    ``a_d = Kv v_land + Ki v_land (t - t0)``, so ``u(t) = (g - a_d(t)) hover / g`` reaches the
    ground-contact threshold at ``t_c``, the minimal one (climb-rate control) at ``t_m``;
    landed at ``max(t_c + T/3, t_m) + 2 T/3``, disarmed COM_DISARM_LAND later."""
    loop = Loop(Flavour.PX4, QuadState(position_ned_m=np.array([0.0, 0.0, -6.0]), thrust_norm=0.5))
    loop.ap.arm(loop.t, True, False)
    assert loop.ap.land() == ACCEPTED
    loop.run(4.0)
    assert loop.sim.state.velocity_ned_m_s[2] == pytest.approx(0.7, abs=0.03)
    assert loop.ap.landed_state == LANDING
    touchdown = loop.until(lambda: loop.sim.state.on_ground, 20.0)
    assert touchdown > 0.0 and loop.ap.landed_state == LANDING
    t0 = loop.t
    landed_after = loop.until(lambda: loop.ap.landed, 20.0)
    disarmed_after = landed_after + loop.until(lambda: not loop.ap.armed, 20.0)
    g, hover, v_land = GRAVITY_M_S2, 0.5, 0.7

    def when(u: float) -> float:
        return (g * (1.0 - u / hover) - VEL_P_1_S * v_land) / (LAND_VEL_I_1_S2 * v_land)

    t_c = when(PX4.thr_min + 0.3 * (hover - PX4.thr_min))
    t_m = when(PX4.thr_min + 0.1 * (hover - PX4.thr_min))
    expected = max(t_c + STAGE_S, t_m) + 2 * STAGE_S
    assert landed_after == pytest.approx(expected, abs=0.05)
    assert disarmed_after == pytest.approx(expected + 2.0, abs=0.05)
    assert loop.sim.state.position_ned_m[2] == 0.0 and loop.t > t0


def test_ardupilot_guided_on_the_ground_idles_until_a_positive_thrust() -> None:
    loop = Loop(Flavour.ARDUPILOT, hover_thrust=0.35)
    assert loop.ap.param_set("GUID_OPTIONS", 8.0)
    loop.engage(0.0)
    loop.run(1.0, 0.0)
    assert loop.ap.landed and loop.ap.update(loop.t, loop.sim.state).thrust_norm == 0.0
    loop.step(0.4)
    assert not loop.ap.landed  # a positive thrust is a take-off
    loop.run(1.0, 0.4)
    assert not loop.sim.state.on_ground
    loop.run(1.5, 0.2)  # comes down
    loop.until(lambda: loop.sim.state.on_ground, 10.0, 0.2)
    loop.run(3.0, 0.2)
    assert not loop.ap.landed  # 0.2 > 0.125 * 0.35: not at the lower limit
    assert loop.ap.arm(loop.t, False, False) == mavlink.MAV_RESULT_FAILED
    assert loop.until(lambda: loop.ap.landed, 5.0, 0.0) == pytest.approx(1.0, abs=2 * DT)
    assert loop.ap.arm(loop.t, False, False) == ACCEPTED


def test_hover_thrust_parameters_are_the_vehicles_and_move_the_thresholds() -> None:
    px4 = Loop(Flavour.PX4, hover_thrust=0.6)
    assert px4.ap.param_values()["MPC_THR_HOVER"] == pytest.approx(0.6)
    ardupilot = Loop(Flavour.ARDUPILOT, hover_thrust=0.35)
    assert ardupilot.ap.param_values()["MOT_THST_HOVER"] == pytest.approx(0.35)
    # ground contact at u <= 0.12 + 0.3 (hover - 0.12): 0.264 at 0.6, 0.174 at 0.3
    px4.engage(0.3)
    px4.run(2.0, 0.2)
    assert px4.ap.maybe_landed is False and px4._ground_contact() is True
    assert px4.ap.param_set("MPC_THR_HOVER", 0.3)
    px4.run(0.1, 0.2)
    assert px4._ground_contact() is False
