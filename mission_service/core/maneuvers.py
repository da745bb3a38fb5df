"""The flight director's own references: take-off, braking, landing, and the rebase after a gap.

Each is a pure function of the state it starts from (position, velocity, acceleration at
``t_s``) and of :class:`ManeuverLimits`, built on :mod:`mission_service.core.profiles`:

* take-off: the minimum-jerk quintic from the vehicle on the ground to rest at the route's first
  point, at a gentle share of the limits (``GENTLE_SHARE``) and at most ``TAKEOFF_SPEED_M_S``;
* brake: the quintic from the reference's state to rest at the constant-deceleration stopping
  point ``p + v |v| / (2 a_b)`` with ``a_b = BRAKE_SHARE * a_xy``, keeping the terrain clearance
  (its windows carry the floor);
* landing: a vertical descent at ``LANDING_SPEED_M_S`` that goes on below the terrain model until
  the vehicle is on the ground (the real ground may be a metre above or below the DEM), joined
  from the reference's state by a quintic blend (:func:`~mission_service.core.profiles.blend_onto`);
* rebase: after a telemetry gap, a gentle stop from the *measured* state (1 m/s), climbing back to
  the MPC's own floor there (terrain max-filtered over the tracking bound, plus clearance).

:class:`Shifted` plays a reference later (the route after the take-off).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from mission_service.core.profiles import (
    NO_FLOOR_M,
    ReferenceSource,
    blend_onto,
    braking_point,
    quintic_to_rest,
    sample_many,
)
from mission_service.core.reference import ReferenceLimits
from mission_service.core.terrain import Terrain
from mission_service.types import FloatArray, ReferenceWindow

GENTLE_SHARE = 0.25
"""Share of the acceleration and jerk limits used by take-off, landing and rebase references."""
BRAKE_SHARE = 0.5
"""Share of the horizontal acceleration and jerk limits used to brake."""
TAKEOFF_SPEED_M_S = 1.5
"""PX4's MPC_TKO_SPEED default."""
LANDING_SPEED_M_S = 0.5
"""Descent rate of the landing, down to the touchdown (at most 1 m/s, INTERFACE.md)."""
LANDING_DEPTH_M = 5.0
"""The descent ends this far below the terrain model (the ground stops it long before)."""
REBASE_SPEED_M_S = 1.5
REBASE_FLOOR_MARGIN_M = 0.1
"""After a gap the vehicle climbs back to the floor plus this (the floor taken this much wider
than the tracking bound), so that the next reference's floor slack never kicks it upward."""


@dataclass(frozen=True)
class ManeuverLimits:
    """The vehicle's limits the maneuvers take shares of, and the terrain clearance."""

    limits: ReferenceLimits
    clearance_m: float


