"""Service benchmark (issue 5): replan latency and control-loop jitter of the real daemon.

Each mission is the real :class:`mission_service.service.MissionService` (this process) flying the
SITL stub (a child process, MAVLink over loopback UDP) on a fractal terrain
(``core.terrain_gen.fractal_terrain(size, seed=7)``, 1 m cells, saved as ``.npz`` in a temporary
folder), from ``c - leg/2`` to ``c + leg/2`` on both axes (``c`` the terrain's centre), alpha 2,
2 m/s, in real time. While it tracks, a :class:`ThreatDriver` (a separate Zenoh session in this
process, connected to the service's loopback endpoint) PUTs a threat on the planned path
``--ahead-m`` ahead of the vehicle every ``--threat-period-s`` (alternating between two distances
ahead), and DELETEs it half a period later, so every half period one report changes the no-fly set.

Per mission (all from the service's ``summary.json`` unless said otherwise):

* ``latency_ms``: ``replans[].latency_ms``, report received -> first setpoint flown on the new
  plan (the service measures it);
* ``plan_ms`` (bare): ``GridPlanner.plan`` in this process, after the mission, on the same
  terrain, with the zones that were active (threat radius + ``threat_margin_m``) and the start
  each replan used (its first waypoint), ``start_snap="nearest_valid"``, median of 3 per replan;
  ``worker_ms``: the planner worker's own ``plan_ms + build_ms`` (search + reference build);
* ``jitter_us``: ``loop.jitter_us.p99`` (lateness of a tick past its deadline) and
  ``loop.period_us`` (median, p99); and, from the flight log, the p99 of ``|period - 1/rate|``
  over the ticks inside a replan (a change of the no-fly set -> the service's next ``replanned``
  event) and outside, to split "replanning or not" within one mission.

Goals: replan latency p95 <= bare plan p95 + 20 ms; jitter p99 < 2 ms at 200 Hz, replanning or
not. Missions without threats give the "not replanning" jitter on the same terrain.

Usage: ``python benchmarks/bench_service.py [--out DIR] [--quick]``.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import random
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from _common import SleepProbe, format_table, stats_ms, write_json

from mission_service.adapters.flight_log import read_flight_log
from mission_service.adapters.zenoh_bus import zenoh_config
from mission_service.config import Config, config_from_mapping
from mission_service.core.grid_planner import GridPlanner
from mission_service.core.terrain_gen import fractal_terrain
from mission_service.demo import demo_config, free_port, start_stub, stop_process
from mission_service.mission_setup import load_mission
from mission_service.service import MissionService
from mission_service.types import NoFlyZone

SEED = 7
MISSION_TIMEOUT_S = 240.0
CHANGE_EVENTS = ("threat", "threat_removed", "threat_expired")
GOAL_KEEP_OUT_M = 8.0
"""No threat is put where its disk would come closer than this to the goal (path end)."""


def write_terrain(folder: Path, size: int, seed: int = SEED) -> Path:
    """``fractal_terrain(size, seed)`` as ``folder/terrain_{size}.npz`` (heights, 1 m cells)."""
    path = folder / f"terrain_{size}.npz"
    if not path.exists():
        terrain = fractal_terrain(size, seed)
        np.savez(path, heights=terrain.heights_m, dx=terrain.dx_m, dy=terrain.dy_m)
    return path


def mission_config(terrain: Path, size: int, leg_m: float, rate_hz: float) -> Config:
    """The demo's config on ``terrain``, fresh loopback ports, a diagonal leg, ``rate_hz``."""
    c = (size - 1) / 2.0
    lo, hi = c - leg_m / 2.0, c + leg_m / 2.0
    base = demo_config(
        free_port(),
        free_port(socket.SOCK_STREAM),
        terrain=str(terrain),
        start=[lo, lo],
        goal=[hi, hi],
    )
    data = base.model_dump(mode="json")
    data["mpc"]["rate_hz"] = rate_hz
    return config_from_mapping(data)


# -- threats ---------------------------------------------------------------------------------


def point_ahead(
    waypoints: np.ndarray, position_xy: np.ndarray, ahead_m: float
) -> tuple[float, float, float] | None:
    """The polyline point ``ahead_m`` of arc length past the vertex nearest ``position_xy``, and
    the arc length left from there to the end; None past the end."""
    xy = np.asarray(waypoints, dtype=np.float64)[:, :2]
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    k = int(np.argmin(np.hypot(xy[:, 0] - position_xy[0], xy[:, 1] - position_xy[1])))
    target = s[k] + ahead_m
    if target >= s[-1]:
        return None
    x = float(np.interp(target, s, xy[:, 0]))
    y = float(np.interp(target, s, xy[:, 1]))
    return x, y, float(s[-1] - target)


