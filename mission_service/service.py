"""``mission-service run``: the daemon that flies a PX4-like autopilot over MAVLink.

Two threads of ours, plus the adapters' own:

* the control loop (:class:`ControlLoop`), at ``[mpc] rate_hz`` on the monotonic clock with
  deadlines: newest telemetry -> mission phase -> MPC -> SET_ATTITUDE_TARGET -> log row. It never
  waits for anything but its next deadline; planning runs in a separate process
  (:mod:`mission_service.planner_worker`), so a search never holds this thread's GIL.
* the supervisor (:meth:`MissionService.run`, the main thread): the start-up sequence with every
  COMMAND_ACK checked, threats from Zenoh into the threat book, replan requests and answers,
  telemetry publication, the flight log, and the exit conditions.

A replan's reference starts at ``t_switch`` from the current reference's state then; the loop
swaps to it at that instant, so the reference never jumps. Until then the vehicle flies the old
reference, or brakes when that one leads into the new zone.
"""

from __future__ import annotations

import gc
import logging
import math
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mission_service.adapters.autopilot_link import AutopilotLink, Telemetry
from mission_service.adapters.flight_log import FlightLogWriter, write_summary
from mission_service.adapters.frames import (
    local_ned_to_world_enu,
    ned_to_enu,
    quat_ned_frd_to_enu_flu,
)
from mission_service.adapters.mavlink_codec import set_attitude_target_rates
from mission_service.adapters.mavlink_udp import UdpMavlink
from mission_service.adapters.zenoh_bus import ZenohBus
from mission_service.core.controller import ControlCommand, FlightController
from mission_service.core.flatness import attitude_rate_setpoint
from mission_service.core.metrics import LogRow, ReplanRecord, ThreatRecord, summarize
from mission_service.core.mission import MissionInputs, MissionState, Phase, advance, set_blocked
from mission_service.core.profiles import (
    ReferenceSource,
    blend_onto,
    braking_point,
    quintic_to_rest,
)
from mission_service.core.rotations import yaw_of_quat
from mission_service.core.route import RoutePlanner
from mission_service.core.threats import Rejection, ThreatBook, check_removal, parse_threat
from mission_service.errors import InputError
from mission_service.mission_setup import MissionSetup
from mission_service.planner_worker import PlannerWorker, PlanRequest, PlanResult
from mission_service.simulate import log_row
from mission_service.types import AttitudeRateSetpoint, FloatArray, NoFlyZone

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_MISSION_ENDED = 3
PX4_MAIN_MODE_OFFBOARD = 6
PX4_MAIN_MODE_AUTO = 4
PX4_SUB_MODE_LOITER = 3
ARDUPILOT_MODE_GUIDED = 4
ARDUPILOT_MODE_LOITER = 5
GUID_OPTIONS_THRUST_BIT = 8
"""ArduPilot GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET ``thrust`` is thrust, not a climb rate."""
STREAM_BEFORE_OFFBOARD_S = 1.2
TELEMETRY_RATE_HZ = 50.0
PARAM_TIMEOUT_S = 1.0
BRIDGE_AFTER_S = 0.1
"""Telemetry older than this (5 missed 50 Hz samples) is replaced by its prediction."""
LANDING_SPEED_M_S = 0.5
LAND_BELOW_GROUND_M = 0.3
"""The landing reference ends this far below the terrain, so touchdown is certain."""
BRAKE_LOOKAHEAD_S = 2.0
MODE_CHANGE_GRACE_S = 1.5
LEAD_MARGIN_S = 0.005
LEAD_WINDOW = 8
"""How many recent plan + build times the lead's median is taken over."""
"""A replan's switch time is now + lead: the worker's last plan + build time + this. An answer
that comes later is blended in (``core.profiles.blend_onto``) instead of planned again."""
REBASE_FLOOR_MARGIN_M = 0.1
"""After a link loss the vehicle climbs back to the floor plus this (and the floor is taken this
much wider than the tracking bound)."""
LATE_TICKS = 2
"""A late answer is joined this many control periods ahead, so the loop swaps on time."""
SUPERVISOR_TICK_S = 0.02
"""The supervisor's idle period (it wakes earlier for a threat report)."""
SUPERVISOR_FAST_S = 0.002
"""Its period while a replan is outstanding (the answer is polled from the worker's pipe)."""
GIL_SWITCH_INTERVAL_S = 0.0005
"""Python's default 5 ms hand-over would add up to 5 ms of jitter to the control thread."""


def _idle_setpoint() -> AttitudeRateSetpoint:
    return AttitudeRateSetpoint(
        thrust_norm=0.0,
        attitude_q=np.array([1.0, 0.0, 0.0, 0.0]),
        body_rates_rad_s=np.zeros(3),
        thrust_m_s2=0.0,
    )


