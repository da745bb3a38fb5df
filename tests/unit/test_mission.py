"""The mission phase machine on hand-built inputs: takeoff -> track -> hold -> land -> done."""

from __future__ import annotations

import numpy as np

from mission_service.core.mission import (
    ARRIVAL_TOLERANCE_M,
    LANDED_HEIGHT_M,
    LANDED_SPEED_M_S,
    MissionInputs,
    MissionState,
    Phase,
    advance,
    is_landed,
    set_blocked,
)

END = np.array([10.0, 20.0, 7.0])
GROUND_Z = 5.0


def _inputs(
    t: float,
    position: tuple[float, float, float] = (10.0, 20.0, 7.0),
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
    *,
    reference_end_s: float = 10.0,
    hold_s: float = 2.0,
) -> MissionInputs:
    return MissionInputs(
        t_s=t,
        position_m=np.array(position),
        velocity_m_s=np.array(velocity),
        ground_z_m=GROUND_Z,
        reference_end_s=reference_end_s,
        reference_end_m=END,
        hold_s=hold_s,
    )


def test_takeoff_waits_for_both_the_reference_end_and_arrival() -> None:
    s = MissionState(Phase.TAKEOFF, 0.0)
    assert advance(s, _inputs(9.9)) == s  # at the end point but before the reference ends
    far = (10.0, 20.0, 7.0 - 2 * ARRIVAL_TOLERANCE_M)
    assert advance(s, _inputs(10.5, far)) == s  # reference over but vehicle not there
    within = (10.0 + 0.9 * ARRIVAL_TOLERANCE_M, 20.0, 7.0)
    assert advance(s, _inputs(10.5, within)) == MissionState(Phase.TRACK, 10.5)


def test_full_sequence_with_hold_duration() -> None:
    s = MissionState(Phase.TAKEOFF, 0.0)
    s = advance(s, _inputs(10.0))
    assert s == MissionState(Phase.TRACK, 10.0)
    # The track's own reference ends at 30 s.
    assert advance(s, _inputs(29.0, reference_end_s=30.0)) == s
    s = advance(s, _inputs(30.0, reference_end_s=30.0))
    assert s == MissionState(Phase.HOLD, 30.0)
    assert s.log_phase == "hold"
    assert advance(s, _inputs(31.9, hold_s=2.0)) == s
    s = advance(s, _inputs(32.0, hold_s=2.0))
    assert s == MissionState(Phase.LAND, 32.0)
    # Descending: near the ground but still moving is not landed.
    moving = _inputs(40.0, (10.0, 20.0, GROUND_Z + 0.05), (0.0, 0.0, -0.5))
    assert advance(s, moving) == s
    s = advance(s, _inputs(41.0, (10.0, 20.0, GROUND_Z + 0.05)))
    assert s == MissionState(Phase.DONE, 41.0)
    assert s.log_phase == "land"
    assert advance(s, _inputs(50.0)) == s  # terminal


def test_blocked_track_logs_hold_and_never_lands() -> None:
    s = set_blocked(MissionState(Phase.TRACK, 10.0), True, 12.0)
    assert s.phase is Phase.TRACK and s.blocked and s.phase_start_s == 12.0
    assert s.log_phase == "hold"
    # At the end of its reference, long past any hold time, on the ground even: still tracking.
    for t in (13.0, 30.0, 1000.0):
        assert advance(s, _inputs(t, (10.0, 20.0, GROUND_Z), reference_end_s=12.0)) == s
    free = set_blocked(s, False, 40.0)
    assert not free.blocked and free.log_phase == "track"
    assert advance(free, _inputs(41.0, reference_end_s=40.5)).phase is Phase.HOLD


def test_set_blocked_only_acts_on_track_and_on_change() -> None:
    hold = MissionState(Phase.HOLD, 3.0)
    assert set_blocked(hold, True, 5.0) == hold
    track = MissionState(Phase.TRACK, 3.0, blocked=True)
    assert set_blocked(track, True, 5.0) == track  # no change: start time kept


def test_is_landed_thresholds() -> None:
    on = _inputs(
        0.0, (0.0, 0.0, GROUND_Z + 0.9 * LANDED_HEIGHT_M), (0.9 * LANDED_SPEED_M_S, 0.0, 0.0)
    )
    assert is_landed(on)
    high = _inputs(0.0, (0.0, 0.0, GROUND_Z + LANDED_HEIGHT_M + 0.01))
    assert not is_landed(high)
    # Speed is the 3-D norm: 0.15 in each of two axes is 0.21 m/s.
    fast = _inputs(0.0, (0.0, 0.0, GROUND_Z), (0.15, 0.0, -0.15))
    assert not is_landed(fast)
    below = _inputs(0.0, (0.0, 0.0, GROUND_Z - 0.5))  # estimate under the terrain: on the ground
    assert is_landed(below)
