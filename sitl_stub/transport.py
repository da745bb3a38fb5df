"""The stub's byte transports: UDP (``udpin:``, ``udpout:``, ``udp:``), TCP (``tcpin:``,
``tcp:``) and serial devices (``/dev/ttyX[,BAUD]`` or ``serial:/dev/ttyX[,BAUD]``).

Connection strings are pymavlink's: ``udp:`` is ``udpin:`` (as in ``mavutil``), ``tcp:`` dials
out, ``tcpin:`` listens. Every transport is non-blocking and hands out what arrived as
``(data, source)`` chunks:

- UDP: one chunk per datagram, ``source`` the sender's address; ``udpin`` answers the address
  :meth:`UdpTransport.latch` was last given (the link latches only onto a sender it obeyed),
  ``udpout`` always sends to its address.
- ``tcpin``: one client at a time, as ArduPilot SITL's TCP port serves one (later ones wait in
  the backlog until it closes); ``source`` numbers the connection, so that a parser can start
  afresh on a new one.
- ``tcp``: dials its address, and dials again (at most once a second) after the peer closed.
- serial: the device in raw 8N1 mode at ``BAUD`` (default 115200); ``source`` is 0.

TCP and serial are byte streams (``stream`` True): a frame may span chunks.
"""

from __future__ import annotations

import contextlib
import ipaddress
import os
import select
import socket
import termios
import time
import tty
from dataclasses import dataclass
from typing import Any, Protocol

MAX_DATAGRAM_BYTES = 65535
READ_BYTES = 4096
REDIAL_S = 1.0
DEFAULT_BAUD = 115200
SCHEMES = ("udpin", "udpout", "udp", "tcpin", "tcp", "serial")


@dataclass(frozen=True)
class Endpoint:
    """A parsed connection string: ``kind`` one of udpin, udpout, tcpin, tcp, serial; ``host``
    the address (the device path for serial); ``port`` (0 for serial); ``baud`` (serial)."""

    kind: str
    host: str
    port: int
    baud: int = 0


def parse_url(url: str) -> Endpoint:
    """Parse a pymavlink connection string (module docstring); ValueError naming it."""
    if url.startswith("/") or url.startswith("serial:"):
        device, _, baud = url.removeprefix("serial:").partition(",")
        if not device.startswith("/") or (baud and not baud.isdigit()):
            raise ValueError(f"--mavlink: expected /dev/DEVICE[,BAUD], got {url!r}")
        rate = int(baud) if baud else DEFAULT_BAUD
        if not hasattr(termios, f"B{rate}"):
            raise ValueError(f"--mavlink: {rate} is not a baud rate this system knows")
        return Endpoint("serial", device, 0, rate)
    scheme, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in SCHEMES or not host or not port.isdigit():
        raise ValueError(
            "--mavlink: expected udpin:, udpout:, udp:, tcpin: or tcp:HOST:PORT, or "
            f"/dev/DEVICE[,BAUD], got {url!r}"
        )
    if not 0 < int(port) < 65536:
        raise ValueError(f"--mavlink: port out of range in {url!r}")
    return Endpoint("udpin" if scheme == "udp" else scheme, host, int(port))


def is_loopback(host: str) -> bool:
    """True for a loopback address or ``localhost``."""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


class Transport(Protocol):
    """What :class:`sitl_stub.link.SitlLink` needs of a transport."""

    stream: bool

    @property
    def local_port(self) -> int:
        """The bound port (0 for serial)."""
        ...

    def read(self, timeout_s: float) -> list[tuple[bytes, Any]]:
        """What arrives within ``timeout_s`` (waiting only for the first chunk)."""
        ...

    def write(self, data: bytes) -> None:
        """Send one packed frame; lost (silently) when there is no peer or it fails."""
        ...

    def latch(self, source: Any) -> None:
        """Answer ``source`` from now on (udpin); a no-op for the others."""
        ...

    def close(self) -> None:
        """Release the socket or device."""
        ...


def open_transport(endpoint: Endpoint) -> Transport:
    """The transport of an endpoint (OSError when it cannot be opened)."""
    if endpoint.kind in ("udpin", "udpout"):
        return UdpTransport(endpoint)
    if endpoint.kind == "tcpin":
        return TcpServerTransport(endpoint)
    if endpoint.kind == "tcp":
        return TcpClientTransport(endpoint)
    return SerialTransport(endpoint)


def _wait_readable(fds: list[Any], timeout_s: float) -> bool:
    return bool(select.select(fds, [], [], max(timeout_s, 0.0))[0])


class UdpTransport:
    """``udpin`` (bind, answer the latched sender) or ``udpout`` (send to the address)."""

    stream = False

    def __init__(self, endpoint: Endpoint) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._peer: tuple[str, int] | None = None
        self._listen = endpoint.kind == "udpin"
        try:
            if self._listen:
                self._sock.bind((endpoint.host, endpoint.port))
            else:
                self._sock.bind(("127.0.0.1" if is_loopback(endpoint.host) else "", 0))
                self._peer = (socket.gethostbyname(endpoint.host), endpoint.port)
        except OSError:
            self._sock.close()
            raise
        self._sock.setblocking(False)

    @property
    def local_port(self) -> int:
        """The bound UDP port."""
        return int(self._sock.getsockname()[1])

    def read(self, timeout_s: float) -> list[tuple[bytes, Any]]:
        """Every datagram queued once the first one arrives."""
        out: list[tuple[bytes, Any]] = []
        if not _wait_readable([self._sock], timeout_s):
            return out
        while True:
            try:
                data, addr = self._sock.recvfrom(MAX_DATAGRAM_BYTES)
            except OSError:  # nothing left (EAGAIN) or an ICMP error
                return out
            out.append((data, addr))

    def write(self, data: bytes) -> None:
        """One datagram to the peer."""
        if self._peer is None:
            return
        with contextlib.suppress(OSError):
            self._sock.sendto(data, self._peer)

    def latch(self, source: Any) -> None:
        """udpin: reply to ``source`` from now on."""
        if self._listen:
            self._peer = source

    def close(self) -> None:
        """Close the socket."""
        self._sock.close()


