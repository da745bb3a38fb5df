"""The terrain value type: a height grid with cell sizes and a validity mask.

Cell ``(ix, iy)`` has its centre at ``x = origin_x_m + ix * dx_m``, ``y = origin_y_m + iy * dy_m``
(world ENU; the loaders put the origin at the centre of the south-west cell, so both offsets are 0
for every terrain the project loads). Row 0 of ``heights_m`` is the south edge; it is indexed
``[iy, ix]``. Between cell centres the height is the bilinear interpolation of the four cells
around the point. ``geo`` places a georeferenced world on WGS84 (None: a local world).

:class:`Surface` is a terrain with cuboid buildings standing on it (:meth:`Terrain.with_blocks`):
the floor a vehicle flying over and between them must stay above.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mission_service.errors import InputError
from mission_service.types import Block, FloatArray, GeoReference

_F = TypeVar("_F", float, FloatArray)
SURFACE_CHUNK = 1 << 20
"""Point-block pairs a :class:`Surface` tests per vectorised batch (bounds the temporaries)."""


@dataclass(frozen=True, eq=False)
class Terrain:
    """A height grid, metres above the terrain's datum.

    ``heights_m`` holds NaN where there is no data; ``valid`` is its mask. No-data cells are
    impassable for the planners; for interpolation they take the highest valid height, so that
    every floor derived from :meth:`height_at` is conservative next to a hole.
    """

    heights_m: FloatArray
    dx_m: float
    dy_m: float
    origin_x_m: float = 0.0
    origin_y_m: float = 0.0
    geo: GeoReference | None = None
    valid: NDArray[np.bool_] = field(init=False)
    _filled_m: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        heights = np.asarray(self.heights_m, dtype=np.float64)
        if heights.ndim != 2 or heights.shape[0] < 2 or heights.shape[1] < 2:
            raise InputError(f"terrain must be a 2-D grid of at least 2 x 2, got {heights.shape}")
        if not (np.isfinite(self.dx_m) and np.isfinite(self.dy_m)):
            raise InputError("terrain cell size must be finite")
        if self.dx_m <= 0 or self.dy_m <= 0:
            raise InputError(
                f"terrain cell size must be positive, got dx={self.dx_m}, dy={self.dy_m}"
            )
        heights = np.where(np.isfinite(heights), heights, np.nan)
        valid = np.isfinite(heights)
        if not valid.any():
            raise InputError("terrain has no valid height (all no-data)")
        heights.setflags(write=False)
        valid.setflags(write=False)
        filled = np.where(valid, heights, np.nanmax(heights))
        filled.setflags(write=False)
        object.__setattr__(self, "heights_m", heights)
        object.__setattr__(self, "valid", valid)
        object.__setattr__(self, "_filled_m", filled)

    @property
    def nx(self) -> int:
        """Number of cells along x (columns)."""
        return int(self.heights_m.shape[1])

    @property
    def ny(self) -> int:
        """Number of cells along y (rows)."""
        return int(self.heights_m.shape[0])

    @property
    def min_height_m(self) -> float:
        """The lowest valid height: the datum of relative heights ``h``."""
        return float(np.nanmin(self.heights_m))

    @property
    def max_height_m(self) -> float:
        """The highest valid height."""
        return float(np.nanmax(self.heights_m))

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)`` of the cell centres."""
        return (
            self.origin_x_m,
            self.origin_x_m + (self.nx - 1) * self.dx_m,
            self.origin_y_m,
            self.origin_y_m + (self.ny - 1) * self.dy_m,
        )

    def relative_heights_m(self) -> FloatArray:
        """``h = height - min valid height`` for every cell (NaN where invalid)."""
        return self.heights_m - self.min_height_m

    def contains(self, x_m: ArrayLike, y_m: ArrayLike) -> NDArray[np.bool_]:
        """True where ``(x, y)`` lies within the cell centres' rectangle (edges included)."""
        xmin, xmax, ymin, ymax = self.extent_m
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        return np.asarray((x >= xmin) & (x <= xmax) & (y >= ymin) & (y <= ymax))

    def cell_of(
        self, x_m: ArrayLike, y_m: ArrayLike
    ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """The nearest cell centre ``(ix, iy)`` of each point, clamped to the grid."""
        fx = (np.asarray(x_m, dtype=np.float64) - self.origin_x_m) / self.dx_m
        fy = (np.asarray(y_m, dtype=np.float64) - self.origin_y_m) / self.dy_m
        ix = np.clip(np.rint(fx), 0, self.nx - 1).astype(np.int64)
        iy = np.clip(np.rint(fy), 0, self.ny - 1).astype(np.int64)
        return ix, iy

    def cell_centre_m(self, ix: ArrayLike, iy: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """World ``(x, y)`` of cell centres."""
        x = self.origin_x_m + np.asarray(ix, dtype=np.float64) * self.dx_m
        y = self.origin_y_m + np.asarray(iy, dtype=np.float64) * self.dy_m
        return x, y

    def height_at(self, x_m: ArrayLike, y_m: ArrayLike) -> FloatArray:
        """Bilinear height at world points (vectorised; points outside are clamped to the edge).

        ``H(x, y) = (1-u)(1-v) h00 + u(1-v) h10 + (1-u) v h01 + u v h11`` with ``u, v`` the
        fractional cell coordinates of the point.
        """
        if isinstance(x_m, float | int) and isinstance(y_m, float | int):
            x, y = float(x_m), float(y_m)
            if math.isfinite(x) and math.isfinite(y):  # one point (the control loop's): scalars
                return np.asarray(self._height_one(x, y))
        fx = np.clip((np.asarray(x_m, dtype=np.float64) - self.origin_x_m) / self.dx_m, 0, None)
        fy = np.clip((np.asarray(y_m, dtype=np.float64) - self.origin_y_m) / self.dy_m, 0, None)
        fx = np.minimum(fx, self.nx - 1)
        fy = np.minimum(fy, self.ny - 1)
        ix0 = np.minimum(np.floor(fx).astype(np.int64), self.nx - 2)
        iy0 = np.minimum(np.floor(fy).astype(np.int64), self.ny - 2)
        u = fx - ix0
        v = fy - iy0
        h = self._filled_m
        h00 = h[iy0, ix0]
        h10 = h[iy0, ix0 + 1]
        h01 = h[iy0 + 1, ix0]
        h11 = h[iy0 + 1, ix0 + 1]
        return np.asarray(_bilinear(u, v, h00, h10, h01, h11), dtype=np.float64)

    def _height_one(self, x: float, y: float) -> float:
        """:meth:`height_at` of one finite point, in Python floats (a tenth of the array path's
        cost)."""
        nx, ny = self.nx, self.ny
        fx = min(max((x - self.origin_x_m) / self.dx_m, 0.0), nx - 1.0)
        fy = min(max((y - self.origin_y_m) / self.dy_m, 0.0), ny - 1.0)
        ix0, iy0 = min(int(fx), nx - 2), min(int(fy), ny - 2)
        u, v = fx - ix0, fy - iy0
        h = self._filled_m
        h00, h10 = float(h[iy0, ix0]), float(h[iy0, ix0 + 1])
        h01, h11 = float(h[iy0 + 1, ix0]), float(h[iy0 + 1, ix0 + 1])
        return _bilinear(u, v, h00, h10, h01, h11)

    def max_height_within(self, x_m: ArrayLike, y_m: ArrayLike, radius_m: float) -> FloatArray:
        """Exact max of the bilinear height over the squares ``|x' - x| <= r, |y' - y| <= r``.

        The grid lines cut each square into rectangles on which H is bilinear, hence maximal at a
        rectangle corner; those corners are the tensor grid of ``{x - r, x + r, grid lines
        between}`` and the same in y, so ``max = max_{a, b} H(cx_a, cy_b)`` (vectorised).
        """
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        r = max(float(radius_m), 0.0)
        out = np.full(np.broadcast_shapes(x.shape, y.shape), -np.inf)
        for ax in _corner_candidates(x, r, self.origin_x_m, self.dx_m):
            for ay in _corner_candidates(y, r, self.origin_y_m, self.dy_m):
                out = np.maximum(out, self.height_at(ax, ay))
        return out

    def with_blocks(self, blocks: Sequence[Block]) -> Surface:
        """This terrain with the blocks standing on it (:class:`Surface`)."""
        grid = {f.name: getattr(self, f.name) for f in fields(Terrain) if f.init}
        return Surface(**grid, blocks=tuple(blocks))


@dataclass(frozen=True, eq=False)
class Surface(Terrain):
    """A terrain with cuboid buildings on it: the height of the world's surface.

    ``S(x, y) = max(H(x, y), max {zmax_b : (x, y) in the closed footprint of block b})``, H the
    bilinear terrain; the grid, its validity and everything the planners read from it are the
    terrain's. :meth:`max_height_within` is exact, as the terrain's: the max of ``S`` over a
    square is the terrain's max there or the top of a block whose closed footprint meets the
    closed square. So a floor derived from it (eq. 3.7) is the buildings' tops over their
    footprints and the terrain elsewhere, with vertical walls.
    """

    blocks: tuple[Block, ...] = ()

    def with_blocks(self, blocks: Sequence[Block]) -> Surface:
        """The same surface with the blocks it does not hold yet added."""
        known = set(self.blocks)
        return super().with_blocks(self.blocks + tuple(b for b in blocks if b not in known))

    def height_at(self, x_m: ArrayLike, y_m: ArrayLike) -> FloatArray:
        """``S(x, y)``: the terrain's bilinear height, or the top of a block over it."""
        return self._with_tops(x_m, y_m, 0.0, super().height_at(x_m, y_m))

    def max_height_within(self, x_m: ArrayLike, y_m: ArrayLike, radius_m: float) -> FloatArray:
        """Exact max of ``S`` over the squares ``|x' - x| <= r, |y' - y| <= r``."""
        r = max(float(radius_m), 0.0)
        return self._with_tops(x_m, y_m, r, super().max_height_within(x_m, y_m, r))

    def _with_tops(
        self, x_m: ArrayLike, y_m: ArrayLike, r: float, terrain_m: FloatArray
    ) -> FloatArray:
        """``terrain_m`` raised to the top of every block whose closed footprint meets the
        square of half-side ``r`` around each point."""
        if not self.blocks:
            return terrain_m
        x, y = np.broadcast_arrays(
            np.asarray(x_m, dtype=np.float64), np.asarray(y_m, dtype=np.float64)
        )
        shape = terrain_m.shape
        px, py, out = x.reshape(-1), y.reshape(-1), terrain_m.reshape(-1).copy()
        box = np.array([[b.xmin_m, b.xmax_m, b.ymin_m, b.ymax_m, b.zmax_m] for b in self.blocks])
        step = max(1, SURFACE_CHUNK // box.shape[0])
        for lo in range(0, px.size, step):
            cx, cy = px[lo : lo + step, None], py[lo : lo + step, None]
            meets = (
                (cx + r >= box[:, 0]) & (cx - r <= box[:, 1])
                & (cy + r >= box[:, 2]) & (cy - r <= box[:, 3])
            )  # fmt: skip
            tops = np.where(meets, box[:, 4], -np.inf).max(axis=1)
            out[lo : lo + step] = np.maximum(out[lo : lo + step], tops)
        return out.reshape(shape)


def _bilinear(u: _F, v: _F, h00: _F, h10: _F, h01: _F, h11: _F) -> _F:
    """``(1-u)(1-v) h00 + u(1-v) h10 + (1-u) v h01 + u v h11`` (floats or arrays)."""
    return (1 - u) * (1 - v) * h00 + u * (1 - v) * h10 + (1 - u) * v * h01 + u * v * h11


def _corner_candidates(c: FloatArray, r: float, origin: float, step: float) -> list[FloatArray]:
    """``c - r``, ``c + r`` and every grid line between them (clamped to ``c + r``)."""
    lo, hi = c - r, c + r
    first = np.ceil((lo - origin) / step)
    lines = [np.minimum(origin + (first + k) * step, hi) for k in range(int(2 * r / step) + 1)]
    return [lo, hi, *lines]
