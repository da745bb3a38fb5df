"""A MAVLink 2 endpoint over any of pymavlink's transports, with no global dialect state.

Connection strings are pymavlink's (``mavutil.mavlink_connection``), IPv4:

- ``udpin:HOST:PORT`` (``udp:`` is the same, as in mavutil): bind, and answer the address of the
  last datagram that held a message passing the link's checks (the autopilot dials in, as PX4
  SITL's ``udpout`` does);
- ``udpout:HOST:PORT``: send there from an ephemeral port;
- ``tcp:HOST:PORT``: dial (ArduPilot SITL's 5760, mavlink-router's TCP server), and dial again
  at most once a second after the peer closed (an autopilot reboot);
- ``tcpin:HOST:PORT``: listen; up to ``MAX_TCP_CLIENTS`` connections are read at once (the
  oldest idle one is closed beyond), and what is sent goes to the connection that last delivered
  a message passing the checks;
- serial devices ``/dev/ttyX[,BAUD]`` (default 115200, pymavlink's): raw 8N1, reopened at most
  once a second after an error (a USB adapter unplugged and back).

Why not mavutil's own ``mavudp`` / ``mavtcp`` / ``mavtcpin`` / ``mavserial``: every ``mavfile``
builds its codec from the module-global dialect (``mavutil.mavlink``, switched by
``set_dialect`` and the ``MAVLINK20`` environment variable, which ``auto_mavlink_version`` sets
on the first MAVLink 2 byte) and registers itself as the global ``mavfile_global``; ``mavudp``
in ``udpin`` mode sends every write to every address it ever heard from (its ``clients`` set),
so one stray datagram diverts the setpoint stream; its ``recv_msg`` parses one message per call
and keeps a truncated datagram's tail for the next datagram; ``mavtcp`` prints and sleeps in
its reconnect; ``mavserial`` needs pyserial. The rules below are the ones the service needs.

Parsing: each endpoint packs with one ``pymavlink.dialects.v20.common.MAVLink`` codec and parses
with another per byte stream (``robust_parsing``: bad bytes become BAD_DATA, never exceptions).
A UDP datagram holds whole frames: a tail that ends inside a frame is dropped and counted, not
joined with the next datagram (which would then be lost with it). TCP and serial are byte
streams: a frame may span reads and a new connection starts a new parser. A false start (a
stray magic byte) makes the parser swallow up to 280 bytes, which then fail their CRC: unlike
pymavlink and the MAVLink C library, which drop them all, the endpoint parses them again from the
byte after the false start, so the frames inside are not lost (:func:`parse_stream`).

Checks: a message passes when it is not BAD_DATA, its signature is good where signing applies
and it comes from ``peer_system`` / ``peer_component`` (our autopilot: the config's system id,
component 1; None accepts any). Only passing messages move the reply address (``udpin``,
``tcpin``); the others still reach the caller, which counts them as foreign.

MAVLink 2 signing (:mod:`mission_service.adapters.signing`): with a key, everything sent is
signed; incoming messages with a bad signature (wrong key, tampered, replayed or stale
timestamp) are dropped and counted, and so are unsigned ones when ``require_signing``. All the
parsers of an endpoint share one signing state, so a frame replayed on another TCP connection is
still a replay. Refused messages never reach the caller; :attr:`MavlinkEndpoint.counters` has
the totals.

Exposure: a URL that listens beyond loopback (``udpin``/``tcpin`` on any other address, 0.0.0.0
included) or sends to a non-loopback address (``udpout``, ``tcp``; names are resolved) is
refused (InputError) unless ``require_signing`` or ``allow_unsigned_remote``. A serial device
counts as local: it is a cable, and whoever can reach the cable can reach the autopilot.
"""

from __future__ import annotations

import ipaddress
import os
import select
import socket
import termios
import threading
import time
from collections.abc import Hashable, Mapping
from dataclasses import dataclass
from typing import Any, Literal, Protocol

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
READ_BYTES = 4096
MAX_TCP_CLIENTS = 4
"""Connections a ``tcpin`` endpoint reads at once."""
REOPEN_S = 1.0
"""A lost TCP connection is dialled, a failed serial device reopened, at most this often."""
WRITE_TIMEOUT_S = 0.2
"""A stream write waits at most this long for room (then the frame is lost, and counted)."""
DEFAULT_BAUD = 115200
AUTOPILOT_COMPONENT = mavlink2.MAV_COMP_ID_AUTOPILOT1

