"""``mission-service demo --vehicles N``: N stubs and N services sharing one loopback Zenoh network.

Vehicle ``k`` of ``N`` starts on a circle of radius ``CIRCLE_RADIUS_M`` around the bundled
terrain's centre, at the angle ``pi / 4 + pi k / N``, and flies to the opposite point, so that
every path crosses the centre (and no vehicle starts where another one lands); vehicle ``k`` has
``[fleet] priority = N - k`` (the first has the right of way). Each service is its own process
(``mission-service run``, its mission the start-up one) with its own SITL stub; service ``k``
listens on its own loopback port and dials the ones before it (a full mesh). The services start
first and wait for their autopilots; once every one answers on the bus the stubs start together, so
that the missions start within a second of each other, and ``THREAT_AFTER_S`` later one moving
threat crosses the arena at ``THREAT_SPEED_M_S``. When every service has finished its mission (and
exited) the demo prints the closest approach between every pair of vehicles (their flight logs
paired by ``unix_time``) and to the threat (its disk's analytic centre at the same instant), and
draws one top view with every track over the terrain (``fleet_top.png``).
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from mission_service.adapters.flight_log import read_flight_log
from mission_service.adapters.terrain_files import BUNDLED_TERRAIN, load_terrain
from mission_service.adapters.zenoh_bus import publish_threat, zenoh_config
from mission_service.config import ZenohConfig
from mission_service.core.metrics import LogRow
from mission_service.demo import free_port, stop_process
from mission_service.errors import InputError

MAX_VEHICLES = 5
CIRCLE_RADIUS_M = 17.0
CENTRE_XY = (24.5, 24.5)
SEPARATION_M = 5.0
PREFIX = "fleet"
MISSION_ID = "startup"
THREAT_ID = "fleet-demo-threat"
THREAT_START_XY = (-2.0, 20.0)
THREAT_SPEED_M_S = 1.0
THREAT_RADIUS_M = 3.0
THREAT_MARGIN_M = 1.0
"""``[mission] threat_margin_m`` of the vehicles' configs (the default)."""
THREAT_AFTER_S = 4.0
READY_TIMEOUT_S = 90.0
MISSION_TIMEOUT_S = 240.0


