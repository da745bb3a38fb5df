"""Bounded terrain inputs (issue 15 item 4): ``max_cells`` checked from every format's header
before decoding, decompression bombs, cell-size bounds, dtypes that are not heights, and a
hypothesis fuzz test per loader (InputError or a terrain, never another exception).

The bombs go through the real CLI in a subprocess whose peak memory is read from ``wait4``'s
own ``ru_maxrss`` (that child only, forked from a small parent) and whose time is bounded by a
kill timer.
"""

from __future__ import annotations

import io
import os
import struct
import subprocess
import sys
import tempfile
import threading
import time
import zipfile
import zlib
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
import rasterio
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from rasterio.transform import Affine

from mission_service.adapters.terrain_files import load_terrain
from mission_service.errors import InputError

pytestmark = pytest.mark.timeout(300)

BOMB_SECONDS = 10.0
BOMB_MAX_RSS_MB = 500.0


def _tiled_deflate_tiff(path: Path, width: int, height: int, tile: int = 1024) -> Path:
    """A float32 tiled deflate TIFF whose every tile is the same compressed block of zeros:
    a few KiB on disk, ``width * height * 4`` bytes once inflated."""
    block = zlib.compress(bytes(tile * tile * 4), 9)
    n_tiles = -(-width // tile) * -(-height // tile)
    data_at = 8
    tags = {  # tag: (type, values); types 3 SHORT, 4 LONG
        256: (4, [width]),
        257: (4, [height]),
        258: (3, [32]),
        259: (3, [8]),
        262: (3, [1]),
        277: (3, [1]),
        322: (3, [tile]),
        323: (3, [tile]),
        324: (4, [data_at] * n_tiles),
        325: (4, [len(block)] * n_tiles),
        339: (3, [3]),
    }
    extra = bytearray()
    entries = bytearray()
    extra_at = data_at + len(block)
    for tag, (typ, values) in sorted(tags.items()):
        payload = struct.pack(f"<{len(values)}{'H' if typ == 3 else 'I'}", *values)
        if len(payload) <= 4:
            field = payload.ljust(4, b"\0")
        else:
            field = struct.pack("<I", extra_at + len(extra))
            extra += payload
        entries += struct.pack("<HHI", tag, typ, len(values)) + field
    ifd_at = extra_at + len(extra)
    header = b"II" + struct.pack("<HI", 42, ifd_at)
    ifd = struct.pack("<H", len(tags)) + entries + struct.pack("<I", 0)
    path.write_bytes(header + block + bytes(extra) + ifd)
    return path


def _npz_bomb(path: Path, shape: tuple[int, int]) -> Path:
    """np.savez_compressed's layout for a float64 array of zeros, streamed (never in memory)."""
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f8", "fortran_order": False, "shape": shape}
    )
    chunk = bytes(1 << 20)
    left = shape[0] * shape[1] * 8
    with (
        zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf,
        zf.open("elevation.npy", "w", force_zip64=True) as member,
    ):
        member.write(header.getvalue())
        while left > 0:
            member.write(chunk[: min(left, len(chunk))])
            left -= len(chunk)
    return path


def _npy_header_only(path: Path, shape: tuple[int, ...], descr: str = "<f8") -> Path:
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": descr, "fortran_order": False, "shape": shape}
    )
    path.write_bytes(header.getvalue() + bytes(64))
    return path


_MEASURE = """
import os, sys
pid = os.fork()
if pid == 0:
    os.execv(sys.executable, [sys.executable, "-m", "mission_service", *sys.argv[2:]])
_, status, usage = os.wait4(pid, 0)
os.write(int(sys.argv[1]), str(usage.ru_maxrss).encode())
sys.exit(os.waitstatus_to_exitcode(status) % 256)
"""
"""A small parent for the command: on Linux a child's ``ru_maxrss`` starts from the high-water
mark of the address space it was spawned from (exec keeps it), and a pytest worker may have grown
past the bound; forked from this small process, the command's own peak is what is measured."""


