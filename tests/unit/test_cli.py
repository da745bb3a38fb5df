"""The command line: plan documents checked against the terrain, networkx and geometry; bad
input exits 2 with one line on stderr; terrain generation; one run of the real console script."""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import networkx as nx
import numpy as np
import pytest

from mission_service.adapters.terrain_files import BUNDLED_TERRAIN, load_terrain
from mission_service.adapters.world_files import load_world
from mission_service.cli import main
from mission_service.core.terrain import Terrain
from mission_service.types import Block

REPO = Path(__file__).resolve().parents[2]
URBAN = REPO / "configs" / "urban_world.json"
TERRAIN = str(BUNDLED_TERRAIN)
# Eight overlapping disks of radius 2 on a circle of radius 3 around (25, 25): they close a
# ring (covered from 1.14 m to 4.40 m off the centre) that no 8-neighbour edge can jump, and
# leave the goal node itself free.
RING = [
    f"{25 + 3 * math.cos(k * math.pi / 4):.6f},{25 + 3 * math.sin(k * math.pi / 4):.6f},2"
    for k in range(8)
]


@pytest.fixture(scope="module")
def terrain() -> Terrain:
    return load_terrain(BUNDLED_TERRAIN)


def _plan(capsys: pytest.CaptureFixture[str], *args: str) -> dict[str, Any]:
    assert main(["plan", *args, "--json", "-"]) == 0
    doc: dict[str, Any] = json.loads(capsys.readouterr().out)
    return doc


def _edge_cost(t: Terrain, a: tuple[int, int], b: tuple[int, int], alpha: float) -> float:
    """C_ij = |n_i - n_j| (1 + alpha (h_i + h_j) / 2), straight from INTERFACE.md / eq. 6.3."""
    h = t.heights_m
    za, zb = float(h[a[1], a[0]]), float(h[b[1], b[0]])
    d = math.sqrt(((a[0] - b[0]) * t.dx_m) ** 2 + ((a[1] - b[1]) * t.dy_m) ** 2 + (za - zb) ** 2)
    hmin = t.min_height_m
    return d * (1 + alpha * ((za - hmin) + (zb - hmin)) / 2)


def _path_cost(t: Terrain, nodes: list[list[int]], alpha: float) -> float:
    return sum(
        _edge_cost(t, (a[0], a[1]), (b[0], b[1]), alpha) for a, b in itertools.pairwise(nodes)
    )


def _nx_optimum(t: Terrain, start: tuple[int, int], goal: tuple[int, int], alpha: float) -> float:
    g = nx.Graph()
    for iy in range(t.ny):
        for ix in range(t.nx):
            for ddx, ddy in ((1, 0), (0, 1), (1, 1), (1, -1)):
                jx, jy = ix + ddx, iy + ddy
                if 0 <= jx < t.nx and 0 <= jy < t.ny:
                    g.add_edge((ix, iy), (jx, jy), weight=_edge_cost(t, (ix, iy), (jx, jy), alpha))
    return float(nx.dijkstra_path_length(g, start, goal))


def test_plan_document_matches_terrain_and_networkx(
    capsys: pytest.CaptureFixture[str], terrain: Terrain
) -> None:
    doc = _plan(capsys, "--terrain", TERRAIN, "--start", "5.2,4.9", "--goal", "44.6,45.4")
    assert doc["planner"] == "grid" and doc["alpha"] == 2.0
    assert doc["plan_ms"] > 0
    nodes = doc["nodes"]
    assert nodes[0] == [5, 5] and nodes[-1] == [45, 45]  # snapped to the nearest cell centres
    steps = np.abs(np.diff(np.array(nodes), axis=0))
    assert steps.max() == 1 and (steps.sum(axis=1) >= 1).all()  # 8-neighbour moves
    wp = np.array(doc["waypoints"])
    assert wp.shape == (len(nodes), 3)
    np.testing.assert_allclose(wp[:, 0], [n[0] * terrain.dx_m for n in nodes])
    np.testing.assert_allclose(wp[:, 1], [n[1] * terrain.dy_m for n in nodes])
    np.testing.assert_allclose(wp[:, 2], terrain.height_at(wp[:, 0], wp[:, 1]) + 2.0, atol=1e-9)
    assert doc["cost"] == pytest.approx(_path_cost(terrain, nodes, 2.0), rel=1e-9)
    ground = np.column_stack([wp[:, :2], wp[:, 2] - 2.0])
    length = float(np.linalg.norm(np.diff(ground, axis=0), axis=1).sum())
    assert doc["length_m"] == pytest.approx(length, rel=1e-9)
    assert doc["cost"] == pytest.approx(_nx_optimum(terrain, (5, 5), (45, 45), 2.0), rel=1e-9)


