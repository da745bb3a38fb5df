"""Cuboid buildings (thesis ch. 5): the world, complex buildings and the segment test.

A block is the axis-aligned box ``[xmin, xmax] x [ymin, ymax] x (-inf, zmax]``: blocks stand on
the ground and extend below it, so ``zmin`` is ignored for every interior test and a segment at
ground level (z = 0) strictly inside a footprint passes through the block (INTERFACE.md). With
``A_k r + b_k`` the five face inequalities of block ``k`` (eq. 5.3, the bottom face removed),

    margin_k(r) = -max(A_k r + b_k) = min(x - xmin, xmax - x, y - ymin, ymax - y, zmax - z),

a point is in the open interior when ``margin_k(r) > 0`` and on the boundary when it is 0 (eq. 5.3).
A segment ``r(l) = p0 + l (p1 - p0)``, ``0 <= l <= 1`` (eq. 5.1, 5.2) passes through the interior
when ``s* = max_l margin_k(r(l)) > 0``: the margin form of the MILP (5.4)-(5.8). Touching a side or
top face, an edge or a corner gives ``s* = 0`` and is allowed.

Every "interior" decision here uses the tolerance :data:`INTERIOR_TOL_M` in place of the thesis's
eps (eq. 5.10-5.12): a margin must exceed it, so that a segment lying in a face plane up to
rounding is on the face, not inside.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from mission_service.types import Block, FloatArray

INTERIOR_TOL_M = 1e-9
"""A point is interior when its margin (distance to the nearest face) exceeds this, metres."""

BoolArray = NDArray[np.bool_]

_OCTANTS = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))
"""The eight sign patterns ``s`` of the small cubes ``[r, r + eps s]`` around a point."""


@dataclass(frozen=True)
class World:
    """A rotorpy world: the arena's box and its blocks (``bounds`` is a box, not a building)."""

    bounds: Block
    blocks: tuple[Block, ...]


def _corners(blocks: Sequence[Block]) -> tuple[FloatArray, FloatArray]:
    """``(B, 3)`` lower and upper corners with the lower z at -inf (block extended below ground)."""
    lo = np.array([[b.xmin_m, b.ymin_m, -np.inf] for b in blocks], dtype=np.float64)
    hi = np.array([[b.xmax_m, b.ymax_m, b.zmax_m] for b in blocks], dtype=np.float64)
    return lo.reshape(-1, 3), hi.reshape(-1, 3)


def _as_points(points_m: ArrayLike) -> FloatArray:
    return np.asarray(points_m, dtype=np.float64).reshape(-1, 3)


