"""Several vehicles on one network: published trajectories, who gives way, peers gone stale.

Every service publishes ``{prefix}/vehicles/{vehicle_id}/trajectory`` (INTERFACE.md "Shared
airspace"): its reference from now to the end of the mission, at least ``TRAJECTORY_AHEAD_S``,
every ``TRAJECTORY_DT_S``, as ``{"t0_unix", "dt_s", "points": [[x, y, z], ...]}``; this project
adds ``"priority"`` (its ``[fleet] priority``) and ``"speed_max_m_s"`` (the fastest it may fly:
what a peer grows its zone by once it goes stale), and ``points_wgs84`` when georeferenced.

A peer's trajectory is a track (:class:`~mission_service.core.spacetime.MovingDisk`) through its
points (held at the last one) of radius ``separation_m + margin_m`` (the margin: both vehicles'
tracking bounds and the chord error of 0.5 s samples, :func:`peer_margin_m`). Who gives way
(:func:`gives_way`): the vehicle with the lower priority; on a tie the one with the greater id
(string order), so exactly one of any two does. The one that gives way keeps the peer's track
clear in space and time by the same means as for a moving threat
(:mod:`mission_service.core.deconflict`); the other flies on.

A peer whose last publication is older than ``STALE_S`` is, for every vehicle whatever the
priorities, a zone at its last known position (its trajectory at the last receipt) of radius
``separation_m + margin_m + speed_max_m_s * (age + STALE_LOOKAHEAD_S)``, renewed as it ages
(:meth:`FleetDesk.tracks`).

Validation of a publication (:func:`parse_trajectory`; the first failing rule names the reason,
as for threat reports): ``too_large`` (beyond :data:`MAX_TRAJECTORY_BYTES`), ``not_utf8``,
``not_json``, ``not_object``, ``duplicate_key``; ``schema`` (an unknown or missing field, a wrong
type, no points or more than :data:`MAX_POINTS`, ``dt_s`` not in ``(0, 5]``); ``bad_key`` (the
key's vehicle id is not 1 to 64 of letters, digits, ``-``, ``_``, ``.``); ``non_finite``;
``stamp`` (``t0_unix`` more than :data:`MAX_AHEAD_S` after its receipt); ``expired`` (its last
point older than ``STALE_S`` at receipt); ``speed`` (``speed_max_m_s`` not in
``(0, MAX_PEER_SPEED_M_S]``). With a key, the signature (``sender``, ``seq``, ``stamp``,
``hmac``; :mod:`mission_service.core.signed`) is checked first.

Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from mission_service.core.signed import MAX_SEQ, Rejection, check_signature, decode_object
from mission_service.core.spacetime import MovingDisk, chord_error_m
from mission_service.types import FloatArray

TRAJECTORY_DT_S = 0.5
TRAJECTORY_AHEAD_S = 30.0
STALE_S = 2.0
STALE_LOOKAHEAD_S = 2.0
"""A stale peer's zone is grown for this much more than its age (it is renewed every second)."""
MAX_POINTS = 2400
"""Twenty minutes of 0.5 s samples."""
MAX_TRAJECTORY_BYTES = 256 * 1024
MAX_AHEAD_S = 10.0
MAX_PEER_SPEED_M_S = 50.0
VEHICLE_ID_RE = re.compile(r"[A-Za-z0-9_.\-]{1,64}")


Point = Annotated[list[float], Field(min_length=3, max_length=3)]
"""``[x, y, z]`` (or ``[lat, lon, alt_amsl_m]``)."""


