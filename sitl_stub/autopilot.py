"""A PX4-like (or ArduPilot-like) autopilot as a pure state machine: no I/O, no clock reads.

The MAVLink side (:mod:`sitl_stub.link`) decodes messages into the calls below, passes the sim
time ``t_s`` of every event, and encodes what :meth:`Autopilot.update` and the telemetry schedule
return. Modes (PX4 ``custom_mode``: main mode in bits 16-23, sub mode in bits 24-31; ArduPilot:
copter mode numbers) map to three behaviours:

- HOLD (PX4 POSCTL, AUTO.LOITER; ArduPilot STABILIZE, LOITER): airborne, a cascaded position
  controller holds the point where the hold began (``v_sp = Kp (p_hold - p)``,
  ``a_sp = Kv (v_sp - v)``); landed, it idles.
- LAND (PX4 AUTO.LAND, ArduPilot LAND): the same horizontally, and a descent at
  ``land_speed_m_s`` under a PI law ``a_d = Kv e + Ki int(e) dt``, ``e = v_land - v_d`` (PX4
  ``MPC_Z_VEL_I_ACC`` = 2): on the ground the integral winds the thrust down until the land
  detector says maybe-landed; then it idles.
- EXTERNAL (PX4 OFFBOARD, ArduPilot GUIDED): follows SET_ATTITUDE_TARGET. ArduPilot applies its
  angle boost to the thrust (:func:`ardupilot_angle_boost`) and, ``GUID_TIMEOUT`` s after the
  last target, holds a level attitude and its altitude, not its position: it drifts
  (``ModeGuided::angle_control_run``).

"Landed" is the land detector's verdict (:mod:`sitl_stub.land_detector`, PX4's or ArduCopter's),
never the physics' ground contact: it decides EXTENDED_SYS_STATE ``landed_state``, the refusal
of a disarm in the air and the auto-disarm (PX4 ``COM_DISARM_LAND``, ArduPilot
``DISARM_DELAY``).

An acceleration setpoint becomes an attitude and a thrust as in eq. 2.3 read backwards: the
specific force ``f = a - (0, 0, g)`` points along ``-z_body`` and ``u = |f| hover_thrust / g``.
Attitude setpoints are tracked by the quaternion P law ``w = 2 K_att sign(q_e,w) q_e,xyz`` with
``q_e = q* q_sp``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum, StrEnum

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sitl_stub.dynamics import (
    FloatArray,
    QuadState,
    cross3,
    quat_from_yaw,
    quat_mul,
    quat_yaw_rad,
)
from sitl_stub.land_detector import (
    ArduCopterLandDetector,
    LandInputs,
    Px4LandDetector,
    Px4LandParams,
)
from sitl_stub.params import VehicleParams

ATT_P_1_S = 6.0
"""Attitude P gain (PX4 MC_ROLL_P is 6.5)."""
POS_P_1_S = 1.0
"""Position P gain of the hold / land controllers."""
VEL_P_1_S = 3.0
"""Velocity P gain of the hold / land / climb-rate controllers."""
LAND_VEL_I_1_S2 = 2.0
"""Integral gain of the land descent (PX4 MPC_Z_VEL_I_ACC default)."""
LAND_INTEGRAL_MAX_M_S2 = 9.0
"""The land integrator's bound (anti-windup), m/s^2."""
BOOST_MIN_COS = 0.1
"""ArduCopter's angle boost divides by ``cos(target tilt)`` held to at least this."""
MAX_HOLD_SPEED_M_S = 3.0
MAX_TILT_RAD = math.radians(35.0)
FORCE_MAGIC = 21196
"""param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces the (dis)arm."""
GUID_OPTIONS_THRUST_BIT = 8
"""ArduPilot GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET ``thrust`` is thrust, not a climb rate."""

MASK_IGNORE_RATES = (
    mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
    | mavlink.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
)
MASK_IGNORE_ATTITUDE = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
MASK_IGNORE_THRUST = mavlink.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE


class Flavour(StrEnum):
    """Which autopilot the stub imitates."""

    PX4 = "px4"
    ARDUPILOT = "ardupilot"


class Behaviour(Enum):
    """What a flight mode does."""

    HOLD = "hold"
    LAND = "land"
    EXTERNAL = "external"


