"""Point-to-point references: take-off, landing and braking to a stop.

A segment joins ``(p0, v0, a0)`` at ``t0`` to ``(p1, 0, 0)`` at ``t0 + T`` with the quintic that
matches both ends (the minimum-jerk polynomial); per axis

    p(tau) = c0 + c1 tau + ... + c5 tau^5,   tau = t - t0,

with ``c0..c2`` from the start state and ``c3..c5`` solving the end conditions. ``T`` is grown
until the sampled speed, acceleration and jerk respect the limits. After ``t0 + T`` it holds
``p1`` at rest. The floor of its windows is ``floor_z(x, y)`` when given (a brake in the air keeps
the terrain clearance) or none (take-off from and landing onto the ground).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from mission_service.types import FloatArray, ReferenceWindow

NO_FLOOR_M = -1.0e4
"""The floor of a window that has none (OSQP takes it as an ordinary bound)."""
_SAMPLES = 64


class ReferenceSource(Protocol):
    """What the controller and the log need from any reference."""

    @property
    def t0_s(self) -> float: ...

    @property
    def t_end_s(self) -> float: ...

    def sample(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]: ...

    def window(
        self, t0_s: float, dt_s: float, horizon: int, tracking_bound_m: float
    ) -> ReferenceWindow: ...

    def path_deviation_m(self, xy_m: FloatArray) -> FloatArray: ...


def sample_many(
    reference: ReferenceSource, ts: ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """``(p, v, a, j)``, each ``(n, 3)``, of any reference at the times ``ts``: its own
    vectorised ``sample_many`` where it has one, else one ``sample`` per time."""
    t = np.atleast_1d(np.asarray(ts, dtype=np.float64))
    many = getattr(reference, "sample_many", None)
    if many is not None:
        p, v, a, j = many(t)
        return p, v, a, j
    rows = [reference.sample(float(x)) for x in t]
    p, v, a, j = (np.array([r[i] for r in rows], dtype=np.float64).reshape(-1, 3) for i in range(4))
    return p, v, a, j


def _quintic(
    p0: FloatArray, v0: FloatArray, a0: FloatArray, p1: FloatArray, T: float
) -> FloatArray:
    """Coefficients ``(6, 3)`` of the quintic from (p0, v0, a0) to (p1, 0, 0) over ``T``."""
    M = np.array(
        [[T**3, T**4, T**5], [3 * T**2, 4 * T**3, 5 * T**4], [6 * T, 12 * T**2, 20 * T**3]]
    )
    rhs = np.stack(
        [p1 - (p0 + v0 * T + 0.5 * a0 * T**2), -(v0 + a0 * T), -a0],
    )
    high = np.linalg.solve(M, rhs)
    return np.vstack([p0, v0, 0.5 * a0, high])


def _derivatives(c: FloatArray, tau: FloatArray) -> tuple[FloatArray, ...]:
    powers = np.stack([tau**k for k in range(6)], axis=-1)
    p = powers @ c
    v = powers[..., :5] @ (c[1:] * np.arange(1, 6)[:, None])
    a = powers[..., :4] @ (c[2:] * np.array([2, 6, 12, 20])[:, None])
    j = powers[..., :3] @ (c[3:] * np.array([6, 24, 60])[:, None])
    return p, v, a, j


@dataclass(frozen=True, eq=False)
class QuinticSegment:
    """One quintic from a state to rest at ``p1``; satisfies :class:`ReferenceSource`."""

    start_s: float
    duration_s: float
    coefficients: FloatArray
    end_m: FloatArray
    floor_z: Callable[[FloatArray, FloatArray], FloatArray] | None = None
    clearance_m: float = 0.0

    @property
    def t0_s(self) -> float:
        """Start time."""
        return self.start_s

    @property
    def t_end_s(self) -> float:
        """Arrival time at ``end_m``."""
        return self.start_s + self.duration_s

    def sample_many(self, ts: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(p, v, a, j)`` each ``(n, 3)`` at times ``ts``."""
        tau = np.clip(np.asarray(ts, dtype=np.float64) - self.start_s, 0.0, self.duration_s)
        p, v, a, j = _derivatives(self.coefficients, tau)
        after = (np.asarray(ts) - self.start_s) >= self.duration_s
        v[after] = 0.0
        a[after] = 0.0
        j[after] = 0.0
        return p, v, a, j

    def sample(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(p, v, a, j)`` at ``t_s``."""
        p, v, a, j = self.sample_many(np.array([t_s]))
        return p[0], v[0], a[0], j[0]

    def window(
        self, t0_s: float, dt_s: float, horizon: int, tracking_bound_m: float
    ) -> ReferenceWindow:
        """Rows k = 0..horizon at ``t0 + k dt``; the floor under each row (or none)."""
        ts = t0_s + dt_s * np.arange(horizon + 1)
        p, v, a, _ = self.sample_many(ts)
        if self.floor_z is None:
            floor = np.full(horizon + 1, NO_FLOOR_M)
        else:
            floor = np.asarray(self.floor_z(p[:, 0], p[:, 1]), dtype=np.float64) + self.clearance_m
        return ReferenceWindow(t0_s, dt_s, p, v, a, floor)

    def path_deviation_m(self, xy_m: FloatArray) -> FloatArray:
        """Horizontal distance from the segment's straight line, start to end (vectorised)."""
        p0 = self.coefficients[0, :2]
        d = self.end_m[:2] - p0
        q = np.asarray(xy_m, dtype=np.float64)[..., :2] - p0
        n = float(d @ d)
        s = np.zeros(q.shape[:-1]) if n == 0.0 else np.clip((q @ d) / n, 0.0, 1.0)
        return np.asarray(np.linalg.norm(q - s[..., None] * d, axis=-1), dtype=np.float64)


def quintic_to_rest(
    start_s: float,
    p0: FloatArray,
    v0: FloatArray,
    a0: FloatArray,
    p1: FloatArray,
    *,
    speed_max_m_s: float,
    acc_max_m_s2: float,
    jerk_max_m_s3: float,
    floor_z: Callable[[FloatArray, FloatArray], FloatArray] | None = None,
    clearance_m: float = 0.0,
) -> QuinticSegment:
    """The shortest quintic (grown by 10 % steps) within the speed/acceleration/jerk limits.

    For a start at rest the minimum-jerk peaks are ``1.875 D/T``, ``5.77 D/T^2``, ``60 D/T^3``
    (D the distance); that gives the first ``T``, then sampling checks the general case.
    """
    p0, v0, a0, p1 = (np.asarray(x, dtype=np.float64) for x in (p0, v0, a0, p1))
    dist = float(np.linalg.norm(p1 - p0))
    T = max(
        0.2,
        1.875 * dist / speed_max_m_s,
        float(np.sqrt(5.77 * dist / acc_max_m_s2)),
        float(np.cbrt(60.0 * dist / jerk_max_m_s3)),
        2.0 * float(np.linalg.norm(v0)) / acc_max_m_s2,
    )
    for _ in range(200):
        c = _quintic(p0, v0, a0, p1, T)
        tau = np.linspace(0.0, T, _SAMPLES)
        _, v, a, j = _derivatives(c, tau)
        v_ok = float(np.abs(v).max()) <= speed_max_m_s * 1.0001 + float(np.abs(v0).max())
        if (
            v_ok
            and float(np.abs(a[1:]).max()) <= max(acc_max_m_s2, float(np.abs(a0).max()))
            and float(np.abs(j).max()) <= jerk_max_m_s3
        ):
            break
        T *= 1.1
    return QuinticSegment(start_s, T, c, p1, floor_z, clearance_m)


def braking_point(p0: FloatArray, v0: FloatArray, acc_m_s2: float) -> FloatArray:
    """Where a stop at constant deceleration ``acc_m_s2`` ends: ``p0 + v0 |v0| / (2 a)``."""
    v = np.asarray(v0, dtype=np.float64)
    return np.asarray(p0, dtype=np.float64) + v * float(np.linalg.norm(v)) / (2.0 * acc_m_s2)


@dataclass(frozen=True, eq=False)
class BlendedReference:
    """``base`` plus a correction ``e(tau)`` that fades out over ``duration_s``.

    ``e`` is the quintic with ``(e, e', e'')(0) = (p0, v0, a0) - base(start_s)`` and
    ``(e, e', e'')(T) = 0``, so the blended reference starts exactly at the state it is joined
    from and is ``base`` itself after ``start_s + T``. It joins a plan that arrived after its
    switch time to the reference being flown, without a jump and without planning again.
    """

    base: ReferenceSource
    start_s: float
    duration_s: float
    coefficients: FloatArray

    @property
    def t0_s(self) -> float:
        """The join time."""
        return self.start_s

    @property
    def t_end_s(self) -> float:
        """The base's end (or the blend's, if later)."""
        return max(self.base.t_end_s, self.start_s + self.duration_s)

    def _correction(self, ts: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        t = np.atleast_1d(np.asarray(ts, dtype=np.float64))
        tau = np.clip(t - self.start_s, 0.0, self.duration_s)
        on = ((t >= self.start_s) & (t < self.start_s + self.duration_s))[:, None]
        p, v, a, j = _derivatives(self.coefficients, tau)
        return (
            np.where(on, p, 0.0),
            np.where(on, v, 0.0),
            np.where(on, a, 0.0),
            np.where(on, j, 0.0),
        )

    def sample(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(p, v, a, j)`` of base + correction at ``t_s``."""
        base = self.base.sample(t_s)
        corr = self._correction(np.array([t_s]))
        p, v, a, j = (b + c[0] for b, c in zip(base, corr, strict=True))
        return p, v, a, j

    def sample_many(self, ts: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(p, v, a, j)``, each ``(n, 3)``, of base + correction at the times ``ts``."""
        base = sample_many(self.base, ts)
        corr = self._correction(ts)
        p, v, a, j = (b + c for b, c in zip(base, corr, strict=True))
        return p, v, a, j

    def window(
        self, t0_s: float, dt_s: float, horizon: int, tracking_bound_m: float
    ) -> ReferenceWindow:
        """The base's window with the correction added; the base's floor (the correction is
        within the tracking bound the floor is max-filtered over)."""
        w = self.base.window(t0_s, dt_s, horizon, tracking_bound_m)
        ep, ev, ea, _ = self._correction(t0_s + dt_s * np.arange(horizon + 1))
        return ReferenceWindow(
            t0_s,
            dt_s,
            w.position_m + ep,
            w.velocity_m_s + ev,
            w.acceleration_m_s2 + ea,
            w.floor_z_m,
        )

    def path_deviation_m(self, xy_m: FloatArray) -> FloatArray:
        """The base's deviation measure (the plan in force)."""
        return self.base.path_deviation_m(xy_m)


def blend_onto(
    base: ReferenceSource,
    t_s: float,
    p0: FloatArray,
    v0: FloatArray,
    a0: FloatArray,
    *,
    acc_max_m_s2: float,
    jerk_max_m_s3: float,
    min_duration_s: float = 0.5,
) -> BlendedReference:
    """Join ``base`` from the state ``(p0, v0, a0)`` at ``t_s``: the shortest blend (grown by
    10 % steps from ``min_duration_s``) whose correction stays within ``acc_max_m_s2`` and
    ``jerk_max_m_s3`` per axis (on top of the base's own)."""
    bp, bv, ba, _ = base.sample(t_s)
    e0, ev0, ea0 = (np.asarray(x, dtype=np.float64) - b for x, b in ((p0, bp), (v0, bv), (a0, ba)))
    zero = np.zeros(3)
    T = min_duration_s
    for _ in range(200):
        c = _quintic(e0, ev0, ea0, zero, T)
        _, _, a, j = _derivatives(c, np.linspace(0.0, T, _SAMPLES))
        a_ok = float(np.abs(a[1:]).max()) <= max(acc_max_m_s2, float(np.abs(ea0).max()))
        if a_ok and float(np.abs(j).max()) <= jerk_max_m_s3:
            break
        T *= 1.1
    return BlendedReference(base, t_s, T, c)
