"""``mission-service simulate``: the whole mission offline, no network, on the flight director.

The same :class:`~mission_service.core.flight_director.FlightDirector` as ``run`` flies it in
lock-step (:mod:`mission_service.lockstep`) against one of two plants:

* ``ideal``: the MPC's own triple integrator (eq. 2.8), driven by the commanded jerk and
  integrated exactly over each control period;
* ``rigid``: the SITL stub's quadrotor physics (NED/FRD), driven by the thrust and body-rate
  setpoint through the MAVLink frame conversion, exactly as ``run`` would send it.

By default (INTERFACE.md) the vehicle starts at rest at the path's start, at terrain + clearance
(the director takes it over there, as ``run`` does with an airborne vehicle), tracks the reference,
hovers at the goal for ``hold_s`` and the simulation stops. ``from_ground`` flies the whole
mission instead: from the ground at the start, take-off, track, hold, landing onto the terrain,
disarm. Scripted threats (``threats``: ``(x, y, radius_m, t_after_track_s)``) are reported through
the director's zone changes, the daemon's code path; the plan requests are answered in-process
after ``plan_latency_s`` of sim time, so a run is deterministic.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mission_service.adapters.flight_log import FlightRecorder
from mission_service.adapters.frames import (
    flu_to_frd,
    local_ned_to_world_enu,
    ned_to_enu,
    quat_ned_frd_to_enu_flu,
    world_enu_to_local_ned,
)
from mission_service.config import Config
from mission_service.core.airspace import ThreatDesk
from mission_service.core.director_io import Fly, TakeOver, TickResult
from mission_service.core.flight_director import FlightDirector
from mission_service.core.metrics import LogRow, summarize
from mission_service.core.mission import Phase
from mission_service.core.mpc import model_matrices
from mission_service.core.planning import PlanRequest, RouteCache, solve_request
from mission_service.core.threats import Threat
from mission_service.core.vehicle import (
    AutopilotStatus,
    RequestKind,
    RequestOutcome,
    VehicleRequest,
    VehicleRequestDone,
    VehicleSample,
)
from mission_service.errors import InputError
from mission_service.lockstep import Lockstep, LockstepPlanner
from mission_service.mission_setup import MissionSetup, load_mission
from mission_service.types import FloatArray, PlannedPath

Model = Literal["ideal", "rigid"]
EXTRA_TIME_S = 10.0
"""How long past the reference's end (plus the hold) the simulation waits for arrival."""
STARTUP_MISSION_ID = "startup"
LEVEL_Q = np.array([1.0, 0.0, 0.0, 0.0])


@dataclass(frozen=True)
class ScriptedThreat:
    """A threat of ``radius_m`` at ``(x_m, y_m)`` reported ``after_s`` after the track begins."""

    x_m: float
    y_m: float
    radius_m: float
    after_s: float


@dataclass(frozen=True, eq=False)
class OfflineResult:
    """The flight log rows, the summary and the last path flown."""

    rows: list[LogRow]
    summary: dict[str, Any]
    path: PlannedPath


class _SimAutopilot:
    """An autopilot that does what it is asked at once (simulate has no failsafes)."""

    def __init__(self, armed: bool) -> None:
        self.armed = armed
        self.in_control = armed

    def status(self) -> AutopilotStatus:
        return AutopilotStatus(
            armed=self.armed, in_control_mode=self.in_control, heartbeat_age_s=0.0
        )

    def request(self, request: VehicleRequest) -> VehicleRequestDone:
        if request.kind is RequestKind.CONTROL_MODE:
            self.in_control = True
        elif request.kind is RequestKind.ARM:
            self.armed = True
        elif request.kind is RequestKind.DISARM:
            self.armed = False
        return VehicleRequestDone(request.request_id, request.kind, RequestOutcome.ACCEPTED, 0)


class IdealVehicle:
    """The MPC's own model: per axis (p, v, a) driven by the commanded jerk (eq. 2.8-2.10),
    integrated exactly over each control period."""

    def __init__(self, p0: FloatArray, period_s: float) -> None:
        self.x = np.zeros((3, 3))
        self.x[:, 0] = p0
        self.A, self.B = model_matrices(period_s)

    def state(self) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        """Position, velocity, attitude (None: the model has none)."""
        return self.x[:, 0].copy(), self.x[:, 1].copy(), None

    def apply(self, jerk_m_s3: FloatArray) -> None:
        """One control period under ``jerk_m_s3``."""
        self.x = self.x @ self.A.T + np.outer(jerk_m_s3, self.B)


