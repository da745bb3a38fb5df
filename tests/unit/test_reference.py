"""The reference trajectory against finite differences, geometry and the terrain itself."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from mission_service.adapters.terrain_files import BUNDLED_TERRAIN, load_terrain
from mission_service.core.reference import (
    DS_M,
    SMOOTH_LENGTH_M,
    Z_CURVE_SHARE,
    ReferenceLimits,
    Trajectory,
    build_trajectory,
    polyline_distance_m,
)
from mission_service.core.terrain import Terrain
from mission_service.errors import InputError
from mission_service.types import Block, FloatArray, NoFlyZone, PlannedPath

CLEARANCE_M = 2.0
TERRAIN = load_terrain(BUNDLED_TERRAIN)
FLAT = Terrain(np.zeros((60, 60)), 1.0, 1.0)


def dijkstra_path(
    terrain: Terrain, start: tuple[int, int], goal: tuple[int, int], alpha: float = 2.0
) -> PlannedPath:
    """Plain scipy Dijkstra on the 8-neighbour graph with C_ij of eq. 6.3 (the test's planner)."""
    h = terrain.heights_m
    ny, nx = h.shape
    rel = h - np.nanmin(h)
    iy, ix = np.mgrid[0:ny, 0:nx]
    rows, cols, weights = [], [], []
    for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
        jx, jy = ix + dx, iy + dy
        ok = (jx >= 0) & (jx < nx) & (jy >= 0) & (jy < ny)
        a_x, a_y, b_x, b_y = ix[ok], iy[ok], jx[ok], jy[ok]
        dist = np.sqrt(dx * dx + dy * dy + (h[b_y, b_x] - h[a_y, a_x]) ** 2)
        cost = dist * (1 + alpha * (rel[a_y, a_x] + rel[b_y, b_x]) / 2)
        a, b = a_y * nx + a_x, b_y * nx + b_x
        rows += [a, b]
        cols += [b, a]
        weights += [cost, cost]
    graph = coo_matrix(
        (np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))),
        shape=(nx * ny, nx * ny),
    ).tocsr()
    s, g = start[1] * nx + start[0], goal[1] * nx + goal[0]
    dist_all, pred = dijkstra(graph, indices=s, return_predecessors=True)
    nodes = [g]
    while nodes[-1] != s:
        nodes.append(int(pred[nodes[-1]]))
    order = np.array(nodes[::-1])
    px, py = order % nx, order // nx
    wp = np.column_stack([px, py, h[py, px] + CLEARANCE_M]).astype(np.float64)
    length = float(np.hypot(*np.diff(wp[:, :2], axis=0).T).sum())
    return PlannedPath("grid", alpha, float(dist_all[g]), length, wp, np.column_stack([px, py]))


PATH = dijkstra_path(TERRAIN, (5, 5), (45, 45))


def dense(traj: Trajectory, dt_s: float = 1e-3) -> tuple[FloatArray, ...]:
    ts = np.arange(traj.t0_s, traj.t_end_s, dt_s)
    return (ts, *traj.sample_many(ts))


@pytest.fixture(scope="module", params=[2.0, 5.0], ids=["2mps", "5mps"])
def flight(request: pytest.FixtureRequest) -> tuple[ReferenceLimits, Trajectory]:
    limits = ReferenceLimits(speed_m_s=request.param)
    return limits, build_trajectory(PATH, TERRAIN, CLEARANCE_M, limits)


def test_max_height_within_is_the_bilinear_maximum_over_the_square() -> None:
    rng = np.random.default_rng(3)
    x = rng.uniform(-1.0, 50.0, 200)
    y = rng.uniform(-1.0, 50.0, 200)
    got = TERRAIN.max_height_within(x, y, 0.3)
    u = np.linspace(-0.3, 0.3, 61)
    gx = x[:, None, None] + u[None, :, None]
    gy = y[:, None, None] + u[None, None, :]
    brute = TERRAIN.height_at(gx, gy).reshape(200, -1).max(axis=1)
    assert np.all(got >= brute - 1e-12)
    # the brute-force grid misses the max by at most slope * half its spacing
    assert np.all(got <= brute + 2.0 * 0.01)


