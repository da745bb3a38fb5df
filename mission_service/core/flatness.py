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

from mission_service.core.rotations import (
    attitude_error,
    cross,
    matrix_to_quat,
    quat_to_matrix,
)
from mission_service.types import GRAVITY_M_S2, AttitudeRateSetpoint, FloatArray

_E_Z = np.array([0.0, 0.0, 1.0])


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


def _vector3(name: str, value: ArrayLike) -> FloatArray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be a finite 3-vector, got {value!r}")
    return v


def _clip_thrust_vector(params: FlatnessParams, t: FloatArray) -> FloatArray:
    """``t`` clipped to ``f_min <= t_z`` and ``|t| <= f_cap`` (3.2, 3.6), altitude first.

    The vertical part is clipped to ``[f_min, f_cap]``; the horizontal part is then scaled down
    (direction kept) to ``sqrt(f_cap^2 - t_z^2)`` if it is longer.
    """
    f_cap = params.f_cap_m_s2
    t_z = min(max(float(t[2]), params.f_min_m_s2), f_cap)
    horizontal = t[:2]
    h_norm = float(np.linalg.norm(horizontal))
    h_max = math.sqrt(f_cap**2 - t_z**2)
    if h_norm > h_max:
        horizontal = horizontal * (h_max / h_norm)
    return np.array([horizontal[0], horizontal[1], t_z])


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
    """
    if not (math.isfinite(yaw_rad) and math.isfinite(yaw_rate_rad_s)):
        raise ValueError(f"yaw and yaw rate must be finite, got {yaw_rad}, {yaw_rate_rad_s}")
    jerk = _vector3("jerk", jerk_m_s3)
    raw = _vector3("acceleration", acceleration_m_s2) + GRAVITY_M_S2 * _E_Z
    t = _clip_thrust_vector(params, raw)
    thrust_saturated = bool(np.any(t != raw))

    f = float(np.linalg.norm(t))
    z_b = t / f
    x_c = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0])
    y_c = np.array([-math.sin(yaw_rad), math.cos(yaw_rad), 0.0])
    yz = cross(y_c, z_b)
    yz_norm = float(np.linalg.norm(yz))  # >= z_b[2] > 0 since t_z >= f_min
    x_b = yz / yz_norm
    y_b = cross(z_b, x_b)
    U_d = np.column_stack([x_b, y_b, z_b])

    h = (jerk - float(z_b @ jerk) * z_b) / f
    p = -float(h @ y_b)
    q = float(h @ x_b)
    r = (q * float(z_b @ y_c) + yaw_rate_rad_s * float(x_b @ x_c)) / yz_norm
    omega = np.array([p, q, r])
    q_d = matrix_to_quat(U_d)

    if measured_attitude_q is not None:
        U = quat_to_matrix(measured_attitude_q)
        omega = U.T @ U_d @ omega + params.attitude_gain_1_s * attitude_error(
            measured_attitude_q, q_d
        )
    omega_norm = float(np.linalg.norm(omega))
    rate_saturated = omega_norm > params.omega_max_rad_s
    if rate_saturated:
        omega = omega * (params.omega_max_rad_s / omega_norm)

    return FlatSetpoint(
        thrust_norm=min(max(f / GRAVITY_M_S2 * params.hover_thrust, 0.0), 1.0),
        attitude_q=q_d,
        body_rates_rad_s=omega,
        thrust_m_s2=f,
        thrust_saturated=thrust_saturated,
        rate_saturated=rate_saturated,
    )