class _IdealPlant:
    """:class:`IdealVehicle` as a lock-step plant; it rests on the terrain."""

    def __init__(self, setup: MissionSetup, p0: FloatArray, airborne: bool) -> None:
        self.vehicle = IdealVehicle(p0, setup.mpc.period_s)
        self.terrain = setup.terrain
        self.autopilot = _SimAutopilot(airborne)
        self._jerk = np.zeros(3)

    def observe(self, t_s: float) -> tuple[VehicleSample | None, AutopilotStatus | None]:
        p, v, _ = self.vehicle.state()
        return VehicleSample(p, v, 0.0, round(t_s * 1e3), LEVEL_Q, 0.0), self.autopilot.status()

    def actuate(self, t_s: float, result: TickResult) -> None:
        record = result.record
        flying = result.setpoint is not None and self.autopilot.armed
        self._jerk = record.command.jerk_m_s3 if record is not None and flying else np.zeros(3)

    def request(self, t_s: float, request: VehicleRequest) -> VehicleRequestDone:
        return self.autopilot.request(request)

    def advance(self, t_s: float, dt_s: float) -> None:
        if not self.autopilot.armed:
            return
        self.vehicle.apply(self._jerk)
        x = self.vehicle.x
        ground = float(self.terrain.height_at(x[0, 0], x[1, 0]))
        if x[2, 0] < ground:  # contact: it rests on the ground
            x[2] = [ground, 0.0, 0.0]
            x[:2, 1:] = 0.0


class _RigidPlant:
    """The SITL stub's physics, driven through the MAVLink frame conversion."""

    def __init__(self, setup: MissionSetup, p0: FloatArray, airborne: bool) -> None:
        from sitl_stub.dynamics import QuadState, Simulator
        from sitl_stub.params import VehicleParams

        home = setup.home_world_m
        self._home = home
        terrain = setup.terrain

        def ground_down_m(north_m: float, east_m: float) -> float:
            h = float(terrain.height_at(home[0] + east_m, home[1] + north_m))
            return -(h - float(home[2]))

        params = VehicleParams(hover_thrust=setup.cfg.vehicle.hover_thrust)
        start = QuadState(
            position_ned_m=world_enu_to_local_ned(p0, home),
            thrust_norm=params.hover_thrust if airborne else 0.0,
            on_ground=not airborne,
        )
        self.sim = Simulator(params, state=start, ground_down_m=ground_down_m)
        self.autopilot = _SimAutopilot(airborne)
        self._thrust = params.hover_thrust if airborne else 0.0
        self._rates_frd = np.zeros(3)

    def observe(self, t_s: float) -> tuple[VehicleSample | None, AutopilotStatus | None]:
        s = self.sim.measured()
        sample = VehicleSample(
            local_ned_to_world_enu(s.position_ned_m, self._home),
            ned_to_enu(s.velocity_ned_m_s),
            0.0,
            round(t_s * 1e3),
            quat_ned_frd_to_enu_flu(s.attitude_q),
            0.0,
        )
        return sample, self.autopilot.status()

    def actuate(self, t_s: float, result: TickResult) -> None:
        sp = result.setpoint
        if sp is None or not self.autopilot.armed:
            self._thrust, self._rates_frd = 0.0, np.zeros(3)
            return
        self._thrust = sp.thrust_norm
        self._rates_frd = flu_to_frd(sp.body_rates_rad_s)

    def request(self, t_s: float, request: VehicleRequest) -> VehicleRequestDone:
        return self.autopilot.request(request)

    def advance(self, t_s: float, dt_s: float) -> None:
        self.sim.step(self._thrust, self._rates_frd, dt_s)


def _goal_of(cfg: Config) -> tuple[float, float]:
    if cfg.mission.goal is None:
        raise InputError("mission.goal: simulate needs a goal")
    return cfg.mission.goal


