"""The Zenoh bus: threat reports in; state, plan, events, status and liveliness out (thesis 6.3).

Key space (INTERFACE.md "Zenoh"), with ``P = {prefix}`` and ``V = P/vehicles/{vehicle_id}``:

* ``P/threats/{threat_id}``: PUT a JSON report, DELETE lifts it (subscribed as ``P/threats/**``);
* ``V/state``, ``V/plan``, ``V/events``: JSON publications;
* ``V/status``: a queryable answering the last status snapshot (below);
* ``V/alive``: a liveliness token while the bus is open;
* ``V/trajectory``: the reference ahead (:mod:`mission_service.core.fleet`), put by an advanced
  publisher that keeps the last one for late joiners; the others' are subscribed as
  ``P/vehicles/*/trajectory`` by an advanced subscriber that asks the publishers it detects
  late for that last sample (``zenoh.ext``; sessions are timestamped for it). A DELETE on the key
  (a service's clean exit) forgets that peer;
* ``P/threats/**`` is also a queryable answering the threats this service holds (their raw
  reports, as received: signed ones still carry their signature), and the bus asks it once at
  start-up, so that a service started late learns the threats reported before it.

Every session is opened in peer or client mode with multicast scouting off and, unless the caller
explicitly allows more, listens on loopback only (Zenoh's own default scouts by multicast and
listens on every interface). With ``[zenoh] config_file`` the session is that Zenoh JSON5 file
(TLS, ``transport/auth/usrpwd``, ``access_control``; see ``configs/zenoh-tls.json5``), with the
same loopback rule on its listen endpoints (a file that sets none would listen on every
interface, Zenoh's default, so it must set them). Every session, built or from a file, also gets
(:func:`restrict_session`): gossip scouting off and nothing auto-connected from what gossip tells
(``scouting/gossip/enabled = false``, ``multihop = false``, ``autoconnect = []``: it talks to the
endpoints configured and to those that dial it, never to peers it has only heard of), and
messages of at most :data:`MAX_MESSAGE_BYTES` (1 MiB, ``transport/link/rx/max_message_size``;
Zenoh's default is 1 GiB: a larger message is dropped by Zenoh before any of it reaches Python),
and timestamps (``timestamping/enabled``, which the advanced publisher needs).

Trajectories of peers go through the same kind of inbox as threat reports (the newest per key,
at most ``MAX_PEERS`` keys per sender) and, with a threat key, through the same authentication
on Zenoh's thread (their own ``seq`` book: a peer signs its trajectories like a threat report);
our own trajectory is signed then too.

Threat reports. With ``[zenoh] threat_hmac_key_file`` / ``_env`` every PUT and DELETE on
``P/threats/**`` is authenticated *on Zenoh's callback thread, before the inbox*
(:class:`~mission_service.adapters.message_auth.Authenticator`: the signature over the operation
and full key, the stamp's freshness, then the sender's ``seq``; see
:mod:`mission_service.core.signed`). A message that fails is counted by reason
(:meth:`ZenohBus.inbox_stats`, ``rejected``), logged at a bounded rate and dropped: it never
reaches the inbox, so nothing unauthenticated can delay, displace or evict an authenticated
event or wake the service. Without a key every event goes in, and anyone on the bus can add and
remove zones. :func:`publish_threat` and :func:`remove_threat` sign with the key when there is
one (a DELETE carries the signed ``{"sender", "seq", "stamp", "hmac"}`` as its attachment).

The inbox (:class:`ThreatInbox`) keeps only the newest event per key (a key reported 1,000 times
between two drains holds one slot, so it delays no other key) and at most ``max_keys`` pending
keys *per sender* (the authenticated ``sender``; every event shares one anonymous sender when
there is no key): one sender's flood of keys cannot lock another's out. The service drains it and
parses with :mod:`mission_service.core.threats`, without a key (the events are authenticated).

Status. The ``V/status`` queryable answers from a snapshot, the JSON bytes of the last
:meth:`ZenohBus.set_status_snapshot` (the service refreshes it, e.g. with every state
publication), so a query costs no computation; queries beyond a token bucket
(:data:`STATUS_QUERIES_PER_S`, burst :data:`STATUS_BURST`, for all queriers together) get an
error reply ``rate limited`` and are counted (:meth:`ZenohBus.status_stats`).
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
import math
import os
import queue
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import TracebackType
from typing import Any, Generic, Literal, Protocol, TypeVar

import numpy as np
import zenoh
from zenoh.ext import (
    AdvancedPublisher,
    CacheConfig,
    HistoryConfig,
    declare_advanced_publisher,
    declare_advanced_subscriber,
)

from mission_service.adapters.message_auth import (
    Authenticator,
    RejectionLog,
    SeqFile,
    default_sender,
    default_seq_file,
    sign_for_sending,
)
from mission_service.adapters.signing import MIN_HMAC_KEY_BYTES, load_key
from mission_service.config import ZenohConfig
from mission_service.core.fleet import MAX_TRAJECTORY_BYTES
from mission_service.core.rate_limit import TokenBucket
from mission_service.core.signed import (
    DECODE_REASONS,
    SIGNATURE_FIELDS,
    Operation,
    Rejection,
    decode_object,
)
from mission_service.core.threats import MAX_PAYLOAD_BYTES, ThreatReport, check_report
from mission_service.errors import InputError

Clock = Callable[[], float]
EventKind = Literal["put", "delete"]

log = logging.getLogger(__name__)

DEFAULT_MAX_KEYS = 1024
"""Distinct threat keys one sender may have pending in the inbox between two drains."""

DEFAULT_MAX_SENDERS = 16
"""Threat senders whose ``seq`` the bus remembers. With the inbox's cap per sender this bounds
the inbox: at most 16 x 1,024 events of at most 2 x 4 KiB (about 140 MB, and only key holders
can fill it; real reports are under 300 bytes)."""

MAX_MESSAGE_BYTES = 1 << 20
"""The largest Zenoh message a session accepts (``transport/link/rx/max_message_size``)."""

MAX_PEERS = 64
"""Peer trajectory keys one sender may have pending in the inbox between two drains."""

BOOK_QUERY_TIMEOUT_S = 2.0
"""How long the start-up query for the threats other services hold is answered."""

STATUS_QUERIES_PER_S = 20.0
STATUS_BURST = 20
"""The status queryable answers at most this many queries at once, then 20 a second."""

STATUS_PROVIDER_PERIOD_S = 0.5
"""With a status provider (and no fresher snapshot), it is called at most this often."""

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
    _check_listen(listen_list, allow_non_loopback, "zenoh ")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("listen/endpoints", json.dumps(listen_list))
    conf.insert_json5("connect/endpoints", json.dumps(connect_list))
    return restrict_session(conf)


def restrict_session(conf: zenoh.Config) -> zenoh.Config:
    """``conf`` with multicast and gossip scouting off, no auto-connection from what gossip
    tells, and messages of at most :data:`MAX_MESSAGE_BYTES` (a smaller limit is kept)."""
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("scouting/gossip/multihop", "false")
    conf.insert_json5("scouting/gossip/autoconnect", "[]")
    limit = json.loads(conf.get_json("transport/link/rx/max_message_size"))
    if not isinstance(limit, int) or not 0 < limit <= MAX_MESSAGE_BYTES:
        conf.insert_json5("transport/link/rx/max_message_size", str(MAX_MESSAGE_BYTES))
    conf.insert_json5("timestamping/enabled", "true")
    return conf


def _check_listen(endpoints: Iterable[str], allow_non_loopback: bool, where: str) -> None:
    for endpoint in endpoints:
        if not is_loopback_endpoint(endpoint) and not allow_non_loopback:
            raise InputError(
                f"{where}listen endpoint {endpoint!r} is not loopback; listening wider (use "
                "TLS and user/password authentication) must be allowed explicitly with "
                "[zenoh] allow_non_loopback = true"
            )


def _endpoints(conf: zenoh.Config, which: Literal["listen", "connect"]) -> list[str]:
    """``listen/endpoints`` (or connect) of a config: a list, or per mode ``{"peer": [...]}``."""
    value = json.loads(conf.get_json(f"{which}/endpoints"))
    if isinstance(value, dict):
        return [str(e) for endpoints in value.values() for e in endpoints or ()]
    return [str(e) for e in value or ()]


def config_from_file(path: Path, *, allow_non_loopback: bool = False) -> zenoh.Config:
    """A Zenoh JSON5 config file, :func:`restrict_session` applied, listen endpoints checked.

    InputError names the file when it cannot be loaded, and any listen endpoint that is not
    loopback unless ``allow_non_loopback`` (Zenoh's default listens on every interface).
    """
    try:
        conf = zenoh.Config.from_file(str(path))
    except (zenoh.ZError, OSError, ValueError) as err:
        raise InputError(f"zenoh.config_file {path}: cannot load: {err}") from None
    _check_listen(_endpoints(conf, "listen"), allow_non_loopback, f"zenoh.config_file {path}: ")
    return restrict_session(conf)


def session_config(cfg: ZenohConfig, *, allow_non_loopback: bool = False) -> zenoh.Config:
    """The service's session: ``cfg.config_file`` when set, else built from the fields."""
    if cfg.config_file is not None:
        return config_from_file(cfg.config_file, allow_non_loopback=allow_non_loopback)
    return zenoh_config(cfg.mode, cfg.listen, cfg.connect, allow_non_loopback=allow_non_loopback)


def _hmac_key(
    cfg: ZenohConfig, which: Literal["threat", "command"], environ: Mapping[str, str]
) -> bytes | None:
    key_file = cfg.threat_hmac_key_file if which == "threat" else cfg.command_hmac_key_file
    key_env = cfg.threat_hmac_key_env if which == "threat" else cfg.command_hmac_key_env
    key = load_key(
        key_file,
        key_env,
        environ,
        labels=(f"zenoh.{which}_hmac_key_file", f"zenoh.{which}_hmac_key_env"),
        min_bytes=MIN_HMAC_KEY_BYTES,
        exact=False,
        strict=cfg.strict_key_permissions,
    )
    return None if key is None else key.value


def load_threat_hmac_key(cfg: ZenohConfig, environ: Mapping[str, str]) -> bytes | None:
    """The threat HMAC key of ``[zenoh]`` (at least 16 bytes), or None."""
    return _hmac_key(cfg, "threat", environ)


def load_command_hmac_key(cfg: ZenohConfig, environ: Mapping[str, str]) -> bytes | None:
    """The command HMAC key of ``[zenoh]`` (at least 16 bytes), or None."""
    return _hmac_key(cfg, "command", environ)


@dataclass(frozen=True)
class ThreatEvent:
    """One raw threat sample as received; ``payload`` is cut at ``MAX_PAYLOAD_BYTES + 1`` bytes.

    ``threat_id`` is the key after ``{prefix}/threats/`` (a key with more chunks gives an id with a
    ``/``, which the parser rejects as ``bad_key``). ``received_s`` is on the bus's clock,
    ``received_unix_s`` the Unix time of the same instant. ``attachment`` is the sample's
    attachment (cut like the payload; a signed DELETE carries its signature there). ``sender``
    is the authenticated sender, None when the bus has no threat key.
    """

    key: str
    threat_id: str
    kind: EventKind
    payload: bytes
    received_s: float
    received_unix_s: float
    attachment: bytes = b""
    sender: str | None = None


class _Keyed(Protocol):
    @property
    def key(self) -> str: ...

    @property
    def sender(self) -> str | None: ...


_Event = TypeVar("_Event", bound=_Keyed)


@dataclass(frozen=True)
class InboxStats:
    """Events that never reached a drain: overwritten by a newer one on its key, dropped (a new
    key beyond its sender's cap, or a failure on Zenoh's thread), or rejected before the inbox
    (by reason: not authenticated, stale, replayed)."""

    coalesced: int
    dropped: int
    rejected: Mapping[str, int] = field(default_factory=dict)


@dataclass(frozen=True)
class StatusStats:
    """Status queries answered from the snapshot, and refused by the rate limit."""

    answered: int
    refused: int


class ThreatInbox(Generic[_Event]):
    """A bounded, thread-safe map key -> newest event, in order of each key's first arrival.

    Only the newest event of a key survives until the next drain: that is the key's current
    statement (a PUT then a DELETE drains as the DELETE; a valid then an invalid report as the
    invalid one, which the service rejects while keeping any zone it already holds for that id).
    Each sender (``event.sender``; None is one anonymous sender) may hold at most ``max_keys``
    pending keys: an event on a new key beyond that is dropped and counted, an event on a pending
    key always replaces it (the key then counts for its new sender).
    """

    def __init__(
        self, max_keys: int = DEFAULT_MAX_KEYS, arrived: threading.Event | None = None
    ) -> None:
        if max_keys < 1:
            raise ValueError("max_keys must be at least 1")
        self._max_keys = max_keys
        self._lock = threading.Lock()
        self._pending: dict[str, _Event] = {}
        self._held: dict[str | None, int] = {}
        self._coalesced = 0
        self._dropped = 0
        self._arrived = arrived if arrived is not None else threading.Event()
        """Set when an event is pushed (shared with the bus's command queryable, so that one
        wait serves both)."""

    def push(self, event: _Event) -> None:
        """Keep ``event`` as its key's newest; drop it if the key is new and its sender full."""
        with self._lock:
            previous = self._pending.get(event.key)
            if previous is not None:
                self._coalesced += 1
                self._held[previous.sender] -= 1
            elif self._held.get(event.sender, 0) >= self._max_keys:
                self._dropped += 1
                return
            self._held[event.sender] = self._held.get(event.sender, 0) + 1
            self._pending[event.key] = event
        self._arrived.set()

    def count_drop(self) -> None:
        """Count an event lost before it could be pushed."""
        with self._lock:
            self._dropped += 1

    def drain(self) -> list[_Event]:
        """Take every pending event."""
        with self._lock:
            events = list(self._pending.values())
            self._pending.clear()
            self._held.clear()
        return events

    def stats(self) -> InboxStats:
        """Totals since the inbox was made (``rejected`` is the bus's to fill in)."""
        with self._lock:
            return InboxStats(self._coalesced, self._dropped)


def _seq_counter(unix_clock: Clock) -> Callable[[], int]:
    """A signer's ``seq`` kept in memory: ``max(unix_clock() in us, last + 1)``."""
    last = 0

    def next_seq() -> int:
        nonlocal last
        last = max(int(unix_clock() * 1e6), last + 1)
        return last

    return next_seq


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


MAX_PENDING_COMMANDS = 16
"""Commands queued and not yet answered; more are refused at once (reason ``busy``)."""


def _answer(query: Any, vehicle_key: str, doc: Mapping[str, Any]) -> None:
    """Reply once to a query and finalise it (zenoh-python sends the final response on drop)."""
    try:
        query.reply(f"{vehicle_key}/command", to_json_bytes(doc), encoding=_JSON)
    except Exception:  # the querier went away: nothing to do
        log.debug("command reply failed", exc_info=True)
    finally:
        with contextlib.suppress(Exception):
            query.drop()


@dataclass(eq=False)
class CommandRequest:
    """One command query: its body (signature fields removed, authenticated when a command key
    is configured) and the query to :meth:`answer` once."""

    body: dict[str, Any]
    received_s: float
    _query: Any
    _vehicle_key: str
    _bus: ZenohBus
    answered: bool = False

    def answer(self, doc: Mapping[str, Any]) -> None:
        """Reply ``doc`` (``accepted``, ``mission_id``, ``reason``); later calls do nothing."""
        if self.answered:
            return
        self.answered = True
        _answer(self._query, self._vehicle_key, doc)
        self._bus._command_answered()


class ZenohBus:
    """The service's Zenoh session (a context manager: ``with ZenohBus(...) as bus``).

    ``status_provider`` (optional) fills the status snapshot when the service has set none for
    :data:`STATUS_PROVIDER_PERIOD_S`: it is then called on Zenoh's thread, at most that often,
    and must be thread-safe; a service that calls :meth:`set_status_snapshot` needs none.
    ``clock`` (default ``time.monotonic``) stamps received threat events and paces the status
    limit; ``unix_clock`` (default ``time.time``) gives the Unix time of the same instant. The
    threat HMAC key is read from ``environ`` (default ``os.environ``) when ``cfg`` names a
    variable. ``max_keys`` is the inbox's cap per sender, ``max_senders`` the senders whose
    ``seq`` is remembered.
    """

    def __init__(
        self,
        cfg: ZenohConfig,
        vehicle_id: str,
        status_provider: Callable[[], Mapping[str, Any]] | None = None,
        *,
        clock: Clock = time.monotonic,
        unix_clock: Clock = time.time,
        max_keys: int = DEFAULT_MAX_KEYS,
        max_senders: int = DEFAULT_MAX_SENDERS,
        allow_non_loopback: bool = False,
        environ: Mapping[str, str] | None = None,
    ) -> None:
        self._conf = session_config(cfg, allow_non_loopback=allow_non_loopback)
        key = load_threat_hmac_key(cfg, os.environ if environ is None else environ)
        self._threat_auth = None if key is None else Authenticator(key, max_senders=max_senders)
        self.prefix = cfg.prefix
        self.vehicle_key = f"{cfg.prefix}/vehicles/{vehicle_id}"
        self._threats_root = f"{cfg.prefix}/threats/"
        self.clock = clock
        self._unix_clock = unix_clock
        self._wake = threading.Event()
        self._inbox: ThreatInbox[ThreatEvent] = ThreatInbox(max_keys, self._wake)
        self._peer_inbox: ThreatInbox[ThreatEvent] = ThreatInbox(MAX_PEERS, self._wake)
        self._trajectory_auth = None if key is None else Authenticator(key)
        self._sign = (
            None
            if key is None
            else signer(cfg, key, {}, seq_source=_seq_counter(unix_clock), unix_clock=unix_clock)
        )
        self._vehicles_root = f"{cfg.prefix}/vehicles/"
        self._book: dict[str, bytes] = {}
        """Raw reports of the threats this service holds, by key (the threat book queryable)."""
        self._book_lock = threading.Lock()
        self._trajectory_pub: AdvancedPublisher | None = None
        self.rejections = RejectionLog(log, "threat message", clock=clock)
        """Threat PUTs and DELETEs refused before the inbox, counted and logged at a bounded
        rate."""
        command_key = load_command_hmac_key(cfg, os.environ if environ is None else environ)
        self._command_auth = None if command_key is None else Authenticator(command_key)
        self._commands: queue.SimpleQueue[CommandRequest] = queue.SimpleQueue()
        self._commands_pending = 0
        self._commands_lock = threading.Lock()
        self.command_rejections = RejectionLog(log, "command", clock=clock)
        """Commands refused before the service saw them (unauthenticated, replayed, busy)."""
        self._status_provider = status_provider
        self._status_lock = threading.Lock()
        self._status_snapshot: tuple[bytes, float] | None = None
        self._status_bucket = TokenBucket(STATUS_QUERIES_PER_S, STATUS_BURST)
        self._status_answered = 0
        self._status_refused = 0
        self._session: zenoh.Session | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._entities: list[Any] = []

    @property
    def authenticates_threats(self) -> bool:
        """True when a threat key is configured: only signed, fresh, new events reach the inbox."""
        return self._threat_auth is not None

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
        if self._threat_auth is None:
            log.info(
                "threat reports are not authenticated (no [zenoh] threat_hmac_key_file/_env): "
                "anyone who can reach this bus can add and remove no-fly zones"
            )
        try:
            self._entities = [
                session.declare_subscriber(f"{self._threats_root}**", self._on_threat),
                session.declare_queryable(f"{self.vehicle_key}/status", self._on_status),
                session.declare_queryable(f"{self.vehicle_key}/command", self._on_command),
                session.liveliness().declare_token(f"{self.vehicle_key}/alive"),
                session.declare_queryable(f"{self._threats_root}**", self._on_book_query),
                declare_advanced_subscriber(
                    session,
                    f"{self._vehicles_root}*/trajectory",
                    self._on_trajectory,
                    history=HistoryConfig(detect_late_publishers=True, max_samples=1),
                ),
            ]
            self._trajectory_pub = declare_advanced_publisher(
                session,
                f"{self.vehicle_key}/trajectory",
                encoding=_JSON,
                cache=CacheConfig(max_samples=1),
                publisher_detection=True,
            )
            self._publishers = {
                name: session.declare_publisher(f"{self.vehicle_key}/{name}", encoding=_JSON)
                for name in ("state", "plan", "events")
            }
        except zenoh.ZError:
            self.close()
            raise
        self._ask_threat_books(session)

    def _ask_threat_books(self, session: zenoh.Session) -> None:
        """Ask every service's threat book once, on a thread (the replies go through
        :meth:`_on_threat` like any report: authenticated there with a key)."""

        def ask() -> None:
            try:
                for reply in session.get(f"{self._threats_root}**", timeout=BOOK_QUERY_TIMEOUT_S):
                    if reply.ok is not None:
                        self._on_threat(reply.ok)
            except Exception:  # the session closed meanwhile: nothing to learn
                log.debug("threat book query failed", exc_info=True)

        threading.Thread(target=ask, name="threat-book-query", daemon=True).start()

    def close(self) -> None:
        """Undeclare everything and close the session; safe to call twice."""
        session, self._session = self._session, None
        if session is None:
            return
        self._publishers.clear()
        self._entities.clear()
        self._trajectory_pub = None
        session.close()  # type: ignore[no-untyped-call]  # zenoh's stub has no return type

    @property
    def started(self) -> bool:
        """True between :meth:`start` and :meth:`close`."""
        return self._session is not None

    def _on_threat(self, sample: zenoh.Sample) -> None:
        """Zenoh's thread: authenticate (with a key), then record the raw sample; never raises
        (a failure is a drop)."""
        try:
            now_s = self.clock()
            now_unix_s = self._unix_clock()
            key = str(sample.key_expr)
            deleting = sample.kind == zenoh.SampleKind.DELETE
            payload = b"" if deleting else sample.payload.to_bytes()[: MAX_PAYLOAD_BYTES + 1]
            attached = sample.attachment
            attachment = b"" if attached is None else attached.to_bytes()[: MAX_PAYLOAD_BYTES + 1]
            event = ThreatEvent(
                key=key,
                threat_id=key.removeprefix(self._threats_root),
                kind="delete" if deleting else "put",
                payload=payload,
                received_s=now_s,
                received_unix_s=now_unix_s,
                attachment=attachment,
            )
            if self._threat_auth is not None:
                verdict = self._threat_auth.check(
                    event.kind,
                    key,
                    attachment if deleting else payload,
                    now_unix_s,
                    exact_fields=SIGNATURE_FIELDS if deleting else None,
                )
                if isinstance(verdict, Rejection):
                    if deleting and verdict.reason in DECODE_REASONS:  # a DELETE without signature
                        verdict = Rejection("hmac", f"unsigned removal ({verdict.reason})")
                    self.rejections.note(verdict, key)
                    return
                event = replace(event, sender=verdict.signature.sender)
        except Exception:
            self._inbox.count_drop()
            return
        self._inbox.push(event)

    def _on_trajectory(self, sample: zenoh.Sample) -> None:
        """Zenoh's thread: a peer's trajectory (ours is skipped), authenticated with a key, into
        the peer inbox (``threat_id`` holds the peer's vehicle id); never raises."""
        try:
            key = str(sample.key_expr)
            if key == f"{self.vehicle_key}/trajectory":
                return
            deleting = sample.kind == zenoh.SampleKind.DELETE
            payload = b"" if deleting else sample.payload.to_bytes()[: MAX_TRAJECTORY_BYTES + 1]
            vehicle_id = key.removeprefix(self._vehicles_root).removesuffix("/trajectory")
            event = ThreatEvent(
                key=key,
                threat_id=vehicle_id,
                kind="delete" if deleting else "put",
                payload=payload,
                received_s=self.clock(),
                received_unix_s=self._unix_clock(),
            )
            if self._trajectory_auth is not None and not deleting:
                verdict = self._trajectory_auth.check("put", key, payload, event.received_unix_s)
                if isinstance(verdict, Rejection):
                    self.rejections.note(verdict, key)
                    return
                event = replace(event, sender=verdict.signature.sender)
        except Exception:
            self._peer_inbox.count_drop()
            return
        self._peer_inbox.push(event)

    def _on_book_query(self, query: Any) -> None:
        """Zenoh's thread: reply the raw report of every threat held that the selector's key
        expression covers."""
        try:
            wanted = query.key_expr
            with self._book_lock:
                book = list(self._book.items())
            for key, payload in book:
                if wanted.intersects(zenoh.KeyExpr(key)):
                    query.reply(key, payload, encoding=_JSON)
        except Exception:
            log.debug("threat book reply failed", exc_info=True)
        finally:
            with contextlib.suppress(Exception):
                query.drop()

    def set_threat_book(self, reports: Mapping[str, bytes]) -> None:
        """The raw reports (by full key) of the threats this service holds now."""
        with self._book_lock:
            self._book = dict(reports)

    def drain_trajectory_events(self) -> list[ThreatEvent]:
        """Every peer trajectory (or DELETE) received since the last drain, newest per key."""
        return self._peer_inbox.drain()

    def publish_trajectory(self, message: Mapping[str, Any]) -> None:
        """Put our trajectory (signed with the threat key when there is one)."""
        pub = self._trajectory_pub
        if pub is None:
            raise RuntimeError("ZenohBus is not started")
        doc = _jsonable(message)
        if self._sign is not None:
            doc = self._sign(doc, "put", f"{self.vehicle_key}/trajectory")
        pub.put(to_json_bytes(doc))

    def withdraw_trajectory(self) -> None:
        """DELETE our trajectory (a clean exit: the peers forget this vehicle)."""
        pub = self._trajectory_pub
        if pub is not None:
            with contextlib.suppress(zenoh.ZError):
                pub.delete()

    def set_status_snapshot(self, status: Mapping[str, Any]) -> None:
        """What ``.../status`` answers from now on (encoded here, on the caller's thread)."""
        payload = to_json_bytes(status)
        stamped = (payload, self.clock())
        with self._status_lock:
            self._status_snapshot = stamped

    def _on_status(self, query: zenoh.Query) -> None:
        """Zenoh's thread: the snapshot's bytes, or an error reply (rate limited, none yet)."""
        now_s = self.clock()
        with self._status_lock:
            allowed = self._status_bucket.take(now_s)
            snapshot = self._status_snapshot
            if allowed:
                self._status_answered += 1
            else:
                self._status_refused += 1
        if not allowed:
            query.reply_err(b"status: rate limited")
            return
        provider = self._status_provider
        if provider is not None and (
            snapshot is None or now_s - snapshot[1] >= STATUS_PROVIDER_PERIOD_S
        ):
            try:
                snapshot = (to_json_bytes(provider()), now_s)
            except Exception as err:
                query.reply_err(f"status unavailable: {type(err).__name__}: {err}".encode())
                return
            with self._status_lock:
                self._status_snapshot = snapshot
        if snapshot is None:
            query.reply_err(b"status: not available yet")
            return
        query.reply(f"{self.vehicle_key}/status", snapshot[0], encoding=_JSON)

    def _on_command(self, query: zenoh.Query) -> None:
        """Zenoh's thread: authenticate (with a command key) and queue the command with its
        query; the service answers it (:meth:`CommandRequest.answer`) within a second."""
        try:
            payload = b"" if query.payload is None else query.payload.to_bytes()
            received_s, received_unix_s = self.clock(), self._unix_clock()
            key_expr = str(query.key_expr)
        except Exception:  # never raise on Zenoh's thread: refuse
            _answer(
                query,
                self.vehicle_key,
                {"accepted": False, "mission_id": None, "reason": "malformed query"},
            )
            return
        refusal: Rejection | None = None
        body: dict[str, Any] = {}
        if self._command_auth is not None:
            verdict = self._command_auth.check("get", key_expr, payload, received_unix_s)
            if isinstance(verdict, Rejection):
                refusal = verdict
            else:
                body = verdict.body
        else:
            decoded = decode_object(payload, MAX_PAYLOAD_BYTES)
            if isinstance(decoded, Rejection):
                refusal = decoded
            else:
                body = {k: v for k, v in decoded.items() if k not in SIGNATURE_FIELDS}
        with self._commands_lock:
            busy = self._commands_pending >= MAX_PENDING_COMMANDS
            if refusal is None and not busy:
                self._commands_pending += 1
        if refusal is None and busy:
            refusal = Rejection("busy", "too many commands pending")
        if refusal is not None:
            self.command_rejections.note(refusal, key_expr)
            doc = {
                "accepted": False,
                "mission_id": None,
                "reason": f"{refusal.reason}: {refusal.detail}",
            }
            _answer(query, self.vehicle_key, doc)
            return
        self._commands.put(CommandRequest(body, received_s, query, self.vehicle_key, self))
        self._wake.set()

    def _command_answered(self) -> None:
        with self._commands_lock:
            self._commands_pending -= 1

    def drain_commands(self) -> list[CommandRequest]:
        """Every command received since the last drain (each to be answered)."""
        out: list[CommandRequest] = []
        while True:
            try:
                out.append(self._commands.get_nowait())
            except queue.Empty:
                return out

    def status_stats(self) -> StatusStats:
        """Status queries answered and refused so far."""
        with self._status_lock:
            return StatusStats(self._status_answered, self._status_refused)

    def wait_for_input(self, timeout_s: float) -> bool:
        """Sleep until a threat event or a command arrives, or :meth:`wake` is called (True), or
        ``timeout_s`` passes (False): a caller that polls with this reacts at once instead of at
        its next tick. The wake-up is consumed here, before the caller drains its inputs: every
        input is queued before its wake-up, so one that comes during the drain is either drained
        or wakes the next wait at once (none is left waiting for a timeout)."""
        woke = self._wake.wait(timeout_s)
        self._wake.clear()
        return woke

    def wake(self) -> None:
        """End a :meth:`wait_for_input` now (another of the caller's inputs is ready; any
        thread)."""
        self._wake.set()

    def drain_threat_events(self) -> list[ThreatEvent]:
        """Every threat event received (and authenticated) since the last drain, newest per
        key."""
        return self._inbox.drain()

    def inbox_stats(self) -> InboxStats:
        """Threat events coalesced, dropped or rejected before the inbox so far."""
        stats = self._inbox.stats()
        return replace(stats, rejected=self.rejections.counts())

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


def _publisher_config(cfg: ZenohConfig) -> zenoh.Config:
    """A session that dials the service: its endpoints (or the config file's) as connect."""
    if cfg.config_file is None:
        return zenoh_config(cfg.mode, [EPHEMERAL_LOOPBACK], [*cfg.connect, *cfg.listen])
    conf = config_from_file(cfg.config_file, allow_non_loopback=True)
    dial = [*_endpoints(conf, "connect"), *_endpoints(conf, "listen")]
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps(sorted(set(dial))))
    return conf


