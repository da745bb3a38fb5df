"""The SITL stub's pure autopilot and physics as a lock-step plant for the flight director.

Messages cross as bytes, as on the wire: the stub's telemetry (HEARTBEAT, LOCAL_POSITION_NED,
ATTITUDE_QUATERNION, and EXTENDED_SYS_STATE at 1 Hz with ``landed_state=True``: the landed state
of the stub's land detector) is packed with a stub-side pymavlink codec
and parsed by the service's telemetry reducer (``autopilot_link.apply_message``) and dialect
(``autopilot_dialect``); the director's setpoints are packed by the service's codec
(``mavlink_codec.set_attitude_target_rates``) and parsed on the stub side; requests become the
flavour's COMMAND_LONG (``autopilot_dialect.request_command``) and are obeyed by the stub's
autopilot (``Autopilot.command_long``). Physics with the autopilot's update at every
step (250 Hz here), as ``sitl_stub.link`` runs them; telemetry on the stub's own ``StreamSchedule``.

The true ground is the terrain plus ``ground_offset_m`` (either sign; the autopilot's origin stays
on the terrain at home), so that the director, which flies the plain terrain, has it wrong by that
much. ``hover_thrust`` is the vehicle's (and the autopilot's MPC_THR_HOVER / MOT_THST_HOVER,
``plant.autopilot.param_values()``), which may differ from the config's.

Faults a test can inject: ``drop_telemetry_until_s`` / ``drop_setpoints_until_s`` (a link gap in
one direction or both), ``reboot()`` (the stub restarts: ``time_boot_ms`` goes back),
``tamper`` (a function that may rewrite each LOCAL_POSITION_NED before it is packed: NaN, jumps),
and direct access to ``autopilot`` (a ground station's mode change) and ``sim``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mission_service.adapters.autopilot_dialect import (
    autopilot_status,
    compensate_angle_boost,
    outcome,
    request_command,
    vehicle_sample,
)
from mission_service.adapters.autopilot_link import Telemetry, apply_message
from mission_service.adapters.mavlink_codec import set_attitude_target_rates
from mission_service.adapters.terrain_files import BUNDLED_TERRAIN
from mission_service.config import config_from_mapping
from mission_service.core.airspace import ThreatDesk
from mission_service.core.controller import FlightController
from mission_service.core.director_io import DirectorCounters, DirectorEvent, Fly, TickResult
from mission_service.core.flight_director import FlightDirector
from mission_service.core.planning import RouteCache
from mission_service.core.threats import Threat
from mission_service.core.vehicle import (
    AutopilotStatus,
    VehicleRequest,
    VehicleRequestDone,
    VehicleSample,
)
from mission_service.lockstep import Lockstep, LockstepPlanner
from mission_service.mission_setup import MissionSetup, load_mission
from sitl_stub.autopilot import (
    DEFAULT_STREAMS_S,
    Autopilot,
    AutopilotConfig,
    Flavour,
    StreamSchedule,
)
from sitl_stub.dynamics import QuadState, Simulator, quat_from_yaw
from sitl_stub.params import VehicleParams

TELEMETRY_RATE_HZ = 50.0
"""What the service asks for with MAV_CMD_SET_MESSAGE_INTERVAL."""


class StubPlant:
    """The stub on the far side of a byte-level MAVLink link (module docstring)."""

    def __init__(
        self,
        setup: MissionSetup,
        *,
        flavour: str = "px4",
        hover_thrust: float | None = None,
        start_xy: tuple[float, float] | None = None,
        start_height_m: float | None = None,
        yaw_enu_deg: float = 0.0,
        offboard_loss_s: float = 1.0,
        ground_offset_m: float = 0.0,
        armed_in_air: bool = False,
        landed_state: bool = False,
    ) -> None:
        self.setup = setup
        self.flavour = flavour
        self.landed_state = landed_state
        self.home = setup.home_world_m
        terrain = setup.terrain
        home = self.home

        def ground_down_m(north_m: float, east_m: float) -> float:
            h = float(terrain.height_at(home[0] + east_m, home[1] + north_m)) + ground_offset_m
            return -(h - float(home[2]))

        self._ground_down_m = ground_down_m
        u_hover = hover_thrust if hover_thrust is not None else setup.cfg.vehicle.hover_thrust
        self.params = VehicleParams(hover_thrust=u_hover)
        sx, sy = start_xy if start_xy is not None else setup.cfg.mission.start
        north, east = sy - home[1], sx - home[0]
        height = -math.inf if start_height_m is None else start_height_m
        ground_d = ground_down_m(north, east)
        state = QuadState(
            position_ned_m=np.array([north, east, min(ground_d, ground_d - height)]),
            attitude_q=quat_from_yaw(math.radians(90.0 - yaw_enu_deg)),
            thrust_norm=u_hover if armed_in_air else 0.0,
        )
        self._config = AutopilotConfig(flavour=Flavour(flavour), offboard_loss_s=offboard_loss_s)
        self._boot(state)
        if armed_in_air:
            self.autopilot.arm(0.0, True, True)
            self.autopilot.set_mode(
                0.0, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4 << 16 | 3 << 24
            )
        self.telemetry = Telemetry()
        self.drop_telemetry_until_s = -math.inf
        self.drop_setpoints_until_s = -math.inf
        self.tamper: Callable[[Any], Any] | None = None
        self.setpoints = 0
        self.t_s = 0.0

    def _boot(self, state: QuadState) -> None:
        self.sim = Simulator(self.params, state=state, ground_down_m=self._ground_down_m)
        self.autopilot = Autopilot(self._config, self.params)
        streams = dict(DEFAULT_STREAMS_S)
        if not self.landed_state:
            del streams[mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE]
        self.schedule = StreamSchedule(streams)
        for msg_id in (
            mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
        ):
            self.schedule.set_interval(msg_id, 1e6 / TELEMETRY_RATE_HZ)
        self._tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self._rx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
        self._service_tx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
        self._stub_rx = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)

    def reboot(self) -> None:
        """Restart the stub: on the ground where it is, disarmed, its clock back at zero."""
        p = self.sim.state.position_ned_m
        ground = self._ground_down_m(float(p[0]), float(p[1]))
        self._boot(QuadState(position_ned_m=np.array([p[0], p[1], ground])))

    # -- the plant ------------------------------------------------------------------------------
    def _deliver(self, msg: Any, now_s: float) -> None:
        if now_s < self.drop_telemetry_until_s:
            return
        for parsed in self._rx.parse_buffer(msg.pack(self._tx)) or []:
            self.telemetry, _ = apply_message(self.telemetry, parsed, now_s)

    def _message(self, msg_id: int) -> Any:
        s = self.sim.measured()
        boot_ms = int(self.sim.t_s * 1000.0)
        ap = self.autopilot
        if msg_id == mavlink2.MAVLINK_MSG_ID_HEARTBEAT:
            kind = (
                mavlink2.MAV_AUTOPILOT_PX4
                if self.flavour == "px4"
                else (mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA)
            )
            return self._tx.heartbeat_encode(
                mavlink2.MAV_TYPE_QUADROTOR,
                kind,
                ap.base_mode,
                ap.mode.custom_mode,
                ap.system_status,
            )
        if msg_id == mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p, v = s.position_ned_m, s.velocity_ned_m_s
            msg = self._tx.local_position_ned_encode(boot_ms, p[0], p[1], p[2], v[0], v[1], v[2])
            return self.tamper(msg) if self.tamper is not None else msg
        if msg_id == mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            q, w = self.sim.state.attitude_q, self.sim.state.body_rates_frd_rad_s
            return self._tx.attitude_quaternion_encode(boot_ms, *q, *w)
        if msg_id == mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return self._tx.extended_sys_state_encode(
                mavlink2.MAV_VTOL_STATE_UNDEFINED, ap.landed_state
            )
        return None

    def observe(self, t_s: float) -> tuple[VehicleSample | None, AutopilotStatus | None]:
        tel = self.telemetry
        return vehicle_sample(tel, t_s, self.home), autopilot_status(tel, t_s, self.flavour)

    def actuate(self, t_s: float, result: TickResult) -> None:
        sp = result.setpoint
        if sp is None or t_s < self.drop_setpoints_until_s:
            return
        seen = vehicle_sample(self.telemetry, t_s, self.home)  # as the control loop sends it
        sp = compensate_angle_boost(self.flavour, sp, None if seen is None else seen.attitude_q)
        msg = set_attitude_target_rates(self._service_tx, int(t_s * 1000), 1, 1, sp)
        for m in self._stub_rx.parse_buffer(msg.pack(self._service_tx)) or []:
            rates = np.array([m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate])
            self.autopilot.attitude_target(
                self.sim.t_s, m.type_mask, np.array(m.q), rates, m.thrust
            )
            self.setpoints += 1

    def request(self, t_s: float, request: VehicleRequest) -> VehicleRequestDone:
        command, params = request_command(self.flavour, request.kind)
        result = (
            None
            if t_s < self.drop_setpoints_until_s
            else (self.autopilot.command_long(self.sim.t_s, command, params))
        )
        return VehicleRequestDone(request.request_id, request.kind, outcome(result), result)

    def advance(self, t_s: float, dt_s: float) -> None:
        n = max(1, round(dt_s * self.sim.rate_hz))
        h = dt_s / n
        for k in range(n):
            control = self.autopilot.update(self.sim.t_s, self.sim.state)
            self.sim.step(control.thrust_norm, control.body_rates_frd_rad_s, h)
            now = t_s + (k + 1) * h
            for msg_id in self.schedule.due(self.sim.t_s):
                msg = self._message(msg_id)
                if msg is not None:
                    self._deliver(msg, now)
        self.t_s = t_s + dt_s

    # -- truth ----------------------------------------------------------------------------------
    def true_position_enu_m(self) -> np.ndarray:
        """The vehicle's true position, world ENU (the oracle of the tests)."""
        n, e, d = self.sim.state.position_ned_m
        return np.array([self.home[0] + e, self.home[1] + n, self.home[2] - d])

    def true_ground_z_m(self) -> float:
        """The true ground's height under the vehicle, world ENU (terrain + ground offset)."""
        n, e, _ = self.sim.state.position_ned_m
        return float(self.home[2]) - self._ground_down_m(float(n), float(e))

    def true_velocity_enu_m_s(self) -> np.ndarray:
        """The vehicle's true velocity, world ENU."""
        vn, ve, vd = self.sim.state.velocity_ned_m_s
        return np.array([ve, vn, -vd])


