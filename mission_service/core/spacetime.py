"""Space-time clearance: a reference against disks that move, and timing changes along it.

A *track* (:class:`MovingDisk`) is a disk whose centre ``c(t)`` moves piecewise linearly
through knots ``(t_k, c_k)``: a moving threat is one knot and a constant velocity
(``c(t) = c_0 + v (t - t_0)``, INTERFACE.md "Shared airspace"), a peer vehicle's published
trajectory is its samples every 0.5 s (held at the last one), a static zone is one knot at rest.
Its radius may grow at ``growth_m_s`` after its last knot (a peer gone stale: what it could have
flown since, ``R(t) = R_0 + w max(0, t - t_K)``).

The check (:func:`clearance`): the reference ``r(t)`` is sampled at times ``t_i`` and taken
linear between them, so over each interval the relative position ``d(t) = r(t) - c(t)`` is
affine once the track's knots (and the start of its growth) are merged into the times: with
``d(u) = d_0 + u e``, ``u in [0, 1]`` over an interval of length ``h``, the clearance
``g(u) = |d(u)| - R_0 - k u`` (``k = w h`` where the radius grows) is convex and its minimum is
exact: with ``u* = -d_0 . e / |e|^2`` (the closest approach) and ``m = |d_0 + u* e|``,

    u_min = clip(u* + k m / (|e| sqrt(|e|^2 - k^2)), 0, 1)    (|e| > k; else u_min = 1).

The reference between samples departs from its chord by at most ``|r''|_max h^2 / 8``; the
callers add that (:func:`chord_error_m`) to the margin they ask for.

Timing changes (:class:`TimeWarp`, :class:`Retimed`): the path is kept and the time along it is
changed, ``r_w(t) = r(sigma(t))`` with ``sigma' = f(t)`` going from 1 to a factor ``F`` by the
smootherstep ``S(u) = 10u^3 - 15u^4 + 6u^5`` over ``ramp_s``, held at ``F`` for ``hold_s`` and
back to 1 the same way: ``F = 0`` waits on the path, ``0 < F < 1`` slows, ``F > 1`` hurries.
``S'(0) = S''(0) = 0``, so the warp starts at the state flown (p, v, a continuous) and
``v_w = v f``, ``a_w = a f^2 + v f'``, ``j_w = j f^3 + 3 a f f' + v f''``. After the warp the
reference runs ``delay_s = (1 - F)(ramp_s + hold_s)`` late (``int_0^1 S = 1/2``).

Pure: no clock, no I/O.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from mission_service.core.profiles import ReferenceSource, sample_many
from mission_service.types import FloatArray, NoFlyZone, ReferenceWindow

__all__ = [
    "Conflict",
    "MovingDisk",
    "Retimed",
    "TimeWarp",
    "chord_error_m",
    "clearance",
    "first_conflict",
    "swept_zones",
]

_S_PRIME_MAX = 1.875
"""``max |S'|`` of the smootherstep (at u = 1/2)."""
_S_SECOND_MAX = 10.0 / math.sqrt(3.0)
"""``max |S''|`` of the smootherstep (at u = (3 -+ sqrt 3) / 6)."""
INVERSE_POINTS = 64
INVERSE_ROUNDS = 9
""":meth:`TimeWarp.inverse` narrows its bracket ``INVERSE_POINTS`` times per round: 64^9 = 2^54,
as fine as 54 bisection steps at the cost of 9 vectorised evaluations."""
SWEPT_COVER = math.sqrt(1.25)
"""Disks of radius ``R * SWEPT_COVER`` every ``R`` along a segment cover its capsule of radius
``R``: a point of the capsule is within ``R/2`` along and ``R`` across of a disk's centre."""


