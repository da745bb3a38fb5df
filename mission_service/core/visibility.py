"""The visibility planner over cuboid buildings (thesis 5.1), flat ground at z = 0.

Nodes (5.1.1): start, goal, every block's four ground corners (z = 0) and the midpoint of every
block edge above the ground (the four vertical edges at ``z = zmax / 2``, the four top edges at
``z = zmax``); nodes inside a building are dropped. Edges (5.1.2): a node pair is kept when its
segment passes through the interior of no building, a complex building being the union of its
touching blocks (:func:`mission_service.core.obstacles.segments_enter_union`), so a segment along
the face two touching blocks share is rejected. Cost (eq. 5.13, h = z):

    C_ij = |n_i - n_j| (1 + alpha (z_i + z_j) / 2)

and Dijkstra's algorithm gives the cheapest node sequence from start to goal.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from mission_service.core.obstacles import (
    BoolArray,
    buildings,
    points_in_union_interior,
    segments_enter_blocks,
    segments_enter_union,
)
from mission_service.errors import InputError, NoPathError
from mission_service.types import Block, FloatArray, IntArray, PlannedPath

_CHUNK_PAIRS = 16384
"""Node pairs tested per vectorised batch (bounds the temporary arrays)."""


def candidate_nodes(blocks: Sequence[Block]) -> FloatArray:
    """``(K, 3)`` distinct block nodes: ground corners and midpoints of the edges above ground.

    Blocks whose top is at or below the ground contribute their ground corners only.
    """
    rows: list[tuple[float, float, float]] = []
    for b in blocks:
        xs = (b.xmin_m, b.xmax_m)
        ys = (b.ymin_m, b.ymax_m)
        xm = 0.5 * (b.xmin_m + b.xmax_m)
        ym = 0.5 * (b.ymin_m + b.ymax_m)
        rows.extend((x, y, 0.0) for x in xs for y in ys)
        if b.zmax_m > 0.0:
            rows.extend((x, y, 0.5 * b.zmax_m) for x in xs for y in ys)
            rows.extend((xm, y, b.zmax_m) for y in ys)
            rows.extend((x, ym, b.zmax_m) for x in xs)
    if not rows:
        return np.zeros((0, 3))
    return np.unique(np.array(rows, dtype=np.float64), axis=0)


def segments_blocked(p0_m: FloatArray, p1_m: FloatArray, blocks: Sequence[Block]) -> BoolArray:
    """``(M,)``: whether each segment passes through the interior of any building.

    A segment entering an open block is blocked (:func:`segments_enter_blocks`); the others are
    tested against the union of each complex building of two or more touching blocks.
    """
    if not blocks:
        return np.zeros(p0_m.shape[0], dtype=np.bool_)
    blocked: BoolArray = np.any(segments_enter_blocks(p0_m, p1_m, blocks), axis=1)
    for group in buildings(blocks):
        if len(group) > 1:
            free = np.flatnonzero(~blocked)
            members = [blocks[k] for k in group]
            blocked[free] = segments_enter_union(p0_m[free], p1_m[free], members)
    return blocked


def visible_pairs(nodes_m: FloatArray, blocks: Sequence[Block]) -> tuple[IntArray, IntArray]:
    """The node pairs ``(i, j)``, ``i < j``, whose segment enters no building (eq. 5.9, 5.10)."""
    i_all, j_all = np.triu_indices(nodes_m.shape[0], k=1)
    keep = np.zeros(i_all.size, dtype=np.bool_)
    for start in range(0, i_all.size, _CHUNK_PAIRS):
        i = i_all[start : start + _CHUNK_PAIRS]
        j = j_all[start : start + _CHUNK_PAIRS]
        keep[start : start + i.size] = ~segments_blocked(nodes_m[i], nodes_m[j], blocks)
    return i_all[keep].astype(np.int64), j_all[keep].astype(np.int64)


def edge_costs(a_m: FloatArray, b_m: FloatArray, alpha: float) -> FloatArray:
    """``C_ij = |n_i - n_j| (1 + alpha (z_i + z_j) / 2)`` for rows of ``a`` and ``b`` (eq. 5.13)."""
    length = np.linalg.norm(b_m - a_m, axis=-1)
    return np.asarray(length * (1.0 + alpha * 0.5 * (a_m[..., 2] + b_m[..., 2])), dtype=np.float64)


def _check_point(
    name: str, point: tuple[float, float, float], blocks: Sequence[Block]
) -> FloatArray:
    p = np.asarray(point, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(p)):
        raise InputError(f"{name} {tuple(point)} must be finite")
    if p[2] < 0.0:
        raise InputError(f"{name} {tuple(point)} is below the ground (z < 0)")
    if points_in_union_interior(p, blocks)[0]:
        raise InputError(f"{name} {tuple(point)} is inside a building")
    return p


def plan_visibility(
    start_m: tuple[float, float, float],
    goal_m: tuple[float, float, float],
    blocks: Sequence[Block],
    alpha: float,
) -> PlannedPath:
    """The cheapest path from start to goal on the visibility graph (thesis 5.1, eq. 5.13).

    Raises :class:`InputError` when start or goal is not finite, below the ground or inside a
    building, or alpha is negative; :class:`NoPathError` when no path joins them.
    """
    if not (math.isfinite(alpha) and alpha >= 0.0):
        raise InputError(f"alpha must be finite and >= 0, got {alpha}")
    start = _check_point("start", start_m, blocks)
    goal = _check_point("goal", goal_m, blocks)
    if np.array_equal(start, goal):
        return PlannedPath("visibility", alpha, 0.0, 0.0, np.stack([start, goal]))
    block_nodes = candidate_nodes(blocks)
    block_nodes = block_nodes[~points_in_union_interior(block_nodes, blocks)]
    same = np.all(block_nodes == start, axis=1) | np.all(block_nodes == goal, axis=1)
    nodes = np.vstack([start, goal, block_nodes[~same]])
    i, j = visible_pairs(nodes, blocks)
    n = nodes.shape[0]
    graph = coo_matrix((edge_costs(nodes[i], nodes[j], alpha), (i, j)), shape=(n, n)).tocsr()
    dist, pred = dijkstra(graph, directed=False, indices=0, return_predecessors=True)
    if not np.isfinite(dist[1]):
        raise NoPathError(f"no visible path joins start {tuple(start_m)} and goal {tuple(goal_m)}")
    order = [1]
    while order[-1] != 0:
        order.append(int(pred[order[-1]]))
    waypoints = nodes[order[::-1]]
    steps = np.diff(waypoints, axis=0)
    return PlannedPath(
        planner="visibility",
        alpha=alpha,
        cost=float(edge_costs(waypoints[:-1], waypoints[1:], alpha).sum()),
        length_m=float(np.linalg.norm(steps, axis=1).sum()),
        waypoints_m=waypoints,
    )