def _run_cli_measured(*args: str) -> tuple[int, str, float, float]:
    """``(exit status, stderr, seconds, peak RSS in MB)`` of ``mission-service ARGS``."""
    read_fd, write_fd = os.pipe()
    with tempfile.TemporaryFile("w+") as err:
        t0 = time.monotonic()
        proc = subprocess.Popen(
            [sys.executable, "-S", "-c", _MEASURE, str(write_fd), *args],
            stdout=subprocess.DEVNULL,
            stderr=err,
            pass_fds=(write_fd,),
            start_new_session=True,
        )
        os.close(write_fd)
        killer = threading.Timer(BOMB_SECONDS, os.killpg, (proc.pid, 9))
        killer.start()
        with os.fdopen(read_fd, "rb") as measured:
            maxrss_kib = measured.read()
        proc.wait()
        elapsed = time.monotonic() - t0
        killer.cancel()
        err.seek(0)
        stderr = err.read()
    rss_mb = int(maxrss_kib) / 1024.0 if maxrss_kib else float("inf")
    return proc.returncode, stderr, elapsed, rss_mb


def _bombs(tmp: Path) -> list[tuple[str, Path]]:
    asc = tmp / "huge.asc"
    asc.write_text("ncols 100000\nnrows 100000\nxllcorner 0\nyllcorner 0\ncellsize 1\n0 0 0\n")
    npy_long_header = tmp / "long_header.npy"
    npy_long_header.write_bytes(
        b"\x93NUMPY\x02\x00" + struct.pack("<I", 1 << 31) + b"{" + b" " * (500 * 1024)
    )
    return [
        ("tif-1GiB-inflated", _tiled_deflate_tiff(tmp / "bomb.tif", 16384, 16384)),
        ("npz-8000x8000", _npz_bomb(tmp / "bomb.npz", (8000, 8000))),
        ("npy-huge-shape", _npy_header_only(tmp / "shape.npy", (100_000, 100_000))),
        ("npy-huge-header", npy_long_header),
        ("asc-huge-header", asc),
    ]


@pytest.fixture(scope="module")
def bombs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    return dict(_bombs(tmp_path_factory.mktemp("bombs")))


@pytest.mark.parametrize(
    "name",
    ["tif-1GiB-inflated", "npz-8000x8000", "npy-huge-shape", "npy-huge-header", "asc-huge-header"],
)
def test_bombs_exit_2_in_bounded_time_and_memory(bombs: dict[str, Path], name: str) -> None:
    path = bombs[name]
    assert path.stat().st_size < 600 * 1024  # small on disk ...
    code, stderr, seconds, rss_mb = _run_cli_measured(
        "plan", "--terrain", str(path), "--start", "1,1", "--goal", "5,5"
    )
    assert code == 2, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and path.name in lines[0] and "Traceback" not in stderr, stderr
    assert seconds < BOMB_SECONDS
    assert rss_mb < BOMB_MAX_RSS_MB


def test_the_bombs_are_what_they_claim(bombs: dict[str, Path]) -> None:
    with rasterio.open(bombs["tif-1GiB-inflated"]) as ds:
        assert ds.width * ds.height * 4 == 1 << 30
        window = ds.read(1, window=((0, 4), (0, 4)))  # GDAL decodes it: a valid TIFF
        assert window.shape == (4, 4) and not window.any()
    with zipfile.ZipFile(bombs["npz-8000x8000"]) as zf:
        (info,) = zf.infolist()
        assert info.file_size > 8000 * 8000 * 8 and info.compress_size < 600 * 1024