def _send_threat(
    cfg: ZenohConfig,
    threat_id: str,
    payload: bytes | None,
    match_timeout_s: float,
    attachment: bytes | None = None,
) -> bool:
    """Open a session to the service's endpoints, wait for a matching subscriber, put or delete.

    The helper's own session listens on an ephemeral loopback port (none with a config file)
    and closes (flushing the put) before returning. Returns whether a subscriber matched before
    the put (it is sent either way).
    """
    conf = _publisher_config(cfg)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as err:
        raise InputError(f"zenoh: cannot open session: {err}") from None
    with session:
        publisher = session.declare_publisher(threat_key(cfg, threat_id), encoding=_JSON)
        matched = threading.Event()
        publisher.declare_matching_listener(
            lambda status: matched.set() if status.matching else None
        )
        # the stub types matching_status as bool; at run time it is a MatchingStatus
        status: Any = publisher.matching_status
        is_matched = bool(status.matching) or matched.wait(match_timeout_s)
        if payload is None:
            publisher.delete(attachment=attachment)
        else:
            publisher.put(payload)
    return is_matched


def threat_key(cfg: ZenohConfig, threat_id: str) -> str:
    """The full key expression of a threat: ``{prefix}/threats/{threat_id}``."""
    return f"{cfg.prefix}/threats/{threat_id}"


