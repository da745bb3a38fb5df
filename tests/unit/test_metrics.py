"""Mission summary on hand-built flight-log rows: errors, violations, goal, threat distance."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from mission_service.core.metrics import (
    CLEARANCE_TOLERANCE_M,
    Limits,
    LogRow,
    ReplanRecord,
    ThreatRecord,
    count_violations,
    summarize,
)

LIMITS = Limits(
    jerk_max_m_s3=70.0,
    acc_xy_max_m_s2=20.0,
    acc_z_min_m_s2=5.0 - 9.80665,
    acc_z_max_m_s2=9.80665,
    clearance_m=2.0,
)
GOAL = (45.0, 45.0, 12.0)


def _row(t: float, phase: str = "track", **kw: float) -> LogRow:
    """A benign row: on its reference, 3 m above a 10 m terrain, commands well inside bounds."""
    base = {
        "x": 0.0,
        "y": 0.0,
        "z": 13.0,
        "vx": 0.0,
        "vy": 0.0,
        "vz": 0.0,
        "ref_x": 0.0,
        "ref_y": 0.0,
        "ref_z": 13.0,
        "ax": 1.0,
        "ay": -1.0,
        "az": 0.5,
        "jx": 5.0,
        "jy": -5.0,
        "jz": 1.0,
        "thrust": 0.5,
        "roll_rate": 0.0,
        "pitch_rate": 0.0,
        "yaw_rate": 0.0,
        "terrain_z": 10.0,
        "solve_us": 1000.0,
        "floor_z": 12.0,
        "path_dev_m": 0.0,
    }
    base.update(kw)
    return LogRow(t=t, phase=phase, plan_version=1, fallback=0, **base)


def test_benign_rows_have_no_violation() -> None:
    rows = [_row(0.0), _row(0.1, "hold"), _row(0.2, "takeoff"), _row(0.3, "land")]
    assert count_violations(rows, LIMITS) == {"jerk": 0, "acceleration": 0, "terrain_floor": 0}


def test_errors_over_tracked_rows_only() -> None:
    rows = [
        _row(0.0, "takeoff", x=100.0),  # huge error, but not tracked
        _row(1.0, "track", x=3.0, y=4.0),  # |e| = 5
        _row(2.0, "hold", z=14.0),  # |e| = 1
        _row(3.0, "land", ref_z=0.0),  # not tracked
    ]
    s = summarize(rows, LIMITS, goal_xyz_m=GOAL)
    assert s["max_error_m"] == pytest.approx(5.0)
    assert s["rms_error_m"] == pytest.approx(math.sqrt((25.0 + 1.0) / 2.0))
    assert s["min_clearance_m"] == pytest.approx(3.0)
    assert s["rows"] == 4
    assert s["duration_s"] == pytest.approx(3.0)


def test_violations_counted_per_kind() -> None:
    rows = [
        _row(0.0, jx=70.0),  # on the bound: fine
        _row(0.1, jy=-70.5),  # jerk
        _row(0.2, jz=71.0, ax=21.0),  # jerk and acceleration
        _row(0.3, ay=-20.5),  # horizontal acceleration
        _row(0.4, az=9.9),  # above f_max - g
        _row(0.5, az=-4.9),  # below f_min - g (= -4.80665)
        _row(0.6, az=-4.8),  # inside
        _row(0.7, "track", z=10.0 + 2.0 - 0.9 * CLEARANCE_TOLERANCE_M),  # within tolerance
        _row(0.8, "track", z=10.0 + 2.0 - 1.1 * CLEARANCE_TOLERANCE_M),  # floor
        _row(0.9, "hold", z=11.0),  # floor
        _row(1.0, "takeoff", z=10.0),  # below the floor but not tracking: not counted
        _row(1.1, "land", z=10.0),  # idem
    ]
    v = count_violations(rows, LIMITS)
    assert v == {"jerk": 2, "acceleration": 4, "terrain_floor": 2}
    s = summarize(rows, LIMITS, goal_xyz_m=GOAL)
    assert s["constraint_violations"] == 8
    assert s["violations_by_kind"] == v


def test_reached_goal_uses_tracked_rows_and_tolerance() -> None:
    near = _row(5.0, "hold", x=45.3, y=45.0, z=12.4, ref_x=45.3, ref_z=12.4)  # 0.5 m away
    far = _row(5.0, "hold", x=45.4, y=45.0, z=12.4, ref_x=45.4, ref_z=12.4)  # 0.566 m away
    landed_at_goal = _row(6.0, "land", x=45.0, y=45.0, z=12.0)
    assert summarize([_row(0.0), near], LIMITS, goal_xyz_m=GOAL)["reached_goal"] is True
    s = summarize([_row(0.0), far, landed_at_goal], LIMITS, goal_xyz_m=GOAL)
    assert s["reached_goal"] is False
    assert s["goal_distance_m"] == pytest.approx(math.sqrt(0.4**2 + 0.4**2))


def test_no_tracked_rows_gives_nan_and_not_reached() -> None:
    s = summarize([_row(0.0, "takeoff")], LIMITS, goal_xyz_m=GOAL)
    assert math.isnan(s["max_error_m"]) and math.isnan(s["min_clearance_m"])
    assert s["reached_goal"] is False


def test_min_threat_distance_counts_from_receipt_plus_latency() -> None:
    # The vehicle flies along x at 1 m/s, passing the threat at (5, 2) at t = 5 s.
    rows = [_row(float(t), x=float(t), ref_x=float(t)) for t in range(11)]
    threat = ThreatRecord(id="t1", x=5.0, y=2.0, radius_m=1.0, t_received=6.0)
    with_replan = summarize(
        rows,
        LIMITS,
        goal_xyz_m=GOAL,
        threats=[threat],
        replans=[ReplanRecord("t1", latency_ms=1000.0)],
    )
    # From t = 7 s: closest at x = 7, distance hypot(2, 2).
    assert with_replan["threats"][0]["min_distance_m"] == pytest.approx(math.hypot(2.0, 2.0))
    assert with_replan["replans"] == [{"threat_id": "t1", "latency_ms": 1000.0, "reason": "threat"}]
    # Another threat's replan does not count; from t = 6 s: closest at x = 6.
    other = summarize(
        rows,
        LIMITS,
        goal_xyz_m=GOAL,
        threats=[threat],
        replans=[ReplanRecord("t2", latency_ms=3000.0)],
    )
    assert other["threats"][0]["min_distance_m"] == pytest.approx(math.hypot(1.0, 2.0))
    early = replace(threat, t_received=0.0)
    s = summarize(rows, LIMITS, goal_xyz_m=GOAL, threats=[early])
    assert s["threats"][0]["min_distance_m"] == pytest.approx(2.0)
    assert s["threats"][0]["id"] == "t1" and s["threats"][0]["t_received"] == 0.0


def test_mpc_step_percentiles_ignore_nan() -> None:
    rows = [_row(float(t), solve_us=float(100 * (t + 1))) for t in range(100)]
    rows.append(_row(100.0, solve_us=math.nan))
    s = summarize(rows, LIMITS, goal_xyz_m=GOAL)
    # 100, 200, ..., 10000: median 5050, p99 by linear interpolation 9901.
    assert s["mpc_step_us"]["median"] == pytest.approx(5050.0)
    assert s["mpc_step_us"]["p99"] == pytest.approx(9901.0)
