"""The unconstrained closed loop of the MPC tracker, measured on the tracker itself.

Per axis the tracker's first jerk is linear in the state when no bound binds and the reference
is zero: ``j0 = -K x0``, ``x0 = (p, v, a)``. :func:`unconstrained_gain` reads ``K`` off a
:class:`~mission_service.core.mpc.MpcTracker` whose bounds are out of reach (three unit states,
exact closed-form steps); applied every control period ``T`` (the model of eq. 2.8 over ``T``,
``A_T``, ``B_T``) the closed loop is ``x[k+1] = (A_T - B_T K) x[k]`` and it is stable exactly when
the spectral radius of ``A_T - B_T K`` is below 1 (:func:`closed_loop_spectral_radius`).

This is how the README's table of eq. (3.1) against ``dt`` is measured
(``scripts/mpc_stability.py``).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from mission_service.core.mpc import MpcInput, MpcParams, MpcTracker, model_matrices
from mission_service.types import FloatArray, ReferenceWindow

FAR = 1.0e9
"""Jerk, acceleration and thrust bounds that no unit state reaches."""


def unconstrained_gain(params: MpcParams) -> FloatArray:
    """``K`` ``(3,)`` of ``j0 = -K (p, v, a)`` for one axis (x), the reference at rest at 0."""
    far = replace(
        params,
        jerk_max_m_s3=FAR,
        acc_max_m_s2=FAR,
        f_max_m_s2=FAR,
        exact_unconstrained=True,
    )
    tracker = MpcTracker(far)
    rows = params.horizon + 1
    zero = np.zeros((rows, 3))
    window = ReferenceWindow(0.0, params.dt_s, zero, zero, zero, np.full(rows, -FAR))
    gain = np.zeros(3)
    for k in range(3):
        state = np.zeros((3, 3))
        state[k, 0] = 1.0
        out = tracker.step(MpcInput(state[0], state[1], state[2]), window)
        gain[k] = -float(out.jerk_m_s3[0])
    return gain


def closed_loop_spectral_radius(params: MpcParams) -> float:
    """``max |eig(A_T - B_T K)|``, ``T`` the control period (``params.period_s``)."""
    a, b = model_matrices(params.period_s)
    loop = a - np.outer(b, unconstrained_gain(params))
    return float(np.abs(np.linalg.eigvals(loop)).max())
