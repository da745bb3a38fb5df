"""The grid planner (thesis ch. 6): minimum-cost 8-neighbour paths over the terrain grid.

Every valid cell ``(ix, iy)`` is a node ``n = (x, y, z)`` at its cell centre and terrain height,
numbered ``i = iy * nx + ix`` (eq. 6.1 with rows of ``nx`` cells). Each node sees its 8 neighbours
(eq. 6.2) and an edge costs (eq. 6.3)

    ``C_ij = |n_i - n_j| * (1 + alpha * (h_i + h_j) / 2)``

with ``|.|`` the 3-D distance and ``h = z - min valid z`` the relative height. The minimum-cost
path is found exactly with Dijkstra's algorithm (scipy's compiled ``csgraph.dijkstra``).

Removed nodes:

* no-data cells (NaN heights) and cells whose centre lies inside or on a building footprint
  (``xmin <= x <= xmax`` and ``ymin <= y <= ymax``) have no edges at all, and every edge whose
  segment meets a closed footprint is left out (conservative: touching a corner at one point
  removes the edge too). A block is tested by its footprint only, whatever its height: the
  path flies at terrain + clearance and must never be above a building.
* no-fly zones remove every node whose horizontal distance to the centre is ``< radius_m``
  (thesis 6.3: "setting its cost to inf"). They change per query, so the CSR graph is built once
  and a query with zones copies only the weight array and sets the *outgoing* weights of the
  zone-removed nodes to ``inf``. The masked graph is directed: a removed node keeps its incoming
  edges, but no path can leave it, so it is never inside a path; a path never ends on one either
  (snapping refuses or skips removed nodes).

scipy csgraph semantics relied on (scipy >= 1.11, tested in ``tests/unit/test_grid_planner.py``):
for a CSR input every stored entry is an edge, explicit zeros included (no weight here is zero,
as every edge has a horizontal length), and an edge of weight ``inf`` never improves a distance,
so it is never used; CSR ``indices``/``indptr`` of dtype int32 are used without a copy; with
``limit=L`` every node at distance ``<= L`` gets its exact distance and the others ``inf``.

Search bound: when the straight grid line from start to goal (``max(|dix|, |diy|)`` 8-neighbour
steps) avoids every removed node and missing edge, its cost ``U`` bounds the optimum, so the
search runs with ``limit = U * (1 + 1e-9)`` and skips the nodes farther than ``U``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import dijkstra

from mission_service.core.terrain import Terrain
from mission_service.errors import InputError, NoPathError
from mission_service.types import Block, FloatArray, IntArray, NoFlyZone, PlannedPath

BoolGrid = NDArray[np.bool_]

# Neighbour slots (ox, oy) in ascending order of node offset oy * nx + ox, so that every CSR row
# has sorted column indices. Slot k and slot 7 - k are opposite directions.
_SLOTS: tuple[tuple[int, int], ...] = (
    (-1, -1),
    (0, -1),
    (1, -1),
    (-1, 0),
    (1, 0),
    (-1, 1),
    (0, 1),
    (1, 1),
)
_FORWARD_SLOTS = (4, 5, 6, 7)
_LIMIT_SLACK = 1e-9


def edge_cost(
    dxy_sq_m2: FloatArray | float,
    z_a_m: FloatArray,
    z_b_m: FloatArray,
    h_a_m: FloatArray,
    h_b_m: FloatArray,
    alpha: float,
) -> FloatArray:
    """``C_ij = sqrt(dxy^2 + (z_b - z_a)^2) * (1 + alpha * (h_a + h_b) / 2)`` (eq. 6.3).

    Symmetric to the last bit (``(z_b - z_a)^2 == (z_a - z_b)^2``, ``h_a + h_b == h_b + h_a``),
    so both directions of an edge carry the same weight.
    """
    length = np.sqrt(dxy_sq_m2 + (z_b_m - z_a_m) ** 2)
    return np.asarray(length * (1.0 + alpha * (h_a_m + h_b_m) / 2.0), dtype=np.float64)


def _window(lo: float, hi: float, origin: float, step: float, n: int) -> tuple[int, int]:
    """Index range ``[i0, i1)`` of cells centred in ``[lo, hi]``, widened by one cell each side."""
    i0 = max(math.floor((lo - origin) / step) - 1, 0)
    i1 = min(math.ceil((hi - origin) / step) + 2, n)
    return i0, max(i1, i0)


def _segments_hit_box(
    xa: FloatArray, ya: FloatArray, ddx: float, ddy: float, block: Block
) -> BoolGrid:
    """True where the closed segment ``a -> a + (ddx, ddy)`` meets the closed footprint (slabs)."""
    t_lo = np.zeros(xa.shape)
    t_hi = np.ones(xa.shape)
    hit = np.ones(xa.shape, dtype=bool)
    for a, d, lo, hi in (
        (xa, ddx, block.xmin_m, block.xmax_m),
        (ya, ddy, block.ymin_m, block.ymax_m),
    ):
        if d == 0.0:
            hit &= (a >= lo) & (a <= hi)
        else:
            t1 = (lo - a) / d
            t2 = (hi - a) / d
            t_lo = np.maximum(t_lo, np.minimum(t1, t2))
            t_hi = np.minimum(t_hi, np.maximum(t1, t2))
    return np.asarray(hit & (t_lo <= t_hi))


class GridPlanner:
    """Exact minimum-cost paths on the terrain's 8-neighbour graph (eq. 6.1-6.3).

    The graph is built once (vectorised numpy, int32 CSR); :meth:`plan` is pure and re-entrant.
    """

    def __init__(self, terrain: Terrain, alpha: float, blocks: Sequence[Block] = ()) -> None:
        if not (math.isfinite(alpha) and alpha >= 0.0):
            raise InputError(f"alpha must be finite and >= 0, got {alpha}")
        self._terrain = terrain
        self._alpha = float(alpha)
        self._blocks = tuple(blocks)
        nx, ny = terrain.nx, terrain.ny
        xs, ys = terrain.cell_centre_m(np.arange(nx), np.arange(ny))
        self._xs_m: FloatArray = xs
        self._ys_m: FloatArray = ys
        self._z_m: FloatArray = np.where(terrain.valid, terrain.heights_m, 0.0)
        self._h_m: FloatArray = np.where(terrain.valid, terrain.relative_heights_m(), 0.0)
        in_building = np.zeros((ny, nx), dtype=bool)
        for block in self._blocks:
            ix0, ix1 = _window(block.xmin_m, block.xmax_m, terrain.origin_x_m, terrain.dx_m, nx)
            iy0, iy1 = _window(block.ymin_m, block.ymax_m, terrain.origin_y_m, terrain.dy_m, ny)
            bx, by = xs[ix0:ix1][None, :], ys[iy0:iy1][:, None]
            in_building[iy0:iy1, ix0:ix1] |= (
                (bx >= block.xmin_m)
                & (bx <= block.xmax_m)
                & (by >= block.ymin_m)
                & (by <= block.ymax_m)
            )
        self._in_building: BoolGrid = in_building
        self._static_removed: BoolGrid = ~terrain.valid | in_building
        self._graph = self._build_graph()

    @property
    def terrain(self) -> Terrain:
        """The terrain the graph was built on."""
        return self._terrain

    @property
    def alpha(self) -> float:
        """The height weight of eq. 6.3."""
        return self._alpha

    @property
    def graph(self) -> sp.csr_matrix:
        """The full graph (no-data cells and buildings removed, no no-fly zone), ``N x N`` CSR."""
        return self._graph

    def _build_graph(self) -> sp.csr_matrix:
        t = self._terrain
        nx, ny = t.nx, t.ny
        n = nx * ny
        keep = ~self._static_removed
        weights = np.full((ny, nx, 8), np.inf)
        for slot in _FORWARD_SLOTS:
            ox, oy = _SLOTS[slot]
            # sources a = [iy, ix] over the window whose neighbour b = a + (ox, oy) is in the grid
            ax0, ax1 = max(0, -ox), nx - max(0, ox)
            src = (slice(0, ny - oy), slice(ax0, ax1))
            dst = (slice(oy, ny), slice(ax0 + ox, ax1 + ox))
            ok = keep[src] & keep[dst]
            ddx, ddy = ox * t.dx_m, oy * t.dy_m
            for block in self._blocks:
                ix0, ix1 = _window(block.xmin_m, block.xmax_m, t.origin_x_m, t.dx_m, nx)
                iy0, iy1 = _window(block.ymin_m, block.ymax_m, t.origin_y_m, t.dy_m, ny)
                c0, c1 = max(ix0, ax0), min(ix1, ax1)
                r0, r1 = iy0, min(iy1, ny - oy)
                if c0 >= c1 or r0 >= r1:
                    continue
                xa, ya = np.broadcast_arrays(self._xs_m[None, c0:c1], self._ys_m[r0:r1, None])
                ok[r0:r1, c0 - ax0 : c1 - ax0] &= ~_segments_hit_box(xa, ya, ddx, ddy, block)
            cost = edge_cost(
                ddx * ddx + ddy * ddy,
                self._z_m[src],
                self._z_m[dst],
                self._h_m[src],
                self._h_m[dst],
                self._alpha,
            )
            cost[~ok] = np.inf
            weights[(*src, slot)] = cost
            weights[(*dst, 7 - slot)] = cost
        flat = weights.reshape(n, 8)
        present = np.isfinite(flat)
        offsets = np.array([oy * nx + ox for ox, oy in _SLOTS], dtype=np.int32)
        columns = np.arange(n, dtype=np.int32)[:, None] + offsets[None, :]
        indptr = np.zeros(n + 1, dtype=np.int32)
        np.cumsum(present.sum(axis=1, dtype=np.int32), out=indptr[1:])
        graph = sp.csr_matrix((flat[present], columns[present], indptr), shape=(n, n), copy=False)
        graph.has_sorted_indices = True
        return graph

    def node_removed_mask(self, no_fly: Sequence[NoFlyZone] = ()) -> BoolGrid:
        """``[iy, ix]`` True for every removed node: no data, building, or inside a no-fly disk."""
        removed = self._static_removed.copy()
        for zone in no_fly:
            removed |= self._zone_mask(zone)
        return removed

    def _zone_mask(self, zone: NoFlyZone) -> BoolGrid:
        """``[iy, ix]`` True where ``hypot(x - x_c, y - y_c) < radius`` (computed in its window)."""
        if not all(math.isfinite(v) for v in (zone.x_m, zone.y_m, zone.radius_m)):
            raise InputError(f"no-fly zone {zone}: centre and radius must be finite")
        t = self._terrain
        mask = np.zeros((t.ny, t.nx), dtype=bool)
        r = zone.radius_m
        if r <= 0.0:
            return mask
        ix0, ix1 = _window(zone.x_m - r, zone.x_m + r, t.origin_x_m, t.dx_m, t.nx)
        iy0, iy1 = _window(zone.y_m - r, zone.y_m + r, t.origin_y_m, t.dy_m, t.ny)
        ddx = self._xs_m[ix0:ix1][None, :] - zone.x_m
        ddy = self._ys_m[iy0:iy1][:, None] - zone.y_m
        mask[iy0:iy1, ix0:ix1] = np.hypot(ddx, ddy) < r
        return mask

    def _snap(
        self,
        name: str,
        xy: tuple[float, float],
        removed: BoolGrid,
        no_fly: Sequence[NoFlyZone],
        snap: Literal["exact", "nearest_valid"],
    ) -> tuple[int, int]:
        t = self._terrain
        x, y = float(xy[0]), float(xy[1])
        if not (math.isfinite(x) and math.isfinite(y)):
            raise InputError(f"{name} ({x}, {y}): must be finite")
        if snap == "exact" and not bool(t.contains(x, y)):
            xmin, xmax, ymin, ymax = t.extent_m
            raise InputError(
                f"{name} ({x:g}, {y:g}) is outside the terrain "
                f"(x in [{xmin:g}, {xmax:g}], y in [{ymin:g}, {ymax:g}])"
            )
        cix, ciy = t.cell_of(x, y)
        ix, iy = int(cix), int(ciy)
        if not removed[iy, ix]:
            return ix, iy
        if snap == "exact":
            raise NoPathError(
                f"{name} ({x:g}, {y:g}) snaps to cell ({ix}, {iy}), which is removed: "
                f"{self._removal_reason(ix, iy, no_fly)}"
            )
        d2 = (self._xs_m[None, :] - x) ** 2 + (self._ys_m[:, None] - y) ** 2
        d2[removed] = np.inf
        flat = int(np.argmin(d2))
        if not math.isfinite(float(d2.flat[flat])):
            raise NoPathError(f"{name} ({x:g}, {y:g}): every node of the terrain is removed")
        return flat % t.nx, flat // t.nx

    def _removal_reason(self, ix: int, iy: int, no_fly: Sequence[NoFlyZone]) -> str:
        if not self._terrain.valid[iy, ix]:
            return "the terrain has no data there"
        if self._in_building[iy, ix]:
            return "it is inside a building footprint"
        zone = next(z for z in no_fly if self._zone_mask(z)[iy, ix])
        return f"it is inside the no-fly zone at ({zone.x_m:g}, {zone.y_m:g}) r={zone.radius_m:g}"

    def _masked_graph(self, removed: BoolGrid) -> sp.csr_matrix:
        """The graph with the outgoing weights of every zone-removed node set to ``inf``."""
        g = self._graph
        extra = np.flatnonzero(removed & ~self._static_removed)
        if extra.size == 0:
            return g
        starts = g.indptr[extra].astype(np.int64)
        counts = g.indptr[extra + 1].astype(np.int64) - starts
        entries = np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
        data = g.data.copy()
        data[entries] = np.inf
        return sp.csr_matrix((data, g.indices, g.indptr), shape=g.shape, copy=False)

    def _line_bound(self, s: int, goal: int, removed: BoolGrid) -> float:
        """Cost of the straight 8-neighbour grid line from ``s`` to ``goal``; ``inf`` if blocked."""
        nx = self._terrain.nx
        six, siy, gix, giy = s % nx, s // nx, goal % nx, goal // nx
        steps = max(abs(gix - six), abs(giy - siy))
        if steps == 0:
            return 0.0
        k = np.arange(steps + 1, dtype=np.float64) / steps
        ix = six + np.floor(k * (gix - six) + 0.5).astype(np.int64)
        iy = siy + np.floor(k * (giy - siy) + 0.5).astype(np.int64)
        if removed[iy, ix].any():
            return math.inf
        nodes = iy * nx + ix
        w = np.asarray(self._graph[nodes[:-1], nodes[1:]], dtype=np.float64).ravel()
        if (w == 0.0).any():  # a structural zero: the edge is missing (a building cuts it)
            return math.inf
        return math.fsum(w.tolist())

    def plan(
        self,
        start_xy: tuple[float, float],
        goal_xy: tuple[float, float],
        *,
        no_fly: Sequence[NoFlyZone] = (),
        clearance_m: float = 2.0,
        start_snap: Literal["exact", "nearest_valid"] = "exact",
        goal_snap: Literal["exact", "nearest_valid"] = "exact",
    ) -> PlannedPath:
        """The exact minimum-cost path (sum of eq. 6.3) between the snapped start and goal.

        With ``"exact"`` snapping (the default; the ``plan`` command) a point snaps to the nearest
        cell centre and raises :class:`NoPathError` if that node is removed
        (:class:`InputError` outside the terrain): a goal under a threat is unreachable, never
        moved. ``"nearest_valid"`` snaps to the nearest node that is not removed: the start of a
        replan from wherever the vehicle is, or the goal of an escape from a zone that covers
        the vehicle. Waypoint z = terrain height + ``clearance_m``.
        """
        for name, snap in (("start_snap", start_snap), ("goal_snap", goal_snap)):
            if snap not in ("exact", "nearest_valid"):
                raise InputError(f"{name} must be 'exact' or 'nearest_valid', got {snap!r}")
        if not math.isfinite(clearance_m):
            raise InputError(f"clearance_m must be finite, got {clearance_m}")
        nx = self._terrain.nx
        removed = self.node_removed_mask(no_fly)
        six, siy = self._snap("start", start_xy, removed, no_fly, start_snap)
        gix, giy = self._snap("goal", goal_xy, removed, no_fly, goal_snap)
        s, goal = siy * nx + six, giy * nx + gix
        bound = self._line_bound(s, goal, removed)
        limit = bound * (1.0 + _LIMIT_SLACK) + _LIMIT_SLACK if math.isfinite(bound) else np.inf
        dist, pred = dijkstra(
            self._masked_graph(removed),
            directed=True,
            indices=s,
            return_predecessors=True,
            limit=limit,
        )
        if not math.isfinite(float(dist[goal])):
            raise NoPathError(
                f"no path joins start ({six}, {siy}) and goal ({gix}, {giy}) "
                "(removed nodes or missing data separate them)"
            )
        chain = [goal]
        while chain[-1] != s:
            chain.append(int(pred[chain[-1]]))
        nodes = np.array(chain[::-1], dtype=np.int64)
        return self._path(nodes, clearance_m)

    def _path(self, nodes: IntArray, clearance_m: float) -> PlannedPath:
        nx = self._terrain.nx
        ix, iy = nodes % nx, nodes // nx
        x, y = self._xs_m[ix], self._ys_m[iy]
        z, h = self._z_m[iy, ix], self._h_m[iy, ix]
        dxy_sq = (np.diff(ix) * self._terrain.dx_m) ** 2 + (np.diff(iy) * self._terrain.dy_m) ** 2
        costs = edge_cost(dxy_sq, z[:-1], z[1:], h[:-1], h[1:], self._alpha)
        length = np.sqrt(dxy_sq + np.diff(z) ** 2)
        return PlannedPath(
            planner="grid",
            alpha=self._alpha,
            cost=math.fsum(costs.tolist()),
            length_m=math.fsum(length.tolist()),
            waypoints_m=np.column_stack([x, y, z + clearance_m]),
            nodes=np.column_stack([ix, iy]).astype(np.int64),
        )
