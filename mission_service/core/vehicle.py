"""What the flight director sees of the vehicle and asks of its autopilot, as frozen values.

The MAVLink adapter turns telemetry into a :class:`VehicleSample` (world ENU, body FLU) and an
:class:`AutopilotStatus` (the flavour's mode numbers already decoded); the director answers with
:class:`VehicleRequest` values that the adapter turns into COMMAND_LONGs, and the outcome comes
back as a :class:`VehicleRequestDone` command. Ages are seconds since the message they come from
was received, on the tick's clock, so that every threshold is a pure function of an age.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum, StrEnum

from mission_service.types import FloatArray


class LandedState(IntEnum):
    """EXTENDED_SYS_STATE ``landed_state`` (MAV_LANDED_STATE); UNDEFINED when never sent."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


@dataclass(frozen=True, eq=False)
class VehicleSample:
    """The newest vehicle state, world ENU.

    ``sample_id`` grows with every new LOCAL_POSITION_NED (the autopilot's ``time_boot_ms``), so
    a tick can tell a new sample from the one it already saw; ``age_s`` is the time since it was
    received. ``attitude_q`` rotates FLU body vectors into ENU (None until ATTITUDE_QUATERNION
    arrives).
    """

    position_m: FloatArray
    velocity_m_s: FloatArray
    age_s: float
    sample_id: int
    attitude_q: FloatArray | None = None
    attitude_age_s: float = float("inf")


@dataclass(frozen=True)
class AutopilotStatus:
    """The autopilot's own view, from its HEARTBEAT and EXTENDED_SYS_STATE.

    ``in_control_mode``: it is in the mode that follows our setpoints (PX4 OFFBOARD, ArduPilot
    GUIDED). ``reboots`` counts ``time_boot_ms`` going back. ``custom_mode`` is kept for events.
    """

    armed: bool
    in_control_mode: bool
    heartbeat_age_s: float
    landed_state: LandedState = LandedState.UNDEFINED
    reboots: int = 0
    custom_mode: int = 0
    position_disagreement_m: float | None = None
    """Horizontal distance between the autopilot's global position (GLOBAL_POSITION_INT) and its
    local position placed on WGS84 through its origin (None: not georeferenced, or no fix)."""


class RequestKind(StrEnum):
    """What the director may ask of the autopilot."""

    CONTROL_MODE = "control_mode"
    """Enter the mode that follows our setpoints (PX4 OFFBOARD, ArduPilot GUIDED)."""
    ARM = "arm"
    DISARM = "disarm"
    LAND_MODE = "land_mode"
    """MAV_CMD_NAV_LAND: the autopilot lands by itself."""
    HOLD_MODE = "hold_mode"
    """The autopilot's own position hold (PX4 AUTO.LOITER, ArduPilot LOITER)."""


class RequestOutcome(StrEnum):
    """How a request ended."""

    ACCEPTED = "accepted"
    REFUSED = "refused"
    NO_ANSWER = "no_answer"


@dataclass(frozen=True)
class VehicleRequest:
    """One request to the autopilot; answered by a :class:`VehicleRequestDone` of its id."""

    request_id: int
    kind: RequestKind


@dataclass(frozen=True)
class VehicleRequestDone:
    """The outcome of a :class:`VehicleRequest` (``code``: the MAV_RESULT, None without ACK)."""

    request_id: int
    kind: RequestKind
    outcome: RequestOutcome
    code: int | None = None


@dataclass(frozen=True)
class Tick:
    """One control period: the time (the mission clock) and the newest vehicle view."""

    t_s: float
    vehicle: VehicleSample | None = None
    autopilot: AutopilotStatus | None = None
