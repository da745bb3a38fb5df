"""Fleet benchmark (issue 13 item 4): each vehicle's control step, loop jitter and replan
latency with N vehicles on one loopback Zenoh network, beside one vehicle alone, in one run.

Each size N (default 1, 3, 5) is :func:`mission_service.fleet_demo.fly_fleet`: N SITL stubs and N
services (``mission-service run``, each its own process), crossing missions through the bundled
terrain's centre, one threat crossing at 1 m/s; N = 1 is the same first vehicle flying alone (its
baseline: same mission, same threat, same machine, same run). So that every vehicle replans on
threats whatever N, a :class:`Prober` (a thread on the demo's session) PUTs a static probe threat
``--probe-ahead-m`` ahead of each tracking vehicle on its published plan every
``--probe-period-s``, ``--probe-radius-m``, with a TTL of half the period.

Per vehicle, from its ``summary.json``: ``loop.step_us`` (the director's step: median, p99),
``loop.step_cpu_us`` (the CPU time the control thread spent in that step: the step's own cost,
without the waits for a core that 2N real-time processes on a small machine add),
``loop.jitter_us.p99`` (lateness of a tick past its deadline), ``replans[].latency_ms`` (report
received -> first setpoint on the new plan; threat and deconflict replans), ``plans[].cpu_ms``
(the planner process's CPU time per plan: what a plan costs, whatever the wait for a core). A
:class:`~_common.SleepProbe` (a process that only sleeps to 50 Hz deadlines) runs beside each size:
the jitter the machine itself imposes.

Goal (issue 13): with 5 vehicles, no vehicle's median control step and no vehicle's median replan
latency is more than twice the lone vehicle's.

Every flight is kept in ``DIR/bench_fleet_flights/n<N>/uav<k>/`` (config, logs, summary).

Usage: ``python benchmarks/bench_fleet.py [--out DIR] [--sizes 1 3 5]``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from _common import SleepProbe, format_table, stats_ms, write_json
from bench_service import point_ahead

from mission_service.fleet_demo import PREFIX, Vehicle, fly_fleet

RATE_HZ = 50.0
"""``[mpc] rate_hz`` of the demo's vehicles (the default)."""


class Prober:
    """Static probe threats ahead of every tracking vehicle (module docstring)."""

    def __init__(
        self,
        session: zenoh.Session,
        vehicles: list[Vehicle],
        period_s: float,
        ahead_m: float,
        radius_m: float,
    ) -> None:
        self.period_s, self.ahead_m, self.radius_m = period_s, ahead_m, radius_m
        self.sent = 0
        self._session = session
        self._plans: dict[str, np.ndarray] = {}
        self._states: dict[str, dict[str, Any]] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._ids = [v.vehicle_id for v in vehicles]
        self._subs = [
            session.declare_subscriber(f"{PREFIX}/vehicles/*/plan", self._on_plan),
            session.declare_subscriber(f"{PREFIX}/vehicles/*/state", self._on_state),
        ]
        self._thread = threading.Thread(target=self._run, name="prober", daemon=True)
        self._thread.start()

    def _on_plan(self, sample: zenoh.Sample) -> None:
        vid = str(sample.key_expr).split("/")[-2]
        doc = json.loads(sample.payload.to_bytes())
        with self._lock:
            self._plans[vid] = np.asarray(doc["waypoints"], dtype=np.float64)

    def _on_state(self, sample: zenoh.Sample) -> None:
        vid = str(sample.key_expr).split("/")[-2]
        with self._lock:
            self._states[vid] = json.loads(sample.payload.to_bytes())

    def _run(self) -> None:
        k = 0
        while not self._stop.wait(self.period_s):
            k += 1
            for vid in self._ids:
                with self._lock:
                    plan, state = self._plans.get(vid), self._states.get(vid)
                if plan is None or state is None or state.get("phase") != "track":
                    continue
                ahead = point_ahead(plan, np.asarray(state["position_m"][:2]), self.ahead_m)
                if ahead is None or ahead[2] < 2.0 * self.radius_m + 4.0:
                    continue  # not over the goal
                tid = f"probe-{vid}-{k}"
                report = {
                    "id": tid,
                    "x": ahead[0],
                    "y": ahead[1],
                    "radius_m": self.radius_m,
                    "ttl_s": self.period_s / 2.0,
                }
                self._session.put(f"{PREFIX}/threats/{tid}", json.dumps(report).encode())
                self.sent += 1

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        for sub in self._subs:
            sub.undeclare()  # type: ignore[no-untyped-call]


