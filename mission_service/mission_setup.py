"""From a validated config to the mission's parts: terrain, obstacles, route settings, controller.

Shared by ``simulate`` and ``run`` so that both fly the same mission with the same parameters.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from mission_service.adapters.terrain_files import BUNDLED_TERRAIN, load_terrain
from mission_service.adapters.world_files import load_world
from mission_service.config import Config
from mission_service.core.controller import FlightController
from mission_service.core.flatness import FlatnessParams
from mission_service.core.metrics import Limits
from mission_service.core.mpc import MpcParams
from mission_service.core.reference import ReferenceLimits
from mission_service.core.route import RouteSettings
from mission_service.core.terrain import Terrain
from mission_service.errors import InputError
from mission_service.types import Block, FloatArray


@dataclass(frozen=True, eq=False)
class MissionSetup:
    """Everything a mission needs that does not change while it flies."""

    cfg: Config
    terrain: Terrain
    blocks: tuple[Block, ...]
    mpc: MpcParams
    flatness: FlatnessParams
    route: RouteSettings

    @cached_property
    def home_world_m(self) -> FloatArray:
        """The autopilot's local origin in the world: ``[mission] home`` on the terrain."""
        hx, hy = self.cfg.mission.home_xy
        return np.array([hx, hy, float(self.terrain.height_at(hx, hy))])

    @property
    def log_limits(self) -> Limits:
        """The bounds the flight log is checked against."""
        return Limits(
            jerk_max_m_s3=self.mpc.jerk_max_m_s3,
            acc_xy_max_m_s2=self.mpc.acc_xy_max_m_s2,
            acc_z_min_m_s2=self.mpc.acc_z_min_m_s2,
            acc_z_max_m_s2=self.mpc.acc_z_max_m_s2,
            clearance_m=self.cfg.mission.clearance_m,
        )

    def controller(self) -> FlightController:
        """A fresh controller (MPC set up once, here)."""
        yaw = self.cfg.mission.yaw_deg
        return FlightController(
            self.mpc,
            self.flatness,
            tracking_bound_m=self.route.limits.tracking_bound_m,
            yaw_rad=None if yaw is None else float(np.deg2rad(yaw)),
        )


def mpc_params(cfg: Config) -> MpcParams:
    """The tracker's parameters from the ``[mpc]`` section (control period ``1 / rate_hz``,
    ``f_max = cfg.f_max_m_s2``), with the closed-form solution taken whenever it is exact
    (``exact_unconstrained``: OSQP runs only on the steps where a bound binds); the other
    fields keep the defaults of :class:`MpcParams`."""
    m = cfg.mpc
    return MpcParams(
        dt_s=m.dt,
        horizon=m.horizon,
        gamma=m.gamma,
        jerk_max_m_s3=m.jerk_max,
        acc_max_m_s2=m.acc_max,
        f_min_m_s2=m.f_min,
        f_max_m_s2=cfg.f_max_m_s2,
        cost=m.cost,
        control_period_s=1.0 / m.rate_hz,
        exact_unconstrained=True,
    )


def load_mission(cfg: Config) -> MissionSetup:
    """Load the terrain and obstacles a config names and check its points lie on the terrain."""
    terrain_path = cfg.mission.terrain if cfg.mission.terrain is not None else BUNDLED_TERRAIN
    terrain = load_terrain(terrain_path)
    blocks = load_world(cfg.mission.obstacles).blocks if cfg.mission.obstacles else ()
    m = cfg.mission
    for name, (x, y) in (("start", m.start), ("goal", m.goal), ("home", m.home_xy)):
        if not bool(terrain.contains(x, y)):
            xmin, xmax, ymin, ymax = terrain.extent_m
            raise InputError(
                f"mission.{name}: ({x}, {y}) is outside the terrain "
                f"[{xmin}, {xmax}] x [{ymin}, {ymax}]"
            )
    mpc = mpc_params(cfg)
    flatness = FlatnessParams(
        hover_thrust=cfg.vehicle.hover_thrust,
        f_min_m_s2=cfg.mpc.f_min,
        f_max_m_s2=cfg.f_max_m_s2,
        omega_max_rad_s=cfg.mpc.omega_max,
    )
    limits = ReferenceLimits(
        speed_m_s=m.speed_m_s,
        acc_xy_max_m_s2=mpc.acc_xy_max_m_s2,
        acc_z_min_m_s2=mpc.acc_z_min_m_s2,
        acc_z_max_m_s2=mpc.acc_z_max_m_s2,
        jerk_max_m_s3=mpc.jerk_max_m_s3,
    )
    route = RouteSettings(alpha=m.alpha, clearance_m=m.clearance_m, limits=limits, blocks=blocks)
    return MissionSetup(cfg, terrain, blocks, mpc, flatness, route)