def test_polyline_distance_matches_dense_sampling_of_the_segments() -> None:
    rng = np.random.default_rng(5)
    line = np.cumsum(rng.normal(size=(30, 2)), axis=0)
    u = np.linspace(0.0, 1.0, 501)[:, None, None]
    samples = (line[:-1] + u * (line[1:] - line[:-1])).reshape(-1, 2)
    pts = rng.uniform(line.min(0) - 1, line.max(0) + 1, size=(300, 2))
    brute = np.sqrt(((pts[:, None, :] - samples[None]) ** 2).sum(axis=2)).min(axis=1)
    got = polyline_distance_m(line, pts)
    seg_max = float(np.hypot(*np.diff(line, axis=0).T).max())
    assert np.all(got <= brute + 1e-12)
    assert np.all(got >= brute - seg_max / 500)
    assert polyline_distance_m(line, pts[0]).shape == ()
    # one point at a time (as the flight log asks, every pair measured) against the same oracle
    one_by_one = np.array([polyline_distance_m(line, p) for p in pts])
    assert np.all(one_by_one <= brute + 1e-12)
    assert np.all(one_by_one >= brute - seg_max / 500)


def test_finite_differences_match_velocity_acceleration_jerk(
    flight: tuple[ReferenceLimits, Trajectory],
) -> None:
    _, traj = flight
    ts = np.linspace(traj.t0_s + 0.01, traj.t_end_s - 0.01, 3000)
    h = 1e-4
    p_m, v_m, a_m, _ = traj.sample_many(ts - h)
    p_p, v_p, a_p, _ = traj.sample_many(ts + h)
    _, v, a, j = traj.sample_many(ts)
    np.testing.assert_allclose((p_p - p_m) / (2 * h), v, atol=1e-5)
    np.testing.assert_allclose((v_p - v_m) / (2 * h), a, atol=1e-4)
    np.testing.assert_allclose((a_p - a_m) / (2 * h), j, atol=2e-2)


def test_speed_acceleration_and_jerk_within_the_reference_share(
    flight: tuple[ReferenceLimits, Trajectory],
) -> None:
    limits, traj = flight
    _, _, v, a, j = dense(traj)
    speed = np.linalg.norm(v, axis=1)
    assert speed.max() <= 1.01 * limits.speed_m_s
    assert speed.max() >= 0.6 * limits.speed_m_s  # it does fly, not crawl
    assert np.abs(a[:, :2]).max() <= limits.authority * limits.acc_xy_max_m_s2
    assert a[:, 2].max() <= limits.authority * limits.acc_z_max_m_s2
    assert a[:, 2].min() >= limits.authority * limits.acc_z_min_m_s2
    assert np.abs(j).max() <= limits.authority * limits.jerk_max_m_s3


def test_stays_in_the_corridor_and_above_the_bilinear_floor(
    flight: tuple[ReferenceLimits, Trajectory],
) -> None:
    limits, traj = flight
    _, p, _, _, _ = dense(traj)
    assert np.abs(np.diff(p[:, :2], axis=0)).max() <= 0.02  # <= 2 cm between samples
    planned = PATH.waypoints_m[:, :2]
    assert polyline_distance_m(planned, p[:, :2]).max() <= limits.corridor_m
    np.testing.assert_allclose(
        traj.path_deviation_m(p[:, :2]), polyline_distance_m(planned, p[:, :2])
    )
    assert np.all(p[:, 2] >= TERRAIN.height_at(p[:, 0], p[:, 1]) + CLEARANCE_M)
    # and over the tracking bound, so that the vehicle, not only the reference, clears it
    assert np.all(p[:, 2] >= TERRAIN.max_height_within(p[:, 0], p[:, 1], 0.3) + CLEARANCE_M)


def test_starts_and_ends_at_rest_then_holds_the_goal(
    flight: tuple[ReferenceLimits, Trajectory],
) -> None:
    _, traj = flight
    p, v, a, _ = traj.sample(traj.t0_s)
    np.testing.assert_allclose(p[:2], PATH.waypoints_m[0, :2], atol=1e-9)
    np.testing.assert_allclose(v, 0.0, atol=1e-9)
    np.testing.assert_allclose(a, 0.0, atol=1e-6)
    for t in (traj.t_end_s, traj.t_end_s + 7.0):
        p, v, a, j = traj.sample(t)
        np.testing.assert_allclose(p[:2], PATH.waypoints_m[-1, :2], atol=1e-9)
        np.testing.assert_allclose(p, traj.goal_m)
        assert not v.any() and not a.any() and not j.any()
    # approaching the end the speed goes to zero continuously
    _, v_end, _, _ = traj.sample(traj.t_end_s - 1e-3)
    assert np.linalg.norm(v_end) < 1e-3


