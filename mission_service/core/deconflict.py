"""The answer to a reference that would meet a moving disk: a timing change, a replan or a hold.

The director asks :func:`check` whether the reference it flies keeps every track
(:class:`~mission_service.core.spacetime.MovingDisk`: moving threats, the peers it gives way to)
clear over ``[t, min(t_end, t + horizon_s)]``, each track's radius grown by ``margin_m`` (the
tracking bound and the chord errors of the sampling, :func:`DeconflictLimits.for_vehicle`). On a
conflict it tries, in this order:

1. **A timing change along the same path** (:func:`best_timing`), when one delays the arrival
   by at most ``TIMING_FIRST_S`` (a longer one only once the replans failed): the reference
   retimed by a
   :class:`~mission_service.core.spacetime.TimeWarp` started now: wait on the path (factor 0),
   slow down (0.5) or hurry (1.25, 1.5), held for 0 to 32 s. The candidates are tried by their
   effect on the arrival, ``|delay_s|``, smallest first; the first one that keeps every track
   clear and whose retimed reference stays within the retime limits (per axis acceleration and
   jerk, ``RETIME_AUTHORITY`` of the vehicle's bounds, checked on samples every
   ``LIMIT_CHECK_DT_S``) is taken. The path is the one planned, so the terrain floor and the
   static zones hold as before; no planner is involved, so it is in force on this tick.
2. **A replan around the swept region** (the director's, with :func:`sweep`): when no timing
   works, the region each track's disk sweeps over the time the vehicle will fly becomes static
   zones for the planner, so that the new path is clear whatever the timing.
3. **A hold**: when the replan finds no path (or the conflict is too close to wait for one), the
   vehicle brakes to a hover; if a track's disk would reach the hover point
   (:func:`hold_conflict`) it leaves by a planned path to the nearest point outside the swept
   region, and it retries toward the goal until a plan passes the check.

Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mission_service.core.profiles import ReferenceSource, sample_many
from mission_service.core.reference import ReferenceLimits
from mission_service.core.spacetime import (
    Conflict,
    MovingDisk,
    Retimed,
    TimeWarp,
    chord_error_m,
    clearance,
    first_conflict,
    swept_zones,
)
from mission_service.types import FloatArray, NoFlyZone

CHECK_DT_S = 0.1
"""Spacing of the reference samples of the space-time check."""
BASE_DT_S = 0.05
"""Spacing of the base samples the timing candidates are interpolated from."""
LIMIT_CHECK_DT_S = 0.02
"""Spacing of the samples a retimed reference's acceleration and jerk are checked on."""
HORIZON_S = 60.0
"""How far ahead the reference is checked (and a track swept)."""
RETIME_AUTHORITY = 0.6
"""Share of the vehicle's acceleration and jerk bounds a retimed reference may use (the
reference itself uses ``ReferenceLimits.authority``; the MPC keeps the rest)."""
RAMP_SHARE = 0.5
"""Share of the reference's own acceleration and jerk the warp's terms ``v f'``, ``v f''`` get."""
RAMP_MIN_S = 1.0
FACTORS = (0.0, 0.5, 1.25, 1.5)
"""Wait, slow, hurry, hurry more."""
TIMING_FIRST_S = 10.0
"""A timing change that costs more than this is tried only after the replans (a detour is
usually quicker than waiting that long)."""
HOLDS_S = (0.0, 0.5, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0)


