"""Telemetry health as pure functions of the state's age, and the sanity check of a new sample.

From the age ``a`` of the newest accepted LOCAL_POSITION_NED (``[mavlink]`` thresholds):

* ``a <= bridge_after_s``: FRESH, the MPC flies on it;
* ``bridge_after_s < a <= state_timeout_s``: BRIDGED, the MPC flies on the prediction of the
  MPC's own model with zero jerk (eq. 2.6-2.10): ``p + v a + acc a^2 / 2``, ``v + acc a``, with
  ``acc`` the last commanded acceleration;
* ``state_timeout_s < a <= link_loss_s``: STALE, the braking fallback is sent on that prediction;
* ``a > link_loss_s``: LOST, nothing is sent, so that the autopilot's own offboard-loss failsafe
  takes over.

A new sample is implausible (and treated as if it had not arrived) when a number is not finite,
or when its position is farther from the previous sample's prediction than the acceleration
bound allows in the elapsed time: ``|p - (p0 + v0 dt)| > acc_max dt^2 / 2 + margin``, or its
velocity jumps by more than ``acc_max dt + velocity_margin``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from mission_service.types import FloatArray


class StateQuality(StrEnum):
    """How the director may use the newest state (module docstring)."""

    FRESH = "fresh"
    BRIDGED = "bridged"
    STALE = "stale"
    LOST = "lost"


@dataclass(frozen=True)
class StateThresholds:
    """Ages (s) at which a state is bridged, replaced by the brake, and the link given up."""

    bridge_after_s: float = 0.1
    state_timeout_s: float = 0.3
    link_loss_s: float = 0.5

    def __post_init__(self) -> None:
        values = (self.bridge_after_s, self.state_timeout_s, self.link_loss_s)
        if not all(math.isfinite(v) and v > 0.0 for v in values):
            raise ValueError(f"state thresholds must be positive and finite, got {values}")
        if not self.bridge_after_s <= self.state_timeout_s <= self.link_loss_s:
            raise ValueError("need bridge_after_s <= state_timeout_s <= link_loss_s")


def classify_age(age_s: float, thresholds: StateThresholds) -> StateQuality:
    """The quality of a state ``age_s`` old (module docstring)."""
    if not age_s <= thresholds.link_loss_s:  # NaN is lost too
        return StateQuality.LOST
    if age_s > thresholds.state_timeout_s:
        return StateQuality.STALE
    if age_s > thresholds.bridge_after_s:
        return StateQuality.BRIDGED
    return StateQuality.FRESH


def predict(
    position_m: FloatArray, velocity_m_s: FloatArray, acceleration_m_s2: FloatArray, age_s: float
) -> tuple[FloatArray, FloatArray]:
    """The zero-jerk prediction ``(p + v a + acc a^2 / 2, v + acc a)`` after ``age_s``."""
    a = max(age_s, 0.0)
    p = position_m + velocity_m_s * a + 0.5 * acceleration_m_s2 * a * a
    return p, velocity_m_s + acceleration_m_s2 * a


@dataclass(frozen=True)
class Plausibility:
    """The bound of :func:`is_plausible`: the vehicle's acceleration limit and a margin."""

    acc_max_m_s2: float = 20.0
    margin_m: float = 1.0
    """Position noise and autopilot estimator corrections allowed on top of the physics."""
    velocity_margin_m_s: float = 5.0
    """... and velocity steps (a touchdown stops a 1 m/s descent at once)."""
    min_dt_s: float = 0.02


def is_plausible(
    previous: tuple[FloatArray, FloatArray] | None,
    position_m: FloatArray,
    velocity_m_s: FloatArray,
    dt_s: float,
    bound: Plausibility,
) -> bool:
    """False for a non-finite sample or a jump the physics cannot make (module docstring)."""
    if not (np.isfinite(position_m).all() and np.isfinite(velocity_m_s).all()):
        return False
    if previous is None:
        return True
    p0, v0 = previous
    dt = max(dt_s, bound.min_dt_s)
    dp = float(np.linalg.norm(position_m - (p0 + v0 * dt)))
    dv = float(np.linalg.norm(velocity_m_s - v0))
    return (
        dp <= 0.5 * bound.acc_max_m_s2 * dt * dt + bound.margin_m
        and dv <= bound.acc_max_m_s2 * dt + bound.velocity_margin_m_s
    )
