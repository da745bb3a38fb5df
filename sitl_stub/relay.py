"""A loopback UDP relay between the SITL stub and the service, with seeded link faults.

``stub --udpout--> relay.port  ->  relay --udpout--> service (udpin) port``, and every answer
back the same way. The stub side answers whoever sent last (a restarted stub is followed); the
service side sends from one socket, so the service's ``udpin`` answers the relay.

Faults, per direction (:class:`Impairment`), drawn from one ``random.Random(seed)``:

- ``drop``: a datagram is lost with this probability;
- ``duplicate``: it is delivered twice with this probability;
- ``reorder``: it is held ``reorder_hold_s`` longer with this probability (later ones overtake);
- ``latency_s`` +- ``jitter_s``: every delivery is delayed ``latency_s + U(-jitter_s, jitter_s)``
  (never below zero).

:meth:`UdpRelay.pause` drops everything both ways until :meth:`UdpRelay.resume`. The relay is a
thread (``start`` / ``stop``, or a ``with`` block); only 127.0.0.1 is used.
"""

from __future__ import annotations

import heapq
import random
import select
import socket
import threading
import time
from dataclasses import dataclass, field
from types import TracebackType

LOOPBACK = "127.0.0.1"
MAX_DATAGRAM_BYTES = 65535


@dataclass(frozen=True)
class Impairment:
    """What one direction of the relay does to each datagram (see the module docstring)."""

    drop: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    reorder_hold_s: float = 0.03
    latency_s: float = 0.0
    jitter_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("drop", "duplicate", "reorder"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name} must be a probability, got {p}")
        for name in ("reorder_hold_s", "latency_s", "jitter_s"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclass
class DirectionCounters:
    """Datagrams seen and what happened to them, in one direction."""

    received: int = 0
    delivered: int = 0
    dropped: int = 0
    paused: int = 0
    duplicated: int = 0
    reordered: int = 0


@dataclass
class RelayCounters:
    """Both directions: ``up`` is stub -> service, ``down`` service -> stub."""

    up: DirectionCounters = field(default_factory=DirectionCounters)
    down: DirectionCounters = field(default_factory=DirectionCounters)


class UdpRelay:
    """Forwards datagrams between a stub (dialling :attr:`port`) and a service's udpin port."""

    def __init__(
        self,
        service_port: int,
        *,
        seed: int = 0,
        up: Impairment | None = None,
        down: Impairment | None = None,
        listen_port: int = 0,
    ) -> None:
        self._service = (LOOPBACK, service_port)
        self._rng = random.Random(seed)
        self._impair = {"up": up or Impairment(), "down": down or Impairment()}
        self.counters = RelayCounters()
        self._stub_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._service_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._stub_sock.bind((LOOPBACK, listen_port))
            self._service_sock.bind((LOOPBACK, 0))
        except OSError:
            self.close()
            raise
        self._stub_addr: tuple[str, int] | None = None
        self._lock = threading.Lock()
        self._paused = False
        self._queue: list[tuple[float, int, str, bytes]] = []
        self._seq = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="udp-relay", daemon=True)

    @property
    def port(self) -> int:
        """The port the stub dials (``--mavlink udpout:127.0.0.1:PORT``)."""
        return int(self._stub_sock.getsockname()[1])

    @property
    def paused(self) -> bool:
        with self._lock:
            return self._paused

    def pause(self) -> None:
        """Drop every datagram, both ways, from now on (a link outage)."""
        with self._lock:
            self._paused = True
            self._queue.clear()

    def resume(self) -> None:
        """Forward again."""
        with self._lock:
            self._paused = False

    def impair(self, up: Impairment | None = None, down: Impairment | None = None) -> None:
        """Change the faults of one or both directions (None keeps that direction's)."""
        with self._lock:
            if up is not None:
                self._impair["up"] = up
            if down is not None:
                self._impair["down"] = down

    def start(self) -> UdpRelay:
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the thread and close both sockets (idempotent)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self.close()

    def close(self) -> None:
        self._stub_sock.close()
        self._service_sock.close()

    def __enter__(self) -> UdpRelay:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # -- the thread ---------------------------------------------------------------------------
    def _run(self) -> None:
        socks = [self._stub_sock, self._service_sock]
        while not self._stop.is_set():
            now = time.monotonic()
            self._deliver_due(now)
            with self._lock:
                wait = self._queue[0][0] - now if self._queue else 0.05
            try:
                ready, _, _ = select.select(socks, [], [], min(max(wait, 0.0), 0.05))
            except (OSError, ValueError):  # closed under us by stop()
                return
            for sock in ready:
                self._receive(sock)

    def _receive(self, sock: socket.socket) -> None:
        try:
            data, addr = sock.recvfrom(MAX_DATAGRAM_BYTES)
        except OSError:  # ICMP unreachable from a peer that went away
            return
        if sock is self._stub_sock:
            with self._lock:
                self._stub_addr = addr
            self._schedule("up", data)
        else:
            self._schedule("down", data)

    def _schedule(self, direction: str, data: bytes) -> None:
        counters = self.counters.up if direction == "up" else self.counters.down
        with self._lock:
            counters.received += 1
            if self._paused:
                counters.paused += 1
                return
            imp = self._impair[direction]
            rng = self._rng
            if rng.random() < imp.drop:
                counters.dropped += 1
                return
            copies = 1
            if rng.random() < imp.duplicate:
                copies = 2
                counters.duplicated += 1
            now = time.monotonic()
            for _ in range(copies):
                delay = imp.latency_s + rng.uniform(-imp.jitter_s, imp.jitter_s)
                if rng.random() < imp.reorder:
                    delay += imp.reorder_hold_s
                    counters.reordered += 1
                self._seq += 1
                heapq.heappush(self._queue, (now + max(delay, 0.0), self._seq, direction, data))

    def _deliver_due(self, now: float) -> None:
        while True:
            with self._lock:
                if not self._queue or self._queue[0][0] > now:
                    return
                _, _, direction, data = heapq.heappop(self._queue)
                stub = self._stub_addr
            if direction == "up":
                self._send(self._service_sock, data, self._service, self.counters.up)
            elif stub is not None:
                self._send(self._stub_sock, data, stub, self.counters.down)

    @staticmethod
    def _send(
        sock: socket.socket, data: bytes, addr: tuple[str, int], counters: DirectionCounters
    ) -> None:
        try:
            sock.sendto(data, addr)
            counters.delivered += 1
        except OSError:  # the other end is gone for now: a lost datagram, as UDP allows
            counters.dropped += 1
