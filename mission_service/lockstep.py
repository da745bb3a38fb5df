"""The flight director flown in lock-step: one process, a fake clock, no sockets, no threads.

``simulate`` and the mission-logic tests drive the very :class:`FlightDirector` that ``run``
drives in real time. Here a :class:`Plant` stands for the vehicle and its autopilot (the MPC's
own model, the SITL stub's rigid body, or in the tests the stub's pure autopilot and physics
joined to the service's MAVLink codec), a :class:`LockstepPlanner` answers plan requests
in-process after a chosen latency of sim time, and a :class:`ThreatDesk` turns threat reports
into zone changes. Each :meth:`Lockstep.step` is one control period:

    tick = (t, plant.observe(t)) -> director.step(tick, commands) -> plant.actuate(result)
    -> vehicle requests answered by the plant, plan requests queued -> plant.advance(period)

Everything the director said (rows, events, replies, plans) is kept for the caller.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Protocol

from mission_service.adapters.flight_log import FlightRecorder, log_row
from mission_service.core.airspace import ThreatDesk, ZoneChange
from mission_service.core.director_io import (
    Command,
    CommandReply,
    DirectorEvent,
    PlanAdopted,
    PlanAnswer,
    PlannerReady,
    TickResult,
    ZonesChanged,
)
from mission_service.core.flight_director import FlightDirector
from mission_service.core.metrics import LogRow, ReplanRecord, ThreatRecord
from mission_service.core.planning import PlanRequest, PlanResult, RouteCache, solve_request
from mission_service.core.threats import Threat
from mission_service.core.vehicle import (
    AutopilotStatus,
    Tick,
    VehicleRequest,
    VehicleRequestDone,
    VehicleSample,
)


class Plant(Protocol):
    """A vehicle and its autopilot, advanced by the caller's clock."""

    def observe(self, t_s: float) -> tuple[VehicleSample | None, AutopilotStatus | None]:
        """What the director would receive at ``t_s``."""
        ...

    def actuate(self, t_s: float, result: TickResult) -> None:
        """Take the tick's setpoint (None: nothing sent)."""
        ...

    def request(self, t_s: float, request: VehicleRequest) -> VehicleRequestDone:
        """Answer a request to the autopilot."""
        ...

    def advance(self, t_s: float, dt_s: float) -> None:
        """Fly ``dt_s`` of sim time from ``t_s``."""
        ...


@dataclass
class LockstepPlanner:
    """Plans in-process; an answer is delivered ``latency_s`` of sim time after its request.

    ``hang`` withholds every answer (a hung worker); :meth:`restart` brings it back after
    ``restart_s``. The reported ``plan_ms`` is the latency (so the director's lead is
    deterministic), the measured search time is in ``measured_ms``.
    """

    routes: RouteCache
    latency_s: float = 0.0
    hang: bool = False
    restart_s: float = 0.5
    measured_ms: list[float] = field(default_factory=list)
    requests: list[PlanRequest] = field(default_factory=list)
    _queue: list[tuple[float, PlanResult]] = field(default_factory=list)
    _ready_at_s: float | None = None

    def submit(self, t_s: float, request: PlanRequest) -> None:
        """Plan now; hold the answer until ``t_s + latency_s``."""
        self.requests.append(request)
        if self.hang:
            return
        res = solve_request(self.routes, request, time.perf_counter)
        self.measured_ms.append(res.plan_ms + res.build_ms)
        ms = self.latency_s * 1e3
        self._queue.append((t_s + self.latency_s, replace(res, plan_ms=ms, build_ms=0.0)))

    def restart(self, t_s: float) -> None:
        """Drop what was queued; ready again ``restart_s`` later."""
        self.hang = False
        self._queue.clear()
        self._ready_at_s = t_s + self.restart_s

    def due(self, t_s: float) -> list[Command]:
        """The answers (and the ready notice after a restart) due by ``t_s``."""
        out: list[Command] = []
        if self._ready_at_s is not None and t_s >= self._ready_at_s:
            self._ready_at_s = None
            out.append(PlannerReady())
        ready = [r for due, r in self._queue if due <= t_s + 1e-9]
        self._queue = [(due, r) for due, r in self._queue if due > t_s + 1e-9]
        out.extend(PlanAnswer(r) for r in ready)
        return out


