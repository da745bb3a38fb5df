"""Frozen value types shared by the core and the adapters.

Frames: world ENU (x east, y north, z up, metres); body FLU (x forward, y left, z up).
Quaternions are ``(w, x, y, z)`` and rotate body vectors into the world frame. NED/FRD exist
only in :mod:`mission_service.adapters.frames` (the MAVLink side).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mission_service.errors import InputError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

GRAVITY_M_S2 = 9.80665
"""Standard gravity, used everywhere g appears (eq. 2.3, 2.5, 3.6)."""

DEFAULT_MAX_CELLS = 4096 * 4096
"""``[mission] max_cells``: the largest terrain loaded (the planner's graph grows with it)."""


@dataclass(frozen=True)
class NoFlyZone:
    """A threat disk: every node whose horizontal distance to (x, y) is below radius is removed."""

    x_m: float
    y_m: float
    radius_m: float


@dataclass(frozen=True)
class GeoReference:
    """Where a georeferenced world sits on the Earth: the WGS84 point of its origin (x = y = 0).

    The world frame is then a local plane at that point (x true east, y true north there) and
    z is metres above mean sea level, the DEM's vertical datum and MAVLink's AMSL altitudes;
    :mod:`mission_service.adapters.geodesy` does the conversions. Horizontal datum: WGS84.
    """

    lat_deg: float
    lon_deg: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.lat_deg) and -90.0 < self.lat_deg < 90.0):
            raise InputError(f"origin latitude {self.lat_deg} deg is not in (-90, 90)")
        if not (math.isfinite(self.lon_deg) and -180.0 <= self.lon_deg <= 180.0):
            raise InputError(f"origin longitude {self.lon_deg} deg is not in [-180, 180]")


@dataclass(frozen=True)
class Block:
    """An axis-aligned cuboid building (rotorpy world ``extents``), standing on the ground."""

    xmin_m: float
    xmax_m: float
    ymin_m: float
    ymax_m: float
    zmin_m: float
    zmax_m: float


@dataclass(frozen=True, eq=False)
class PlannedPath:
    """A planner's answer.

    ``waypoints_m`` is ``(N, 3)`` world ENU; for the grid planner z = terrain + clearance and
    ``nodes`` holds the ``(ix, iy)`` of every path node, for the visibility planner z is the node's
    own height and ``nodes`` is None. ``cost`` is the sum of C_ij (eq. 6.3 / 5.13) along the path.
    """

    planner: str
    alpha: float
    cost: float
    length_m: float
    waypoints_m: FloatArray
    nodes: IntArray | None = None


@dataclass(frozen=True, eq=False)
class ReferenceWindow:
    """The reference over the MPC horizon: rows k = 0..Np at t0 + k*dt, world ENU.

    ``floor_z_m`` is the lowest z the vehicle may take at each row (terrain + clearance,
    max-filtered over the tracking bound, eq. 3.7).
    """

    t0_s: float
    dt_s: float
    position_m: FloatArray
    velocity_m_s: FloatArray
    acceleration_m_s2: FloatArray
    floor_z_m: FloatArray


@dataclass(frozen=True, eq=False)
class AttitudeRateSetpoint:
    """Output of the setpoint conversion (eq. 2.3-2.5), internal frames (ENU world, FLU body).

    ``thrust_norm`` is the normalised collective thrust in [0, 1] (hover at ``hover_thrust``);
    ``attitude_q`` is the desired attitude, ``body_rates_rad_s`` the commanded FLU body rates.
    """

    thrust_norm: float
    attitude_q: FloatArray
    body_rates_rad_s: FloatArray
    thrust_m_s2: float
