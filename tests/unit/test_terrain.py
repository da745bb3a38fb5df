"""Terrain value type, fractal generator and the local loaders (.npy/.npz, .asc, rasters).

Rasters are written by GDAL (rasterio) in several layouts and by Pillow's libtiff as an
independent encoder; georeferenced rasters are in test_georeferenced.py.
"""

from __future__ import annotations

import math
import pickle
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rasterio
import rasterio.errors
from numpy.typing import NDArray
from PIL import Image
from rasterio.transform import Affine
from scipy.interpolate import RegularGridInterpolator

from mission_service.adapters.terrain_files import BUNDLED_TERRAIN, load_terrain
from mission_service.core.terrain import Surface, Terrain
from mission_service.core.terrain_gen import fractal_terrain
from mission_service.errors import InputError
from mission_service.types import Block

# ----------------------------------------------------------------------------- rasters (GDAL)


def _sample(dtype: str, shape: tuple[int, int], seed: int = 0) -> NDArray[Any]:
    rng = np.random.default_rng(seed)
    if np.dtype(dtype).kind == "f":
        return rng.uniform(-50.0, 900.0, size=shape).astype(dtype)
    info = np.iinfo(dtype)
    return rng.integers(info.min, info.max, size=shape, dtype=dtype, endpoint=True)


def write_raster(path: Path, file_rows: NDArray[Any], **profile: Any) -> Path:
    """A one-band raster written by GDAL; ``file_rows`` in file order (north row first)."""
    options = {"driver": "GTiff", "count": 1, "dtype": file_rows.dtype.name, **profile}
    with (
        warnings.catch_warnings(),
        rasterio.open(
            path, "w", width=file_rows.shape[1], height=file_rows.shape[0], **options
        ) as ds,
    ):
        warnings.simplefilter("ignore", rasterio.errors.NotGeoreferencedWarning)
        ds.write(file_rows, 1)
    return path


LAYOUTS = [
    # dtype, creation options
    ("float32", {}),
    (
        "int16",
        {"compress": "deflate", "predictor": 2, "tiled": True, "blockxsize": 16, "blockysize": 16},
    ),
    ("uint8", {"compress": "packbits"}),
    ("uint16", {"compress": "lzw", "predictor": 2}),
    (
        "float64",
        {"compress": "deflate", "predictor": 3, "tiled": True, "blockxsize": 16, "blockysize": 32},
    ),
    ("int32", {"compress": "zstd"}),
    ("float32", {"bigtiff": "YES", "compress": "lzw"}),
]


@pytest.mark.parametrize(("dtype", "options"), LAYOUTS)
def test_plain_raster_round_trips_flipped_with_its_cell_sizes(
    tmp_path: Path, dtype: str, options: dict[str, Any]
) -> None:
    file_rows = _sample(dtype, (21, 37), seed=3)  # 21 x 37: tiles overhang both edges
    path = write_raster(
        tmp_path / "dem.tif", file_rows, transform=Affine(2.5, 0, 100.0, 0, -4.0, 900.0), **options
    )
    terrain = load_terrain(path)
    assert terrain.geo is None  # no CRS: a local world
    np.testing.assert_array_equal(terrain.heights_m, file_rows.astype(np.float64)[::-1])
    # The file's first (north) row lands at the last row, ny - 1.
    np.testing.assert_array_equal(terrain.heights_m[terrain.ny - 1], file_rows[0])
    assert (terrain.dx_m, terrain.dy_m) == (2.5, 4.0)


def test_plain_raster_nodata_becomes_nan(tmp_path: Path) -> None:
    data = np.arange(30, dtype=np.int16).reshape(5, 6) * 7
    data[0, 0] = -9999
    data[3, 4] = -9999
    path = write_raster(
        tmp_path / "holes.tif", data, nodata=-9999, transform=Affine(1, 0, 0, 0, -1, 5)
    )
    terrain = load_terrain(path)
    holes = np.argwhere(~terrain.valid)
    np.testing.assert_array_equal(holes, [[1, 4], [4, 0]])  # rows flipped: 5 - 1 - (3, 0)
    assert terrain.heights_m[0, 0] == 4 * 6 * 7  # file row 4 col 0


def test_plain_raster_overrides(tmp_path: Path) -> None:
    path = write_raster(
        tmp_path / "p.tif", _sample("float32", (4, 5)), transform=Affine(10, 0, 0, 0, -20, 0)
    )
    overridden = load_terrain(path, dx_m=1.5, dy_m=2.5)
    assert (overridden.dx_m, overridden.dy_m) == (1.5, 2.5)


