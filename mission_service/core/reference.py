"""The reference trajectory: a planned path made dynamically feasible and time-parameterised.

The MPC (thesis eq. 3.1-3.7) tracks ``p_path(t)`` with the terrain floor (3.7) as a hard bound on
z; this module builds that ``p_path(t)`` from a :class:`PlannedPath` (thesis ch. 6) in four steps,
each vectorised along the path and each chosen for the cruise speed ``v``.

1. Horizontal geometry: the smoothest curve in the corridor. The polyline is resampled every
   ``DS_XY_M`` into ``q_i`` and the curve ``p_i`` solves

       min  sum_i |p_i - q_i|^2 + (L / ds)^6 sum_i |Delta^3 p_i|^2
       s.t. |p_i - q_i| <= corridor_m - CORRIDOR_MARGIN_M,  p_0 = q_0,  p_n = q_n,
            p_i outside every no-fly disk and footprint (grown by ``KEEP_OUT_MARGIN_M``),

   a third-difference smoothing spline of length scale ``L = SMOOTH_LENGTH_M`` held in the
   corridor, solved by over-relaxed ADMM: one banded Cholesky factorisation, then per iteration
   one banded solve and a projection onto the disks (and out of the keep-outs). The staircases
   of an 8-neighbour path become straight lines wherever the corridor holds one; its real
   corners become curves of bounded curvature and curvature rate, whose lateral acceleration
   ``kappa v^2`` and jerk ``kappa' v^3`` are what cap the speed there. The curve is resampled
   every ``DS_M`` of arc (a cubic spline in chord length).
2. Vertical profile: a speed-dependent upper envelope of the floor
   ``f(s) = max_{|xy - c(s)|_inf <= r} H(xy) + clearance`` (H the bilinear terrain, exact:
   :meth:`Terrain.max_height_within`; ``r = tracking_bound_m + ds + 1 mm``, so that ``f``
   interpolated linearly between two samples bounds every point of the curve between them).
   With ``k_c`` (crests) and ``k_v`` (valleys) the curvatures that ``Z_CURVE_SHARE`` of the
   vertical acceleration bounds allows at cruise, ``k = share * a_z / v^2``, the Lasry-Lions
   double envelope

       g = ((M_h f)^lambda)_mu,   f^lambda(s) = max_x f(x) - (s - x)^2 / (2 lambda),
                                  g_mu(s)     = min_y g(y) + (s - y)^2 / (2 mu),

   with ``mu = 1 / k_v`` and ``lambda = mu + 1 / k_c`` satisfies ``g >= M_h f`` and
   ``-k_c <= g'' <= k_v``; the moving average ``z = B_h g`` of half-width
   ``h = (k_c + k_v) v^3 / (2 j_z)`` then bounds ``|z'''|`` by ``j_z / v^3`` and keeps
   ``z >= f`` (``M_h`` is the moving max of the same half-width). The two envelopes run on nodes
   a few samples apart (each node the max over both intervals next to it), a C1 cubic brings
   them back to every sample and what that loses below ``f`` (millimetres) is added back. The
   profile is as low as those curvatures allow: a slow mission hugs the terrain, a fast one
   flies a smoother line, and neither has to slow down for its profile.
3. Timing law ``s(t)``. A speed limit ``v_lim(s)`` is the minimum of the cruise speed (3-D:
   ``v / |c'(s)|``), ``sqrt(a_lat / |kappa|)``, ``(j_lat / |kappa'|)^(1/3)``,
   ``sqrt(a_z / |z''|)`` and ``(j_z / |z'''|)^(1/3)`` (``a_lat``, ``j_lat`` per axis, so larger
   on a diagonal heading). The tangential acceleration ``a_t(s)`` is what each axis's bound
   leaves beside those curvature terms at ``v_lim``. A forward-backward pass
   ``v_i^2 = min_k (v_lim_k^2 + |A_i - A_k|)``, ``A = int 2 a_t ds``, from the start speed
   (rest, or the speed of a replan's initial state along the new path) to rest at the goal, and
   the exact segment times ``dt_i = 2 ds / (v_i + v_{i+1})`` give an acceleration-limited
   ``s(t)``; convolving it with boxes of widths ``T1 = 2 max(a_t) / j_t`` and ``T1 / 2`` (the
   S-curve construction) bounds the tangential jerk by ``j_t``. The start is padded with the
   start speed, so a replan at cruise stays at cruise.
4. ``p(t) = c(s(t))`` sampled every ``DT_TABLE_S`` is checked with finite differences against
   the cruise speed and the reference's share (``authority`` x the vehicle's bounds of eq. 3.4,
   3.6) of acceleration and jerk per axis; where it exceeds them, ``v_lim`` and ``a_t`` come down
   locally by the excess and step 3 runs again (two rounds on the bundled mission). The table
   is then interpolated by a quintic spline in t and stored as power-series pieces, one per
   knot interval, so that a sample is one gather and one small product and the largest
   acceleration and jerk of every piece are found exactly (at the ends and the roots of the
   next derivative); a residual excess stretches time uniformly by
   ``c = max(1, sqrt(a / a_lim), (j / j_lim)^(1/3))``.

Replanning: with ``initial = (p0, v0, a0)`` the timing law starts at the point of the new curve
nearest ``p0`` (the path is extended backwards along its first segment when ``p0`` lies behind
its start) at the speed of ``v0`` along it, and the reference is ``p(t) + e(t)`` where ``e`` is
the quintic ``e(0) = p0 - p(0)``, ``e'(0) = v0 - p'(0)``, ``e''(0) = a0 - p''(0)``,
``e = e' = e'' = 0`` at ``t = T_b``, ``T_b`` the shortest of a geometric series of knot
multiples whose sum keeps the limits (checked exactly on the folded pieces). So p, v, a are
continuous at the switch and the reference lies on the new path after ``T_b``.

The floor of a window (eq. 3.7 for the vehicle anywhere within ``tracking_bound_m`` of the
reference) is interpolated from a table at the knots that bounds it between them: from ``f``
where the reference is on the curve, exact at the blend's knots.

Pure: no clock, no I/O.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from math import comb, factorial

import numpy as np
from numpy.typing import ArrayLike
from scipy.interpolate import BSpline, make_interp_spline
from scipy.linalg import cholesky_banded, lapack
from scipy.ndimage import grey_dilation, grey_erosion, maximum_filter1d, uniform_filter1d
from scipy.spatial import cKDTree

from mission_service.core.terrain import Terrain
from mission_service.errors import InputError
from mission_service.types import Block, FloatArray, NoFlyZone, PlannedPath, ReferenceWindow

DS_M = 0.1
"""Spacing of the geometry table (floor, vertical profile, speed limits) along the arc."""
DS_XY_M = 0.25
"""Spacing of the points the horizontal smoothing solves for."""
MIN_INTERVALS = 4
"""Even the shortest path is resampled into this many intervals."""
DS_ENVELOPE_M = 0.2
ENVELOPE_NODES = 48
"""Node spacing of the parabolic envelopes of step 2: at least ``DS_ENVELOPE_M``, and wide
enough that the crest parabola reaches its full fall within ``ENVELOPE_NODES`` nodes."""
DT_TABLE_S = 0.08
"""Knot spacing of the quintic time table."""
SMOOTH_LENGTH_M = 4.0
"""Length scale ``L`` of the horizontal smoothing (step 1)."""
ADMM_RHO = 3.0e4
ADMM_RELAX = 1.8
ADMM_MAX_ITERATIONS = 300
ADMM_TOLERANCE_M = 0.005
"""The ADMM projects onto the corridor shrunk by this much ..."""
ADMM_SETTLED_M = 0.01
"""... and stops once its projection moves by less than this in an iteration while its smooth
iterate is inside the corridor itself and outside every keep-out."""
CORRIDOR_MARGIN_M = 0.02
"""Part of the corridor kept free for the interpolating splines."""
KEEP_OUT_MARGIN_M = 0.1
"""No-fly disks and footprints are grown by this much while smoothing."""
FINAL_KEEP_OUT_M = 0.02
"""... and by this much in the last push, which the resampled curve and the splines keep."""
FLOOR_EPS_M = 1.0e-3
"""Added to the floor's search radius for the interpolation error of the splines."""
Z_MARGIN_M = 0.005
"""Added to the vertical profile so that its spline never dips below the floor."""
A_LATERAL_SHARE = 0.85
"""Share of the horizontal acceleration bound for turning; speed changes get what is left."""
Z_CURVE_SHARE = 0.6
"""Share of the vertical acceleration bounds for the profile's curvature at cruise; the rest is
for speed changes on slopes (``|z'| a_t``)."""
J_TANGENT_SHARE = 0.5
J_LATERAL_SHARE = 0.5
J_VERTICAL_SHARE = 0.3
"""Shares of the jerk bound for the S-curve, ``kappa' v^3`` and ``z''' v^3``."""
A_TANGENT_MIN_M_S2 = 0.3
"""The tangential acceleration is never planned below this (step 4 checks what it gives)."""
CHECK_SAFETY = 0.97
"""Step 4's finite-difference check aims this far inside the acceleration and jerk bounds."""
SPEED_TOLERANCE = 1e-3
"""The 3-D speed may exceed the cruise speed by this share before step 4 lowers it."""
CORRECTION_MARGIN = 0.01
"""Where step 4 finds an excess, the speed comes down by that factor and this much more."""
CHECK_ROUNDS = 8
SEARCH_START_M = 2.0
"""A replan's start is looked for this far along the new curve (beyond any backward extension)."""
NEAR_SEGMENTS = 16
"""Segments measured exactly per point before the k-d tree bound settles the rest."""
DIRECT_PAIRS = 4096
"""Up to this many point-segment pairs every pair is measured (a tree would cost more to build:
the flight log measures one point per tick)."""
BLEND_MIN_S = 0.2
BLEND_GROWTH = 1.15
BLEND_TRIES = 40
BLEND_SLACK = 1.1
"""When no blend keeps the reference's limits, the shortest within this factor of them (in the
time-scaling ratio: 21 % more acceleration, 33 % more jerk; still under half the vehicle's
bounds at the default ``authority`` 0.4) is taken."""
TINY = 1e-12
_POWERS = np.arange(6.0)


