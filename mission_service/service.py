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
import queue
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

from mission_service.adapters.autopilot_dialect import (
    autopilot_status,
    outcome,
    request_command,
    vehicle_sample,
)
from mission_service.adapters.autopilot_link import AutopilotLink
from mission_service.adapters.flight_log import FlightRecorder, check_writable, log_row
from mission_service.adapters.mavlink_codec import set_attitude_target_rates
from mission_service.adapters.mavlink_udp import UdpMavlink
from mission_service.adapters.message_auth import RejectionLog
from mission_service.adapters.zenoh_bus import ZenohBus
from mission_service.clock import Clock, SystemClock
from mission_service.core.airspace import ThreatDesk, ZoneChange
from mission_service.core.controller import FlightController
from mission_service.core.director_io import (
    Command,
    CommandReply,
    DirectorEvent,
    Fly,
    PlanAdopted,
    PlanAnswer,
    PlannerFailed,
    PlannerReady,
    Stop,
    TickResult,
    ZonesChanged,
)
from mission_service.core.flight_director import FlightDirector
from mission_service.core.metrics import ReplanRecord, ThreatRecord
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
TELEMETRY_RATE_HZ = 50.0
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
STOP_WAIT_S = 10.0
"""How long a stop waits for the director to hand the vehicle over before closing anyway."""
GIL_SWITCH_INTERVAL_S = 0.0005
"""Python's default 5 ms hand-over would add up to 5 ms of jitter to the control thread."""


