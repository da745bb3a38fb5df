"""The service's MAVLink endpoint on every transport, over real loopback sockets and a
pseudo-terminal: connection strings, the exposure rule, what may move the reply address, byte
streams split anywhere, reconnection, and one signing state for all connections.

The far side of each test is plain sockets and a plain pymavlink codec, not our code."""

from __future__ import annotations

import hashlib
import os
import select
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mission_service.adapters.mavlink_link import (
    MAX_TCP_CLIENTS,
    LinkUrl,
    MavlinkEndpoint,
    is_local,
    parse_link_url,
)
from mission_service.config import MavlinkConfig
from mission_service.errors import InputError
from tests.support import wait_for

pytestmark = pytest.mark.timeout(60)

KEY = hashlib.sha256(b"transport test key").digest()
ARM = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM


def _codec(system: int = 1, component: int = 1, key: bytes | None = None) -> Any:
    mav = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
    return mav


def _hb(mav: Any) -> bytes:
    msg = mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 4)
    return bytes(msg.pack(mav))


def _collect(ep: MavlinkEndpoint, kind: str, n: int = 1, timeout_s: float = 3.0) -> list[Any]:
    out: list[Any] = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < deadline:
        out += [m for m in ep.receive(0.05) if m.get_type() == kind]
    return out


def _arm(ep: MavlinkEndpoint) -> None:
    ep.send(ep.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))


def _got(sock: socket.socket, timeout_s: float = 1.0) -> list[str]:
    """The message types a UDP or TCP socket receives within ``timeout_s``."""
    rx = mavlink2.MAVLink(None)
    out: list[str] = []
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0 and select.select([sock], [], [], left)[0]:
        data = sock.recv(65535)
        if not data:
            break
        out += [m.get_type() for m in rx.parse_buffer(data) or []]
    return out


def _udp() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    return sock


# --- connection strings and exposure -------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("udpin:127.0.0.1:14540", LinkUrl("udpin", "127.0.0.1", 14540)),
        ("udp:127.0.0.1:14540", LinkUrl("udpin", "127.0.0.1", 14540)),
        ("udpout:localhost:14580", LinkUrl("udpout", "localhost", 14580)),
        ("tcp:127.0.0.1:5760", LinkUrl("tcp", "127.0.0.1", 5760)),
        ("tcpin:0.0.0.0:5760", LinkUrl("tcpin", "0.0.0.0", 5760)),
        ("/dev/ttyACM0", LinkUrl("serial", "/dev/ttyACM0", 0, 115200)),
        ("/dev/serial/by-id/usb-x,921600", LinkUrl("serial", "/dev/serial/by-id/usb-x", 0, 921600)),
    ],
)
def test_connection_strings(url: str, expected: LinkUrl) -> None:
    assert parse_link_url(url) == expected


@pytest.mark.parametrize(
    "url",
    [
        "udpin:14540",
        "serial0:1:2",
        "tcp:127.0.0.1:0",
        "udpout:h:99999",
        "/dev/ttyS0,fast",
        "/dev/x,123",
    ],
)
def test_bad_connection_strings_are_input_errors_naming_the_url(url: str) -> None:
    with pytest.raises(InputError, match=r"mavlink\.url") as err:
        parse_link_url(url)
    assert url in str(err.value)


@pytest.mark.parametrize(
    ("url", "local"),
    [
        ("udpin:127.0.0.1:1", True),
        ("udpin:127.0.0.5:1", True),
        ("udpin:0.0.0.0:1", False),
        ("tcpin:0.0.0.0:1", False),
        ("udpout:localhost:1", True),
        ("udpout:10.1.2.3:1", False),
        ("tcp:192.0.2.7:5760", False),
        ("/dev/ttyUSB0,57600", True),
    ],
)
def test_what_counts_as_local(url: str, local: bool) -> None:
    assert is_local(parse_link_url(url), url) is local


def test_a_url_beyond_loopback_is_refused_without_signing_or_the_flag() -> None:
    for url in ("udpin:0.0.0.0:0", "udpout:192.0.2.7:14540", "tcp:192.0.2.7:5760"):
        with pytest.raises(InputError, match="allow_unsigned_remote") as err:
            MavlinkEndpoint.from_config(MavlinkConfig(url=url), {})
        assert url in str(err.value) and "require_signing" in str(err.value)


