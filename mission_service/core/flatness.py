"""Setpoint conversion by differential flatness: (a, j, psi, psi_dot) -> thrust, attitude, rates.

The model is the thesis's eq. 2.1-2.5 in world ENU / body FLU (both right-handed, z up):
``a = U (0, 0, f) - g e_z`` (2.3) and ``dU/dt = U [omega]x`` (2.2), so

- thrust vector ``t = a + g e_z``, mass-normalised thrust ``f = |t|`` (2.5), body z axis
  ``z_b = t / f``;
- heading (Faessler's construction): ``x_c = (cos psi, sin psi, 0)``,
  ``y_c = (-sin psi, cos psi, 0)``, ``x_b = y_c x z_b / |y_c x z_b|``, ``y_b = z_b x x_b``,
  ``U = [x_b y_b z_b]``. ``x_b`` stays in the vertical plane through ``x_c``, so the z-y-x
  Euler yaw of ``U`` (the heading PX4 reports, :func:`~mission_service.core.rotations.yaw_of_quat`)
  is exactly ``psi``; Mellinger's ``y_b = z_b x x_c / |.|`` would make ``psi`` a z-x-y yaw instead;
- roll and pitch rates from the jerk: differentiating ``t = f z_b`` gives
  ``j = f' z_b + f dz_b/dt`` and, by eq. 2.2, ``dz_b/dt = U (omega x e_z) = q x_b - p y_b``; so with
  ``h = (j - (z_b . j) z_b) / f``: ``p = -h . y_b``, ``q = h . x_b``;
- yaw rate: differentiating the constraint ``x_b . y_c = 0`` with ``dx_b/dt = r y_b - q z_b`` and
  ``dy_c/dt = -psi_dot x_c`` gives exactly
  ``r = (q z_b . y_c + psi_dot x_b . x_c) / |y_c x z_b|`` (``= psi_dot`` when level;
  the shorter ``r = psi_dot z_b . e_z`` is only approximate for this frame). The tests check
  these rates against finite differences of ``U`` and by integrating them open loop.

Feasibility (eq. 3.2, 3.3, 3.6): with ``f_cap = min(f_max, g / hover_thrust)`` (full thrust),
the vertical thrust is kept in ``[f_min, f_cap]`` (``z'' >= f_min - g``, 3.6, which also keeps the
vehicle upright: ``z_b . e_z > 0``), and when ``|t| > f_cap`` the horizontal part is shortened
(altitude first) so that ``|t| = f_cap``.
Attitude feedback (Lee et al.): ``omega = U^T U_d omega_ff + K_att e``, ``e`` the body-frame
quaternion error from the measured to the desired attitude; ``omega`` is then clamped to
``omega_max`` by norm (3.3). Normalised thrust (INTERFACE.md) ``f / g * hover_thrust`` in [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from mission_service.types import GRAVITY_M_S2, AttitudeRateSetpoint


@dataclass(frozen=True)
class FlatnessParams:
    """Limits and gains of the conversion (Table 3.1: f_min 5 m/s^2; config ``[mpc]``)."""

    hover_thrust: float
    """Normalised thrust (0..1) that holds the vehicle in hover."""
    f_min_m_s2: float
    f_max_m_s2: float
    omega_max_rad_s: float
    attitude_gain_1_s: float = 6.0

    def __post_init__(self) -> None:
        if not 0.0 < self.hover_thrust < 1.0:
            raise ValueError(f"hover_thrust must be in (0, 1), got {self.hover_thrust}")
        if not 0.0 < self.f_min_m_s2 < self.f_max_m_s2 < math.inf:
            raise ValueError(
                f"need 0 < f_min < f_max, got f_min={self.f_min_m_s2}, f_max={self.f_max_m_s2}"
            )
        if not 0.0 < self.omega_max_rad_s < math.inf:
            raise ValueError(f"omega_max must be positive, got {self.omega_max_rad_s}")
        if not 0.0 <= self.attitude_gain_1_s < math.inf:
            raise ValueError(f"attitude gain must be >= 0, got {self.attitude_gain_1_s}")
        if self.f_cap_m_s2 <= self.f_min_m_s2:
            raise ValueError(f"full thrust g / hover_thrust = {self.f_cap_m_s2} is below f_min")

    @property
    def f_cap_m_s2(self) -> float:
        """The largest usable thrust: ``min(f_max, g / hover_thrust)`` (normalised thrust 1)."""
        return min(self.f_max_m_s2, GRAVITY_M_S2 / self.hover_thrust)


@dataclass(frozen=True, eq=False)
class FlatSetpoint(AttitudeRateSetpoint):
    """An :class:`AttitudeRateSetpoint` that also says which limit was hit.

    ``thrust_saturated``: the thrust vector was clipped (3.2, 3.6, full thrust);
    ``rate_saturated``: the body rate was clamped to ``omega_max`` (3.3).
    """

    thrust_saturated: bool = False
    rate_saturated: bool = False

    @property
    def saturated(self) -> bool:
        """Any limit was active."""
        return self.thrust_saturated or self.rate_saturated


def _vector3(name: str, value: ArrayLike) -> tuple[float, float, float]:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,):
        raise ValueError(f"{name} must be a finite 3-vector, got {value!r}")
    x, y, z = v.tolist()
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"{name} must be a finite 3-vector, got {value!r}")
    return x, y, z


def _unit_quat(name: str, value: ArrayLike) -> tuple[float, float, float, float]:
    """``q / |q|`` as floats; ``ValueError`` for a zero, non-finite or not-4 quaternion."""
    q = np.asarray(value, dtype=np.float64)
    if q.shape != (4,):
        raise ValueError(f"{name} must be a quaternion (w, x, y, z), got {value!r}")
    w, x, y, z = q.tolist()
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not (math.isfinite(norm) and norm > 0.0):
        raise ValueError("cannot normalise a zero or non-finite quaternion")
    return w / norm, x / norm, y / norm, z / norm


def _half_angle(cos_a: float, sin_a: float) -> tuple[float, float]:
    """``(cos(a/2), sin(a/2))`` of an angle with ``cos a > -1``: ``sqrt((1 + cos a) / 2)`` and
    ``sin a / (2 cos(a/2))``."""
    c = math.sqrt(0.5 * (1.0 + cos_a))
    return c, sin_a / (2.0 * c)


def attitude_rate_setpoint(
    params: FlatnessParams,
    acceleration_m_s2: ArrayLike,
    jerk_m_s3: ArrayLike,
    yaw_rad: float,
    yaw_rate_rad_s: float,
    measured_attitude_q: ArrayLike | None = None,
) -> FlatSetpoint:
    """Thrust, attitude and FLU body rates that fly ``a``, ``j``, ``psi``, ``psi_dot`` (2.3-2.5).

    Without ``measured_attitude_q`` the rates are the pure feed-forward of the module docstring;
    with it, the attitude feedback ``U^T U_d omega_ff + K_att e`` is applied. Raises
    ``ValueError`` for non-finite inputs.

    Computed on Python floats (10-15 us a call in the control loop on the benchmark machine,
    against 130 us when written with numpy on 3-vectors). The desired attitude is built from
    the construction rather than from the matrix: ``U_d = R_z(psi) R_y(theta) R_x(phi)`` (its x
    axis lies in the vertical plane through ``x_c``), with ``z' = R_z(-psi) z_b = (x_c . z_b,
    y_c . z_b, z_b . e_z)``, ``sin phi = -z'_y``, ``cos phi = |y_c x z_b|``, ``(sin theta,
    cos theta) = (z'_x, z'_z) / cos phi``, so ``q_d = +-q_z(psi) q_y(theta) q_x(phi)`` (sign for
    ``w >= 0``, as :func:`~mission_service.core.rotations.matrix_to_quat`).
    """
    if not (math.isfinite(yaw_rad) and math.isfinite(yaw_rate_rad_s)):
        raise ValueError(f"yaw and yaw rate must be finite, got {yaw_rad}, {yaw_rate_rad_s}")
    jx, jy, jz = _vector3("jerk", jerk_m_s3)
    ax, ay, az = _vector3("acceleration", acceleration_m_s2)
    raw_z = az + GRAVITY_M_S2

    # thrust vector clipped to f_min <= t_z and |t| <= f_cap (3.2, 3.6), altitude first
    f_cap = params.f_cap_m_s2
    tz = min(max(raw_z, params.f_min_m_s2), f_cap)
    tx, ty = ax, ay
    h_norm = math.hypot(ax, ay)
    h_max = math.sqrt(f_cap * f_cap - tz * tz)
    if h_norm > h_max:
        tx, ty = ax * (h_max / h_norm), ay * (h_max / h_norm)
    thrust_saturated = tx != ax or ty != ay or tz != raw_z

    f = math.sqrt(tx * tx + ty * ty + tz * tz)
    zx, zy, zz = tx / f, ty / f, tz / f
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    # y_c x z_b with y_c = (-sin psi, cos psi, 0); |.| >= z_b . e_z > 0 since t_z >= f_min
    yz_x, yz_y, yz_z = cy * zz, sy * zz, -sy * zy - cy * zx
    yz_norm = math.sqrt(yz_x * yz_x + yz_y * yz_y + yz_z * yz_z)
    xx, xy, xz = yz_x / yz_norm, yz_y / yz_norm, yz_z / yz_norm
    # y_b = z_b x x_b
    yx, yy, yyz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx

    zj = zx * jx + zy * jy + zz * jz
    hx, hy, hz = (jx - zj * zx) / f, (jy - zj * zy) / f, (jz - zj * zz) / f
    p = -(hx * yx + hy * yy + hz * yyz)
    q = hx * xx + hy * xy + hz * xz
    z_dot_yc = -sy * zx + cy * zy
    x_dot_xc = cy * xx + sy * xy
    r = (q * z_dot_yc + yaw_rate_rad_s * x_dot_xc) / yz_norm

    # q_d = q_z(psi) q_y(theta) q_x(phi), half angles
    c_phi, s_phi = _half_angle(yz_norm, -z_dot_yc)
    c_th, s_th = _half_angle(zz / yz_norm, (cy * zx + sy * zy) / yz_norm)
    c_psi, s_psi = math.cos(0.5 * yaw_rad), math.sin(0.5 * yaw_rad)
    tw, tx_, ty_, tz_ = c_th * c_phi, c_th * s_phi, s_th * c_phi, -s_th * s_phi
    qw = c_psi * tw - s_psi * tz_
    qx = c_psi * tx_ - s_psi * ty_
    qy = c_psi * ty_ + s_psi * tx_
    qz = c_psi * tz_ + s_psi * tw
    if qw < 0.0:
        qw, qx, qy, qz = -qw, -qx, -qy, -qz

    wx, wy, wz = p, q, r
    if measured_attitude_q is not None:
        mw, mx, my, mz = _unit_quat("measured_attitude_q", measured_attitude_q)
        # U^T U_d omega: the world vector U_d omega, rotated by the inverse of the measured q
        vx = p * xx + q * yx + r * zx
        vy = p * xy + q * yy + r * zy
        vz = p * xz + q * yyz + r * zz
        # v + 2 w (u x v) + 2 u x (u x v) with the conjugate (w, -u)
        cx, cy_, cz = -(my * vz - mz * vy), -(mz * vx - mx * vz), -(mx * vy - my * vx)
        ccx, ccy, ccz = -(my * cz - mz * cy_), -(mz * cx - mx * cz), -(mx * cy_ - my * cx)
        wx = vx + 2.0 * (mw * cx + ccx)
        wy = vy + 2.0 * (mw * cy_ + ccy)
        wz = vz + 2.0 * (mw * cz + ccz)
        # attitude error (rotations.attitude_error): q_e = q_m* q_d, e = 2 sign(w_e) v_e
        ew = mw * qw + mx * qx + my * qy + mz * qz
        ex = mw * qx - qw * mx - (my * qz - mz * qy)
        ey = mw * qy - qw * my - (mz * qx - mx * qz)
        ez = mw * qz - qw * mz - (mx * qy - my * qx)
        gain = 2.0 * params.attitude_gain_1_s * (-1.0 if ew < 0.0 else 1.0)
        wx, wy, wz = wx + gain * ex, wy + gain * ey, wz + gain * ez
    omega_norm = math.sqrt(wx * wx + wy * wy + wz * wz)
    rate_saturated = omega_norm > params.omega_max_rad_s
    if rate_saturated:
        k = params.omega_max_rad_s / omega_norm
        wx, wy, wz = wx * k, wy * k, wz * k

    return FlatSetpoint(
        thrust_norm=min(max(f / GRAVITY_M_S2 * params.hover_thrust, 0.0), 1.0),
        attitude_q=np.array([qw, qx, qy, qz]),
        body_rates_rad_s=np.array([wx, wy, wz]),
        thrust_m_s2=f,
        thrust_saturated=thrust_saturated,
        rate_saturated=rate_saturated,
    )
