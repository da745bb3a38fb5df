"""Soak run (issue 6, not in CI): back-to-back real-time missions with random threats.

For ``--minutes`` (default 30) this process flies one mission after another, each the real
:class:`~mission_service.service.MissionService` against a fresh SITL stub (as in
``bench_service.py``) on a ``--size`` fractal terrain, with a random :class:`ThreatPolicy`:
every ``--threat-period-s`` a PUT on the path 8-25 m ahead (radius 2-5 m; 70 % with a TTL of
2-12 s) or, with probability 0.3, a DELETE of an active one. A mission already started when the
time is up is finished.

Reported per mission and in total: this process's resident memory (``VmRSS`` of
``/proc/self/status``, MB) before and after each mission, its growth over the run and over the
second half (a leak shows as steady growth after the first missions have warmed the caches),
loop overruns, MPC fallbacks, loop errors, replans (and late ones), no-path events, threats
accepted / expired / rejected, and failures (exit code != 0 or goal not reached).

Usage: ``python benchmarks/soak.py [--minutes 30] [--out DIR] [--size 100] [--seed 1]``.
"""

from __future__ import annotations

import argparse
import random
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _common import format_table, write_json
from bench_service import ThreatPolicy, fly_mission, mission_config, write_terrain


def rss_mb() -> float:
    """``VmRSS`` of this process from ``/proc/self/status``, in MB (KiB / 1024)."""
    for line in Path("/proc/self/status").read_text(encoding="ascii").splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


def _mission_row(k: int, run_summary: dict[str, Any], code: int, wall_s: float) -> dict[str, Any]:
    loop = run_summary.get("loop", {})
    status = run_summary.get("status", {})
    threats = status.get("threats", {})
    counters = status.get("counters", {})
    return {
        "mission": k,
        "code": code,
        "reached_goal": bool(run_summary.get("reached_goal")),
        "wall_s": round(wall_s, 1),
        "overruns": int(loop.get("overruns", 0)),
        "fallbacks": int(loop.get("fallbacks", 0)),
        "loop_errors": int(loop.get("errors", 0)),
        "jitter_p99_us": loop.get("jitter_us", {}).get("p99"),
        "replans": len(run_summary.get("replans", [])),
        "replans_late": int(counters.get("replans_late", 0)),
        "no_path": int(counters.get("no_path", 0)),
        "accepted": int(threats.get("accepted", 0)),
        "expired": int(threats.get("expired", 0)),
        "rejected": sum(int(v) for v in threats.get("rejected", {}).values()),
    }


def main(argv: list[str] | None = None) -> int:
    """Run the soak, print the table, write ``DIR/soak.json``; exit 1 if a mission failed."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--size", type=int, default=100)
    parser.add_argument("--leg-m", type=float, default=40.0)
    parser.add_argument("--rate-hz", type=float, default=50.0)
    parser.add_argument("--threat-period-s", type=float, default=2.0)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    rng = random.Random(args.seed)
    policy = ThreatPolicy(
        period_s=args.threat_period_s,
        ahead_m=(8.0, 25.0),
        radius_m=(2.0, 5.0),
        rng=rng,
        ttl_s=(2.0, 12.0),
        no_ttl_fraction=0.3,
        delete_fraction=0.3,
    )
    rss_start = rss_mb()
    rows: list[dict[str, Any]] = []
    t0 = time.monotonic()
    deadline = t0 + 60.0 * args.minutes
    with tempfile.TemporaryDirectory(prefix="soak_") as tmp:
        folder = Path(tmp)
        terrain = write_terrain(folder, args.size)
        k = 0
        while time.monotonic() < deadline:
            k += 1
            before = rss_mb()
            cfg = mission_config(terrain, args.size, args.leg_m, args.rate_hz)
            try:
                run = fly_mission(f"soak-{k}", cfg, folder / f"m{k}", policy)
                row = _mission_row(k, run.summary, run.code, run.wall_s)
            except Exception as err:  # a failed mission is a result of the soak, not its end
                row = {"mission": k, "code": -1, "reached_goal": False, "error": repr(err)}
            row["rss_before_mb"] = round(before, 1)
            row["rss_after_mb"] = round(rss_mb(), 1)
            rows.append(row)
            print(f"mission {k}: {row}", file=sys.stderr, flush=True)
    rss_end = rss_mb()
    failures = [r["mission"] for r in rows if r["code"] != 0 or not r["reached_goal"]]
    half = rows[len(rows) // 2 :]
    totals = {
        key: sum(int(r.get(key, 0)) for r in rows)
        for key in (
            "overruns",
            "fallbacks",
            "loop_errors",
            "replans",
            "replans_late",
            "no_path",
            "accepted",
            "expired",
            "rejected",
        )
    }
    payload = {
        "minutes": args.minutes,
        "wall_s": time.monotonic() - t0,
        "size": args.size,
        "rate_hz": args.rate_hz,
        "seed": args.seed,
        "missions": len(rows),
        "failures": failures,
        "rss_start_mb": rss_start,
        "rss_end_mb": rss_end,
        "rss_growth_mb": rss_end - rss_start,
        "rss_growth_second_half_mb": (
            half[-1]["rss_after_mb"] - half[0]["rss_before_mb"] if half else 0.0
        ),
        "totals": totals,
        "per_mission": rows,
    }
    columns = [
        "mission",
        "code",
        "reached_goal",
        "wall_s",
        "rss_before_mb",
        "rss_after_mb",
        "overruns",
        "fallbacks",
        "loop_errors",
        "replans",
        "replans_late",
        "no_path",
        "accepted",
        "expired",
    ]
    print(format_table(rows, columns))
    print(
        f"{len(rows)} missions in {payload['wall_s'] / 60:.1f} min, failures {failures}; "
        f"RSS {rss_start:.1f} -> {rss_end:.1f} MB ({payload['rss_growth_mb']:+.1f} MB, "
        f"second half {payload['rss_growth_second_half_mb']:+.1f} MB); totals {totals}"
    )
    if args.out is not None:
        print(f"wrote {write_json(args.out, 'soak', payload)}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
