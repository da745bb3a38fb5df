"""A MAVLink 2 endpoint over one UDP socket, with no global dialect state.

``udpin:HOST:PORT`` binds and answers whoever sent last (the autopilot dials in, as PX4 SITL's
``udpout`` does); ``udpout:HOST:PORT`` sends to that address from an ephemeral port. Each endpoint
owns its own ``pymavlink.dialects.v20.common.MAVLink`` codecs, one to pack and one to parse
(``robust_parsing``: bad bytes become ``BAD_DATA`` messages, never exceptions).

In ``udpin`` mode the reply address latches only onto a datagram that held a message accepted
from ``peer_system`` (any system when None), so garbage or a stranger's datagram cannot divert
the outgoing stream.

MAVLink 2 signing (:mod:`mission_service.adapters.signing`): with a key, everything sent is
signed; incoming messages with a bad signature (wrong key, tampered, replayed or stale
timestamp) are dropped and counted, and so are unsigned ones when ``require_signing``. Refused
messages never reach the caller; :attr:`UdpMavlink.counters` has the totals.
"""

from __future__ import annotations

import os
import select
import socket
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from pymavlink.dialects.v20 import common as mavlink2

from mission_service.adapters.signing import (
    MAVLINK_KEY_BYTES,
    SignaturePolicy,
    enable_signing,
    is_signature_rejection,
    load_key,
)
from mission_service.config import MavlinkConfig
from mission_service.errors import InputError

MAX_DATAGRAM_BYTES = 65535


@dataclass(frozen=True)
class UdpUrl:
    """A parsed ``udpin:`` / ``udpout:`` URL."""

    mode: Literal["udpin", "udpout"]
    host: str
    port: int


def parse_udp_url(url: str) -> UdpUrl:
    """``udpin:127.0.0.1:14540`` -> UdpUrl; anything else is an InputError naming the URL."""
    scheme, _, rest = url.partition(":")
    host, _, port_text = rest.rpartition(":")
    if scheme not in ("udpin", "udpout") or not host or not port_text.isdigit():
        raise InputError(f"mavlink.url: '{url}' is not udpin:HOST:PORT or udpout:HOST:PORT")
    port = int(port_text)
    if not 0 <= port <= 65535 or (scheme == "udpout" and port == 0):
        raise InputError(f"mavlink.url: '{url}' has an invalid port")
    mode: Literal["udpin", "udpout"] = "udpin" if scheme == "udpin" else "udpout"
    return UdpUrl(mode, host, port)


@dataclass(frozen=True)
class MavlinkCounters:
    """What an endpoint dropped, since it was opened."""

    datagrams: int
    """Datagrams received."""
    socket_errors: int
    """Failed sends and receives (a lost datagram, as UDP allows)."""
    parse_resets: int
    """Datagrams whose parsing raised (the parser was reset)."""
    truncated: int
    """Datagrams that ended inside a frame (the partial frame was dropped)."""
    unsigned_rejected: int
    """Unsigned messages dropped because signing is required."""
    bad_signature_rejected: int
    """Signed messages dropped: wrong key, tampered, replayed or stale timestamp."""
    unsigned_accepted: int
    """Unsigned messages let through (a key is set but signing is not required)."""


