"""The autopilot link: pure telemetry updates, and over real UDP sockets on 127.0.0.1 who is
believed, garbage, and COMMAND_LONG / COMMAND_ACK with a test thread acting as the autopilot."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mission_service.adapters.autopilot_link import (
    REBOOT_BACKSTEP_MS,
    AutopilotLink,
    Telemetry,
    apply_message,
)
from mission_service.adapters.mavlink_link import MavlinkEndpoint

ARM = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM
ACCEPTED = mavlink2.MAV_RESULT_ACCEPTED
DENIED = mavlink2.MAV_RESULT_DENIED


def _lpn(boot_ms: int, x: float = 1.0) -> Any:
    return mavlink2.MAVLink_local_position_ned_message(boot_ms, x, 2.0, -3.0, 0.1, 0.2, 0.3)


def _heartbeat(mav_type: int, base_mode: int = 0, custom_mode: int = 0) -> Any:
    return mavlink2.MAVLink_heartbeat_message(
        mav_type, mavlink2.MAV_AUTOPILOT_PX4, base_mode, custom_mode, mavlink2.MAV_STATE_ACTIVE, 3
    )


# --- apply_message (pure) ---------------------------------------------------------------------


def test_position_is_taken_in_ned() -> None:
    t, stale = apply_message(Telemetry(), _lpn(5000), now_s=7.0)
    assert not stale
    assert t.position_ned_m is not None and t.velocity_ned_m_s is not None
    np.testing.assert_array_equal(t.position_ned_m, [1.0, 2.0, -3.0])
    np.testing.assert_allclose(t.velocity_ned_m_s, [0.1, 0.2, 0.3], rtol=1e-6)
    assert (t.position_rx_s, t.position_boot_ms, t.any_rx_s) == (7.0, 5000, 7.0)


def test_reordered_position_is_stale_and_dropped() -> None:
    t, _ = apply_message(Telemetry(), _lpn(5000, x=1.0), now_s=1.0)
    older = 5000 - REBOOT_BACKSTEP_MS + 1  # less than a second back: reordering
    t2, stale = apply_message(t, _lpn(older, x=9.0), now_s=1.1)
    assert stale
    assert t2.position_ned_m is not None and t2.position_ned_m[0] == 1.0
    assert (t2.position_boot_ms, t2.position_rx_s, t2.reboots) == (5000, 1.0, 0)
    assert t2.any_rx_s == 1.1  # the link is alive all the same
    same, stale = apply_message(t, _lpn(5000, x=4.0), now_s=1.2)  # equal stamp: not older
    assert not stale and same.position_ned_m is not None and same.position_ned_m[0] == 4.0


def test_large_step_back_is_a_reboot() -> None:
    t, _ = apply_message(Telemetry(), _lpn(90_000, x=1.0), now_s=1.0)
    t2, stale = apply_message(t, _lpn(90_000 - REBOOT_BACKSTEP_MS - 1, x=5.0), now_s=2.0)
    assert not stale
    assert t2.reboots == 1
    assert t2.position_ned_m is not None and t2.position_ned_m[0] == 5.0
    t3, stale = apply_message(t2, _lpn(100, x=6.0), now_s=3.0)
    assert not stale and t3.reboots == 2 and t3.position_boot_ms == 100


@pytest.mark.parametrize("mav_type", [mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER])
def test_heartbeat_of_a_ground_station_is_ignored(mav_type: int) -> None:
    armed = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    t, _ = apply_message(Telemetry(), _heartbeat(mavlink2.MAV_TYPE_QUADROTOR, armed, 6), 1.0)
    assert t.armed and t.custom_mode == 6 and t.heartbeat_rx_s == 1.0
    t2, stale = apply_message(t, _heartbeat(mav_type, 0, 0), 2.0)
    assert not stale
    assert t2.armed and t2.custom_mode == 6 and t2.heartbeat_rx_s == 1.0


def test_attitude_quaternion_is_kept_in_order() -> None:
    msg = mavlink2.MAVLink_attitude_quaternion_message(10, 0.5, -0.5, 0.5, -0.5, 0, 0, 0)
    t, _ = apply_message(Telemetry(), msg, 4.0)
    assert t.attitude_q_ned_frd is not None
    np.testing.assert_array_equal(t.attitude_q_ned_frd, [0.5, -0.5, 0.5, -0.5])
    assert t.attitude_rx_s == 4.0


# --- over UDP on 127.0.0.1 --------------------------------------------------------------------

Policy = Callable[[Any], list[tuple[int, int, int]]]
"""COMMAND_LONG -> the (result, target_system, command) of each ACK to answer with."""


@dataclass
class FakeAutopilot:
    """System 1 component 1 on its own socket, answering COMMAND_LONG from a thread."""

    endpoint: MavlinkEndpoint
    policy: Policy = lambda msg: [(ACCEPTED, 1, int(msg.command))]
    commands: list[Any] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="fake-autopilot", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            assert not self._thread.is_alive()

    def _loop(self) -> None:
        while not self._stop.is_set():
            for msg in self.endpoint.receive(0.02):
                if msg.get_type() != "COMMAND_LONG":
                    continue
                self.commands.append(msg)
                for result, target, command in self.policy(msg):
                    ack = mavlink2.MAVLink_command_ack_message(command, result, 0, 0, target, 191)
                    self.endpoint.send(ack)


@dataclass
class Rig:
    link: AutopilotLink
    service_port: int
    autopilot: FakeAutopilot


def _wait_for(condition: Callable[[], bool], timeout_s: float = 3.0) -> None:
    deadline = time.monotonic() + timeout_s
    done = threading.Event()
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        done.wait(0.005)


@pytest.fixture
def rig() -> Iterator[Rig]:
    service_ep = MavlinkEndpoint("udpin:127.0.0.1:0", 1, 191)
    port = service_ep.local_port
    ap_ep = MavlinkEndpoint(f"udpout:127.0.0.1:{port}", 1, 1)
    link = AutopilotLink(service_ep, 1, time.monotonic)
    autopilot = FakeAutopilot(ap_ep)
    link.start()
    autopilot.start()
    try:
        ap_ep.send(_heartbeat(mavlink2.MAV_TYPE_QUADROTOR))  # the autopilot dials in
        _wait_for(lambda: link.snapshot().heartbeat_rx_s > float("-inf"))
        yield Rig(link, port, autopilot)
    finally:
        autopilot.stop()
        link.close()
        ap_ep.close()


def test_foreign_system_and_component_are_counted_not_believed(rig: Rig) -> None:
    intruders = [
        MavlinkEndpoint(f"udpout:127.0.0.1:{rig.service_port}", 2, 1),  # another vehicle
        MavlinkEndpoint(f"udpout:127.0.0.1:{rig.service_port}", 1, 100),  # a camera on ours
    ]
    try:
        for ep in intruders:
            ep.send(_lpn(1000, x=66.0))
            ep.send(_heartbeat(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_MODE_FLAG_SAFETY_ARMED))
        _wait_for(lambda: rig.link.counters.foreign_messages >= 4)
    finally:
        for ep in intruders:
            ep.close()
    snap = rig.link.snapshot()
    assert snap.position_ned_m is None and not snap.armed
    assert rig.link.counters.by_reason["foreign:2/1"] == 2
    assert rig.link.counters.by_reason["foreign:1/100"] == 2
    rig.autopilot.endpoint.send(_lpn(2000, x=3.0))
    _wait_for(lambda: rig.link.snapshot().position_ned_m is not None)
    pos = rig.link.snapshot().position_ned_m
    assert pos is not None and pos[0] == 3.0


def test_garbage_is_counted_and_never_crashes(rig: Rig) -> None:
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rng = np.random.default_rng(5)
        for _ in range(20):
            raw.sendto(
                rng.integers(0, 256, 200, dtype=np.uint8).tobytes(), ("127.0.0.1", rig.service_port)
            )
        raw.sendto(
            b"\xfd\x09\x00\x00\x00\x01\x01\x00\x00\x00truncated", ("127.0.0.1", rig.service_port)
        )
        _wait_for(lambda: rig.link.counters.bad_data >= 20)
    finally:
        raw.close()
    # The link still works. The codec keeps a truncated frame's bytes across datagrams, so the
    # first datagram after one can be eaten by it (reported: MavlinkEndpoint should reset its parser
    # per datagram); the next ones are believed.
    for attempt in range(3):
        rig.autopilot.endpoint.send(_lpn(3000 + attempt, x=-2.5))
        with contextlib.suppress(AssertionError):
            _wait_for(lambda: rig.link.snapshot().position_ned_m is not None, timeout_s=0.5)
            break
    pos = rig.link.snapshot().position_ned_m
    assert pos is not None and pos[0] == -2.5
    assert rig.link.command_long(ARM, (1.0,), timeout_s=1.0) == ACCEPTED


def test_command_long_returns_the_ack_result(rig: Rig) -> None:
    assert rig.link.command_long(ARM, (1.0, 21196.0), timeout_s=1.0) == ACCEPTED
    (cmd,) = rig.autopilot.commands
    assert (cmd.target_system, cmd.target_component, cmd.command) == (1, 1, ARM)
    assert (cmd.param1, cmd.param2, cmd.param7, cmd.confirmation) == (1.0, 21196.0, 0.0, 0)
    assert (cmd.get_srcSystem(), cmd.get_srcComponent()) == (1, 191)


def test_in_progress_is_not_the_answer(rig: Rig) -> None:
    rig.autopilot.policy = lambda msg: [
        (mavlink2.MAV_RESULT_IN_PROGRESS, 1, int(msg.command)),
        (ACCEPTED, 1, int(msg.command)),
    ]
    assert rig.link.command_long(ARM, (1.0,), timeout_s=1.0) == ACCEPTED


def test_retries_until_an_ack_arrives(rig: Rig) -> None:
    # The autopilot ignores the first attempt and denies the second.
    rig.autopilot.policy = lambda msg: [(DENIED, 1, int(msg.command))] if msg.confirmation else []
    assert rig.link.command_long(ARM, (1.0,), timeout_s=0.2, retries=3) == DENIED
    assert [c.confirmation for c in rig.autopilot.commands] == [0, 1]


def test_no_ack_gives_none_after_every_retry(rig: Rig) -> None:
    rig.autopilot.policy = lambda msg: []
    t0 = time.monotonic()
    assert rig.link.command_long(ARM, (1.0,), timeout_s=0.15, retries=3) is None
    assert time.monotonic() - t0 >= 3 * 0.15
    _wait_for(lambda: len(rig.autopilot.commands) == 3)
    assert [c.confirmation for c in rig.autopilot.commands] == [0, 1, 2]


def test_ack_for_another_system_or_command_is_ignored(rig: Rig) -> None:
    other_cmd = mavlink2.MAV_CMD_DO_SET_MODE
    rig.autopilot.policy = lambda msg: [(ACCEPTED, 2, int(msg.command)), (ACCEPTED, 1, other_cmd)]
    assert rig.link.command_long(ARM, (1.0,), timeout_s=0.15, retries=2) is None
    _wait_for(lambda: rig.link.counters.by_reason.get("ack_for_other", 0) == 2)
    assert len(rig.autopilot.commands) == 2
