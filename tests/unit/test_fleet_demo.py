"""The multi-vehicle demo's geometry and its closest-approach measures (plain geometry oracles)."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from mission_service.core.metrics import LogRow
from mission_service.fleet_demo import (
    CENTRE_XY,
    THREAT_SPEED_M_S,
    THREAT_START_XY,
    closest_pair,
    closest_to_threat,
    crossing_missions,
)


@pytest.mark.parametrize("n", [2, 3, 5])
def test_every_mission_crosses_the_centre_and_none_lands_where_another_starts(n: int) -> None:
    missions = crossing_missions(n)
    assert len(missions) == n
    for start, goal in missions:
        mid = ((start[0] + goal[0]) / 2, (start[1] + goal[1]) / 2)
        assert math.dist(mid, CENTRE_XY) < 0.02
    starts = [s for s, _ in missions]
    for _, goal in missions:
        assert min(math.dist(goal, s) for s in starts) > 5.0


def _rows(ts: np.ndarray, xy: np.ndarray) -> list[LogRow]:
    fields = {
        f: 0.0
        for f in LogRow.__dataclass_fields__
        if f not in ("t", "x", "y", "phase", "unix_time")
    }
    return [
        LogRow(
            **fields,
            t=float(t),
            x=float(p[0]),
            y=float(p[1]),
            phase="track",
            unix_time=1000.0 + float(t),
        )
        for t, p in zip(ts, xy, strict=True)
    ]


def test_closest_pair_matches_the_analytic_crossing() -> None:
    # a east at 2 m/s along y = 0, b north at 2 m/s along x = 10 starting 3 s later (offset logs)
    ta = np.linspace(0.0, 10.0, 1001)
    tb = np.linspace(3.0, 13.0, 1001)
    a = _rows(ta, np.column_stack([2.0 * ta, np.zeros_like(ta)]))
    b = _rows(tb, np.column_stack([np.full_like(tb, 10.0), 2.0 * (tb - 3.0) - 10.0]))
    # relative position (2t - 10, 16 - 2t): closest at t = 6.5 s, |(3, 3)| = 4.243 m
    assert closest_pair(a, b) == pytest.approx(math.hypot(3.0, 3.0), abs=1e-3)


def test_closest_to_threat_matches_the_analytic_pass() -> None:
    # a vehicle flying north at 1 m/s through x = 8 while the disk centre runs east along
    # y = y0 at v from x0, both from the stamp: relative position (8 - x0 - v t, t - 4 - y0)
    x0, y0 = THREAT_START_XY
    v = THREAT_SPEED_M_S
    ts = np.linspace(0.0, 30.0, 30001)
    rows = _rows(ts, np.column_stack([np.full_like(ts, 8.0), y0 - 4.0 + ts]))
    d0 = np.array([8.0 - x0, -4.0])
    w = np.array([-v, 1.0])
    t_star = -float(d0 @ w) / float(w @ w)
    expected = float(np.hypot(*(d0 + t_star * w)))
    assert closest_to_threat(rows, 1000.0) == pytest.approx(expected, abs=1e-3)
    # before the stamp the threat did not exist: a log that ended then never met it
    assert closest_to_threat(rows, 1000.0 + 31.0) == math.inf


def test_more_than_five_vehicles_is_a_usage_error() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "mission_service", "demo", "--vehicles", "6"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "--vehicles" in done.stderr
