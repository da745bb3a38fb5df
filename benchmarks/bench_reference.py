"""Reference benchmark: build time (first plan and replan), window time, flown speed and height,
each beside the same measurement of the baseline reference in the same run.

The baseline is ``mission_service/core/reference.py`` as of ``--baseline-rev`` (default: the
commit the reference rework started from), read with ``git show`` and imported beside the current
module, so both build from the same path, terrain, limits and initial state. Missions:

* ``bundled``: the bundled 50 x 50 arena, alpha 2, (5, 5) -> (45, 45), limits from
  ``configs/default.toml`` at 2 and 5 m/s;
* ``fractal N``: ``fractal_terrain(N, seed=7)``, 1 m cells, from 10 % to 90 % of the diagonal,
  default limits at 2 m/s (``--fractal-sizes``, default 1024).

Per mission, timed round-robin (``time_interleaved``) so that load drift hits all alike:

* ``plan``: ``RoutePlanner.plan`` (the bare search, what a replan cannot avoid);
* ``build`` / ``baseline build``: the reference for that path from rest;
* ``replan`` / ``baseline replan``: a replan as the daemon makes it: at 40 % of the flight, a
  no-fly disk (radius 3 m) on the path 10 m ahead, the plan from the node nearest the reference
  state (``from_vehicle``), the reference built from that state (``initial=(p, v, a)``);
* ``window`` / ``baseline window``: ``Trajectory.window(t, 0.1, 5, 0.3)`` (the control tick's
  Np + 1 = 6 rows), per call, at times spread over the flight.

On the bundled mission it also flies ``simulate --model ideal`` (``run_offline``) with each
reference (the baseline by swapping ``core.route.build_trajectory``) and reports the median 3-D
speed over the track phase against the asked one and the mean height above the terrain; then
again with a 3 m threat on the path 4 s into the track (one replan): the track time and the
speed just before the replan's switch beside its least value over the 2 s after it.

Usage: ``python benchmarks/bench_reference.py [--out DIR] [--repeats N] [--fractal-sizes 1024]
[--baseline-rev REV] [--no-flights]``.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from _common import format_table, time_interleaved, write_json

import mission_service.core.route as route_module
from mission_service.config import load_config
from mission_service.core import reference
from mission_service.core.route import RoutePlanner, RouteSettings
from mission_service.core.terrain import Terrain
from mission_service.core.terrain_gen import fractal_terrain
from mission_service.mission_setup import load_mission
from mission_service.simulate import ScriptedThreat, run_offline
from mission_service.types import NoFlyZone, PlannedPath

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "default.toml"
BASELINE_REV = "dad0e221a51ea1eb22795db1c1c323494fb94fb2"
"""The main branch when the reference rework started."""
SEED = 7
ZONE_RADIUS_M = 3.0
WINDOW_CALLS = 3000


def load_baseline(rev: str) -> ModuleType | None:
    """The reference module as of ``rev`` (None when git or the revision is missing)."""
    try:
        source = subprocess.run(
            ["git", "-C", str(ROOT), "show", f"{rev}:mission_service/core/reference.py"],
            check=True,
            capture_output=True,
            text=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        print(f"no baseline: {exc}", file=sys.stderr)
        return None
    folder = Path(tempfile.mkdtemp(prefix="bench_reference_"))
    path = folder / "reference_baseline.py"
    path.write_text(source, encoding="utf-8")
    spec = importlib.util.spec_from_file_location("reference_baseline", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["reference_baseline"] = module
    spec.loader.exec_module(module)
    return module


def _zone_ahead(path: PlannedPath, p0: np.ndarray) -> NoFlyZone:
    """A disk on the path's node 10 m (along the path) past the node nearest ``p0``."""
    wp = path.waypoints_m[:, :2]
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(wp, axis=0).T))])
    near = int(np.argmin(np.hypot(*(wp - p0[:2]).T)))
    k = int(np.searchsorted(arc, arc[near] + 10.0))
    x, y = wp[min(k, len(wp) - 2)]
    return NoFlyZone(float(x), float(y), ZONE_RADIUS_M)


def _median_us(fn: Callable[[float], object], ts: np.ndarray) -> float:
    samples = []
    for t in ts:
        t0 = time.perf_counter()
        fn(float(t))
        samples.append((time.perf_counter() - t0) * 1e6)
    return float(np.median(samples))


