"""Timing changes against moving disks (core/deconflict.py), against dense-sampling oracles.

Oracles: the analytic disk centre against the retimed reference sampled every millisecond, and
finite differences of its positions for the acceleration it asks of the vehicle.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mission_service.core.deconflict import DeconflictLimits, best_timing, check, sweep
from mission_service.core.profiles import QuinticSegment, quintic_to_rest
from mission_service.core.reference import ReferenceLimits
from mission_service.core.spacetime import MovingDisk, Retimed

LIMITS = ReferenceLimits(acc_xy_max_m_s2=7.0)
DECONFLICT = DeconflictLimits.for_vehicle(LIMITS)


def _cruise() -> QuinticSegment:
    """2 m/s east along y = 0 from x = 0, to rest at x = 60 (about 31 s)."""
    return quintic_to_rest(
        0.0,
        np.zeros(3),
        np.array([2.0, 0.0, 0.0]),
        np.zeros(3),
        np.array([60.0, 0.0, 0.0]),
        speed_max_m_s=2.0,
        acc_max_m_s2=0.3,
        jerk_max_m_s3=1.0,
    )


def _crossing_at(x_m: float, t_cross_s: float, radius_m: float) -> MovingDisk:
    """A disk moving north at 1 m/s that crosses y = 0 at ``x_m`` at ``t_cross_s``."""
    return MovingDisk.constant("c", x_m, -t_cross_s, 0.0, 1.0, 0.0, radius_m)


def _dense_clearance(ref: Retimed, disk: MovingDisk) -> float:
    ts = np.arange(0.0, ref.t_end_s, 1e-3)
    p = ref.sample_many(ts)[0][:, :2]
    return float((np.hypot(*(p - disk.centre_at(ts)).T) - disk.radius_m).min())


@pytest.mark.parametrize("lead_s", [-3.0, -1.0, 0.0, 1.5, 3.0])
def test_the_chosen_timing_keeps_the_disk_clear_at_every_instant(lead_s: float) -> None:
    ref = _cruise()
    ts = np.linspace(0.0, ref.t_end_s, 4000)
    xs = np.array([ref.sample(float(t))[0][0] for t in ts])
    t_at_30 = float(np.interp(30.0, xs, ts))
    disk = _crossing_at(30.0, t_at_30 + lead_s, 3.0)
    conflict = check(ref, 0.0, [disk], DECONFLICT)
    assert conflict is not None
    timing = best_timing(ref, 0.0, [disk], DECONFLICT, conflict)
    assert timing is not None
    retimed = timing.reference
    assert _dense_clearance(retimed, disk) >= DECONFLICT.margin_m - 1e-6
    # what it asks of the vehicle, by finite differences: within the retime limits
    h = 0.01
    tt = np.arange(0.0, retimed.warp.end_s, h)
    p = retimed.sample_many(tt)[0]
    acc = np.diff(p, 2, axis=0) / h**2
    assert float(np.abs(acc[:, :2]).max()) <= DECONFLICT.acc_xy_m_s2 * 1.01
    # same path: every retimed position lies on the line y = 0 between start and goal
    assert float(np.abs(p[:, 1]).max()) < 1e-9
    assert timing.answer == ("hurry" if retimed.warp.factor > 1.0 else "wait" if
                             retimed.warp.factor == 0.0 else "slow")  # fmt: skip
    assert math.isclose(retimed.t_end_s, ref.t_end_s + retimed.warp.delay_s, abs_tol=1e-6)


def test_no_timing_clears_a_disk_parked_on_the_path_and_its_sweep_covers_it() -> None:
    ref = _cruise()
    parked = MovingDisk.constant("p", 30.0, 0.0, 0.0, 0.01, 0.0, 3.0)
    conflict = check(ref, 0.0, [parked], DECONFLICT)
    assert conflict is not None
    assert best_timing(ref, 0.0, [parked], DECONFLICT, conflict) is None
    zones = sweep([parked], 0.0, 60.0, (0.0, 60.0, -10.0, 10.0), DECONFLICT.margin_m)
    for t in np.linspace(0.0, 60.0, 61):
        c = parked.centre_at(t)[0]
        assert any(math.hypot(c[0] - z.x_m, c[1] - z.y_m) + 3.0 <= z.radius_m for z in zones)