def _margin(r: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """``margin = min over axes of min(r - lo, hi - r)`` (broadcast over leading axes)."""
    return np.asarray(np.minimum(r - lo, hi - r).min(axis=-1), dtype=np.float64)


def point_in_block_interior(point_m: ArrayLike, block: Block) -> bool:
    """True when ``margin(point) > INTERIOR_TOL_M``, the block extended below ground (eq. 5.3)."""
    lo, hi = _corners([block])
    return bool(_margin(_as_points(point_m)[0], lo[0], hi[0]) > INTERIOR_TOL_M)


def points_in_union_interior(points_m: ArrayLike, blocks: Sequence[Block]) -> BoolArray:
    """``(N,)``: which points lie in the open interior of the union of the blocks.

    A point ``r`` is interior to a union of closed axis-aligned boxes exactly when each of the
    eight small cubes ``[r, r + eps s]`` (``s`` in ``{-1, 1}^3``) lies in one box; a box holds the
    cube for ``s_a = +1`` when ``lo_a <= r_a < hi_a`` and for ``s_a = -1`` when
    ``lo_a < r_a <= hi_a``, with ``INTERIOR_TOL_M`` on the strict side. So a point on the face
    two touching blocks share is interior, a point on an outer face is not. For one block this is
    ``margin > INTERIOR_TOL_M``.
    """
    r = _as_points(points_m)
    if not blocks:
        return np.zeros(r.shape[0], dtype=np.bool_)
    lo, hi = _corners(blocks)
    below = r[:, None, :] - lo[None, :, :]
    above = hi[None, :, :] - r[:, None, :]
    tol = INTERIOR_TOL_M
    plus_ok = (below > -tol) & (above > tol)
    minus_ok = (below > tol) & (above > -tol)
    inside = np.ones(r.shape[0], dtype=np.bool_)
    for signs in _OCTANTS:
        per_axis: BoolArray = np.where(signs > 0, plus_ok, minus_ok)
        inside &= np.any(np.all(per_axis, axis=2), axis=1)
    return inside


def segments_enter_blocks(p0_m: ArrayLike, p1_m: ArrayLike, blocks: Sequence[Block]) -> BoolArray:
    """``(M, B)``: whether segment ``m`` passes through the open interior of block ``b``.

    Only the pairs whose bounding boxes overlap as open boxes are clipped. Liang-Barsky clipping
    on the open box: per axis with ``d_a = p1_a - p0_a != 0`` the segment is strictly between
    the planes for ``l`` in ``(min(t_lo, t_hi), max(t_lo, t_hi))`` with
    ``t = (plane - p0_a) / d_a``; an axis with ``d_a = 0`` constrains nothing here. The clipped
    interval ``[l0, l1]`` (with ``0 <= l0``, ``l1 <= 1``) is judged at its midpoint ``lm``: the
    margin along the segment is concave and >= 0 at both ends of the interval, so
    ``margin(r(lm)) >= s*/2`` and the segment enters exactly when ``margin(r(lm)) > tol`` (up to
    the tolerance; an axis with ``d_a = 0`` outside its slab gives a negative margin).
    """
    p0_all = _as_points(p0_m)
    p1_all = _as_points(p1_m)
    lo_all, hi_all = _corners(blocks)
    low = np.minimum(p0_all, p1_all)[:, None, :]
    high = np.maximum(p0_all, p1_all)[:, None, :]
    overlap = np.all((low < hi_all[None]) & (high > lo_all[None]), axis=2)
    m, b = np.nonzero(overlap)
    p0, d = p0_all[m], p1_all[m] - p0_all[m]
    lo, hi = lo_all[b], hi_all[b]
    flat = d == 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        t_lo = (lo - p0) / d
        t_hi = (hi - p0) / d
    enter = np.where(flat, -np.inf, np.minimum(t_lo, t_hi)).max(axis=1)
    leave = np.where(flat, np.inf, np.maximum(t_lo, t_hi)).min(axis=1)
    l0 = np.maximum(enter, 0.0)
    l1 = np.minimum(leave, 1.0)
    lm = np.clip(0.5 * (l0 + l1), 0.0, 1.0)
    out = np.zeros(overlap.shape, dtype=np.bool_)
    out[m, b] = _margin(p0 + lm[:, None] * d, lo, hi) > INTERIOR_TOL_M
    return out


def segment_enters_block(p0_m: ArrayLike, p1_m: ArrayLike, block: Block) -> bool:
    """Whether the closed segment p0-p1 passes through the open interior of the block (eq. 5.9)."""
    return bool(segments_enter_blocks(p0_m, p1_m, [block])[0, 0])


def segments_enter_union(p0_m: ArrayLike, p1_m: ArrayLike, blocks: Sequence[Block]) -> BoolArray:
    """``(M,)``: whether each segment passes through the open interior of the blocks' union.

    For a complex building: a segment along the face two touching blocks share enters the union
    without entering either open box. Cut the segment at every ``l`` where it crosses a face
    plane of any block (and at 0, 1); on each open piece between consecutive cuts no plane is
    crossed, so being interior is constant there and the piece's midpoint decides
    (:func:`points_in_union_interior`). An interior point at a cut has interior neighbours, so
    testing the midpoints finds every entry.
    """
    p0 = _as_points(p0_m)
    p1 = _as_points(p1_m)
    if not blocks:
        return np.zeros(p0.shape[0], dtype=np.bool_)
    lo, hi = _corners(blocks)
    planes = [np.concatenate([lo[:, a], hi[:, a]]) for a in (0, 1)] + [hi[:, 2]]
    d = p1 - p0
    cuts = [np.zeros((p0.shape[0], 1)), np.ones((p0.shape[0], 1))]
    for a, plane in enumerate(planes):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (plane[None, :] - p0[:, a : a + 1]) / d[:, a : a + 1]
        cuts.append(np.where((t > 0.0) & (t < 1.0), t, np.nan))
    ls = np.sort(np.concatenate(cuts, axis=1), axis=1)
    mid = 0.5 * (ls[:, :-1] + ls[:, 1:])
    valid = np.isfinite(mid)
    r = p0[:, None, :] + np.where(valid, mid, 0.0)[..., None] * d[:, None, :]
    inside = points_in_union_interior(r.reshape(-1, 3), blocks).reshape(mid.shape)
    return np.asarray((inside & valid).any(axis=1))


def buildings(blocks: Sequence[Block]) -> list[tuple[int, ...]]:
    """Complex buildings: connected components of touching or overlapping blocks (ch. 5).

    Blocks ``a`` and ``b`` touch when their closed footprints meet (``xmin_a <= xmax_b``,
    ``xmin_b <= xmax_a`` and the same in y; every block reaches down to -inf, so z always meets).
    Components are listed by their smallest index, each sorted.
    """
    n = len(blocks)
    if n == 0:
        return []
    lo, hi = _corners(blocks)
    meet = np.all((lo[:, None, :2] <= hi[None, :, :2]) & (lo[None, :, :2] <= hi[:, None, :2]), 2)
    rows, cols = np.nonzero(meet)
    graph = coo_matrix((np.ones(rows.size), (rows, cols)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    groups: dict[int, list[int]] = {}
    for index, label in enumerate(labels.tolist()):
        groups.setdefault(label, []).append(index)
    return sorted(tuple(g) for g in groups.values())


def grown_footprints(blocks: Sequence[Block], margin_m: float) -> tuple[Block, ...]:
    """The blocks with their footprints grown by ``margin_m`` on every side (tops unchanged):
    the configuration space of a point that keeps ``margin_m`` from every wall."""
    m = float(margin_m)
    return tuple(
        Block(b.xmin_m - m, b.xmax_m + m, b.ymin_m - m, b.ymax_m + m, b.zmin_m, b.zmax_m)
        for b in blocks
    )


def segments_cross_footprints(
    p0_xy_m: ArrayLike, p1_xy_m: ArrayLike, blocks: Sequence[Block]
) -> BoolArray:
    """``(M, B)``: whether the horizontal segment ``m`` passes through the open interior of the
    footprint of block ``b`` (its top ignored): :func:`segments_enter_blocks` on the segments
    carried below every top."""
    p0 = np.asarray(p0_xy_m, dtype=np.float64).reshape(-1, 2)
    p1 = np.asarray(p1_xy_m, dtype=np.float64).reshape(-1, 2)
    if not blocks:
        return np.zeros((p0.shape[0], 0), dtype=np.bool_)
    below = min(b.zmax_m for b in blocks) - 1.0
    z = np.full((p0.shape[0], 1), below)
    return segments_enter_blocks(np.hstack([p0, z]), np.hstack([p1, z]), blocks)


def footprint_mask(x_m: ArrayLike, y_m: ArrayLike, blocks: Sequence[Block]) -> BoolArray:
    """True where ``(x, y)`` lies inside or on a block's footprint (closed rectangles)."""
    x = np.asarray(x_m, dtype=np.float64)
    y = np.asarray(y_m, dtype=np.float64)
    mask = np.zeros(np.broadcast_shapes(x.shape, y.shape), dtype=np.bool_)
    for b in blocks:
        mask |= (x >= b.xmin_m) & (x <= b.xmax_m) & (y >= b.ymin_m) & (y <= b.ymax_m)
    return mask
