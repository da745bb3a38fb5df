"""From a validated config to the mission's parts: terrain, obstacles, route settings, controller.

Shared by ``simulate`` and ``run`` so that both fly the same mission with the same parameters.
Positions the config gives in lat/lon are resolved to world metres here: ``setup.cfg`` is the
config with ``[mission] start``, ``goal`` and ``home`` as world ``(x, y)`` tuples.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from mission_service.adapters.geodesy import GeoFrame
from mission_service.adapters.terrain_files import BUNDLED_TERRAIN, load_terrain
from mission_service.adapters.world_files import load_world
from mission_service.config import Config, GeoPoint, WorldOrGeo
from mission_service.core.controller import FlightController
from mission_service.core.deconflict import FACTORS, DeconflictLimits
from mission_service.core.flatness import FlatnessParams
from mission_service.core.fleet import FleetDesk, peer_margin_m
from mission_service.core.flight_director import DirectorParams, FlightDirector
from mission_service.core.link_health import Plausibility, StateThresholds
from mission_service.core.metrics import Limits
from mission_service.core.mpc import MpcParams
from mission_service.core.reference import ReferenceLimits
from mission_service.core.route import RouteSettings
from mission_service.core.terrain import Terrain
from mission_service.errors import InputError
from mission_service.types import Block, FloatArray, GeoReference

BRIDGE_AFTER_S = 0.1
"""Telemetry older than this (5 missed 50 Hz samples) is replaced by its prediction."""


@dataclass(frozen=True, eq=False)
class MissionSetup:
    """Everything a mission needs that does not change while it flies."""

    cfg: Config
    terrain: Terrain
    blocks: tuple[Block, ...]
    mpc: MpcParams
    flatness: FlatnessParams
    route: RouteSettings
    home_m: FloatArray | None = None
    """The autopilot's own local origin where it said (GPS_GLOBAL_ORIGIN), else None."""

    @cached_property
    def home_world_m(self) -> FloatArray:
        """The autopilot's local origin in the world: the one it reported (its GPS origin, z
        its altitude AMSL), else ``[mission] home`` on the terrain."""
        if self.home_m is not None:
            return self.home_m
        hx, hy = self.cfg.mission.home_xy
        return np.array([hx, hy, float(self.terrain.height_at(hx, hy))])

    @cached_property
    def geo(self) -> GeoFrame | None:
        """World <-> WGS84 conversions of a georeferenced world (None: a local world)."""
        return None if self.terrain.geo is None else GeoFrame(self.terrain.geo)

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

    def director_params(self) -> DirectorParams:
        """The flight director's parameters from the config (``[mission]``, ``[mpc]``,
        ``[mavlink]``)."""
        cfg = self.cfg
        m, mav = cfg.mission, cfg.mavlink
        mpc = self.mpc
        cells = max(self.terrain.dx_m, self.terrain.dy_m)
        return DirectorParams(
            period_s=mpc.period_s,
            hold_s=m.hold_s,
            clearance_m=m.clearance_m,
            limits=self.route.limits,
            default_alpha=m.alpha,
            flatness=self.flatness,
            acc_xy_max_m_s2=mpc.acc_xy_max_m_s2,
            acc_z_min_m_s2=mpc.acc_z_min_m_s2,
            acc_z_max_m_s2=mpc.acc_z_max_m_s2,
            fallback_brake_time_s=mpc.fallback_brake_time_s,
            thresholds=StateThresholds(
                bridge_after_s=min(BRIDGE_AFTER_S, mav.state_timeout_s),
                state_timeout_s=mav.state_timeout_s,
                link_loss_s=max(mav.link_loss_s, mav.state_timeout_s),
            ),
            plausibility=Plausibility(acc_max_m_s2=2.0 * mpc.acc_max_m_s2),
            resume_after_link_loss=mav.resume_after_link_loss,
            connect_timeout_s=mav.connect_timeout_s,
            plan_timeout_s=m.plan_timeout_s,
            land_timeout_s=m.land_timeout_s,
            influence_m=self.route.limits.tracking_bound_m + 2.0 * cells,
            flavour=mav.autopilot,
        )

    @property
    def speed_max_m_s(self) -> float:
        """The fastest this vehicle may fly: the cruise, hurried by the largest timing factor
        (what a peer grows this vehicle's zone by once its trajectory is stale)."""
        return self.route.limits.speed_m_s * max(FACTORS)

    def fleet_desk(self) -> FleetDesk:
        """The peers' book for ``[fleet]``: separation plus both tracking bounds and the chord
        error of 0.5 s samples (:func:`~mission_service.core.fleet.peer_margin_m`)."""
        limits = self.route.limits
        acc = DeconflictLimits.for_vehicle(limits).acc_xy_m_s2
        return FleetDesk(
            self.cfg.vehicle.id,
            self.cfg.fleet.priority,
            self.cfg.fleet.separation_m,
            peer_margin_m(limits.tracking_bound_m, acc),
        )

    def director(self, controller: FlightController | None = None) -> FlightDirector:
        """A fresh flight director (with a fresh controller unless one is given)."""
        return FlightDirector(
            self.director_params(),
            self.terrain,
            self.controller() if controller is None else controller,
        )

    def with_autopilot(
        self, flavour: str, hover_thrust: float, home_m: FloatArray | None = None
    ) -> MissionSetup:
        """The same mission for the autopilot found on the link: its flavour, the hover thrust
        it reports (which sets ``f_max`` when the config leaves it to the default, and so the
        MPC's boxes and the reference's limits) and, where it said, its local origin."""
        cfg = self.cfg.model_copy(
            update={
                "vehicle": self.cfg.vehicle.model_copy(update={"hover_thrust": hover_thrust}),
                "mavlink": self.cfg.mavlink.model_copy(update={"autopilot": flavour}),
            }
        )
        return replace(_assemble(cfg, self.terrain, self.blocks, self.route.bounds), home_m=home_m)

    def world_files(self) -> dict[str, str | None]:
        """The summary's ``terrain`` and ``obstacles`` (``report`` redraws the world from them)."""
        m = self.cfg.mission
        return {
            "terrain": str(m.terrain) if m.terrain else "bundled",
            "obstacles": str(m.obstacles) if m.obstacles else None,
        }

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


