"""Differential-flatness setpoints (eq. 2.1-2.5, 3.2-3.3, 3.6) and the rotation helpers.

Oracles: analytic trajectories with closed-form acceleration/jerk/yaw; the exact exponential-map
integration of the commanded body rates (eq. 2.2) reproducing the acceleration through eq. 2.3;
central finite differences of the attitude; scipy's Rotation for the helpers; the closed-form
solution of the attitude-error dynamics.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mission_service.core import rotations as rot
from mission_service.core.flatness import FlatnessParams, attitude_rate_setpoint
from mission_service.types import GRAVITY_M_S2, FloatArray

PARAMS = FlatnessParams(
    hover_thrust=0.5, f_min_m_s2=5.0, f_max_m_s2=2 * GRAVITY_M_S2, omega_max_rad_s=20.0
)
E_Z = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class Flat:
    """Closed-form flat outputs at time t."""

    acceleration_m_s2: FloatArray
    jerk_m_s3: FloatArray
    yaw_rad: float
    yaw_rate_rad_s: float


def circle(t: float) -> Flat:
    """Horizontal circle, radius 5 m at 2 m/s (w = 0.4 rad/s), nose along the velocity."""
    w, radius = 0.4, 5.0
    c, s = math.cos(w * t), math.sin(w * t)
    return Flat(
        np.array([-radius * w**2 * c, -radius * w**2 * s, 0.0]),
        np.array([radius * w**3 * s, -radius * w**3 * c, 0.0]),
        w * t + math.pi / 2,
        w,
    )


def climb(t: float) -> Flat:
    """Vertical acceleration 3 sin(2 t), constant horizontal velocity, slow constant yaw rate."""
    return Flat(
        np.array([0.0, 0.0, 3.0 * math.sin(2.0 * t)]),
        np.array([0.0, 0.0, 6.0 * math.cos(2.0 * t)]),
        0.3 + 0.2 * t,
        0.2,
    )


def figure_eight(t: float) -> Flat:
    """Gerono lemniscate x = A sin(wt), y = A/2 sin(2wt), z = sin(wt), yaw 0.8 sin(wt)."""
    A, w = 6.0, 0.6
    s1, c1 = math.sin(w * t), math.cos(w * t)
    s2, c2 = math.sin(2 * w * t), math.cos(2 * w * t)
    return Flat(
        np.array([-A * w**2 * s1, -2 * A * w**2 * s2, -(w**2) * s1]),
        np.array([-A * w**3 * c1, -4 * A * w**3 * c2, -(w**3) * c1]),
        0.8 * s1,
        0.8 * w * c1,
    )


def setpoint(traj: Callable[[float], Flat], t: float) -> tuple[FloatArray, FloatArray, float]:
    flat = traj(t)
    sp = attitude_rate_setpoint(
        PARAMS, flat.acceleration_m_s2, flat.jerk_m_s3, flat.yaw_rad, flat.yaw_rate_rad_s
    )
    assert not sp.saturated
    return sp.attitude_q, sp.body_rates_rad_s, sp.thrust_m_s2


@pytest.mark.parametrize(
    ("traj", "duration_s"),
    [(circle, 2 * math.pi / 0.4), (climb, 2 * math.pi), (figure_eight, 2 * math.pi / 0.6)],
    ids=["circle", "climb", "figure_eight"],
)
def test_integrated_rates_reproduce_the_acceleration(
    traj: Callable[[float], Flat], duration_s: float
) -> None:
    """Open loop: q(t) from exp-map integration of omega (midpoint), then a = U (0,0,f) - g e_z."""
    dt = 5e-3
    steps = int(duration_s / dt)
    q = setpoint(traj, 0.0)[0]
    max_acc_err = max_att_err = max_yaw_err = 0.0
    for k in range(steps):
        omega_mid = setpoint(traj, (k + 0.5) * dt)[1]
        q = rot.integrate_body_rate(q, omega_mid, dt)
        t = (k + 1) * dt
        flat = traj(t)
        q_d, _, f = setpoint(traj, t)
        acc = rot.rotate_vector(q, np.array([0.0, 0.0, f])) - GRAVITY_M_S2 * E_Z
        max_acc_err = max(max_acc_err, float(np.linalg.norm(acc - flat.acceleration_m_s2)))
        max_att_err = max(max_att_err, float(np.linalg.norm(rot.attitude_error(q, q_d))))
        yaw_err = math.remainder(float(rot.yaw_of_quat(q)) - flat.yaw_rad, 2 * math.pi)
        max_yaw_err = max(max_yaw_err, abs(yaw_err))
    print(f"{traj.__name__}: max |a err| {max_acc_err:.2e} m/s^2, att {max_att_err:.2e} rad")
    assert max_acc_err < 1e-4
    assert max_att_err < 1e-5
    assert max_yaw_err < 1e-5


@pytest.mark.parametrize("traj", [circle, climb, figure_eight])
@pytest.mark.parametrize("t", [0.0, 1.3, 4.7, 7.9])
def test_rates_match_finite_differences_of_the_attitude(
    traj: Callable[[float], Flat], t: float
) -> None:
    """omega = vee(U^T dU/dt) (eq. 2.2), dU/dt by central differences of the commanded attitude."""
    h = 1e-5
    U = rot.quat_to_matrix(setpoint(traj, t)[0])
    dU = rot.quat_to_matrix(setpoint(traj, t + h)[0]) - rot.quat_to_matrix(setpoint(traj, t - h)[0])
    omega_fd = rot.vee(U.T @ dU / (2 * h))
    np.testing.assert_allclose(setpoint(traj, t)[1], omega_fd, atol=1e-6)


def test_hover_is_level_at_hover_thrust() -> None:
    sp = attitude_rate_setpoint(PARAMS, np.zeros(3), np.zeros(3), 0.7, 0.0)
    assert sp.thrust_m_s2 == pytest.approx(GRAVITY_M_S2)
    assert sp.thrust_norm == pytest.approx(PARAMS.hover_thrust)
    np.testing.assert_allclose(
        rot.quat_to_matrix(sp.attitude_q), Rotation.from_euler("z", 0.7).as_matrix(), atol=1e-12
    )
    np.testing.assert_allclose(sp.body_rates_rad_s, 0.0, atol=1e-12)
    assert not sp.saturated


def test_thrust_normalisation_is_f_over_g_times_hover() -> None:
    a = np.array([3.0, -4.0, 2.0])
    sp = attitude_rate_setpoint(PARAMS, a, np.zeros(3), 0.0, 0.0)
    f = math.sqrt(3.0**2 + 4.0**2 + (2.0 + GRAVITY_M_S2) ** 2)
    assert sp.thrust_m_s2 == pytest.approx(f)
    assert sp.thrust_norm == pytest.approx(f / GRAVITY_M_S2 * 0.5)
    np.testing.assert_allclose(rot.rotate_vector(sp.attitude_q, E_Z) * f, a + GRAVITY_M_S2 * E_Z)


def test_free_fall_command_is_clipped_to_f_min_and_stays_upright() -> None:
    """t = a + g e_z = 0 has no direction; eq. 3.6 keeps t_z >= f_min, thrust up."""
    sp = attitude_rate_setpoint(PARAMS, -GRAVITY_M_S2 * E_Z, np.zeros(3), 0.0, 0.0)
    assert sp.thrust_saturated
    assert sp.thrust_m_s2 == pytest.approx(PARAMS.f_min_m_s2)
    np.testing.assert_allclose(rot.rotate_vector(sp.attitude_q, E_Z), E_Z, atol=1e-12)
    upside_down = attitude_rate_setpoint(PARAMS, np.array([1.0, 0.0, -30.0]), np.zeros(3), 0.0, 0.0)
    assert upside_down.thrust_saturated
    assert float(rot.rotate_vector(upside_down.attitude_q, E_Z)[2]) > 0.97


def test_excess_horizontal_acceleration_keeps_altitude_and_direction() -> None:
    """|t| > f_max: horizontal shortened, vertical kept (a_z = 0 still holds), heading kept."""
    a = np.array([30.0, 40.0, 0.0])
    sp = attitude_rate_setpoint(PARAMS, a, np.zeros(3), 0.0, 0.0)
    assert sp.thrust_saturated
    assert sp.thrust_m_s2 == pytest.approx(PARAMS.f_max_m_s2)
    acc = rot.rotate_vector(sp.attitude_q, E_Z) * sp.thrust_m_s2 - GRAVITY_M_S2 * E_Z
    assert acc[2] == pytest.approx(0.0, abs=1e-9)
    h = math.sqrt(PARAMS.f_max_m_s2**2 - GRAVITY_M_S2**2)
    np.testing.assert_allclose(acc[:2], h * np.array([0.6, 0.8]), atol=1e-9)
    assert sp.thrust_norm == pytest.approx(1.0)


def test_full_thrust_caps_when_f_max_exceeds_it() -> None:
    """f_max above g / hover_thrust: the usable thrust is normalised thrust 1."""
    params = FlatnessParams(0.5, 5.0, 40.0, 20.0)
    sp = attitude_rate_setpoint(params, np.array([0.0, 0.0, 25.0]), np.zeros(3), 0.0, 0.0)
    assert sp.thrust_saturated
    assert sp.thrust_norm == 1.0
    assert sp.thrust_m_s2 == pytest.approx(GRAVITY_M_S2 / 0.5)


def test_body_rate_is_clamped_to_omega_max_by_norm() -> None:
    params = FlatnessParams(0.5, 5.0, 19.0, omega_max_rad_s=2.0)
    jerk = np.array([300.0, -200.0, 0.0])
    free = attitude_rate_setpoint(PARAMS, np.zeros(3), jerk, 0.0, 1.0)
    clamped = attitude_rate_setpoint(params, np.zeros(3), jerk, 0.0, 1.0)
    assert np.linalg.norm(free.body_rates_rad_s) > 2.0
    assert clamped.rate_saturated and not clamped.thrust_saturated
    assert np.linalg.norm(clamped.body_rates_rad_s) == pytest.approx(2.0)
    unit = free.body_rates_rad_s / np.linalg.norm(free.body_rates_rad_s)
    np.testing.assert_allclose(clamped.body_rates_rad_s, 2.0 * unit)


def test_attitude_feedback_decays_like_its_closed_form() -> None:
    """Hover, start tilted by theta0: with e = 2 sin(theta/2) n and omega = K e,
    d theta/dt = -2 K sin(theta/2), so tan(theta/4) = tan(theta0/4) exp(-K t)."""
    K, theta0, dt = PARAMS.attitude_gain_1_s, 0.6, 1e-3
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    q_d = rot.quat_from_yaw(0.4)
    q = rot.quat_multiply(q_d, rot.quat_from_rotation_vector(theta0 * axis))
    for k in range(1, 801):
        sp = attitude_rate_setpoint(PARAMS, np.zeros(3), np.zeros(3), 0.4, 0.0, q)
        q = rot.integrate_body_rate(q, sp.body_rates_rad_s, dt)
        if k % 200 == 0:
            theta = float(
                np.linalg.norm(
                    Rotation.from_quat(
                        rot.quat_multiply(rot.quat_conjugate(q_d), q)[[1, 2, 3, 0]]
                    ).as_rotvec()
                )
            )
            expected = 4 * math.atan(math.tan(theta0 / 4) * math.exp(-K * k * dt))
            assert theta == pytest.approx(expected, rel=2e-2)


def test_feedback_vanishes_on_the_desired_attitude() -> None:
    flat = figure_eight(2.0)
    args = (PARAMS, flat.acceleration_m_s2, flat.jerk_m_s3, flat.yaw_rad, flat.yaw_rate_rad_s)
    open_loop = attitude_rate_setpoint(*args)
    closed = attitude_rate_setpoint(*args, measured_attitude_q=-open_loop.attitude_q)
    np.testing.assert_allclose(closed.body_rates_rad_s, open_loop.body_rates_rad_s, atol=1e-12)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"hover_thrust": 1.2},
        {"f_min_m_s2": 30.0},
        {"omega_max_rad_s": 0.0},
        {"attitude_gain_1_s": -1.0},
        {"hover_thrust": 0.1, "f_min_m_s2": 120.0, "f_max_m_s2": 130.0},
    ],
)
def test_invalid_params_are_refused(kwargs: dict[str, float]) -> None:
    base = {"hover_thrust": 0.5, "f_min_m_s2": 5.0, "f_max_m_s2": 19.0, "omega_max_rad_s": 20.0}
    with pytest.raises(ValueError):
        FlatnessParams(**{**base, **kwargs})


def test_non_finite_input_is_refused() -> None:
    with pytest.raises(ValueError):
        attitude_rate_setpoint(PARAMS, np.array([0.0, math.nan, 0.0]), np.zeros(3), 0.0, 0.0)
    with pytest.raises(ValueError):
        attitude_rate_setpoint(PARAMS, np.zeros(3), np.zeros(3), math.inf, 0.0)


def test_desired_attitude_is_the_heading_frame_of_the_thrust() -> None:
    """Oracle: scipy's Rotation of ``q_d`` has z axis ``t / |t|`` (``t = a + g e_z``), x axis in
    the vertical plane through ``x_c = (cos psi, sin psi, 0)`` pointing along it, z-y-x yaw psi."""
    rng = np.random.default_rng(21)
    for _ in range(300):
        a = rng.uniform([-6.0, -6.0, -4.0], [6.0, 6.0, 6.0])
        yaw = float(rng.uniform(-2.0 * math.pi, 2.0 * math.pi))
        sp = attitude_rate_setpoint(PARAMS, a, rng.normal(0.0, 3.0, 3), yaw, 0.0)
        assert not sp.thrust_saturated
        assert sp.attitude_q[0] >= 0.0
        U = _scipy(sp.attitude_q).as_matrix()
        t = a + GRAVITY_M_S2 * E_Z
        np.testing.assert_allclose(U[:, 2], t / np.linalg.norm(t), atol=1e-12)
        x_c = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        y_c = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        assert abs(U[:, 0] @ y_c) < 1e-12 and U[:, 0] @ x_c > 0.0
        assert math.remainder(_scipy(sp.attitude_q).as_euler("ZYX")[0] - yaw, 2 * math.pi) == (
            pytest.approx(0.0, abs=1e-12)
        )


def test_attitude_feedback_is_the_matrix_form() -> None:
    """``omega = U^T U_d omega_ff + K e`` written with the vectorised helpers (checked against
    scipy above) equals the conversion's own, for random measured attitudes."""
    params = FlatnessParams(0.5, 5.0, 2 * GRAVITY_M_S2, omega_max_rad_s=1e6)
    rng = np.random.default_rng(22)
    for q_m in _random_quats(200, 23):
        a, j = rng.uniform(-5.0, 5.0, 3), rng.normal(0.0, 5.0, 3)
        yaw, yaw_rate = float(rng.uniform(-3.0, 3.0)), float(rng.normal())
        ff = attitude_rate_setpoint(params, a, j, yaw, yaw_rate)
        fb = attitude_rate_setpoint(params, a, j, yaw, yaw_rate, 3.0 * q_m)  # any norm
        U, U_d = rot.quat_to_matrix(q_m), rot.quat_to_matrix(ff.attitude_q)
        expected = U.T @ U_d @ ff.body_rates_rad_s + params.attitude_gain_1_s * rot.attitude_error(
            q_m, ff.attitude_q
        )
        np.testing.assert_allclose(fb.body_rates_rad_s, expected, atol=1e-12)
        np.testing.assert_array_equal(fb.attitude_q, ff.attitude_q)