@dataclass(frozen=True)
class Vehicle:
    """One vehicle of the demo: its id, mission, priority, ports and folder."""

    vehicle_id: str
    start_xy: tuple[float, float]
    goal_xy: tuple[float, float]
    priority: int
    mavlink_port: int
    zenoh_port: int
    folder: Path

    @property
    def listen(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"


def crossing_missions(n: int) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """``(start, goal)`` of each vehicle: opposite points of the circle (module docstring)."""
    cx, cy = CENTRE_XY
    out = []
    for k in range(n):
        a = math.pi * k / n + math.pi / 4.0
        dx, dy = CIRCLE_RADIUS_M * math.cos(a), CIRCLE_RADIUS_M * math.sin(a)
        out.append(((round(cx + dx, 2), round(cy + dy, 2)), (round(cx - dx, 2), round(cy - dy, 2))))
    return out


def _config_text(v: Vehicle, dial: list[str]) -> str:
    connect = ", ".join(f'"{e}"' for e in dial)
    return "\n".join(
        [
            "[vehicle]",
            f'id = "{v.vehicle_id}"',
            "[mission]",
            f'terrain = "{BUNDLED_TERRAIN}"',
            f"start = [{v.start_xy[0]}, {v.start_xy[1]}]",
            f"goal = [{v.goal_xy[0]}, {v.goal_xy[1]}]",
            "alpha = 2.0",
            "speed_m_s = 2.0",
            "hold_s = 1.0",
            f"threat_margin_m = {THREAT_MARGIN_M}",
            "[mavlink]",
            f'url = "udpin:127.0.0.1:{v.mavlink_port}"',
            "[zenoh]",
            f'listen = ["{v.listen}"]',
            f"connect = [{connect}]",
            f'prefix = "{PREFIX}"',
            "[fleet]",
            f"separation_m = {SEPARATION_M}",
            f"priority = {v.priority}",
            "",
        ]
    )


def _commands(v: Vehicle, config: Path) -> tuple[list[str], list[str]]:
    stub = [
        sys.executable,
        "-m",
        "sitl_stub",
        "--mavlink",
        f"udpout:127.0.0.1:{v.mavlink_port}",
        "--terrain",
        str(BUNDLED_TERRAIN),
        "--home",
        f"{v.start_xy[0]},{v.start_xy[1]}",
    ]
    service = [
        sys.executable,
        "-m",
        "mission_service",
        "run",
        "--config",
        str(config),
        "--out",
        str(v.folder),
    ]
    return stub, service


class _Events:
    """The fleet's ``.../events`` as seen from the demo's own session (by vehicle id)."""

    def __init__(self, session: zenoh.Session) -> None:
        self.by_vehicle: dict[str, list[dict[str, Any]]] = {}
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(f"{PREFIX}/vehicles/*/events", self._on_event)

    def _on_event(self, sample: zenoh.Sample) -> None:
        vid = str(sample.key_expr).split("/")[-2]
        doc = json.loads(sample.payload.to_bytes())
        with self._lock:
            self.by_vehicle.setdefault(vid, []).append(doc)

    def of(self, vid: str, kind: str) -> list[dict[str, Any]]:
        with self._lock:
            return [e for e in self.by_vehicle.get(vid, []) if e.get("type") == kind]

    def close(self) -> None:
        self._sub.undeclare()  # type: ignore[no-untyped-call]


def _track(rows: list[LogRow]) -> tuple[np.ndarray, np.ndarray]:
    t = np.array([r.unix_time for r in rows], dtype=np.float64)
    return t, np.array([[r.x, r.y] for r in rows], dtype=np.float64)


def closest_pair(a: list[LogRow], b: list[LogRow]) -> float:
    """The closest horizontal approach of two flight logs, ``b`` interpolated at ``a``'s
    ``unix_time`` where both flew (inf when they never overlapped)."""
    ta, xa = _track(a)
    tb, xb = _track(b)
    both = (ta >= tb[0]) & (ta <= tb[-1])
    if not both.any():
        return math.inf
    bx = np.interp(ta[both], tb, xb[:, 0])
    by = np.interp(ta[both], tb, xb[:, 1])
    return float(np.hypot(xa[both, 0] - bx, xa[both, 1] - by).min())


def closest_to_threat(rows: list[LogRow], stamp_unix: float) -> float:
    """The closest approach of a log to the threat's disk centre ``c0 + v (t - stamp)``."""
    t, xy = _track(rows)
    after = t >= stamp_unix
    if not after.any():
        return math.inf
    c = np.array(THREAT_START_XY) + np.outer(t[after] - stamp_unix, [THREAT_SPEED_M_S, 0.0])
    return float(np.hypot(*(xy[after] - c).T).min())


def _wait_ready(
    vehicles: list[Vehicle], session: zenoh.Session, procs: list[subprocess.Popen[bytes]]
) -> None:
    """Until every service's liveliness token is seen (its bus is up)."""
    deadline = time.monotonic() + READY_TIMEOUT_S
    for v in vehicles:
        token = f"{PREFIX}/vehicles/{v.vehicle_id}/alive"
        while not list(session.liveliness().get(token, timeout=0.5)):
            if any(p.poll() is not None for p in procs):
                raise RuntimeError("a service exited during start-up (see its service.log)")
            if time.monotonic() > deadline:
                raise RuntimeError(f"{v.vehicle_id} did not come up")


def _draw(vehicles: list[Vehicle], logs: dict[str, list[LogRow]], stamp: float, out: Path) -> Path:
    from mission_service.plots import draw_top_background, pyplot

    plt = pyplot()
    terrain = load_terrain(BUNDLED_TERRAIN)
    fig, ax = plt.subplots(figsize=(8, 7))
    draw_top_background(ax, terrain, (), ())
    colours = ("tab:red", "tab:blue", "tab:purple", "tab:orange", "black")
    for v, colour in zip(vehicles, colours, strict=False):
        rows = logs.get(v.vehicle_id, [])
        if rows:
            label = f"{v.vehicle_id} (priority {v.priority})"
            ax.plot([r.x for r in rows], [r.y for r in rows], color=colour, lw=1.5, label=label)
        ax.plot(*v.start_xy, "o", color=colour)
        ax.plot(*v.goal_xy, "x", color=colour, ms=9)
    end_s = max((r.unix_time for rows in logs.values() for r in rows), default=stamp) - stamp
    xs = THREAT_START_XY[0] + THREAT_SPEED_M_S * np.array([0.0, max(end_s, 0.0)])
    ax.plot(xs, [THREAT_START_XY[1]] * 2, "m--", lw=1, label="threat centre (1 m/s)")
    for s in np.linspace(0.0, max(end_s, 0.0), 6):
        c = (THREAT_START_XY[0] + THREAT_SPEED_M_S * s, THREAT_START_XY[1])
        ax.add_patch(plt.Circle(c, THREAT_RADIUS_M, color="m", alpha=0.12))
    ax.set_xlim(terrain.extent_m[0], terrain.extent_m[1])
    ax.set_ylim(terrain.extent_m[2], terrain.extent_m[3])
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"{len(vehicles)} vehicles sharing the airspace (top view)")
    path = out / "fleet_top.png"
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path


