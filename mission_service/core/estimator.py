"""Disturbance observer for offset-free MPC tracking.

Per world axis the velocity obeys ``v[k+1] = v[k] + T (a_cmd[k] + d[k])``, ``d[k+1] = d[k]``,
where ``a_cmd`` is the commanded acceleration and ``d`` a constant disturbance acceleration
(drag, wind, a wrong hover thrust). A Luenberger observer in predictor-corrector form estimates
``(v, d)`` from the measured velocity ``y``::

    predict:  v- = v + T (a_cmd + d),  d- = d
    correct:  v = v- + l1 (y - v-),   d = d- + l2 (y - v-)

Its error dynamics ``e+ = (I - L H) F e`` with ``F = [[1, T], [0, 1]]``, ``H = [1, 0]`` have the
characteristic polynomial ``z^2 - (2 - l1 - l2 T) z + (1 - l1)``; placing the poles at
``z_i = exp(-T / tau_i)`` gives ``l1 = 1 - z1 z2`` and ``l2 = (1 - z1)(1 - z2) / T``, computed
per update so a varying period keeps the same time constants. The estimate of the physical
acceleration is ``a_cmd + d``. The MPC plans with ``a0 = a_cmd + d`` and commands ``a_mpc - d``
(:class:`mission_service.core.mpc.MpcInput.disturbance_m_s2`), so a constant disturbance leaves
no steady tracking error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mission_service.types import FloatArray


@dataclass(frozen=True)
class ObserverParams:
    """Observer time constants (s) and a bound on the disturbance estimate (m/s^2)."""

    velocity_time_constant_s: float = 0.1
    disturbance_time_constant_s: float = 0.5
    max_disturbance_m_s2: float = 5.0

    def __post_init__(self) -> None:
        for name in ("velocity_time_constant_s", "disturbance_time_constant_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"ObserverParams.{name} must be finite and > 0, got {value}")
        if not self.max_disturbance_m_s2 >= 0.0:
            raise ValueError("ObserverParams.max_disturbance_m_s2 must be >= 0")


@dataclass(frozen=True, eq=False)
class DisturbanceEstimate:
    """The observer's state after an update, world ENU, each ``(3,)``."""

    velocity_m_s: FloatArray
    disturbance_m_s2: FloatArray
    acceleration_m_s2: FloatArray
    """Estimated physical acceleration ``a_cmd + d``."""


def observer_gains(dt_s: float, params: ObserverParams) -> tuple[float, float]:
    """``(l1, l2)`` placing the error poles at ``exp(-dt / tau_v)``, ``exp(-dt / tau_d)``."""
    z1 = math.exp(-dt_s / params.velocity_time_constant_s)
    z2 = math.exp(-dt_s / params.disturbance_time_constant_s)
    return 1.0 - z1 * z2, (1.0 - z1) * (1.0 - z2) / dt_s


class DisturbanceObserver:
    """The observer with its explicit state (``estimate``, None before the first update)."""

    def __init__(self, params: ObserverParams | None = None) -> None:
        self.params = params if params is not None else ObserverParams()
        self.estimate: DisturbanceEstimate | None = None

    def update(
        self,
        velocity_m_s: FloatArray,
        commanded_acc_m_s2: FloatArray,
        dt_s: float,
        *,
        frozen: bool = False,
    ) -> DisturbanceEstimate:
        """One predict-correct step (per axis, on Python floats: about 10 us in the control loop).

        ``velocity_m_s`` is the velocity measured now, ``commanded_acc_m_s2`` the acceleration
        commanded over the last ``dt_s``. The first call (or a non-finite input, or dt <= 0, or
        ``frozen``: on the ground, where the commanded acceleration meets the ground's reaction
        and no disturbance may be learnt) initialises ``v = y``, keeps the previous ``d`` (zero
        at first).
        """
        y = np.asarray(velocity_m_s, dtype=np.float64).tolist()
        a_cmd = np.asarray(commanded_acc_m_s2, dtype=np.float64).tolist()
        prev = self.estimate
        d_prev = [0.0, 0.0, 0.0] if prev is None else prev.disturbance_m_s2.tolist()
        finite = math.isfinite(dt_s) and dt_s > 0.0 and all(map(math.isfinite, y + a_cmd))
        if prev is None or not finite or frozen:
            v = [c if math.isfinite(c) else 0.0 for c in y]
            d = d_prev
            a_safe = [c if math.isfinite(c) else 0.0 for c in a_cmd]
        else:
            l1, l2 = observer_gains(dt_s, self.params)
            limit = self.params.max_disturbance_m_s2
            v, d = [], []
            for v_old, a_i, d_i, y_i in zip(
                prev.velocity_m_s.tolist(), a_cmd, d_prev, y, strict=True
            ):
                v_pred = v_old + dt_s * (a_i + d_i)
                innovation = y_i - v_pred
                v.append(v_pred + l1 * innovation)
                d.append(min(max(d_i + l2 * innovation, -limit), limit))
            a_safe = a_cmd
        self.estimate = DisturbanceEstimate(
            np.array(v), np.array(d), np.array([a + di for a, di in zip(a_safe, d, strict=True)])
        )
        return self.estimate
