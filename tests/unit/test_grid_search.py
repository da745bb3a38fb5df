"""The planner's compiled A* against scipy's Dijkstra on the same graph, and that graph (the lazy
CSR) against the networkx oracle built from eq. 6.3 alone.

Random terrains: fractal heights with rectangular no-data holes and scattered NaN cells, unequal
cell sizes, building footprints and no-fly zones; the zone-removed nodes are computed here from
the zone geometry (``hypot < r``) and cut out of scipy's graph, whose distance from the start is
the optimum the plan must reach (rel 1e-9).
"""

from __future__ import annotations

import itertools
import math

import networkx as nx
import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import dijkstra

from mission_service.core.grid_planner import GridPlanner
from mission_service.core.terrain import Terrain
from mission_service.core.terrain_gen import fractal_terrain
from mission_service.errors import NoPathError
from mission_service.types import Block, NoFlyZone
from tests.unit.test_grid_planner import _oracle, _random_case

Cell = tuple[int, int]


def _zone_removed(t: Terrain, zones: list[NoFlyZone]) -> np.ndarray:
    x = t.origin_x_m + np.arange(t.nx)[None, :] * t.dx_m
    y = t.origin_y_m + np.arange(t.ny)[:, None] * t.dy_m
    out = np.zeros((t.ny, t.nx), dtype=bool)
    for z in zones:
        out |= np.hypot(x - z.x_m, y - z.y_m) < z.radius_m
    return out


def _scipy_cost(planner: GridPlanner, zones: list[NoFlyZone], s: Cell, g: Cell) -> float:
    """scipy's Dijkstra on the planner's CSR with every edge at a zone-removed node cut."""
    t = planner.terrain
    keep = sp.diags((~_zone_removed(t, zones)).reshape(-1).astype(np.float64))
    graph = sp.csr_matrix(keep @ planner.graph @ keep)
    graph.eliminate_zeros()
    dist = dijkstra(graph, directed=True, indices=s[1] * t.nx + s[0])
    return float(dist[g[1] * t.nx + g[0]])


def _case(
    seed: int,
) -> tuple[Terrain, float, list[Block], list[NoFlyZone], Cell, Cell]:
    rng = np.random.default_rng(1000 + seed)
    nx_, ny = int(rng.integers(20, 90)), int(rng.integers(20, 90))
    dx, dy = (float(v) for v in rng.choice([0.3, 0.5, 1.0, 2.0, 5.0], size=2, replace=False))
    heights = np.array(
        fractal_terrain(max(nx_, ny), seed, relief_m=float(rng.uniform(1, 40))).heights_m
    )
    heights = heights[:ny, :nx_] + float(rng.uniform(-50, 50))
    for _ in range(int(rng.integers(0, 4))):  # no-data holes
        x0, y0 = int(rng.integers(0, nx_)), int(rng.integers(0, ny))
        heights[y0 : y0 + int(rng.integers(1, 12)), x0 : x0 + int(rng.integers(1, 12))] = np.nan
    heights[rng.random((ny, nx_)) < 0.03] = np.nan
    t = Terrain(heights_m=heights, dx_m=dx, dy_m=dy, origin_x_m=float(rng.uniform(-20, 20)))
    x_hi, y_hi = (nx_ - 1) * dx, (ny - 1) * dy
    blocks = []
    for _ in range(int(rng.integers(0, 5))):
        x0 = t.origin_x_m + float(rng.uniform(0, x_hi))
        y0 = float(rng.uniform(0, y_hi))
        blocks.append(
            Block(
                x0,
                x0 + float(rng.uniform(0, 0.3 * x_hi)),
                y0,
                y0 + float(rng.uniform(0, 0.3 * y_hi)),
                0,
                9,
            )
        )
    zones = [
        NoFlyZone(
            t.origin_x_m + float(rng.uniform(0, x_hi)),
            float(rng.uniform(0, y_hi)),
            float(rng.uniform(0.5, 0.25 * max(x_hi, y_hi))),
        )
        for _ in range(int(rng.integers(0, 4)))
    ]
    removed = GridPlanner(t, 0.0, blocks).node_removed_mask() | _zone_removed(t, zones)
    kept = np.argwhere(~removed)
    a, b = rng.choice(len(kept), size=2, replace=False)
    s = (int(kept[a][1]), int(kept[a][0]))
    g = (int(kept[b][1]), int(kept[b][0]))
    alpha = float(rng.choice([0.0, 0.2, 1.0, 2.0, 7.5]))
    return t, alpha, blocks, zones, s, g


