"""MAVLink codec: encode, send through bytes to a separate parser, decode, compare physically."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2
from scipy.spatial.transform import Rotation

from mission_service.adapters import frames
from mission_service.adapters.mavlink_codec import (
    attitude_quaternion_to_enu_flu,
    local_position_ned_to_enu,
    set_attitude_target_rates,
)
from mission_service.core.flatness import FlatnessParams, attitude_rate_setpoint
from mission_service.types import GRAVITY_M_S2, AttitudeRateSetpoint

PARAMS = FlatnessParams(
    hover_thrust=0.45, f_min_m_s2=5.0, f_max_m_s2=GRAVITY_M_S2 / 0.45, omega_max_rad_s=20.0
)
WIRE_ATOL = 1e-6  # float32 on the wire


def _through_the_wire(msg: mavlink2.MAVLink_message) -> mavlink2.MAVLink_message:
    """Pack with a sender, parse the bytes with an independent receiver (system 1 vs 255)."""
    sender = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    receiver = mavlink2.MAVLink(None, srcSystem=255, srcComponent=0)
    parsed = receiver.parse_buffer(msg.pack(sender))
    assert parsed is not None and len(parsed) == 1
    out = parsed[0]
    assert out.get_srcSystem() == 1 and out.get_srcComponent() == 191
    return out


def _encode(sp: AttitudeRateSetpoint) -> mavlink2.MAVLink_set_attitude_target_message:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    msg = set_attitude_target_rates(mav, 123456, 1, 1, sp)
    decoded = _through_the_wire(msg)
    assert decoded.get_type() == "SET_ATTITUDE_TARGET"
    return decoded


def _ned_frd(msg: mavlink2.MAVLink_set_attitude_target_message) -> Rotation:
    w, x, y, z = msg.q
    return Rotation.from_quat([x, y, z, w])


def test_set_attitude_target_header_and_mask() -> None:
    sp = attitude_rate_setpoint(PARAMS, np.zeros(3), np.zeros(3), 0.0, 0.0)
    msg = _encode(sp)
    assert (msg.time_boot_ms, msg.target_system, msg.target_component) == (123456, 1, 1)
    assert msg.type_mask == 128
    assert msg.thrust == pytest.approx(0.45, abs=WIRE_ATOL)


def test_hover_thrust_points_up_and_nose_east_is_yaw_90_in_ned() -> None:
    """ENU yaw 0 (nose east), level: thrust (-z FRD) is NED up, PX4 yaw is +90 deg."""
    msg = _encode(attitude_rate_setpoint(PARAMS, np.zeros(3), np.zeros(3), 0.0, 0.0))
    att = _ned_frd(msg)
    np.testing.assert_allclose(att.apply([0.0, 0.0, -1.0]), [0.0, 0.0, -1.0], atol=WIRE_ATOL)
    np.testing.assert_allclose(att.apply([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], atol=WIRE_ATOL)
    assert math.degrees(att.as_euler("ZYX")[0]) == pytest.approx(90.0, abs=1e-4)


def test_tilted_setpoint_thrust_vector_survives_the_wire() -> None:
    """a = (3 east, -2 north, 1 up): thrust f * body-up in NED equals enu_to_ned(a + g e_z)."""
    a = np.array([3.0, -2.0, 1.0])
    sp = attitude_rate_setpoint(PARAMS, a, np.array([1.0, 0.5, -0.3]), 0.7, 0.4)
    msg = _encode(sp)
    thrust_ned = _ned_frd(msg).apply([0.0, 0.0, -1.0]) * sp.thrust_m_s2
    expected_ned = np.array([-2.0, 3.0, -(1.0 + GRAVITY_M_S2)])
    np.testing.assert_allclose(thrust_ned, expected_ned, atol=1e-5)
    back = frames.quat_ned_frd_to_enu_flu(np.array(msg.q))
    assert abs(float(np.dot(back, sp.attitude_q))) == pytest.approx(1.0, abs=1e-6)
    rates = np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate])
    np.testing.assert_allclose(frames.frd_to_flu(rates), sp.body_rates_rad_s, atol=WIRE_ATOL)
    assert msg.thrust == pytest.approx(sp.thrust_m_s2 / GRAVITY_M_S2 * 0.45, abs=WIRE_ATOL)


@pytest.mark.parametrize(
    ("rates_flu", "rates_frd"),
    [
        ((0.5, 0.0, 0.0), (0.5, 0.0, 0.0)),  # roll: same axis, same sense
        ((0.0, 0.5, 0.0), (0.0, -0.5, 0.0)),  # FLU +q = nose down = FRD -q
        ((0.0, 0.0, 0.5), (0.0, 0.0, -0.5)),  # FLU +r = left turn = FRD -r
    ],
    ids=["roll", "pitch", "yaw"],
)
def test_body_rates_on_the_wire_are_frd(
    rates_flu: tuple[float, float, float], rates_frd: tuple[float, float, float]
) -> None:
    sp = AttitudeRateSetpoint(0.5, np.array([1.0, 0.0, 0.0, 0.0]), np.array(rates_flu), 9.8)
    msg = _encode(sp)
    wire = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
    np.testing.assert_allclose(wire, rates_frd, atol=WIRE_ATOL)


@pytest.mark.parametrize(("thrust_norm", "wire"), [(1.4, 1.0), (-0.2, 0.0), (0.37, 0.37)])
def test_thrust_on_the_wire_is_clipped_to_unit_interval(thrust_norm: float, wire: float) -> None:
    sp = AttitudeRateSetpoint(thrust_norm, np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3), 9.8)
    assert _encode(sp).thrust == pytest.approx(wire, abs=WIRE_ATOL)


def test_local_position_ned_decodes_to_world_enu_with_home_offset() -> None:
    """2 m north, 1 m west, 4 m above home (20, 30) on ground 5.5 m; climbing at 1 m/s, east 2."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    msg = _through_the_wire(mav.local_position_ned_encode(1000, 2.0, -1.0, -4.0, 0.0, 2.0, -1.0))
    position, velocity = local_position_ned_to_enu(msg, np.array([20.0, 30.0, 5.5]))
    np.testing.assert_allclose(position, [19.0, 32.0, 9.5], atol=WIRE_ATOL)
    np.testing.assert_allclose(velocity, [2.0, 0.0, 1.0], atol=WIRE_ATOL)


