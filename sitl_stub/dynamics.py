"""Quadrotor rigid-body physics, NED world / FRD body, no I/O (thesis eq. 2.1-2.3).

State: position and velocity (NED, local to the autopilot origin), the attitude quaternion
``q = (w, x, y, z)`` rotating FRD body vectors into NED (eq. 2.1: ``v_NED = U v_FRD``), the FRD
body rates and the actual (lagged) normalised thrust.

Per physics step of length ``h`` with commands ``u`` (thrust) and ``w_c`` (rates):

- first-order actuators, integrated exactly: ``x(h) = x_c + (x0 - x_c) exp(-h / tau)``;
- attitude (eq. 2.2, ``U' = U [w]x``) by the exponential map of the exactly integrated rate,
  ``phi = w_c h + (w0 - w_c) tau (1 - exp(-h / tau))``, ``q1 = q0 * exp(phi)``;
- translation (eq. 2.3 in NED, thrust along ``-z_body``) by RK4 on
  ``p' = v``, ``v' = U (0, 0, -g u / hover_thrust) + (0, 0, g) - drag (v - wind)``, the thrust
  vector interpolated linearly between the start and the end of the step;
- ground contact: the vehicle never goes below ``ground_down_m(n, e)``; at contact the downward
  velocity is zeroed, and while the thrust cannot lift it, it rests: zero velocity and rates,
  attitude levelled to its yaw.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sitl_stub.params import VehicleParams

FloatArray = NDArray[np.float64]
GroundFn = Callable[[float, float], float]
"""``ground_down_m(north_m, east_m) -> down_m`` of the ground under a local point."""

DEFAULT_RATE_HZ = 250.0
"""Default physics rate: a 4 ms step, as PX4's Gazebo worlds (``max_step_size`` 0.004); the
actuators and the attitude are integrated exactly, the translation by RK4."""


def flat_ground(north_m: float, east_m: float) -> float:
    """Flat ground at the local origin: ``d = 0`` everywhere."""
    return 0.0


def quat_mul(a: FloatArray, b: FloatArray) -> FloatArray:
    """Hamilton product ``a * b`` of ``(w, x, y, z)`` quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_exp(rotvec: FloatArray) -> FloatArray:
    """Exponential map (eq. 2.2): ``exp(phi) = (cos(|phi|/2), sin(|phi|/2) phi/|phi|)``."""
    angle = math.hypot(rotvec[0], rotvec[1], rotvec[2])
    if angle < 1e-12:
        return np.array([1.0, 0.5 * rotvec[0], 0.5 * rotvec[1], 0.5 * rotvec[2]])
    s = math.sin(0.5 * angle) / angle
    return np.array([math.cos(0.5 * angle), s * rotvec[0], s * rotvec[1], s * rotvec[2]])


def cross3(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a x b`` of 3-vectors (np.cross costs ~20 us per call on small arrays)."""
    ax, ay, az = float(a[0]), float(a[1]), float(a[2])
    bx, by, bz = float(b[0]), float(b[1]), float(b[2])
    return np.array([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx])


def quat_yaw_rad(q: FloatArray) -> float:
    """Yaw (rotation about NED down) of ``q``: ``atan2(2(wz + xy), 1 - 2(y^2 + z^2))``."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_from_yaw(yaw_rad: float) -> FloatArray:
    """The level attitude heading ``yaw_rad``: ``(cos(yaw/2), 0, 0, sin(yaw/2))``."""
    return np.array([math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad)])


@dataclass(frozen=True, eq=False)
class QuadState:
    """The vehicle's physical state (NED / FRD, local to the autopilot origin)."""

    position_ned_m: FloatArray = field(default_factory=lambda: np.zeros(3))
    velocity_ned_m_s: FloatArray = field(default_factory=lambda: np.zeros(3))
    attitude_q: FloatArray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    body_rates_frd_rad_s: FloatArray = field(default_factory=lambda: np.zeros(3))
    thrust_norm: float = 0.0
    on_ground: bool = False


def quat_rotate(q: tuple[float, ...], v: tuple[float, float, float]) -> tuple[float, float, float]:
    """Body vector to world (eq. 2.1), in Python floats: ``q v q* = v + w t + r x t`` with
    ``t = 2 r x v``."""
    w, x, y, z = q
    vx, vy, vz = v
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