@pytest.mark.parametrize("shape", [(4097, 4096), (20, 20)])
def test_max_cells_is_checked_from_the_header(tmp_path: Path, shape: tuple[int, int]) -> None:
    limit = 4096 * 4096 if shape[0] > 20 else 399
    npy = _npy_header_only(tmp_path / "a.npy", shape)
    with pytest.raises(InputError, match=f"exceeds max_cells = {limit}"):
        load_terrain(npy, max_cells=limit)
    asc = tmp_path / "a.asc"
    asc.write_text(f"ncols {shape[1]}\nnrows {shape[0]}\nxllcorner 0\nyllcorner 0\ncellsize 1\n")
    with pytest.raises(InputError, match=f"exceeds max_cells = {limit}"):
        load_terrain(asc, max_cells=limit)
    tif = _tiled_deflate_tiff(tmp_path / "a.tif", shape[1], shape[0], tile=16)
    with pytest.raises(InputError, match=f"exceeds max_cells = {limit}"):
        load_terrain(tif, max_cells=limit)
    if shape[0] == 20:
        np.savez_compressed(tmp_path / "a.npz", elevation=np.zeros(shape))
        with pytest.raises(InputError, match=f"exceeds max_cells = {limit}"):
            load_terrain(tmp_path / "a.npz", max_cells=limit)
        assert load_terrain(tmp_path / "a.npz", max_cells=400).nx == 20


def test_resampled_world_grid_is_bounded_too(tmp_path: Path) -> None:
    path = tmp_path / "geo.tif"
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=10,
        height=10,
        count=1,
        dtype="float32",
        crs="EPSG:32632",
        transform=Affine(0.866, 0.5, 700_000, 0.5, -0.866, 5_150_010),  # turned by 30 deg
    ) as ds:
        ds.write(np.zeros((10, 10), dtype=np.float32), 1)
    with pytest.raises(InputError, match=r"world grid .* exceeds max_cells = 100"):
        load_terrain(path, max_cells=100)  # the file's 100 cells fit, the turned grid does not
    assert load_terrain(path, max_cells=400).geo is not None


