"""Threat reports received over the bus and the book of active no-fly zones (thesis 6.3).

Section 6.3: when a threat is detected, the area around it becomes a no-fly zone (its nodes cost
infinity) and the path is re-planned from the current point. A report (INTERFACE.md "Zenoh") is
the JSON object ``{"id", "x", "y", "radius_m" = 10, "stamp"?, "ttl_s"?}`` (plus the signature
fields ``"sender"``, ``"seq"``, ``"hmac"`` when signed) put on ``{prefix}/threats/{threat_id}``;
the disk ``(x, y, radius_m)`` is the zone. A report may carry a velocity (INTERFACE.md "Shared
airspace"): ``vx_m_s``, ``vy_m_s`` (world frame) with ``x``/``y``, or ``v_north_m_s``,
``v_east_m_s`` with ``lat``/``lon`` (turned into world components by the geo frame at the centre);
the disk then moves at that constant velocity from ``stamp`` (from receipt without one):
``c(t) = (x, y) + v (t - t0)``, ``t0 = received_s + (stamp - received_unix_s)`` on the caller's
clock. A static report is the zero velocity.

Validity of a report (the first failing rule names the rejection ``reason``):

* ``too_large``: the payload exceeds :data:`MAX_PAYLOAD_BYTES` (checked before decoding, so a huge
  or deeply nested payload costs nothing); ``not_utf8``; ``not_json`` (including nesting deeper
  than the decoder's recursion limit); ``not_object``; ``duplicate_key`` (``{"x": 1, "x": 2}``).
* ``schema``: a missing or unknown field, or a field of the wrong type. Unknown fields are
  *rejected*, not tolerated: a typo such as ``"radius"`` for ``"radius_m"`` would otherwise silently
  fall back to the 10 m default. Numbers are JSON numbers (integers allowed), never booleans or
  strings. ``sender``, ``seq`` and ``hmac``, when present, have their signed forms
  (:mod:`mission_service.core.signed`).
* ``bad_key``: the key's threat id is not 1 to 64 of letters, digits, ``-``, ``_``, ``.``;
  ``id_mismatch``: the report's ``id`` differs from it.
* ``non_finite``: a number is NaN or infinite (``1e999`` decodes to infinity).
* ``radius``: not ``0 < radius_m <= max_radius_m``; ``ttl``: ``ttl_s <= 0``; ``speed``: the
  velocity exceeds :data:`MAX_THREAT_SPEED_M_S`; ``schema`` also for half a velocity pair, or a
  pair in the other frame than the centre.
* ``expired``: ``stamp + ttl_s <= received_unix_s`` (already over when it arrived).
* ``off_terrain``: the closed disk does not touch the terrain rectangle
  ``(xmin, xmax, ymin, ymax)``: ``hypot(x - clamp(x, xmin, xmax), y - clamp(y, ymin, ymax)) >
  radius_m``.

Expiry is expressed on the caller's clock (``received_s``, e.g. monotonic), while ``stamp`` is Unix
time, so the caller also passes ``received_unix_s``, the Unix time of the same instant:

* with ``stamp``: ``expires_s = received_s + (stamp + ttl_s - received_unix_s)``;
* without: ``expires_s = received_s + ttl_s``; without ``ttl_s`` the zone never expires.

Authentication (:mod:`mission_service.core.signed`; ``[zenoh] threat_hmac_key_file`` / ``_env``):
a signed report carries ``sender``, ``seq``, ``stamp`` and ``hmac`` over the PUT on its full key
``{prefix}/threats/{threat_id}``, a signed DELETE the object ``{"sender", "seq", "stamp",
"hmac"}`` as its attachment. The bus (:class:`~mission_service.adapters.zenoh_bus.ZenohBus`)
checks the tag, the stamp and the sender's ``seq`` on Zenoh's thread, *before* its inbox, so
events drained from it are authenticated already and are parsed here without a key. With
``hmac_key`` (and the event's ``key_expr``), :func:`parse_threat` and :func:`check_removal` check
the tag and the stamp themselves (reasons ``hmac``, ``stale``) but, being stateless, not replays.
Without a key the signature fields are accepted and ignored: then anyone on the bus can add and
remove zones.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from mission_service.core.signed import (
    MAX_SEQ,
    SIGNATURE_FIELDS,
    Rejection,
    Signature,
    check_signature,
    decode_object,
)
from mission_service.types import NoFlyZone

__all__ = [
    "DEFAULT_MAX_RADIUS_M",
    "MAX_ACTIVE_THREATS",
    "MAX_PAYLOAD_BYTES",
    "Extent",
    "Rejection",
    "Threat",
    "ThreatBook",
    "ThreatCounters",
    "ThreatReport",
    "check_removal",
    "check_report",
    "disk_touches_rectangle",
    "parse_threat",
]

MAX_PAYLOAD_BYTES = 4096
"""Largest report payload (or DELETE attachment) decoded; a real report is under 300 bytes."""

MAX_ACTIVE_THREATS = 256
"""Default cap on the active zones of a :class:`ThreatBook`."""

DEFAULT_MAX_RADIUS_M = 100.0
"""Default ``[zenoh] max_radius_m``."""

MAX_THREAT_SPEED_M_S = 100.0
"""The fastest disk a report may describe (a faster one is a typo, or not a threat to plan
around)."""

THREAT_ID_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")
"""A threat id (the key's last chunk), matched with ``fullmatch``."""

Extent = tuple[float, float, float, float]
"""The terrain rectangle ``(xmin, xmax, ymin, ymax)``, world metres."""


class ThreatReport(BaseModel):
    """The wire form of a report; unknown fields and wrong types are rejected (strict)."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    id: str
    x: float | None = None
    y: float | None = None
    lat: float | None = Field(default=None, ge=-90.0, le=90.0)
    lon: float | None = Field(default=None, ge=-180.0, le=180.0)
    radius_m: float = 10.0
    stamp: float | None = None
    ttl_s: float | None = None
    vx_m_s: float | None = None
    vy_m_s: float | None = None
    v_north_m_s: float | None = None
    v_east_m_s: float | None = None
    sender: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_.@\-]{1,64}$")
    seq: int | None = Field(default=None, ge=1, le=MAX_SEQ)
    hmac: str | None = Field(default=None, pattern=r"^[0-9a-fA-F]{64}$")


class Georeferencer(Protocol):
    """What a lat/lon report needs of the world's WGS84 frame (``adapters.geodesy.GeoFrame``)."""

    def zone_to_world(self, lat_deg: float, lon_deg: float, radius_m: float) -> NoFlyZone:
        """A world disk holding the geodesic disk of ``radius_m`` around ``(lat, lon)``."""
        ...

    def world_from_north_east(
        self, x_m: float, y_m: float, north: float, east: float
    ) -> tuple[float, float]:
        """A north/east vector at world ``(x, y)`` in world components."""
        ...


@dataclass(frozen=True)
class Threat:
    """An accepted no-fly disk; ``expires_s``, ``received_s`` and ``t0_s`` are on the caller's
    clock. A moving one is at ``(x_m, y_m)`` at ``t0_s`` (None: at receipt) and moves at
    ``(vx_m_s, vy_m_s)``."""

    id: str
    x_m: float
    y_m: float
    radius_m: float
    expires_s: float | None
    received_s: float
    vx_m_s: float = 0.0
    vy_m_s: float = 0.0
    t0_s: float | None = None

    @property
    def moving(self) -> bool:
        """True when it has a velocity."""
        return (self.vx_m_s, self.vy_m_s) != (0.0, 0.0)

    def same_zone(self, other: Threat) -> bool:
        """True when both describe the same disk (the planner's view: no replan needed)."""
        return self._motion() == other._motion()

    def _motion(self) -> tuple[float, ...]:
        if not self.moving:
            return (self.x_m, self.y_m, self.radius_m)
        t0 = self.received_s if self.t0_s is None else self.t0_s
        return (self.x_m - self.vx_m_s * t0, self.y_m - self.vy_m_s * t0, self.radius_m,
                self.vx_m_s, self.vy_m_s)  # fmt: skip


def check_report(report: ThreatReport, key_threat_id: str, max_radius_m: float) -> Rejection | None:
    """The rules that need neither the terrain nor a clock; None when the report passes them."""
    if THREAT_ID_RE.fullmatch(key_threat_id) is None:
        return Rejection("bad_key", f"threat id {key_threat_id[:80]!r} in the key is malformed")
    if report.id != key_threat_id:
        return Rejection("id_mismatch", f"id {report.id[:80]!r} != key id {key_threat_id!r}")
    numbers = (
        report.x,
        report.y,
        report.lat,
        report.lon,
        report.radius_m,
        report.stamp,
        report.ttl_s,
        report.vx_m_s,
        report.vy_m_s,
        report.v_north_m_s,
        report.v_east_m_s,
    )
    if not all(math.isfinite(v) for v in numbers if v is not None):
        return Rejection("non_finite", "a number is NaN or infinite")
    world = (report.x is not None, report.y is not None)
    wgs84 = (report.lat is not None, report.lon is not None)
    if not ((all(world) and not any(wgs84)) or (all(wgs84) and not any(world))):
        return Rejection("schema", "give the centre as x and y, or as lat and lon")
    world_v = (report.vx_m_s is not None, report.vy_m_s is not None)
    wgs84_v = (report.v_north_m_s is not None, report.v_east_m_s is not None)
    if (
        any(world_v) + any(wgs84_v) > 1
        or any(world_v) != all(world_v)
        or any(wgs84_v) != all(wgs84_v)
    ):
        return Rejection("schema", "give the velocity as vx_m_s and vy_m_s, or as v_north/v_east")
    if (any(world_v) and not all(world)) or (any(wgs84_v) and not all(wgs84)):
        return Rejection("schema", "vx_m_s/vy_m_s go with x/y, v_north/v_east_m_s with lat/lon")
    pair = (
        (report.vx_m_s, report.vy_m_s) if any(world_v) else (report.v_north_m_s, report.v_east_m_s)
    )
    speed = math.hypot(pair[0] or 0.0, pair[1] or 0.0)
    if speed > MAX_THREAT_SPEED_M_S:
        return Rejection("speed", f"speed {speed:g} m/s above {MAX_THREAT_SPEED_M_S:g}")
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


def _signed_by(
    message: Mapping[str, Any],
    operation: Literal["put", "delete"],
    key_expr: str | None,
    hmac_key: bytes,
    received_unix_s: float,
) -> Signature | Rejection:
    if key_expr is None:
        raise ValueError("checking a signature needs the message's full key expression")
    return check_signature(
        message,
        operation=operation,
        key_expr=key_expr,
        key=hmac_key,
        received_unix_s=received_unix_s,
    )


def check_removal(
    key_threat_id: str,
    attachment: bytes,
    *,
    received_unix_s: float,
    hmac_key: bytes | None = None,
    key_expr: str | None = None,
) -> Rejection | None:
    """None when a DELETE of ``key_threat_id`` may lift the zone; never raises for any bytes.

    Without a key every DELETE may. With one, the attachment must be the object
    ``{"sender", "seq", "stamp", "hmac"}`` signed for ``delete`` on ``key_expr`` (the full key;
    ValueError when it is not given), stamped within the window (no replay check: that is the
    bus's, see the module docstring).
    """
    if hmac_key is None:
        return None
    decoded = decode_object(bytes(attachment), MAX_PAYLOAD_BYTES)
    if isinstance(decoded, Rejection):
        return Rejection("hmac", f"unsigned removal ({decoded.reason})")
    if set(decoded) != SIGNATURE_FIELDS:
        return Rejection("schema", "a removal's attachment is {sender, seq, stamp, hmac}")
    signed = _signed_by(decoded, "delete", key_expr, hmac_key, received_unix_s)
    return signed if isinstance(signed, Rejection) else None


def parse_threat(
    key_threat_id: str,
    payload: bytes,
    *,
    received_s: float,
    received_unix_s: float,
    extent: Extent,
    max_radius_m: float = DEFAULT_MAX_RADIUS_M,
    hmac_key: bytes | None = None,
    key_expr: str | None = None,
    geo: Georeferencer | None = None,
) -> Threat | Rejection:
    """Decode and validate one report; never raises, whatever the bytes.

    ``key_threat_id`` is the key after ``{prefix}/threats/``; the rules, reasons and the expiry
    formula are in the module docstring. With ``hmac_key`` the report must be signed for ``put``
    on ``key_expr`` (the full key; ValueError when it is not given), checked before any other rule.
    A centre given as ``lat``/``lon`` is placed in the world by ``geo`` (the disk the world holds
    the geodesic one in; reason ``not_georeferenced`` without a ``geo``).
    """
    decoded = decode_object(bytes(payload), MAX_PAYLOAD_BYTES)
    if isinstance(decoded, Rejection):
        return decoded
    if hmac_key is not None:
        signed = _signed_by(decoded, "put", key_expr, hmac_key, received_unix_s)
        if isinstance(signed, Rejection):
            return signed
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
    if report.lat is not None and report.lon is not None:
        if geo is None:
            return Rejection("not_georeferenced", "lat/lon given, but the world has no WGS84 frame")
        zone = geo.zone_to_world(report.lat, report.lon, report.radius_m)
        x, y, radius = zone.x_m, zone.y_m, zone.radius_m
        vx, vy = 0.0, 0.0
        if report.v_north_m_s is not None and report.v_east_m_s is not None:
            vx, vy = geo.world_from_north_east(x, y, report.v_north_m_s, report.v_east_m_s)
    else:
        assert report.x is not None and report.y is not None
        x, y, radius = report.x, report.y, report.radius_m
        vx, vy = report.vx_m_s or 0.0, report.vy_m_s or 0.0
    if not disk_touches_rectangle(x, y, radius, extent):
        return Rejection("off_terrain", "the disk does not touch the terrain")
    t0_s = None
    if (vx, vy) != (0.0, 0.0):
        t0_s = received_s if report.stamp is None else received_s + report.stamp - received_unix_s
    return Threat(
        id=report.id,
        x_m=x,
        y_m=y,
        radius_m=radius,
        expires_s=expires_s,
        received_s=received_s,
        vx_m_s=vx,
        vy_m_s=vy,
        t0_s=t0_s,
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
    lift a real zone. The cap is one for all senders: without a threat key anyone on the bus can
    fill it with tiny zones (and lift any zone), so that real reports are refused until those
    are removed or expire; with a key only its holders can, and they are trusted alike (the key
    is shared, so ``sender`` tells honest holders apart but proves nothing among them).

    A re-report of an active id replaces it (its expiry is refreshed); it is a change only when
    the disk differs, so an identical re-report triggers no replan.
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
