"""World frame <-> WGS84, with pyproj (PROJ and GeographicLib's geodesics).

The world frame of a georeferenced terrain (:class:`~mission_service.types.GeoReference`) is the
ellipsoidal **azimuthal equidistant** projection centred on the world origin
(``+proj=aeqd +lat_0 +lon_0 +ellps=WGS84``): a point at geodesic distance ``s`` and azimuth
``az`` (clockwise from true north) from the origin has

    ``x = s sin(az)``,  ``y = s cos(az)``,

so x is true east and y true north at the origin, and distances and bearings from the origin
are exactly geodesic (PROJ solves the geodesic with Karney's algorithm, to nanometres). It is
the projection PX4 uses between its local frame and GPS (``MapProjection``, on a sphere); away
from the origin its scale error is ``(rho / R)^2 / 6`` in the direction across the radius:
4e-7 at 10 km, 4 mm. A topocentric ENU frame (ECEF rotated at the origin) would agree in x and y
to the same few millimetres, but its z falls away from the ground (7.8 m at 10 km), while the
world's z is metres above mean sea level, the DEM's heights and MAVLink's AMSL altitudes; world z
and altitude are therefore the same number and are not converted here.

Away from the origin, the world axes are turned from true north by the projection's meridian
convergence (0.09 deg at 10 km east at 45 deg latitude): vectors given north/east at a point
(velocities, offsets) go through :meth:`GeoFrame.world_from_north_east`, the Jacobian of the
projection at that point.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from pyproj import CRS, Geod, Transformer

from mission_service.types import FloatArray, GeoReference, NoFlyZone

WGS84 = CRS.from_epsg(4326)
"""Geographic WGS84 (EPSG:4326)."""

_STEP_M = 1.0
"""Geodesic step of the finite-difference Jacobian (its error is ~ step^2 / R^2: 1e-14)."""

CIRCLE_VERTICES = 72
"""Vertices of a geodesic circle written as a polygon (a 5 deg step: chord sag 0.1 % of r)."""


def world_crs(ref: GeoReference) -> CRS:
    """The world frame as a PROJ CRS: azimuthal equidistant at the origin, WGS84, metres."""
    return CRS.from_proj4(
        f"+proj=aeqd +lat_0={ref.lat_deg!r} +lon_0={ref.lon_deg!r} +x_0=0 +y_0=0 "
        "+ellps=WGS84 +units=m +no_defs +type=crs"
    )


class GeoFrame:
    """Conversions between one georeferenced world frame and WGS84 (vectorised, degrees)."""

    def __init__(self, ref: GeoReference) -> None:
        self.ref = ref
        self.crs = world_crs(ref)
        self.geod = Geod(ellps="WGS84")
        self._to_world = Transformer.from_crs(WGS84, self.crs, always_xy=True)

    def to_world(self, lat_deg: ArrayLike, lon_deg: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """World ``(x, y)`` metres of WGS84 points."""
        x, y = self._to_world.transform(
            np.asarray(lon_deg, dtype=np.float64), np.asarray(lat_deg, dtype=np.float64)
        )
        return np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)

    def to_wgs84(self, x_m: ArrayLike, y_m: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """WGS84 ``(lat, lon)`` degrees of world points."""
        lon, lat = self._to_world.transform(
            np.asarray(x_m, dtype=np.float64),
            np.asarray(y_m, dtype=np.float64),
            direction="INVERSE",
        )
        return np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64)

    def _jacobian(self, x_m: float, y_m: float) -> FloatArray:
        """``[[dx/dnorth, dx/deast], [dy/dnorth, dy/deast]]`` at a world point (central
        differences over geodesic steps of ``_STEP_M`` north, south, east and west)."""
        lat, lon = self.to_wgs84(x_m, y_m)
        lons, lats, _ = self.geod.fwd(
            np.full(4, float(lon)), np.full(4, float(lat)), [0.0, 180.0, 90.0, 270.0], [_STEP_M] * 4
        )
        x, y = self.to_world(lats, lons)
        return np.array(
            [
                [(x[0] - x[1]) / (2 * _STEP_M), (x[2] - x[3]) / (2 * _STEP_M)],
                [(y[0] - y[1]) / (2 * _STEP_M), (y[2] - y[3]) / (2 * _STEP_M)],
            ]
        )

    def world_from_north_east(
        self, x_m: float, y_m: float, north: float, east: float
    ) -> tuple[float, float]:
        """A vector given north/east at world point ``(x, y)`` (a velocity in m/s, a small
        offset in m) in world components: ``[vx, vy] = J [north, east]``."""
        v = self._jacobian(x_m, y_m) @ np.array([north, east])
        return float(v[0]), float(v[1])

    def north_east_from_world(
        self, x_m: float, y_m: float, vx: float, vy: float
    ) -> tuple[float, float]:
        """The inverse of :meth:`world_from_north_east`: ``(north, east)`` of a world vector."""
        v = np.linalg.solve(self._jacobian(x_m, y_m), np.array([vx, vy]))
        return float(v[0]), float(v[1])

    def geodesic_circle(
        self, lat_deg: float, lon_deg: float, radius_m: float, n: int = CIRCLE_VERTICES
    ) -> tuple[FloatArray, FloatArray]:
        """``(lat, lon)`` of ``n`` points at geodesic distance ``radius_m`` around a centre,
        counter-clockwise seen from above (azimuths 0, -360/n, ...)."""
        azimuths = -np.arange(n) * (360.0 / n)
        lons, lats, _ = self.geod.fwd(
            np.full(n, lon_deg), np.full(n, lat_deg), azimuths, np.full(n, radius_m)
        )
        return np.asarray(lats, dtype=np.float64), np.asarray(lons, dtype=np.float64)

    def zone_to_world(self, lat_deg: float, lon_deg: float, radius_m: float) -> NoFlyZone:
        """A geodesic disk as a world no-fly disk that holds it: the world centre, and the
        largest world distance to its boundary (the world frame's distortion, under 1e-6 of r
        within 10 km, enlarges the radius instead of letting a node inside), plus 1 mm."""
        cx, cy = self.to_world(lat_deg, lon_deg)
        lats, lons = self.geodesic_circle(lat_deg, lon_deg, radius_m)
        bx, by = self.to_world(lats, lons)
        r = float(np.max(np.hypot(bx - cx, by - cy))) + 1e-3
        return NoFlyZone(float(cx), float(cy), max(r, radius_m))

    def waypoints_wgs84(self, waypoints_m: FloatArray) -> list[list[float]]:
        """``[[lat, lon, alt_amsl_m], ...]`` of world waypoints ``(N, 3)`` (z is AMSL)."""
        lat, lon = self.to_wgs84(waypoints_m[:, 0], waypoints_m[:, 1])
        return [
            [float(a), float(o), float(z)]
            for a, o, z in zip(lat, lon, waypoints_m[:, 2], strict=True)
        ]
