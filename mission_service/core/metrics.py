"""Flight-log rows and the mission summary computed from them (INTERFACE.md "Flight log").

Pure: rows in, numbers out, one row at a time (:class:`SummaryAccumulator`), so that an hour of
flight at 50 Hz never sits in memory. The tracking and corridor figures are taken over the
``track`` and ``hold`` rows only, as the contract says.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from mission_service.types import FloatArray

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
    time_boot_ms: float = math.nan
    """The autopilot's clock of the telemetry the row was flown on (lines up with its log)."""
    unix_time: float = math.nan
    """Wall-clock time of the row, Unix seconds."""


LOG_COLUMNS: tuple[str, ...] = tuple(f.name for f in fields(LogRow))
OPTIONAL_COLUMNS = frozenset({"time_boot_ms", "unix_time"})
"""Columns a log written before they existed may lack (read as NaN)."""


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


def _violations(r: LogRow, limits: Limits) -> tuple[bool, bool, bool]:
    """Whether one row breaks the jerk (3.4), acceleration (3.6) and floor (3.7) bounds."""
    tol = 1 + BOUND_TOLERANCE
    jerk = max(abs(r.jx), abs(r.jy), abs(r.jz)) > limits.jerk_max_m_s3 * tol
    acc = (
        max(abs(r.ax), abs(r.ay)) > limits.acc_xy_max_m_s2 * tol
        or r.az > limits.acc_z_max_m_s2 * tol
        or r.az < limits.acc_z_min_m_s2 * tol
    )
    floor = r.phase in TRACKED_PHASES and (
        r.z < r.terrain_z + limits.clearance_m - CLEARANCE_TOLERANCE_M
    )
    return jerk, acc, floor


def count_violations(rows: Iterable[LogRow], limits: Limits) -> dict[str, int]:
    """Rows that break a bound: jerk (3.4), acceleration (3.6), terrain floor (3.7, track/hold)."""
    counts = [0, 0, 0]
    for r in rows:
        for k, broken in enumerate(_violations(r, limits)):
            counts[k] += int(broken)
    return dict(zip(("jerk", "acceleration", "terrain_floor"), counts, strict=True))


def _percentile(values: Iterable[float], q: float) -> float:
    finite = np.fromiter((v for v in values if math.isfinite(v)), dtype=np.float64)
    return float(np.percentile(finite, q)) if finite.size else math.nan


@dataclass
class _ThreatTrack:
    record: ThreatRecord
    t_from_s: float
    min_distance_m: float = math.inf