def signer(
    cfg: ZenohConfig,
    key: bytes,
    environ: Mapping[str, str],
    seq_source: Callable[[], int] | None = None,
    unix_clock: Clock = time.time,
) -> Callable[[Mapping[str, Any], Operation, str], dict[str, Any]]:
    """``sign(message, operation, key_expr)`` for this host: ``[zenoh] sender`` (default
    ``user@host``), ``seq`` from ``seq_source`` (default the :class:`SeqFile` of ``[zenoh]
    seq_file``), stamped by ``unix_clock``. The ``command`` CLI signs with this too."""
    sender = cfg.sender or default_sender()
    if seq_source is None:
        seq_source = SeqFile(cfg.seq_file or default_seq_file(environ), unix_clock).next
    source = seq_source

    def sign(message: Mapping[str, Any], operation: Operation, key_expr: str) -> dict[str, Any]:
        return sign_for_sending(
            message,
            operation=operation,
            key_expr=key_expr,
            key=key,
            sender=sender,
            seq_source=source,
            unix_clock=unix_clock,
        )

    return sign


def publish_threat(
    cfg: ZenohConfig,
    threat_id: str,
    x: float,
    y: float,
    radius_m: float = 10.0,
    ttl_s: float | None = None,
    *,
    match_timeout_s: float = 2.0,
    environ: Mapping[str, str] | None = None,
    unix_clock: Clock = time.time,
    seq_source: Callable[[], int] | None = None,
    wgs84: bool = False,
    velocity: tuple[float, float] | None = None,
) -> bool:
    """PUT a threat report on ``{prefix}/threats/{threat_id}`` (``mission-service threat add``);
    with ``wgs84`` the centre ``(x, y)`` is ``(lat, lon)`` in degrees.

    The report is checked first (id, finite numbers, ``0 < radius_m <= max_radius_m``,
    ``ttl_s > 0``; the terrain check is the service's) and :class:`InputError` names the problem.
    Without a stamp, ``ttl_s`` counts from the service's receipt. With a threat HMAC key in
    ``cfg`` (its variable read from ``environ``, default ``os.environ``) the report is signed
    (:func:`signer`: ``stamp = unix_clock()``, the next ``seq``). Returns whether a subscriber
    matched within ``match_timeout_s``. ``velocity`` makes it a moving threat: ``(vx, vy)`` m/s in
    the world frame, or ``(north, east)`` with ``wgs84``; the report is then stamped
    ``unix_clock()`` (the disk moves from there).
    """
    moving: dict[str, float] = {}
    if velocity is not None:
        names = ("v_north_m_s", "v_east_m_s") if wgs84 else ("vx_m_s", "vy_m_s")
        moving = {names[0]: velocity[0], names[1]: velocity[1], "stamp": unix_clock()}
    try:
        report = ThreatReport.model_validate(
            {"id": threat_id, "radius_m": radius_m, "ttl_s": ttl_s}
            | ({"lat": x, "lon": y} if wgs84 else {"x": x, "y": y})
            | moving
        )
    except ValueError as err:
        raise InputError(f"threat {threat_id!r}: {str(err).splitlines()[0]}") from None
    problem = check_report(report, threat_id, cfg.max_radius_m)
    if problem is not None:
        raise InputError(f"threat {threat_id!r}: {problem.reason}: {problem.detail}")
    env = os.environ if environ is None else environ
    key = load_threat_hmac_key(cfg, env)
    body = report.model_dump(exclude_none=True)
    if key is not None:
        body = signer(cfg, key, env, seq_source, unix_clock)(
            body, "put", threat_key(cfg, threat_id)
        )
    return _send_threat(cfg, threat_id, to_json_bytes(body), match_timeout_s)