@dataclass
class LockstepFlight:
    """A director, the stub plant and an in-process planner on one fake clock."""

    setup: MissionSetup
    plant: StubPlant
    run: Lockstep
    planner: LockstepPlanner

    @property
    def director(self) -> FlightDirector:
        return self.run.director

    def fly(self, goal_xy: tuple[float, float] | None = None, mission_id: str = "startup") -> None:
        """Queue the mission (the configured goal by default), once telemetry has arrived."""
        goal = goal_xy if goal_xy is not None else self.setup.cfg.mission.goal
        if self.plant.telemetry.position_ned_m is None:
            self.until(lambda: self.plant.telemetry.position_ned_m is not None, 5.0, "telemetry")
        self.run.submit(Fly(goal, mission_id))

    def until(self, done: Callable[[], bool], timeout_s: float, what: str) -> None:
        """Step until ``done()``."""
        self.run.run_until(lambda _r: done(), timeout_s, what)

    def until_event(self, kind: str, timeout_s: float = 120.0) -> DirectorEvent:
        """Step until an event of ``kind`` is emitted; returns it."""
        seen = len(self.run.events_of(kind))
        self.until(lambda: len(self.run.events_of(kind)) > seen, timeout_s, kind)
        return self.run.events_of(kind)[-1]

    def counters(self) -> DirectorCounters:
        """The director's counters as of the last tick."""
        assert self.run.last is not None
        return self.run.last.counters

    def phase(self) -> str:
        """The director's phase (``takeoff``, ``track``, ..., or its stage when not flying)."""
        d = self.director
        return d.phase.phase.value if d.stage.value == "flying" else d.stage.value

    def progress(self) -> float:
        """Fraction of the straight start-goal distance covered (true position)."""
        (sx, sy), (gx, gy) = self.setup.cfg.mission.start, self.setup.cfg.mission.goal
        p = self.plant.true_position_enu_m()
        return math.hypot(p[0] - sx, p[1] - sy) / math.hypot(gx - sx, gy - sy)

    def threat(
        self,
        threat_id: str,
        x: float,
        y: float,
        radius_m: float,
        ttl_s: float | None = None,
        velocity_m_s: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        """Report a threat now (through the desk, as the daemon does); with a velocity it is at
        ``(x, y)`` now and moves on at it."""
        expires = None if ttl_s is None else self.run.t_s + ttl_s
        vx, vy = velocity_m_s
        t0 = self.run.t_s if velocity_m_s != (0.0, 0.0) else None
        self.run.report(Threat(threat_id, x, y, radius_m, expires, self.run.t_s, vx, vy, t0))


def lockstep_flight(
    *,
    mission: dict[str, Any] | None = None,
    mavlink: dict[str, Any] | None = None,
    latency_s: float = 0.03,
    controller: FlightController | None = None,
    **plant: Any,
) -> LockstepFlight:
    """The demo mission (bundled terrain) in lock-step; ``plant`` goes to :class:`StubPlant`."""
    cfg = config_from_mapping(
        {
            "mission": {
                "terrain": str(BUNDLED_TERRAIN),
                "start": [5.0, 5.0],
                "goal": [45.0, 45.0],
                "alpha": 2.0,
                "speed_m_s": 2.0,
                **(mission or {}),
            },
            "mavlink": {**(mavlink or {})},
        }
    )
    setup = load_mission(cfg)
    flavour = "ardupilot" if cfg.mavlink.autopilot == "ardupilot" else "px4"
    stub = StubPlant(setup, flavour=flavour, **plant)
    planner = LockstepPlanner(RouteCache(setup.terrain, setup.route), latency_s=latency_s)
    director = setup.director(controller)
    run = Lockstep(director, stub, planner, desk=ThreatDesk(cfg.mission.threat_margin_m))
    return LockstepFlight(setup, stub, run, planner)
