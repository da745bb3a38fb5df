"""Missions at run time over real Zenoh and UDP: the ``command`` and ``status`` command lines
against a running service and the SITL stub; a restart against an airborne vehicle; systemd's
notify protocol. The logic of each command is tested in lock-step
(``tests/lockstep/test_operator_commands.py``); these check the wiring a user meets."""

from __future__ import annotations

import csv
import itertools
import json
import math
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mission_service.adapters.flight_log import read_flight_log
from mission_service.demo import free_port, stop_process
from tests.flight_harness import (
    Flight,
    cfg_port,
    flight,
    flight_config,
    stub_command,
)

SO_TIMESTAMPNS = 35
"""Linux's socket option for the arrival time of each datagram (not in Python's socket module)."""

pytestmark = pytest.mark.slow
SHORT = {"start": [5.0, 5.0], "goal": [15.0, 15.0]}


def _state(f: Flight) -> str:
    last = f.service.last
    return "" if last is None else last.status.state


def _ok(done: subprocess.CompletedProcess[str], expect: str) -> None:
    assert done.returncode == 0, (done.stdout, done.stderr)
    assert expect in done.stdout, done.stdout


def test_missions_commanded_over_zenoh_each_with_its_own_log(tmp_path: Path) -> None:
    with flight(tmp_path, mission={**SHORT, "speed_m_s": 3.0}, stay=True) as f:
        f.wait_until("the first mission", lambda: bool(f.events("mission_completed")), 90.0)
        refused = f.cli("command", "hold")
        assert refused.returncode == 3 and "no mission" in refused.stdout
        refused = f.cli("command", "fly", "--goal", "900,900")
        assert refused.returncode == 3 and "off the terrain" in refused.stdout
        _ok(f.cli("command", "fly", "--goal", "27,12", "--mission-id", "second"), "mission second")
        f.wait_until(
            "tracking",
            lambda: (
                _state(f) == "track"
                and (f.service.last is not None and f.service.last.status.remaining_m < 8.0)
            ),
            60.0,
        )
        _ok(f.cli("command", "fly", "--goal", "27,24", "--mission-id", "third"), "mission third")
        f.wait_until(
            "the new goal",
            lambda: bool(
                f.events("mission_started")
                and any(e.get("mission_id") == "third" for e in f.events("mission_started"))
            ),
            10.0,
        )
        _ok(f.cli("command", "hold"), "accepted")
        f.wait_until("holding", lambda: _state(f) == "hold", 5.0)
        time.sleep(1.0)
        status = json.loads(f.cli("status", "--json").stdout)
        assert status["mission"]["id"] == "third" and status["mission"]["state"] == "hold"
        table = f.cli("status")
        assert table.returncode == 0 and "third" in table.stdout
        _ok(f.cli("command", "resume"), "accepted")
        f.wait_until("tracking again", lambda: _state(f) == "track", 5.0)
        _ok(f.cli("command", "return"), "accepted")
        f.wait_until("returning", lambda: _state(f) == "return", 5.0)
        f.wait_until(
            "landed",
            lambda: any(e.get("mission_id") == "third" for e in f.events("mission_completed")),
            120.0,
        )
        f.service.request_stop()
        code = f.finish(30.0)
    assert code == 0
    for mission in ("startup", "second", "third"):
        assert (tmp_path / mission / "flight.csv").is_file(), mission
        summary = json.loads((tmp_path / mission / "summary.json").read_text())
        assert summary["mission_id"] == mission
    second = read_flight_log(tmp_path / "second" / "flight.csv")
    assert second and "land" not in {r.phase for r in second}, "it landed between the goals"
    third = read_flight_log(tmp_path / "third" / "flight.csv")
    last = third[-1]
    # "return" flies back to the mission's take-off point: where "second" took off (the goal
    # of "startup"), and lands there.
    assert math.hypot(last.x - 15.0, last.y - 15.0) < 0.5
    assert last.z - float(f.terrain.height_at(last.x, last.y)) < 0.2