def _vertical_curvature(p: FloatArray) -> FloatArray:
    """``d^2 z / ds^2`` of a dense reference over its horizontal arc length (finite differences
    on a uniform 5 cm resampling)."""
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p[:, :2], axis=0).T))])
    moving = np.concatenate([[True], np.diff(arc) > 1e-9])
    grid = np.arange(0.0, arc[-1], 0.05)
    z = np.interp(grid, arc[moving], p[moving, 2])
    return np.asarray(np.gradient(np.gradient(z, 0.05), 0.05))


def test_flies_near_the_asked_speed_low_over_the_terrain(
    flight: tuple[ReferenceLimits, Trajectory],
) -> None:
    limits, traj = flight
    _, p, v, _, _ = dense(traj, 1e-2)
    speed = np.linalg.norm(v, axis=1)
    assert np.median(speed) >= 0.8 * limits.speed_m_s
    height = p[:, 2] - TERRAIN.height_at(p[:, 0], p[:, 1])
    assert height.mean() <= CLEARANCE_M + (1.5 if limits.speed_m_s <= 2.0 else 4.0)


def test_vertical_curvature_is_what_the_vertical_acceleration_allows_at_cruise() -> None:
    heights = []
    for speed in (2.0, 5.0):
        limits = ReferenceLimits(speed_m_s=speed)
        _, p, _, _, _ = dense(build_trajectory(PATH, TERRAIN, CLEARANCE_M, limits), 1e-2)
        a_lo, a_hi = limits.ref_acc_z_m_s2
        curvature = _vertical_curvature(p)
        # crests at most (share of the downward bound) / v^2, valleys (upward bound) / v^2
        assert (-curvature).max() <= 1.1 * Z_CURVE_SHARE * -a_lo / speed**2
        assert curvature.max() <= 1.1 * Z_CURVE_SHARE * a_hi / speed**2
        heights.append(float((p[:, 2] - TERRAIN.height_at(p[:, 0], p[:, 1])).mean()))
    assert heights[0] < heights[1] - 0.3  # the slow mission hugs the terrain


def test_window_rows_and_floor() -> None:
    traj = build_trajectory(PATH, TERRAIN, CLEARANCE_M, ReferenceLimits())
    win = traj.window(3.0, 0.1, 10, 0.3)
    assert win.position_m.shape == (11, 3) and win.floor_z_m.shape == (11,)
    p, v, a, _ = traj.sample_many(3.0 + 0.1 * np.arange(11))
    np.testing.assert_allclose(win.position_m, p)
    np.testing.assert_allclose(win.velocity_m_s, v)
    np.testing.assert_allclose(win.acceleration_m_s2, a)
    late = traj.window(traj.t_end_s + 1.0, 0.1, 5, 0.3)
    np.testing.assert_allclose(late.position_m, np.tile(traj.goal_m, (6, 1)))
    assert not late.velocity_m_s.any()


def _brute_floor(p: FloatArray, half_m: float) -> FloatArray:
    """Max of the bilinear terrain over a 41 x 41 grid of the square around each point."""
    u = np.linspace(-half_m, half_m, 41)
    heights = TERRAIN.height_at(p[:, 0, None, None] + u[:, None], p[:, 1, None, None] + u)
    return np.asarray(heights.max(axis=(1, 2)) + CLEARANCE_M)


def test_window_floor_bounds_the_terrain_under_the_reference_and_stays_below_it(
    flight: tuple[ReferenceLimits, Trajectory],
) -> None:
    limits, traj = flight
    ts = np.arange(traj.t0_s, traj.t_end_s + 1.0, 0.013)
    windows = [traj.window(t, 0.1, 5, limits.tracking_bound_m) for t in ts[::7]]
    p = np.concatenate([w.position_m for w in windows])
    floor = np.concatenate([w.floor_z_m for w in windows])
    # (3.7) for the vehicle anywhere within the tracking bound of the reference
    assert np.all(floor >= _brute_floor(p, limits.tracking_bound_m) - 1e-12)
    # the reference itself is never below the floor it hands the MPC
    assert np.all(p[:, 2] >= floor)
    # and the floor is tight to the table's resolution: the geometry's sample spacing plus the
    # distance the reference covers between two knots of the floor table
    knots = traj.sample_many(traj.t0_s + traj.floor_times_s)[0]
    step = float(np.linalg.norm(np.diff(knots[:, :2], axis=0), axis=1).max())
    loose = limits.tracking_bound_m + DS_M + 2.0 * step + 0.01
    assert np.all(floor <= _brute_floor(p, loose))


