"""The Zenoh bus: threat reports in; state, plan, events, status and liveliness out (thesis 6.3).

Key space (INTERFACE.md "Zenoh"), with ``P = {prefix}`` and ``V = P/vehicles/{vehicle_id}``:

* ``P/threats/{threat_id}``: PUT a JSON report, DELETE lifts it (subscribed as ``P/threats/**``);
* ``V/state``, ``V/plan``, ``V/events``: JSON publications;
* ``V/status``: a queryable answering the JSON of a provider callable;
* ``V/alive``: a liveliness token while the bus is open.

Every session is opened in peer or client mode with multicast scouting off and, unless the caller
explicitly allows more, listens on loopback only (Zenoh's own default scouts by multicast and
listens on every interface).

The threat subscriber does no parsing on Zenoh's thread: it records ``(key, kind, payload,
receipt times)`` into a :class:`ThreatInbox`, which keeps only the newest event per key (flood
isolation: a key reported 1,000 times between two drains holds one slot, so it delays no other
key) and at most ``max_keys`` keys (memory bound; a new key beyond it is dropped and counted).
The service drains the inbox and parses with :mod:`mission_service.core.threats`.
"""

from __future__ import annotations

import ipaddress
import json
import math
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Literal

import numpy as np
import zenoh

from mission_service.config import ZenohConfig
from mission_service.core.threats import MAX_PAYLOAD_BYTES, ThreatReport, check_report
from mission_service.errors import InputError

Clock = Callable[[], float]
EventKind = Literal["put", "delete"]

DEFAULT_MAX_KEYS = 1024
"""Distinct threat keys the inbox holds between two drains."""

EPHEMERAL_LOOPBACK = "tcp/127.0.0.1:0"
"""The listen endpoint used when none is given: an ephemeral loopback port."""

_JSON = zenoh.Encoding.APPLICATION_JSON