def test_npz_members_must_match_their_declared_sizes(tmp_path: Path) -> None:
    good = io.BytesIO()
    np.save(good, np.zeros((5, 5)))
    raw = good.getvalue()
    lying = tmp_path / "lying.npz"
    with zipfile.ZipFile(lying, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("elevation.npy", raw + bytes(800))  # more bytes than its header says
    with pytest.raises(InputError, match="declares"):
        load_terrain(lying)
    bz = tmp_path / "bz.npz"
    with zipfile.ZipFile(bz, "w", zipfile.ZIP_BZIP2) as zf:
        zf.writestr("elevation.npy", raw)
    with pytest.raises(InputError, match="compression 12"):
        load_terrain(bz)
    ratio = tmp_path / "ratio.npz"
    with zipfile.ZipFile(ratio, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("elevation.npy", raw)
    data = bytearray(ratio.read_bytes())
    # The central directory's uncompressed size (offset 24 of the entry) claims 2 GiB.
    cd = data.rfind(b"PK\x01\x02")
    data[cd + 24 : cd + 28] = struct.pack("<I", 1 << 31)
    ratio.write_bytes(bytes(data))
    with pytest.raises(InputError, match="declares 2147483648 bytes from"):
        load_terrain(ratio)


@pytest.mark.parametrize(
    ("array", "what"),
    [
        (np.zeros((3, 3), dtype=[("a", "<f8"), ("b", "<i4")]), "not plain numbers"),
        (np.zeros((3, 3), dtype="datetime64[s]"), "not integers or floats"),
        (np.zeros((3, 3), dtype="timedelta64[s]"), "not integers or floats"),
        (np.zeros((3, 3), dtype=np.complex128), "not integers or floats"),
        (np.zeros((3, 3), dtype=bool), "not integers or floats"),
        (np.array([["a", "b"], ["c", "d"]]), "not integers or floats"),
        (np.array([[1, None], [2, 3]], dtype=object), "not plain numbers"),
    ],
)
def test_arrays_that_are_not_heights_are_refused(
    tmp_path: Path, array: np.ndarray, what: str
) -> None:
    np.save(tmp_path / "x.npy", array, allow_pickle=True)
    with pytest.raises(InputError, match=what):
        load_terrain(tmp_path / "x.npy")
    np.savez(tmp_path / "x.npz", elevation=array, allow_pickle=True)
    with pytest.raises(InputError, match=what):
        load_terrain(tmp_path / "x.npz")


@pytest.mark.parametrize("dx", [0.001, 0.0099, 10_001.0, float("inf"), float("nan"), -1.0])
def test_cell_sizes_are_bounded(tmp_path: Path, dx: float) -> None:
    np.savez(tmp_path / "c.npz", elevation=np.zeros((4, 4)), dx=dx)
    with pytest.raises(InputError, match=r"cell size .*within \[0\.01, 10000\] m"):
        load_terrain(tmp_path / "c.npz")
    np.savez(tmp_path / "ok.npz", elevation=np.zeros((4, 4)))
    if np.isfinite(dx):
        with pytest.raises(InputError, match="cell size"):
            load_terrain(tmp_path / "ok.npz", dx_m=dx)
    assert load_terrain(tmp_path / "ok.npz", dx_m=0.01, dy_m=10_000.0).dx_m == 0.01


# ----------------------------------------------------------------------------- fuzz


def _valid_files() -> dict[str, bytes]:
    heights = np.arange(30, dtype=np.float64).reshape(5, 6)
    npy = io.BytesIO()
    np.save(npy, heights)
    npz = io.BytesIO()
    np.savez_compressed(npz, elevation=heights, dx=2.0, dy=3.0)
    asc = (
        b"ncols 3\nnrows 2\nxllcorner 0\nyllcorner 0\ncellsize 2\nNODATA_value -9\n1 2 3\n4 -9 6\n"
    )
    tif = io.BytesIO()
    with rasterio.MemoryFile() as mem:
        with mem.open(
            driver="GTiff",
            width=6,
            height=5,
            count=1,
            dtype="int16",
            crs="EPSG:32632",
            transform=Affine(2, 0, 700_000, 0, -2, 5_150_010),
            compress="deflate",
            predictor=2,
            nodata=-9,
        ) as ds:
            ds.write(heights.astype(np.int16), 1)
        tif.write(mem.read())
    return {".npy": npy.getvalue(), ".npz": npz.getvalue(), ".asc": asc, ".tif": tif.getvalue()}


VALID = _valid_files()


@st.composite
def _mutated(draw: st.DrawFn, data: bytes) -> bytes:
    """Bytes of a valid file with a few edits: overwrite, insert, delete or truncate."""
    out = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["set", "insert", "delete", "truncate", "swap-int"]))
        at = draw(st.integers(0, max(len(out) - 1, 0)))
        if kind == "set" and out:
            out[at] = draw(st.integers(0, 255))
        elif kind == "insert":
            out[at:at] = draw(st.binary(min_size=1, max_size=16))
        elif kind == "delete":
            del out[at : at + draw(st.integers(1, 16))]
        elif kind == "truncate":
            del out[at:]
        elif kind == "swap-int" and at + 4 <= len(out):  # a size or offset field, made wild
            out[at : at + 4] = struct.pack("<I", draw(st.sampled_from([0, 1, 2**31, 2**32 - 1])))
    return bytes(out)


def _npy_structured() -> st.SearchStrategy[bytes]:
    """A ``.npy`` whose header dict is drawn: shapes, dtypes and orders, with some data."""
    descr = st.sampled_from(["<f8", ">f4", "<i2", "|u1", "<c16", "|b1", "<M8[s]", "|O", "<U3"])
    dims = st.lists(st.integers(-2, 5000), min_size=0, max_size=3).map(tuple)

    def build(d: str, shape: tuple[int, ...], fortran: bool, tail: int) -> bytes:
        head = f"{{'descr': '{d}', 'fortran_order': {fortran}, 'shape': {shape!r}, }}".encode()
        head += b" " * (-(len(head) + 11) % 64) + b"\n"
        return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(head)) + head + bytes(tail)

    return st.builds(build, descr, dims, st.booleans(), st.integers(0, 400))


def _asc_structured() -> st.SearchStrategy[bytes]:
    number = st.one_of(
        st.integers(-3, 3).map(str),
        st.sampled_from(["nan", "-inf", "1e400", "x", "", "0x10", "1,5", "--1"]),
    )
    keys = st.lists(
        st.sampled_from(
            ["ncols", "nrows", "xllcorner", "yllcenter", "cellsize", "dx", "dy", "nodata_value"]
        ),
        max_size=8,
    )
    return st.builds(
        lambda ks, vs, values: (
            "".join(f"{k} {v}\n" for k, v in zip(ks, vs, strict=False)) + " ".join(values)
        ).encode(),
        keys,
        st.lists(number, min_size=8, max_size=8),
        st.lists(number, max_size=12),
    )


