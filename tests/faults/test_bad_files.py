"""Bad files and parameters through the real CLI (a subprocess): exit status 2 and one line on
stderr naming the input, never a traceback."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.timeout(120)


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "mission_service", *args],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def _one_line_exit_2(proc: subprocess.CompletedProcess[str], *names: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for name in names:
        assert name in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def terrain(tmp_path: Path) -> Path:
    path = tmp_path / "flat.npz"
    np.savez(path, elevation=np.zeros((20, 20)), dx=1.0, dy=1.0)
    return path


def _world(tmp_path: Path, block: list[float]) -> Path:
    path = tmp_path / "world.json"
    path.write_text(
        json.dumps({"bounds": {"extents": [0, 19, 0, 19, 0, 10]}, "blocks": [{"extents": block}]})
    )
    return path


@pytest.mark.parametrize(
    "content",
    [b"", b"not a terrain at all", b"PK\x03\x04 truncated zip", bytes(range(256)) * 8],
)
def test_corrupt_terrain_files(tmp_path: Path, content: bytes) -> None:
    for suffix in (".npz", ".npy", ".asc", ".tif"):
        path = tmp_path / f"bad{suffix}"
        path.write_bytes(content)
        proc = _cli("plan", "--terrain", str(path), "--start", "1,1", "--goal", "5,5")
        _one_line_exit_2(proc, path.name)


def test_terrain_with_wrong_array_is_named(tmp_path: Path) -> None:
    path = tmp_path / "wrong.npz"
    np.savez(path, something_else=np.zeros((5, 5)))
    _one_line_exit_2(
        _cli("plan", "--terrain", str(path), "--start", "1,1", "--goal", "3,3"), path.name
    )


@pytest.mark.parametrize(
    ("which", "block"), [("start", [0, 3, 0, 3, 0, 5]), ("goal", [14, 19, 14, 19, 0, 5])]
)
def test_plan_obstacle_over_start_or_goal(
    tmp_path: Path, terrain: Path, which: str, block: list[float]
) -> None:
    world = _world(tmp_path, block)
    proc = _cli(
        "plan",
        "--terrain",
        str(terrain),
        "--start",
        "1,1",
        "--goal",
        "16,16",
        "--obstacles",
        str(world),
    )
    _one_line_exit_2(proc, which)


def _config(tmp_path: Path, terrain: Path, extra: str) -> Path:
    path = tmp_path / "mission.toml"
    path.write_text(
        f'[mission]\nterrain = "{terrain}"\nstart = [1.0, 1.0]\ngoal = [16.0, 16.0]\n{extra}'
    )
    return path


@pytest.mark.parametrize(
    ("which", "block"), [("start", [0, 3, 0, 3, 0, 5]), ("goal", [14, 19, 14, 19, 0, 5])]
)
def test_simulate_obstacle_over_start_or_goal(
    tmp_path: Path, terrain: Path, which: str, block: list[float]
) -> None:
    world = _world(tmp_path, block)
    cfg = _config(tmp_path, terrain, f'obstacles = "{world}"\n')
    _one_line_exit_2(_cli("simulate", "--config", str(cfg)), which)


@pytest.mark.parametrize(
    ("section", "key", "value"),
    [
        ("mpc", "gamma", "-1.0"),
        ("mpc", "horizon", "0"),
        ("vehicle", "hover_thrust", "1.5"),
        ("vehicle", "hover_thrust", "0.0"),
        ("mpc", "dt", '"fast"'),
    ],
)
def test_out_of_range_parameters(
    tmp_path: Path, terrain: Path, section: str, key: str, value: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(f"[{section}]\n{key} = {value}\n")
    _one_line_exit_2(_cli("simulate", "--config", str(path)), f"{section}.{key}")
