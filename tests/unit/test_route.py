"""The route among buildings (visibility planner + reference over the surface), and the stop stub
of a reversing replan; checked on dense samples of the reference against the blocks, here."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mission_service.adapters.world_files import load_world
from mission_service.core.obstacles import grown_footprints, segments_enter_union
from mission_service.core.planning import PlanRequest, RouteCache, solve_request
from mission_service.core.reference import ReferenceLimits, Trajectory
from mission_service.core.route import RoutePlanner, RouteSettings
from mission_service.core.terrain import Terrain
from mission_service.errors import InputError
from mission_service.types import Block, FloatArray, NoFlyZone

REPO = Path(__file__).resolve().parents[2]
WORLD = load_world(REPO / "configs" / "urban_world.json")
BLOCKS = WORLD.blocks
CLEARANCE_M = 2.0
LIMITS = ReferenceLimits(acc_xy_max_m_s2=7.07, acc_z_min_m_s2=-4.81, acc_z_max_m_s2=7.07)
GROUND = Terrain(heights_m=np.zeros((41, 41)), dx_m=1.0, dy_m=1.0)
SETTINGS = RouteSettings(
    2.0, CLEARANCE_M, LIMITS, BLOCKS, planner="visibility", bounds=WORLD.bounds
)
YARD_WALL = Block(30.0, 31.0, 34.0, 40.0, 0.0, 3.0)


def _samples(tr: Trajectory, dt: float = 0.02) -> FloatArray:
    t = np.arange(tr.t0_s, tr.t_end_s + dt, dt)
    return tr.sample_many(t)[0]


def _inside_any_block(p: FloatArray) -> np.ndarray:
    """Strictly inside a block (extended below the ground), plain comparisons."""
    inside = np.zeros(p.shape[0], dtype=bool)
    for b in BLOCKS:
        inside |= (
            (p[:, 0] > b.xmin_m) & (p[:, 0] < b.xmax_m) & (p[:, 1] > b.ymin_m)
            & (p[:, 1] < b.ymax_m) & (p[:, 2] < b.zmax_m)
        )  # fmt: skip
    return inside


def _check_among_buildings(p: FloatArray) -> None:
    """Out of every building (dense samples and the exact segment test between them) and
    ``CLEARANCE_M`` above the top of every footprint it is over."""
    assert not _inside_any_block(p).any()
    assert not segments_enter_union(p[:-1], p[1:], BLOCKS).any()
    for b in BLOCKS:
        over = (
            (p[:, 0] >= b.xmin_m) & (p[:, 0] <= b.xmax_m)
            & (p[:, 1] >= b.ymin_m) & (p[:, 1] <= b.ymax_m)
        )  # fmt: skip
        assert np.all(p[over, 2] >= b.zmax_m + CLEARANCE_M - 1e-6)


def test_the_reference_flies_over_the_yard_wall_and_between_the_buildings() -> None:
    route = RoutePlanner(GROUND, SETTINGS)
    path = route.plan((2.0, 2.0), (38.0, 38.0))
    assert path.planner == "visibility"
    tr = route.trajectory(path)
    p = _samples(tr)
    _check_among_buildings(p)
    over_wall = (p[:, 0] >= 30.0) & (p[:, 0] <= 31.0) & (p[:, 1] >= 34.0)
    assert over_wall.any()  # the goal is in the walled yard: the path crosses a wall
    assert np.all(p[over_wall, 2] >= YARD_WALL.zmax_m + CLEARANCE_M - 1e-6)
    # beside the buildings it keeps low (the floor is the ground there, not the roofs)
    assert np.mean(p[:, 2] < CLEARANCE_M + 0.1) > 0.6
    # the footprints it passes beside stay keep-outs, the wall it crosses does not
    grown = dict(zip(BLOCKS, grown_footprints(BLOCKS, SETTINGS.standoff_m), strict=True))
    assert set(route.keep_outs(path)) == {g for b, g in grown.items() if b != YARD_WALL}


def test_a_start_over_a_roof_plans_from_the_roof_and_a_goal_by_a_wall_is_refused() -> None:
    route = RoutePlanner(GROUND, SETTINGS)
    path = route.plan((30.5, 37.0), (38.0, 38.0), from_vehicle=True)
    assert path.waypoints_m[0, 2] == YARD_WALL.zmax_m + CLEARANCE_M
    _check_among_buildings(_samples(route.trajectory(path)))
    with pytest.raises(InputError, match="within 2 m of a building"):
        route.plan((2.0, 2.0), (11.0, 6.0))


def _reversal() -> tuple[RoutePlanner, tuple[FloatArray, FloatArray, FloatArray], NoFlyZone]:
    """Cruising north at 2 m/s on the west street when a 10 m threat (with the 1 m margin)
    closes the way ahead: the only way left is back south and east."""
    p0 = np.array([2.4756, 8.581, 2.01])
    v0 = np.array([0.1, 1.99, 0.0])
    return RoutePlanner(GROUND, SETTINGS), (p0, v0, np.zeros(3)), NoFlyZone(12.0, 30.0, 11.0)


def test_a_reversing_replan_brakes_turns_and_stays_out_of_buildings_and_the_zone() -> None:
    route, initial, zone = _reversal()
    path = route.plan((initial[0][0], initial[0][1]), (38.0, 38.0), [zone], from_vehicle=True)
    assert path.waypoints_m[1, 1] < 3.0  # the new path goes back south first
    tr = route.trajectory(path, [zone], initial=initial, t0_s=10.0)
    p, v, _, _ = tr.sample(10.0)
    np.testing.assert_allclose(p, initial[0], atol=1e-9)
    np.testing.assert_allclose(v, initial[1], atol=1e-9)
    samples = _samples(tr)
    _check_among_buildings(samples)
    assert np.hypot(samples[:, 0] - zone.x_m, samples[:, 1] - zone.y_m).min() >= zone.radius_m
    # it joins the new path within seconds, no further ahead than its braking distance allows
    speed = math.hypot(*initial[1][:2])
    a = LIMITS.ref_acc_xy_m_s2
    braking_m = speed * (speed / (2 * a) + 2 * a / (0.5 * LIMITS.ref_jerk_m_s3))
    assert tr.blend_s < 3.0
    head = samples[: round(4.0 / 0.02)]
    assert head[:, 1].max() <= initial[0][1] + braking_m + LIMITS.corridor_m
    late = tr.path_deviation_m(samples[samples[:, 1] < 5.0][:, :2])
    assert late.max() <= LIMITS.corridor_m


def test_solve_request_answers_a_visibility_replan_from_the_vehicle() -> None:
    _, initial, zone = _reversal()
    req = PlanRequest(
        version=3,
        reason="threat",
        threat_id="t",
        start_xy=(float(initial[0][0]), float(initial[0][1])),
        goal_xy=(38.0, 38.0),
        no_fly=(zone,),
        t_switch_s=10.0,
        initial=initial,
        received_s=9.9,
        alpha=2.0,
        speed_m_s=2.0,
    )
    res = solve_request(RouteCache(GROUND, SETTINGS), req)
    assert res.error is None and res.path is not None and res.trajectory is not None
    np.testing.assert_allclose(res.path.waypoints_m[0, :2], initial[0][:2])
    _check_among_buildings(_samples(res.trajectory))


def test_a_replan_from_any_flown_state_stays_over_the_terrain_and_above_the_ground() -> None:
    """Replans on the bundled terrain from random states a reference of the mission can be in:
    anywhere over the terrain 1.5-4 m up, any heading at up to the mission's speed, the
    reference's own accelerations, to a random goal. Each new reference stays over the terrain,
    never more than 0.5 m below the ground (the director refuses such a plan), and takes no
    longer than stopping, turning and flying the straight line twice over. Oracle: the terrain's
    own heights and extent. (Before: 16 of these 80 went off the terrain or under it, most in a
    46.6 s blend, one 40 m below the ground.)"""
    from mission_service.config import load_config
    from mission_service.mission_setup import load_mission

    setup = load_mission(load_config(REPO / "configs" / "default.toml"))
    terrain, limits = setup.terrain, setup.route.limits
    routes = RouteCache(terrain, setup.route)
    xmin, xmax, ymin, ymax = terrain.extent_m
    a_lo, a_hi = limits.ref_acc_z_m_s2
    rng = np.random.default_rng(7)
    speed = 3.0
    for _ in range(80):
        p = np.array([rng.uniform(8.0, 42.0), rng.uniform(8.0, 42.0), 0.0])
        p[2] = float(terrain.height_at(p[0], p[1])) + rng.uniform(1.5, 4.0)
        heading = rng.uniform(0.0, 2.0 * math.pi)
        v_xy = rng.uniform(0.0, speed) * np.array([math.cos(heading), math.sin(heading)])
        v = np.array([*v_xy, rng.uniform(-1.0, 1.0)])
        a = np.array([*rng.uniform(-1.0, 1.0, 2) * limits.ref_acc_xy_m_s2, rng.uniform(a_lo, a_hi)])
        goal = (float(rng.uniform(5.0, 45.0)), float(rng.uniform(5.0, 45.0)))
        req = PlanRequest(
            1, "goal", None, (float(p[0]), float(p[1])), goal, (), 10.0, (p, v, a), 10.0,
            setup.route.alpha, speed,
        )  # fmt: skip
        tr = solve_request(routes, req).trajectory
        assert tr is not None
        q = _samples(tr)
        assert (q[:, 0] >= xmin - 0.5).all() and (q[:, 0] <= xmax + 0.5).all(), (p, v, a, goal)
        assert (q[:, 1] >= ymin - 0.5).all() and (q[:, 1] <= ymax + 0.5).all(), (p, v, a, goal)
        ground = np.asarray(terrain.height_at(q[:, 0], q[:, 1]))
        assert float((q[:, 2] - ground).min()) >= -0.5, (p, v, a, goal)
        straight = math.hypot(goal[0] - p[0], goal[1] - p[1])
        stop_s = float(np.hypot(*v_xy)) / limits.ref_acc_xy_m_s2
        assert tr.duration_s <= 2.0 * (2.0 * stop_s + straight / speed) + 10.0, (p, v, a, goal)
