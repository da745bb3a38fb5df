"""Grid planner benchmark: the compiled A* on the implicit graph against scipy on the CSR graph.

For each fractal terrain (``core.terrain_gen.fractal_terrain(size, seed=7)``, 1 m cells, alpha 2)
the query runs from 10 % to 90 % of the diagonal (the thesis's (5, 5) -> (45, 45) on 50 m), and
the replan adds a no-fly disk (radius ``max(2, 0.05 size)``) on the free path's middle node:

* ``build_ms``: ``GridPlanner(terrain, alpha)`` (the edge bits); ``csr_build_ms``: the same plus
  its scipy CSR graph (``.graph``, what the search needed before);
* ``plan_ms`` / ``replan_ms``: ``plan()`` (snapping, the A* search, the path);
* ``csr_plan_ms`` / ``csr_replan_ms``: the previous planner's search, as it was written: scipy's
  ``csgraph.dijkstra`` on the CSR (with a zone, on a copy of the weights whose zone-removed rows
  are ``inf``), bounded by the straight grid line's cost when that line is free, then the
  predecessor chain;
* ``scipy_ms``: ``csgraph.dijkstra`` full single-source from the start on the CSR (distances
  only). Plan, replan, the CSR path and scipy are timed round-robin, so load drift hits all;
* ``nx_ms``: ``networkx.dijkstra_path_length`` on the same graph (conversion not timed), skipped
  when its time extrapolated from the previous size by ``N log N`` exceeds ``--nx-max-s``;
* ``cli_rss_mb`` / ``cli_replan_rss_mb``: ``ru_maxrss`` of the real command line, ``mission-service
  plan --terrain T.npz ... --json OUT`` (without and with the zone), on the file written by
  ``mission-service terrain generate --size N --seed 7``: imports, loading, graph, search, output;
  ``csr_rss_mb``: a child that loads the same file, builds the CSR and runs the CSR replan. The
  children run first, while the parent is small (a child's ``ru_maxrss`` starts from its
  parent's RSS at spawn). Every cost is checked against scipy's (rel 1e-9).

Goals (issue 14): the 1024 x 1024 command line within 400 MB; 4096 x 4096 planned exactly in at
most 1.5 x scipy's full Dijkstra and within 2 GB.

Usage: ``python benchmarks/bench_planner.py [--out DIR] [--sizes 50 256 1024 4096] [--repeats N]``.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import networkx as nx
import numpy as np
import scipy.sparse as sp
from _common import format_table, run_measuring_peak_rss, time_call, time_interleaved, write_json
from scipy.sparse.csgraph import dijkstra

from mission_service.adapters.terrain_files import load_terrain
from mission_service.core.grid_planner import GridPlanner
from mission_service.core.terrain_gen import fractal_terrain
from mission_service.types import NoFlyZone

ALPHA = 2.0
SEED = 7
CLI_RSS_GOAL_MB = {1024: 400.0, 4096: 2048.0}
SCIPY_RATIO_GOAL = {4096: 1.5}
_LIMIT_SLACK = 1e-9


def _query(size: int) -> tuple[tuple[float, float], tuple[float, float]]:
    lo, hi = round(0.1 * (size - 1)), round(0.9 * (size - 1))
    return (float(lo), float(lo)), (float(hi), float(hi))


def _repeats(size: int, repeats: int) -> int:
    return 3 if size >= 4096 else max(5, repeats // 3) if size >= 1024 else repeats


# --- the previous planner's search on the CSR (the baseline) ------------------------------------


def _line_bound(graph: sp.csr_matrix, nx_: int, s: int, g: int, removed: np.ndarray) -> float:
    six, siy, gix, giy = s % nx_, s // nx_, g % nx_, g // nx_
    steps = max(abs(gix - six), abs(giy - siy))
    k = np.arange(steps + 1, dtype=np.float64) / max(steps, 1)
    ix = six + np.floor(k * (gix - six) + 0.5).astype(np.int64)
    iy = siy + np.floor(k * (giy - siy) + 0.5).astype(np.int64)
    nodes = iy * nx_ + ix
    if removed[nodes].any():
        return math.inf
    w = np.asarray(graph[nodes[:-1], nodes[1:]], dtype=np.float64).ravel()
    return math.inf if (w == 0.0).any() else math.fsum(w.tolist())


def _csr_plan(planner: GridPlanner, s: int, g: int, zones: list[NoFlyZone]) -> float:
    """The previous ``plan()`` search: masked weights, bounded Dijkstra, predecessor chain."""
    graph = planner.graph
    removed = planner.node_removed_mask(zones).reshape(-1)
    masked = graph
    rows = np.flatnonzero(removed & ~planner.node_removed_mask().reshape(-1))
    if rows.size:
        starts = graph.indptr[rows].astype(np.int64)
        counts = graph.indptr[rows + 1].astype(np.int64) - starts
        entries = np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        data = graph.data.copy()
        data[entries] = np.inf
        masked = sp.csr_matrix((data, graph.indices, graph.indptr), shape=graph.shape, copy=False)
    bound = _line_bound(graph, planner.terrain.nx, s, g, removed)
    limit = bound * (1 + _LIMIT_SLACK) + _LIMIT_SLACK if math.isfinite(bound) else np.inf
    dist, pred = dijkstra(masked, indices=s, return_predecessors=True, limit=limit)
    chain = [g]
    while chain[-1] != s:
        chain.append(int(pred[chain[-1]]))
    return float(dist[g])


# --- children measured for peak RSS -------------------------------------------------------------


def _csr_child(path: str, zone: list[float]) -> None:
    """The CSR replan with loading: the previous planner's memory, imports included."""
    terrain = load_terrain(Path(path))
    planner = GridPlanner(terrain, ALPHA)
    start, goal = _query(terrain.nx)
    s = round(start[1]) * terrain.nx + round(start[0])
    g = round(goal[1]) * terrain.nx + round(goal[0])
    print(f"{_csr_plan(planner, s, g, [NoFlyZone(*zone)]):.6f}")