Kind = Literal["udpin", "udpout", "tcp", "tcpin", "serial"]


@dataclass(frozen=True)
class LinkUrl:
    """A parsed connection string: ``host`` is the device path for ``serial`` (``port`` 0)."""

    kind: Kind
    host: str
    port: int
    baud: int = 0

    @property
    def listens(self) -> bool:
        """True for the kinds that wait for the autopilot (udpin, tcpin)."""
        return self.kind in ("udpin", "tcpin")


def parse_link_url(url: str) -> LinkUrl:
    """``udpin:127.0.0.1:14540``, ``tcp:127.0.0.1:5760``, ``/dev/ttyACM0,921600`` ... ->
    LinkUrl; anything else is an InputError naming the URL."""
    if url.startswith("/"):
        device, _, baud_text = url.partition(",")
        baud = int(baud_text) if baud_text.isdigit() else DEFAULT_BAUD
        if baud_text and not baud_text.isdigit():
            raise InputError(f"mavlink.url: '{url}' is not /dev/DEVICE[,BAUD]")
        if not hasattr(termios, f"B{baud}"):
            raise InputError(f"mavlink.url: '{url}': {baud} is not a baud rate this system knows")
        return LinkUrl("serial", device, 0, baud)
    scheme, _, rest = url.partition(":")
    host, _, port_text = rest.rpartition(":")
    kinds: dict[str, Kind] = {
        "udpin": "udpin",
        "udp": "udpin",
        "udpout": "udpout",
        "tcp": "tcp",
        "tcpin": "tcpin",
    }
    kind = kinds.get(scheme)
    if kind is None or not host or not port_text.isdigit():
        raise InputError(
            f"mavlink.url: '{url}' is not udpin:, udpout:, udp:, tcp: or tcpin:HOST:PORT, "
            "nor /dev/DEVICE[,BAUD]"
        )
    port = int(port_text)
    if not 0 <= port <= 65535 or (kind in ("udpout", "tcp") and port == 0):
        raise InputError(f"mavlink.url: '{url}' has an invalid port")
    return LinkUrl(kind, host, port)


def _resolve(url: LinkUrl, raw: str) -> list[str]:
    """The IPv4 addresses of the URL's host; InputError when it has none."""
    try:
        infos = socket.getaddrinfo(url.host, url.port, socket.AF_INET, socket.SOCK_STREAM)
    except (OSError, UnicodeError) as err:
        raise InputError(f"mavlink.url: cannot resolve '{url.host}' in '{raw}': {err}") from None
    return sorted({str(info[4][0]) for info in infos})


def is_local(url: LinkUrl, raw: str) -> bool:
    """True when the endpoint neither listens beyond loopback nor sends beyond it (a serial
    device is local)."""
    if url.kind == "serial":
        return True
    return all(ipaddress.ip_address(a).is_loopback for a in _resolve(url, raw))


def check_exposure(
    url: LinkUrl, raw: str, *, require_signing: bool, allow_unsigned_remote: bool
) -> None:
    """InputError for an endpoint beyond loopback without signing, unless allowed."""
    if require_signing or allow_unsigned_remote or is_local(url, raw):
        return
    what = "listens beyond loopback" if url.listens else "sends beyond loopback"
    raise InputError(
        f"mavlink.url: '{raw}' {what} without MAVLink signing: anyone who can reach it could "
        "command the vehicle; set mavlink.require_signing (with a signing key), or "
        "mavlink.allow_unsigned_remote = true on a network you trust"
    )


@dataclass(frozen=True)
class MavlinkCounters:
    """What an endpoint dropped, since it was opened."""

    datagrams: int
    """Datagrams (UDP) or reads (TCP, serial) received."""
    socket_errors: int
    """Failed sends and receives (a lost datagram, a closed connection, a device error)."""
    parse_resets: int
    """Datagrams or reads whose parsing raised (the parser was reset)."""
    truncated: int
    """Datagrams that ended inside a frame (the partial frame was dropped)."""
    unsigned_rejected: int
    """Unsigned messages dropped because signing is required."""
    bad_signature_rejected: int
    """Signed messages dropped: wrong key, tampered, replayed or stale timestamp."""
    unsigned_accepted: int
    """Unsigned messages let through (a key is set but signing is not required)."""
    connections: int = 0
    """TCP connections made or accepted, serial devices (re)opened."""
    reply_moves: int = 0
    """Times the reply address (udpin) or connection (tcpin) moved to a new one."""


