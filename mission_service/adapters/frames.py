"""The one place where NED / FRD exist: conversions between the project's frames and MAVLink's.

Project (INTERFACE.md): world ENU (x east, y north, z up), body FLU (x forward, y left, z up),
``q_ENU_FLU`` rotates FLU vectors into ENU. MAVLink / PX4: local NED (x north, y east, z down),
body FRD (x forward, y right, z down), ``q_NED_FRD`` rotates FRD vectors into NED.

- vectors: ``ned = (y_enu, x_enu, -z_enu)`` (and the same map back: it is its own inverse);
- body vectors and rates: ``frd = (x_flu, -y_flu, -z_flu)`` (its own inverse);
- attitudes: ``q_NED_FRD = q_NED_ENU q_ENU_FLU q_FLU_FRD`` with ``q_NED_ENU`` the 180 deg turn
  about ``(1, 1, 0) / sqrt 2`` (the matrix of the vector map above) and ``q_FLU_FRD`` the 180 deg
  turn about x; back: ``q_ENU_FLU = q_NED_ENU* q_NED_FRD q_FLU_FRD*``;
- positions: the autopilot's local origin is the world point ``home_world_enu`` (home x, y and the
  terrain height there), so ``world = home_world_enu + ned_to_enu(local_ned)``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from mission_service.core.rotations import quat_conjugate, quat_multiply, quat_normalize
from mission_service.types import FloatArray

_SQRT_HALF = math.sqrt(0.5)
Q_NED_ENU = np.array([0.0, _SQRT_HALF, _SQRT_HALF, 0.0])
"""Rotates ENU coordinates of a vector into its NED coordinates (180 deg about (1, 1, 0))."""
Q_FLU_FRD = np.array([0.0, 1.0, 0.0, 0.0])
"""Rotates FRD body coordinates into FLU body coordinates (180 deg about x)."""

_SWAP_XY = np.array([1, 0, 2])
_FLIP_YZ = np.array([1.0, -1.0, -1.0])


def enu_to_ned(v_enu: ArrayLike) -> FloatArray:
    """``(x, y, z)_ENU -> (y, x, -z)``, for positions, velocities, accelerations (``(..., 3)``)."""
    v = np.asarray(v_enu, dtype=np.float64)[..., _SWAP_XY]
    v[..., 2] = -v[..., 2]
    return v


ned_to_enu = enu_to_ned
"""``(x, y, z)_NED -> (y, x, -z)``: the same map (it is an involution)."""


def flu_to_frd(v_flu: ArrayLike) -> FloatArray:
    """``(x, y, z)_FLU -> (x, -y, -z)``, for body vectors and body rates (``(..., 3)``)."""
    frd: FloatArray = np.asarray(v_flu, dtype=np.float64) * _FLIP_YZ
    return frd


frd_to_flu = flu_to_frd
"""``(x, y, z)_FRD -> (x, -y, -z)``: the same map (it is an involution)."""


def _sandwich_matrix(left: FloatArray, right: FloatArray) -> FloatArray:
    """The 4 x 4 matrix of ``q -> left q right`` (linear in ``q``): its columns are the images
    of the basis quaternions."""
    return np.stack([quat_multiply(quat_multiply(left, e), right) for e in np.eye(4)], axis=-1)


_TO_NED_FRD = _sandwich_matrix(Q_NED_ENU, Q_FLU_FRD)
_TO_ENU_FLU = _sandwich_matrix(quat_conjugate(Q_NED_ENU), quat_conjugate(Q_FLU_FRD))


def quat_enu_flu_to_ned_frd(q_enu_flu: ArrayLike) -> FloatArray:
    """``q_NED_FRD = q_NED_ENU q_ENU_FLU q_FLU_FRD`` (``(..., 4)``, normalised first), applied as
    the product's matrix (one matrix product per control tick instead of two Hamilton products)."""
    out: FloatArray = quat_normalize(q_enu_flu) @ _TO_NED_FRD.T
    return out


def quat_ned_frd_to_enu_flu(q_ned_frd: ArrayLike) -> FloatArray:
    """``q_ENU_FLU = q_NED_ENU* q_NED_FRD q_FLU_FRD*`` (``(..., 4)``, normalised first), applied as
    the product's matrix."""
    out: FloatArray = quat_normalize(q_ned_frd) @ _TO_ENU_FLU.T
    return out


def local_ned_to_world_enu(local_ned_m: ArrayLike, home_world_enu_m: ArrayLike) -> FloatArray:
    """World ENU position of an autopilot local NED position: ``home + ned_to_enu(local)``."""
    return np.asarray(home_world_enu_m, dtype=np.float64) + ned_to_enu(local_ned_m)


def world_enu_to_local_ned(world_enu_m: ArrayLike, home_world_enu_m: ArrayLike) -> FloatArray:
    """Autopilot local NED position of a world ENU point: ``enu_to_ned(world - home)``."""
    world = np.asarray(world_enu_m, dtype=np.float64)
    return enu_to_ned(world - np.asarray(home_world_enu_m, dtype=np.float64))