def test_zero_measured_quaternion_is_refused() -> None:
    with pytest.raises(ValueError, match="quaternion"):
        attitude_rate_setpoint(PARAMS, np.zeros(3), np.zeros(3), 0.0, 0.0, np.zeros(4))
    with pytest.raises(ValueError, match="quaternion"):
        attitude_rate_setpoint(PARAMS, np.zeros(3), np.zeros(3), 0.0, 0.0, np.ones(3))


# --- rotation helpers against scipy --------------------------------------------------------------


def _random_quats(n: int, seed: int) -> FloatArray:
    return rot.quat_normalize(np.random.default_rng(seed).normal(size=(n, 4)))


def _scipy(q: FloatArray) -> Rotation:
    return Rotation.from_quat(q[..., [1, 2, 3, 0]])


def test_rotation_helpers_agree_with_scipy() -> None:
    rng = np.random.default_rng(1)
    p, q = _random_quats(500, 2), _random_quats(500, 3)
    v = rng.normal(size=(500, 3))
    np.testing.assert_allclose(rot.quat_to_matrix(q), _scipy(q).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(rot.rotate_vector(q, v), _scipy(q).apply(v), atol=1e-12)
    np.testing.assert_allclose(
        rot.quat_to_matrix(rot.quat_multiply(p, q)), (_scipy(p) * _scipy(q)).as_matrix(), atol=1e-12
    )
    np.testing.assert_allclose(
        rot.quat_to_matrix(rot.quat_conjugate(q)), _scipy(q).inv().as_matrix(), atol=1e-12
    )
    np.testing.assert_allclose(
        rot.quat_to_matrix(rot.quat_from_rotation_vector(v)),
        Rotation.from_rotvec(v).as_matrix(),
        atol=1e-12,
    )
    np.testing.assert_allclose(rot.yaw_of_quat(q), _scipy(q).as_euler("ZYX")[:, 0], atol=1e-12)
    yaw = rng.uniform(-4, 4, size=50)
    np.testing.assert_allclose(
        rot.quat_to_matrix(rot.quat_from_yaw(yaw)),
        Rotation.from_euler("z", yaw[:, None]).as_matrix(),
        atol=1e-12,
    )
    np.testing.assert_allclose(rot.skew(v[0]) @ v[1], np.cross(v[0], v[1]), atol=1e-12)
    np.testing.assert_allclose(rot.vee(rot.skew(v)), v, atol=1e-15)


def test_matrix_to_quat_round_trips_including_half_turns() -> None:
    half_turns = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0.6, 0.8, 0]], dtype=float)
    q = np.vstack([_random_quats(500, 4), half_turns])
    back = rot.matrix_to_quat(rot.quat_to_matrix(q))
    assert np.all(back[:, 0] >= 0.0)
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=-1)), 1.0, atol=1e-12)


