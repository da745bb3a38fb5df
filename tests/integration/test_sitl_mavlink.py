"""The SITL stub over MAVLink 2 / UDP on 127.0.0.1, driven by plain pymavlink as a GCS would."""

from __future__ import annotations

import csv
import json
import os
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from mission_service.adapters.terrain_files import BUNDLED_TERRAIN, load_terrain
from sitl_stub.autopilot import Autopilot, AutopilotConfig, Flavour, px4_custom_mode
from sitl_stub.cli import build_link, build_parser
from sitl_stub.dynamics import QuadState, Simulator
from sitl_stub.link import SitlLink
from sitl_stub.params import VehicleParams
from tests.support import wait_for

CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
LOITER = px4_custom_mode(4, 3)
LAND = px4_custom_mode(4, 6)
OFFBOARD = px4_custom_mode(6)


class Gcs:
    """A ground station (or companion) on a free loopback port."""

    def __init__(self, system_id: int = 255, component_id: int = 190) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = int(self.sock.getsockname()[1])
        self.tx = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True
        self.peer: tuple[str, int] | None = None
        self.raw: list[bytes] = []

    def close(self) -> None:
        self.sock.close()

    def messages(self, timeout_s: float) -> Iterator[Any]:
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            if not select.select([self.sock], [], [], left)[0]:
                return
            data, self.peer = self.sock.recvfrom(65535)
            self.raw.append(data)
            yield from self.rx.parse_buffer(data) or []

    def wait(
        self, kind: str, timeout_s: float = 5.0, where: Callable[[Any], bool] = lambda m: True
    ) -> Any:
        for msg in self.messages(timeout_s):
            if msg.get_type() == kind and where(msg):
                return msg
        raise AssertionError(f"no {kind} within {timeout_s} s")

    def send_raw(self, data: bytes) -> None:
        if self.peer is None:
            self.wait("HEARTBEAT")
        assert self.peer is not None
        self.sock.sendto(data, self.peer)

    def send(self, msg: Any) -> None:
        self.send_raw(msg.pack(self.tx))

    def command(self, command: int, *params: float, target: int = 1, component: int = 1) -> None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self.send(self.tx.command_long_encode(target, component, command, 0, *p))

    def ack(self, command: int, timeout_s: float = 5.0) -> Any:
        return self.wait("COMMAND_ACK", timeout_s, lambda m: m.command == command)

    def setpoint(self, thrust: float = 0.5, type_mask: int = 128) -> None:
        self.send(
            self.tx.set_attitude_target_encode(0, 1, 1, type_mask, [1, 0, 0, 0], 0, 0, 0, thrust)
        )


def _stub(gcs: Gcs, flavour: Flavour = Flavour.PX4, **kwargs: Any) -> SitlLink:
    params = VehicleParams()
    sim = Simulator(params, state=QuadState())
    ap = Autopilot(AutopilotConfig(flavour=flavour), params)
    return SitlLink(sim, ap, f"udpout:127.0.0.1:{gcs.port}", **kwargs).start()


@pytest.fixture
def gcs() -> Iterator[Gcs]:
    station = Gcs()
    yield station
    station.close()


def test_heartbeat_content_and_mavlink2(gcs: Gcs) -> None:
    with _stub(gcs, speed=4.0):
        hb = gcs.wait("HEARTBEAT")
        assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
        assert hb.type == mavlink.MAV_TYPE_QUADROTOR
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
        assert hb.base_mode & CUSTOM and not hb.base_mode & ARMED
        assert hb.custom_mode == LOITER
        assert hb.system_status == mavlink.MAV_STATE_STANDBY
        assert gcs.raw and all(d[0] == 0xFD for d in gcs.raw)  # MAVLink 2 magic


