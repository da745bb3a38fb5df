"""Garbage and spoofing on the service's MAVLink port: ``AutopilotLink`` over real UDP sockets on
127.0.0.1. Bytes that are not MAVLink, truncated frames and messages from the wrong system or
component are counted and never acted on."""

from __future__ import annotations

import select
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mission_service.adapters.autopilot_link import AutopilotLink
from mission_service.adapters.mavlink_link import MavlinkEndpoint
from mission_service.config import MavlinkConfig
from tests.support import wait_for

pytestmark = pytest.mark.timeout(60)

ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
ARM = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM


class Sender:
    """A raw UDP socket with a plain pymavlink codec of a given (system, component)."""

    def __init__(self, port: int, system: int, component: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = port
        self.mav = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)

    def frame(self, msg: Any) -> bytes:
        return bytes(msg.pack(self.mav))

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, ("127.0.0.1", self.port))

    def send(self, msg: Any) -> None:
        self.send_raw(self.frame(msg))

    def heartbeat(self, base_mode: int) -> Any:
        return self.mav.heartbeat_encode(
            mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, base_mode, 0, 4
        )

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def link() -> Iterator[tuple[AutopilotLink, Sender]]:
    ep = MavlinkEndpoint.from_config(MavlinkConfig(url="udpin:127.0.0.1:0"), {})
    lnk = AutopilotLink(ep, 1, time.monotonic)
    autopilot = Sender(ep.local_port, 1, 1)
    lnk.start()
    try:
        autopilot.send(autopilot.heartbeat(ARMED))  # the real autopilot: armed
        assert wait_for(lambda: lnk.snapshot().armed)
        yield lnk, autopilot
    finally:
        lnk.close()
        autopilot.close()


def test_spoofed_ack_from_another_system_never_satisfies_command_long(
    link: tuple[AutopilotLink, Sender],
) -> None:
    lnk, autopilot = link
    spoofer = Sender(autopilot.port, 42, 1)
    stop = threading.Event()

    def spam() -> None:  # ACKs for our command, addressed to us, from the wrong system
        ack = spoofer.mav.command_ack_encode(ARM, mavlink2.MAV_RESULT_ACCEPTED, 0, 0, 1, 191)
        while not stop.is_set():
            spoofer.send(ack)
            stop.wait(0.01)

    thread = threading.Thread(target=spam, daemon=True)
    thread.start()
    try:
        assert lnk.command_long(ARM, (1.0,), timeout_s=0.3, retries=2) is None
    finally:
        stop.set()
        thread.join(timeout=2.0)
        spoofer.close()
    assert lnk.counters.by_reason.get("foreign:42/1", 0) > 10


def test_ack_from_our_autopilot_for_another_target_is_ignored(
    link: tuple[AutopilotLink, Sender],
) -> None:
    lnk, autopilot = link
    stray = autopilot.mav.command_ack_encode(ARM, mavlink2.MAV_RESULT_ACCEPTED, 0, 0, 7, 191)
    autopilot.send(stray)
    assert wait_for(lambda: lnk.counters.by_reason.get("ack_for_other", 0) == 1)
    assert lnk.command_long(ARM, (1.0,), timeout_s=0.2, retries=1) is None


def test_spoofed_disarmed_heartbeat_from_another_system_changes_nothing(
    link: tuple[AutopilotLink, Sender],
) -> None:
    lnk, autopilot = link
    before = lnk.snapshot()
    for system, component in ((42, 1), (1, 100), (255, 190)):
        spoofer = Sender(autopilot.port, system, component)
        try:
            spoofer.send(spoofer.heartbeat(0))
            spoofer.send(spoofer.mav.local_position_ned_encode(10**6, 99.0, 99.0, -99.0, 0, 0, 0))
        finally:
            spoofer.close()
    assert wait_for(lambda: lnk.counters.foreign_messages >= 6)
    after = lnk.snapshot()
    assert after.armed and after.heartbeat_rx_s == before.heartbeat_rx_s
    assert after.position_ned_m is None


def test_garbage_and_truncated_frames_are_counted_and_the_link_still_works(
    link: tuple[AutopilotLink, Sender],
) -> None:
    lnk, autopilot = link
    rng = np.random.default_rng(11)
    junk = Sender(autopilot.port, 1, 1)
    good = junk.frame(junk.mav.local_position_ned_encode(100, 1.0, 2.0, -3.0, 0, 0, 0))
    try:
        for n in range(1, len(good)):  # every truncation of a valid frame
            junk.send_raw(good[:n])
        for _ in range(200):
            junk.send_raw(rng.integers(0, 256, int(rng.integers(1, 600)), dtype=np.uint8).tobytes())
        flipped = bytearray(good)
        flipped[12] ^= 0xFF  # a payload byte: the CRC fails
        junk.send_raw(bytes(flipped))
    finally:
        junk.close()
    assert wait_for(lambda: lnk.counters.bad_data >= 50)
    assert lnk.snapshot().position_ned_m is None
    autopilot.send(autopilot.mav.local_position_ned_encode(5000, -2.5, 0, 0, 0, 0, 0))
    assert wait_for(lambda: lnk.snapshot().position_ned_m is not None)
    pos = lnk.snapshot().position_ned_m
    assert pos is not None and pos[0] == pytest.approx(-2.5)


@pytest.mark.parametrize(("system", "component"), [(42, 1), (1, 100), (1, 191), (1, 0), (255, 190)])
def test_garbage_or_a_stranger_from_another_port_does_not_divert_the_outgoing_stream(
    link: tuple[AutopilotLink, Sender], system: int, component: int
) -> None:
    """Issue 15: a message from any component of our system used to move the reply address,
    although the link then dropped it as foreign. Only our autopilot (1/1) may."""
    lnk, autopilot = link
    intruder = Sender(autopilot.port, system, component)
    try:
        intruder.send_raw(b"\xfd" + bytes(40))
        intruder.send(intruder.heartbeat(0))
        assert wait_for(lambda: lnk.counters.foreign_messages >= 1)
        lnk.send(lnk.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
        assert select.select([autopilot.sock], [], [], 2.0)[0]  # still to the autopilot
        assert not select.select([intruder.sock], [], [], 0.2)[0]
    finally:
        intruder.close()
