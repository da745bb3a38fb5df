"""The flavour-specific MAVLink of PX4 and ArduPilot, and telemetry as the director sees it.

* Modes: PX4 ``custom_mode`` holds the main mode in bits 16-23 and the sub mode in bits 24-31
  (OFFBOARD = main 6; AUTO.LOITER = main 4, sub 3); MAV_CMD_DO_SET_MODE takes them as param2 and
  param3. ArduCopter's modes are plain numbers (GUIDED 4, LOITER 5), param2 of DO_SET_MODE.
* :func:`request_command`: a director :class:`~mission_service.core.vehicle.VehicleRequest` as
  the COMMAND_LONG (command, params) the flavour understands.
* :func:`vehicle_sample` and :func:`autopilot_status`: the link's newest
  :class:`~mission_service.adapters.autopilot_link.Telemetry` as the director's values, in the
  world frame (the only NED -> ENU step is :mod:`mission_service.adapters.frames`).
"""

from __future__ import annotations

import math
from dataclasses import replace

from pymavlink.dialects.v20 import common as mavlink2

from mission_service.adapters.autopilot_link import Telemetry
from mission_service.adapters.frames import (
    local_ned_to_world_enu,
    ned_to_enu,
    quat_ned_frd_to_enu_flu,
)
from mission_service.adapters.geodesy import GeoFrame
from mission_service.core.vehicle import (
    AutopilotStatus,
    LandedState,
    RequestKind,
    RequestOutcome,
    VehicleSample,
)
from mission_service.types import AttitudeRateSetpoint, FloatArray

PX4_MAIN_MODE_OFFBOARD = 6
PX4_MAIN_MODE_AUTO = 4
PX4_SUB_MODE_LOITER = 3
ARDUPILOT_MODE_GUIDED = 4
ARDUPILOT_MODE_LOITER = 5
_CUSTOM = float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)


def in_control_mode(flavour: str, custom_mode: int) -> bool:
    """True in the mode that follows our setpoints (PX4 OFFBOARD, ArduPilot GUIDED)."""
    if flavour == "ardupilot":
        return custom_mode == ARDUPILOT_MODE_GUIDED
    return (custom_mode >> 16) & 0xFF == PX4_MAIN_MODE_OFFBOARD


def request_command(flavour: str, kind: RequestKind) -> tuple[int, tuple[float, ...]]:
    """The COMMAND_LONG ``(command, params)`` of a request for this flavour."""
    ardupilot = flavour == "ardupilot"
    if kind is RequestKind.CONTROL_MODE:
        params = (
            (_CUSTOM, float(ARDUPILOT_MODE_GUIDED))
            if ardupilot
            else (_CUSTOM, float(PX4_MAIN_MODE_OFFBOARD), 0.0)
        )
        return mavlink2.MAV_CMD_DO_SET_MODE, params
    if kind is RequestKind.HOLD_MODE:
        params = (
            (_CUSTOM, float(ARDUPILOT_MODE_LOITER))
            if ardupilot
            else (_CUSTOM, float(PX4_MAIN_MODE_AUTO), float(PX4_SUB_MODE_LOITER))
        )
        return mavlink2.MAV_CMD_DO_SET_MODE, params
    if kind is RequestKind.ARM:
        return mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,)
    if kind is RequestKind.DISARM:
        return mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,)
    return mavlink2.MAV_CMD_NAV_LAND, ()


ARDUPILOT_BOOST_MIN_COS = 0.1
"""ArduCopter's angle boost divides by ``cos(tilt)`` held to at least this."""


