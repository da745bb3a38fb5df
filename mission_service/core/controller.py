"""One control step, shared by the offline simulation and the daemon.

reference window (trajectory) -> MPC (jerk, acceleration; eq. 3.1-3.7) -> setpoint conversion
(thrust, attitude, body rates; eq. 2.3-2.5). The acceleration state is not measured by the
autopilot: it is the last commanded acceleration; a disturbance observer adds offset-free tracking.
Pure: time comes in as an argument.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mission_service.core.estimator import DisturbanceObserver
from mission_service.core.flatness import FlatnessParams, attitude_rate_setpoint
from mission_service.core.mpc import MpcInput, MpcOutput, MpcParams, MpcTracker
from mission_service.core.profiles import ReferenceSource
from mission_service.core.rotations import yaw_of_quat
from mission_service.types import AttitudeRateSetpoint, FloatArray, ReferenceWindow


@dataclass(frozen=True, eq=False)
class ControlCommand:
    """What one step decided, with the diagnostics the log and the status need."""

    t_s: float
    setpoint: AttitudeRateSetpoint
    jerk_m_s3: FloatArray
    acceleration_m_s2: FloatArray
    reference_m: FloatArray
    floor_z_m: float
    mpc: MpcOutput


class FlightController:
    """Tracks a :class:`Trajectory`; holds the last command as the acceleration estimate."""

    def __init__(
        self,
        mpc_params: MpcParams,
        flat_params: FlatnessParams,
        *,
        tracking_bound_m: float = 0.3,
        yaw_rad: float | None = None,
    ) -> None:
        self._mpc = MpcTracker(mpc_params)
        self._params = mpc_params
        self._flat = flat_params
        self._observer = DisturbanceObserver()
        self._tracking_bound_m = tracking_bound_m
        self._acc_cmd = np.zeros(3)
        self._yaw_rad = yaw_rad

    @property
    def params(self) -> MpcParams:
        """The MPC parameters (bounds used for the log's violation counts)."""
        return self._params

    @property
    def last_acceleration_m_s2(self) -> FloatArray:
        """The acceleration commanded last (the model's acceleration state)."""
        return self._acc_cmd

    def reset(self, acceleration_m_s2: FloatArray | None = None) -> None:
        """Forget the command history (after a mode change or a link gap)."""
        self._acc_cmd = np.zeros(3) if acceleration_m_s2 is None else np.array(acceleration_m_s2)
        self._observer = DisturbanceObserver()

    def window(self, trajectory: ReferenceSource, t_s: float) -> ReferenceWindow:
        """The reference over the horizon starting at ``t_s``."""
        return trajectory.window(
            t_s, self._params.dt_s, self._params.horizon, self._tracking_bound_m
        )

    def step(
        self,
        t_s: float,
        position_m: FloatArray,
        velocity_m_s: FloatArray,
        trajectory: ReferenceSource,
        attitude_q: FloatArray | None = None,
        *,
        on_ground: bool = False,
    ) -> ControlCommand:
        """Advance one control period from the measured state at ``t_s``; ``on_ground`` freezes
        the disturbance observer (the ground, not a disturbance, holds the vehicle)."""
        window = self.window(trajectory, t_s)
        estimate = self._observer.update(
            velocity_m_s, self._acc_cmd, self._params.period_s, frozen=on_ground
        )
        out = self._mpc.step(
            MpcInput(
                position_m=np.asarray(position_m, dtype=np.float64),
                velocity_m_s=np.asarray(velocity_m_s, dtype=np.float64),
                acceleration_m_s2=self._acc_cmd,
                disturbance_m_s2=estimate.disturbance_m_s2,
            ),
            window,
        )
        acc_cmd = out.acceleration_m_s2
        self._acc_cmd = acc_cmd
        if self._yaw_rad is None:
            self._yaw_rad = float(yaw_of_quat(attitude_q)) if attitude_q is not None else 0.0
        setpoint = attitude_rate_setpoint(
            self._flat, acc_cmd, out.jerk_m_s3, self._yaw_rad, 0.0, attitude_q
        )
        return ControlCommand(
            t_s=t_s,
            setpoint=setpoint,
            jerk_m_s3=out.jerk_m_s3,
            acceleration_m_s2=acc_cmd,
            reference_m=window.position_m[0],
            floor_z_m=float(window.floor_z_m[0]) if window.floor_z_m.size else math.nan,
            mpc=out,
        )