class Shifted:
    """A reference played ``offset_s`` later: ``sample(t) = source.sample(t - offset_s)``."""

    def __init__(self, source: ReferenceSource, offset_s: float) -> None:
        self.source = source
        self.offset_s = offset_s

    @property
    def t0_s(self) -> float:
        return self.source.t0_s + self.offset_s

    @property
    def t_end_s(self) -> float:
        return self.source.t_end_s + self.offset_s

    def sample(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        return self.source.sample(t_s - self.offset_s)

    def window(self, t0_s: float, dt_s: float, horizon: int, tracking_bound_m: float) -> Any:
        w = self.source.window(t0_s - self.offset_s, dt_s, horizon, tracking_bound_m)
        return type(w)(t0_s, w.dt_s, w.position_m, w.velocity_m_s, w.acceleration_m_s2, w.floor_z_m)

    def path_deviation_m(self, xy_m: FloatArray) -> FloatArray:
        return self.source.path_deviation_m(xy_m)


@dataclass
class PendingSwitch:
    """A new reference to fly from ``t_switch_s``; ``first_setpoint_s`` set once flown."""

    version: int
    reference: ReferenceSource
    t_switch_s: float
    received_s: float
    threat_id: str | None
    reason: str


@dataclass
class LoopStats:
    """Loop timing: periods, lateness past the deadline, step times (microseconds), and counts.

    ``overruns``: ticks that started more than one period after their deadline (the step before
    overran, or the thread was not scheduled; the schedule re-bases instead of bursting).
    ``fallbacks``: ticks that sent the braking fallback (the MPC's own, or ours when the step
    raised); ``errors``: steps that raised; ``bridged``: ticks flown on the predicted state.
    """

    periods_us: deque[float] = field(default_factory=lambda: deque(maxlen=20000))
    late_us: deque[float] = field(default_factory=lambda: deque(maxlen=20000))
    step_us: deque[float] = field(default_factory=lambda: deque(maxlen=20000))
    overruns: int = 0
    fallbacks: int = 0
    errors: int = 0
    bridged: int = 0
    ticks: int = 0

    def summary(self) -> dict[str, Any]:
        def pct(values: deque[float], q: float) -> float:
            return float(np.percentile(list(values), q)) if values else math.nan

        return {
            "ticks": self.ticks,
            "period_us": {"median": pct(self.periods_us, 50), "p99": pct(self.periods_us, 99)},
            "jitter_us": {"p99": pct(self.late_us, 99), "max": max(self.late_us, default=0.0)},
            "step_us": {"median": pct(self.step_us, 50), "p99": pct(self.step_us, 99)},
            "overruns": self.overruns,
            "fallbacks": self.fallbacks,
            "errors": self.errors,
            "bridged": self.bridged,
        }


class ControlLoop:
    """The fixed-rate loop. The supervisor changes its inputs through the methods below.

    Link health, from the age ``a`` of the newest LOCAL_POSITION_NED (``[mavlink]``):
    ``a <= BRIDGE_AFTER_S``: the MPC flies on it; ``BRIDGE_AFTER_S < a <= state_timeout_s``: on
    the prediction (constant velocity plus the last commanded acceleration: the MPC model, eq.
    2.6-2.10 with zero jerk: ``p + v a + acc a^2 / 2``, ``v + acc a``; counted ``bridged``);
    ``state_timeout_s < a <= link_loss_s``: the braking fallback on that prediction (counted
    ``fallbacks``); ``a > link_loss_s``: stop streaming (``link_lost`` latches until the
    supervisor calls :meth:`resume`), so that the autopilot's own offboard-loss failsafe takes
    over.
    """

    def __init__(
        self,
        setup: MissionSetup,
        link: AutopilotLink,
        controller: FlightController,
        clock: Callable[[], float],
        t_origin_s: float,
    ) -> None:
        self.setup = setup
        self.link = link
        self.controller = controller
        self.clock = clock
        self.t_origin_s = t_origin_s
        self.period_s = setup.mpc.period_s
        self.stats = LoopStats()
        self.rows: deque[LogRow] = deque()
        self.streaming = False
        self.flying = False
        self.mission = MissionState(Phase.TAKEOFF, 0.0)
        self.reference: ReferenceSource | None = None
        self.route: ReferenceSource | None = None
        self.plan_version = 0
        self.pending: PendingSwitch | None = None
        self.switched: list[tuple[PendingSwitch, float]] = []
        self.link_lost = False
        self.state_timeout_s = setup.cfg.mavlink.state_timeout_s
        self.link_loss_s = setup.cfg.mavlink.link_loss_s
        self.last_position_m: FloatArray | None = None
        self.last_velocity_m_s = np.zeros(3)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="control-loop", daemon=True)

    def now(self) -> float:
        """Mission time: seconds since the service started (the log's clock)."""
        return self.clock() - self.t_origin_s

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    def begin_flight(self, takeoff: ReferenceSource, route: ReferenceSource) -> None:
        """Arm accepted: fly the take-off reference, then the route."""
        with self._lock:
            self.controller.reset()
            self.route = route
            self.reference = takeoff
            self.mission = MissionState(Phase.TAKEOFF, self.now())
            self.flying = True

    def schedule(self, switch: PendingSwitch) -> None:
        """Fly ``switch.reference`` from its ``t_switch_s`` on (in track), or as the route."""
        with self._lock:
            if self.mission.phase is Phase.TAKEOFF or not self.flying:
                self.route = switch.reference
                self.plan_version = switch.version
                self.switched.append((switch, self.now()))
            else:
                self.pending = switch

    def brake_now(self) -> ReferenceSource | None:
        """Replace the reference by a stop from its current state; returns the brake.

        The track is marked blocked until a new plan is switched in: the brake's end is where
        the vehicle waits for that plan, never the goal (without the mark, a slow replan let the
        phase machine take the stop for arrival, hold there and land short of the goal)."""
        with self._lock:
            if self.reference is None or self.mission.phase is not Phase.TRACK:
                return None
            t = self.now()
            p, v, a, _ = self.reference.sample(t)
            brake = self._brake(t, p, v, a)
            self.reference = brake
            self.pending = None
            self.mission = set_blocked(self.mission, True, t)
            return brake

    def _brake(self, t: float, p: FloatArray, v: FloatArray, a: FloatArray) -> ReferenceSource:
        lim = self.setup.route.limits
        terrain = self.setup.terrain
        return quintic_to_rest(
            t,
            p,
            v,
            a,
            braking_point(p, v, 0.5 * lim.acc_xy_max_m_s2),
            speed_max_m_s=max(lim.speed_m_s, float(np.linalg.norm(v))),
            acc_max_m_s2=0.5 * lim.acc_xy_max_m_s2,
            jerk_max_m_s3=0.5 * lim.jerk_max_m_s3,
            floor_z=terrain.height_at,
            clearance_m=self.setup.cfg.mission.clearance_m,
        )

    def current_reference_state(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(p, v, a) of the reference in force at ``t_s`` (for a replan's start)."""
        with self._lock:
            ref = self.reference if self.mission.phase is Phase.TRACK else self.route
            assert ref is not None
            p, v, a, _ = ref.sample(t_s)
            return p, v, a

    def unblock(self) -> None:
        with self._lock:
            self.mission = set_blocked(self.mission, False, self.now())

    def resume(self) -> None:
        """After a link loss: stream again, from the state measured now (see :meth:`rebase`)."""
        with self._lock:
            self.link_lost = False
            self._rebase()

    def rebase(self) -> None:
        """Restart the phase's reference from the measured state; the command history is
        forgotten. Take-off: a new climb to the route's start; track and hold: a gentle stop
        (1 m/s) from the current state at no less than ``clearance_m`` (a track is marked blocked
        until a replan is switched in, so the stop's end is not taken for the goal); land: a new
        descent from here."""
        with self._lock:
            self._rebase()

    def _rebase(self) -> None:
        tel = self.link.snapshot()
        if tel.position_ned_m is None or tel.velocity_ned_m_s is None or not self.flying:
            return
        t = self.now()
        p = local_ned_to_world_enu(tel.position_ned_m, self.setup.home_world_m)
        v = ned_to_enu(tel.velocity_ned_m_s)
        self.controller.reset()
        self.pending = None
        self.last_position_m, self.last_velocity_m_s = p, v
        phase = self.mission.phase
        if phase is Phase.TAKEOFF and self.route is not None:
            target = self.route.sample(self.route.t0_s)[0]
            self.reference = self.gentle_to_rest(
                t, p, target, min(1.0, self.setup.route.limits.speed_m_s)
            )
        elif phase in (Phase.TRACK, Phase.HOLD):
            # Stop, and climb back to the clearance the failsafe may have lost meanwhile.
            lim = self.setup.route.limits
            stop = braking_point(p, v, 0.5 * lim.acc_xy_max_m_s2)
            # Climb to the MPC's own floor there (terrain max-filtered over the tracking bound,
            # plus clearance), not to the point terrain: from below that floor, the next
            # reference's heavily weighted floor slack would kick the vehicle upward.
            floor = float(
                self.setup.terrain.max_height_within(
                    stop[0], stop[1], lim.tracking_bound_m + REBASE_FLOOR_MARGIN_M
                )
            )
            stop[2] = max(
                float(stop[2]),
                floor + self.setup.cfg.mission.clearance_m + REBASE_FLOOR_MARGIN_M,
            )
            self.reference = self.gentle_to_rest(t, p, stop, 1.0, v)
            if phase is Phase.TRACK:
                self.mission = set_blocked(self.mission, True, t)
        elif phase is Phase.LAND:
            ground = float(self.setup.terrain.height_at(p[0], p[1]))
            target = np.array([p[0], p[1], ground - LAND_BELOW_GROUND_M])
            self.reference = self.gentle_to_rest(t, p, target, LANDING_SPEED_M_S, v)

    def gentle_to_rest(
        self,
        t: float,
        p: FloatArray,
        target: FloatArray,
        speed_m_s: float,
        v: FloatArray | None = None,
        a: FloatArray | None = None,
    ) -> ReferenceSource:
        """A gentle quintic from ``(p, v, a)`` to rest at ``target`` (take-off and landing)."""
        lim = self.setup.route.limits
        return quintic_to_rest(
            t,
            p,
            np.zeros(3) if v is None else v,
            np.zeros(3) if a is None else a,
            target,
            speed_max_m_s=speed_m_s,
            acc_max_m_s2=0.25 * lim.acc_xy_max_m_s2,
            jerk_max_m_s3=0.25 * lim.jerk_max_m_s3,
        )

    # -- the loop -------------------------------------------------------------------------
    def _run(self) -> None:
        next_deadline = self.clock()
        last_tick: float | None = None
        while not self._stop.is_set():
            now = self.clock()
            if now < next_deadline:
                self._stop.wait(next_deadline - now)
                continue
            late = now - next_deadline
            self.stats.late_us.append(late * 1e6)
            if last_tick is not None:
                self.stats.periods_us.append((now - last_tick) * 1e6)
            last_tick = now
            if late > self.period_s:
                self.stats.overruns += 1
                next_deadline = now
            next_deadline += self.period_s
            tic = time.perf_counter()
            try:
                self._tick()
            except Exception:  # the loop never dies: count, log, send nothing this tick
                self.stats.errors += 1
                log.exception("control step failed")
            self.stats.step_us.append((time.perf_counter() - tic) * 1e6)
            self.stats.ticks += 1

    def _state(self, tel: Telemetry, now_wall: float) -> tuple[FloatArray, FloatArray] | None:
        if tel.position_ned_m is None or tel.velocity_ned_m_s is None:
            return None
        home = self.setup.home_world_m
        p = local_ned_to_world_enu(tel.position_ned_m, home)
        v = ned_to_enu(tel.velocity_ned_m_s)
        age = now_wall - tel.position_rx_s
        if age > BRIDGE_AFTER_S:
            # Bridge a short gap on the prediction: constant velocity plus the last command.
            acc = self.controller.last_acceleration_m_s2
            p = p + v * age + 0.5 * acc * age * age
            v = v + acc * age
            self.stats.bridged += 1
        return p, v

    def _fallback_setpoint(
        self, v: FloatArray, attitude: FloatArray | None
    ) -> AttitudeRateSetpoint:
        """The MPC's braking fallback when the step itself failed: ``a = clip(-v / T_b)``
        (``T_b`` = the MPC's ``fallback_brake_time_s``, boxes of eq. 3.5-3.6), zero jerk,
        converted as every command is (eq. 2.3-2.5), at the current heading."""
        mpc = self.setup.mpc
        acc = -v / mpc.fallback_brake_time_s
        scale = min(1.0, mpc.acc_xy_max_m_s2 / max(float(np.hypot(acc[0], acc[1])), 1e-9))
        acc[:2] *= scale
        acc[2] = min(max(acc[2], mpc.acc_z_min_m_s2), mpc.acc_z_max_m_s2)
        yaw = float(yaw_of_quat(attitude)) if attitude is not None else 0.0
        return attitude_rate_setpoint(self.setup.flatness, acc, np.zeros(3), yaw, 0.0, attitude)

    def _tick(self) -> None:
        now_wall = self.clock()
        t = now_wall - self.t_origin_s
        tel = self.link.snapshot()
        if now_wall - tel.position_rx_s > self.link_loss_s:
            self.link_lost = True
        if not self.streaming or self.link_lost:
            return
        state = self._state(tel, now_wall)
        attitude = (
            quat_ned_frd_to_enu_flu(tel.attitude_q_ned_frd)
            if tel.attitude_q_ned_frd is not None
            else None
        )
        with self._lock:
            if not self.flying or state is None or self.reference is None:
                self._send(_idle_setpoint())
                return
            p, v = state
            self.last_position_m, self.last_velocity_m_s = p, v
            self._maybe_switch(t)
            if self.mission.phase is Phase.DONE:
                self._send(_idle_setpoint())
                return
            if now_wall - tel.position_rx_s > self.state_timeout_s:
                self.stats.fallbacks += 1
                self._send(self._fallback_setpoint(v, attitude))
                return
            tic = time.perf_counter()
            try:
                cmd = self.controller.step(t, p, v, self.reference, attitude)
            except Exception:  # a broken step: brake this tick, count it, try again next tick
                self.stats.errors += 1
                self.stats.fallbacks += 1
                log.exception("control step failed: braking fallback sent")
                self._send(self._fallback_setpoint(v, attitude))
                return
            step_us = (time.perf_counter() - tic) * 1e6
            self._send(cmd.setpoint)
            if cmd.mpc.fallback:
                self.stats.fallbacks += 1
            self._record(t, p, v, cmd, step_us)
            self._advance_phase(t, p, v)

    def _maybe_switch(self, t: float) -> None:
        pending = self.pending
        if pending is None or t < pending.t_switch_s:
            return
        self.reference = pending.reference
        self.plan_version = pending.version
        self.pending = None
        self.mission = set_blocked(self.mission, False, t)
        self.switched.append((pending, t))

    def _send(self, sp: AttitudeRateSetpoint) -> None:
        self.link.send(
            set_attitude_target_rates(
                self.link.mav, self.link.time_boot_ms(), self.link.target_system, 1, sp
            )
        )

    def _record(
        self, t: float, p: FloatArray, v: FloatArray, cmd: ControlCommand, step_us: float
    ) -> None:
        assert self.reference is not None
        terrain_z = float(self.setup.terrain.height_at(p[0], p[1]))
        self.rows.append(
            log_row(
                t,
                self.mission.log_phase,
                p,
                v,
                cmd,
                terrain_z,
                float(self.reference.path_deviation_m(p[:2])),
                step_us,
                self.plan_version,
            )
        )

    def _advance_phase(self, t: float, p: FloatArray, v: FloatArray) -> None:
        assert self.reference is not None
        end_m = self.reference.sample(self.reference.t_end_s)[0]
        ground = float(self.setup.terrain.height_at(p[0], p[1]))
        before = self.mission
        self.mission = advance(
            self.mission,
            MissionInputs(
                t_s=t,
                position_m=p,
                velocity_m_s=v,
                ground_z_m=ground,
                reference_end_s=self.reference.t_end_s,
                reference_end_m=end_m,
                hold_s=self.setup.cfg.mission.hold_s,
            ),
        )
        if before.phase is self.mission.phase:
            return
        if self.mission.phase is Phase.TRACK and self.route is not None:
            self.reference = Shifted(self.route, t - self.route.t0_s)
        elif self.mission.phase is Phase.LAND:
            rp, rv, ra, _ = self.reference.sample(t)
            target = np.array([rp[0], rp[1], ground - LAND_BELOW_GROUND_M])
            self.reference = self.gentle_to_rest(t, rp, target, LANDING_SPEED_M_S, rv, ra)


# ---------------------------------------------------------------------------------------------


class MissionEndedError(Exception):
    """The mission ended otherwise than complete: exit 3 with this reason."""


@dataclass
class ServiceCounters:
    """The status queryable's counters."""

    replans_requested: int = 0
    replans_late: int = 0
    no_path: int = 0
    events: int = 0


class MissionService:
    """Wires the link, the bus, the planner worker and the control loop for one mission."""

    def __init__(
        self,
        setup: MissionSetup,
        out_dir: Path,
        *,
        stay: bool = False,
        clock: Callable[[], float] = time.monotonic,
        progress: Callable[[str], None] | None = None,
        controller_factory: Callable[[MissionSetup], FlightController] | None = None,
        worker_factory: Callable[..., PlannerWorker] = PlannerWorker,
    ) -> None:
        self.setup = setup
        self.controller_factory = controller_factory or MissionSetup.controller
        self.worker_factory = worker_factory
        self.cfg = setup.cfg
        self.out_dir = out_dir
        self.stay = stay
        self.clock = clock
        self.progress = progress
        self.t_origin_s = clock()
        self.book = ThreatBook()
        self.counters = ServiceCounters()
        self.threat_records: list[ThreatRecord] = []
        self.replans: list[ReplanRecord] = []
        self.plans: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        self._stop_requested = threading.Event()
        self._version = 0
        self._answered_version = 0
        self._requests: dict[int, PlanRequest] = {}
        self._reported_switches = 0
        self._lead_s = 0.05
        self._recent_work_s: deque[float] = deque(maxlen=LEAD_WINDOW)
        self._statustexts: deque[tuple[float, int, str]] = deque(maxlen=50)
        self._engaged_at = math.inf
        self._link_down: tuple[float, float] | None = None
        """(last telemetry before the loss, when the loss was seen), while the link is down."""
        self.link: AutopilotLink | None = None
        self.bus: ZenohBus | None = None
        self.worker: PlannerWorker | None = None
        self.loop: ControlLoop | None = None

    # -- helpers ------------------------------------------------------------------------------
    def now(self) -> float:
        return self.clock() - self.t_origin_s

    def _event(self, kind: str, **fields: Any) -> None:
        event = {"t": round(self.now(), 3), "type": kind, **fields}
        self.events.append(event)
        self.counters.events += 1
        log.info("event %s", event)
        if self.progress is not None:
            self.progress(f"event: {kind} {fields if fields else ''}".rstrip())
        if self.bus is not None:
            self.bus.publish_event(event)

    def request_stop(self, *_: Any) -> None:
        """SIGINT/SIGTERM: stop tracking, hand the vehicle to the autopilot's hold, exit 0."""
        self._stop_requested.set()

    def status(self) -> dict[str, Any]:
        """The ``status`` queryable's answer (called on Zenoh's thread)."""
        loop = self.loop
        threat_counters = self.book.counters()
        return {
            "vehicle": self.cfg.vehicle.id,
            "t": self.now(),
            "phase": loop.mission.log_phase if loop else "starting",
            "plan_version": loop.plan_version if loop else 0,
            "blocked": bool(loop and loop.mission.blocked),
            "active_threats": [t.id for t in self.book.active()],
            "threats": {
                "received": threat_counters.received,
                "accepted": threat_counters.accepted,
                "rejected": dict(threat_counters.rejected),
                "removed": threat_counters.removed,
                "expired": threat_counters.expired,
            },
            "inbox": self.bus.inbox_stats().__dict__ if self.bus else {},
            "mavlink": self.link.counters.__dict__ if self.link else {},
            "loop": loop.stats.summary() if loop else {},
            "replans": len(self.replans),
            "counters": self.counters.__dict__,
        }

    def _in_control_mode(self, tel: Telemetry) -> bool:
        if self.cfg.mavlink.autopilot == "ardupilot":
            return tel.custom_mode == ARDUPILOT_MODE_GUIDED
        return (tel.custom_mode >> 16) & 0xFF == PX4_MAIN_MODE_OFFBOARD

    def _mode_command(self) -> tuple[float, ...]:
        flag = float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if self.cfg.mavlink.autopilot == "ardupilot":
            return (flag, float(ARDUPILOT_MODE_GUIDED))
        return (flag, float(PX4_MAIN_MODE_OFFBOARD), 0.0)

    def _hold_command(self) -> tuple[float, ...]:
        flag = float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if self.cfg.mavlink.autopilot == "ardupilot":
            return (flag, float(ARDUPILOT_MODE_LOITER))
        return (flag, float(PX4_MAIN_MODE_AUTO), float(PX4_SUB_MODE_LOITER))

    def _on_statustext(self, severity: int, text: str) -> None:
        self._statustexts.append((self.now(), severity, text))

    # -- start-up -------------------------------------------------------------------------
    def _wait(self, what: str, done: Callable[[], bool], timeout_s: float) -> None:
        deadline = self.clock() + timeout_s
        while not done():
            if self._stop_requested.is_set():
                raise MissionEndedError(f"stopped while waiting for {what}")
            if self.clock() > deadline:
                raise MissionEndedError(f"no {what} within {timeout_s:g} s")
            time.sleep(0.02)

    def _start_link(self) -> AutopilotLink:
        m = self.cfg.mavlink
        endpoint = UdpMavlink.from_config(m)
        link = AutopilotLink(endpoint, m.system_id, self.clock, on_statustext=self._on_statustext)
        link.start()
        self.link = link
        self._say(f"waiting for the autopilot's heartbeat on {m.url}")
        self._wait(
            f"autopilot heartbeat on {m.url}",
            lambda: link.snapshot().heartbeat_rx_s > -math.inf,
            m.connect_timeout_s,
        )
        interval_us = 1e6 / TELEMETRY_RATE_HZ
        for msg_id in (
            mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
        ):
            result = link.command_long(
                mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), interval_us)
            )
            if result != mavlink2.MAV_RESULT_ACCEPTED:
                self._event("interval_refused", message_id=msg_id, result=result)
        self._wait("LOCAL_POSITION_NED", lambda: link.snapshot().position_ned_m is not None, 10.0)
        if m.autopilot == "ardupilot":
            self._set_ardupilot_thrust_option(link)
        return link

    def _set_ardupilot_thrust_option(self, link: AutopilotLink) -> None:
        """Read GUID_OPTIONS, set bit 3 on top of what is there, and check the PARAM_VALUE
        answer; an unconfirmed option is reported (event ``guid_options_unconfirmed``): the
        autopilot would read ``thrust`` as a climb rate."""
        current = link.param_read("GUID_OPTIONS", timeout_s=PARAM_TIMEOUT_S)
        wanted = (int(current) if current is not None else 0) | GUID_OPTIONS_THRUST_BIT
        answer = link.param_set(
            "GUID_OPTIONS", float(wanted), mavlink2.MAV_PARAM_TYPE_INT32, timeout_s=PARAM_TIMEOUT_S
        )
        if answer is None or not int(answer) & GUID_OPTIONS_THRUST_BIT:
            self._event("guid_options_unconfirmed", answer=answer)
            self._say("warning: GUID_OPTIONS bit 3 not confirmed; thrust may be read as climb rate")
        else:
            self._event("guid_options_set", value=int(answer))

    def _set_control_mode(self, link: AutopilotLink) -> None:
        for attempt in range(5):
            result = link.command_long(mavlink2.MAV_CMD_DO_SET_MODE, self._mode_command())
            if result == mavlink2.MAV_RESULT_ACCEPTED:
                return
            self._event("mode_refused", attempt=attempt, result=result)
            time.sleep(0.5)
        raise MissionEndedError("the autopilot refused the offboard/guided mode")

    def _engage(self, link: AutopilotLink, loop: ControlLoop) -> None:
        loop.streaming = True
        time.sleep(STREAM_BEFORE_OFFBOARD_S)  # the autopilot wants a setpoint stream first
        self._set_control_mode(link)
        already_armed = link.snapshot().armed
        if not already_armed:
            for attempt in range(3):
                result = link.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
                if result == mavlink2.MAV_RESULT_ACCEPTED:
                    break
                self._event("arm_refused", attempt=attempt, result=result)
                time.sleep(0.5)
            else:
                raise MissionEndedError("the autopilot refused to arm")
        self._engaged_at = self.clock()
        self._event("engaged", mode=self.cfg.mavlink.autopilot, already_armed=already_armed)

    def _initial_route(self, route: RoutePlanner, zones: tuple[NoFlyZone, ...]) -> Any:
        m = self.cfg.mission
        tic = time.perf_counter()
        path = route.plan(m.start, m.goal, zones)
        trajectory = route.trajectory(path, zones)
        self._update_lead(time.perf_counter() - tic)
        self._record_plan(0, "initial", path.waypoints_m.tolist(), None)
        return trajectory

    def _takeoff(self, loop: ControlLoop, route_ref: ReferenceSource) -> ReferenceSource:
        tel = loop.link.snapshot()
        assert tel.position_ned_m is not None
        p0 = local_ned_to_world_enu(tel.position_ned_m, self.setup.home_world_m)
        target = route_ref.sample(route_ref.t0_s)[0]
        return loop.gentle_to_rest(
            self.now(), p0, target, min(1.0, self.setup.route.limits.speed_m_s)
        )

    # -- threats and plans ----------------------------------------------------------------
    def _zones(self) -> tuple[NoFlyZone, ...]:
        margin = self.cfg.mission.threat_margin_m
        return tuple(NoFlyZone(t.x_m, t.y_m, t.radius_m + margin) for t in self.book.active())

    def _drain_threats(self) -> list[tuple[str, float]]:
        """Apply every queued report; the (threat id, received time) of each change."""
        assert self.bus is not None
        changes: list[tuple[str, float]] = []
        extent = self.setup.terrain.extent_m
        for ev in self.bus.drain_threat_events():
            received = ev.received_s - self.t_origin_s
            if ev.kind == "delete":
                refused = check_removal(
                    ev.threat_id,
                    ev.attachment,
                    received_unix_s=ev.received_unix_s,
                    hmac_key=self.bus.threat_hmac_key,
                )
                if refused is not None:
                    self.book.reject(refused)
                    log.warning("threat removal rejected: %s %s", refused.reason, refused.detail)
                    continue
                if self.book.remove(ev.threat_id):
                    changes.append((ev.threat_id, received))
                    self._event("threat_removed", id=ev.threat_id)
                continue
            parsed = parse_threat(
                ev.threat_id,
                ev.payload,
                received_s=received,
                received_unix_s=ev.received_unix_s,
                extent=extent,
                max_radius_m=self.cfg.zenoh.max_radius_m,
                hmac_key=self.bus.threat_hmac_key,
            )
            if isinstance(parsed, Rejection):
                self.book.reject(parsed)
                log.warning("threat report rejected: %s %s", parsed.reason, parsed.detail)
                continue
            if self.book.apply(parsed):
                changes.append((parsed.id, received))
                self.threat_records.append(
                    ThreatRecord(parsed.id, parsed.x_m, parsed.y_m, parsed.radius_m, received)
                )
                self._event("threat", id=parsed.id, x=parsed.x_m, y=parsed.y_m, r=parsed.radius_m)
        for tid in self.book.expire(self.now()):
            changes.append((tid, self.now()))
            self._event("threat_expired", id=tid)
        return changes

    def _request_replan(
        self,
        loop: ControlLoop,
        reason: str,
        threat_id: str | None,
        received_s: float,
        *,
        not_before_s: float = -math.inf,
    ) -> None:
        """Plan from the reference's state at the switch time ``max(now + lead, not_before_s)``
        (in track), or from the mission's start (before it)."""
        assert self.worker is not None
        self._version += 1
        zones = self._zones()
        t = self.now()
        in_track = loop.mission.phase is Phase.TRACK and loop.flying
        if in_track and loop.reference is not None:
            self._brake_if_entering(loop, zones, t)
        t_switch = max(t + self._lead_s, not_before_s)
        initial = loop.current_reference_state(t_switch) if in_track else None
        start = (float(initial[0][0]), float(initial[0][1])) if initial else self.cfg.mission.start
        req = PlanRequest(
            version=self._version,
            reason=reason,
            threat_id=threat_id,
            start_xy=start,
            goal_xy=self.cfg.mission.goal,
            no_fly=zones,
            t_switch_s=t_switch if in_track else 0.0,
            initial=initial,
            received_s=received_s,
        )
        self._requests[req.version] = req
        self.counters.replans_requested += 1
        self.worker.submit(req)

    def _brake_if_entering(self, loop: ControlLoop, zones: tuple[NoFlyZone, ...], t: float) -> None:
        ref = loop.reference
        assert ref is not None
        ts = np.linspace(t, t + BRAKE_LOOKAHEAD_S, 41)
        pts = np.array([ref.sample(float(s))[0][:2] for s in ts])
        for z in zones:
            if float(np.min(np.hypot(pts[:, 0] - z.x_m, pts[:, 1] - z.y_m))) < z.radius_m:
                loop.brake_now()
                self._event("braking", zone=[z.x_m, z.y_m, z.radius_m])
                return

    def _handle_results(self, loop: ControlLoop, results: list[PlanResult]) -> None:
        for res in results:
            req = res.request
            self._update_lead((res.plan_ms + res.build_ms) / 1e3)
            if req.version != self._version:
                continue  # superseded by a newer request
            self._answered_version = req.version
            if res.error is not None or res.trajectory is None or res.path is None:
                self.counters.no_path += 1
                loop.brake_now()
                self._event("no_path", reason=res.error or "", threat=req.threat_id)
                continue
            reference: ReferenceSource = res.trajectory
            t_switch = req.t_switch_s
            late_margin_s = LATE_TICKS * self.setup.mpc.period_s
            if req.initial is not None and self.now() > req.t_switch_s - late_margin_s:
                # Arrived after (or too close to) its switch time: join it from the reference
                # being flown, a few ticks from now, with a blend; no second plan.
                self.counters.replans_late += 1
                t_switch = self.now() + late_margin_s
                p0, v0, a0 = loop.current_reference_state(t_switch)
                lim = self.setup.route.limits
                reference = blend_onto(
                    res.trajectory,
                    t_switch,
                    p0,
                    v0,
                    a0,
                    acc_max_m_s2=0.3 * lim.acc_xy_max_m_s2,
                    jerk_max_m_s3=0.3 * lim.jerk_max_m_s3,
                )
            loop.schedule(
                PendingSwitch(
                    req.version,
                    reference,
                    t_switch,
                    req.received_s,
                    req.threat_id,
                    req.reason,
                )
            )
            self._record_plan(
                req.version,
                req.reason,
                res.path.waypoints_m.tolist(),
                req.threat_id,
                plan_ms=res.plan_ms,
                build_ms=res.build_ms,
            )

    def _update_lead(self, work_s: float) -> None:
        """Lead = the median of the worker's recent plan + build times + a margin: a late
        answer only costs ``LATE_TICKS`` (it is blended in), so the median, not the worst case,
        is the right bet; one slow search does not delay the next fast one."""
        self._recent_work_s.append(work_s)
        self._lead_s = float(np.median(self._recent_work_s)) + LEAD_MARGIN_S

    def _record_plan(
        self,
        version: int,
        reason: str,
        waypoints: list[list[float]],
        threat_id: str | None,
        **extra: float,
    ) -> None:
        plan = {
            "version": version,
            "reason": reason,
            "threat_id": threat_id,
            "waypoints": waypoints,
            "t": self.now(),
            **extra,
        }
        self.plans.append(plan)
        if self.bus is not None:
            self.bus.publish_plan(plan)

    def _collect_switches(self, loop: ControlLoop) -> None:
        while self._reported_switches < len(loop.switched):
            switch, t_flown = loop.switched[self._reported_switches]
            self._reported_switches += 1
            if switch.threat_id is not None and switch.version > 0:
                latency_ms = (t_flown - switch.received_s) * 1e3
                self.replans.append(ReplanRecord(switch.threat_id, latency_ms, switch.reason))
                self._event("replanned", version=switch.version, latency_ms=round(latency_ms, 2))

    # -- the supervisor -------------------------------------------------------------------
    def _say(self, text: str) -> None:
        if self.progress is not None:
            self.progress(text)
        log.info(text)

    def run(self) -> int:
        """Fly the mission; 0 when complete, 3 when it ended otherwise (reason logged)."""
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        # A full garbage collection walks every tracked object: with numpy, scipy, zenoh and
        # pymavlink's dialect loaded that is ~115,000 objects and 50 ms holding the GIL, twice a
        # second at this loop's allocation rate (measured). Everything alive now is permanent:
        # frozen objects are never scanned again, so a collection only walks what the flight
        # allocates.
        gc.collect()
        gc.freeze()
        try:
            return self._run()
        except MissionEndedError as err:
            self._say(f"mission ended: {err}")
            print(f"mission-service: {err}", file=sys.stderr)
            return EXIT_MISSION_ENDED
        except InputError:
            raise  # a bad config or file: the CLI says which and exits 2
        except Exception as err:  # a bug or a broken adapter: say so, hand back, exit 3
            log.exception("mission service failed")
            print(f"mission-service: internal error: {type(err).__name__}: {err}", file=sys.stderr)
            return EXIT_MISSION_ENDED
        finally:
            self._shutdown()

    def _run(self) -> int:
        route = RoutePlanner(self.setup.terrain, self.setup.route)
        self.bus = ZenohBus(
            self.cfg.zenoh,
            self.cfg.vehicle.id,
            self.status,
            clock=self.clock,
            allow_non_loopback=self.cfg.zenoh.allow_non_loopback,
        )
        self.bus.start()
        route_ref = self._initial_route(route, ())
        m = self.cfg.mission
        p0, v0, a0, _ = route_ref.sample(route_ref.t0_s + 1.0)
        warmup = PlanRequest(
            0, "warmup", None, (float(p0[0]), float(p0[1])), m.goal, (), 1.0, (p0, v0, a0), 0.0
        )
        self.worker = self.worker_factory(self.setup.terrain, self.setup.route, warmup=warmup)
        link = self._start_link()
        controller = self.controller_factory(self.setup)
        loop = ControlLoop(self.setup, link, controller, self.clock, self.t_origin_s)
        self.loop = loop
        loop.start()
        self._say("streaming setpoints, requesting offboard and arming")
        self._engage(link, loop)
        loop.begin_flight(self._takeoff(loop, route_ref), route_ref)
        last_state_pub = last_plan_pub = -math.inf
        last_phase = ""
        while True:
            if self._stop_requested.is_set():
                self._stop_and_hold(link, loop)
                return EXIT_OK
            for threat_id, received in self._drain_threats():
                self._request_replan(loop, "threat", threat_id, received)
            assert self.worker is not None
            self._handle_results(loop, self.worker.poll())
            self._collect_switches(loop)
            self._flush_rows(loop)
            now = self.clock()
            tel = link.snapshot()
            if now - last_state_pub >= 0.1:
                last_state_pub = now
                self._publish_state(loop, tel)
            if now - last_plan_pub >= 1.0 and self.plans:
                last_plan_pub = now
                assert self.bus is not None
                self.bus.publish_plan(self.plans[-1])
            phase = loop.mission.log_phase
            if phase != last_phase:
                last_phase = phase
                self._say(f"phase: {phase}")
            self._supervise(link, loop, tel)
            done = loop.mission.phase is Phase.DONE
            if done and self._finish_landing(link, loop) and not self.stay:
                return EXIT_OK
            # Wake at once for a threat report; poll fast while a replan is being computed,
            # so neither waits for the next tick (both count in the replan latency).
            waiting_for_plan = self._answered_version != self._version
            assert self.bus is not None
            self.bus.wait_for_threats(SUPERVISOR_FAST_S if waiting_for_plan else SUPERVISOR_TICK_S)

    def _supervise(self, link: AutopilotLink, loop: ControlLoop, tel: Telemetry) -> None:
        """The exit conditions, each reported as an event first. The loop stops commanding
        (``streaming`` off) before a MissionEndedError, so the autopilot keeps the vehicle."""
        if tel.reboots > 0:
            loop.streaming = False
            self._event("autopilot_reboot", time_boot_ms=tel.position_boot_ms)
            raise MissionEndedError("autopilot rebooted (time_boot_ms went back)")
        if self._supervise_link(link, loop, tel):
            return
        now = self.clock()
        landing_done = loop.mission.phase is Phase.DONE
        engaged_at = self._engaged_at
        if now - engaged_at > MODE_CHANGE_GRACE_S and tel.heartbeat_rx_s > engaged_at:
            if not self._in_control_mode(tel) and not landing_done:
                loop.streaming = False
                texts = "; ".join(t for _, _, t in list(self._statustexts)[-3:])
                self._event("mode_changed", custom_mode=tel.custom_mode, statustext=texts)
                raise MissionEndedError(
                    f"autopilot left offboard/guided (custom_mode {tel.custom_mode:#x}"
                    f"{': ' + texts if texts else ''}): failsafe or pilot takeover"
                )
            if not tel.armed and not landing_done:
                loop.streaming = False
                self._event("disarmed_in_flight")
                raise MissionEndedError("the autopilot disarmed during the mission")

    def _supervise_link(self, link: AutopilotLink, loop: ControlLoop, tel: Telemetry) -> bool:
        """Link-loss supervision; True while the link is down (no mode checks then).

        The loop stops streaming once telemetry is ``link_loss_s`` old (event ``link_lost``).
        The link is back once telemetry is fresh again and a HEARTBEAT newer than the loss has
        arrived (mode and armed state re-read): event ``link_restored``. Then, with
        ``resume_after_link_loss``, the mission resumes from where the vehicle is
        (:meth:`_resume`); without, the service stays passive and ends (exit 3). A link that
        stays away for ``connect_timeout_s`` ends the mission too.
        """
        now = self.clock()
        m = self.cfg.mavlink
        if self._link_down is None:
            if not loop.link_lost:
                return False
            self._link_down = (tel.position_rx_s, now)
            self._event(
                "link_lost", silent_s=round(now - tel.position_rx_s, 3), stopped_streaming=True
            )
            self._say("link lost: setpoints stopped, the autopilot's failsafe has the vehicle")
        down_since, seen_at = self._link_down
        fresh = now - tel.position_rx_s <= m.state_timeout_s
        if not (fresh and tel.heartbeat_rx_s > seen_at):
            if now - down_since > m.connect_timeout_s:
                raise MissionEndedError(f"link lost: no telemetry for {now - down_since:.1f} s")
            return True
        self._link_down = None
        self._event(
            "link_restored",
            down_s=round(tel.position_rx_s - down_since, 3),
            custom_mode=tel.custom_mode,
            armed=tel.armed,
            resume=m.resume_after_link_loss,
        )
        if not m.resume_after_link_loss:
            raise MissionEndedError(
                f"link lost for {tel.position_rx_s - down_since:.1f} s; "
                "resume_after_link_loss is false: the vehicle stays with the autopilot "
                f"(custom_mode {tel.custom_mode:#x}, {'armed' if tel.armed else 'disarmed'})"
            )
        self._resume(link, loop)
        return False

    def _resume(self, link: AutopilotLink, loop: ControlLoop) -> None:
        """Stream from the measured state, re-enter offboard/guided, rebase on the state then
        and (in track) replan from there to the goal."""
        if not link.snapshot().armed:
            raise MissionEndedError("link restored but the autopilot has disarmed")
        loop.resume()
        time.sleep(STREAM_BEFORE_OFFBOARD_S)  # the autopilot wants a setpoint stream first
        self._set_control_mode(link)
        loop.rebase()
        self._engaged_at = self.clock()
        self._event("resumed", phase=loop.mission.phase.value)
        if loop.mission.phase is Phase.TRACK and loop.reference is not None:
            self._request_replan(
                loop, "link_restored", None, self.now(), not_before_s=loop.reference.t_end_s
            )

    def _finish_landing(self, link: AutopilotLink, loop: ControlLoop) -> bool:
        if not link.snapshot().armed:
            return True
        result = link.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (0.0,), retries=2)
        if result == mavlink2.MAV_RESULT_ACCEPTED:
            self._event("disarmed")
            self._wait("disarm", lambda: not link.snapshot().armed, 5.0)
            return True
        # The autopilot does not believe it has landed: hand over to its own land mode.
        link.command_long(mavlink2.MAV_CMD_NAV_LAND, ())
        loop.streaming = False
        self._wait("auto-disarm after landing", lambda: not link.snapshot().armed, 30.0)
        return True

    def _stop_and_hold(self, link: AutopilotLink, loop: ControlLoop) -> None:
        self._event("stop_requested")
        if loop.flying and loop.mission.phase is not Phase.DONE:
            result = link.command_long(mavlink2.MAV_CMD_DO_SET_MODE, self._hold_command())
            self._event("hold_commanded", result=result)
        loop.streaming = False

    def _publish_state(self, loop: ControlLoop, tel: Telemetry) -> None:
        assert self.bus is not None
        p = loop.last_position_m
        self.bus.publish_state(
            {
                "t": round(self.now(), 3),
                "vehicle": self.cfg.vehicle.id,
                "phase": loop.mission.log_phase,
                "position_m": None if p is None else [float(v) for v in p],
                "velocity_m_s": [float(v) for v in loop.last_velocity_m_s],
                "plan_version": loop.plan_version,
                "armed": tel.armed,
                "custom_mode": tel.custom_mode,
                "blocked": loop.mission.blocked,
                "link_ok": not loop.link_lost,
            }
        )

    def _flush_rows(self, loop: ControlLoop) -> None:
        writer = getattr(self, "_writer", None)
        if writer is None:
            writer = FlightLogWriter(self.out_dir / "flight.csv")
            self._writer = writer
            self._all_rows: list[LogRow] = []
        while loop.rows:
            row = loop.rows.popleft()
            writer.write(row)
            self._all_rows.append(row)

    def _shutdown(self) -> None:
        loop = self.loop
        if loop is not None:
            loop.streaming = False
            loop.stop()
            self._flush_rows(loop)
            self._collect_switches(loop)
        writer = getattr(self, "_writer", None)
        if writer is not None:
            writer.close()
        rows: list[LogRow] = getattr(self, "_all_rows", [])
        goal = np.array([*self.cfg.mission.goal, math.nan])
        if rows:
            tracked = [r for r in rows if r.phase in ("track", "hold")]
            goal[2] = tracked[-1].ref_z if tracked else math.nan
        summary = summarize(
            rows,
            self.setup.log_limits,
            goal_xyz_m=goal,
            replans=self.replans,
            threats=self.threat_records,
            extra={
                "limits": asdict(self.setup.log_limits),
                "loop": loop.stats.summary() if loop else {},
                "events": self.events,
                "plans": self.plans,
                "status": self.status(),
            },
        )
        write_summary(self.out_dir / "summary.json", summary)
        for closer in (self.worker, self.link, self.bus):
            if closer is not None:
                try:
                    closer.close()
                except Exception:  # shutting down: one failure must not keep the others open
                    log.exception("closing %s failed", type(closer).__name__)


def install_signal_handlers(service: MissionService) -> None:
    """SIGINT/SIGTERM stop the mission cleanly (main thread only)."""

    def handler(signum: int, frame: FrameType | None) -> None:
        service.request_stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
