"""The flight director's commands and outputs, as frozen values (the h11 shape).

Commands are handed to :meth:`FlightDirector.step` (the service drains them from a queue that
its supervisor and its Zenoh handlers fill); everything the director decides comes back in one
:class:`TickResult` per control period. Nothing here does I/O.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from mission_service.core.airspace import ZoneChange
from mission_service.core.controller import ControlCommand
from mission_service.core.link_health import StateQuality
from mission_service.core.planning import PlanRequest, PlanResult
from mission_service.core.spacetime import MovingDisk
from mission_service.core.vehicle import VehicleRequest, VehicleRequestDone
from mission_service.types import AttitudeRateSetpoint, FloatArray

# -- commands -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Fly:
    """A mission to ``goal_xy`` (world metres): on the ground a new flight (arm, take off, fly,
    hover ``hold_s``, land, disarm); in the air a new goal flown from the reference being flown.
    ``speed_m_s`` / ``alpha`` default to the configured ones."""

    goal_xy: tuple[float, float]
    mission_id: str
    speed_m_s: float | None = None
    alpha: float | None = None
    command_id: int = 0


@dataclass(frozen=True)
class Hold:
    """Brake to a hover where the vehicle is, until resume, fly, land or return."""

    command_id: int = 0


@dataclass(frozen=True)
class Resume:
    """Go on to the goal after a hold."""

    command_id: int = 0


@dataclass(frozen=True)
class Land:
    """Land here (on the terrain below) and disarm; the mission ends."""

    command_id: int = 0


@dataclass(frozen=True)
class Return:
    """Fly a planned path back to the mission's take-off point and land there."""

    command_id: int = 0


@dataclass(frozen=True)
class TakeOver:
    """The vehicle is armed and in the air at start-up: take control where it is and hold
    (``[mavlink] take_over_airborne``); a ``fly`` then replans from there."""

    mission_id: str = "takeover"


@dataclass(frozen=True)
class Stop:
    """SIGINT/SIGTERM: hand the vehicle to the autopilot's own hold, stop streaming, finish."""


@dataclass(frozen=True)
class ZonesChanged:
    """The threat picture changed (:class:`~mission_service.core.airspace.ZoneChange`)."""

    change: ZoneChange


@dataclass(frozen=True)
class TrafficChanged:
    """The peers this vehicle gives way to, as tracks in space and time (their disks of
    ``[fleet] separation_m`` plus margins; :mod:`mission_service.core.fleet`)."""

    tracks: tuple[MovingDisk, ...]


@dataclass(frozen=True)
class PlanAnswer:
    """The planner's answer to one of the director's requests."""

    result: PlanResult


@dataclass(frozen=True)
class PlannerFailed:
    """The planner died or hung; it is being restarted (``reason`` for the event)."""

    reason: str


@dataclass(frozen=True)
class PlannerReady:
    """The planner is back after a restart."""


Command = (
    Fly
    | Hold
    | Resume
    | Land
    | Return
    | Stop
    | TakeOver
    | ZonesChanged
    | TrafficChanged
    | PlanAnswer
    | PlannerFailed
    | PlannerReady
    | VehicleRequestDone
)

# -- outputs --------------------------------------------------------------------------------


@dataclass(frozen=True)
class DirectorEvent:
    """One event for ``.../events`` and the summary: ``kind`` and its fields (JSON values)."""

    kind: str
    t_s: float
    fields: tuple[tuple[str, Any], ...] = ()

    def as_dict(self) -> dict[str, Any]:
        """``{"t": .., "type": kind, **fields}`` as published."""
        return {"t": round(self.t_s, 3), "type": self.kind, **dict(self.fields)}

    def get(self, name: str, default: Any = None) -> Any:
        """One field's value."""
        return dict(self.fields).get(name, default)