def physics_step(
    params: VehicleParams,
    state: QuadState,
    thrust_cmd: float,
    rates_cmd_frd_rad_s: FloatArray,
    dt_s: float,
    ground_down_m: GroundFn = flat_ground,
) -> QuadState:
    """One physics step of length ``dt_s`` (see the module docstring for the equations).

    In Python floats, component by component: on 3-vectors that is a third of numpy's cost, and
    the stub runs this at 250 Hz, 5 times per 50 Hz control tick)."""
    u_cmd = min(max(float(thrust_cmd), 0.0), 1.0)
    r_max = params.max_rate_rad_s
    w_cmd = [min(max(float(c), -r_max), r_max) for c in rates_cmd_frd_rad_s]
    g = params.gravity_m_s2
    tau_w = params.tau_rate_s
    decay_t = math.exp(-dt_s / params.tau_thrust_s)
    decay_w = math.exp(-dt_s / tau_w)
    u0 = state.thrust_norm
    u1 = u_cmd + (u0 - u_cmd) * decay_t
    w0 = state.body_rates_frd_rad_s.tolist()
    w1 = [c + (a - c) * decay_w for a, c in zip(w0, w_cmd, strict=True)]
    phi = np.array(
        [c * dt_s + (a - c) * tau_w * (1.0 - decay_w) for a, c in zip(w0, w_cmd, strict=True)]
    )
    q0 = state.attitude_q
    q1 = quat_mul(q0, quat_exp(phi))
    q1 = q1 / math.hypot(q1[0], q1[1], q1[2], q1[3])

    scale = -g / params.hover_thrust
    f0 = quat_rotate(tuple(q0.tolist()), (0.0, 0.0, scale * u0))
    f1 = quat_rotate(tuple(q1.tolist()), (0.0, 0.0, scale * u1))
    k = params.drag_1_s
    h = dt_s
    p1: list[float] = []
    v1: list[float] = []
    for i, (p0, v0, wind) in enumerate(
        zip(
            state.position_ned_m.tolist(),
            state.velocity_ned_m_s.tolist(),
            params.wind_ned_m_s,
            strict=True,
        )
    ):
        # RK4 on p' = v, v' = f(t) + gravity - k (v - wind), f linear over the step
        g_i = g if i == 2 else 0.0
        fm = 0.5 * (f0[i] + f1[i])
        k1v = f0[i] + g_i - k * (v0 - wind)
        k2p = v0 + 0.5 * h * k1v
        k2v = fm + g_i - k * (k2p - wind)
        k3p = v0 + 0.5 * h * k2v
        k3v = fm + g_i - k * (k3p - wind)
        k4p = v0 + h * k3v
        k4v = f1[i] + g_i - k * (k4p - wind)
        p1.append(p0 + (h / 6.0) * (v0 + 2.0 * k2p + 2.0 * k3p + k4p))
        v1.append(v0 + (h / 6.0) * (k1v + 2.0 * k2v + 2.0 * k3v + k4v))

    ground_d = float(ground_down_m(p1[0], p1[1]))
    on_ground = p1[2] >= ground_d
    if on_ground:
        p1[2] = ground_d
        v1[2] = min(v1[2], 0.0)
        if -f1[2] <= g:
            v1 = [0.0, 0.0, 0.0]
            w1 = [0.0, 0.0, 0.0]
            q1 = quat_from_yaw(quat_yaw_rad(q1))
    return QuadState(
        position_ned_m=np.array(p1),
        velocity_ned_m_s=np.array(v1),
        attitude_q=q1,
        body_rates_frd_rad_s=np.array(w1),
        thrust_norm=u1,
        on_ground=on_ground,
    )


class Simulator:
    """The physics with its clock, ground and seeded sensor noise (in-process API).

    ``Simulator(params, state=..., ground_down_m=..., rate_hz=250, seed=0)``; ``step(u, rates,
    dt)`` holds the thrust ``u`` in [0, 1] and the FRD body-rate setpoints (rad/s) for ``dt``
    seconds of sim time, split into equal physics steps no longer than ``1 / rate_hz``, and
    returns the true state; ``measured()`` is the state as the autopilot reports it (position
    noise of ``params.noise_m``). ``mission-service simulate --model rigid`` drives this class.
    """

    def __init__(
        self,
        params: VehicleParams,
        *,
        state: QuadState | None = None,
        ground_down_m: GroundFn = flat_ground,
        rate_hz: float = DEFAULT_RATE_HZ,
        seed: int = 0,
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz >= 250.0):
            raise ValueError(f"physics rate must be at least 250 Hz, got {rate_hz}")
        self.params = params
        self.ground_down_m = ground_down_m
        self.rate_hz = rate_hz
        self._rng = np.random.default_rng(seed)
        self._t_s = 0.0
        initial = state if state is not None else QuadState()
        self._state = settle_on_ground(initial, ground_down_m)

    @property
    def t_s(self) -> float:
        """Sim time since start, seconds."""
        return self._t_s

    @property
    def state(self) -> QuadState:
        """The true state."""
        return self._state

    def step(self, thrust_norm: float, body_rates_frd_rad_s: ArrayLike, dt_s: float) -> QuadState:
        """Advance ``dt_s`` of sim time under constant commands; returns the new true state."""
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ValueError(f"dt_s must be non-negative and finite, got {dt_s}")
        n = max(1, math.ceil(dt_s * self.rate_hz - 1e-9))
        h = dt_s / n
        rates = np.asarray(body_rates_frd_rad_s, dtype=np.float64)
        for _ in range(n):
            self._state = physics_step(
                self.params, self._state, thrust_norm, rates, h, self.ground_down_m
            )
        self._t_s += dt_s
        return self._state

    def measured(self) -> QuadState:
        """The reported state: the true one with Gaussian position noise of ``noise_m``."""
        if self.params.noise_m == 0.0:
            return self._state
        noise = self._rng.normal(0.0, self.params.noise_m, 3)
        return replace(self._state, position_ned_m=self._state.position_ned_m + noise)


def settle_on_ground(state: QuadState, ground_down_m: GroundFn) -> QuadState:
    """Lift a state that starts below the ground onto it (at rest, level); others unchanged."""
    p = state.position_ned_m
    ground_d = float(ground_down_m(float(p[0]), float(p[1])))
    if p[2] < ground_d:
        return state
    return replace(
        state,
        position_ned_m=np.array([p[0], p[1], ground_d]),
        velocity_ned_m_s=np.zeros(3),
        body_rates_frd_rad_s=np.zeros(3),
        attitude_q=quat_from_yaw(quat_yaw_rad(state.attitude_q)),
        on_ground=True,
    )
