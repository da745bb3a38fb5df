"""A MAVLink 2 endpoint over one UDP socket, with no global dialect state.

``udpin:HOST:PORT`` binds and answers whoever sent last (the autopilot dials in, as PX4 SITL's
``udpout`` does); ``udpout:HOST:PORT`` sends to that address from an ephemeral port. Each endpoint
owns its own ``pymavlink.dialects.v20.common.MAVLink`` codec (``robust_parsing``: bad bytes become
``BAD_DATA`` messages, never exceptions).
"""

from __future__ import annotations

import select
import socket
from dataclasses import dataclass
from typing import Any, Literal

from pymavlink.dialects.v20 import common as mavlink2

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


class UdpMavlink:
    """Send and receive MAVLink 2 messages on one UDP socket."""

    def __init__(
        self,
        url: str,
        system_id: int,
        component_id: int,
        *,
        signing_key: bytes | None = None,
        signing_link_id: int = 0,
    ) -> None:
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
        self.mav.robust_parsing = True
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.link_id = signing_link_id
            self.mav.signing.sign_outgoing = True
        self.bad_datagrams = 0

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
            self.bad_datagrams += 1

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
                self.bad_datagrams += 1
                break
            if self.url.mode == "udpin":
                self._peer = addr
            try:
                msgs = self.mav.parse_buffer(data)
            except Exception:  # pymavlink raises bare MAVError and struct errors
                self.bad_datagrams += 1
                self.mav.buf = bytearray()
                self.mav.buf_index = 0
                msgs = None
            if msgs:
                out.extend(msgs)
            ready, _, _ = select.select([self._sock], [], [], 0.0)
        return out

    def close(self) -> None:
        """Close the socket (idempotent)."""
        self._sock.close()
