"""Quintic point-to-rest profiles: boundary conditions, derivatives by finite differences,
limits on dense samples, MPC windows and their floors, the braking point."""

from __future__ import annotations

import numpy as np
import pytest

from mission_service.core.profiles import (
    NO_FLOOR_M,
    QuinticSegment,
    blend_onto,
    braking_point,
    quintic_to_rest,
)
from mission_service.core.terrain_gen import fractal_terrain
from mission_service.types import FloatArray

SPEED, ACC, JERK = 2.0, 10.0, 35.0

CASES = [
    # (p0, v0, a0, p1): from rest (take-off), moving (brake), moving and accelerating.
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 5.0)),
    ((1.0, 2.0, 8.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (7.0, -4.0, 3.0)),
    ((3.0, 3.0, 6.0), (1.5, -1.0, 0.2), (0.0, 0.0, 0.0), (5.0, 1.0, 6.0)),
    ((0.0, 0.0, 5.0), (2.0, 0.0, 0.0), (-1.0, 0.5, 0.0), (1.0, 0.0, 5.0)),
]


def _segment(case: tuple[tuple[float, ...], ...], start_s: float = 3.0) -> QuinticSegment:
    p0, v0, a0, p1 = (np.array(c) for c in case)
    return quintic_to_rest(
        start_s, p0, v0, a0, p1, speed_max_m_s=SPEED, acc_max_m_s2=ACC, jerk_max_m_s3=JERK
    )


@pytest.mark.parametrize("case", CASES)
def test_boundary_conditions(case: tuple[tuple[float, ...], ...]) -> None:
    seg = _segment(case)
    p0, v0, a0, p1 = (np.array(c) for c in case)
    p, v, a, _ = seg.sample(seg.t0_s)
    np.testing.assert_allclose(p, p0, atol=1e-12)
    np.testing.assert_allclose(v, v0, atol=1e-12)
    np.testing.assert_allclose(a, a0, atol=1e-12)
    for t in (seg.t_end_s, seg.t_end_s + 5.0):
        p, v, a, j = seg.sample(t)
        np.testing.assert_allclose(p, p1, atol=1e-9)
        np.testing.assert_allclose(v, 0.0, atol=1e-9)
        np.testing.assert_allclose(a, 0.0, atol=1e-9)
    # A quintic's jerk at arrival is not zero; at rest afterwards it is.
    np.testing.assert_array_equal(j, 0.0)
    # Before the start it holds the start state's position.
    np.testing.assert_allclose(seg.sample(seg.t0_s - 1.0)[0], p0, atol=1e-12)


@pytest.mark.parametrize("case", CASES)
def test_finite_differences_match_derivatives(case: tuple[tuple[float, ...], ...]) -> None:
    seg = _segment(case)
    h = 1e-4
    ts = np.linspace(seg.t0_s + 0.01, seg.t_end_s - 0.01, 41)
    p_hi, v_hi, a_hi, _ = seg.sample_many(ts + h)
    p_lo, v_lo, a_lo, _ = seg.sample_many(ts - h)
    _, v, a, j = seg.sample_many(ts)
    np.testing.assert_allclose((p_hi - p_lo) / (2 * h), v, atol=1e-6)
    np.testing.assert_allclose((v_hi - v_lo) / (2 * h), a, atol=1e-5)
    np.testing.assert_allclose((a_hi - a_lo) / (2 * h), j, atol=1e-4)


@pytest.mark.parametrize("case", CASES)
def test_limits_hold_on_dense_samples(case: tuple[tuple[float, ...], ...]) -> None:
    seg = _segment(case)
    _, v0, a0, _ = (np.array(c) for c in case)
    ts = np.linspace(seg.t0_s, seg.t_end_s, 20001)
    _, v, a, j = seg.sample_many(ts)
    # The same allowance the function grants: never faster than the limit plus the start speed.
    assert np.abs(v).max() <= SPEED * 1.0001 + np.abs(v0).max()
    assert np.abs(a[1:]).max() <= max(ACC, np.abs(a0).max()) * 1.0001
    assert np.abs(j).max() <= JERK * 1.0001


def test_from_rest_speed_is_bounded_as_a_vector() -> None:
    """From rest the path is a straight line; its speed peaks at 1.875 D / T <= v_max."""
    seg = _segment(CASES[1])
    ts = np.linspace(seg.t0_s, seg.t_end_s, 20001)
    _, v, _, _ = seg.sample_many(ts)
    speed = np.linalg.norm(v, axis=1)
    dist = float(np.linalg.norm(np.array(CASES[1][3]) - np.array(CASES[1][0])))
    assert speed.max() <= SPEED * 1.0001
    assert speed.max() == pytest.approx(1.875 * dist / seg.duration_s, rel=1e-6)


def test_shortest_duration_from_rest_is_the_binding_limit() -> None:
    """From rest over D = 5 m: T = max(1.875 D / v, sqrt(5.77 D / a), cbrt(60 D / j))."""
    seg = _segment(CASES[0])
    d = 5.0
    expected = max(1.875 * d / SPEED, np.sqrt(5.77 * d / ACC), np.cbrt(60 * d / JERK))
    assert seg.duration_s == pytest.approx(expected, rel=1e-9)


