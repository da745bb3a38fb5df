"""The flight director: the whole mission logic, pure, one ``step`` per control period.

``step(tick, commands) -> TickResult`` (:mod:`mission_service.core.director_io`): the tick brings
the time and the newest vehicle view (:mod:`mission_service.core.vehicle`), the commands what the
supervisor, the planner and the operator said since the last tick; the result says what to send
(a setpoint or nothing), what to log, what to publish, what to ask of the planner and of the
autopilot. No clock, no lock, no thread, no I/O: ``run`` (real time over MAVLink), ``simulate``
(the MPC's model or the rigid body) and the lock-step tests (the SITL stub's pure autopilot and
physics on a fake clock) all fly this one object.

Stages (the vehicle's lifecycle) and, while flying, phases (:mod:`mission_service.core.mission`):

* ``idle``: not streaming; a ``fly`` on the ground asks for the route (from the vehicle's
  position) and is accepted once it arrives;
* ``engaging``: streaming idle setpoints for ``stream_before_mode_s``, then the control mode and,
  unless armed already, the arm are requested (refusals retried, then the mission ends);
* ``flying``: take-off (quintic to the route's start), track (the route; replans switched in at
  their ``t_switch`` so the reference never jumps, late ones blended), hold at the goal
  (``hold_s``), pause (an operator's hold, or the wait outside a zone that covered the vehicle),
  land (a descent until the ground, :mod:`mission_service.core.maneuvers`);
* ``landed``: idle thrust, disarm (or the autopilot's land mode when disarming is refused);
* ``link_down`` / ``resuming``: nothing sent while the state is older than ``link_loss_s`` (the
  autopilot's failsafe has the vehicle); when it returns, either the mission ends or it resumes
  from the measured state (``resume_after_link_loss``);
* ``passive``: someone else has the vehicle (a pilot, a failsafe, a reboot): never streams, back
  to idle once the vehicle is disarmed;
* ``stopping`` / ``stopped``: after :class:`Stop`, the autopilot's hold is requested and the
  stream ends.

Threats (:class:`ZonesChanged`) replan only while taking off or tracking, from the reference's
state at the switch, and only when the change concerns the path ahead
(:func:`~mission_service.core.airspace.touches_path`); a hover at the goal, a pause or a landing is
only disturbed by a zone that covers the vehicle, which it then leaves by a planned path to hold
outside (event ``evaded``). The reference ahead is checked against the zones every tick: one that
enters a zone within ``brake_lookahead_s`` is replaced by a brake (blocked until a plan arrives).

Moving threats (``ZoneChange.moving``) and the peers this vehicle gives way to
(:class:`TrafficChanged`) are tracks in space and time (:mod:`mission_service.core.deconflict`):
whenever the reference changes, a track changes, and every ``TRACK_CHECK_S`` otherwise, the
reference is checked against them; a conflict is answered by a timing change along the path
(``deconflict`` event, ``answer`` = ``wait``, ``slow`` or ``hurry``), else a replan around the
region the tracks sweep (``answer="replan"``), else a hold (``answer="hold"``); a hover or a
take-off's climb that a track would reach is left by a planned path (``answer="evade"``), which
ends the take-off.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from enum import StrEnum
from typing import Any

import numpy as np

from mission_service.core.airspace import ZoneChange, covering, touches_path
from mission_service.core.controller import ControlCommand, FlightController
from mission_service.core.deconflict import (
    HORIZON_S,
    TIMING_FIRST_S,
    DeconflictLimits,
    best_timing,
    check,
    hold_conflict,
    sweep,
)
from mission_service.core.director_io import (
    Command,
    CommandReply,
    DirectorCounters,
    DirectorEvent,
    Fly,
    Hold,
    Land,
    MissionStatus,
    PlanAdopted,
    PlanAnswer,
    PlannerFailed,
    PlannerReady,
    PublishedTrajectory,
    Resume,
    Return,
    Stop,
    TakeOver,
    TickRecord,
    TickResult,
    TrafficChanged,
    ZonesChanged,
    event,
)
from mission_service.core.flatness import FlatnessParams, attitude_rate_setpoint
from mission_service.core.fleet import trajectory_times
from mission_service.core.link_health import (
    Plausibility,
    StateQuality,
    StateThresholds,
    classify_age,
    is_plausible,
    predict,
)
from mission_service.core.maneuvers import (
    ManeuverLimits,
    Shifted,
    brake_reference,
    landing_reference,
    rebase_stop,
    takeoff_reference,
)
from mission_service.core.mission import MissionInputs, MissionState, Phase, advance, set_blocked
from mission_service.core.planning import PlanRequest, PlanResult
from mission_service.core.profiles import ReferenceSource, blend_onto, sample_many
from mission_service.core.reference import ReferenceLimits
from mission_service.core.rotations import yaw_of_quat
from mission_service.core.spacetime import MovingDisk
from mission_service.core.terrain import Terrain
from mission_service.core.vehicle import (
    AutopilotStatus,
    LandedState,
    RequestKind,
    RequestOutcome,
    Tick,
    VehicleRequest,
    VehicleRequestDone,
    VehicleSample,
)
from mission_service.types import AttitudeRateSetpoint, FloatArray, NoFlyZone

ZONE_SAMPLE_S = 0.1
"""Spacing of the samples of the reference ahead checked against the zones."""
ON_GROUND_HEIGHT_M = 0.5
ON_GROUND_SPEED_M_S = 0.3
"""Without the autopilot's landed state, an armed vehicle this close to the terrain model and
this slow is on the ground (a new mission may take off); else it is in the air."""
NO_CLEARANCE_M = -1.0e4
"""The clearance of a stop during a landing (below clearance already: no floor)."""
CLIMB_BACK_TOLERANCE_M = 0.3
"""A vehicle taken over this far below the MPC's floor first climbs back to it."""
CONTACT_SPEED_M_S = 0.1
CONTACT_DEPTH_M = 0.3
CONTACT_TIME_S = 0.5
"""Touchdown: the vehicle descends slower than CONTACT_SPEED while the descent reference is more
than CONTACT_DEPTH below it, for CONTACT_TIME (the real ground may be above the DEM)."""
LANDED_SETTLE_S = 1.0
"""On the ground, idle thrust this long before the disarm is asked (without a landed state)."""
ESCAPE_MARGIN_M = 1.0
"""An escape aims this far outside the zone that covers the vehicle (then snaps to a free node)."""
LEAD_WINDOW = 8
"""How many recent plan + build times the lead's median is taken over."""
TRACK_CHECK_S = 1.0
"""With tracks about, the reference is checked against them at least this often."""
TRACK_RETRY_S = 2.0
"""Held for a track, a plan toward the goal is asked for again this often."""
TRACK_REPLANS = 2
"""Replans tried for one conflict before the vehicle holds."""
TRAJECTORY_PERIOD_S = 1.0
"""The trajectory ahead is handed out at least this often (and whenever it changes)."""
HOLD_WATCH_S = 10.0
"""A hover is left when a track's disk would reach it within this."""
JOIN_TOLERANCE = 1e-6
JOIN_CHECK_S = 10.0
"""A reference about to be switched in is checked this far ahead (``_fits_the_world``)."""
GROUND_TOLERANCE_M = 0.5
"""How far below the ground a reference may dip there before it is refused (a landing's end)."""
"""A plan whose start differs more than this (m, m/s, m/s^2) from the state flown at its switch is
blended in, so that the reference never jumps."""


class Stage(StrEnum):
    """The vehicle's lifecycle as the director drives it (module docstring)."""

    IDLE = "idle"
    ENGAGING = "engaging"
    FLYING = "flying"
    LANDED = "landed"
    LINK_DOWN = "link_down"
    RESUMING = "resuming"
    PASSIVE = "passive"
    STOPPING = "stopping"
    STOPPED = "stopped"


class Purpose(StrEnum):
    """What a plan request is for."""

    GROUND = "ground"
    """A new mission from the ground: the route from the vehicle's position, from rest."""
    ROUTE = "route"
    """During the take-off: the route flown after it, from its first point at rest."""
    FLIGHT = "flight"
    """In the air: continue from the reference's state at the switch."""


@dataclass(frozen=True)
class DirectorParams:
    """Everything the director needs that does not change while it runs.

    ``limits``: the vehicle's reference limits (its ``speed_m_s`` is the default cruise);
    ``mpc_acc_*``/``fallback_brake_time_s``: the MPC's boxes for the braking fallback; the times
    are seconds of the tick clock.
    """

    period_s: float
    hold_s: float
    clearance_m: float
    limits: ReferenceLimits
    default_alpha: float
    flatness: FlatnessParams
    acc_xy_max_m_s2: float
    acc_z_min_m_s2: float
    acc_z_max_m_s2: float
    fallback_brake_time_s: float
    thresholds: StateThresholds = field(default_factory=StateThresholds)
    plausibility: Plausibility = field(default_factory=Plausibility)
    resume_after_link_loss: bool = False
    connect_timeout_s: float = 30.0
    stream_before_mode_s: float = 1.2
    mode_grace_s: float = 1.5
    mode_attempts: int = 5
    arm_attempts: int = 3
    retry_after_s: float = 0.5
    plan_timeout_s: float = 2.0
    plan_timeout_factor: float = 5.0
    command_timeout_s: float = 0.8
    land_timeout_s: float = 30.0
    """A landing not ended (on the ground and disarmed) this long after it began is handed to
    the autopilot's own land mode."""
    autoland_wait_s: float = 30.0
    brake_lookahead_s: float = 2.0
    lead_margin_s: float = 0.005
    late_ticks: int = 2
    influence_m: float = 2.0
    """A removed zone concerns the path when the path passes within its radius plus this."""
    max_position_disagreement_m: float = 5.0
    """GLOBAL_POSITION_INT farther than this from the local position on WGS84: no engage; in
    flight an event and a hold."""
    takeover_hold_s: float = 3.0
    """After a take-over, how long the vehicle holds where it is before anything else."""
    flavour: str = "px4"
    """Only named in events."""