def _reference_shape(traj: Any, terrain: Terrain, speed: float) -> dict[str, float]:
    """The reference's own median 3-D speed over its flight and mean height above terrain."""
    ts = np.arange(traj.t0_s, traj.t_end_s, 0.02)
    p, v, _, _ = traj.sample_many(ts)
    return {
        "duration_s": float(traj.t_end_s - traj.t0_s),
        "median_speed_over_asked": float(np.median(np.linalg.norm(v, axis=1)) / speed),
        "mean_height_above_terrain_m": float(
            (p[:, 2] - terrain.height_at(p[:, 0], p[:, 1])).mean()
        ),
    }


def bench_mission(
    name: str,
    terrain: Terrain,
    settings: RouteSettings,
    start: tuple[float, float],
    goal: tuple[float, float],
    baseline: ModuleType | None,
    repeats: int,
) -> dict[str, Any]:
    """Plan, build, replan and window times of one mission, current and baseline."""
    route = RoutePlanner(terrain, settings)
    limits = settings.limits
    path = route.plan(start, goal)
    traj = route.trajectory(path)
    t_switch = traj.t0_s + 0.4 * traj.duration_s
    p0, v0, a0, _ = traj.sample(t_switch)
    zone = _zone_ahead(path, p0)
    replan_path = route.plan((float(p0[0]), float(p0[1])), goal, [zone], from_vehicle=True)
    initial = (p0, v0, a0)
    fns: dict[str, Callable[[], object]] = {
        "plan": lambda: route.plan(start, goal),
        "build": lambda: route.trajectory(path),
        "replan": lambda: route.trajectory(replan_path, [zone], initial=initial, t0_s=t_switch),
    }
    clearance, blocks = settings.clearance_m, settings.blocks
    if baseline is not None:
        # the baseline reads the same attributes of the limits
        fns["baseline build"] = lambda: baseline.build_trajectory(
            path, terrain, clearance, limits, blocks=blocks
        )
        fns["baseline replan"] = lambda: baseline.build_trajectory(
            replan_path,
            terrain,
            clearance,
            limits,
            no_fly=[zone],
            blocks=blocks,
            initial=initial,
            t0_s=t_switch,
        )
    timed = time_interleaved(fns, repeats)
    out: dict[str, Any] = {
        "name": name,
        "path_length_m": path.length_m,
        "speed_m_s": limits.speed_m_s,
        "times": {k: v.as_dict() for k, v in timed.items()},
        "reference": _reference_shape(traj, terrain, limits.speed_m_s),
    }
    ts = np.linspace(traj.t0_s, traj.t_end_s, WINDOW_CALLS)
    out["window_us"] = _median_us(lambda t: traj.window(t, 0.1, 5, 0.3), ts)
    out["sample_many_us"] = _median_us(lambda t: traj.sample_many(t + 0.1 * np.arange(6)), ts)
    if baseline is not None:
        old = baseline.build_trajectory(path, terrain, clearance, limits, blocks=blocks)
        out["baseline_reference"] = _reference_shape(old, terrain, limits.speed_m_s)
        ts_old = np.linspace(old.t0_s, old.t_end_s, WINDOW_CALLS)
        out["baseline_window_us"] = _median_us(lambda t: old.window(t, 0.1, 5, 0.3), ts_old)
        out["baseline_sample_many_us"] = _median_us(
            lambda t: old.sample_many(t + 0.1 * np.arange(6)), ts_old
        )
        out["build_speedup"] = timed["baseline build"].median_ms / timed["build"].median_ms
        out["replan_speedup"] = timed["baseline replan"].median_ms / timed["replan"].median_ms
        out["window_speedup"] = out["baseline_window_us"] / out["window_us"]
    out["replan_over_plan"] = timed["replan"].median_ms / timed["plan"].median_ms
    return out


@contextmanager
def _reference_of(module: ModuleType) -> Iterator[None]:
    """``RoutePlanner.trajectory`` builds with ``module.build_trajectory`` meanwhile."""
    saved = getattr(route_module, "build_trajectory")  # noqa: B009
    setattr(route_module, "build_trajectory", module.build_trajectory)  # noqa: B010
    try:
        yield
    finally:
        setattr(route_module, "build_trajectory", saved)  # noqa: B010