@pytest.mark.parametrize("compression", ["tiff_lzw", "packbits", "tiff_adobe_deflate", "raw"])
def test_pillow_written_tiffs(tmp_path: Path, compression: str) -> None:
    rng = np.random.default_rng(5)
    data = np.round(np.cumsum(rng.normal(size=(70, 90)), axis=1)).astype(np.float32)
    path = tmp_path / "pil.tif"
    Image.fromarray(data, mode="F").save(path, compression=compression)
    terrain = load_terrain(path, dx_m=2.0)  # no geotransform: the cell size is the argument's
    np.testing.assert_array_equal(terrain.heights_m, data[::-1].astype(np.float64))
    assert (terrain.dx_m, terrain.dy_m) == (2.0, 2.0)


def _valid_tiff(tmp_path: Path) -> bytes:
    path = write_raster(
        tmp_path / "ok.tif",
        _sample("int16", (6, 7)),
        compress="deflate",
        predictor=2,
        transform=Affine(1, 0, 0, 0, -1, 6),
    )
    return path.read_bytes()


def test_truncated_tiffs_are_input_errors(tmp_path: Path) -> None:
    data = _valid_tiff(tmp_path)
    bad = tmp_path / "cut.tif"
    for cut in range(0, len(data), 7):
        bad.write_bytes(data[:cut])
        with pytest.raises(InputError, match=r"cut\.tif"):
            load_terrain(bad)


