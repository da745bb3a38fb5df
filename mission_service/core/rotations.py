"""Quaternion and rotation-matrix helpers (pure numpy, vectorised over leading axes).

Conventions (INTERFACE.md "Frames and units"): quaternions are ``(w, x, y, z)`` Hamilton
quaternions; ``q`` rotates body vectors into the world frame, ``v_w = q v_b q*``, i.e. its matrix is
the thesis's ``U`` of eq. 2.1 (``r_i = U r_b``). Body rates ``omega`` are body-frame and obey
eq. 2.2, ``dU/dt = U [omega]x``, equivalently ``dq/dt = q (0, omega) / 2``.

Every function accepts arrays with any number of leading axes (``(..., 4)`` quaternions,
``(..., 3)`` vectors, ``(..., 3, 3)`` matrices) and broadcasts them.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from mission_service.types import FloatArray


def _f64(a: ArrayLike) -> FloatArray:
    return np.asarray(a, dtype=np.float64)


def cross(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """``a x b`` over the last axis (broadcasting); component formulas, a fraction of
    ``np.cross``'s cost on the single vectors of the control loop."""
    a, b = _f64(a), _f64(b)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def quat_multiply(p: ArrayLike, q: ArrayLike) -> FloatArray:
    """Hamilton product ``p q``: ``(pw qw - pv.qv, pw qv + qw pv + pv x qv)``."""
    p_, q_ = _f64(p), _f64(q)
    pw, pv = p_[..., :1], p_[..., 1:]
    qw, qv = q_[..., :1], q_[..., 1:]
    w = pw * qw - np.sum(pv * qv, axis=-1, keepdims=True)
    v = pw * qv + qw * pv + cross(pv, qv)
    return np.concatenate([w, v], axis=-1)


def quat_conjugate(q: ArrayLike) -> FloatArray:
    """``q* = (w, -x, -y, -z)``: the inverse rotation of a unit quaternion."""
    return _f64(_f64(q) * np.array([1.0, -1.0, -1.0, -1.0]))


def quat_normalize(q: ArrayLike) -> FloatArray:
    """``q / |q|``. Raises ``ValueError`` for a zero (or non-finite) quaternion."""
    q_ = _f64(q)
    if q_.ndim == 1:  # the control loop's single attitude: a fifth of the batched cost
        n = math.sqrt(float(np.dot(q_, q_)))
        if not (math.isfinite(n) and n > 0.0):
            raise ValueError("cannot normalise a zero or non-finite quaternion")
        return q_ / n
    norm = np.linalg.norm(q_, axis=-1, keepdims=True)
    if not np.all(np.isfinite(norm) & (norm > 0.0)):
        raise ValueError("cannot normalise a zero or non-finite quaternion")
    return _f64(q_ / norm)


def quat_to_matrix(q: ArrayLike) -> FloatArray:
    """Rotation matrix ``U`` (eq. 2.1) of a quaternion (normalised first).

    ``U = (w^2 - v.v) I + 2 v v^T + 2 w [v]x``.
    """
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    rows = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )
    return np.stack([np.stack(row, axis=-1) for row in rows], axis=-2)


def matrix_to_quat(R: ArrayLike) -> FloatArray:
    """Unit quaternion with ``w >= 0`` of a rotation matrix (Shepperd's method, stable everywhere).

    Of the four candidates ``4 w^2 = 1 + tr R``, ``4 x^2 = 1 + R00 - R11 - R22`` (and cyclic), the
    largest is taken to divide the off-diagonal sums and differences by.
    """
    R_ = _f64(R)
    r00, r11, r22 = R_[..., 0, 0], R_[..., 1, 1], R_[..., 2, 2]
    d21 = R_[..., 2, 1] - R_[..., 1, 2]
    d02 = R_[..., 0, 2] - R_[..., 2, 0]
    d10 = R_[..., 1, 0] - R_[..., 0, 1]
    s01 = R_[..., 0, 1] + R_[..., 1, 0]
    s02 = R_[..., 0, 2] + R_[..., 2, 0]
    s12 = R_[..., 1, 2] + R_[..., 2, 1]
    candidates = np.stack(
        [
            np.stack([1 + r00 + r11 + r22, d21, d02, d10], axis=-1),
            np.stack([d21, 1 + r00 - r11 - r22, s01, s02], axis=-1),
            np.stack([d02, s01, 1 - r00 + r11 - r22, s12], axis=-1),
            np.stack([d10, s02, s12, 1 - r00 - r11 + r22], axis=-1),
        ],
        axis=-2,
    )
    best = np.argmax(np.diagonal(candidates, axis1=-2, axis2=-1), axis=-1)
    chosen = np.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    q = quat_normalize(chosen)
    return np.where(q[..., :1] < 0.0, -q, q)


