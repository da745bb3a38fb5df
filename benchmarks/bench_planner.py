"""Grid planner benchmark: graph build, plan, replan with a new no-fly zone, against scipy and nx.

For each fractal terrain (``core.terrain_gen.fractal_terrain(size, seed=7)``, 1 m cells, alpha 2)
the query runs from 10 % to 90 % of the diagonal (the thesis's (5, 5) -> (45, 45) on 50 m):

* ``build_ms``: ``GridPlanner(terrain, alpha)``;
* ``plan_ms``: ``plan()`` on the built graph (snapping, search, path extraction);
* ``replan_ms``: ``plan()`` with a no-fly disk placed on the free path's middle node;
* ``scipy_ms``: ``csgraph.dijkstra`` full single-source from the start on ``planner.graph``
  (distances only); plan, replan and scipy are timed round-robin, so load drift hits all three;
* ``nx_ms``: ``networkx.dijkstra_path`` on the same graph (conversion not timed), skipped when
  its time extrapolated from the previous size by ``N log N`` exceeds ``--nx-max-s``;
* ``peak_rss_mb``: ``ru_maxrss`` of a child process (imports included) that builds the terrain
  and the graph, then plans and replans once; the children run first, while the parent is small,
  because Linux starts a child's ``ru_maxrss`` from its parent's RSS at spawn (vfork + exec).

Usage: ``python benchmarks/bench_planner.py [--out DIR] [--sizes 50 256 1024] [--repeats N]``.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import networkx as nx
from _common import (
    format_table,
    run_measuring_peak_rss,
    time_call,
    time_interleaved,
    write_json,
)
from scipy.sparse.csgraph import dijkstra

from mission_service.core.grid_planner import GridPlanner
from mission_service.core.terrain_gen import fractal_terrain
from mission_service.types import NoFlyZone

ALPHA = 2.0
SEED = 7


def _query(size: int) -> tuple[tuple[float, float], tuple[float, float]]:
    lo, hi = round(0.1 * (size - 1)), round(0.9 * (size - 1))
    return (float(lo), float(lo)), (float(hi), float(hi))


def _zone_on_path(planner: GridPlanner, size: int) -> NoFlyZone:
    start, goal = _query(size)
    free = planner.plan(start, goal)
    x, y, _ = free.waypoints_m[len(free.waypoints_m) // 2]
    return NoFlyZone(float(x), float(y), max(2.0, 0.05 * size))


def _child(size: int) -> None:
    """The peak-memory run: terrain, graph, one plan, one replan."""
    planner = GridPlanner(fractal_terrain(size, SEED), ALPHA)
    start, goal = _query(size)
    path = planner.plan(start, goal, no_fly=[_zone_on_path(planner, size)])
    print(f"{path.cost:.6f}")


def _bench_size(
    size: int, repeats: int, nx_estimate_s: float | None, nx_max_s: float, rss_mb: float
) -> Any:
    terrain = fractal_terrain(size, SEED)
    build_repeats = max(3, repeats // 4) if size >= 1024 else repeats
    build = time_call(lambda: GridPlanner(terrain, ALPHA), build_repeats)
    planner = GridPlanner(terrain, ALPHA)
    start, goal = _query(size)
    zone = _zone_on_path(planner, size)
    s = round(start[1]) * size + round(start[0])
    g = round(goal[1]) * size + round(goal[0])
    timed = time_interleaved(
        {
            "scipy": lambda: dijkstra(planner.graph, indices=s),
            "plan": lambda: planner.plan(start, goal),
            "replan": lambda: planner.plan(start, goal, no_fly=[zone]),
        },
        repeats,
    )
    plan, replan, scipy = timed["plan"], timed["replan"], timed["scipy"]
    path = planner.plan(start, goal)
    scipy_cost = float(dijkstra(planner.graph, indices=s)[g])
    if not math.isclose(path.cost, scipy_cost, rel_tol=1e-9):
        raise AssertionError(f"size {size}: plan cost {path.cost} != scipy {scipy_cost}")
    nodes = size * size
    nx_ms: float | None = None
    nx_note = "run"
    if nx_estimate_s is not None and nx_estimate_s > nx_max_s:
        nx_note = f"skipped: estimated {nx_estimate_s:.0f} s > {nx_max_s:.0f} s"
    else:
        graph = nx.from_scipy_sparse_array(planner.graph)
        t0 = time.perf_counter()
        nx_cost = nx.dijkstra_path_length(graph, s, g, weight="weight")
        nx_ms = (time.perf_counter() - t0) * 1e3
        del graph
        if not math.isclose(path.cost, nx_cost, rel_tol=1e-9):
            raise AssertionError(f"size {size}: plan cost {path.cost} != networkx {nx_cost}")
    return {
        "size": size,
        "nodes": nodes,
        "edges": int(planner.graph.nnz),
        "cost": path.cost,
        "build": build.as_dict(),
        "plan": plan.as_dict(),
        "replan": replan.as_dict(),
        "replan_zone": [zone.x_m, zone.y_m, zone.radius_m],
        "scipy_full": scipy.as_dict(),
        "networkx_ms": nx_ms,
        "networkx": nx_note,
        "plan_over_scipy": plan.median_ms / scipy.median_ms,
        "replan_over_scipy": replan.median_ms / scipy.median_ms,
        "networkx_over_plan": None if nx_ms is None else nx_ms / plan.median_ms,
        "peak_rss_mb": rss_mb,
    }


def _row(r: Any) -> dict[str, object]:
    nx_cell: object = r["networkx"] if r["networkx_ms"] is None else r["networkx_ms"]
    nx_ratio: object = "-" if r["networkx_over_plan"] is None else r["networkx_over_plan"]
    return {
        "size": f"{r['size']}x{r['size']}",
        "build_ms med/p99": f"{r['build']['median_ms']:.1f}/{r['build']['p99_ms']:.1f}",
        "plan_ms med/p99": f"{r['plan']['median_ms']:.2f}/{r['plan']['p99_ms']:.2f}",
        "replan_ms med/p99": f"{r['replan']['median_ms']:.2f}/{r['replan']['p99_ms']:.2f}",
        "scipy_ms med/p99": f"{r['scipy_full']['median_ms']:.2f}/{r['scipy_full']['p99_ms']:.2f}",
        "networkx_ms": nx_cell,
        "plan/scipy": r["plan_over_scipy"],
        "replan/scipy": r["replan_over_scipy"],
        "nx/plan": nx_ratio,
        "peak_rss_mb": r["peak_rss_mb"],
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print the table, write ``DIR/bench_planner.json``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="out/bench", help="output folder (default out/bench)")
    p.add_argument("--sizes", type=int, nargs="+", default=[50, 256, 1024])
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--nx-max-s", type=float, default=60.0)
    p.add_argument("--rss-child", type=int, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.rss_child is not None:
        _child(args.rss_child)
        return 0
    sizes = sorted(args.sizes)
    # first, while this process is small: a child's ru_maxrss starts from its parent's at spawn
    rss = {
        size: run_measuring_peak_rss([sys.executable, __file__, "--rss-child", str(size)])[1]
        for size in sizes
    }
    results = []
    estimate: float | None = None
    for size, nxt in zip(sizes, [*sizes[1:], None], strict=True):
        r = _bench_size(size, args.repeats, estimate, args.nx_max_s, rss[size])
        results.append(r)
        print(f"size {size} done", file=sys.stderr)
        if r["networkx_ms"] is not None and nxt is not None:
            n0, n1 = r["nodes"], nxt * nxt
            estimate = r["networkx_ms"] / 1e3 * n1 * math.log(n1) / (n0 * math.log(n0))
    print(format_table([_row(r) for r in results]))
    path = write_json(
        Path(args.out),
        "bench_planner",
        {"alpha": ALPHA, "seed": SEED, "repeats": args.repeats, "results": results},
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