def compensate_angle_boost(
    flavour: str, sp: AttitudeRateSetpoint, attitude_q: FloatArray | None
) -> AttitudeRateSetpoint:
    """The setpoint to send so that the collective thrust that acts is ``sp.thrust_norm``.

    ArduCopter in GUIDED with attitude or rate targets boosts the thrust by ``1 / cos(tilt)``
    (``AC_AttitudeControl_Multi::get_throttle_boosted``, ``cos`` held to at least 0.1; for rate
    targets the target tilt is the vehicle's own), while the service's thrust already is the
    collective one (eq. 2.3): send ``u cos(tilt)`` instead, with ``cos(tilt) = 1 - 2 (x^2 + y^2)``
    of the attitude quaternion. PX4 applies no boost to SET_ATTITUDE_TARGET thrust.
    """
    if flavour != "ardupilot":
        return sp
    q = attitude_q if attitude_q is not None else sp.attitude_q
    cos_tilt = 1.0 - 2.0 * (float(q[1]) ** 2 + float(q[2]) ** 2)
    scale = min(max(cos_tilt, ARDUPILOT_BOOST_MIN_COS), 1.0)
    return replace(sp, thrust_norm=sp.thrust_norm * scale)


def outcome(result: int | None) -> RequestOutcome:
    """A COMMAND_ACK result as the director's outcome (None: no ACK)."""
    if result is None:
        return RequestOutcome.NO_ANSWER
    if result == mavlink2.MAV_RESULT_ACCEPTED:
        return RequestOutcome.ACCEPTED
    return RequestOutcome.REFUSED


def vehicle_sample(tel: Telemetry, now_s: float, home_world_m: FloatArray) -> VehicleSample | None:
    """The newest position (world ENU) and attitude (ENU/FLU) with their ages, or None."""
    if tel.position_ned_m is None or tel.velocity_ned_m_s is None:
        return None
    q = tel.attitude_q_ned_frd
    attitude = None
    if q is not None:
        attitude = quat_ned_frd_to_enu_flu(q)
        if attitude[0] < 0.0:
            attitude = -attitude
    return VehicleSample(
        position_m=local_ned_to_world_enu(tel.position_ned_m, home_world_m),
        velocity_m_s=ned_to_enu(tel.velocity_ned_m_s),
        age_s=now_s - tel.position_rx_s,
        sample_id=tel.position_boot_ms,
        attitude_q=attitude,
        attitude_age_s=now_s - tel.attitude_rx_s if q is not None else math.inf,
    )


class PositionCheck:
    """GLOBAL_POSITION_INT against LOCAL_POSITION_NED placed on WGS84: the local position in
    the world (through ``home``) and the global fix in the world (through ``geo``), their
    horizontal distance; computed once per new fix."""

    def __init__(self, geo: GeoFrame, home_world_m: FloatArray) -> None:
        self.geo = geo
        self.home_world_m = home_world_m
        self._last: tuple[int, float | None] = (-2, None)

    def __call__(self, tel: Telemetry) -> float | None:
        fix, local = tel.global_position, tel.position_ned_m
        if fix is None or local is None:
            return None
        if self._last[0] == tel.global_position_boot_ms:
            return self._last[1]
        x, y = self.geo.to_world(fix[0], fix[1])
        p = local_ned_to_world_enu(local, self.home_world_m)
        distance = math.hypot(float(x) - float(p[0]), float(y) - float(p[1]))
        self._last = (tel.global_position_boot_ms, distance)
        return distance


def autopilot_status(
    tel: Telemetry, now_s: float, flavour: str, check: PositionCheck | None = None
) -> AutopilotStatus | None:
    """Armed, mode, landed state and reboots from the newest HEARTBEAT (None before one), and
    the global/local cross-check where the world is georeferenced."""
    if not math.isfinite(tel.heartbeat_rx_s):
        return None
    try:
        landed = LandedState(tel.landed_state)
    except ValueError:
        landed = LandedState.UNDEFINED
    return AutopilotStatus(
        armed=tel.armed,
        in_control_mode=in_control_mode(flavour, tel.custom_mode),
        heartbeat_age_s=now_s - tel.heartbeat_rx_s,
        landed_state=landed,
        reboots=tel.reboots,
        custom_mode=tel.custom_mode,
        position_disagreement_m=None if check is None else check(tel),
    )
