"""A mission's route: the grid plan (eq. 6.3) and the reference built on it, in one pure object.

The offline simulation calls it directly; the daemon calls it in the planner worker process so
that the search (scipy holds the GIL) never stalls the control loop.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from mission_service.core.grid_planner import GridPlanner
from mission_service.core.reference import ReferenceLimits, Trajectory, build_trajectory
from mission_service.core.terrain import Terrain
from mission_service.types import Block, FloatArray, NoFlyZone, PlannedPath


@dataclass(frozen=True)
class RouteSettings:
    """How routes are planned and smoothed for one mission."""

    alpha: float
    clearance_m: float
    limits: ReferenceLimits
    blocks: tuple[Block, ...] = ()


class RoutePlanner:
    """The graph is built once per terrain; each call plans and builds a reference."""

    def __init__(self, terrain: Terrain, settings: RouteSettings) -> None:
        self.terrain = terrain
        self.settings = settings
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
        """The minimum-cost path; ``from_vehicle`` snaps the start to the nearest valid node,
        ``goal_to_nearest_valid`` the goal (an escape from a zone over the vehicle)."""
        return self._grid.plan(
            start_xy,
            goal_xy,
            no_fly=no_fly,
            clearance_m=self.settings.clearance_m,
            start_snap="nearest_valid" if from_vehicle else "exact",
            goal_snap="nearest_valid" if goal_to_nearest_valid else "exact",
        )

    def trajectory(
        self,
        path: PlannedPath,
        no_fly: Sequence[NoFlyZone] = (),
        *,
        initial: tuple[FloatArray, FloatArray, FloatArray] | None = None,
        t0_s: float = 0.0,
        limits: ReferenceLimits | None = None,
    ) -> Trajectory:
        """The feasible reference along ``path``, starting from ``initial`` (p, v, a) if given;
        ``limits`` replaces the settings' (a mission flown at another speed)."""
        return build_trajectory(
            path,
            self.terrain,
            self.settings.clearance_m,
            self.settings.limits if limits is None else limits,
            no_fly=no_fly,
            blocks=self.settings.blocks,
            initial=initial,
            t0_s=t0_s,
        )