def test_window_rows_and_no_floor() -> None:
    seg = _segment(CASES[1])
    t0, dt, n = seg.t0_s + 0.37, 0.1, 5
    w = seg.window(t0, dt, n, tracking_bound_m=0.3)
    assert w.position_m.shape == (n + 1, 3)
    assert w.t0_s == t0 and w.dt_s == dt
    for k in range(n + 1):
        p, v, a, _ = seg.sample(t0 + k * dt)
        np.testing.assert_allclose(w.position_m[k], p, atol=1e-12)
        np.testing.assert_allclose(w.velocity_m_s[k], v, atol=1e-12)
        np.testing.assert_allclose(w.acceleration_m_s2[k], a, atol=1e-12)
    np.testing.assert_array_equal(w.floor_z_m, np.full(n + 1, NO_FLOOR_M))


def test_window_floor_is_terrain_plus_clearance() -> None:
    terrain = fractal_terrain(16, seed=4, relief_m=6.0)
    p0, p1 = np.array([2.3, 3.1, 9.0]), np.array([11.6, 9.2, 9.5])
    seg = quintic_to_rest(
        0.0,
        p0,
        np.zeros(3),
        np.zeros(3),
        p1,
        speed_max_m_s=SPEED,
        acc_max_m_s2=ACC,
        jerk_max_m_s3=JERK,
        floor_z=terrain.height_at,
        clearance_m=1.5,
    )
    w = seg.window(1.0, 0.2, 8, tracking_bound_m=0.3)
    for k in range(9):
        x, y = w.position_m[k, :2]
        assert w.floor_z_m[k] == pytest.approx(float(_bilinear(terrain.heights_m, x, y)) + 1.5)


def _bilinear(h: FloatArray, x: float, y: float) -> float:
    """Independent bilinear interpolation on a unit grid (cell (ix, iy) at x = ix, y = iy)."""
    ix, iy = int(np.floor(x)), int(np.floor(y))
    u, v = x - ix, y - iy
    return float(
        (1 - u) * (1 - v) * h[iy, ix]
        + u * (1 - v) * h[iy, ix + 1]
        + (1 - u) * v * h[iy + 1, ix]
        + u * v * h[iy + 1, ix + 1]
    )


def test_braking_point_analytic() -> None:
    # |v| = 5 m/s at 2.5 m/s^2 stops after v^2 / (2 a) = 5 m along v.
    p = braking_point(np.array([1.0, 2.0, 3.0]), np.array([3.0, -4.0, 0.0]), 2.5)
    np.testing.assert_allclose(p, [1.0 + 3.0, 2.0 - 4.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(braking_point(np.ones(3), np.zeros(3), 1.0), np.ones(3))


def test_braking_point_matches_integrated_constant_deceleration() -> None:
    p0, v0, acc = np.array([0.0, 0.0, 10.0]), np.array([1.2, 0.7, -0.4]), 3.0
    direction = v0 / np.linalg.norm(v0)
    t_stop = float(np.linalg.norm(v0)) / acc
    # p(t) = p0 + v0 t - a d t^2 / 2 evaluated at the stop time.
    integrated = p0 + v0 * t_stop - 0.5 * acc * direction * t_stop**2
    np.testing.assert_allclose(braking_point(p0, v0, acc), integrated, atol=1e-12)


def test_blend_joins_a_late_plan_without_a_jump_and_becomes_it() -> None:
    # The base: a straight line at 2 m/s along x from t = 0 (a "new plan" that started earlier).
    base = quintic_to_rest(
        0.0,
        np.zeros(3),
        np.array([2.0, 0.0, 0.0]),
        np.zeros(3),
        np.array([40.0, 0.0, 5.0]),
        speed_max_m_s=2.0,
        acc_max_m_s2=2.0,
        jerk_max_m_s3=10.0,
    )
    # The state flown when it arrives: 0.4 m off to the side, moving diagonally.
    t_join = 3.0
    p0 = base.sample(t_join)[0] + np.array([0.0, 0.4, 0.1])
    v0 = np.array([1.6, 1.0, 0.0])
    a0 = np.array([0.2, -0.5, 0.0])
    ref = blend_onto(base, t_join, p0, v0, a0, acc_max_m_s2=2.0, jerk_max_m_s3=20.0)
    p, v, a, _ = ref.sample(t_join)
    np.testing.assert_allclose(p, p0, atol=1e-12)
    np.testing.assert_allclose(v, v0, atol=1e-12)
    np.testing.assert_allclose(a, a0, atol=1e-12)
    after = t_join + ref.duration_s + 0.1
    for got, want in zip(ref.sample(after), base.sample(after), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-12)
    # Finite differences of the blended position give its velocity and acceleration.
    h = 1e-4
    for t in np.linspace(t_join + 0.01, t_join + ref.duration_s - 0.01, 25):
        pm, pp = ref.sample(t - h)[0], ref.sample(t + h)[0]
        p_, v_, a_, _ = ref.sample(t)
        np.testing.assert_allclose((pp - pm) / (2 * h), v_, atol=1e-6)
        np.testing.assert_allclose((pp - 2 * p_ + pm) / h**2, a_, atol=1e-3)
    # The window's rows are the sampled reference, with the base's floor.
    w = ref.window(t_join, 0.1, 5, 0.3)
    for k in range(6):
        np.testing.assert_allclose(w.position_m[k], ref.sample(t_join + 0.1 * k)[0], atol=1e-12)
