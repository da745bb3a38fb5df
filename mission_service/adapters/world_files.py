"""rotorpy world JSON -> :class:`World`. Every failure is an :class:`InputError` naming the file.

Format (INTERFACE.md): ``{"bounds": {"extents": [xmin, xmax, ymin, ymax, zmin, zmax]},
"blocks": [{"extents": [...]}, ...]}``. Other keys (a block's ``"color"``) are ignored; a world
without ``"blocks"`` has none.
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


def _block(path: Path, where: str, entry: Any) -> Block:
    if not isinstance(entry, dict) or "extents" not in entry:
        raise InputError(f"{path}: {where}: expected an object with 'extents'")
    ext = entry["extents"]
    if not isinstance(ext, list) or len(ext) != 6:
        raise InputError(f"{path}: {where}.extents: expected a list of 6 numbers")
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in ext):
        raise InputError(f"{path}: {where}.extents: expected a list of 6 numbers")
    values = [float(v) for v in ext]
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
    text = read_text(path, "world file")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: not valid JSON: {err.msg} at line {err.lineno}") from None
    if not isinstance(data, dict) or "bounds" not in data:
        raise InputError(f"{path}: expected an object with 'bounds' and 'blocks'")
    blocks = data.get("blocks", [])
    if not isinstance(blocks, list):
        raise InputError(f"{path}: blocks: expected a list")
    return World(
        bounds=_block(path, "bounds", data["bounds"]),
        blocks=tuple(_block(path, f"blocks[{k}]", b) for k, b in enumerate(blocks)),
    )
