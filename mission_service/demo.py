"""``mission-service demo``: the embedded default mission, everything on loopback.

It starts the SITL stub (a child process speaking MAVLink over UDP), the service (this process)
and a scripted threat publisher (a separate Zenoh session in this process). It flies the bundled
50 x 50 m arena with alpha = 2 at 2 m/s; once the vehicle has covered a third of its path the
publisher puts a threat on the part of the path still ahead, and the service replans around it.
It writes ``flight.csv``, ``summary.json`` and the figures into the output folder.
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
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from mission_service.adapters.terrain_files import BUNDLED_TERRAIN
from mission_service.adapters.zenoh_bus import zenoh_config
from mission_service.config import Config, config_from_mapping
from mission_service.mission_setup import MissionSetup, load_mission
from mission_service.service import MissionService, install_signal_handlers

PLAIN_GRIDS = frozenset({".npy", ".npz", ".asc"})
"""Terrain files without a CRS of their own (georeferenced, if at all, by ``[mission] origin``)."""
DEMO_THREAT_ID = "demo-threat"
DEMO_THREAT_RADIUS_M = 10.0
PUBLISH_AFTER_FRACTION = 0.3
THREAT_AT_FRACTION = 0.6


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A currently free loopback port (UDP by default)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def demo_config(mavlink_port: int, zenoh_port: int, **mission: Any) -> Config:
    """The demo's configuration: bundled terrain, loopback endpoints, Table 3.1 bounds."""
    return config_from_mapping(
        {
            "mission": {
                "terrain": str(BUNDLED_TERRAIN),
                "start": [5.0, 5.0],
                "goal": [45.0, 45.0],
                "alpha": 2.0,
                "speed_m_s": 2.0,
                **mission,
            },
            "mavlink": {"url": f"udpin:127.0.0.1:{mavlink_port}"},
            "zenoh": {"listen": [f"tcp/127.0.0.1:{zenoh_port}"]},
        }
    )


def stub_command(
    cfg: Config,
    port: int,
    extra_args: tuple[str, ...] = (),
    module: str = "sitl_stub",
    *,
    setup: MissionSetup | None = None,
) -> list[str]:
    """The SITL stub's command line for a config, dialling ``udpout:127.0.0.1:port``.

    With the loaded ``setup`` of a georeferenced world the stub gets ``--origin`` (its local
    origin on WGS84, as GPS would place it) and, for a DEM with its own CRS, no ``--home``.
    """
    hx, hy = cfg.mission.home_xy
    terrain = cfg.mission.terrain if cfg.mission.terrain is not None else BUNDLED_TERRAIN
    place = ["--home", f"{hx},{hy}"]
    if setup is not None and setup.geo is not None:
        home = setup.home_world_m
        lat, lon = setup.geo.to_wgs84(home[0], home[1])
        origin = ["--origin", f"{float(lat)!r},{float(lon)!r},{float(home[2])!r}"]
        own_crs = terrain.suffix.lower() not in PLAIN_GRIDS or (
            terrain.suffix.lower() == ".asc" and terrain.with_suffix(".prj").exists()
        )
        place = origin if own_crs else [*place, *origin]
    return [
        sys.executable,
        "-m",
        module,
        "--mavlink",
        f"udpout:127.0.0.1:{port}",
        "--terrain",
        str(terrain),
        *place,
        "--autopilot",
        "ardupilot" if cfg.mavlink.autopilot == "ardupilot" else "px4",
        "--hover-thrust",
        str(cfg.vehicle.hover_thrust),
        *extra_args,
    ]


def start_stub(cfg: Config, extra_args: tuple[str, ...] = ()) -> subprocess.Popen[bytes]:
    """The SITL stub as a child process, dialling the service's MAVLink port."""
    port = int(cfg.mavlink.url.rsplit(":", 1)[1])
    return subprocess.Popen(
        stub_command(cfg, port, extra_args), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )


def stop_process(proc: subprocess.Popen[bytes]) -> None:
    """Terminate a child and reap it."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5.0)


def point_along(waypoints: np.ndarray, fraction: float) -> tuple[float, float]:
    """The horizontal point at ``fraction`` of a polyline's length."""
    xy = waypoints[:, :2]
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    target = fraction * s[-1]
    k = int(np.clip(np.searchsorted(s, target) - 1, 0, len(seg) - 1))
    u = (target - s[k]) / seg[k] if seg[k] > 0 else 0.0
    p = xy[k] + u * (xy[k + 1] - xy[k])
    return float(p[0]), float(p[1])