class UdpMavlink:
    """Send and receive MAVLink 2 messages on one UDP socket."""

    @classmethod
    def from_config(
        cls, cfg: MavlinkConfig, environ: Mapping[str, str] | None = None
    ) -> UdpMavlink:
        """The endpoint ``[mavlink]`` describes, signing key from its file or variable
        (``environ`` defaults to ``os.environ``); InputError for a bad URL or key, or
        ``require_signing`` without a key."""
        key = load_key(
            cfg.signing_key_file,
            cfg.signing_key_env,
            os.environ if environ is None else environ,
            labels=("mavlink.signing_key_file", "mavlink.signing_key_env"),
            min_bytes=MAVLINK_KEY_BYTES,
            exact=True,
        )
        if cfg.require_signing and key is None:
            raise InputError(
                "mavlink.require_signing: needs mavlink.signing_key_file or signing_key_env"
            )
        return cls(
            cfg.url,
            cfg.system_id,
            cfg.component_id,
            signing_key=None if key is None else key.value,
            require_signing=cfg.require_signing,
            peer_system=cfg.system_id,
        )

    def __init__(
        self,
        url: str,
        system_id: int,
        component_id: int,
        *,
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
        require_signing: bool = False,
        peer_system: int | None = None,
    ) -> None:
        if require_signing and signing_key is None:
            raise ValueError("require_signing needs a signing key")
        self.url = parse_udp_url(url)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._peer: tuple[str, int] | None = None
        try:
            if self.url.mode == "udpin":
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self._sock.bind((self.url.host, self.url.port))
            else:
                self._sock.bind(("127.0.0.1" if self.url.host.startswith("127.") else "", 0))
                self._peer = (self.url.host, self.url.port)
        except OSError as err:
            self._sock.close()
            raise InputError(f"mavlink.url: cannot open '{url}': {err.strerror}") from None
        self._sock.setblocking(False)
        self.mav = mavlink2.MAVLink(self, srcSystem=system_id, srcComponent=component_id)
        self._rx = mavlink2.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._rx.robust_parsing = True
        self._policy = SignaturePolicy(require_signing)
        if signing_key is not None:
            now = time.time()
            enable_signing(
                self.mav,
                signing_key,
                unix_s=now,
                link_id=signing_link_id,
                sign_outgoing=True,
                policy=None,
            )
            enable_signing(
                self._rx, signing_key, unix_s=now, sign_outgoing=False, policy=self._policy
            )
        self._peer_system = peer_system
        self._datagrams = 0
        self._socket_errors = 0
        self._parse_resets = 0
        self._truncated = 0

    @property
    def counters(self) -> MavlinkCounters:
        """A snapshot of the totals (read from any thread)."""
        sig = self._policy.counters
        return MavlinkCounters(
            datagrams=self._datagrams,
            socket_errors=self._socket_errors,
            parse_resets=self._parse_resets,
            truncated=self._truncated,
            unsigned_rejected=sig.unsigned_rejected,
            bad_signature_rejected=sig.bad_signature_rejected,
            unsigned_accepted=sig.unsigned_accepted,
        )

    @property
    def local_port(self) -> int:
        """The bound UDP port (useful with ``udpin:127.0.0.1:0``)."""
        return int(self._sock.getsockname()[1])

    @property
    def has_peer(self) -> bool:
        """True once there is somewhere to send (always for udpout)."""
        return self._peer is not None

    def write(self, data: bytes) -> None:
        """File-like sink used by the codec: one packed message -> one datagram."""
        if self._peer is None:
            return
        try:
            self._sock.sendto(bytes(data), self._peer)
        except OSError:
            # The peer went away (ICMP unreachable) or the socket buffer is full: a lost datagram,
            # as UDP allows; the link monitor sees the silence.
            self._socket_errors += 1

    def send(self, msg: Any) -> None:
        """Pack (sequence number, signature) and send one message."""
        self.mav.send(msg)

    def receive(self, timeout_s: float) -> list[Any]:
        """Every message that arrives within ``timeout_s`` of the first datagram (or none)."""
        out: list[Any] = []
        ready, _, _ = select.select([self._sock], [], [], max(timeout_s, 0.0))
        while ready:
            try:
                data, addr = self._sock.recvfrom(MAX_DATAGRAM_BYTES)
            except BlockingIOError:
                break
            except OSError:
                self._socket_errors += 1
                break
            self._datagrams += 1
            msgs = self._parse(data)
            if self.url.mode == "udpin" and any(self._is_from_peer(m) for m in msgs):
                self._peer = addr
            out.extend(msgs)
            ready, _, _ = select.select([self._sock], [], [], 0.0)
        return out

    def _parse(self, data: bytes) -> list[Any]:
        """The messages of one datagram, without those the signing policy refused."""
        try:
            msgs = self._rx.parse_buffer(data) or []
        except Exception:  # pymavlink raises bare MAVError and struct errors
            self._parse_resets += 1
            self._reset_parser()
            return []
        if self._rx.buf_len() > 0:
            # a datagram holds whole frames: a tail is a truncated frame, not the start of one
            # to be completed by the next datagram (which would then be lost with it)
            self._truncated += 1
            self._reset_parser()
        return [m for m in msgs if not is_signature_rejection(m)]

    def _reset_parser(self) -> None:
        self._rx.buf = bytearray()
        self._rx.buf_index = 0
        self._rx.expected_length = mavlink2.HEADER_LEN_V1 + 2

    def _is_from_peer(self, msg: Any) -> bool:
        if msg.get_type() == "BAD_DATA":
            return False
        return self._peer_system is None or msg.get_srcSystem() == self._peer_system

    def close(self) -> None:
        """Close the socket (idempotent)."""
        self._sock.close()
