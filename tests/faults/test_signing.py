"""MAVLink 2 signing over real UDP on 127.0.0.1: the service's endpoint and the SITL stub; and
the key files (hex, raw, environment; permissions open to group or others warned about or,
with ``strict_key_permissions``, refused).

The peer side of each test signs (or not) with plain pymavlink, whose ``pack`` computes the
signature independently of our code: ``SHA-256(key + frame)[:6]`` with a 48-bit timestamp.
"""

from __future__ import annotations

import hashlib
import logging
import select
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mission_service.adapters.mavlink_link import MavlinkEndpoint
from mission_service.adapters.signing import load_key, signing_timestamp
from mission_service.adapters.zenoh_bus import load_command_hmac_key, load_threat_hmac_key
from mission_service.config import MavlinkConfig, ZenohConfig
from mission_service.errors import InputError
from sitl_stub.autopilot import Autopilot, AutopilotConfig
from sitl_stub.dynamics import QuadState, Simulator
from sitl_stub.link import SitlLink
from sitl_stub.params import VehicleParams
from tests.support import wait_for

pytestmark = pytest.mark.timeout(60)

KEY = hashlib.sha256(b"test key of the fleet").digest()
OTHER_KEY = hashlib.sha256(b"an attacker's guess").digest()
KEY_HEX = KEY.hex()
ENV = {"FLEET_MAVLINK_KEY": KEY_HEX}
ARM = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM
INTERVAL = mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL


def _codec(system: int, component: int, key: bytes | None, unix_s: float | None = None) -> Any:
    """A plain pymavlink codec that signs like any MAVLink 2 peer would."""
    mav = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        now = time.time() if unix_s is None else unix_s
        mav.signing.timestamp = int((now - 1420070400) * 100_000)
    return mav


def _collect(ep: MavlinkEndpoint, kind: str, timeout_s: float) -> list[Any]:
    deadline = time.monotonic() + timeout_s
    out: list[Any] = []
    while (left := deadline - time.monotonic()) > 0:
        out.extend(m for m in ep.receive(min(left, 0.05)) if m.get_type() == kind)
        if out:
            return out
    return out


def _service(require: bool = True, key_env: str | None = "FLEET_MAVLINK_KEY") -> MavlinkEndpoint:
    cfg = MavlinkConfig(url="udpin:127.0.0.1:0", signing_key_env=key_env, require_signing=require)
    return MavlinkEndpoint.from_config(cfg, ENV)


