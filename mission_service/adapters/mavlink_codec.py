"""MAVLink 2 messages <-> the project's frames (common dialect, no global dialect state).

Build messages with a ``mavlink2.MAVLink(file_like, srcSystem, srcComponent)`` instance of
``pymavlink.dialects.v20.common``; every frame change goes through :mod:`.frames`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from pymavlink.dialects.v20 import common as mavlink2

from mission_service.adapters.frames import (
    flu_to_frd,
    local_ned_to_world_enu,
    ned_to_enu,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
)
from mission_service.types import AttitudeRateSetpoint, FloatArray

RATES_AND_THRUST_TYPE_MASK = mavlink2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
"""128: ignore the attitude; fly the body rates and the normalised thrust."""


def set_attitude_target_rates(
    mav: mavlink2.MAVLink,
    time_boot_ms: int,
    target_system: int,
    target_component: int,
    sp: AttitudeRateSetpoint,
) -> mavlink2.MAVLink_set_attitude_target_message:
    """SET_ATTITUDE_TARGET with FRD body rates and thrust in [0, 1] (type_mask 128).

    The quaternion field carries the desired attitude as FRD -> NED for autopilots that log it.
    """
    q_ned_frd = quat_enu_flu_to_ned_frd(sp.attitude_q)
    if q_ned_frd[0] < 0.0:
        q_ned_frd = -q_ned_frd
    roll, pitch, yaw = flu_to_frd(sp.body_rates_rad_s)
    return mav.set_attitude_target_encode(
        time_boot_ms,
        target_system,
        target_component,
        RATES_AND_THRUST_TYPE_MASK,
        [float(c) for c in q_ned_frd],
        float(roll),
        float(pitch),
        float(yaw),
        min(max(float(sp.thrust_norm), 0.0), 1.0),
    )


def local_position_ned_to_enu(
    msg: mavlink2.MAVLink_local_position_ned_message, home_world_enu: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """World ENU ``(position_m, velocity_m_s)`` of LOCAL_POSITION_NED, origin at ``home``."""
    position = local_ned_to_world_enu([msg.x, msg.y, msg.z], home_world_enu)
    velocity = ned_to_enu([msg.vx, msg.vy, msg.vz])
    return position, velocity


def attitude_quaternion_to_enu_flu(msg: mavlink2.MAVLink_attitude_quaternion_message) -> FloatArray:
    """``q_ENU_FLU`` (w >= 0) of ATTITUDE_QUATERNION (whose q1..q4 rotate FRD into NED)."""
    q = quat_ned_frd_to_enu_flu(np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=np.float64))
    return -q if q[0] < 0.0 else q
