"""A small, dependency-free reader of single-band GeoTIFF elevation rasters (classic TIFF 6.0).

Supported: little (``II``) and big (``MM``) endian classic TIFF (BigTIFF is refused), the first
image only, strips or tiles, one sample per pixel, unsigned/signed integers and floats of
8/16/32/64 bits, compression none (1), LZW (5), deflate (8 and 32946) and PackBits (32773),
predictor 1, 2 (horizontal differencing, integers) and 3 (floating point, byte planes).

GeoTIFF: ModelPixelScaleTag 33550 ``(ScaleX, ScaleY, ScaleZ)``, ModelTiepointTag 33922
``(I, J, K, X, Y, Z)``, the GeoKeyDirectoryTag 34735 keys GTModelTypeGeoKey 1024
(1 projected, 2 geographic), GTRasterTypeGeoKey 1025 (1 PixelIsArea, 2 PixelIsPoint),
GeogAngularUnitsGeoKey 2054 (only 9102 degree) and ProjLinearUnitsGeoKey 3076 (9001 metre,
9002 foot, 9003 US survey foot); GDAL_NODATA 42113 (ASCII), whose cells become NaN.

The pixels are returned in file order (row 0 is the first stored row, the north one for a
north-up raster); :mod:`mission_service.adapters.terrain_files` flips and converts units.
"""

from __future__ import annotations

import math
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mission_service.errors import InputError
from mission_service.types import FloatArray

MAX_PIXELS = 1 << 26
"""Refuse rasters larger than this (8192 x 8192, 512 MiB of float64): crop such a DEM first."""

_TYPE_FORMATS: dict[int, str] = {
    1: "B",
    2: "s",
    3: "H",
    4: "I",
    5: "II",
    6: "b",
    7: "B",
    8: "h",
    9: "i",
    10: "ii",
    11: "f",
    12: "d",
}
_COMPRESSIONS = {1: "none", 5: "LZW", 8: "deflate", 32946: "deflate", 32773: "PackBits"}
_LINEAR_UNITS_M = {9001: 1.0, 9002: 0.3048, 9003: 1200.0 / 3937.0}
_DEGREE_UNIT = 9102


class TiffError(ValueError):
    """The bytes are not a TIFF this reader supports; the message says what is wrong."""


@dataclass(frozen=True, eq=False)
class GeoTiff:
    """One decoded band and its georeferencing.

    ``pixels`` is ``(rows, cols)`` float64 in file order with NaN for no data. ``pixel_scale`` is
    ``(ScaleX, ScaleY)`` in model units per pixel (ScaleY > 0 means north-up: y falls as the row
    grows), ``tiepoint`` ``(I, J, X, Y)`` ties raster point ``(I, J)`` to model ``(X, Y)``.
    ``linear_unit_m`` is metres per projected unit.
    """

    pixels: FloatArray
    pixel_scale: tuple[float, float] | None
    tiepoint: tuple[float, float, float, float] | None
    model_type: int | None
    pixel_is_point: bool
    linear_unit_m: float
    nodata: float | None


@dataclass(frozen=True)
class _Layout:
    width: int
    height: int
    dtype: np.dtype[np.generic]
    compression: int
    predictor: int


