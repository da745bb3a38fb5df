"""Vehicle parameters of the simulated quadrotor (units in the field names)."""

from __future__ import annotations

import math
from dataclasses import dataclass

GRAVITY_M_S2 = 9.80665
"""Standard gravity, the g of eq. 2.3."""


@dataclass(frozen=True)
class VehicleParams:
    """The quadrotor as the physics sees it (eq. 2.1-2.3 plus actuator lags, drag and wind).

    ``hover_thrust`` is the normalised collective thrust that balances gravity: the
    mass-normalised thrust is ``f = g * u / hover_thrust``. ``tau_thrust_s`` and ``tau_rate_s``
    are the first-order time constants of the thrust and body-rate responses;
    ``drag_1_s`` the linear drag coefficient on the air-relative velocity
    (``a_drag = -drag_1_s * (v - wind)``); ``wind_ned_m_s`` a constant wind; ``max_rate_rad_s``
    clips every body-rate setpoint per axis; ``noise_m`` the standard deviation of the position
    noise on the reported state (the physics itself is noise-free).
    """

    hover_thrust: float = 0.5
    tau_thrust_s: float = 0.03
    tau_rate_s: float = 0.02
    drag_1_s: float = 0.05
    wind_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    max_rate_rad_s: float = 20.0
    noise_m: float = 0.0
    gravity_m_s2: float = GRAVITY_M_S2

    def __post_init__(self) -> None:
        if not 0.0 < self.hover_thrust <= 1.0:
            raise ValueError(f"hover_thrust must be in (0, 1], got {self.hover_thrust}")
        for name in ("tau_thrust_s", "tau_rate_s", "max_rate_rad_s", "gravity_m_s2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        for name in ("drag_1_s", "noise_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be non-negative and finite, got {value}")
        if len(self.wind_ned_m_s) != 3 or not all(math.isfinite(w) for w in self.wind_ned_m_s):
            raise ValueError(f"wind_ned_m_s must be three finite numbers, got {self.wind_ned_m_s}")