def test_a_url_beyond_loopback_opens_with_the_flag_or_with_signing() -> None:
    allowed = MavlinkEndpoint.from_config(
        MavlinkConfig(url="udpin:0.0.0.0:0", allow_unsigned_remote=True), {}
    )
    signed = MavlinkEndpoint.from_config(
        MavlinkConfig(url="udpin:0.0.0.0:0", signing_key_env="K", require_signing=True),
        {"K": KEY.hex()},
    )
    sender = _udp()
    try:
        sender.sendto(_hb(_codec()), ("127.0.0.1", allowed.local_port))
        assert len(_collect(allowed, "HEARTBEAT")) == 1
        sender.sendto(_hb(_codec(key=KEY)), ("127.0.0.1", signed.local_port))
        assert len(_collect(signed, "HEARTBEAT")) == 1
    finally:
        sender.close()
        allowed.close()
        signed.close()


def test_a_key_file_open_to_others_is_refused_when_strict(tmp_path: Path) -> None:
    path = tmp_path / "mav.key"
    path.write_text(KEY.hex())
    path.chmod(0o644)
    cfg = MavlinkConfig(url="udpin:127.0.0.1:0", signing_key_file=path)
    MavlinkEndpoint.from_config(cfg, {}).close()  # warned about (tests/faults/test_signing.py)
    strict = cfg.model_copy(update={"strict_key_permissions": True})
    with pytest.raises(InputError, match=r"mavlink\.signing_key_file .*group or others"):
        MavlinkEndpoint.from_config(strict, {})


# --- UDP: the reply address ----------------------------------------------------------------


@pytest.fixture
def udpin() -> Iterator[MavlinkEndpoint]:
    ep = MavlinkEndpoint.from_config(MavlinkConfig(url="udpin:127.0.0.1:0"), {})
    yield ep
    ep.close()


def test_only_our_autopilot_moves_the_reply_address(udpin: MavlinkEndpoint) -> None:
    autopilot, intruder = _udp(), _udp()
    try:
        autopilot.sendto(_hb(_codec(1, 1)), ("127.0.0.1", udpin.local_port))
        assert _collect(udpin, "HEARTBEAT")
        for system, component in ((1, 100), (1, 191), (1, 0), (42, 1), (255, 190)):
            intruder.sendto(_hb(_codec(system, component)), ("127.0.0.1", udpin.local_port))
        intruder.sendto(b"\xfd" + bytes(30), ("127.0.0.1", udpin.local_port))
        assert len(_collect(udpin, "HEARTBEAT", 5)) == 5  # handed on, to be counted foreign
        _arm(udpin)
        assert _got(autopilot) == ["COMMAND_LONG"]
        assert _got(intruder, 0.3) == []
        assert udpin.counters.reply_moves == 1
        # our autopilot, restarted on another port: followed
        autopilot.close()
        autopilot = _udp()
        autopilot.sendto(_hb(_codec(1, 1)), ("127.0.0.1", udpin.local_port))
        assert _collect(udpin, "HEARTBEAT")
        _arm(udpin)
        assert _got(autopilot) == ["COMMAND_LONG"]
    finally:
        autopilot.close()
        intruder.close()


def test_with_signing_required_an_unsigned_copy_of_our_ids_moves_nothing() -> None:
    ep = MavlinkEndpoint.from_config(
        MavlinkConfig(url="udpin:127.0.0.1:0", signing_key_env="K", require_signing=True),
        {"K": KEY.hex()},
    )
    autopilot, intruder = _udp(), _udp()
    try:
        autopilot.sendto(_hb(_codec(1, 1, KEY)), ("127.0.0.1", ep.local_port))
        assert _collect(ep, "HEARTBEAT")
        intruder.sendto(_hb(_codec(1, 1)), ("127.0.0.1", ep.local_port))
        intruder.sendto(
            _hb(_codec(1, 1, hashlib.sha256(b"guess").digest())), ("127.0.0.1", ep.local_port)
        )
        assert wait_for(lambda: ep.receive(0.01) == [] and ep.counters.bad_signature_rejected == 1)
        assert ep.counters.unsigned_rejected == 1
        _arm(ep)
        assert _got(autopilot) == ["COMMAND_LONG"]
        assert _got(intruder, 0.3) == []
    finally:
        autopilot.close()
        intruder.close()
        ep.close()


# --- TCP -----------------------------------------------------------------------------------


def _accept(server: socket.socket, ep: MavlinkEndpoint) -> socket.socket:
    """Accept the endpoint's connection, letting it run (it dials from ``receive``)."""
    server.settimeout(0.05)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        ep.receive(0.01)
        try:
            conn, _ = server.accept()
        except TimeoutError:
            continue
        conn.settimeout(2.0)
        return conn
    raise AssertionError("the endpoint did not dial")


