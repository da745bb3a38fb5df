"""Closed-loop 2-D guidance simulation of thesis chapter 4 (Figs. 4.2-4.6).

Each control step the guidance law (:mod:`mission_service.core.guidance`, VTP or NLGL) rolls out
the horizontal reference over the MPC horizon from the vehicle's state,
``guidance_reference(law, path, p, v, V, dt, Np)``; the x-y MPC (:class:`~mission_service.core.mpc.
MpcTracker`, the constraints of eq. (3.2)-(3.6) and the default tracking cost, not eq. (3.1))
tracks it, and the ideal model of eq. (2.6)-(2.10),
``x[k+1] = A x[k] + B j[k]`` per axis with ``A, B = model_matrices(control_period)``, integrates
the first jerk exactly over one control period. z is held: its reference is the current height
with zero velocity and acceleration, so the problem stays planar ("x and y decoupled axis",
section 4.2).

The reference acceleration of row ``k`` is the central difference of the rolled-out velocities,
``a_ref[k] = (v[k+1] - v[k-1]) / (2 dt)`` (one-sided at the ends): the roll-out holds the turn
rate over each step, so this is its mean lateral acceleration ``V^2 / R``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from mission_service.core.guidance import GuidanceLaw, Path2D, cross_track_m, guidance_reference
from mission_service.core.mpc import MpcInput, MpcParams, MpcTracker, model_matrices
from mission_service.types import FloatArray, ReferenceWindow

_FLOOR_BELOW_M = 1.0e3
"""The terrain floor is put this far below the held height: no floor in the planar problem."""


@dataclass(frozen=True, eq=False)
class GuidanceRun:
    """A closed-loop run: ``t_s`` (n,), ``position_m`` (n, 2) traced path, ``cross_track_m`` (n,)
    the signed distance to the path (+ left of travel), ``fallback_steps`` MPC fallbacks."""

    t_s: FloatArray
    position_m: FloatArray
    cross_track_m: FloatArray
    fallback_steps: int


@dataclass(frozen=True)
class GuidanceSimSettings:
    """Table 4.1: ``V = 2 m/s``, ``Np = 5``, jerk 70 m/s^3, acceleration 20 m/s^2; control period
    ``mpc.period_s`` (default 0.05 s, the MPC's dt 0.1 s)."""

    speed_m_s: float = 2.0
    duration_s: float = 30.0
    mpc: MpcParams = field(default_factory=lambda: MpcParams(control_period_s=0.05))

    def __post_init__(self) -> None:
        if not (self.speed_m_s > 0 and self.duration_s > 0):
            raise ValueError("guidance simulation needs speed > 0 and duration > 0")


def _reference_acceleration(velocities: FloatArray, dt_s: float) -> FloatArray:
    """``(v[k+1] - v[k-1]) / (2 dt)``, one-sided at both ends (``np.gradient``)."""
    return np.asarray(np.gradient(velocities, dt_s, axis=0), dtype=np.float64)


def simulate_guidance(
    law: GuidanceLaw,
    path: Path2D,
    start_m: ArrayLike,
    settings: GuidanceSimSettings,
    *,
    start_velocity_m_s: ArrayLike = (0.0, 0.0),
) -> GuidanceRun:
    """Fly ``path`` with ``law`` from ``start_m`` (x, y) for ``settings.duration_s``.

    Returns the state at every control instant ``t = i * period``, ``i = 0..n-1``.
    """
    mpc = settings.mpc
    period = mpc.period_s
    a_mat, b_vec = model_matrices(period)
    tracker = MpcTracker(mpc)
    rows = mpc.horizon + 1
    # state (3, 3): rows position, velocity, acceleration; columns x, y, z (z held at 0)
    state = np.zeros((3, 3))
    state[0, :2] = np.asarray(start_m, dtype=np.float64)
    state[1, :2] = np.asarray(start_velocity_m_s, dtype=np.float64)
    steps = round(settings.duration_s / period) + 1
    t = np.arange(steps, dtype=np.float64) * period
    traced = np.empty((steps, 2))
    errors = np.empty(steps)
    fallbacks = 0
    for i in range(steps):
        traced[i] = state[0, :2]
        errors[i] = cross_track_m(path, state[0, :2])
        if i == steps - 1:
            break
        ref_xy, vel_xy = guidance_reference(
            law, path, state[0, :2], state[1, :2], settings.speed_m_s, mpc.dt_s, mpc.horizon
        )
        pos_ref = np.column_stack([ref_xy, np.full(rows, state[0, 2])])
        vel_ref = np.column_stack([vel_xy, np.zeros(rows)])
        acc_ref = np.column_stack([_reference_acceleration(vel_xy, mpc.dt_s), np.zeros(rows)])
        window = ReferenceWindow(
            t0_s=float(t[i]),
            dt_s=mpc.dt_s,
            position_m=pos_ref,
            velocity_m_s=vel_ref,
            acceleration_m_s2=acc_ref,
            floor_z_m=np.full(rows, state[0, 2] - _FLOOR_BELOW_M),
        )
        out = tracker.step(MpcInput(state[0], state[1], state[2]), window)
        fallbacks += int(out.fallback)
        state = a_mat @ state + np.outer(b_vec, out.jerk_m_s3)
    return GuidanceRun(t_s=t, position_m=traced, cross_track_m=errors, fallback_steps=fallbacks)
