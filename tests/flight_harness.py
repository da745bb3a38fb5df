"""One real flight for a test: the daemon in a thread, the SITL stub as a child process, loopback.

``with flight(tmp_path, ...) as f:`` starts the service (``MissionService.run`` in a thread) and
the stub (``python -m sitl_stub``, or a launcher module taking the same arguments), optionally
through a :class:`sitl_stub.relay.UdpRelay` (stub -> relay -> service). On exit it stops the
service (``request_stop``), the stub and the relay, whatever the test did.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mission_service.adapters.flight_log import read_flight_log
from mission_service.config import Config, config_from_mapping
from mission_service.core.controller import FlightController
from mission_service.core.metrics import LogRow
from mission_service.core.terrain import Terrain
from mission_service.demo import demo_config, free_port, stop_process, stub_command
from mission_service.mission_setup import MissionSetup, load_mission
from mission_service.planner_worker import PlannerWorker
from mission_service.service import MissionService
from sitl_stub.relay import UdpRelay

MISSION_TIMEOUT_S = 180.0


def flight_config(
    mavlink_port: int,
    zenoh_port: int,
    *,
    mission: dict[str, Any] | None = None,
    mavlink: dict[str, Any] | None = None,
    zenoh: dict[str, Any] | None = None,
    vehicle: dict[str, Any] | None = None,
    fleet: dict[str, Any] | None = None,
) -> Config:
    """The demo's configuration with some keys of ``[mission]``, ``[mavlink]``, ``[zenoh]``,
    ``[vehicle]``, ``[fleet]`` replaced (validated again)."""
    data = demo_config(mavlink_port, zenoh_port, **(mission or {})).model_dump(mode="json")
    extras = (("mavlink", mavlink), ("zenoh", zenoh), ("vehicle", vehicle), ("fleet", fleet))
    for section, extra in extras:
        data[section] = {**data[section], **(extra or {})}
    data = {k: {kk: vv for kk, vv in v.items() if vv is not None} for k, v in data.items()}
    if mission is not None and "goal" in mission and mission["goal"] is None:
        data["mission"]["goal"] = None  # no mission at start-up: it waits for commands
    return config_from_mapping(data)


@dataclass
class Flight:
    cfg: Config
    terrain: Terrain
    service: MissionService
    out_dir: Path
    config_file: Path
    result: list[int]
    thread: threading.Thread
    relay: UdpRelay | None
    stub_args: list[str]
    stub: subprocess.Popen[bytes]

    def wait_until(self, what: str, cond: Callable[[], bool], timeout_s: float = 90.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not cond():
            assert self.thread.is_alive(), f"service ended before {what}"
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            time.sleep(0.02)

    def finish(self, timeout_s: float = MISSION_TIMEOUT_S) -> int:
        self.thread.join(timeout_s)
        assert not self.thread.is_alive(), "mission did not finish"
        return self.result[0]

    def rows(self) -> list[LogRow]:
        return read_flight_log(self.out_dir / "flight.csv")

    def summary(self) -> dict[str, Any]:
        return dict(json.loads((self.out_dir / "summary.json").read_text()))

    def events(self, kind: str) -> list[dict[str, Any]]:
        return [e for e in list(self.service.events) if e["type"] == kind]

    def progress(self) -> float:
        """Fraction of the straight start-goal distance covered."""
        last = self.service.last
        goal = self.cfg.mission.goal
        if last is None or last.status.position_m is None or goal is None:
            return 0.0
        (sx, sy), (gx, gy) = self.cfg.mission.start, goal
        p = last.status.position_m
        return math.hypot(p[0] - sx, p[1] - sy) / math.hypot(gx - sx, gy - sy)

    def restart_stub(self) -> None:
        """Kill the stub and start it again: it boots at t = 0, on the ground where it started."""
        stop_process(self.stub)
        self.stub = subprocess.Popen(
            self.stub_args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
        )

    def threat_cli(self, *args: str) -> None:
        done = self.cli("threat", *args)
        assert done.returncode == 0, done.stderr

    def cli(self, *args: str) -> subprocess.CompletedProcess[str]:
        """``mission-service ARGS --config <a config that reaches this service's bus>``."""
        cmd = [sys.executable, "-m", "mission_service", *args, "--config", str(self.config_file)]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=30)


def write_threat_cli_config(path: Path, cfg: Config) -> None:
    """A config for ``mission-service threat`` that reaches the service's Zenoh listener."""
    zl = ", ".join(f'"{e}"' for e in cfg.zenoh.listen)
    path.write_text(f'[zenoh]\nlisten = [{zl}]\nprefix = "{cfg.zenoh.prefix}"\n')


@contextmanager
def flight(
    tmp_path: Path,
    *,
    mission: dict[str, Any] | None = None,
    mavlink: dict[str, Any] | None = None,
    zenoh: dict[str, Any] | None = None,
    vehicle: dict[str, Any] | None = None,
    fleet: dict[str, Any] | None = None,
    relay_seed: int | None = None,
    stub_args: tuple[str, ...] = (),
    stub_module: str = "sitl_stub",
    controller_factory: Callable[[MissionSetup], FlightController] | None = None,
    worker_factory: Callable[..., PlannerWorker] = PlannerWorker,
    before_service: Callable[[Config, UdpRelay | None], None] | None = None,
    stay: bool = False,
    environ: dict[str, str] | None = None,
) -> Iterator[Flight]:
    """A flight of the demo mission (see the module docstring); with ``relay_seed`` through a
    relay seeded so (``Flight.relay``: no faults until the test asks for them)."""
    mav_port = free_port()
    cfg = flight_config(
        mav_port,
        free_port(socket.SOCK_STREAM),
        mission=mission,
        mavlink=mavlink,
        zenoh=zenoh,
        vehicle=vehicle,
        fleet=fleet,
    )
    setup = load_mission(cfg)
    cfg = setup.cfg  # lat/lon positions resolved to world metres
    service = MissionService(
        setup,
        tmp_path,
        stay=stay,
        controller_factory=controller_factory,
        worker_factory=worker_factory,
        environ=environ if environ is not None else {},
    )
    config_file = tmp_path / "threat-cli.toml"
    write_threat_cli_config(config_file, cfg)
    relay = None if relay_seed is None else UdpRelay(cfg_port(cfg), seed=relay_seed).start()
    args = stub_command(
        cfg,
        relay.port if relay else cfg_port(cfg),
        stub_args,
        stub_module,
        setup=setup,
    )
    stub = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    result: list[int] = []
    thread = threading.Thread(target=lambda: result.append(service.run()), daemon=True)
    f = Flight(
        cfg, setup.terrain, service, tmp_path, config_file, result, thread, relay, args, stub
    )
    try:
        if before_service is not None:
            before_service(cfg, relay)
        thread.start()
        yield f
    finally:
        if thread.is_alive():
            service.request_stop()
            thread.join(30.0)
        stop_process(f.stub)
        if relay is not None:
            relay.stop()


def cfg_port(cfg: Config) -> int:
    """The service's udpin port."""
    return int(cfg.mavlink.url.rsplit(":", 1)[1])