def _zigzag_path() -> PlannedPath:
    steps = np.array([(1, 0), (1, 1)] * 20, dtype=np.float64)
    xy = np.vstack([[5.0, 5.0], 5.0 + np.cumsum(steps, axis=0)])
    return PlannedPath("grid", 0.0, 0.0, 0.0, np.column_stack([xy, np.full(len(xy), 2.0)]))


def test_zigzag_of_an_8_neighbour_path_becomes_a_gentle_curve() -> None:
    # 45-degree corners every metre; rounding each within 0.3 m alone gives a radius <= 3.7 m
    limits = ReferenceLimits(speed_m_s=5.0)
    traj = build_trajectory(_zigzag_path(), FLAT, CLEARANCE_M, limits)
    _, p, v, a, _ = dense(traj, 1e-2)
    speed = np.linalg.norm(v[:, :2], axis=1)
    # away from the pinned ends: the end vertices lie 0.22 m off the zig-zag's mean line, and the
    # curve takes about two smoothing lengths to get onto it
    away = 2.25 * SMOOTH_LENGTH_M
    middle = (speed > 1.0) & (p[:, 0] > 5.0 + away) & (p[:, 0] < 45.0 - away)
    kappa = np.abs(v[middle, 0] * a[middle, 1] - v[middle, 1] * a[middle, 0]) / speed[middle] ** 3
    assert kappa.max() < 0.01  # radius > 100 m: the zig-zag is a straight line there
    assert speed.max() >= 0.99 * limits.speed_m_s
    np.testing.assert_allclose(p[:, 2], CLEARANCE_M + 0.005, atol=1e-9)


def test_never_enters_a_no_fly_disk_or_a_footprint_next_to_the_path() -> None:
    wp = PATH.waypoints_m[:, :2]
    # at every few corners, a disk on the inside of the turn (where cutting the corner would go),
    # as large as the nodes allow: the polyline touches it at the corner node
    inward = (wp[:-2] + wp[2:]) / 2 - wp[1:-1]
    corners = np.flatnonzero(np.hypot(*inward.T) > 1e-9)[::4] + 1
    zones = []
    for k in corners:
        u = inward[k - 1] / np.hypot(*inward[k - 1])
        centre = wp[k] + 1.5 * u
        radius = float(np.hypot(*(wp - centre).T).min())  # every node outside (or on)
        zones.append(NoFlyZone(float(centre[0]), float(centre[1]), radius))
    zones = [
        z for z in zones if polyline_distance_m(wp, np.array([z.x_m, z.y_m])) < z.radius_m + 0.3
    ]
    assert len(zones) >= 3
    # a building just off the node farthest from every disk (a clash of two keep-outs is not
    # what this test is about), its footprint inside the 0.3 m corridor
    centres = np.array([[z.x_m, z.y_m] for z in zones])
    far = int(np.argmax(np.hypot(*(wp[:, None] - centres[None]).T).min(axis=0)[5:-5])) + 5
    tangent = wp[far + 1] - wp[far - 1]
    normal = np.array([-tangent[1], tangent[0]]) / np.hypot(*tangent)
    u = np.linspace(0.0, 1.0, 201)[:, None, None]
    polyline_pts = (wp[:-1] + u * (wp[1:] - wp[:-1])).reshape(-1, 2)
    for offset in np.arange(0.5, 2.0, 0.01):
        c = wp[far] + offset * normal
        block = Block(c[0] - 0.5, c[0] + 0.5, c[1] - 0.5, c[1] + 0.5, 0.0, 20.0)
        edge = np.linspace(-0.5, 0.5, 101)
        ring = np.concatenate(
            [np.column_stack([c[0] + edge, c[1] + sign * 0.5 + 0 * edge]) for sign in (-1, 1)]
            + [np.column_stack([c[0] + sign * 0.5 + 0 * edge, c[1] + edge]) for sign in (-1, 1)]
        )
        crossed = (np.abs(polyline_pts - c) < 0.5).all(axis=1).any()
        if not crossed and polyline_distance_m(wp, ring).min() > 0.05:
            break
    assert polyline_distance_m(wp, ring).min() < 0.25  # the corridor reaches into the footprint
    traj = build_trajectory(
        PATH, TERRAIN, CLEARANCE_M, ReferenceLimits(), no_fly=zones, blocks=[block]
    )
    _, p, _, _, _ = dense(traj)
    for z in zones:
        assert np.hypot(p[:, 0] - z.x_m, p[:, 1] - z.y_m).min() >= z.radius_m
    inside = (
        (p[:, 0] > block.xmin_m)
        & (p[:, 0] < block.xmax_m)
        & (p[:, 1] > block.ymin_m)
        & (p[:, 1] < block.ymax_m)
    )
    assert not inside.any()
    assert traj.path_deviation_m(p[:, :2]).max() <= 0.3


