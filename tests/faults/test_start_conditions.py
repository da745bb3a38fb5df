"""Start-up and shutdown wiring in real time: the ArduPilot flavour's GUID_OPTIONS exchange, a
signal to a ``mission-service run`` subprocess mid-flight, and an output folder that cannot be
written (refused before anything reaches the autopilot). An autopilot armed at start and the
boot heading are mission logic, flown in lock-step (``tests/lockstep``)."""

from __future__ import annotations

import csv
import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mission_service.demo import free_port, stop_process
from tests.flight_harness import cfg_port, flight, flight_config, stub_command

pytestmark = pytest.mark.slow
SHORT = {"start": [5.0, 5.0], "goal": [18.0, 18.0], "hold_s": 0.5}


def test_an_ardupilot_found_on_the_link_is_flown_as_it_is_and_left_as_it_was(
    tmp_path: Path,
) -> None:
    """``autopilot = "auto"`` finds ArduPilot in the heartbeat; its MOT_THST_HOVER (0.35, the
    config says 0.5) is what is flown with; its angle boost is compensated (tracking as good as
    ever); GUID_OPTIONS and the stream intervals are what they were once the service has gone;
    the ground station saw the service's STATUSTEXTs."""
    state_log, texts = tmp_path / "state.jsonl", tmp_path / "texts.csv"
    stub_args = (
        "--autopilot",
        "ardupilot",
        "--hover-thrust",
        "0.35",
        "--state-log",
        str(state_log),
        "--statustext-log",
        str(texts),
    )
    with flight(tmp_path, mission=SHORT, stub_args=stub_args) as f:
        code = f.finish()
        time.sleep(0.5)  # the stub logs what the shutdown restored
    assert code == 0
    hover = f.events("hover_thrust")
    assert hover and hover[0]["source"] == "MOT_THST_HOVER"
    assert hover[0]["value"] == pytest.approx(0.35, abs=1e-6)  # a float32 parameter
    assert [e["value"] for e in f.events("guid_options_set")] == [8]
    summary = f.summary()
    assert summary["reached_goal"] is True
    assert summary["max_error_m"] <= 0.3, summary["max_error_m"]
    states = [json.loads(line) for line in state_log.read_text().splitlines()]
    first, last = states[0], states[-1]
    assert last["params"]["GUID_OPTIONS"] == first["params"]["GUID_OPTIONS"] == 0
    assert last["intervals_us"] == first["intervals_us"]
    assert any(s["intervals_us"] != first["intervals_us"] for s in states)  # it did change them
    with texts.open() as fh:
        sent = [row["text"] for row in csv.DictReader(fh)]
    assert any("mission_started" in t for t in sent) and any("mission_completed" in t for t in sent)


def test_a_flavour_that_contradicts_the_heartbeat_exits_2_before_any_command(
    tmp_path: Path,
) -> None:
    cfg = flight_config(free_port(), free_port(socket.SOCK_STREAM), mission=SHORT)
    config_file = tmp_path / "run.toml"
    config_file.write_text(
        f'[mission]\nterrain = "{cfg.mission.terrain}"\n'
        f'[mavlink]\nurl = "{cfg.mavlink.url}"\nautopilot = "px4"\n'
        f'[zenoh]\nlisten = ["{cfg.zenoh.listen[0]}"]\n'
    )
    stub_log, state_log = tmp_path / "stub.csv", tmp_path / "state.jsonl"
    args = ("--autopilot", "ardupilot", "--log", str(stub_log), "--state-log", str(state_log))
    stub = subprocess.Popen(
        stub_command(cfg, cfg_port(cfg), args, "sitl_stub"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        cmd = [sys.executable, "-m", "mission_service", "run", "--config", str(config_file)]
        done = subprocess.run(
            [*cmd, "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=60
        )
        time.sleep(0.5)
    finally:
        stop_process(stub)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "px4" in lines[0] and "ardupilot" in lines[0], done.stderr
    with stub_log.open() as fh:
        rows = list(csv.DictReader(fh))
    assert rows and all(r["armed"] == "0" and r["mode"] == "STABILIZE" for r in rows)
    states = [json.loads(line) for line in state_log.read_text().splitlines()]
    assert all(s["params"] == states[0]["params"] for s in states)
    assert all(s["intervals_us"] == states[0]["intervals_us"] for s in states)


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_mid_flight_holds_flushes_and_exits_0(tmp_path: Path, signum: int) -> None:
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
        run.send_signal(signum)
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


def test_an_output_folder_that_cannot_be_written_exits_2_before_arming(tmp_path: Path) -> None:
    cfg = flight_config(free_port(), free_port(socket.SOCK_STREAM), mission=SHORT)
    config_file = tmp_path / "run.toml"
    config_file.write_text(
        f'[mission]\nterrain = "{cfg.mission.terrain}"\n'
        f'[mavlink]\nurl = "{cfg.mavlink.url}"\n[zenoh]\nlisten = ["{cfg.zenoh.listen[0]}"]\n'
    )
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder\n")
    stub_log = tmp_path / "stub.csv"
    stub = subprocess.Popen(
        stub_command(cfg, cfg_port(cfg), ("--log", str(stub_log)), "sitl_stub"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        cmd = [sys.executable, "-m", "mission_service", "run", "--config", str(config_file)]
        done = subprocess.run(
            [*cmd, "--out", str(blocker / "out")], capture_output=True, text=True, timeout=60
        )
        time.sleep(0.5)  # the stub logs at 50 Hz: its rows cover the whole attempt
    finally:
        stop_process(stub)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "--out" in lines[0] and "a-file" in lines[0], done.stderr
    with stub_log.open() as fh:
        rows = list(csv.DictReader(fh))
    assert rows and all(r["armed"] == "0" and r["mode"] == "AUTO.LOITER" for r in rows)