@dataclass(frozen=True)
class ReferenceLimits:
    """Bounds of the vehicle (eq. 3.4, 3.6) and the share of them the reference may use.

    Defaults: Table 3.1 (jerk 70 m/s^3, |a_xy| <= 20 m/s^2) and ``f_min - g <= a_z <= f_max - g``
    with f_min = 5 m/s^2 and f_max = 2 g (hover thrust 0.5). The reference uses ``authority`` of
    every acceleration and jerk bound, leaving the rest to the MPC. ``corridor_m`` is how far the
    reference may stray horizontally from the planned polyline.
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
        least = CORRIDOR_MARGIN_M + ADMM_TOLERANCE_M
        if self.corridor_m <= least:
            raise InputError(f"reference limits: corridor_m must exceed {least} m")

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


# ----------------------------------------------------------------------------- step 1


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


def _near_path(
    polyline: FloatArray,
    reach_m: float,
    no_fly: Sequence[NoFlyZone],
    blocks: Sequence[Block],
) -> tuple[list[NoFlyZone], list[Block]]:
    """The keep-outs that come within ``reach_m`` of the polyline (no other can matter)."""
    lo = polyline.min(axis=0) - reach_m
    hi = polyline.max(axis=0) + reach_m
    starts, ends = polyline[:-1], polyline[1:]
    zones = [
        z
        for z in no_fly
        if lo[0] - z.radius_m <= z.x_m <= hi[0] + z.radius_m
        and lo[1] - z.radius_m <= z.y_m <= hi[1] + z.radius_m
        and float(_segment_distance(starts, ends, np.array([[z.x_m, z.y_m]])).min())
        < z.radius_m + reach_m
    ]
    near_blocks = [
        b
        for b in blocks
        if b.xmax_m >= lo[0] and b.xmin_m <= hi[0] and b.ymax_m >= lo[1] and b.ymin_m <= hi[1]
    ]
    return zones, near_blocks


def _resample(points: FloatArray, ds: float) -> FloatArray:
    """Points at uniform chord-length spacing (close to ``ds``, at least ``MIN_INTERVALS``) along
    a polyline."""
    seg = np.hypot(*np.diff(points, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(np.ceil(s[-1] / ds)), MIN_INTERVALS)
    s_new = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(s_new, s, points[:, k]) for k in range(points.shape[1])], axis=1)


_D3 = np.array([-1.0, 3.0, -3.0, 1.0])


def _third_difference_gram(n: int) -> FloatArray:
    """``D^T D`` of the third-difference operator ``D`` ((n - 3) x n), upper banded form (4, n)."""
    band = np.zeros((4, n))
    rows = n - 3
    for k in range(4):
        for r in range(4 - k):
            band[3 - k, k + r : k + r + rows] += _D3[r] * _D3[r + k]
    return band


def _band_product(band: FloatArray, x: FloatArray) -> FloatArray:
    """``A x`` for the symmetric matrix ``A`` in upper banded form ``(4, n)``."""
    out: FloatArray = band[3][:, None] * x
    for k in range(1, 4):
        row = band[3 - k, k:][:, None]
        out[:-k] += row * x[k:]
        out[k:] += row * x[:-k]
    return out


def _smoothing_system(q: FloatArray) -> tuple[FloatArray, FloatArray]:
    """The Cholesky factor of ``I + (L / ds)^6 D^T D + rho I`` with the two ends eliminated (their
    rows and columns the identity), and the ends' contribution to the other rows."""
    n = q.shape[0]
    band = _third_difference_gram(n) * (SMOOTH_LENGTH_M / DS_XY_M) ** 6
    band[3] += 1.0 + ADMM_RHO
    ends = np.zeros_like(q)
    ends[[0, -1]] = q[[0, -1]]
    coupling = _band_product(band, ends)
    for k in range(1, 4):
        column = np.arange(k, n)
        touches = (column - k == 0) | (column - k == n - 1) | (column == 0) | (column == n - 1)
        band[3 - k, k:][touches] = 0.0
    band[3, [0, -1]] = 1.0
    return cholesky_banded(band), coupling


