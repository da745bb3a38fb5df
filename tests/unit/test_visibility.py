"""The visibility planner (thesis 5.1): analytic costs, a networkx + LP oracle, and failures."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import networkx as nx
import numpy as np
import pytest
import scipy.optimize

from mission_service.adapters.world_files import load_world
from mission_service.core.obstacles import point_in_block_interior, points_in_union_interior
from mission_service.core.visibility import (
    RING_MARGIN_M,
    RING_SIDES,
    VisibilityPlanner,
    candidate_nodes,
    plan_visibility,
)
from mission_service.errors import InputError, NoPathError
from mission_service.types import Block, FloatArray, NoFlyZone, PlannedPath
from tests.unit.test_obstacles import box_bounds, lp_margin, oracle_enters_union

REPO = Path(__file__).resolve().parents[2]


def cost_513(a: FloatArray, b: FloatArray, alpha: float) -> float:
    """Eq. 5.13 with h = z."""
    return float(np.linalg.norm(b - a) * (1.0 + alpha * 0.5 * (a[2] + b[2])))


def assert_never_enters(path: PlannedPath, blocks: list[Block]) -> None:
    w = path.waypoints_m
    t = np.linspace(0.0, 1.0, 401)[:, None]
    samples = np.concatenate([a + t * (b - a) for a, b in itertools.pairwise(w)])
    for b in blocks:
        assert not any(point_in_block_interior(p, b) for p in samples)
    assert not points_in_union_interior(samples, blocks).any()


def test_single_block_path_goes_round_the_ground_corners() -> None:
    block = Block(-1.0, 1.0, -1.0, 1.0, 0.0, 2.0)
    for alpha in (0.0, 1.5):
        path = plan_visibility((-3.0, 0.0, 0.0), (3.0, 0.0, 0.0), [block], alpha)
        # The direct ground segment passes under the block (extended below ground): blocked.
        assert path.cost == pytest.approx(2 * math.sqrt(5.0) + 2.0, rel=1e-12)
        assert path.length_m == pytest.approx(path.cost, rel=1e-12)
        assert path.planner == "visibility" and path.alpha == alpha and path.nodes is None
        assert path.waypoints_m.shape == (4, 3)
        assert np.array_equal(path.waypoints_m[[0, -1]], [[-3, 0, 0], [3, 0, 0]])
        assert np.all(np.abs(path.waypoints_m[1:3, :2]) == 1.0)


def test_low_long_wall_is_crossed_over_its_top_edge_midpoints() -> None:
    wall = Block(-1.0, 1.0, -50.0, 50.0, 0.0, 1.0)
    path = plan_visibility((-3.0, 0.0, 0.0), (3.0, 0.0, 0.0), [wall], 1.0)
    # (-3,0,0) -> (-1,0,1) -> (1,0,1) -> (3,0,0): two legs of sqrt 5 at mean height 1/2, the top
    # at height 1 (eq. 5.13).
    assert path.cost == pytest.approx(2 * math.sqrt(5.0) * 1.5 + 2.0 * 2.0, rel=1e-12)
    assert path.length_m == pytest.approx(2 * math.sqrt(5.0) + 2.0, rel=1e-12)
    assert np.array_equal(path.waypoints_m[1:3], [[-1, 0, 1], [1, 0, 1]])


def test_no_blocks_is_the_straight_segment() -> None:
    path = plan_visibility((0.0, 0.0, 1.0), (3.0, 4.0, 3.0), [], 0.5)
    assert path.cost == pytest.approx(math.sqrt(29.0) * (1 + 0.5 * 2.0), rel=1e-12)
    assert path.waypoints_m.shape == (2, 3)


def _seg_box_may_meet(p0: FloatArray, p1: FloatArray, lo: FloatArray, hi: FloatArray) -> bool:
    """The segment's bounding box meets the closed box: a sound filter before the LP."""
    return bool(np.all(np.minimum(p0, p1) <= hi) and np.all(np.maximum(p0, p1) >= lo))


