"""Physics of the SITL stub against analytic results (eq. 2.1-2.3, first-order actuators)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sitl_stub.cli import terrain_ground
from sitl_stub.dynamics import QuadState, Simulator
from sitl_stub.params import GRAVITY_M_S2, VehicleParams
from sitl_stub.terrain import GridTerrain

G = GRAVITY_M_S2


def _airborne(down_m: float = -1000.0, **kwargs: object) -> QuadState:
    return QuadState(position_ned_m=np.array([0.0, 0.0, down_m]), **kwargs)  # type: ignore[arg-type]


def test_hover_thrust_holds_altitude() -> None:
    params = VehicleParams(hover_thrust=0.42, drag_1_s=0.0)
    sim = Simulator(params, state=_airborne(-10.0, thrust_norm=0.42))
    for _ in range(250):
        state = sim.step(0.42, np.zeros(3), 0.02)
        assert abs(state.position_ned_m[2] + 10.0) < 0.01
    assert sim.t_s == pytest.approx(5.0)
    assert np.linalg.norm(state.velocity_ned_m_s) < 1e-9


def test_zero_thrust_is_free_fall() -> None:
    sim = Simulator(VehicleParams(drag_1_s=0.0), state=_airborne())
    t = 5.0
    state = sim.step(0.0, np.zeros(3), t)
    fallen = state.position_ned_m[2] + 1000.0
    assert fallen == pytest.approx(G * t * t / 2.0, rel=1e-6)
    assert state.velocity_ned_m_s[2] == pytest.approx(G * t, rel=1e-6)
    assert abs(state.position_ned_m[0]) < 1e-12 and abs(state.position_ned_m[1]) < 1e-12


def test_linear_drag_free_fall_matches_exponential() -> None:
    """``v(t) = g/k (1 - exp(-k t))``, ``d(t) = g/k t - g/k^2 (1 - exp(-k t))``."""
    k = 0.1
    sim = Simulator(VehicleParams(drag_1_s=k), state=_airborne())
    t = 4.0
    state = sim.step(0.0, np.zeros(3), t)
    v = G / k * (1.0 - math.exp(-k * t))
    d = G / k * t - G / k**2 * (1.0 - math.exp(-k * t))
    assert state.velocity_ned_m_s[2] == pytest.approx(v, rel=1e-8)
    assert state.position_ned_m[2] + 1000.0 == pytest.approx(d, rel=1e-8)


def test_drag_acts_on_air_relative_velocity() -> None:
    """Hovering in a constant wind the vehicle drifts with ``v(t) = w (1 - exp(-k t))``."""
    k = 0.1
    wind = (3.0, -2.0, 0.0)
    params = VehicleParams(drag_1_s=k, wind_ned_m_s=wind, hover_thrust=0.5)
    sim = Simulator(params, state=_airborne(-50.0, thrust_norm=0.5))
    t = 3.0
    state = sim.step(0.5, np.zeros(3), t)
    expected = np.array(wind) * (1.0 - math.exp(-k * t))
    np.testing.assert_allclose(state.velocity_ned_m_s, expected, rtol=1e-8, atol=1e-12)


def test_constant_body_rate_turns_at_that_rate() -> None:
    omega = np.array([0.3, -0.2, 0.5])
    sim = Simulator(VehicleParams(), state=_airborne(body_rates_frd_rad_s=omega.copy()))
    t = 2.0
    state = sim.step(0.0, omega, t)
    q = state.attitude_q
    got = Rotation.from_quat([q[1], q[2], q[3], q[0]])
    expected = Rotation.from_rotvec(omega * t)
    assert (got.inv() * expected).magnitude() < 1e-9
    assert 2.0 * math.acos(min(1.0, abs(q[0]))) == pytest.approx(np.linalg.norm(omega) * t)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)


def test_body_rate_axes_are_frd_into_ned() -> None:
    """A positive pitch rate (FRD y) tilts the nose up: body x gains an upward (-z) part."""
    sim = Simulator(VehicleParams(), state=_airborne(body_rates_frd_rad_s=np.array([0, 0.5, 0])))
    state = sim.step(0.0, np.array([0.0, 0.5, 0.0]), 1.0)
    nose = Rotation.from_quat(np.roll(state.attitude_q, -1)).apply([1.0, 0.0, 0.0])
    np.testing.assert_allclose(nose, [math.cos(0.5), 0.0, -math.sin(0.5)], atol=1e-9)


@pytest.mark.parametrize("tau", [0.02, 0.05])
def test_rate_response_has_its_time_constant(tau: float) -> None:
    sim = Simulator(VehicleParams(tau_rate_s=tau), state=_airborne())
    state = sim.step(0.0, np.array([1.0, -2.0, 0.5]), tau)
    np.testing.assert_allclose(
        state.body_rates_frd_rad_s, np.array([1.0, -2.0, 0.5]) * (1.0 - math.exp(-1.0)), rtol=1e-9
    )


def test_thrust_response_has_its_time_constant() -> None:
    sim = Simulator(VehicleParams(tau_thrust_s=0.03), state=_airborne())
    state = sim.step(0.8, np.zeros(3), 0.03)
    assert state.thrust_norm == pytest.approx(0.8 * (1.0 - math.exp(-1.0)), rel=1e-9)


def test_rate_setpoints_are_clipped() -> None:
    sim = Simulator(VehicleParams(max_rate_rad_s=2.0, tau_rate_s=0.01), state=_airborne())
    state = sim.step(0.0, np.array([50.0, -50.0, 1.0]), 0.5)
    np.testing.assert_allclose(state.body_rates_frd_rad_s, [2.0, -2.0, 1.0], rtol=1e-9)


def test_ground_contact_flat() -> None:
    sim = Simulator(VehicleParams(), state=_airborne(-2.0))
    for _ in range(300):
        state = sim.step(0.1, np.array([0.5, 0.0, 0.0]), 0.01)
        assert state.position_ned_m[2] <= 0.0
    assert state.on_ground
    assert state.position_ned_m[2] == 0.0
    assert np.all(state.velocity_ned_m_s == 0.0)
    assert abs(state.attitude_q[1]) < 1e-12 and abs(state.attitude_q[2]) < 1e-12


def test_ground_contact_on_a_slope_never_below_ground() -> None:
    def ground(n: float, e: float) -> float:
        return -0.3 * n + 0.1 * e

    start = QuadState(
        position_ned_m=np.array([0.0, 0.0, -3.0]), velocity_ned_m_s=np.array([4.0, -2.0, 1.0])
    )
    sim = Simulator(VehicleParams(), state=start, ground_down_m=ground)
    for _ in range(200):
        state = sim.step(0.2, np.zeros(3), 0.01)
        n, e, d = state.position_ned_m
        assert d <= ground(n, e) + 1e-12
    assert state.on_ground
    assert state.position_ned_m[2] == pytest.approx(ground(*state.position_ned_m[:2]))


def test_start_below_ground_is_lifted_onto_it_and_thrust_lifts_off() -> None:
    sim = Simulator(
        VehicleParams(hover_thrust=0.5), state=_airborne(5.0), ground_down_m=lambda n, e: 1.0
    )
    assert sim.state.on_ground and sim.state.position_ned_m[2] == 1.0
    state = sim.step(0.4, np.zeros(3), 1.0)
    assert state.position_ned_m[2] == 1.0
    state = sim.step(0.75, np.zeros(3), 1.0)
    assert not state.on_ground and state.position_ned_m[2] < 0.0


def test_noise_is_seeded_and_only_on_the_report() -> None:
    params = VehicleParams(noise_m=0.5)
    a = Simulator(params, state=_airborne(), seed=3)
    b = Simulator(params, state=_airborne(), seed=3)
    reports_a = np.array([a.measured().position_ned_m for _ in range(2000)])
    reports_b = np.array([b.measured().position_ned_m for _ in range(2000)])
    np.testing.assert_array_equal(reports_a, reports_b)
    assert np.std(reports_a - a.state.position_ned_m, axis=0) == pytest.approx([0.5] * 3, rel=0.1)
    np.testing.assert_array_equal(a.state.position_ned_m, [0.0, 0.0, -1000.0])


def test_terrain_ground_maps_home_to_the_local_origin() -> None:
    """On the plane ``H = 0.2 x - 0.1 y + 5`` with home (10, 20): ``d(n, e) = -(0.2 e - 0.1 n)``."""
    x, y = np.meshgrid(np.arange(40.0), np.arange(50.0))
    terrain = GridTerrain(0.2 * x - 0.1 * y + 5.0, 1.0, 1.0)
    ground = terrain_ground(terrain, 10.0, 20.0)
    for n, e in [(0.0, 0.0), (3.0, -4.5), (-7.25, 11.0)]:
        assert ground(n, e) == pytest.approx(-(0.2 * e - 0.1 * n), abs=1e-12)