class ThreatScript:
    """A separate Zenoh session that watches the vehicle and reports a threat ahead of it.

    It follows ``.../state`` and the first ``.../plan``; once the vehicle has covered
    ``PUBLISH_AFTER_FRACTION`` of the straight start-goal distance in ``track``, it PUTs a threat
    at ``THREAT_AT_FRACTION`` of the planned path.
    """

    def __init__(self, cfg: Config, radius_m: float = DEMO_THREAT_RADIUS_M) -> None:
        self.cfg = cfg
        self.radius_m = radius_m
        self.published: tuple[float, float] | None = None
        self._plan: np.ndarray | None = None
        self._lock = threading.Lock()
        conf = zenoh_config("peer", (), self.cfg.zenoh.listen)
        self._session = zenoh.open(conf)
        prefix = cfg.zenoh.prefix
        vehicle = f"{prefix}/vehicles/{cfg.vehicle.id}"
        self._subs = [
            self._session.declare_subscriber(f"{vehicle}/plan", self._on_plan),
            self._session.declare_subscriber(f"{vehicle}/state", self._on_state),
        ]
        self._key = f"{prefix}/threats/{DEMO_THREAT_ID}"

    def _on_plan(self, sample: zenoh.Sample) -> None:
        with self._lock:
            if self._plan is None:
                doc = json.loads(sample.payload.to_bytes())
                self._plan = np.asarray(doc["waypoints"], dtype=np.float64)

    def _on_state(self, sample: zenoh.Sample) -> None:
        doc = json.loads(sample.payload.to_bytes())
        with self._lock:
            if self.published is not None or self._plan is None or doc.get("phase") != "track":
                return
            pos = doc.get("position_m")
            if pos is None:
                return
            start, goal = self._plan[0, :2], self._plan[-1, :2]
            covered = float(np.linalg.norm(np.asarray(pos[:2]) - start))
            if covered < PUBLISH_AFTER_FRACTION * float(np.linalg.norm(goal - start)):
                return
            x, y = point_along(self._plan, THREAT_AT_FRACTION)
            self.published = (x, y)
        report = {"id": DEMO_THREAT_ID, "x": x, "y": y, "radius_m": self.radius_m}
        self._session.put(self._key, json.dumps(report).encode())

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()  # type: ignore[no-untyped-call]
        self._session.close()  # type: ignore[no-untyped-call]


class Progress:
    """The demo's progress: event lines, and a status line refreshed every second.

    On a terminal the status line is rewritten in place; in a log it is printed every
    ``LOG_EVERY_S`` seconds instead.
    """

    LOG_EVERY_S = 5.0

    def __init__(self, service: MissionService) -> None:
        self.service = service
        self.tty = sys.stdout.isatty()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="demo-progress", daemon=True)
        self._lock = threading.Lock()

    def event(self, text: str) -> None:
        with self._lock:
            prefix = "\r\x1b[2K" if self.tty else ""
            print(f"{prefix}[demo {time.strftime('%H:%M:%S')}] {text}", flush=True)

    def status_line(self) -> str | None:
        last = self.service.last
        if last is None:
            return None
        s = last.status
        if s.position_m is None:
            return None
        x, y, z = s.position_m
        goal = f"to goal {s.remaining_m:5.1f} m" if s.goal_xy is not None else "no goal"
        err = ""
        if last.record is not None:
            ref = last.record.command.reference_m
            err = f"  err {math.dist((x, y, z), tuple(float(c) for c in ref)):.2f} m"
        return (
            f"{s.state:<7} t {self.service.now():6.1f} s  pos ({x:5.1f}, {y:5.1f}, {z:5.1f})  "
            f"{goal}  plan v{s.plan_version}{err}"
        )

    def _run(self) -> None:
        last_log = -math.inf
        while not self._stop.wait(1.0):
            line = self.status_line()
            if line is None:
                continue
            with self._lock:
                if self.tty:
                    print(f"\r\x1b[2K{line}", end="", flush=True)
                elif time.monotonic() - last_log >= self.LOG_EVERY_S:
                    last_log = time.monotonic()
                    print(f"[demo {time.strftime('%H:%M:%S')}] {line}", flush=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        if self.tty:
            print(flush=True)


def format_summary(summary: dict[str, Any]) -> str:
    """The short summary the demo prints."""
    loop = summary.get("loop", {})
    lines = [
        f"goal reached: {summary['reached_goal']}",
        f"tracking error: max {summary['max_error_m']:.3f} m, rms {summary['rms_error_m']:.3f} m",
        f"min clearance above terrain: {summary['min_clearance_m']:.2f} m; "
        f"constraint violations: {summary['constraint_violations']}",
    ]
    for t in summary.get("threats", []):
        d = t.get("min_distance_m")
        lines.append(
            f"threat {t['id']} at ({t['x']:.1f}, {t['y']:.1f}) r={t['radius_m']:.1f} m: "
            f"closest approach {d if d is None else round(d, 2)} m"
        )
    for r in summary.get("replans", []):
        lines.append(f"replan for {r['threat_id']}: latency {r['latency_ms']:.1f} ms")
    if loop:
        lines.append(
            f"loop: {loop['ticks']} ticks, period median {loop['period_us']['median']:.0f} us, "
            f"jitter p99 {loop['jitter_us']['p99']:.0f} us, overruns {loop['overruns']}, "
            f"MPC step median {summary['mpc_step_us']['median']:.0f} us "
            f"p99 {summary['mpc_step_us']['p99']:.0f} us"
        )
    return "\n".join(lines)


SECOND_GOAL = (40.0, 10.0)
"""Where the demo's second mission (sent with ``command fly``) goes."""
RETURN_AFTER_M = 12.0
"""The demo commands ``return`` once the second mission is this far from its goal."""
OPERATOR_TIMEOUT_S = 180.0


class Operator:
    """The demo's operator: once the scripted mission has landed, ``command fly`` to a second
    goal and, on the way, ``command return``; then it stops the service (as SIGTERM would)."""

    def __init__(self, service: MissionService, show: Callable[[str], None]) -> None:
        self.service = service
        self.show = show
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="demo-operator", daemon=True)

    def _wait(self, what: str, done: Callable[[], bool]) -> bool:
        deadline = time.monotonic() + OPERATOR_TIMEOUT_S
        while not done():
            if self._stop.wait(0.1) or time.monotonic() > deadline:
                self.error = self.error or f"the operator gave up waiting for {what}"
                return False
        return True

    def _completed(self, mission_id: str) -> bool:
        return any(
            e["type"] == "mission_completed" and e.get("mission_id") == mission_id
            for e in list(self.service.events)
        )

    def _command(self, body: dict[str, Any]) -> bool:
        from mission_service.adapters.zenoh_bus import send_command

        cfg = self.service.cfg
        reply = send_command(cfg.zenoh, cfg.vehicle.id, body, environ={})
        word = "accepted" if reply.get("accepted") else f"refused: {reply.get('reason')}"
        self.show(f"operator: command {body['command']} -> {word}")
        return bool(reply.get("accepted"))

    def _run(self) -> None:
        try:
            if not self._wait("the first mission", lambda: self._completed("startup")):
                return
            goal = [SECOND_GOAL[0], SECOND_GOAL[1]]
            if not self._command({"command": "fly", "goal": goal, "mission_id": "second"}):
                return

            def far_enough() -> bool:
                last = self.service.last
                return (
                    last is not None
                    and last.status.mission_id == "second"
                    and (last.status.state == "track" and last.status.remaining_m < RETURN_AFTER_M)
                )

            if not self._wait("the second mission on its way", far_enough):
                return
            if self._command({"command": "return"}):
                self._wait("the return", lambda: self._completed("second"))
        except Exception as err:  # the demo goes on to its figures; say what went wrong
            self.error = f"operator: {type(err).__name__}: {err}"
        finally:
            self.service.request_stop()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10.0)