def _cli(path: Path, size: int, out: Path, zone: list[float] | None) -> tuple[Any, float]:
    start, goal = _query(size)
    argv = [str(Path(sys.executable).with_name("mission-service")), "plan", "--terrain", str(path)]
    argv += ["--start", f"{start[0]},{start[1]}", "--goal", f"{goal[0]},{goal[1]}"]
    argv += ["--alpha", str(ALPHA), "--json", str(out)]
    if zone is not None:
        argv += ["--no-fly", ",".join(str(v) for v in zone)]
    _, rss = run_measuring_peak_rss(argv)
    return json.loads(out.read_text(encoding="utf-8")), rss


def _memory(size: int, work: Path) -> dict[str, Any]:
    """Peak RSS of the command line (free plan, replan) and of the CSR replan, on one file."""
    terrain = work / f"terrain_{size}.npz"
    exe = str(Path(sys.executable).with_name("mission-service"))
    run_measuring_peak_rss(
        [
            exe,
            "terrain",
            "generate",
            "--size",
            str(size),
            "--seed",
            str(SEED),
            "--out",
            str(terrain),
        ]
    )
    free, cli_rss = _cli(terrain, size, work / "free.json", None)
    x, y, _ = free["waypoints"][len(free["waypoints"]) // 2]
    zone = [float(x), float(y), max(2.0, 0.05 * size)]
    replan, cli_replan_rss = _cli(terrain, size, work / "replan.json", zone)
    out, csr_rss = run_measuring_peak_rss(
        [sys.executable, __file__, "--csr-child", str(terrain), *(str(v) for v in zone)]
    )
    if not math.isclose(float(out), replan["cost"], rel_tol=1e-9):
        raise AssertionError(f"size {size}: CLI replan cost {replan['cost']} != CSR {out.strip()}")
    terrain.unlink()
    return {
        "cli_rss_mb": cli_rss,
        "cli_replan_rss_mb": cli_replan_rss,
        "csr_rss_mb": csr_rss,
        "zone": zone,
        "cli_cost": free["cost"],
        "cli_plan_ms": free["plan_ms"],
    }


# --- timing -------------------------------------------------------------------------------------


def _bench_size(
    size: int, repeats: int, nx_estimate_s: float | None, nx_max_s: float, mem: dict[str, Any]
) -> dict[str, Any]:
    terrain = fractal_terrain(size, SEED)
    n_rep = _repeats(size, repeats)
    build = time_call(lambda: GridPlanner(terrain, ALPHA), n_rep)
    csr_build = time_call(lambda: GridPlanner(terrain, ALPHA).graph, n_rep)
    planner = GridPlanner(terrain, ALPHA)
    graph = planner.graph
    start, goal = _query(size)
    zone = NoFlyZone(*mem["zone"])
    s = round(start[1]) * size + round(start[0])
    g = round(goal[1]) * size + round(goal[0])
    timed = time_interleaved(
        {
            "scipy": lambda: dijkstra(graph, indices=s),
            "plan": lambda: planner.plan(start, goal),
            "replan": lambda: planner.plan(start, goal, no_fly=[zone]),
            "csr_plan": lambda: _csr_plan(planner, s, g, []),
            "csr_replan": lambda: _csr_plan(planner, s, g, [zone]),
        },
        n_rep,
    )
    path = planner.plan(start, goal)
    replan = planner.plan(start, goal, no_fly=[zone])
    scipy_cost = float(dijkstra(graph, indices=s)[g])
    for what, cost, expected in (
        ("plan", path.cost, scipy_cost),
        ("replan", replan.cost, _csr_plan(planner, s, g, [zone])),
        ("command line", mem["cli_cost"], scipy_cost),
    ):
        if not math.isclose(cost, expected, rel_tol=1e-9):
            raise AssertionError(f"size {size}: {what} cost {cost} != scipy {expected}")
    nx_ms: float | None = None
    nx_note = "run"
    if nx_estimate_s is not None and nx_estimate_s > nx_max_s:
        nx_note = f"skipped: estimated {nx_estimate_s:.0f} s > {nx_max_s:.0f} s"
    else:
        nx_graph = nx.from_scipy_sparse_array(graph)
        t0 = time.perf_counter()
        nx_cost = nx.dijkstra_path_length(nx_graph, s, g, weight="weight")
        nx_ms = (time.perf_counter() - t0) * 1e3
        del nx_graph
        if not math.isclose(path.cost, nx_cost, rel_tol=1e-9):
            raise AssertionError(f"size {size}: plan cost {path.cost} != networkx {nx_cost}")
    plan, scipy = timed["plan"], timed["scipy"]
    ratio = plan.median_ms / scipy.median_ms
    rss_goal = CLI_RSS_GOAL_MB.get(size)
    ratio_goal = SCIPY_RATIO_GOAL.get(size)
    cli_peak = max(mem["cli_rss_mb"], mem["cli_replan_rss_mb"])
    return {
        "size": size,
        "nodes": size * size,
        "edges": int(graph.nnz),
        "cost": path.cost,
        "repeats": n_rep,
        "build": build.as_dict(),
        "csr_build": csr_build.as_dict(),
        "plan": plan.as_dict(),
        "replan": timed["replan"].as_dict(),
        "csr_plan": timed["csr_plan"].as_dict(),
        "csr_replan": timed["csr_replan"].as_dict(),
        "scipy_full": scipy.as_dict(),
        "networkx_ms": nx_ms,
        "networkx": nx_note,
        "plan_over_scipy": ratio,
        "replan_over_scipy": timed["replan"].median_ms / scipy.median_ms,
        "plan_over_csr_plan": plan.median_ms / timed["csr_plan"].median_ms,
        "replan_over_csr_replan": timed["replan"].median_ms / timed["csr_replan"].median_ms,
        "networkx_over_plan": None if nx_ms is None else nx_ms / plan.median_ms,
        **mem,
        "peak_rss_mb": mem["cli_replan_rss_mb"],
        "goals": {
            "cli_rss_mb": _goal(cli_peak, rss_goal),
            "plan_over_scipy": _goal(ratio, ratio_goal),
        },
    }


def _goal(value: float, goal: float | None) -> dict[str, Any] | None:
    return None if goal is None else {"value": value, "goal": goal, "met": value <= goal}


def _row(r: dict[str, Any]) -> dict[str, object]:
    def ms(key: str) -> str:
        return f"{r[key]['median_ms']:.2f}/{r[key]['p99_ms']:.2f}"

    return {
        "size": f"{r['size']}x{r['size']}",
        "build ms": r["build"]["median_ms"],
        "csr build ms": r["csr_build"]["median_ms"],
        "plan ms med/p99": ms("plan"),
        "replan ms": r["replan"]["median_ms"],
        "csr plan ms": r["csr_plan"]["median_ms"],
        "csr replan ms": r["csr_replan"]["median_ms"],
        "scipy full ms": r["scipy_full"]["median_ms"],
        "networkx ms": r["networkx"] if r["networkx_ms"] is None else r["networkx_ms"],
        "plan/scipy": r["plan_over_scipy"],
        "plan/csr": r["plan_over_csr_plan"],
        "replan/csr": r["replan_over_csr_replan"],
        "cli MB": r["cli_rss_mb"],
        "cli replan MB": r["cli_replan_rss_mb"],
        "csr MB": r["csr_rss_mb"],
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print the table, write ``DIR/bench_planner.json``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="out/bench", help="output folder (default out/bench)")
    p.add_argument("--sizes", type=int, nargs="+", default=[50, 256, 1024, 4096])
    p.add_argument("--repeats", type=int, default=15)
    p.add_argument("--nx-max-s", type=float, default=60.0)
    p.add_argument("--csr-child", nargs=4, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.csr_child is not None:
        _csr_child(args.csr_child[0], [float(v) for v in args.csr_child[1:]])
        return 0
    sizes = sorted(args.sizes)
    # first, while this process is small: a child's ru_maxrss starts from its parent's at spawn
    work = Path(tempfile.mkdtemp(prefix="bench_planner_"))
    try:
        mem = {size: _memory(size, work) for size in sizes}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print("peak RSS measured", file=sys.stderr)
    results = []
    estimate: float | None = None
    for size, nxt in zip(sizes, [*sizes[1:], None], strict=True):
        r = _bench_size(size, args.repeats, estimate, args.nx_max_s, mem[size])
        results.append(r)
        print(f"size {size} done", file=sys.stderr)
        if r["networkx_ms"] is not None and nxt is not None:
            n0, n1 = r["nodes"], nxt * nxt
            estimate = r["networkx_ms"] / 1e3 * n1 * math.log(n1) / (n0 * math.log(n0))
    print(format_table([_row(r) for r in results]))
    for r in results:
        for name, goal in r["goals"].items():
            if goal is not None:
                verdict = "met" if goal["met"] else "MISSED"
                print(f"goal {r['size']}x{r['size']} {name} <= {goal['goal']:g}: {verdict}")
    path = write_json(
        Path(args.out),
        "bench_planner",
        {"alpha": ALPHA, "seed": SEED, "repeats": args.repeats, "results": results},
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
