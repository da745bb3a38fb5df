"""The visibility planner over cuboid buildings (thesis 5.1), flat ground at z = 0.

Nodes (5.1.1): start, goal, every block's four ground corners (z = 0) and the midpoint of every
block edge above the ground (the four vertical edges at ``z = zmax / 2``, the four top edges at
``z = zmax``); nodes inside a building are dropped. Edges (5.1.2): a node pair is kept when its
segment passes through the interior of no building, a complex building being the union of its
touching blocks (:func:`mission_service.core.obstacles.segments_enter_union`), so a segment along
the face two touching blocks share is rejected. Cost (eq. 5.13, h = z):

    C_ij = |n_i - n_j| (1 + alpha (z_i + z_j) / 2)

and Dijkstra's algorithm gives the cheapest node sequence from start to goal.

Beyond the thesis (all optional; INTERFACE.md allows more nodes):

* a clearance ``c``: the buildings are grown by ``standoff_m`` horizontally (the configuration
  space of a vehicle that keeps that distance from every wall), the graph is built on the grown
  blocks, and the waypoints are its nodes raised by ``lift_m`` (so a path that crosses a top
  face flies ``lift_m`` above it, as the grid planner's waypoints fly ``c`` above the terrain).
  Raising keeps a path out of every block, which extends below the ground.
* no-fly zones (vertical cylinders over the disks ``|xy - c| < r``): nodes inside a disk are
  dropped, a pair whose horizontal segment comes closer than ``r`` to a centre is rejected (an
  exact segment-disk distance), and each zone adds ``RING_SIDES`` ground nodes on the polygon
  circumscribing its disk (grown by ``RING_MARGIN_M``), whose sides are tangent to it: the way
  round a zone in open ground.
* bounds (the world's box): nodes outside it are dropped, a start or goal outside it refused.
* a start ``from_vehicle`` (replanning from where a vehicle is): the start node's own edges are
  tested against the real footprints of the grown blocks the start lies in and ignore the zones
  that cover it, so that a vehicle inside a margin or a zone can leave it by the shortest way.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from mission_service.core.obstacles import (
    BoolArray,
    buildings,
    grown_footprints,
    point_in_block_interior,
    points_in_union_interior,
    segments_enter_blocks,
    segments_enter_union,
)
from mission_service.errors import InputError, NoPathError
from mission_service.types import Block, FloatArray, IntArray, NoFlyZone, PlannedPath

_CHUNK_PAIRS = 16384
"""Node pairs tested per vectorised batch (bounds the temporary arrays)."""
MAX_VISIBILITY_BLOCKS = 512
"""The most blocks the visibility planner takes (its node pairs grow as the square of them)."""
RING_SIDES = 16
"""Sides of the polygon of ground nodes round each no-fly disk."""
RING_MARGIN_M = 1e-3
"""The ring's sides lie this far outside the disk."""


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


def ring_nodes(zones: Sequence[NoFlyZone]) -> FloatArray:
    """``(RING_SIDES * Z, 3)`` ground nodes: the vertices of the regular polygon whose sides are
    tangent to the circle of radius ``r + RING_MARGIN_M`` round each zone's centre, at the
    circumradius ``(r + RING_MARGIN_M) / cos(pi / RING_SIDES)``."""
    if not zones:
        return np.zeros((0, 3))
    angle = 2.0 * math.pi * np.arange(RING_SIDES) / RING_SIDES
    rows = []
    for z in zones:
        radius = (z.radius_m + RING_MARGIN_M) / math.cos(math.pi / RING_SIDES)
        ring = np.column_stack(
            [z.x_m + radius * np.cos(angle), z.y_m + radius * np.sin(angle), np.zeros(RING_SIDES)]
        )
        rows.append(ring)
    return np.vstack(rows)


def points_in_disks(points_m: FloatArray, zones: Sequence[NoFlyZone]) -> BoolArray:
    """``(N,)``: which points lie horizontally closer than ``r`` to a zone's centre."""
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, points_m.shape[-1])
    inside = np.zeros(p.shape[0], dtype=np.bool_)
    for z in zones:
        inside |= np.hypot(p[:, 0] - z.x_m, p[:, 1] - z.y_m) < z.radius_m
    return inside


