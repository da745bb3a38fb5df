"""Flight-log rows and the mission summary computed from them (INTERFACE.md "Flight log").

Pure: rows in, numbers out. The tracking and corridor figures are taken over the ``track`` and
``hold`` rows only, as the contract says.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

LOG_PHASES = ("takeoff", "track", "hold", "land")
TRACKED_PHASES = ("track", "hold")
CLEARANCE_TOLERANCE_M = 0.1
"""The contract's tolerance on ``z >= terrain_z + clearance_m`` in track and hold rows."""
BOUND_TOLERANCE = 1e-6
"""Relative tolerance on jerk and acceleration bounds (solver accuracy)."""


@dataclass(frozen=True)
class LogRow:
    """One flight-log row, world ENU. ``a*``/``j*`` are the commanded acceleration and jerk."""

    t: float
    phase: str
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    ref_x: float
    ref_y: float
    ref_z: float
    ax: float
    ay: float
    az: float
    jx: float
    jy: float
    jz: float
    thrust: float
    roll_rate: float
    pitch_rate: float
    yaw_rate: float
    terrain_z: float
    solve_us: float
    floor_z: float
    path_dev_m: float
    plan_version: int
    fallback: int


LOG_COLUMNS: tuple[str, ...] = tuple(f.name for f in fields(LogRow))


@dataclass(frozen=True)
class Limits:
    """The bounds every logged command must respect (from MpcParams)."""

    jerk_max_m_s3: float
    acc_xy_max_m_s2: float
    acc_z_min_m_s2: float
    acc_z_max_m_s2: float
    clearance_m: float


@dataclass(frozen=True)
class ReplanRecord:
    """One replan: the threat that caused it and report-received -> first new setpoint latency."""

    threat_id: str
    latency_ms: float
    reason: str = "threat"


@dataclass(frozen=True)
class ThreatRecord:
    """A threat as received, ``t_received_s`` on the log's clock."""

    id: str
    x: float
    y: float
    radius_m: float
    t_received: float


def count_violations(rows: Sequence[LogRow], limits: Limits) -> dict[str, int]:
    """Rows that break a bound: jerk (3.4), acceleration (3.6), terrain floor (3.7, track/hold)."""
    jerk = acc = floor = 0
    jt = limits.jerk_max_m_s3 * (1 + BOUND_TOLERANCE)
    for r in rows:
        if max(abs(r.jx), abs(r.jy), abs(r.jz)) > jt:
            jerk += 1
        if (
            max(abs(r.ax), abs(r.ay)) > limits.acc_xy_max_m_s2 * (1 + BOUND_TOLERANCE)
            or r.az > limits.acc_z_max_m_s2 * (1 + BOUND_TOLERANCE)
            or r.az < limits.acc_z_min_m_s2 * (1 + BOUND_TOLERANCE)
        ):
            acc += 1
        if r.phase in TRACKED_PHASES and (
            r.z < r.terrain_z + limits.clearance_m - CLEARANCE_TOLERANCE_M
        ):
            floor += 1
    return {"jerk": jerk, "acceleration": acc, "terrain_floor": floor}


def min_threat_distance_m(
    rows: Sequence[LogRow], threat: ThreatRecord, replans: Sequence[ReplanRecord]
) -> float:
    """Closest horizontal approach to the threat's centre from the moment its plan was flown.

    That moment is ``t_received + latency`` of the replan the threat caused; without one (no
    replan was needed or possible) it is the report's receipt.
    """
    latency_s = next((r.latency_ms / 1e3 for r in replans if r.threat_id == threat.id), 0.0)
    t_from = threat.t_received + latency_s
    d = [math.hypot(r.x - threat.x, r.y - threat.y) for r in rows if r.t >= t_from]
    return min(d) if d else math.nan


def _percentile(values: Sequence[float], q: float) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.percentile(finite, q)) if finite else math.nan


def summarize(
    rows: Sequence[LogRow],
    limits: Limits,
    *,
    goal_xyz_m: ArrayLike,
    goal_tolerance_m: float = 0.5,
    replans: Sequence[ReplanRecord] = (),
    threats: Sequence[ThreatRecord] = (),
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The summary JSON of INTERFACE.md.

    ``max_error_m`` / ``rms_error_m``: |position - reference| over track/hold rows;
    ``max_path_deviation_m``: the logged horizontal distance from the plan in force;
    ``min_clearance_m``: min(z - terrain_z) over track/hold rows; ``reached_goal``: some tracked
    row within ``goal_tolerance_m`` (3-D) of the goal.
    """
    tracked = [r for r in rows if r.phase in TRACKED_PHASES]
    if tracked:
        pos = np.array([[r.x, r.y, r.z] for r in tracked])
        ref = np.array([[r.ref_x, r.ref_y, r.ref_z] for r in tracked])
        err = np.linalg.norm(pos - ref, axis=1)
        goal = np.asarray(goal_xyz_m, dtype=np.float64)
        goal_dist = float(np.min(np.linalg.norm(pos - goal, axis=1)))
        max_err = float(err.max())
        rms_err = float(np.sqrt(np.mean(err**2)))
        max_dev = float(np.nanmax([r.path_dev_m for r in tracked]))
        min_clear = float(min(r.z - r.terrain_z for r in tracked))
    else:
        goal_dist = max_err = rms_err = max_dev = min_clear = math.nan
    violations = count_violations(rows, limits)
    threat_docs = [
        {**asdict(t), "min_distance_m": min_threat_distance_m(tracked, t, replans)} for t in threats
    ]
    solve = [r.solve_us for r in rows]
    summary: dict[str, Any] = {
        "max_error_m": max_err,
        "rms_error_m": rms_err,
        "max_path_deviation_m": max_dev,
        "min_clearance_m": min_clear,
        "constraint_violations": sum(violations.values()),
        "violations_by_kind": violations,
        "reached_goal": bool(math.isfinite(goal_dist) and goal_dist <= goal_tolerance_m),
        "goal_distance_m": goal_dist,
        "replans": [asdict(r) for r in replans],
        "threats": threat_docs,
        "mpc_step_us": {"median": _percentile(solve, 50), "p99": _percentile(solve, 99)},
        "fallback_steps": sum(r.fallback for r in rows),
        "rows": len(rows),
        "duration_s": (rows[-1].t - rows[0].t) if rows else 0.0,
    }
    if extra:
        summary.update(extra)
    return summary
