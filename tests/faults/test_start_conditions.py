"""Issue 5 leftovers: the ArduPilot flavour, an autopilot already armed at start, and SIGTERM to
a ``mission-service run`` subprocess mid-flight."""

from __future__ import annotations

import csv
import json
import math
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mission_service.config import Config
from mission_service.demo import free_port, stop_process
from tests.faults.conftest import GroundStation
from tests.flight_harness import cfg_port, flight, flight_config, stub_command

pytestmark = pytest.mark.slow
SHORT = {"start": [5.0, 5.0], "goal": [25.0, 25.0]}


def test_ardupilot_guided_with_confirmed_thrust_option_completes(tmp_path: Path) -> None:
    with flight(tmp_path, mission=SHORT, mavlink={"autopilot": "ardupilot"}) as f:
        code = f.finish()
    assert code == 0
    assert f.events("guid_options_set") == [{**f.events("guid_options_set")[0], "value": 8}]
    assert f.events("guid_options_unconfirmed") == []
    assert f.summary()["reached_goal"] is True


def test_already_armed_autopilot_is_not_armed_again(tmp_path: Path, gcs: GroundStation) -> None:
    def arm_first(cfg: Config, relay: object) -> None:
        from sitl_stub.relay import UdpRelay

        assert isinstance(relay, UdpRelay)
        deadline = time.monotonic() + 20.0
        while relay.stub_addr is None:
            assert time.monotonic() < deadline, "the stub never sent anything"
            time.sleep(0.05)
        gcs.command(relay.stub_addr, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    with flight(tmp_path, mission=SHORT, relay_seed=5, before_service=arm_first) as f:
        code = f.finish()
    assert code == 0
    engaged = f.events("engaged")
    assert engaged and engaged[0]["already_armed"] is True
    assert f.summary()["reached_goal"] is True


def test_sigterm_mid_flight_holds_flushes_and_exits_0(tmp_path: Path) -> None:
    cfg = flight_config(free_port(), free_port(socket.SOCK_STREAM), mission=SHORT)
    config_file = tmp_path / "run.toml"
    config_file.write_text(
        "[mission]\n"
        f'terrain = "{cfg.mission.terrain}"\nstart = [5.0, 5.0]\ngoal = [25.0, 25.0]\n'
        f'[mavlink]\nurl = "{cfg.mavlink.url}"\n'
        f'[zenoh]\nlisten = ["{cfg.zenoh.listen[0]}"]\n'
    )
    stub_log = tmp_path / "stub.csv"
    stub = subprocess.Popen(
        stub_command(cfg, cfg_port(cfg), ("--log", str(stub_log)), "sitl_stub"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "mission_service", "run", "--config", str(config_file)]
    run = subprocess.Popen(
        [*cmd, "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 90.0
        while True:
            assert run.poll() is None, run.stderr.read() if run.stderr else ""
            assert time.monotonic() < deadline, "never reached the track phase"
            line = run.stdout.readline() if run.stdout else ""
            if "phase: track" in line:
                break
        time.sleep(2.0)
        run.send_signal(signal.SIGTERM)
        code = run.wait(timeout=30.0)
        time.sleep(1.0)  # let the stub log the mode it was left in
    finally:
        stop_process(run)  # type: ignore[arg-type]
        stop_process(stub)
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    kinds = [e["type"] for e in summary["events"]]
    assert "stop_requested" in kinds
    hold = next(e for e in summary["events"] if e["type"] == "hold_commanded")
    assert hold["result"] == mavlink2.MAV_RESULT_ACCEPTED
    rows = list(csv.DictReader((out / "flight.csv").open()))
    assert any(r["phase"] == "track" for r in rows)  # the log was flushed up to the stop
    with stub_log.open() as fh:
        last = list(csv.DictReader(fh))[-1]
    assert last["mode"] == "AUTO.LOITER" and last["armed"] == "1"


def test_a_vehicle_booted_at_another_heading_keeps_it(tmp_path: Path) -> None:
    """No ``[mission] yaw_deg``: the take-off heading is kept for the whole flight."""
    stub_log = tmp_path / "stub.csv"
    boot_yaw_enu_deg = 120.0
    with flight(
        tmp_path,
        mission=SHORT,
        stub_args=("--yaw-deg", str(boot_yaw_enu_deg), "--log", str(stub_log)),
    ) as f:
        assert f.finish() == 0
    with stub_log.open() as fh:
        rows = [r for r in csv.DictReader(fh) if r["mode"] == "OFFBOARD"]
    assert len(rows) > 200
    worst = 0.0
    for r in rows:
        qw, qx, qy, qz = (float(r[k]) for k in ("qw", "qx", "qy", "qz"))
        yaw_ned = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
        yaw_enu = math.degrees(math.pi / 2 - yaw_ned)
        worst = max(worst, abs((yaw_enu - boot_yaw_enu_deg + 180.0) % 360.0 - 180.0))
    assert worst < 5.0, f"heading wandered {worst:.1f} deg from the take-off heading"