class _Transport(Protocol):
    """Bytes in, tagged by where they came from; bytes out, to a source or the fixed peer."""

    datagram: bool
    errors: int
    opened: int

    @property
    def local_port(self) -> int: ...

    def wait(self, timeout_s: float, keep: Hashable | None) -> list[tuple[bytes, Hashable]]: ...

    def write(self, data: bytes, to: Hashable | None) -> None: ...

    def fixed_peer(self) -> bool: ...

    def close(self) -> None: ...


def _readable(fds: list[Any], timeout_s: float) -> list[Any]:
    ready, _, _ = select.select(fds, [], [], max(timeout_s, 0.0))
    return list(ready)


class _Udp:
    """One UDP socket; ``udpout`` has a fixed peer, ``udpin`` writes to a given source."""

    datagram = True

    def __init__(self, url: LinkUrl, raw: str) -> None:
        self.errors = 0
        self.opened = 1
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._peer: tuple[str, int] | None = None
        try:
            if url.kind == "udpin":
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self._sock.bind((url.host, url.port))
            else:
                address = _resolve(url, raw)[0]
                self._sock.bind(("127.0.0.1" if address.startswith("127.") else "", 0))
                self._peer = (address, url.port)
        except OSError as err:
            self._sock.close()
            raise InputError(f"mavlink.url: cannot open '{raw}': {err.strerror}") from None
        self._sock.setblocking(False)

    @property
    def local_port(self) -> int:
        return int(self._sock.getsockname()[1])

    def fixed_peer(self) -> bool:
        return self._peer is not None

    def wait(self, timeout_s: float, keep: Hashable | None) -> list[tuple[bytes, Hashable]]:
        out: list[tuple[bytes, Hashable]] = []
        if not _readable([self._sock], timeout_s):
            return out
        while True:
            try:
                data, addr = self._sock.recvfrom(MAX_DATAGRAM_BYTES)
            except BlockingIOError:
                return out
            except OSError:
                self.errors += 1
                return out
            out.append((data, addr))

    def write(self, data: bytes, to: Hashable | None) -> None:
        target = self._peer if self._peer is not None else to
        if not isinstance(target, tuple):
            return
        try:
            self._sock.sendto(data, target)
        except OSError:
            # The peer went away (ICMP unreachable) or the buffer is full: a lost datagram, as
            # UDP allows; the link monitor sees the silence.
            self.errors += 1

    def close(self) -> None:
        self._sock.close()


def _send_all(conn: socket.socket, data: bytes) -> bool:
    try:
        conn.sendall(data)
    except OSError:
        return False
    return True


def _adopt(conn: socket.socket) -> socket.socket:
    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    conn.settimeout(WRITE_TIMEOUT_S)
    return conn


class _TcpClient:
    """``tcp:``: one connection, dialled again after it closed (a new source each time)."""

    datagram = False

    def __init__(self, url: LinkUrl, raw: str) -> None:
        self.errors = 0
        self.opened = 0
        self._address = (_resolve(url, raw)[0], url.port)
        self._lock = threading.Lock()
        self._conn: socket.socket | None = None
        self._next_dial_s = 0.0

    @property
    def local_port(self) -> int:
        conn = self._conn
        return 0 if conn is None else int(conn.getsockname()[1])

    def fixed_peer(self) -> bool:
        return self._conn is not None

    def wait(self, timeout_s: float, keep: Hashable | None) -> list[tuple[bytes, Hashable]]:
        conn = self._conn
        if conn is None:
            now = time.monotonic()
            if now < self._next_dial_s:
                time.sleep(min(max(timeout_s, 0.0), self._next_dial_s - now))
                return []
            self._next_dial_s = now + REOPEN_S
            try:
                conn = _adopt(socket.create_connection(self._address, timeout=REOPEN_S))
            except OSError:
                self.errors += 1
                return []
            with self._lock:
                self._conn = conn
                self.opened += 1
            timeout_s = 0.0
        if not _readable([conn], timeout_s):
            return []
        try:
            data = conn.recv(READ_BYTES)
        except OSError:
            data = b""
        if not data:
            self.errors += 1
            with self._lock:
                conn.close()
                self._conn = None
            return []
        return [(data, self.opened)]

    def write(self, data: bytes, to: Hashable | None) -> None:
        with self._lock:
            if self._conn is not None and not _send_all(self._conn, data):
                self.errors += 1

    def close(self) -> None:
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None


