"""ENU/FLU <-> NED/FRD conversions, checked on physical directions (scipy: rotation oracle)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mission_service.adapters import frames
from mission_service.types import FloatArray

RNG_SEED = 11


def _scipy(q: FloatArray) -> Rotation:
    """scipy wants (x, y, z, w)."""
    return Rotation.from_quat(np.asarray(q)[..., [1, 2, 3, 0]])


def _random_quats(n: int) -> FloatArray:
    q = np.random.default_rng(RNG_SEED).normal(size=(n, 4))
    unit: FloatArray = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return unit


@pytest.mark.parametrize(
    ("enu", "ned"),
    [
        ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),  # east
        ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0)),  # north
        ((0.0, 0.0, 1.0), (0.0, 0.0, -1.0)),  # up
    ],
    ids=["east", "north", "up"],
)
def test_world_axes_map_to_the_same_physical_directions(
    enu: tuple[float, ...], ned: tuple[float, ...]
) -> None:
    np.testing.assert_array_equal(frames.enu_to_ned(enu), ned)
    np.testing.assert_array_equal(frames.ned_to_enu(ned), enu)


@pytest.mark.parametrize(
    ("flu", "frd"),
    [
        ((1.0, 0.0, 0.0), (1.0, 0.0, 0.0)),  # forward
        ((0.0, 1.0, 0.0), (0.0, -1.0, 0.0)),  # left = -right
        ((0.0, 0.0, 1.0), (0.0, 0.0, -1.0)),  # up = -down
    ],
    ids=["forward", "left", "up"],
)
def test_body_axes_map_to_the_same_physical_directions(
    flu: tuple[float, ...], frd: tuple[float, ...]
) -> None:
    np.testing.assert_array_equal(frames.flu_to_frd(flu), frd)
    np.testing.assert_array_equal(frames.frd_to_flu(frd), flu)


def test_vector_conversions_round_trip_on_random_batches() -> None:
    v = np.random.default_rng(RNG_SEED).normal(size=(200, 3))
    np.testing.assert_array_equal(frames.ned_to_enu(frames.enu_to_ned(v)), v)
    np.testing.assert_array_equal(frames.frd_to_flu(frames.flu_to_frd(v)), v)
    assert frames.enu_to_ned(v).shape == (200, 3)
    home = np.array([12.0, -7.5, 3.25])
    np.testing.assert_allclose(
        frames.local_ned_to_world_enu(frames.world_enu_to_local_ned(v, home), home), v, atol=1e-12
    )


def test_constant_frame_quaternions_are_the_vector_maps() -> None:
    v = np.random.default_rng(RNG_SEED).normal(size=(20, 3))
    np.testing.assert_allclose(_scipy(frames.Q_NED_ENU).apply(v), frames.enu_to_ned(v), atol=1e-15)
    np.testing.assert_allclose(_scipy(frames.Q_FLU_FRD).apply(v), frames.frd_to_flu(v), atol=1e-15)


def _check_rotates_alike(q_enu_flu: FloatArray, v_flu: FloatArray) -> FloatArray:
    """``q_NED_FRD`` of ``q_ENU_FLU`` (batch or one) rotates ``v`` as scipy says, and converts
    back; returns it."""
    q_ned_frd = frames.quat_enu_flu_to_ned_frd(q_enu_flu)
    np.testing.assert_allclose(
        _scipy(q_ned_frd).apply(frames.flu_to_frd(v_flu)),
        frames.enu_to_ned(_scipy(q_enu_flu).apply(v_flu)),
        atol=1e-12,
    )
    np.testing.assert_allclose(frames.quat_ned_frd_to_enu_flu(q_ned_frd), q_enu_flu, atol=1e-12)
    return q_ned_frd


def test_attitude_rotates_the_same_physical_vector_in_both_frame_pairs() -> None:
    """v_ENU = q_ENU_FLU v_FLU  <=>  enu_to_ned(v_ENU) = q_NED_FRD flu_to_frd(v_FLU)."""
    q_enu_flu = _random_quats(300)
    v_flu = np.random.default_rng(RNG_SEED + 1).normal(size=(300, 3))
    q_ned_frd = _check_rotates_alike(q_enu_flu, v_flu)
    q_back = frames.quat_enu_flu_to_ned_frd(frames.quat_ned_frd_to_enu_flu(q_ned_frd))
    np.testing.assert_allclose(q_back, q_ned_frd, atol=1e-12)
    for q, v in zip(q_enu_flu[:20], v_flu[:20], strict=True):  # one attitude, as the loop has
        _check_rotates_alike(q, v)


@pytest.mark.parametrize(
    ("yaw_enu_deg", "yaw_ned_deg"), [(0.0, 90.0), (90.0, 0.0), (180.0, -90.0), (-45.0, 135.0)]
)
def test_enu_heading_is_ned_heading_from_north(yaw_enu_deg: float, yaw_ned_deg: float) -> None:
    """Nose east (ENU yaw 0, counter-clockwise from east) is NED yaw +90 (clockwise from north)."""
    q_enu = Rotation.from_euler("ZYX", [yaw_enu_deg, 0.0, 0.0], degrees=True).as_quat()[
        [3, 0, 1, 2]
    ]
    q_ned = frames.quat_enu_flu_to_ned_frd(q_enu)
    yaw, pitch, roll = _scipy(q_ned).as_euler("ZYX", degrees=True)
    assert math.remainder(yaw - yaw_ned_deg, 360.0) == pytest.approx(0.0, abs=1e-9)
    assert roll == pytest.approx(0.0, abs=1e-9)
    assert pitch == pytest.approx(0.0, abs=1e-9)


def test_nose_up_in_ned_is_nose_up_in_enu() -> None:
    """PX4 pitch +10 deg (z-y-x Euler, nose up), heading north: the nose points north and up."""
    q_ned = Rotation.from_euler("ZYX", [0.0, 10.0, 0.0], degrees=True).as_quat()[[3, 0, 1, 2]]
    nose_enu = _scipy(frames.quat_ned_frd_to_enu_flu(q_ned)).apply([1.0, 0.0, 0.0])
    angle = math.radians(10.0)
    np.testing.assert_allclose(nose_enu, [0.0, math.cos(angle), math.sin(angle)], atol=1e-12)


@pytest.mark.parametrize(
    ("rate_flu", "axis", "sign"),
    [
        ((0.3, 0.0, 0.0), 0, 1.0),  # roll right-wing-down in both
        ((0.0, 0.3, 0.0), 1, -1.0),  # FLU +q is nose down: FRD pitch rate negative
        ((0.0, 0.0, 0.3), 2, -1.0),  # FLU +r turns left: FRD yaw rate negative
    ],
    ids=["roll", "pitch", "yaw"],
)
def test_body_rates_turn_the_vehicle_the_same_physical_way(
    rate_flu: tuple[float, float, float], axis: int, sign: float
) -> None:
    """Turn 1 s at the rate in each frame pair (exp map by scipy): the same physical attitude."""
    q0_enu = _random_quats(1)[0]
    rate_frd = frames.flu_to_frd(rate_flu)
    assert rate_frd[axis] == pytest.approx(sign * 0.3)
    after_enu = _scipy(q0_enu) * Rotation.from_rotvec(rate_flu)
    after_ned = _scipy(frames.quat_enu_flu_to_ned_frd(q0_enu)) * Rotation.from_rotvec(rate_frd)
    q_after_enu = after_enu.as_quat()[[3, 0, 1, 2]]
    q_expected = frames.quat_enu_flu_to_ned_frd(q_after_enu)
    assert abs(float(np.dot(after_ned.as_quat()[[3, 0, 1, 2]], q_expected))) == pytest.approx(1.0)


def test_pitch_rate_sign_by_the_nose() -> None:
    """Level, nose north: +0.1 rad FLU pitch puts the nose down (ENU z < 0), and the FRD rate of
    the same turn puts the nose down in NED (z > 0)."""
    q_level_north = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    nose_enu = (_scipy(q_level_north) * Rotation.from_rotvec([0.0, 0.1, 0.0])).apply([1.0, 0, 0])
    assert nose_enu[2] < -0.09
    q_ned = frames.quat_enu_flu_to_ned_frd(q_level_north)
    turn_frd = Rotation.from_rotvec(frames.flu_to_frd([0.0, 0.1, 0.0]))
    nose_ned = (_scipy(q_ned) * turn_frd).apply([1.0, 0.0, 0.0])
    assert nose_ned[2] > 0.09
    np.testing.assert_allclose(nose_ned, frames.enu_to_ned(nose_enu), atol=1e-12)


def test_local_ned_position_is_offset_by_the_home_point() -> None:
    """1 m north, 2 m east, 3 m above the home point (10, 20) whose ground is at 3.5 m."""
    home = np.array([10.0, 20.0, 3.5])
    world = frames.local_ned_to_world_enu([1.0, 2.0, -3.0], home)
    np.testing.assert_allclose(world, [12.0, 21.0, 6.5])
    np.testing.assert_allclose(frames.world_enu_to_local_ned(world, home), [1.0, 2.0, -3.0])