@pytest.mark.parametrize(
    ("yaw_pitch_roll_ned_deg", "nose_enu", "up_enu"),
    [
        ((90.0, 0.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),  # nose east, level
        ((0.0, 30.0, 0.0), (0.0, 0.866025, 0.5), (0.0, -0.5, 0.866025)),  # north, nose up 30
        ((0.0, 0.0, 30.0), (0.0, 1.0, 0.0), (0.5, 0.0, 0.866025)),  # north, right wing down
    ],
    ids=["east", "pitch_up", "roll_right"],
)
def test_attitude_quaternion_decodes_to_the_physical_attitude(
    yaw_pitch_roll_ned_deg: tuple[float, float, float],
    nose_enu: tuple[float, float, float],
    up_enu: tuple[float, float, float],
) -> None:
    """Roll right wing down (PX4 +roll) tilts the body-up axis towards the right (east here)."""
    x, y, z, w = Rotation.from_euler("ZYX", yaw_pitch_roll_ned_deg, degrees=True).as_quat()
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    msg = _through_the_wire(mav.attitude_quaternion_encode(5, w, x, y, z, 0.1, 0.2, 0.3))
    q = attitude_quaternion_to_enu_flu(msg)
    assert q[0] >= 0.0
    assert float(np.linalg.norm(q)) == pytest.approx(1.0, abs=1e-6)
    att = Rotation.from_quat(q[[1, 2, 3, 0]])
    np.testing.assert_allclose(att.apply([1.0, 0.0, 0.0]), nose_enu, atol=1e-5)
    np.testing.assert_allclose(att.apply([0.0, 0.0, 1.0]), up_enu, atol=1e-5)
