"""Land detectors in the manner of PX4 and ArduCopter, pure (sim time passed in, no I/O).

Both decide "landed" from what the autopilot commands and measures, never from ground contact
in the physics: a vehicle resting on the ground with its motors near hover is *in the air* to
them, and so is one whose thrust has not been brought down yet.

PX4 (``src/modules/land_detector/MulticopterLandDetector.cpp``, ``LandDetector.cpp``): three
stages, each a hysteresis that turns true once its condition has held for
``LNDMC_TRIG_TIME / 3`` and false at once when it fails (``systemlib::Hysteresis``):

1. ground contact: thrust ``u <= MPC_THR_MIN + 0.3 (MPC_THR_HOVER - MPC_THR_MIN)``, no vertical
   motion ``|v_d| <= LNDMC_Z_VEL_MAX`` (x 2.5 once maybe-landed), no horizontal motion
   ``|v_ne| <= LNDMC_XY_VEL_MAX``; where the climb rate is controlled (the autopilot's own
   position modes) it also needs a commanded descent, unless already maybe-landed;
2. maybe landed: ground contact, roll/pitch rates ``|w_xy| <= LNDMC_ROT_MAX`` (x 2.5 once
   maybe-landed) and minimal thrust: ``u <= MPC_THR_MIN + 0.1 (MPC_THR_HOVER - MPC_THR_MIN)``
   with climb-rate control, ``u <= MPC_MANTHR_MIN + 0.01`` without it (OFFBOARD attitude or
   rate setpoints);
3. landed: maybe landed.

Disarmed, every stage's condition is true. PX4's free-fall stage and its distance-to-ground
check (no range finder here) are left out.

ArduCopter (``ArduCopter/land_detector.cpp``, constants from ``ArduCopter/config.h``): once
landed (``land_complete``) it stays so until the throttle output exceeds
``get_non_takeoff_throttle() = MOT_THST_HOVER / 2``; until then it is landed once, for
``LAND_DETECTOR_TRIGGER_SEC`` = 1 s without a break, the motors are at their lower limit (here:
``u <= 0.125 MOT_THST_HOVER``, the "less than 12.5% hover throttle" of the source's comment),
the 1 Hz low-passed acceleration ``|a| <= LAND_DETECTOR_ACCEL_MAX`` = 1 m/s^2 and
``|v_d| < LAND_DETECTOR_VEL_Z_MAX`` = 1 m/s; "maybe landed" after
``LAND_DETECTOR_MAYBE_TRIGGER_SEC`` = 0.2 s of the same. Disarmed it is landed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sitl_stub.dynamics import FloatArray

PX4_WIDEN = 2.5
"""PX4 widens the vertical-speed and rotation thresholds by this once maybe-landed."""
PX4_LOW_THRUST_FRACTION = 0.3
PX4_MIN_THRUST_FRACTION = 0.1
PX4_MANUAL_MARGIN = 0.01
AP_TRIGGER_S = 1.0
AP_MAYBE_TRIGGER_S = 0.2
AP_ACCEL_MAX_M_S2 = 1.0
AP_VEL_Z_MAX_M_S = 1.0
AP_ACCEL_CUTOFF_HZ = 1.0
AP_LOWER_LIMIT_FRACTION = 0.125


@dataclass(frozen=True)
class LandInputs:
    """What a land detector looks at on one update.

    ``thrust`` is the collective thrust the autopilot commanded last (its actuator output, in
    [0, 1]); ``climb_rate_control`` is True in the autopilot's own position/altitude modes and
    ``descending`` when such a mode commands a descent (PX4's ``_in_descend``).
    """

    t_s: float
    armed: bool
    thrust: float
    velocity_ned_m_s: FloatArray
    body_rates_frd_rad_s: FloatArray
    climb_rate_control: bool
    descending: bool


@dataclass(frozen=True)
class Px4LandParams:
    """The PX4 parameters the detector reads (PX4 defaults)."""

    thr_hover: float = 0.5  # MPC_THR_HOVER
    thr_min: float = 0.12  # MPC_THR_MIN
    manthr_min: float = 0.08  # MPC_MANTHR_MIN
    trig_time_s: float = 1.0  # LNDMC_TRIG_TIME
    z_vel_max_m_s: float = 0.25  # LNDMC_Z_VEL_MAX
    xy_vel_max_m_s: float = 1.5  # LNDMC_XY_VEL_MAX
    rot_max_deg_s: float = 20.0  # LNDMC_ROT_MAX


class Hysteresis:
    """PX4's ``systemlib::Hysteresis`` with a delay only from false to true: the state turns
    true once the condition has held for ``delay_s``, and false as soon as it fails."""

    def __init__(self, state: bool) -> None:
        self.state = state
        self._since_s: float | None = None

    def update(self, condition: bool, t_s: float, delay_s: float) -> bool:
        """Feed the condition at ``t_s``; the new state."""
        if not condition:
            self.state = False
            self._since_s = None
        elif not self.state:
            if self._since_s is None:
                self._since_s = t_s
            if t_s - self._since_s >= delay_s - 1e-9:
                self.state = True
                self._since_s = None
        return self.state


class Px4LandDetector:
    """PX4's multicopter land detector (module docstring); starts landed."""

    def __init__(self) -> None:
        self._ground_contact = Hysteresis(True)
        self._maybe_landed = Hysteresis(True)
        self._landed = Hysteresis(True)

    @property
    def landed(self) -> bool:
        """``vehicle_land_detected.landed``."""
        return self._landed.state

    @property
    def maybe_landed(self) -> bool:
        """``vehicle_land_detected.maybe_landed``."""
        return self._maybe_landed.state

    @property
    def ground_contact(self) -> bool:
        """``vehicle_land_detected.ground_contact``."""
        return self._ground_contact.state

    def update(self, x: LandInputs, p: Px4LandParams) -> None:
        """One detector cycle: ground contact, then maybe landed, then landed."""
        stage_s = p.trig_time_s / 3.0
        contact = maybe = True
        if x.armed:
            widen = PX4_WIDEN if self._maybe_landed.state else 1.0
            v = x.velocity_ned_m_s
            still = abs(float(v[2])) <= p.z_vel_max_m_s * widen and (
                math.hypot(float(v[0]), float(v[1])) <= p.xy_vel_max_m_s
            )
            low = x.thrust <= p.thr_min + (p.thr_hover - p.thr_min) * PX4_LOW_THRUST_FRACTION
            if x.climb_rate_control and not (self._maybe_landed.state or self._landed.state):
                low = low and x.descending
            contact = low and still
        self._ground_contact.update(contact, x.t_s, stage_s)
        if x.armed:
            widen = PX4_WIDEN if self._maybe_landed.state else 1.0
            if x.climb_rate_control:
                minimal = p.thr_min + (p.thr_hover - p.thr_min) * PX4_MIN_THRUST_FRACTION
            else:
                minimal = p.manthr_min + PX4_MANUAL_MARGIN
            w = x.body_rates_frd_rad_s
            rotation = math.hypot(float(w[0]), float(w[1]))
            maybe = (
                x.thrust <= minimal
                and rotation <= math.radians(p.rot_max_deg_s) * widen
                and self._ground_contact.state
            )
        self._maybe_landed.update(maybe, x.t_s, stage_s)
        self._landed.update(self._maybe_landed.state if x.armed else True, x.t_s, stage_s)


class ArduCopterLandDetector:
    """ArduCopter's ``update_land_detector`` (module docstring); starts landed."""

    def __init__(self) -> None:
        self.landed = True
        """``ap.land_complete``."""
        self._since_s: float | None = None
        self._accel_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._last: tuple[float, FloatArray] | None = None
        self._t_s = -math.inf

    @property
    def maybe_landed(self) -> bool:
        """``ap.land_complete_maybe``."""
        since = self._since_s
        return self.landed or (since is not None and self._t_s - since >= AP_MAYBE_TRIGGER_S)

    @property
    def accel_filtered_m_s2(self) -> float:
        """``|land_accel_ef_filter|``: the 1 Hz low-passed earth-frame acceleration."""
        return math.hypot(*self._accel_m_s2)

    def clear(self) -> None:
        """``set_land_complete(false)`` (GUIDED takes off on a positive thrust)."""
        self.landed = False
        self._since_s = None

    def update(self, x: LandInputs, hover_thrust: float) -> None:
        """One detector cycle; the acceleration is the filtered difference of velocities,
        ``a_f += alpha (dv/dt - a_f)`` with ``alpha = dt / (dt + 1 / (2 pi f_c))``."""
        self._filter_accel(x.t_s, x.velocity_ned_m_s)
        self._t_s = x.t_s
        if not x.armed:
            self.landed, self._since_s = True, None
            return
        if self.landed:
            if x.thrust > hover_thrust / 2.0:
                self.clear()
            return
        conditions = (
            x.thrust <= AP_LOWER_LIMIT_FRACTION * hover_thrust
            and self.accel_filtered_m_s2 <= AP_ACCEL_MAX_M_S2
            and abs(float(x.velocity_ned_m_s[2])) < AP_VEL_Z_MAX_M_S
        )
        if not conditions:
            self._since_s = None
            return
        if self._since_s is None:
            self._since_s = x.t_s
        if x.t_s - self._since_s >= AP_TRIGGER_S - 1e-9:
            self.landed, self._since_s = True, None

    def _filter_accel(self, t_s: float, v: FloatArray) -> None:
        last = self._last
        self._last = (t_s, v.copy())
        if last is None or t_s <= last[0]:
            return
        dt = t_s - last[0]
        alpha = dt / (dt + 1.0 / (2.0 * math.pi * AP_ACCEL_CUTOFF_HZ))
        raw = (v - last[1]) / dt
        ax, ay, az = self._accel_m_s2
        self._accel_m_s2 = (
            ax + alpha * (float(raw[0]) - ax),
            ay + alpha * (float(raw[1]) - ay),
            az + alpha * (float(raw[2]) - az),
        )