def event(kind: str, t_s: float, fields: Mapping[str, Any] | None = None) -> DirectorEvent:
    """A :class:`DirectorEvent` from a mapping of fields."""
    return DirectorEvent(kind, t_s, tuple((fields or {}).items()))


@dataclass(frozen=True)
class CommandReply:
    """The answer to an operator command (INTERFACE.md "Missions at run time")."""

    command_id: int
    accepted: bool
    mission_id: str | None
    reason: str


@dataclass(frozen=True, eq=False)
class PlanAdopted:
    """A plan the director will fly (published on ``.../plan``, kept in the summary)."""

    version: int
    reason: str
    threat_id: str | None
    mission_id: str
    waypoints_m: FloatArray
    goal_m: FloatArray
    """Where its reference ends (the goal at the smoothed height)."""
    duration_s: float
    """How long its reference takes from its start to the goal."""
    t_s: float
    plan_ms: float
    build_ms: float
    cpu_ms: float
    """The planner process's CPU time for it (0: not measured)."""


@dataclass(frozen=True, eq=False)
class TickRecord:
    """What one control step flew, for the flight log (the row is made by the log adapter)."""

    t_s: float
    log_phase: str
    position_m: FloatArray
    velocity_m_s: FloatArray
    command: ControlCommand
    terrain_z_m: float
    path_dev_m: float
    plan_version: int
    sample_id: int
    mission_id: str


@dataclass(frozen=True)
class MissionStatus:
    """The mission as ``status`` and ``.../state`` show it (INTERFACE.md)."""

    stage: str
    mission_id: str | None
    state: str
    """``idle``, ``takeoff``, ``track``, ``hold``, ``land`` or ``return``."""
    log_phase: str | None
    goal_xy: tuple[float, float] | None
    remaining_m: float
    eta_s: float
    blocked: bool
    plan_version: int
    streaming: bool
    link_ok: bool
    position_m: tuple[float, float, float] | None
    velocity_m_s: tuple[float, float, float]
    airborne: bool = False
    """The autopilot says armed and the vehicle is not on the ground (the airborne rule)."""


@dataclass(frozen=True)
class DirectorCounters:
    """Totals since the director was made."""

    bridged: int = 0
    fallbacks: int = 0
    errors: int = 0
    rejected_samples: int = 0
    replans_requested: int = 0
    replans_skipped: int = 0
    replans_late: int = 0
    joins_refused: int = 0
    no_path: int = 0
    planner_failures: int = 0
    commands_accepted: int = 0
    commands_refused: int = 0


@dataclass(frozen=True, eq=False)
class PublishedTrajectory:
    """What will be flown from ``t0_s`` every 0.5 s (``points_m`` ``(N, 3)``), for
    ``.../trajectory`` (:mod:`mission_service.core.fleet`)."""

    t0_s: float
    points_m: FloatArray


@dataclass(frozen=True, eq=False)
class TickResult:
    """Everything one :meth:`FlightDirector.step` decided.

    ``setpoint``: send it (None: send nothing; the stream is off). ``quality``: how the state was
    used; ``fallback``: the setpoint is a braking fallback (stale state, a failed or refused MPC
    step). ``finished``: the director is done (after a stop); the service may exit.
    """

    setpoint: AttitudeRateSetpoint | None
    quality: StateQuality | None
    status: MissionStatus
    counters: DirectorCounters
    record: TickRecord | None = None
    events: tuple[DirectorEvent, ...] = ()
    replies: tuple[CommandReply, ...] = ()
    plan_requests: tuple[PlanRequest, ...] = ()
    vehicle_requests: tuple[VehicleRequest, ...] = ()
    plans: tuple[PlanAdopted, ...] = ()
    restart_planner: bool = False
    finished: bool = False
    fallback: bool = False
    reference_changed: bool = False
    """What will be flown changed this tick (a switch scheduled or made, a timing change, a
    brake)."""
    trajectory: PublishedTrajectory | None = None
    """The trajectory ahead to publish: when it changed, and at least once a second."""