def _first_reference_point(
    setup: MissionSetup, routes: RouteCache
) -> tuple[FloatArray, PlannedPath]:
    """Where the default simulation starts: the reference's first point (at rest)."""
    cfg = setup.cfg
    goal = _goal_of(cfg)
    req = PlanRequest(
        version=0,
        reason="start",
        threat_id=None,
        start_xy=cfg.mission.start,
        goal_xy=goal,
        no_fly=(),
        t_switch_s=0.0,
        initial=None,
        received_s=0.0,
        alpha=cfg.mission.alpha,
        speed_m_s=cfg.mission.speed_m_s,
    )
    routes.route(cfg.mission.alpha).plan(cfg.mission.start, goal)  # exact snapping
    res = solve_request(routes, req)
    if res.trajectory is None or res.path is None:
        raise InputError(f"mission: {res.error}")
    return res.trajectory.sample(res.trajectory.t0_s)[0], res.path


def run_offline(
    cfg: Config,
    model: Model = "ideal",
    *,
    from_ground: bool = False,
    threats: tuple[ScriptedThreat, ...] = (),
    plan_latency_s: float = 0.0,
    log_path: Path | None = None,
    summary_path: Path | None = None,
) -> OfflineResult:
    """Fly the configured mission offline (module docstring); with ``log_path`` and
    ``summary_path`` the flight log and the summary are written as ``run`` writes them."""
    setup = load_mission(cfg)
    cfg = setup.cfg  # lat/lon positions resolved to world metres
    routes = RouteCache(setup.terrain, setup.route)
    p0, path = _first_reference_point(setup, routes)
    if from_ground:
        sx, sy = cfg.mission.start
        p0 = np.array([sx, sy, float(setup.terrain.height_at(sx, sy))])
    plant: _IdealPlant | _RigidPlant = (
        _IdealPlant(setup, p0, not from_ground)
        if model == "ideal"
        else _RigidPlant(setup, p0, not from_ground)
    )
    recorder = None
    if log_path is not None and summary_path is not None:
        recorder = FlightRecorder(log_path, summary_path, setup.log_limits)
    params = replace(setup.director_params(), stream_before_mode_s=0.0)
    run = Lockstep(
        FlightDirector(params, setup.terrain, setup.controller()),
        plant,
        LockstepPlanner(routes, latency_s=plan_latency_s),
        desk=ThreatDesk(cfg.mission.threat_margin_m),
        recorder=recorder,
    )
    if not from_ground:
        run.submit(TakeOver(STARTUP_MISSION_ID))
    run.submit(Fly(_goal_of(cfg), STARTUP_MISSION_ID))
    _fly(run, setup, threats, from_ground)
    limits = setup.log_limits
    extra = {
        "limits": asdict(limits),
        "model": model,
        "plan": {"cost": path.cost, "length_m": path.length_m, "nodes": len(path.waypoints_m)},
        "plans": [
            {
                "version": p.version,
                "reason": p.reason,
                "threat_id": p.threat_id,
                "waypoints": p.waypoints_m.tolist(),
            }
            for p in run.plans
        ],
        "events": [e.as_dict() for e in run.events],
        **setup.world_files(),
    }
    if recorder is not None:
        summary = recorder.close(extra)
    else:
        goal = run.plans[-1].goal_m if run.plans else np.full(3, math.nan)
        summary = summarize(
            run.rows, limits, goal_xyz_m=goal, replans=run.replans, threats=run.threats, extra=extra
        )
    return OfflineResult(run.rows, summary, path)


def _reporter(run: Lockstep, threat: Threat) -> Callable[[], None]:
    def report() -> None:
        run.report(threat)

    return report


def _fly(
    run: Lockstep, setup: MissionSetup, threats: tuple[ScriptedThreat, ...], from_ground: bool
) -> None:
    director = run.director
    cfg = setup.cfg
    t_track: float | None = None
    deadline = math.inf
    while run.t_s <= deadline:
        result = run.step()
        phase = director.phase.phase
        if t_track is None and director.stage.value == "flying" and phase is Phase.TRACK:
            t_track = run.t_s
            for k, th in enumerate(threats):
                threat = Threat(f"scripted-{k}", th.x_m, th.y_m, th.radius_m, None, 0.0)
                run.at(t_track + th.after_s, _reporter(run, threat))
            ref = director.reference
            end = ref.t_end_s if ref is not None else run.t_s
            deadline = end + cfg.mission.hold_s + EXTRA_TIME_S + 60.0 * len(threats)
        if any(e.kind in ("mission_completed", "mission_ended") for e in result.events):
            return
        if not from_ground and phase is Phase.LAND:
            return
        if t_track is None and run.t_s > 120.0:
            raise InputError("simulate: the mission never reached the track phase")