def oracle_blocked(p0: FloatArray, p1: FloatArray, singles: list[Block], pair: list[Block]) -> bool:
    for b in singles:
        lo, hi = box_bounds(b)
        if _seg_box_may_meet(p0, p1, lo, hi) and lp_margin(p0, p1, lo, hi) > 1e-7:
            return True
    lo = np.minimum(*(box_bounds(b)[0] for b in pair))
    hi = np.maximum(*(box_bounds(b)[1] for b in pair))
    return _seg_box_may_meet(p0, p1, lo, hi) and oracle_enters_union(p0, p1, pair)


def _random_world(rng: np.random.Generator) -> tuple[list[Block], list[Block]]:
    """Two separate blocks in their own cells and a pair sharing the face x = x1."""
    singles = []
    for cx, cy in ((0.0, 12.0), (12.0, 6.0)):
        x0, y0 = np.array([cx, cy]) + rng.integers(0, 8, 2) / 2
        w, d = rng.integers(2, 9, 2) / 2
        singles.append(Block(x0, x0 + w, y0, y0 + d, 0.0, float(rng.integers(1, 13)) / 2))
    x0, y0 = rng.integers(0, 4, 2) / 2
    w1, d1, w2, d2 = rng.integers(2, 7, 4) / 2
    off = rng.integers(int(-2 * d2) + 1, int(2 * d1)) / 2
    pair = [
        Block(x0, x0 + w1, y0, y0 + d1, 0.0, float(rng.integers(1, 13)) / 2),
        Block(x0 + w1, x0 + w1 + w2, y0 + off, y0 + off + d2, 0.0, float(rng.integers(1, 13)) / 2),
    ]
    return singles, pair


@pytest.mark.parametrize("seed", [11, pytest.param(12, marks=pytest.mark.slow)])
def test_cost_is_the_optimum_of_the_lp_oracle_graph_on_the_same_nodes(seed: int) -> None:
    rng = np.random.default_rng(seed)
    singles, pair = _random_world(rng)
    blocks = singles + pair
    while True:
        ends = [rng.uniform([-2, -2, 0], [22, 22, 3]) for _ in range(2)]
        ends = [np.where(rng.random(3) < [0, 0, 0.5], [0, 0, 0], e) for e in ends]
        if not any(oracle_blocked(e, e, singles, pair) for e in ends):
            break
    alpha = float(rng.uniform(0.0, 2.0))
    path = plan_visibility(tuple(ends[0]), tuple(ends[1]), blocks, alpha)
    nodes = [ends[0], ends[1]] + [
        n for n in candidate_nodes(blocks) if not oracle_blocked(n, n, singles, pair)
    ]
    g = nx.Graph()
    g.add_nodes_from(range(len(nodes)))
    for i in range(len(nodes)):
        for j in range(i + 1, len(nodes)):
            if not oracle_blocked(nodes[i], nodes[j], singles, pair):
                g.add_edge(i, j, weight=cost_513(nodes[i], nodes[j], alpha))
    best = nx.dijkstra_path_length(g, 0, 1)
    assert path.cost <= best * (1 + 1e-12)
    assert path.cost == pytest.approx(best, rel=1e-12)
    w = path.waypoints_m
    assert all(not oracle_blocked(a, b, singles, pair) for a, b in itertools.pairwise(w))
    assert path.cost == pytest.approx(
        sum(cost_513(a, b, alpha) for a, b in itertools.pairwise(w)), rel=1e-12
    )
    assert_never_enters(path, blocks)


def test_urban_world_path_never_enters_a_block() -> None:
    blocks = list(load_world(REPO / "configs" / "urban_world.json").blocks)
    for goal in ((38.0, 38.0, 0.0), (21.0, 24.0, 0.0), (17.0, 20.0, 20.0)):
        path = plan_visibility((1.0, 1.0, 0.0), goal, blocks, 1.0)
        assert np.array_equal(path.waypoints_m[-1], goal)
        assert_never_enters(path, blocks)