@dataclass(frozen=True)
class DeconflictLimits:
    """What the check adds to every radius and what a retimed reference may use."""

    margin_m: float
    acc_xy_m_s2: float
    acc_z_min_m_s2: float
    acc_z_max_m_s2: float
    jerk_m_s3: float
    ramp_acc_m_s2: float
    ramp_jerk_m_s3: float

    @staticmethod
    def for_vehicle(limits: ReferenceLimits) -> DeconflictLimits:
        """From the reference limits: margin = ``tracking_bound_m`` + the chord errors of the
        check's and the base's samples at the largest horizontal acceleration allowed
        (``sqrt 2`` of the per-axis bound); the retime limits are ``RETIME_AUTHORITY`` of the
        vehicle's bounds, the ramp's own terms ``RAMP_SHARE`` of the reference's."""
        acc_xy = RETIME_AUTHORITY * limits.acc_xy_max_m_s2
        margin = (
            limits.tracking_bound_m
            + chord_error_m(math.sqrt(2.0) * acc_xy, CHECK_DT_S)
            + chord_error_m(math.sqrt(2.0) * acc_xy, BASE_DT_S)
        )
        return DeconflictLimits(
            margin_m=margin,
            acc_xy_m_s2=acc_xy,
            acc_z_min_m_s2=RETIME_AUTHORITY * limits.acc_z_min_m_s2,
            acc_z_max_m_s2=RETIME_AUTHORITY * limits.acc_z_max_m_s2,
            jerk_m_s3=RETIME_AUTHORITY * limits.jerk_max_m_s3,
            ramp_acc_m_s2=RAMP_SHARE * limits.ref_acc_xy_m_s2,
            ramp_jerk_m_s3=RAMP_SHARE * limits.ref_jerk_m_s3,
        )


@dataclass(frozen=True, eq=False)
class Timing:
    """A timing change that clears every track: the retimed reference and what it does."""

    reference: Retimed
    answer: str
    """``wait`` (factor 0), ``slow`` (below 1) or ``hurry`` (above 1)."""
    conflict: Conflict
    """The conflict it answers (of the reference before)."""

    def fields(self) -> dict[str, float | str]:
        """The event's fields."""
        w = self.reference.warp
        return {
            "answer": self.answer,
            "track": self.conflict.track_id,
            "conflict_in_s": round(self.conflict.t_s - w.start_s, 3),
            "factor": w.factor,
            "hold_s": w.hold_s,
            "ramp_s": round(w.ramp_s, 3),
            "delay_s": round(w.delay_s, 3),
        }


def _times(t_s: float, t_end_s: float) -> FloatArray:
    end = max(min(t_end_s, t_s + HORIZON_S), t_s + CHECK_DT_S)
    n = max(2, math.ceil((end - t_s) / CHECK_DT_S) + 1)
    return np.linspace(t_s, end, n)


def check(
    reference: ReferenceSource,
    t_s: float,
    tracks: Sequence[MovingDisk],
    limits: DeconflictLimits,
) -> Conflict | None:
    """The earliest conflict of ``reference`` with ``tracks`` from ``t_s`` (module docstring)."""
    if not tracks:
        return None
    ts = _times(t_s, reference.t_end_s)
    xy = sample_many(reference, ts)[0][:, :2]
    return first_conflict(ts, xy, tracks, limits.margin_m)


def _within_limits(ref: Retimed, t_s: float, limits: DeconflictLimits) -> bool:
    end = ref.warp.end_s + LIMIT_CHECK_DT_S
    ts = np.arange(t_s, end, LIMIT_CHECK_DT_S)
    _, _, a, j = ref.sample_many(ts)
    return bool(
        np.abs(a[:, :2]).max() <= limits.acc_xy_m_s2
        and a[:, 2].max() <= limits.acc_z_max_m_s2
        and a[:, 2].min() >= limits.acc_z_min_m_s2
        and np.abs(j).max() <= limits.jerk_m_s3
    )


