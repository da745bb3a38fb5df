"""Disturbance observer: pole placement (numpy eigenvalues) and convergence on an exact plant."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mission_service.core.estimator import DisturbanceObserver, ObserverParams, observer_gains


@pytest.mark.parametrize("dt", [0.005, 0.02, 0.1])
def test_error_poles_are_where_the_time_constants_put_them(dt: float) -> None:
    params = ObserverParams(velocity_time_constant_s=0.1, disturbance_time_constant_s=0.5)
    l1, l2 = observer_gains(dt, params)
    f = np.array([[1.0, dt], [0.0, 1.0]])
    gain = np.array([[l1], [l2]])
    h = np.array([[1.0, 0.0]])
    poles = np.sort(np.linalg.eigvals((np.eye(2) - gain @ h) @ f).real)
    expected = np.sort([math.exp(-dt / 0.1), math.exp(-dt / 0.5)])
    np.testing.assert_allclose(poles, expected, rtol=1e-9)


def test_constant_disturbance_is_recovered() -> None:
    rng = np.random.default_rng(5)
    d_true = np.array([0.5, -0.3, 0.2])
    obs = DisturbanceObserver()
    v = np.zeros(3)
    dt = 0.02
    a_cmd = np.zeros(3)
    for _ in range(500):  # 10 s
        est = obs.update(v, a_cmd, dt)
        a_cmd = rng.normal(0.0, 1.0, 3)
        v = v + dt * (a_cmd + d_true)  # exact: constant acceleration over dt
    est = obs.update(v, a_cmd, dt)
    np.testing.assert_allclose(est.disturbance_m_s2, d_true, atol=1e-6)
    np.testing.assert_allclose(est.velocity_m_s, v, atol=1e-6)
    np.testing.assert_allclose(est.acceleration_m_s2, a_cmd + d_true, atol=1e-6)


def test_first_and_non_finite_updates_reinitialise_velocity() -> None:
    obs = DisturbanceObserver()
    first = obs.update(np.array([1.0, 2.0, 3.0]), np.zeros(3), 0.02)
    np.testing.assert_array_equal(first.velocity_m_s, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(first.disturbance_m_s2, np.zeros(3))
    bad = obs.update(np.array([np.nan, 2.0, 3.0]), np.zeros(3), 0.02)
    assert np.isfinite(bad.velocity_m_s).all() and np.isfinite(bad.disturbance_m_s2).all()


def test_disturbance_estimate_is_bounded() -> None:
    obs = DisturbanceObserver(ObserverParams(max_disturbance_m_s2=1.0))
    obs.update(np.zeros(3), np.zeros(3), 0.02)
    est = obs.update(np.full(3, 100.0), np.zeros(3), 0.02)  # a velocity jump: huge innovation
    assert np.all(np.abs(est.disturbance_m_s2) <= 1.0)
