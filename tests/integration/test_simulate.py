"""``simulate`` on the bundled mission: every constraint on every row, against oracles here.

The bounds are recomputed in this file from Table 3.1 and the thrust limit (3.2) (the acceleration
boxes the MPC enforces, not Table 3.1's 20 m/s^2); the corridor is
the horizontal distance from the planned polyline computed here segment by segment; the height
above terrain is the log's own position against scipy's bilinear interpolation of the grid.
"""

from __future__ import annotations

import functools
import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.interpolate import RegularGridInterpolator
from scipy.optimize import brentq

from mission_service.config import Config, load_config
from mission_service.core.metrics import LogRow
from mission_service.mission_setup import load_mission
from mission_service.simulate import Model, OfflineResult, ScriptedThreat, run_offline
from mission_service.types import GRAVITY_M_S2

pytestmark = pytest.mark.slow
CONFIG = Path(__file__).resolve().parents[2] / "configs" / "default.toml"


def _config(**mission: float) -> Config:
    env = {f"MISSION_MISSION__{k.upper()}": str(v) for k, v in mission.items()}
    return load_config(CONFIG, environ=env)


@functools.cache
def _flight(speed_m_s: float, model: Model) -> OfflineResult:
    """One offline flight per speed and model, shared by the tests below."""
    return run_offline(_config(speed_m_s=speed_m_s), model)


def _distance_to_polyline(xy: np.ndarray, poly: np.ndarray) -> float:
    best = math.inf
    for a, b in itertools.pairwise(poly):
        ab = b - a
        u = min(max(float((xy - a) @ ab) / float(ab @ ab), 0.0), 1.0)
        best = min(best, float(np.linalg.norm(xy - a - u * ab)))
    return best


def _thrust_box_m_s2(f_max: float) -> float:
    """The largest ``s`` with the corner ``(s, s, s)`` of the box inside the thrust limit (3.2),
    ``2 s^2 + (g + s)^2 = f_max^2``, found numerically: 7.07 m/s^2 at f_max = 2 g (Table 3.1's
    20 m/s^2 is never reached)."""
    g = GRAVITY_M_S2
    return float(brentq(lambda s: 2 * s * s + (g + s) ** 2 - f_max**2, 0.0, f_max))


def _tracked(rows: list[LogRow]) -> list[LogRow]:
    return [r for r in rows if r.phase in ("track", "hold")]


def _check_every_row(result: OfflineResult, cfg: Config) -> None:
    rows = result.rows
    terrain = load_mission(cfg).terrain
    g, f_max = GRAVITY_M_S2, GRAVITY_M_S2 / cfg.vehicle.hover_thrust
    box = _thrust_box_m_s2(f_max)
    for r in rows:
        assert max(abs(r.jx), abs(r.jy), abs(r.jz)) <= 70.0 + 1e-6  # (3.4)
        assert max(abs(r.ax), abs(r.ay)) <= box + 1e-6  # (3.6), the box the MPC enforces
        assert 5.0 - g - 1e-6 <= r.az <= box + 1e-6  # f_min - g (3.6)
        thrust = math.sqrt(r.ax**2 + r.ay**2 + (r.az + g) ** 2)
        assert 5.0 - 1e-6 <= thrust <= f_max + 1e-6  # (3.2)
        assert 0.0 <= r.thrust <= 1.0
        assert r.z >= float(terrain.height_at(r.x, r.y)) + cfg.mission.clearance_m - 0.1  # (3.7)
        assert math.isfinite(r.solve_us)
    poly = result.path.waypoints_m[:, :2]
    deviation = max(_distance_to_polyline(np.array([r.x, r.y]), poly) for r in _tracked(rows))
    assert deviation <= 0.5, f"flown track {deviation:.3f} m from the planned path"
    first, last = rows[0], rows[-1]
    assert math.hypot(first.vx, first.vy) < 1e-9 and abs(first.vz) < 1e-9
    assert math.dist((first.x, first.y), poly[0]) < 0.35
    assert math.dist((last.x, last.y), poly[-1]) < 0.35
    assert math.sqrt(last.vx**2 + last.vy**2 + last.vz**2) < 0.05
    assert last.phase == "hold"


def _errors(rows: list[LogRow]) -> tuple[float, float]:
    e = np.array([math.dist((r.x, r.y, r.z), (r.ref_x, r.ref_y, r.ref_z)) for r in _tracked(rows)])
    return float(e.max()), float(np.sqrt(np.mean(e**2)))


def test_ideal_model_at_2_m_s_tracks_within_a_tenth_of_a_metre() -> None:
    cfg = _config(speed_m_s=2.0)
    result = _flight(2.0, "ideal")
    _check_every_row(result, cfg)
    max_err, rms = _errors(result.rows)
    assert max_err <= 0.10 and rms <= 0.04, (max_err, rms)
    assert result.summary["reached_goal"] is True
    assert result.summary["constraint_violations"] == 0


def test_ideal_model_at_5_m_s() -> None:
    cfg = _config(speed_m_s=5.0)
    result = _flight(5.0, "ideal")
    _check_every_row(result, cfg)
    max_err, _ = _errors(result.rows)
    assert max_err <= 0.25, max_err
    speeds = [math.hypot(r.vx, r.vy) for r in result.rows]
    assert max(speeds) > 2.5  # it really flies faster than the 2 m/s mission