PINWHEEL = [
    Block(-10.0, 2.0, 0.0, 1.0, 0.0, 5.0),
    Block(2.0, 3.0, -10.0, 2.0, 0.0, 5.0),
    Block(1.0, 13.0, 2.0, 3.0, 0.0, 5.0),
    Block(0.0, 1.0, 1.0, 13.0, 0.0, 5.0),
]
"""Four walls of one height round the well (1, 2) x (1, 2); no edge midpoint on its rim."""


def test_goal_in_a_well_of_touching_walls_has_no_path() -> None:
    # Leaving the well needs a node above the walls' height, and along the shared faces of the
    # touching walls the segments are inside the building.
    with pytest.raises(NoPathError):
        plan_visibility((-5.0, -5.0, 0.0), (1.5, 1.5, 0.0), PINWHEEL, 1.0)
    inside = plan_visibility((2.0, 1.0, 0.0), (1.5, 1.5, 0.5), PINWHEEL, 1.0)
    assert inside.waypoints_m.shape == (2, 3)


@pytest.mark.parametrize(
    ("start", "alpha", "what"),
    [
        ((0.5, 0.5, 1.0), 1.0, "inside a building"),
        ((0.5, 0.5, 0.0), 1.0, "inside a building"),
        ((2.0, 1.0, 1.0), 1.0, "inside a building"),
        ((5.0, 5.0, -1.0), 1.0, "below the ground"),
        ((math.nan, 5.0, 0.0), 1.0, "finite"),
        ((5.0, 5.0, 0.0), -0.5, "alpha"),
    ],
)
def test_bad_inputs_raise_input_error(
    start: tuple[float, float, float], alpha: float, what: str
) -> None:
    pair = [Block(0.0, 2.0, 0.0, 2.0, 0.0, 4.0), Block(2.0, 5.0, 0.5, 3.0, 0.0, 2.0)]
    with pytest.raises(InputError, match=what) as err:
        plan_visibility(start, (8.0, 8.0, 0.0), pair, alpha)
    assert err.type is InputError


# ----------------------------------------------------------------------------- zones, bounds


def oracle_crosses_disk(p0: FloatArray, p1: FloatArray, zone: NoFlyZone) -> bool:
    """The horizontal segment's least distance to the centre (scipy's bounded minimiser of the
    convex squared distance) is below the radius."""
    c = np.array([zone.x_m, zone.y_m])

    def dist2(u: float) -> float:
        return float(np.sum((p0[:2] + u * (p1[:2] - p0[:2]) - c) ** 2))

    res = scipy.optimize.minimize_scalar(dist2, bounds=(0.0, 1.0), method="bounded",
                                         options={"xatol": 1e-12})  # fmt: skip
    best = min(res.fun, dist2(0.0), dist2(1.0))
    return math.sqrt(best) < zone.radius_m


def _geodesic_round_disk(s: FloatArray, g: FloatArray, radius: float) -> float:
    """The shortest path from s to g that stays out of the open disk of ``radius`` at 0:
    two tangents and the arc between their points (the straight line when it clears)."""
    ds, dg = float(np.hypot(*s)), float(np.hypot(*g))
    between = math.acos(float(np.clip(s @ g / (ds * dg), -1.0, 1.0)))
    arc = between - math.acos(radius / ds) - math.acos(radius / dg)
    if arc <= 0.0:
        return float(np.hypot(*(g - s)))
    return math.sqrt(ds * ds - radius**2) + math.sqrt(dg * dg - radius**2) + radius * arc


