"""Planning off the control loop: ``solve_request`` in-process, and the spawned worker process."""

from __future__ import annotations

import math
import os
import signal
import time
from collections.abc import Iterator
from dataclasses import replace

import networkx as nx
import numpy as np
import pytest

from mission_service.core.planning import PlanRequest, PlanResult, RouteCache, solve_request
from mission_service.core.reference import ReferenceLimits
from mission_service.core.route import RoutePlanner, RouteSettings
from mission_service.core.terrain import Terrain
from mission_service.core.terrain_gen import fractal_terrain
from mission_service.planner_worker import PlannerWorker, WorkerDiedError
from mission_service.types import Block, NoFlyZone

ALPHA = 1.0
SETTINGS = RouteSettings(alpha=ALPHA, clearance_m=2.0, limits=ReferenceLimits())
# A ring of overlapping disks (radius 1.5 at 2.2 m from (15, 15)) that no 8-neighbour edge can
# jump, leaving the goal's own node free: the goal is valid but unreachable.
RING = tuple(
    NoFlyZone(15 + 2.2 * math.cos(k * math.pi / 4), 15 + 2.2 * math.sin(k * math.pi / 4), 1.5)
    for k in range(8)
)


@pytest.fixture(scope="module")
def terrain() -> Terrain:
    return fractal_terrain(24, seed=9, relief_m=6.0)


def _request(version: int, goal: tuple[float, float] = (20.0, 18.0), **kw: object) -> PlanRequest:
    fields: dict[str, object] = {
        "version": version,
        "reason": "threat",
        "threat_id": f"t{version}",
        "start_xy": (2.0, 3.0),
        "goal_xy": goal,
        "no_fly": (NoFlyZone(10.0, 10.0, 3.0),),
        "t_switch_s": 5.0,
        "initial": None,
        "received_s": 4.9,
        "alpha": ALPHA,
        "speed_m_s": 2.0,
    }
    fields.update(kw)
    return PlanRequest(**fields)  # type: ignore[arg-type]


def _nx_cost(
    t: Terrain, start: tuple[int, int], goal: tuple[int, int], zones: tuple[NoFlyZone, ...]
) -> float:
    """The optimum of eq. 6.3 on the 8-neighbour graph without the zones' nodes (networkx)."""
    h = t.heights_m
    hmin = float(h.min())

    def removed(ix: int, iy: int) -> bool:
        return any(math.hypot(ix * t.dx_m - z.x_m, iy * t.dy_m - z.y_m) < z.radius_m for z in zones)

    g = nx.Graph()
    for iy in range(t.ny):
        for ix in range(t.nx):
            for ddx, ddy in ((1, 0), (0, 1), (1, 1), (1, -1)):
                jx, jy = ix + ddx, iy + ddy
                if not (0 <= jx < t.nx and 0 <= jy < t.ny) or removed(ix, iy) or removed(jx, jy):
                    continue
                za, zb = float(h[iy, ix]), float(h[jy, jx])
                d = math.sqrt((ddx * t.dx_m) ** 2 + (ddy * t.dy_m) ** 2 + (za - zb) ** 2)
                g.add_edge((ix, iy), (jx, jy), weight=d * (1 + ALPHA * (za + zb - 2 * hmin) / 2))
    return float(nx.dijkstra_path_length(g, start, goal))


def test_solve_request_equals_a_direct_plan_and_the_optimum(terrain: Terrain) -> None:
    route = RoutePlanner(terrain, SETTINGS)
    req = _request(3)
    result = solve_request(RouteCache(terrain, SETTINGS), req, time.perf_counter)
    assert result.error is None and result.request is req
    assert result.path is not None and result.trajectory is not None
    direct = route.plan(req.start_xy, req.goal_xy, req.no_fly, from_vehicle=True)
    assert result.path.cost == pytest.approx(direct.cost, rel=1e-12)
    np.testing.assert_array_equal(result.path.nodes, direct.nodes)
    assert result.path.cost == pytest.approx(_nx_cost(terrain, (2, 3), (20, 18), req.no_fly))
    assert result.trajectory.t0_s == pytest.approx(req.t_switch_s)
    assert result.plan_ms > 0 and result.build_ms > 0


def test_unreachable_goal_sets_error_and_never_raises(terrain: Terrain) -> None:
    result = solve_request(
        RouteCache(terrain, SETTINGS), _request(4, goal=(15.0, 15.0), no_fly=RING)
    )
    assert result.path is None and result.trajectory is None
    assert result.error is not None and "no path" in result.error


