"""The threat picture as the flight director sees it: zones and what each report changed.

:class:`ThreatDesk` wraps the :class:`~mission_service.core.threats.ThreatBook`: an accepted
report, a removal or an expiry becomes a :class:`ZoneChange` listing the disks added and removed,
each grown by ``[mission] threat_margin_m`` (INTERFACE.md: the flown track, not only the path,
keeps the radius), or nothing when the disk set is unchanged (an identical re-report). A report
with a velocity is a :class:`~mission_service.core.spacetime.MovingDisk` (``moving``, grown
alike), not a zone: the director keeps the reference clear of it in space and time rather than
planning around where it was reported.

The director decides from a change whether a replan is due (:func:`touches_path`): only when a
disk added comes within the tracking corridor of the path still ahead, or a disk removed was
close enough to have shaped it (within its radius plus ``influence_m``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from mission_service.core.reference import polyline_distance_m
from mission_service.core.spacetime import MovingDisk
from mission_service.core.threats import Threat, ThreatBook
from mission_service.types import FloatArray, NoFlyZone


@dataclass(frozen=True)
class ZoneChange:
    """The zones after a change (grown by the margin), the disks added and removed, and why."""

    zones: tuple[NoFlyZone, ...]
    added: tuple[NoFlyZone, ...]
    removed: tuple[NoFlyZone, ...]
    threat_id: str | None
    received_s: float
    moving: tuple[MovingDisk, ...] = ()
    """Every active moving threat after the change (grown by the margin), sorted by id."""


@dataclass
class ThreatDesk:
    """The threat book and the grown zones it implies (mutable, single-threaded)."""

    margin_m: float
    book: ThreatBook = field(default_factory=ThreatBook)
    _zones: dict[str, NoFlyZone] = field(default_factory=dict, init=False, repr=False)
    _movers: dict[str, MovingDisk] = field(default_factory=dict, init=False, repr=False)

    @property
    def zones(self) -> tuple[NoFlyZone, ...]:
        """Every active zone grown by the margin, sorted by threat id."""
        return tuple(self._zones[k] for k in sorted(self._zones))

    @property
    def moving(self) -> tuple[MovingDisk, ...]:
        """Every active moving threat grown by the margin, sorted by threat id."""
        return tuple(self._movers[k] for k in sorted(self._movers))

    def _grown(self, t: Threat) -> NoFlyZone:
        return NoFlyZone(t.x_m, t.y_m, t.radius_m + self.margin_m)

    def _change(
        self,
        threat_id: str,
        received_s: float,
        added: tuple[NoFlyZone, ...],
        removed: tuple[NoFlyZone, ...],
    ) -> ZoneChange:
        return ZoneChange(self.zones, added, removed, threat_id, received_s, self.moving)

    def report(self, threat: Threat) -> ZoneChange | None:
        """Apply an accepted report; the change, or None when the disk set is the same."""
        if not self.book.apply(threat):
            return None
        if threat.moving:
            self._movers[threat.id] = MovingDisk.constant(
                threat.id,
                threat.x_m,
                threat.y_m,
                threat.vx_m_s,
                threat.vy_m_s,
                threat.received_s if threat.t0_s is None else threat.t0_s,
                threat.radius_m + self.margin_m,
            )
            was = self._zones.pop(threat.id, None)
            return self._change(threat.id, threat.received_s, (), () if was is None else (was,))
        self._movers.pop(threat.id, None)
        before = self._zones.get(threat.id)
        zone = self._grown(threat)
        self._zones[threat.id] = zone
        return self._change(
            threat.id, threat.received_s, (zone,), () if before is None else (before,)
        )

    def remove(self, threat_id: str, received_s: float) -> ZoneChange | None:
        """Lift a zone (a DELETE); the change, or None when it was not active."""
        if not self.book.remove(threat_id):
            return None
        return self._change(threat_id, received_s, (), self._drop(threat_id))

    def _drop(self, threat_id: str) -> tuple[NoFlyZone, ...]:
        self._movers.pop(threat_id, None)
        gone = self._zones.pop(threat_id, None)
        return () if gone is None else (gone,)

    def expire(self, t_s: float) -> list[ZoneChange]:
        """Drop every zone past its expiry; one change per zone."""
        changes = []
        for threat_id in self.book.expire(t_s):
            changes.append(self._change(threat_id, t_s, (), self._drop(threat_id)))
        return changes


def covering(zones: Sequence[NoFlyZone], xy_m: FloatArray) -> NoFlyZone | None:
    """The first zone whose open disk contains the point ``xy_m``, if any."""
    for z in zones:
        if float(np.hypot(xy_m[0] - z.x_m, xy_m[1] - z.y_m)) < z.radius_m:
            return z
    return None


def touches_path(
    change: ZoneChange, path_xy_m: FloatArray, corridor_m: float, influence_m: float
) -> bool:
    """True when ``change`` concerns the path ahead ``path_xy_m`` ((N, 2) polyline).

    An added disk concerns it when the path comes closer to its centre than ``radius +
    corridor_m``; a removed one when the path passes within ``radius + influence_m`` of it (the
    path was routed around it and may now be shorter).
    """
    if path_xy_m.shape[0] == 0:
        return False
    for zones, extra in ((change.added, corridor_m), (change.removed, influence_m)):
        if not zones:
            continue
        centres = np.array([[z.x_m, z.y_m] for z in zones])
        radii = np.array([z.radius_m for z in zones])
        distance = polyline_distance_m(path_xy_m, centres)
        if bool(np.any(distance < radii + extra)):
            return True
    return False