@pytest.mark.parametrize("speed", [2.0, 5.0])
def test_replan_is_continuous_and_then_follows_the_new_path(speed: float) -> None:
    limits = ReferenceLimits(speed_m_s=speed)
    old = build_trajectory(PATH, TERRAIN, CLEARANCE_M, limits)
    t_switch = 0.4 * old.duration_s
    p0, v0, a0, _ = old.sample(t_switch)
    ix, iy = TERRAIN.cell_of(p0[0], p0[1])
    new_path = dijkstra_path(TERRAIN, (int(ix), int(iy)), (45, 5))
    new = build_trajectory(
        new_path, TERRAIN, CLEARANCE_M, limits, initial=(p0, v0, a0), t0_s=t_switch
    )
    p1, v1, a1, _ = new.sample(t_switch)
    np.testing.assert_allclose(p1, p0, atol=1e-9)
    np.testing.assert_allclose(v1, v0, atol=1e-9)
    np.testing.assert_allclose(a1, a0, atol=1e-9)
    # continuity from the right as well: the blend is smooth
    p2, _v2, _, _ = new.sample(t_switch + 1e-4)
    np.testing.assert_allclose(p2, p0 + 1e-4 * v0, atol=1e-6)
    ts, p, _, a, j = dense(new)
    after = ts > t_switch + new.blend_s
    assert new.path_deviation_m(p[after, :2]).max() <= limits.corridor_m
    np.testing.assert_allclose(new.goal_m[:2], [45.0, 5.0], atol=1e-9)
    assert np.abs(j).max() <= 1.01 * limits.authority * limits.jerk_max_m_s3
    assert np.abs(a[:, :2]).max() <= 1.01 * limits.authority * limits.acc_xy_max_m_s2
    assert np.all(p[:, 2] >= TERRAIN.height_at(p[:, 0], p[:, 1]) + CLEARANCE_M)


def test_replan_from_cruise_in_another_direction_blends_within_limits() -> None:
    limits = ReferenceLimits(speed_m_s=5.0)
    new_path = dijkstra_path(TERRAIN, (20, 20), (45, 5))
    p0 = np.array([20.3, 19.8, TERRAIN.height_at(20.0, 20.0) + CLEARANCE_M + 0.5])
    v0 = np.array([-3.5, 3.5, 0.3])  # away from the new path's direction (south-east)
    a0 = np.array([1.0, -0.5, 0.2])
    new = build_trajectory(new_path, TERRAIN, CLEARANCE_M, limits, initial=(p0, v0, a0), t0_s=3.0)
    p1, v1, a1, _ = new.sample(3.0)
    np.testing.assert_allclose(np.concatenate([p1, v1, a1]), np.concatenate([p0, v0, a0]))
    ts, p, _v, a, j = dense(new)
    assert new.blend_s > 0.5  # it takes time to turn 5 m/s around
    assert np.abs(a[:, :2]).max() <= 1.01 * limits.authority * limits.acc_xy_max_m_s2
    assert np.abs(j).max() <= 1.01 * limits.authority * limits.jerk_max_m_s3
    after = ts > 3.0 + new.blend_s
    assert new.path_deviation_m(p[after, :2]).max() <= limits.corridor_m


def _straight_path(x0: float, x1: float, y: float) -> PlannedPath:
    xs = np.arange(x0, x1 + 0.5)
    wp = np.column_stack([xs, np.full(xs.size, y), np.full(xs.size, CLEARANCE_M)])
    return PlannedPath("grid", 0.0, 0.0, float(x1 - x0), wp)


