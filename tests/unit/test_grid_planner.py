"""Grid planner (eq. 6.1-6.3) against independent oracles: networkx, geometry, analytic costs."""

from __future__ import annotations

import itertools
import math

import networkx as nx
import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from mission_service.adapters.terrain_files import BUNDLED_TERRAIN, load_terrain
from mission_service.core.grid_planner import GridPlanner
from mission_service.core.terrain import Terrain
from mission_service.errors import InputError, NoPathError
from mission_service.types import Block, NoFlyZone, PlannedPath

Point = tuple[float, float]
NEIGHBOURS = [(ox, oy) for oy in (-1, 0, 1) for ox in (-1, 0, 1) if (ox, oy) != (0, 0)]


# --- independent geometry (orientation tests, not slabs) ----------------------------------------


def _orient(a: Point, b: Point, c: Point) -> float:
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def _on_segment(a: Point, b: Point, c: Point) -> bool:
    return min(a[0], b[0]) <= c[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= c[1] <= max(a[1], b[1])


def _segments_meet(p: Point, q: Point, a: Point, b: Point) -> bool:
    d1, d2, d3, d4 = _orient(a, b, p), _orient(a, b, q), _orient(p, q, a), _orient(p, q, b)
    if ((d1 > 0 > d2) or (d1 < 0 < d2)) and ((d3 > 0 > d4) or (d3 < 0 < d4)):
        return True
    return (
        (d1 == 0 and _on_segment(a, b, p))
        or (d2 == 0 and _on_segment(a, b, q))
        or (d3 == 0 and _on_segment(p, q, a))
        or (d4 == 0 and _on_segment(p, q, b))
    )


def _inside(pt: Point, b: Block) -> bool:
    return b.xmin_m <= pt[0] <= b.xmax_m and b.ymin_m <= pt[1] <= b.ymax_m


def _segment_meets_footprint(p: Point, q: Point, b: Block) -> bool:
    if _inside(p, b) or _inside(q, b):
        return True
    c = [(b.xmin_m, b.ymin_m), (b.xmax_m, b.ymin_m), (b.xmax_m, b.ymax_m), (b.xmin_m, b.ymax_m)]
    return any(_segments_meet(p, q, c[i], c[(i + 1) % 4]) for i in range(4))


# --- the oracle graph, built from the terrain and eq. 6.3 alone ---------------------------------


def _centre(t: Terrain, ix: int, iy: int) -> Point:
    return (t.origin_x_m + ix * t.dx_m, t.origin_y_m + iy * t.dy_m)


def _node_kept(t: Terrain, ix: int, iy: int, blocks: list[Block], zones: list[NoFlyZone]) -> bool:
    z = float(t.heights_m[iy, ix])
    p = _centre(t, ix, iy)
    return (
        not math.isnan(z)
        and not any(_inside(p, b) for b in blocks)
        and not any(math.hypot(p[0] - f.x_m, p[1] - f.y_m) < f.radius_m for f in zones)
    )


def _oracle(t: Terrain, alpha: float, blocks: list[Block], zones: list[NoFlyZone]) -> nx.Graph:
    h_min = float(np.nanmin(t.heights_m))
    g = nx.Graph()
    kept = {
        (ix, iy) for iy in range(t.ny) for ix in range(t.nx) if _node_kept(t, ix, iy, blocks, zones)
    }
    g.add_nodes_from(kept)
    for ix, iy in kept:
        for ox, oy in NEIGHBOURS:
            jx, jy = ix + ox, iy + oy
            if (jx, jy) not in kept:
                continue
            p, q = _centre(t, ix, iy), _centre(t, jx, jy)
            if any(_segment_meets_footprint(p, q, b) for b in blocks):
                continue
            za, zb = float(t.heights_m[iy, ix]), float(t.heights_m[jy, jx])
            dist = math.sqrt((q[0] - p[0]) ** 2 + (q[1] - p[1]) ** 2 + (zb - za) ** 2)
            g.add_edge((ix, iy), (jx, jy), weight=dist * (1 + alpha * (za + zb - 2 * h_min) / 2))
    return g


def _random_case(
    seed: int,
) -> tuple[Terrain, float, list[Block], list[NoFlyZone], Point, Point]:
    rng = np.random.default_rng(seed)
    ny, nx_ = int(rng.integers(4, 12)), int(rng.integers(4, 12))
    # dyadic cell sizes and half-cell block edges: exact touches are decided exactly by both sides
    dx, dy = (float(v) for v in rng.choice([0.5, 0.75, 1.0, 1.5, 2.0], size=2))
    heights = rng.uniform(0.0, 6.0, size=(ny, nx_))
    heights[rng.random((ny, nx_)) < 0.12] = np.nan
    ox, oy = (float(v) for v in rng.choice([0.0, -3.0, 10.5], size=2))
    t = Terrain(heights_m=heights, dx_m=dx, dy_m=dy, origin_x_m=ox, origin_y_m=oy)
    blocks = []
    for _ in range(int(rng.integers(0, 3))):
        x0 = ox + float(rng.integers(-1, 2 * nx_)) * dx / 2
        y0 = oy + float(rng.integers(-1, 2 * ny)) * dy / 2
        w, h = float(rng.integers(0, 4)) * dx / 2, float(rng.integers(0, 4)) * dy / 2
        blocks.append(Block(x0, x0 + w, y0, y0 + h, 0.0, 5.0))
    zones = [
        NoFlyZone(
            ox + float(rng.uniform(0, nx_ * dx)),
            oy + float(rng.uniform(0, ny * dy)),
            float(rng.uniform(0.2, 2.5)),
        )
        for _ in range(int(rng.integers(0, 3)))
    ]
    alpha = float(rng.choice([0.0, 0.2, 1.0, 2.0, 7.5]))
    kept = [
        (ix, iy) for iy in range(ny) for ix in range(nx_) if _node_kept(t, ix, iy, blocks, zones)
    ]
    picks = rng.choice(len(kept), size=2)
    jitter = rng.uniform(-0.45, 0.45, size=4)
    xmin, xmax, ymin, ymax = t.extent_m
    s = _centre(t, *kept[int(picks[0])])
    g = _centre(t, *kept[int(picks[1])])
    start = (
        min(max(s[0] + jitter[0] * dx, xmin), xmax),
        min(max(s[1] + jitter[1] * dy, ymin), ymax),
    )
    goal = (
        min(max(g[0] + jitter[2] * dx, xmin), xmax),
        min(max(g[1] + jitter[3] * dy, ymin), ymax),
    )
    return t, alpha, blocks, zones, start, goal


def _check_chain(path: PlannedPath, oracle: nx.Graph) -> float:
    """The path is a chain of oracle edges (8-neighbours); returns its summed oracle weight."""
    assert path.nodes is not None
    nodes = [(int(a), int(b)) for a, b in path.nodes]
    total = 0.0
    for u, v in itertools.pairwise(nodes):
        assert max(abs(u[0] - v[0]), abs(u[1] - v[1])) == 1
        assert oracle.has_edge(u, v), (u, v)
        total += oracle.edges[u, v]["weight"]
    return total


@pytest.mark.parametrize("seed", range(60))
def test_cost_equals_networkx_dijkstra(seed: int) -> None:
    t, alpha, blocks, zones, start, goal = _random_case(seed)
    oracle = _oracle(t, alpha, blocks, zones)
    planner = GridPlanner(t, alpha, blocks)
    s = (round((start[0] - t.origin_x_m) / t.dx_m), round((start[1] - t.origin_y_m) / t.dy_m))
    g = (round((goal[0] - t.origin_x_m) / t.dx_m), round((goal[1] - t.origin_y_m) / t.dy_m))
    if not nx.has_path(oracle, s, g):
        with pytest.raises(NoPathError, match="no path joins start"):
            planner.plan(start, goal, no_fly=zones)
        return
    expected = nx.dijkstra_path_length(oracle, s, g)
    path = planner.plan(start, goal, no_fly=zones, clearance_m=1.5)
    assert path.cost == pytest.approx(expected, rel=1e-9, abs=1e-12)
    assert path.nodes is not None
    assert tuple(path.nodes[0]) == s and tuple(path.nodes[-1]) == g
    assert _check_chain(path, oracle) == pytest.approx(path.cost, rel=1e-12, abs=1e-12)
    # waypoints: cell centres at terrain height + clearance; length is the 3-D polyline
    ix, iy = path.nodes[:, 0], path.nodes[:, 1]
    np.testing.assert_allclose(path.waypoints_m[:, 0], t.origin_x_m + ix * t.dx_m)
    np.testing.assert_allclose(path.waypoints_m[:, 1], t.origin_y_m + iy * t.dy_m)
    np.testing.assert_allclose(path.waypoints_m[:, 2], t.heights_m[iy, ix] + 1.5)
    seg = np.diff(path.waypoints_m, axis=0)
    assert path.length_m == pytest.approx(float(np.linalg.norm(seg, axis=1).sum()), rel=1e-12)
    assert path.planner == "grid" and path.alpha == alpha


def test_higher_alpha_flies_lower_on_bundled_terrain() -> None:
    t = load_terrain(BUNDLED_TERRAIN)
    rel = t.relative_heights_m()
    means = []
    for alpha in (0.0, 0.2, 2.0):
        path = GridPlanner(t, alpha).plan((5.0, 5.0), (45.0, 45.0))
        assert path.nodes is not None
        means.append(float(rel[path.nodes[:, 1], path.nodes[:, 0]].mean()))
    assert means[0] > means[1] > means[2]


def test_alpha_zero_flat_terrain_is_octile_distance_with_unequal_cells() -> None:
    # flat ground: C_ij is the horizontal length; 3 diagonal steps (2, 1) and 4 steps of dx = 2
    t = Terrain(heights_m=np.full((6, 9), 3.0), dx_m=2.0, dy_m=1.0)
    path = GridPlanner(t, 5.0).plan((0.0, 0.0), (14.0, 3.0))
    assert path.cost == pytest.approx(3 * math.sqrt(5.0) + 4 * 2.0, rel=1e-12)
    assert path.length_m == pytest.approx(path.cost, rel=1e-12)


def test_every_waypoint_keeps_out_of_every_no_fly_disk() -> None:
    t = load_terrain(BUNDLED_TERRAIN)
    zones = [NoFlyZone(25.0, 25.0, 6.0), NoFlyZone(12.0, 30.0, 4.0), NoFlyZone(38.0, 15.0, 5.5)]
    planner = GridPlanner(t, 2.0)
    free = planner.plan((5.0, 5.0), (45.0, 45.0))
    assert free.nodes is not None
    # the first zone sits on the free path, so the replan must go round it
    assert (np.hypot(free.waypoints_m[:, 0] - 25.0, free.waypoints_m[:, 1] - 25.0) < 6.0).any()
    path = planner.plan((5.0, 5.0), (45.0, 45.0), no_fly=zones)
    for z in zones:
        d = np.hypot(path.waypoints_m[:, 0] - z.x_m, path.waypoints_m[:, 1] - z.y_m)
        assert (d >= z.radius_m).all()
    assert path.cost > free.cost
    np.testing.assert_array_equal(planner.graph.data, GridPlanner(t, 2.0).graph.data)


def test_building_footprints_are_never_entered() -> None:
    t = load_terrain(BUNDLED_TERRAIN)
    blocks = [Block(15.3, 30.7, 10.2, 18.9, 0.0, 20.0), Block(30.0, 34.0, 25.0, 45.0, 0.0, 8.0)]
    path = GridPlanner(t, 0.0, blocks).plan((5.0, 5.0), (45.0, 45.0))
    pts = path.waypoints_m[:, :2]
    for a, b in itertools.pairwise(pts):
        for s in np.linspace(0.0, 1.0, 41):
            p = a + s * (b - a)
            assert not any(_inside((float(p[0]), float(p[1])), blk) for blk in blocks)
    assert path.cost > GridPlanner(t, 0.0).plan((5.0, 5.0), (45.0, 45.0)).cost


@pytest.mark.parametrize(
    ("block", "expected"),
    [
        (Block(0.4, 0.6, 0.4, 0.6, 0.0, 1.0), 2.0),  # clips both diagonals of the first cell
        (Block(0.5, 0.9, 0.5, 0.9, 0.0, 1.0), 2.0),  # only its corner touches the diagonal
        (Block(0.6, 0.9, 0.1, 0.4, 0.0, 1.0), math.sqrt(2.0)),  # beside the diagonal
    ],
)
def test_diagonal_edges_and_footprint_corners(block: Block, expected: float) -> None:
    t = Terrain(heights_m=np.zeros((3, 3)), dx_m=1.0, dy_m=1.0)
    path = GridPlanner(t, 1.0, [block]).plan((0.0, 0.0), (1.0, 1.0))
    assert path.cost == pytest.approx(expected, rel=1e-12)


def test_removed_start_or_goal_names_it_and_why() -> None:
    heights = np.zeros((8, 8))
    heights[1, 1] = np.nan
    t = Terrain(heights_m=heights, dx_m=1.0, dy_m=1.0)
    planner = GridPlanner(t, 1.0, [Block(5.5, 6.5, 5.5, 6.5, 0.0, 3.0)])
    with pytest.raises(NoPathError, match=r"^start .*no data"):
        planner.plan((1.2, 0.9), (7.0, 0.0))
    with pytest.raises(NoPathError, match=r"^goal .*building"):
        planner.plan((0.0, 0.0), (6.0, 6.0))
    with pytest.raises(NoPathError, match=r"^goal .*no-fly zone at \(3, 3\)"):
        planner.plan((0.0, 0.0), (3.0, 4.0), no_fly=[NoFlyZone(0.0, 7.0, 1.0), NoFlyZone(3, 3, 2)])
    with pytest.raises(InputError, match=r"^start .*outside the terrain") as err:
        planner.plan((-0.6, 0.0), (7.0, 0.0))
    assert not isinstance(err.value, NoPathError)


def test_unreachable_goal_raises_no_path() -> None:
    heights = np.ones((6, 7))
    heights[:, 3] = np.nan  # a no-data wall splits the terrain
    planner = GridPlanner(Terrain(heights_m=heights, dx_m=1.0, dy_m=1.0), 2.0)
    with pytest.raises(NoPathError, match="no path joins start"):
        planner.plan((0.0, 0.0), (6.0, 5.0))


def test_nearest_valid_snaps_to_the_closest_kept_node() -> None:
    t = Terrain(heights_m=np.zeros((10, 12)), dx_m=1.5, dy_m=0.75)
    zone = NoFlyZone(6.0, 3.0, 2.2)
    planner = GridPlanner(t, 1.0)
    for start in ((6.2, 3.1), (-4.0, 20.0)):
        kept = [
            (ix, iy)
            for iy in range(t.ny)
            for ix in range(t.nx)
            if math.hypot(ix * 1.5 - zone.x_m, iy * 0.75 - zone.y_m) >= zone.radius_m
        ]
        best = min(kept, key=lambda c: (c[0] * 1.5 - start[0]) ** 2 + (c[1] * 0.75 - start[1]) ** 2)
        path = planner.plan(start, (15.0, 6.0), no_fly=[zone], start_snap="nearest_valid")
        assert path.nodes is not None
        assert tuple(path.nodes[0]) == best
        assert tuple(path.nodes[-1]) == (10, 8)
    with pytest.raises(NoPathError, match="start"):
        planner.plan((6.2, 3.1), (15.0, 6.0), no_fly=[zone], start_snap="exact")


def test_a_goal_under_a_zone_is_unreachable_even_when_replanning_from_the_vehicle() -> None:
    t = Terrain(heights_m=np.zeros((10, 12)), dx_m=1.0, dy_m=1.0)
    planner = GridPlanner(t, 1.0)
    zone = NoFlyZone(10.0, 8.0, 2.5)
    with pytest.raises(NoPathError, match="goal"):
        planner.plan((1.0, 1.0), (10.0, 8.0), no_fly=[zone], start_snap="nearest_valid")


def test_start_equal_to_goal_is_a_single_node() -> None:
    t = Terrain(heights_m=np.arange(16.0).reshape(4, 4), dx_m=1.0, dy_m=1.0)
    path = GridPlanner(t, 2.0).plan((1.1, 2.0), (0.9, 2.2))
    assert path.cost == 0.0 and path.length_m == 0.0
    np.testing.assert_allclose(path.waypoints_m, [[1.0, 2.0, 9.0 + 2.0]])


def test_full_graph_structure() -> None:
    ny, nx_ = 5, 7
    t = Terrain(heights_m=np.random.default_rng(3).uniform(0, 4, (ny, nx_)), dx_m=1.0, dy_m=2.0)
    g = GridPlanner(t, 0.5).graph
    assert g.shape == (ny * nx_, ny * nx_)
    assert g.indices.dtype == np.int32 and g.indptr.dtype == np.int32
    # directed 8-neighbour edges: 2 * (horizontal + vertical + 2 diagonal families)
    assert g.nnz == 2 * (ny * (nx_ - 1) + nx_ * (ny - 1) + 2 * (nx_ - 1) * (ny - 1))
    assert (g != g.T).nnz == 0
    assert (g.data > 0).all()


def test_invalid_arguments_are_input_errors() -> None:
    t = Terrain(heights_m=np.zeros((3, 3)), dx_m=1.0, dy_m=1.0)
    with pytest.raises(InputError, match="alpha"):
        GridPlanner(t, -1.0)
    planner = GridPlanner(t, 1.0)
    with pytest.raises(InputError, match="finite"):
        planner.plan((math.nan, 0.0), (1.0, 1.0))
    with pytest.raises(InputError, match="no-fly"):
        planner.plan((0.0, 0.0), (1.0, 1.0), no_fly=[NoFlyZone(1.0, 1.0, math.inf)])


def test_csgraph_semantics_the_planner_relies_on() -> None:
    # explicit zeros in CSR data are edges; an inf edge is never taken; limit keeps exact values
    indptr = np.array([0, 2, 3, 4, 4], dtype=np.int32)
    indices = np.array([1, 3, 2, 3], dtype=np.int32)
    data = np.array([0.0, np.inf, 1.0, 2.0])
    g = sp.csr_matrix((data, indices, indptr), shape=(4, 4))
    dist, pred = dijkstra(g, indices=0, return_predecessors=True)
    np.testing.assert_array_equal(dist, [0.0, 0.0, 1.0, 3.0])
    assert pred[3] == 2
    dist_lim = dijkstra(g, indices=0, limit=1.0)
    np.testing.assert_array_equal(dist_lim, [0.0, 0.0, 1.0, np.inf])


def test_search_bound_survives_rounding_of_the_straight_line_cost() -> None:
    # the straight row is the unique optimum; 15 steps of 0.1 m sum sequentially to
    # 1.5000000000000002 but exactly to 1.5, so a bound without slack would cut the goal off
    t = Terrain(heights_m=np.zeros((3, 16)), dx_m=0.1, dy_m=1.0)
    path = GridPlanner(t, 1.0).plan((0.0, 1.0), (1.5, 1.0))
    assert path.cost == pytest.approx(1.5, rel=1e-12)
    assert path.nodes is not None and (path.nodes[:, 1] == 1).all()