def run_demo(out_dir: Path) -> int:
    """Fly the demo; returns the service's exit code."""
    cfg = demo_config(free_port(), free_port(socket.SOCK_STREAM))
    setup = load_mission(cfg)

    def mission_dir(mission_id: str) -> Path:
        return out_dir if mission_id == "startup" else out_dir / mission_id

    service = MissionService(setup, out_dir, stay=True, mission_dir=mission_dir, environ={})
    progress = Progress(service)
    service.progress = progress.event
    show = progress.event
    stub = start_stub(cfg)
    script: ThreatScript | None = None
    operator = Operator(service, show)
    try:
        install_signal_handlers(service)

        def start_script_when_bus_up() -> None:
            nonlocal script
            deadline = time.monotonic() + 30.0
            while service.bus is None or not service.bus.started:
                if time.monotonic() > deadline:
                    return
                time.sleep(0.05)
            script = ThreatScript(cfg)

        starter = threading.Thread(target=start_script_when_bus_up, daemon=True)
        starter.start()
        progress.start()
        operator.start()
        code = service.run()
        starter.join(timeout=5.0)
    finally:
        operator.stop()
        progress.stop()
        if script is not None:
            script.close()
        stop_process(stub)
    if operator.error is not None:
        show(operator.error)
    summary = json.loads((out_dir / "summary.json").read_text())
    if summary.get("rows", 0) == 0:
        show("the mission never flew: no flight log, no figures")
        return max(code, 1)
    try:
        from mission_service.report import write_report

        written = write_report(out_dir / "flight.csv", out_dir)
        show(f"figures: {', '.join(p.name for p in written)}")
    except ImportError as err:
        show(f"no figures ({err}); install the 'plot' extra")
    print(format_summary(summary))
    second = out_dir / "second" / "summary.json"
    if second.is_file():
        s2 = json.loads(second.read_text())
        print(
            f"second mission (command fly, then return): reached its goal {s2['reached_goal']}, "
            f"max error {s2['max_error_m']:.3f} m -> {second.parent}"
        )
    if not math.isfinite(summary.get("max_error_m") or math.nan) or operator.error:
        return max(code, 1)
    return code
