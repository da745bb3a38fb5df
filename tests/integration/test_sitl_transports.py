"""The SITL stub on each transport (``tcpin:``, ``tcp:``, ``udp:``, a serial pseudo-terminal),
driven by plain sockets and a plain pymavlink codec, with the same receive rules as on UDP:
own system id and GCS obeyed, others counted, garbage counted, signing."""

from __future__ import annotations

import hashlib
import os
import select
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from mission_service.demo import free_port
from sitl_stub.autopilot import Autopilot, AutopilotConfig
from sitl_stub.dynamics import QuadState, Simulator
from sitl_stub.link import SitlLink
from sitl_stub.params import VehicleParams
from sitl_stub.transport import Endpoint, parse_url
from tests.support import wait_for

pytestmark = pytest.mark.timeout(60)

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
KEY = hashlib.sha256(b"stub transport key").digest()


def _stub(url: str, **kwargs: Any) -> SitlLink:
    params = VehicleParams()
    sim = Simulator(params, state=QuadState())
    return SitlLink(sim, Autopilot(AutopilotConfig(), params), url, speed=4.0, **kwargs)


class Peer:
    """The far end of a byte stream (a TCP socket or a pty master) with a plain codec."""

    def __init__(
        self,
        read: Callable[[], bytes],
        write: Callable[[bytes], Any],
        fd: Any,
        key: bytes | None = None,
    ) -> None:
        self._read, self._write, self._fd = read, write, fd
        self.tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        if key is not None:
            self.tx.signing.secret_key = key
            self.tx.signing.sign_outgoing = True
            self.tx.signing.timestamp = int((time.time() - 1420070400) * 100_000)
        self.rx = mavlink.MAVLink(None)
        self.rx.robust_parsing = True

    def wait(
        self, kind: str, timeout_s: float = 5.0, where: Callable[[Any], bool] = lambda m: True
    ) -> Any:
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            if not select.select([self._fd], [], [], left)[0]:
                break
            for msg in self.rx.parse_buffer(self._read()) or []:
                if msg.get_type() == kind and where(msg):
                    return msg
        raise AssertionError(f"no {kind} within {timeout_s} s")

    def send_bytes_one_by_one(self, data: bytes) -> None:
        for i in range(len(data)):
            self._write(data[i : i + 1])

    def arm(self, one_by_one: bool = False) -> None:
        frame = self.tx.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(self.tx)
        if one_by_one:
            self.send_bytes_one_by_one(frame)
        else:
            self._write(frame)


def _tcp_peer(sock: socket.socket, key: bytes | None = None) -> Peer:
    return Peer(lambda: sock.recv(65535), sock.sendall, sock, key)


@pytest.mark.parametrize(
    ("url", "endpoint"),
    [
        ("udp:127.0.0.1:5", Endpoint("udpin", "127.0.0.1", 5)),
        ("tcpin:0.0.0.0:5760", Endpoint("tcpin", "0.0.0.0", 5760)),
        ("tcp:localhost:5760", Endpoint("tcp", "localhost", 5760)),
        ("/dev/ttyS1", Endpoint("serial", "/dev/ttyS1", 0, 115200)),
        ("serial:/dev/ttyUSB0,57600", Endpoint("serial", "/dev/ttyUSB0", 0, 57600)),
    ],
)
def test_stub_connection_strings(url: str, endpoint: Endpoint) -> None:
    assert parse_url(url) == endpoint


@pytest.mark.parametrize("url", ["tcpx:1:2", "tcp:host:0", "/dev/x,9", "serial:ttyS0", "udpin:5"])
def test_bad_stub_connection_strings(url: str) -> None:
    with pytest.raises(ValueError, match="--mavlink"):
        parse_url(url)


def test_tcpin_serves_a_client_frames_split_anywhere_then_the_next_client() -> None:
    port = free_port(socket.SOCK_STREAM)
    with _stub(f"tcpin:127.0.0.1:{port}").start() as link:
        first = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        gcs = _tcp_peer(first)
        assert gcs.wait("HEARTBEAT").autopilot == mavlink.MAV_AUTOPILOT_PX4
        first.sendall(b"\x00\x01garbage")  # counted, not fatal
        gcs.arm(one_by_one=True)
        assert gcs.wait("COMMAND_ACK").result == mavlink.MAV_RESULT_ACCEPTED
        assert link.autopilot.armed and link.parse_errors > 0
        first.sendall(
            gcs.tx.command_long_encode(1, 1, ARM, 0, 0, 0, 0, 0, 0, 0, 0).pack(gcs.tx)[:9]
        )
        first.close()  # half a frame: the next client starts clean
        second = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        try:
            other = _tcp_peer(second)
            other.wait("HEARTBEAT")
            foreign = mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
            second.sendall(
                foreign.command_long_encode(1, 1, ARM, 0, 0, 0, 0, 0, 0, 0, 0).pack(foreign)
            )
            assert wait_for(lambda: link.foreign_messages == 1)
            assert link.autopilot.armed
        finally:
            second.close()


def test_tcp_dials_and_redials_a_listening_peer() -> None:
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    server.settimeout(5.0)
    port = server.getsockname()[1]
    with _stub(f"tcp:127.0.0.1:{port}").start():
        conn, _ = server.accept()
        _tcp_peer(conn).wait("HEARTBEAT")
        conn.close()
        conn, _ = server.accept()  # dialled again
        try:
            gcs = _tcp_peer(conn)
            gcs.wait("HEARTBEAT")
            gcs.arm()
            assert gcs.wait("COMMAND_ACK").result == mavlink.MAV_RESULT_ACCEPTED
        finally:
            conn.close()
            server.close()


def test_tcpin_with_required_signing_obeys_only_signed_frames() -> None:
    port = free_port(socket.SOCK_STREAM)
    with _stub(f"tcpin:127.0.0.1:{port}", signing_key=KEY, require_signing=True).start() as link:
        sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        try:
            _tcp_peer(sock).arm()  # unsigned
            assert wait_for(lambda: link.signature_counters.unsigned_rejected == 1)
            signed = _tcp_peer(sock, KEY)
            signed.arm()
            assert signed.wait("COMMAND_ACK").result == mavlink.MAV_RESULT_ACCEPTED
        finally:
            sock.close()


@pytest.fixture
def pty() -> Iterator[tuple[int, str]]:
    master, slave = os.openpty()
    yield master, os.ttyname(slave)
    os.close(master)
    os.close(slave)


def test_serial_pseudo_terminal_in_raw_mode(pty: tuple[int, str]) -> None:
    master, device = pty
    with _stub(f"{device},921600").start() as link:
        assert link.local_port == 0
        gcs = Peer(lambda: os.read(master, 65535), lambda b: os.write(master, b), master)
        gcs.wait("HEARTBEAT")
        os.write(master, b"\r\n\x03\x1a")  # line endings and ^C, ^Z: bytes, not signals
        gcs.arm(one_by_one=True)
        assert gcs.wait("COMMAND_ACK").result == mavlink.MAV_RESULT_ACCEPTED
        assert link.autopilot.armed


def test_a_missing_device_or_a_busy_port_is_a_stub_input_error(tmp_path: Any) -> None:
    busy = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    try:
        for url in (str(tmp_path / "ttyNONE"), f"tcpin:127.0.0.1:{busy.getsockname()[1]}"):
            proc = subprocess.run(
                [sys.executable, "-m", "sitl_stub", "--mavlink", url],
                capture_output=True,
                text=True,
                timeout=30,
                env={**os.environ, "PYTHONPATH": os.getcwd()},
            )
            assert proc.returncode == 2, proc.stderr
            assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
    finally:
        busy.close()