def fly(speed_m_s: float, module: ModuleType, threat: bool) -> dict[str, Any]:
    """``run_offline(ideal)`` on the bundled mission with ``module``'s reference; with ``threat``,
    a 3 m disk on the path at (25, 30) reported 4 s into the track phase (one replan): the speed
    just before the replan's switch and its least value over the 2 s after it."""
    cfg = load_config(CONFIG, environ={"MISSION_MISSION__SPEED_M_S": str(speed_m_s)})
    terrain = load_mission(cfg).terrain
    threats = (ScriptedThreat(25.0, 30.0, 3.0, 4.0),) if threat else ()
    with _reference_of(module):
        result = run_offline(cfg, "ideal", threats=threats)
    rows = result.rows
    track = [r for r in rows if r.phase == "track"]
    speeds = np.array([math.sqrt(r.vx**2 + r.vy**2 + r.vz**2) for r in rows])
    height = np.mean([r.z - float(terrain.height_at(r.x, r.y)) for r in track])
    out: dict[str, Any] = {
        "speed_m_s": speed_m_s,
        "threat": threat,
        "track_s": track[-1].t - track[0].t,
        "median_speed_m_s": float(
            np.median([math.sqrt(r.vx**2 + r.vy**2 + r.vz**2) for r in track])
        ),
        "mean_height_above_terrain_m": float(height),
        "max_path_deviation_m": float(result.summary["max_path_deviation_m"]),
        "max_error_m": float(result.summary["max_error_m"]),
        "constraint_violations": int(result.summary["constraint_violations"]),
    }
    out["median_speed_over_asked"] = out["median_speed_m_s"] / speed_m_s
    switches = [k for k in range(1, len(rows)) if rows[k].plan_version != rows[k - 1].plan_version]
    if threat and switches:
        t = np.array([r.t for r in rows])
        t_switch = rows[switches[-1]].t
        out["speed_before_replan_m_s"] = float(
            speeds[(t > t_switch - 0.5) & (t <= t_switch)].mean()
        )
        out["least_speed_after_replan_m_s"] = float(
            speeds[(t > t_switch) & (t <= t_switch + 2.0)].min()
        )
    return out


def _row(m: dict[str, Any]) -> dict[str, object]:
    t = m["times"]

    def cell(key: str) -> str:
        return f"{t[key]['median_ms']:.2f}" if key in t else "-"

    return {
        "mission": m["name"],
        "plan ms": cell("plan"),
        "build ms": cell("build"),
        "baseline build ms": cell("baseline build"),
        "replan ms": cell("replan"),
        "baseline replan ms": cell("baseline replan"),
        "replan/plan": m["replan_over_plan"],
        "window us": m["window_us"],
        "baseline window us": m.get("baseline_window_us", "-"),
        "ref speed/asked": m["reference"]["median_speed_over_asked"],
        "baseline ref speed/asked": m.get("baseline_reference", {}).get(
            "median_speed_over_asked", "-"
        ),
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print the tables, write ``DIR/bench_reference.json``."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="out/bench", help="output folder (default out/bench)")
    p.add_argument("--repeats", type=int, default=21)
    p.add_argument("--fractal-sizes", type=int, nargs="*", default=[1024])
    p.add_argument("--baseline-rev", default=BASELINE_REV)
    p.add_argument("--no-flights", action="store_true")
    args = p.parse_args(argv)
    baseline = load_baseline(args.baseline_rev)
    missions = []
    for speed in (2.0, 5.0):
        cfg = load_config(CONFIG, environ={"MISSION_MISSION__SPEED_M_S": str(speed)})
        setup = load_mission(cfg)
        name = f"bundled {speed:g} m/s"
        goal = cfg.mission.goal
        if goal is None:
            raise SystemExit(f"{CONFIG}: the bundled mission has no [mission] goal")
        missions.append(
            bench_mission(
                name,
                setup.terrain,
                setup.route,
                cfg.mission.start,
                goal,
                baseline,
                args.repeats,
            )
        )
        print(f"{name} done", file=sys.stderr)
    for size in args.fractal_sizes:
        terrain = fractal_terrain(size, SEED)
        lo, hi = float(round(0.1 * (size - 1))), float(round(0.9 * (size - 1)))
        settings = RouteSettings(alpha=2.0, clearance_m=2.0, limits=reference.ReferenceLimits())
        repeats = max(3, args.repeats // 4)
        missions.append(
            bench_mission(
                f"fractal {size}", terrain, settings, (lo, lo), (hi, hi), baseline, repeats
            )
        )
        print(f"fractal {size} done", file=sys.stderr)
    print(format_table([_row(m) for m in missions]))
    flights: list[dict[str, Any]] = []
    if not args.no_flights:
        for speed, threat in ((2.0, False), (5.0, False), (2.0, True), (5.0, True)):
            flights.append({"reference": "current", **fly(speed, reference, threat)})
            if baseline is not None:
                flights.append({"reference": "baseline", **fly(speed, baseline, threat)})
        print()
        print(format_table(flights))
    path = write_json(
        Path(args.out),
        "bench_reference",
        {
            "baseline_rev": args.baseline_rev if baseline is not None else None,
            "repeats": args.repeats,
            "missions": missions,
            "flights": flights,
            "window_calls": WINDOW_CALLS,
        },
    )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