def remove_threat(
    cfg: ZenohConfig,
    threat_id: str,
    *,
    match_timeout_s: float = 2.0,
    environ: Mapping[str, str] | None = None,
    unix_clock: Clock = time.time,
    seq_source: Callable[[], int] | None = None,
) -> bool:
    """DELETE ``{prefix}/threats/{threat_id}`` (``mission-service threat remove``); see above.

    With a threat HMAC key the DELETE carries the signed ``{"sender", "seq", "stamp", "hmac"}``.
    """
    report = ThreatReport(id=threat_id, x=0.0, y=0.0)
    problem = check_report(report, threat_id, cfg.max_radius_m)
    if problem is not None:
        raise InputError(f"threat {threat_id!r}: {problem.reason}: {problem.detail}")
    env = os.environ if environ is None else environ
    key = load_threat_hmac_key(cfg, env)
    attachment = None
    if key is not None:
        sign = signer(cfg, key, env, seq_source, unix_clock)
        attachment = to_json_bytes(sign({}, "delete", threat_key(cfg, threat_id)))
    return _send_threat(cfg, threat_id, None, match_timeout_s, attachment)


def vehicle_key(cfg: ZenohConfig, vehicle_id: str) -> str:
    """``{prefix}/vehicles/{vehicle_id}``."""
    return f"{cfg.prefix}/vehicles/{vehicle_id}"