class _TcpServer:
    """``tcpin:``: up to MAX_TCP_CLIENTS connections, each its own source."""

    datagram = False

    def __init__(self, url: LinkUrl, raw: str) -> None:
        self.errors = 0
        self.opened = 0
        self._server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._server.bind((url.host, url.port))
            self._server.listen(MAX_TCP_CLIENTS)
        except OSError as err:
            self._server.close()
            raise InputError(f"mavlink.url: cannot open '{raw}': {err.strerror}") from None
        self._server.setblocking(False)
        self._lock = threading.Lock()
        self._conns: dict[int, socket.socket] = {}

    @property
    def local_port(self) -> int:
        return int(self._server.getsockname()[1])

    def fixed_peer(self) -> bool:
        return False

    def wait(self, timeout_s: float, keep: Hashable | None) -> list[tuple[bytes, Hashable]]:
        by_sock = {conn: key for key, conn in self._conns.items()}
        ready = _readable([self._server, *by_sock], timeout_s)
        out: list[tuple[bytes, Hashable]] = []
        for sock in ready:
            if sock is self._server:
                self._accept(keep)
                continue
            key = by_sock[sock]
            try:
                data = sock.recv(READ_BYTES)
            except OSError:
                data = b""
            if data:
                out.append((data, key))
            else:
                self._drop(key)
        return out

    def _accept(self, keep: Hashable | None) -> None:
        try:
            conn, _ = self._server.accept()
        except OSError:
            return
        with self._lock:
            while len(self._conns) >= MAX_TCP_CLIENTS:
                oldest = next(k for k in self._conns if k != keep)
                self._conns.pop(oldest).close()
            self.opened += 1
            self._conns[self.opened] = _adopt(conn)

    def _drop(self, key: int) -> None:
        self.errors += 1
        with self._lock:
            conn = self._conns.pop(key, None)
            if conn is not None:
                conn.close()

    def write(self, data: bytes, to: Hashable | None) -> None:
        if not isinstance(to, int):
            return
        with self._lock:
            conn = self._conns.get(to)
            if conn is not None and not _send_all(conn, data):
                self.errors += 1

    def close(self) -> None:
        with self._lock:
            for conn in self._conns.values():
                conn.close()
            self._conns.clear()
        self._server.close()