@dataclass(frozen=True, eq=False)
class MovingDisk:
    """A disk moving piecewise linearly through knots (module docstring).

    ``times_s`` ``(K,)`` increasing, ``xy_m`` ``(K, 2)``; before the first knot the centre is
    ``xy_0 + v_before (t - t_0)`` with ``v_before = velocity_m_s`` for a single knot (a threat's
    line, both ways) else at rest; after the last knot ``xy_K + velocity_m_s (t - t_K)``.
    """

    id: str
    times_s: FloatArray
    xy_m: FloatArray
    radius_m: float
    velocity_m_s: tuple[float, float] = (0.0, 0.0)
    growth_m_s: float = 0.0

    @staticmethod
    def constant(
        id: str, x_m: float, y_m: float, vx_m_s: float, vy_m_s: float, t0_s: float, radius_m: float
    ) -> MovingDisk:
        """``c(t) = (x, y) + (vx, vy) (t - t0)``: a threat report with a velocity."""
        return MovingDisk(id, np.array([t0_s]), np.array([[x_m, y_m]]), radius_m, (vx_m_s, vy_m_s))

    @property
    def moving(self) -> bool:
        """True unless it is a disk at rest that never grows."""
        still = self.velocity_m_s == (0.0, 0.0) and self.growth_m_s == 0.0
        return not (still and bool(np.all(self.xy_m == self.xy_m[0])))

    def centre_at(self, t_s: ArrayLike) -> FloatArray:
        """The centre ``(M, 2)`` at the times ``t_s``."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        v = np.asarray(self.velocity_m_s, dtype=np.float64)
        k_last = self.times_s.size - 1
        out = np.column_stack(
            [np.interp(t, self.times_s, self.xy_m[:, i]) for i in range(2)]
        ).astype(np.float64)
        after = t > self.times_s[-1]
        out[after] = self.xy_m[k_last] + np.outer(t[after] - self.times_s[-1], v)
        if self.times_s.size == 1:
            before = t < self.times_s[0]
            out[before] = self.xy_m[0] + np.outer(t[before] - self.times_s[0], v)
        return out

    def radius_at(self, t_s: ArrayLike) -> FloatArray:
        """``R_0 + w max(0, t - t_K)``."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        out: FloatArray = self.radius_m + self.growth_m_s * np.maximum(t - self.times_s[-1], 0.0)
        return out


@dataclass(frozen=True)
class Conflict:
    """The earliest instant a reference comes within ``margin`` of a track's disk."""

    track_id: str
    t_s: float
    clearance_m: float
    """``|r - c| - R`` there (negative: inside the disk)."""


def chord_error_m(acc_max_m_s2: float, dt_s: float) -> float:
    """How far a curve with ``|r''| <= acc_max`` departs from its chords ``dt_s`` apart:
    ``acc_max dt^2 / 8``."""
    return acc_max_m_s2 * dt_s**2 / 8.0


