"""Terrain value type, fractal generator and every terrain loader (.npy/.npz, .asc, GeoTIFF).

GeoTIFF files are written by a small writer in this module (its own encoders for the layouts)
and, for LZW/PackBits/deflate strips, by Pillow's libtiff as an independent encoder.
"""

from __future__ import annotations

import math
import struct
import zlib
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pytest
from numpy.typing import NDArray
from PIL import Image
from scipy.interpolate import RegularGridInterpolator

from mission_service.adapters.terrain_files import BUNDLED_TERRAIN, load_terrain
from mission_service.core.terrain import Terrain
from mission_service.core.terrain_gen import fractal_terrain
from mission_service.errors import InputError

# ----------------------------------------------------------------------------- TIFF writer

ByteOrder = Literal["<", ">"]
_TYPES = {3: "H", 4: "I", 12: "d", 2: "s"}


def _packbits(raw: bytes) -> bytes:
    """PackBits: runs of 3+ equal bytes as repeats, everything else as literals (<= 128)."""
    out = bytearray()
    i = 0
    while i < len(raw):
        run = 1
        while i + run < len(raw) and run < 128 and raw[i + run] == raw[i]:
            run += 1
        if run >= 3:
            out += bytes([257 - run, raw[i]])
            i += run
            continue
        j = i
        while j < len(raw) and j - i < 128 and raw[j : j + 3] != raw[j : j + 1] * 3:
            j += 1
        j = max(j, i + 1)
        out += bytes([j - i - 1]) + raw[i:j]
        i = j
    return bytes(out)


def _encode_block(block: NDArray[Any], order: ByteOrder, compression: int, predictor: int) -> bytes:
    if predictor == 2:
        block = block.copy()
        block[:, 1:] = block[:, 1:] - block[:, :-1]  # wraps in the integer type
    if predictor == 3:
        size = block.dtype.itemsize
        big = np.ascontiguousarray(block.astype(block.dtype.newbyteorder(">")))
        planes = big.view(np.uint8).reshape(block.shape[0], block.shape[1], size)
        rows = planes.transpose(0, 2, 1).reshape(block.shape[0], -1).astype(np.int16)
        rows[:, 1:] = (rows[:, 1:] - rows[:, :-1]) % 256
        raw = rows.astype(np.uint8).tobytes()
    else:
        raw = block.astype(block.dtype.newbyteorder(order)).tobytes()
    if compression in (8, 32946):
        return zlib.compress(raw)
    if compression == 32773:
        return _packbits(raw)
    return raw