class Lockstep:
    """Steps a director, a plant and a planner on one clock (module docstring)."""

    def __init__(
        self,
        director: FlightDirector,
        plant: Plant,
        planner: LockstepPlanner,
        *,
        desk: ThreatDesk | None = None,
        recorder: FlightRecorder | None = None,
        t0_s: float = 0.0,
    ) -> None:
        self.director = director
        self.plant = plant
        self.planner = planner
        self.desk = desk if desk is not None else ThreatDesk(margin_m=0.0)
        self.recorder = recorder
        self.t_s = t0_s
        self.period_s = director.params.period_s
        self.rows: list[LogRow] = []
        self.events: list[DirectorEvent] = []
        self.replies: list[CommandReply] = []
        self.plans: list[PlanAdopted] = []
        self.threats: list[ThreatRecord] = []
        self.replans: list[ReplanRecord] = []
        self.last: TickResult | None = None
        self._queue: list[Command] = []
        self._scheduled: list[tuple[float, Callable[[], None]]] = []

    # -- inputs ---------------------------------------------------------------------------------
    def submit(self, *commands: Command) -> None:
        """Hand commands to the director at the next tick."""
        self._queue.extend(commands)

    def at(self, t_s: float, action: Callable[[], None]) -> None:
        """Run ``action`` at the first tick at or after ``t_s``."""
        self._scheduled.append((t_s, action))

    def _zones(self, change: ZoneChange | None) -> None:
        if change is not None:
            self._queue.append(ZonesChanged(change))

    def report(self, threat: Threat) -> None:
        """An accepted threat report, received now."""
        threat = replace(threat, received_s=self.t_s)
        record = ThreatRecord(threat.id, threat.x_m, threat.y_m, threat.radius_m, self.t_s)
        change = self.desk.report(threat)
        if change is not None:
            self.threats.append(record)
            if self.recorder is not None:
                self.recorder.add_threat(record)
        self._zones(change)

    def remove(self, threat_id: str) -> None:
        """A DELETE of a threat, received now."""
        self._zones(self.desk.remove(threat_id, self.t_s))

    # -- the loop -------------------------------------------------------------------------------
    def step(self) -> TickResult:
        """One control period (module docstring)."""
        t = self.t_s
        for due, action in [s for s in self._scheduled if s[0] <= t + 1e-9]:
            self._scheduled.remove((due, action))
            action()
        for change in self.desk.expire(t):
            self._zones(change)
        commands = [*self._queue, *self.planner.due(t)]
        self._queue = []
        sample, status = self.plant.observe(t)
        tic = time.perf_counter()
        result = self.director.step(Tick(t, sample, status), commands)
        solve_us = (time.perf_counter() - tic) * 1e6
        self.plant.actuate(t, result)
        for request in result.vehicle_requests:
            self._queue.append(self.plant.request(t, request))
        for plan_request in result.plan_requests:
            self.planner.submit(t, plan_request)
        if result.restart_planner:
            self.planner.restart(t)
        self._collect(result, solve_us)
        self.plant.advance(t, self.period_s)
        self.t_s = t + self.period_s
        self.last = result
        return result

    def _collect(self, result: TickResult, solve_us: float) -> None:
        if result.record is not None:
            row = log_row(result.record, solve_us)
            self.rows.append(row)
            if self.recorder is not None:
                self.recorder.record(row)
        self.events.extend(result.events)
        self.replies.extend(result.replies)
        self.plans.extend(result.plans)
        if self.recorder is not None:
            for plan in result.plans:
                self.recorder.summary.set_goal(plan.goal_m)
        for e in result.events:
            if e.kind == "replanned" and e.get("threat_id") is not None:
                replan = ReplanRecord(e.get("threat_id"), e.get("latency_ms"), e.get("reason"))
                self.replans.append(replan)
                if self.recorder is not None:
                    self.recorder.add_replan(replan)

    def run_until(
        self, done: Callable[[TickResult], bool], timeout_s: float, what: str = "the condition"
    ) -> TickResult:
        """Step until ``done(result)``; raises TimeoutError after ``timeout_s`` of sim time."""
        end = self.t_s + timeout_s
        while self.t_s <= end:
            result = self.step()
            if done(result):
                return result
        raise TimeoutError(f"{what} not reached within {timeout_s:g} s of sim time")

    def run_for(self, duration_s: float) -> None:
        """Step for ``duration_s`` of sim time."""
        n = max(0, math.ceil(duration_s / self.period_s - 1e-9))
        for _ in range(n):
            self.step()

    def kinds(self) -> list[str]:
        """The event kinds so far, in order."""
        return [e.kind for e in self.events]

    def events_of(self, kind: str) -> list[DirectorEvent]:
        """The events of one kind."""
        return [e for e in self.events if e.kind == kind]