def vehicle_result(folder: Path, vid: str, priority: int) -> dict[str, Any]:
    """One vehicle's numbers from its ``summary.json`` (absent: ``completed`` False)."""
    path = folder / "summary.json"
    if not path.is_file():
        return {"vehicle": vid, "priority": priority, "completed": False}
    s = json.loads(path.read_text(encoding="utf-8"))
    loop = s["loop"]
    latencies = [float(r["latency_ms"]) for r in s.get("replans", []) if r.get("latency_ms")]
    plan_cpu = [float(p["cpu_ms"]) for p in s.get("plans", []) if p.get("cpu_ms")]
    ended = [e for e in s.get("events", []) if e.get("type") == "mission_ended"]
    out: dict[str, Any] = {
        "vehicle": vid,
        "priority": priority,
        "completed": bool(s.get("reached_goal")),
        "ended": ended[-1].get("reason") if ended else None,
        "ticks": loop["ticks"],
        "overruns": loop["overruns"],
        "step_ms": {"median": loop["step_us"]["median"] / 1e3, "p99": loop["step_us"]["p99"] / 1e3},
        "step_cpu_ms": {
            "median": loop["step_cpu_us"]["median"] / 1e3,
            "p99": loop["step_cpu_us"]["p99"] / 1e3,
        },
        "jitter_p99_ms": loop["jitter_us"]["p99"] / 1e3,
        "latency_ms_samples": latencies,
        "plan_cpu_ms_median": float(np.median(plan_cpu)) if plan_cpu else math.nan,
    }
    if latencies:
        out["latency_ms"] = stats_ms(latencies).as_dict()
    return out


def fly_size(n: int, root: Path, args: argparse.Namespace) -> dict[str, Any]:
    """One size: the fleet, the prober and the sleep probe; the vehicles' numbers."""
    probers: list[Prober] = []

    def hook(session: zenoh.Session, vehicles: list[Vehicle]) -> Callable[[], None]:
        probers.append(
            Prober(session, vehicles, args.probe_period_s, args.probe_ahead_m, args.probe_radius_m)
        )
        return probers[0].stop

    with SleepProbe(RATE_HZ) as probe:
        run = fly_fleet(root / f"n{n}", n, hook)
    vehicles = [vehicle_result(v.folder, v.vehicle_id, v.priority) for v in run.vehicles]
    return {
        "n": n,
        "wall_s": run.wall_s,
        "in_time": run.in_time,
        "probes_sent": probers[0].sent if probers else 0,
        "sleep_probe": probe.result,
        "vehicles": vehicles,
    }


def _median_of(entries: list[dict[str, Any]], key: str, field: str) -> float:
    values = [e[key][field] for e in entries if key in e]
    return float(np.median(values)) if values else math.nan


def _row(size: dict[str, Any], v: dict[str, Any]) -> dict[str, object]:
    lat = v.get("latency_ms", {})
    probe = size["sleep_probe"] or {}
    return {
        "N": size["n"],
        "vehicle": v["vehicle"],
        "prio": v["priority"],
        "done": v["completed"],
        "step_med_ms": v.get("step_ms", {}).get("median", math.nan),
        "step_p99_ms": v.get("step_ms", {}).get("p99", math.nan),
        "cpu_med_ms": v.get("step_cpu_ms", {}).get("median", math.nan),
        "jitter_p99_ms": v.get("jitter_p99_ms", math.nan),
        "sleep_p99_ms": (probe.get("p99_us") or math.nan) / 1e3,
        "replans": len(v.get("latency_ms_samples", [])),
        "lat_med_ms": lat.get("median_ms", math.nan),
        "lat_p95_ms": lat.get("p95_ms", math.nan),
        "plan_cpu_ms": v.get("plan_cpu_ms_median", math.nan),
    }


