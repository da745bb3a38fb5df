"""rotorpy world JSON -> :class:`World`. Every failure is an :class:`InputError` naming the file.

Format (INTERFACE.md): ``{"bounds": {"extents": [xmin, xmax, ymin, ymax, zmin, zmax]},
"blocks": [{"extents": [...]}, ...]}``. Other keys (a block's ``"color"``) are ignored; a world
without ``"blocks"`` has none.

Bounds: at most :data:`MAX_WORLD_BYTES` of text and :data:`MAX_BLOCKS` blocks; nesting deeper than
the decoder's recursion limit, integers of more digits than Python converts, ``NaN`` /
``Infinity`` literals and numbers beyond the double range are refused like any malformed file.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from mission_service.core.obstacles import World
from mission_service.errors import InputError
from mission_service.text_files import read_text
from mission_service.types import Block

MAX_WORLD_BYTES = 4 << 20
"""A world file larger than this (4 MiB) is refused before it is parsed."""

MAX_BLOCKS = 10_000
"""The most blocks a world may hold (rotorpy's worlds hold tens)."""


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def _block(path: Path, where: str, entry: Any) -> Block:
    if not isinstance(entry, dict) or "extents" not in entry:
        raise InputError(f"{path}: {where}: expected an object with 'extents'")
    ext = entry["extents"]
    if not isinstance(ext, list) or len(ext) != 6:
        raise InputError(f"{path}: {where}.extents: expected a list of 6 numbers")
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in ext):
        raise InputError(f"{path}: {where}.extents: expected a list of 6 numbers")
    try:
        values = [float(v) for v in ext]
    except OverflowError:  # an integer beyond the double range
        values = [math.nan]
    if not all(math.isfinite(v) for v in values):
        raise InputError(f"{path}: {where}.extents: values must be finite")
    for axis, k in (("x", 0), ("y", 2), ("z", 4)):
        if values[k] >= values[k + 1]:
            raise InputError(
                f"{path}: {where}.extents: {axis}min >= {axis}max ({values[k]} >= {values[k + 1]})"
            )
    return Block(*values)


def load_world(path: Path) -> World:
    """Read a rotorpy world JSON file into a :class:`World`."""
    text = read_text(path, "world file", max_bytes=MAX_WORLD_BYTES)
    try:
        data = json.loads(text, parse_constant=_no_constant)
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: not valid JSON: {err.msg} at line {err.lineno}") from None
    except RecursionError:
        raise InputError(f"{path}: not valid JSON: nested too deeply") from None
    except ValueError as err:  # an integer of too many digits, a NaN or Infinity literal
        raise InputError(f"{path}: not valid JSON: {str(err)[:120]}") from None
    if not isinstance(data, dict) or "bounds" not in data:
        raise InputError(f"{path}: expected an object with 'bounds' and 'blocks'")
    blocks = data.get("blocks", [])
    if not isinstance(blocks, list):
        raise InputError(f"{path}: blocks: expected a list")
    if len(blocks) > MAX_BLOCKS:
        raise InputError(f"{path}: blocks: {len(blocks)} blocks, at most {MAX_BLOCKS}")
    return World(
        bounds=_block(path, "bounds", data["bounds"]),
        blocks=tuple(_block(path, f"blocks[{k}]", b) for k, b in enumerate(blocks)),
    )