@dataclass(frozen=True)
class ThreatPolicy:
    """How a :class:`ThreatDriver` picks its reports.

    ``rng`` None: deterministic, PUT then DELETE alternately every ``period_s / 2``, the PUTs at
    ``ahead_m[0]`` and ``ahead_m[1]`` ahead in turn, radius ``radius_m[0]``, no TTL. With ``rng``:
    every ``period_s`` either a DELETE of a random active threat (probability
    ``delete_fraction``) or a PUT at a uniform distance in ``ahead_m``, radius in ``radius_m``,
    TTL uniform in ``ttl_s`` (None: no TTL; ``no_ttl_fraction`` of the PUTs carry none).
    """

    period_s: float = 3.0
    ahead_m: tuple[float, float] = (15.0, 22.0)
    radius_m: tuple[float, float] = (3.0, 3.0)
    rng: random.Random | None = None
    ttl_s: tuple[float, float] | None = None
    no_ttl_fraction: float = 0.3
    delete_fraction: float = 0.0
    max_reports: int | None = 12
    """Reports per mission (None: no cap); a report every 1.5 s slows the vehicle to a crawl."""


@dataclass(frozen=True)
class Change:
    """One report this driver sent: mission time, kind, id, and the zones active after it."""

    t_s: float
    kind: str
    threat_id: str
    zones: tuple[NoFlyZone, ...]


@dataclass
class _Active:
    x_m: float
    y_m: float
    radius_m: float
    expires_s: float | None


class ThreatDriver:
    """A thread with its own Zenoh session that reports threats on the path ahead of the vehicle
    while the service tracks (``service.loop`` state and ``service.plans[-1]``, read in-process).
    """

    def __init__(self, service: MissionService, policy: ThreatPolicy) -> None:
        self.service = service
        self.policy = policy
        cfg = service.cfg
        self._margin_m = cfg.mission.threat_margin_m
        self._prefix = f"{cfg.zenoh.prefix}/threats"
        self.changes: list[Change] = []
        self._active: dict[str, _Active] = {}
        self._count = 0
        self._session = zenoh.open(zenoh_config("peer", (), cfg.zenoh.listen))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="threat-driver", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10.0)
        self._session.close()  # type: ignore[no-untyped-call]

    def _tracking(self) -> bool:
        last = self.service.last
        return (
            last is not None
            and last.status.state == "track"
            and not last.status.blocked
            and last.status.position_m is not None
            and bool(self.service.plans)
        )

    def _run(self) -> None:
        p = self.policy
        step_s = p.period_s if p.rng is not None else p.period_s / 2.0
        while not self._stop.wait(step_s):
            self._expire()
            cap = self.policy.max_reports
            if self._tracking() and (cap is None or len(self.changes) < cap):
                self._act()

    def _expire(self) -> None:
        now = self.service.now()
        for tid in [t for t, a in self._active.items() if a.expires_s is not None]:
            expires = self._active[tid].expires_s
            if expires is not None and expires <= now:
                del self._active[tid]
                self._record("expire", tid)

    def _act(self) -> None:
        p = self.policy
        if p.rng is None:
            if self._active:
                self._delete(next(iter(self._active)))
            else:
                self._put(p.ahead_m[self._count % 2], p.radius_m[0], None)
            return
        if self._active and p.rng.random() < p.delete_fraction:
            self._delete(p.rng.choice(sorted(self._active)))
            return
        ttl = None
        if p.ttl_s is not None and p.rng.random() >= p.no_ttl_fraction:
            ttl = p.rng.uniform(*p.ttl_s)
        self._put(p.rng.uniform(*p.ahead_m), p.rng.uniform(*p.radius_m), ttl)

    def _put(self, ahead_m: float, radius_m: float, ttl_s: float | None) -> None:
        last = self.service.last
        assert last is not None and last.status.position_m is not None
        where = point_ahead(
            np.asarray(self.service.plans[-1]["waypoints"]),
            np.asarray(last.status.position_m[:2]),
            ahead_m,
        )
        if where is None or where[2] < radius_m + self._margin_m + GOAL_KEEP_OUT_M:
            return
        x, y, _ = where
        self._count += 1
        tid = f"bench-{self._count}"
        report: dict[str, Any] = {"id": tid, "x": x, "y": y, "radius_m": radius_m}
        if ttl_s is not None:
            report["ttl_s"] = ttl_s
        now = self.service.now()
        self._active[tid] = _Active(x, y, radius_m, None if ttl_s is None else now + ttl_s)
        self._session.put(f"{self._prefix}/{tid}", json.dumps(report).encode())
        self._record("put", tid)

    def _delete(self, tid: str) -> None:
        del self._active[tid]
        self._session.delete(f"{self._prefix}/{tid}")
        self._record("delete", tid)

    def _record(self, kind: str, tid: str) -> None:
        zones = tuple(
            NoFlyZone(a.x_m, a.y_m, a.radius_m + self._margin_m) for a in self._active.values()
        )
        self.changes.append(Change(self.service.now(), kind, tid, zones))