class SummaryAccumulator:
    """The summary JSON of INTERFACE.md, computed one row at a time (no list of rows is kept;
    only the MPC step times, 8 bytes a row, for their percentiles).

    ``max_error_m`` / ``rms_error_m``: |position - reference| over track/hold rows;
    ``max_path_deviation_m``: the logged horizontal distance from the plan in force;
    ``min_clearance_m``: min(z - terrain_z) over track/hold rows; ``reached_goal``: some tracked
    row within ``goal_tolerance_m`` (3-D) of the goal; ``threats[].min_distance_m``: the closest
    horizontal approach over tracked rows from the moment the threat's plan was flown (receipt
    plus the latency of the replan it caused; the receipt when it caused none).
    """

    def __init__(
        self, limits: Limits, goal_xyz_m: ArrayLike | None = None, goal_tolerance_m: float = 0.5
    ) -> None:
        self.limits = limits
        self.goal_tolerance_m = goal_tolerance_m
        self._goal: FloatArray | None = None
        self._goal_distance_m = math.inf
        if goal_xyz_m is not None:
            self.set_goal(goal_xyz_m)
        self._rows = 0
        self._first_t = math.nan
        self._last_t = math.nan
        self._tracked = 0
        self._max_error_m = -math.inf
        self._sum_sq_error = 0.0
        self._max_dev_m = math.nan
        self._min_clearance_m = math.inf
        self._violations = [0, 0, 0]
        self._fallbacks = 0
        self._solve_us = array("d")
        self._threats: dict[str, _ThreatTrack] = {}
        self._threat_order: list[ThreatRecord] = []
        self._replans: list[ReplanRecord] = []

    def set_goal(self, goal_xyz_m: ArrayLike) -> None:
        """The goal the rows are measured against from now on."""
        self._goal = np.asarray(goal_xyz_m, dtype=np.float64)
        self._goal_distance_m = math.inf

    def add_threat(self, threat: ThreatRecord) -> None:
        """A threat received (its distances count from its receipt)."""
        self._threat_order.append(threat)
        self._threats[threat.id] = _ThreatTrack(threat, threat.t_received)

    def add_replan(self, replan: ReplanRecord) -> None:
        """A replan flown: its threat's distances count from receipt plus its latency."""
        self._replans.append(replan)
        track = self._threats.get(replan.threat_id)
        if track is not None and not self._replanned(replan.threat_id, exclude_last=True):
            track.t_from_s = track.record.t_received + replan.latency_ms / 1e3
            track.min_distance_m = math.inf

    def _replanned(self, threat_id: str, *, exclude_last: bool) -> bool:
        replans = self._replans[:-1] if exclude_last else self._replans
        return any(r.threat_id == threat_id for r in replans)

    def add(self, r: LogRow) -> None:
        """One flight-log row."""
        self._rows += 1
        if self._rows == 1:
            self._first_t = r.t
        self._last_t = r.t
        for k, broken in enumerate(_violations(r, self.limits)):
            self._violations[k] += int(broken)
        self._fallbacks += r.fallback
        self._solve_us.append(r.solve_us)
        if r.phase not in TRACKED_PHASES:
            return
        self._tracked += 1
        err = math.dist((r.x, r.y, r.z), (r.ref_x, r.ref_y, r.ref_z))
        self._max_error_m = max(self._max_error_m, err)
        self._sum_sq_error += err * err
        if math.isfinite(r.path_dev_m):
            self._max_dev_m = (
                r.path_dev_m if math.isnan(self._max_dev_m) else max(self._max_dev_m, r.path_dev_m)
            )
        self._min_clearance_m = min(self._min_clearance_m, r.z - r.terrain_z)
        if self._goal is not None:
            gx, gy, gz = (float(c) for c in self._goal)
            self._goal_distance_m = min(
                self._goal_distance_m, math.dist((r.x, r.y, r.z), (gx, gy, gz))
            )
        for track in self._threats.values():
            if r.t >= track.t_from_s:
                d = math.hypot(r.x - track.record.x, r.y - track.record.y)
                track.min_distance_m = min(track.min_distance_m, d)

    def summary(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """The summary so far (``extra`` keys added)."""
        tracked = self._tracked > 0
        goal_dist = self._goal_distance_m if tracked and self._goal is not None else math.nan
        violations = dict(
            zip(("jerk", "acceleration", "terrain_floor"), self._violations, strict=True)
        )
        threat_docs = []
        for t in self._threat_order:
            d = self._threats[t.id].min_distance_m
            threat_docs.append({**asdict(t), "min_distance_m": d if math.isfinite(d) else math.nan})
        summary: dict[str, Any] = {
            "max_error_m": self._max_error_m if tracked else math.nan,
            "rms_error_m": math.sqrt(self._sum_sq_error / self._tracked) if tracked else math.nan,
            "max_path_deviation_m": self._max_dev_m if tracked else math.nan,
            "min_clearance_m": self._min_clearance_m if tracked else math.nan,
            "constraint_violations": sum(self._violations),
            "violations_by_kind": violations,
            "reached_goal": bool(math.isfinite(goal_dist) and goal_dist <= self.goal_tolerance_m),
            "goal_distance_m": goal_dist,
            "replans": [asdict(r) for r in self._replans],
            "threats": threat_docs,
            "mpc_step_us": {
                "median": _percentile(self._solve_us, 50),
                "p99": _percentile(self._solve_us, 99),
            },
            "fallback_steps": self._fallbacks,
            "rows": self._rows,
            "duration_s": (self._last_t - self._first_t) if self._rows else 0.0,
        }
        if extra:
            summary.update(extra)
        return summary


def summarize(
    rows: Iterable[LogRow],
    limits: Limits,
    *,
    goal_xyz_m: ArrayLike,
    goal_tolerance_m: float = 0.5,
    replans: Sequence[ReplanRecord] = (),
    threats: Sequence[ThreatRecord] = (),
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The summary of a whole log at once (:class:`SummaryAccumulator`, threats and replans
    known before the rows)."""
    acc = SummaryAccumulator(limits, goal_xyz_m, goal_tolerance_m)
    for t in threats:
        acc.add_threat(t)
    for r in replans:
        acc.add_replan(r)
    for row in rows:
        acc.add(row)
    return acc.summary(extra)