def _query_vehicle(
    cfg: ZenohConfig, vehicle_id: str, what: str, payload: bytes | None, timeout_s: float
) -> dict[str, Any]:
    """GET ``{vehicle}/{what}`` once the vehicle's liveliness token is seen; its JSON reply.

    InputError when the vehicle cannot be reached or does not answer within ``timeout_s``.
    """
    root = vehicle_key(cfg, vehicle_id)
    try:
        session = zenoh.open(_publisher_config(cfg))
    except zenoh.ZError as err:
        raise InputError(f"zenoh: cannot open session: {err}") from None
    with session:
        deadline = time.monotonic() + timeout_s
        while not list(session.liveliness().get(f"{root}/alive", timeout=0.2)):
            if time.monotonic() > deadline:
                raise InputError(f"vehicle {vehicle_id!r}: not reachable on the bus ({root})")
        left = max(deadline - time.monotonic(), 1.0)
        replies = list(session.get(f"{root}/{what}", payload=payload, timeout=left))
    for reply in replies:
        if reply.ok is not None:
            doc = json.loads(reply.ok.payload.to_bytes())
            if isinstance(doc, dict):
                return doc
        elif reply.err is not None:
            raise InputError(f"{what}: {reply.err.payload.to_bytes().decode(errors='replace')}")
    raise InputError(f"vehicle {vehicle_id!r}: no answer to {what} within {timeout_s:g} s")


def send_command(
    cfg: ZenohConfig,
    vehicle_id: str,
    command: Mapping[str, Any],
    *,
    timeout_s: float = 5.0,
    environ: Mapping[str, str] | None = None,
    seq_source: Callable[[], int] | None = None,
) -> dict[str, Any]:
    """Send one operator command (signed when ``[zenoh] command_hmac_key_*`` is set) and return
    the service's reply ``{"accepted", "mission_id", "reason"}``."""
    env = os.environ if environ is None else environ
    key_expr = f"{vehicle_key(cfg, vehicle_id)}/command"
    key = load_command_hmac_key(cfg, env)
    body: Mapping[str, Any] = command
    if key is not None:
        body = signer(cfg, key, env, seq_source)(command, "get", key_expr)
    return _query_vehicle(cfg, vehicle_id, "command", to_json_bytes(body), timeout_s)


def query_status(cfg: ZenohConfig, vehicle_id: str, *, timeout_s: float = 5.0) -> dict[str, Any]:
    """The vehicle's ``status`` document."""
    return _query_vehicle(cfg, vehicle_id, "status", None, timeout_s)
