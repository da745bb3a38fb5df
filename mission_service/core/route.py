"""A mission's route: the plan (the grid of eq. 6.3 or the visibility graph of eq. 5.13) and the
reference built on it, in one pure object.

The offline simulation calls it directly; the daemon calls it in the planner worker process so
that the search and the reference build (which hold the GIL in their Python parts) never stall
the control loop.

With the visibility planner (thesis ch. 5) the route flies among cuboid buildings:

* the graph is built on the buildings grown horizontally by the standoff
  ``max(clearance_m, tracking_bound_m + corridor_m + FLOOR_REACH_M)``: the planned path keeps
  that far from every wall it passes beside, so that neither the reference (within its corridor,
  and pushed out of the grown footprints it passes beside) nor the vehicle (within the tracking
  bound of the reference) comes near one;
* the reference's floor (eq. 3.7) is the surface ``max(terrain, block tops over their
  footprints)`` (:class:`~mission_service.core.terrain.Surface`), so that a path crossing a
  building flies ``clearance_m`` above its top and one passing beside it stays low;
* replanning from the vehicle starts at the vehicle's own position, at the height of the roof
  under it (or the ground): a node of its own
  (:meth:`~mission_service.core.visibility.VisibilityPlanner.graph`).

With either planner, a replan whose initial velocity turns away from the new path's heading by more
than ``TURN_DEG`` (a sharp turn or a reversal) has its reference built on the path with a stop stub
in front, ``[p0, p0 + v0 / |v0| d, path...]`` with ``d = |v0| (|v0| / (2 a) + T1)`` (``a`` the
reference's horizontal acceleration, ``T1 = 2 a / j_t`` the first box of its S-curve), lengthened by
what an acceleration ``a0`` along the heading adds before it is taken out at ``j_t`` (``|v0| t + a0
t^2 / 2 - j_t t^3 / 6``, ``t = a0 / j_t``, and the speed it gains, ``a0^2 / 2 j_t``): the timing law
then slows down along the vehicle's own heading and turns onto the path, where the replan blend
alone (a quintic from the vehicle's state onto a curve that starts with the vehicle's speed along
it, none in a reversal) takes seconds and cuts the corners of the new path, through buildings and
zones and below the floor. Measured offline (``simulate``, ideal model): the 10 m threat of the
urban arena, a reversal, 12.4 m of tracking error and 186 floor violations without the stub, 0.07 m
and none with it; the 10 m threat of the bundled mission, a 61 degree turn, 0.45 m (the reference
below the floor during the blend) and 0.08 m.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from mission_service.core.grid_planner import GridPlanner
from mission_service.core.obstacles import BoolArray, segments_cross_footprints
from mission_service.core.reference import (
    DS_M,
    J_TANGENT_SHARE,
    ReferenceLimits,
    Trajectory,
    build_trajectory,
)
from mission_service.core.terrain import Terrain
from mission_service.core.visibility import VisibilityPlanner
from mission_service.types import Block, FloatArray, NoFlyZone, PlannedPath

PlannerKind = Literal["grid", "visibility"]

TURN_DEG = 30.0
"""A replan's initial velocity this far from the new path's heading gets a stop stub (45 and 30
gave the same flights on six threat scenarios; 60 missed the bundled mission's 10 m threat)."""
HEADING_REACH_M = 2.0
"""The new path's heading: from its start to the point this far along it (horizontally)."""
STUB_MIN_SPEED_M_S = 0.1
"""Below this horizontal speed no stub is needed (the blend stops the vehicle at once)."""

FLOOR_REACH_M = 2.0 * DS_M
"""Beyond the corridor and the tracking bound, the standoff keeps the floor's search square
(tracking bound + one geometry step) off the walls passed beside."""


@dataclass(frozen=True)
class RouteSettings:
    """How routes are planned and smoothed for one mission.

    ``planner``: ``"grid"`` (thesis ch. 6, the default) or ``"visibility"`` (ch. 5, among the
    ``blocks``); ``bounds``: the world's box the visibility graph keeps to (None: the terrain's
    extent only).
    """

    alpha: float
    clearance_m: float
    limits: ReferenceLimits
    blocks: tuple[Block, ...] = ()
    planner: PlannerKind = "grid"
    bounds: Block | None = None

    @property
    def standoff_m(self) -> float:
        """How far the visibility planner's path keeps from the walls it passes beside."""
        lim = self.limits
        return max(self.clearance_m, lim.tracking_bound_m + lim.corridor_m + FLOOR_REACH_M)


def _heading(xy: FloatArray) -> FloatArray | None:
    """The unit direction from the polyline's start to its point ``HEADING_REACH_M`` along it
    (its end if shorter); None for a polyline without length."""
    seg = np.hypot(*np.diff(xy, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    if arc[-1] <= 1e-9:
        return None
    reach = min(HEADING_REACH_M, float(arc[-1]))
    point = np.array([np.interp(reach, arc, xy[:, k]) for k in range(2)])
    d = point - xy[0]
    norm = float(np.hypot(*d))
    return d / norm if norm > 1e-9 else None


def _with_stop_stub(
    path: PlannedPath,
    initial: tuple[FloatArray, FloatArray, FloatArray] | None,
    limits: ReferenceLimits,
) -> PlannedPath:
    """``path`` with the stop stub of a reversal in front (module docstring), else ``path``."""
    if initial is None:
        return path
    p0 = np.asarray(initial[0], dtype=np.float64).reshape(3)
    v0 = np.asarray(initial[1], dtype=np.float64).reshape(3)[:2]
    speed = float(np.hypot(*v0))
    waypoints = np.asarray(path.waypoints_m, dtype=np.float64)
    heading = _heading(np.vstack([p0[:2], waypoints[:, :2]]))
    if speed < STUB_MIN_SPEED_M_S or heading is None:
        return path
    if float(v0 @ heading) >= speed * np.cos(np.deg2rad(TURN_DEG)):
        return path
    a = limits.ref_acc_xy_m_s2
    j = J_TANGENT_SHARE * limits.ref_jerk_m_s3
    t1 = 2.0 * a / j
    # an acceleration along the heading is first taken out at the jerk j: it goes on speeding
    # up meanwhile (to v + a0^2 / 2j), over v t + a0 t^2 / 2 - j t^3 / 6 with t = a0 / j
    a0 = max(float(np.asarray(initial[2], dtype=np.float64).reshape(3)[:2] @ v0) / speed, 0.0)
    t_a = a0 / j
    peak = speed + a0 * a0 / (2.0 * j)
    reach = speed * t_a + a0 * t_a**2 / 2.0 - j * t_a**3 / 6.0 + peak * (peak / (2.0 * a) + t1)
    tip = np.array([*(p0[:2] + v0 / speed * reach), p0[2]])
    return PlannedPath(
        path.planner,
        path.alpha,
        path.cost,
        path.length_m,
        np.vstack([p0, tip, waypoints]),
        None,
    )


def _terrain_bounds(terrain: Terrain, bounds: Block | None) -> Block:
    """The world's bounds cut to the terrain's extent (the whole extent without bounds)."""
    xmin, xmax, ymin, ymax = terrain.extent_m
    if bounds is None:
        return Block(xmin, xmax, ymin, ymax, 0.0, np.inf)
    return Block(
        max(xmin, bounds.xmin_m),
        min(xmax, bounds.xmax_m),
        max(ymin, bounds.ymin_m),
        min(ymax, bounds.ymax_m),
        bounds.zmin_m,
        bounds.zmax_m,
    )


class RoutePlanner:
    """The graph is built once per terrain (and world); each call plans and builds a reference."""

    def __init__(self, terrain: Terrain, settings: RouteSettings) -> None:
        self.terrain = terrain
        self.settings = settings
        self._grid: GridPlanner | None = None
        self._visibility: VisibilityPlanner | None = None
        self._floor: Terrain = terrain
        if settings.planner == "visibility":
            self._floor = terrain.with_blocks(settings.blocks)
            self._visibility = VisibilityPlanner(
                settings.blocks,
                standoff_m=settings.standoff_m,
                lift_m=settings.clearance_m,
                bounds=_terrain_bounds(terrain, settings.bounds),
            )
        else:
            self._grid = GridPlanner(terrain, settings.alpha, settings.blocks)

    def plan(
        self,
        start_xy: tuple[float, float],
        goal_xy: tuple[float, float],
        no_fly: Sequence[NoFlyZone] = (),
        *,
        from_vehicle: bool = False,
        goal_to_nearest_valid: bool = False,
    ) -> PlannedPath:
        """The minimum-cost path; ``from_vehicle`` starts from the vehicle (the grid: the nearest
        valid node; the visibility graph: the vehicle's own position, on the roof under it),
        ``goal_to_nearest_valid`` snaps the goal to the nearest valid node (an escape from a zone
        over the vehicle)."""
        if self._visibility is not None:
            roof = self._roof_m(start_xy) if from_vehicle else 0.0
            return self._visibility.plan(
                (start_xy[0], start_xy[1], roof),
                (goal_xy[0], goal_xy[1], 0.0),
                self.settings.alpha,
                no_fly,
                from_vehicle=from_vehicle,
                goal_to_nearest_valid=goal_to_nearest_valid,
            )
        assert self._grid is not None
        return self._grid.plan(
            start_xy,
            goal_xy,
            no_fly=no_fly,
            clearance_m=self.settings.clearance_m,
            start_snap="nearest_valid" if from_vehicle else "exact",
            goal_snap="nearest_valid" if goal_to_nearest_valid else "exact",
        )

    def _roof_m(self, xy: tuple[float, float]) -> float:
        """The top of the highest block whose closed footprint holds ``xy`` (0: the ground)."""
        x, y = xy
        tops = [
            b.zmax_m
            for b in self.settings.blocks
            if b.xmin_m <= x <= b.xmax_m and b.ymin_m <= y <= b.ymax_m
        ]
        return max([0.0, *tops])

    def keep_outs(self, path: PlannedPath) -> tuple[Block, ...]:
        """The footprints the reference of ``path`` keeps out of: with the visibility planner,
        the grown blocks the path passes beside (not those whose footprint it crosses, over
        their tops); with the grid, the blocks."""
        if self._visibility is None:
            return self.settings.blocks
        grown = self._visibility.obstacles
        xy = np.asarray(path.waypoints_m, dtype=np.float64)[:, :2]
        if not grown or xy.shape[0] < 2:
            return grown
        crossed: BoolArray = np.any(segments_cross_footprints(xy[:-1], xy[1:], grown), axis=0)
        return tuple(b for k, b in enumerate(grown) if not crossed[k])

    def trajectory(
        self,
        path: PlannedPath,
        no_fly: Sequence[NoFlyZone] = (),
        *,
        initial: tuple[FloatArray, FloatArray, FloatArray] | None = None,
        t0_s: float = 0.0,
        limits: ReferenceLimits | None = None,
    ) -> Trajectory:
        """The feasible reference along ``path``; from rest at its start, or, with ``initial``
        (p, v, a, the state being flown at ``t0_s``), from the point of the new curve nearest p
        at the speed of v along it (a replan keeps the speed), joined to that state by a quintic
        blend so that p, v and a are continuous (after a stop stub for a reversal, module
        docstring). ``limits`` replaces the settings' (a mission flown at another speed). Its
        floor is the terrain, with the visibility planner the surface of terrain and
        buildings."""
        lim = self.settings.limits if limits is None else limits
        return build_trajectory(
            _with_stop_stub(path, initial, lim),
            self._floor,
            self.settings.clearance_m,
            lim,
            no_fly=no_fly,
            blocks=self.keep_outs(path),
            initial=initial,
            t0_s=t0_s,
        )