def write_tiff(
    path: Path,
    array: NDArray[Any],
    *,
    order: ByteOrder = "<",
    compression: int = 1,
    predictor: int = 1,
    tile: tuple[int, int] | None = None,
    rows_per_strip: int | None = None,
    scale: tuple[float, float] | None = None,
    tiepoint: tuple[float, float, float, float] | None = None,
    geokeys: dict[int, int] | None = None,
    nodata: str | None = None,
) -> None:
    """A classic TIFF: header, data blocks, tag values, IFD. ``array`` is in file order."""
    height, width = array.shape
    blocks: list[bytes] = []
    if tile is None:
        rps = rows_per_strip or height
        for r in range(0, height, rps):
            blocks.append(_encode_block(array[r : r + rps], order, compression, predictor))
    else:
        tw, th = tile
        for r in range(0, height, th):
            for c in range(0, width, tw):
                padded = np.zeros((th, tw), dtype=array.dtype)
                part = array[r : r + th, c : c + tw]
                padded[: part.shape[0], : part.shape[1]] = part
                blocks.append(_encode_block(padded, order, compression, predictor))
    offsets, pos = [], 8
    for b in blocks:
        offsets.append(pos)
        pos += len(b)
    kind = {"u": 1, "i": 2, "f": 3}[array.dtype.kind]
    tags: dict[int, tuple[int, list[float] | list[int] | bytes]] = {
        256: (4, [width]),
        257: (4, [height]),
        258: (3, [array.dtype.itemsize * 8]),
        259: (3, [compression]),
        262: (3, [1]),
        277: (3, [1]),
        317: (3, [predictor]),
        339: (3, [kind]),
    }
    if tile is None:
        tags.update({273: (4, offsets), 278: (4, [rps]), 279: (4, [len(b) for b in blocks])})
    else:
        tags.update(
            {
                322: (4, [tile[0]]),
                323: (4, [tile[1]]),
                324: (4, offsets),
                325: (4, [len(b) for b in blocks]),
            }
        )
    if scale is not None:
        tags[33550] = (12, [scale[0], scale[1], 0.0])
    if tiepoint is not None:
        i, j, x, y = tiepoint
        tags[33922] = (12, [i, j, 0.0, x, y, 0.0])
    if geokeys is not None:
        keys = [1, 1, 0, len(geokeys)]
        for key, value in sorted(geokeys.items()):
            keys += [key, 0, 1, value]
        tags[34735] = (3, keys)
    if nodata is not None:
        tags[42113] = (2, nodata.encode() + b"\0")
    extra = bytearray()
    entries = bytearray()
    extra_at = pos
    for tag, (typ, values) in sorted(tags.items()):
        if isinstance(values, bytes):
            payload, count = values, len(values)
        else:
            payload = struct.pack(f"{order}{len(values)}{_TYPES[typ]}", *values)
            count = len(values)
        if len(payload) <= 4:
            field = payload.ljust(4, b"\0")
        else:
            field = struct.pack(order + "I", extra_at + len(extra))
            extra += payload
            if len(extra) % 2:
                extra += b"\0"
        entries += struct.pack(order + "HHI", tag, typ, count) + field
    ifd_at = extra_at + len(extra)
    header = (b"II" if order == "<" else b"MM") + struct.pack(order + "HI", 42, ifd_at)
    ifd = struct.pack(order + "H", len(tags)) + entries + struct.pack(order + "I", 0)
    path.write_bytes(header + b"".join(blocks) + bytes(extra) + ifd)


def _sample(dtype: str, shape: tuple[int, int], seed: int = 0) -> NDArray[Any]:
    rng = np.random.default_rng(seed)
    if np.dtype(dtype).kind == "f":
        return rng.uniform(-50.0, 900.0, size=shape).astype(dtype)
    info = np.iinfo(dtype)
    return rng.integers(info.min, info.max, size=shape, dtype=dtype, endpoint=True)


# ----------------------------------------------------------------------------- GeoTIFF


LAYOUTS = [
    # order, dtype, compression, predictor, tile, rows_per_strip
    ("<", "float32", 1, 1, None, None),
    (">", "float32", 1, 1, None, 3),
    ("<", "int16", 8, 2, None, 4),
    (">", "int16", 8, 2, (16, 16), None),
    ("<", "uint8", 32773, 1, None, 5),
    (">", "uint16", 32773, 2, (16, 32), None),
    ("<", "float32", 8, 3, None, 2),
    (">", "float32", 8, 3, (32, 16), None),
    ("<", "float64", 32946, 3, (16, 16), None),
    (">", "float64", 1, 1, (16, 16), None),
    ("<", "int32", 8, 2, None, 7),
    (">", "uint32", 1, 1, None, 1),
    ("<", "int64", 8, 2, (16, 16), None),
    (">", "uint64", 32773, 1, None, 6),
    ("<", "int8", 1, 2, None, 9),
]


@pytest.mark.parametrize(("order", "dtype", "compression", "predictor", "tile", "rps"), LAYOUTS)
def test_geotiff_layouts_round_trip_and_flip(
    tmp_path: Path,
    order: ByteOrder,
    dtype: str,
    compression: int,
    predictor: int,
    tile: tuple[int, int] | None,
    rps: int | None,
) -> None:
    file_rows = _sample(dtype, (21, 37), seed=3)  # 21 x 37: tiles overhang both edges
    path = tmp_path / "dem.tif"
    write_tiff(
        path,
        file_rows,
        order=order,
        compression=compression,
        predictor=predictor,
        tile=tile,
        rows_per_strip=rps,
        scale=(2.5, 4.0),
        tiepoint=(0, 0, 500_000.0, 4_200_000.0),
        geokeys={1024: 1},
    )
    terrain = load_terrain(path)
    expected = file_rows.astype(np.float64)
    assert terrain.heights_m.shape == (21, 37)
    np.testing.assert_array_equal(terrain.heights_m, expected[::-1])
    # The file's first (north) row lands at the last row, ny - 1.
    np.testing.assert_array_equal(terrain.heights_m[terrain.ny - 1], expected[0])
    assert (terrain.dx_m, terrain.dy_m) == (2.5, 4.0)