def test_arming_ack_and_heartbeat(gcs: Gcs) -> None:
    with _stub(gcs, speed=4.0):
        gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        ack = gcs.ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED
        assert ack.target_system == 255 and ack.target_component == 190
        hb = gcs.wait("HEARTBEAT", where=lambda m: m.base_mode & ARMED)
        assert hb.system_status == mavlink.MAV_STATE_ACTIVE
        disarm = gcs.tx.command_int_encode(1, 1, 0, 400, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        gcs.send(disarm)
        assert gcs.ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM).result == mavlink.MAV_RESULT_ACCEPTED
        assert gcs.wait("HEARTBEAT").base_mode & ARMED == 0
        gcs.send(gcs.tx.set_mode_encode(1, CUSTOM, px4_custom_mode(3)))
        assert gcs.ack(mavlink.MAV_CMD_DO_SET_MODE).result == mavlink.MAV_RESULT_ACCEPTED
        assert gcs.wait("HEARTBEAT").custom_mode == px4_custom_mode(3)
        gcs.command(mavlink.MAV_CMD_DO_FENCE_ENABLE, 1)
        assert gcs.ack(mavlink.MAV_CMD_DO_FENCE_ENABLE).result == mavlink.MAV_RESULT_UNSUPPORTED


def test_offboard_refused_without_stream_accepted_with_one_lockstep(gcs: Gcs) -> None:
    with _stub(gcs, lockstep_rate_hz=50.0) as link:
        gcs.command(mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, 6)
        refused = gcs.ack(mavlink.MAV_CMD_DO_SET_MODE)
        assert refused.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        for _ in range(60):  # 60 x 20 ms = 1.2 s of sim time at 50 Hz
            gcs.setpoint()
        stamps = [m.time_boot_ms for m in gcs.messages(0.3) if hasattr(m, "time_boot_ms")]
        assert 1180 <= max(stamps) <= 1200  # lock-step: 60 x 20 ms, then the clock stands
        assert link.sim.t_s == pytest.approx(1.2, abs=1e-9)
        gcs.command(mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, 6)
        assert gcs.ack(mavlink.MAV_CMD_DO_SET_MODE).result == mavlink.MAV_RESULT_ACCEPTED
        gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert gcs.ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM).result == mavlink.MAV_RESULT_ACCEPTED
        for _ in range(50):
            gcs.setpoint(thrust=0.8)
        hb = gcs.wait("HEARTBEAT", where=lambda m: m.base_mode & ARMED)
        assert hb.custom_mode == OFFBOARD
        target = gcs.wait("ATTITUDE_TARGET", where=lambda m: m.time_boot_ms > 1300)
        assert target.type_mask == 128 and target.thrust == pytest.approx(0.8)
        assert link.sim.state.position_ned_m[2] < -0.1  # it took off


def test_offboard_loss_failsafe_lands_with_statustext(gcs: Gcs) -> None:
    with _stub(gcs, speed=4.0):
        gcs.wait("HEARTBEAT")
        sim_ms = 0
        while sim_ms < 1500:  # stream for 1.5 s of sim time, whatever the machine's load
            gcs.setpoint()
            for msg in gcs.messages(0.01):  # paces the stream: ~25 Hz of sim time at speed 4
                sim_ms = max(sim_ms, getattr(msg, "time_boot_ms", 0))
        gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        gcs.command(mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, 6)
        assert gcs.ack(mavlink.MAV_CMD_DO_SET_MODE).result == mavlink.MAV_RESULT_ACCEPTED
        text = gcs.wait("STATUSTEXT", timeout_s=5.0, where=lambda m: "offboard" in m.text.lower())
        assert text.severity <= mavlink.MAV_SEVERITY_WARNING
        hb = gcs.wait("HEARTBEAT")
        assert hb.custom_mode == LAND


def _rate_hz(gcs: Gcs, kind: str, count: int) -> float:
    stamps = [gcs.wait(kind).time_boot_ms for _ in range(count)]
    return float((count - 1) / ((stamps[-1] - stamps[0]) / 1000.0))


def _untimed_rate_hz(gcs: Gcs, kind: str, count: int) -> float:
    """The rate of a message without ``time_boot_ms``, stamped by the telemetry of its tick."""
    stamps: list[int] = []
    now_ms = -1
    for msg in gcs.messages(30.0):
        now_ms = getattr(msg, "time_boot_ms", now_ms)
        if msg.get_type() == kind and now_ms >= 0:
            stamps.append(now_ms)
            if len(stamps) == count:
                break
    return float((count - 1) / ((stamps[-1] - stamps[0]) / 1000.0))