# -- one mission -----------------------------------------------------------------------------


@dataclass
class MissionRun:
    """What one mission left: exit code, summary, the driver's reports, wall time, stub tail."""

    name: str
    cfg: Config
    out_dir: Path
    code: int
    summary: dict[str, Any]
    changes: list[Change]
    wall_s: float
    stub_stderr: list[str] = field(default_factory=list)
    baseline: dict[str, Any] = field(default_factory=dict)
    """The :class:`SleepProbe` beside the mission: the machine's own wake-up lateness."""


@contextmanager
def _stub(cfg: Config) -> Iterator[collections.deque[str]]:
    """The SITL stub, its stderr drained into a short tail (a full pipe would block it)."""
    proc = start_stub(cfg)
    tail: collections.deque[str] = collections.deque(maxlen=20)

    def drain() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            tail.append(line.decode(errors="replace").rstrip())

    reader = threading.Thread(target=drain, name="stub-stderr", daemon=True)
    reader.start()
    try:
        yield tail
    finally:
        stop_process(proc)
        reader.join(timeout=5.0)
        if proc.stderr is not None:
            proc.stderr.close()


def fly_mission(name: str, cfg: Config, out_dir: Path, policy: ThreatPolicy | None) -> MissionRun:
    """One whole mission in real time; threats from ``policy`` (None: none)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    service = MissionService(load_mission(cfg), out_dir)
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(service.run()), name="service")
    driver: ThreatDriver | None = None
    t0 = time.monotonic()
    probe = SleepProbe(cfg.mpc.rate_hz)
    with _stub(cfg) as tail, probe:
        thread.start()
        try:
            if policy is not None:
                deadline = time.monotonic() + 60.0
                while (service.bus is None or not service.bus.started) and thread.is_alive():
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"{name}: the service's bus did not start")
                    time.sleep(0.05)
                if thread.is_alive():
                    driver = ThreatDriver(service, policy)
                    driver.start()
            thread.join(MISSION_TIMEOUT_S)
        finally:
            if thread.is_alive():
                service.request_stop()
                thread.join(30.0)
            if driver is not None:
                driver.stop()
    summary = json.loads((out_dir / "summary.json").read_text(encoding="utf-8"))
    code = result[0] if result else -1
    return MissionRun(
        name,
        cfg,
        out_dir,
        code,
        summary,
        driver.changes if driver else [],
        time.monotonic() - t0,
        list(tail),
        probe.result,
    )


# -- analysis --------------------------------------------------------------------------------


def zones_at(changes: Sequence[Change], t_s: float) -> tuple[NoFlyZone, ...]:
    """The zones active after the driver's last report sent before ``t_s``."""
    before = [c for c in changes if c.t_s <= t_s]
    return before[-1].zones if before else ()


def bare_plan_ms(run: MissionRun, planner: GridPlanner, repeats: int = 3) -> list[float]:
    """Per replan of the mission: the median time of ``GridPlanner.plan`` (same start, goal,
    zones and clearance as the replan) in this process, ms."""
    goal = run.cfg.mission.goal
    assert goal is not None, "the benchmark's missions have a goal"
    clearance = run.cfg.mission.clearance_m
    out = []
    for plan in run.summary["plans"]:
        if plan["reason"] != "threat":
            continue
        start = (float(plan["waypoints"][0][0]), float(plan["waypoints"][0][1]))
        zones = zones_at(run.changes, float(plan["t"]))
        samples = []
        for _ in range(repeats):
            tic = time.perf_counter()
            planner.plan(
                start, goal, no_fly=zones, clearance_m=clearance, start_snap="nearest_valid"
            )
            samples.append((time.perf_counter() - tic) * 1e3)
        out.append(float(np.median(samples)))
    return out