def read_geotiff(path: Path) -> GeoTiff:
    """Read and decode ``path``; any failure is an :class:`InputError` naming the file."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise InputError(f"{path}: cannot read terrain file: {err.strerror}") from None
    try:
        return parse_geotiff(data)
    except TiffError as err:
        raise InputError(f"{path}: not a usable GeoTIFF terrain: {err}") from None


def parse_geotiff(data: bytes) -> GeoTiff:
    """Decode the first image of a classic TIFF held in ``data`` (raises :class:`TiffError`)."""
    if len(data) < 8:
        raise TiffError("file too short for a TIFF header")
    order = {b"II": "<", b"MM": ">"}.get(data[:2])
    if order is None:
        raise TiffError("no TIFF byte-order mark (II or MM)")
    (magic,) = struct.unpack(order + "H", data[2:4])
    if magic == 43:
        raise TiffError("BigTIFF is not supported (write a classic TIFF)")
    if magic != 42:
        raise TiffError(f"bad TIFF magic number {magic}")
    (ifd_offset,) = struct.unpack(order + "I", data[4:8])
    tags = _read_ifd(data, order, ifd_offset)
    layout = _layout(tags, order)
    raw = _decode_image(data, tags, layout)
    nodata = _nodata(tags)
    with np.errstate(invalid="ignore"):  # signalling NaNs in float data stay NaN
        pixels = raw.astype(np.float64)
    if nodata is not None:
        pixels[_nodata_mask(raw, nodata)] = np.nan
    geo = _geokeys(tags)
    scale = _floats(tags, 33550)
    tie = _floats(tags, 33922)
    if scale is not None and len(scale) < 2:
        raise TiffError("ModelPixelScaleTag needs ScaleX and ScaleY")
    if tie is not None and len(tie) < 6:
        raise TiffError("ModelTiepointTag needs 6 values")
    unit = geo.get(3076, 9001)
    if unit not in _LINEAR_UNITS_M:
        raise TiffError(f"unsupported ProjLinearUnitsGeoKey {unit}")
    angular = geo.get(2054, _DEGREE_UNIT)
    if geo.get(1024) == 2 and angular != _DEGREE_UNIT:
        raise TiffError(f"unsupported GeogAngularUnitsGeoKey {angular} (only degrees, 9102)")
    return GeoTiff(
        pixels=pixels,
        pixel_scale=None if scale is None else (scale[0], scale[1]),
        tiepoint=None if tie is None else (tie[0], tie[1], tie[3], tie[4]),
        model_type=geo.get(1024),
        pixel_is_point=geo.get(1025) == 2,
        linear_unit_m=_LINEAR_UNITS_M[unit],
        nodata=nodata,
    )


_Tags = dict[int, tuple[object, ...]]


def _read_ifd(data: bytes, order: str, offset: int) -> _Tags:
    if offset < 8 or offset + 2 > len(data):
        raise TiffError(f"first IFD offset {offset} outside the file")
    (count,) = struct.unpack_from(order + "H", data, offset)
    if offset + 2 + 12 * count + 4 > len(data):  # the entries, then the next IFD's offset
        raise TiffError("IFD runs past the end of the file (truncated?)")
    tags: _Tags = {}
    for k in range(count):
        entry = offset + 2 + 12 * k
        tag, typ, n = struct.unpack_from(order + "HHI", data, entry)
        fmt = _TYPE_FORMATS.get(typ)
        if fmt is None:
            continue  # unknown field type: skip the entry, as TIFF 6.0 asks readers to
        size = struct.calcsize(fmt) * n
        if size <= 4:
            start = entry + 8
        else:
            (start,) = struct.unpack_from(order + "I", data, entry + 8)
        if start + size > len(data):
            raise TiffError(f"tag {tag} points past the end of the file (truncated?)")
        if typ == 2:
            tags[tag] = (data[start : start + n].split(b"\0", 1)[0].decode("latin-1"),)
            continue
        values = struct.unpack_from(f"{order}{n * len(fmt)}{fmt[0]}", data, start)
        if typ in (5, 10):
            values = tuple(
                a / b if b else math.nan for a, b in zip(values[::2], values[1::2], strict=True)
            )
        tags[tag] = values
    return tags


def _ints(tags: _Tags, tag: int, name: str, default: int | None = None) -> list[int]:
    values = tags.get(tag)
    if values is None:
        if default is None:
            raise TiffError(f"missing required tag {name} ({tag})")
        return [default]
    if not values or not all(isinstance(v, int) for v in values):
        raise TiffError(f"tag {name} ({tag}) must hold integers")
    return [int(v) for v in values if isinstance(v, int)]


def _floats(tags: _Tags, tag: int) -> list[float] | None:
    values = tags.get(tag)
    if values is None:
        return None
    if not all(isinstance(v, int | float) for v in values):
        raise TiffError(f"tag {tag} must hold numbers")
    return [float(v) for v in values if isinstance(v, int | float)]


def _one(tags: _Tags, tag: int, name: str, default: int | None = None) -> int:
    return _ints(tags, tag, name, default)[0]


def _layout(tags: _Tags, order: str) -> _Layout:
    width = _one(tags, 256, "ImageWidth")
    height = _one(tags, 257, "ImageLength")
    if width < 1 or height < 1 or width * height > MAX_PIXELS:
        raise TiffError(f"unsupported raster size {width} x {height}")
    samples = _one(tags, 277, "SamplesPerPixel", 1)
    if samples != 1:
        raise TiffError(f"{samples} samples per pixel; an elevation raster has one")
    bits = _ints(tags, 258, "BitsPerSample", 1)
    sample_format = _one(tags, 339, "SampleFormat", 1)
    kind = {1: "u", 2: "i", 3: "f"}.get(sample_format)
    if kind is None:
        raise TiffError(f"unsupported SampleFormat {sample_format}")
    if bits[0] not in (8, 16, 32, 64) or (kind == "f" and bits[0] not in (32, 64)):
        raise TiffError(f"unsupported {bits[0]}-bit samples of format {sample_format}")
    compression = _one(tags, 259, "Compression", 1)
    if compression not in _COMPRESSIONS:
        raise TiffError(f"unsupported compression {compression}")
    predictor = _one(tags, 317, "Predictor", 1)
    allowed = (1, 3) if kind == "f" else (1, 2)
    if predictor not in allowed:
        raise TiffError(f"unsupported predictor {predictor} for sample format {sample_format}")
    dtype = np.dtype(f"{order}{kind}{bits[0] // 8}")
    return _Layout(width, height, dtype, compression, predictor)


def _decode_image(data: bytes, tags: _Tags, layout: _Layout) -> NDArray[Any]:
    """Decode every strip or tile, then assemble them (tiles past the edges are cropped)."""
    if 322 in tags:
        block_w, block_h = _one(tags, 322, "TileWidth"), _one(tags, 323, "TileLength")
        offsets, counts = _ints(tags, 324, "TileOffsets"), _ints(tags, 325, "TileByteCounts")
    else:
        block_w = layout.width
        block_h = min(_one(tags, 278, "RowsPerStrip", layout.height), layout.height)
        offsets, counts = _ints(tags, 273, "StripOffsets"), _ints(tags, 279, "StripByteCounts")
    if block_w < 1 or block_h < 1:
        raise TiffError(f"bad strip or tile size {block_w} x {block_h}")
    across = -(-layout.width // block_w)
    down = -(-layout.height // block_h)
    if len(offsets) < across * down or len(counts) < across * down:
        raise TiffError(f"{across * down} data blocks expected, offsets/counts list fewer")
    decoded = []
    for k in range(across * down):
        row, col = (k // across) * block_h, (k % across) * block_w
        # A strip holds only the rows left; a tile is always whole.
        rows = min(block_h, layout.height - row) if 322 not in tags else block_h
        if offsets[k] + counts[k] > len(data):
            raise TiffError(f"data block at offset {offsets[k]} runs past the end (truncated?)")
        block = _decode_block(data[offsets[k] : offsets[k] + counts[k]], layout, rows, block_w)
        decoded.append((row, col, block))
    # Allocated once every block decoded: a corrupt size cannot claim memory it has no data for.
    out = np.empty((layout.height, layout.width), dtype=layout.dtype.newbyteorder("="))
    for row, col, block in decoded:
        keep_r = min(block.shape[0], layout.height - row)
        keep_c = min(block.shape[1], layout.width - col)
        out[row : row + keep_r, col : col + keep_c] = block[:keep_r, :keep_c]
    return out


def _decode_block(raw: bytes, layout: _Layout, rows: int, cols: int) -> NDArray[Any]:
    size = layout.dtype.itemsize
    expected = rows * cols * size
    plain = _decompress(raw, layout.compression, expected)
    if len(plain) < expected:
        raise TiffError(f"data block holds {len(plain)} bytes, {expected} expected (truncated?)")
    plain = plain[:expected]
    if layout.predictor == 3:
        planes = np.frombuffer(plain, dtype=np.uint8).reshape(rows, size, cols)
        planes = np.cumsum(planes.reshape(rows, size * cols), axis=1, dtype=np.uint8)
        big = np.ascontiguousarray(planes.reshape(rows, size, cols).transpose(0, 2, 1))
        return big.view(layout.dtype.newbyteorder(">")).reshape(rows, cols)
    values = np.frombuffer(plain, dtype=layout.dtype).reshape(rows, cols)
    native = values.astype(layout.dtype.newbyteorder("="))
    if layout.predictor == 2:
        native = np.cumsum(native, axis=1, dtype=native.dtype)
    return np.asarray(native)


def _decompress(raw: bytes, compression: int, expected: int) -> bytes:
    if compression == 1:
        return raw
    if compression in (8, 32946):
        try:
            return zlib.decompress(raw)
        except zlib.error as err:
            raise TiffError(f"deflate data corrupt ({err})") from None
    if compression == 32773:
        return _unpack_bits(raw, expected)
    return _lzw_decode(raw, expected)


def _unpack_bits(raw: bytes, expected: int) -> bytes:
    """PackBits (TIFF 6.0 section 9): header n >= 0 copies n+1 bytes, -127..-1 repeats 1-n times."""
    out = bytearray()
    i = 0
    while i < len(raw) and len(out) < expected:
        n = raw[i] - 256 if raw[i] > 127 else raw[i]
        i += 1
        if n >= 0:
            out += raw[i : i + n + 1]
            i += n + 1
        elif n != -128:
            out += raw[i : i + 1] * (1 - n)
            i += 1
    return bytes(out)


def _lzw_decode(raw: bytes, expected: int) -> bytes:
    """TIFF LZW (TIFF 6.0 section 13): MSB-first codes of 9..12 bits, Clear 256, EOI 257.

    The code width grows one code early, when the table reaches 511, 1023 and 2047 entries.
    """
    padded = raw + b"\0\0\0\0"
    total_bits = 8 * len(raw)
    table: list[bytes] = [bytes([i]) for i in range(256)] + [b"", b""]
    out = bytearray()
    prev = b""
    width = 9
    pos = 0
    while pos + width <= total_bits and len(out) < expected:
        word = int.from_bytes(padded[pos >> 3 : (pos >> 3) + 4], "big")
        code = (word >> (32 - (pos & 7) - width)) & ((1 << width) - 1)
        pos += width
        if code == 257:
            break
        if code == 256:
            del table[258:]
            width = 9
            prev = b""
            continue
        if code < len(table) and (code < 256 or prev):
            entry = table[code]
            if prev:
                table.append(prev + entry[:1])
        elif code == len(table) and prev:
            entry = prev + prev[:1]
            table.append(entry)
        else:
            raise TiffError(f"LZW data corrupt (code {code} with {len(table)} table entries)")
        out += entry
        prev = entry
        if len(table) in (511, 1023, 2047):
            width += 1
        elif len(table) > 4096:
            raise TiffError("LZW table overflow (no Clear code)")
    return bytes(out)


def _geokeys(tags: _Tags) -> dict[int, int]:
    """GeoKeyDirectoryTag: header ``(1, rev, minor, n)`` then ``n`` keys ``(id, loc, count, v)``.

    Only keys stored in the directory itself (location 0, one SHORT value) are read.
    """
    values = tags.get(34735)
    if values is None:
        return {}
    keys = [int(v) for v in values if isinstance(v, int)]
    if len(keys) < 4 or len(keys) < 4 + 4 * keys[3]:
        raise TiffError("GeoKeyDirectoryTag is truncated")
    return {keys[k]: keys[k + 3] for k in range(4, 4 + 4 * keys[3], 4) if keys[k + 1] == 0}


def _nodata(tags: _Tags) -> float | None:
    values = tags.get(42113)
    if values is None:
        return None
    text = str(values[0]).strip()
    try:
        return float(text)
    except ValueError:
        raise TiffError(f"GDAL_NODATA {text!r} is not a number") from None


def _nodata_mask(raw: NDArray[Any], nodata: float) -> NDArray[np.bool_]:
    """Cells equal to ``nodata`` compared in the raster's own type (float32 rounding included)."""
    if math.isnan(nodata):
        return np.asarray(np.isnan(raw), dtype=np.bool_)
    if np.issubdtype(raw.dtype, np.integer):
        info = np.iinfo(raw.dtype)
        if not (nodata.is_integer() and info.min <= nodata <= info.max):
            return np.zeros(raw.shape, dtype=np.bool_)
        return np.asarray(raw == int(nodata))
    return np.asarray(raw == np.asarray(nodata).astype(raw.dtype))