def test_message_intervals_are_honoured(gcs: Gcs) -> None:
    with _stub(gcs, speed=4.0):
        assert _rate_hz(gcs, "LOCAL_POSITION_NED", 31) == pytest.approx(30.0, rel=0.05)
        gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 100_000)
        assert gcs.ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL).result == mavlink.MAV_RESULT_ACCEPTED
        assert _rate_hz(gcs, "LOCAL_POSITION_NED", 11) == pytest.approx(10.0, rel=0.05)
        gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 31, -1)
        assert gcs.ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL).result == mavlink.MAV_RESULT_ACCEPTED
        seen = [m.get_type() for m in gcs.messages(0.75)]  # 3 s of sim time
        assert "ATTITUDE_QUATERNION" not in seen and "HEARTBEAT" in seen
        gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 31, 0)
        assert _rate_hz(gcs, "ATTITUDE_QUATERNION", 26) == pytest.approx(50.0, rel=0.05)
        gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 24, 100_000)  # GPS_RAW_INT: no GPS
        assert gcs.ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL).result == mavlink.MAV_RESULT_DENIED


def test_landed_state_is_a_stream_and_its_interval_can_be_read_back(gcs: Gcs) -> None:
    with _stub(gcs, speed=4.0):
        state = gcs.wait("EXTENDED_SYS_STATE")
        assert state.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
        assert _untimed_rate_hz(gcs, "EXTENDED_SYS_STATE", 3) == pytest.approx(1.0, rel=0.05)
        gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 245, 100_000)
        assert gcs.ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL).result == mavlink.MAV_RESULT_ACCEPTED
        assert _untimed_rate_hz(gcs, "EXTENDED_SYS_STATE", 11) == pytest.approx(10.0, rel=0.05)
        for msg_id, expected in ((245, 100_000), (32, 33_333), (24, 0)):
            gcs.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, msg_id)
            assert (
                gcs.ack(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL).result == mavlink.MAV_RESULT_ACCEPTED
            )
            answer = gcs.wait("MESSAGE_INTERVAL", where=lambda m, i=msg_id: m.message_id == i)
            assert answer.interval_us == expected
        gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 245, -1)
        gcs.ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL)
        gcs.command(mavlink.MAV_CMD_GET_MESSAGE_INTERVAL, 245)
        assert gcs.wait("MESSAGE_INTERVAL").interval_us == -1


def test_without_landed_state_there_is_no_extended_sys_state(gcs: Gcs) -> None:
    with _stub(gcs, speed=4.0, landed_state=False):
        seen = {m.get_type() for m in gcs.messages(1.0)}  # 4 s of sim time
        assert "HEARTBEAT" in seen and "EXTENDED_SYS_STATE" not in seen
        gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 245, 100_000)
        assert gcs.ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL).result == mavlink.MAV_RESULT_DENIED


@pytest.mark.parametrize(
    ("flavour", "name"), [(Flavour.PX4, "MPC_THR_HOVER"), (Flavour.ARDUPILOT, "MOT_THST_HOVER")]
)
def test_hover_thrust_parameter_by_name_index_and_list(
    gcs: Gcs, flavour: Flavour, name: str
) -> None:
    params = VehicleParams(hover_thrust=0.37)
    sim = Simulator(params, state=QuadState())
    ap = Autopilot(AutopilotConfig(flavour=flavour), params)
    with SitlLink(sim, ap, f"udpout:127.0.0.1:{gcs.port}", speed=4.0).start():
        gcs.send(gcs.tx.param_request_read_encode(1, 1, name.encode(), -1))
        by_name = gcs.wait("PARAM_VALUE", where=lambda m: m.param_id == name)
        assert by_name.param_value == pytest.approx(0.37)
        assert by_name.param_type == mavlink.MAV_PARAM_TYPE_REAL32
        gcs.send(gcs.tx.param_request_read_encode(1, 1, b"", by_name.param_index))
        assert gcs.wait("PARAM_VALUE").param_id == name
        gcs.send(gcs.tx.param_request_list_encode(1, 1))
        listed = [gcs.wait("PARAM_VALUE") for _ in range(by_name.param_count)]
        assert {m.param_id for m in listed} >= {name} and len(listed) == by_name.param_count


