"""The Zenoh bus: threat reports in; state, plan, events, status and liveliness out (thesis 6.3).

Key space (INTERFACE.md "Zenoh"), with ``P = {prefix}`` and ``V = P/vehicles/{vehicle_id}``:

* ``P/threats/{threat_id}``: PUT a JSON report, DELETE lifts it (subscribed as ``P/threats/**``);
* ``V/state``, ``V/plan``, ``V/events``: JSON publications;
* ``V/status``: a queryable answering the JSON of a provider callable;
* ``V/alive``: a liveliness token while the bus is open.

Every session is opened in peer or client mode with multicast scouting off and, unless the caller
explicitly allows more, listens on loopback only (Zenoh's own default scouts by multicast and
listens on every interface). With ``[zenoh] config_file`` the session is that Zenoh JSON5 file
(TLS, ``transport/auth/usrpwd``, ``access_control``; see ``configs/zenoh-tls.json5``), with
multicast scouting forced off and the same loopback rule on its listen endpoints (a file that
sets none would listen on every interface, Zenoh's default, so it must set them).

With ``[zenoh] threat_hmac_key_file`` / ``_env`` the bus exposes the key
(:attr:`ZenohBus.threat_hmac_key`, for :func:`~mission_service.core.threats.parse_threat` and
:func:`~mission_service.core.threats.check_removal`); :func:`publish_threat` and
:func:`remove_threat` sign with it (a ``stamp`` is added to the report, a DELETE carries the
signed ``{"delete", "stamp", "hmac"}`` object as its attachment).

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
import os
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import numpy as np
import zenoh

from mission_service.adapters.signing import MIN_HMAC_KEY_BYTES, load_key
from mission_service.config import ZenohConfig
from mission_service.core.threats import MAX_PAYLOAD_BYTES, ThreatReport, check_report, sign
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
    _check_listen(listen_list, allow_non_loopback, "zenoh ")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen_list))
    conf.insert_json5("connect/endpoints", json.dumps(connect_list))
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
    """A Zenoh JSON5 config file, multicast scouting forced off, listen endpoints checked.

    InputError names the file when it cannot be loaded, and any listen endpoint that is not
    loopback unless ``allow_non_loopback`` (Zenoh's default listens on every interface).
    """
    try:
        conf = zenoh.Config.from_file(str(path))
    except (zenoh.ZError, OSError, ValueError) as err:
        raise InputError(f"zenoh.config_file {path}: cannot load: {err}") from None
    conf.insert_json5("scouting/multicast/enabled", "false")
    _check_listen(_endpoints(conf, "listen"), allow_non_loopback, f"zenoh.config_file {path}: ")
    return conf


def session_config(cfg: ZenohConfig, *, allow_non_loopback: bool = False) -> zenoh.Config:
    """The service's session: ``cfg.config_file`` when set, else built from the fields."""
    if cfg.config_file is not None:
        return config_from_file(cfg.config_file, allow_non_loopback=allow_non_loopback)
    return zenoh_config(cfg.mode, cfg.listen, cfg.connect, allow_non_loopback=allow_non_loopback)


def load_threat_hmac_key(cfg: ZenohConfig, environ: Mapping[str, str]) -> bytes | None:
    """The threat-report HMAC key of ``[zenoh]`` (at least 16 bytes), or None."""
    key = load_key(
        cfg.threat_hmac_key_file,
        cfg.threat_hmac_key_env,
        environ,
        labels=("zenoh.threat_hmac_key_file", "zenoh.threat_hmac_key_env"),
        min_bytes=MIN_HMAC_KEY_BYTES,
        exact=False,
    )
    return None if key is None else key.value


@dataclass(frozen=True)
class ThreatEvent:
    """One raw threat sample as received; ``payload`` is cut at ``MAX_PAYLOAD_BYTES + 1`` bytes.

    ``threat_id`` is the key after ``{prefix}/threats/`` (a key with more chunks gives an id with a
    ``/``, which the parser rejects as ``bad_key``). ``received_s`` is on the bus's clock,
    ``received_unix_s`` the Unix time of the same instant. ``attachment`` is the sample's
    attachment (cut like the payload; a signed DELETE carries its tag there).
    """

    key: str
    threat_id: str
    kind: EventKind
    payload: bytes
    received_s: float
    received_unix_s: float
    attachment: bytes = b""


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
        self._arrived = threading.Event()

    def push(self, event: ThreatEvent) -> None:
        """Keep ``event`` as its key's newest; drop it if the key is new and the inbox is full."""
        with self._lock:
            if event.key in self._pending:
                self._coalesced += 1
            elif len(self._pending) >= self._max_keys:
                self._dropped += 1
                return
            self._pending[event.key] = event
        self._arrived.set()

    def wait(self, timeout_s: float) -> bool:
        """Block until an event is pending or ``timeout_s`` passes; True when one is."""
        return self._arrived.wait(timeout_s)

    def count_drop(self) -> None:
        """Count an event lost before it could be pushed."""
        with self._lock:
            self._dropped += 1

    def drain(self) -> list[ThreatEvent]:
        """Take every pending event."""
        with self._lock:
            events = list(self._pending.values())
            self._pending.clear()
            self._arrived.clear()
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
    ``unix_clock`` (default ``time.time``) gives the Unix time of the same instant. The threat
    HMAC key is read from ``environ`` (default ``os.environ``) when ``cfg`` names a variable.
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
        environ: Mapping[str, str] | None = None,
    ) -> None:
        self._conf = session_config(cfg, allow_non_loopback=allow_non_loopback)
        self.threat_hmac_key = load_threat_hmac_key(cfg, os.environ if environ is None else environ)
        """The key threat reports must be signed with (None: reports are not authenticated)."""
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

    def wait_for_threats(self, timeout_s: float) -> bool:
        """Sleep until a threat event arrives (True) or ``timeout_s`` passes (False): a caller
        that polls with this reacts to a report at once instead of at its next tick."""
        return self._inbox.wait(timeout_s)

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
        publisher = session.declare_publisher(f"{cfg.prefix}/threats/{threat_id}", encoding=_JSON)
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
) -> bool:
    """PUT a threat report on ``{prefix}/threats/{threat_id}`` (``mission-service threat add``).

    The report is checked first (id, finite numbers, ``0 < radius_m <= max_radius_m``,
    ``ttl_s > 0``; the terrain check is the service's) and :class:`InputError` names the problem.
    Without a stamp, ``ttl_s`` counts from the service's receipt. With a threat HMAC key in
    ``cfg`` (its variable read from ``environ``, default ``os.environ``) the report gets
    ``stamp = unix_clock()`` and is signed. Returns whether a subscriber matched within
    ``match_timeout_s``.
    """
    report = ThreatReport(id=threat_id, x=x, y=y, radius_m=radius_m, ttl_s=ttl_s)
    problem = check_report(report, threat_id, cfg.max_radius_m)
    if problem is not None:
        raise InputError(f"threat {threat_id!r}: {problem.reason}: {problem.detail}")
    key = load_threat_hmac_key(cfg, os.environ if environ is None else environ)
    body = report.model_dump(exclude_none=True)
    if key is not None:
        body = sign({**body, "stamp": unix_clock()}, key)
    return _send_threat(cfg, threat_id, to_json_bytes(body), match_timeout_s)


def remove_threat(
    cfg: ZenohConfig,
    threat_id: str,
    *,
    match_timeout_s: float = 2.0,
    environ: Mapping[str, str] | None = None,
    unix_clock: Clock = time.time,
) -> bool:
    """DELETE ``{prefix}/threats/{threat_id}`` (``mission-service threat remove``); see above.

    With a threat HMAC key the DELETE carries the signed ``{"delete", "stamp", "hmac"}``.
    """
    report = ThreatReport(id=threat_id, x=0.0, y=0.0)
    problem = check_report(report, threat_id, cfg.max_radius_m)
    if problem is not None:
        raise InputError(f"threat {threat_id!r}: {problem.reason}: {problem.detail}")
    key = load_threat_hmac_key(cfg, os.environ if environ is None else environ)
    attachment = None
    if key is not None:
        attachment = to_json_bytes(sign({"delete": threat_id, "stamp": unix_clock()}, key))
    return _send_threat(cfg, threat_id, None, match_timeout_s, attachment)