def replan_windows(summary: dict[str, Any]) -> list[tuple[float, float]]:
    """(change, next ``replanned`` event) intervals of mission time, from the summary's events."""
    events = summary.get("events", [])
    done = [float(e["t"]) for e in events if e["type"] == "replanned"]
    windows = []
    for e in events:
        if e["type"] in CHANGE_EVENTS:
            t = float(e["t"])
            end = next((d for d in done if d >= t), None)
            if end is not None:
                windows.append((t, end))
    return windows


def period_deviation_split(run: MissionRun) -> dict[str, Any]:
    """p99 of ``|period - 1/rate|`` (us) from the flight log, inside and outside replans."""
    log_path = run.out_dir / "flight.csv"
    if not log_path.exists():  # the service ended before flying
        return {"ticks_in_replans": 0, "ticks_outside": 0, "gaps": 0}
    t = np.array([r.t for r in read_flight_log(log_path)])
    nominal = 1.0 / run.cfg.mpc.rate_hz
    dt = np.diff(t)
    keep = dt < 1.5 * nominal  # a gap (not flying, or an overrun) is not a period of the loop
    dev_us = np.abs(dt - nominal) * 1e6
    mid = t[1:]
    inside = np.zeros(mid.shape, dtype=bool)
    for a, b in replan_windows(run.summary):
        inside |= (mid >= a) & (mid <= b)

    def p99(mask: np.ndarray) -> float | None:
        sel = dev_us[mask & keep]
        return float(np.percentile(sel, 99)) if sel.size else None

    return {
        "ticks_in_replans": int(np.sum(inside & keep)),
        "ticks_outside": int(np.sum(~inside & keep)),
        "gaps": int(np.sum(~keep)),
        "period_dev_p99_us_in_replans": p99(inside),
        "period_dev_p99_us_outside": p99(~inside),
        "period_dev_p99_us_all": p99(np.ones_like(keep)),
    }


def mission_result(run: MissionRun, planner: GridPlanner | None) -> dict[str, Any]:
    """The JSON entry of one mission."""
    s = run.summary
    loop = s.get("loop", {})
    entry: dict[str, Any] = {
        "name": run.name,
        "code": run.code,
        "wall_s": run.wall_s,
        "rate_hz": run.cfg.mpc.rate_hz,
        "reached_goal": s.get("reached_goal"),
        "reports_sent": len(run.changes),
        "loop": loop,
        "jitter_p99_us": loop.get("jitter_us", {}).get("p99"),
        "baseline_jitter_p99_us": run.baseline.get("p99_us"),
        "baseline_jitter_max_us": run.baseline.get("max_us"),
        "period_median_us": loop.get("period_us", {}).get("median"),
        "period_p99_us": loop.get("period_us", {}).get("p99"),
        "replans_late": s.get("status", {}).get("counters", {}).get("replans_late"),
        "no_path": s.get("status", {}).get("counters", {}).get("no_path"),
        "log_split": period_deviation_split(run),
    }
    latencies = [float(r["latency_ms"]) for r in s.get("replans", [])]
    entry["latency_ms_samples"] = latencies
    if latencies:
        entry["latency_ms"] = stats_ms(latencies).as_dict()
    worker = [
        float(p["plan_ms"]) + float(p["build_ms"])
        for p in s.get("plans", [])
        if p["reason"] == "threat" and "plan_ms" in p
    ]
    if worker:
        entry["worker_ms"] = stats_ms(worker).as_dict()
        entry["worker_plan_ms"] = stats_ms(
            [float(p["plan_ms"]) for p in s["plans"] if p["reason"] == "threat"]
        ).as_dict()
    if planner is not None and latencies:
        bare = bare_plan_ms(run, planner)
        if bare:
            entry["bare_plan_ms"] = stats_ms(bare).as_dict()
            entry["latency_p95_minus_plan_p95_ms"] = (
                entry["latency_ms"]["p95_ms"] - entry["bare_plan_ms"]["p95_ms"]
            )
    if run.code != 0:
        entry["stub_stderr_tail"] = run.stub_stderr
    return entry


# -- the benchmark ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Spec:
    """One mission of the benchmark."""

    size: int
    rate_hz: float
    threats: bool

    @property
    def name(self) -> str:
        return f"{self.size}_{self.rate_hz:g}hz_{'threats' if self.threats else 'quiet'}"


