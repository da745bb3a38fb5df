"""The autopilot state machine and its controllers, closed-loop with the physics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink
from scipy.spatial.transform import Rotation

from sitl_stub.autopilot import (
    Autopilot,
    AutopilotConfig,
    Behaviour,
    Flavour,
    StreamSchedule,
    ardupilot_angle_boost,
    attitude_thrust_from_accel,
    find_mode,
    parse_attitude_target,
    px4_custom_mode,
    quat_from_matrix,
)
from sitl_stub.dynamics import QuadState, Simulator
from sitl_stub.params import GRAVITY_M_S2, VehicleParams

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
OFFBOARD = px4_custom_mode(6)
DT = 0.004
LEVEL_Q = np.array([1.0, 0.0, 0.0, 0.0])
HOVER_RATES = np.zeros(3)


def _airborne(down_m: float, velocity: tuple[float, float, float] = (0, 0, 0)) -> QuadState:
    return QuadState(
        position_ned_m=np.array([0.0, 0.0, down_m]),
        velocity_ned_m_s=np.array(velocity, dtype=np.float64),
        thrust_norm=0.5,
    )


class Loop:
    """Autopilot + physics at 250 Hz, optionally streaming a hover rate setpoint."""

    def __init__(self, flavour: Flavour, state: QuadState, **config: float) -> None:
        self.params = VehicleParams(hover_thrust=0.5, drag_1_s=0.0)
        self.sim = Simulator(self.params, state=state)
        self.ap = Autopilot(AutopilotConfig(flavour=flavour, **config), self.params)
        self.ap.update(0.0, self.sim.state)

    @property
    def t(self) -> float:
        return self.sim.t_s

    def run(self, seconds: float, *, stream_hz: float = 0.0, thrust: float = 0.5) -> None:
        n = round(seconds / DT)
        every = round(1.0 / (stream_hz * DT)) if stream_hz else 0
        for k in range(n):
            if every and k % every == 0:
                self.ap.attitude_target(self.t, 128, LEVEL_Q, HOVER_RATES, thrust)
            control = self.ap.update(self.t, self.sim.state)
            self.sim.step(control.thrust_norm, control.body_rates_frd_rad_s, DT)


def test_px4_custom_mode_layout() -> None:
    assert px4_custom_mode(4, 6) == 0x06040000
    mode = find_mode(Flavour.PX4, 0x06040000)
    assert mode is not None and mode.name == "AUTO.LAND" and mode.behaviour is Behaviour.LAND
    offboard = find_mode(Flavour.PX4, OFFBOARD | (5 << 24))
    assert offboard is not None and offboard.name == "OFFBOARD"
    assert find_mode(Flavour.PX4, px4_custom_mode(4, 2)) is None
    guided = find_mode(Flavour.ARDUPILOT, 4)
    assert guided is not None and guided.behaviour is Behaviour.EXTERNAL


def test_offboard_needs_a_stream_of_at_least_2_hz_for_a_second() -> None:
    loop = Loop(Flavour.PX4, QuadState())
    assert loop.ap.set_mode(loop.t, CUSTOM, OFFBOARD) == REJECTED
    loop.run(0.6, stream_hz=10)
    assert loop.ap.set_mode(loop.t, CUSTOM, OFFBOARD) == REJECTED
    loop.run(0.6, stream_hz=10)
    assert loop.ap.set_mode(loop.t, 0, OFFBOARD) == REJECTED  # no custom-mode flag
    assert loop.ap.set_mode(loop.t, CUSTOM, OFFBOARD) == ACCEPTED
    assert loop.ap.mode.name == "OFFBOARD"


def test_offboard_refused_for_a_stream_slower_than_2_hz() -> None:
    loop = Loop(Flavour.PX4, QuadState())
    loop.run(3.0, stream_hz=1.25)
    assert not loop.ap.stream_valid(loop.t)
    assert loop.ap.set_mode(loop.t, CUSTOM, OFFBOARD) == REJECTED


def test_offboard_loss_switches_to_land_with_a_statustext() -> None:
    loop = Loop(Flavour.PX4, _airborne(-10.0), offboard_loss_s=1.0)
    assert loop.ap.arm(loop.t, True, False) == ACCEPTED  # holds while the stream builds up
    loop.run(1.2, stream_hz=50)
    assert loop.ap.set_mode(loop.t, CUSTOM, OFFBOARD) == ACCEPTED
    loop.run(0.5, stream_hz=50)
    loop.ap.pop_status_texts()
    assert loop.ap.setpoint is not None
    last = loop.ap.setpoint.t_s
    while loop.ap.mode.name == "OFFBOARD" and loop.t < last + 3.0:
        loop.run(DT)
    # update() at t sees the loss once t - last > 1.0; run(DT) returns one step later.
    assert 1.0 < loop.t - DT - last <= 1.0 + DT + 1e-9
    assert loop.ap.mode.name == "AUTO.LAND"
    texts = loop.ap.pop_status_texts()
    assert any("offboard" in text.lower() for _, text in texts)
    loop.run(2.0)
    assert loop.sim.state.velocity_ned_m_s[2] > 0.5  # descending


def test_arming_and_disarming_rules() -> None:
    loop = Loop(Flavour.PX4, QuadState())
    assert loop.ap.arm(loop.t, True, False) == ACCEPTED and loop.ap.armed
    loop.run(0.5)
    assert loop.ap.arm(loop.t, False, False) == ACCEPTED and not loop.ap.armed
    air = Loop(Flavour.PX4, _airborne(-10.0))
    assert air.ap.arm(air.t, True, False) == ACCEPTED
    air.run(0.2)
    assert air.ap.arm(air.t, False, False) == REJECTED and air.ap.armed
    assert air.ap.arm(air.t, False, True) == ACCEPTED and not air.ap.armed


def test_arming_in_offboard_needs_the_stream() -> None:
    loop = Loop(Flavour.PX4, QuadState())
    loop.run(1.2, stream_hz=20)
    assert loop.ap.set_mode(loop.t, CUSTOM, OFFBOARD) == ACCEPTED
    assert loop.ap.arm(loop.t, True, False) == ACCEPTED


def test_hold_returns_to_where_the_hold_began() -> None:
    loop = Loop(Flavour.PX4, _airborne(-10.0, velocity=(2.0, -1.0, 0.5)))
    loop.ap.arm(loop.t, True, False)
    loop.run(12.0)
    # The hold point is the position at the first update (t = 0): (0, 0, -10).
    np.testing.assert_allclose(loop.sim.state.position_ned_m, [0.0, 0.0, -10.0], atol=0.05)
    assert np.linalg.norm(loop.sim.state.velocity_ned_m_s) < 0.05


def test_preflight_auto_disarm() -> None:
    loop = Loop(Flavour.PX4, QuadState())
    loop.ap.arm(loop.t, True, False)
    loop.run(9.9)
    assert loop.ap.armed
    loop.run(0.2)
    assert not loop.ap.armed


def test_attitude_setpoint_is_tracked() -> None:
    loop = Loop(Flavour.PX4, _airborne(-50.0))
    target = Rotation.from_euler("ZYX", [0.4, 0.1, -0.15])
    q_sp = np.roll(target.as_quat(), 1)
    for _ in range(300):
        loop.ap.attitude_target(loop.t, 7, q_sp, np.zeros(3), 0.5)
        loop.run(DT)
    loop.ap.set_mode(loop.t, CUSTOM, OFFBOARD)
    loop.ap.arm(loop.t, True, False)
    for _ in range(250):
        loop.ap.attitude_target(loop.t, 7, q_sp, np.zeros(3), 0.5)
        loop.run(DT)
    got = Rotation.from_quat(np.roll(loop.sim.state.attitude_q, -1))
    assert (got.inv() * target).magnitude() < math.radians(0.5)


def test_rates_setpoint_is_passed_through() -> None:
    loop = Loop(Flavour.PX4, _airborne(-50.0))
    loop.run(1.1, stream_hz=50)
    loop.ap.set_mode(loop.t, CUSTOM, OFFBOARD)
    loop.ap.arm(loop.t, True, False)
    loop.ap.attitude_target(loop.t, 128 | 4, LEVEL_Q, np.array([0.3, -0.2, 0.9]), 0.6)
    control = loop.ap.update(loop.t, loop.sim.state)
    np.testing.assert_array_equal(control.body_rates_frd_rad_s, [0.3, -0.2, 0.0])
    assert control.thrust_norm == 0.6 and control.type_mask == 128


@pytest.mark.parametrize(
    ("mask", "q", "thrust"),
    [
        (64 | 128, LEVEL_Q, 0.5),
        (128 | 7, LEVEL_Q, 0.5),
        (7, np.zeros(4), 0.5),
        (128, np.array([math.nan, 0, 0, 0]), 0.5),
        (128, LEVEL_Q, 1.5),
    ],
)
def test_refused_setpoints_are_ignored_and_counted(mask: int, q: np.ndarray, thrust: float) -> None:
    assert parse_attitude_target(0.0, mask, q, np.zeros(3), thrust) is None
    ap = Autopilot(AutopilotConfig(), VehicleParams())
    assert not ap.attitude_target(0.0, mask, q, np.ones(3), thrust)
    assert ap.refused_setpoints == 1 and ap.setpoint is None


def test_ardupilot_guided_thrust_is_a_climb_rate_unless_guid_options_bit_3() -> None:
    loop = Loop(Flavour.ARDUPILOT, _airborne(-20.0))
    assert loop.ap.set_mode(loop.t, CUSTOM, 4) == ACCEPTED
    assert loop.ap.arm(loop.t, True, False) == ACCEPTED
    loop.run(3.0, stream_hz=20, thrust=0.5)
    assert abs(loop.sim.state.velocity_ned_m_s[2]) < 0.02
    loop.run(3.0, stream_hz=20, thrust=1.0)
    assert loop.sim.state.velocity_ned_m_s[2] == pytest.approx(-2.5, abs=0.05)
    assert loop.ap.param_set("GUID_OPTIONS", 8.0)
    loop.ap.attitude_target(loop.t, 128, LEVEL_Q, HOVER_RATES, 0.73)
    assert loop.ap.update(loop.t, loop.sim.state).thrust_norm == 0.73


def test_ardupilot_guided_timeout_levels_holds_altitude_and_drifts_with_the_wind() -> None:
    """After GUID_TIMEOUT (3 s) without targets ArduCopter levels and holds its altitude, not
    its position: with wind ``w`` and linear drag ``k`` the horizontal velocity is
    ``v(t) = w + (v0 - w) exp(-k (t - t0))``. PX4 holds its position instead."""
    k, wind = 0.4, np.array([1.5, -0.5, 0.0])
    params = VehicleParams(hover_thrust=0.5, drag_1_s=k, wind_ned_m_s=(1.5, -0.5, 0.0))
    sim = Simulator(params, state=_airborne(-20.0))
    ap = Autopilot(AutopilotConfig(flavour=Flavour.ARDUPILOT), params)
    assert ap.param_values()["GUID_TIMEOUT"] == 3.0
    assert ap.set_mode(0.0, CUSTOM, 4) == ACCEPTED and ap.arm(0.0, True, False) == ACCEPTED
    tilt = np.roll(Rotation.from_euler("y", -0.2).as_quat(), 1)  # nose down: accelerate north
    last_target = 0.0
    for k_step in range(round(4.0 / DT)):
        if k_step * DT < 1.0:
            last_target = sim.t_s
            ap.attitude_target(sim.t_s, 7, tilt, np.zeros(3), 0.5)
        control = ap.update(sim.t_s, sim.state)
        sim.step(control.thrust_norm, control.body_rates_frd_rad_s, DT)
    assert sim.t_s - last_target > 3.0  # timed out
    t0, v0 = sim.t_s, sim.state.velocity_ned_m_s.copy()
    d0 = float(sim.state.position_ned_m[2])
    for _ in range(round(6.0 / DT)):
        control = ap.update(sim.t_s, sim.state)
        sim.step(control.thrust_norm, control.body_rates_frd_rad_s, DT)
    assert ap.mode.name == "GUIDED"
    level = Rotation.from_quat(np.roll(sim.state.attitude_q, -1)).as_euler("ZYX")
    assert abs(level[1]) < 0.01 and abs(level[2]) < 0.01
    expected = wind + (v0 - wind) * math.exp(-k * (sim.t_s - t0))
    np.testing.assert_allclose(sim.state.velocity_ned_m_s[:2], expected[:2], atol=0.05)
    assert abs(sim.state.position_ned_m[2] - d0) < 0.2


def test_ardupilot_angle_boost_makes_thrust_hold_altitude_when_tilted() -> None:
    """GUIDED with GUID_OPTIONS bit 3: ArduCopter divides the thrust by cos(target tilt)
    (``get_throttle_boosted``), so a 30 deg tilt at hover thrust holds altitude and accelerates
    at ``g tan 30``; PX4 passes the thrust through and sinks at ``g (cos 30 - 1)``."""
    tilt = math.radians(30.0)
    q = np.roll(Rotation.from_euler("x", tilt).as_quat(), 1)
    for flavour, a_down in (
        (Flavour.ARDUPILOT, 0.0),
        (Flavour.PX4, GRAVITY_M_S2 * (1 - math.cos(tilt))),
    ):
        params = VehicleParams(hover_thrust=0.5, drag_1_s=0.0, tau_thrust_s=0.001)
        state = QuadState(
            position_ned_m=np.array([0.0, 0.0, -50.0]),
            attitude_q=q,
            thrust_norm=0.5 / math.cos(tilt) if flavour is Flavour.ARDUPILOT else 0.5,
        )
        sim = Simulator(params, state=state)
        ap = Autopilot(AutopilotConfig(flavour=flavour), params)
        ap.param_set("GUID_OPTIONS", 8.0)
        mode = 4 if flavour is Flavour.ARDUPILOT else OFFBOARD
        ap.set_mode(-2.0, CUSTOM, mode)  # ArduPilot takes targets in GUIDED only
        for t in np.arange(-1.2, 0.0, 0.02):  # PX4: OFFBOARD after a second of setpoints
            ap.attitude_target(float(t), 7, q, np.zeros(3), 0.5)
        assert ap.set_mode(0.0, CUSTOM, mode) == ACCEPTED
        assert ap.arm(0.0, True, True) == ACCEPTED
        v0 = sim.state.velocity_ned_m_s.copy()
        for _ in range(250):  # 1 s
            ap.attitude_target(sim.t_s, 7, q, np.zeros(3), 0.5)
            control = ap.update(sim.t_s, sim.state)
            sim.step(control.thrust_norm, control.body_rates_frd_rad_s, DT)
        dv = (sim.state.velocity_ned_m_s - v0) / sim.t_s
        assert dv[2] == pytest.approx(a_down, abs=0.02), flavour
        if flavour is Flavour.ARDUPILOT:
            assert dv[1] == pytest.approx(GRAVITY_M_S2 * math.tan(tilt), abs=0.02)


def test_ardupilot_angle_boost_formula_limits() -> None:
    """``u clip(10 cos tilt, 0, 1) / clip(cos tilt_target, 0.1, 1)``, held to [0, 1]."""

    def q_tilt(deg: float) -> np.ndarray:
        return np.roll(Rotation.from_euler("x", math.radians(deg)).as_quat(), 1)

    assert ardupilot_angle_boost(0.4, LEVEL_Q, LEVEL_Q) == pytest.approx(0.4)
    assert ardupilot_angle_boost(0.4, q_tilt(60), q_tilt(60)) == pytest.approx(0.8)
    assert ardupilot_angle_boost(0.9, q_tilt(60), q_tilt(60)) == 1.0
    # beyond 84 deg the boost fades out; the target's cosine is held to 0.1
    assert ardupilot_angle_boost(0.05, q_tilt(87), q_tilt(87)) == pytest.approx(
        0.05 * 10 * math.cos(math.radians(87)) / 0.1
    )
    assert ardupilot_angle_boost(0.5, q_tilt(120), q_tilt(120)) == 0.0


def test_stream_schedule_rates() -> None:
    hb = mavlink.MAVLINK_MSG_ID_HEARTBEAT
    pos = mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    schedule = StreamSchedule({hb: 1.0, pos: 1.0 / 30.0})
    assert not schedule.set_interval(mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, 1e5)
    assert schedule.set_interval(pos, 100_000)
    counts = {hb: 0, pos: 0}
    for k in range(5000):  # 10 s at 2 ms
        for msg_id in schedule.due(k * 0.002):
            counts[msg_id] += 1
    assert counts == {hb: 10, pos: 100}
    assert schedule.set_interval(pos, -1) and schedule.interval_s(pos) is None
    assert not schedule.due(20.0).count(pos)
    assert schedule.set_interval(pos, 0) and schedule.interval_s(pos) == pytest.approx(1 / 30)


def test_quat_from_matrix_matches_scipy() -> None:
    for rot in Rotation.random(50, random_state=1):
        q = quat_from_matrix(rot.as_matrix())
        expected = np.roll(rot.as_quat(), 1)
        expected *= np.sign(expected[0])
        np.testing.assert_allclose(q, expected, atol=1e-12)


def test_attitude_thrust_from_accel_reproduces_the_acceleration() -> None:
    params = VehicleParams(hover_thrust=0.4)
    accel = np.array([1.5, -2.0, -1.0])
    q, u = attitude_thrust_from_accel(accel, 0.7, params)
    rot = Rotation.from_quat(np.roll(q, -1))
    body_x, body_z = rot.apply([1.0, 0.0, 0.0]), rot.apply([0.0, 0.0, 1.0])
    specific_force = -body_z * u * GRAVITY_M_S2 / params.hover_thrust
    np.testing.assert_allclose(specific_force + np.array([0, 0, GRAVITY_M_S2]), accel, atol=1e-12)
    heading = np.array([math.cos(0.7), math.sin(0.7), 0.0])
    assert abs(np.dot(body_x, np.cross(heading, body_z))) < 1e-12  # nose in the heading plane
    assert np.dot(body_x, heading) > 0.9