@dataclass
class FleetRun:
    """What :func:`fly_fleet` left: the vehicles, the threat's stamp (Unix s), the events seen on
    the bus, the wall time from the first process started to the last mission ended, and whether
    every mission ended in time."""

    vehicles: list[Vehicle]
    stamp_unix: float
    events: _Events
    wall_s: float
    in_time: bool


Hook = Callable[[zenoh.Session, list[Vehicle]], Callable[[], None]]
"""Started with the demo's session once the stubs run; returns what stops it."""


def fly_fleet(out_dir: Path, n: int, hook: Hook | None = None) -> FleetRun:
    """Fly ``n`` (1 to ``MAX_VEHICLES``) crossing missions (module docstring) into
    ``out_dir/uav<k>/``; every process it starts is stopped before it returns or raises (also on
    Ctrl-C). RuntimeError when a service does not come up."""
    if not 1 <= n <= MAX_VEHICLES:
        raise InputError(f"--vehicles: {n} not in 1..{MAX_VEHICLES}")
    out_dir.mkdir(parents=True, exist_ok=True)
    vehicles = [
        Vehicle(
            f"uav{k + 1}",
            s,
            g,
            n - k,
            free_port(),
            free_port(socket.SOCK_STREAM),
            out_dir / f"uav{k + 1}",
        )
        for k, (s, g) in enumerate(crossing_missions(n))
    ]
    procs: list[subprocess.Popen[bytes]] = []
    listens = [v.listen for v in vehicles]
    cfg = ZenohConfig(listen=(), connect=tuple(listens), prefix=PREFIX)
    t0 = time.monotonic()
    session = zenoh.open(zenoh_config("peer", (), listens))
    events = _Events(session)
    stop_hook: Callable[[], None] | None = None
    in_time = True
    try:
        for k, v in enumerate(vehicles):
            v.folder.mkdir(parents=True, exist_ok=True)
            config = v.folder / "config.toml"
            config.write_text(_config_text(v, listens[:k]), encoding="utf-8")
            with (v.folder / "service.log").open("wb") as log:
                command = _commands(v, config)[1]
                procs.append(subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT))
        services = list(procs)
        _wait_ready(vehicles, session, services)
        print(f"[fleet demo] {n} services up; starting their {n} autopilots together", flush=True)
        for v in vehicles:
            with (v.folder / "stub.log").open("wb") as log:
                command = _commands(v, v.folder / "config.toml")[0]
                procs.append(subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT))
        if hook is not None:
            stop_hook = hook(session, vehicles)
        time.sleep(THREAT_AFTER_S)
        stamp = time.time()
        publish_threat(
            cfg,
            THREAT_ID,
            *THREAT_START_XY,
            THREAT_RADIUS_M,
            velocity=(THREAT_SPEED_M_S, 0.0),
            unix_clock=lambda: stamp,
        )
        print(f"[fleet demo] threat {THREAT_ID} crossing at {THREAT_SPEED_M_S} m/s", flush=True)
        deadline = time.monotonic() + MISSION_TIMEOUT_S
        for p in services:
            try:
                p.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                print("[fleet demo] not every mission ended in time", flush=True)
                in_time = False
                break
    finally:
        if stop_hook is not None:
            stop_hook()
        events.close()
        session.close()  # type: ignore[no-untyped-call]
        for p in procs:
            stop_process(p)
    return FleetRun(vehicles, stamp, events, time.monotonic() - t0, in_time)


