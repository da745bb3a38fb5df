"""Run every benchmark (not the soak) in its own process, then one combined table.

Each of ``bench_planner.py``, ``bench_reference.py``, ``bench_mpc.py``,
``bench_control_step.py`` and ``bench_service.py`` runs as
``python benchmarks/<name>.py --out DIR`` (one after the other, so they do not load the machine
for each other), its own table passing through; then the headline
numbers of every ``DIR/<name>.json`` go into one table (metric, value, goal, met) and into
``DIR/summary.json`` with each run's exit code and wall time. A failed benchmark is recorded and
the others still run; the exit code is 1 if any failed.

``--quick``: fewer repeats and steps, the planner and the reference without 1024 x 1024, the
service on 100 x 100 only (two missions).

Usage: ``python benchmarks/run_all.py [--out out/bench] [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from _common import format_table, write_json

HERE = Path(__file__).resolve().parent
CLEARANCE_M = 2.0
"""``[mission] clearance_m`` of the bundled config the reference benchmark flies."""

QUICK_ARGS = {
    "bench_planner": ["--sizes", "50", "256", "--repeats", "5"],
    "bench_reference": ["--fractal-sizes", "--repeats", "7"],
    "bench_mpc": ["--steps", "500", "--cvxpy-steps", "20"],
    "bench_control_step": ["--steps", "1000", "--cvxpy-steps", "30"],
    "bench_service": ["--quick"],
}
Row = dict[str, object]


def _planner_rows(d: dict[str, Any]) -> list[Row]:
    rows: list[Row] = []
    for r in d["results"]:
        size = f"{r['size']}x{r['size']}"
        rows.append({"metric": f"plan median ms ({size})", "value": r["plan"]["median_ms"]})
        rows.append({"metric": f"replan median ms ({size})", "value": r["replan"]["median_ms"]})
        rows.append({"metric": f"plan / scipy full ({size})", "value": r["plan_over_scipy"]})
        rows.append({"metric": f"peak RSS MB ({size})", "value": r["peak_rss_mb"]})
    return rows


def _reference_rows(d: dict[str, Any]) -> list[Row]:
    rows: list[Row] = []
    for m in d["missions"]:
        name, t = m["name"], m["times"]
        replan = t["replan"]["median_ms"]
        rows.append({"metric": f"{name}: bare plan median ms", "value": t["plan"]["median_ms"]})
        row: Row = {"metric": f"{name}: replan reference build median ms", "value": replan}
        if name.startswith("bundled"):
            row.update(goal="<= 5 (a few)", met=replan <= 5.0)
        rows.append(row)
        if "replan_speedup" in m:
            rows.append(
                {"metric": f"{name}: baseline / replan build", "value": m["replan_speedup"]}
            )
        rows.append({"metric": f"{name}: window us", "value": m["window_us"]})
        if "window_speedup" in m:
            rows.append({"metric": f"{name}: baseline / window", "value": m["window_speedup"]})
    goals = {2.0: (0.8, 1.5), 5.0: (0.7, 4.0)}
    for f in d["flights"]:
        if f["reference"] != "current":
            continue
        label = f"ideal {f['speed_m_s']:g} m/s"
        if f["threat"]:
            if "least_speed_after_replan_m_s" in f:
                kept = f["least_speed_after_replan_m_s"] / f["speed_before_replan_m_s"]
                rows.append(
                    {"metric": f"{label}: least speed after / before a replan", "value": kept}
                )
            continue
        share, height = goals.get(f["speed_m_s"], (0.0, math.inf))
        ratio = f["median_speed_over_asked"]
        above = f["mean_height_above_terrain_m"] - CLEARANCE_M
        rows.append(
            {
                "metric": f"{label}: median speed / asked",
                "value": ratio,
                "goal": f">= {share}",
                "met": ratio >= share,
            }
        )
        rows.append(
            {
                "metric": f"{label}: mean height - clearance m",
                "value": above,
                "goal": f"<= {height}",
                "met": above <= height,
            }
        )
    return rows


def _step_rows(step_p99: float, osqp_p99: float, speedup: float, label: str) -> list[Row]:
    ratio = step_p99 / osqp_p99
    return [
        {"metric": f"{label} step p99 us", "value": step_p99},
        {"metric": f"{label} bare OSQP p99 us", "value": osqp_p99},
        {
            "metric": f"{label} step p99 / OSQP p99",
            "value": ratio,
            "goal": "<= 3",
            "met": ratio <= 3,
        },
        {
            "metric": f"{label} cvxpy / step (median)",
            "value": speedup,
            "goal": ">= 30",
            "met": speedup >= 30,
        },
    ]


def _mpc_rows(d: dict[str, Any]) -> list[Row]:
    e = d["layouts"]["per_axis"]
    return _step_rows(
        e["step_us"]["p99_ms"], e["osqp_us"]["p99_ms"], d["speedup_vs_cvxpy_median"], "MPC"
    )


def _control_rows(d: dict[str, Any]) -> list[Row]:
    return [
        {"metric": "control step median us", "value": d["step_us"]["median_ms"]},
        *_step_rows(
            d["step_us"]["p99_ms"], d["osqp_us"]["p99_ms"], d["speedup_vs_cvxpy_median"], "control"
        ),
    ]


def _service_rows(d: dict[str, Any]) -> list[Row]:
    rows: list[Row] = []
    for m in d["missions"]:
        name = m["name"]
        if "latency_ms" in m:
            rows.append({"metric": f"{name} replans", "value": len(m["latency_ms_samples"])})
            rows.append(
                {"metric": f"{name} replan latency p95 ms", "value": m["latency_ms"]["p95_ms"]}
            )
        if "bare_plan_ms" in m:
            excess = m["latency_p95_minus_plan_p95_ms"]
            rows.append(
                {"metric": f"{name} bare plan p95 ms", "value": m["bare_plan_ms"]["p95_ms"]}
            )
            rows.append(
                {
                    "metric": f"{name} latency p95 - plan p95 ms",
                    "value": excess,
                    "goal": "<= 20",
                    "met": excess <= 20.0,
                }
            )
        jitter = m["jitter_p99_us"]
        row: Row = {"metric": f"{name} jitter p99 us", "value": jitter}
        if m["rate_hz"] == 200.0 and jitter is not None:
            row.update(goal="< 2000", met=jitter < 2000.0)
        rows.append(row)
        rows.append({"metric": f"{name} exit code", "value": m["code"]})
    return rows


HEADLINES: dict[str, Callable[[dict[str, Any]], list[Row]]] = {
    "bench_planner": _planner_rows,
    "bench_reference": _reference_rows,
    "bench_mpc": _mpc_rows,
    "bench_control_step": _control_rows,
    "bench_service": _service_rows,
}


def main(argv: list[str] | None = None) -> int:
    """Run the benchmarks, print the combined table, write ``DIR/summary.json``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/bench"))
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--only", nargs="+", choices=sorted(HEADLINES), default=None)
    args = parser.parse_args(argv)
    names = args.only or list(HEADLINES)
    runs: dict[str, Any] = {}
    table: list[Row] = []
    for name in names:
        argv_child = [sys.executable, str(HERE / f"{name}.py"), "--out", str(args.out)]
        if args.quick:
            argv_child += QUICK_ARGS[name]
        print(f"== {name}: {' '.join(argv_child[1:])}", flush=True)
        t0 = time.monotonic()
        code = subprocess.run(argv_child, check=False).returncode
        wall = time.monotonic() - t0
        entry: dict[str, Any] = {"exit_code": code, "wall_s": wall}
        result = args.out / f"{name}.json"
        if code == 0 and result.exists():
            rows = HEADLINES[name](json.loads(result.read_text(encoding="utf-8")))
            entry["headline"] = rows
            entry["json"] = str(result)
            table += [{"benchmark": name, **r} for r in rows]
        else:
            table.append({"benchmark": name, "metric": "exit code", "value": code})
        runs[name] = entry
    print()
    print(format_table(table, ["benchmark", "metric", "value", "goal", "met"]))
    path = write_json(
        args.out,
        "summary",
        {"date": time.strftime("%Y-%m-%d %H:%M:%S"), "quick": args.quick, "runs": runs},
    )
    print(f"wrote {path}")
    return 0 if all(r["exit_code"] == 0 for r in runs.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