def segments_cross_disks(
    p0_m: FloatArray, p1_m: FloatArray, zones: Sequence[NoFlyZone]
) -> BoolArray:
    """``(M,)``: whether each horizontal segment comes closer than ``r`` to a zone's centre.

    Exact: the distance from the centre ``c`` to the segment ``a + u (b - a)`` is taken at the
    clipped projection ``u = clip((c - a).(b - a) / |b - a|^2, 0, 1)``.
    """
    a = np.asarray(p0_m, dtype=np.float64)[:, :2]
    b = np.asarray(p1_m, dtype=np.float64)[:, :2]
    crossed = np.zeros(a.shape[0], dtype=np.bool_)
    ab = b - a
    length2 = (ab**2).sum(axis=1)
    for z in zones:
        ac = np.array([z.x_m, z.y_m]) - a
        u = np.clip((ac * ab).sum(axis=1) / np.where(length2 > 0.0, length2, 1.0), 0.0, 1.0)
        gap = ac - u[:, None] * ab
        crossed |= (gap**2).sum(axis=1) < z.radius_m**2
    return crossed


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


def _pairs_free(
    nodes_m: FloatArray,
    i_all: IntArray,
    j_all: IntArray,
    blocks: Sequence[Block],
    zones: Sequence[NoFlyZone],
) -> BoolArray:
    """Which of the pairs ``(i, j)`` enter no building and cross no zone, in batches."""
    keep = np.zeros(i_all.size, dtype=np.bool_)
    for start in range(0, i_all.size, _CHUNK_PAIRS):
        a = nodes_m[i_all[start : start + _CHUNK_PAIRS]]
        b = nodes_m[j_all[start : start + _CHUNK_PAIRS]]
        keep[start : start + a.shape[0]] = ~(
            segments_blocked(a, b, blocks) | segments_cross_disks(a, b, zones)
        )
    return keep


def visible_pairs(nodes_m: FloatArray, blocks: Sequence[Block]) -> tuple[IntArray, IntArray]:
    """The node pairs ``(i, j)``, ``i < j``, whose segment enters no building (eq. 5.9, 5.10)."""
    i_all, j_all = np.triu_indices(nodes_m.shape[0], k=1)
    keep = _pairs_free(nodes_m, i_all, j_all, blocks, ())
    return i_all[keep].astype(np.int64), j_all[keep].astype(np.int64)


def edge_costs(a_m: FloatArray, b_m: FloatArray, alpha: float) -> FloatArray:
    """``C_ij = |n_i - n_j| (1 + alpha (z_i + z_j) / 2)`` for rows of ``a`` and ``b`` (eq. 5.13)."""
    length = np.linalg.norm(b_m - a_m, axis=-1)
    return np.asarray(length * (1.0 + alpha * 0.5 * (a_m[..., 2] + b_m[..., 2])), dtype=np.float64)


def _new_pairs(n: int, first_ring: int) -> tuple[IntArray, IntArray]:
    """The pairs a plan adds besides the start's: the goal (node 1) with every block and ring
    node, each ring node (from ``first_ring`` on) with every block node and the later rings."""
    blocks = np.arange(2, first_ring, dtype=np.int64)
    rings = np.arange(first_ring, n, dtype=np.int64)
    ri, rj = np.triu_indices(rings.size, k=1)
    return (
        np.concatenate([np.ones(n - 2, dtype=np.int64), np.repeat(rings, blocks.size), rings[ri]]),
        np.concatenate([np.arange(2, n, dtype=np.int64), np.tile(blocks, rings.size), rings[rj]]),
    )


def _finite_point(name: str, point: Sequence[float]) -> FloatArray:
    p = np.asarray(point, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(p)):
        raise InputError(f"{name} {tuple(point)} must be finite")
    if p[2] < 0.0:
        raise InputError(f"{name} {tuple(point)} is below the ground (z < 0)")
    return p


@dataclass(frozen=True, eq=False)
class VisibilityGraph:
    """The graph of one plan: ``nodes_m`` ``(n, 3)`` (row 0 the start, row 1 the goal, then the
    block nodes and the zones' ring nodes), and its visible pairs ``(i, j)``."""

    nodes_m: FloatArray
    i: IntArray
    j: IntArray

    def costs(self, alpha: float) -> FloatArray:
        """Eq. 5.13 along every visible pair."""
        return edge_costs(self.nodes_m[self.i], self.nodes_m[self.j], alpha)