class TrajectoryMessage(BaseModel):
    """The wire form of a published trajectory; unknown fields and wrong types are rejected."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    t0_unix: float
    dt_s: float = Field(gt=0.0, le=5.0)
    points: list[Point] = Field(min_length=1, max_length=MAX_POINTS)
    points_wgs84: list[Point] | None = Field(default=None, max_length=MAX_POINTS)
    priority: int = Field(default=0, ge=-(2**31), le=2**31 - 1)
    speed_max_m_s: float | None = None
    sender: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_.@\-]{1,64}$")
    seq: int | None = Field(default=None, ge=1, le=MAX_SEQ)
    stamp: float | None = None
    hmac: str | None = Field(default=None, pattern=r"^[0-9a-fA-F]{64}$")


@dataclass(frozen=True, eq=False)
class Peer:
    """A peer's accepted trajectory, on the caller's clock."""

    vehicle_id: str
    priority: int
    times_s: FloatArray
    points_m: FloatArray
    speed_max_m_s: float
    received_s: float

    def position_at(self, t_s: float) -> FloatArray:
        """Where its trajectory puts it at ``t_s`` (held at either end), ``(2,)``."""
        return np.array([np.interp(t_s, self.times_s, self.points_m[:, i]) for i in range(2)])


def gives_way(own_id: str, own_priority: int, peer_id: str, peer_priority: int) -> bool:
    """True when this vehicle gives way to the peer: lower priority, on a tie the greater id."""
    if own_priority != peer_priority:
        return own_priority < peer_priority
    return own_id > peer_id


def peer_margin_m(tracking_bound_m: float, acc_xy_m_s2: float) -> float:
    """Added to ``separation_m``: both vehicles' tracking bounds and the chord error of the
    peer's 0.5 s samples at the horizontal acceleration ``sqrt(2) acc_xy``."""
    return 2.0 * tracking_bound_m + chord_error_m(math.sqrt(2.0) * acc_xy_m_s2, TRAJECTORY_DT_S)


def parse_trajectory(
    key_vehicle_id: str,
    payload: bytes,
    *,
    received_s: float,
    received_unix_s: float,
    default_speed_max_m_s: float,
    hmac_key: bytes | None = None,
    key_expr: str | None = None,
) -> Peer | Rejection:
    """Decode and validate one publication (module docstring); never raises, whatever the
    bytes. Times go onto the caller's clock: ``t_s = received_s + (t_unix - received_unix_s)``."""
    decoded = decode_object(bytes(payload), MAX_TRAJECTORY_BYTES)
    if isinstance(decoded, Rejection):
        return decoded
    if hmac_key is not None:
        if key_expr is None:
            raise ValueError("checking a signature needs the message's full key expression")
        signed = check_signature(
            decoded,
            operation="put",
            key_expr=key_expr,
            key=hmac_key,
            received_unix_s=received_unix_s,
        )
        if isinstance(signed, Rejection):
            return signed
    if VEHICLE_ID_RE.fullmatch(key_vehicle_id) is None:
        return Rejection("bad_key", f"vehicle id {key_vehicle_id[:80]!r} in the key is malformed")
    try:
        msg = TrajectoryMessage.model_validate(decoded)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "(object)"
        return Rejection("schema", f"{where[:80]}: {first['msg']}")
    points = np.asarray(msg.points, dtype=np.float64)
    scalars = [msg.t0_unix, msg.dt_s, msg.speed_max_m_s or 0.0, msg.stamp or 0.0]
    if not (np.isfinite(points).all() and all(math.isfinite(v) for v in scalars)):
        return Rejection("non_finite", "a number is NaN or infinite")
    speed = default_speed_max_m_s if msg.speed_max_m_s is None else msg.speed_max_m_s
    if not 0.0 < speed <= MAX_PEER_SPEED_M_S:
        return Rejection("speed", f"speed_max_m_s={speed} not in (0, {MAX_PEER_SPEED_M_S}]")
    if msg.t0_unix > received_unix_s + MAX_AHEAD_S:
        return Rejection("stamp", f"t0_unix {msg.t0_unix - received_unix_s:.1f} s in the future")
    t_last_unix = msg.t0_unix + msg.dt_s * (len(msg.points) - 1)
    if t_last_unix < received_unix_s - STALE_S:
        return Rejection("expired", f"its last point is {received_unix_s - t_last_unix:.1f} s old")
    t0_s = received_s + (msg.t0_unix - received_unix_s)
    times = t0_s + msg.dt_s * np.arange(len(msg.points), dtype=np.float64)
    return Peer(key_vehicle_id, msg.priority, times, points, speed, received_s)


@dataclass(frozen=True)
class FleetCounters:
    """Totals since the desk was made: ``received == accepted + sum(rejected)``."""

    received: int
    accepted: int
    rejected: tuple[tuple[str, int], ...]