def _smooth_xy(
    polyline: FloatArray,
    limits: ReferenceLimits,
    no_fly: Sequence[NoFlyZone],
    blocks: Sequence[Block],
) -> FloatArray:
    """Step 1: the smoothest curve in the corridor (ADMM), resampled every ``DS_M`` of arc."""
    q = _resample(polyline, DS_XY_M)
    radius = limits.corridor_m - CORRIDOR_MARGIN_M
    if q.shape[0] < 8:
        return _resample(q, DS_M)
    zones, near_blocks = _near_path(polyline, radius + KEEP_OUT_MARGIN_M, no_fly, blocks)
    inner = radius - ADMM_TOLERANCE_M
    factor, coupling = _smoothing_system(q)
    # column-major, as LAPACK takes them; the projection z = q + offset and the scaled dual are
    # kept as offsets from q; the ends' rows of the system are the identity, so p = q there
    q = np.asfortranarray(q)
    fixed = np.asfortranarray(q - coupling + ADMM_RHO * q)
    fixed[0], fixed[-1] = q[0], q[-1]
    offset = np.zeros_like(q)
    dual = np.zeros_like(q)
    p = q
    for _ in range(ADMM_MAX_ITERATIONS):
        rhs = fixed + ADMM_RHO * (offset - dual)
        rhs[0], rhs[-1] = q[0], q[-1]
        p, _ = lapack.dpbtrs(factor, rhs)
        v = offset + dual + ADMM_RELAX * (p - q - offset)
        scale = np.minimum(1.0, inner / np.maximum(np.hypot(v[:, 0], v[:, 1]), TINY))
        previous = offset
        offset = v * scale[:, None]
        if zones or near_blocks:
            offset = _keep_out(q + offset, zones, near_blocks, KEEP_OUT_MARGIN_M) - q
        dual = v - offset
        # settled (the projection moves by less than the tolerance) and feasible
        if float(np.abs(offset - previous).max()) <= ADMM_SETTLED_M:
            off = p - q
            inside = float(np.hypot(off[:, 0], off[:, 1]).max()) <= radius
            if inside and np.array_equal(_keep_out(p, zones, near_blocks, 0.0), p):
                break
    d = p - q
    scale = np.minimum(1.0, radius / np.maximum(np.hypot(d[:, 0], d[:, 1]), TINY))
    p = _keep_out(q + d * scale[:, None], zones, near_blocks, FINAL_KEEP_OUT_M)
    chord = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
    keep = np.concatenate([[True], np.diff(chord) > 1e-9])
    curve = make_interp_spline(chord[keep], p[keep], k=3, axis=0)
    count = max(int(np.ceil(chord[-1] / DS_M)), MIN_INTERVALS)
    out: FloatArray = curve(np.linspace(0.0, chord[-1], count + 1))
    return out


# ----------------------------------------------------------------------------- step 2


def _box(values: FloatArray, half: int) -> FloatArray:
    """Moving average of half-width ``half`` samples along axis 0, edges extended."""
    out: FloatArray = uniform_filter1d(values, size=2 * half + 1, axis=0, mode="nearest")
    return out


def _parabola(ds: float, radius_m: float, rise_m: float) -> FloatArray:
    """``-x^2 / (2 R)`` sampled every ``ds`` out to where it has fallen by ``rise_m``."""
    half = max(int(np.ceil(np.sqrt(2.0 * radius_m * max(rise_m, ds)) / ds)), 1)
    x: FloatArray = np.arange(-half, half + 1, dtype=np.float64) * ds
    out: FloatArray = -(x**2) / (2.0 * radius_m)
    return out


def _hermite_upsample(coarse: FloatArray, nodes: FloatArray, count: int) -> FloatArray:
    """Catmull-Rom (C1 cubic Hermite, slopes by central differences) from values at the
    increasing sample indices ``nodes`` to every index ``0..count - 1``."""
    slope = np.gradient(coarse, nodes)
    i = np.arange(count, dtype=np.float64)
    j = np.clip(np.searchsorted(nodes, i, side="right") - 1, 0, coarse.size - 2)
    width = nodes[j + 1] - nodes[j]
    u = (i - nodes[j]) / width
    u2, u3 = u**2, u**3
    out: FloatArray = (
        (2 * u3 - 3 * u2 + 1) * coarse[j]
        + (u3 - 2 * u2 + u) * width * slope[j]
        + (3 * u2 - 2 * u3) * coarse[j + 1]
        + (u3 - u2) * width * slope[j + 1]
    )
    return out


def _vertical_envelope(floor: FloatArray, ds: float, limits: ReferenceLimits) -> FloatArray:
    """Step 2: ``z = B_h ((M_h f)^lambda)_mu >= f`` with bounded ``z''`` and ``z'''``.

    The two parabolic envelopes run on coarser nodes (``ENVELOPE_NODES``), each taking the max
    of ``M_h f`` over both intervals next to it; a C1 cubic brings them back to every sample,
    and whatever that interpolation loses below ``f`` (millimetres) is added back uniformly.
    """
    a_lo, a_hi = limits.ref_acc_z_m_s2
    v = limits.speed_m_s
    k_crest = Z_CURVE_SHARE * -a_lo / v**2
    k_valley = Z_CURVE_SHARE * a_hi / v**2
    j_z = J_VERTICAL_SHARE * limits.ref_jerk_m_s3
    half = max(round((k_crest + k_valley) * v**3 / (2.0 * j_z) / ds), 1)
    rise = float(floor.max() - floor.min())
    mu = 1.0 / k_valley
    lam = mu + 1.0 / k_crest
    g = maximum_filter1d(floor, size=2 * half + 1, mode="nearest")
    reach = float(np.sqrt(2.0 * lam * max(rise, ds)))
    step = max(int(max(DS_ENVELOPE_M, reach / ENVELOPE_NODES) / ds), 1)
    nodes = np.append(np.arange(0, g.size - 1, step), g.size - 1)
    coarse = maximum_filter1d(g, size=2 * step + 1, mode="nearest")[nodes]
    coarse = grey_dilation(coarse, structure=_parabola(ds * step, lam, rise), mode="nearest")
    coarse = grey_erosion(coarse, structure=_parabola(ds * step, mu, rise), mode="nearest")
    z = _box(_hermite_upsample(coarse, nodes.astype(np.float64), g.size), half)
    out: FloatArray = z + max(float((floor - z).max()), 0.0)
    return out


