"""Guidance laws of thesis ch. 4: path geometry against analytic results, VTP/NLGL targets, and
closed loops with a kinematic vehicle whose cross-track error is measured on the exact curves."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from mission_service.core.guidance import (
    GuidanceLaw,
    LoiterOrbit,
    Nlgl,
    Path2D,
    Polyline,
    StraightLine,
    Vtp,
    cross_track_m,
    guidance_command,
    guidance_reference,
    lateral_acceleration_m_s2,
    sine_wave,
)
from mission_service.types import FloatArray

GAMMAS = [math.pi / 6, math.pi / 4, math.pi / 3]
V = 2.0  # thesis Table 4.1


def _rot(theta: float) -> FloatArray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


# ----------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("seed", range(20))
def test_line_circle_intersections_analytic(seed: int) -> None:
    rng = np.random.default_rng(seed)
    theta = rng.uniform(-math.pi, math.pi)
    a = rng.uniform(-10, 10, size=2)
    line = StraightLine(a, 3.0 * np.array([math.cos(theta), math.sin(theta)]))
    centre = rng.uniform(-10, 10, size=2)
    r = rng.uniform(0.5, 8.0)
    # In the frame where the line is the x axis through a: x = cx -+ sqrt(r^2 - cy^2).
    cx, cy = _rot(-theta) @ (centre - a)
    hits = line.circle_intersections(centre, r)
    if abs(cy) > r:
        assert hits == ()
        return
    half = math.sqrt(r * r - cy * cy)
    expected = [a + _rot(theta) @ np.array([cx + k * half, 0.0]) for k in (-1, 1)]
    assert len(hits) == 2
    for hit, want in zip(hits, expected, strict=True):
        np.testing.assert_allclose(hit.point_m, want, atol=1e-9)
        np.testing.assert_allclose(hit.tangent, [math.cos(theta), math.sin(theta)], atol=1e-12)


def test_orbit_circle_intersections_analytic() -> None:
    orbit = LoiterOrbit(np.array([1.0, 2.0]), 5.0)
    hits = orbit.circle_intersections(np.array([9.0, 2.0]), 5.0)  # 3-4-5: cuts at x = 5, y = 2 +- 3
    np.testing.assert_allclose(sorted(tuple(h.point_m) for h in hits), [(5.0, -1.0), (5.0, 5.0)])
    assert orbit.circle_intersections(np.array([20.0, 2.0]), 5.0) == ()  # apart
    assert orbit.circle_intersections(np.array([1.5, 2.0]), 1.0) == ()  # inside
    assert orbit.circle_intersections(np.array([1.0, 2.0]), 5.0) == ()  # concentric
    rng = np.random.default_rng(1)
    for _ in range(50):
        c = rng.uniform(-10, 10, size=2)
        r = rng.uniform(0.5, 9)
        for h in orbit.circle_intersections(c, r):
            assert math.hypot(*(h.point_m - orbit.centre_m)) == pytest.approx(5.0)
            assert math.hypot(*(h.point_m - c)) == pytest.approx(r)
            # ccw tangent is the radial direction turned left
            radial = (h.point_m - orbit.centre_m) / 5.0
            np.testing.assert_allclose(h.tangent, [-radial[1], radial[0]], atol=1e-12)


def test_polyline_square_intersections() -> None:
    square = Polyline(np.array([[0, 0], [4, 0], [4, 4], [0, 4], [0, 0]], dtype=float))
    hits = square.circle_intersections(np.array([2.0, 2.0]), 2.5)  # 2 -+ 1.5 on every side
    got = sorted((round(h.point_m[0], 9), round(h.point_m[1], 9)) for h in hits)
    want = sorted([(0.5, 0), (3.5, 0), (4, 0.5), (4, 3.5), (3.5, 4), (0.5, 4), (0, 3.5), (0, 0.5)])
    np.testing.assert_allclose(got, want, atol=1e-9)
    s = sorted(h.s_m for h in hits)
    np.testing.assert_allclose(s, [0.5, 3.5, 4.5, 7.5, 8.5, 11.5, 12.5, 15.5])


@pytest.mark.parametrize("seed", range(5))
def test_polyline_closest_against_dense_samples(seed: int) -> None:
    rng = np.random.default_rng(seed)
    poly = Polyline(np.cumsum(rng.normal(size=(8, 2)) * 3, axis=0))
    dense_s = np.linspace(0, poly.length_m, 40001)
    dense = np.array([poly.point_at(s).point_m for s in dense_s])
    for p in rng.uniform(-10, 10, size=(30, 2)):
        best = poly.closest(p)
        brute = np.hypot(*(dense - p).T).min()
        assert math.hypot(*(best.point_m - p)) == pytest.approx(brute, abs=2e-3)
        assert math.hypot(*(best.point_m - p)) <= brute + 1e-12


def test_sine_wave_lies_on_the_curve() -> None:
    amp, lam = 3.0, 30.0
    wave = sine_wave([5.0, -2.0], math.pi / 2, amp, lam, 90.0)  # axis pointing north
    t = wave.points_m[:, 1] + 2.0
    np.testing.assert_allclose(wave.points_m[:, 0], 5.0 - amp * np.sin(2 * math.pi * t / lam))
    assert wave.length_m > 90.0


def test_orbit_closest_and_direction() -> None:
    ccw = LoiterOrbit(np.array([0.0, 0.0]), 10.0)
    cw = LoiterOrbit(np.array([0.0, 0.0]), 10.0, clockwise=True)
    p = np.array([0.0, -15.0])
    for orbit, tangent in ((ccw, [1.0, 0.0]), (cw, [-1.0, 0.0])):
        c = orbit.closest(p)
        np.testing.assert_allclose(c.point_m, [0.0, -10.0], atol=1e-12)
        np.testing.assert_allclose(c.tangent, tangent, atol=1e-12)
    assert cross_track_m(ccw, p) == pytest.approx(-5.0)  # outside a ccw orbit: to the right
    assert cross_track_m(cw, p) == pytest.approx(5.0)


# ----------------------------------------------------------------------------- targets


@pytest.mark.parametrize("gamma", GAMMAS)
def test_vtp_line_of_sight_meets_the_path_at_gamma(gamma: float) -> None:
    line = StraightLine(np.array([0.0, 0.0]), np.array([1.0, 0.0]))
    p = np.array([-1.0, 6.0])
    target = Vtp(gamma, min_lookahead_m=0.5).target(line, p)
    los = target.point_m - p
    assert target.point_m[1] == pytest.approx(0.0)
    assert math.atan2(-los[1], los[0]) == pytest.approx(gamma)
    on_path = Vtp(gamma, min_lookahead_m=0.5).target(line, np.array([2.0, 0.0]))
    np.testing.assert_allclose(on_path.point_m, [2.5, 0.0])  # d = 0: the minimum look-ahead


def test_vtp_target_stays_on_the_orbit() -> None:
    orbit = LoiterOrbit(np.array([0.0, 0.0]), 10.0, clockwise=True)
    target = Vtp(math.pi / 4, min_lookahead_m=1.0).target(orbit, np.array([0.0, 13.0]))
    # d = 3, ell = 3 / tan(pi/4) = 3 m of arc clockwise from the north point.
    np.testing.assert_allclose(target.point_m, [10 * math.sin(0.3), 10 * math.cos(0.3)])


def test_nlgl_picks_the_forward_cut() -> None:
    p = np.array([0.0, 1.0])
    east = StraightLine(np.array([0.0, 0.0]), np.array([1.0, 0.0]))
    west = StraightLine(np.array([0.0, 0.0]), np.array([-1.0, 0.0]))
    law = Nlgl(2.0)
    np.testing.assert_allclose(law.target(east, p).point_m, [math.sqrt(3), 0.0])
    np.testing.assert_allclose(law.target(west, p).point_m, [-math.sqrt(3), 0.0])
    # Farther than L from the path: the closest point.
    np.testing.assert_allclose(law.target(east, np.array([3.0, 5.0])).point_m, [3.0, 0.0])
    ccw = LoiterOrbit(np.array([0.0, 0.0]), 5.0)
    cw = LoiterOrbit(np.array([0.0, 0.0]), 5.0, clockwise=True)
    q = np.array([9.0, 0.0])  # d = 9: the cuts lie at x = (R^2 - L^2 + d^2) / (2 d) = 4.5
    x = (25 - 25 + 81) / 18
    y = math.sqrt(25 - x * x)
    np.testing.assert_allclose(Nlgl(5.0).target(ccw, q).point_m, [x, y])
    np.testing.assert_allclose(Nlgl(5.0).target(cw, q).point_m, [x, -y])
    # The end of a polyline inside the circle: every cut is behind, the target is the end.
    poly = Polyline(np.array([[0.0, 0.0], [10.0, 0.0]]))
    np.testing.assert_allclose(Nlgl(3.0).target(poly, np.array([9.0, 0.5])).point_m, [10.0, 0])


def test_lateral_acceleration_is_the_circle_through_the_target() -> None:
    # A vehicle at the origin heading east; a target on the circle of radius R tangent to the
    # velocity (centre (0, +-R)) needs exactly the centripetal V^2 / R.
    for radius, side in ((4.0, 1.0), (25.0, -1.0)):
        angle = 0.7
        target = np.array([radius * math.sin(angle), side * radius * (1 - math.cos(angle))])
        a = lateral_acceleration_m_s2(target, [0.0, 0.0], [3.0, 0.0], 3.0)
        assert a == pytest.approx(side * 9.0 / radius)
    assert lateral_acceleration_m_s2([5.0, 0.0], [0.0, 0.0], [2.0, 0.0], 2.0) == 0.0
    assert lateral_acceleration_m_s2([0.0, 0.0], [0.0, 0.0], [2.0, 0.0], 2.0) == 0.0
    # Behind (|eta| > pi/2): the full turn 2 V^2 / L1 toward the target's side.
    assert lateral_acceleration_m_s2([-3.0, -1.0], [0.0, 0.0], [2.0, 0.0], 2.0) == pytest.approx(
        -8.0 / math.sqrt(10.0)
    )


# ----------------------------------------------------------------------------- closed loop


def _fly(
    law: GuidanceLaw,
    path: Path2D,
    p0: list[float],
    psi0: float,
    error: Callable[[FloatArray], float],
    duration_s: float,
    dt_s: float = 0.02,
) -> FloatArray:
    """Constant-speed unicycle, heading rate a / V, error sampled every 0.2 s."""
    p = np.array(p0, dtype=float)
    psi = psi0
    errors = []
    for k in range(round(duration_s / dt_s)):
        v = V * np.array([math.cos(psi), math.sin(psi)])
        a = guidance_command(law, path, p, v, V).lateral_accel_m_s2
        psi += a / V * dt_s
        p = p + V * dt_s * np.array([math.cos(psi), math.sin(psi)])
        if k % 10 == 0:
            errors.append(error(p))
    return np.array(errors)


AMP, LAM = 3.0, 30.0


def _sine_distance(p: FloatArray) -> float:
    x = np.linspace(p[0] - 6.0, p[0] + 6.0, 6001)
    return float(np.hypot(x - p[0], AMP * np.sin(2 * math.pi * x / LAM) - p[1]).min())


CASES: dict[str, tuple[Path2D, list[float], float, Callable[[FloatArray], float], float]] = {
    "line": (
        StraightLine(np.array([0.0, 0.0]), np.array([1.0, 0.0])),
        [0.0, 5.0],
        0.0,
        lambda p: abs(float(p[1])),
        40.0,
    ),
    "orbit": (
        LoiterOrbit(np.array([0.0, 0.0]), 10.0),
        [0.0, -15.0],
        0.0,
        lambda p: abs(math.hypot(p[0], p[1]) - 10.0),
        60.0,
    ),
    "sine": (sine_wave([0.0, 0.0], 0.0, AMP, LAM, 150.0), [0.0, 4.0], 0.0, _sine_distance, 60.0),
}
# Max |cross-track| over the second half of the flight, measured 0 / 0.004 / 0.029 m (VTP, every
# gamma) and 0 / 0.0059 / 0.086 m (NLGL, L = 3 m): the bounds leave a margin of about 2.
BOUNDS = {("line", "vtp"): 1e-3, ("orbit", "vtp"): 0.01, ("sine", "vtp"): 0.06}
BOUNDS |= {("line", "nlgl"): 1e-3, ("orbit", "nlgl"): 0.012, ("sine", "nlgl"): 0.17}
LAWS: list[tuple[str, GuidanceLaw]] = [("vtp", Vtp(g)) for g in GAMMAS] + [("nlgl", Nlgl(3.0))]


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize(("kind", "law"), LAWS, ids=["vtp30", "vtp45", "vtp60", "nlgl"])
def test_closed_loop_cross_track_settles(case: str, kind: str, law: GuidanceLaw) -> None:
    path, p0, psi0, error, duration = CASES[case]
    errors = _fly(law, path, p0, psi0, error, duration)
    assert errors[0] > 2.5  # it starts well off the path
    steady = errors[len(errors) // 2 :]
    assert steady.max() < BOUNDS[(case, kind)]


def test_nlgl_line_converges_from_an_offset_heading_away() -> None:
    line = StraightLine(np.array([0.0, 0.0]), np.array([1.0, 0.0]))
    errors = _fly(Nlgl(3.0), line, [0.0, 8.0], math.pi / 2, lambda p: abs(float(p[1])), 40.0)
    assert errors.max() > 8.0  # it first flew away
    assert errors[-10:].max() < 1e-3


def test_smaller_gamma_approaches_more_gently() -> None:
    line = StraightLine(np.array([0.0, 0.0]), np.array([1.0, 0.0]))
    settle = []
    for gamma in GAMMAS:
        errors = _fly(Vtp(gamma), line, [0.0, 10.0], 0.0, lambda p: abs(float(p[1])), 30.0)
        settle.append(int(np.argmax(errors < 0.1)))
    assert settle[0] > settle[1] > settle[2]


# ----------------------------------------------------------------------------- reference


def test_reference_on_the_path_is_a_straight_run() -> None:
    line = StraightLine(np.array([0.0, 0.0]), np.array([3.0, 4.0]))
    pos, vel = guidance_reference(Nlgl(3.0), line, [0.0, 0.0], [1.2, 1.6], V, 0.1, 5)
    k = np.arange(6)[:, None]
    np.testing.assert_allclose(pos, k * 0.2 * np.array([[0.6, 0.8]]), atol=1e-12)
    np.testing.assert_allclose(vel, np.tile([1.2, 1.6], (6, 1)), atol=1e-12)


@pytest.mark.parametrize("law", [Vtp(math.pi / 4), Nlgl(3.0)], ids=["vtp", "nlgl"])
def test_reference_matches_a_fine_integration(law: GuidanceLaw) -> None:
    orbit = LoiterOrbit(np.array([0.0, 0.0]), 10.0)
    p0, v0, dt = np.array([2.0, -13.0]), np.array([1.0, 1.0]) * V / math.sqrt(2), 0.1
    pos, vel = guidance_reference(law, orbit, p0, v0, V, dt, 8)
    p, psi = p0.copy(), math.atan2(v0[1], v0[0])
    np.testing.assert_allclose(pos[0], p0)
    for k in range(8):
        heading = np.array([math.cos(psi), math.sin(psi)])
        np.testing.assert_allclose(vel[k], V * heading, atol=1e-4)
        rate = guidance_command(law, orbit, p, V * heading, V).lateral_accel_m_s2 / V
        for _ in range(1000):  # the command held over the step, as the reference does
            p = p + V * dt / 1000 * np.array([math.cos(psi), math.sin(psi)])
            psi += rate * dt / 1000
        np.testing.assert_allclose(pos[k + 1], p, atol=2e-4)


def test_reference_from_hover_heads_for_the_target() -> None:
    line = StraightLine(np.array([0.0, 0.0]), np.array([1.0, 0.0]))
    pos, vel = guidance_reference(Vtp(math.pi / 4), line, [0.0, 4.0], [0.0, 0.0], V, 0.1, 0)
    assert pos.shape == vel.shape == (1, 2)
    np.testing.assert_allclose(vel[0], V * np.array([1.0, -1.0]) / math.sqrt(2))


def test_invalid_values_are_rejected() -> None:
    with pytest.raises(ValueError, match="gamma"):
        Vtp(math.pi / 2)
    with pytest.raises(ValueError, match="lookahead"):
        Nlgl(0.0)
    with pytest.raises(ValueError, match="two distinct"):
        Polyline(np.array([[1.0, 1.0], [1.0, 1.0]]))
    with pytest.raises(ValueError, match="radius"):
        LoiterOrbit(np.array([0.0, 0.0]), -1.0)
    with pytest.raises(ValueError, match="zero"):
        StraightLine(np.array([0.0, 0.0]), np.array([0.0, 0.0]))
