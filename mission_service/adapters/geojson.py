"""Plans as GeoJSON (RFC 7946): what ``plan --geojson`` writes.

A FeatureCollection of: one LineString per planned path (positions ``[lon, lat, alt_amsl_m]``,
properties ``planner``, ``alpha``, ``cost``, ``length_m``), one Polygon per no-fly zone (its
geodesic circle of ``CIRCLE_VERTICES`` vertices, property ``radius_m``) and one per building
footprint (properties ``kind`` and ``height_m``). RFC 7946 section 3.1.6: rings are closed
(the last position repeats the first) and exterior rings are counter-clockwise.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from mission_service.adapters.geodesy import GeoFrame
from mission_service.types import Block, FloatArray, NoFlyZone, PlannedPath


def _ring(lats: FloatArray, lons: FloatArray) -> list[list[float]]:
    ring = [[float(lon), float(lat)] for lat, lon in zip(lats, lons, strict=True)]
    return [*ring, ring[0]]


def _feature(geometry: dict[str, Any], properties: dict[str, Any]) -> dict[str, Any]:
    return {"type": "Feature", "geometry": geometry, "properties": properties}


def plan_geojson(
    frame: GeoFrame,
    paths: Sequence[PlannedPath],
    zones: Sequence[NoFlyZone] = (),
    blocks: Sequence[Block] = (),
) -> dict[str, Any]:
    """The FeatureCollection of the paths, zones (world disks) and buildings of a plan."""
    features = []
    for path in paths:
        coords = [[lon, lat, alt] for lat, lon, alt in frame.waypoints_wgs84(path.waypoints_m)]
        features.append(
            _feature(
                {"type": "LineString", "coordinates": coords},
                {
                    "kind": "path",
                    "planner": path.planner,
                    "alpha": path.alpha,
                    "cost": path.cost,
                    "length_m": path.length_m,
                },
            )
        )
    for zone in zones:
        lat, lon = frame.to_wgs84(zone.x_m, zone.y_m)
        ring = _ring(*frame.geodesic_circle(float(lat), float(lon), zone.radius_m))
        features.append(
            _feature(
                {"type": "Polygon", "coordinates": [ring]},
                {"kind": "no-fly", "radius_m": zone.radius_m},
            )
        )
    for b in blocks:
        xs = np.array([b.xmin_m, b.xmax_m, b.xmax_m, b.xmin_m])  # counter-clockwise from SW
        ys = np.array([b.ymin_m, b.ymin_m, b.ymax_m, b.ymax_m])
        features.append(
            _feature(
                {"type": "Polygon", "coordinates": [_ring(*frame.to_wgs84(xs, ys))]},
                {"kind": "building", "height_m": b.zmax_m},
            )
        )
    return {"type": "FeatureCollection", "features": features}