def _run(config_file: Path, out: Path) -> subprocess.Popen[str]:
    cmd = [sys.executable, "-m", "mission_service", "run", "--config", str(config_file)]
    out.mkdir(parents=True, exist_ok=True)
    return subprocess.Popen(
        [*cmd, "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=(out.parent / f"{out.name}.err").open("w"),
        text=True,
    )


def _wait_line(proc: subprocess.Popen[str], text: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    while True:
        assert proc.poll() is None, f"the service ended before {text!r}"
        assert time.monotonic() < deadline, f"no {text!r} within {timeout_s} s"
        if text in proc.stdout.readline():
            return


def test_a_restart_against_an_airborne_vehicle(tmp_path: Path) -> None:
    """SIGKILL mid-flight: the stub's offboard-loss failsafe lands it (AUTO.LAND, from 7 m so
    that it is still in the air for the restarts); a plain restart exits 3 and leaves that mode
    alone; with take_over_airborne it holds where it is and then completes the mission."""
    cfg = flight_config(free_port(), free_port(socket.SOCK_STREAM), mission=SHORT)
    base = (
        f'[mission]\nterrain = "{cfg.mission.terrain}"\nstart = [5.0, 5.0]\ngoal = [15.0, 15.0]\n'
        "clearance_m = 7.0\n"
        f'[mavlink]\nurl = "{cfg.mavlink.url}"\n'
    )
    zenoh_section = f'[zenoh]\nlisten = ["{cfg.zenoh.listen[0]}"]\n'
    plain = tmp_path / "plain.toml"
    plain.write_text(base + zenoh_section)
    takeover = tmp_path / "takeover.toml"
    takeover.write_text(base + "take_over_airborne = true\n" + zenoh_section)
    stub_log = tmp_path / "stub.csv"
    stub = subprocess.Popen(
        stub_command(cfg, cfg_port(cfg), ("--log", str(stub_log)), "sitl_stub"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    procs: list[subprocess.Popen[str]] = []
    try:
        first = _run(plain, tmp_path / "first")
        procs.append(first)
        _wait_line(first, "phase: track", 90.0)
        first.send_signal(signal.SIGKILL)
        first.wait(10.0)
        second = _run(plain, tmp_path / "second")
        procs.append(second)
        code = second.wait(60.0)
        err = (tmp_path / "second.err").read_text()
        assert code == 3 and "take_over_airborne" in err, err
        third = _run(takeover, tmp_path / "third")
        procs.append(third)
        assert third.wait(120.0) == 0, (tmp_path / "third.err").read_text()
    finally:
        for proc in procs:
            stop_process(proc)  # type: ignore[arg-type]
        stop_process(stub)
    with stub_log.open() as fh:
        truth = list(csv.DictReader(fh))
    # The plain restart never changed the mode: while armed, OFFBOARD (the first run), the
    # autopilot's own AUTO.LAND after the kill, then OFFBOARD again only for the take-over.
    modes = [r["mode"] for r in truth if r["armed"] == "1"]
    changes = [m for k, m in enumerate(modes) if k == 0 or m != modes[k - 1]]
    assert changes == ["OFFBOARD", "AUTO.LAND", "OFFBOARD"], changes
    rows = read_flight_log(tmp_path / "third" / "flight.csv")
    summary = json.loads((tmp_path / "third" / "summary.json").read_text())
    t0 = next(e["t"] for e in summary["events"] if e["type"] == "took_over")
    first3 = [r for r in rows if t0 <= r.t <= t0 + 3.0]
    p0 = (first3[0].x, first3[0].y, first3[0].z)
    moved = max(math.dist((r.x, r.y, r.z), p0) for r in first3)
    assert moved < 1.5, f"moved {moved:.2f} m in its first 3 s in control"
    assert rows[0].phase == "hold" and rows[-1].phase == "land"
    assert summary["reached_goal"] is True
    assert "takeoff" not in {r.phase for r in rows}


def test_systemd_hears_ready_and_watchdog_pings_that_stop_when_the_loop_stalls(
    tmp_path: Path,
) -> None:
    from mission_service.core.controller import ControlCommand, FlightController
    from mission_service.mission_setup import MissionSetup

    sock_path = tmp_path / "notify.sock"
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(str(sock_path))
    listener.settimeout(0.05)
    # the kernel's arrival time of each datagram (Linux SO_TIMESTAMPNS), not when this thread
    # got round to reading it: on a loaded machine the reader, not the service, runs late
    listener.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    stall = {"on": False}

    class Stalling(FlightController):
        def __init__(self, inner: FlightController) -> None:
            self.__dict__.update(inner.__dict__)

        def step(self, *args: object, **kwargs: object) -> ControlCommand:
            while stall["on"]:
                time.sleep(0.01)
            return super().step(*args, **kwargs)  # type: ignore[arg-type]

    def factory(setup: MissionSetup) -> FlightController:
        return Stalling(setup.controller())

    heard: list[tuple[float, str]] = []

    def listen(until_s: float) -> None:
        while time.time() < until_s:
            try:
                data, ancillary, _, _ = listener.recvmsg(256, socket.CMSG_SPACE(16))
            except TimeoutError:
                continue
            ((_, _, stamp),) = ancillary
            sec, nsec = struct.unpack("qq", stamp[:16])
            heard.append((sec + nsec * 1e-9, data.decode()))

    env = {"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "400000"}
    try:
        with flight(tmp_path, mission=SHORT, controller_factory=factory, environ=env) as f:
            deadline = time.time() + 60.0
            while not any(m == "READY=1" for _, m in heard):
                assert time.time() < deadline, "no READY=1"
                listen(time.time() + 0.2)
            f.wait_until("tracking", lambda: _state(f) == "track", 60.0)
            t0 = time.time()
            listen(t0 + 2.0)
            pings = [t for t, m in heard if m == "WATCHDOG=1" and t >= t0]
            assert len(pings) >= 8 and max(b - a for a, b in itertools.pairwise(pings)) < 0.3
            stall["on"] = True
            t1 = time.time()
            listen(t1 + 1.5)
            stalled = [t for t, m in heard if m == "WATCHDOG=1" and t > t1 + 0.6]
            assert stalled == [], "the watchdog was fed while the control loop was stuck"
            stall["on"] = False
            f.service.request_stop()
            f.finish(30.0)
    finally:
        listener.close()