def run_fleet_demo(out_dir: Path, n: int) -> int:
    """``mission-service demo --vehicles n`` (2 to 5): fly, print the closest approaches, draw the
    top view; 0 when every mission completed with every pair at least ``SEPARATION_M`` apart and
    every vehicle outside the threat's radius, 1 otherwise, 3 when the fleet did not come up."""
    if not 2 <= n <= MAX_VEHICLES:
        raise InputError(f"--vehicles: {n} not in 2..{MAX_VEHICLES}")
    try:
        run = fly_fleet(out_dir, n)
    except RuntimeError as err:
        print(f"mission-service: fleet demo: {err}", file=sys.stderr)
        return 3
    return _report(run, out_dir)


def _report(run: FleetRun, out_dir: Path) -> int:
    vehicles, stamp, events = run.vehicles, run.stamp_unix, run.events
    logs: dict[str, list[LogRow]] = {}
    for v in vehicles:
        path = v.folder / "flight.csv"
        if path.is_file():
            logs[v.vehicle_id] = read_flight_log(path)
    ok = len(logs) == len(vehicles) and run.in_time
    doc: dict[str, Any] = {"vehicles": len(vehicles), "wall_s": round(run.wall_s, 1)}
    print("vehicle  priority  completed  answers (deconflict events)")
    for v in vehicles:
        done = bool(events.of(v.vehicle_id, "mission_completed"))
        answers = [e.get("answer") for e in events.of(v.vehicle_id, "deconflict")]
        doc.setdefault("completed", {})[v.vehicle_id] = done
        doc.setdefault("answers", {})[v.vehicle_id] = answers
        ok = ok and done
        said = ", ".join(map(str, answers)) or "-"
        print(f"{v.vehicle_id:<8} {v.priority:>8}  {done!s:<9}  {said}")
    print(f"closest approach between pairs (separation {SEPARATION_M:g} m):")
    for i, a in enumerate(vehicles):
        for b in vehicles[i + 1 :]:
            if a.vehicle_id in logs and b.vehicle_id in logs:
                d = closest_pair(logs[a.vehicle_id], logs[b.vehicle_id])
                ok = ok and d >= SEPARATION_M
                doc.setdefault("pair_min_m", {})[f"{a.vehicle_id}-{b.vehicle_id}"] = round(d, 3)
                print(f"  {a.vehicle_id} - {b.vehicle_id}: {d:6.2f} m")
    print(
        f"closest approach to the threat's centre (radius {THREAT_RADIUS_M:g} m, "
        f"kept with threat_margin_m: {THREAT_RADIUS_M + THREAT_MARGIN_M:g} m):"
    )
    for v in vehicles:
        if v.vehicle_id in logs and math.isfinite(stamp):
            d = closest_to_threat(logs[v.vehicle_id], stamp)
            ok = ok and d >= THREAT_RADIUS_M
            doc.setdefault("threat_min_m", {})[v.vehicle_id] = round(d, 3)
            print(f"  {v.vehicle_id}: {d:6.2f} m")
    if logs:
        try:
            print(f"figure: {_draw(vehicles, logs, stamp, out_dir)}")
        except ImportError as err:
            print(f"no figure ({err}); install the 'plot' extra")
    doc["ok"] = ok
    print(f"wall time {run.wall_s:.0f} s; {'every check passed' if ok else 'FAILED'}")
    (out_dir / "fleet_summary.json").write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    return 0 if ok else 1