def test_geotiff_int16_nodata_becomes_nan(tmp_path: Path) -> None:
    data = np.arange(30, dtype=np.int16).reshape(5, 6) * 7
    data[0, 0] = -9999
    data[3, 4] = -9999
    path = tmp_path / "holes.tif"
    write_tiff(path, data, order=">", compression=8, predictor=2, scale=(1.0, 1.0), nodata="-9999")
    terrain = load_terrain(path)
    holes = np.argwhere(~terrain.valid)
    np.testing.assert_array_equal(holes, [[1, 4], [4, 0]])  # rows flipped: 5 - 1 - (3, 0)
    assert terrain.heights_m[0, 0] == 4 * 6 * 7  # file row 4 col 0


def test_geotiff_float32_nodata_in_its_own_precision(tmp_path: Path) -> None:
    data = np.full((3, 4), 12.5, dtype=np.float32)
    data[1, 2] = np.float32(-3.4028235e38)
    path = tmp_path / "f32.tif"
    write_tiff(path, data, scale=(1.0, 1.0), nodata="-3.40282e+38")
    terrain = load_terrain(path)
    assert int(np.count_nonzero(~terrain.valid)) == 0  # -3.40282e38 is another float32
    write_tiff(path, data, scale=(1.0, 1.0), nodata="-3.4028235e+38")
    terrain = load_terrain(path)
    np.testing.assert_array_equal(np.argwhere(~terrain.valid), [[1, 2]])


def _haversine_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    r = 6_371_008.8  # mean Earth radius
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * r * math.asin(math.sqrt(a))


@pytest.mark.parametrize("pixel_is_point", [False, True])
def test_geotiff_geographic_cell_sizes_in_metres(tmp_path: Path, pixel_is_point: bool) -> None:
    rows, cols, step = 40, 30, 1.0 / 1200.0  # 3 arc-second SRTM-like cells
    centre_j = (rows - 1) / 2 if pixel_is_point else rows / 2
    top = 45.0 + centre_j * step  # so the raster's centre latitude is 45 deg
    path = tmp_path / "geo.tif"
    keys = {1024: 2, 1025: 2 if pixel_is_point else 1, 2054: 9102}
    write_tiff(
        path,
        _sample("int16", (rows, cols)),
        scale=(step, step),
        tiepoint=(0, 0, 7.0, top),
        geokeys=keys,
    )
    terrain = load_terrain(path)
    # Published lengths of one degree at 45 deg on WGS84: 111 132.95 m (lat), 78 846.8 m (lon).
    assert terrain.dy_m == pytest.approx(111_132.95 * step, rel=2e-5)
    assert terrain.dx_m == pytest.approx(78_846.8 * step, rel=2e-5)
    # The sphere's haversine between neighbouring cell centres agrees to its flattening error.
    assert terrain.dy_m == pytest.approx(_haversine_m(45.0, 7.0, 45.0 + step, 7.0), rel=1e-3)
    assert terrain.dx_m == pytest.approx(_haversine_m(45.0, 7.0, 45.0, 7.0 + step), rel=4e-3)


def test_geotiff_projected_feet_and_overrides(tmp_path: Path) -> None:
    path = tmp_path / "feet.tif"
    write_tiff(path, _sample("float32", (4, 5)), scale=(10.0, 20.0), geokeys={1024: 1, 3076: 9002})
    terrain = load_terrain(path)
    assert (terrain.dx_m, terrain.dy_m) == pytest.approx((3.048, 6.096))
    overridden = load_terrain(path, dx_m=1.5, dy_m=2.5)
    assert (overridden.dx_m, overridden.dy_m) == (1.5, 2.5)