def test_integrate_body_rate_is_a_constant_rate_turn() -> None:
    """Constant omega for time T turns by |omega| T about omega (and matches many small steps)."""
    q0 = _random_quats(1, 5)[0]
    omega = np.array([0.3, -1.1, 2.0])
    one = rot.integrate_body_rate(q0, omega, 1.5)
    expected = _scipy(q0) * Rotation.from_rotvec(omega * 1.5)
    np.testing.assert_allclose(rot.quat_to_matrix(one), expected.as_matrix(), atol=1e-12)
    many = q0
    for _ in range(1000):
        many = rot.integrate_body_rate(many, omega, 1.5e-3)
    np.testing.assert_allclose(rot.quat_to_matrix(many), expected.as_matrix(), atol=1e-10)


def test_attitude_error_is_the_small_rotation_and_takes_the_short_way() -> None:
    q = _random_quats(1, 6)[0]
    delta = np.array([0.01, -0.02, 0.015])
    q_d = rot.quat_multiply(q, rot.quat_from_rotation_vector(delta))
    np.testing.assert_allclose(rot.attitude_error(q, q_d), delta, atol=1e-6)
    np.testing.assert_allclose(rot.attitude_error(q, -q_d), delta, atol=1e-6)
    U, U_d = rot.quat_to_matrix(q), rot.quat_to_matrix(q_d)
    np.testing.assert_allclose(rot.vee(U.T @ U_d - U_d.T @ U) / 2, delta, atol=1e-5)
    with pytest.raises(ValueError):
        rot.quat_normalize(np.zeros(4))