@pytest.mark.parametrize(
    "content",
    [
        b"\x00\x01\x02random bytes\xff" * 10,
        b"hello, this is text\n",
        b"II+\x00\x08\x00\x00\x00\x00\x00\x00\x00",
        b"MM\x00\x2a\x00\x00\x00\x08\x00",
        b"II",
    ],
)
def test_not_a_tiff(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "x.tif"
    path.write_bytes(content)
    with pytest.raises(InputError, match=r"x\.tif: .*GDAL") as err:
        load_terrain(path)
    assert "\n" not in str(err.value)


def test_raster_semantic_errors(tmp_path: Path) -> None:
    path = tmp_path / "bad.tif"
    flat = Affine(1, 0, 0, 0, -1, 3)
    write_raster(path, np.full((3, 3), np.nan, dtype=np.float32), transform=flat)
    with pytest.raises(InputError, match=r"bad\.tif: .*no valid height"):
        load_terrain(path)
    write_raster(path, np.ones((1, 5), dtype=np.float32), transform=flat)
    with pytest.raises(InputError, match="at least 2 x 2"):
        load_terrain(path)
    write_raster(path, np.ones((3, 3), dtype=np.float32), transform=Affine(0.001, 0, 0, 0, -1, 3))
    with pytest.raises(InputError, match=r"cell size dx=0\.001"):
        load_terrain(path)
    write_raster(path, np.ones((3, 3), dtype=np.float32), transform=Affine(1, 0.5, 0, 0.5, -1, 3))
    with pytest.raises(InputError, match="rotated"):
        load_terrain(path)
    rgb = tmp_path / "rgb.tif"
    with rasterio.open(
        rgb, "w", driver="GTiff", width=4, height=4, count=3, dtype="uint8", transform=flat
    ) as ds:
        ds.write(np.zeros((3, 4, 4), dtype=np.uint8))
    with pytest.raises(InputError, match="3 bands"):
        load_terrain(rgb)
    cplx = write_raster(tmp_path / "c.tif", np.ones((3, 3), dtype=np.complex64), transform=flat)
    with pytest.raises(InputError, match="complex"):
        load_terrain(cplx)


# ----------------------------------------------------------------------------- ESRI ASCII


def test_ascii_grid_flip_nodata_and_cell_size(tmp_path: Path) -> None:
    path = tmp_path / "dem.asc"
    path.write_text(
        "ncols 4\nnrows 3\nxllcorner 100.0\nyllcorner 200.0\ncellsize 2.5\nNODATA_value -9999\n"
        "1 2 3 4\n5 -9999 7 8\n9 10 11\n12\n"
    )
    terrain = load_terrain(path)
    expected = np.array([[9, 10, 11, 12], [5, np.nan, 7, 8], [1, 2, 3, 4]])
    np.testing.assert_array_equal(terrain.heights_m, expected)
    assert (terrain.dx_m, terrain.dy_m) == (2.5, 2.5)
    assert terrain.valid.sum() == 11


def test_ascii_grid_whose_first_value_is_nan(tmp_path: Path) -> None:
    path = tmp_path / "nan.asc"
    path.write_text("ncols 2\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize 1\nnan 2\nNaN 4\n")
    terrain = load_terrain(path)
    np.testing.assert_array_equal(terrain.heights_m, [[np.nan, 4.0], [np.nan, 2.0]])


def test_ascii_grid_dx_dy_header(tmp_path: Path) -> None:
    path = tmp_path / "dxdy.asc"
    path.write_text("NCOLS 2\nNROWS 2\nXLLCENTER 0\nYLLCENTER 0\nDX 3\nDY 4\n1 2\n3 4\n")
    terrain = load_terrain(path)
    assert (terrain.dx_m, terrain.dy_m) == (3.0, 4.0)
    np.testing.assert_array_equal(terrain.heights_m, [[3, 4], [1, 2]])


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("ncols 3\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize 1\n1 2 3\n4 5\n", "holds 5"),
        ("ncols 2\nnrows 2\nxllcorner 0\nyllcorner 0\n1 2\n3 4\n", "lacks"),
        ("ncols 2\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize -1\n1 2\n3 4\n", "positive"),
        ("ncols 2\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize 1\n1 2\n3 4 5\n", "more than"),
        ("ncols 2\nnrows 0\nxllcorner 0\nyllcorner 0\ncellsize 1\n", "2 x 0|0 x 2"),
        ("ncols two\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize 1\n1 2\n3 4\n", "header"),
        ("ncols 2\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize 1\n1 x\n3 4\n", "ASCII grid"),
        ("ncols 2\nnrows 2\ncellsize 1\n1 2\n3 4\n", "xll"),
        (
            "ncols 2\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize 1\nnodata_value 7\n7 7\n7 7\n",
            "no valid height",
        ),
        ("just some text\n", "lacks"),
    ],
)
def test_ascii_grid_errors(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.asc"
    path.write_text(text)
    with pytest.raises(InputError, match=rf"bad\.asc: .*{message}"):
        load_terrain(path)


def test_ascii_grid_binary_content(tmp_path: Path) -> None:
    path = tmp_path / "bin.asc"
    path.write_bytes(bytes(range(256)))
    with pytest.raises(InputError, match=r"bin\.asc"):
        load_terrain(path)


# ----------------------------------------------------------------------------- numpy, misc


def test_numpy_formats_and_bundled_terrain(tmp_path: Path) -> None:
    heights = _sample("float64", (5, 6))
    np.save(tmp_path / "a.npy", heights)
    np.testing.assert_array_equal(load_terrain(tmp_path / "a.npy").heights_m, heights)
    np.savez(tmp_path / "b.npz", elevation=heights, dx=2.0, dy=3.0)
    terrain = load_terrain(tmp_path / "b.npz")
    assert (terrain.dx_m, terrain.dy_m) == (2.0, 3.0)
    bundled = load_terrain(BUNDLED_TERRAIN)
    assert bundled.heights_m.shape == (50, 50)
    with pytest.raises(InputError, match="no such"):
        load_terrain(tmp_path / "missing.tif")
    (tmp_path / "c.png").write_bytes(b"")
    with pytest.raises(InputError, match="not a terrain raster GDAL reads"):
        load_terrain(tmp_path / "c.png")


# ----------------------------------------------------------------------------- Terrain


def test_height_at_hand_computed() -> None:
    heights = np.array([[0.0, 10.0, 20.0], [4.0, 6.0, 8.0]])  # row 0 south
    terrain = Terrain(heights_m=heights, dx_m=2.0, dy_m=5.0)
    # (x, y) = (1, 1): u = 0.5, v = 0.2 in cell (0, 0):
    # 0.8 * (0.5 * 0 + 0.5 * 10) + 0.2 * (0.5 * 4 + 0.5 * 6) = 4 + 1 = 5
    assert float(terrain.height_at(1.0, 1.0)) == pytest.approx(5.0)
    assert float(terrain.height_at(4.0, 5.0)) == pytest.approx(8.0)  # a corner
    assert float(terrain.height_at(-3.0, -3.0)) == pytest.approx(0.0)  # clamped to the edge


@pytest.mark.parametrize("seed", range(5))
def test_height_at_matches_scipy(seed: int) -> None:
    rng = np.random.default_rng(seed)
    ny, nx = rng.integers(2, 15, size=2)
    dx, dy = rng.uniform(0.3, 4.0, size=2)
    heights = rng.normal(size=(ny, nx)) * 10
    terrain = Terrain(heights_m=heights, dx_m=float(dx), dy_m=float(dy))
    xs, ys = np.arange(nx) * dx, np.arange(ny) * dy
    oracle = RegularGridInterpolator((ys, xs), heights, method="linear")
    px = rng.uniform(0, xs[-1], size=500)
    py = rng.uniform(0, ys[-1], size=500)
    np.testing.assert_allclose(terrain.height_at(px, py), oracle(np.c_[py, px]), atol=1e-9)
    # one point at a time (the control loop's scalar path), some beyond the edges: clamped
    qx = rng.uniform(-2.0, xs[-1] + 2.0, size=60)
    qy = rng.uniform(-2.0, ys[-1] + 2.0, size=60)
    one = [float(terrain.height_at(x, y)) for x, y in zip(qx, qy, strict=True)]
    clamped = np.c_[np.clip(qy, 0, ys[-1]), np.clip(qx, 0, xs[-1])]
    np.testing.assert_allclose(one, oracle(clamped), atol=1e-9)


def test_no_data_cells_take_the_highest_height() -> None:
    heights = np.array([[1.0, np.nan], [3.0, 2.0]])
    terrain = Terrain(heights_m=heights, dx_m=1.0, dy_m=1.0)
    assert float(terrain.height_at(1.0, 0.0)) == 3.0
    assert terrain.min_height_m == 1.0
    assert terrain.max_height_m == 3.0


@pytest.mark.parametrize("seed", range(3))
def test_max_height_within_bounds_dense_samples(seed: int) -> None:
    rng = np.random.default_rng(seed)
    terrain = Terrain(heights_m=rng.normal(size=(12, 9)) * 5, dx_m=1.3, dy_m=0.7)
    xmin, xmax, ymin, ymax = terrain.extent_m
    cx = rng.uniform(xmin, xmax, size=40)
    cy = rng.uniform(ymin, ymax, size=40)
    r = 1.1
    bound = terrain.max_height_within(cx, cy, r)
    offsets = np.linspace(-r, r, 41)
    ox, oy = np.meshgrid(offsets, offsets)
    # Exact, not just an upper bound: the dense grid misses the max by at most slope * spacing.
    h = terrain.heights_m
    slope = np.abs(np.diff(h, axis=1)).max() / 1.3 + np.abs(np.diff(h, axis=0)).max() / 0.7
    spacing = offsets[1] - offsets[0]
    for k in range(cx.size):
        dense = terrain.height_at(cx[k] + ox, cy[k] + oy)
        assert bound[k] >= dense.max() - 1e-12
        # And the bound is a cell value (tight at least to the touched cells' max).
        assert bound[k] <= dense.max() + slope * spacing + 1e-12


SURFACE_BLOCKS = (
    Block(2.0, 4.5, 1.0, 3.0, 0.0, 12.0),
    Block(4.5, 6.0, 1.5, 2.5, 0.0, 4.0),  # touches the first: a complex building
    Block(7.0, 7.4, 4.0, 6.5, 0.0, 1.0),  # lower than the terrain round it in places
)


def _surface_oracle(terrain: Terrain, px: NDArray[Any], py: NDArray[Any]) -> NDArray[Any]:
    """max(scipy's bilinear terrain, the top of every block whose closed footprint holds the
    point), written out here."""
    xs = np.arange(terrain.nx) * terrain.dx_m
    ys = np.arange(terrain.ny) * terrain.dy_m
    out = RegularGridInterpolator((ys, xs), terrain.heights_m, method="linear")(np.c_[py, px])
    for b in SURFACE_BLOCKS:
        inside = (px >= b.xmin_m) & (px <= b.xmax_m) & (py >= b.ymin_m) & (py <= b.ymax_m)
        out = np.where(inside, np.maximum(out, b.zmax_m), out)
    return np.asarray(out)


def _random_surface(seed: int) -> Surface:
    rng = np.random.default_rng(seed)
    terrain = Terrain(heights_m=rng.uniform(0.0, 3.0, size=(9, 11)), dx_m=0.9, dy_m=1.1)
    return terrain.with_blocks(SURFACE_BLOCKS)


@pytest.mark.parametrize("seed", range(3))
def test_surface_height_is_the_terrain_or_the_roof_over_it(seed: int) -> None:
    surface = _random_surface(seed)
    rng = np.random.default_rng(100 + seed)
    px, py = rng.uniform(0.0, 9.0, 2000), rng.uniform(0.0, 8.8, 2000)
    # and the footprints' own edges and corners (closed footprints)
    edges = np.array([(b.xmin_m, b.ymin_m) for b in SURFACE_BLOCKS] + [(4.5, 2.0), (7.4, 6.5)])
    px, py = np.r_[px, edges[:, 0]], np.r_[py, edges[:, 1]]
    np.testing.assert_allclose(surface.height_at(px, py), _surface_oracle(surface, px, py))
    # the grid the planners read is the terrain's
    assert (surface.nx, surface.ny, surface.dx_m) == (11, 9, 0.9) and surface.valid.all()


@pytest.mark.parametrize("seed", range(3))
def test_surface_max_within_a_square_against_dense_samples(seed: int) -> None:
    surface = _random_surface(seed)
    rng = np.random.default_rng(200 + seed)
    r = 0.45
    cx, cy = rng.uniform(0.5, 8.5, 300), rng.uniform(0.5, 8.3, 300)
    offsets = np.linspace(-r, r, 61)
    spacing = offsets[1] - offsets[0]
    ox, oy = (g.ravel() for g in np.meshgrid(offsets, offsets))
    bound = surface.max_height_within(cx, cy, r)
    slope = 3.0 / 0.9 + 3.0 / 1.1
    checked = 0
    for k in range(cx.size):
        gaps = [
            max(b.xmin_m - (cx[k] + r), (cx[k] - r) - b.xmax_m, b.ymin_m - (cy[k] + r),
                (cy[k] - r) - b.ymax_m)
            for b in SURFACE_BLOCKS
        ]  # fmt: skip
        if any(abs(g) < spacing for g in gaps):
            continue  # the square grazes a footprint: no dense grid decides that
        checked += 1
        dense = _surface_oracle(surface, cx[k] + ox, cy[k] + oy).max()
        assert dense - 1e-9 <= bound[k] <= dense + slope * spacing + 1e-9
    assert checked > 200


def test_surface_with_blocks_adds_only_new_blocks_and_survives_pickling() -> None:
    surface = _random_surface(0)
    again = surface.with_blocks((*SURFACE_BLOCKS[:1], Block(0.0, 1.0, 0.0, 1.0, 0.0, 2.0)))
    assert again.blocks == (*SURFACE_BLOCKS, Block(0.0, 1.0, 0.0, 1.0, 0.0, 2.0))
    copy = pickle.loads(pickle.dumps(surface))
    px, py = np.linspace(0, 9, 50), np.linspace(0, 8.8, 50)
    np.testing.assert_array_equal(copy.height_at(px, py), surface.height_at(px, py))


def test_terrain_rejects_bad_values() -> None:
    with pytest.raises(InputError, match="positive"):
        Terrain(heights_m=np.zeros((3, 3)), dx_m=0.0, dy_m=1.0)
    with pytest.raises(InputError, match="finite"):
        Terrain(heights_m=np.zeros((3, 3)), dx_m=math.inf, dy_m=1.0)
    with pytest.raises(InputError, match="no valid"):
        Terrain(heights_m=np.full((3, 3), np.nan), dx_m=1.0, dy_m=1.0)


# ----------------------------------------------------------------------------- generator


def test_fractal_terrain_seeded_and_relief() -> None:
    a = fractal_terrain(32, seed=7, cell_m=2.0, relief_m=25.0)
    b = fractal_terrain(32, seed=7, cell_m=2.0, relief_m=25.0)
    c = fractal_terrain(32, seed=8, cell_m=2.0, relief_m=25.0)
    np.testing.assert_array_equal(a.heights_m, b.heights_m)
    assert np.abs(a.heights_m - c.heights_m).max() > 1.0
    assert a.min_height_m == pytest.approx(0.0, abs=1e-12)
    assert a.max_height_m == pytest.approx(25.0)
    assert (a.dx_m, a.dy_m, a.nx, a.ny) == (2.0, 2.0, 32, 32)
    with pytest.raises(ValueError, match="at least 2"):
        fractal_terrain(1, seed=0)
