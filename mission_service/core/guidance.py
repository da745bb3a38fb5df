"""2-D path-following guidance of thesis chapter 4 (Fig. 4.1): virtual target point (VTP) and the
nonlinear guidance law (NLGL) of Park, Deyst & How, and a reference source for the MPC.

Paths are given in the horizontal plane (world ENU x, y). Each path type offers the same small
interface (:class:`Path2D`): the closest point, the point at a path coordinate ``s_m``
(arclength along the direction of travel), the intersections with a circle, and the signed
advance between two path coordinates. Types: :class:`StraightLine`, :class:`LoiterOrbit`,
:class:`Polyline` (a planned path) and :func:`sine_wave` (a sampled :class:`Polyline`).

Laws (each gives a target point on the path):

- :class:`Vtp` (section 4.1): with ``c`` the closest path point and ``d = |p - c|`` the
  cross-track distance, the target is the path point ``ell = max(d / tan(gamma), ell_min)``
  ahead of ``c`` along the path. On a straight line the line of sight p -> target then meets the
  path at the angle ``gamma`` (the thesis's pi/6, pi/4, pi/3; Fig. 4.2-4.3) whenever
  ``d / tan(gamma) >= ell_min``; ``ell_min`` keeps a vehicle on the path moving forward.
- :class:`Nlgl` (Fig. 4.1): the circle of radius ``L`` around the vehicle cuts the path at
  ``q``, ``q1``...; the target is the cut farthest ahead along the direction of travel. With no
  cut (the vehicle farther than ``L`` from the path) the target is the closest point; with cuts
  only behind (the end of a polyline lies inside the circle) it is the point ``L`` past the
  closest one (the end).

Both steer by Park's lateral acceleration ``a = 2 V^2 sin(eta) / L1`` (Park, Deyst & How 2004,
eq. 1), ``eta`` the signed angle from the velocity to the line of sight, ``L1`` the distance to
the target (``L`` for the NLGL when the circle cuts the path); positive turns left.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from mission_service.types import FloatArray

_TINY_M = 1e-9
"""Below this a distance or speed is zero (no direction)."""


def _vec2(value: ArrayLike, name: str) -> FloatArray:
    out = np.asarray(value, dtype=np.float64).reshape(-1)
    if out.shape != (2,) or not np.all(np.isfinite(out)):
        raise ValueError(f"{name} must be a finite 2-vector, got {value!r}")
    return out


def _unit(v: FloatArray) -> FloatArray:
    return np.asarray(v / np.hypot(v[0], v[1]), dtype=np.float64)


@dataclass(frozen=True, eq=False)
class PathPoint:
    """A point of a path: position, unit tangent along the direction of travel, coordinate."""

    point_m: FloatArray
    tangent: FloatArray
    s_m: float


class Path2D(Protocol):
    """What the guidance laws need of a path."""

    def closest(self, position_m: FloatArray) -> PathPoint:
        """The path point nearest ``position_m``."""
        ...

    def point_at(self, s_m: float) -> PathPoint:
        """The path point at coordinate ``s_m`` (clamped to the ends of a finite path)."""
        ...

    def circle_intersections(self, centre_m: FloatArray, radius_m: float) -> tuple[PathPoint, ...]:
        """Every point where the circle ``|q - centre| = radius`` cuts the path."""
        ...

    def advance_m(self, from_s_m: float, to_s_m: float) -> float:
        """Signed distance along the direction of travel from ``from_s_m`` to ``to_s_m``."""
        ...


@dataclass(frozen=True, eq=False)
class StraightLine:
    """The infinite line ``q(s) = point + s u``, travelled along ``u = direction / |direction|``."""

    point_m: FloatArray
    direction: FloatArray

    def __post_init__(self) -> None:
        point = _vec2(self.point_m, "line point")
        direction = _vec2(self.direction, "line direction")
        if np.hypot(direction[0], direction[1]) < _TINY_M:
            raise ValueError("line direction must not be zero")
        object.__setattr__(self, "point_m", point)
        object.__setattr__(self, "direction", _unit(direction))

    def point_at(self, s_m: float) -> PathPoint:
        """``q(s) = point + s u``."""
        return PathPoint(self.point_m + s_m * self.direction, self.direction, float(s_m))

    def closest(self, position_m: FloatArray) -> PathPoint:
        """The projection: ``s = (p - point) . u``."""
        return self.point_at(float(np.dot(position_m - self.point_m, self.direction)))

    def circle_intersections(self, centre_m: FloatArray, radius_m: float) -> tuple[PathPoint, ...]:
        """Roots of ``|point + s u - c|^2 = r^2``: ``s = -b +- sqrt(b^2 - (|point - c|^2 - r^2))``,
        ``b = u . (point - c)``, in increasing ``s``."""
        rel = self.point_m - centre_m
        b = float(np.dot(self.direction, rel))
        disc = b * b - (float(np.dot(rel, rel)) - radius_m * radius_m)
        if disc < 0:
            return ()
        root = math.sqrt(disc)
        return (self.point_at(-b - root), self.point_at(-b + root))

    def advance_m(self, from_s_m: float, to_s_m: float) -> float:
        """``to - from``."""
        return to_s_m - from_s_m


@dataclass(frozen=True, eq=False)
class LoiterOrbit:
    """A circle of ``radius_m`` about ``centre_m``, flown counter-clockwise unless ``clockwise``.

    ``s`` is arclength from the east point: ``phi(s) = sigma s / R`` with ``sigma = +1`` (ccw) or
    ``-1`` (cw), ``q(s) = centre + R (cos phi, sin phi)``, ``s`` in ``[0, 2 pi R)``.
    """

    centre_m: FloatArray
    radius_m: float
    clockwise: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre_m", _vec2(self.centre_m, "orbit centre"))
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise ValueError(f"orbit radius must be positive, got {self.radius_m}")

    @property
    def _sigma(self) -> float:
        return -1.0 if self.clockwise else 1.0

    def point_at(self, s_m: float) -> PathPoint:
        """``q(s)`` and the tangent ``sigma (-sin phi, cos phi)``."""
        s = float(s_m) % (2 * math.pi * self.radius_m)
        phi = self._sigma * s / self.radius_m
        radial = np.array([math.cos(phi), math.sin(phi)])
        tangent = self._sigma * np.array([-radial[1], radial[0]])
        return PathPoint(self.centre_m + self.radius_m * radial, tangent, s)

    def _s_of(self, point_m: FloatArray) -> float:
        rel = point_m - self.centre_m
        return self._sigma * math.atan2(rel[1], rel[0]) * self.radius_m

    def closest(self, position_m: FloatArray) -> PathPoint:
        """The radial projection (the east point for the centre itself)."""
        return self.point_at(self._s_of(position_m))

    def circle_intersections(self, centre_m: FloatArray, radius_m: float) -> tuple[PathPoint, ...]:
        """Circle-circle: with ``d`` the centres' distance the cuts lie
        ``a = (R^2 - r^2 + d^2) / (2 d)`` along the centre line and ``+- sqrt(R^2 - a^2)`` across
        it (none if concentric)."""
        rel = centre_m - self.centre_m
        d = math.hypot(rel[0], rel[1])
        R = self.radius_m
        if d < _TINY_M or d > R + radius_m or d < abs(R - radius_m):
            return ()
        a = (R * R - radius_m * radius_m + d * d) / (2 * d)
        h = math.sqrt(max(R * R - a * a, 0.0))
        e = rel / d
        n = np.array([-e[1], e[0]])
        base = self.centre_m + a * e
        return tuple(self.point_at(self._s_of(base + k * h * n)) for k in (-1.0, 1.0))

    def advance_m(self, from_s_m: float, to_s_m: float) -> float:
        """``to - from`` wrapped into ``(-pi R, pi R]``."""
        period = 2 * math.pi * self.radius_m
        return float(period / 2 - (period / 2 - (to_s_m - from_s_m)) % period)


@dataclass(frozen=True, eq=False)
class Polyline:
    """A planned path: ``(N, 2)`` points, travelled from the first to the last; ``s`` is arclength.

    Consecutive duplicate points are dropped; at least two distinct points are needed.
    """

    points_m: FloatArray
    _lengths_m: FloatArray = field(init=False, repr=False)
    _cumulative_m: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        pts = np.asarray(self.points_m, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or not np.all(np.isfinite(pts)):
            raise ValueError(f"polyline points must be a finite (N, 2) array, got {pts.shape}")
        steps = np.hypot(*np.diff(pts, axis=0).T) if len(pts) > 1 else np.zeros(0)
        keep = np.concatenate([[True], steps > _TINY_M])
        pts = np.ascontiguousarray(pts[keep])
        if len(pts) < 2:
            raise ValueError("polyline needs at least two distinct points")
        lengths = np.hypot(*np.diff(pts, axis=0).T)
        for array in (pts, lengths):
            array.setflags(write=False)
        object.__setattr__(self, "points_m", pts)
        object.__setattr__(self, "_lengths_m", lengths)
        object.__setattr__(self, "_cumulative_m", np.concatenate([[0.0], np.cumsum(lengths)]))

    @property
    def length_m(self) -> float:
        """Total arclength."""
        return float(self._cumulative_m[-1])

    def _on_segment(self, i: int, t: float) -> PathPoint:
        a, b = self.points_m[i], self.points_m[i + 1]
        s = float(self._cumulative_m[i] + t * self._lengths_m[i])
        return PathPoint(a + t * (b - a), (b - a) / self._lengths_m[i], s)

    def point_at(self, s_m: float) -> PathPoint:
        """Clamped to ``[0, length]``; a vertex belongs to the segment after it."""
        s = min(max(float(s_m), 0.0), self.length_m)
        i = int(np.searchsorted(self._cumulative_m, s, side="right")) - 1
        i = min(max(i, 0), len(self._lengths_m) - 1)
        return self._on_segment(i, (s - self._cumulative_m[i]) / self._lengths_m[i])

    def closest(self, position_m: FloatArray) -> PathPoint:
        """Per segment ``t = clip((p - a) . (b - a) / |b - a|^2, 0, 1)``; the nearest wins (the
        first on a tie)."""
        a = self.points_m[:-1]
        ab = self.points_m[1:] - a
        t = np.clip(np.einsum("ij,ij->i", position_m - a, ab) / self._lengths_m**2, 0.0, 1.0)
        dist = np.hypot(*(a + t[:, None] * ab - position_m).T)
        i = int(np.argmin(dist))
        return self._on_segment(i, float(t[i]))

    def circle_intersections(self, centre_m: FloatArray, radius_m: float) -> tuple[PathPoint, ...]:
        """Per segment the roots ``t`` in ``[0, 1]`` of ``|a + t (b - a) - c|^2 = r^2``."""
        a = self.points_m[:-1]
        ab = self.points_m[1:] - a
        rel = a - centre_m
        qa = self._lengths_m**2
        qb = np.einsum("ij,ij->i", ab, rel)
        qc = np.einsum("ij,ij->i", rel, rel) - radius_m * radius_m
        disc = qb * qb - qa * qc
        hits: list[PathPoint] = []
        for i in np.flatnonzero(disc >= 0):
            root = math.sqrt(float(disc[i]))
            for t in sorted({(-qb[i] - root) / qa[i], (-qb[i] + root) / qa[i]}):
                if 0.0 <= t <= 1.0:
                    hits.append(self._on_segment(int(i), float(t)))
        return tuple(hits)

    def advance_m(self, from_s_m: float, to_s_m: float) -> float:
        """``to - from``."""
        return to_s_m - from_s_m


def sine_wave(
    origin_m: ArrayLike,
    heading_rad: float,
    amplitude_m: float,
    wavelength_m: float,
    length_m: float,
    *,
    samples_per_wavelength: int = 256,
) -> Polyline:
    """``q(t) = origin + t u + A sin(2 pi t / lambda) n`` for ``t`` in ``[0, length]`` (``u`` the
    axis at ``heading_rad`` from east, ``n`` its left normal), as a polyline.

    With ``h = lambda / samples`` the chords stay within ``A (2 pi / lambda)^2 h^2 / 8`` of the
    curve (2.3e-4 m for A = 3 m, lambda = 30 m and the default 256 samples).
    """
    if not (amplitude_m >= 0 and wavelength_m > 0 and length_m > 0 and samples_per_wavelength > 1):
        raise ValueError("sine wave needs amplitude >= 0, wavelength, length and samples > 0")
    origin = _vec2(origin_m, "sine origin")
    count = max(2, math.ceil(length_m / wavelength_m * samples_per_wavelength) + 1)
    t = np.linspace(0.0, length_m, count)
    u = np.array([math.cos(heading_rad), math.sin(heading_rad)])
    n = np.array([-u[1], u[0]])
    offset = amplitude_m * np.sin(2 * math.pi * t / wavelength_m)
    return Polyline(origin + t[:, None] * u + offset[:, None] * n)


@dataclass(frozen=True)
class Vtp:
    """Virtual target point: ``ell = max(d / tan(gamma), min_lookahead_m)`` ahead of the closest
    point, along the path (so the target stays on a curved path too)."""

    gamma_rad: float = math.pi / 4
    min_lookahead_m: float = 2.0

    def __post_init__(self) -> None:
        if not 0 < self.gamma_rad < math.pi / 2:
            raise ValueError(f"VTP gamma must lie in (0, pi/2), got {self.gamma_rad}")
        if not self.min_lookahead_m > 0:
            raise ValueError("VTP min_lookahead_m must be positive")

    def target(self, path: Path2D, position_m: FloatArray) -> PathPoint:
        """The virtual target point for a vehicle at ``position_m``."""
        closest = path.closest(position_m)
        d = float(np.hypot(*(position_m - closest.point_m)))
        ell = max(d / math.tan(self.gamma_rad), self.min_lookahead_m)
        return path.point_at(closest.s_m + ell)


@dataclass(frozen=True)
class Nlgl:
    """Nonlinear guidance law: the forward cut of the circle of radius ``lookahead_m`` (``L``)."""

    lookahead_m: float = 3.0

    def __post_init__(self) -> None:
        if not self.lookahead_m > 0:
            raise ValueError("NLGL lookahead_m must be positive")

    def target(self, path: Path2D, position_m: FloatArray) -> PathPoint:
        """The cut with the largest advance from the closest point (see the module docstring)."""
        closest = path.closest(position_m)
        cuts = path.circle_intersections(position_m, self.lookahead_m)
        if not cuts:
            return closest
        best = max(cuts, key=lambda q: path.advance_m(closest.s_m, q.s_m))
        if path.advance_m(closest.s_m, best.s_m) >= 0:
            return best
        return path.point_at(closest.s_m + self.lookahead_m)


GuidanceLaw = Vtp | Nlgl


@dataclass(frozen=True, eq=False)
class GuidanceCommand:
    """One guidance evaluation: the target, the signed cross-track error (+ left of the path)
    and the lateral acceleration command (+ left)."""

    target: PathPoint
    cross_track_m: float
    lateral_accel_m_s2: float


def cross_track_m(path: Path2D, position_m: ArrayLike) -> float:
    """Signed distance to the closest path point: ``t x (p - c)``, positive left of travel."""
    p = _vec2(position_m, "position")
    c = path.closest(p)
    rel = p - c.point_m
    return float(c.tangent[0] * rel[1] - c.tangent[1] * rel[0])


def lateral_acceleration_m_s2(
    target_m: ArrayLike, position_m: ArrayLike, velocity_m_s: ArrayLike, speed_m_s: float
) -> float:
    """``a = 2 V^2 sin(eta) / L1`` (Park et al. eq. 1); 0 with no line of sight or velocity.

    ``eta = atan2(v x los, v . los)`` is the signed angle from the velocity to the line of sight
    ``los = target - p`` and ``L1 = |los|``. The commanded circle is tangent to the velocity and
    passes through the target: ``a = V^2 / R`` for a target on such a circle of radius ``R``.
    The law holds for ``|eta| <= pi/2``; a target behind gets the full turn ``2 V^2 / L1`` toward
    its side (left when exactly behind), where ``sin(eta)`` would fade to 0 and never turn.
    """
    los = _vec2(target_m, "target") - _vec2(position_m, "position")
    v = _vec2(velocity_m_s, "velocity")
    l1 = math.hypot(los[0], los[1])
    if l1 < _TINY_M or math.hypot(v[0], v[1]) < _TINY_M:
        return 0.0
    eta = math.atan2(v[0] * los[1] - v[1] * los[0], v[0] * los[0] + v[1] * los[1])
    turn = math.sin(eta) if abs(eta) <= math.pi / 2 else math.copysign(1.0, eta)
    return 2.0 * speed_m_s * speed_m_s * turn / l1


def guidance_command(
    law: GuidanceLaw,
    path: Path2D,
    position_m: ArrayLike,
    velocity_m_s: ArrayLike,
    speed_m_s: float,
) -> GuidanceCommand:
    """Evaluate ``law`` for a vehicle at ``position_m`` moving with ``velocity_m_s``."""
    p = _vec2(position_m, "position")
    target = law.target(path, p)
    return GuidanceCommand(
        target=target,
        cross_track_m=cross_track_m(path, p),
        lateral_accel_m_s2=lateral_acceleration_m_s2(target.point_m, p, velocity_m_s, speed_m_s),
    )


def guidance_reference(
    law: GuidanceLaw,
    path: Path2D,
    position_m: ArrayLike,
    velocity_m_s: ArrayLike,
    speed_m_s: float,
    dt_s: float,
    horizon: int,
) -> tuple[FloatArray, FloatArray]:
    """The horizontal reference over an MPC horizon: ``(positions, velocities)``, each
    ``(horizon + 1, 2)``, row ``k`` at ``t0 + k dt``.

    It is the roll-out of a constant-speed kinematic vehicle steered by the law: row 0 is the
    vehicle's position with heading ``psi_0`` = the direction of ``velocity_m_s`` (of the line of
    sight to the target if the vehicle is still). Over each step the turn rate is held at
    ``omega_k = a_k / V`` (``a_k`` the law's lateral acceleration at row ``k``) and the arc is
    integrated exactly: ``p_{k+1} = p_k + (V / omega) (sin psi' - sin psi, cos psi - cos psi')``
    with ``psi' = psi + omega dt`` (a straight step of ``V dt`` when ``omega = 0``).
    Velocities are ``V (cos psi_k, sin psi_k)``: speed ``V`` always, including row 0.
    """
    if not (speed_m_s > 0 and dt_s > 0 and horizon >= 0):
        raise ValueError("guidance_reference needs speed > 0, dt > 0 and horizon >= 0")
    p = _vec2(position_m, "position")
    v = _vec2(velocity_m_s, "velocity")
    if math.hypot(v[0], v[1]) < _TINY_M:
        v = law.target(path, p).point_m - p
    psi = math.atan2(v[1], v[0])
    positions = np.empty((horizon + 1, 2))
    velocities = np.empty((horizon + 1, 2))
    for k in range(horizon + 1):
        heading = np.array([math.cos(psi), math.sin(psi)])
        positions[k] = p
        velocities[k] = speed_m_s * heading
        if k == horizon:
            break
        accel = guidance_command(law, path, p, velocities[k], speed_m_s).lateral_accel_m_s2
        turn = accel / speed_m_s * dt_s
        if abs(turn) < 1e-9:
            p = p + speed_m_s * dt_s * heading
        else:
            radius = speed_m_s * dt_s / turn
            after = psi + turn
            p = p + radius * np.array(
                [math.sin(after) - math.sin(psi), math.cos(psi) - math.cos(after)]
            )
        psi += turn
    return positions, velocities