@pytest.mark.parametrize("seed", range(40))
def test_search_cost_equals_scipy_dijkstra(seed: int) -> None:
    t, alpha, blocks, zones, s, g = _case(seed)
    planner = GridPlanner(t, alpha, blocks)
    expected = _scipy_cost(planner, zones, s, g)
    start = (t.origin_x_m + s[0] * t.dx_m, t.origin_y_m + s[1] * t.dy_m)
    goal = (t.origin_x_m + g[0] * t.dx_m, t.origin_y_m + g[1] * t.dy_m)
    if not math.isfinite(expected):
        with pytest.raises(NoPathError, match="no path joins start"):
            planner.plan(start, goal, no_fly=zones)
        return
    path = planner.plan(start, goal, no_fly=zones)
    assert path.cost == pytest.approx(expected, rel=1e-9)
    assert path.nodes is not None
    assert tuple(path.nodes[0]) == s and tuple(path.nodes[-1]) == g
    # a chain of graph edges that avoids every zone-removed node
    removed = _zone_removed(t, zones)
    assert not removed[path.nodes[:, 1], path.nodes[:, 0]].any()
    flat = path.nodes[:, 1] * t.nx + path.nodes[:, 0]
    weights = np.asarray(planner.graph[flat[:-1], flat[1:]]).ravel()
    assert (weights > 0).all()
    assert math.fsum(weights.tolist()) == pytest.approx(path.cost, rel=1e-12)


@pytest.mark.parametrize("seed", range(20))
def test_lazy_csr_graph_equals_the_networkx_oracle(seed: int) -> None:
    t, alpha, blocks, _, _, _ = _random_case(seed)
    graph = GridPlanner(t, alpha, blocks).graph
    oracle = _oracle(t, alpha, blocks, [])
    nodes = [(ix, iy) for iy in range(t.ny) for ix in range(t.nx)]
    oracle.add_nodes_from(nodes)  # the removed nodes too, as empty rows
    expected = nx.to_scipy_sparse_array(oracle, nodelist=nodes, weight="weight", format="csr")
    expected.sort_indices()
    assert graph.indices.dtype == np.int32 and graph.indptr.dtype == np.int32
    assert graph.nnz == expected.nnz
    np.testing.assert_array_equal(graph.indptr, expected.indptr)
    np.testing.assert_array_equal(graph.indices, expected.indices)
    np.testing.assert_allclose(graph.data, expected.data, rtol=1e-13)


@pytest.mark.parametrize(("alpha", "dx", "dy"), [(0.0, 1.0, 1.0), (0.0, 2.0, 0.5), (3.0, 1.0, 1.5)])
def test_flat_ground_ties_reach_the_octile_optimum(alpha: float, dx: float, dy: float) -> None:
    # flat ground: many equal-cost paths; every one costs the octile distance (times 1 + 0)
    t = Terrain(heights_m=np.full((61, 83), 4.0), dx_m=dx, dy_m=dy)
    planner = GridPlanner(t, alpha)
    for (sx, sy), (gx, gy) in itertools.combinations([(0, 0), (82, 60), (10, 55), (70, 3)], 2):
        path = planner.plan((sx * dx, sy * dy), (gx * dx, gy * dy))
        a, b = abs(gx - sx), abs(gy - sy)
        m = min(a, b)
        octile = m * math.hypot(dx, dy) + (a - m) * dx + (b - m) * dy
        assert path.cost == pytest.approx(octile, rel=1e-12)


def test_large_frontier_and_a_zone_across_the_straight_line() -> None:
    # 300 x 300: the heap grows far beyond its first allocation; the zone cuts the direct route
    t = fractal_terrain(300, 11, relief_m=25.0)
    planner = GridPlanner(t, 0.2)
    zones = [NoFlyZone(150.0, 150.0, 60.0), NoFlyZone(60.0, 230.0, 25.0)]
    for z in ([], zones):
        path = planner.plan((5.0, 5.0), (294.0, 290.0), no_fly=z)
        assert path.cost == pytest.approx(_scipy_cost(planner, z, (5, 5), (294, 290)), rel=1e-9)


def test_a_plan_leaves_the_planner_unchanged() -> None:
    # plan() is re-entrant: the removed-node mask it consumes is its own
    t = fractal_terrain(40, 3)
    planner = GridPlanner(t, 2.0)
    before = planner.node_removed_mask().copy()
    zone = NoFlyZone(20.0, 20.0, 6.0)
    first = planner.plan((2.0, 2.0), (37.0, 37.0), no_fly=[zone])
    np.testing.assert_array_equal(planner.node_removed_mask(), before)
    again = planner.plan((2.0, 2.0), (37.0, 37.0), no_fly=[zone])
    assert again.cost == first.cost
    free = planner.plan((2.0, 2.0), (37.0, 37.0))
    assert free.cost == pytest.approx(_scipy_cost(planner, [], (2, 2), (37, 37)), rel=1e-9)
