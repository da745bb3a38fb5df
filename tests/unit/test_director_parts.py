"""The flight director's pure parts against independent oracles: the telemetry health rules
(analytic), the zone relevance test (dense sampling of the path), the threat desk's changes, the
landing descent (finite differences), and the flight recorder on a full disk."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mission_service.adapters.flight_log import FlightRecorder, read_flight_log
from mission_service.core.airspace import ThreatDesk, ZoneChange, covering, touches_path
from mission_service.core.link_health import (
    Plausibility,
    StateQuality,
    StateThresholds,
    classify_age,
    is_plausible,
    predict,
)
from mission_service.core.maneuvers import (
    LANDING_SPEED_M_S,
    Descent,
    ManeuverLimits,
    landing_reference,
    rebase_stop,
)
from mission_service.core.metrics import Limits, LogRow
from mission_service.core.reference import ReferenceLimits
from mission_service.core.terrain_gen import fractal_terrain
from mission_service.core.threats import Threat
from mission_service.types import NoFlyZone

TH = StateThresholds(bridge_after_s=0.1, state_timeout_s=0.3, link_loss_s=0.5)


@pytest.mark.parametrize(
    ("age", "quality"),
    [
        (0.0, StateQuality.FRESH),
        (0.1, StateQuality.FRESH),
        (0.1001, StateQuality.BRIDGED),
        (0.3, StateQuality.BRIDGED),
        (0.3001, StateQuality.STALE),
        (0.5, StateQuality.STALE),
        (0.5001, StateQuality.LOST),
        (math.inf, StateQuality.LOST),
        (math.nan, StateQuality.LOST),
    ],
)
def test_state_quality_is_a_function_of_age(age: float, quality: StateQuality) -> None:
    assert classify_age(age, TH) is quality


def test_thresholds_must_be_ordered_and_positive() -> None:
    with pytest.raises(ValueError):
        StateThresholds(0.4, 0.3, 0.5)
    with pytest.raises(ValueError):
        StateThresholds(0.1, 0.3, math.inf)


def test_prediction_is_the_zero_jerk_model() -> None:
    p, v, a = np.array([1.0, 2.0, 3.0]), np.array([0.5, -1.0, 0.0]), np.array([0.0, 2.0, -1.0])
    pp, vv = predict(p, v, a, 0.2)
    np.testing.assert_allclose(pp, [1.1, 1.84, 2.98])
    np.testing.assert_allclose(vv, [0.5, -0.6, -0.2])


def test_plausibility_refuses_nan_and_jumps_the_physics_cannot_make() -> None:
    bound = Plausibility(acc_max_m_s2=20.0, margin_m=1.0, velocity_margin_m_s=5.0)
    prev = (np.zeros(3), np.array([2.0, 0.0, 0.0]))
    dt = 0.1
    # Allowed: |p - (p0 + v0 dt)| <= a dt^2 / 2 + margin = 1.1 m.
    assert is_plausible(prev, np.array([0.2 + 1.09, 0.0, 0.0]), prev[1], dt, bound)
    assert not is_plausible(prev, np.array([0.2 + 1.11, 0.0, 0.0]), prev[1], dt, bound)
    assert not is_plausible(prev, np.array([math.nan, 0.0, 0.0]), prev[1], dt, bound)
    assert not is_plausible(None, np.zeros(3), np.array([0.0, math.inf, 0.0]), dt, bound)
    assert not is_plausible(prev, np.array([0.2, 0, 0]), np.array([2.0 + 7.01, 0, 0]), dt, bound)
    assert is_plausible(prev, np.array([0.2, 0, 0]), np.array([2.0 + 6.99, 0, 0]), dt, bound)


def _dense(poly: np.ndarray, n: int = 4000) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    u = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(u, s, poly[:, 0]), np.interp(u, s, poly[:, 1])])


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(st.floats(0, 50), st.floats(0, 50)), min_size=2, max_size=8),
    st.floats(0, 50),
    st.floats(0, 50),
    st.floats(0.5, 10),
    st.booleans(),
)
def test_relevance_agrees_with_dense_sampling_of_the_path(
    points: list[tuple[float, float]], cx: float, cy: float, r: float, added: bool
) -> None:
    poly = np.array(points)
    if np.linalg.norm(np.diff(poly, axis=0), axis=1).min() < 1e-3:
        return
    zone = NoFlyZone(cx, cy, r)
    change = ZoneChange((zone,), (zone,) if added else (), () if added else (zone,), "t", 0.0)
    extra = 0.6 if added else 2.0
    d = np.hypot(*(_dense(poly) - [cx, cy]).T).min()
    if abs(d - (r + extra)) < 0.05:  # too close to the edge for the sampling oracle
        return
    assert touches_path(change, poly, 0.6, 2.0) == bool(d < r + extra)


def test_the_desk_reports_what_each_report_changed() -> None:
    desk = ThreatDesk(margin_m=1.0)
    t1 = Threat("a", 10.0, 10.0, 2.0, None, 0.0)
    change = desk.report(t1)
    assert change is not None and change.added == (NoFlyZone(10.0, 10.0, 3.0),)
    assert change.removed == () and change.zones == (NoFlyZone(10.0, 10.0, 3.0),)
    assert desk.report(t1) is None  # the same disk again: nothing changed
    moved = desk.report(Threat("a", 12.0, 10.0, 2.0, 5.0, 1.0))
    assert moved is not None and moved.removed == (NoFlyZone(10.0, 10.0, 3.0),)
    assert moved.added == (NoFlyZone(12.0, 10.0, 3.0),)
    (expired,) = desk.expire(5.0)
    assert expired.removed == (NoFlyZone(12.0, 10.0, 3.0),) and expired.zones == ()
    assert desk.remove("a", 6.0) is None
    assert covering((NoFlyZone(0.0, 0.0, 1.0),), np.array([0.5, 0.5])) is not None
    assert covering((NoFlyZone(0.0, 0.0, 1.0),), np.array([1.0, 0.0])) is None  # open disk


TERRAIN = fractal_terrain(30, seed=4, relief_m=5.0)
MANEUVER = ManeuverLimits(ReferenceLimits(), clearance_m=2.0)


def test_the_descent_is_a_constant_rate_down_to_its_end() -> None:
    d = Descent(3.0, np.array([1.0, 2.0, 10.0]), 0.5, 6.0)
    assert d.t_end_s == pytest.approx(3.0 + 8.0)
    p, v, _, _ = d.sample(5.0)
    np.testing.assert_allclose(p, [1.0, 2.0, 9.0])
    np.testing.assert_allclose(v, [0.0, 0.0, -0.5])
    p, v, _, _ = d.sample(20.0)
    np.testing.assert_allclose(p, [1.0, 2.0, 6.0])
    np.testing.assert_allclose(v, 0.0)
    w = d.window(4.0, 0.1, 5, 0.3)
    np.testing.assert_allclose(w.position_m[:, 2], 10.0 - 0.5 * (1.0 + 0.1 * np.arange(6)))


def test_the_landing_joins_the_state_it_starts_from_and_descends_below_the_terrain() -> None:
    p0 = np.array([12.0, 14.0, float(TERRAIN.height_at(12.0, 14.0)) + 2.5])
    v0, a0 = np.array([1.2, -0.4, 0.3]), np.array([0.5, 0.2, -0.1])
    ref = landing_reference(7.0, p0, v0, a0, TERRAIN, MANEUVER)
    p, v, a, _ = ref.sample(7.0)
    np.testing.assert_allclose(p, p0, atol=1e-9)
    np.testing.assert_allclose(v, v0, atol=1e-9)
    np.testing.assert_allclose(a, a0, atol=1e-9)
    # v is the derivative of p (central differences), everywhere along the way.
    h = 1e-4
    for t in np.linspace(7.0 + 1e-3, 20.0, 40):
        fd = (ref.sample(t + h)[0] - ref.sample(t - h)[0]) / (2 * h)
        np.testing.assert_allclose(ref.sample(t)[1], fd, atol=1e-5)
    # Later it descends at the landing speed, below the terrain model if the ground is lower.
    far = ref.sample(7.0 + 10.0)
    assert far[1][2] == pytest.approx(-LANDING_SPEED_M_S)
    ground = float(TERRAIN.height_at(far[0][0], far[0][1]))
    assert ref.sample(7.0 + 30.0)[0][2] < ground


def test_the_rebase_stop_climbs_to_the_mpcs_floor() -> None:
    x, y = 15.0, 15.0
    low = np.array([x, y, float(TERRAIN.height_at(x, y)) + 0.5])
    ref = rebase_stop(0.0, low, np.zeros(3), TERRAIN, MANEUVER)
    end = ref.sample(ref.t_end_s)[0]
    floor = float(TERRAIN.max_height_within(x, y, 0.3 + 0.1)) + 2.0
    assert end[2] >= floor + 0.1 - 1e-9


def _row(t: float) -> LogRow:
    zeros = dict.fromkeys(
        ("x", "y", "vx", "vy", "vz", "ref_x", "ref_y", "ax", "ay", "az", "jx", "jy", "jz"), 0.0
    )
    return LogRow(
        t=t,
        phase="track",
        z=3.0,
        ref_z=3.0,
        thrust=0.5,
        roll_rate=0.0,
        pitch_rate=0.0,
        yaw_rate=0.0,
        terrain_z=0.0,
        solve_us=100.0,
        floor_z=2.0,
        path_dev_m=0.0,
        plan_version=1,
        fallback=0,
        **zeros,
    )


LIMITS = Limits(70.0, 20.0, -4.8, 9.8, 2.0)


def test_a_full_disk_loses_rows_but_never_raises_and_the_summary_says_so(tmp_path: Path) -> None:
    recorder = FlightRecorder(Path("/dev/full"), tmp_path / "summary.json", LIMITS)
    for k in range(500):
        recorder.record(_row(0.02 * k))
    assert not recorder.healthy and recorder.lost_rows > 0
    summary = recorder.close()
    assert summary["rows"] == 500  # the summary still counts every row
    assert (
        summary["log"]["lost_rows"] == recorder.lost_rows and "/dev/full" in summary["log"]["error"]
    )
    assert (tmp_path / "summary.json").exists()


def test_the_recorder_writes_a_log_that_reads_back(tmp_path: Path) -> None:
    recorder = FlightRecorder(
        tmp_path / "m" / "flight.csv", tmp_path / "m" / "summary.json", LIMITS
    )
    for k in range(10):
        recorder.record(_row(0.02 * k))
    recorder.close()
    rows = read_flight_log(tmp_path / "m" / "flight.csv")
    assert [r.t for r in rows] == [0.02 * k for k in range(10)]
