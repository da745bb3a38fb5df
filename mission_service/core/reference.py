"""The reference trajectory: a planned path made dynamically feasible and time-parameterised.

The MPC (thesis eq. 3.1-3.7) tracks ``p_path(t)`` with the terrain floor (3.7) as a hard bound on
z; this module builds that ``p_path(t)`` from a :class:`PlannedPath` (thesis ch. 6) in four steps.

1. Horizontal geometry. The polyline is resampled every ``DS_M`` and smoothed by projected
   iterative averaging: a moving average of half-width ``SMOOTH_HALF_M``, then every point is
   clipped to a disk of radius ``corridor_m - CORRIDOR_MARGIN_M`` around its own polyline point
   ``q_i`` (so its distance to the polyline is at most that, whatever the corner) and pushed out
   of every no-fly disk and building footprint (grown by ``KEEP_OUT_MARGIN_M``). The fixed point is
   a gentle curve wherever the corridor allows; two short final averages make it C2.
2. Vertical profile. The floor is ``f(s) = max_{|xy - c(s)|_inf <= r} H(xy) + clearance`` with H
   the bilinear terrain and ``r = tracking_bound_m + DS_M / 2`` (exact:
   :meth:`Terrain.max_height_within`).
   ``z(s) = B_w^3 M_{3w} f``: a moving max of half-width ``3w`` followed by three moving averages
   of half-width ``w``. Since ``B_w M_{(k+1)w} f >= M_{kw} f`` pointwise, ``z >= f`` (a piecewise
   cubic, C2 profile; no optimisation needed).
3. Timing law ``s(t)``. A speed limit ``v_lim(s)`` is the minimum of the cruise speed (3-D:
   ``v_cruise / |p'(s)|``), ``sqrt(a_lat / kappa)``, ``(j / |kappa'|)^(1/3)``,
   ``sqrt(a_z / |z''|)`` and ``(j / |z'''|)^(1/3)``; its moving minimum over the distance the
   smoothing below can shift it, a forward-backward pass with tangential acceleration ``a_t``
   (``v_{i+1}^2 <= v_i^2 + 2 a_t ds``, starting and ending at rest) and the exact segment times
   ``dt_i = 2 ds / (v_i + v_{i+1})`` give an acceleration-limited ``s(t)``; convolving it with
   boxes of widths ``T1 = 2 a_t / j_t`` and ``T1 / 2`` (the S-curve construction) bounds the
   tangential jerk by ``2 a_t / T1 = j_t`` and keeps the rest at both ends.
4. ``p(t) = c(s(t))`` sampled every ``DT_TABLE_S`` and interpolated by a quintic spline in t
   (rest at both ends), so that v, a, j are its exact derivatives. The spline's per-axis
   acceleration and jerk are then measured; if any exceeds the reference's share
   (``authority`` x the vehicle's bounds), time is stretched uniformly by
   ``c = max(1, sqrt(a/a_lim), (j/j_lim)^(1/3))`` (v / c, a / c^2, j / c^3).

Replanning: with ``initial = (p0, v0, a0)`` the reference is ``p(t) + e(t)`` where ``e`` is the
quintic ``e(0) = p0 - p(0)``, ``e'(0) = v0 - p'(0)``, ``e''(0) = a0 - p''(0)``, ``e = e' = e'' = 0``
at ``t = T_b``, with the shortest ``T_b`` (geometric search) that keeps the sum within the limits.
So p, v, a are continuous at the switch and the reference lies on the new path after ``T_b``.

Pure: no clock, no I/O. Sampling is a spline evaluation (vectorised, no loop over the path).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike
from scipy.interpolate import BSpline, CubicSpline, make_interp_spline
from scipy.ndimage import maximum_filter1d, minimum_filter1d, uniform_filter1d
from scipy.spatial import cKDTree

from mission_service.core.terrain import Terrain
from mission_service.errors import InputError
from mission_service.types import Block, FloatArray, NoFlyZone, PlannedPath, ReferenceWindow

DS_M = 0.05
"""Spacing of the dense geometry table along the horizontal arc."""
DT_TABLE_S = 0.02
"""Spacing of the time table the quintic spline interpolates."""
SMOOTH_HALF_M = 1.0
"""Half-width of the moving average of the projected smoothing (step 1)."""
SMOOTH_ITERATIONS = 60
FINAL_SMOOTH_HALF_M = 0.15
"""Half-width of the two unprojected averages that end step 1."""
CORRIDOR_MARGIN_M = 0.06
"""Part of the corridor kept free for the final averages and the spline."""
KEEP_OUT_MARGIN_M = 0.1
"""No-fly disks and footprints are grown by this much while smoothing."""
FINAL_KEEP_OUT_M = 0.02
"""... and by this much in the last push, which the resampled chords and the spline keep."""
Z_SMOOTH_MIN_HALF_M = 0.5
Z_SMOOTH_HALF_S = 0.3
"""Vertical smoothing half-width ``w = max(0.5 m, 0.3 s * cruise)``."""
Z_MARGIN_M = 0.005
"""Added to the smoothed profile so that rounding never puts it below the floor."""
NEAR_SEGMENTS = 16
"""Segments measured exactly per point before the k-d tree bound settles the rest."""
BLEND_MIN_S = 0.2
BLEND_GROWTH = 1.15
BLEND_TRIES = 40


@dataclass(frozen=True)
class ReferenceLimits:
    """Bounds of the vehicle (eq. 3.4, 3.6) and the share of them the reference may use.

    Defaults: Table 3.1 (jerk 70 m/s^3, |a_xy| <= 20 m/s^2) and ``f_min - g <= a_z <= f_max - g``
    with f_min = 5 m/s^2 and f_max = 2 g (hover thrust 0.5). The reference uses ``authority`` of
    every acceleration and jerk bound, leaving the rest to the MPC.
    """

    speed_m_s: float = 2.0
    acc_xy_max_m_s2: float = 20.0
    acc_z_min_m_s2: float = 5.0 - 9.80665
    acc_z_max_m_s2: float = 9.80665
    jerk_max_m_s3: float = 70.0
    corridor_m: float = 0.3
    tracking_bound_m: float = 0.3
    authority: float = 0.4

    def __post_init__(self) -> None:
        positive = {
            "speed_m_s": self.speed_m_s,
            "acc_xy_max_m_s2": self.acc_xy_max_m_s2,
            "acc_z_max_m_s2": self.acc_z_max_m_s2,
            "jerk_max_m_s3": self.jerk_max_m_s3,
            "corridor_m": self.corridor_m,
        }
        for name, value in positive.items():
            if not (np.isfinite(value) and value > 0):
                raise InputError(f"reference limits: {name} must be positive, got {value}")
        if not (np.isfinite(self.acc_z_min_m_s2) and self.acc_z_min_m_s2 < 0):
            raise InputError(
                f"reference limits: acc_z_min_m_s2 must be < 0, got {self.acc_z_min_m_s2}"
            )
        if not (np.isfinite(self.tracking_bound_m) and self.tracking_bound_m >= 0):
            raise InputError("reference limits: tracking_bound_m must be >= 0")
        if not 0 < self.authority <= 1:
            raise InputError(f"reference limits: authority must be in (0, 1], got {self.authority}")
        if self.corridor_m <= CORRIDOR_MARGIN_M:
            raise InputError(f"reference limits: corridor_m must exceed {CORRIDOR_MARGIN_M} m")

    @property
    def ref_acc_xy_m_s2(self) -> float:
        """The per-axis horizontal acceleration bound of the reference."""
        return self.authority * self.acc_xy_max_m_s2

    @property
    def ref_acc_z_m_s2(self) -> tuple[float, float]:
        """``(min, max)`` vertical acceleration of the reference."""
        return self.authority * self.acc_z_min_m_s2, self.authority * self.acc_z_max_m_s2

    @property
    def ref_jerk_m_s3(self) -> float:
        """The per-axis jerk bound of the reference."""
        return self.authority * self.jerk_max_m_s3


def _box(values: FloatArray, half: int) -> FloatArray:
    """Moving average of half-width ``half`` samples along axis 0, edges extended."""
    out: FloatArray = uniform_filter1d(values, size=2 * half + 1, axis=0, mode="nearest")
    return out


def _keep_out(
    p: FloatArray, no_fly: Sequence[NoFlyZone], blocks: Sequence[Block], margin: float
) -> FloatArray:
    """Push points radially out of the grown disks and to the nearest side of grown footprints."""
    p = p.copy()
    for zone in no_fly:
        d = p - np.array([zone.x_m, zone.y_m])
        dist = np.hypot(d[:, 0], d[:, 1])
        radius = zone.radius_m + margin
        inside = dist < radius
        if inside.any():
            safe = np.where(dist[inside] > 1e-12, dist[inside], 1.0)
            direction = np.where(dist[inside, None] > 1e-12, d[inside] / safe[:, None], [1.0, 0.0])
            p[inside] = np.array([zone.x_m, zone.y_m]) + direction * radius
    for b in blocks:
        x0, x1, y0, y1 = b.xmin_m - margin, b.xmax_m + margin, b.ymin_m - margin, b.ymax_m + margin
        inside = (p[:, 0] > x0) & (p[:, 0] < x1) & (p[:, 1] > y0) & (p[:, 1] < y1)
        if inside.any():
            q = p[inside]
            gaps = np.stack([q[:, 0] - x0, x1 - q[:, 0], q[:, 1] - y0, y1 - q[:, 1]], axis=1)
            side = np.argmin(gaps, axis=1)
            q[side == 0, 0] = x0
            q[side == 1, 0] = x1
            q[side == 2, 1] = y0
            q[side == 3, 1] = y1
            p[inside] = q
    return p


def _resample(points: FloatArray, ds: float) -> tuple[FloatArray, FloatArray]:
    """Points at uniform chord-length spacing (close to ``ds``) along a polyline, and their s."""
    seg = np.hypot(*np.diff(points, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(s[-1] / ds)), 1)
    s_new = np.linspace(0.0, s[-1], n + 1)
    out = np.stack([np.interp(s_new, s, points[:, k]) for k in range(points.shape[1])], axis=1)
    return out, s_new


def _smooth_xy(
    polyline: FloatArray,
    limits: ReferenceLimits,
    no_fly: Sequence[NoFlyZone],
    blocks: Sequence[Block],
) -> FloatArray:
    """Step 1 of the module docstring: the rounded horizontal curve, densely sampled."""
    q, _ = _resample(polyline, DS_M)
    if q.shape[0] < 3:
        return q
    radius = limits.corridor_m - CORRIDOR_MARGIN_M
    half = max(round(SMOOTH_HALF_M / DS_M), 1)
    p = q.copy()
    for _ in range(SMOOTH_ITERATIONS):
        p = _box(p, half)
        p[0], p[-1] = q[0], q[-1]
        d = p - q
        norm = np.hypot(d[:, 0], d[:, 1])
        scale = np.minimum(1.0, radius / np.maximum(norm, 1e-12))
        p = _keep_out(q + d * scale[:, None], no_fly, blocks, KEEP_OUT_MARGIN_M)
    final_half = max(round(FINAL_SMOOTH_HALF_M / DS_M), 1)
    for _ in range(2):
        p = _box(p, final_half)
        p[0], p[-1] = q[0], q[-1]
    p = _keep_out(p, no_fly, blocks, FINAL_KEEP_OUT_M)
    curve, _ = _resample(p, DS_M)
    return curve


def _lift_above(floor: FloatArray, half: int) -> FloatArray:
    """``B_w^3 M_{3w} f >= f``: a smooth (piecewise cubic) profile above ``floor``."""
    z: FloatArray = maximum_filter1d(floor, size=6 * half + 1, mode="nearest")
    for _ in range(3):
        z = _box(z, half)
    return z


def _forward_backward(v_lim: FloatArray, ds: float, a_t: float) -> FloatArray:
    """Largest ``v <= v_lim`` with ``|v_{i+1}^2 - v_i^2| <= 2 a_t ds``, at rest at both ends.

    ``v_i^2 = min_k (v_lim_k^2 + 2 a_t ds |i - k|)`` is computed by two cumulative minima of
    ``v_lim^2 -+ 2 a_t s``.
    """
    v2 = np.minimum(v_lim, v_lim.max()) ** 2
    v2[0] = 0.0
    v2[-1] = 0.0
    s = np.arange(v2.size) * ds * 2.0 * a_t
    fwd = np.minimum.accumulate(v2 - s) + s
    bwd = (np.minimum.accumulate((v2 + s)[::-1]) - s[::-1])[::-1]
    out: FloatArray = np.sqrt(np.maximum(np.minimum(fwd, bwd), 0.0))
    return out


def _timing_law(
    s: FloatArray, v_lim: FloatArray, a_t: float, j_t: float, v_cap: float
) -> tuple[FloatArray, float]:
    """Step 3: ``s(t)`` on the uniform grid ``k * DT_TABLE_S`` (rest at both ends) and its T."""
    ds = float(s[1] - s[0])
    t1 = 2.0 * a_t / j_t
    t2 = t1 / 2.0
    n1 = max(round(t1 / DT_TABLE_S), 1)
    n2 = max(round(t2 / DT_TABLE_S), 1)
    shift_m = v_cap * (n1 + n2) * DT_TABLE_S
    window = 2 * max(int(np.ceil(shift_m / ds)), 0) + 1
    v = _forward_backward(minimum_filter1d(v_lim, size=window, mode="nearest"), ds, a_t)
    dt = 2.0 * ds / np.maximum(v[1:] + v[:-1], 1e-9)
    t = np.concatenate([[0.0], np.cumsum(dt)])
    grid = np.arange(0.0, t[-1] + DT_TABLE_S, DT_TABLE_S)
    i = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, s.size - 2)
    tau = np.minimum(grid - t[i], dt[i])
    s_t = s[i] + v[i] * tau + 0.5 * ((v[i + 1] - v[i]) / dt[i]) * tau**2
    s_t = np.concatenate([np.zeros(n1 + n2), s_t, np.full(n1 + n2, s[-1])])
    for n in (n1, n2):
        kernel = np.full(n, 1.0 / n)
        s_t = np.convolve(s_t, kernel, mode="valid")
    first = int(np.flatnonzero(s_t > 0.0)[0]) - 1 if (s_t > 0).any() else 0
    moving = s_t < s[-1] - 1e-9
    last = int(np.flatnonzero(moving)[-1]) + 1 if moving.any() else s_t.size - 1
    s_t = np.clip(s_t[max(first, 0) : last + 1], 0.0, s[-1])
    s_t[-1] = s[-1]
    return s_t, (s_t.size - 1) * DT_TABLE_S


def _spline_eval(spline: BSpline, t: FloatArray) -> tuple[FloatArray, ...]:
    return tuple(np.asarray(spline(t, nu), dtype=np.float64) for nu in range(4))


def _axis_excess(acc: FloatArray, jerk: FloatArray, limits: ReferenceLimits) -> float:
    """The time-stretch factor ``c >= 1`` that brings a and j within the reference's bounds."""
    a_lo, a_hi = limits.ref_acc_z_m_s2
    a_xy = float(np.abs(acc[:, :2]).max(initial=0.0)) / limits.ref_acc_xy_m_s2
    a_z = max(float(acc[:, 2].max(initial=0.0)) / a_hi, float(acc[:, 2].min(initial=0.0)) / a_lo)
    j = float(np.abs(jerk).max(initial=0.0)) / limits.ref_jerk_m_s3
    return float(max(1.0, np.sqrt(max(a_xy, a_z)), np.cbrt(j)))


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A time-parameterised reference, world ENU, absolute time ``t_s``.

    Before ``t0_s`` it is its state at ``t0_s``; after ``t_end_s`` it holds the goal at rest.
    """

    t0_s: float
    duration_s: float
    spline: BSpline
    """Local time ``t - t0_s`` -> position (quintic, exact derivatives)."""
    blend_s: float
    blend_coeffs: FloatArray
    """``(6, 3)`` power-series coefficients of the replan blend ``e(tau)``, tau < blend_s."""
    planned_xy: FloatArray
    """``(N, 2)`` the planned polyline the corridor refers to."""
    terrain: Terrain
    clearance_m: float
    time_stretch: float
    """The uniform stretch of step 4 (1.0 when the limits held on the first try)."""
    floor_times_s: FloatArray
    floor_table_m: FloatArray
    """The floor under the reference on a time grid (local time), for ``floor_bound_m``: each value
    is taken with the bound widened by the largest step between grid samples, so the linear
    interpolation between two samples never falls below the floor of any point between them."""
    floor_bound_m: float

    @property
    def t_end_s(self) -> float:
        """The time the reference reaches the goal at rest."""
        return self.t0_s + self.duration_s

    @property
    def goal_m(self) -> FloatArray:
        """The reference's final position (the goal at the smoothed height)."""
        return np.asarray(self.spline(self.duration_s), dtype=np.float64)

    def sample_many(self, t_s: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(p, v, a, j)``, each ``(M, 3)``, at the times ``t_s`` (vectorised)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64)) - self.t0_s
        tau = np.clip(t, 0.0, self.duration_s)
        spline_end = float(self.spline.t[-1])  # a blend may outlast the path: never extrapolate
        p, v, a, j = _spline_eval(self.spline, np.minimum(tau, spline_end))
        after = (t >= self.duration_s) | (tau >= spline_end)
        v[after] = 0.0
        a[after] = 0.0
        j[after] = 0.0
        in_blend = tau < self.blend_s
        if in_blend.any():
            tb = tau[in_blend]
            c = self.blend_coeffs
            powers = np.stack([tb**k for k in range(6)], axis=1)
            p[in_blend] += powers @ c
            d1 = np.array([k * c[k] for k in range(1, 6)])
            v[in_blend] += powers[:, :5] @ d1
            d2 = np.array([k * (k - 1) * c[k] for k in range(2, 6)])
            a[in_blend] += powers[:, :4] @ d2
            d3 = np.array([k * (k - 1) * (k - 2) * c[k] for k in range(3, 6)])
            j[in_blend] += powers[:, :3] @ d3
        return p, v, a, j

    def sample(self, t_s: float) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(p, v, a, j)``, each ``(3,)``, at time ``t_s``."""
        p, v, a, j = self.sample_many(np.array([t_s]))
        return p[0], v[0], a[0], j[0]

    def floor_z_m(self, x_m: FloatArray, y_m: FloatArray, tracking_bound_m: float) -> FloatArray:
        """``max H over the square of half-side tracking_bound + clearance`` (eq. 3.7's bound)."""
        return self.terrain.max_height_within(x_m, y_m, tracking_bound_m) + self.clearance_m

    def window(
        self, t0_s: float, dt_s: float, horizon: int, tracking_bound_m: float
    ) -> ReferenceWindow:
        """Rows ``k = 0..horizon`` at ``t0_s + k dt_s`` with the floor under the reference."""
        ts = t0_s + dt_s * np.arange(horizon + 1)
        p, v, a, _ = self.sample_many(ts)
        return ReferenceWindow(
            t0_s=t0_s,
            dt_s=dt_s,
            position_m=p,
            velocity_m_s=v,
            acceleration_m_s2=a,
            floor_z_m=self._floor_at(ts, p, tracking_bound_m),
        )

    def _floor_at(self, ts: ArrayLike, p: FloatArray, tracking_bound_m: float) -> FloatArray:
        if tracking_bound_m > self.floor_bound_m:
            return self.floor_z_m(p[:, 0], p[:, 1], tracking_bound_m)
        local = np.asarray(ts, dtype=np.float64) - self.t0_s
        return np.interp(local, self.floor_times_s, self.floor_table_m)

    def path_deviation_m(self, xy_m: FloatArray) -> FloatArray:
        """Horizontal distance of points ``(2,)`` or ``(M, 2)`` from the planned polyline."""
        return polyline_distance_m(self.planned_xy, xy_m)


def polyline_distance_m(polyline: FloatArray, xy_m: FloatArray) -> FloatArray:
    """Distance of each point to the nearest segment ``a + u (b - a)``, ``u = clip(.., 0, 1)``.

    Exact and vectorised: each point is measured against the ``NEAR_SEGMENTS`` segments with the
    nearest midpoints (k-d tree); a segment further out is at least ``d_K - L_max / 2`` away, so
    the points where that does not settle it are measured against every segment.
    """
    pts = np.asarray(xy_m, dtype=np.float64)
    flat = pts.reshape(-1, 2)
    line = np.asarray(polyline, dtype=np.float64)
    a = line[:-1] if line.shape[0] > 1 else line
    b = line[1:] if line.shape[0] > 1 else line
    if a.shape[0] <= NEAR_SEGMENTS:
        return np.asarray(_segment_distance(a, b, flat).min(axis=1).reshape(pts.shape[:-1]))
    mids = (a + b) / 2
    half_max = float(np.hypot(*(b - a).T).max()) / 2
    d_mid, near = cKDTree(mids).query(flat, k=NEAR_SEGMENTS)
    out = _segment_distance(a[near], b[near], flat[:, None, :]).min(axis=1)
    unsure = np.flatnonzero(out > d_mid[:, -1] - half_max)
    chunk = max(1, 1_000_000 // a.shape[0])
    for lo in range(0, unsure.size, chunk):
        rows = unsure[lo : lo + chunk]
        out[rows] = _segment_distance(a, b, flat[rows]).min(axis=1)
    return np.asarray(out.reshape(pts.shape[:-1]), dtype=np.float64)


def _segment_distance(a: FloatArray, b: FloatArray, p: FloatArray) -> FloatArray:
    """``|p - a - u (b - a)|`` with the clipped projection u, broadcast to ``(M, S)``."""
    if p.ndim == 2:
        p = p[:, None, :]
    ab = b - a
    ap = p - a
    len2 = np.maximum((ab**2).sum(axis=-1), 1e-18)
    u = np.clip((ap * ab).sum(axis=-1) / len2, 0.0, 1.0)
    d = ap - u[..., None] * ab
    out: FloatArray = np.sqrt((d**2).sum(axis=-1))
    return out


def _blend_coeffs(e0: FloatArray, v0: FloatArray, a0: FloatArray, T: float) -> FloatArray:
    """Quintic ``e`` with ``(e, e', e'')(0) = (e0, v0, a0)`` and ``(e, e', e'')(T) = 0``."""
    c3 = (-20 * e0 - 12 * v0 * T - 3 * a0 * T**2) / (2 * T**3)
    c4 = (30 * e0 + 16 * v0 * T + 3 * a0 * T**2) / (2 * T**4)
    c5 = (-12 * e0 - 6 * v0 * T - a0 * T**2) / (2 * T**5)
    return np.stack([e0, v0, a0 / 2, c3, c4, c5])


def build_trajectory(
    path: PlannedPath,
    terrain: Terrain,
    clearance_m: float,
    limits: ReferenceLimits,
    no_fly: Sequence[NoFlyZone] = (),
    blocks: Sequence[Block] = (),
    initial: tuple[FloatArray, FloatArray, FloatArray] | None = None,
    t0_s: float = 0.0,
) -> Trajectory:
    """The reference for ``path`` (module docstring, steps 1-4 and the replan blend)."""
    planned_xy = np.asarray(path.waypoints_m, dtype=np.float64)[:, :2]
    if planned_xy.ndim != 2 or planned_xy.shape[0] < 1 or not np.isfinite(planned_xy).all():
        raise InputError("reference: the path needs at least one finite waypoint")
    keep = np.concatenate([[True], np.hypot(*np.diff(planned_xy, axis=0).T) > 1e-9])
    planned_xy = planned_xy[keep]
    if planned_xy.shape[0] == 1:
        planned_xy = np.vstack([planned_xy, [*planned_xy, DS_M, 0.0]])
    xy = _smooth_xy(planned_xy, limits, no_fly, blocks)
    s = np.arange(xy.shape[0]) * (float(np.hypot(*np.diff(xy, axis=0).T).sum()) / (xy.shape[0] - 1))
    ds = float(s[1] - s[0])
    floor = terrain.max_height_within(xy[:, 0], xy[:, 1], limits.tracking_bound_m + ds / 2)
    half_z = max(round(max(Z_SMOOTH_MIN_HALF_M, Z_SMOOTH_HALF_S * limits.speed_m_s) / ds), 1)
    z = _lift_above(floor + clearance_m, half_z) + Z_MARGIN_M
    geometry = CubicSpline(s, np.column_stack([xy, z]), axis=0)
    d1, d2, d3 = (np.asarray(geometry(s, nu)) for nu in (1, 2, 3))
    kappa = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(
        np.hypot(d1[:, 0], d1[:, 1]) ** 3, 1e-12
    )
    dkappa = np.abs(np.gradient(kappa, ds))
    a_lo, a_hi = limits.ref_acc_z_m_s2
    a_xy = limits.ref_acc_xy_m_s2
    jerk = limits.ref_jerk_m_s3
    slope = float(np.abs(d1[:, 2]).max())
    a_t = min(0.5 * a_xy, 0.5 * min(-a_lo, a_hi) / max(slope, 1.0))
    j_share = jerk / 3.0
    tiny = 1e-12
    v_lim = np.minimum.reduce(
        [
            limits.speed_m_s / np.linalg.norm(d1, axis=1),
            np.sqrt(0.5 * a_xy / np.maximum(kappa, tiny)),
            np.cbrt(j_share / np.maximum(dkappa, tiny)),
            np.sqrt(0.5 * min(-a_lo, a_hi) / np.maximum(np.abs(d2[:, 2]), tiny)),
            np.cbrt(j_share / np.maximum(np.abs(d3[:, 2]), tiny)),
        ]
    )
    s_t, duration = _timing_law(s, v_lim, a_t, j_share, limits.speed_m_s)
    grid = np.arange(s_t.size) * DT_TABLE_S
    table = np.asarray(geometry(s_t))
    rest = [(1, np.zeros(3)), (2, np.zeros(3))]
    spline = make_interp_spline(grid, table, k=5, bc_type=(rest, rest), axis=0)
    check = np.linspace(0.0, duration, 2 * grid.size)
    stretch = _axis_excess(spline(check, 2), spline(check, 3), limits)
    if stretch > 1.0:
        spline = BSpline(spline.t * stretch, spline.c, spline.k, axis=0)
        duration *= stretch
    blend_s, coeffs = 0.0, np.zeros((6, 3))
    if initial is not None:
        blend_s, coeffs = _choose_blend(spline, duration, initial, limits)
        duration = max(duration, blend_s)
    floor_times = np.arange(0.0, duration + DT_TABLE_S, DT_TABLE_S)
    partial = Trajectory(
        t0_s=0.0,
        duration_s=duration,
        spline=spline,
        blend_s=blend_s,
        blend_coeffs=coeffs,
        planned_xy=planned_xy,
        terrain=terrain,
        clearance_m=clearance_m,
        time_stretch=stretch,
        floor_times_s=floor_times,
        floor_table_m=np.zeros_like(floor_times),
        floor_bound_m=-1.0,
    )
    grid_p = partial.sample_many(floor_times)[0]
    step = float(np.linalg.norm(np.diff(grid_p, axis=0), axis=1).max(initial=0.0))
    floor_table = partial.floor_z_m(grid_p[:, 0], grid_p[:, 1], limits.tracking_bound_m + step)
    return replace(
        partial,
        t0_s=t0_s,
        floor_table_m=floor_table,
        floor_bound_m=limits.tracking_bound_m,
    )


def _choose_blend(
    spline: BSpline,
    duration: float,
    initial: tuple[FloatArray, FloatArray, FloatArray],
    limits: ReferenceLimits,
) -> tuple[float, FloatArray]:
    """The shortest ``T_b`` of ``BLEND_MIN_S * BLEND_GROWTH^k`` whose blend keeps the limits."""
    p0, v0, a0 = (np.asarray(x, dtype=np.float64).reshape(3) for x in initial)
    r = np.asarray(spline(0.0))
    dr = np.asarray(spline(0.0, 1))
    ddr = np.asarray(spline(0.0, 2))
    T = BLEND_MIN_S
    for _ in range(BLEND_TRIES):
        coeffs = _blend_coeffs(p0 - r, v0 - dr, a0 - ddr, T)
        tau = np.linspace(0.0, T, 200)
        base = np.clip(tau, 0.0, duration)
        acc = np.asarray(spline(base, 2)) * (tau <= duration)[:, None]
        jerk = np.asarray(spline(base, 3)) * (tau <= duration)[:, None]
        powers = np.stack([tau**k for k in range(4)], axis=1)
        acc = acc + powers @ np.array([k * (k - 1) * coeffs[k] for k in range(2, 6)])
        jerk = jerk + powers[:, :3] @ np.array(
            [k * (k - 1) * (k - 2) * coeffs[k] for k in range(3, 6)]
        )
        if _axis_excess(acc[1:], jerk, limits) <= 1.0:
            break
        T *= BLEND_GROWTH
    return T, coeffs