@pytest.mark.parametrize("radius", [1.0, 5.0, 12.5])
def test_a_zone_in_open_ground_is_passed_round_near_the_geodesic(radius: float) -> None:
    start, goal = np.array([-30.0, 1.5, 0.0]), np.array([25.0, -4.0, 0.0])
    path = plan_visibility(tuple(start), tuple(goal), [], 0.0, [NoFlyZone(0.0, 0.0, radius)])
    w = path.waypoints_m
    assert all(not oracle_crosses_disk(a, b, NoFlyZone(0.0, 0.0, radius))
               for a, b in itertools.pairwise(w))  # fmt: skip
    # no shorter than any path round the disk, no longer than the way round the ring's circle
    ring = (radius + RING_MARGIN_M) / math.cos(math.pi / RING_SIDES)
    assert _geodesic_round_disk(start[:2], goal[:2], radius) <= path.length_m + 1e-9
    assert path.length_m <= _geodesic_round_disk(start[:2], goal[:2], ring) + 1e-9


def _random_zones(rng: np.random.Generator, n: int) -> list[NoFlyZone]:
    return [
        NoFlyZone(float(rng.uniform(0, 20)), float(rng.uniform(0, 20)), float(rng.uniform(1, 4)))
        for _ in range(n)
    ]


@pytest.mark.parametrize(
    ("seed", "n_zones"), [(21, 1), pytest.param(23, 2, marks=pytest.mark.slow)]
)
def test_with_zones_the_graph_is_the_lp_and_disk_oracles_graph(seed: int, n_zones: int) -> None:
    rng = np.random.default_rng(seed)
    singles, pair = _random_world(rng)
    blocks = singles + pair
    zones = _random_zones(rng, n_zones)
    while True:
        ends = [np.array([*rng.uniform(-2, 22, 2), 0.0]) for _ in range(2)]
        free = [not oracle_blocked(e, e, singles, pair) for e in ends]
        outside = [not any(oracle_crosses_disk(e, e, z) for z in zones) for e in ends]
        if all(free) and all(outside):
            break
    planner = VisibilityPlanner(blocks)
    graph = planner.graph(ends[0], ends[1], zones)
    nodes = graph.nodes_m
    for n in nodes:
        assert not oracle_blocked(n, n, singles, pair)
        assert not any(oracle_crosses_disk(n, n, z) for z in zones)
    expected = {
        (i, j)
        for i in range(len(nodes))
        for j in range(i + 1, len(nodes))
        if not oracle_blocked(nodes[i], nodes[j], singles, pair)
        and not any(oracle_crosses_disk(nodes[i], nodes[j], z) for z in zones)
    }
    assert {(min(i, j), max(i, j)) for i, j in zip(graph.i, graph.j, strict=True)} == expected
    alpha = float(rng.uniform(0.0, 2.0))
    g = nx.Graph()
    g.add_weighted_edges_from((i, j, cost_513(nodes[i], nodes[j], alpha)) for i, j in expected)
    try:
        best = nx.dijkstra_path_length(g, 0, 1)
    except (nx.NetworkXNoPath, nx.NodeNotFound):
        with pytest.raises(NoPathError):
            planner.plan(ends[0], ends[1], alpha, zones)
        return
    path = planner.plan(ends[0], ends[1], alpha, zones)
    assert path.cost == pytest.approx(best, rel=1e-12)
    assert_never_enters(path, blocks)


def test_clearance_keeps_the_path_off_every_wall_and_above_every_top_it_crosses() -> None:
    blocks = list(load_world(REPO / "configs" / "urban_world.json").blocks)
    c = 1.5
    for goal in ((38.0, 38.0, 0.0), (2.0, 38.0, 0.0), (38.0, 2.0, 0.0)):
        path = plan_visibility((1.0, 1.0, 0.0), goal, blocks, 1.0, clearance_m=c)
        w = path.waypoints_m
        assert w[0, 2] == c and w[-1, 2] == c  # start and goal raised by the clearance
        t = np.linspace(0.0, 1.0, 801)[:, None]
        points = np.concatenate([a + t * (b - a) for a, b in itertools.pairwise(w)])
        for b in blocks:
            gap = np.maximum.reduce([b.xmin_m - points[:, 0], points[:, 0] - b.xmax_m,
                                     b.ymin_m - points[:, 1], points[:, 1] - b.ymax_m])  # fmt: skip
            # beside a wall: c away from it (L-inf); over it: c above its top
            assert np.all((gap >= c - 1e-9) | (points[:, 2] >= b.zmax_m + c - 1e-9))
        assert points[:, 2].min() >= c - 1e-12