def test_tcp_client_parses_frames_split_anywhere_and_redials_after_a_close() -> None:
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]
    ep = MavlinkEndpoint(f"tcp:127.0.0.1:{port}", 1, 191, peer_system=1, peer_component=1)
    try:
        conn = _accept(server, ep)
        mav = _codec()
        # A stray MAVLink 1 magic byte: the parser takes the next byte (0xFD) for a length and
        # swallows 261 bytes, which fail their CRC; the frames among them are parsed again.
        stream = _hb(mav) + b"\x00garbage\xfe" + b"".join(_hb(mav) for _ in range(20))
        assert len(stream) - len(_hb(mav)) - 9 > 261
        for i in range(len(stream)):  # one byte per segment
            conn.sendall(stream[i : i + 1])
        assert len(_collect(ep, "HEARTBEAT", 21)) == 21
        _arm(ep)
        assert _got(conn) == ["COMMAND_LONG"]
        conn.sendall(_hb(mav)[:9])
        conn.close()  # the autopilot reboots with half a frame in flight
        conn = _accept(server, ep)  # dialled again (within REOPEN_S), with a fresh parser
        frame = _hb(mav)
        conn.sendall(frame[:5])
        conn.sendall(frame[5:])
        assert len(_collect(ep, "HEARTBEAT", 1)) == 1
        counters = ep.counters
        assert counters.connections == 2 and counters.socket_errors >= 1
        conn.close()
    finally:
        ep.close()
        server.close()


def _tcp_client(port: int) -> socket.socket:
    return socket.create_connection(("127.0.0.1", port), timeout=2.0)


def test_tcp_server_answers_the_connection_our_autopilot_speaks_on() -> None:
    ep = MavlinkEndpoint("tcpin:127.0.0.1:0", 1, 191, peer_system=1, peer_component=1)
    clients = [_tcp_client(ep.local_port) for _ in range(2)]
    try:
        idle, autopilot = clients
        autopilot.sendall(_hb(_codec(1, 1)))
        idle.sendall(_hb(_codec(1, 100)))
        assert len(_collect(ep, "HEARTBEAT", 2)) == 2
        _arm(ep)
        assert _got(autopilot) == ["COMMAND_LONG"]
        assert _got(idle, 0.3) == []
        # More connections than MAX_TCP_CLIENTS: the oldest that is not our autopilot's goes.
        more = [_tcp_client(ep.local_port) for _ in range(MAX_TCP_CLIENTS - 1)]
        clients += more
        for c in more:
            c.sendall(b"\x00")
        assert wait_for(
            lambda: ep.receive(0.02) == [] and ep.counters.connections == 1 + len(clients) - 1
        )
        assert idle.recv(10) == b""  # closed by the endpoint
        _arm(ep)
        assert _got(autopilot) == ["COMMAND_LONG"]
    finally:
        for c in clients:
            c.close()
        ep.close()


def test_a_signed_frame_replayed_on_another_connection_is_a_replay() -> None:
    ep = MavlinkEndpoint(
        "tcpin:127.0.0.1:0", 1, 191, signing_key=KEY, require_signing=True, peer_system=1
    )
    first, second = _tcp_client(ep.local_port), _tcp_client(ep.local_port)
    try:
        frame = _hb(_codec(1, 1, KEY))
        first.sendall(frame)
        assert len(_collect(ep, "HEARTBEAT")) == 1
        second.sendall(frame)
        assert wait_for(lambda: ep.receive(0.02) == [] and ep.counters.bad_signature_rejected == 1)
    finally:
        first.close()
        second.close()
        ep.close()


# --- serial --------------------------------------------------------------------------------


def test_serial_device_in_raw_mode_both_ways() -> None:
    master, slave = os.openpty()
    ep = MavlinkEndpoint(f"{os.ttyname(slave)},57600", 1, 191, peer_system=1, peer_component=1)
    try:
        assert ep.has_peer and ep.local_port == 0
        mav = _codec()
        frame = _hb(mav)
        os.write(master, frame[:7])
        os.write(master, frame[7:] + b"\r\n\x03" + _hb(mav))  # CR, LF, ^C: raw bytes, no signal
        assert len(_collect(ep, "HEARTBEAT", 2)) == 2
        _arm(ep)
        rx = mavlink2.MAVLink(None)
        got: list[str] = []
        assert wait_for(
            lambda: bool(
                select.select([master], [], [], 0.05)[0]
                and got.extend(m.get_type() for m in rx.parse_buffer(os.read(master, 4096)) or [])
                is None
                and got
            )
        )
        assert got == ["COMMAND_LONG"]
    finally:
        ep.close()
        os.close(master)
        os.close(slave)


def test_a_missing_serial_device_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="cannot open"):
        MavlinkEndpoint(str(tmp_path / "ttyNONE"), 1, 191)
    plain = tmp_path / "not-a-tty"
    plain.write_text("")
    with pytest.raises(InputError, match="not a serial device"):
        MavlinkEndpoint(str(plain), 1, 191)