@dataclass(frozen=True)
class Mission:
    """One mission: where to, how, and where it took off (for ``return``)."""

    mission_id: str
    goal_xy: tuple[float, float]
    speed_m_s: float
    alpha: float
    home_xy: tuple[float, float]
    returning: bool = False


@dataclass(frozen=True, eq=False)
class _Switch:
    """A reference to fly from ``t_switch_s`` (a replan's answer)."""

    version: int
    reference: ReferenceSource
    t_switch_s: float
    received_s: float
    threat_id: str | None
    reason: str
    path_xy_m: FloatArray


@dataclass(frozen=True)
class _Pending:
    """An operator command waiting for its plan."""

    command_id: int
    mission: Mission
    received_s: float
    kind: str


@dataclass(frozen=True, eq=False)
class _Outstanding:
    """The newest plan request, and what it was for."""

    request: PlanRequest
    purpose: Purpose
    requested_s: float
    pending: _Pending | None
    escape: bool


class _Outputs:
    """What one step collects (turned into the frozen :class:`TickResult` at the end)."""

    def __init__(self) -> None:
        self.events: list[DirectorEvent] = []
        self.replies: list[CommandReply] = []
        self.plan_requests: list[PlanRequest] = []
        self.vehicle_requests: list[VehicleRequest] = []
        self.plans: list[PlanAdopted] = []
        self.restart_planner = False


def _mismatch(
    a: tuple[FloatArray, FloatArray, FloatArray],
    b: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
) -> float:
    """The largest difference of position, velocity or acceleration between two states."""
    return max(float(np.abs(x - y).max()) for x, y in zip(a, b[:3], strict=True))


def _xy(res: PlanResult) -> FloatArray:
    assert res.path is not None
    return np.asarray(res.path.waypoints_m, dtype=np.float64)[:, :2]