@pytest.mark.parametrize(
    ("speed_m_s", "speed_share", "height_above_clearance_m"), [(2.0, 0.8, 1.5), (5.0, 0.7, 4.0)]
)
def test_ideal_model_flies_the_asked_speed_low_over_the_terrain(
    speed_m_s: float, speed_share: float, height_above_clearance_m: float
) -> None:
    cfg = _config(speed_m_s=speed_m_s)
    result = _flight(speed_m_s, "ideal")
    terrain = load_mission(cfg).terrain
    xs = terrain.origin_x_m + terrain.dx_m * np.arange(terrain.nx)
    ys = terrain.origin_y_m + terrain.dy_m * np.arange(terrain.ny)
    bilinear = RegularGridInterpolator((ys, xs), terrain.heights_m, method="linear")
    track = [r for r in result.rows if r.phase == "track"]
    speed = np.median([math.sqrt(r.vx**2 + r.vy**2 + r.vz**2) for r in track])
    above = np.array([r.z for r in track]) - bilinear(np.array([[r.y, r.x] for r in track]))
    assert speed >= speed_share * speed_m_s, speed
    assert above.mean() <= cfg.mission.clearance_m + height_above_clearance_m, above.mean()
    assert result.summary["max_path_deviation_m"] <= 0.5
    assert result.summary["constraint_violations"] == 0


def test_a_replan_around_a_threat_on_the_path_keeps_the_speed_being_flown() -> None:
    cfg = _config(speed_m_s=2.0)
    # a 3 m disk on the planned path (25, 30), reported 4 s into the track phase
    result = run_offline(cfg, "ideal", threats=(ScriptedThreat(25.0, 30.0, 3.0, 4.0),))
    # (the deviation is from the plan in force at each row: the summary's, not the last path's)
    assert result.summary["max_path_deviation_m"] <= 0.5
    assert result.summary["constraint_violations"] == 0
    assert result.summary["reached_goal"] is True
    rows = result.rows
    switches = [k for k in range(1, len(rows)) if rows[k].plan_version != rows[k - 1].plan_version]
    k = switches[-1]
    assert rows[k].plan_version >= 1 and rows[k].t > rows[0].t + 4.0  # the replan took over
    t = np.array([r.t for r in rows])
    speed = np.array([math.sqrt(r.vx**2 + r.vy**2 + r.vz**2) for r in rows])
    before = speed[(t > t[k] - 0.5) & (t <= t[k])].mean()
    after = speed[(t > t[k]) & (t <= t[k] + 2.0)]
    assert before >= 0.9 * 2.0  # cruising when the replan switched in
    assert after.min() >= 0.9 * before, (before, after.min())  # and cruising on after it
    track = speed[np.array([r.phase == "track" for r in rows])]
    assert np.median(track) >= 0.8 * 2.0
    clear = _flight(2.0, "ideal")
    clear_track_s = sum(r.phase == "track" for r in clear.rows)
    assert sum(r.phase == "track" for r in rows) <= 1.1 * clear_track_s  # the detour costs little


def test_rigid_model_with_the_stub_physics_and_frame_conversion() -> None:
    cfg = _config(speed_m_s=2.0)
    result = _flight(2.0, "rigid")
    _check_every_row(result, cfg)
    max_err, _ = _errors(result.rows)
    assert max_err <= 0.4, max_err
    terrain = load_mission(cfg).terrain
    assert min(r.z - float(terrain.height_at(r.x, r.y)) for r in result.rows) > 0.0


def test_the_thesis_threat_of_10_m_is_kept_after_the_replan_and_the_run_repeats_exactly() -> None:
    """Figs. 6.6/6.7 offline (section 6.4): a 10 m threat at 60 % of the planned path, reported
    9.9 s into the track (where the demo reports it); the flown track keeps 10 m from its
    centre once the replan flies, and a second run gives the same rows."""
    cfg = _config(speed_m_s=2.0)
    threat = ScriptedThreat(25.5, 32.5, 10.0, 9.9)
    first = run_offline(cfg, "ideal", threats=(threat,))
    again = run_offline(cfg, "ideal", threats=(threat,))
    flown = (
        "t",
        "phase",
        "x",
        "y",
        "z",
        "ref_x",
        "ref_y",
        "ref_z",
        "jx",
        "jy",
        "jz",
        "plan_version",
    )

    def state(result: OfflineResult) -> list[tuple[object, ...]]:
        return [tuple(getattr(r, n) for n in flown) for r in result.rows]

    assert state(first) == state(again)  # (solve_us, the wall-clock step time, differs)
    rows = first.rows
    assert first.summary["reached_goal"] is True and first.summary["constraint_violations"] == 0
    k = next(i for i, r in enumerate(rows) if r.plan_version >= 2)
    gap = min(math.hypot(r.x - threat.x_m, r.y - threat.y_m) for r in rows[k:])
    assert threat.radius_m <= gap <= threat.radius_m + 2.0  # kept, and the detour is close
    # (from the plan in force at each row)
    assert first.summary["max_path_deviation_m"] <= 0.5
