"""Planning off the control loop: a child process that owns a :class:`RoutePlanner`.

scipy's Dijkstra holds the GIL (a 1024 x 1024 search stalled a 5 ms loop on another thread for
268 ms when measured), so the search and the reference build run in a spawned process. The child
builds the graph once; each request carries the no-fly set, the start and the reference state to
continue from. When several requests are queued only the newest is planned (a burst of threats
triggers one replan); every answer names the request it answers.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from mission_service.core.reference import Trajectory
from mission_service.core.route import RoutePlanner, RouteSettings
from mission_service.core.terrain import Terrain
from mission_service.errors import InputError
from mission_service.types import FloatArray, NoFlyZone, PlannedPath


@dataclass(frozen=True, eq=False)
class PlanRequest:
    """Plan from ``start_xy`` to ``goal_xy`` avoiding ``no_fly``; the reference starts at
    ``t_switch_s`` from ``initial`` (p, v, a): the current reference's state then."""

    version: int
    reason: str
    threat_id: str | None
    start_xy: tuple[float, float]
    goal_xy: tuple[float, float]
    no_fly: tuple[NoFlyZone, ...]
    t_switch_s: float
    initial: tuple[FloatArray, FloatArray, FloatArray] | None
    received_s: float


@dataclass(frozen=True, eq=False)
class PlanResult:
    """The answer to one request: a path and its reference, or why there is none."""

    request: PlanRequest
    path: PlannedPath | None
    trajectory: Trajectory | None
    error: str | None
    plan_ms: float
    build_ms: float


def solve_request(route: RoutePlanner, req: PlanRequest) -> PlanResult:
    """Plan and build the reference for one request (no path -> ``error`` set, never raises)."""
    t0 = time.perf_counter()
    try:
        path = route.plan(req.start_xy, req.goal_xy, req.no_fly, from_vehicle=True)
    except InputError as err:
        return PlanResult(req, None, None, str(err), (time.perf_counter() - t0) * 1e3, 0.0)
    t1 = time.perf_counter()
    trajectory = route.trajectory(path, req.no_fly, initial=req.initial, t0_s=req.t_switch_s)
    t2 = time.perf_counter()
    return PlanResult(req, path, trajectory, None, (t1 - t0) * 1e3, (t2 - t1) * 1e3)


def _worker_main(
    conn: Connection,
    heights: Any,
    dx: float,
    dy: float,
    s: RouteSettings,
    warmup: PlanRequest | None,
) -> None:
    route = RoutePlanner(Terrain(heights_m=heights, dx_m=dx, dy_m=dy), s)
    if warmup is not None:
        solve_request(route, warmup)  # the first call pays for lazy imports and cold caches
    conn.send("ready")
    while True:
        try:
            req = conn.recv()
            while conn.poll():
                req = conn.recv()
        except (EOFError, OSError):
            return
        if req is None:
            return
        conn.send(solve_request(route, req))


class PlannerWorker:
    """Parent side: ``submit`` requests, ``poll`` answers; ``close`` stops the child.

    ``warmup`` is solved once in the child before it reports ready (its answer is dropped), so
    that the first real replan does not pay for the child's cold start.
    """

    def __init__(
        self,
        terrain: Terrain,
        settings: RouteSettings,
        *,
        warmup: PlanRequest | None = None,
        start_timeout_s: float = 60.0,
    ) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(
            target=_worker_main,
            args=(child, terrain.heights_m, terrain.dx_m, terrain.dy_m, settings, warmup),
            name="mission-planner",
            daemon=True,
        )
        self._proc.start()
        child.close()
        try:
            ready = self._conn.poll(start_timeout_s) and self._conn.recv() == "ready"
        except (EOFError, OSError):
            ready = False
        if not ready:
            self.close()
            raise RuntimeError(f"planner worker did not start (exit code {self._proc.exitcode})")

    def submit(self, request: PlanRequest) -> None:
        """Queue a request (never blocks the caller for long: requests are small)."""
        self._conn.send(request)

    def poll(self) -> list[PlanResult]:
        """Every answer that has arrived."""
        out: list[PlanResult] = []
        while self._conn.poll():
            out.append(self._conn.recv())
        return out

    def close(self) -> None:
        """Stop the child process (idempotent)."""
        if self._proc.is_alive():
            with contextlib.suppress(OSError):
                self._conn.send(None)
            self._proc.join(timeout=3.0)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(timeout=3.0)
        self._conn.close()