@pytest.mark.parametrize("compression", ["tiff_lzw", "packbits", "tiff_adobe_deflate", "raw"])
def test_pillow_written_tiffs(tmp_path: Path, compression: str) -> None:
    rng = np.random.default_rng(5)
    # Smooth data with repeats gives LZW long codes, table growth to 12 bits and Clear codes.
    data = np.round(np.cumsum(rng.normal(size=(70, 90)), axis=1)).astype(np.float32)
    path = tmp_path / "pil.tif"
    Image.fromarray(data, mode="F").save(path, compression=compression)
    terrain = load_terrain(path, dx_m=2.0)
    np.testing.assert_array_equal(terrain.heights_m, data[::-1].astype(np.float64))
    assert (terrain.dx_m, terrain.dy_m) == (2.0, 2.0)


def test_pillow_lzw_uint8_long_runs(tmp_path: Path) -> None:
    data = np.zeros((300, 400), dtype=np.uint8)
    data[100:200, 50:300] = 200
    data[:, ::7] = np.arange(300, dtype=np.uint8)[:, None]
    path = tmp_path / "runs.tif"
    Image.fromarray(data, mode="L").save(path, compression="tiff_lzw")
    np.testing.assert_array_equal(load_terrain(path).heights_m, data[::-1])


def _valid_tiff(tmp_path: Path) -> bytes:
    path = tmp_path / "ok.tif"
    write_tiff(path, _sample("int16", (6, 7)), compression=8, predictor=2, scale=(1.0, 1.0))
    return path.read_bytes()


def test_truncated_tiffs_are_input_errors(tmp_path: Path) -> None:
    data = _valid_tiff(tmp_path)
    bad = tmp_path / "cut.tif"
    for cut in range(len(data)):
        bad.write_bytes(data[:cut])
        with pytest.raises(InputError, match=r"cut\.tif"):
            load_terrain(bad)


def test_corrupted_tiffs_never_raise_another_type(tmp_path: Path) -> None:
    data = bytearray(_valid_tiff(tmp_path))
    rng = np.random.default_rng(11)
    bad = tmp_path / "flip.tif"
    errors = 0
    for _ in range(400):
        mutated = data.copy()
        for k in rng.integers(0, len(data), size=int(rng.integers(1, 4))):
            mutated[k] = int(rng.integers(0, 256))
        bad.write_bytes(bytes(mutated))
        try:
            load_terrain(bad)
        except InputError as err:
            assert "flip.tif" in str(err)
            assert "\n" not in str(err)
            errors += 1
    assert errors > 0


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"\x00\x01\x02random bytes\xff" * 10, "byte-order"),
        (b"hello, this is text\n", "byte-order"),
        (b"II+\x00\x08\x00\x00\x00\x00\x00\x00\x00", "BigTIFF"),
        (b"MM\x00\x2a\x00\x00\x00\x08\x00", "outside|past"),
        (b"II", "too short"),
    ],
)
def test_not_a_tiff(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "x.tif"
    path.write_bytes(content)
    with pytest.raises(InputError, match=message):
        load_terrain(path)


def test_geotiff_semantic_errors(tmp_path: Path) -> None:
    path = tmp_path / "bad.tif"
    write_tiff(path, np.full((3, 3), np.nan, dtype=np.float32), scale=(1.0, 1.0))
    with pytest.raises(InputError, match=r"bad\.tif: .*no valid height"):
        load_terrain(path)
    write_tiff(path, np.ones((3, 3), dtype=np.float32), scale=(0.0, 1.0))
    with pytest.raises(InputError, match="positive"):
        load_terrain(path)
    write_tiff(path, np.ones((1, 5), dtype=np.float32), scale=(1.0, 1.0))
    with pytest.raises(InputError, match="at least 2 x 2"):
        load_terrain(path)
    write_tiff(path, np.ones((3, 3), dtype=np.float32), scale=(1.0, 1.0), geokeys={1024: 2})
    with pytest.raises(InputError, match="Tiepoint"):
        load_terrain(path)
    write_tiff(path, np.ones((3, 3), dtype=np.float32), predictor=2)
    with pytest.raises(InputError, match="predictor"):
        load_terrain(path)
    write_tiff(path, np.ones((3, 3), dtype=np.float32), compression=7)
    with pytest.raises(InputError, match="compression 7"):
        load_terrain(path)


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
    with pytest.raises(InputError, match="unknown terrain format"):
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
