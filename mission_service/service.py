"""``mission-service run``: the flight director wired to MAVLink, Zenoh, the planner and the disk.

The mission logic is all in :class:`~mission_service.core.flight_director.FlightDirector`; this
module only moves values between it and the world. A tick flows one way::

    clock -> ControlLoop: newest telemetry -> Tick; commands drained from its queue
          -> director.step(tick, commands) -> TickResult
          -> SET_ATTITUDE_TARGET (if any) -> outbox
    MissionService (the supervisor, main thread) drains the outbox:
          rows -> flight recorder; events, plans, state -> Zenoh; plan requests -> planner worker;
          vehicle requests -> commander thread; and feeds the loop's queue with threat changes,
          plan answers, request outcomes, operator commands and the stop.

Threads: the control loop (fixed rate on the monotonic clock, deadlines; it never waits on
anything but its next deadline), the supervisor, the commander (COMMAND_LONG and its ACK, off
both of them), the MAVLink receiver and heartbeat, Zenoh's own, and the planner process.
"""

from __future__ import annotations

import gc
import logging
import math
import os
import queue
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mission_service.adapters.autopilot_dialect import (
    PositionCheck,
    autopilot_status,
    compensate_angle_boost,
    outcome,
    request_command,
    vehicle_sample,
)
from mission_service.adapters.autopilot_link import AutopilotLink
from mission_service.adapters.flight_log import FlightRecorder, check_writable, log_row
from mission_service.adapters.mavlink_codec import set_attitude_target_rates
from mission_service.adapters.mavlink_link import MavlinkEndpoint
from mission_service.adapters.message_auth import RejectionLog
from mission_service.adapters.systemd import Notifier
from mission_service.adapters.zenoh_bus import CommandRequest, ZenohBus
from mission_service.clock import Clock, SystemClock
from mission_service.core.airspace import ThreatDesk, ZoneChange
from mission_service.core.controller import FlightController
from mission_service.core.director_io import (
    Command,
    CommandReply,
    DirectorEvent,
    Fly,
    Hold,
    Land,
    PlanAdopted,
    PlanAnswer,
    PlannerFailed,
    PlannerReady,
    PublishedTrajectory,
    Resume,
    Return,
    Stop,
    TakeOver,
    TickResult,
    TrafficChanged,
    ZonesChanged,
)
from mission_service.core.fleet import parse_trajectory, trajectory_message
from mission_service.core.flight_director import FlightDirector
from mission_service.core.metrics import ReplanRecord, ThreatRecord
from mission_service.core.operator import FlyCommand, SimpleCommand, parse_command
from mission_service.core.planning import PlanRequest
from mission_service.core.threats import Rejection, check_removal, parse_threat
from mission_service.core.vehicle import Tick, VehicleRequest, VehicleRequestDone
from mission_service.errors import InputError
from mission_service.mission_setup import MissionSetup
from mission_service.planner_worker import PlannerWorker, WorkerDiedError

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_INPUT = 2
EXIT_MISSION_ENDED = 3
STARTUP_MISSION_ID = "startup"
STARTUP_COMMAND_ID = 1
STREAMS_HZ = {
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
}
"""The telemetry the director needs, asked for with MAV_CMD_SET_MESSAGE_INTERVAL (restored on
exit)."""
HOVER_PARAMS = {"px4": "MPC_THR_HOVER", "ardupilot": "MOT_THST_HOVER"}
ORIGIN_WAIT_S = 2.0
"""How long start-up waits for GPS_GLOBAL_ORIGIN (then HOME_POSITION)."""
STATUSTEXT_SEVERITY = {
    "mission_accepted": mavlink2.MAV_SEVERITY_INFO,
    "mission_started": mavlink2.MAV_SEVERITY_INFO,
    "returning": mavlink2.MAV_SEVERITY_INFO,
    "mission_completed": mavlink2.MAV_SEVERITY_INFO,
    "replanned": mavlink2.MAV_SEVERITY_INFO,
    "command_refused": mavlink2.MAV_SEVERITY_NOTICE,
    "no_path": mavlink2.MAV_SEVERITY_WARNING,
    "evaded": mavlink2.MAV_SEVERITY_WARNING,
    "braking": mavlink2.MAV_SEVERITY_WARNING,
    "hover_thrust_fallback": mavlink2.MAV_SEVERITY_WARNING,
    "land_handover": mavlink2.MAV_SEVERITY_WARNING,
    "planner_timeout": mavlink2.MAV_SEVERITY_ERROR,
    "planner_died": mavlink2.MAV_SEVERITY_ERROR,
    "mission_ended": mavlink2.MAV_SEVERITY_CRITICAL,
    "link_lost": mavlink2.MAV_SEVERITY_CRITICAL,
    "mode_changed": mavlink2.MAV_SEVERITY_CRITICAL,
    "autopilot_reboot": mavlink2.MAV_SEVERITY_CRITICAL,
    "disarmed_in_flight": mavlink2.MAV_SEVERITY_CRITICAL,
}
"""Which events go to the ground station as STATUSTEXT, and how loud."""
PARAM_TIMEOUT_S = 1.0
GUID_OPTIONS_THRUST_BIT = 8
"""ArduPilot GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET ``thrust`` is thrust, not a climb rate."""
SUPERVISOR_TICK_S = 0.02
"""The supervisor's idle period (it wakes earlier for a threat report)."""
SUPERVISOR_FAST_S = 0.002
"""Its period while a replan is outstanding (the answer is polled from the worker's pipe)."""
STATE_PERIOD_S = 0.1
PLAN_PERIOD_S = 1.0
STATUS_PERIOD_S = 0.2
LOOP_STATS_PERIOD_S = 1.0
"""The status's loop timing (percentiles of up to 20,000 ticks, ~5 ms) is redone this often."""
COMMAND_REPLY_S = 0.95
"""An operator command is answered within this (INTERFACE.md: within 1 s)."""
STARTUP_STATE_WAIT_S = 5.0
"""How long start-up waits for the director's first view of the vehicle (the airborne rule)."""
LOOP_HEALTHY_S = 0.5
"""The control loop is healthy (the systemd watchdog is fed) while it ticked this recently."""
STOP_WAIT_S = 10.0
"""How long a stop waits for the director to hand the vehicle over before closing anyway."""
TRAFFIC_PERIOD_S = 1.0
"""With peers about, their tracks are handed to the director again at least this often."""
GIL_SWITCH_INTERVAL_S = 0.0005
"""Python's default 5 ms hand-over would add up to 5 ms of jitter to the control thread."""


