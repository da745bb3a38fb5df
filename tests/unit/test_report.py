"""Report figures from a synthetic flight log, input errors, and the closed-loop guidance runs
checked against the analytic behaviour of the VTP and NLGL laws."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from mission_service.adapters.flight_log import FlightLogWriter
from mission_service.cli import main
from mission_service.core.guidance import LoiterOrbit, Nlgl, StraightLine, Vtp
from mission_service.core.guidance_sim import GuidanceSimSettings, simulate_guidance
from mission_service.core.metrics import LOG_COLUMNS, LogRow
from mission_service.errors import InputError
from mission_service.report import load_report_inputs, write_guidance_figures, write_report

DPI = 80
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
HELIX_CENTRE = np.array([25.0, 25.0])
HELIX_RADIUS_M = 10.0
OFFSET_M = 0.3
"""The vehicle flies this far outside the reference helix (radially): the known error."""
ALWAYS = ["fig6_3_path3d.png", "fig6_4_error_jerk.png", "fig6_5_error_acc.png", "clearance.png"]
THREAT_FIGS = ["fig6_6_threat_top.png", "fig6_7_threat_3d.png"]


def _phase(k: int, n: int) -> str:
    if k < n // 10:
        return "takeoff"
    if k < 8 * n // 10:
        return "track"
    return "hold" if k < 9 * n // 10 else "land"


def _helix_rows(n: int = 200, dt: float = 0.1) -> list[LogRow]:
    """A helix reference (one turn, climbing 4 m) flown OFFSET_M radially outside it."""
    rows = []
    for k in range(n):
        t = k * dt
        ang = 2 * math.pi * k / n
        radial = np.array([math.cos(ang), math.sin(ang)])
        ref = np.array([*(HELIX_CENTRE + HELIX_RADIUS_M * radial), 10.0 + 4.0 * k / n])
        pos = ref + OFFSET_M * np.array([*radial, 0.0])
        ref, pos = ref.tolist(), pos.tolist()  # plain floats (the log holds Python floats)
        rows.append(
            LogRow(
                t=t, phase=_phase(k, n), x=pos[0], y=pos[1], z=pos[2],
                vx=0.0, vy=0.0, vz=0.0, ref_x=ref[0], ref_y=ref[1], ref_z=ref[2],
                ax=math.sin(t), ay=math.cos(t), az=0.1, jx=10 * math.cos(t),
                jy=-10 * math.sin(t), jz=0.0, thrust=0.5, roll_rate=0.0, pitch_rate=0.0,
                yaw_rate=0.0, terrain_z=5.0, solve_us=800.0 + 100.0 * (k % 7), floor_z=7.0,
                path_dev_m=OFFSET_M, plan_version=0 if k < n // 2 else 1, fallback=0,
            )
        )  # fmt: skip
    return rows


def _write_log(folder: Path, rows: list[LogRow]) -> Path:
    path = folder / "flight.csv"
    with FlightLogWriter(path) as writer:
        writer.write_all(rows)
    return path


def _summary(terrain: str = "bundled", threats: bool = True) -> dict[str, object]:
    return {
        "plans": [
            {"version": 0, "reason": "initial", "threat_id": None,
             "waypoints": [[15.0, 25.0, 10.0], [35.0, 25.0, 12.0]]},
            {"version": 1, "reason": "threat", "threat_id": "t1",
             "waypoints": [[15.0, 25.0, 10.0], [25.0, 35.0, 11.0], [35.0, 25.0, 12.0]]},
        ],
        "threats": (
            [{"id": "t1", "x": 25.0, "y": 25.0, "radius_m": 4.0, "t_received": 9.5}]
            if threats else []
        ),
        "terrain": terrain,
        "limits": {"jerk_max_m_s3": 35.0},
        "max_error_m": OFFSET_M,
    }  # fmt: skip


def _assert_pngs(paths: list[Path], folder: Path, names: list[str]) -> None:
    assert sorted(p.name for p in paths) == sorted(names)
    for p in paths:
        assert p.parent == folder
        data = p.read_bytes()
        assert data[:8] == PNG_SIGNATURE, p.name
        assert len(data) > 5_000, (p.name, len(data))


def test_full_report_from_helix_log(tmp_path: Path) -> None:
    log = _write_log(tmp_path, _helix_rows())
    (tmp_path / "summary.json").write_text(json.dumps(_summary()), encoding="utf-8")
    out = tmp_path / "report"
    written = write_report(log, out, dpi=DPI)
    _assert_pngs(written, out, ALWAYS + THREAT_FIGS)


def test_a_summary_naming_buildings_adds_fig_5_2(tmp_path: Path) -> None:
    log = _write_log(tmp_path, _helix_rows(n=80))
    world = Path(__file__).resolve().parents[2] / "configs" / "urban_world.json"
    summary = {**_summary(threats=False), "obstacles": str(world)}
    (tmp_path / "summary.json").write_text(json.dumps(summary), encoding="utf-8")
    assert len(load_report_inputs(log).blocks) == 10
    written = write_report(log, tmp_path / "r", dpi=DPI)
    _assert_pngs(written, tmp_path / "r", ["fig5_2_urban3d.png", *ALWAYS])
    # a world file that is not there draws no buildings; a non-path is an input error
    (tmp_path / "summary.json").write_text(
        json.dumps({**summary, "obstacles": str(tmp_path / "gone.json")}), encoding="utf-8"
    )
    assert load_report_inputs(log).blocks == ()
    (tmp_path / "summary.json").write_text(json.dumps({**summary, "obstacles": 3}))
    with pytest.raises(InputError, match="obstacles"):
        load_report_inputs(log)


def test_inputs_carry_the_known_error_and_summary_values(tmp_path: Path) -> None:
    log = _write_log(tmp_path, _helix_rows())
    (tmp_path / "summary.json").write_text(json.dumps(_summary()), encoding="utf-8")
    inputs = load_report_inputs(log)
    np.testing.assert_allclose(inputs.series.error_m, OFFSET_M, rtol=1e-12)
    assert [p.version for p in inputs.plans] == [0, 1]
    assert inputs.plans[1].waypoints_m.shape == (3, 3)
    assert [(t.id, t.radius_m, t.t_received) for t in inputs.threats] == [("t1", 4.0, 9.5)]
    assert inputs.terrain is not None and inputs.terrain.nx == 50
    assert inputs.limits.jerk_max_m_s3 == 35.0
    # absent limits keep Table 3.1 / eq. 3.6 defaults: thrust box with f_max = 2 g
    g = 9.80665
    assert inputs.limits.acc_z_min_m_s2 == pytest.approx(5.0 - g)
    s = inputs.limits.acc_z_max_m_s2
    assert 2 * s * s + (g + s) ** 2 == pytest.approx((2 * g) ** 2)


def test_log_only_report_without_summary(tmp_path: Path) -> None:
    log = _write_log(tmp_path, _helix_rows())
    written = write_report(log, tmp_path / "r", dpi=DPI)
    _assert_pngs(written, tmp_path / "r", ALWAYS)
    inputs = load_report_inputs(log)
    assert inputs.plans == () and inputs.threats == () and inputs.terrain is None
    assert inputs.limits.jerk_max_m_s3 == 70.0


@pytest.mark.parametrize("threats", [True, False])
def test_missing_terrain_file_still_reports(tmp_path: Path, threats: bool) -> None:
    log = _write_log(tmp_path, _helix_rows(n=80))
    summary = _summary(terrain=str(tmp_path / "gone.npz"), threats=threats)
    (tmp_path / "summary.json").write_text(json.dumps(summary), encoding="utf-8")
    assert load_report_inputs(log).terrain is None
    written = write_report(log, tmp_path / "r", dpi=DPI)
    _assert_pngs(written, tmp_path / "r", ALWAYS + (THREAT_FIGS if threats else []))


def _replace_cell(log: Path, column: str, value: str) -> None:
    lines = log.read_text(encoding="utf-8").splitlines()
    cells = lines[3].split(",")
    cells[LOG_COLUMNS.index(column)] = value
    lines[3] = ",".join(cells)
    log.write_text("\n".join(lines) + "\n", encoding="utf-8")


@pytest.mark.parametrize(
    "damage",
    ["not a number", "missing column", "header only", "no file", "bad summary json",
     "bad summary plans"],
)  # fmt: skip
def test_bad_inputs_raise_input_error(tmp_path: Path, damage: str) -> None:
    log = _write_log(tmp_path, _helix_rows(n=20))
    if damage == "not a number":
        _replace_cell(log, "z", "abc")
    elif damage == "missing column":
        text = log.read_text(encoding="utf-8")
        log.write_text(text.replace("solve_us", "solve_ms", 1), encoding="utf-8")
    elif damage == "header only":
        log.write_text(",".join(LOG_COLUMNS) + "\n", encoding="utf-8")
    elif damage == "no file":
        log.unlink()
    elif damage == "bad summary json":
        (tmp_path / "summary.json").write_text("{plans: ", encoding="utf-8")
    else:
        summary = _summary()
        summary["plans"] = [{"version": 0, "waypoints": [[1.0, 2.0]]}]
        (tmp_path / "summary.json").write_text(json.dumps(summary), encoding="utf-8")
    with pytest.raises(InputError):
        write_report(log, tmp_path / "r", dpi=DPI)
    assert not (tmp_path / "r").exists()


def test_cli_report_bad_log_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "flight.csv"
    bad.write_text("t,phase\n0,track\n", encoding="utf-8")
    assert main(["report", str(bad), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "not a flight log" in err and err.count("\n") == 1


LINE = StraightLine(np.array([0.0, 0.0]), np.array([1.0, 0.0]))
SHORT = GuidanceSimSettings(duration_s=16.0)


@pytest.mark.parametrize("law", [Vtp(math.pi / 4), Nlgl(3.0)], ids=["vtp", "nlgl"])
def test_cross_track_on_a_line_converges(law: Vtp | Nlgl) -> None:
    """Both laws make the line y = 0 asymptotically stable (the target lies on the line ahead),
    so from 6 m off at rest the cross-track error must vanish once the transient is over."""
    run = simulate_guidance(law, LINE, (0.0, 6.0), SHORT)
    assert run.fallback_steps == 0
    assert run.cross_track_m[0] == pytest.approx(6.0)
    settled = run.t_s >= 12.0
    assert np.max(np.abs(run.cross_track_m[settled])) < 0.05
    # it also moves along the line at about the commanded speed V = 2 m/s
    dx = np.diff(run.position_m[settled, 0]) / np.diff(run.t_s[settled])
    np.testing.assert_allclose(dx, 2.0, atol=0.05)


@pytest.mark.parametrize("divisor", [6, 3])
def test_vtp_approach_rate_is_v_sin_gamma(divisor: int) -> None:
    """On a line the VTP line of sight meets the path at gamma (d / tan(gamma) ahead), so in the
    approach the vehicle closes at d' = -V sin(gamma): measured between d = 7.5 m and 2.5 m."""
    gamma = math.pi / divisor
    run = simulate_guidance(Vtp(gamma), LINE, (0.0, 10.0), GuidanceSimSettings(duration_s=12.0))
    d = np.abs(run.cross_track_m)
    i1, i2 = int(np.argmax(d < 7.5)), int(np.argmax(d < 2.5))
    rate = (d[i2] - d[i1]) / (run.t_s[i2] - run.t_s[i1])
    assert rate == pytest.approx(-2.0 * math.sin(gamma), rel=0.03)


def test_nlgl_settles_on_the_orbit_radius() -> None:
    """Park's law on a circle: a vehicle on a concentric circle r with the L-circle cutting the
    orbit R sees sin(eta) = (r^2 - R^2 + L^2) / (2 r L), so a = 2 V^2 sin(eta) / L equals the
    needed V^2 / r only at r = R: the orbit itself is the equilibrium (no steady offset)."""
    orbit = LoiterOrbit(np.array([0.0, 0.0]), 10.0)
    run = simulate_guidance(Nlgl(3.0), orbit, (0.0, -15.0), GuidanceSimSettings(duration_s=20.0))
    radius = np.hypot(*run.position_m.T)
    assert np.max(np.abs(radius[run.t_s >= 14.0] - 10.0)) < 0.05


def test_guidance_figures_written(tmp_path: Path) -> None:
    written = write_guidance_figures(
        tmp_path, dpi=DPI, settings=GuidanceSimSettings(duration_s=3.0)
    )
    names = [
        "fig4_2_vtp_line.png", "fig4_3_vtp_circle.png", "fig4_4_nlgl_line.png",
        "fig4_5_nlgl_circle.png", "fig4_6_nlgl_sine.png",
    ]  # fmt: skip
    _assert_pngs(written, tmp_path, names)