class _Serial:
    """A serial device in raw 8N1 mode, reopened after an error (a new source each time)."""

    datagram = False

    def __init__(self, url: LinkUrl, raw: str) -> None:
        self.errors = 0
        self.opened = 0
        self._url = url
        self._lock = threading.Lock()
        self._next_open_s = 0.0
        try:
            self._fd: int | None = self._open()
        except OSError as err:
            raise InputError(f"mavlink.url: cannot open '{raw}': {err}") from None

    def _open(self) -> int:
        fd = os.open(self._url.host, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            configure_raw(fd, self._url.baud)
        except (OSError, termios.error) as err:
            os.close(fd)
            raise OSError(f"not a serial device ({err})") from None
        self.opened += 1
        return fd

    @property
    def local_port(self) -> int:
        return 0

    def fixed_peer(self) -> bool:
        return self._fd is not None

    def wait(self, timeout_s: float, keep: Hashable | None) -> list[tuple[bytes, Hashable]]:
        fd = self._fd
        if fd is None:
            now = time.monotonic()
            if now >= self._next_open_s:
                self._next_open_s = now + REOPEN_S
                try:
                    fd = self._open()
                except OSError:
                    fd = None
                with self._lock:
                    self._fd = fd
            if fd is None:
                time.sleep(min(max(timeout_s, 0.0), REOPEN_S))
                return []
        if not _readable([fd], timeout_s):
            return []
        try:
            data = os.read(fd, READ_BYTES)
        except BlockingIOError:
            return []
        except OSError:  # unplugged, or the far end of a pseudo-terminal closed (EIO)
            self.errors += 1
            self._fail()
            return []
        return [(data, self.opened)] if data else []

    def _fail(self) -> None:
        with self._lock:
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None
        self._next_open_s = time.monotonic() + REOPEN_S

    def write(self, data: bytes, to: Hashable | None) -> None:
        with self._lock:
            fd = self._fd
            if fd is None:
                return
            view = memoryview(data)
            deadline = time.monotonic() + WRITE_TIMEOUT_S
            while view:
                try:
                    view = view[os.write(fd, view) :]
                except BlockingIOError:
                    left = deadline - time.monotonic()
                    if left <= 0 or not select.select([], [fd], [], left)[1]:
                        self.errors += 1
                        return
                except OSError:
                    self.errors += 1
                    return

    def close(self) -> None:
        with self._lock:
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None


def configure_raw(fd: int, baud: int) -> None:
    """Raw 8N1 without flow control, non-blocking reads (VMIN = VTIME = 0), ``baud`` both ways
    (``cfmakeraw`` of termios(3))."""
    iflag, oflag, cflag, lflag, _, _, cc = termios.tcgetattr(fd)
    iflag &= ~(
        termios.IGNBRK
        | termios.BRKINT
        | termios.PARMRK
        | termios.ISTRIP
        | termios.INLCR
        | termios.IGNCR
        | termios.ICRNL
        | termios.IXON
        | termios.IXOFF
    )
    oflag &= ~termios.OPOST
    lflag &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
    cflag &= ~(termios.CSIZE | termios.PARENB | termios.CSTOPB | termios.CRTSCTS)
    cflag |= termios.CS8 | termios.CREAD | termios.CLOCAL
    cc[termios.VMIN] = 0
    cc[termios.VTIME] = 0
    speed = getattr(termios, f"B{baud}")
    termios.tcsetattr(fd, termios.TCSANOW, [iflag, oflag, cflag, lflag, speed, speed, cc])


def _open_transport(url: LinkUrl, raw: str) -> _Transport:
    if url.kind in ("udpin", "udpout"):
        return _Udp(url, raw)
    if url.kind == "tcp":
        return _TcpClient(url, raw)
    if url.kind == "tcpin":
        return _TcpServer(url, raw)
    return _Serial(url, raw)


class MavlinkEndpoint:
    """Send and receive MAVLink 2 messages over one connection string (module docstring)."""

    @classmethod
    def from_config(
        cls, cfg: MavlinkConfig, environ: Mapping[str, str] | None = None
    ) -> MavlinkEndpoint:
        """The endpoint ``[mavlink]`` describes, signing key from its file or variable
        (``environ`` defaults to ``os.environ``; a key file open to group or others is refused
        with ``strict_key_permissions``, else warned about); our autopilot is the config's
        system id, component 1. InputError for a bad URL or key, ``require_signing`` without
        a key, or a URL beyond loopback without signing or ``allow_unsigned_remote``."""
        key = load_key(
            cfg.signing_key_file,
            cfg.signing_key_env,
            os.environ if environ is None else environ,
            labels=("mavlink.signing_key_file", "mavlink.signing_key_env"),
            min_bytes=MAVLINK_KEY_BYTES,
            exact=True,
            strict=cfg.strict_key_permissions,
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
            peer_component=AUTOPILOT_COMPONENT,
            allow_unsigned_remote=cfg.allow_unsigned_remote,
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
        peer_component: int | None = None,
        allow_unsigned_remote: bool = False,
    ) -> None:
        if require_signing and signing_key is None:
            raise ValueError("require_signing needs a signing key")
        self.url = parse_link_url(url)
        check_exposure(
            self.url,
            url,
            require_signing=require_signing,
            allow_unsigned_remote=allow_unsigned_remote,
        )
        self._system_id = system_id
        self._component_id = component_id
        self._key = signing_key
        self._policy = SignaturePolicy(require_signing)
        self._created_unix_s = time.time()
        self.mav = mavlink2.MAVLink(self, srcSystem=system_id, srcComponent=component_id)
        if signing_key is not None:
            enable_signing(
                self.mav,
                signing_key,
                unix_s=self._created_unix_s,
                link_id=signing_link_id,
                sign_outgoing=True,
                policy=None,
            )
        self._rx = self._new_parser(None)
        self._parsers: dict[Hashable, Any] = {}
        self._peer_system = peer_system
        self._peer_component = peer_component
        self._reply: Hashable | None = None
        self._datagrams = 0
        self._parse_resets = 0
        self._truncated = 0
        self._reply_moves = 0
        self._transport = _open_transport(self.url, url)

    def _new_parser(self, shared: Any) -> Any:
        """A parsing codec; its signing state is ``shared``'s (one replay window for all)."""
        rx = mavlink2.MAVLink(None, srcSystem=self._system_id, srcComponent=self._component_id)
        rx.robust_parsing = True
        if self._key is not None:
            enable_signing(
                rx,
                self._key,
                unix_s=self._created_unix_s,
                sign_outgoing=False,
                policy=self._policy,
            )
            if shared is not None:
                rx.signing = shared.signing
        return rx

    @property
    def counters(self) -> MavlinkCounters:
        """A snapshot of the totals (read from any thread)."""
        sig = self._policy.counters
        return MavlinkCounters(
            datagrams=self._datagrams,
            socket_errors=self._transport.errors,
            parse_resets=self._parse_resets,
            truncated=self._truncated,
            unsigned_rejected=sig.unsigned_rejected,
            bad_signature_rejected=sig.bad_signature_rejected,
            unsigned_accepted=sig.unsigned_accepted,
            connections=self._transport.opened,
            reply_moves=self._reply_moves,
        )

    @property
    def local_port(self) -> int:
        """The bound port (UDP; tcpin's listening port; tcp's local port once connected; 0
        for serial)."""
        return self._transport.local_port

    @property
    def has_peer(self) -> bool:
        """True once there is somewhere to send (at once for udpout and serial)."""
        return self._transport.fixed_peer() or self._reply is not None

    def write(self, data: bytes) -> None:
        """File-like sink used by the codec: one packed message out."""
        self._transport.write(bytes(data), self._reply)

    def send(self, msg: Any) -> None:
        """Pack (sequence number, signature) and send one message."""
        self.mav.send(msg)

    def receive(self, timeout_s: float) -> list[Any]:
        """Every message that arrives within ``timeout_s`` of the first read (or none)."""
        out: list[Any] = []
        chunks = self._transport.wait(timeout_s, self._reply)
        while chunks:
            for data, source in chunks:
                self._datagrams += 1
                msgs = self._parse(data, source)
                moves = self.url.listens and source != self._reply
                if moves and any(self._passes(m) for m in msgs):
                    self._reply = source
                    self._reply_moves += 1
                out.extend(msgs)
            chunks = self._transport.wait(0.0, self._reply)
        return out

    def _parse(self, data: bytes, source: Hashable) -> list[Any]:
        """The messages of one datagram or stream read, without those signing refused."""
        if self._transport.datagram:
            rx = self._rx
        else:
            rx = self._parsers.get(source)
            if rx is None:  # a new connection (or device): a new parser, old ones let go
                while len(self._parsers) >= MAX_TCP_CLIENTS:
                    oldest = next(k for k in self._parsers if k != self._reply)
                    del self._parsers[oldest]
                rx = self._parsers[source] = self._new_parser(self._rx)
        try:
            msgs = (
                rx.parse_buffer(data) or [] if self._transport.datagram else parse_stream(rx, data)
            )
        except Exception:  # pymavlink raises bare MAVError and struct errors
            self._parse_resets += 1
            _reset_parser(rx)
            return []
        if self._transport.datagram and rx.buf_len() > 0:
            # a datagram holds whole frames: a tail is a truncated frame, not the start of one
            # to be completed by the next datagram (which would then be lost with it)
            self._truncated += 1
            _reset_parser(rx)
        return [m for m in msgs if not is_signature_rejection(m)]

    def _passes(self, msg: Any) -> bool:
        if msg.get_type() == "BAD_DATA":
            return False
        if self._peer_system is not None and msg.get_srcSystem() != self._peer_system:
            return False
        return self._peer_component is None or msg.get_srcComponent() == self._peer_component

    def close(self) -> None:
        """Close the socket or device (idempotent)."""
        self._transport.close()


RESYNC_REASONS = ("invalid MAVLink CRC", "invalid incompat_flags", "invalid MAVLink message length")
"""pymavlink's reasons for a frame-sized BAD_DATA that may have begun at a false start."""


def parse_stream(rx: Any, data: bytes) -> list[Any]:
    """Feed a chunk of a byte stream; the messages it completes. A frame-sized BAD_DATA for one
    of ``RESYNC_REASONS`` (it started at a stray magic byte) is put back but its first byte, so
    that the real frames it swallowed are parsed."""
    out: list[Any] = []
    msg = rx.parse_char(data)
    while msg is not None:
        out.append(msg)
        reason = str(getattr(msg, "reason", ""))
        if msg.get_type() == "BAD_DATA" and reason.startswith(RESYNC_REASONS):
            rx.buf = bytearray(msg.data[1:]) + rx.buf[rx.buf_index :]
            rx.buf_index = 0
            rx.expected_length = mavlink2.HEADER_LEN_V1 + 2
        msg = rx.parse_char(b"")
    return out


def _reset_parser(rx: Any) -> None:
    rx.buf = bytearray()
    rx.buf_index = 0
    rx.expected_length = mavlink2.HEADER_LEN_V1 + 2