def _endpoint_host(endpoint: str) -> str | None:
    """The host of ``proto/host:port[?cfg][#meta]``; None for a unix socket (always local)."""
    proto, sep, rest = endpoint.partition("/")
    if not sep:
        raise InputError(f"zenoh endpoint {endpoint!r}: expected PROTO/HOST:PORT")
    if proto.startswith("unixsock"):
        return None
    address = rest.split("?", 1)[0].split("#", 1)[0]
    host, sep, _port = address.rpartition(":")
    if not sep:
        raise InputError(f"zenoh endpoint {endpoint!r}: expected PROTO/HOST:PORT")
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for a unix socket or an IP literal in 127.0.0.0/8 or ``::1`` (names are not trusted)."""
    host = _endpoint_host(endpoint)
    if host is None:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def zenoh_config(
    mode: Literal["peer", "client"] = "peer",
    listen: Iterable[str] = (),
    connect: Iterable[str] = (),
    *,
    allow_non_loopback: bool = False,
) -> zenoh.Config:
    """A Zenoh config, multicast scouting off; ``listen`` defaults to an ephemeral loopback port.

    Raises :class:`InputError` for a malformed endpoint, or a listen endpoint that is not loopback
    unless ``allow_non_loopback`` (the operator's explicit choice).
    """
    listen_list = list(listen) or [EPHEMERAL_LOOPBACK]
    connect_list = list(connect)
    for endpoint in connect_list:
        _endpoint_host(endpoint)
    for endpoint in listen_list:
        if not is_loopback_endpoint(endpoint) and not allow_non_loopback:
            raise InputError(
                f"zenoh listen endpoint {endpoint!r} is not loopback; "
                "listening wider must be allowed explicitly"
            )
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen_list))
    conf.insert_json5("connect/endpoints", json.dumps(connect_list))
    return conf


@dataclass(frozen=True)
class ThreatEvent:
    """One raw threat sample as received; ``payload`` is cut at ``MAX_PAYLOAD_BYTES + 1`` bytes.

    ``threat_id`` is the key after ``{prefix}/threats/`` (a key with more chunks gives an id with a
    ``/``, which the parser rejects as ``bad_key``). ``received_s`` is on the bus's clock,
    ``received_unix_s`` the Unix time of the same instant.
    """

    key: str
    threat_id: str
    kind: EventKind
    payload: bytes
    received_s: float
    received_unix_s: float


@dataclass(frozen=True)
class InboxStats:
    """Events that never reached a drain: overwritten by a newer one on its key, or dropped."""

    coalesced: int
    dropped: int


class ThreatInbox:
    """A bounded, thread-safe map key -> newest event, in order of each key's first arrival.

    Only the newest event of a key survives until the next drain: that is the key's current
    statement (a PUT then a DELETE drains as the DELETE; a valid then an invalid report as the
    invalid one, which the service rejects while keeping any zone it already holds for that id).
    Isolation holds while the flooding keys number fewer than ``max_keys``.
    """

    def __init__(self, max_keys: int = DEFAULT_MAX_KEYS) -> None:
        if max_keys < 1:
            raise ValueError("max_keys must be at least 1")
        self._max_keys = max_keys
        self._lock = threading.Lock()
        self._pending: dict[str, ThreatEvent] = {}
        self._coalesced = 0
        self._dropped = 0

    def push(self, event: ThreatEvent) -> None:
        """Keep ``event`` as its key's newest; drop it if the key is new and the inbox is full."""
        with self._lock:
            if event.key in self._pending:
                self._coalesced += 1
            elif len(self._pending) >= self._max_keys:
                self._dropped += 1
                return
            self._pending[event.key] = event

    def count_drop(self) -> None:
        """Count an event lost before it could be pushed."""
        with self._lock:
            self._dropped += 1

    def drain(self) -> list[ThreatEvent]:
        """Take every pending event."""
        with self._lock:
            events = list(self._pending.values())
            self._pending.clear()
        return events

    def stats(self) -> InboxStats:
        """Totals since the inbox was made."""
        with self._lock:
            return InboxStats(self._coalesced, self._dropped)


def _jsonable(value: Any) -> Any:
    """Plain JSON types: numpy arrays and scalars unpacked, non-finite floats as null."""
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def to_json_bytes(value: Mapping[str, Any]) -> bytes:
    """Strict JSON (no NaN) of a mapping that may hold numpy values."""
    return json.dumps(_jsonable(value), allow_nan=False, separators=(",", ":")).encode()


class ZenohBus:
    """The service's Zenoh session (a context manager: ``with ZenohBus(...) as bus``).

    ``status_provider`` is called on Zenoh's thread for each ``.../status`` query; it must be
    thread-safe and quick. ``clock`` (default ``time.monotonic``) stamps received threat events;
    ``unix_clock`` (default ``time.time``) gives the Unix time of the same instant.
    """

    def __init__(
        self,
        cfg: ZenohConfig,
        vehicle_id: str,
        status_provider: Callable[[], Mapping[str, Any]],
        *,
        clock: Clock = time.monotonic,
        unix_clock: Clock = time.time,
        max_keys: int = DEFAULT_MAX_KEYS,
        allow_non_loopback: bool = False,
    ) -> None:
        self._conf = zenoh_config(
            cfg.mode, cfg.listen, cfg.connect, allow_non_loopback=allow_non_loopback
        )
        self.prefix = cfg.prefix
        self.vehicle_key = f"{cfg.prefix}/vehicles/{vehicle_id}"
        self._threats_root = f"{cfg.prefix}/threats/"
        self._status_provider = status_provider
        self.clock = clock
        self._unix_clock = unix_clock
        self._inbox = ThreatInbox(max_keys)
        self._session: zenoh.Session | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._entities: list[Any] = []

    def __enter__(self) -> ZenohBus:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def start(self) -> None:
        """Open the session and declare the subscriber, publishers, queryable and token."""
        if self._session is not None:
            raise RuntimeError("ZenohBus already started")
        try:
            session = zenoh.open(self._conf)
        except zenoh.ZError as err:
            raise InputError(f"zenoh: cannot open session: {err}") from None
        self._session = session
        try:
            self._entities = [
                session.declare_subscriber(f"{self._threats_root}**", self._on_threat),
                session.declare_queryable(f"{self.vehicle_key}/status", self._on_status),
                session.liveliness().declare_token(f"{self.vehicle_key}/alive"),
            ]
            self._publishers = {
                name: session.declare_publisher(f"{self.vehicle_key}/{name}", encoding=_JSON)
                for name in ("state", "plan", "events")
            }
        except zenoh.ZError:
            self.close()
            raise

    def close(self) -> None:
        """Undeclare everything and close the session; safe to call twice."""
        session, self._session = self._session, None
        if session is None:
            return
        self._publishers.clear()
        self._entities.clear()
        session.close()  # type: ignore[no-untyped-call]  # zenoh's stub has no return type

    @property
    def started(self) -> bool:
        """True between :meth:`start` and :meth:`close`."""
        return self._session is not None

    def _on_threat(self, sample: zenoh.Sample) -> None:
        """Zenoh's thread: record the raw sample; cheap and never raises (a failure is a drop)."""
        try:
            now_s = self.clock()
            now_unix_s = self._unix_clock()
            key = str(sample.key_expr)
            deleting = sample.kind == zenoh.SampleKind.DELETE
            payload = b"" if deleting else sample.payload.to_bytes()[: MAX_PAYLOAD_BYTES + 1]
            event = ThreatEvent(
                key=key,
                threat_id=key.removeprefix(self._threats_root),
                kind="delete" if deleting else "put",
                payload=payload,
                received_s=now_s,
                received_unix_s=now_unix_s,
            )
        except Exception:
            self._inbox.count_drop()
            return
        self._inbox.push(event)

    def _on_status(self, query: zenoh.Query) -> None:
        """Zenoh's thread: answer with the provider's JSON, or an error reply if it fails."""
        try:
            payload = to_json_bytes(self._status_provider())
        except Exception as err:
            query.reply_err(f"status unavailable: {type(err).__name__}: {err}".encode())
            return
        query.reply(f"{self.vehicle_key}/status", payload, encoding=_JSON)

    def drain_threat_events(self) -> list[ThreatEvent]:
        """Every threat event received since the last drain (newest per key)."""
        return self._inbox.drain()

    def inbox_stats(self) -> InboxStats:
        """Threat events coalesced or dropped by the inbox so far."""
        return self._inbox.stats()

    def _publish(self, name: str, value: Mapping[str, Any]) -> None:
        if self._session is None:
            raise RuntimeError("ZenohBus is not started")
        self._publishers[name].put(to_json_bytes(value))

    def publish_state(self, state: Mapping[str, Any]) -> None:
        """Put JSON on ``.../state`` (the caller publishes at 5 Hz or more)."""
        self._publish("state", state)

    def publish_plan(self, plan: Mapping[str, Any]) -> None:
        """Put JSON on ``.../plan`` (``version``, ``reason``, ``waypoints``; again every second)."""
        self._publish("plan", plan)

    def publish_event(self, event: Mapping[str, Any]) -> None:
        """Put JSON on ``.../events``."""
        self._publish("events", event)


def _send_threat(
    cfg: ZenohConfig,
    threat_id: str,
    payload: bytes | None,
    match_timeout_s: float,
) -> bool:
    """Open a session to the service's endpoints, wait for a matching subscriber, put or delete.

    The helper's own session listens on an ephemeral loopback port and closes (flushing the put)
    before returning. Returns whether a subscriber matched before the put (it is sent either way).
    """
    conf = zenoh_config(cfg.mode, [EPHEMERAL_LOOPBACK], [*cfg.connect, *cfg.listen])
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as err:
        raise InputError(f"zenoh: cannot open session: {err}") from None
    with session:
        publisher = session.declare_publisher(f"{cfg.prefix}/threats/{threat_id}", encoding=_JSON)
        matched = threading.Event()
        publisher.declare_matching_listener(
            lambda status: matched.set() if status.matching else None
        )
        # the stub types matching_status as bool; at run time it is a MatchingStatus
        status: Any = publisher.matching_status
        is_matched = bool(status.matching) or matched.wait(match_timeout_s)
        if payload is None:
            publisher.delete()
        else:
            publisher.put(payload)
    return is_matched


def publish_threat(
    cfg: ZenohConfig,
    threat_id: str,
    x: float,
    y: float,
    radius_m: float = 10.0,
    ttl_s: float | None = None,
    *,
    match_timeout_s: float = 2.0,
) -> bool:
    """PUT a threat report on ``{prefix}/threats/{threat_id}`` (``mission-service threat add``).

    The report is checked first (id, finite numbers, ``0 < radius_m <= max_radius_m``,
    ``ttl_s > 0``; the terrain check is the service's) and :class:`InputError` names the problem.
    Without a stamp, ``ttl_s`` counts from the service's receipt. Returns whether a subscriber
    matched within ``match_timeout_s``.
    """
    report = ThreatReport(id=threat_id, x=x, y=y, radius_m=radius_m, ttl_s=ttl_s)
    problem = check_report(report, threat_id, cfg.max_radius_m)
    if problem is not None:
        raise InputError(f"threat {threat_id!r}: {problem.reason}: {problem.detail}")
    payload = report.model_dump_json(exclude_none=True).encode()
    return _send_threat(cfg, threat_id, payload, match_timeout_s)


def remove_threat(
    cfg: ZenohConfig,
    threat_id: str,
    *,
    match_timeout_s: float = 2.0,
) -> bool:
    """DELETE ``{prefix}/threats/{threat_id}`` (``mission-service threat remove``); see above."""
    report = ThreatReport(id=threat_id, x=0.0, y=0.0)
    problem = check_report(report, threat_id, cfg.max_radius_m)
    if problem is not None:
        raise InputError(f"threat {threat_id!r}: {problem.reason}: {problem.detail}")
    return _send_threat(cfg, threat_id, None, match_timeout_s)