@dataclass
class LoopStats:
    """Loop timing: periods, lateness past the deadline, step times (microseconds), and counts.

    ``step_us`` is the director's step in wall time, ``step_cpu_us`` the CPU time the control
    thread spent in it (``time.thread_time``): the step's own cost, without the time the thread
    waited for a core on a machine that runs more processes than it has cores.

    ``overruns``: ticks that started more than one period after their deadline (the step before
    overran, or the thread was not scheduled; the schedule re-bases instead of bursting).
    ``errors``: ticks whose step raised (nothing was sent then).
    """

    periods_us: deque[float] = field(default_factory=lambda: deque(maxlen=20000))
    late_us: deque[float] = field(default_factory=lambda: deque(maxlen=20000))
    step_us: deque[float] = field(default_factory=lambda: deque(maxlen=20000))
    step_cpu_us: deque[float] = field(default_factory=lambda: deque(maxlen=20000))
    overruns: int = 0
    errors: int = 0
    ticks: int = 0

    def summary(self) -> dict[str, Any]:
        """Medians, p99s and counts (JSON)."""

        def pct(values: deque[float]) -> tuple[float, float, float]:
            """Median, p99 and max, one copy of the window."""
            if not values:
                return math.nan, math.nan, 0.0
            a = np.fromiter(values, dtype=np.float64, count=len(values))
            median, p99 = np.percentile(a, (50, 99))
            return float(median), float(p99), float(a.max())

        period, late, step = pct(self.periods_us), pct(self.late_us), pct(self.step_us)
        cpu = pct(self.step_cpu_us)
        return {
            "ticks": self.ticks,
            "period_us": {"median": period[0], "p99": period[1]},
            "jitter_us": {"p99": late[1], "max": late[2]},
            "step_us": {"median": step[0], "p99": step[1]},
            "step_cpu_us": {"median": cpu[0], "p99": cpu[1]},
            "overruns": self.overruns,
            "errors": self.errors,
        }


@dataclass(frozen=True, eq=False)
class Outgoing:
    """One tick's result for the supervisor, with the step time and the wall-clock time."""

    result: TickResult
    step_us: float
    unix_time: float