def best_timing(
    reference: ReferenceSource,
    t_s: float,
    tracks: Sequence[MovingDisk],
    limits: DeconflictLimits,
    conflict: Conflict,
    max_delay_s: float = math.inf,
) -> Timing | None:
    """The timing change with the smallest ``|delay_s|`` (at most ``max_delay_s``) that clears
    every track within the retime limits (module docstring), or None.

    Every candidate is checked at once (one array per track), on the same times every
    ``CHECK_DT_S`` up to the latest arrival; each candidate until the end of the interval in
    which it arrives, as :func:`check` checks a reference until its end."""
    top = min(reference.t_end_s, t_s + max(FACTORS) * HORIZON_S)
    grid = np.arange(t_s, max(top, t_s + BASE_DT_S) + BASE_DT_S, BASE_DT_S)
    p, v, _, _ = sample_many(reference, grid)
    speed = float(np.linalg.norm(v, axis=1).max())
    candidates: list[TimeWarp] = []
    for factor in FACTORS:
        ramp = TimeWarp.ramp_for(
            speed, factor, limits.ramp_acc_m_s2, limits.ramp_jerk_m_s3, RAMP_MIN_S
        )
        candidates.extend(TimeWarp(t_s, ramp, factor, hold) for hold in HOLDS_S)
    candidates.sort(key=lambda w: (abs(w.delay_s), w.factor > 1.0))
    candidates = [w for w in candidates if abs(w.delay_s) <= max_delay_s]
    if not candidates:
        return None
    # sigma(t) >= t - delay, so every candidate has arrived by the reference's end + its delay
    latest = reference.t_end_s + max(0.0, max(w.delay_s for w in candidates))
    ts = _times(t_s, latest)
    sigma = np.stack([w.evaluate(ts)[0] for w in candidates])
    xy = np.stack([np.interp(sigma, grid, p[:, i]) for i in range(2)], axis=-1)
    # a row counts until the candidate arrives: to the end of the interval it arrives in
    arrived = sigma >= reference.t_end_s
    arrival_s = np.where(arrived.any(axis=1), ts[np.argmax(arrived, axis=1)], np.inf)
    open_ = np.ones(len(candidates), dtype=bool)
    # the track in conflict first: most candidates that fail, fail against it
    for track in sorted(tracks, key=lambda track: track.id != conflict.track_id):
        rows = np.flatnonzero(open_)
        if rows.size == 0:
            return None
        value, at_s = clearance(ts, xy[rows], track)
        close = (value < limits.margin_m) & (at_s <= arrival_s[rows, None])
        open_[rows] = ~close.any(axis=1)
    for k in np.flatnonzero(open_):
        retimed = Retimed(reference, candidates[k])
        if not _within_limits(retimed, t_s, limits):
            continue
        w = candidates[k]
        answer = "wait" if w.factor == 0.0 else "slow" if w.factor < 1.0 else "hurry"
        return Timing(retimed, answer, conflict)
    return None


def sweep(
    tracks: Sequence[MovingDisk],
    t_s: float,
    t_to_s: float,
    extent: tuple[float, float, float, float],
    margin_m: float,
) -> tuple[NoFlyZone, ...]:
    """Static zones covering what every moving track's disk (grown by ``margin_m``) sweeps over
    ``[t_s, t_to_s]`` inside the terrain (a track at rest: its disk)."""
    out: list[NoFlyZone] = []
    for track in tracks:
        grown = MovingDisk(
            track.id,
            track.times_s,
            track.xy_m,
            track.radius_m + margin_m,
            track.velocity_m_s,
            track.growth_m_s,
        )
        out.extend(swept_zones(grown, t_s, min(t_to_s, t_s + HORIZON_S), extent))
    return tuple(out)


def hold_conflict(
    xy_m: FloatArray,
    t_s: float,
    duration_s: float,
    tracks: Sequence[MovingDisk],
    limits: DeconflictLimits,
) -> Conflict | None:
    """The earliest instant within ``duration_s`` a track's disk reaches a hover at ``xy_m``."""
    ts = np.array([t_s, t_s + duration_s])
    xy = np.repeat(np.asarray(xy_m, dtype=np.float64)[None, :2], 2, axis=0)
    return first_conflict(ts, xy, tracks, limits.margin_m)