def goals(sizes: list[dict[str, Any]]) -> dict[str, Any]:
    """Each size's worst vehicle against the lone vehicle: step and replan latency medians."""
    alone = next((s for s in sizes if s["n"] == 1), None)
    if alone is None:
        return {}
    base_step = _median_of(alone["vehicles"], "step_ms", "median")
    base_cpu = _median_of(alone["vehicles"], "step_cpu_ms", "median")
    base_lat = _median_of(alone["vehicles"], "latency_ms", "median_ms")
    base_plan_cpu = float(
        np.median([v.get("plan_cpu_ms_median", math.nan) for v in alone["vehicles"]])
    )
    out: dict[str, Any] = {
        "alone_step_med_ms": base_step,
        "alone_step_cpu_med_ms": base_cpu,
        "alone_lat_med_ms": base_lat,
    }
    for s in sizes:
        if s["n"] == 1:
            continue
        steps = [v["step_ms"]["median"] for v in s["vehicles"] if "step_ms" in v]
        cpus = [v["step_cpu_ms"]["median"] for v in s["vehicles"] if "step_cpu_ms" in v]
        lats = [v["latency_ms"]["median_ms"] for v in s["vehicles"] if "latency_ms" in v]
        plan_cpus = [v.get("plan_cpu_ms_median", math.nan) for v in s["vehicles"]]
        step_ratio = max(steps) / base_step if steps else math.nan
        cpu_ratio = max(cpus) / base_cpu if cpus else math.nan
        lat_ratio = max(lats) / base_lat if lats else math.nan
        out[f"n{s['n']}"] = {
            "worst_step_over_alone": step_ratio,
            "worst_step_cpu_over_alone": cpu_ratio,
            "worst_latency_over_alone": lat_ratio,
            "worst_plan_cpu_over_alone": float(np.nanmax(plan_cpus)) / base_plan_cpu,
            "all_completed": all(v["completed"] for v in s["vehicles"]),
            "met": bool(step_ratio <= 2.0 and lat_ratio <= 2.0),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/bench")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 3, 5])
    parser.add_argument("--probe-period-s", type=float, default=4.0)
    parser.add_argument("--probe-ahead-m", type=float, default=7.0)
    parser.add_argument("--probe-radius-m", type=float, default=1.5)
    args = parser.parse_args(argv)
    sizes: list[dict[str, Any]] = []
    flights = Path(args.out) / "bench_fleet_flights"
    for n in args.sizes:
        print(f"== {n} vehicle(s)", flush=True)
        sizes.append(fly_size(n, flights, args))
    rows = [_row(s, v) for s in sizes for v in s["vehicles"]]
    print(format_table(rows))
    for s in sizes:
        for v in s["vehicles"]:
            if not v["completed"]:
                print(f"N={s['n']} {v['vehicle']} did not complete: {v.get('ended')}")
    result = goals(sizes)
    for key, g in result.items():
        if isinstance(g, dict):
            print(
                f"{key}: worst step {g['worst_step_over_alone']:.2f}x alone (its CPU time "
                f"{g['worst_step_cpu_over_alone']:.2f}x), worst replan latency "
                f"{g['worst_latency_over_alone']:.2f}x alone (the planner's CPU per plan "
                f"{g['worst_plan_cpu_over_alone']:.2f}x), "
                f"all completed {g['all_completed']}, "
                f"goal (<= 2x) {'met' if g['met'] else 'MISSED'}"
            )
    walls = ", ".join(f"N={s['n']} {s['wall_s']:.0f} s" for s in sizes)
    print(f"wall: {walls}")
    path = write_json(Path(args.out), "bench_fleet", {"sizes": sizes, "goals": result})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