# ----------------------------------------------------------------------------- step 3


def _curvature(d1: FloatArray, d2: FloatArray, d3: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Signed horizontal curvature ``kappa`` and ``d kappa / ds`` from the derivatives in the
    horizontal arc length."""
    xy1, xy2, xy3 = d1[:, :2], d2[:, :2], d3[:, :2]
    norm2 = np.maximum((xy1**2).sum(axis=1), TINY)
    cross = xy1[:, 0] * xy2[:, 1] - xy1[:, 1] * xy2[:, 0]
    kappa = cross / norm2**1.5
    dkappa = (xy1[:, 0] * xy3[:, 1] - xy1[:, 1] * xy3[:, 0]) / norm2**1.5 - 3.0 * cross * (
        xy1 * xy2
    ).sum(axis=1) / norm2**2.5
    return kappa, dkappa


def _axis_share(d1: FloatArray) -> FloatArray:
    """``max(|cos theta|, |sin theta|)`` of the heading: a per-axis bound A allows ``A / that``
    along the tangent or the normal alone (A along an axis, sqrt(2) A on a diagonal)."""
    out: FloatArray = np.maximum(np.abs(d1[:, 0]), np.abs(d1[:, 1])) / np.maximum(
        np.hypot(d1[:, 0], d1[:, 1]), TINY
    )
    return out


def _speed_limits(
    d1: FloatArray, d2: FloatArray, d3: FloatArray, limits: ReferenceLimits
) -> FloatArray:
    """``v_lim(s)`` of step 3 from the geometry's derivatives in the horizontal arc length."""
    kappa, dkappa = _curvature(d1, d2, d3)
    share = _axis_share(d1)
    a_lo, a_hi = limits.ref_acc_z_m_s2
    z2 = d2[:, 2]
    a_z = Z_CURVE_SHARE * np.where(z2 < 0.0, -a_lo, a_hi)
    jerk = limits.ref_jerk_m_s3
    a_lat = A_LATERAL_SHARE * limits.ref_acc_xy_m_s2 / share
    out: FloatArray = np.minimum.reduce(
        [
            limits.speed_m_s / np.linalg.norm(d1, axis=1),
            np.sqrt(a_lat / np.maximum(np.abs(kappa), TINY)),
            np.cbrt(J_LATERAL_SHARE * jerk / share / np.maximum(np.abs(dkappa), TINY)),
            np.sqrt(a_z / np.maximum(np.abs(z2), TINY)),
            np.cbrt(J_VERTICAL_SHARE * jerk / np.maximum(np.abs(d3[:, 2]), TINY)),
        ]
    )
    return out


def _tangential_acceleration(
    d1: FloatArray, d2: FloatArray, v_lim: FloatArray, limits: ReferenceLimits
) -> FloatArray:
    """``a_t(s)``: what each axis's bound leaves beside the curvature terms at ``v_lim``.

    Per axis ``|c'_k a_t + c''_k v^2| <= A_k`` (derivatives in the horizontal arc length), so
    ``a_t <= (A_k - |c''_k| v_lim^2) / |c'_k|``; vertically both signs of ``z'' v^2`` against
    ``[a_lo, a_hi]``.
    """
    v2 = v_lim**2
    a_xy = limits.ref_acc_xy_m_s2
    a_lo, a_hi = limits.ref_acc_z_m_s2
    room = [(a_xy - np.abs(d2[:, k]) * v2) / np.maximum(np.abs(d1[:, k]), TINY) for k in range(2)]
    z_room = np.minimum(-a_lo + d2[:, 2] * v2, a_hi - d2[:, 2] * v2)
    room.append(z_room / np.maximum(np.abs(d1[:, 2]), TINY))
    out: FloatArray = np.maximum(np.minimum.reduce(room), A_TANGENT_MIN_M_S2)
    return out


def _forward_backward(v_lim: FloatArray, ds: float, a_t: FloatArray, v_start: float) -> FloatArray:
    """Largest ``v <= v_lim`` with ``|v_{i+1}^2 - v_i^2| <= 2 a_t ds``, from ``v_start`` to rest.

    ``v_i^2 = min_k (v_lim_k^2 + |A_i - A_k|)`` with ``A`` the running sum of ``2 a_t ds``: two
    cumulative minima, of ``v_lim^2 - A`` forwards and of ``v_lim^2 + A`` backwards.
    """
    v2 = v_lim**2
    v2[0] = min(float(v2[0]), v_start**2)
    v2[-1] = 0.0
    big_a = np.concatenate([[0.0], np.cumsum(2.0 * ds * np.minimum(a_t[1:], a_t[:-1]))])
    fwd = np.minimum.accumulate(v2 - big_a) + big_a
    bwd = np.minimum.accumulate((v2 + big_a)[::-1])[::-1] - big_a
    out: FloatArray = np.sqrt(np.maximum(np.minimum(fwd, bwd), 0.0))
    return out


@dataclass(frozen=True)
class _Timing:
    """``s(t)`` on the grid ``k * DT_TABLE_S`` (arc length from the start sample) and its speed
    and acceleration at ``t = 0``."""

    s_m: FloatArray
    speed0_m_s: float
    accel0_m_s2: float


def _timing_law(
    ds: float, v_lim: FloatArray, a_t: FloatArray, j_t: float, v_start: float
) -> _Timing:
    """Step 3: the acceleration-limited pass sampled in time, then the S-curve boxes."""
    n1 = max(int(np.ceil(2.0 * float(a_t.max()) / j_t / DT_TABLE_S - 1e-9)), 1)
    n2 = max((n1 + 1) // 2, 1)
    v = _forward_backward(v_lim, ds, a_t, v_start)
    s = np.arange(v.size) * ds
    # (the floor is the speed reached from rest over one sample: a degenerate path stays finite)
    dt = 2.0 * ds / np.maximum(v[1:] + v[:-1], np.sqrt(ds * A_TANGENT_MIN_M_S2))
    t = np.concatenate([[0.0], np.cumsum(dt)])
    grid = np.arange(0.0, t[-1] + DT_TABLE_S, DT_TABLE_S)
    i = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, s.size - 2)
    tau = np.minimum(grid - t[i], dt[i])
    s_t = s[i] + v[i] * tau + 0.5 * ((v[i + 1] - v[i]) / dt[i]) * tau**2
    pad = n1 + n2 + 2
    front = float(v[0]) * DT_TABLE_S * np.arange(-pad, 0)
    s_t = np.concatenate([front, s_t, np.full(pad, s[-1])])
    for n in (n1, n2):
        s_t = np.convolve(s_t, np.full(n, 1.0 / n), mode="valid")
    k = int(np.argmax(s_t > 0.0))
    if v[0] > 0.0:
        # the zero crossing lies between samples k - 1 and k: shift the grid onto it
        frac = -s_t[k - 1] / (s_t[k] - s_t[k - 1])
        s_t = (1.0 - frac) * s_t[k - 2 : -1] + frac * s_t[k - 1 :]
        speed0 = (s_t[2] - s_t[0]) / (2.0 * DT_TABLE_S)
        accel0 = (s_t[2] - 2.0 * s_t[1] + s_t[0]) / DT_TABLE_S**2
        s_t = s_t[1:]
        s_t[0] = 0.0
    else:
        s_t = s_t[k - 1 :]
        speed0 = accel0 = 0.0
    moving = s_t < s[-1] - 1e-9
    last = int(np.flatnonzero(moving)[-1]) + 1 if moving.any() else 0
    s_t = np.clip(s_t[: last + 1], 0.0, s[-1])
    s_t[-1] = s[-1]
    return _Timing(s_t, float(speed0), float(accel0))


# ----------------------------------------------------------------------------- step 4


def _axis_ratio(acc: FloatArray, jerk: FloatArray, limits: ReferenceLimits) -> FloatArray:
    """Per row, ``max(sqrt(a / a_lim), (j / j_lim)^(1/3))`` over the axes (> 1: too much)."""
    a_lo, a_hi = limits.ref_acc_z_m_s2
    a_ratio = np.maximum.reduce(
        [
            np.abs(acc[:, 0]) / limits.ref_acc_xy_m_s2,
            np.abs(acc[:, 1]) / limits.ref_acc_xy_m_s2,
            acc[:, 2] / a_hi,
            acc[:, 2] / a_lo,
        ]
    )
    j_ratio = np.abs(jerk).max(axis=1) / limits.ref_jerk_m_s3
    out: FloatArray = np.maximum(np.sqrt(np.maximum(a_ratio, 0.0)), np.cbrt(j_ratio))
    return out


def _table_excess(
    table: FloatArray, s_t: FloatArray, s_count: int, ds: float, limits: ReferenceLimits
) -> FloatArray:
    """Per geometry sample, the factor the speed there must come down by: the time table's
    finite-difference 3-D speed over the cruise speed, and ``sqrt`` / cube root of its
    acceleration and jerk over their bounds, each row spread over the arc its stencil covers."""
    if table.shape[0] < 4:
        return np.ones(s_count)
    speed = np.linalg.norm(table[2:-1] - table[:-3], axis=1) / (2.0 * DT_TABLE_S)
    acc = (table[2:-1] - 2.0 * table[1:-2] + table[:-3]) / DT_TABLE_S**2
    jerk = (table[3:] - 3.0 * table[2:-1] + 3.0 * table[1:-2] - table[:-3]) / DT_TABLE_S**3
    ratio = np.maximum(
        _axis_ratio(acc, jerk, limits) / CHECK_SAFETY,
        speed / (limits.speed_m_s * (1.0 + SPEED_TOLERANCE)),
    )
    marks = np.ones(s_count)
    where = np.clip(np.rint(s_t[1:-2] / ds).astype(np.int64), 0, s_count - 1)
    np.maximum.at(marks, where, ratio)
    half = int(np.ceil(2.0 * float(np.diff(s_t).max(initial=0.0)) / ds)) + 1
    out: FloatArray = maximum_filter1d(marks, size=2 * half + 1, mode="nearest")
    return out


@dataclass(frozen=True, eq=False)
class _Pieces:
    """A piecewise quintic on the uniform knots ``k * h``, then at rest at its end: for
    ``k < count``, ``coeffs[k, m, c]`` multiplies ``x^m`` (``x = tau - k h``) in column ``c`` of
    ``(p, v, a, j)`` (12 columns); ``coeffs[count]`` is the end state at rest, for every later
    ``tau``."""

    h: float
    coeffs: FloatArray

    @classmethod
    def from_power(cls, h: float, power: FloatArray, end_m: FloatArray) -> _Pieces:
        """From ``power[k, m, axis]``, the position's coefficients of ``x^m`` on piece k, and the
        position held after the last piece."""
        coeffs = np.zeros((power.shape[0] + 1, 6, 12))
        coeffs[:-1, :, 0:3] = power
        coeffs[-1, 0, 0:3] = end_m
        for order in range(1, 4):
            m = np.arange(6 - order)
            factor = np.prod([m + o for o in range(1, order + 1)], axis=0)
            coeffs[:-1, : 6 - order, 3 * order : 3 * order + 3] = (
                power[:, order:, :] * factor[None, :, None]
            )
        return cls(h, coeffs)

    @property
    def count(self) -> int:
        """The number of quintic pieces (the rest after them not counted)."""
        return int(self.coeffs.shape[0] - 1)

    @property
    def duration_s(self) -> float:
        """The end of the last piece."""
        return float(self.h * self.count)

    def evaluate(self, tau: FloatArray) -> FloatArray:
        """``(M, 12)``: p, v, a, j at local times ``tau >= 0``."""
        k = np.minimum((tau * (1.0 / self.h)).astype(np.int64), self.count)
        powers = (tau - k * self.h)[:, None] ** _POWERS
        out: FloatArray = np.matmul(powers[:, None, :], self.coeffs[k])[:, 0, :]
        return out


def _power_of_spline(knots: FloatArray, spline: BSpline) -> FloatArray:
    """Power coefficients ``(n, 6, 3)`` of a quintic spline's pieces between the ``knots``
    (its Taylor coefficients at each left knot)."""
    left = knots[:-1]
    out: FloatArray = np.stack(
        [np.asarray(spline(left, m)) / factorial(m) for m in range(6)], axis=1
    )
    return out


def _piece_extremes(power: FloatArray, h: FloatArray | float) -> FloatArray:
    """``(..., 3, 3)``: the largest and smallest acceleration and the largest |jerk| per axis of
    each piece (``power[..., 6, 3]`` on ``[0, h]``), exact: on a piece the jerk is a quadratic
    (extreme at an end or its vertex) and the acceleration a cubic (extreme at an end or a root
    of the jerk)."""
    c2, c3, c4, c5 = (power[..., m, :] for m in (2, 3, 4, 5))
    end = np.asarray(h, dtype=np.float64)[..., None]

    def jerk_at(x: FloatArray) -> FloatArray:
        out: FloatArray = 6.0 * c3 + (24.0 * c4 + 60.0 * c5 * x) * x
        return out

    def acc_at(x: FloatArray) -> FloatArray:
        out: FloatArray = 2.0 * c2 + (6.0 * c3 + (12.0 * c4 + 20.0 * c5 * x) * x) * x
        return out

    inverse = 1.0 / np.where(np.abs(c5) > TINY, 120.0 * c5, TINY)
    centre = -24.0 * c4 * inverse
    disc = np.sqrt(np.maximum((24.0 * c4) ** 2 - 1440.0 * c5 * c3, 0.0)) * inverse
    vertex = np.minimum(np.maximum(centre, 0.0), end)
    root_a = np.minimum(np.maximum(centre - disc, 0.0), end)
    root_b = np.minimum(np.maximum(centre + disc, 0.0), end)
    acc = [2.0 * c2, acc_at(end), acc_at(root_a), acc_at(root_b)]
    jerk = np.maximum(np.maximum(np.abs(6.0 * c3), np.abs(jerk_at(end))), np.abs(jerk_at(vertex)))
    return np.stack([np.maximum.reduce(acc), np.minimum.reduce(acc), jerk], axis=-2)


def _extreme_ratio(extremes: FloatArray, limits: ReferenceLimits) -> FloatArray:
    """``max(sqrt(a / a_lim), (j / j_lim)^(1/3))`` over the axes of ``_piece_extremes``."""
    a_lo, a_hi = limits.ref_acc_z_m_s2
    a_xy = limits.ref_acc_xy_m_s2
    ratio_a = np.maximum.reduce(
        [
            np.abs(extremes[..., 0:2, 0:2]).max(axis=(-2, -1)) / a_xy,
            extremes[..., 0, 2] / a_hi,
            extremes[..., 1, 2] / a_lo,
        ]
    )
    jerk = extremes[..., 2, :].max(axis=-1) / limits.ref_jerk_m_s3
    out: FloatArray = np.maximum(np.sqrt(np.maximum(ratio_a, 0.0)), np.cbrt(jerk))
    return out


_BINOMIAL = np.array([[comb(k, m) for k in range(6)] for m in range(6)], dtype=np.float64)
_EXPONENT = np.clip(np.arange(6)[None, :] - np.arange(6)[:, None], 0, None)


def _shifted(coeffs: FloatArray, t_left: FloatArray) -> FloatArray:
    """Polynomials ``sum_k c_k tau^k`` (``coeffs[..., 6, 3]``) re-expanded about each of the
    ``t_left`` ``(n,)``: ``(..., n, 6, 3)``, ``c'_m = sum_{k >= m} C(k, m) c_k t^(k - m)``."""
    shift = _BINOMIAL * t_left[:, None, None] ** _EXPONENT  # (n, m, k), zero below k = m
    out: FloatArray = np.matmul(shift, coeffs[..., None, :, :])
    return out


# ----------------------------------------------------------------------------- the reference


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A time-parameterised reference, world ENU, absolute time ``t_s``.

    Before ``t0_s`` it is its state at ``t0_s``; after ``t_end_s`` it holds the goal at rest.
    """

    t0_s: float
    duration_s: float
    pieces: _Pieces
    """Local time ``t - t0_s`` -> p, v, a, j (quintic pieces, the replan blend included)."""
    goal: FloatArray
    blend_s: float
    """How long the replan blend ``e(tau)`` lasts (0 without one)."""
    planned_xy: FloatArray
    """``(N, 2)`` the planned polyline the corridor refers to."""
    terrain: Terrain
    clearance_m: float
    time_stretch: float
    """The uniform stretch of step 4 (1.0 when the local corrections sufficed)."""
    floor_times_s: FloatArray
    floor_table_m: FloatArray
    """The floor under the reference at the knots (local time): its linear interpolation between
    two knots never falls below the floor of any point of the reference between them."""
    floor_bound_m: float

    @property
    def t_end_s(self) -> float:
        """The time the reference reaches the goal at rest."""
        return self.t0_s + self.duration_s

    @property
    def goal_m(self) -> FloatArray:
        """The reference's final position (the goal at the smoothed height)."""
        return self.goal.copy()

    def sample_many(self, t_s: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """``(p, v, a, j)``, each ``(M, 3)``, at the times ``t_s`` (one table lookup)."""
        tau = np.maximum(np.asarray(t_s, dtype=np.float64).reshape(-1) - self.t0_s, 0.0)
        out = self.pieces.evaluate(tau)
        return out[:, 0:3], out[:, 3:6], out[:, 6:9], out[:, 9:12]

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
        ts: FloatArray = t0_s + dt_s * np.arange(horizon + 1, dtype=np.float64)
        p, v, a, _ = self.sample_many(ts)
        return ReferenceWindow(
            t0_s=t0_s,
            dt_s=dt_s,
            position_m=p,
            velocity_m_s=v,
            acceleration_m_s2=a,
            floor_z_m=self._floor_at(ts, p, tracking_bound_m),
        )

    def _floor_at(self, ts: FloatArray, p: FloatArray, tracking_bound_m: float) -> FloatArray:
        if tracking_bound_m > self.floor_bound_m:
            return self.floor_z_m(p[:, 0], p[:, 1], tracking_bound_m)
        out: FloatArray = np.interp(ts - self.t0_s, self.floor_times_s, self.floor_table_m)
        return out

    def path_deviation_m(self, xy_m: FloatArray) -> FloatArray:
        """Horizontal distance of points ``(2,)`` or ``(M, 2)`` from the planned polyline."""
        return polyline_distance_m(self.planned_xy, xy_m)


def polyline_distance_m(polyline: FloatArray, xy_m: FloatArray) -> FloatArray:
    """Distance of each point to the nearest segment ``a + u (b - a)``, ``u = clip(.., 0, 1)``.

    Exact and vectorised: up to ``DIRECT_PAIRS`` point-segment pairs, every pair; beyond, each
    point is measured against the ``NEAR_SEGMENTS`` segments with the nearest midpoints (k-d
    tree); a segment further out is at least ``d_K - L_max / 2`` away, so the points where that
    does not settle it are measured against every segment.
    """
    pts = np.asarray(xy_m, dtype=np.float64)
    flat = pts.reshape(-1, 2)
    line = np.asarray(polyline, dtype=np.float64)
    a = line[:-1] if line.shape[0] > 1 else line
    b = line[1:] if line.shape[0] > 1 else line
    if a.shape[0] <= NEAR_SEGMENTS or a.shape[0] * flat.shape[0] <= DIRECT_PAIRS:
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


# ----------------------------------------------------------------------------- replan blend


def _blend_coeffs(e0: FloatArray, v0: FloatArray, a0: FloatArray, T: FloatArray) -> FloatArray:
    """Quintics ``e`` with ``(e, e', e'')(0) = (e0, v0, a0)`` and ``(e, e', e'')(T) = 0``:
    ``(K, 6, 3)`` power coefficients, one set per duration in ``T`` ``(K,)``."""
    t = T[:, None]
    c3 = (-20 * e0 - 12 * v0 * t - 3 * a0 * t**2) / (2 * t**3)
    c4 = (30 * e0 + 16 * v0 * t + 3 * a0 * t**2) / (2 * t**4)
    c5 = (-12 * e0 - 6 * v0 * t - a0 * t**2) / (2 * t**5)
    base = np.broadcast_to(np.stack([e0, v0, a0 / 2]), (T.size, 3, 3))
    return np.concatenate([base, np.stack([c3, c4, c5], axis=1)], axis=1)


def _initial_ratio(a0: FloatArray, limits: ReferenceLimits) -> float:
    """``sqrt(a / a_lim)`` of the replan's initial acceleration (a blend can do no better)."""
    a_lo, a_hi = limits.ref_acc_z_m_s2
    ratio = max(float(np.abs(a0[:2]).max()) / limits.ref_acc_xy_m_s2, a0[2] / a_hi, a0[2] / a_lo)
    return float(np.sqrt(max(ratio, 0.0)))


def _blend(
    power: FloatArray,
    extremes: FloatArray,
    h: float,
    goal: FloatArray,
    initial: tuple[FloatArray, FloatArray, FloatArray],
    limits: ReferenceLimits,
) -> tuple[FloatArray, float]:
    """The pieces ``power`` (knot spacing ``h``, per-piece ``extremes``) with the replan blend
    added, and its duration ``T_b``: the shortest of ``BLEND_MIN_S * BLEND_GROWTH^k`` (rounded
    up to the knots) whose sum with the base keeps the limits, checked exactly on the folded
    pieces (``e`` re-expanded about each knot), one after the other from the first candidate
    that can keep them (its correction alone exceeds them by no more than the base's largest
    values over the same span). When none does, the shortest within ``BLEND_SLACK`` of them,
    else the one that exceeds them least."""
    p0, v0, a0 = (np.asarray(x, dtype=np.float64).reshape(3) for x in initial)
    e0, ev0, ea0 = p0 - power[0, 0], v0 - power[0, 1], a0 - 2.0 * power[0, 2]
    pieces_count = power.shape[0]
    counts = np.unique(np.ceil(BLEND_MIN_S * BLEND_GROWTH ** np.arange(BLEND_TRIES) / h - 1e-9))
    counts = counts.astype(np.int64)
    if counts[-1] > pieces_count:
        rest = np.zeros((counts[-1] - pieces_count, 6, 3))
        rest[:, 0, :] = goal
        power = np.concatenate([power, rest])
        extremes = np.concatenate([extremes, np.zeros((counts[-1] - pieces_count, 3, 3))])
    allowed = max(1.0, _initial_ratio(a0, limits)) * (1.0 + 1e-9)
    a_xy = limits.ref_acc_xy_m_s2 * allowed**2
    a_lo, a_hi = (a * allowed**2 for a in limits.ref_acc_z_m_s2)
    jerk = limits.ref_jerk_m_s3 * allowed**3
    hi = np.maximum.accumulate(extremes[:, 0], axis=0)[counts - 1]
    lo = np.minimum.accumulate(extremes[:, 1], axis=0)[counts - 1]
    j_base = np.maximum.accumulate(extremes[:, 2], axis=0)[counts - 1]
    coeffs = _blend_coeffs(e0, ev0, ea0, counts * h)
    corr = _piece_extremes(coeffs, counts * h)
    base_xy = np.maximum(np.abs(hi[:, :2]), np.abs(lo[:, :2]))
    possible = (
        (np.maximum(np.abs(corr[:, 0, :2]), np.abs(corr[:, 1, :2])) <= a_xy + base_xy).all(axis=1)
        & (corr[:, 0, 2] <= a_hi - lo[:, 2])
        & (corr[:, 1, 2] >= a_lo - hi[:, 2])
        & (corr[:, 2] <= jerk + j_base).all(axis=1)
    )

    def ratio(k: int) -> tuple[float, FloatArray]:
        n = int(counts[k])
        trial = power[:n] + _shifted(coeffs[k], np.arange(n, dtype=np.float64) * h)
        return float(_extreme_ratio(_piece_extremes(trial, h), limits).max()), trial

    # Candidates in order of length from the first that can keep the limits; the first within
    # them is taken, or one within BLEND_SLACK of them that is at most half as long (the ratio
    # is not monotone in the length, and a long blend, gentle in acceleration, carries the
    # velocity error for tens of seconds: metres off the path and through the floor; seen:
    # 46.6 s and 85 m below the ground). None within the slack: the one that exceeds it least.
    first = int(np.argmax(possible)) if possible.any() else 0
    tried: dict[int, tuple[float, FloatArray]] = {}
    high = -1
    for k in range(first, counts.size):
        tried[k] = ratio(k)
        if tried[k][0] <= allowed:
            high = k
            break
    near = [k for k in sorted(tried) if tried[k][0] <= allowed * BLEND_SLACK]
    if near and (high < 0 or counts[near[0]] * 2 <= counts[high]):
        high = near[0]
    elif high < 0:
        high = min(tried, key=lambda k: tried[k][0])
    blended = tried[high][1]
    n_blend = int(counts[high])
    power = power.copy()
    power[:n_blend] = blended
    return power[: max(n_blend, pieces_count)], n_blend * h


def _floor_table(
    pieces: _Pieces,
    s_knots: FloatArray,
    s_grid: FloatArray,
    floor_s: FloatArray,
    blend_s: float,
    exact_floor: Callable[[FloatArray, float], FloatArray],
    bound_m: float,
) -> FloatArray:
    """The floor at the knots, such that its linear interpolation bounds the floor of every
    point of the reference between two knots.

    On the curve the floor between samples is at most the linear interpolation ``F(s)`` of the
    samples ``floor_s`` (their search radius is grown by the spacing), so over the knot interval
    ``[s_k, s_k+1]`` it is at most ``M_k = max(F(s_k), F(s_k+1), floor_s inside)``; knot k takes
    ``max(M_k-1, M_k)``. During the blend (off the curve) it is exact at the knot with the radius
    grown by the largest step between knots.
    """
    inner = np.searchsorted(s_grid, s_knots, side="right")
    ends = np.interp(s_knots, s_grid, floor_s)
    padded = np.append(floor_s, -np.inf)
    within = np.maximum.reduceat(padded, np.minimum(inner, floor_s.size))[:-1]
    within = np.where(inner[1:] > inner[:-1], within, -np.inf)
    interval = np.maximum(np.maximum(ends[:-1], ends[1:]), within)
    table = np.concatenate([[interval[0]], np.maximum(interval[:-1], interval[1:]), [interval[-1]]])
    n_blend = round(blend_s / pieces.h)
    if n_blend > 0:
        p = pieces.evaluate(np.arange(n_blend + 2, dtype=np.float64) * pieces.h)
        step = float(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1).max(initial=0.0))
        exact = exact_floor(p[:-1], bound_m + step)
        table[:n_blend] = exact[:n_blend]
        table[n_blend] = max(float(table[n_blend]), float(exact[n_blend]))
    return table


# ----------------------------------------------------------------------------- the build


def _extended_back(
    polyline: FloatArray, initial: tuple[FloatArray, FloatArray, FloatArray] | None
) -> FloatArray:
    """The polyline the geometry is built on: extended backwards along its first segment to the
    foot of a replan's start when that lies behind the path's start."""
    if initial is None:
        return polyline
    p0 = np.asarray(initial[0], dtype=np.float64).reshape(3)[:2]
    direction = polyline[1] - polyline[0]
    direction = direction / np.hypot(*direction)
    along = float((p0 - polyline[0]) @ direction)
    if along >= -DS_M:
        return polyline
    return np.vstack([polyline[0] + along * direction, polyline])


def _start_state(
    xy: FloatArray,
    s: FloatArray,
    d1: FloatArray,
    v_lim: FloatArray,
    initial: tuple[FloatArray, FloatArray, FloatArray],
) -> tuple[int, float]:
    """The sample of the curve nearest the replan's start (within its first metres) and the
    speed of the initial velocity along the curve there, ``v0 . c' / |c'|^2``, within
    ``[0, v_lim]``."""
    p0 = np.asarray(initial[0], dtype=np.float64).reshape(3)
    v0 = np.asarray(initial[1], dtype=np.float64).reshape(3)
    reach = int(np.searchsorted(s, SEARCH_START_M + float(np.hypot(*(xy[0] - p0[:2])))))
    head = xy[: max(reach, 1)]
    nearest = int(np.argmin(np.hypot(head[:, 0] - p0[0], head[:, 1] - p0[1])))
    first = max(min(nearest, s.size - 3), 0)
    tangent = d1[first]
    speed = float(v0 @ tangent) / float(tangent @ tangent)
    return first, float(np.clip(speed, 0.0, v_lim[first]))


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
    """The reference for ``path`` (module docstring: steps 1-4 and the replan blend)."""
    planned_xy = np.asarray(path.waypoints_m, dtype=np.float64)[:, :2]
    if planned_xy.ndim != 2 or planned_xy.shape[0] < 1 or not np.isfinite(planned_xy).all():
        raise InputError("reference: the path needs at least one finite waypoint")
    if initial is not None and not all(np.isfinite(np.asarray(x)).all() for x in initial):
        raise InputError("reference: the initial state must be finite")
    keep = np.concatenate([[True], np.hypot(*np.diff(planned_xy, axis=0).T) > 1e-9])
    planned_xy = planned_xy[keep]
    if planned_xy.shape[0] == 1:
        planned_xy = np.vstack([planned_xy, planned_xy[0] + np.array([DS_M, 0.0])])
    # steps 1 and 2: the geometry c(s) = (x, y, z), s the horizontal arc length
    xy = _smooth_xy(_extended_back(planned_xy, initial), limits, no_fly, blocks)
    ds = float(np.hypot(*np.diff(xy, axis=0).T).sum()) / (xy.shape[0] - 1)
    s = np.arange(xy.shape[0]) * ds
    radius = limits.tracking_bound_m + ds + FLOOR_EPS_M
    floor = terrain.max_height_within(xy[:, 0], xy[:, 1], radius) + clearance_m
    z = _vertical_envelope(floor, ds, limits) + Z_MARGIN_M
    geometry = make_interp_spline(s, np.column_stack([xy, z]), k=3, axis=0)
    d1, d2, d3 = (np.asarray(geometry(s, nu), dtype=np.float64) for nu in (1, 2, 3))
    # step 3, corrected by step 4's finite differences
    v_lim = _speed_limits(d1, d2, d3, limits)
    a_t = _tangential_acceleration(d1, d2, v_lim, limits)
    first, v_start = 0, 0.0
    if initial is not None:
        first, v_start = _start_state(xy, s, d1, v_lim, initial)
    v_lim, a_t = v_lim[first:], a_t[first:]
    j_t = J_TANGENT_SHARE * limits.ref_jerk_m_s3
    for _ in range(CHECK_ROUNDS):
        timing = _timing_law(ds, v_lim, a_t, j_t, v_start)
        table = np.asarray(geometry(s[first] + timing.s_m), dtype=np.float64)
        excess = _table_excess(table, timing.s_m, v_lim.size, ds, limits)
        if excess.max() <= 1.0:
            break
        excess = np.where(excess > 1.0, excess * (1.0 + CORRECTION_MARGIN), 1.0)
        v_lim = v_lim / excess
        a_t = np.maximum(a_t / excess**2, A_TANGENT_MIN_M_S2)
    # step 4: the quintic time table as pieces
    knots: FloatArray = np.arange(table.shape[0], dtype=np.float64) * DT_TABLE_S
    c2 = np.asarray(geometry(s[first], 2), dtype=np.float64)
    start_v = d1[first] * timing.speed0_m_s
    start_a = c2 * timing.speed0_m_s**2 + d1[first] * timing.accel0_m_s2
    zero = np.zeros(3)
    bc = ([(1, start_v), (2, start_a)], [(1, zero), (2, zero)])
    power = _power_of_spline(knots, make_interp_spline(knots, table, k=5, bc_type=bc, axis=0))
    h = DT_TABLE_S
    extremes = _piece_extremes(power, h)
    stretch = max(1.0, float(_extreme_ratio(extremes, limits).max()))
    if stretch > 1.0:
        power = power * (stretch ** -np.arange(6.0))[None, :, None]
        extremes = extremes * (stretch ** -np.array([2.0, 2.0, 3.0]))[None, :, None]
        h *= stretch
    goal = table[-1].copy()
    blend_s = 0.0
    if initial is not None:
        power, blend_s = _blend(power, extremes, h, goal, initial, limits)
    pieces = _Pieces.from_power(h, power, goal)
    count = pieces.count + 1
    s_knots = np.concatenate([timing.s_m, np.full(count, timing.s_m[-1])])[:count]
    floor_table = _floor_table(
        pieces,
        s_knots,
        s[first:] - s[first],
        floor[first:],
        blend_s,
        lambda p, r: terrain.max_height_within(p[:, 0], p[:, 1], r) + clearance_m,
        limits.tracking_bound_m,
    )
    return Trajectory(
        t0_s=t0_s,
        duration_s=pieces.duration_s,
        pieces=pieces,
        goal=goal,
        blend_s=blend_s,
        planned_xy=planned_xy,
        terrain=terrain,
        clearance_m=clearance_m,
        time_stretch=stretch,
        floor_times_s=np.arange(count, dtype=np.float64) * pieces.h,
        floor_table_m=floor_table,
        floor_bound_m=limits.tracking_bound_m,
    )