def rotate_vector(q: ArrayLike, v: ArrayLike) -> FloatArray:
    """``q v q*`` for a unit quaternion: ``v + 2 w (u x v) + 2 u x (u x v)``, ``u = (x, y, z)``."""
    q_, v_ = quat_normalize(q), _f64(v)
    w, u = q_[..., :1], q_[..., 1:]
    uv = cross(u, v_)
    return v_ + 2.0 * w * uv + 2.0 * cross(u, uv)


def quat_from_yaw(yaw_rad: ArrayLike) -> FloatArray:
    """Rotation by ``yaw`` about world z: ``(cos(yaw/2), 0, 0, sin(yaw/2))``."""
    half = 0.5 * _f64(yaw_rad)
    zero = np.zeros_like(half)
    return np.stack([np.cos(half), zero, zero, np.sin(half)], axis=-1)


def yaw_of_quat(q: ArrayLike) -> FloatArray:
    """Heading of the body x axis (z-y-x Euler yaw): ``atan2(2(wz + xy), 1 - 2(y^2 + z^2))``."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    return _f64(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


def quat_from_rotation_vector(rotvec: ArrayLike) -> FloatArray:
    """Exponential map: ``exp(theta n) = (cos(theta/2), sin(theta/2) n)``, ``theta = |rotvec|``.

    Uses ``sin(theta/2) / theta`` through ``np.sinc`` so that it is exact and smooth at 0.
    """
    r = _f64(rotvec)
    theta = np.linalg.norm(r, axis=-1, keepdims=True)
    half_sinc = 0.5 * np.sinc(theta / (2.0 * np.pi))  # sin(theta/2) / theta
    return np.concatenate([np.cos(0.5 * theta), half_sinc * r], axis=-1)


def integrate_body_rate(q: ArrayLike, omega_rad_s: ArrayLike, dt_s: float) -> FloatArray:
    """Exact solution of eq. 2.2 over ``dt`` for a constant body rate: ``q exp(omega dt)``."""
    return quat_normalize(quat_multiply(q, quat_from_rotation_vector(_f64(omega_rad_s) * dt_s)))


def skew(v: ArrayLike) -> FloatArray:
    """``[v]x``, the matrix of ``u -> v x u`` (the bracket of eq. 2.2)."""
    x, y, z = np.moveaxis(_f64(v), -1, 0)
    zero = np.zeros_like(x)
    return np.stack(
        [
            np.stack([zero, -z, y], axis=-1),
            np.stack([z, zero, -x], axis=-1),
            np.stack([-y, x, zero], axis=-1),
        ],
        axis=-2,
    )


def vee(M: ArrayLike) -> FloatArray:
    """Inverse of :func:`skew` on the skew part: ``((M21 - M12), (M02 - M20), (M10 - M01)) / 2``."""
    M_ = _f64(M)
    return 0.5 * np.stack(
        [
            M_[..., 2, 1] - M_[..., 1, 2],
            M_[..., 0, 2] - M_[..., 2, 0],
            M_[..., 1, 0] - M_[..., 0, 1],
        ],
        axis=-1,
    )


def attitude_error(q_measured: ArrayLike, q_desired: ArrayLike) -> FloatArray:
    """Body-frame rotation that takes the measured attitude to the desired one.

    Quaternion error ``q_e = q* q_d`` with its sign chosen so that ``w_e >= 0`` (the short way
    round), and ``e = 2 v_e = 2 sin(theta/2) n``: the rotation vector ``theta n`` to first order,
    growing monotonically up to 180 deg (where the rotation matrix vee vanishes). For small
    errors it equals Lee's ``vee(R^T R_d - R_d^T R) / 2``. Commanding ``omega = K e`` rotates the
    vehicle towards ``q_d`` (eq. 2.2 with ``dq/dt = q (0, omega) / 2``).
    """
    q_e = quat_multiply(quat_conjugate(quat_normalize(q_measured)), quat_normalize(q_desired))
    sign = np.where(q_e[..., :1] < 0.0, -1.0, 1.0)
    return 2.0 * sign * q_e[..., 1:]
