"""The MPC tracker: a jerk-input triple integrator per axis, solved with OSQP (thesis ch. 2-3).

Model (eq. 2.6-2.10), per decoupled world axis, state ``x = (p, v, a)``, input jerk ``j``::

    x[k+1] = A x[k] + B j[k],  A = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]],
                               B = [dt^3/6, dt^2/2, dt]

Condensed over the horizon, ``x[k] = A^k x0 + sum_{i<k} A^(k-1-i) B j[i]`` (k = 1..Np), so the
only decision variables are the Np jerks of each axis (plus slacks, below).

Cost forms (``MpcParams.cost``):

* ``"thesis"``: eq. (3.1) as printed, ``sum_{i=1..Np} (p_ref[i] - p[i])^2 + gamma sum_i j[i]^2``.
  Measured in closed loop on the ideal model (tests/unit/test_mpc.py, a 10 m circle at 2 m/s with
  a sinusoidal z, control period 0.02 s, 30 s): with Np = 5 and dt = 0.1 s the loop is unstable
  and ends in a limit cycle held by the jerk/acceleration boxes, max error 2.2 m; with dt =
  0.05 s it drifts away, 68 m after 30 s (the "tracking" form: 0.1 mm). The reason: only position
  is penalised, over 0.5 s, and nothing past the horizon, so each solve happily ends the horizon
  with a large velocity/acceleration that the next solve has to fight; the receding-horizon loop
  of a third-order integrator with that short horizon is unstable. The form is kept for
  comparison only.
* ``"tracking"`` (default): ``sum_{k=1..Np-1} e[k]^T Q e[k] + e[Np]^T P_f e[Np]
  + gamma sum_{k=0..Np-1} (j[k] - j_ref[k])^2`` with ``e = x - x_ref`` (position, velocity and
  acceleration errors), ``Q = diag(w_pos, w_vel, w_acc)``, ``j_ref[k] = (a_ref[k+1] - a_ref[k])/dt``
  and ``P_f`` the solution of the discrete algebraic Riccati equation
  (``scipy.linalg.solve_discrete_are(A, B, Q, gamma)``). With that terminal cost the
  unconstrained MPC *is* the infinite-horizon LQR (the tail cost past Np is exactly
  ``e^T P_f e``), so the closed loop inherits the LQR's stability; with constraints active it is
  the standard stabilising terminal-cost MPC. The jerk reference makes a reference that is a
  trajectory of the model a zero-cost, zero-error solution.

Constraints (per step k of the horizon):

* jerk (3.4): ``|j[k]| <= jerk_max`` (hard; OSQP's tolerance is clipped off the output).
* acceleration boxes (3.6): x, y ``|a| <= acc_xy_max``, z ``acc_z_min <= a <= acc_z_max``. The
  boxes are derived so that every point of them satisfies the thrust limit (3.2)
  ``f_min <= |a + g e_z| <= f_max``: ``acc_z_min = max(-acc_max, f_min - g)`` gives the lower
  half; for the upper half the worst point is the corner ``(acc_xy_max, acc_xy_max,
  acc_z_max)``, so we need ``2 acc_xy_max^2 + (g + acc_z_max)^2 <= f_max^2``. The split gives
  all three axes the same upper bound ``s`` solving ``2 s^2 + (g + s)^2 = f_max^2``, i.e.
  ``s = (sqrt(3 f_max^2 - 2 g^2) - g) / 3`` (7.07 m/s^2 for f_max = 19.61, hover thrust 0.5):
  ``acc_z_max = min(acc_max, s)`` and ``acc_xy_max = min(acc_max,
  sqrt((f_max^2 - (g + acc_z_max)^2) / 2))``. (The single-axis formula
  ``sqrt(f_max^2 - (g + a_z)^2)`` would break the limit at the x-y corner.) The acceleration
  state is not measured, so each acceleration row carries a slack ``s_a[k] >= 0`` with cost
  ``acc_slack_weight (s + s^2)``: an estimated ``a0`` outside the box (possibly by more than
  ``dt * jerk_max``, which would make the second step infeasible too) stays feasible, and the
  exact (L1) penalty keeps the slacks at zero whenever the box can be met.
* terrain floor (3.7), z only: ``z[k] + s_f[k] >= floor_z[k]``, ``s_f >= 0``, cost
  ``floor_slack_weight (s + s^2)``, so the QP is always feasible; the violation of the predicted
  trajectory is reported as ``floor_slack_m``.

Disturbance (offset-free tracking, see :mod:`mission_service.core.estimator`): the model's
acceleration is the *physical* one, ``a = a_cmd + d``. ``MpcInput.acceleration_m_s2`` is the
commanded acceleration and ``MpcInput.disturbance_m_s2`` the estimate ``d``; the MPC plans with
``a0 = a_cmd + d`` and the acceleration boxes shifted by ``d`` (the boxes limit the thrust, that
is ``a_cmd``), and it returns the next command ``a_cmd + j * control_period``.

Solver: one OSQP problem per axis (``layout="per_axis"``, the default) or one block problem for
the three axes (``layout="block"``), set up once in ``MpcTracker.__init__``; each step only
updates ``q``, ``l``, ``u`` and solves, warm-started from the previous solution (OSQP's
``warm_starting``). The jerk variables are scaled by ``jerk_max`` inside the QP (``w = j /
jerk_max``) to bring their Hessian near the slacks'. Settings: ``eps_abs = eps_rel = 1e-6``,
``rho = 1``, ``polishing`` off, ``max_iter = 4000``, ``check_termination = 5``; on cold-started
random problems (tests) the per-axis jerks agree with a dense scipy solution to < 1e-3 m/s^3
(3e-4 measured); the block layout needs ``eps = 1e-7`` for that (its residuals are taken over
all axes). Measured in the benchmark's closed loop (2000 steps, shared 2-core machine): bare
OSQP 26 us median per step for the three axes (per_axis) vs 36 us (block), but the step itself
217 us vs 180 us median, the Python side of three OSQP wrapper calls dominating.
A ``solved inaccurate`` or ``maximum iterations reached`` iterate is used only if it violates
no constraint row by more than ``violation_tol``; any other status, a non-finite input or an
OSQP exception gives the braking fallback (``fallback=True``): the acceleration is driven toward
``-v / fallback_brake_time_s`` (clipped to the boxes) with jerk ``(a_des - a) / dt``, clipped to
``jerk_max``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import osqp
import scipy.linalg
import scipy.sparse as sp

from mission_service.config import Config
from mission_service.types import GRAVITY_M_S2, FloatArray, ReferenceWindow

CostForm = Literal["tracking", "thesis"]
QpLayout = Literal["per_axis", "block"]

_ACCEPTABLE_WITH_CHECK = frozenset(
    {osqp.SolverStatus.OSQP_SOLVED_INACCURATE, osqp.SolverStatus.OSQP_MAX_ITER_REACHED}
)
_Z_AXIS = 2


@dataclass(frozen=True)
class MpcParams:
    """Tracker parameters. Defaults: Table 3.1 (bounds), section 6.2 (gamma, Np = 5)."""

    dt_s: float = 0.1
    horizon: int = 5
    gamma: float = 0.001
    jerk_max_m_s3: float = 70.0
    acc_max_m_s2: float = 20.0
    f_min_m_s2: float = 5.0
    f_max_m_s2: float = GRAVITY_M_S2 / 0.5
    cost: CostForm = "tracking"
    control_period_s: float | None = None
    """The loop period at which ``step`` is called (the output acceleration is a0 + j * period);
    None means ``dt_s``."""
    w_pos: float = 1.0
    w_vel: float = 0.1
    w_acc: float = 0.001
    acc_slack_weight: float = 1.0e2
    floor_slack_weight: float = 1.0e3
    slack_quadratic_weight: float = 1.0e2
    layout: QpLayout = "per_axis"
    eps_abs: float = 1.0e-6
    eps_rel: float = 1.0e-6
    max_iter: int = 4000
    check_termination: int = 5
    polish: bool = False
    rho: float = 1.0
    violation_tol: float = 1.0e-3
    fallback_brake_time_s: float = 1.0

    def __post_init__(self) -> None:
        positive = {
            "dt_s": self.dt_s,
            "gamma": self.gamma,
            "jerk_max_m_s3": self.jerk_max_m_s3,
            "acc_max_m_s2": self.acc_max_m_s2,
            "f_min_m_s2": self.f_min_m_s2,
            "period_s": self.period_s,
            "acc_slack_weight": self.acc_slack_weight,
            "floor_slack_weight": self.floor_slack_weight,
            "fallback_brake_time_s": self.fallback_brake_time_s,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"MpcParams.{name} must be finite and > 0, got {value}")
        if self.horizon < 1 or self.max_iter < 1:
            raise ValueError("MpcParams.horizon and max_iter must be >= 1")
        if not self.f_min_m_s2 < GRAVITY_M_S2 < self.f_max_m_s2:
            raise ValueError(
                f"need f_min < g < f_max, got f_min={self.f_min_m_s2}, f_max={self.f_max_m_s2}"
            )
        if min(self.w_pos, self.w_vel, self.w_acc) < 0.0:
            raise ValueError("MpcParams weights must be >= 0")

    @classmethod
    def from_config(cls, cfg: Config) -> MpcParams:
        """The ``[mpc]`` section (control period = 1 / rate_hz, f_max = cfg.f_max_m_s2)."""
        m = cfg.mpc
        return cls(
            dt_s=m.dt,
            horizon=m.horizon,
            gamma=m.gamma,
            jerk_max_m_s3=m.jerk_max,
            acc_max_m_s2=m.acc_max,
            f_min_m_s2=m.f_min,
            f_max_m_s2=cfg.f_max_m_s2,
            cost=m.cost,
            control_period_s=1.0 / m.rate_hz,
        )

    @property
    def period_s(self) -> float:
        """The control period, resolved (``control_period_s`` or ``dt_s``)."""
        return self.dt_s if self.control_period_s is None else self.control_period_s

    @property
    def acc_z_max_m_s2(self) -> float:
        """``min(acc_max, s)``, ``s = (sqrt(3 f_max^2 - 2 g^2) - g) / 3`` (module doc, eq. 3.6)."""
        g, f = GRAVITY_M_S2, self.f_max_m_s2
        return min(self.acc_max_m_s2, (math.sqrt(3.0 * f * f - 2.0 * g * g) - g) / 3.0)

    @property
    def acc_xy_max_m_s2(self) -> float:
        """``min(acc_max, sqrt((f_max^2 - (g + acc_z_max)^2) / 2))`` (eq. 3.2, 3.6)."""
        top = GRAVITY_M_S2 + self.acc_z_max_m_s2
        return min(self.acc_max_m_s2, math.sqrt((self.f_max_m_s2**2 - top * top) / 2.0))

    @property
    def acc_z_min_m_s2(self) -> float:
        """``max(-acc_max, f_min - g)`` (eq. 3.6)."""
        return max(-self.acc_max_m_s2, self.f_min_m_s2 - GRAVITY_M_S2)

    @property
    def acc_lower_m_s2(self) -> FloatArray:
        """The lower acceleration bound per axis (x, y, z)."""
        return np.array([-self.acc_xy_max_m_s2, -self.acc_xy_max_m_s2, self.acc_z_min_m_s2])

    @property
    def acc_upper_m_s2(self) -> FloatArray:
        """The upper acceleration bound per axis (x, y, z)."""
        return np.array([self.acc_xy_max_m_s2, self.acc_xy_max_m_s2, self.acc_z_max_m_s2])


@dataclass(frozen=True, eq=False)
class MpcInput:
    """The current state, world ENU, each ``(3,)``.

    ``acceleration_m_s2`` is the commanded acceleration (the model's acceleration state minus the
    disturbance); ``disturbance_m_s2`` the estimated constant disturbance acceleration.
    """

    position_m: FloatArray
    velocity_m_s: FloatArray
    acceleration_m_s2: FloatArray
    disturbance_m_s2: FloatArray = field(default_factory=lambda: np.zeros(3))


@dataclass(frozen=True, eq=False)
class MpcOutput:
    """One step's answer.

    ``jerk_m_s3`` is the first planned jerk, ``acceleration_m_s2`` the commanded acceleration at
    the next control instant (``a0 + j * control_period``, clipped to the boxes).
    ``predicted[k, q, axis]`` is the predicted quantity q (0 position, 1 velocity, 2 physical
    acceleration) at row k = 0..Np. ``floor_slack_m`` is the largest floor violation of the
    prediction (0 when none), ``floor_margin_m`` the smallest ``z[k] - floor_z[k]``, k = 1..Np.
    """

    jerk_m_s3: FloatArray
    acceleration_m_s2: FloatArray
    predicted: FloatArray
    status: str
    iterations: int
    solve_us: float
    floor_slack_m: float
    floor_margin_m: float
    fallback: bool


_OSQP_INFTY = float(osqp.constant("OSQP_INFTY"))


def _update_and_solve(
    solver: osqp.OSQP, q: FloatArray, lo: FloatArray, hi: FloatArray
) -> tuple[FloatArray, Any]:
    """``update(q, l, u)`` + ``solve()`` on OSQP's extension object, without the wrapper's
    per-call bookkeeping (an ``importlib`` constant lookup in ``update``, two namespaces built in
    ``solve``: together more than the solve itself for this size). Same semantics: bounds are
    clipped to OSQP's infinity, the solution is copied out, ``info`` has ``status_val``,
    ``status``, ``iter`` and ``run_time``."""
    ext = getattr(solver, "_solver", None)
    if ext is None:  # another osqp layout: the public API
        solver.update(q=q, l=lo, u=hi)
        res = solver.solve(raise_error=False)
        return np.asarray(res.x), res.info
    ext.update_data_vec(q=q, l=np.maximum(lo, -_OSQP_INFTY), u=np.minimum(hi, _OSQP_INFTY))
    ext.solve()
    return np.array(ext.solution.x), ext.info


def model_matrices(dt_s: float) -> tuple[FloatArray, FloatArray]:
    """``A`` (3, 3) and ``B`` (3,) of the per-axis model, eq. (2.9)-(2.10)."""
    a = np.array([[1.0, dt_s, dt_s * dt_s / 2.0], [0.0, 1.0, dt_s], [0.0, 0.0, 1.0]])
    b = np.array([dt_s**3 / 6.0, dt_s**2 / 2.0, dt_s])
    return a, b


def rollout(x0: FloatArray, jerks: FloatArray, dt_s: float) -> FloatArray:
    """States ``(len(jerks) + 1, 3, n_axes)`` of eq. (2.8) from ``x0`` (3, n_axes), jerks (N, n)."""
    a, b = model_matrices(dt_s)
    out = np.empty((jerks.shape[0] + 1, *x0.shape))
    out[0] = x0
    for k in range(jerks.shape[0]):
        out[k + 1] = a @ out[k] + np.outer(b, jerks[k])
    return out


@dataclass(frozen=True, eq=False)
class AxisQp:
    """The condensed QP of one axis: ``min 1/2 z^T P z + q^T z``, ``l <= C z <= u``.

    ``z = (j[0..N-1], s_a[0..N-1][, s_f[0..N-1]])``. States ``x[k] = Phi[k-1] x0 + Gam[k-1] j``.
    Rows of ``C``: jerk box (N), acceleration upper with slack (N), lower with slack (N),
    ``s_a >= 0`` (N), and for the floor axis ``z + s_f >= floor`` (N), ``s_f >= 0`` (N).
    """

    params: MpcParams
    has_floor: bool
    P: FloatArray
    C: FloatArray
    phi: FloatArray
    gam: FloatArray
    stage: FloatArray
    lin_const: FloatArray

    @classmethod
    def build(cls, params: MpcParams, has_floor: bool) -> AxisQp:
        """Assemble ``P`` and ``C`` (constant) for the chosen cost form."""
        n = params.horizon
        a, b = model_matrices(params.dt_s)
        phi = np.stack([np.linalg.matrix_power(a, k) for k in range(1, n + 1)])
        gam = np.zeros((n, 3, n))
        for k in range(1, n + 1):
            for i in range(k):
                gam[k - 1, :, i] = np.linalg.matrix_power(a, k - 1 - i) @ b
        if params.cost == "thesis":
            stage = np.tile(np.diag([1.0, 0.0, 0.0]), (n, 1, 1))
        else:
            q = np.diag([params.w_pos, params.w_vel, params.w_acc])
            p_f = scipy.linalg.solve_discrete_are(a, b[:, None], q, np.array([[params.gamma]]))
            stage = np.concatenate([np.tile(q, (n - 1, 1, 1)), p_f[None]], axis=0)
        n_slack = 2 * n if has_floor else n
        n_var = n + n_slack
        hessian = np.zeros((n_var, n_var))
        hessian[:n, :n] = np.einsum("kai,kab,kbj->ij", gam, stage, gam) + params.gamma * np.eye(n)
        slack_w = [params.acc_slack_weight] * n + [params.floor_slack_weight] * (n_slack - n)
        hessian[n:, n:] = params.slack_quadratic_weight * np.eye(n_slack)
        lin_const = np.concatenate([np.zeros(n), slack_w])
        eye, zero = np.eye(n), np.zeros((n, n))
        acc_rows = gam[:, 2, :]
        blocks = [
            [eye, zero],
            [acc_rows, -eye],
            [acc_rows, eye],
            [zero, eye],
        ]
        if has_floor:
            blocks = [[*row, zero] for row in blocks]
            blocks += [[gam[:, 0, :], zero, eye], [zero, zero, eye]]
        scale = np.diag(np.concatenate([np.full(n, params.jerk_max_m_s3), np.ones(n_slack)]))
        c = np.block(blocks) @ scale
        p_mat = 2.0 * scale @ hessian @ scale
        return cls(params, has_floor, p_mat, c, phi, gam, stage, lin_const)

    @property
    def n_var(self) -> int:
        """Number of decision variables."""
        return int(self.P.shape[0])

    def vectors(
        self,
        x0: FloatArray,
        ref: FloatArray,
        jerk_ref: FloatArray,
        acc_bounds: tuple[float, float],
        floor: FloatArray | None,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``q, l, u`` for state ``x0`` (3,), reference rows 1..N ``ref`` (N, 3), ``jerk_ref`` (N,),
        the physical acceleration box and (floor axis) the floor rows 1..N.

        ``q_j = 2 (sum_k Gam_k^T W_k (Phi_k x0 - r_k) - gamma j_ref)`` (gradient of the cost).
        """
        p = self.params
        n, inf = p.horizon, np.inf
        free = self.phi @ x0
        err = free - ref
        q = self.lin_const.copy()
        grad = np.einsum("kai,kab,kb->i", self.gam, self.stage, err) - p.gamma * jerk_ref
        q[:n] = 2.0 * p.jerk_max_m_s3 * grad
        jmax = np.full(n, p.jerk_max_m_s3)
        zeros, infs = np.zeros(n), np.full(n, inf)
        lo_parts = [-jmax, -infs, acc_bounds[0] - free[:, 2], zeros]
        hi_parts = [jmax, acc_bounds[1] - free[:, 2], infs, infs]
        if floor is not None:
            lo_parts += [floor - free[:, 0], zeros]
            hi_parts += [infs, infs]
        return q, np.concatenate(lo_parts), np.concatenate(hi_parts)


