"""The stub's own WGS84 geodesy: geodetic <-> ECEF and the local NED frame at its origin.

Exact formulas on the WGS84 ellipsoid (a = 6378137 m, f = 1/298.257223563, e^2 = f (2 - f)):

- geodetic -> ECEF: ``N = a / sqrt(1 - e^2 sin^2 phi)``, ``X = (N + h) cos phi cos lambda``,
  ``Y = (N + h) cos phi sin lambda``, ``Z = (N (1 - e^2) + h) sin phi``;
- ECEF -> geodetic: Heikkinen's closed form (IEEE Trans. AES 1982; exact, no iteration);
- ECEF -> NED at (phi0, lambda0): the rows ``north = (-sin phi0 cos lambda0, -sin phi0 sin
  lambda0, cos phi0)``, ``east = (-sin lambda0, cos lambda0, 0)``, ``down = -(cos phi0 cos
  lambda0, cos phi0 sin lambda0, sin phi0)``.

The stub's world is flat: its local NED frame is the tangent plane at the foot of its origin on
the ellipsoid, heights along the origin's vertical. A local point ``(n, e, d)`` is on the Earth
at the foot (along its own ellipsoid normal) of the tangent-plane point ``(n, e, 0)``, at
altitude ``alt0 - d`` above mean sea level: an autopilot's local ``z`` is minus its altitude
above the origin (``alt = ref_alt - z`` in PX4's EKF), not a distance along a straight line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

WGS84_A_M = 6_378_137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)

Vector3 = tuple[float, float, float]


def ecef_from_geodetic(lat_deg: float, lon_deg: float, h_m: float) -> Vector3:
    """ECEF metres of a geodetic point (height above the ellipsoid)."""
    phi, lam = math.radians(lat_deg), math.radians(lon_deg)
    s = math.sin(phi)
    n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s * s)
    return (
        (n + h_m) * math.cos(phi) * math.cos(lam),
        (n + h_m) * math.cos(phi) * math.sin(lam),
        (n * (1.0 - WGS84_E2) + h_m) * s,
    )


def geodetic_from_ecef(x_m: float, y_m: float, z_m: float) -> Vector3:
    """``(lat_deg, lon_deg, h_m)`` of an ECEF point (Heikkinen's exact closed form)."""
    a, b, e2 = WGS84_A_M, WGS84_B_M, WGS84_E2
    ep2 = e2 / (1.0 - e2)
    p = math.hypot(x_m, y_m)
    f = 54.0 * b * b * z_m * z_m
    g = p * p + (1.0 - e2) * z_m * z_m - e2 * (a * a - b * b)
    c = e2 * e2 * f * p * p / (g * g * g)
    s = math.cbrt(1.0 + c + math.sqrt(c * c + 2.0 * c))
    k = s + 1.0 + 1.0 / s
    big_p = f / (3.0 * k * k * g * g)
    q = math.sqrt(1.0 + 2.0 * e2 * e2 * big_p)
    r0 = -(big_p * e2 * p) / (1.0 + q) + math.sqrt(
        max(
            0.5 * a * a * (1.0 + 1.0 / q)
            - big_p * (1.0 - e2) * z_m * z_m / (q * (1.0 + q))
            - 0.5 * big_p * p * p,
            0.0,
        )
    )
    u = math.hypot(p - e2 * r0, z_m)
    v = math.sqrt((p - e2 * r0) ** 2 + (1.0 - e2) * z_m * z_m)
    z0 = b * b * z_m / (a * v)
    h = u * (1.0 - b * b / (a * v))
    return math.degrees(math.atan2(z_m + ep2 * z0, p)), math.degrees(math.atan2(y_m, x_m)), h


def ned_axes(lat_deg: float, lon_deg: float) -> tuple[Vector3, Vector3, Vector3]:
    """The north, east and down unit vectors (ECEF components) at a geodetic point."""
    phi, lam = math.radians(lat_deg), math.radians(lon_deg)
    sp, cp, sl, cl = math.sin(phi), math.cos(phi), math.sin(lam), math.cos(lam)
    return (-sp * cl, -sp * sl, cp), (-sl, cl, 0.0), (-cp * cl, -cp * sl, -sp)


@dataclass(frozen=True)
class GlobalOrigin:
    """Where the stub's local origin is: WGS84 degrees and metres above mean sea level."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float

    def __post_init__(self) -> None:
        if not (-90.0 < self.lat_deg < 90.0 and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"origin {self.lat_deg},{self.lon_deg} is not a latitude,longitude")
        if not math.isfinite(self.alt_amsl_m):
            raise ValueError(f"origin altitude {self.alt_amsl_m} is not finite")

    def global_from_local(self, north_m: float, east_m: float, down_m: float) -> Vector3:
        """``(lat_deg, lon_deg, alt_amsl_m)`` of a local NED point (see the module docstring)."""
        o = ecef_from_geodetic(self.lat_deg, self.lon_deg, 0.0)
        n, e, _ = ned_axes(self.lat_deg, self.lon_deg)
        point = tuple(o[i] + north_m * n[i] + east_m * e[i] for i in range(3))
        lat, lon, _ = geodetic_from_ecef(*point)
        return lat, lon, self.alt_amsl_m - down_m