def _npz_structured() -> st.SearchStrategy[bytes]:
    def build(names: list[str], shapes: list[tuple[int, ...]], stored: bool) -> bytes:
        out = io.BytesIO()
        with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED if stored else zipfile.ZIP_DEFLATED) as z:
            for name, shape in zip(names, shapes, strict=False):
                arr = io.BytesIO()
                np.save(arr, np.ones(shape))
                z.writestr(name, arr.getvalue())
        return out.getvalue()

    return st.builds(
        build,
        st.lists(
            st.sampled_from(["elevation.npy", "heights.npy", "dx.npy", "dy", "x.npy"]), max_size=4
        ),
        st.lists(st.lists(st.integers(0, 6), max_size=3).map(tuple), min_size=4, max_size=4),
        st.booleans(),
    )


STRUCTURED = {".npy": _npy_structured(), ".npz": _npz_structured(), ".asc": _asc_structured()}


def _load_or_input_error(path: Path) -> None:
    try:
        terrain = load_terrain(path)
    except InputError as err:
        message = str(err)
        assert "\n" not in message and path.name in message
        return
    assert terrain.heights_m.ndim == 2


FUZZ_CASES = [(f"bytes{k}", k, _mutated(v)) for k, v in sorted(VALID.items())] + [
    (f"structure{k}", k, v) for k, v in sorted(STRUCTURED.items())
]
"""Per loader: byte edits of a valid file, and files whose structure (header fields, members,
shapes, dtypes, numbers) is drawn."""


@pytest.mark.parametrize(
    ("suffix", "files"), [c[1:] for c in FUZZ_CASES], ids=[c[0] for c in FUZZ_CASES]
)
@settings(
    max_examples=150,
    deadline=timedelta(seconds=5),
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(data=st.data())
def test_fuzzed_files_are_a_terrain_or_an_input_error(
    tmp_path: Path, suffix: str, files: st.SearchStrategy[bytes], data: st.DataObject
) -> None:
    path = tmp_path / f"fuzz{suffix}"
    path.write_bytes(data.draw(files))
    _load_or_input_error(path)


def test_valid_fuzz_seeds_load(tmp_path: Path) -> None:
    for suffix, content in VALID.items():
        path = tmp_path / f"seed{suffix}"
        path.write_bytes(content)
        assert load_terrain(path).valid.sum() >= 5


def test_config_max_cells_reaches_the_loader(tmp_path: Path) -> None:
    from mission_service.config import config_from_mapping
    from mission_service.mission_setup import load_mission

    np.savez(tmp_path / "t.npz", elevation=np.zeros((20, 20)))
    mission = {"terrain": str(tmp_path / "t.npz"), "start": [1, 1], "goal": [5, 5]}
    with pytest.raises(InputError, match="exceeds max_cells = 399"):
        load_mission(config_from_mapping({"mission": {**mission, "max_cells": 399}}))
    assert load_mission(config_from_mapping({"mission": mission})).terrain.nx == 20
    with pytest.raises(InputError, match="max_cells"):
        config_from_mapping({"mission": {**mission, "max_cells": 3}})


@pytest.mark.parametrize("shape", [(0, -1), (-1, 4), (3, -2)])
def test_a_negative_dimension_in_a_npy_header_is_an_input_error(
    tmp_path: Path, shape: tuple[int, int]
) -> None:
    """Found by the fuzz test: ``(0, -1)`` has 0 cells, passed the cap, then failed to reshape."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "<f8", "fortran_order": False, "shape": shape}
    )
    path = tmp_path / "neg.npy"
    path.write_bytes(buf.getvalue())
    with pytest.raises(InputError, match="negative dimension"):
        load_terrain(path)