def _segment_minimum(d0: FloatArray, e: FloatArray, k: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Minimum of ``|d0 + u e| - k u`` over ``u in [0, 1]`` per row (module docstring); returns
    (value, u). ``d0``, ``e``: ``(..., M, 2)``; ``k``: ``(M,)``."""
    ee = np.einsum("...j,...j->...", e, e)
    safe = np.maximum(ee, 1e-300)
    u_star = -np.einsum("...j,...j->...", d0, e) / safe
    m = np.linalg.norm(d0 + u_star[..., None] * e, axis=-1)
    norm_e = np.sqrt(ee)
    fast = norm_e > k
    shift = np.where(
        fast, k * m / np.maximum(norm_e * np.sqrt(np.maximum(ee - k**2, 1e-300)), 1e-300), 0.0
    )
    u = np.where(fast, np.clip(u_star + shift, 0.0, 1.0), 1.0)
    u = np.where(ee > 0.0, u, np.where(k > 0.0, 1.0, 0.0))
    value = np.linalg.norm(d0 + u[..., None] * e, axis=-1) - k * u
    return value, u


def clearance(
    times_s: FloatArray, xy_m: FloatArray, track: MovingDisk
) -> tuple[FloatArray, FloatArray]:
    """Exact minimum of ``|r(t) - c(t)| - R(t)`` over each interval of the piecewise-linear
    ``r`` through ``(times_s, xy_m)`` (``(N,)``, ``(..., N, 2)``: several references on the same
    times at once), the track's knots merged in.

    Returns ``(minimum (..., M), at_s (..., M))`` over the merged intervals (M >= N - 1), in time
    order.
    """
    t = np.asarray(times_s, dtype=np.float64)
    inner = track.times_s[(track.times_s > t[0]) & (track.times_s < t[-1])]  # growth from t_K
    if inner.size:
        merged = np.union1d(t, inner)
        lo = np.clip(np.searchsorted(t, merged, side="right") - 1, 0, t.size - 2)
        w = ((merged - t[lo]) / (t[lo + 1] - t[lo]))[:, None]
        r = xy_m[..., lo, :] * (1.0 - w) + xy_m[..., lo + 1, :] * w
    else:
        merged, r = t, xy_m
    d = r - track.centre_at(merged)
    radius = track.radius_at(merged)
    h = np.diff(merged)
    grow = radius[1:] - radius[:-1]
    value, u = _segment_minimum(d[..., :-1, :], d[..., 1:, :] - d[..., :-1, :], grow)
    return value - radius[:-1], merged[:-1] + u * h


def first_conflict(
    times_s: FloatArray,
    xy_m: FloatArray,
    tracks: Sequence[MovingDisk],
    margin_m: float,
) -> Conflict | None:
    """The earliest instant the reference through ``(times_s, xy_m)`` comes closer than
    ``margin_m`` to any track's disk (``clearance < margin_m``); None when it never does."""
    best: Conflict | None = None
    if times_s.size < 2:
        return None
    for track in tracks:
        value, at = clearance(times_s, xy_m, track)
        bad = np.flatnonzero(value < margin_m)
        if bad.size and (best is None or at[bad[0]] < best.t_s):
            best = Conflict(track.id, float(at[bad[0]]), float(value[bad[0]]))
    return best


def swept_zones(
    track: MovingDisk,
    t_from_s: float,
    t_to_s: float,
    extent: tuple[float, float, float, float],
) -> tuple[NoFlyZone, ...]:
    """Static disks covering everything the track's disk covers over ``[t_from_s, t_to_s]``
    (its largest radius, along each straight stretch of its centre inside the terrain grown by
    that radius): ``SWEPT_COVER R`` disks every ``R``."""
    radius = float(track.radius_at(t_to_s)[0])
    knots = track.times_s[(track.times_s > t_from_s) & (track.times_s < t_to_s)]
    times = np.concatenate([[t_from_s], knots, [t_to_s]])
    centres = track.centre_at(times)
    xmin, xmax, ymin, ymax = extent
    lo = np.array([xmin - radius, ymin - radius])
    hi = np.array([xmax + radius, ymax + radius])
    out: list[NoFlyZone] = []
    for a, b in itertools.pairwise(centres):
        length = float(np.hypot(*(b - a)))
        n = max(1, math.ceil(length / radius))
        for c in a + np.linspace(0.0, 1.0, n + 1)[:, None] * (b - a):
            if bool(np.all(c >= lo) and np.all(c <= hi)):
                out.append(NoFlyZone(float(c[0]), float(c[1]), radius * SWEPT_COVER))
    return tuple(dict.fromkeys(out))


# ----------------------------------------------------------------------------- timing changes


def _smootherstep(u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """``(int_0^u S, S, S', S'')`` of ``S(u) = 10u^3 - 15u^4 + 6u^5``."""
    integral = u**6 - 3.0 * u**5 + 2.5 * u**4
    s = 10.0 * u**3 - 15.0 * u**4 + 6.0 * u**5
    s1 = 30.0 * u**2 * (1.0 - u) ** 2
    s2 = 60.0 * u * (2.0 * u - 1.0) * (u - 1.0)
    return integral, s, s1, s2


@dataclass(frozen=True)
class TimeWarp:
    """``sigma(t)`` (module docstring): ``sigma' `` from 1 to ``factor`` over ``ramp_s`` from
    ``start_s``, held ``hold_s``, back to 1 over ``ramp_s``."""

    start_s: float
    ramp_s: float
    factor: float
    hold_s: float

    def __post_init__(self) -> None:
        if not (self.ramp_s > 0.0 and self.hold_s >= 0.0 and self.factor >= 0.0):
            raise ValueError("a time warp needs ramp_s > 0, hold_s >= 0 and factor >= 0")

    @property
    def end_s(self) -> float:
        """When ``sigma'`` is back to 1."""
        return self.start_s + 2.0 * self.ramp_s + self.hold_s

    @property
    def delay_s(self) -> float:
        """``t - sigma(t)`` after the warp: ``(1 - F)(ramp_s + hold_s)``."""
        return (1.0 - self.factor) * (self.ramp_s + self.hold_s)

    def evaluate(self, t_s: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(sigma, sigma', sigma'', sigma''')`` at the times ``t_s``."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        T, F, H = self.ramp_s, self.factor, self.hold_s
        dF = F - 1.0
        t1, t2 = self.start_s + T, self.start_s + T + H
        sigma, f = t.copy(), np.ones_like(t)
        f1, f2 = np.zeros_like(t), np.zeros_like(t)
        down = (t > self.start_s) & (t <= t1)
        u = (t[down] - self.start_s) / T
        i, s, s1, s2 = _smootherstep(u)
        sigma[down] = t[down] + dF * T * i
        f[down], f1[down], f2[down] = 1.0 + dF * s, dF * s1 / T, dF * s2 / T**2
        lost1 = -dF * T / 2.0  # time lost over the ramp down
        held = (t > t1) & (t <= t2)
        sigma[held] = self.start_s + T - lost1 + F * (t[held] - t1)
        f[held] = F
        up = (t > t2) & (t <= self.end_s)
        u = (t[up] - t2) / T
        i, s, s1, s2 = _smootherstep(u)
        base = self.start_s + T - lost1 + F * H
        sigma[up] = base + F * T * u + (1.0 - F) * T * i
        f[up], f1[up], f2[up] = F - dF * s, -dF * s1 / T, -dF * s2 / T**2
        after = t > self.end_s
        sigma[after] = t[after] - self.delay_s
        return sigma, f, f1, f2

    def inverse(self, sigma_s: float) -> float:
        """The first ``t`` with ``sigma(t) >= sigma_s`` (sigma is non-decreasing)."""
        if sigma_s <= self.start_s:
            return sigma_s
        end_sigma = self.end_s - self.delay_s
        if sigma_s >= end_sigma:
            return sigma_s + self.delay_s
        lo, hi = self.start_s, self.end_s
        for _ in range(INVERSE_ROUNDS):  # each round: one vectorised evaluation, 1/64 the bracket
            grid = np.linspace(lo, hi, INVERSE_POINTS + 1)
            k = int(np.searchsorted(self.evaluate(grid)[0], sigma_s, side="left"))
            lo, hi = float(grid[max(k - 1, 0)]), float(grid[min(k, INVERSE_POINTS)])
            if hi - lo <= 1e-12 * max(1.0, abs(hi)):
                break
        return hi

    @staticmethod
    def ramp_for(
        speed_m_s: float, factor: float, acc_m_s2: float, jerk_m_s3: float, least_s: float
    ) -> float:
        """The shortest ramp whose own terms ``v f'`` and ``v f''`` stay within ``acc_m_s2`` and
        ``jerk_m_s3``: ``T >= 1.875 v |1 - F| / a`` and ``T >= sqrt(5.77 v |1 - F| / j)``."""
        change = speed_m_s * abs(1.0 - factor)
        return max(
            least_s, _S_PRIME_MAX * change / acc_m_s2, math.sqrt(_S_SECOND_MAX * change / jerk_m_s3)
        )


@dataclass(frozen=True, eq=False)
class Retimed:
    """``base`` flown on a warped clock, ``r(sigma(t))`` (a :class:`ReferenceSource`)."""

    base: ReferenceSource
    warp: TimeWarp
    _end_s: float = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "_end_s", self.warp.inverse(self.base.t_end_s))

    @property
    def t0_s(self) -> float:
        """The base's start (the warp starts at or after it)."""
        return self.base.t0_s

    @property
    def t_end_s(self) -> float:
        """``sigma^-1`` of the base's end."""
        return self._end_s

    def sample_many(self, t_s: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(p, v f, a f^2 + v f', j f^3 + 3 a f f' + v f'')`` at ``sigma(t)``, each (M, 3)."""
        sigma, f, f1, f2 = self.warp.evaluate(t_s)
        p, v, a, j = sample_many(self.base, sigma)
        f, f1, f2 = f[:, None], f1[:, None], f2[:, None]
        return p, v * f, a * f**2 + v * f1, j * f**3 + 3.0 * a * f * f1 + v * f2

    def sample(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(p, v, a, j)`` at ``t_s``, each (3,)."""
        p, v, a, j = self.sample_many(np.array([t_s]))
        return p[0], v[0], a[0], j[0]

    def window(
        self, t0_s: float, dt_s: float, horizon: int, tracking_bound_m: float
    ) -> ReferenceWindow:
        """Rows at ``t0_s + k dt_s``; the floor of each is the higher of the base's floor at the
        base window rows either side of its warped time (the path is the base's)."""
        ts = t0_s + dt_s * np.arange(horizon + 1, dtype=np.float64)
        p, v, a, _ = self.sample_many(ts)
        sigma = self.warp.evaluate(ts)[0]
        rows = max(horizon, math.ceil((sigma[-1] - sigma[0]) / dt_s) + 1)
        w = self.base.window(float(sigma[0]), dt_s, rows, tracking_bound_m)
        k = np.clip((sigma - sigma[0]) / dt_s, 0.0, rows)
        lo, hi = np.floor(k).astype(int), np.minimum(np.ceil(k).astype(int), rows)
        floor = np.maximum(w.floor_z_m[lo], w.floor_z_m[hi])
        return ReferenceWindow(t0_s, dt_s, p, v, a, floor)

    def path_deviation_m(self, xy_m: FloatArray) -> FloatArray:
        """The base's deviation measure (the path is the base's)."""
        return self.base.path_deviation_m(xy_m)
