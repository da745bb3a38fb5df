"""``mission-service simulate``: the whole mission offline, no network.

It starts at rest at the path's start, at terrain + clearance, tracks the reference, hovers at
the goal for ``hold_s`` and stops. ``ideal`` integrates the MPC's own triple integrator (eq.
2.8) exactly over each control period; ``rigid`` flies the SITL stub's quadrotor physics
(NED/FRD), with the setpoint conversion and the MAVLink frame conversion in the loop, exactly
as the daemon would send them.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np

from mission_service.adapters.frames import (
    flu_to_frd,
    local_ned_to_world_enu,
    ned_to_enu,
    quat_ned_frd_to_enu_flu,
    world_enu_to_local_ned,
)
from mission_service.config import Config
from mission_service.core.controller import ControlCommand
from mission_service.core.metrics import LogRow, summarize
from mission_service.core.mission import MissionInputs, MissionState, Phase, advance
from mission_service.core.mpc import model_matrices
from mission_service.core.reference import Trajectory
from mission_service.core.route import RoutePlanner
from mission_service.mission_setup import MissionSetup, load_mission
from mission_service.types import FloatArray, PlannedPath

Model = Literal["ideal", "rigid"]
EXTRA_TIME_S = 10.0
"""How long past the reference's end (plus the hold) the simulation waits for arrival."""


@dataclass(frozen=True, eq=False)
class OfflineResult:
    """The flight log rows, the summary and what was flown."""

    rows: list[LogRow]
    summary: dict[str, Any]
    path: PlannedPath
    trajectory: Trajectory


class _IdealVehicle:
    """The MPC's own model: per axis (p, v, a) driven by the commanded jerk (eq. 2.8-2.10)."""

    def __init__(self, p0: FloatArray, period_s: float) -> None:
        self.x = np.zeros((3, 3))
        self.x[:, 0] = p0
        self.A, self.B = model_matrices(period_s)

    def state(self) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        return self.x[:, 0].copy(), self.x[:, 1].copy(), None

    def apply(self, cmd: ControlCommand, period_s: float) -> None:
        self.x = self.x @ self.A.T + np.outer(cmd.jerk_m_s3, self.B)


class _RigidVehicle:
    """The SITL stub's physics, driven through the MAVLink frame conversion."""

    def __init__(self, setup: MissionSetup, p0: FloatArray) -> None:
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
            thrust_norm=params.hover_thrust,
            on_ground=False,
        )
        self.sim = Simulator(params, state=start, ground_down_m=ground_down_m)

    def state(self) -> tuple[FloatArray, FloatArray, FloatArray | None]:
        s = self.sim.measured()
        return (
            local_ned_to_world_enu(s.position_ned_m, self._home),
            ned_to_enu(s.velocity_ned_m_s),
            quat_ned_frd_to_enu_flu(s.attitude_q),
        )

    def apply(self, cmd: ControlCommand, period_s: float) -> None:
        sp = cmd.setpoint
        self.sim.step(sp.thrust_norm, flu_to_frd(sp.body_rates_rad_s), period_s)


def log_row(
    t: float,
    phase: str,
    position: FloatArray,
    velocity: FloatArray,
    cmd: ControlCommand,
    terrain_z: float,
    path_dev_m: float,
    solve_us: float,
    plan_version: int,
) -> LogRow:
    """One flight-log row from the measured state and the command sent."""
    rates = flu_to_frd(cmd.setpoint.body_rates_rad_s)
    return LogRow(
        t=t,
        phase=phase,
        x=float(position[0]),
        y=float(position[1]),
        z=float(position[2]),
        vx=float(velocity[0]),
        vy=float(velocity[1]),
        vz=float(velocity[2]),
        ref_x=float(cmd.reference_m[0]),
        ref_y=float(cmd.reference_m[1]),
        ref_z=float(cmd.reference_m[2]),
        ax=float(cmd.acceleration_m_s2[0]),
        ay=float(cmd.acceleration_m_s2[1]),
        az=float(cmd.acceleration_m_s2[2]),
        jx=float(cmd.jerk_m_s3[0]),
        jy=float(cmd.jerk_m_s3[1]),
        jz=float(cmd.jerk_m_s3[2]),
        thrust=float(cmd.setpoint.thrust_norm),
        roll_rate=float(rates[0]),
        pitch_rate=float(rates[1]),
        yaw_rate=float(rates[2]),
        terrain_z=terrain_z,
        solve_us=solve_us,
        floor_z=cmd.floor_z_m,
        path_dev_m=path_dev_m,
        plan_version=plan_version,
        fallback=int(cmd.mpc.fallback),
    )


def run_offline(cfg: Config, model: Model = "ideal") -> OfflineResult:
    """Plan, build the reference and fly it on the chosen model."""
    setup = load_mission(cfg)
    route = RoutePlanner(setup.terrain, setup.route)
    path = route.plan(cfg.mission.start, cfg.mission.goal)
    trajectory = route.trajectory(path)
    controller = setup.controller()
    period = setup.mpc.period_s
    p0 = trajectory.sample(trajectory.t0_s)[0]
    vehicle: _IdealVehicle | _RigidVehicle = (
        _IdealVehicle(p0, period) if model == "ideal" else _RigidVehicle(setup, p0)
    )
    state = MissionState(Phase.TRACK, trajectory.t0_s)
    goal = trajectory.sample(trajectory.t_end_s)[0]
    rows: list[LogRow] = []
    t = trajectory.t0_s
    t_stop = trajectory.t_end_s + cfg.mission.hold_s + EXTRA_TIME_S
    while state.phase in (Phase.TRACK, Phase.HOLD) and t <= t_stop:
        position, velocity, attitude = vehicle.state()
        tic = time.perf_counter()
        cmd = controller.step(t, position, velocity, trajectory, attitude)
        step_us = (time.perf_counter() - tic) * 1e6
        xy = position[:2]
        rows.append(
            log_row(
                t,
                state.log_phase,
                position,
                velocity,
                cmd,
                float(setup.terrain.height_at(xy[0], xy[1])),
                float(trajectory.path_deviation_m(xy)),
                step_us,
                0,
            )
        )
        vehicle.apply(cmd, period)
        t += period
        state = advance(
            state,
            MissionInputs(
                t_s=t,
                position_m=position,
                velocity_m_s=velocity,
                ground_z_m=float(setup.terrain.height_at(xy[0], xy[1])),
                reference_end_s=trajectory.t_end_s,
                reference_end_m=goal,
                hold_s=cfg.mission.hold_s,
            ),
        )
    summary = summarize(
        rows,
        setup.log_limits,
        goal_xyz_m=goal,
        extra={
            "limits": asdict(setup.log_limits),
            "model": model,
            "plan": {"cost": path.cost, "length_m": path.length_m, "nodes": len(path.waypoints_m)},
            "plans": [{"version": 0, "reason": "initial", "waypoints": path.waypoints_m.tolist()}],
            "terrain": str(cfg.mission.terrain) if cfg.mission.terrain else "bundled",
        },
    )
    return OfflineResult(rows, summary, path, trajectory)
