"""Threat reports received over the bus and the book of active no-fly zones (thesis 6.3).

Section 6.3: when a threat is detected, the area around it becomes a no-fly zone (its nodes cost
infinity) and the path is re-planned from the current point. A report (INTERFACE.md "Zenoh") is
the JSON object ``{"id", "x", "y", "radius_m" = 10, "stamp"?, "ttl_s"?}`` put on
``{prefix}/threats/{threat_id}``; the disk ``(x, y, radius_m)`` is the zone.

Validity of a report (the first failing rule names the rejection ``reason``):

* ``too_large``: the payload exceeds :data:`MAX_PAYLOAD_BYTES` (checked before decoding, so a huge
  or deeply nested payload costs nothing); ``not_utf8``; ``not_json`` (including nesting deeper
  than the decoder's recursion limit); ``not_object``; ``duplicate_key`` (``{"x": 1, "x": 2}``).
* ``schema``: a missing or unknown field, or a field of the wrong type. Unknown fields are
  *rejected*, not tolerated: a typo such as ``"radius"`` for ``"radius_m"`` would otherwise silently
  fall back to the 10 m default. Numbers are JSON numbers (integers allowed), never booleans or
  strings.
* ``bad_key``: the key's threat id is not 1 to 64 of letters, digits, ``-``, ``_``, ``.``;
  ``id_mismatch``: the report's ``id`` differs from it.
* ``non_finite``: a number is NaN or infinite (``1e999`` decodes to infinity).
* ``radius``: not ``0 < radius_m <= max_radius_m``; ``ttl``: ``ttl_s <= 0``.
* ``expired``: ``stamp + ttl_s <= received_unix_s`` (already over when it arrived).
* ``off_terrain``: the closed disk does not touch the terrain rectangle
  ``(xmin, xmax, ymin, ymax)``: ``hypot(x - clamp(x, xmin, xmax), y - clamp(y, ymin, ymax)) >
  radius_m``.

Expiry is expressed on the caller's clock (``received_s``, e.g. monotonic), while ``stamp`` is Unix
time, so the caller also passes ``received_unix_s``, the Unix time of the same instant:

* with ``stamp``: ``expires_s = received_s + (stamp + ttl_s - received_unix_s)``;
* without: ``expires_s = received_s + ttl_s``; without ``ttl_s`` the zone never expires.

Authentication (``hmac_key`` set, ``[zenoh] threat_hmac_key_file`` / ``_env``): a report must
carry ``"hmac": "<64 hex digits>"`` = ``HMAC-SHA256(key, canonical_payload(report))``, where the
canonical payload is the decoded JSON object *without* its ``hmac`` field, re-encoded as
``json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)``
in ASCII (so ``{"id":"t1","radius_m":5,"stamp":1700000000.5,"x":1.5,"y":2}``: keys sorted, no
spaces, integers as integers, floats as Python's shortest round-trip ``repr``). It must also
carry a ``stamp`` within :data:`MAX_STAMP_SKEW_S` of the receipt (a replay window). Failures are
rejected with reason ``hmac`` (missing, malformed or wrong tag, no stamp) or ``stale``; the tags
are compared in constant time, before any other rule. Without a key an ``hmac`` field is ignored.
A DELETE is authenticated the same way by its attachment, the JSON object
``{"delete": threat_id, "stamp": unix_s, "hmac": tag}`` (:func:`check_removal`).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

MAX_PAYLOAD_BYTES = 4096
"""Largest report payload decoded; a real report is under 200 bytes."""

MAX_ACTIVE_THREATS = 256
"""Default cap on the active zones of a :class:`ThreatBook`."""

DEFAULT_MAX_RADIUS_M = 100.0
"""Default ``[zenoh] max_radius_m``."""

THREAT_ID_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")
"""A threat id (the key's last chunk), matched with ``fullmatch``."""

HMAC_FIELD = "hmac"
"""The field of a signed report (or removal) that holds its tag."""

MAX_STAMP_SKEW_S = 60.0
"""A signed report's ``stamp`` may differ from the receipt's Unix time by at most this."""

_TAG_RE = re.compile(r"[0-9a-fA-F]{64}")

Extent = tuple[float, float, float, float]
"""The terrain rectangle ``(xmin, xmax, ymin, ymax)``, world metres."""


class ThreatReport(BaseModel):
    """The wire form of a report; unknown fields and wrong types are rejected (strict)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    id: str
    x: float
    y: float
    radius_m: float = 10.0
    stamp: float | None = None
    ttl_s: float | None = None


@dataclass(frozen=True)
class Threat:
    """An accepted no-fly disk; ``expires_s`` and ``received_s`` are on the caller's clock."""

    id: str
    x_m: float
    y_m: float
    radius_m: float
    expires_s: float | None
    received_s: float

    def same_zone(self, other: Threat) -> bool:
        """True when both describe the same disk (the planner's view: no replan needed)."""
        return (self.x_m, self.y_m, self.radius_m) == (other.x_m, other.y_m, other.radius_m)


@dataclass(frozen=True)
class Rejection:
    """Why a report was not accepted: one of the reasons in the module docstring."""

    reason: str
    detail: str = ""


def check_report(report: ThreatReport, key_threat_id: str, max_radius_m: float) -> Rejection | None:
    """The rules that need neither the terrain nor a clock; None when the report passes them."""
    if THREAT_ID_RE.fullmatch(key_threat_id) is None:
        return Rejection("bad_key", f"threat id {key_threat_id[:80]!r} in the key is malformed")
    if report.id != key_threat_id:
        return Rejection("id_mismatch", f"id {report.id[:80]!r} != key id {key_threat_id!r}")
    numbers = (report.x, report.y, report.radius_m, report.stamp, report.ttl_s)
    if not all(math.isfinite(v) for v in numbers if v is not None):
        return Rejection("non_finite", "a number is NaN or infinite")
    if not 0.0 < report.radius_m <= max_radius_m:
        return Rejection("radius", f"radius_m={report.radius_m} not in (0, {max_radius_m}]")
    if report.ttl_s is not None and report.ttl_s <= 0.0:
        return Rejection("ttl", f"ttl_s={report.ttl_s} must be positive")
    return None


def disk_touches_rectangle(x_m: float, y_m: float, radius_m: float, extent: Extent) -> bool:
    """``hypot(x - clamp(x, xmin, xmax), y - clamp(y, ymin, ymax)) <= radius_m`` (closed sets)."""
    xmin, xmax, ymin, ymax = extent
    dx = x_m - min(max(x_m, xmin), xmax)
    dy = y_m - min(max(y_m, ymin), ymax)
    return math.hypot(dx, dy) <= radius_m


def _reject_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKeyError(key)
        out[key] = value
    return out


class _DuplicateKeyError(ValueError):
    pass


def _decode(payload: bytes) -> dict[str, Any] | Rejection:
    if len(payload) > MAX_PAYLOAD_BYTES:
        return Rejection("too_large", f"{len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError:
        return Rejection("not_utf8", "payload is not UTF-8")
    try:
        data = json.loads(text, object_pairs_hook=_reject_duplicates)
    except _DuplicateKeyError as err:
        return Rejection("duplicate_key", f"field {str(err)[:80]!r} appears twice")
    except (ValueError, RecursionError):
        return Rejection("not_json", "payload is not JSON")
    if not isinstance(data, dict):
        return Rejection("not_object", f"payload is a JSON {type(data).__name__}, not an object")
    return data


def canonical_payload(obj: Mapping[str, Any]) -> bytes:
    """The signed bytes: ``obj`` without ``hmac``, ``json.dumps(sort_keys=True,
    separators=(",", ":"), ensure_ascii=True, allow_nan=False)`` in ASCII.

    Raises ValueError for a NaN or infinite number (never signed).
    """
    body = {k: v for k, v in obj.items() if k != HMAC_FIELD}
    text = json.dumps(
        body, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False
    )
    return text.encode("ascii")


def sign(obj: Mapping[str, Any], key: bytes) -> dict[str, Any]:
    """``obj`` with ``hmac = HMAC-SHA256(key, canonical_payload(obj))`` (hex) added."""
    tag = hmac.new(key, canonical_payload(obj), hashlib.sha256).hexdigest()
    return {**obj, HMAC_FIELD: tag}


def _verify(obj: Mapping[str, Any], key: bytes, received_unix_s: float) -> Rejection | None:
    """The tag (constant-time compare), then the stamp's freshness."""
    tag = obj.get(HMAC_FIELD)
    if not isinstance(tag, str) or _TAG_RE.fullmatch(tag) is None:
        return Rejection("hmac", "missing or malformed hmac")
    try:
        expected = hmac.new(key, canonical_payload(obj), hashlib.sha256).hexdigest()
    except (ValueError, TypeError):
        return Rejection("hmac", "payload cannot be canonicalised")
    if not hmac.compare_digest(expected, tag.lower()):
        return Rejection("hmac", "hmac does not verify")
    stamp = obj.get("stamp")
    if isinstance(stamp, bool) or not isinstance(stamp, int | float):
        return Rejection("hmac", "a signed report needs a numeric stamp")
    skew_s = received_unix_s - stamp
    if not abs(skew_s) <= MAX_STAMP_SKEW_S:
        return Rejection("stale", f"stamp is {skew_s:.1f} s from the receipt time")
    return None


def check_removal(
    key_threat_id: str,
    attachment: bytes,
    *,
    received_unix_s: float,
    hmac_key: bytes | None = None,
) -> Rejection | None:
    """None when a DELETE of ``key_threat_id`` may lift the zone; never raises.

    Without a key every DELETE may. With one, the attachment must be the signed object
    ``{"delete": key_threat_id, "stamp": unix_s, "hmac": tag}`` (module docstring).
    """
    if hmac_key is None:
        return None
    decoded = _decode(bytes(attachment))
    if isinstance(decoded, Rejection):
        return Rejection("hmac", f"unsigned removal ({decoded.reason})")
    problem = _verify(decoded, hmac_key, received_unix_s)
    if problem is not None:
        return problem
    if decoded.get("delete") != key_threat_id or set(decoded) != {"delete", "stamp", HMAC_FIELD}:
        return Rejection("schema", "a removal is {delete, stamp, hmac} naming its key")
    return None


def parse_threat(
    key_threat_id: str,
    payload: bytes,
    *,
    received_s: float,
    received_unix_s: float,
    extent: Extent,
    max_radius_m: float = DEFAULT_MAX_RADIUS_M,
    hmac_key: bytes | None = None,
) -> Threat | Rejection:
    """Decode and validate one report; never raises, whatever the bytes.

    ``key_threat_id`` is the key after ``{prefix}/threats/``; the rules, reasons and the expiry
    formula are in the module docstring; with ``hmac_key`` the report must be signed.
    """
    decoded = _decode(bytes(payload))
    if isinstance(decoded, Rejection):
        return decoded
    if hmac_key is not None:
        problem = _verify(decoded, hmac_key, received_unix_s)
        if problem is not None:
            return problem
    decoded.pop(HMAC_FIELD, None)
    try:
        report = ThreatReport.model_validate(decoded)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "(object)"
        return Rejection("schema", f"{where[:80]}: {first['msg']}")
    rule = check_report(report, key_threat_id, max_radius_m)
    if rule is not None:
        return rule
    expires_s: float | None = None
    if report.ttl_s is not None:
        if report.stamp is None:
            expires_s = received_s + report.ttl_s
        else:
            remaining_s = report.stamp + report.ttl_s - received_unix_s
            if remaining_s <= 0.0:
                return Rejection("expired", f"expired {-remaining_s:.3f} s before receipt")
            expires_s = received_s + remaining_s
    if not disk_touches_rectangle(report.x, report.y, report.radius_m, extent):
        return Rejection("off_terrain", "the disk does not touch the terrain")
    return Threat(
        id=report.id,
        x_m=report.x,
        y_m=report.y,
        radius_m=report.radius_m,
        expires_s=expires_s,
        received_s=received_s,
    )


@dataclass(frozen=True)
class ThreatCounters:
    """Totals since the book was made: ``received == accepted + sum(rejected)``."""

    received: int
    accepted: int
    rejected: tuple[tuple[str, int], ...]
    """``(reason, count)`` pairs sorted by reason; ``cap`` counts reports refused by the cap."""
    removed: int
    expired: int

    def rejected_count(self, reason: str) -> int:
        """How many reports were rejected for ``reason``."""
        return dict(self.rejected).get(reason, 0)


@dataclass
class ThreatBook:
    """The active no-fly zones, keyed by threat id, with explicit mutable state.

    At most ``max_active`` zones are active; a *new* id beyond the cap is refused and counted
    (reason ``cap``) rather than evicting an older zone: eviction would let a flood of reports
    lift a real zone. A re-report of an active id replaces it (its expiry is refreshed); it is a
    change only when the disk differs, so an identical re-report triggers no replan.
    """

    max_active: int = MAX_ACTIVE_THREATS
    _active: dict[str, Threat] = field(default_factory=dict, init=False, repr=False)
    _received: int = field(default=0, init=False, repr=False)
    _accepted: int = field(default=0, init=False, repr=False)
    _rejected: dict[str, int] = field(default_factory=dict, init=False, repr=False)
    _removed: int = field(default=0, init=False, repr=False)
    _expired: int = field(default=0, init=False, repr=False)

    def apply(self, threat: Threat) -> bool:
        """Add or replace a zone; True when the set of disks changed (a replan is due)."""
        previous = self._active.get(threat.id)
        if previous is None and len(self._active) >= self.max_active:
            self.reject(Rejection("cap", f"{self.max_active} threats already active"))
            return False
        self._received += 1
        self._accepted += 1
        self._active[threat.id] = threat
        return previous is None or not previous.same_zone(threat)

    def reject(self, rejection: Rejection) -> None:
        """Count a report that was not accepted."""
        self._received += 1
        self._rejected[rejection.reason] = self._rejected.get(rejection.reason, 0) + 1

    def remove(self, threat_id: str) -> bool:
        """Lift a zone (a DELETE on its key); True when it was active."""
        if self._active.pop(threat_id, None) is None:
            return False
        self._removed += 1
        return True

    def expire(self, now_s: float) -> list[str]:
        """Drop every zone with ``expires_s <= now_s``; returns their ids, sorted."""
        gone = sorted(
            tid
            for tid, threat in self._active.items()
            if threat.expires_s is not None and threat.expires_s <= now_s
        )
        for tid in gone:
            del self._active[tid]
        self._expired += len(gone)
        return gone

    def active(self) -> tuple[Threat, ...]:
        """The active zones, sorted by id."""
        return tuple(self._active[tid] for tid in sorted(self._active))

    def counters(self) -> ThreatCounters:
        """A snapshot of the totals."""
        return ThreatCounters(
            received=self._received,
            accepted=self._accepted,
            rejected=tuple(sorted(self._rejected.items())),
            removed=self._removed,
            expired=self._expired,
        )
