"""The space-time check and the timing changes against independent oracles.

Oracles: the analytic closest approach of two straight constant-velocity motions, dense sampling
of the piecewise-linear motions (numpy interpolation, not the module's), finite differences of
the warped clock and scipy's quadrature of its rate.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad

from mission_service.core.profiles import quintic_to_rest
from mission_service.core.spacetime import (
    MovingDisk,
    Retimed,
    TimeWarp,
    clearance,
    first_conflict,
    swept_zones,
)


def _dense_clearance(times, xy, track, n=200_001):
    ts = np.linspace(times[0], times[-1], n)
    r = np.column_stack([np.interp(ts, times, xy[:, i]) for i in range(2)])
    c = np.column_stack([np.interp(ts, track.times_s, track.xy_m[:, i]) for i in range(2)])
    if track.times_s.size == 1:
        c = track.xy_m[0] + np.outer(ts - track.times_s[0], track.velocity_m_s)
    else:
        after = ts > track.times_s[-1]
        c[after] = track.xy_m[-1] + np.outer(ts[after] - track.times_s[-1], track.velocity_m_s)
    radius = track.radius_m + track.growth_m_s * np.maximum(ts - track.times_s[-1], 0.0)
    g = np.hypot(*(r - c).T) - radius
    k = int(np.argmin(g))
    return float(g[k]), float(ts[k]), float(ts[1] - ts[0])


def test_straight_crossing_matches_the_analytic_closest_approach() -> None:
    # vehicle from (0, 0) at 2 m/s east; threat from (20, -15) at 1 m/s north, radius 3
    times = np.linspace(0.0, 20.0, 41)
    xy = np.column_stack([2.0 * times, np.zeros_like(times)])
    track = MovingDisk.constant("t", 20.0, -15.0, 0.0, 1.0, 0.0, 3.0)
    d0, w = np.array([-20.0, 15.0]), np.array([2.0, -1.0])
    t_star = -float(d0 @ w) / float(w @ w)
    closest = float(np.hypot(*(d0 + t_star * w)))
    value, at = clearance(times, xy, track)
    k = int(np.argmin(value))
    assert value[k] == pytest.approx(closest - 3.0, abs=1e-9)
    assert at[k] == pytest.approx(t_star, abs=1e-9)


def test_point_samples_miss_a_fast_crossing_that_the_segment_check_finds() -> None:
    # 1 s samples; the threat crosses the vehicle's line between two samples
    times = np.array([0.0, 1.0])
    xy = np.array([[0.0, 0.0], [2.0, 0.0]])
    track = MovingDisk.constant("fast", 1.0, -10.0, 0.0, 20.0, 0.0, 1.0)
    at_samples = np.hypot(*(xy - track.centre_at(times)).T) - 1.0
    assert at_samples.min() > 5.0
    conflict = first_conflict(times, xy, [track], 0.0)
    assert conflict is not None and conflict.t_s == pytest.approx(0.5, abs=1e-9)
    assert conflict.clearance_m == pytest.approx(-1.0, abs=1e-9)


@pytest.mark.parametrize("seed", range(6))
def test_piecewise_tracks_and_growth_match_dense_sampling(seed: int) -> None:
    rng = np.random.default_rng(seed)
    times = np.sort(rng.uniform(0.0, 30.0, 25))
    xy = np.cumsum(rng.normal(0.0, 2.0, (25, 2)), axis=0)
    knots = np.sort(rng.uniform(-5.0, 25.0, 12))
    track = MovingDisk(
        "peer",
        knots,
        np.cumsum(rng.normal(0.0, 3.0, (12, 2)), axis=0),
        float(rng.uniform(1.0, 5.0)),
        (float(rng.normal()), float(rng.normal())),
        float(rng.uniform(0.0, 1.0)) if seed % 2 else 0.0,
    )
    value, _ = clearance(times, xy, track)
    dense, _, step = _dense_clearance(times, xy, track)
    # the exact minimum is never above a sampled value, and sampling misses at most what the
    # relative motion covers in half a step (speeds here are below 60 m/s)
    assert value.min() <= dense + 1e-9
    assert value.min() >= dense - 60.0 * step


@pytest.mark.parametrize("seed", range(3))
def test_several_references_on_the_same_times_match_dense_sampling_each(seed: int) -> None:
    """The batch form (timing candidates): rows ``(K, N, 2)`` on one time grid, a track with
    inner knots (so the intervals are split), each row against its own dense oracle."""
    rng = np.random.default_rng(100 + seed)
    times = np.sort(rng.uniform(0.0, 30.0, 40))
    rows = np.cumsum(rng.normal(0.0, 2.0, (4, 40, 2)), axis=1)
    knots = np.sort(rng.uniform(2.0, 28.0, 6))
    track = MovingDisk("peer", knots, np.cumsum(rng.normal(0.0, 3.0, (6, 2)), axis=0), 2.0)
    value, at = clearance(times, rows, track)
    assert value.shape == at.shape and value.shape[0] == 4
    for k in range(4):
        dense, _, step = _dense_clearance(times, rows[k], track)
        assert value[k].min() <= dense + 1e-9
        assert value[k].min() >= dense - 60.0 * step
        assert bool(np.all(np.diff(at[k]) >= -1e-12))  # in time order


def test_swept_zones_cover_the_capsule() -> None:
    track = MovingDisk.constant("t", 5.0, 5.0, 1.0, 0.5, 0.0, 4.0)
    zones = swept_zones(track, 0.0, 30.0, (0.0, 49.0, 0.0, 49.0))
    rng = np.random.default_rng(1)
    ts = rng.uniform(0.0, 30.0, 5000)
    angle = rng.uniform(0.0, 2 * math.pi, ts.size)
    rad = 4.0 * np.sqrt(rng.uniform(0.0, 1.0, ts.size))
    pts = track.centre_at(ts) + np.column_stack([np.cos(angle), np.sin(angle)]) * rad[:, None]
    inside = (pts[:, 0] <= 49.0 + 4.0) & (pts[:, 1] <= 49.0 + 4.0)
    centres = np.array([[z.x_m, z.y_m] for z in zones])
    radii = np.array([z.radius_m for z in zones])
    d = np.hypot(pts[inside, None, 0] - centres[:, 0], pts[inside, None, 1] - centres[:, 1])
    assert bool(np.all((d <= radii + 1e-9).any(axis=1)))


@pytest.mark.parametrize(("factor", "hold_s"), [(0.0, 3.0), (0.5, 0.0), (1.5, 2.0)])
def test_time_warp_rate_delay_and_inverse(factor: float, hold_s: float) -> None:
    warp = TimeWarp(start_s=2.0, ramp_s=1.5, factor=factor, hold_s=hold_s)
    ts = np.linspace(0.0, 12.0, 4801)
    sigma, f, f1, f2 = warp.evaluate(ts)
    h = ts[1] - ts[0]
    np.testing.assert_allclose(np.gradient(sigma, h)[1:-1], f[1:-1], atol=2e-5)
    np.testing.assert_allclose(np.gradient(f, h)[1:-1], f1[1:-1], atol=2e-3)
    np.testing.assert_allclose(np.gradient(f1, h)[2:-2], f2[2:-2], atol=2e-2)
    rate = lambda t: float(warp.evaluate(t)[1][0])  # noqa: E731
    lost, _ = quad(lambda t: 1.0 - rate(t), 0.0, 12.0, points=[2.0, 3.5, 3.5 + hold_s], limit=200)
    assert warp.delay_s == pytest.approx(lost, abs=1e-7)
    assert ts[-1] - sigma[-1] == pytest.approx(lost, abs=1e-7)
    for target in (1.0, 3.0, 5.0, 9.0):
        t = warp.inverse(target)
        assert float(warp.evaluate(t)[0][0]) == pytest.approx(target, abs=1e-6)


def test_retimed_reference_is_continuous_and_its_derivatives_are_consistent() -> None:
    base = quintic_to_rest(
        0.0,
        np.zeros(3),
        np.array([2.0, 0.0, 0.0]),
        np.zeros(3),
        np.array([30.0, 0.0, 5.0]),
        speed_max_m_s=2.0,
        acc_max_m_s2=2.0,
        jerk_max_m_s3=10.0,
    )
    warp = TimeWarp(start_s=1.0, ramp_s=1.0, factor=0.0, hold_s=2.0)
    ret = Retimed(base, warp)
    ts = np.linspace(0.0, ret.t_end_s, 20001)
    p, v, a, _ = ret.sample_many(ts)
    h = ts[1] - ts[0]
    np.testing.assert_allclose(np.gradient(p, h, axis=0)[1:-1], v[1:-1], atol=1e-3)
    np.testing.assert_allclose(np.gradient(v, h, axis=0)[2:-2], a[2:-2], atol=5e-3)
    for got, want in zip(ret.sample(1.0)[:3], base.sample(1.0)[:3], strict=True):
        np.testing.assert_allclose(got, want, atol=1e-12)
    # it stands still during the hold and arrives delay_s later
    assert float(np.abs(ret.sample(3.0)[1]).max()) == 0.0
    assert ret.t_end_s == pytest.approx(base.t_end_s + warp.delay_s, abs=1e-6)