class ControlLoop:
    """The fixed-rate loop: telemetry in, the director's step, the setpoint out. No logic."""

    def __init__(
        self,
        director: FlightDirector,
        link: AutopilotLink,
        clock: Clock,
        t_origin_s: float,
        home_world_m: np.ndarray,
        flavour: str,
        position_check: PositionCheck | None = None,
        wake_supervisor: Callable[[], None] = lambda: None,
    ) -> None:
        self.director = director
        self.position_check = position_check
        self.wake_supervisor = wake_supervisor
        """Called after a tick that asks the supervisor for something at once (a plan, a reply
        to a command, a vehicle request), so that it does not wait for its own next tick."""
        self.link = link
        self.clock = clock
        self.t_origin_s = t_origin_s
        self.home_world_m = home_world_m
        self.flavour = flavour
        self.period_s = director.params.period_s
        self.commands: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self.outbox: queue.SimpleQueue[Outgoing] = queue.SimpleQueue()
        self.stats = LoopStats()
        self.last_tick_s = -math.inf
        """When the last tick finished (the clock's monotonic time)."""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="control-loop", daemon=True)

    def start(self) -> None:
        """Start ticking."""
        self._thread.start()

    def stop(self) -> None:
        """Stop ticking (joins the thread)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)

    @property
    def alive(self) -> bool:
        """True while the loop thread runs."""
        return self._thread.is_alive()

    def _run(self) -> None:
        clock = self.clock
        next_deadline = clock.monotonic()
        last_tick: float | None = None
        while not self._stop.is_set():
            now = clock.monotonic()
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
            try:
                self._tick(now)
            except Exception:  # the loop never dies: count, log, send nothing this tick
                self.stats.errors += 1
                log.exception("control step failed")
            self.stats.ticks += 1
            self.last_tick_s = clock.monotonic()

    def _tick(self, now: float) -> None:
        tel = self.link.snapshot()
        tick = Tick(
            now - self.t_origin_s,
            vehicle_sample(tel, now, self.home_world_m),
            autopilot_status(tel, now, self.flavour, self.position_check),
        )
        commands: list[Command] = []
        while True:
            try:
                commands.append(self.commands.get_nowait())
            except queue.Empty:
                break
        tic, tic_cpu = time.perf_counter(), time.thread_time()
        result = self.director.step(tick, commands)
        step_us = (time.perf_counter() - tic) * 1e6
        self.stats.step_us.append(step_us)
        self.stats.step_cpu_us.append((time.thread_time() - tic_cpu) * 1e6)
        sp = result.setpoint
        if sp is not None:
            attitude = tick.vehicle.attitude_q if tick.vehicle is not None else None
            sp = compensate_angle_boost(self.flavour, sp, attitude)
            link = self.link
            link.send(
                set_attitude_target_rates(link.mav, link.time_boot_ms(), link.target_system, 1, sp)
            )
        self.outbox.put(Outgoing(result, step_us, self.clock.wall()))
        if result.plan_requests or result.replies or result.vehicle_requests:
            self.wake_supervisor()


class Commander:
    """Runs the director's vehicle requests one at a time: COMMAND_LONG until its ACK (or none),
    the outcome handed back to the loop's queue."""

    def __init__(
        self, link: AutopilotLink, flavour: str, answers: queue.SimpleQueue[Command]
    ) -> None:
        self.link = link
        self.flavour = flavour
        self.answers = answers
        self.requests: queue.SimpleQueue[VehicleRequest | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="commander", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            req = self.requests.get()
            if req is None:
                return
            command, params = request_command(self.flavour, req.kind)
            try:
                result = self.link.command_long(command, params)
            except Exception:  # a broken link: no answer, the director decides
                log.exception("command %s failed", req.kind)
                result = None
            self.answers.put(VehicleRequestDone(req.request_id, req.kind, outcome(result), result))

    def close(self) -> None:
        """Stop after the request in progress."""
        self.requests.put(None)
        self._thread.join(timeout=5.0)


class MissionEndedError(Exception):
    """The start-up could not reach the autopilot: exit 3 with this reason."""


class MissionService:
    """Wires the link, the bus, the planner worker, the recorders and the control loop."""

    def __init__(
        self,
        setup: MissionSetup,
        out_dir: Path,
        *,
        stay: bool = False,
        clock: Clock | None = None,
        progress: Callable[[str], None] | None = None,
        controller_factory: Callable[[MissionSetup], FlightController] | None = None,
        worker_factory: Callable[..., PlannerWorker] = PlannerWorker,
        mission_dir: Callable[[str], Path] | None = None,
        environ: Mapping[str, str] | None = None,
    ) -> None:
        self.setup = setup
        self.cfg = setup.cfg
        self.out_dir = out_dir
        self.stay = stay or setup.cfg.mission.goal is None
        self.clock: Clock = clock if clock is not None else SystemClock()
        self.progress = progress
        self.controller_factory = controller_factory or MissionSetup.controller
        self.worker_factory = worker_factory
        self.t_origin_s = self.clock.monotonic()
        self.desk = ThreatDesk(setup.cfg.mission.threat_margin_m)
        self.fleet = setup.fleet_desk()
        self._held_reports: dict[str, bytes] = {}
        """The raw report of every threat held, by key (answered to late joiners)."""
        self._traffic_sent_s = -math.inf
        self.events: list[dict[str, Any]] = []
        self.plans: list[dict[str, Any]] = []
        self.last: TickResult | None = None
        self.link: AutopilotLink | None = None
        self.bus: ZenohBus | None = None
        self.worker: PlannerWorker | None = None
        self.loop: ControlLoop | None = None
        self._commander: Commander | None = None
        self._recorders: dict[str, FlightRecorder] = {}
        self._replies: dict[int, CommandReply] = {}
        self._stop_requested = threading.Event()
        self._snapshot: dict[str, Any] = {"vehicle": setup.cfg.vehicle.id, "phase": "starting"}
        self._loop_summary: tuple[float, dict[str, Any]] = (-math.inf, {})
        self._restarting = threading.Event()
        self._rejections = RejectionLog(log, "threat report")
        self._plan_outstanding = False
        self._log_phase = ""
        self._exit: int | None = None
        self._mission_dir_of = mission_dir
        self._notifier = Notifier(os.environ if environ is None else environ)
        self._commands: dict[int, tuple[CommandRequest, float]] = {}
        """Operator commands handed to the director, by command id, with their deadlines."""
        self._next_command_id = STARTUP_COMMAND_ID + 1
        self._missions_made = 0
        self._endpoint: MavlinkEndpoint | None = None
        self._intervals: dict[int, float | None] = {}
        """The streams start-up changed, with their intervals before (None: unknown)."""
        self._guid_options: float | None = None
        """ArduPilot's GUID_OPTIONS before start-up set bit 3 (None: not changed)."""

    # -- helpers --------------------------------------------------------------------------------
    def now(self) -> float:
        """Mission time: seconds since the service started (the log's clock)."""
        return self.clock.monotonic() - self.t_origin_s

    def _say(self, text: str) -> None:
        if self.progress is not None:
            self.progress(text)
        log.info(text)

    def request_stop(self, *_: Any) -> None:
        """SIGINT/SIGTERM/SIGHUP: hand the vehicle to the autopilot's hold, exit 0."""
        self._stop_requested.set()

    def status(self) -> dict[str, Any]:
        """The ``status`` queryable's answer: the last snapshot (refreshed 5 times a second by
        the supervisor; called on Zenoh's thread, so it computes nothing)."""
        return self._snapshot

    def _submit(self, command: Command) -> None:
        assert self.loop is not None
        self.loop.commands.put(command)

    # -- start-up -------------------------------------------------------------------------------
    def _wait(self, what: str, done: Callable[[], bool], timeout_s: float) -> None:
        deadline = self.clock.monotonic() + timeout_s
        while not done():
            if self._stop_requested.is_set():
                raise MissionEndedError(f"stopped while waiting for {what}")
            if self.clock.monotonic() > deadline:
                raise MissionEndedError(f"no {what} within {timeout_s:g} s")
            self.clock.sleep(0.02)

    def _start_link(self) -> AutopilotLink:
        """Connect, find out who the autopilot is (flavour, hover thrust), ask for the streams
        the director needs, and (ArduPilot) the thrust option; every change remembered so that
        :meth:`_restore` puts it back on exit."""
        m = self.cfg.mavlink
        assert self._endpoint is not None
        link = AutopilotLink(self._endpoint, m.system_id, self.clock.monotonic)
        link.start()
        self.link = link
        self._say(f"waiting for the autopilot's heartbeat on {m.url}")
        self._wait(
            f"autopilot heartbeat on {m.url}",
            lambda: link.snapshot().heartbeat_rx_s > -math.inf,
            m.connect_timeout_s,
        )
        flavour = flavour_of(m.autopilot, link.snapshot().autopilot_type)
        hover = self._hover_thrust(link, flavour)
        self.setup = self.setup.with_autopilot(flavour, hover, self._autopilot_origin(link))
        self.cfg = self.setup.cfg
        for msg_id, rate_hz in STREAMS_HZ.items():
            self._intervals[msg_id] = link.message_interval(msg_id)
            result = link.command_long(
                mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), 1e6 / rate_hz)
            )
            if result != mavlink2.MAV_RESULT_ACCEPTED:
                self._event_dict("interval_refused", message_id=msg_id, result=result)
        self._wait("LOCAL_POSITION_NED", lambda: link.snapshot().position_ned_m is not None, 10.0)
        if flavour == "ardupilot":
            self._set_ardupilot_thrust_option(link)
        return link

    def _autopilot_origin(self, link: AutopilotLink) -> np.ndarray | None:
        """In a georeferenced world without a configured ``home``: the autopilot's own local
        origin, from GPS_GLOBAL_ORIGIN (asked with MAV_CMD_REQUEST_MESSAGE), else from
        HOME_POSITION, as a world point (z its altitude AMSL); None elsewhere or without an
        answer (then ``home`` defaults to the start, warned)."""
        geo = self.setup.geo
        if geo is None or self.cfg.mission.home_given is not None:
            return None
        for msg_id in (
            mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
            mavlink2.MAVLINK_MSG_ID_HOME_POSITION,
        ):
            link.command_long(mavlink2.MAV_CMD_REQUEST_MESSAGE, (float(msg_id),), retries=1)
            deadline = self.clock.monotonic() + ORIGIN_WAIT_S
            while link.snapshot().gps_origin is None and self.clock.monotonic() < deadline:
                self.clock.sleep(0.02)
            origin = link.snapshot().gps_origin
            if origin is not None:
                lat, lon, alt = origin
                x, y = geo.to_world(lat, lon)
                self._event_dict("autopilot_origin", lat=lat, lon=lon, alt_amsl_m=alt)
                return np.array([float(x), float(y), alt])
        self._event_dict("no_autopilot_origin")
        self._say("warning: the autopilot sent no GPS_GLOBAL_ORIGIN or HOME_POSITION; home = start")
        return None

    def _hover_thrust(self, link: AutopilotLink, flavour: str) -> float:
        """MPC_THR_HOVER (PX4) or MOT_THST_HOVER (ArduPilot) read from the autopilot, or the
        config's ``hover_thrust`` (forced, or as the fallback without an answer: warned)."""
        v = self.cfg.vehicle
        if v.hover_thrust_source == "config":
            return v.hover_thrust
        name = HOVER_PARAMS[flavour]
        answer = link.param_read(name, timeout_s=PARAM_TIMEOUT_S, retries=2)
        if answer is not None and 0.0 < answer < 1.0:
            self._event_dict("hover_thrust", source=name, value=answer)
            return answer
        self._event_dict("hover_thrust_fallback", param=name, answer=answer, value=v.hover_thrust)
        self._say(
            f"warning: no valid {name} from the autopilot ({answer}); "
            f"flying with [vehicle] hover_thrust = {v.hover_thrust}"
        )
        return v.hover_thrust

    def _set_ardupilot_thrust_option(self, link: AutopilotLink) -> None:
        """Read GUID_OPTIONS, set bit 3 on top of what is there, and check the PARAM_VALUE
        answer; an unconfirmed option is reported (event ``guid_options_unconfirmed``): the
        autopilot would read ``thrust`` as a climb rate."""
        current = link.param_read("GUID_OPTIONS", timeout_s=PARAM_TIMEOUT_S)
        self._guid_options = current
        wanted = (int(current) if current is not None else 0) | GUID_OPTIONS_THRUST_BIT
        answer = link.param_set(
            "GUID_OPTIONS", float(wanted), mavlink2.MAV_PARAM_TYPE_INT32, timeout_s=PARAM_TIMEOUT_S
        )
        if answer is None or not int(answer) & GUID_OPTIONS_THRUST_BIT:
            self._event_dict("guid_options_unconfirmed", answer=answer)
            self._say("warning: GUID_OPTIONS bit 3 not confirmed; thrust may be read as climb rate")
        else:
            self._event_dict("guid_options_set", value=int(answer))

    def _restore(self) -> None:
        """Put back what start-up changed: the message intervals (as they were, or the
        autopilot's default when it did not say) and GUID_OPTIONS."""
        link = self.link
        if link is None:
            return
        for msg_id, before in self._intervals.items():
            interval = 0.0 if before is None or before <= 0.0 else before
            link.command_long(
                mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), interval), retries=1
            )
        if self._guid_options is not None:
            link.param_set(
                "GUID_OPTIONS",
                float(self._guid_options),
                mavlink2.MAV_PARAM_TYPE_INT32,
                timeout_s=PARAM_TIMEOUT_S,
                retries=1,
            )
        if self._intervals or self._guid_options is not None:
            self._event_dict("autopilot_settings_restored", intervals=len(self._intervals))

    def _warmup(self) -> PlanRequest:
        m = self.cfg.mission
        goal = m.goal if m.goal is not None else m.start
        return PlanRequest(
            0, "warmup", None, m.start, goal, (), 0.0, None, 0.0, m.alpha, m.speed_m_s
        )

    # -- the supervisor -------------------------------------------------------------------------
    def run(self) -> int:
        """Fly (and serve); 0 when complete or stopped, 3 when a mission ended otherwise, 2 when
        the configured mission is refused (reason on stderr)."""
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
        check_writable(self.out_dir)  # before anything reaches the autopilot
        self._endpoint = MavlinkEndpoint.from_config(self.cfg.mavlink)  # a refused URL: exit 2
        self.bus = ZenohBus(
            self.cfg.zenoh,
            self.cfg.vehicle.id,
            clock=self.clock.monotonic,
            unix_clock=self.clock.wall,
            allow_non_loopback=self.cfg.zenoh.allow_non_loopback,
        )
        self.bus.start()
        link = self._start_link()
        self.worker = self.worker_factory(
            self.setup.terrain, self.setup.route, warmup=self._warmup()
        )
        director = self.setup.director(self.controller_factory(self.setup))
        flavour = self.cfg.mavlink.autopilot
        geo = self.setup.geo
        check = None if geo is None else PositionCheck(geo, self.setup.home_world_m)
        loop = ControlLoop(
            director,
            link,
            self.clock,
            self.t_origin_s,
            self.setup.home_world_m,
            flavour,
            check,
            wake_supervisor=self.bus.wake,
        )
        self.loop = loop
        self._commander = Commander(link, flavour, loop.commands)
        loop.start()
        self._notifier.notify("READY=1")
        self._say("link and sessions up")
        self._airborne_rule(loop)
        goal = self.cfg.mission.goal
        if goal is not None:
            self._submit(Fly(goal, STARTUP_MISSION_ID, command_id=STARTUP_COMMAND_ID))
        stop_sent_at: float | None = None
        last_state = last_plan = last_status = last_ping = -math.inf
        while self._exit is None:
            now = self.clock.monotonic()
            if self._stop_requested.is_set() and stop_sent_at is None:
                stop_sent_at = now
                self._notifier.notify("STOPPING=1")
                self._submit(Stop())
            if stop_sent_at is not None and now - stop_sent_at > STOP_WAIT_S:
                self._say("stop: the control loop did not hand over in time")
                return EXIT_OK
            self._drain(loop)
            self._drain_threats()
            self._drain_traffic()
            self._drain_commands(now)
            self._poll_worker()
            if now - last_status >= STATUS_PERIOD_S:
                last_status = now
                self._refresh_snapshot()
                self.bus.set_status_snapshot(self._snapshot)
            if now - last_state >= STATE_PERIOD_S:
                last_state = now
                self._publish_state()
            if now - last_plan >= PLAN_PERIOD_S and self.plans:
                last_plan = now
                self.bus.publish_plan(self.plans[-1])
            ping = self._notifier.watchdog_interval_s
            if ping is not None and now - last_ping >= 0.5 * ping and self._loop_healthy(now):
                last_ping = now
                self._notifier.notify("WATCHDOG=1")
            if self._exit is not None:
                break
            wait = (
                SUPERVISOR_FAST_S
                if self._plan_outstanding or self._commands
                else (SUPERVISOR_TICK_S)
            )
            self.bus.wait_for_input(wait)
        return self._exit

    def _loop_healthy(self, now: float) -> bool:
        """The loop thread runs and ticked within ``LOOP_HEALTHY_S`` (a stuck step stops the
        systemd watchdog's pings, so that systemd restarts the service)."""
        loop = self.loop
        return loop is not None and loop.alive and now - loop.last_tick_s <= LOOP_HEALTHY_S

    def _airborne_rule(self, loop: ControlLoop) -> None:
        """A vehicle armed and in the air at start-up is never taken off or flown to the start:
        take it over where it is (``take_over_airborne``) or exit 3 leaving its mode alone."""
        deadline = self.clock.monotonic() + STARTUP_STATE_WAIT_S
        while self.last is None or self.last.status.position_m is None:
            if self.clock.monotonic() > deadline:
                return  # no telemetry yet: the director refuses a mission until it comes
            self._drain(loop)
            self.clock.sleep(0.02)
        if not self.last.status.airborne:
            return
        if not self.cfg.mavlink.take_over_airborne:
            raise MissionEndedError(
                "the vehicle is armed and in the air; [mavlink] take_over_airborne is false: "
                "its autopilot keeps it (mode left as it is)"
            )
        self._event_dict("taking_over_airborne")
        # with a configured goal the take-over and its flight are one mission (one log)
        self._submit(
            TakeOver(STARTUP_MISSION_ID if self.cfg.mission.goal is not None else "takeover")
        )

    # -- operator commands ----------------------------------------------------------------------
    def _new_mission_id(self) -> str:
        self._missions_made += 1
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(self.clock.wall()))
        return f"m{self._missions_made}-{stamp}"

    def _drain_commands(self, now: float) -> None:
        """Operator commands from the bus to the director; each answered within a second."""
        assert self.bus is not None
        for request in self.bus.drain_commands():
            parsed = parse_command(request.body)
            if isinstance(parsed, Rejection):
                self._refuse(request, f"{parsed.reason}: {parsed.detail}")
                continue
            command = self._director_command(parsed, request)
            if command is None:
                continue
            self._commands[command.command_id] = (request, request.received_s + COMMAND_REPLY_S)
            self._submit(command)
        for command_id, (request, deadline) in list(self._commands.items()):
            if now > deadline:
                self._refuse(request, "no answer within 1 s")
                del self._commands[command_id]

    def _refuse(self, request: CommandRequest, reason: str) -> None:
        """Answer a command refused before the director saw it (counted as an event)."""
        request.answer(_refusal(reason))
        self._event_dict("command_refused", reason=reason)

    def _director_command(
        self, parsed: FlyCommand | SimpleCommand, request: CommandRequest
    ) -> Fly | Hold | Resume | Land | Return | None:
        """The director's command for a valid operator command (None when refused here)."""
        command_id = self._next_command_id
        self._next_command_id += 1
        if isinstance(parsed, FlyCommand):
            goal = parsed.goal
            if isinstance(goal, list):
                goal_xy = (float(goal[0]), float(goal[1]))
            elif self.setup.geo is None:
                self._refuse(request, "goal given as lat/lon, but the world is not georeferenced")
                return None
            else:
                x, y = self.setup.geo.to_world(goal.lat, goal.lon)
                goal_xy = (float(x), float(y))
            mission_id = parsed.mission_id or self._new_mission_id()
            return Fly(goal_xy, mission_id, parsed.speed_m_s, parsed.alpha, command_id)
        kinds: dict[str, type[Hold | Resume | Land | Return]] = {
            "hold": Hold,
            "resume": Resume,
            "land": Land,
            "return": Return,
        }
        return kinds[parsed.command](command_id)

    # -- what the loop said ---------------------------------------------------------------------
    def _drain(self, loop: ControlLoop) -> None:
        while True:
            try:
                item = loop.outbox.get_nowait()
            except queue.Empty:
                return
            self._handle(item)

    def _handle(self, item: Outgoing) -> None:
        result = item.result
        self.last = result
        if result.record is not None:
            recorder = self._recorders.get(result.record.mission_id)
            if recorder is not None:
                was_healthy = recorder.healthy
                recorder.record(log_row(result.record, item.step_us, item.unix_time))
                if was_healthy and not recorder.healthy:
                    self._event_dict("log_failed", error=recorder.error)
        for e in result.events:
            self._event(e)
        for plan in result.plans:
            self._plan(plan)
        if result.trajectory is not None and self.bus is not None:
            self._publish_trajectory(result.trajectory)
        for reply in result.replies:
            self._reply(reply)
        for request in result.plan_requests:
            self._plan_outstanding = True
            if self.worker is not None and not self._restarting.is_set():
                try:
                    self.worker.submit(request)
                except WorkerDiedError as err:
                    self._planner_died(str(err))
        if self._commander is not None:
            for vehicle_request in result.vehicle_requests:
                self._commander.requests.put(vehicle_request)
        if result.restart_planner:
            self._restart_worker()
        phase = result.status.log_phase or result.status.state
        if phase != self._log_phase:
            self._log_phase = phase
            self._say(f"phase: {phase}")
        if result.finished:
            self._exit = EXIT_OK

    def _reply(self, reply: CommandReply) -> None:
        self._replies[reply.command_id] = reply
        if not reply.accepted:
            self._event_dict("command_refused", command_id=reply.command_id, reason=reply.reason)
        pending = self._commands.pop(reply.command_id, None)
        if pending is not None:
            pending[0].answer(
                {"accepted": reply.accepted, "mission_id": reply.mission_id, "reason": reply.reason}
            )
        if reply.command_id == STARTUP_COMMAND_ID and not reply.accepted:
            print(
                f"mission-service: the configured mission is refused: {reply.reason}",
                file=sys.stderr,
            )
            self._exit = EXIT_INPUT

    def _event(self, e: DirectorEvent) -> None:
        doc = e.as_dict()
        self._record_event(doc)
        kind = e.kind
        mission_id = e.get("mission_id")
        if kind == "mission_accepted" and mission_id is not None:
            self._open_recorder(mission_id)
        elif kind == "replanned" and e.get("threat_id") is not None:
            replan = ReplanRecord(e.get("threat_id"), e.get("latency_ms"), e.get("reason"))
            recorder = self._recorders.get(mission_id)
            if recorder is not None:
                recorder.add_replan(replan)
        elif kind in ("mission_completed", "mission_ended"):
            if mission_id is not None:
                self._close_recorder(mission_id)
            if kind == "mission_ended":
                self._say(f"mission ended: {e.get('reason')}")
            if not self.stay:
                if kind == "mission_ended":
                    print(f"mission-service: {e.get('reason')}", file=sys.stderr)
                self._exit = EXIT_OK if kind == "mission_completed" else EXIT_MISSION_ENDED

    def _statustext(self, doc: dict[str, Any]) -> None:
        """The operator's view in QGroundControl: STATUSTEXT from 1/191 for the events that
        matter (mission start and end, replans, refusals, failsafes)."""
        severity = STATUSTEXT_SEVERITY.get(doc["type"])
        link = self.link
        if severity is None or link is None:
            return
        detail = doc.get("reason") or doc.get("mission_id") or doc.get("threat_id") or ""
        try:
            link.statustext(severity, f"MS {doc['type']} {detail}".strip())
        except OSError:  # a lost datagram, as UDP allows
            log.debug("statustext not sent", exc_info=True)

    def _event_dict(self, kind: str, **fields: Any) -> None:
        self._record_event({"t": round(self.now(), 3), "type": kind, **fields})

    def _record_event(self, doc: dict[str, Any]) -> None:
        self._statustext(doc)
        self.events.append(doc)
        log.info("event %s", doc)
        if self.progress is not None:
            rest = {k: v for k, v in doc.items() if k not in ("t", "type")}
            self.progress(f"event: {doc['type']} {rest if rest else ''}".rstrip())
        if self.bus is not None:
            self.bus.publish_event(doc)

    def _plan(self, plan: PlanAdopted) -> None:
        doc = {
            "version": plan.version,
            "reason": plan.reason,
            "threat_id": plan.threat_id,
            "mission_id": plan.mission_id,
            "waypoints": plan.waypoints_m.tolist(),
            "duration_s": plan.duration_s,
            "t": round(plan.t_s, 3),
            "plan_ms": plan.plan_ms,
            "build_ms": plan.build_ms,
            "cpu_ms": plan.cpu_ms,
        }
        if self.setup.geo is not None:
            doc["waypoints_wgs84"] = self.setup.geo.waypoints_wgs84(plan.waypoints_m)
        self._plan_outstanding = False
        self.plans.append(doc)
        recorder = self._recorders.get(plan.mission_id)
        if recorder is not None:
            recorder.summary.set_goal(plan.goal_m)
        if self.bus is not None:
            self.bus.publish_plan(doc)

    # -- recorders ------------------------------------------------------------------------------
    def _mission_dir(self, mission_id: str) -> Path:
        if self._mission_dir_of is not None:
            return self._mission_dir_of(mission_id)
        return self.out_dir / mission_id if self.stay else self.out_dir

    def _open_recorder(self, mission_id: str) -> None:
        folder = self._mission_dir(mission_id)
        self._recorders[mission_id] = FlightRecorder(
            folder / "flight.csv", folder / "summary.json", self.setup.log_limits
        )

    def _close_recorder(self, mission_id: str) -> None:
        recorder = self._recorders.pop(mission_id, None)
        if recorder is None:
            return
        loop = self.loop
        mine = [e for e in self.events if e.get("mission_id") in (mission_id, None)]
        recorder.close(
            {
                "mission_id": mission_id,
                "limits": asdict(self.setup.log_limits),
                "loop": loop.stats.summary() if loop else {},
                "events": mine,
                "plans": [p for p in self.plans if p.get("mission_id") == mission_id],
                "status": self._snapshot,
                **self.setup.world_files(),
            }
        )

    # -- threats --------------------------------------------------------------------------------
    def _drain_threats(self) -> None:
        """Every queued report into the desk; each change to the director."""
        bus = self.bus
        assert bus is not None
        extent = self.setup.terrain.extent_m
        changes: list[ZoneChange | None] = []
        for ev in bus.drain_threat_events():
            received = ev.received_s - self.t_origin_s
            if ev.kind == "delete":
                refused = check_removal(
                    ev.threat_id, ev.attachment, received_unix_s=ev.received_unix_s
                )
                if refused is not None:
                    self.desk.book.reject(refused)
                    self._rejections.note(refused, ev.key)
                    continue
                change = self.desk.remove(ev.threat_id, received)
                self._held_reports.pop(ev.key, None)
                if change is not None:
                    self._event_dict("threat_removed", id=ev.threat_id)
                changes.append(change)
                continue
            parsed = parse_threat(
                ev.threat_id,
                ev.payload,
                received_s=received,
                received_unix_s=ev.received_unix_s,
                extent=extent,
                max_radius_m=self.cfg.zenoh.max_radius_m,
                geo=self.setup.geo,
            )
            if isinstance(parsed, Rejection):
                self.desk.book.reject(parsed)
                self._rejections.note(parsed, ev.key)
                continue
            change = self.desk.report(parsed)
            if any(t.id == parsed.id for t in self.desk.book.active()):
                self._held_reports[ev.key] = ev.payload
            if change is not None:
                record = ThreatRecord(parsed.id, parsed.x_m, parsed.y_m, parsed.radius_m, received)
                for recorder in self._recorders.values():
                    recorder.add_threat(record)
                self._event_dict(
                    "threat", id=parsed.id, x=parsed.x_m, y=parsed.y_m, r=parsed.radius_m
                )
            changes.append(change)
        for change in self.desk.expire(self.now()):
            self._event_dict("threat_expired", id=change.threat_id)
            self._held_reports.pop(f"{self.cfg.zenoh.prefix}/threats/{change.threat_id}", None)
            changes.append(change)
        if changes:
            bus.set_threat_book(self._held_reports)
        for c in changes:
            if c is not None and self.loop is not None:
                self._submit(ZonesChanged(c))

    # -- the other vehicles ---------------------------------------------------------------------
    def _drain_traffic(self) -> None:
        """Peer trajectories into the fleet desk; the tracks to give way to into the director
        when they changed, and every second while there are peers (a stale one grows)."""
        bus = self.bus
        assert bus is not None
        changed = False
        for ev in bus.drain_trajectory_events():
            if ev.kind == "delete":
                changed = self.fleet.remove(ev.threat_id) or changed
                continue
            peer = parse_trajectory(
                ev.threat_id,
                ev.payload,
                received_s=ev.received_s - self.t_origin_s,
                received_unix_s=ev.received_unix_s,
                default_speed_max_m_s=self.setup.speed_max_m_s,
            )
            if isinstance(peer, Rejection):
                self.fleet.reject(peer)
                self._rejections.note(peer, ev.key)
                continue
            changed = self.fleet.update(peer) or changed
        now = self.now()
        periodic = bool(self.fleet.peers()) and now - self._traffic_sent_s >= TRAFFIC_PERIOD_S
        if (changed or periodic) and self.loop is not None:
            self._traffic_sent_s = now
            self._submit(TrafficChanged(self.fleet.tracks(now)))

    def _publish_trajectory(self, trajectory: PublishedTrajectory) -> None:
        assert self.bus is not None
        geo = self.setup.geo
        t0_unix = self.clock.wall() - (self.now() - trajectory.t0_s)
        self.bus.publish_trajectory(
            trajectory_message(
                t0_unix,
                trajectory.points_m,
                priority=self.cfg.fleet.priority,
                speed_max_m_s=self.setup.speed_max_m_s,
                to_wgs84=None if geo is None else geo.waypoints_wgs84,
            )
        )

    # -- the planner ----------------------------------------------------------------------------
    def _poll_worker(self) -> None:
        worker = self.worker
        if worker is None or self._restarting.is_set():
            return
        try:
            results = worker.poll()
        except WorkerDiedError as err:
            self._planner_died(str(err))
            return
        for res in results:
            self._submit(PlanAnswer(res))

    def _planner_died(self, reason: str) -> None:
        self._event_dict("planner_died", reason=reason)
        self._submit(PlannerFailed(reason))
        self._restart_worker()

    def _restart_worker(self) -> None:
        """Replace the worker on a thread of its own (it takes a graph build); the director
        holds meanwhile and asks again on :class:`PlannerReady`."""
        if self._restarting.is_set() or self.worker is None:
            return
        self._restarting.set()
        worker = self.worker

        def restart() -> None:
            try:
                worker.restart()
                self._submit(PlannerReady())
            except Exception as err:  # could not start again: the vehicle stays held
                log.exception("planner restart failed")
                self._event_dict("planner_restart_failed", reason=str(err))
            finally:
                self._restarting.clear()

        threading.Thread(target=restart, name="planner-restart", daemon=True).start()

    # -- publication ----------------------------------------------------------------------------
    def _refresh_snapshot(self) -> None:
        r = self.last
        s = r.status if r is not None else None
        counters = self.desk.book.counters()
        doc: dict[str, Any] = {
            "vehicle": self.cfg.vehicle.id,
            "t": round(self.now(), 3),
            "phase": (s.log_phase or "idle") if s else "starting",
            "stage": s.stage if s else "starting",
            "plan_version": s.plan_version if s else 0,
            "blocked": bool(s and s.blocked),
            "mission": {
                "id": s.mission_id if s else None,
                "state": s.state if s else "idle",
                "goal": list(s.goal_xy) if s and s.goal_xy else None,
                "remaining_m": s.remaining_m if s else 0.0,
                "eta_s": s.eta_s if s else 0.0,
            },
            "active_threats": [t.id for t in self.desk.book.active()],
            "threats": {
                "received": counters.received,
                "accepted": counters.accepted,
                "rejected": dict(counters.rejected),
                "removed": counters.removed,
                "expired": counters.expired,
            },
            "fleet": {
                "peers": [p.vehicle_id for p in self.fleet.peers()],
                "stale": list(self.fleet.stale(self.now())),
                **asdict(self.fleet.counters()),
            },
            "inbox": asdict(self.bus.inbox_stats()) if self.bus else {},
            "status_queries": asdict(self.bus.status_stats()) if self.bus else {},
            "rejections": self._rejections.counts(),
            "mavlink": self.link.counters.__dict__ if self.link else {},
            "loop": self._loop_stats(),
            "director": asdict(r.counters) if r is not None else {},
            "planner": {"restarts": self.worker.restarts if self.worker else 0},
            "replans": sum(1 for e in self.events if e["type"] == "replanned"),
        }
        self._snapshot = doc

    def _loop_stats(self) -> dict[str, Any]:
        """The loop's timing summary, recomputed at most every ``LOOP_STATS_PERIOD_S``."""
        if self.loop is None:
            return {}
        now = self.clock.monotonic()
        if now - self._loop_summary[0] >= LOOP_STATS_PERIOD_S:
            self._loop_summary = (now, self.loop.stats.summary())
        return self._loop_summary[1]

    def _publish_state(self) -> None:
        bus, r = self.bus, self.last
        if bus is None or r is None:
            return
        s = r.status
        tel = self.link.snapshot() if self.link else None
        geo: dict[str, Any] = {}
        if self.setup.geo is not None and s.position_m is not None:
            lat, lon = self.setup.geo.to_wgs84(s.position_m[0], s.position_m[1])
            geo = {"lat": float(lat), "lon": float(lon), "alt_amsl_m": s.position_m[2]}
        bus.publish_state(
            geo
            | {
                "t": round(self.now(), 3),
                "vehicle": self.cfg.vehicle.id,
                "phase": s.log_phase or "idle",
                "state": s.state,
                "mission_id": s.mission_id,
                "position_m": None if s.position_m is None else list(s.position_m),
                "velocity_m_s": list(s.velocity_m_s),
                "plan_version": s.plan_version,
                "armed": bool(tel and tel.armed),
                "custom_mode": tel.custom_mode if tel else 0,
                "blocked": s.blocked,
                "link_ok": s.link_ok,
            }
        )

    # -- shutdown -------------------------------------------------------------------------------
    def _shutdown(self) -> None:
        loop = self.loop
        if loop is not None:
            loop.stop()
            self._drain(loop)
        for request, _ in self._commands.values():
            request.answer(_refusal("the service is stopping"))
        self._commands.clear()
        self._notifier.close()
        self._refresh_snapshot()
        for mission_id in list(self._recorders):
            self._close_recorder(mission_id)
        if self._commander is not None:
            self._commander.close()
        try:
            self._restore()
        except Exception:  # a dead link cannot be restored: say so, close the rest
            log.exception("restoring the autopilot's settings failed")
        if self.link is None and self._endpoint is not None:
            self._endpoint.close()
        if self.bus is not None and self.bus.started:
            self.bus.withdraw_trajectory()
        for closer in (self.worker, self.link, self.bus):
            if closer is not None:
                try:
                    closer.close()
                except Exception:  # shutting down: one failure must not keep the others open
                    log.exception("closing %s failed", type(closer).__name__)


def flavour_of(configured: str, heartbeat_autopilot: int) -> str:
    """The autopilot's flavour: the HEARTBEAT's ``autopilot`` field, checked against the one
    configured (InputError, exit 2, when they disagree or ``auto`` meets an unknown autopilot)."""
    seen = {
        mavlink2.MAV_AUTOPILOT_PX4: "px4",
        mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot",
    }.get(heartbeat_autopilot)
    if configured == "auto":
        if seen is None:
            raise InputError(
                f"mavlink.autopilot: auto, but the heartbeat says autopilot {heartbeat_autopilot} "
                "(neither PX4 nor ArduPilot): set px4 or ardupilot"
            )
        return seen
    if seen is not None and seen != configured:
        raise InputError(
            f"mavlink.autopilot: configured {configured}, but the heartbeat says {seen}"
        )
    return configured


def _refusal(reason: str) -> dict[str, Any]:
    return {"accepted": False, "mission_id": None, "reason": reason}


def install_signal_handlers(service: MissionService) -> None:
    """SIGINT, SIGTERM and SIGHUP stop the mission cleanly (main thread only)."""

    def handler(signum: int, frame: FrameType | None) -> None:
        service.request_stop()

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, handler)