@dataclass(frozen=True)
class FlightMode:
    """A flight mode: its name, its HEARTBEAT ``custom_mode`` and its behaviour."""

    name: str
    custom_mode: int
    behaviour: Behaviour


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 ``custom_mode``: ``main << 16 | sub << 24``."""
    return (main << 16) | (sub << 24)


MODES: Mapping[Flavour, tuple[FlightMode, ...]] = {
    Flavour.PX4: (
        FlightMode("AUTO.LOITER", px4_custom_mode(4, 3), Behaviour.HOLD),
        FlightMode("POSCTL", px4_custom_mode(3), Behaviour.HOLD),
        FlightMode("AUTO.LAND", px4_custom_mode(4, 6), Behaviour.LAND),
        FlightMode("OFFBOARD", px4_custom_mode(6), Behaviour.EXTERNAL),
    ),
    Flavour.ARDUPILOT: (
        FlightMode("STABILIZE", 0, Behaviour.HOLD),
        FlightMode("GUIDED", 4, Behaviour.EXTERNAL),
        FlightMode("LOITER", 5, Behaviour.HOLD),
        FlightMode("LAND", 9, Behaviour.LAND),
    ),
}
"""Every mode per flavour; the first is the one it boots in."""


def _mode_with(flavour: Flavour, behaviour: Behaviour) -> FlightMode:
    return next(m for m in MODES[flavour] if m.behaviour is behaviour)


def find_mode(flavour: Flavour, custom_mode: int) -> FlightMode | None:
    """The mode a ``custom_mode`` asks for (PX4: the sub mode only matters for AUTO)."""
    if flavour is Flavour.PX4:
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        custom_mode = px4_custom_mode(main, sub if main == 4 else 0)
    return next((m for m in MODES[flavour] if m.custom_mode == custom_mode), None)


@dataclass(frozen=True)
class AutopilotConfig:
    """Behaviour settings (PX4 parameter names in brackets); the live values are parameters."""

    flavour: Flavour = Flavour.PX4
    offboard_loss_s: float = 1.0  # COM_OF_LOSS_T
    disarm_land_s: float = 2.0  # COM_DISARM_LAND
    disarm_preflight_s: float = 10.0  # COM_DISARM_PRFLT
    land_speed_m_s: float = 0.7  # MPC_LAND_SPEED
    setpoint_min_rate_hz: float = 2.0
    setpoint_warmup_s: float = 1.0
    guided_timeout_s: float = 3.0
    max_climb_m_s: float = 2.5  # ArduPilot PILOT_SPEED_UP, the climb-rate scale of GUIDED


@dataclass(frozen=True, eq=False)
class Setpoint:
    """An accepted SET_ATTITUDE_TARGET: ``attitude_q`` None means "follow the body rates"."""

    t_s: float
    type_mask: int
    attitude_q: FloatArray | None
    body_rates_frd_rad_s: FloatArray
    thrust: float


def parse_attitude_target(
    t_s: float, type_mask: int, q: FloatArray, rates_frd_rad_s: FloatArray, thrust: float
) -> Setpoint | None:
    """A SET_ATTITUDE_TARGET as the autopilot follows it, or None when it is refused.

    Attitude ignored (bit 128): body rates (an ignored axis reads 0) + thrust; all rates also
    ignored is refused. Attitude given: the quaternion (normalised) + thrust, rates ignored as in
    PX4's attitude mode. Thrust ignored (bit 64), a non-finite field, a zero quaternion or a thrust
    outside [0, 1] are refused.
    """
    values = np.concatenate([q, rates_frd_rad_s, [thrust]])
    if type_mask & MASK_IGNORE_THRUST or not np.all(np.isfinite(values)):
        return None
    if not 0.0 <= thrust <= 1.0:
        return None
    if type_mask & MASK_IGNORE_ATTITUDE:
        if type_mask & MASK_IGNORE_RATES == MASK_IGNORE_RATES:
            return None
        keep = np.array([not type_mask & bit for bit in (1, 2, 4)], dtype=np.float64)
        return Setpoint(t_s, type_mask, None, rates_frd_rad_s * keep, thrust)
    norm = float(np.linalg.norm(q))
    if norm < 1e-6:
        return None
    return Setpoint(t_s, type_mask, np.asarray(q) / norm, np.zeros(3), thrust)


@dataclass(frozen=True, eq=False)
class Control:
    """What the autopilot commands: thrust in [0, 1], FRD body rates, and the attitude it tracks.

    ``type_mask`` says what it follows, as in ATTITUDE_TARGET: 128 when it follows body rates
    (then ``attitude_q`` is the current attitude), 0 when it tracks ``attitude_q``.
    """

    thrust_norm: float
    body_rates_frd_rad_s: FloatArray
    attitude_q: FloatArray
    type_mask: int


def quat_from_matrix(r: FloatArray) -> FloatArray:
    """The ``(w, x, y, z)`` quaternion of a rotation matrix (Shepperd's method), ``w >= 0``."""
    trace = float(r[0, 0] + r[1, 1] + r[2, 2])
    if trace > 0.0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 1e-300))
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (r[k, j] - r[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (r[j, i] + r[i, j]) / s
        q[1 + k] = (r[k, i] + r[i, k]) / s
    out = np.array(q)
    return out if out[0] >= 0.0 else -out


def attitude_thrust_from_accel(
    accel_ned_m_s2: FloatArray, yaw_rad: float, params: VehicleParams
) -> tuple[FloatArray, float]:
    """Attitude and thrust giving ``accel_ned_m_s2`` (eq. 2.3 inverted), tilt capped at 35 deg.

    ``f = a - (0, 0, g)``, ``z_b = -f / |f|``, ``y_b = z_b x x_c / |.|`` with the heading
    ``x_c = (cos yaw, sin yaw, 0)``, ``x_b = y_b x z_b``; ``u = |f| hover_thrust / g``.
    """
    g = params.gravity_m_s2
    f = np.asarray(accel_ned_m_s2, dtype=np.float64) - np.array([0.0, 0.0, g])
    f[2] = min(f[2], -0.1 * g)
    horizontal = math.hypot(f[0], f[1])
    limit = -f[2] * math.tan(MAX_TILT_RAD)
    if horizontal > limit:
        f[:2] *= limit / horizontal
    magnitude = math.hypot(f[0], f[1], f[2])
    z_b = -f / magnitude
    x_c = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    y_b = cross3(z_b, x_c)
    y_b /= math.hypot(y_b[0], y_b[1], y_b[2])
    x_b = cross3(y_b, z_b)
    q = quat_from_matrix(np.column_stack([x_b, y_b, z_b]))
    return q, min(magnitude * params.hover_thrust / g, 1.0)


def attitude_rates(q: FloatArray, q_sp: FloatArray, max_rate_rad_s: float) -> FloatArray:
    """Quaternion P law: ``w = 2 K_att sign(q_e,w) q_e,xyz``, ``q_e = q* q_sp``, clipped."""
    q_conj = np.array([q[0], -q[1], -q[2], -q[3]])
    err = quat_mul(q_conj, q_sp)
    sign = 1.0 if err[0] >= 0.0 else -1.0
    return np.clip(2.0 * ATT_P_1_S * sign * err[1:], -max_rate_rad_s, max_rate_rad_s)


def tilt_cos(q: FloatArray) -> float:
    """``cos(roll) cos(pitch)`` of ``q``: the down component of the body z axis,
    ``R_33 = 1 - 2 (x^2 + y^2)``."""
    x, y = float(q[1]), float(q[2])
    return 1.0 - 2.0 * (x * x + y * y)


def ardupilot_angle_boost(thrust: float, q: FloatArray, q_target: FloatArray) -> float:
    """ArduCopter's angle boost (``AC_AttitudeControl_Multi::get_throttle_boosted``, applied by
    ``set_throttle_out(thrust, true, ...)`` in GUIDED's ``angle_control_run``):
    ``u_out = u clip(10 cos(tilt), 0, 1) / clip(cos(tilt_target), 0.1, 1)``, where ``tilt`` is
    the current tilt (the "inverted factor" fades the boost out beyond 84 deg) and
    ``tilt_target`` the tilt of the attitude target; the motors then hold it to [0, 1]."""
    inverted = min(max(10.0 * tilt_cos(q), 0.0), 1.0)
    boost = 1.0 / min(max(tilt_cos(q_target), BOOST_MIN_COS), 1.0)
    return min(max(thrust * inverted * boost, 0.0), 1.0)


def _clip_norm(v: FloatArray, limit: float) -> FloatArray:
    norm = math.hypot(v[0], v[1], v[2])
    return v if norm <= limit else v * (limit / norm)


class StreamSchedule:
    """Telemetry intervals (MAV_CMD_SET_MESSAGE_INTERVAL) and which messages are due at ``t``.

    A message with interval ``T`` goes out at its first check and then every ``T`` s of sim time
    (``t_next += T``; a late check re-bases ``t_next = t + T`` instead of bursting).
    """

    def __init__(self, defaults_s: Mapping[int, float]) -> None:
        self._defaults_s = dict(defaults_s)
        self._interval_s: dict[int, float | None] = dict(defaults_s)
        self._next_s: dict[int, float | None] = dict.fromkeys(defaults_s)

    def interval_s(self, msg_id: int) -> float | None:
        """The current interval of a stream (None: disabled or not a stream)."""
        return self._interval_s.get(msg_id)

    def set_interval(self, msg_id: int, interval_us: float) -> bool:
        """``interval_us`` > 0 sets it, 0 restores the default, -1 disables; False if refused."""
        if msg_id not in self._defaults_s or not math.isfinite(interval_us):
            return False
        if interval_us == 0:
            self._interval_s[msg_id] = self._defaults_s[msg_id]
        elif interval_us == -1:
            self._interval_s[msg_id] = None
        elif interval_us > 0:
            self._interval_s[msg_id] = interval_us * 1e-6
        else:
            return False
        self._next_s[msg_id] = None
        return True

    def intervals_s(self) -> dict[int, float | None]:
        """Every stream's current interval (None: disabled), e.g. to check it was restored."""
        return dict(self._interval_s)

    def due(self, t_s: float) -> list[int]:
        """The messages to send now, advancing their next times."""
        out = []
        for msg_id, interval in self._interval_s.items():
            if interval is None:
                continue
            t_next = self._next_s[msg_id]
            if t_next is None or t_s >= t_next - 1e-9:
                out.append(msg_id)
                t_next = t_s + interval if t_next is None else t_next + interval
                self._next_s[msg_id] = t_next if t_next > t_s else t_s + interval
        return out


DEFAULT_STREAMS_S: Mapping[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0 / 30.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 1.0 / 50.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: 1.0 / 20.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
}
"""Default telemetry: HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE 1 Hz (PX4's and ArduPilot's
default rate); position 30 Hz, attitude 50 Hz, target 20 Hz."""

GLOBAL_STREAMS_S: Mapping[int, float] = {
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.1,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 1.0,
    mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: 1.0,
}
"""With a global origin: GLOBAL_POSITION_INT 10 Hz, HOME_POSITION and GPS_GLOBAL_ORIGIN 1 Hz."""


@dataclass
class _Param:
    value: float
    param_type: int


@dataclass
class _Timers:
    """Mutable bookkeeping of the state machine."""

    stream_start_s: float | None = None
    ground_since_s: float | None = None
    airborne_since_arm: bool = False
    hold_target_ned_m: FloatArray | None = None
    hold_yaw_rad: float = 0.0
    land_integral_m_s2: float = 0.0
    last_update_s: float | None = None
    last_thrust: float | None = None
    level_yaw_rad: float | None = None
    """ArduPilot GUIDED after GUID_TIMEOUT: the heading it levels at (None: not timed out)."""
    level_down_m: float = 0.0
    texts: list[tuple[int, str]] = field(default_factory=list)


class Autopilot:
    """The autopilot's state machine; see the module docstring for the modes.

    Calls return MAV_RESULT codes; refusals are TEMPORARILY_REJECTED (PX4) or FAILED
    (ArduPilot), like the real ones. ``update(t, state)`` runs the land detector, the timers
    (offboard loss, guided timeout, auto-disarm) and the controllers and returns the
    :class:`Control`.
    """

    def __init__(self, config: AutopilotConfig, vehicle: VehicleParams) -> None:
        self.config = config
        self.vehicle = vehicle
        self.mode = MODES[config.flavour][0]
        self.armed = False
        self.setpoint: Setpoint | None = None
        self.refused_setpoints = 0
        self._timers = _Timers()
        self._px4_detector = Px4LandDetector()
        self._ap_detector = ArduCopterLandDetector()
        real, int32 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32
        defaults = Px4LandParams()
        self.params: dict[str, _Param]
        if config.flavour is Flavour.PX4:
            self.params = {
                "COM_OF_LOSS_T": _Param(config.offboard_loss_s, real),
                "COM_DISARM_LAND": _Param(config.disarm_land_s, real),
                "MPC_LAND_SPEED": _Param(config.land_speed_m_s, real),
                "MPC_THR_HOVER": _Param(vehicle.hover_thrust, real),
                "MPC_THR_MIN": _Param(defaults.thr_min, real),
                "MPC_MANTHR_MIN": _Param(defaults.manthr_min, real),
                "LNDMC_TRIG_TIME": _Param(defaults.trig_time_s, real),
                "LNDMC_Z_VEL_MAX": _Param(defaults.z_vel_max_m_s, real),
                "LNDMC_XY_VEL_MAX": _Param(defaults.xy_vel_max_m_s, real),
                "LNDMC_ROT_MAX": _Param(defaults.rot_max_deg_s, real),
            }
        else:
            self.params = {
                "GUID_OPTIONS": _Param(0.0, int32),
                "GUID_TIMEOUT": _Param(config.guided_timeout_s, real),
                "DISARM_DELAY": _Param(config.disarm_land_s, int32),
                "LAND_SPEED": _Param(config.land_speed_m_s * 100.0, int32),
                "MOT_THST_HOVER": _Param(vehicle.hover_thrust, real),
            }
        self._refused: int = int(
            mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            if config.flavour is Flavour.PX4
            else mavlink.MAV_RESULT_FAILED
        )

    # --- reported state -------------------------------------------------------------------

    @property
    def base_mode(self) -> int:
        """HEARTBEAT base_mode: custom mode enabled, plus SAFETY_ARMED when armed."""
        armed = mavlink.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
        return int(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | armed)

    @property
    def system_status(self) -> int:
        """MAV_STATE_ACTIVE when armed, else MAV_STATE_STANDBY."""
        return int(mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY)

    @property
    def landed(self) -> bool:
        """The land detector's verdict (PX4 ``landed``, ArduPilot ``land_complete``)."""
        if self.config.flavour is Flavour.PX4:
            return self._px4_detector.landed
        return self._ap_detector.landed

    @property
    def maybe_landed(self) -> bool:
        """PX4 ``maybe_landed`` / ArduPilot ``land_complete_maybe`` (also true when landed)."""
        if self.config.flavour is Flavour.PX4:
            return self._px4_detector.maybe_landed or self._px4_detector.landed
        return self._ap_detector.maybe_landed

    @property
    def landed_state(self) -> int:
        """EXTENDED_SYS_STATE ``landed_state`` as both autopilots derive it: ON_GROUND when
        landed, LANDING in the land mode, else IN_AIR (PX4's ``EXTENDED_SYS_STATE.hpp``,
        ArduCopter's ``GCS_MAVLINK_Copter::landed_state``). TAKEOFF needs a take-off mode
        (AUTO.TAKEOFF, NAV_TAKEOFF), which the stub does not have."""
        if self.landed:
            return int(mavlink.MAV_LANDED_STATE_ON_GROUND)
        if self.mode.behaviour is Behaviour.LAND:
            return int(mavlink.MAV_LANDED_STATE_LANDING)
        return int(mavlink.MAV_LANDED_STATE_IN_AIR)

    @property
    def hover_thrust(self) -> float:
        """What the autopilot believes hovers: MPC_THR_HOVER (PX4) or MOT_THST_HOVER."""
        name = "MPC_THR_HOVER" if self.config.flavour is Flavour.PX4 else "MOT_THST_HOVER"
        return self.params[name].value

    def param_values(self) -> dict[str, float]:
        """Every parameter's current value (what PARAM_REQUEST_LIST answers)."""
        return {name: param.value for name, param in self.params.items()}

    def pop_status_texts(self) -> list[tuple[int, str]]:
        """STATUSTEXTs (severity, text) raised since the last call."""
        texts, self._timers.texts = self._timers.texts, []
        return texts

    # --- commands -------------------------------------------------------------------------

    def arm(self, t_s: float, arm: bool, force: bool) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM. Arming in the external mode needs a valid stream
        (PX4); disarming needs the land detector's consent unless ``force``d: PX4 landed or
        maybe-landed (``Commander::disarm``: "Disarming denied: not landed"), ArduPilot
        ``land_complete`` (``AP_Arming_Copter::disarm`` by MAVLink)."""
        if arm == self.armed:
            return int(mavlink.MAV_RESULT_ACCEPTED)
        if arm:
            external = self.mode.behaviour is Behaviour.EXTERNAL
            px4 = self.config.flavour is Flavour.PX4
            if external and px4 and not force and not self.stream_valid(t_s):
                return self._refused
            self.armed = True
            self._timers.airborne_since_arm = not self.landed
            self._timers.ground_since_s = None
            self._timers.hold_target_ned_m = None
            return int(mavlink.MAV_RESULT_ACCEPTED)
        consent = self.maybe_landed if self.config.flavour is Flavour.PX4 else self.landed
        if not consent and not force:
            if self.config.flavour is Flavour.PX4:
                self._timers.texts.append(
                    (mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
                )
            return self._refused
        self._disarm("Disarmed by command")
        return int(mavlink.MAV_RESULT_ACCEPTED)

    def set_mode(self, t_s: float, base_mode: int, custom_mode: int) -> int:
        """MAV_CMD_DO_SET_MODE / SET_MODE: ``base_mode`` must enable the custom mode; PX4
        refuses OFFBOARD without a valid SET_ATTITUDE_TARGET stream."""
        mode = find_mode(self.config.flavour, custom_mode)
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED or mode is None:
            return self._refused
        external = mode.behaviour is Behaviour.EXTERNAL
        if external and self.config.flavour is Flavour.PX4 and not self.stream_valid(t_s):
            return self._refused
        self._enter(mode)
        return int(mavlink.MAV_RESULT_ACCEPTED)

    def command_long(self, t_s: float, command: int, params: tuple[float, ...]) -> int | None:
        """A COMMAND_LONG the autopilot itself obeys (arm, mode, land); its MAV_RESULT, or None
        for a command that is not the autopilot's (the link answers those)."""
        p = tuple(params) + (0.0,) * (7 - len(params))
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return self.arm(t_s, p[0] >= 0.5, round(p[1]) == FORCE_MAGIC)
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            if self.config.flavour is Flavour.PX4:
                custom = px4_custom_mode(int(p[1]) & 0xFF, int(p[2]) & 0xFF)
            else:
                custom = int(p[1])
            return self.set_mode(t_s, int(p[0]), custom)
        if command == mavlink.MAV_CMD_NAV_LAND:
            return self.land()
        return None

    def land(self) -> int:
        """MAV_CMD_NAV_LAND: switch to the land mode (land in place)."""
        self._enter(_mode_with(self.config.flavour, Behaviour.LAND))
        return int(mavlink.MAV_RESULT_ACCEPTED)

    def attitude_target(
        self, t_s: float, type_mask: int, q: FloatArray, rates_frd_rad_s: FloatArray, thrust: float
    ) -> bool:
        """A SET_ATTITUDE_TARGET; False (and counted) when refused (see
        :func:`parse_attitude_target`; ArduPilot also ignores it outside GUIDED)."""
        setpoint = parse_attitude_target(t_s, type_mask, q, rates_frd_rad_s, thrust)
        ardupilot_ignores = (
            self.config.flavour is Flavour.ARDUPILOT
            and self.mode.behaviour is not Behaviour.EXTERNAL
        )
        if setpoint is None or ardupilot_ignores:
            self.refused_setpoints += 1
            return False
        previous = self.setpoint
        if previous is None or t_s - previous.t_s > 1.0 / self.config.setpoint_min_rate_hz:
            self._timers.stream_start_s = t_s
        self.setpoint = setpoint
        return True

    def param_set(self, name: str, value: float) -> bool:
        """PARAM_SET of a known, finite parameter."""
        param = self.params.get(name)
        if param is None or not math.isfinite(value):
            return False
        param.value = (
            float(round(value)) if param.param_type == mavlink.MAV_PARAM_TYPE_INT32 else value
        )
        return True

    def stream_valid(self, t_s: float) -> bool:
        """SET_ATTITUDE_TARGET has arrived at >= setpoint_min_rate_hz for setpoint_warmup_s."""
        start = self._timers.stream_start_s
        if self.setpoint is None or start is None:
            return False
        fresh = t_s - self.setpoint.t_s <= 1.0 / self.config.setpoint_min_rate_hz
        return fresh and t_s - start >= self.config.setpoint_warmup_s

    # --- the loop -------------------------------------------------------------------------

    def update(self, t_s: float, state: QuadState) -> Control:
        """Land detector, timers and failsafes, then the control of the current mode."""
        self._detect_landing(t_s, state)
        self._auto_disarm(t_s)
        self._offboard_failsafe(t_s)
        control = self._control(t_s, state)
        self._timers.last_thrust = control.thrust_norm
        self._timers.last_update_s = t_s
        return control

    # --- internals ------------------------------------------------------------------------

    def _control(self, t_s: float, state: QuadState) -> Control:
        if not self.armed:
            return _idle(state)
        behaviour = self.mode.behaviour
        if behaviour is Behaviour.EXTERNAL:
            setpoint = self.setpoint
            ardupilot = self.config.flavour is Flavour.ARDUPILOT
            timeout = (
                self.params["GUID_TIMEOUT"].value if ardupilot else self.config.guided_timeout_s
            )
            if setpoint is not None and t_s - setpoint.t_s <= timeout:
                self._timers.hold_target_ned_m = None
                self._timers.level_yaw_rad = None
                return self._follow(setpoint, state)
            if ardupilot:
                return self._guided_level(state)
            behaviour = Behaviour.HOLD
        if behaviour is Behaviour.LAND and self.maybe_landed:
            return _idle(state)
        if self.landed and self._timers.hold_target_ned_m is None:
            return _idle(state)
        return self._hold(t_s, state, descend=behaviour is Behaviour.LAND)

    def _detect_landing(self, t_s: float, state: QuadState) -> None:
        """Feed the flavour's land detector with the thrust commanded last (the physics'
        thrust before the first update) and the measured motion."""
        timers = self._timers
        behaviour = self.mode.behaviour
        timed_out = timers.level_yaw_rad is not None
        inputs = LandInputs(
            t_s=t_s,
            armed=self.armed,
            thrust=timers.last_thrust if timers.last_thrust is not None else state.thrust_norm,
            velocity_ned_m_s=state.velocity_ned_m_s,
            body_rates_frd_rad_s=state.body_rates_frd_rad_s,
            climb_rate_control=behaviour is not Behaviour.EXTERNAL or timed_out,
            descending=behaviour is Behaviour.LAND,
        )
        if self.config.flavour is Flavour.PX4:
            p = self.params
            self._px4_detector.update(
                inputs,
                Px4LandParams(
                    thr_hover=p["MPC_THR_HOVER"].value,
                    thr_min=p["MPC_THR_MIN"].value,
                    manthr_min=p["MPC_MANTHR_MIN"].value,
                    trig_time_s=p["LNDMC_TRIG_TIME"].value,
                    z_vel_max_m_s=p["LNDMC_Z_VEL_MAX"].value,
                    xy_vel_max_m_s=p["LNDMC_XY_VEL_MAX"].value,
                    rot_max_deg_s=p["LNDMC_ROT_MAX"].value,
                ),
            )
        else:
            self._ap_detector.update(inputs, self.hover_thrust)
        if self.armed and not self.landed:
            timers.airborne_since_arm = True

    def _enter(self, mode: FlightMode) -> None:
        if mode != self.mode:
            self._timers.hold_target_ned_m = None
            self._timers.land_integral_m_s2 = 0.0
        self.mode = mode

    def _disarm(self, reason: str) -> None:
        self.armed = False
        self._timers.ground_since_s = None
        self._timers.texts.append((mavlink.MAV_SEVERITY_INFO, reason))

    def _auto_disarm(self, t_s: float) -> None:
        """PX4 COM_DISARM_LAND (ArduPilot DISARM_DELAY) after the land detector's landing,
        COM_DISARM_PRFLT if it never took off."""
        if not (self.armed and self.landed):
            self._timers.ground_since_s = None
            return
        if self._timers.ground_since_s is None:
            self._timers.ground_since_s = t_s
        disarm_param = "COM_DISARM_LAND" if self.config.flavour is Flavour.PX4 else "DISARM_DELAY"
        if self._timers.airborne_since_arm:
            delay, reason = self.params[disarm_param].value, "Disarmed: landing detected"
        else:
            delay, reason = self.config.disarm_preflight_s, "Disarmed: auto preflight disarming"
        if t_s - self._timers.ground_since_s >= delay:
            self._disarm(reason)

    def _offboard_failsafe(self, t_s: float) -> None:
        """PX4: OFFBOARD without a setpoint for COM_OF_LOSS_T -> AUTO.LAND (hold if disarmed)."""
        if self.config.flavour is not Flavour.PX4 or self.mode.behaviour is not Behaviour.EXTERNAL:
            return
        last = self.setpoint.t_s if self.setpoint is not None else -math.inf
        if t_s - last <= self.params["COM_OF_LOSS_T"].value:
            return
        fallback = Behaviour.LAND if self.armed else Behaviour.HOLD
        self._enter(_mode_with(self.config.flavour, fallback))
        action = "landing" if self.armed else "holding"
        self._timers.texts.append(
            (mavlink.MAV_SEVERITY_CRITICAL, f"Failsafe: offboard signal lost, {action}")
        )

    def _follow(self, setpoint: Setpoint, state: QuadState) -> Control:
        """OFFBOARD / GUIDED: the setpoint's attitude or rates and its thrust. ArduPilot: with
        GUID_OPTIONS bit 3 the thrust is thrust, angle-boosted; without it a climb rate; landed,
        a thrust (climb rate) that is not positive keeps the motors idle and a positive one
        takes off (``angle_control_run``)."""
        q = state.attitude_q
        max_rate = self.vehicle.max_rate_rad_s
        if setpoint.attitude_q is None:
            rates, q_sp, mask = setpoint.body_rates_frd_rad_s, q, MASK_IGNORE_ATTITUDE
        else:
            q_sp = setpoint.attitude_q
            rates, mask = attitude_rates(q, q_sp, max_rate), 0
        if self.config.flavour is Flavour.PX4:
            return Control(setpoint.thrust, rates, q_sp, mask)
        thrust_is_thrust = int(self.params["GUID_OPTIONS"].value) & GUID_OPTIONS_THRUST_BIT
        climb_m_s = (2.0 * setpoint.thrust - 1.0) * self.config.max_climb_m_s
        positive = setpoint.thrust > 0.0 if thrust_is_thrust else climb_m_s > 0.0
        if self.landed:
            if not positive:
                return _idle(state)
            self._ap_detector.clear()
        if thrust_is_thrust:
            thrust = ardupilot_angle_boost(setpoint.thrust, q, q_sp)
        else:
            thrust = self._climb_rate_thrust(climb_m_s, state, q_sp)
        return Control(thrust, rates, q_sp, mask)

    def _guided_level(self, state: QuadState) -> Control:
        """ArduPilot GUIDED ``GUID_TIMEOUT`` s after the last target: a level attitude at the
        heading it had, climb rate zero about the altitude it had (the vertical position
        controller re-initialised there), no horizontal position hold: wind and momentum move
        it. Landed, the motors idle."""
        timers = self._timers
        if timers.level_yaw_rad is None:
            timers.level_yaw_rad = quat_yaw_rad(state.attitude_q)
            timers.level_down_m = float(state.position_ned_m[2])
        if self.landed:
            return _idle(state)
        q_sp = quat_from_yaw(timers.level_yaw_rad)
        climb_m_s = POS_P_1_S * (float(state.position_ned_m[2]) - timers.level_down_m)
        rates = attitude_rates(state.attitude_q, q_sp, self.vehicle.max_rate_rad_s)
        return Control(self._climb_rate_thrust(climb_m_s, state, q_sp), rates, q_sp, 0)

    def _climb_rate_thrust(self, climb_m_s: float, state: QuadState, q_sp: FloatArray) -> float:
        """ArduPilot's vertical velocity controller: ``a_d = Kv (-climb - v_d)``,
        ``u = (g - a_d) hover / g``, then the angle boost (AC_PosControl sets the throttle with
        ``set_throttle_out(u, true, ...)``)."""
        g = self.vehicle.gravity_m_s2
        climb = min(max(climb_m_s, -self.config.max_climb_m_s), self.config.max_climb_m_s)
        a_down = VEL_P_1_S * (-climb - float(state.velocity_ned_m_s[2]))
        level = max((g - a_down) * self.hover_thrust / g, 0.0)
        return ardupilot_angle_boost(level, state.attitude_q, q_sp)

    def _land_speed_m_s(self) -> float:
        """PX4 MPC_LAND_SPEED (m/s) or ArduPilot LAND_SPEED (cm/s)."""
        if self.config.flavour is Flavour.PX4:
            return self.params["MPC_LAND_SPEED"].value
        return self.params["LAND_SPEED"].value / 100.0

    def _hold(self, t_s: float, state: QuadState, *, descend: bool) -> Control:
        timers = self._timers
        p = state.position_ned_m
        v = state.velocity_ned_m_s
        if timers.hold_target_ned_m is None:
            timers.hold_target_ned_m = p.copy()
            timers.hold_yaw_rad = quat_yaw_rad(state.attitude_q)
        v_sp = _clip_norm(POS_P_1_S * (timers.hold_target_ned_m - p), MAX_HOLD_SPEED_M_S)
        if descend:
            v_sp[2] = self._land_speed_m_s()
        a_sp = VEL_P_1_S * (v_sp - v)
        if descend:
            last = timers.last_update_s
            dt = min(max(t_s - last, 0.0), 0.1) if last is not None else 0.0
            integral = timers.land_integral_m_s2 + LAND_VEL_I_1_S2 * float(v_sp[2] - v[2]) * dt
            timers.land_integral_m_s2 = min(
                max(integral, -LAND_INTEGRAL_MAX_M_S2), LAND_INTEGRAL_MAX_M_S2
            )
            a_sp[2] += timers.land_integral_m_s2
        q_sp, thrust = attitude_thrust_from_accel(a_sp, timers.hold_yaw_rad, self.vehicle)
        rates = attitude_rates(state.attitude_q, q_sp, self.vehicle.max_rate_rad_s)
        return Control(thrust, rates, q_sp, 0)


def _idle(state: QuadState) -> Control:
    """Motors at idle: no thrust, no rates, the current attitude."""
    return Control(0.0, np.zeros(3), state.attitude_q, MASK_IGNORE_ATTITUDE)