class FlightDirector:
    """The mission state machine and the control step (module docstring).

    ``controller`` is the MPC tracker it flies with (made by ``MissionSetup.controller``).
    """

    def __init__(
        self, params: DirectorParams, terrain: Terrain, controller: FlightController
    ) -> None:
        self.params = params
        self.terrain = terrain
        self._controller = controller
        self._maneuver = ManeuverLimits(params.limits, params.clearance_m)
        self._stage = Stage.IDLE
        self._streaming = False
        self._mission: Mission | None = None
        self._phase = MissionState(Phase.DONE, 0.0)
        self._reference: ReferenceSource | None = None
        self._route: ReferenceSource | None = None
        self._route_offset_s = 0.0
        """How much later than its own clock the route is flown (the take-off's end)."""
        self._end_of: tuple[ReferenceSource | None, FloatArray] = (None, np.zeros(3))
        """The reference whose end position is cached, and that position."""
        self._switch: _Switch | None = None
        self._outstanding: _Outstanding | None = None
        self._version = 0
        self._plan_version = 0
        self._plan_xy = np.zeros((0, 2))
        self._plan_cum_m = np.zeros(0)
        self._zones: tuple[NoFlyZone, ...] = ()
        self._movers: tuple[MovingDisk, ...] = ()
        """Moving threats (their disks grown by the margin)."""
        self._traffic: tuple[MovingDisk, ...] = ()
        """The peers this vehicle gives way to (:class:`TrafficChanged`)."""
        self._deconflict = DeconflictLimits.for_vehicle(params.limits)
        self._checked: tuple[object, object] | None = None
        """The (reference, switch) last checked against the tracks."""
        self._next_check_s = -math.inf
        self._track_replans = 0
        self._track_retry_s = -math.inf
        self._published_s = -math.inf
        self._escaping = False
        self._airborne = False
        """Engaging a vehicle already in the air (:class:`TakeOver`): hold it, no take-off."""
        self._deferred: Fly | None = None
        """A fly received while taking an airborne vehicle over, handled once it is done."""
        self._settle_until_s: float | None = None
        self._climbing = False
        """After a take-over: hold in place until then, then climb back to the floor if below it,
        then fly the deferred mission (a replan from below the MPC's floor would be kicked up by
        the floor's slack)."""
        self._pause_reason = ""
        self._paused_from = Phase.TRACK
        self._round_trips_s: deque[float] = deque(maxlen=LEAD_WINDOW)
        self._lead_s = 0.05
        self._planner_down = False
        # telemetry
        self._last_sample_id: int | None = None
        self._good: tuple[FloatArray, FloatArray] | None = None
        self._good_rx_s = -math.inf
        self._attitude: FloatArray | None = None
        self._reboots_seen = 0
        self._tel_armed = False
        self._landed_state = LandedState.UNDEFINED
        self._quality: StateQuality | None = None
        self._contact_since_s: float | None = None
        """Since when the ground has held the landing vehicle (touchdown after CONTACT_TIME_S)."""
        self._land_started_s = math.inf
        # vehicle requests
        self._request_id = 0
        self._asked: VehicleRequest | None = None
        self._attempts = 0
        self._retry_at_s = -math.inf
        self._mode_ok = False
        self._stage_since_s = 0.0
        self._engaged_at_s = math.inf
        self._handover = False
        self._link_down: tuple[float, float] | None = None
        """(the last sample before the loss, when the loss was seen) while the link is down."""
        self._back_rx_s: float | None = None
        """When the first sample after the gap arrived (the link is back once a heartbeat too)."""
        self._counters = DirectorCounters()

    # -- public ---------------------------------------------------------------------------------
    @property
    def stage(self) -> Stage:
        """The current stage."""
        return self._stage

    @property
    def phase(self) -> MissionState:
        """The flight phase (meaningful while flying)."""
        return self._phase

    @property
    def mission(self) -> Mission | None:
        """The mission in force, if any."""
        return self._mission

    @property
    def reference(self) -> ReferenceSource | None:
        """The reference flown now."""
        return self._reference

    def step(self, tick: Tick, commands: Sequence[Command] = ()) -> TickResult:
        """One control period at ``tick.t_s``: apply ``commands``, supervise, control."""
        out = _Outputs()
        t = tick.t_s
        flown = (self._reference, self._switch)
        quality, p, v = self._observe(tick, out)
        self._supervise(t, tick.autopilot, quality, out)
        for command in commands:
            self._handle(command, t, tick, out)
        self._sequence(t, tick, quality, out)
        setpoint, record, fallback = self._control(t, tick, quality, p, v, out)
        changed = flown != (self._reference, self._switch)
        trajectory = None
        if changed or t - self._published_s >= TRAJECTORY_PERIOD_S:
            points = self.trajectory_ahead(t)
            if points is not None:
                self._published_s = t
                trajectory = PublishedTrajectory(t, points)
        return TickResult(
            setpoint=setpoint if self._streaming else None,
            quality=quality,
            status=self._status(t, p, v),
            counters=self._counters,
            record=record,
            events=tuple(out.events),
            replies=tuple(out.replies),
            plan_requests=tuple(out.plan_requests),
            vehicle_requests=tuple(out.vehicle_requests),
            plans=tuple(out.plans),
            restart_planner=out.restart_planner,
            finished=self._stage is Stage.STOPPED,
            fallback=fallback,
            reference_changed=changed,
            trajectory=trajectory,
        )

    def trajectory_ahead(self, t_s: float) -> FloatArray | None:
        """What will be flown from ``t_s`` (a scheduled switch included) at the publication's
        times (:func:`~mission_service.core.fleet.trajectory_times`), ``(N, 3)``; off a flight,
        the vehicle's position held; None before any telemetry."""
        ref, sw = self._reference, self._switch
        if self._stage not in (Stage.FLYING, Stage.STOPPING) or ref is None:
            if self._good is None:
                return None
            ts = trajectory_times(t_s, t_s)
            return np.repeat(self._good[0][None, :], ts.size, axis=0)
        end = ref.t_end_s if sw is None else max(ref.t_end_s, sw.reference.t_end_s)
        ts = trajectory_times(t_s, end)
        points = sample_many(ref, ts)[0]
        if sw is not None:
            later = ts >= sw.t_switch_s
            if later.any():
                points[later] = sample_many(sw.reference, ts[later])[0]
        return points

    # -- bookkeeping ----------------------------------------------------------------------------
    def _count(self, **increments: int) -> None:
        values = {k: getattr(self._counters, k) + n for k, n in increments.items()}
        self._counters = replace(self._counters, **values)

    def _emit(self, out: _Outputs, kind: str, t: float, **fields: Any) -> None:
        if self._mission is not None and "mission_id" not in fields:
            fields["mission_id"] = self._mission.mission_id
        out.events.append(event(kind, t, fields))

    def _set_stage(self, stage: Stage, t: float) -> None:
        if stage in (Stage.IDLE, Stage.PASSIVE, Stage.STOPPED):
            self._airborne = False
            self._deferred = None
            self._settle_until_s = None
            self._climbing = False
        self._stage = stage
        self._stage_since_s = t
        self._asked = None
        self._attempts = 0
        self._retry_at_s = -math.inf

    def _reply(
        self, out: _Outputs, command_id: int, accepted: bool, reason: str, mission_id: str | None
    ) -> None:
        out.replies.append(CommandReply(command_id, accepted, mission_id, reason))
        if accepted:
            self._count(commands_accepted=1)
        else:
            self._count(commands_refused=1)

    # -- telemetry ------------------------------------------------------------------------------
    def _observe(
        self, tick: Tick, out: _Outputs
    ) -> tuple[StateQuality | None, FloatArray | None, FloatArray | None]:
        """The state the director flies on: the newest plausible sample, predicted over its age
        when bridged (:mod:`mission_service.core.link_health`)."""
        t = tick.t_s
        s = tick.vehicle
        if s is not None and s.sample_id != self._last_sample_id:
            self._last_sample_id = s.sample_id
            self._accept_sample(t, s, out)
        if s is not None and s.attitude_q is not None and np.isfinite(s.attitude_q).all():
            fresh = s.attitude_age_s <= self.params.thresholds.state_timeout_s
            self._attitude = s.attitude_q if fresh else None
        if tick.autopilot is not None:
            self._tel_armed = tick.autopilot.armed
            self._landed_state = tick.autopilot.landed_state
        if self._good is None:
            return None, None, None
        age = t - self._good_rx_s
        if s is not None and s.attitude_q is not None and self._stage is Stage.FLYING:
            age = max(age, s.attitude_age_s)
        quality = classify_age(age, self.params.thresholds)
        self._quality = quality
        p, v = self._good
        if quality is not StateQuality.FRESH:
            p, v = predict(p, v, self._controller.last_acceleration_m_s2, t - self._good_rx_s)
            if quality is StateQuality.BRIDGED and self._stage is Stage.FLYING:
                self._count(bridged=1)
        return quality, p, v

    def _accept_sample(self, t: float, s: VehicleSample, out: _Outputs) -> None:
        rx = t - s.age_s
        dt = rx - self._good_rx_s
        if not is_plausible(self._good, s.position_m, s.velocity_m_s, dt, self.params.plausibility):
            self._count(rejected_samples=1)
            if self._counters.rejected_samples in (1, 10, 100, 1000):
                self._emit(out, "telemetry_rejected", t, count=self._counters.rejected_samples)
            return
        self._good = (np.asarray(s.position_m, dtype=np.float64), np.asarray(s.velocity_m_s))
        self._good_rx_s = rx

    # -- supervision ----------------------------------------------------------------------------
    def _end(self, out: _Outputs, t: float, reason: str) -> None:
        """The mission ends otherwise than complete: stop streaming, someone else has it."""
        self._streaming = False
        if self._mission is not None or self._stage in (Stage.ENGAGING, Stage.FLYING):
            self._emit(out, "mission_ended", t, reason=reason)
        self._mission = None
        self._cancel_plans(out, reason)
        self._set_stage(Stage.PASSIVE, t)

    def _supervise(
        self,
        t: float,
        ap: AutopilotStatus | None,
        quality: StateQuality | None,
        out: _Outputs,
    ) -> None:
        """Reboot, mode change, disarm in flight, link loss: each an event, then the stage."""
        active = (Stage.ENGAGING, Stage.FLYING, Stage.LANDED, Stage.RESUMING, Stage.STOPPING)
        if ap is not None and ap.reboots > self._reboots_seen:
            self._reboots_seen = ap.reboots
            if self._stage in (*active, Stage.LINK_DOWN):
                self._emit(out, "autopilot_reboot", t)
                self._end(out, t, "autopilot rebooted (time_boot_ms went back)")
                return
        if self._stage in active and quality in (StateQuality.LOST, None):
            if self._stage in (Stage.FLYING, Stage.RESUMING) and self._good is not None:
                self._streaming = False
                self._link_down = (self._good_rx_s, t)
                self._set_stage(Stage.LINK_DOWN, t)
                silent = round(t - self._good_rx_s, 3)
                self._emit(out, "link_lost", t, silent_s=silent, stopped_streaming=True)
            elif self._stage is not Stage.STOPPING:
                self._end(out, t, "link lost")
            return
        if self._stage is Stage.PASSIVE and ap is not None and not ap.armed:
            self._set_stage(Stage.IDLE, t)
            return
        if self._stage is not Stage.FLYING or ap is None:
            return
        heard_since_engaged = t - ap.heartbeat_age_s > self._engaged_at_s
        if t - self._engaged_at_s <= self.params.mode_grace_s or not heard_since_engaged:
            return
        apart = ap.position_disagreement_m
        held = self._phase.phase is Phase.PAUSE and self._pause_reason == "position"
        if apart is not None and apart > self.params.max_position_disagreement_m and not held:
            self._emit(out, "position_mismatch", t, apart_m=round(apart, 2))
            if self._phase.phase is not Phase.LAND:
                self._pause(t, "position", out)
        if not ap.in_control_mode:
            self._emit(out, "mode_changed", t, custom_mode=ap.custom_mode)
            self._end(
                out,
                t,
                f"autopilot left offboard/guided (custom_mode {ap.custom_mode:#x}): "
                "failsafe or pilot takeover",
            )
        elif not ap.armed:
            self._emit(out, "disarmed_in_flight", t)
            self._end(out, t, "the autopilot disarmed during the mission")

    # -- commands -------------------------------------------------------------------------------
    def _handle(self, command: Command, t: float, tick: Tick, out: _Outputs) -> None:
        match command:
            case Fly():
                self._on_fly(command, t, out)
            case Hold():
                self._on_hold(command.command_id, t, out)
            case Resume():
                self._on_resume(command.command_id, t, out)
            case Land():
                self._on_land(command.command_id, t, out)
            case Return():
                self._on_return(command.command_id, t, out)
            case Stop():
                self._on_stop(t, out)
            case TakeOver():
                self._on_takeover(command.mission_id, t, out)
            case ZonesChanged():
                self._on_zones(command.change, t, out)
            case TrafficChanged():
                self._traffic = command.tracks
                self._checked = None
            case PlanAnswer():
                self._on_answer(command.result, t, out)
            case PlannerFailed():
                self._on_planner_failed(command.reason, t, out)
            case PlannerReady():
                self._on_planner_ready(t, out)
            case VehicleRequestDone():
                self._on_request_done(command, t, out)

    def _goal_problem(self, goal: tuple[float, float]) -> str | None:
        x, y = goal
        if not (math.isfinite(x) and math.isfinite(y)) or not bool(self.terrain.contains(x, y)):
            xmin, xmax, ymin, ymax = self.terrain.extent_m
            return (
                f"goal ({x:g}, {y:g}) is off the terrain "
                f"[{xmin:g}, {xmax:g}] x [{ymin:g}, {ymax:g}]"
            )
        ix, iy = self.terrain.cell_of(x, y)
        if not bool(self.terrain.valid[int(iy), int(ix)]):
            return f"goal ({x:g}, {y:g}): the terrain has no data there"
        zone = covering(self._zones, np.array(goal))
        if zone is not None:
            return (
                f"goal ({x:g}, {y:g}) is inside the no-fly zone at "
                f"({zone.x_m:g}, {zone.y_m:g}) r={zone.radius_m:g}"
            )
        return None

    def _on_ground(self) -> bool:
        """The autopilot's landed state where it says; else within ``ON_GROUND_HEIGHT_M`` of the
        terrain model and nearly still."""
        if self._landed_state is not LandedState.UNDEFINED:
            return self._landed_state is LandedState.ON_GROUND
        if self._good is None:
            return False
        p, v = self._good
        height = float(p[2]) - float(self.terrain.height_at(p[0], p[1]))
        return height <= ON_GROUND_HEIGHT_M and float(np.linalg.norm(v)) <= ON_GROUND_SPEED_M_S

    def _refusal(self) -> str | None:
        """Why no command can be taken now, if so."""
        if self._stage is Stage.PASSIVE:
            return "the pilot or a failsafe has the vehicle"
        if self._stage in (Stage.LINK_DOWN, Stage.RESUMING) or self._good is None:
            return "the link to the autopilot is down"
        if self._stage in (Stage.STOPPING, Stage.STOPPED):
            return "the service is stopping"
        if self._outstanding is not None and self._outstanding.pending is not None:
            return "another command is being planned"
        return None

    def _on_fly(self, cmd: Fly, t: float, out: _Outputs) -> None:
        taking_over = (self._stage is Stage.ENGAGING and self._airborne) or (
            self._settle_until_s is not None
        )
        if taking_over and self._deferred is None:
            self._deferred = cmd  # flown from the hover once control is taken and settled
            return
        if taking_over:
            self._reply(out, cmd.command_id, False, "taking over: wait", None)
            return
        refusal = self._refusal() or self._goal_problem(cmd.goal_xy)
        if refusal is None and self._stage in (Stage.ENGAGING, Stage.LANDED):
            refusal = f"busy: {self._stage.value}"
        if refusal is None and self._stage is Stage.FLYING and self._phase.phase is Phase.LAND:
            refusal = "landing: wait until landed"
        if refusal is None and self._stage is Stage.IDLE:
            if self._good is None or self._quality not in (
                StateQuality.FRESH,
                StateQuality.BRIDGED,
            ):
                refusal = "no fresh telemetry from the autopilot"
            elif self._tel_armed and not self._on_ground():
                refusal = "the vehicle is armed and in the air"
        if refusal is not None:
            self._reply(out, cmd.command_id, False, refusal, None)
            return
        speed = cmd.speed_m_s if cmd.speed_m_s is not None else self.params.limits.speed_m_s
        alpha = cmd.alpha if cmd.alpha is not None else self.params.default_alpha
        if self._stage is Stage.IDLE:
            assert self._good is not None
            p = self._good[0]
            mission = Mission(cmd.mission_id, cmd.goal_xy, speed, alpha, (float(p[0]), float(p[1])))
            pending = _Pending(cmd.command_id, mission, t, "fly")
            self._request(out, t, Purpose.GROUND, "mission", None, t, mission, pending=pending)
            return
        assert self._mission is not None
        mission = replace(
            self._mission,
            mission_id=cmd.mission_id,
            goal_xy=cmd.goal_xy,
            speed_m_s=speed,
            alpha=alpha,
            returning=False,
        )
        self._request_in_flight(
            out, t, "goal", None, t, mission, _Pending(cmd.command_id, mission, t, "fly")
        )

    def _flying_refusal(self, t: float, out: _Outputs, command_id: int) -> bool:
        if self._stage is Stage.FLYING and self._mission is not None:
            return False
        reason = (
            "no mission in flight"
            if self._stage in (Stage.IDLE, Stage.LANDED)
            else (f"not flying ({self._stage.value})")
        )
        self._reply(out, command_id, False, reason, None)
        return True

    def _on_hold(self, command_id: int, t: float, out: _Outputs) -> None:
        if self._flying_refusal(t, out, command_id):
            return
        assert self._mission is not None
        if self._phase.phase is Phase.PAUSE and self._pause_reason == "operator":
            self._reply(out, command_id, True, "already holding", self._mission.mission_id)
            return
        self._pause(t, "operator", out)
        self._reply(out, command_id, True, "", self._mission.mission_id)

    def _on_resume(self, command_id: int, t: float, out: _Outputs) -> None:
        if self._flying_refusal(t, out, command_id):
            return
        assert self._mission is not None
        if self._phase.phase is not Phase.PAUSE or self._pause_reason != "operator":
            self._reply(out, command_id, False, "not holding", self._mission.mission_id)
            return
        if self._paused_from is Phase.LAND:
            self._start_landing(t)
            self._reply(out, command_id, True, "", self._mission.mission_id)
            return
        pending = _Pending(command_id, self._mission, t, "resume")
        self._request_in_flight(out, t, "resume", None, t, self._mission, pending)

    def _on_land(self, command_id: int, t: float, out: _Outputs) -> None:
        if self._flying_refusal(t, out, command_id):
            return
        assert self._mission is not None
        if self._phase.phase is not Phase.LAND:
            self._cancel_plans(out, "superseded by land")
            self._start_landing(t)
        self._reply(out, command_id, True, "", self._mission.mission_id)

    def _on_return(self, command_id: int, t: float, out: _Outputs) -> None:
        if self._flying_refusal(t, out, command_id):
            return
        assert self._mission is not None
        if self._phase.phase is Phase.LAND:
            self._reply(out, command_id, False, "landing", self._mission.mission_id)
            return
        mission = replace(self._mission, goal_xy=self._mission.home_xy, returning=True)
        self._request_in_flight(
            out, t, "return", None, t, mission, _Pending(command_id, mission, t, "return")
        )

    def _on_takeover(self, mission_id: str, t: float, out: _Outputs) -> None:
        if self._stage is not Stage.IDLE or self._good is None or not self._tel_armed:
            self._emit(out, "takeover_refused", t, stage=self._stage.value, armed=self._tel_armed)
            return
        p, v = self._good
        here = (float(p[0]), float(p[1]))
        prm = self.params
        self._mission = Mission(mission_id, here, prm.limits.speed_m_s, prm.default_alpha, here)
        self._reference = brake_reference(t, p, v, np.zeros(3), self.terrain, self._maneuver)
        self._phase = MissionState(Phase.PAUSE, t)
        self._pause_reason = "takeover"
        self._airborne = True
        self._set_stage(Stage.ENGAGING, t)
        self._mode_ok = False
        self._streaming = True
        self._controller.reset()
        self._emit(out, "taking_over", t)
        self._emit(out, "mission_accepted", t, goal=list(here))

    def _on_stop(self, t: float, out: _Outputs) -> None:
        self._emit(out, "stop_requested", t)
        airborne = (
            self._stage in (Stage.FLYING, Stage.RESUMING) and self._phase.phase is not Phase.DONE
        )
        if airborne or (self._stage is Stage.ENGAGING and self._tel_armed):
            self._set_stage(Stage.STOPPING, t)
            return
        self._streaming = False
        self._cancel_plans(out, "the service is stopping")
        self._set_stage(Stage.STOPPED, t)

    # -- vehicle requests -----------------------------------------------------------------------
    def _ask(self, kind: RequestKind, out: _Outputs) -> None:
        self._request_id += 1
        self._asked = VehicleRequest(self._request_id, kind)
        out.vehicle_requests.append(self._asked)

    def _on_request_done(self, done: VehicleRequestDone, t: float, out: _Outputs) -> None:
        if self._asked is None or done.request_id != self._asked.request_id:
            return
        self._asked = None
        ok = done.outcome is RequestOutcome.ACCEPTED
        kind = done.kind
        if self._stage in (Stage.ENGAGING, Stage.RESUMING) and kind is RequestKind.CONTROL_MODE:
            if ok:
                self._mode_ok = True
                self._attempts = 0
                return
            self._refused(
                out,
                t,
                "mode_refused",
                done,
                self.params.mode_attempts,
                "the autopilot refused the offboard/guided mode",
            )
        elif self._stage is Stage.ENGAGING and kind is RequestKind.ARM:
            if ok:
                self._begin_flight(t, out, already_armed=False)
                return
            self._refused(
                out,
                t,
                "arm_refused",
                done,
                self.params.arm_attempts,
                "the autopilot refused to arm",
            )
        elif self._stage is Stage.LANDED and kind is RequestKind.DISARM and not ok:
            # the autopilot does not believe it has landed yet: ask again (the land timeout
            # hands over to its own land mode)
            self._emit(out, "disarm_refused", t, result=done.code)
            self._retry_at_s = t + self.params.retry_after_s
        elif self._stage is Stage.STOPPING and kind is RequestKind.HOLD_MODE:
            self._emit(out, "hold_commanded", t, result=done.code)
            self._streaming = False
            self._mission = None
            self._set_stage(Stage.STOPPED, t)

    def _refused(
        self, out: _Outputs, t: float, kind: str, done: VehicleRequestDone, attempts: int, why: str
    ) -> None:
        self._emit(out, kind, t, attempt=self._attempts, result=done.code)
        self._attempts += 1
        if self._attempts >= attempts:
            self._end(out, t, why)
        else:
            self._retry_at_s = t + self.params.retry_after_s

    # -- the stage machine ----------------------------------------------------------------------
    def _sequence(self, t: float, tick: Tick, quality: StateQuality | None, out: _Outputs) -> None:
        self._check_deadlines(t, out)
        ap = tick.autopilot
        prm = self.params
        if self._stage is Stage.FLYING and self._settle_until_s is not None:
            self._settle(t, out)
        if (
            self._stage is Stage.FLYING
            and self._phase.phase is Phase.LAND
            and t - self._land_started_s > prm.land_timeout_s
        ):
            self._hand_over_landing(t, out, "no touchdown within land_timeout_s")
            return
        if self._stage is Stage.ENGAGING:
            self._sequence_engaging(t, ap, out)
        elif self._stage is Stage.LINK_DOWN:
            self._sequence_link_down(t, ap, quality, out)
        elif self._stage is Stage.RESUMING:
            if self._mode_ok:
                self._resumed(t, out)
            elif (
                self._asked is None
                and t - self._stage_since_s >= prm.stream_before_mode_s
                and t >= self._retry_at_s
            ):
                self._ask(RequestKind.CONTROL_MODE, out)
        elif self._stage is Stage.LANDED:
            self._sequence_landed(t, ap, out)
        elif self._stage is Stage.STOPPING and self._asked is None:
            self._ask(RequestKind.HOLD_MODE, out)

    def _settle(self, t: float, out: _Outputs) -> None:
        """After a take-over: the hold in place, then a gentle climb to the floor (if the
        autopilot let the vehicle down below it), then the deferred mission."""
        assert self._settle_until_s is not None
        if t < self._settle_until_s or self._reference is None:
            return
        if t < self._reference.t_end_s:
            return  # the climb goes on
        if self._good is not None and self._climbing is False:
            p, v = self._good
            floor = float(
                self.terrain.max_height_within(p[0], p[1], self.params.limits.tracking_bound_m)
            )
            if float(p[2]) < floor + self.params.clearance_m - CLIMB_BACK_TOLERANCE_M:
                self._climbing = True
                self._reference = rebase_stop(t, p, v, self.terrain, self._maneuver)
                self._emit(out, "climbing_to_clearance", t)
                return
        self._settle_until_s = None
        self._climbing = False
        self._pause_reason = "operator"
        deferred, self._deferred = self._deferred, None
        if deferred is not None:
            self._on_fly(deferred, t, out)

    def _sequence_engaging(self, t: float, ap: AutopilotStatus | None, out: _Outputs) -> None:
        prm = self.params
        if self._asked is not None or t < self._retry_at_s:
            return
        if self._mode_ok:
            if ap is not None and ap.armed:
                self._begin_flight(t, out, already_armed=True)
            else:
                self._ask(RequestKind.ARM, out)
            return
        if t - self._stage_since_s < prm.stream_before_mode_s:
            return
        apart = None if ap is None else ap.position_disagreement_m
        if apart is not None and apart > prm.max_position_disagreement_m:
            self._end(
                out,
                t,
                f"the autopilot's GPS and local positions are {apart:.1f} m apart "
                f"(more than {prm.max_position_disagreement_m:g} m): not engaging",
            )
            return
        if self._attitude is None:
            if t - self._stage_since_s > prm.connect_timeout_s:
                self._end(out, t, "no fresh ATTITUDE_QUATERNION from the autopilot")
            return
        self._ask(RequestKind.CONTROL_MODE, out)

    def _sequence_link_down(
        self, t: float, ap: AutopilotStatus | None, quality: StateQuality | None, out: _Outputs
    ) -> None:
        assert self._link_down is not None
        down_since, seen_at = self._link_down
        fresh = quality in (StateQuality.FRESH, StateQuality.BRIDGED)
        if fresh and self._back_rx_s is None:
            self._back_rx_s = self._good_rx_s  # the first sample after the gap
        heard = ap is not None and t - ap.heartbeat_age_s > seen_at
        if not (fresh and heard):
            if t - down_since > self.params.connect_timeout_s:
                self._end(out, t, f"link lost: no telemetry for {t - down_since:.1f} s")
            return
        assert ap is not None and self._back_rx_s is not None
        self._link_down = None
        down_s = self._back_rx_s - down_since
        self._back_rx_s = None
        resume = self.params.resume_after_link_loss
        self._emit(
            out,
            "link_restored",
            t,
            down_s=round(down_s, 3),
            custom_mode=ap.custom_mode,
            armed=ap.armed,
            resume=resume,
        )
        if not resume:
            self._end(
                out,
                t,
                f"link lost for {down_s:.1f} s; resume_after_link_loss is "
                f"false: the vehicle stays with the autopilot (custom_mode {ap.custom_mode:#x}, "
                f"{'armed' if ap.armed else 'disarmed'})",
            )
            return
        if not ap.armed:
            self._end(out, t, "link restored but the autopilot has disarmed")
            return
        self._set_stage(Stage.RESUMING, t)
        self._mode_ok = False
        self._streaming = True
        self._rebase(t)

    def _resumed(self, t: float, out: _Outputs) -> None:
        self._set_stage(Stage.FLYING, t)
        self._rebase(t)
        self._engaged_at_s = t
        self._emit(out, "resumed", t, phase=self._phase.phase.value)
        if self._phase.phase is Phase.TRACK and self._reference is not None and self._mission:
            self._request(
                out,
                t,
                Purpose.FLIGHT,
                "link_restored",
                None,
                t,
                self._mission,
                not_before_s=self._reference.t_end_s,
            )

    def _sequence_landed(self, t: float, ap: AutopilotStatus | None, out: _Outputs) -> None:
        """On the ground: idle thrust; disarm once the autopilot says ON_GROUND (its land
        detector wants low thrust for a while), or after ``LANDED_SETTLE_S`` where it says
        nothing; a refusal is asked again; past ``land_timeout_s`` from the start of the landing
        the autopilot's own land mode takes over (MAV_CMD_NAV_LAND)."""
        prm = self.params
        if ap is not None and not ap.armed:
            self._emit(out, "disarmed", t)
            self._complete(t, out)
            return
        if self._handover:
            if t - self._stage_since_s > prm.autoland_wait_s:
                self._end(out, t, "the autopilot did not disarm after its own landing")
            return
        if t - self._land_started_s > prm.land_timeout_s:
            self._hand_over_landing(t, out, "not disarmed within land_timeout_s")
            return
        if self._asked is not None or t < self._retry_at_s:
            return
        settled = t - self._stage_since_s >= LANDED_SETTLE_S
        on_ground = self._landed_state is LandedState.ON_GROUND or (
            self._landed_state is LandedState.UNDEFINED and settled
        )
        if on_ground:
            self._ask(RequestKind.DISARM, out)

    def _hand_over_landing(self, t: float, out: _Outputs, why: str) -> None:
        """The autopilot lands by itself (MAV_CMD_NAV_LAND); the stream stops."""
        self._emit(out, "land_handover", t, reason=why)
        self._set_stage(Stage.LANDED, t)
        self._handover = True
        self._streaming = False
        self._ask(RequestKind.LAND_MODE, out)

    def _complete(self, t: float, out: _Outputs) -> None:
        self._emit(out, "mission_completed", t)
        self._mission = None
        self._streaming = False
        self._set_stage(Stage.IDLE, t)

    def _check_deadlines(self, t: float, out: _Outputs) -> None:
        """Command replies within ``command_timeout_s``; the planner's watchdog."""
        o = self._outstanding
        if o is None:
            return
        if o.pending is not None and t - o.pending.received_s > self.params.command_timeout_s:
            self._reply(
                out,
                o.pending.command_id,
                False,
                f"no plan within {self.params.command_timeout_s:g} s (planner busy)",
                None,
            )
            self._outstanding = replace(o, pending=None)
            if (
                o.purpose is Purpose.GROUND
                or self._mission is None
                or self._phase.phase is Phase.PAUSE
            ):
                # nothing to fly meanwhile (a hold stays a hold: the refusal changes nothing)
                self._outstanding = None
                self._version += 1
            else:
                self._replan_current(t, out, "threat")
            return
        timeout = max(
            self.params.plan_timeout_s,
            self.params.plan_timeout_factor
            * (np.median(self._round_trips_s) if self._round_trips_s else 0.0),
        )
        if not self._planner_down and t - o.requested_s > timeout:
            self._emit(
                out,
                "planner_timeout",
                t,
                version=o.request.version,
                waited_s=round(t - o.requested_s, 3),
            )
            out.restart_planner = True
            self._planner_failed(t, out)

    # -- planning -------------------------------------------------------------------------------
    def _cancel_plans(self, out: _Outputs, why: str) -> None:
        """Forget the outstanding request and the scheduled switch; a command waiting for that
        request is refused (``why``)."""
        o = self._outstanding
        if o is not None and o.pending is not None:
            self._reply(out, o.pending.command_id, False, why, None)
        self._version += 1
        self._outstanding = None
        self._switch = None

    def _update_lead(self, round_trip_s: float) -> None:
        """Lead = median of the recent round trips (asked at one tick, answered at a later one:
        the plan, the build and every hand-over on the way) + one period + a margin, so that a
        typical answer is here the tick before its switch and is flown from its own start. A
        late one only costs ``late_ticks`` (it is blended in), so the median, not the worst
        case, is the right bet."""
        self._round_trips_s.append(round_trip_s)
        self._lead_s = (
            float(np.median(self._round_trips_s)) + self.params.period_s + self.params.lead_margin_s
        )

    def _state_at(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(p, v, a) of what will be flown at ``t_s`` (a scheduled switch included)."""
        ref = self._reference
        if self._switch is not None and t_s >= self._switch.t_switch_s:
            ref = self._switch.reference
        assert ref is not None
        p, v, a, _ = ref.sample(t_s)
        return p, v, a

    def _request(
        self,
        out: _Outputs,
        t: float,
        purpose: Purpose,
        reason: str,
        threat_id: str | None,
        received_s: float,
        mission: Mission,
        *,
        pending: _Pending | None = None,
        not_before_s: float = -math.inf,
        goal_xy: tuple[float, float] | None = None,
        escape: bool = False,
    ) -> None:
        """Ask for a plan toward ``mission``'s goal (or ``goal_xy``) for ``purpose``."""
        self._version += 1
        self._count(replans_requested=1)
        initial = None
        t_switch = 0.0
        if purpose is Purpose.GROUND:
            assert self._good is not None
            start = (float(self._good[0][0]), float(self._good[0][1]))
        elif purpose is Purpose.ROUTE:
            assert self._route is not None
            p0 = self._route.sample(self._route.t0_s)[0]
            start = (float(p0[0]), float(p0[1]))
        else:
            t_switch = max(t + self._lead_s, not_before_s)
            initial = self._state_at(t_switch)
            start = (float(initial[0][0]), float(initial[0][1]))
        req = PlanRequest(
            version=self._version,
            reason=reason,
            threat_id=threat_id,
            start_xy=start,
            goal_xy=goal_xy if goal_xy is not None else mission.goal_xy,
            no_fly=self._zones + (self._swept(t) if reason in ("deconflict", "evade") else ()),
            t_switch_s=t_switch,
            initial=initial,
            received_s=received_s,
            alpha=mission.alpha,
            speed_m_s=mission.speed_m_s,
            goal_to_nearest_valid=escape,
            requested_s=t,
        )
        self._outstanding = _Outstanding(req, purpose, t, pending, escape)
        if not self._planner_down:
            out.plan_requests.append(req)

    def _request_in_flight(
        self,
        out: _Outputs,
        t: float,
        reason: str,
        threat_id: str | None,
        received_s: float,
        mission: Mission,
        pending: _Pending | None = None,
        **kw: Any,
    ) -> None:
        """A plan for the flight in progress: the route during the take-off, else a switch."""
        purpose = Purpose.ROUTE if self._phase.phase is Phase.TAKEOFF else Purpose.FLIGHT
        self._request(
            out, t, purpose, reason, threat_id, received_s, mission, pending=pending, **kw
        )

    def _replan_current(
        self,
        t: float,
        out: _Outputs,
        reason: str,
        threat_id: str | None = None,
        received_s: float | None = None,
    ) -> None:
        assert self._mission is not None
        self._request_in_flight(
            out, t, reason, threat_id, t if received_s is None else received_s, self._mission
        )

    def _on_answer(self, res: PlanResult, t: float, out: _Outputs) -> None:
        req = res.request
        if req.version > 0 and math.isfinite(req.requested_s):
            self._update_lead(t - req.requested_s)
        o = self._outstanding
        if o is None or req.version != o.request.version:
            return  # superseded or cancelled
        self._outstanding = None
        pending = o.pending
        if res.error is not None or res.trajectory is None or res.path is None:
            self._count(no_path=1)
            if pending is not None:
                self._reply(out, pending.command_id, False, f"unreachable: {res.error}", None)
                if (
                    o.purpose is not Purpose.GROUND
                    and self._mission is not None
                    and self._blocked_by_zones()
                ):
                    self._replan_current(t, out, "threat")
                return
            self._no_path(t, o, res.error or "", out)
            return
        mission = pending.mission if pending is not None else self._mission
        if mission is None:
            return
        if pending is not None:
            if self._mission is not None and self._mission.mission_id != mission.mission_id:
                self._emit(out, "mission_ended", t, reason="superseded by a new mission")
            new_mission = self._mission is None or self._mission.mission_id != mission.mission_id
            self._mission = mission
            self._reply(out, pending.command_id, True, "", mission.mission_id)
            if new_mission:
                self._emit(out, "mission_accepted", t, goal=list(mission.goal_xy))
        self._escaping = o.escape
        out.plans.append(
            PlanAdopted(
                req.version,
                req.reason,
                req.threat_id,
                mission.mission_id,
                np.asarray(res.path.waypoints_m),
                np.asarray(res.trajectory.goal_m),
                float(res.trajectory.duration_s),
                t,
                res.plan_ms,
                res.build_ms,
                res.cpu_ms,
            )
        )
        if o.purpose is Purpose.GROUND:
            self._route = res.trajectory
            self._adopt_plan_geometry(_xy(res), req.version)
            self._set_stage(Stage.ENGAGING, t)
            self._mode_ok = False
            self._streaming = True
            return
        if o.purpose is Purpose.ROUTE and self._phase.phase is Phase.TAKEOFF:
            self._replace_route(t, res, req.version)
            return
        self._schedule(t, res, o, out)

    def _adopt_plan_geometry(self, xy: FloatArray, version: int) -> None:
        self._plan_version = version
        self._plan_xy = xy
        self._plan_cum_m = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])

    def _replace_route(self, t: float, res: PlanResult, version: int) -> None:
        """A new route during the take-off: climb to its first point instead."""
        assert res.trajectory is not None and self._reference is not None
        self._route = res.trajectory
        self._adopt_plan_geometry(_xy(res), version)
        p, v, a, _ = self._reference.sample(t)
        start = res.trajectory.sample(res.trajectory.t0_s)[0]
        self._reference = takeoff_reference(t, p, start, self._maneuver)
        if float(np.linalg.norm(v)) > 1e-6 or float(np.linalg.norm(a)) > 1e-6:
            self._reference = blend_onto(
                self._reference,
                t,
                p,
                v,
                a,
                acc_max_m_s2=0.25 * self.params.limits.acc_xy_max_m_s2,
                jerk_max_m_s3=0.25 * self.params.limits.jerk_max_m_s3,
            )

    def _schedule(self, t: float, res: PlanResult, o: _Outstanding, out: _Outputs) -> None:
        """Fly the answer from its switch time, joined to what is flown then.

        A late answer (its switch time reached or past) is joined ``late_ticks`` periods ahead,
        either at its own time or shifted to start then (whichever starts nearer the state flown
        at the join: the shift wins when the vehicle waited at rest for it); any remaining
        difference is blended out (no second plan), so the reference never jumps.
        """
        assert res.trajectory is not None and res.path is not None
        req = res.request
        base: ReferenceSource = res.trajectory
        if o.purpose is Purpose.ROUTE:  # the take-off ended meanwhile: the routes share a clock
            base = Shifted(res.trajectory, self._route_offset_s)
        t_join = req.t_switch_s
        margin = self.params.late_ticks * self.params.period_s
        late = o.purpose is Purpose.ROUTE or t >= t_join
        candidates = [base]
        if late:
            self._count(replans_late=1)
            t_join = t + margin
            if o.purpose is not Purpose.ROUTE:
                candidates.append(Shifted(res.trajectory, t_join - req.t_switch_s))
        flown = self._state_at(t_join)
        reference, mismatch = min(
            ((c, _mismatch(flown, c.sample(t_join))) for c in candidates), key=lambda cm: cm[1]
        )
        if mismatch > JOIN_TOLERANCE:
            lim = self.params.limits
            reference = blend_onto(
                reference,
                t_join,
                *flown,
                acc_max_m_s2=0.3 * lim.acc_xy_max_m_s2,
                jerk_max_m_s3=0.3 * lim.jerk_max_m_s3,
            )
        if not self._fits_the_world(reference, t_join):
            # never fly it: stop where the vehicle is and ask again from there
            self._count(joins_refused=1)
            self._emit(out, "join_refused", t, version=req.version, reason=req.reason)
            self._brake(t, out, reason="join_refused")
            if self._mission is not None and self._outstanding is None:
                self._request_in_flight(
                    out, t, req.reason, req.threat_id, req.received_s, self._mission
                )
            return
        self._switch = _Switch(
            req.version, reference, t_join, req.received_s, req.threat_id, req.reason, _xy(res)
        )

    def _fits_the_world(self, reference: ReferenceSource, t0_s: float) -> bool:
        """Whether ``reference`` stays over the terrain's extent and above its ground for the
        ``JOIN_CHECK_S`` after ``t0_s`` (sampled every control period): a plan or a join that
        fails this is a fault upstream, and is never flown."""
        ts = np.arange(t0_s, t0_s + JOIN_CHECK_S, self.params.period_s)
        p = sample_many(reference, ts)[0]
        if not np.isfinite(p).all():
            return False
        xmin, xmax, ymin, ymax = self.terrain.extent_m
        x, y = p[:, 0], p[:, 1]
        inside = (x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax)
        ground = np.asarray(self.terrain.height_at(x, y), dtype=np.float64)
        return bool(inside.all() and (p[:, 2] >= ground - GROUND_TOLERANCE_M).all())

    def _maybe_switch(self, t: float, out: _Outputs) -> None:
        sw = self._switch
        if sw is None or t < sw.t_switch_s:
            return
        self._switch = None
        self._reference = sw.reference
        self._adopt_plan_geometry(sw.path_xy_m, sw.version)
        took_off = self._phase.phase is Phase.TAKEOFF
        if self._phase.phase in (Phase.PAUSE, Phase.TAKEOFF):
            # a flight plan (an escape during the climb) ends the take-off: the track is that
            # plan, never the route taken up where the climb would have ended
            self._phase = MissionState(Phase.TRACK, t)
        self._phase = set_blocked(self._phase, False, t)
        if took_off:
            self._emit(out, "phase", t, phase=self._phase.log_phase)
        if sw.reason not in ("goal", "return", "resume", "mission"):
            latency_ms = (t - sw.received_s) * 1e3
            self._emit(
                out,
                "replanned",
                t,
                version=sw.version,
                threat_id=sw.threat_id,
                latency_ms=round(latency_ms, 2),
                reason=sw.reason,
            )
        else:  # one mission_started per mission; a resume or a return is a leg of it
            kind = {"resume": "mission_resumed", "return": "returning"}.get(
                sw.reason, "mission_started"
            )
            self._emit(out, kind, t, reason=sw.reason)

    def _no_path(self, t: float, o: _Outstanding, error: str, out: _Outputs) -> None:
        self._emit(out, "no_path", t, reason=error, threat=o.request.threat_id)
        if self._stage is not Stage.FLYING:
            return
        if o.request.reason == "deconflict" and not self._phase.blocked:
            # no way around what the tracks sweep: a longer timing change, else a hold
            self._track_replans = TRACK_REPLANS
            self._checked = None
            return
        if self._phase.phase is Phase.TRACK:
            self._brake(t, out, reason="no_path")
        if (
            not o.escape
            and self._good is not None
            and covering(self._zones, self._good[0]) is not None
        ):
            self._escape(t, out)

    def _blocked_by_zones(self) -> bool:
        return self._phase.phase is Phase.TRACK and self._phase.blocked

    def _planner_failed(self, t: float, out: _Outputs) -> None:
        self._count(planner_failures=1)
        self._planner_down = True
        if (
            self._stage is Stage.FLYING
            and self._phase.phase is Phase.TRACK
            and not self._phase.blocked
        ):
            self._brake(t, out, reason="planner")

    def _on_planner_failed(self, reason: str, t: float, out: _Outputs) -> None:
        self._emit(out, "planner_failed", t, reason=reason)
        self._planner_failed(t, out)

    def _on_planner_ready(self, t: float, out: _Outputs) -> None:
        self._planner_down = False
        self._emit(out, "planner_ready", t)
        if self._outstanding is not None:
            self._reissue(t, out)
        elif self._stage is Stage.FLYING and self._mission is not None and self._blocked_by_zones():
            self._replan_current(t, out, "planner")

    # -- zones ----------------------------------------------------------------------------------
    def _on_zones(self, change: ZoneChange, t: float, out: _Outputs) -> None:
        self._zones = change.zones
        if change.moving != self._movers:
            self._movers = change.moving
            self._checked = None
        if self._outstanding is not None and self._stage in (Stage.IDLE, Stage.FLYING):
            self._reissue(t, out)  # it was planned against the zones before
        if self._stage is not Stage.FLYING or self._mission is None:
            return
        phase = self._phase.phase
        here = self._good[0] if self._good is not None else None
        covered = here is not None and covering(self._zones, here) is not None
        if phase in (Phase.HOLD, Phase.LAND, Phase.PAUSE, Phase.DONE):
            if covered and phase is not Phase.DONE:
                self._escape(t, out, change)
            elif (
                phase is Phase.PAUSE
                and self._pause_reason == "evaded"
                and covering(self._zones, np.array(self._mission.goal_xy)) is None
            ):
                self._request(
                    out,
                    t,
                    Purpose.FLIGHT,
                    "threat",
                    change.threat_id,
                    change.received_s,
                    self._mission,
                )
            return
        relevant = (
            self._phase.blocked
            or covered
            or touches_path(change, self._path_ahead(), self._corridor_m(), self.params.influence_m)
        )
        if not relevant:
            self._count(replans_skipped=1)
            return
        self._request_in_flight(
            out, t, "threat", change.threat_id, change.received_s, self._mission
        )
        self._check_ahead(t, out, whole=True)

    # -- tracks (moving threats, peers) -------------------------------------------------------
    def _swept(self, t: float) -> tuple[NoFlyZone, ...]:
        """What the tracks sweep from now over the time the rest of the flight may take."""
        tracks = (*self._movers, *self._traffic)
        if not tracks or self._reference is None:
            return ()
        remaining = max(self._reference.t_end_s - t, 0.0)
        t_to = t + min(HORIZON_S, 1.5 * remaining + 10.0)
        return sweep(tracks, t, t_to, self.terrain.extent_m, self._deconflict.margin_m)

    def _watch_tracks(self, t: float, out: _Outputs) -> None:
        """Check what is flown against the tracks when it or they changed, or every
        ``TRACK_CHECK_S``; answer a conflict (module docstring)."""
        tracks = (*self._movers, *self._traffic)
        if not tracks or self._reference is None or self._mission is None:
            return
        state = (self._reference, self._switch)
        if self._checked == state and t < self._next_check_s:
            return
        self._next_check_s = t + TRACK_CHECK_S
        phase = self._phase.phase
        if phase is Phase.TRACK and not self._phase.blocked:
            if self._switch is None:
                self._answer_conflict(t, out, tracks)
        elif phase in (Phase.TAKEOFF, Phase.TRACK, Phase.HOLD, Phase.PAUSE, Phase.LAND):
            self._watch_hover(t, out, tracks)
        self._checked = (self._reference, self._switch)

    def _answer_conflict(self, t: float, out: _Outputs, tracks: Sequence[MovingDisk]) -> None:
        assert self._reference is not None
        conflict = check(self._reference, t, tracks, self._deconflict)
        if conflict is None:
            self._track_replans = 0
            return
        fields: dict[str, Any] = {
            "track": conflict.track_id,
            "conflict_in_s": round(conflict.t_s - t, 3),
        }
        if conflict.t_s - t <= 2.0 * self.params.period_s:
            # in it already: no timing change from now moves what is flown now, only a way out;
            # an escape being flown is that way out (asked again, it would start here as well)
            if not self._escaping and (self._outstanding is None or not self._outstanding.escape):
                self._evade(t, out, fields)
            return
        replans_left = self._track_replans < TRACK_REPLANS
        timing = best_timing(
            self._reference,
            t,
            tracks,
            self._deconflict,
            conflict,
            max_delay_s=TIMING_FIRST_S if replans_left else math.inf,
        )
        if timing is not None:
            self._reference = timing.reference
            self._emit(out, "deconflict", t, **timing.fields())
            return
        if self._escaping:
            # leaving: only a way out of what the tracks sweep helps
            if self._outstanding is None or not self._outstanding.escape:
                self._evade(t, out, fields)
            return
        soon = conflict.t_s - t <= self.params.brake_lookahead_s + self._lead_s
        if replans_left and self._outstanding is None:
            self._track_replans += 1
            self._emit(out, "deconflict", t, answer="replan", **fields)
            self._replan_current(t, out, "deconflict", conflict.track_id)
            if not soon:
                return
        elif self._outstanding is not None and not soon:
            return  # a plan is on its way
        self._emit(out, "deconflict", t, answer="hold", **fields)
        self._brake(t, out, reason="deconflict", track=conflict.track_id)
        self._track_retry_s = t + TRACK_RETRY_S

    def _evade(self, t: float, out: _Outputs, fields: dict[str, Any]) -> None:
        """Leave by a planned path to the nearest point outside what the tracks sweep, and hold
        there (event ``deconflict``, ``answer="evade"``)."""
        assert self._reference is not None
        here = self._reference.sample(t)[0]
        self._emit(out, "deconflict", t, answer="evade", **fields)
        self._escape(t, out, goal=(float(here[0]), float(here[1])))

    def _watch_hover(self, t: float, out: _Outputs, tracks: Sequence[MovingDisk]) -> None:
        """A hover (held, at the goal, landing) that a track would reach is left by a planned
        path; held for a track, the goal is asked for again every ``TRACK_RETRY_S``."""
        assert self._reference is not None and self._mission is not None
        here = self._reference.sample(t)[0][:2]
        conflict = hold_conflict(here, t, HOLD_WATCH_S, tracks, self._deconflict)
        if conflict is not None:
            if not self._escaping and (self._outstanding is None or not self._outstanding.escape):
                fields = {"track": conflict.track_id, "conflict_in_s": round(conflict.t_s - t, 3)}
                self._evade(t, out, fields)
            return
        held = self._phase.phase is Phase.TRACK or (
            self._phase.phase is Phase.PAUSE and self._pause_reason == "evaded"
        )
        if held and self._outstanding is None and t >= self._track_retry_s:
            self._track_retry_s = t + TRACK_RETRY_S
            self._track_replans = 0
            self._request(out, t, Purpose.FLIGHT, "deconflict", None, t, self._mission)

    def _corridor_m(self) -> float:
        lim = self.params.limits
        return lim.corridor_m + lim.tracking_bound_m

    def _path_ahead(self) -> FloatArray:
        """The planned polyline from the waypoint nearest the vehicle on."""
        xy = self._plan_xy
        if xy.shape[0] == 0 or self._good is None:
            return xy
        if self._phase.phase is Phase.TAKEOFF:
            return xy
        d = np.hypot(xy[:, 0] - self._good[0][0], xy[:, 1] - self._good[0][1])
        k = int(np.argmin(d))
        return xy[max(k - 1, 0) :]

    def _check_ahead(self, t: float, out: _Outputs, whole: bool = False) -> None:
        """Brake when what will be flown within ``brake_lookahead_s`` enters a zone: the whole
        window when the zones change, then the sample at its far end on every tick. A zone the
        reference is already inside (an escape from it) is being left, not entered."""
        if not self._zones or self._phase.phase is not Phase.TRACK or self._phase.blocked:
            return
        here = self._state_at(t)[0]
        zones = tuple(z for z in self._zones if covering((z,), here) is None)
        if not zones:
            return
        look = self.params.brake_lookahead_s
        ts = np.arange(t, t + look + 1e-9, ZONE_SAMPLE_S) if whole else np.array([t + look])
        for s in ts:
            p = self._state_at(float(s))[0]
            zone = covering(zones, p)
            if zone is not None:
                self._brake(t, out, reason="zone_ahead", zone=[zone.x_m, zone.y_m, zone.radius_m])
                return

    def _brake(self, t: float, out: _Outputs, reason: str, **fields: Any) -> None:
        """Stop from the reference's state; the track is blocked until a plan is switched in, so
        the stop's end is where the vehicle waits for that plan, never the goal."""
        if self._reference is None:
            return
        p, v, a, _ = self._reference.sample(t)
        self._reference = brake_reference(t, p, v, a, self.terrain, self._maneuver)
        self._switch = None
        self._phase = set_blocked(self._phase, True, t)
        self._emit(out, "braking", t, reason=reason, **fields)
        if self._outstanding is not None:
            self._reissue(t, out)
        elif reason == "zone_ahead" and self._mission is not None:
            self._replan_current(t, out, "threat")

    def _reissue(self, t: float, out: _Outputs) -> None:
        """Ask again for the outstanding in-flight plan, from what will be flown now (after a
        brake) or against the zones now (after a change)."""
        o = self._outstanding
        if o is None or o.purpose is Purpose.GROUND or self._mission is None:
            if o is not None and o.purpose is Purpose.GROUND:
                self._outstanding = None
                self._version += 1
                if o.pending is not None:
                    self._request(
                        out,
                        t,
                        Purpose.GROUND,
                        o.request.reason,
                        None,
                        o.request.received_s,
                        o.pending.mission,
                        pending=o.pending,
                    )
            return
        req = o.request
        mission = o.pending.mission if o.pending is not None else self._mission
        self._request_in_flight(
            out,
            t,
            req.reason,
            req.threat_id,
            req.received_s,
            mission,
            o.pending,
            goal_xy=req.goal_xy if o.escape else None,
            escape=o.escape,
        )

    def _pause(self, t: float, reason: str, out: _Outputs) -> None:
        self._cancel_plans(out, f"superseded by a hold ({reason})")
        assert self._reference is not None
        p, v, a, _ = self._reference.sample(t)
        self._paused_from = self._phase.phase
        maneuver = self._maneuver
        if self._phase.phase is Phase.LAND:
            maneuver = replace(maneuver, clearance_m=NO_CLEARANCE_M)
        self._reference = brake_reference(t, p, v, a, self.terrain, maneuver)
        self._pause_reason = reason
        self._phase = MissionState(Phase.PAUSE, t)
        if reason == "evaded":
            self._emit(out, "evaded", t)

    def _escape(
        self,
        t: float,
        out: _Outputs,
        change: ZoneChange | None = None,
        goal: tuple[float, float] | None = None,
    ) -> None:
        """Leave the zone that covers the vehicle by a planned path, then hold outside (toward
        ``goal`` when given: snapped to the nearest node outside every zone)."""
        assert self._good is not None and self._mission is not None
        here = self._good[0]
        if goal is None:
            zone = covering(self._zones, here)
            if zone is None:
                return
            d = np.array([here[0] - zone.x_m, here[1] - zone.y_m])
            n = float(np.hypot(*d))
            direction = d / n if n > 1e-9 else np.array([1.0, 0.0])
            exit_xy = np.array([zone.x_m, zone.y_m]) + direction * (zone.radius_m + ESCAPE_MARGIN_M)
            xmin, xmax, ymin, ymax = self.terrain.extent_m
            goal = (float(np.clip(exit_xy[0], xmin, xmax)), float(np.clip(exit_xy[1], ymin, ymax)))
        if self._phase.phase in (Phase.HOLD, Phase.LAND, Phase.PAUSE) and self._reference:
            # stop where it is (no floor in a landing) and wait, blocked, for the escape path
            maneuver = self._maneuver
            if self._phase.phase is Phase.LAND:
                maneuver = replace(maneuver, clearance_m=NO_CLEARANCE_M)
            p, v, a, _ = self._reference.sample(t)
            self._reference = brake_reference(t, p, v, a, self.terrain, maneuver)
            self._switch = None
            self._phase = MissionState(Phase.TRACK, t, blocked=True)
        self._request(
            out,
            t,
            Purpose.FLIGHT,
            "evade",
            change.threat_id if change else None,
            change.received_s if change else t,
            self._mission,
            goal_xy=goal,
            escape=True,
        )

    # -- flight ---------------------------------------------------------------------------------
    def _begin_flight(self, t: float, out: _Outputs, *, already_armed: bool) -> None:
        self._set_stage(Stage.FLYING, t)
        self._engaged_at_s = t
        self._handover = False
        self._emit(out, "engaged", t, mode=self.params.flavour, already_armed=already_armed)
        if self._airborne:  # hold where it is; a fly replans from here
            # Until now the autopilot flew its own mode and ignored the stream: forget what the
            # controller learnt meanwhile (its disturbance estimate would be the autopilot's
            # doing) and stop from the state measured now.
            self._airborne = False
            if self._good is not None:
                p, v = self._good
                self._controller.reset()
                no_floor = replace(self._maneuver, clearance_m=NO_CLEARANCE_M)
                self._reference = brake_reference(t, p, v, np.zeros(3), self.terrain, no_floor)
            self._phase = MissionState(Phase.PAUSE, t)
            self._settle_until_s = t + self.params.takeover_hold_s
            self._emit(out, "took_over", t)
            return
        assert self._good is not None and self._route is not None
        self._controller.reset()
        start = self._route.sample(self._route.t0_s)[0]
        self._reference = takeoff_reference(t, self._good[0], start, self._maneuver)
        self._phase = MissionState(Phase.TAKEOFF, t)
        self._emit(out, "mission_started", t, reason="takeoff")

    def _start_landing(self, t: float) -> None:
        assert self._reference is not None
        p, v, a, _ = self._reference.sample(t)
        self._reference = landing_reference(t, p, v, a, self.terrain, self._maneuver)
        self._phase = MissionState(Phase.LAND, t)
        self._land_started_s = t
        self._contact_since_s = None

    def _rebase(self, t: float) -> None:
        """Restart the phase's reference from the measured state (the command history is
        forgotten): take-off, a new climb to the route's start; track, hold and pause, a gentle
        stop at no less than the floor (a track is blocked until a replan is switched in); land,
        a new descent from here."""
        if self._good is None or self._reference is None:
            return
        p, v = self._good
        self._controller.reset()
        self._switch = None
        phase = self._phase.phase
        if phase is Phase.TAKEOFF and self._route is not None:
            start = self._route.sample(self._route.t0_s)[0]
            self._reference = takeoff_reference(t, p, start, self._maneuver)
        elif phase in (Phase.TRACK, Phase.HOLD, Phase.PAUSE):
            self._reference = rebase_stop(t, p, v, self.terrain, self._maneuver)
            if phase is Phase.TRACK:
                self._phase = set_blocked(self._phase, True, t)
        elif phase is Phase.LAND:
            self._reference = landing_reference(t, p, v, np.zeros(3), self.terrain, self._maneuver)

    def _braking_setpoint(self, v: FloatArray) -> AttitudeRateSetpoint:
        """The braking fallback when the state is stale or the step failed: ``a = clip(-v / T_b)``
        (``T_b`` = the MPC's ``fallback_brake_time_s``, boxes of eq. 3.5-3.6), zero jerk, converted
        as every command is (eq. 2.3-2.5), at the current heading."""
        prm = self.params
        acc = -np.asarray(v, dtype=np.float64) / prm.fallback_brake_time_s
        scale = min(1.0, prm.acc_xy_max_m_s2 / max(float(np.hypot(acc[0], acc[1])), 1e-9))
        acc[:2] *= scale
        acc[2] = min(max(acc[2], prm.acc_z_min_m_s2), prm.acc_z_max_m_s2)
        att = self._attitude
        yaw = float(yaw_of_quat(att)) if att is not None else 0.0
        return attitude_rate_setpoint(prm.flatness, acc, np.zeros(3), yaw, 0.0, att)

    def _control(
        self,
        t: float,
        tick: Tick,
        quality: StateQuality | None,
        p: FloatArray | None,
        v: FloatArray | None,
        out: _Outputs,
    ) -> tuple[AttitudeRateSetpoint | None, TickRecord | None, bool]:
        if not self._streaming:
            return None, None, False
        flying = (
            self._stage in (Stage.FLYING, Stage.RESUMING, Stage.STOPPING)
            and self._phase.phase is not Phase.DONE
        ) or (self._stage is Stage.ENGAGING and self._airborne)
        if not flying or p is None or v is None or self._reference is None:
            return idle_setpoint(), None, False
        if self._stage is Stage.FLYING:
            self._maybe_switch(t, out)
            self._check_ahead(t, out)
            self._watch_tracks(t, out)
        if quality is StateQuality.STALE:
            self._count(fallbacks=1)
            return self._braking_setpoint(v), None, True
        try:
            on_ground = self._phase.phase is Phase.TAKEOFF and self._on_ground()
            cmd = self._controller.step(
                t, p, v, self._reference, self._attitude, on_ground=on_ground
            )
        except Exception:  # a broken step: brake this tick, count it, try again next tick
            self._count(errors=1, fallbacks=1)
            return self._braking_setpoint(v), None, True
        if cmd.mpc.fallback:
            self._count(fallbacks=1)
        # Rows are what was flown: not while the autopilot still flies its own mode (engaging
        # an airborne vehicle, or resuming after a link loss, before the mode is accepted).
        in_control = self._stage in (Stage.FLYING, Stage.STOPPING)
        record = self._record(t, p, v, cmd, tick) if in_control else None
        if self._stage is Stage.FLYING:
            self._advance(t, p, v, tick, out)
        return cmd.setpoint, record, bool(cmd.mpc.fallback)

    def _record(
        self, t: float, p: FloatArray, v: FloatArray, cmd: ControlCommand, tick: Tick
    ) -> TickRecord:
        assert self._reference is not None and self._mission is not None
        return TickRecord(
            t_s=t,
            log_phase=self._phase.log_phase,
            position_m=p,
            velocity_m_s=v,
            command=cmd,
            terrain_z_m=float(self.terrain.height_at(p[0], p[1])),
            path_dev_m=float(self._reference.path_deviation_m(p[:2])),
            plan_version=self._plan_version,
            sample_id=self._last_sample_id if self._last_sample_id is not None else -1,
            mission_id=self._mission.mission_id,
        )

    def _landed_verdict(
        self, t: float, p: FloatArray, v: FloatArray, ref: ReferenceSource, out: _Outputs
    ) -> bool | None:
        """Whether a landing has touched down: the autopilot says ON_GROUND (EXTENDED_SYS_STATE),
        or the ground stopped the vehicle (it no longer descends while the descent reference went
        on ``CONTACT_DEPTH_M`` below it for ``CONTACT_TIME_S``); None where the autopilot says
        nothing and there is no contact (then the terrain model decides)."""
        if self._phase.phase is not Phase.LAND:
            return None
        ref_z = float(ref.sample(t)[0][2])
        stopped = abs(float(v[2])) <= CONTACT_SPEED_M_S and ref_z < float(p[2]) - CONTACT_DEPTH_M
        if not stopped:
            self._contact_since_s = None
        elif self._contact_since_s is None:
            self._contact_since_s = t
        contact = self._contact_since_s is not None and t - self._contact_since_s >= CONTACT_TIME_S
        if contact:
            self._emit(
                out,
                "touchdown",
                t,
                height_above_dem_m=round(
                    float(p[2]) - float(self.terrain.height_at(p[0], p[1])), 3
                ),
            )
        if self._landed_state is not LandedState.UNDEFINED:
            return contact or self._landed_state is LandedState.ON_GROUND
        return True if contact else None

    def _advance(self, t: float, p: FloatArray, v: FloatArray, tick: Tick, out: _Outputs) -> None:
        ref = self._reference
        assert ref is not None
        landed = self._landed_verdict(t, p, v, ref, out)
        before = self._phase
        if self._end_of[0] is not ref:
            self._end_of = (ref, ref.sample(ref.t_end_s)[0])
        end_m = self._end_of[1]
        self._phase = advance(
            before,
            MissionInputs(
                t_s=t,
                position_m=p,
                velocity_m_s=v,
                ground_z_m=float(self.terrain.height_at(p[0], p[1])),
                reference_end_s=ref.t_end_s,
                reference_end_m=end_m,
                hold_s=self.params.hold_s,
                landed=landed,
            ),
        )
        if before.phase is self._phase.phase:
            return
        new = self._phase.phase
        if new is Phase.TRACK and self._route is not None:
            self._route_offset_s = t - self._route.t0_s
            self._reference = Shifted(self._route, self._route_offset_s)
        elif new is Phase.HOLD and self._escaping:
            self._escaping = False
            self._pause(t, "evaded", out)
            return
        elif new is Phase.LAND:
            self._start_landing(t)
        elif new is Phase.DONE:
            self._set_stage(Stage.LANDED, t)
        self._emit(
            out, "phase", t, phase=self._phase.log_phase if new is not Phase.DONE else "landed"
        )

    # -- status ---------------------------------------------------------------------------------
    def _status(self, t: float, p: FloatArray | None, v: FloatArray | None) -> MissionStatus:
        m = self._mission
        phase = self._phase
        if self._stage in (Stage.FLYING, Stage.RESUMING, Stage.LINK_DOWN, Stage.STOPPING):
            if m is not None and m.returning and phase.phase is Phase.TRACK:
                state = "return"
            elif phase.phase is Phase.DONE:
                state = "land"
            else:
                state = phase.log_phase
            log_phase: str | None = phase.log_phase
        elif self._stage is Stage.ENGAGING:
            state, log_phase = "takeoff", None
        elif self._stage is Stage.LANDED:
            state, log_phase = "land", Phase.LAND.value
        else:
            state, log_phase = "idle", None
        remaining, eta = 0.0, 0.0
        if m is not None and p is not None and self._plan_xy.shape[0] > 0:
            d = np.hypot(self._plan_xy[:, 0] - p[0], self._plan_xy[:, 1] - p[1])
            k = int(np.argmin(d))
            remaining = float(d[k] + self._plan_cum_m[-1] - self._plan_cum_m[k])
            if self._reference is not None and phase.phase is Phase.TRACK:
                eta = max(self._reference.t_end_s - t, 0.0)
        return MissionStatus(
            stage=self._stage.value,
            mission_id=m.mission_id if m else None,
            state=state,
            log_phase=log_phase,
            goal_xy=m.goal_xy if m else None,
            remaining_m=remaining,
            eta_s=eta,
            blocked=phase.blocked or phase.phase is Phase.PAUSE,
            plan_version=self._plan_version,
            streaming=self._streaming,
            link_ok=self._stage is not Stage.LINK_DOWN,
            position_m=None if p is None else (float(p[0]), float(p[1]), float(p[2])),
            velocity_m_s=(0.0, 0.0, 0.0) if v is None else (float(v[0]), float(v[1]), float(v[2])),
            airborne=self._tel_armed and not self._on_ground(),
        )


def idle_setpoint() -> AttitudeRateSetpoint:
    """Zero thrust, level, no rates: what is streamed before the take-off and after landing."""
    return AttitudeRateSetpoint(
        thrust_norm=0.0,
        attitude_q=np.array([1.0, 0.0, 0.0, 0.0]),
        body_rates_rad_s=np.zeros(3),
        thrust_m_s2=0.0,
    )