FULL = (
    Spec(1024, 200.0, False),
    Spec(1024, 200.0, True),
    Spec(100, 50.0, True),
    Spec(1024, 50.0, True),
    Spec(1024, 50.0, False),
)
QUICK = (Spec(100, 200.0, False), Spec(100, 200.0, True))
LEG_M = {100: 50.0, 1024: 60.0}
"""The diagonal span per terrain size: an ~85 m path on both (alpha 2 detours on the 100)."""


def _row(e: dict[str, Any]) -> dict[str, object]:
    def ms(key: str, f: str) -> object:
        return e[key][f] if key in e else "-"

    split = e["log_split"]
    return {
        "mission": e["name"],
        "code": e["code"],
        "replans": len(e["latency_ms_samples"]),
        "lat_med_ms": ms("latency_ms", "median_ms"),
        "lat_p95_ms": ms("latency_ms", "p95_ms"),
        "plan_med_ms": ms("bare_plan_ms", "median_ms"),
        "plan_p95_ms": ms("bare_plan_ms", "p95_ms"),
        "worker_p95_ms": ms("worker_ms", "p95_ms"),
        "lat-plan_p95": e.get("latency_p95_minus_plan_p95_ms", "-"),
        "jit_p99_us": e["jitter_p99_us"],
        "base_p99_us": e["baseline_jitter_p99_us"],
        "per_med_us": e["period_median_us"],
        "per_p99_us": e["period_p99_us"],
        "dev_in_us": split.get("period_dev_p99_us_in_replans") or "-",
        "dev_out_us": split.get("period_dev_p99_us_outside") or "-",
        "overruns": e["loop"].get("overruns", "-"),
    }


def _goals(entries: list[dict[str, Any]]) -> dict[str, Any]:
    lat = {
        e["name"]: e["latency_p95_minus_plan_p95_ms"] <= 20.0
        for e in entries
        if "latency_p95_minus_plan_p95_ms" in e
    }
    jit = {
        e["name"]: e["jitter_p99_us"] < 2000.0
        for e in entries
        if e["rate_hz"] == 200.0 and e["jitter_p99_us"] is not None
    }
    return {"replan_latency_p95_le_plan_p95_plus_20ms": lat, "jitter_p99_lt_2ms_at_200hz": jit}


def main(argv: list[str] | None = None) -> int:
    """Fly the missions, print the table, write ``DIR/bench_service.json``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--quick", action="store_true", help="100 x 100 only, two missions")
    parser.add_argument("--leg-m", type=float, default=None, help="x and y span (see LEG_M)")
    parser.add_argument("--threat-period-s", type=float, default=3.0)
    args = parser.parse_args(argv)
    specs = QUICK if args.quick else FULL
    policy = ThreatPolicy(period_s=args.threat_period_s)
    entries = []
    t_start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="bench_service_") as tmp:
        folder = Path(tmp)
        planners: dict[int, GridPlanner] = {}
        for spec in specs:
            terrain_path = write_terrain(folder, spec.size)
            leg = args.leg_m if args.leg_m is not None else LEG_M[spec.size]
            cfg = mission_config(terrain_path, spec.size, leg, spec.rate_hz)
            print(f"mission {spec.name} ...", file=sys.stderr, flush=True)
            run = fly_mission(spec.name, cfg, folder / spec.name, policy if spec.threats else None)
            planner = None
            if spec.threats:
                if spec.size not in planners:
                    setup = load_mission(cfg)
                    planners[spec.size] = GridPlanner(setup.terrain, cfg.mission.alpha)
                planner = planners[spec.size]
            entry = mission_result(run, planner)
            entry["size"] = spec.size
            entry["leg_m"] = leg
            entries.append(entry)
            print(
                f"  code {run.code}, {run.wall_s:.0f} s, {len(entry['latency_ms_samples'])} "
                "replans",
                file=sys.stderr,
                flush=True,
            )
    payload = {
        "threat_period_s": args.threat_period_s,
        "seed": SEED,
        "wall_s": time.monotonic() - t_start,
        "missions": entries,
        "goals": _goals(entries),
    }
    print(format_table([_row(e) for e in entries]))
    print(f"goals: {json.dumps(payload['goals'])}")
    if args.out is not None:
        print(f"wrote {write_json(args.out, 'bench_service', payload)}")
    return (
        0
        if all(e["code"] == 0 for e in entries)
        and all(math.isfinite(e["jitter_p99_us"] or math.nan) for e in entries)
        else 1
    )


if __name__ == "__main__":
    sys.exit(main())