class Raw:
    """A plain UDP socket that sends pre-packed frames to a port."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = port

    def send(self, frame: bytes) -> None:
        self.sock.sendto(frame, ("127.0.0.1", self.port))

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def service() -> Iterator[MavlinkEndpoint]:
    ep = _service()
    yield ep
    ep.close()


@pytest.fixture
def raw(service: MavlinkEndpoint) -> Iterator[Raw]:
    sender = Raw(service.local_port)
    yield sender
    sender.close()


def _hb(mav: Any) -> bytes:
    msg = mav.heartbeat_encode(
        mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, mavlink2.MAV_STATE_ACTIVE
    )
    return bytes(msg.pack(mav))


# --- the service's endpoint ---------------------------------------------------------------------


def test_signed_message_is_accepted_and_our_replies_are_signed(
    service: MavlinkEndpoint, raw: Raw
) -> None:
    autopilot = _codec(1, 1, KEY)
    raw.send(_hb(autopilot))
    assert len(_collect(service, "HEARTBEAT", 2.0)) == 1
    assert service.has_peer  # the reply address latched onto the signed datagram
    service.send(service.mav.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0))
    ready, _, _ = select.select([raw.sock], [], [], 2.0)
    assert ready
    frame = raw.sock.recv(65535)
    assert frame[2] & mavlink2.MAVLINK_IFLAG_SIGNED
    # the signature by the spec, computed here: SHA-256(key + everything before it)[:6]
    assert hashlib.sha256(KEY + frame[:-6]).digest()[:6] == frame[-6:]
    strict = _codec(255, 190, KEY)
    strict.signing.allow_unsigned_callback = None  # pymavlink rejects anything not signed
    msgs = strict.parse_buffer(frame)
    assert msgs is not None and msgs[0].get_type() == "COMMAND_LONG"


def test_unsigned_message_is_dropped_and_counted(service: MavlinkEndpoint, raw: Raw) -> None:
    raw.send(_hb(_codec(1, 1, None)))
    assert _collect(service, "HEARTBEAT", 0.5) == []
    c = service.counters
    assert (c.unsigned_rejected, c.bad_signature_rejected, c.datagrams) == (1, 0, 1)
    assert not service.has_peer  # an unsigned datagram does not divert the outgoing stream


def test_wrong_key_is_dropped_and_counted(service: MavlinkEndpoint, raw: Raw) -> None:
    raw.send(_hb(_codec(1, 1, OTHER_KEY)))
    assert _collect(service, "HEARTBEAT", 0.5) == []
    assert (service.counters.bad_signature_rejected, service.counters.unsigned_rejected) == (1, 0)
    assert not service.has_peer


def test_replayed_frame_is_rejected(service: MavlinkEndpoint, raw: Raw) -> None:
    autopilot = _codec(1, 1, KEY)
    first, second = _hb(autopilot), _hb(autopilot)
    raw.send(first)
    assert len(_collect(service, "HEARTBEAT", 2.0)) == 1
    raw.send(first)  # the same timestamp again: a replay
    assert _collect(service, "HEARTBEAT", 0.3) == []
    assert service.counters.bad_signature_rejected == 1
    raw.send(second)  # the genuine stream goes on
    assert len(_collect(service, "HEARTBEAT", 2.0)) == 1


def test_new_stream_over_a_minute_old_is_rejected(service: MavlinkEndpoint, raw: Raw) -> None:
    stale = _codec(1, 1, KEY, unix_s=time.time() - 120.0)
    raw.send(_hb(stale))
    assert _collect(service, "HEARTBEAT", 0.3) == []
    assert service.counters.bad_signature_rejected == 1
    recent = _codec(1, 2, KEY, unix_s=time.time() - 30.0)  # within pymavlink's minute
    raw.send(_hb(recent))
    assert len(_collect(service, "HEARTBEAT", 2.0)) == 1


def test_forged_future_timestamp_does_not_lock_out_the_genuine_sender(
    service: MavlinkEndpoint, raw: Raw
) -> None:
    autopilot = _codec(1, 1, KEY)
    raw.send(_hb(autopilot))
    assert len(_collect(service, "HEARTBEAT", 2.0)) == 1
    forger = _codec(1, 1, OTHER_KEY)
    forger.signing.timestamp = (1 << 48) - 10  # same stream, far future, wrong key
    raw.send(_hb(forger))
    assert _collect(service, "HEARTBEAT", 0.3) == []
    raw.send(_hb(autopilot))
    assert len(_collect(service, "HEARTBEAT", 2.0)) == 1
    assert service.counters.bad_signature_rejected == 1


def test_signing_not_required_accepts_unsigned_but_never_a_bad_signature() -> None:
    ep = _service(require=False)
    sender = Raw(ep.local_port)
    try:
        sender.send(_hb(_codec(1, 1, None)))
        assert len(_collect(ep, "HEARTBEAT", 2.0)) == 1
        sender.send(_hb(_codec(1, 1, OTHER_KEY)))
        assert _collect(ep, "HEARTBEAT", 0.3) == []
        c = ep.counters
        assert (c.unsigned_accepted, c.bad_signature_rejected, c.unsigned_rejected) == (1, 1, 0)
    finally:
        sender.close()
        ep.close()


# --- the SITL stub ------------------------------------------------------------------------------


def _stub(port: int, key: bytes | None, require: bool) -> SitlLink:
    params = VehicleParams()
    ap = Autopilot(AutopilotConfig(), params)
    sim = Simulator(params, state=QuadState())
    return SitlLink(
        sim,
        ap,
        f"udpout:127.0.0.1:{port}",
        speed=4.0,
        signing_key=key,
        require_signing=require,
    ).start()


def _ack(ep: MavlinkEndpoint, command: int, timeout_s: float) -> Any:
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        for m in ep.receive(min(left, 0.05)):
            if m.get_type() == "COMMAND_ACK" and m.command == command:
                return m
    return None


def test_signed_service_and_signed_stub_talk(service: MavlinkEndpoint) -> None:
    with _stub(service.local_port, KEY, require=True) as stub:
        assert len(_collect(service, "HEARTBEAT", 3.0)) >= 1
        service.send(service.mav.command_long_encode(1, 1, INTERVAL, 0, 32, 1e5, 0, 0, 0, 0, 0))
        ack = _ack(service, INTERVAL, 3.0)
        assert ack is not None and ack.result == mavlink2.MAV_RESULT_ACCEPTED
        assert stub.signature_counters.unsigned_rejected == 0
        assert stub.signature_counters.bad_signature_rejected == 0


def _unsigned_endpoint_cannot_command(
    peer_key: bytes | None, counted: Callable[[SitlLink], int]
) -> None:
    listener = _service(require=False)  # receives the stub's (signed) stream and replies
    try:
        with _stub(listener.local_port, KEY, require=True) as stub:
            assert len(_collect(listener, "HEARTBEAT", 3.0)) >= 1
            codec = _codec(255, 190, peer_key)  # plain pymavlink, with no key or the wrong one
            arm = codec.command_long_encode(1, 1, ARM, 0, 1, 0, 0, 0, 0, 0, 0)
            for _ in range(3):
                listener.write(arm.pack(codec))
            assert _ack(listener, ARM, 1.0) is None
            assert wait_for(lambda: counted(stub) == 3)
            assert not stub.autopilot.armed
            assert wait_for(  # visible on the wire
                lambda: any(m.errors_count3 == 3 for m in _collect(listener, "SYS_STATUS", 0.5))
            )
    finally:
        listener.close()


def test_stub_requiring_signing_drops_unsigned_commands() -> None:
    _unsigned_endpoint_cannot_command(None, lambda s: s.signature_counters.unsigned_rejected)


def test_stub_requiring_signing_drops_a_wrong_key() -> None:
    _unsigned_endpoint_cannot_command(
        OTHER_KEY, lambda s: s.signature_counters.bad_signature_rejected
    )


def test_service_requiring_signing_ignores_an_unsigned_stub(service: MavlinkEndpoint) -> None:
    with _stub(service.local_port, None, require=False):
        assert _collect(service, "HEARTBEAT", 1.5) == []
        assert service.counters.unsigned_rejected >= 1
        assert not service.has_peer


# --- keys ---------------------------------------------------------------------------------------


def _load(file: Path | None, env: str | None, environ: dict[str, str]) -> bytes | None:
    key = load_key(file, env, environ, labels=("f", "e"), min_bytes=32, exact=True)
    return None if key is None else key.value


def test_key_from_hex_file_raw_file_and_environment(tmp_path: Path) -> None:
    hex_file = tmp_path / "hex.key"
    hex_file.write_text(f"  {KEY_HEX.upper()}\n")
    raw_file = tmp_path / "raw.key"
    raw_file.write_bytes(KEY)
    assert _load(hex_file, None, {}) == KEY
    assert _load(raw_file, None, {}) == KEY
    assert _load(None, "K", {"K": KEY_HEX}) == KEY
    assert _load(None, None, {}) is None
    loaded = load_key(hex_file, None, {}, labels=("f", "e"), min_bytes=32, exact=True)
    assert loaded is not None and KEY_HEX not in repr(loaded).lower()


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        (KEY_HEX[:-2], "31 bytes"),
        (KEY_HEX + "00", "33 bytes"),
        ("zz" + KEY_HEX[2:], "not a key"),
        ("", "not a key"),
    ],
)
def test_malformed_keys_are_input_errors_without_the_key(
    tmp_path: Path, content: str, problem: str
) -> None:
    path = tmp_path / "bad.key"
    path.write_text(content)
    for file, env, environ in ((path, None, {}), (None, "K", {"K": content})):
        with pytest.raises(InputError, match=problem) as err:
            _load(file, env, environ)
        assert KEY_HEX[4:20] not in str(err.value).lower()


def test_missing_file_unset_variable_and_both_set(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="cannot read"):
        _load(tmp_path / "absent.key", None, {})
    with pytest.raises(InputError, match="not set"):
        _load(None, "ABSENT", {})
    with pytest.raises(InputError, match="only one"):
        _load(tmp_path / "a.key", "K", {"K": KEY_HEX})


def test_require_signing_without_a_key_is_an_input_error() -> None:
    with pytest.raises(InputError, match="require_signing"):
        MavlinkEndpoint.from_config(
            MavlinkConfig(url="udpin:127.0.0.1:0", require_signing=True), {}
        )


def test_stub_cli_refuses_a_bad_key_in_one_line_without_the_key(tmp_path: Path) -> None:
    secret = "ab" * 31  # 31 bytes: one short
    path = tmp_path / "short.key"
    path.write_text(secret)
    for argv in (
        ["--signing-key-file", str(path)],
        ["--signing-key-env", "STUB_KEY"],
        ["--require-signing"],
    ):
        proc = subprocess.run(
            [sys.executable, "-m", "sitl_stub", "--mavlink", "udpout:127.0.0.1:9", *argv],
            capture_output=True,
            text=True,
            timeout=30,
            env={"STUB_KEY": secret, "PATH": "/usr/bin:/bin"},
            check=False,
        )
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("sitl-stub: ")
        assert secret not in proc.stderr and "Traceback" not in proc.stderr


def test_signing_timestamp_counts_10us_since_2015() -> None:
    assert signing_timestamp(1420070400.0) == 0
    assert signing_timestamp(1420070401.5) == 150_000
    assert signing_timestamp(0.0) == 0  # clocks before 2015 do not go negative


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o620, 0o602, 0o666])
def test_a_key_file_open_to_group_or_others_is_warned_about_or_refused(
    tmp_path: Path, mode: int, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "open.key"
    path.write_text(KEY_HEX)
    path.chmod(mode)
    with caplog.at_level(logging.WARNING, logger="mission_service.adapters.signing"):
        assert _load(path, None, {}) == KEY  # by default: loaded, with a warning naming it
    assert [r.getMessage() for r in caplog.records if str(path) in r.getMessage()]
    assert all(KEY_HEX[4:20] not in r.getMessage() for r in caplog.records)
    with pytest.raises(InputError, match=rf"{path.name}.*group or others.*{mode:04o}"):
        load_key(path, None, {}, labels=("f", "e"), min_bytes=32, exact=True, strict=True)
    link = tmp_path / "link.key"
    link.symlink_to(path)  # the mode that counts is the file's, not the link's
    with pytest.raises(InputError, match="group or others"):
        load_key(link, None, {}, labels=("f", "e"), min_bytes=32, exact=True, strict=True)


def test_a_private_key_file_loads_silently_even_when_strict(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = tmp_path / "private.key"
    path.write_text(KEY_HEX)
    path.chmod(0o600)
    with caplog.at_level(logging.WARNING):
        key = load_key(path, None, {}, labels=("f", "e"), min_bytes=32, exact=True, strict=True)
    assert key is not None and key.value == KEY
    assert not caplog.records


def test_zenoh_hmac_keys_follow_strict_key_permissions(tmp_path: Path) -> None:
    path = tmp_path / "threat.key"
    path.write_text("5e" * 32)
    path.chmod(0o644)
    lax = ZenohConfig(threat_hmac_key_file=path, command_hmac_key_file=path)
    assert load_threat_hmac_key(lax, {}) == load_command_hmac_key(lax, {}) == bytes([0x5E] * 32)
    strict = lax.model_copy(update={"strict_key_permissions": True})
    with pytest.raises(InputError, match=r"zenoh\.threat_hmac_key_file .*threat\.key"):
        load_threat_hmac_key(strict, {})
    with pytest.raises(InputError, match=r"zenoh\.command_hmac_key_file .*threat\.key"):
        load_command_hmac_key(strict, {})