def test_statustext_and_state_are_logged(gcs: Gcs, tmp_path: Any) -> None:
    texts, states = tmp_path / "texts.csv", tmp_path / "state.jsonl"
    service = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    long_text = "Mission startup: replanned around a zone at (30, 30) r=5, 2 s late"
    assert len(long_text) > 50
    with _stub(gcs, speed=4.0, statustext_log=texts, state_log=states) as link:
        gcs.wait("HEARTBEAT")
        gcs.send_raw(service.statustext_encode(6, b"Mission startup: started").pack(service))
        for seq, start in enumerate(range(0, len(long_text), 50)):
            chunk = long_text[start : start + 50].encode()
            gcs.send_raw(service.statustext_encode(4, chunk, 7, seq).pack(service))
        stranger = mavlink.MAVLink(None, srcSystem=9, srcComponent=191)
        gcs.send_raw(stranger.statustext_encode(2, b"not ours").pack(stranger))
        gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 20_000)
        gcs.ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL)
        gcs.send(
            gcs.tx.param_set_encode(1, 1, b"COM_DISARM_LAND", 5.0, mavlink.MAV_PARAM_TYPE_REAL32)
        )
        gcs.wait("PARAM_VALUE")
        gcs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 0)
        gcs.ack(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL)
        assert wait_for(lambda: link.foreign_messages == 1)
    with texts.open() as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["system"], r["component"], r["severity"], r["text"]) for r in rows] == [
        ("1", "191", "6", "Mission startup: started"),
        ("1", "191", "4", long_text),
    ]
    lines = [json.loads(line) for line in states.read_text().splitlines()]
    assert [line["event"] for line in lines] == [
        "start",
        "interval LOCAL_POSITION_NED",
        "param COM_DISARM_LAND",
        "interval LOCAL_POSITION_NED",
        "stop",
    ]
    assert lines[1]["intervals_us"]["LOCAL_POSITION_NED"] == 20_000
    assert lines[0]["intervals_us"] == lines[-1]["intervals_us"]  # restored
    assert (
        lines[0]["params"]["COM_DISARM_LAND"] == 2.0
        and lines[-1]["params"]["COM_DISARM_LAND"] == 5.0
    )


def test_garbage_bytes_are_survived_and_counted(gcs: Gcs) -> None:
    rng = np.random.default_rng(5)
    with _stub(gcs, speed=4.0) as link:
        gcs.wait("HEARTBEAT")
        good = gcs.tx.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs.tx)
        gcs.send_raw(good[:-3])  # truncated
        gcs.send_raw(bytes([0xFD]) + good[1:5] + b"\xff" * 40)  # bad CRC / length
        for _ in range(50):
            gcs.send_raw(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8).tobytes())
        gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        assert gcs.ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM).result == mavlink.MAV_RESULT_ACCEPTED
        status = gcs.wait("SYS_STATUS", where=lambda m: m.errors_comm > 0)
        assert status.errors_comm > 0 and link.parse_errors > 0
        assert link.autopilot.armed


def test_foreign_system_ids_are_ignored(gcs: Gcs) -> None:
    with _stub(gcs, speed=4.0) as link:
        gcs.wait("HEARTBEAT")
        foreign = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
        arm = foreign.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        gcs.send_raw(arm.pack(foreign))
        with pytest.raises(AssertionError):
            gcs.ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, timeout_s=0.5)
        assert not link.autopilot.armed and link.foreign_messages == 1
        gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=7)  # not addressed to it
        gcs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, component=100)  # a camera's
        with pytest.raises(AssertionError):
            gcs.ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, timeout_s=0.5)
        companion = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
        gcs.send_raw(
            companion.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(companion)
        )
        ack = gcs.ack(mavlink.MAV_CMD_COMPONENT_ARM_DISARM)
        assert ack.result == mavlink.MAV_RESULT_ACCEPTED and ack.target_component == 191