@dataclass
class FleetDesk:
    """The peers' trajectories and the tracks this vehicle keeps clear of (mutable state).

    ``margin_m`` is added to ``separation_m`` (:func:`peer_margin_m`); ``max_peers`` bounds the
    book (a new peer beyond it is refused, reason ``cap``).
    """

    vehicle_id: str
    priority: int
    separation_m: float
    margin_m: float
    max_peers: int = 64
    _peers: dict[str, Peer] = field(default_factory=dict, init=False, repr=False)
    _received: int = field(default=0, init=False, repr=False)
    _accepted: int = field(default=0, init=False, repr=False)
    _rejected: dict[str, int] = field(default_factory=dict, init=False, repr=False)

    def update(self, peer: Peer) -> bool:
        """Take a peer's publication; True when the tracks may have changed (our own
        publication, echoed back, is ignored and counted under ``self``)."""
        if peer.vehicle_id == self.vehicle_id:
            self.reject(Rejection("self", "our own trajectory"))
            return False
        if peer.vehicle_id not in self._peers and len(self._peers) >= self.max_peers:
            self.reject(Rejection("cap", f"{self.max_peers} peers already known"))
            return False
        self._received += 1
        self._accepted += 1
        self._peers[peer.vehicle_id] = peer
        return True

    def reject(self, rejection: Rejection) -> None:
        """Count a publication that was not accepted."""
        self._received += 1
        self._rejected[rejection.reason] = self._rejected.get(rejection.reason, 0) + 1

    def remove(self, vehicle_id: str) -> bool:
        """Forget a peer (its liveliness token went away); True when it was known."""
        return self._peers.pop(vehicle_id, None) is not None

    def stale(self, t_s: float) -> tuple[str, ...]:
        """The peers whose last publication is older than ``STALE_S``."""
        return tuple(k for k, p in sorted(self._peers.items()) if t_s - p.received_s > STALE_S)

    def tracks(self, t_s: float) -> tuple[MovingDisk, ...]:
        """What this vehicle keeps clear of at ``t_s`` (module docstring), sorted by id."""
        radius = self.separation_m + self.margin_m
        out = []
        for vid, peer in sorted(self._peers.items()):
            age = t_s - peer.received_s
            if age > STALE_S:
                xy = peer.position_at(peer.received_s)
                grown = radius + peer.speed_max_m_s * (age + STALE_LOOKAHEAD_S)
                out.append(MovingDisk(vid, np.array([t_s]), xy[None, :], grown))
            elif gives_way(self.vehicle_id, self.priority, vid, peer.priority):
                out.append(MovingDisk(vid, peer.times_s, peer.points_m[:, :2], radius))
        return tuple(out)

    def peers(self) -> tuple[Peer, ...]:
        """The peers known, sorted by id."""
        return tuple(self._peers[k] for k in sorted(self._peers))

    def counters(self) -> FleetCounters:
        """A snapshot of the totals."""
        return FleetCounters(self._received, self._accepted, tuple(sorted(self._rejected.items())))


def trajectory_times(t_s: float, t_end_s: float) -> FloatArray:
    """The publication's sample times: from ``t_s`` every ``TRAJECTORY_DT_S`` to the end of the
    mission, and at least ``TRAJECTORY_AHEAD_S`` ahead."""
    span = max(t_end_s - t_s, TRAJECTORY_AHEAD_S)
    n = min(math.ceil(span / TRAJECTORY_DT_S - 1e-9) + 1, MAX_POINTS)
    return t_s + TRAJECTORY_DT_S * np.arange(n, dtype=np.float64)


def trajectory_message(
    t0_unix: float,
    points_m: FloatArray,
    *,
    priority: int,
    speed_max_m_s: float,
    to_wgs84: Callable[[FloatArray], list[list[float]]] | None = None,
) -> dict[str, Any]:
    """The JSON object published (module docstring); ``to_wgs84`` adds ``points_wgs84``."""
    out: dict[str, Any] = {
        "t0_unix": round(t0_unix, 3),
        "dt_s": TRAJECTORY_DT_S,
        "points": [[round(float(c), 3) for c in p] for p in points_m],
        "priority": priority,
        "speed_max_m_s": speed_max_m_s,
    }
    if to_wgs84 is not None:
        out["points_wgs84"] = to_wgs84(points_m)
    return out