class Shifted:
    """A reference played ``offset_s`` later: ``sample(t) = source.sample(t - offset_s)``."""

    def __init__(self, source: ReferenceSource, offset_s: float) -> None:
        self.source = source
        self.offset_s = offset_s

    @property
    def t0_s(self) -> float:
        """The source's start, shifted."""
        return self.source.t0_s + self.offset_s

    @property
    def t_end_s(self) -> float:
        """The source's end, shifted."""
        return self.source.t_end_s + self.offset_s

    def sample(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(p, v, a, j)`` of the source at ``t_s - offset_s``."""
        return self.source.sample(t_s - self.offset_s)

    def sample_many(self, ts: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(p, v, a, j)``, each ``(n, 3)``, of the source at ``ts - offset_s``."""
        return sample_many(self.source, np.asarray(ts, dtype=np.float64) - self.offset_s)

    def window(
        self, t0_s: float, dt_s: float, horizon: int, tracking_bound_m: float
    ) -> ReferenceWindow:
        """The source's window at ``t0_s - offset_s``, stamped ``t0_s``."""
        w = self.source.window(t0_s - self.offset_s, dt_s, horizon, tracking_bound_m)
        return ReferenceWindow(
            t0_s, w.dt_s, w.position_m, w.velocity_m_s, w.acceleration_m_s2, w.floor_z_m
        )

    def path_deviation_m(self, xy_m: FloatArray) -> FloatArray:
        """The source's deviation measure."""
        return self.source.path_deviation_m(xy_m)


def gentle_to_rest(
    t_s: float,
    p: FloatArray,
    target: FloatArray,
    speed_m_s: float,
    m: ManeuverLimits,
    v: FloatArray | None = None,
    a: FloatArray | None = None,
) -> ReferenceSource:
    """A quintic from ``(p, v, a)`` to rest at ``target`` at ``GENTLE_SHARE`` of the limits."""
    lim = m.limits
    zero = np.zeros(3)
    return quintic_to_rest(
        t_s,
        p,
        zero if v is None else v,
        zero if a is None else a,
        target,
        speed_max_m_s=speed_m_s,
        acc_max_m_s2=GENTLE_SHARE * lim.acc_xy_max_m_s2,
        jerk_max_m_s3=GENTLE_SHARE * lim.jerk_max_m_s3,
    )


def takeoff_reference(
    t_s: float, ground_m: FloatArray, route_start_m: FloatArray, m: ManeuverLimits
) -> ReferenceSource:
    """From the vehicle on the ground to rest at the route's first point."""
    speed = min(TAKEOFF_SPEED_M_S, m.limits.speed_m_s)
    return gentle_to_rest(t_s, ground_m, route_start_m, speed, m)


def brake_reference(
    t_s: float,
    p: FloatArray,
    v: FloatArray,
    a: FloatArray,
    terrain: Terrain,
    m: ManeuverLimits,
) -> ReferenceSource:
    """A stop from the reference's state ``(p, v, a)``, keeping the terrain clearance."""
    lim = m.limits
    return quintic_to_rest(
        t_s,
        p,
        v,
        a,
        braking_point(p, v, BRAKE_SHARE * lim.acc_xy_max_m_s2),
        speed_max_m_s=max(lim.speed_m_s, float(np.linalg.norm(v))),
        acc_max_m_s2=BRAKE_SHARE * lim.acc_xy_max_m_s2,
        jerk_max_m_s3=BRAKE_SHARE * lim.jerk_max_m_s3,
        floor_z=terrain.height_at,
        clearance_m=m.clearance_m,
    )


@dataclass(frozen=True, eq=False)
class Descent:
    """A vertical descent at ``rate_m_s`` from ``start_m`` at ``start_s`` down to ``end_z_m``.

    ``p(t) = start + (0, 0, -rate (t - t0))`` until ``end_z_m``, then at rest there; no floor.
    Satisfies :class:`~mission_service.core.profiles.ReferenceSource`.
    """

    start_s: float
    start_m: FloatArray
    rate_m_s: float
    end_z_m: float

    @property
    def t0_s(self) -> float:
        """The start of the descent."""
        return self.start_s

    @property
    def t_end_s(self) -> float:
        """When the descent reaches ``end_z_m``."""
        return self.start_s + max(float(self.start_m[2]) - self.end_z_m, 0.0) / self.rate_m_s

    def _many(self, ts: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        tau = np.clip(ts - self.start_s, 0.0, self.t_end_s - self.start_s)
        moving = (ts >= self.start_s) & (ts < self.t_end_s)
        n = ts.size
        p = np.repeat(self.start_m[None, :], n, axis=0)
        p[:, 2] -= self.rate_m_s * tau
        v = np.zeros((n, 3))
        v[moving, 2] = -self.rate_m_s
        zero = np.zeros((n, 3))
        return p, v, zero, zero.copy()

    def sample(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(p, v, a, j)`` at ``t_s``."""
        p, v, a, j = self._many(np.array([t_s], dtype=np.float64))
        return p[0], v[0], a[0], j[0]

    def window(
        self, t0_s: float, dt_s: float, horizon: int, tracking_bound_m: float
    ) -> ReferenceWindow:
        """Rows ``k = 0..horizon``; no floor (the descent goes onto the ground)."""
        ts = t0_s + dt_s * np.arange(horizon + 1, dtype=np.float64)
        p, v, a, _ = self._many(ts)
        return ReferenceWindow(t0_s, dt_s, p, v, a, np.full(horizon + 1, NO_FLOOR_M))

    def path_deviation_m(self, xy_m: FloatArray) -> FloatArray:
        """Horizontal distance from the descent's vertical line."""
        d = np.asarray(xy_m, dtype=np.float64)[..., :2] - self.start_m[:2]
        return np.asarray(np.hypot(d[..., 0], d[..., 1]), dtype=np.float64)


def landing_reference(
    t_s: float,
    p: FloatArray,
    v: FloatArray,
    a: FloatArray,
    terrain: Terrain,
    m: ManeuverLimits,
) -> ReferenceSource:
    """A descent at ``LANDING_SPEED_M_S`` onto the ground below ``p``, joined from ``(p, v, a)``.

    The descent's line is the point where the reference would stop horizontally; it is blended
    from the reference's state over at least 1 s within ``GENTLE_SHARE`` of the limits.
    """
    lim = m.limits
    stop = braking_point(p, v * np.array([1.0, 1.0, 0.0]), GENTLE_SHARE * lim.acc_xy_max_m_s2)
    ground = float(terrain.height_at(stop[0], stop[1]))
    base = Descent(
        t_s, np.array([stop[0], stop[1], p[2]]), LANDING_SPEED_M_S, ground - LANDING_DEPTH_M
    )
    return blend_onto(
        base,
        t_s,
        p,
        v,
        a,
        acc_max_m_s2=GENTLE_SHARE * lim.acc_xy_max_m_s2,
        jerk_max_m_s3=GENTLE_SHARE * lim.jerk_max_m_s3,
        min_duration_s=1.0,
    )


def rebase_stop(
    t_s: float, p: FloatArray, v: FloatArray, terrain: Terrain, m: ManeuverLimits
) -> ReferenceSource:
    """A gentle stop (``REBASE_SPEED_M_S``) from the measured ``(p, v)`` at no less than the
    MPC's floor there plus ``REBASE_FLOOR_MARGIN_M``."""
    lim = m.limits
    stop = braking_point(p, v, BRAKE_SHARE * lim.acc_xy_max_m_s2)
    floor = float(
        terrain.max_height_within(stop[0], stop[1], lim.tracking_bound_m + REBASE_FLOOR_MARGIN_M)
    )
    stop[2] = max(float(stop[2]), floor + m.clearance_m + REBASE_FLOOR_MARGIN_M)
    return gentle_to_rest(t_s, p, stop, REBASE_SPEED_M_S, m, v)
