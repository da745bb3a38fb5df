"""The grid planner (thesis ch. 6): minimum-cost 8-neighbour paths over the terrain grid.

Every valid cell ``(ix, iy)`` is a node ``n = (x, y, z)`` at its cell centre and terrain height,
numbered ``i = iy * nx + ix`` (eq. 6.1 with rows of ``nx`` cells). Each node sees its 8 neighbours
(eq. 6.2) and an edge costs (eq. 6.3)

    ``C_ij = |n_i - n_j| * (1 + alpha * (h_i + h_j) / 2)``

with ``|.|`` the 3-D distance and ``h = z - min valid z >= 0`` the relative height.

The graph is implicit: the planner keeps one byte per cell whose bit ``k`` says that the edge to
neighbour slot ``k`` exists, and the search computes ``C_ij`` from the heights when it relaxes the
edge. The minimum-cost path is found exactly by A* (:func:`grid_search.astar`, compiled with
numba; a binary heap) with the heuristic

    ``H(v) = (1 - 1e-9) * sqrt(L(v)^2 + (z_v - z_goal)^2)``,
    ``L(v) = m * sqrt(dx^2 + dy^2) + (a - m) * dx + (b - m) * dy``, ``m = min(a, b)``,

``a = |ix_v - ix_goal|`` and ``b = |iy_v - iy_goal|``: ``L`` is the shortest horizontal length of
any 8-neighbour path to the goal (every diagonal replaces one x and one y step), and by
Minkowski's inequality ``sum_e sqrt(l_e^2 + dz_e^2) >= sqrt((sum l_e)^2 + (sum |dz_e|)^2)``, so
the 3-D length of any path is at least ``sqrt(L^2 + dz^2)``; its cost is no less, as the factor
``1 + alpha (h_i + h_j) / 2 >= 1``. ``H`` is consistent (``H(u) <= C_uv + H(v)``: ``L`` and
``|dz|`` obey the triangle inequality and ``sqrt(L_uv^2 + dz_uv^2)`` is the edge's length), and
the factor ``1 - 1e-9`` keeps it so by a margin of ``1e-9 C_uv``, above the rounding of the
sums ``g + H`` while they stay below ``1e6 C_uv`` (beyond, an error stays at the level of that
rounding), so the first time the goal leaves the heap its distance is the optimum. A node leaves
the heap at most once (lazy deletion: stale entries are skipped).

Removed nodes:

* no-data cells (NaN heights) and cells whose centre lies inside or on a building footprint
  (``xmin <= x <= xmax`` and ``ymin <= y <= ymax``) have no edges at all, and every edge whose
  segment meets a closed footprint is left out (conservative: touching a corner at one point
  removes the edge too). A block is tested by its footprint only, whatever its height: the
  path flies at terrain + clearance and must never be above a building.
* no-fly zones remove every node whose horizontal distance to the centre is ``< radius_m``
  (thesis 6.3: "setting its cost to inf"). They change per query: the search is given the
  query's removed-node mask (one byte per cell) and never enters a removed node; nothing of the
  graph is copied.

Memory per cell: 3 bytes kept by the planner (edge bits, removed and building masks) beside the
terrain, and 10 bytes during a query (its removed-node mask, which the search consumes as its
closed flags, the float64 distance and the arrival slot, the last two touched only where the
search reaches) plus the heap. The scipy CSR of the same graph (``graph``: float64 weights, int32
indices, about 100 bytes per cell) is built only when asked for.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from mission_service.core.terrain import Terrain
from mission_service.errors import InputError, NoPathError
from mission_service.types import Block, FloatArray, IntArray, NoFlyZone, PlannedPath

if TYPE_CHECKING:  # the module itself loads numba: imported when a planner is built
    from mission_service.core.grid_search import GridGraph

BoolGrid = NDArray[np.bool_]
ByteArray = NDArray[np.uint8]
Int8Array = NDArray[np.int8]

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
_SLOT_X = np.array([ox for ox, _ in _SLOTS], dtype=np.int64)
_SLOT_Y = np.array([oy for _, oy in _SLOTS], dtype=np.int64)
_SLOT_X.setflags(write=False)
_SLOT_Y.setflags(write=False)
_POPCOUNT = np.array([bin(b).count("1") for b in range(256)], dtype=np.int32)
_CSR_MAX_EDGES = np.iinfo(np.int32).max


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
    so both directions of an edge carry the same weight; ``grid_search.edge_weight`` is the same
    expression, operation for operation, in the compiled search.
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

    The edge bits are built once (vectorised numpy); :meth:`plan` is pure and re-entrant, and
    its compiled search releases the GIL.
    """

    def __init__(self, terrain: Terrain, alpha: float, blocks: Sequence[Block] = ()) -> None:
        if not (math.isfinite(alpha) and alpha >= 0.0):
            raise InputError(f"alpha must be finite and >= 0, got {alpha}")
        # numba and the compiled search load here (once per process), never inside a plan
        from mission_service.core import grid_search  # noqa: F401

        self._terrain = terrain
        self._alpha = float(alpha)
        self._blocks = tuple(blocks)
        nx, ny = terrain.nx, terrain.ny
        xs, ys = terrain.cell_centre_m(np.arange(nx), np.arange(ny))
        self._xs_m: FloatArray = xs
        self._ys_m: FloatArray = ys
        self._z_m: FloatArray = np.ascontiguousarray(terrain.heights_m).reshape(-1)
        self._z_m.setflags(write=False)
        self._z_min_m = terrain.min_height_m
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
        self._edge_bits: ByteArray = self._build_edge_bits()
        self._implicit: GridGraph = (
            self._z_m,
            self._z_min_m,
            self._alpha,
            self._edge_bits,
            _SLOT_X,
            _SLOT_Y,
            nx,
            terrain.dx_m,
            terrain.dy_m,
        )
        self._graph: sp.csr_matrix | None = None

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
        """The full graph (no-data cells and buildings removed, no no-fly zone), ``N x N`` CSR.

        Built on first use (float64 weights of eq. 6.3, int32 indices, rows sorted), for scipy's
        ``csgraph``; the planner's own search does not need it.
        """
        if self._graph is None:
            self._graph = self._build_graph()
        return self._graph

    def _build_edge_bits(self) -> ByteArray:
        """``[iy * nx + ix]`` bit ``k`` set where the edge to neighbour slot ``k`` exists."""
        t = self._terrain
        nx, ny = t.nx, t.ny
        keep = ~self._static_removed
        bits = np.zeros((ny, nx), dtype=np.uint8)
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
            bits[src] |= ok.view(np.uint8) << np.uint8(slot)
            bits[dst] |= ok.view(np.uint8) << np.uint8(7 - slot)
        flat = bits.reshape(-1)
        flat.setflags(write=False)
        return flat

    def _build_graph(self) -> sp.csr_matrix:
        t = self._terrain
        n = t.nx * t.ny
        counts = _POPCOUNT[self._edge_bits]
        if int(counts.sum(dtype=np.int64)) > _CSR_MAX_EDGES:
            raise InputError(f"terrain of {n} cells: too many edges for an int32 CSR graph")
        indptr = np.zeros(n + 1, dtype=np.int32)
        np.cumsum(counts, out=indptr[1:])
        del counts
        from mission_service.core.grid_search import csr_fill

        data, indices = csr_fill(self._implicit, indptr)
        graph = sp.csr_matrix((data, indices, indptr), shape=(n, n), copy=False)
        graph.has_sorted_indices = True
        return graph

    def node_removed_mask(self, no_fly: Sequence[NoFlyZone] = ()) -> BoolGrid:
        """``[iy, ix]`` True for every removed node: no data, building, or inside a no-fly disk."""
        removed = self._static_removed.copy()
        for zone in no_fly:
            rows, cols, inside = self._zone_window(zone)
            removed[rows, cols] |= inside
        return removed

    def _zone_window(self, zone: NoFlyZone) -> tuple[slice, slice, BoolGrid]:
        """The window of cells around a zone and its mask ``hypot(x - x_c, y - y_c) < radius``."""
        if not all(math.isfinite(v) for v in (zone.x_m, zone.y_m, zone.radius_m)):
            raise InputError(f"no-fly zone {zone}: centre and radius must be finite")
        t = self._terrain
        r = max(zone.radius_m, 0.0)
        ix0, ix1 = _window(zone.x_m - r, zone.x_m + r, t.origin_x_m, t.dx_m, t.nx)
        iy0, iy1 = _window(zone.y_m - r, zone.y_m + r, t.origin_y_m, t.dy_m, t.ny)
        ddx = self._xs_m[ix0:ix1][None, :] - zone.x_m
        ddy = self._ys_m[iy0:iy1][:, None] - zone.y_m
        return slice(iy0, iy1), slice(ix0, ix1), np.hypot(ddx, ddy) < r

    def _in_zone(self, zone: NoFlyZone, ix: int, iy: int) -> bool:
        rows, cols, inside = self._zone_window(zone)
        return (
            rows.start <= iy < rows.stop
            and cols.start <= ix < cols.stop
            and bool(inside[iy - rows.start, ix - cols.start])
        )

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
        zone = next(z for z in no_fly if self._in_zone(z, ix, iy))
        return f"it is inside the no-fly zone at ({zone.x_m:g}, {zone.y_m:g}) r={zone.radius_m:g}"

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
        t = self._terrain
        removed = self.node_removed_mask(no_fly)
        six, siy = self._snap("start", start_xy, removed, no_fly, start_snap)
        gix, giy = self._snap("goal", goal_xy, removed, no_fly, goal_snap)
        from mission_service.core.grid_search import astar

        nodes = astar(
            self._implicit,
            removed.reshape(-1),  # consumed: the search's closed flags
            siy * t.nx + six,
            giy * t.nx + gix,
        )
        if nodes.size == 0:
            raise NoPathError(
                f"no path joins start ({six}, {siy}) and goal ({gix}, {giy}) "
                "(removed nodes or missing data separate them)"
            )
        return self._path(nodes, clearance_m)

    def _path(self, nodes: IntArray, clearance_m: float) -> PlannedPath:
        t = self._terrain
        ix, iy = nodes % t.nx, nodes // t.nx
        x, y = self._xs_m[ix], self._ys_m[iy]
        z = self._z_m[nodes]
        h = z - self._z_min_m
        dxy_sq = (np.diff(ix) * t.dx_m) ** 2 + (np.diff(iy) * t.dy_m) ** 2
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