@pytest.mark.parametrize("offset_m", [0.4, 0.6], ids=["node-behind", "node-ahead"])
def test_replan_at_cruise_on_a_straight_stretch_keeps_the_speed(offset_m: float) -> None:
    limits = ReferenceLimits(speed_m_s=5.0)
    old = build_trajectory(_straight_path(5.0, 55.0, 30.0), FLAT, CLEARANCE_M, limits)
    ts, p, _, _, _ = dense(old, 1e-3)
    t_switch = float(ts[np.argmax(p[:, 0] >= 20.0 + offset_m)])
    p0, v0, a0, _ = old.sample(t_switch)
    assert np.linalg.norm(v0) >= 0.99 * limits.speed_m_s  # cruising
    # the planner restarts from the node nearest the vehicle: behind it or ahead of it
    start = float(np.rint(p0[0]))
    new = build_trajectory(
        _straight_path(start, 55.0, 30.0),
        FLAT,
        CLEARANCE_M,
        limits,
        initial=(p0, v0, a0),
        t0_s=t_switch,
    )
    p1, v1, a1, _ = new.sample(t_switch)
    np.testing.assert_allclose(
        np.concatenate([p1, v1, a1]), np.concatenate([p0, v0, a0]), atol=1e-9
    )
    after = np.arange(t_switch, t_switch + 3.0, 1e-3)
    _, v_new, a_new, j_new = new.sample_many(after)
    speed = np.linalg.norm(v_new, axis=1)
    assert speed.min() >= 0.98 * limits.speed_m_s  # no slowing down at the switch
    assert speed.max() <= 1.01 * limits.speed_m_s
    assert np.abs(a_new).max() <= limits.authority * limits.acc_xy_max_m_s2
    assert np.abs(j_new).max() <= limits.authority * limits.jerk_max_m_s3
    np.testing.assert_allclose(new.goal_m[:2], [55.0, 30.0], atol=1e-9)


def test_long_path_stays_feasible() -> None:
    big = Terrain(np.tile(TERRAIN.heights_m, (8, 8)), 1.0, 1.0)
    rng = np.random.default_rng(1)
    moves = np.array([(1, 0), (1, 1), (0, 1)], dtype=np.float64)
    xy = np.vstack([[5.0, 5.0], 5.0 + np.cumsum(moves[rng.integers(0, 3, 999)], axis=0)])
    wp = np.column_stack([xy, big.height_at(xy[:, 0], xy[:, 1]) + CLEARANCE_M])
    path = PlannedPath("grid", 2.0, 0.0, 0.0, wp)
    limits = ReferenceLimits(speed_m_s=2.0)
    traj = build_trajectory(path, big, CLEARANCE_M, limits)
    _, p, v, a, j = dense(traj, 2e-2)
    assert traj.path_deviation_m(p[:, :2]).max() <= limits.corridor_m
    assert np.abs(j).max() <= limits.authority * limits.jerk_max_m_s3
    assert np.abs(a[:, :2]).max() <= limits.authority * limits.acc_xy_max_m_s2
    assert np.linalg.norm(v, axis=1).max() <= 1.01 * limits.speed_m_s
    assert np.all(p[:, 2] >= big.height_at(p[:, 0], p[:, 1]) + CLEARANCE_M)


def test_a_path_of_one_waypoint_is_a_short_hop_at_rest_at_both_ends() -> None:
    # start and goal on the same node: the planner returns one waypoint
    limits = ReferenceLimits(speed_m_s=5.0)
    path = PlannedPath("grid", 0.0, 0.0, 0.0, np.array([[5.0, 5.0, CLEARANCE_M]]))
    traj = build_trajectory(path, FLAT, CLEARANCE_M, limits)
    assert 0.0 < traj.duration_s < 5.0
    _, p, _, a, j = dense(traj)
    assert np.isfinite(p).all()
    np.testing.assert_allclose(p[0, :2], [5.0, 5.0], atol=1e-9)
    assert np.linalg.norm(traj.goal_m[:2] - [5.0, 5.0]) <= limits.corridor_m
    assert not traj.sample(traj.t_end_s)[1].any()
    assert np.abs(a[:, :2]).max() <= limits.authority * limits.acc_xy_max_m_s2
    assert np.abs(j).max() <= limits.authority * limits.jerk_max_m_s3


def test_bad_limits_are_input_errors() -> None:
    with pytest.raises(InputError, match="speed_m_s"):
        ReferenceLimits(speed_m_s=0.0)
    with pytest.raises(InputError, match="acc_z_min"):
        ReferenceLimits(acc_z_min_m_s2=1.0)
    with pytest.raises(InputError, match="authority"):
        ReferenceLimits(authority=1.5)