def _resolve(
    value: WorldOrGeo, name: str, frame: GeoFrame | None, terrain: Path
) -> tuple[float, float]:
    if not isinstance(value, GeoPoint):
        return value
    if frame is None:
        raise InputError(
            f"mission.{name}: given as lat/lon, but the terrain {terrain} is not georeferenced "
            "(give [mission] origin = {lat, lon}, or a terrain with a CRS)"
        )
    x, y = frame.to_world(value.lat, value.lon)
    return float(x), float(y)


def load_mission(cfg: Config) -> MissionSetup:
    """Load the terrain and obstacles a config names, resolve lat/lon positions to world metres
    and check that the mission's points lie on the terrain."""
    m = cfg.mission
    terrain_path = m.terrain if m.terrain is not None else BUNDLED_TERRAIN
    origin = None if m.origin is None else GeoReference(m.origin.lat, m.origin.lon)
    terrain = load_terrain(terrain_path, origin=origin, max_cells=m.max_cells)
    frame = None if terrain.geo is None else GeoFrame(terrain.geo)
    home = None if m.home_given is None else _resolve(m.home_given, "home", frame, terrain_path)
    goal = None if m.goal_given is None else _resolve(m.goal_given, "goal", frame, terrain_path)
    m = m.model_copy(
        update={
            "start_given": _resolve(m.start_given, "start", frame, terrain_path),
            "goal_given": goal,
            "home_given": home,
        }
    )
    cfg = cfg.model_copy(update={"mission": m})
    world = load_world(m.obstacles) if m.obstacles else None
    blocks = world.blocks if world is not None else ()
    for name, xy in (("start", m.start), ("goal", m.goal), ("home", m.home_xy)):
        if xy is None:
            continue
        x, y = xy
        if not bool(terrain.contains(x, y)):
            xmin, xmax, ymin, ymax = terrain.extent_m
            raise InputError(
                f"mission.{name}: ({x}, {y}) is outside the terrain "
                f"[{xmin}, {xmax}] x [{ymin}, {ymax}]"
            )
    if m.planner == "visibility":
        terrain = terrain.with_blocks(blocks)
    return _assemble(cfg, terrain, blocks, None if world is None else world.bounds)


def _assemble(
    cfg: Config, terrain: Terrain, blocks: tuple[Block, ...], bounds: Block | None
) -> MissionSetup:
    """The MPC, flatness and route parameters of a (resolved) config.

    With ``[mission] planner = "visibility"`` the terrain is the surface of terrain and buildings
    (:meth:`Terrain.with_blocks`): the floor of the director's own maneuvers, the ground of the
    simulated plants and the log's ``terrain_z`` are then the roofs over the buildings.
    """
    m = cfg.mission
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
    route = RouteSettings(
        alpha=m.alpha,
        clearance_m=m.clearance_m,
        limits=limits,
        blocks=blocks,
        planner=m.planner,
        bounds=bounds,
    )
    return MissionSetup(cfg, terrain, blocks, mpc, flatness, route)
