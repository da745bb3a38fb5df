"""Bad files and parameters through the CLI: exit status 2 and one line on stderr naming the
input, never a traceback (the table runs ``cli.main`` in-process, where a traceback is an
exception that fails the test; one case runs the console script as a real process); and the
world loader fuzzed in-process (an input error or a world of finite blocks, never another
exception)."""

from __future__ import annotations

import contextlib
import io
import json
import math
import subprocess
import sys
import tempfile
from dataclasses import astuple
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mission_service import cli
from mission_service.adapters.world_files import MAX_BLOCKS, MAX_WORLD_BYTES, load_world
from mission_service.errors import InputError

pytestmark = pytest.mark.timeout(120)


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    """``mission-service ARGS`` in this process: its exit status, stdout and stderr."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli.main(list(args))
        except SystemExit as exit_:  # argparse's own errors
            code = int(exit_.code or 0)
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())


def test_the_console_script_says_one_line_and_exits_2(tmp_path: Path) -> None:
    """The real process: no warning, log line or traceback beside the one line."""
    path = tmp_path / "bad.toml"
    path.write_text("[mpc]\nhorizon = 0\n")
    proc = subprocess.run(
        [sys.executable, "-m", "mission_service", "simulate", "--config", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    _one_line_exit_2(proc, "mpc.horizon", "bad.toml")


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
        ("mission", "yaw_deg", "nan"),
        ("mavlink", "link_loss_s", "inf"),
        ("mpc", "gamma", "inf"),
        ("zenoh", "prefix", '"fleet//x"'),
    ],
)
def test_out_of_range_parameters(
    tmp_path: Path, terrain: Path, section: str, key: str, value: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(f"[{section}]\n{key} = {value}\n")
    _one_line_exit_2(_cli("simulate", "--config", str(path)), f"{section}.{key}")
    _one_line_exit_2(
        _cli("threat", "add", "t1", "1", "1", "--config", str(path)), f"{section}.{key}"
    )


@pytest.mark.parametrize(
    "text",
    [
        "[mission]\nstart = " + "[" * 50_000 + "]" * 50_000,
        "[mpc]\nhorizon = 1" + "0" * 5000,
    ],
    ids=["nested", "huge-integer"],
)
def test_deep_or_huge_toml_exits_2(tmp_path: Path, text: str) -> None:
    path = tmp_path / "deep.toml"
    path.write_text(text)
    _one_line_exit_2(_cli("simulate", "--config", str(path)), "deep.toml", "not valid TOML")


@pytest.mark.parametrize(
    ("text", "what"),
    [
        ('{"bounds": {"extents": ' + "[" * 50_000 + "]" * 50_000 + "}}", "nested too deeply"),
        ('{"bounds": {"extents": [1' + "0" * 5000 + ", 2, 0, 1, 0, 1]}}", "not valid JSON"),
        ('{"bounds": {"extents": [1' + "0" * 400 + ", 2, 0, 1, 0, 1]}}", "finite"),
        ('{"bounds": {"extents": [NaN, 2, 0, 1, 0, 1]}}', "not valid JSON"),
        ('{"bounds": {"extents": [0, 1e999, 0, 1, 0, 1]}}', "finite"),
    ],
    ids=["nested", "too-many-digits", "beyond-double", "nan", "overflowing-float"],
)
def test_deep_or_huge_world_json_exits_2(
    tmp_path: Path, terrain: Path, text: str, what: str
) -> None:
    world = tmp_path / "world.json"
    world.write_text(text)
    proc = _cli("plan", "--terrain", str(terrain), "--start", "1,1", "--goal", "5,5",
                "--obstacles", str(world))  # fmt: skip
    _one_line_exit_2(proc, "world.json", what)


# --- the world loader, fuzzed in-process ----------------------------------------------------------

json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.floats()
    | st.integers(-(10**400), 10**400)
    | st.text(max_size=8),
    lambda kids: (
        st.lists(kids, max_size=6) | st.dictionaries(st.text(max_size=8), kids, max_size=4)
    ),
    max_leaves=30,
)
numbers = st.floats() | st.integers(-(10**400), 10**400) | st.sampled_from([0, 1, 19, -5])
ordered = st.lists(st.floats(-1e3, 1e3) | st.integers(-1000, 1000), min_size=6, max_size=6).map(
    lambda v: sorted(v[0:2]) + sorted(v[2:4]) + sorted(v[4:6])
)  # mostly valid extents: xmin <= xmax, ... (equal ones are refused)
extents = ordered | st.lists(numbers | json_values, min_size=0, max_size=8)
worlds = st.fixed_dictionaries(
    {},
    optional={
        "bounds": st.fixed_dictionaries({}, optional={"extents": extents, "color": json_values})
        | json_values,
        "blocks": st.lists(st.fixed_dictionaries({"extents": extents}) | json_values, max_size=5)
        | json_values,
    },
)
WORLD_DIR = Path(tempfile.mkdtemp(prefix="world-fuzz-"))


def _world_or_input_error(content: bytes) -> None:
    path = WORLD_DIR / "w.json"
    path.write_bytes(content)
    try:
        world = load_world(path)
    except InputError as err:
        assert "\n" not in str(err).strip()
        return
    assert all(math.isfinite(v) for b in (world.bounds, *world.blocks) for v in astuple(b))


@given(worlds)
@settings(max_examples=400, deadline=None)
def test_fuzzed_worlds_load_or_are_input_errors(world: dict[str, Any]) -> None:
    _world_or_input_error(json.dumps(world).encode())  # NaN and Infinity go out as such


@given(st.binary(max_size=300) | st.text(max_size=300).map(str.encode))
@settings(max_examples=300, deadline=None)
def test_any_bytes_as_a_world_load_or_are_input_errors(content: bytes) -> None:
    _world_or_input_error(content)


def test_oversized_worlds_are_refused(tmp_path: Path) -> None:
    many = tmp_path / "many.json"
    block = {"extents": [0, 1, 0, 1, 0, 1]}
    many.write_text(json.dumps({"bounds": block, "blocks": [block] * (MAX_BLOCKS + 1)}))
    with pytest.raises(InputError, match=f"at most {MAX_BLOCKS}"):
        load_world(many)
    huge = tmp_path / "huge.json"
    huge.write_text(" " * (MAX_WORLD_BYTES + 1))
    with pytest.raises(InputError, match="larger than"):
        load_world(huge)