class VisibilityPlanner:
    """The block nodes and their visible pairs, built once per world; :meth:`plan` adds the
    start, the goal and the zones (module docstring)."""

    def __init__(
        self,
        blocks: Sequence[Block],
        *,
        standoff_m: float = 0.0,
        lift_m: float = 0.0,
        bounds: Block | None = None,
    ) -> None:
        if len(blocks) > MAX_VISIBILITY_BLOCKS:
            raise InputError(
                f"visibility planner: {len(blocks)} blocks, at most {MAX_VISIBILITY_BLOCKS}"
            )
        for name, value in (("standoff_m", standoff_m), ("lift_m", lift_m)):
            if not (math.isfinite(value) and value >= 0.0):
                raise InputError(f"visibility planner: {name} must be finite and >= 0")
        self.blocks = tuple(blocks)
        self.standoff_m = float(standoff_m)
        self.lift_m = float(lift_m)
        self.bounds = bounds
        self.obstacles = grown_footprints(self.blocks, self.standoff_m)
        """The blocks the graph avoids: the buildings grown by the standoff."""
        nodes = candidate_nodes(self.obstacles)
        keep = ~points_in_union_interior(nodes, self.obstacles) & self._in_bounds(nodes)
        self.block_nodes_m = nodes[keep]
        self._i, self._j = visible_pairs(self.block_nodes_m, self.obstacles)

    def _in_bounds(self, points_m: FloatArray) -> BoolArray:
        """Inside the closed bounds box, the waypoint (raised by the lift) below its top."""
        b = self.bounds
        if b is None:
            return np.ones(points_m.shape[0], dtype=np.bool_)
        x, y, z = points_m.T
        return np.asarray(
            (x >= b.xmin_m) & (x <= b.xmax_m) & (y >= b.ymin_m) & (y <= b.ymax_m)
            & (z >= min(b.zmin_m, 0.0)) & (z + self.lift_m <= b.zmax_m)
        )  # fmt: skip

    def _why_not_free(self, point: FloatArray, zones: Sequence[NoFlyZone]) -> str | None:
        """Why ``point`` cannot be a node (None: it can)."""
        if points_in_union_interior(point, self.blocks)[0]:
            return "is inside a building"
        if points_in_union_interior(point, self.obstacles)[0]:
            return f"is within {self.standoff_m:g} m of a building"
        if points_in_disks(point[None], zones)[0]:
            return "is in a no-fly zone"
        if not self._in_bounds(point[None])[0]:
            return "is outside the world's bounds"
        return None

    def _start_world(
        self, start: FloatArray, zones: Sequence[NoFlyZone], from_vehicle: bool
    ) -> tuple[tuple[Block, ...], tuple[NoFlyZone, ...]]:
        """The blocks and zones the start's own edges are tested against."""
        if not from_vehicle:
            why = self._why_not_free(start, zones)
            if why is not None:
                raise InputError(f"start {tuple(start.tolist())} {why}")
            return self.obstacles, tuple(zones)
        if points_in_union_interior(start, self.blocks)[0]:
            raise InputError(f"start {tuple(start.tolist())} is inside a building")
        blocks = tuple(
            real if point_in_block_interior(start, grown) else grown
            for real, grown in zip(self.blocks, self.obstacles, strict=True)
        )
        return blocks, tuple(z for z in zones if not points_in_disks(start[None], [z])[0])

    def _goal(
        self,
        goal: FloatArray,
        zones: Sequence[NoFlyZone],
        candidates: FloatArray,
        to_nearest_valid: bool,
    ) -> FloatArray:
        why = self._why_not_free(goal, zones)
        if why is None:
            return goal
        if not to_nearest_valid or candidates.shape[0] == 0:
            raise InputError(f"goal {tuple(goal.tolist())} {why}")
        return np.asarray(
            candidates[int(np.argmin(np.linalg.norm(candidates - goal, axis=1)))], dtype=np.float64
        )

    def graph(
        self,
        start_m: Sequence[float],
        goal_m: Sequence[float],
        no_fly: Sequence[NoFlyZone] = (),
        *,
        from_vehicle: bool = False,
        goal_to_nearest_valid: bool = False,
    ) -> VisibilityGraph:
        """The nodes and visible pairs of one plan (module docstring).

        Raises :class:`InputError` for a start or goal that is not finite, below the ground,
        inside a building (or its standoff), in a zone or outside the bounds; with
        ``goal_to_nearest_valid`` such a goal moves to the nearest node instead.
        """
        zones = tuple(no_fly)
        start = _finite_point("start", start_m)
        goal = _finite_point("goal", goal_m)
        start_blocks, start_zones = self._start_world(start, zones, from_vehicle)
        rings = ring_nodes(zones)
        rings = rings[
            ~points_in_union_interior(rings, self.obstacles)
            & ~points_in_disks(rings, zones)
            & self._in_bounds(rings)
        ]
        block_free = ~points_in_disks(self.block_nodes_m, zones)
        goal = self._goal(
            goal, zones, np.vstack([self.block_nodes_m[block_free], rings]), goal_to_nearest_valid
        )
        # the block nodes outside every zone, without the start's and the goal's duplicates
        usable = block_free & ~(
            np.all(self.block_nodes_m == start, axis=1) | np.all(self.block_nodes_m == goal, axis=1)
        )
        index = np.full(self.block_nodes_m.shape[0], -1, dtype=np.int64)
        index[usable] = 2 + np.arange(int(usable.sum()))
        nodes = np.vstack([start, goal, self.block_nodes_m[usable], rings])
        bi, bj = index[self._i], index[self._j]
        kept = (bi >= 0) & (bj >= 0)
        bi, bj = bi[kept], bj[kept]
        among_blocks = ~segments_cross_disks(nodes[bi], nodes[bj], zones)
        n = nodes.shape[0]
        first_ring = n - rings.shape[0]
        # the start's edges (its own world), then the goal's and the rings'
        si = np.zeros(n - 1, dtype=np.int64)
        sj = np.arange(1, n, dtype=np.int64)
        from_start = _pairs_free(nodes, si, sj, start_blocks, start_zones)
        ni, nj = _new_pairs(n, first_ring)
        from_new = _pairs_free(nodes, ni, nj, self.obstacles, zones)
        return VisibilityGraph(
            nodes_m=nodes,
            i=np.concatenate([si[from_start], bi[among_blocks], ni[from_new]]),
            j=np.concatenate([sj[from_start], bj[among_blocks], nj[from_new]]),
        )

    def plan(
        self,
        start_m: Sequence[float],
        goal_m: Sequence[float],
        alpha: float,
        no_fly: Sequence[NoFlyZone] = (),
        *,
        from_vehicle: bool = False,
        goal_to_nearest_valid: bool = False,
    ) -> PlannedPath:
        """The cheapest path on :meth:`graph` (eq. 5.13), its waypoints raised by the lift.

        Raises :class:`InputError` as :meth:`graph` does or for a negative alpha, and
        :class:`NoPathError` when no path joins start and goal.
        """
        if not (math.isfinite(alpha) and alpha >= 0.0):
            raise InputError(f"alpha must be finite and >= 0, got {alpha}")
        g = self.graph(
            start_m,
            goal_m,
            no_fly,
            from_vehicle=from_vehicle,
            goal_to_nearest_valid=goal_to_nearest_valid,
        )
        lift = np.array([0.0, 0.0, self.lift_m])
        start, goal = g.nodes_m[0], g.nodes_m[1]
        if np.array_equal(start, goal):
            return PlannedPath("visibility", alpha, 0.0, 0.0, np.stack([start, goal]) + lift)
        n = g.nodes_m.shape[0]
        graph = coo_matrix((g.costs(alpha), (g.i, g.j)), shape=(n, n)).tocsr()
        dist, pred = dijkstra(graph, directed=False, indices=0, return_predecessors=True)
        if not np.isfinite(dist[1]):
            raise NoPathError(
                f"no visible path joins start {tuple(start.tolist())} and goal "
                f"{tuple(goal.tolist())}"
            )
        order = [1]
        while order[-1] != 0:
            order.append(int(pred[order[-1]]))
        nodes = g.nodes_m[order[::-1]]
        return PlannedPath(
            planner="visibility",
            alpha=alpha,
            cost=float(edge_costs(nodes[:-1], nodes[1:], alpha).sum()),
            length_m=float(np.linalg.norm(np.diff(nodes, axis=0), axis=1).sum()),
            waypoints_m=nodes + lift,
        )


def plan_visibility(
    start_m: tuple[float, float, float],
    goal_m: tuple[float, float, float],
    blocks: Sequence[Block],
    alpha: float,
    no_fly: Sequence[NoFlyZone] = (),
    *,
    clearance_m: float = 0.0,
    bounds: Block | None = None,
) -> PlannedPath:
    """The cheapest path from start to goal on the visibility graph (thesis 5.1, eq. 5.13),
    ``clearance_m`` from every wall and above every top it crosses (module docstring).

    Raises :class:`InputError` when start or goal is not finite, below the ground, inside a
    building (or within the clearance of one), in a zone or outside the bounds, or alpha is
    negative; :class:`NoPathError` when no path joins them.
    """
    planner = VisibilityPlanner(blocks, standoff_m=clearance_m, lift_m=clearance_m, bounds=bounds)
    return planner.plan(start_m, goal_m, alpha, no_fly)