@dataclass(frozen=True, eq=False)
class _Group:
    """One OSQP problem and the axes it holds (one axis, or all three for the block layout)."""

    solver: osqp.OSQP
    axes: tuple[int, ...]
    offsets: tuple[int, ...]
    C: FloatArray


class MpcTracker:
    """Receding-horizon jerk MPC (eq. 3.1-3.7); OSQP problems built once, vectors per step."""

    def __init__(self, params: MpcParams) -> None:
        self.params = params
        self._qps = tuple(AxisQp.build(params, has_floor=(ax == _Z_AXIS)) for ax in range(3))
        layout = [(0,), (1,), (2,)] if params.layout == "per_axis" else [(0, 1, 2)]
        self._groups = tuple(self._make_group(axes) for axes in layout)
        self._lower, self._upper = params.acc_lower_m_s2, params.acc_upper_m_s2

    def _make_group(self, axes: tuple[int, ...]) -> _Group:
        qps = [self._qps[ax] for ax in axes]
        p_mat = scipy.linalg.block_diag(*[qp.P for qp in qps])
        c_mat = scipy.linalg.block_diag(*[qp.C for qp in qps])
        offsets = tuple(int(v) for v in np.cumsum([0] + [qp.n_var for qp in qps[:-1]]))
        n_rows = c_mat.shape[0]
        solver = osqp.OSQP()
        pr = self.params
        solver.setup(
            sp.triu(sp.csc_matrix(p_mat), format="csc"),
            np.zeros(p_mat.shape[0]),
            sp.csc_matrix(c_mat),
            np.full(n_rows, -np.inf),
            np.full(n_rows, np.inf),
            verbose=False,
            eps_abs=pr.eps_abs,
            eps_rel=pr.eps_rel,
            max_iter=pr.max_iter,
            check_termination=pr.check_termination,
            polishing=pr.polish,
            rho=pr.rho,
            warm_starting=True,
        )
        return _Group(solver, axes, offsets, c_mat)

    def step(self, state: MpcInput, reference: ReferenceWindow) -> MpcOutput:
        """Solve the horizon from ``state`` against ``reference`` (rows 0..Np); never raises on
        a solver failure or non-finite input (returns the braking fallback instead)."""
        p = self.params
        n = p.horizon
        self._check_shapes(reference)
        d = np.asarray(state.disturbance_m_s2, dtype=np.float64)
        a_cmd = np.asarray(state.acceleration_m_s2, dtype=np.float64)
        x0 = np.stack(
            [
                np.asarray(state.position_m, dtype=np.float64),
                np.asarray(state.velocity_m_s, dtype=np.float64),
                a_cmd + d,
            ]
        )
        ref = np.stack(
            [reference.position_m, reference.velocity_m_s, reference.acceleration_m_s2], axis=1
        )
        floor = np.asarray(reference.floor_z_m, dtype=np.float64)[1:]
        inputs_ok = all(np.isfinite(v).all() for v in (x0, ref, floor, d))
        if not inputs_ok:
            return self._fallback(x0, a_cmd, d, floor, "non-finite input", 0, 0.0)
        jerk_ref = (
            np.zeros((n, 3)) if p.cost == "thesis" else np.diff(ref[:, 2, :], axis=0) / p.dt_s
        )
        lower, upper = self._lower + d, self._upper + d
        jerks = np.empty((n, 3))
        iterations, solve_us, statuses = 0, 0.0, []
        for group in self._groups:
            parts = [
                self._qps[ax].vectors(
                    x0[:, ax],
                    ref[1:, :, ax],
                    jerk_ref[:, ax],
                    (float(lower[ax]), float(upper[ax])),
                    floor if ax == _Z_AXIS else None,
                )
                for ax in group.axes
            ]
            q, lo, hi = (np.concatenate([part[i] for part in parts]) for i in range(3))
            try:
                x, info = _update_and_solve(group.solver, q, lo, hi)
            except Exception as err:  # any solver error becomes the fallback
                return self._fallback(
                    x0, a_cmd, d, floor, f"osqp error: {err}", iterations, solve_us
                )
            iterations += int(info.iter)
            solve_us += float(info.run_time) * 1.0e6
            status_val = osqp.SolverStatus(info.status_val)
            statuses.append(str(info.status))
            usable = status_val == osqp.SolverStatus.OSQP_SOLVED or (
                status_val in _ACCEPTABLE_WITH_CHECK
                and _violation(group.C, x, lo, hi) <= p.violation_tol
            )
            if not usable:
                return self._fallback(x0, a_cmd, d, floor, str(info.status), iterations, solve_us)
            for ax, off in zip(group.axes, group.offsets, strict=True):
                jerks[:, ax] = x[off : off + n]
        jerks = np.clip(jerks, -1.0, 1.0) * p.jerk_max_m_s3
        status = statuses[0] if len(set(statuses)) == 1 else "/".join(statuses)
        return self._output(x0, a_cmd, jerks, floor, status, iterations, solve_us, False)

    def _check_shapes(self, reference: ReferenceWindow) -> None:
        rows = self.params.horizon + 1
        for name in ("position_m", "velocity_m_s", "acceleration_m_s2"):
            if np.shape(getattr(reference, name)) != (rows, 3):
                raise ValueError(f"ReferenceWindow.{name} must be ({rows}, 3)")
        if np.shape(reference.floor_z_m) != (rows,):
            raise ValueError(f"ReferenceWindow.floor_z_m must be ({rows},)")
        if not math.isclose(reference.dt_s, self.params.dt_s, rel_tol=1e-9):
            raise ValueError(f"ReferenceWindow.dt_s {reference.dt_s} != MPC dt {self.params.dt_s}")

    def _fallback(
        self,
        x0: FloatArray,
        a_cmd: FloatArray,
        d: FloatArray,
        floor: FloatArray,
        status: str,
        iterations: int,
        solve_us: float,
    ) -> MpcOutput:
        """Braking: ``a_des = clip(-v / T_brake)``, ``j = clip((a_des - a) / dt, +-jerk_max)``."""
        p = self.params
        x_safe = np.nan_to_num(x0, nan=0.0, posinf=0.0, neginf=0.0)
        a_safe = np.nan_to_num(a_cmd, nan=0.0, posinf=0.0, neginf=0.0)
        d_safe = np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0)
        x_safe[2] = a_safe + d_safe
        a_des = np.clip(-x_safe[1] / p.fallback_brake_time_s, self._lower, self._upper)
        jerk = np.clip((a_des - a_safe) / p.dt_s, -p.jerk_max_m_s3, p.jerk_max_m_s3)
        jerks = np.tile(jerk, (p.horizon, 1))
        floor_safe = np.nan_to_num(floor, nan=-np.inf)
        return self._output(x_safe, a_safe, jerks, floor_safe, status, iterations, solve_us, True)

    def _output(
        self,
        x0: FloatArray,
        a_cmd: FloatArray,
        jerks: FloatArray,
        floor: FloatArray,
        status: str,
        iterations: int,
        solve_us: float,
        fallback: bool,
    ) -> MpcOutput:
        p = self.params
        predicted = rollout(x0, jerks, p.dt_s)
        gap = predicted[1:, 0, _Z_AXIS] - floor
        acc = np.clip(a_cmd + jerks[0] * p.period_s, self._lower, self._upper)
        return MpcOutput(
            jerk_m_s3=jerks[0].copy(),
            acceleration_m_s2=acc,
            predicted=predicted,
            status=status,
            iterations=iterations,
            solve_us=solve_us,
            floor_slack_m=float(max(0.0, -float(np.min(gap)))),
            floor_margin_m=float(np.min(gap)),
            fallback=fallback,
        )


def _violation(c: FloatArray, x: FloatArray, lo: FloatArray, hi: FloatArray) -> float:
    """Largest constraint-row violation ``max(l - C x, C x - u, 0)`` (inf for a non-finite x)."""
    if not np.isfinite(x).all():
        return math.inf
    cx = c @ x
    return float(max(0.0, float(np.max(lo - cx)), float(np.max(cx - hi))))