def test_ardupilot_flavour_params_and_guided(gcs: Gcs) -> None:
    with _stub(gcs, Flavour.ARDUPILOT, speed=4.0):
        hb = gcs.wait("HEARTBEAT")
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.custom_mode == 0
        gcs.send(gcs.tx.param_set_encode(1, 1, b"GUID_OPTIONS", 8.0, mavlink.MAV_PARAM_TYPE_INT32))
        value = gcs.wait("PARAM_VALUE")
        assert value.param_id == "GUID_OPTIONS" and value.param_value == 8.0
        gcs.send(gcs.tx.param_request_read_encode(1, 1, b"GUID_OPTIONS", -1))
        assert gcs.wait("PARAM_VALUE").param_value == 8.0
        gcs.command(mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, 4)
        assert gcs.ack(mavlink.MAV_CMD_DO_SET_MODE).result == mavlink.MAV_RESULT_ACCEPTED
        assert gcs.wait("HEARTBEAT", where=lambda m: m.custom_mode == 4)
        gcs.command(mavlink.MAV_CMD_NAV_LAND)
        assert gcs.ack(mavlink.MAV_CMD_NAV_LAND).result == mavlink.MAV_RESULT_ACCEPTED
        assert gcs.wait("HEARTBEAT", where=lambda m: m.custom_mode == 9)


def test_cli_subprocess_serves_and_stops_on_sigterm(gcs: Gcs, tmp_path: Any) -> None:
    log = tmp_path / "sitl.csv"
    cmd = [sys.executable, "-m", "sitl_stub", "--mavlink", f"udpout:127.0.0.1:{gcs.port}"]
    cmd += ["--speed", "4", "--start", "1,2,0", "--log", str(log)]
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)
    try:
        gcs.wait("HEARTBEAT", timeout_s=20.0)
        pos = gcs.wait("LOCAL_POSITION_NED")
        assert (pos.x, pos.y, pos.z) == pytest.approx((2.0, 1.0, 0.0))  # ENU start -> NED
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert log.read_text().splitlines()[0].startswith("t,mode,armed,n,e,d")


def test_cli_bad_input_exits_2(tmp_path: Any) -> None:
    bad = tmp_path / "bad.npz"
    bad.write_text("not a terrain")
    for args in (["--start", "1,x"], ["--terrain", str(bad), "--home", "1,1"], ["--speed", "-1"]):
        proc = subprocess.run(
            [sys.executable, "-m", "sitl_stub", "--mavlink", "udpout:127.0.0.1:9", *args],
            capture_output=True,
            text=True,
            timeout=20,
            env={**os.environ, "PYTHONPATH": os.getcwd()},
        )
        assert proc.returncode == 2, args
        assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


@pytest.mark.parametrize("offset_m", [0.0, 1.0, -1.0])
def test_cli_terrain_start_rests_on_the_true_ground(offset_m: float) -> None:
    """The true ground is the terrain plus ``--ground-offset-m``; the origin stays on the
    terrain at home (so a service reading the plain terrain is wrong by the offset)."""
    argv = ["--mavlink", "udpout:127.0.0.1:9", "--terrain", str(BUNDLED_TERRAIN)]
    argv += ["--home", "20,25", "--start", "3,-4", "--ground-offset-m", str(offset_m)]
    link = build_link(build_parser().parse_args(argv))
    try:
        terrain = load_terrain(BUNDLED_TERRAIN)
        above_home = float(terrain.height_at(23.0, 21.0) - terrain.height_at(20.0, 25.0))
        n, e, d = link.sim.state.position_ned_m
        assert (n, e) == (-4.0, 3.0) and d == pytest.approx(-above_home - offset_m, abs=1e-12)
        assert link.sim.state.on_ground
        assert link.sim.ground_down_m(0.0, 0.0) == pytest.approx(-offset_m, abs=1e-12)
    finally:
        link.stop()
