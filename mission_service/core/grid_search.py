"""Compiled kernels of the grid planner: A* over the implicit 8-neighbour graph, and its CSR.

Pure functions of arrays (no I/O, no state), compiled by numba when this module is imported
(:mod:`~mission_service.core.grid_planner` imports it when a planner is built, so that a process
that never plans never loads numba). ``cache=True`` keeps the machine code beside this file
(``__pycache__``): the first import on a machine compiles (a few seconds), later ones load it.

The graph is given as in :class:`~mission_service.core.grid_planner.GridPlanner`: flat arrays
over the nodes ``i = iy * nx + ix``, the heights ``z_m`` and one byte ``edge_bits`` per node
whose bit ``k`` says that the edge to the neighbour ``(ix + slot_x[k], iy + slot_y[k])`` exists
(so an edge never leaves the grid). Its weight is eq. 6.3 with ``h = z - z_min``, computed when
the edge is relaxed: :func:`edge_weight`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba
import numpy as np
from numba import types as nt
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
GridGraph = tuple[
    FloatArray, float, float, NDArray[np.uint8], IntArray, IntArray, int, float, float
]
"""``(z_m, z_min_m, alpha, edge_bits, slot_x, slot_y, nx, dx_m, dy_m)``: the implicit graph (all
arrays flat, C-contiguous and read-only; ``slot_*`` the 8 neighbour offsets in cells)."""
_F = TypeVar("_F", bound=Callable[..., object])

HEURISTIC_SHRINK = 1.0 - 1e-9
"""``H`` is scaled by this so that it stays consistent through the rounding of the sums."""

_HEAP_START = 1024
_START_MARK = 255

_RO_F64 = nt.Array(nt.float64, 1, "C", readonly=True)
_RO_U8 = nt.Array(nt.uint8, 1, "C", readonly=True)
_RO_I64 = nt.Array(nt.int64, 1, "C", readonly=True)
_GRAPH_TYPE = nt.Tuple(  # type: ignore[no-untyped-call]  # numba's stubs leave Tuple untyped
    (_RO_F64, nt.float64, nt.float64, _RO_U8, _RO_I64, _RO_I64, nt.int64, nt.float64, nt.float64)
)
_ASTAR_SIGNATURE = nt.int64[::1](_GRAPH_TYPE, nt.boolean[::1], nt.int64, nt.int64)


def _compiled(signature: Any = None) -> Callable[[_F], _F]:
    """numba's ``njit`` (cached on disk, the GIL released), typed as the function it compiles;
    with a signature it compiles (or loads) at import, for exactly those argument types."""

    def wrap(fn: _F) -> _F:
        return cast(_F, numba.njit(signature, cache=True, nogil=True)(fn))

    return wrap


@_compiled()
def edge_weight(
    dxy_sq_m2: float, z_a_m: float, z_b_m: float, z_min_m: float, alpha: float
) -> float:
    """``C_ij = sqrt(dxy^2 + (z_b - z_a)^2) * (1 + alpha * (h_a + h_b) / 2)``, ``h = z - z_min``.

    The same operations in the same order as ``grid_planner.edge_cost`` (numpy), so that both
    give the same bits, and symmetric: ``(z_b - z_a)^2 == (z_a - z_b)^2``, ``h_a + h_b ==
    h_b + h_a``.
    """
    length = math.sqrt(dxy_sq_m2 + (z_b_m - z_a_m) ** 2)
    return length * (1.0 + alpha * ((z_a_m - z_min_m) + (z_b_m - z_min_m)) / 2.0)


@_compiled()
def _expand(
    graph: GridGraph,
    closed: NDArray[np.bool_],
    goal: int,
    dist: FloatArray,
    arrival: NDArray[np.uint8],
    keys: FloatArray,
    nodes: IntArray,
    size: int,
) -> int:
    """Run A* from the heap ``keys[:size], nodes[:size]`` until the goal is closed (returns -1),
    the heap is empty (0), or it may not hold one more node's 8 pushes (returns its size: the
    caller grows it and calls again). The arrays are never replaced here, which keeps numba's
    loop free of reference counting."""
    z_m, z_min_m, alpha, edge_bits, slot_x, slot_y, nx, dx_m, dy_m = graph
    step_sq = np.empty(8, dtype=np.float64)
    offset = np.empty(8, dtype=np.int64)
    for k in range(8):
        ddx, ddy = slot_x[k] * dx_m, slot_y[k] * dy_m
        step_sq[k] = ddx * ddx + ddy * ddy
        offset[k] = slot_y[k] * nx + slot_x[k]
    diag_m = math.sqrt(dx_m * dx_m + dy_m * dy_m)
    gx, gy, z_goal = goal % nx, goal // nx, z_m[goal]
    while size > 0:
        if size + 8 > keys.size:
            return size
        # pop the smallest key: the last entry sifts down from the root
        u = nodes[0]
        size -= 1
        key, node, i = keys[size], nodes[size], 0
        while True:
            child = 2 * i + 1
            if child >= size:
                break
            if child + 1 < size and keys[child + 1] < keys[child]:
                child += 1
            if key <= keys[child]:
                break
            keys[i], nodes[i] = keys[child], nodes[child]
            i = child
        keys[i], nodes[i] = key, node
        if closed[u]:
            continue
        closed[u] = True
        if u == goal:
            return -1
        ux, uy, z_u, g_u, bits = u % nx, u // nx, z_m[u], dist[u], edge_bits[u]
        for k in range(8):
            if not (bits >> k) & 1:
                continue
            v = u + offset[k]
            if closed[v]:
                continue
            z_v = z_m[v]
            g_v = g_u + edge_weight(step_sq[k], z_u, z_v, z_min_m, alpha)
            if arrival[v] != 0 and g_v >= dist[v]:
                continue
            dist[v] = g_v
            arrival[v] = k + 1
            a, b = abs(ux + slot_x[k] - gx), abs(uy + slot_y[k] - gy)
            m = min(a, b)
            flat_m = m * diag_m + (a - m) * dx_m + (b - m) * dy_m
            dz_m = z_v - z_goal
            key = g_v + HEURISTIC_SHRINK * math.sqrt(flat_m * flat_m + dz_m * dz_m)
            # push: sift up from the end
            i = size
            size += 1
            while i > 0:
                parent = (i - 1) >> 1
                if keys[parent] <= key:
                    break
                keys[i], nodes[i] = keys[parent], nodes[parent]
                i = parent
            keys[i], nodes[i] = key, v
    return 0


@_compiled(_ASTAR_SIGNATURE)
def astar(graph: GridGraph, closed: NDArray[np.bool_], start: int, goal: int) -> IntArray:
    """The nodes of a minimum-cost path ``start -> goal``, in order (empty if there is none).

    A* with ``H(v) = HEURISTIC_SHRINK * sqrt(L(v)^2 + (z_v - z_goal)^2)``, ``L`` the octile
    distance (``m sqrt(dx^2 + dy^2) + (a - m) dx + (b - m) dy``, ``a, b`` the cell offsets to
    the goal, ``m = min(a, b)``); see the grid planner's docstring for why it is consistent.
    ``closed`` enters as the removed-node mask and is consumed (a removed node is never
    entered, as if closed). Per node: ``g`` (float64) and the arrival slot + 1 (0: not reached,
    255: the start), both zero-initialised so that the pages of nodes never reached are never
    touched; a binary min-heap of ``(g + H, node)`` entries with lazy deletion (a stale entry
    pops a closed node and is skipped), doubled whenever :func:`_expand` asks; the goal's first
    pop ends the search.
    """
    n = graph[0].size
    dist = np.zeros(n, dtype=np.float64)
    arrival = np.zeros(n, dtype=np.uint8)
    keys = np.empty(_HEAP_START, dtype=np.float64)
    nodes = np.empty(_HEAP_START, dtype=np.int64)
    arrival[start] = _START_MARK
    keys[0], nodes[0] = 0.0, start
    size = 1
    while True:
        size = _expand(graph, closed, goal, dist, arrival, keys, nodes, size)
        if size <= 0:
            break
        keys = np.concatenate((keys, np.empty(keys.size, dtype=np.float64)))
        nodes = np.concatenate((nodes, np.empty(nodes.size, dtype=np.int64)))
    if size == 0:
        return np.empty(0, dtype=np.int64)
    offset = graph[5] * graph[6] + graph[4]
    count = 1
    v = goal
    while v != start:
        v -= offset[arrival[v] - 1]
        count += 1
    path = np.empty(count, dtype=np.int64)
    v = goal
    for i in range(count - 1, -1, -1):
        path[i] = v
        if i > 0:
            v -= offset[arrival[v] - 1]
    return path


@_compiled()
def csr_fill(graph: GridGraph, indptr: NDArray[np.int32]) -> tuple[FloatArray, NDArray[np.int32]]:
    """The CSR weights and column indices of every edge in ``edge_bits``, row by row in slot
    order (sorted columns when the slots ascend in node offset); compiled on first use."""
    z_m, z_min_m, alpha, edge_bits, slot_x, slot_y, nx, dx_m, dy_m = graph
    data = np.empty(indptr[-1], dtype=np.float64)
    indices = np.empty(indptr[-1], dtype=np.int32)
    for u in range(z_m.size):
        p = indptr[u]
        bits = edge_bits[u]
        for k in range(8):
            if (bits >> k) & 1:
                ddx, ddy = slot_x[k] * dx_m, slot_y[k] * dy_m
                v = u + slot_y[k] * nx + slot_x[k]
                data[p] = edge_weight(ddx * ddx + ddy * ddy, z_m[u], z_m[v], z_min_m, alpha)
                indices[p] = v
                p += 1
    return data, indices