class _StreamSocket:
    """A connected TCP socket's reads and writes (non-blocking reads, bounded writes)."""

    stream = True

    def __init__(self) -> None:
        self._conn: socket.socket | None = None
        self._generation = 0

    def _adopt(self, conn: socket.socket) -> None:
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(0.2)
        self._conn = conn
        self._generation += 1

    def _drop(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def _read_conn(self, timeout_s: float) -> list[tuple[bytes, Any]]:
        conn = self._conn
        if conn is None or not _wait_readable([conn], timeout_s):
            return []
        try:
            data = conn.recv(READ_BYTES)
        except OSError:
            data = b""
        if not data:  # closed by the peer
            self._drop()
            return []
        return [(data, self._generation)]

    def write(self, data: bytes) -> None:
        """The frame to the connected peer (dropped when there is none or it is stuck)."""
        conn = self._conn
        if conn is None:
            return
        try:
            conn.sendall(data)
        except OSError:
            self._drop()

    def latch(self, source: Any) -> None:
        """A stream has one peer: nothing to latch."""

    def close(self) -> None:
        """Close the connection."""
        self._drop()


class TcpServerTransport(_StreamSocket):
    """``tcpin:HOST:PORT``: listen, serve one client at a time."""

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__()
        self._server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._server.bind((endpoint.host, endpoint.port))
            self._server.listen(1)
        except OSError:
            self._server.close()
            raise
        self._server.setblocking(False)

    @property
    def local_port(self) -> int:
        """The listening TCP port."""
        return int(self._server.getsockname()[1])

    def read(self, timeout_s: float) -> list[tuple[bytes, Any]]:
        """Accept a client when there is none, then read from it."""
        if self._conn is None:
            if not _wait_readable([self._server], timeout_s):
                return []
            try:
                conn, _ = self._server.accept()
            except OSError:
                return []
            self._adopt(conn)
            timeout_s = 0.0
        return self._read_conn(timeout_s)

    def close(self) -> None:
        """Close the connection and the listening socket."""
        super().close()
        self._server.close()


class TcpClientTransport(_StreamSocket):
    """``tcp:HOST:PORT``: dial, and dial again after the peer closed."""

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__()
        self._address = (socket.gethostbyname(endpoint.host), endpoint.port)
        self._next_dial = 0.0

    @property
    def local_port(self) -> int:
        """The connection's local port (0 while not connected)."""
        return 0 if self._conn is None else int(self._conn.getsockname()[1])

    def read(self, timeout_s: float) -> list[tuple[bytes, Any]]:
        """Dial when not connected (once per REDIAL_S), then read."""
        if self._conn is None:
            now = time.monotonic()
            if now < self._next_dial:
                time.sleep(min(max(timeout_s, 0.0), self._next_dial - now))
                return []
            self._next_dial = now + REDIAL_S
            try:
                conn = socket.create_connection(self._address, timeout=0.5)
            except OSError:
                return []
            self._adopt(conn)
        return self._read_conn(timeout_s)


class SerialTransport:
    """A serial device (or pseudo-terminal) in raw mode (``tty.setraw``: 8 bits, no echo, no
    line editing or signals), no modem control, ``baud`` both ways. A frame that does not fit
    in the device's buffer is dropped, as on a saturated radio link."""

    stream = True

    def __init__(self, endpoint: Endpoint) -> None:
        self._fd = os.open(endpoint.host, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            tty.setraw(self._fd, termios.TCSANOW)
            mode = termios.tcgetattr(self._fd)
            mode[2] |= termios.CLOCAL | termios.CREAD
            mode[4] = mode[5] = getattr(termios, f"B{endpoint.baud}")
            termios.tcsetattr(self._fd, termios.TCSANOW, mode)
        except (OSError, termios.error) as err:
            os.close(self._fd)
            raise OSError(f"{endpoint.host}: not a serial device ({err})") from None

    @property
    def local_port(self) -> int:
        """No port on a cable."""
        return 0

    def read(self, timeout_s: float) -> list[tuple[bytes, Any]]:
        """What the device has buffered."""
        if not _wait_readable([self._fd], timeout_s):
            return []
        try:
            data = os.read(self._fd, READ_BYTES)
        except OSError:  # EAGAIN, or the other end of a pty is not open (EIO)
            time.sleep(min(max(timeout_s, 0.0), 0.05))
            return []
        return [(data, 0)] if data else []

    def write(self, data: bytes) -> None:
        """Hand the frame to the device."""
        with contextlib.suppress(OSError):
            os.write(self._fd, data)

    def latch(self, source: Any) -> None:
        """A cable has one peer: nothing to latch."""

    def close(self) -> None:
        """Close the device."""
        os.close(self._fd)