def test_bounds_drop_the_nodes_outside_and_refuse_ends_outside() -> None:
    wall = Block(-1.0, 1.0, -4.0, 4.0, 0.0, 3.0)
    start, goal = (-5.0, 0.0, 0.0), (5.0, 0.0, 0.0)
    wide = VisibilityPlanner([wall], bounds=Block(-10, 10, -10, 10, 0, 20))
    assert wide.plan(start, goal, 2.0).cost == pytest.approx(2 * math.hypot(4.0, 4.0) + 2.0)
    # the ground corners at y = +-4 and the heights above 2.9 m are out: over the top is gone too
    tight = VisibilityPlanner([wall], bounds=Block(-10, 10, -3.5, 3.5, 0, 2.9))
    nodes = tight.graph(start, goal).nodes_m
    assert np.all(np.abs(nodes[:, 1]) <= 3.5) and np.all(nodes[:, 2] <= 2.9)
    with pytest.raises(NoPathError):
        tight.plan(start, goal, 2.0)
    with pytest.raises(InputError, match="outside the world's bounds"):
        wide.plan(start, (11.0, 0.0, 0.0), 2.0)


def test_a_vehicle_inside_a_margin_or_a_zone_plans_its_way_out() -> None:
    block = Block(0.0, 4.0, 0.0, 4.0, 0.0, 10.0)
    planner = VisibilityPlanner([block], standoff_m=2.0)
    zone = NoFlyZone(-3.0, -3.0, 2.0)
    beside = (-1.0, 2.0, 0.0)  # 1 m from the wall: inside the 2 m margin
    with pytest.raises(InputError, match="within 2 m of a building"):
        planner.plan(beside, (10.0, 10.0, 0.0), 1.0)
    path = planner.plan(beside, (10.0, 10.0, 0.0), 1.0, [zone], from_vehicle=True)
    np.testing.assert_array_equal(path.waypoints_m[0], beside)
    assert_never_enters(path, [block])
    in_zone = (-3.5, -3.0, 0.0)
    with pytest.raises(InputError, match="no-fly"):
        planner.plan(in_zone, (10.0, 10.0, 0.0), 1.0, [zone])
    out = planner.plan(in_zone, (10.0, 10.0, 0.0), 1.0, [zone], from_vehicle=True)
    legs = list(itertools.pairwise(out.waypoints_m))
    assert all(not oracle_crosses_disk(a, b, zone) for a, b in legs[1:])
    # a vehicle over a roof (its own height on the top face) leaves over the top edges
    roof = planner.plan((2.0, 2.0, 10.0), (10.0, 10.0, 0.0), 1.0, from_vehicle=True)
    assert_never_enters(roof, [block])


def test_a_goal_in_a_zone_moves_to_the_nearest_node_outside_every_zone() -> None:
    block = Block(0.0, 4.0, 0.0, 4.0, 0.0, 10.0)
    zones = [NoFlyZone(8.0, 2.0, 2.5), NoFlyZone(10.0, 2.0, 1.0)]
    planner = VisibilityPlanner([block])
    with pytest.raises(InputError, match=r"goal .* is in a no-fly zone"):
        planner.plan((-5.0, 2.0, 0.0), (8.5, 2.0, 0.0), 1.0, zones)
    path = planner.plan((-5.0, 2.0, 0.0), (8.5, 2.0, 0.0), 1.0, zones, goal_to_nearest_valid=True)
    nodes = planner.graph((-5.0, 2.0, 0.0), (-5.0, 2.0, 0.0), zones).nodes_m[2:]
    free = [n for n in nodes if not any(oracle_crosses_disk(n, n, z) for z in zones)]
    nearest = min(free, key=lambda n: float(np.linalg.norm(n - np.array([8.5, 2.0, 0.0]))))
    np.testing.assert_allclose(path.waypoints_m[-1], nearest)