def test_clearance_flag_lifts_the_waypoints(
    capsys: pytest.CaptureFixture[str], terrain: Terrain
) -> None:
    doc = _plan(
        capsys, "--terrain", TERRAIN, "--start", "5,5", "--goal", "30,12", "--clearance-m", "7.5"
    )
    wp = np.array(doc["waypoints"])
    np.testing.assert_allclose(wp[:, 2], terrain.height_at(wp[:, 0], wp[:, 1]) + 7.5, atol=1e-9)


def test_alpha_list_writes_alternatives_and_png(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, terrain: Terrain
) -> None:
    png = tmp_path / "plans.png"
    out = tmp_path / "plan.json"
    args = ["--terrain", TERRAIN, "--start", "5,5", "--goal", "45,45", "--alpha", "0,0.2,2"]
    assert main(["plan", *args, "--png", str(png), "--json", str(out)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    doc = json.loads(out.read_text(encoding="utf-8"))
    plans = [doc, *doc["alternatives"]]
    assert [p["alpha"] for p in plans] == [0.0, 0.2, 2.0]
    # alpha = 0 minimises the 3-D length; each plan is optimal for its own alpha.
    assert all(plans[0]["length_m"] <= p["length_m"] + 1e-9 for p in plans)
    for p in plans:
        own = _path_cost(terrain, p["nodes"], p["alpha"])
        assert p["cost"] == pytest.approx(own, rel=1e-9)
        for q in plans:
            assert own <= _path_cost(terrain, q["nodes"], p["alpha"]) + 1e-9


def test_json_output_path(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    base = ["plan", "--terrain", TERRAIN, "--start", "5,5", "--goal", "9,9", "--json"]
    nested = tmp_path / "a" / "b" / "plan.json"
    assert main([*base, str(nested)]) == 0
    assert json.loads(nested.read_text(encoding="utf-8"))["nodes"][-1] == [9, 9]
    blocker = tmp_path / "file"
    blocker.write_text("", encoding="utf-8")
    _bad(capsys, [*base, str(blocker / "plan.json")], "--json")


def test_no_fly_zone_removes_nodes(capsys: pytest.CaptureFixture[str], terrain: Terrain) -> None:
    base_args = ["--terrain", TERRAIN, "--start", "5,5", "--goal", "45,45"]
    free = _plan(capsys, *base_args)
    cx, cy = free["nodes"][len(free["nodes"]) // 2]  # a zone on the free path's middle
    zone = f"{cx},{cy},5"
    avoid = _plan(capsys, *base_args, "--no-fly", zone)
    xy = np.array(avoid["waypoints"])[:, :2]
    assert np.hypot(xy[:, 0] - cx, xy[:, 1] - cy).min() >= 5.0
    assert avoid["cost"] > free["cost"]
    # It is the optimum of the graph without those nodes.
    assert avoid["cost"] == pytest.approx(_path_cost(terrain, avoid["nodes"], 2.0), rel=1e-9)


def _segment_enters(a: np.ndarray, b: np.ndarray, blk: Block, samples: int = 2000) -> bool:
    """Dense samples strictly inside a block (1 mm margin: touching a face is allowed)."""
    s = np.linspace(0.0, 1.0, samples)[:, None]
    p = a + s * (b - a)
    eps = 1e-3
    inside = (
        (p[:, 0] > blk.xmin_m + eps)
        & (p[:, 0] < blk.xmax_m - eps)
        & (p[:, 1] > blk.ymin_m + eps)
        & (p[:, 1] < blk.ymax_m - eps)
        & (p[:, 2] < blk.zmax_m - eps)
    )
    return bool(inside.any())


def test_visibility_planner_in_the_urban_world(capsys: pytest.CaptureFixture[str]) -> None:
    blocks = load_world(URBAN).blocks
    start, goal = np.array([1.0, 1.0, 0.0]), np.array([38.0, 38.0, 0.0])
    assert any(_segment_enters(start, goal, b) for b in blocks)  # the straight line is blocked
    doc = _plan(
        capsys, "--planner", "visibility", "--obstacles", str(URBAN), "--start", "1,1",
        "--goal", "38,38,0", "--alpha", "0", "--clearance-m", "0",
    )  # fmt: skip
    assert doc["planner"] == "visibility" and "nodes" not in doc
    wp = np.array(doc["waypoints"])
    np.testing.assert_allclose(wp[0], start)
    np.testing.assert_allclose(wp[-1], goal)
    for a, b in itertools.pairwise(wp):
        assert not any(_segment_enters(a, b, blk) for blk in blocks)
    length = float(np.linalg.norm(np.diff(wp, axis=0), axis=1).sum())
    assert doc["length_m"] == pytest.approx(length, rel=1e-9)
    assert doc["cost"] == pytest.approx(length, rel=1e-9)  # alpha = 0: cost is the length
    assert length > float(np.linalg.norm(goal - start))


def _disk_distance(a: np.ndarray, b: np.ndarray, centre: np.ndarray) -> float:
    """Least horizontal distance of the segment to the centre, on 4001 samples."""
    t = np.linspace(0.0, 1.0, 4001)[:, None]
    return float(np.hypot(*(a[:2] + t * (b[:2] - a[:2]) - centre).T).min())


def test_visibility_plan_honours_zones_and_clearance(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    blocks = load_world(URBAN).blocks
    common = ["--planner", "visibility", "--obstacles", str(URBAN), "--start", "2,2",
              "--goal", "38,2", "--alpha", "2"]  # fmt: skip
    free = np.array(_plan(capsys, *common, "--clearance-m", "0")["waypoints"])
    centre = np.array([20.0, 2.0])  # on the straight way along the south edge
    assert min(_disk_distance(a, b, centre) for a, b in itertools.pairwise(free)) < 6.0
    png = tmp_path / "fig5_1.png"
    doc = _plan(capsys, *common, "--clearance-m", "1.5", "--no-fly", "20,2,6", "--png", str(png))
    wp = np.array(doc["waypoints"])
    assert min(_disk_distance(a, b, centre) for a, b in itertools.pairwise(wp)) >= 6.0
    assert np.all(wp[[0, -1], 2] == 1.5)  # start and goal raised by the clearance
    t = np.linspace(0.0, 1.0, 2001)[:, None]
    points = np.concatenate([a + t * (b - a) for a, b in itertools.pairwise(wp)])
    for blk in blocks:
        gap = np.maximum.reduce([blk.xmin_m - points[:, 0], points[:, 0] - blk.xmax_m,
                                 blk.ymin_m - points[:, 1], points[:, 1] - blk.ymax_m])  # fmt: skip
        assert np.all((gap >= 1.5 - 1e-9) | (points[:, 2] >= blk.zmax_m + 1.5 - 1e-9))
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    _bad(capsys, ["plan", *common, "--no-fly", "38,2,3"], "goal", "no-fly")
    _bad(capsys, ["plan", *common, "--goal", "60,2"], "goal", "bounds")
    _bad(capsys, ["plan", *common, "--clearance-m", "-1"], "--clearance-m")


def test_simulate_threats_are_parsed_and_passed_on(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import mission_service.simulate as simulate

    seen: list[Any] = []

    def fake(cfg: Any, model: str, threats: tuple[Any, ...] = ()) -> Any:
        seen.append(threats)
        raise SystemExit(0)

    monkeypatch.setattr(simulate, "run_offline", fake)
    config = str(REPO / "configs" / "urban.toml")
    with pytest.raises(SystemExit):
        main(["simulate", "--config", config, "--threat", "12,30,10@4", "--threat", "1,2.5,3@0"])
    assert seen == [
        (
            simulate.ScriptedThreat(12.0, 30.0, 10.0, 4.0),
            simulate.ScriptedThreat(1.0, 2.5, 3.0, 0.0),
        )
    ]
    for bad, needle in (("12,30@4", "expected 3..3"), ("12,30,10", "X,Y,R@T"),
                        ("12,30,0@4", "radius"), ("12,30,5@-1", "time"), ("a,b,c@1", "numbers"),
                        ("1,2,3@inf", "non-finite")):  # fmt: skip
        _bad(capsys, ["simulate", "--config", config, "--threat", bad], "--threat", needle)


def test_report_draws_the_chapter_4_figures_only_when_asked(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import mission_service.report as report

    calls: list[tuple[str, Path]] = []
    monkeypatch.setattr(report, "write_report", lambda log, out: calls.append(("log", out)) or [])
    monkeypatch.setattr(
        report, "write_guidance_figures", lambda out: calls.append(("4", out)) or []
    )
    log, out = str(tmp_path / "flight.csv"), tmp_path / "r"
    for argv, expected in (
        ([log], [("log", out)]),
        ([log, "--skip-guidance"], [("log", out)]),  # accepted: the default
        ([log, "--guidance"], [("log", out), ("4", out)]),
        (["--guidance"], [("4", out)]),
    ):
        calls.clear()
        assert main(["report", *argv, "--out", str(out)]) == 0
        assert calls == expected, argv
    _bad(capsys, ["report", "--out", str(out)], "report", "--guidance")


def _bad(capsys: pytest.CaptureFixture[str], argv: list[str], *needles: str) -> None:
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert "Traceback" not in captured.err
    for needle in needles:
        assert needle in lines[0]


def test_not_a_terrain_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    fake = tmp_path / "fake.npz"
    fake.write_text("these are not heights\n", encoding="utf-8")
    _bad(capsys, ["plan", "--terrain", str(fake), "--start", "1,1", "--goal", "2,2"], "fake.npz")
    readme = REPO / "README.md"
    _bad(capsys, ["plan", "--terrain", str(readme), "--start", "1,1", "--goal", "2,2"], "README")
    absent = tmp_path / "absent.npz"
    _bad(capsys, ["plan", "--terrain", str(absent), "--start", "1,1", "--goal", "2,2"], "absent")


def test_start_outside_the_terrain(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["plan", "--terrain", TERRAIN, "--start", "60,5", "--goal", "45,45"]
    _bad(capsys, argv, "start", "outside")


def test_goal_that_no_path_reaches(capsys: pytest.CaptureFixture[str]) -> None:
    ring = [a for z in RING for a in ("--no-fly", z)]
    argv = ["plan", "--terrain", TERRAIN, "--start", "5,5", "--goal", "25,25", *ring]
    _bad(capsys, argv, "no path")
    inside = ["plan", "--terrain", TERRAIN, "--start", "5,5", "--goal", "25,25"]
    _bad(capsys, [*inside, "--no-fly", "25,25,3"], "goal", "no-fly")


@pytest.mark.parametrize(
    ("flag", "value"),
    [("--start", "5;5"), ("--start", "5"), ("--goal", "1,2,3"), ("--start", "nan,1")],
)
def test_malformed_point(capsys: pytest.CaptureFixture[str], flag: str, value: str) -> None:
    args = {"--start": "5,5", "--goal": "45,45", flag: value}
    argv = ["plan", "--terrain", TERRAIN, "--start", args["--start"], "--goal", args["--goal"]]
    _bad(capsys, argv, flag)


def test_usage_error_exits_2_on_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["plan", "--terrain", TERRAIN, "--start", "5,5"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "--goal" in err[0]


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        ('[mission]\nspeed_m_s = "fast"\n', "mission.speed_m_s"),
        ("[mpc]\nhorizon = 2.5\n", "mpc.horizon"),
        ("[mission]\nwarp = 9\n", "mission.warp"),
        ("\x00\xff\xfe binary", "c.toml"),
    ],
)
def test_simulate_config_of_the_wrong_type(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, content: str, needle: str
) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_bytes(content.encode("latin-1"))
    out = tmp_path / "out"
    argv = ["simulate", "--config", str(cfg), "--log", str(out / "f.csv")]
    _bad(capsys, [*argv, "--summary", str(out / "s.json")], needle)
    assert not out.exists()


def test_terrain_generate_round_trip(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    paths = [tmp_path / "a" / "t1.npz", tmp_path / "t2.npz", tmp_path / "t3.npz"]
    for path, seed in zip(paths, ("11", "11", "12"), strict=True):
        argv = ["terrain", "generate", "--size", "33", "--seed", seed, "--out", str(path)]
        assert main([*argv, "--cell-m", "2.5", "--relief-m", "8"]) == 0
    capsys.readouterr()
    t1, t2, t3 = (load_terrain(p) for p in paths)
    assert (t1.nx, t1.ny) == (33, 33)
    assert (t1.dx_m, t1.dy_m) == (2.5, 2.5)
    assert t1.min_height_m == pytest.approx(0.0, abs=1e-12)
    assert t1.max_height_m == pytest.approx(8.0)
    np.testing.assert_array_equal(t1.heights_m, t2.heights_m)
    assert not np.array_equal(t1.heights_m, t3.heights_m)


def test_terrain_generate_bad_output(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    out = tmp_path / "new_dir" / "t.png"
    _bad(capsys, ["terrain", "generate", "--size", "8", "--out", str(out)], ".npz")
    assert not out.parent.exists()
    for size in ("1", "100000"):
        argv = ["terrain", "generate", "--size", size, "--out", str(tmp_path / "t.npz")]
        _bad(capsys, argv, "--size")


def test_console_script_exit_code_and_stderr(tmp_path: Path) -> None:
    """The installed entry point, in a real process: exit 2, one line, no traceback."""
    script = Path(sys.executable).parent / "mission-service"
    fake = tmp_path / "fake.npz"
    fake.write_text("not a terrain", encoding="utf-8")
    proc = subprocess.run(
        [str(script), "plan", "--terrain", str(fake), "--start", "1,1", "--goal", "2,2"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2
    assert proc.stdout == ""
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and "fake.npz" in lines[0] and "Traceback" not in proc.stderr