@dataclass
class LoopStats:
    """Loop timing: periods, lateness past the deadline, step times (microseconds), and counts.

    ``overruns``: ticks that started more than one period after their deadline (the step before
    overran, or the thread was not scheduled; the schedule re-bases instead of bursting).
    ``errors``: ticks whose step raised (nothing was sent then).
    """

    periods_us: deque[float] = field(default_factory=lambda: deque(maxlen=20000))
    late_us: deque[float] = field(default_factory=lambda: deque(maxlen=20000))
    step_us: deque[float] = field(default_factory=lambda: deque(maxlen=20000))
    overruns: int = 0
    errors: int = 0
    ticks: int = 0

    def summary(self) -> dict[str, Any]:
        """Medians, p99s and counts (JSON)."""

        def pct(values: deque[float], q: float) -> float:
            return float(np.percentile(list(values), q)) if values else math.nan

        return {
            "ticks": self.ticks,
            "period_us": {"median": pct(self.periods_us, 50), "p99": pct(self.periods_us, 99)},
            "jitter_us": {"p99": pct(self.late_us, 99), "max": max(self.late_us, default=0.0)},
            "step_us": {"median": pct(self.step_us, 50), "p99": pct(self.step_us, 99)},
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
    ) -> None:
        self.director = director
        self.link = link
        self.clock = clock
        self.t_origin_s = t_origin_s
        self.home_world_m = home_world_m
        self.flavour = flavour
        self.period_s = director.params.period_s
        self.commands: queue.SimpleQueue[Command] = queue.SimpleQueue()
        self.outbox: queue.SimpleQueue[Outgoing] = queue.SimpleQueue()
        self.stats = LoopStats()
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

    def _tick(self, now: float) -> None:
        tel = self.link.snapshot()
        tick = Tick(
            now - self.t_origin_s,
            vehicle_sample(tel, now, self.home_world_m),
            autopilot_status(tel, now, self.flavour),
        )
        commands: list[Command] = []
        while True:
            try:
                commands.append(self.commands.get_nowait())
            except queue.Empty:
                break
        tic = time.perf_counter()
        result = self.director.step(tick, commands)
        step_us = (time.perf_counter() - tic) * 1e6
        self.stats.step_us.append(step_us)
        sp = result.setpoint
        if sp is not None:
            link = self.link
            link.send(
                set_attitude_target_rates(link.mav, link.time_boot_ms(), link.target_system, 1, sp)
            )
        self.outbox.put(Outgoing(result, step_us, self.clock.wall()))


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
        self._restarting = threading.Event()
        self._rejections = RejectionLog(log, "threat report")
        self._plan_outstanding = False
        self._log_phase = ""
        self._exit: int | None = None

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
        m = self.cfg.mavlink
        link = AutopilotLink(UdpMavlink.from_config(m), m.system_id, self.clock.monotonic)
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
                self._event_dict("interval_refused", message_id=msg_id, result=result)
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
            self._event_dict("guid_options_unconfirmed", answer=answer)
            self._say("warning: GUID_OPTIONS bit 3 not confirmed; thrust may be read as climb rate")
        else:
            self._event_dict("guid_options_set", value=int(answer))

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
        self.bus = ZenohBus(
            self.cfg.zenoh,
            self.cfg.vehicle.id,
            clock=self.clock.monotonic,
            unix_clock=self.clock.wall,
            allow_non_loopback=self.cfg.zenoh.allow_non_loopback,
        )
        self.bus.start()
        self.worker = self.worker_factory(
            self.setup.terrain, self.setup.route, warmup=self._warmup()
        )
        link = self._start_link()
        director = self.setup.director(self.controller_factory(self.setup))
        flavour = self.cfg.mavlink.autopilot
        loop = ControlLoop(
            director, link, self.clock, self.t_origin_s, self.setup.home_world_m, flavour
        )
        self.loop = loop
        self._commander = Commander(link, flavour, loop.commands)
        loop.start()
        goal = self.cfg.mission.goal
        if goal is not None:
            self._submit(Fly(goal, STARTUP_MISSION_ID, command_id=1))
        stop_sent_at: float | None = None
        last_state = last_plan = last_status = -math.inf
        while self._exit is None:
            now = self.clock.monotonic()
            if self._stop_requested.is_set() and stop_sent_at is None:
                stop_sent_at = now
                self._submit(Stop())
            if stop_sent_at is not None and now - stop_sent_at > STOP_WAIT_S:
                self._say("stop: the control loop did not hand over in time")
                return EXIT_OK
            self._drain(loop)
            self._drain_threats()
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
            if self._exit is not None:
                break
            wait = SUPERVISOR_FAST_S if self._plan_outstanding else SUPERVISOR_TICK_S
            self.bus.wait_for_threats(wait)
        return self._exit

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
        if reply.command_id == 1 and not reply.accepted:  # the configured mission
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

    def _event_dict(self, kind: str, **fields: Any) -> None:
        self._record_event({"t": round(self.now(), 3), "type": kind, **fields})

    def _record_event(self, doc: dict[str, Any]) -> None:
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
        }
        self._plan_outstanding = False
        self.plans.append(doc)
        recorder = self._recorders.get(plan.mission_id)
        if recorder is not None:
            recorder.summary.set_goal(plan.goal_m)
        if self.bus is not None:
            self.bus.publish_plan(doc)

    # -- recorders ------------------------------------------------------------------------------
    def _mission_dir(self, mission_id: str) -> Path:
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
                "terrain": str(self.cfg.mission.terrain or "bundled"),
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
            )
            if isinstance(parsed, Rejection):
                self.desk.book.reject(parsed)
                self._rejections.note(parsed, ev.key)
                continue
            change = self.desk.report(parsed)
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
            changes.append(change)
        for c in changes:
            if c is not None and self.loop is not None:
                self._submit(ZonesChanged(c))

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
            "inbox": asdict(self.bus.inbox_stats()) if self.bus else {},
            "status_queries": asdict(self.bus.status_stats()) if self.bus else {},
            "rejections": self._rejections.counts(),
            "mavlink": self.link.counters.__dict__ if self.link else {},
            "loop": self.loop.stats.summary() if self.loop else {},
            "director": asdict(r.counters) if r is not None else {},
            "planner": {"restarts": self.worker.restarts if self.worker else 0},
            "replans": sum(1 for e in self.events if e["type"] == "replanned"),
        }
        self._snapshot = doc

    def _publish_state(self) -> None:
        bus, r = self.bus, self.last
        if bus is None or r is None:
            return
        s = r.status
        tel = self.link.snapshot() if self.link else None
        bus.publish_state(
            {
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
        self._refresh_snapshot()
        for mission_id in list(self._recorders):
            self._close_recorder(mission_id)
        if self._commander is not None:
            self._commander.close()
        for closer in (self.worker, self.link, self.bus):
            if closer is not None:
                try:
                    closer.close()
                except Exception:  # shutting down: one failure must not keep the others open
                    log.exception("closing %s failed", type(closer).__name__)


def install_signal_handlers(service: MissionService) -> None:
    """SIGINT, SIGTERM and SIGHUP stop the mission cleanly (main thread only)."""

    def handler(signum: int, frame: FrameType | None) -> None:
        service.request_stop()

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, handler)
