"""Plan requests and their answers, as frozen values, and the pure function that answers one.

The flight director decides when a plan is needed, from which state and toward which goal
(:mod:`mission_service.core.flight_director`); whoever runs the planner (the worker process of
``run``, the lock-step runner of ``simulate`` and of the tests) calls :func:`solve_request` on a
:class:`RouteCache` and hands the :class:`PlanResult` back to the director. The reference of a
request that continues a flight starts at ``t_switch_s`` from ``initial`` (p, v, a): the state of
the reference being flown at that instant (:func:`~mission_service.core.reference.build_trajectory`
blends from it).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, replace

from mission_service.core.reference import Trajectory
from mission_service.core.route import RoutePlanner, RouteSettings
from mission_service.core.terrain import Terrain
from mission_service.errors import InputError
from mission_service.types import FloatArray, NoFlyZone, PlannedPath

Timer = Callable[[], float]
"""A monotonic clock in seconds (``time.perf_counter``), handed in by the caller."""

ROUTE_CACHE_SIZE = 2
"""Graphs kept for distinct alphas (a 1024 x 1024 graph is about 100 MB)."""


@dataclass(frozen=True, eq=False)
class PlanRequest:
    """Plan from ``start_xy`` to ``goal_xy`` avoiding ``no_fly``, for a mission flown at
    ``speed_m_s`` with weight ``alpha`` (eq. 6.3).

    ``initial``: the reference state (p, v, a) at ``t_switch_s`` to continue from (None: from rest,
    the reference starting at ``t_switch_s``). ``goal_to_nearest_valid``: the goal snaps to the
    nearest node outside every zone (an escape from a zone over the vehicle). ``received_s``: when
    the cause (a threat report, a command) arrived, for the latency. ``requested_s``: when it
    was asked (the director's clock), for the round trip the next switches are scheduled by.
    """

    version: int
    reason: str
    threat_id: str | None
    start_xy: tuple[float, float]
    goal_xy: tuple[float, float]
    no_fly: tuple[NoFlyZone, ...]
    t_switch_s: float
    initial: tuple[FloatArray, FloatArray, FloatArray] | None
    received_s: float
    alpha: float
    speed_m_s: float
    goal_to_nearest_valid: bool = False
    requested_s: float = math.nan


@dataclass(frozen=True, eq=False)
class PlanResult:
    """The answer to one request: a path and its reference, or why there is none.

    ``plan_ms`` and ``build_ms`` are the search and the reference build in wall time, as
    measured by whoever ran them; ``cpu_ms`` the CPU time the planner process spent on both (0:
    not measured), which a machine short of cores does not inflate.
    """

    request: PlanRequest
    path: PlannedPath | None
    trajectory: Trajectory | None
    error: str | None
    plan_ms: float
    build_ms: float
    cpu_ms: float = 0.0


class RouteCache:
    """One :class:`RoutePlanner` (graph built once) per alpha, the last ``ROUTE_CACHE_SIZE``."""

    def __init__(self, terrain: Terrain, settings: RouteSettings) -> None:
        self.terrain = terrain
        self.settings = settings
        self._routes: OrderedDict[float, RoutePlanner] = OrderedDict()

    def route(self, alpha: float) -> RoutePlanner:
        """The planner for ``alpha`` (built on first use)."""
        route = self._routes.pop(alpha, None)
        if route is None:
            route = RoutePlanner(self.terrain, replace(self.settings, alpha=alpha))
        self._routes[alpha] = route
        while len(self._routes) > ROUTE_CACHE_SIZE:
            self._routes.popitem(last=False)
        return route


def _no_timer() -> float:
    return 0.0


def solve_request(routes: RouteCache, req: PlanRequest, timer: Timer = _no_timer) -> PlanResult:
    """Plan and build the reference for one request; no path -> ``error`` set, never raises.

    ``timer`` (the caller's ``time.perf_counter``: the core reads no clock of its own) measures
    ``plan_ms`` and ``build_ms``; without one they are 0.
    """
    clock = timer
    route = routes.route(req.alpha)
    t0 = clock()
    try:
        path = route.plan(
            req.start_xy,
            req.goal_xy,
            req.no_fly,
            from_vehicle=True,
            goal_to_nearest_valid=req.goal_to_nearest_valid,
        )
    except InputError as err:
        return PlanResult(req, None, None, str(err), (clock() - t0) * 1e3, 0.0)
    t1 = clock()
    limits = replace(routes.settings.limits, speed_m_s=req.speed_m_s)
    trajectory = route.trajectory(
        path, req.no_fly, initial=req.initial, t0_s=req.t_switch_s, limits=limits
    )
    t2 = clock()
    return PlanResult(req, path, trajectory, None, (t1 - t0) * 1e3, (t2 - t1) * 1e3)