def _collect(
    worker: PlannerWorker, until_version: int, timeout_s: float = 30.0
) -> list[PlanResult]:
    out: list[PlanResult] = []
    deadline = time.monotonic() + timeout_s
    while not any(r.request.version == until_version for r in out):
        assert time.monotonic() < deadline, "no answer in time"
        out.extend(worker.poll())
        time.sleep(0.005)
    return out


@pytest.fixture
def worker(terrain: Terrain) -> Iterator[PlannerWorker]:
    w = PlannerWorker(terrain, SETTINGS)
    try:
        yield w
    finally:
        w.close()
        assert not w._proc.is_alive()


def test_worker_answers_coalesces_and_reports_errors(
    worker: PlannerWorker, terrain: Terrain
) -> None:
    worker.submit(_request(1))
    (first,) = _collect(worker, 1)
    assert first.error is None and first.path is not None
    direct = RoutePlanner(terrain, SETTINGS).plan((2.0, 3.0), (20.0, 18.0), first.request.no_fly)
    assert first.path.cost == pytest.approx(direct.cost, rel=1e-12)

    # A burst while the child cannot run (SIGSTOP): the first is in the child, the newest waits
    # behind it, the ones between are never sent (the pipe stays short; submit never blocks).
    pid = worker._proc.pid
    assert pid is not None
    os.kill(pid, signal.SIGSTOP)
    try:
        for v in range(2, 2000):
            worker.submit(_request(v, goal=(20.0, 4.0 + v % 10)))
    finally:
        os.kill(pid, signal.SIGCONT)
    answers = _collect(worker, 1999)
    assert [r.request.version for r in answers] == [2, 1999]

    worker.submit(_request(2000, goal=(15.0, 15.0), no_fly=RING))
    (blocked,) = _collect(worker, 2000)
    assert blocked.path is None and blocked.error is not None and "no path" in blocked.error


def test_a_dead_worker_is_reported_and_restarted(worker: PlannerWorker) -> None:
    pid = worker._proc.pid
    assert pid is not None
    os.kill(pid, signal.SIGKILL)
    worker._proc.join(5.0)
    with pytest.raises(WorkerDiedError):
        worker.poll()
    worker.restart()
    assert worker.alive and worker.restarts == 1
    worker.submit(_request(5))
    (answer,) = _collect(worker, 5)
    assert answer.error is None


def test_a_hung_worker_is_replaced_and_its_request_dropped(worker: PlannerWorker) -> None:
    pid = worker._proc.pid
    assert pid is not None
    os.kill(pid, signal.SIGSTOP)  # hung: alive, never answers
    worker.submit(_request(6))
    assert worker.busy and worker.poll() == []
    worker.restart()
    assert not worker.busy and worker._proc.pid != pid
    worker.submit(_request(7))
    assert [r.request.version for r in _collect(worker, 7)] == [7]


def test_the_worker_plans_among_buildings_when_the_settings_ask_for_the_visibility_graph(
    terrain: Terrain,
) -> None:
    """The child rebuilds the route from the grid and the settings alone: with ``planner =
    "visibility"`` it answers with the visibility path and a reference over the roofs."""
    block = Block(8.0, 14.0, 0.0, 12.0, 0.0, 25.0)
    settings = replace(SETTINGS, blocks=(block,), planner="visibility")
    direct = RoutePlanner(terrain, settings).plan((2.0, 3.0), (20.0, 4.0), ())
    w = PlannerWorker(terrain, settings)
    try:
        w.submit(_request(1, goal=(20.0, 4.0), no_fly=()))
        (res,) = _collect(w, 1)
    finally:
        w.close()
    assert res.error is None and res.path is not None and res.trajectory is not None
    assert res.path.planner == "visibility"
    np.testing.assert_allclose(res.path.waypoints_m, direct.waypoints_m)
    # round the 25 m wall: the path keeps the standoff (the clearance, 2 m) off its end, the
    # reference stays within its corridor of the path
    t = np.arange(res.trajectory.t0_s, res.trajectory.t_end_s, 0.05)
    p = res.trajectory.sample_many(t)[0]
    beside = (p[:, 0] > 8.0 - 2.0) & (p[:, 0] < 14.0 + 2.0)
    corridor = SETTINGS.limits.corridor_m
    assert beside.any() and np.all(p[beside, 1] >= 12.0 + 2.0 - corridor)
