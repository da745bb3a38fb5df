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
  of a third-order integrator with that short horizon is unstable. Exactly: unconstrained, the
  closed loop of the first jerk (``mission_service.core.mpc_stability``, measured on this
  tracker; ``scripts/mpc_stability.py`` prints the table) has spectral radius 1.042 at dt =
  0.1 s, 0.983 at 0.12 s and 0.776 at 0.2 s when the solve is applied every dt: eq. (3.1) is
  unstable for dt below about 0.115 s (0.110 s with the solve applied at 50 Hz) and stable
  above it. The project's dt = 0.1 s therefore needs the tracking cost. The form is kept for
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
all axes).

Per step the work outside OSQP is one or two small matrix products (built once, see
:class:`MpcTracker`): ``q``, ``l``, ``u`` of every problem, the prediction ``x[k] = Phi_k x0 +
Gam_k j`` and the next command are affine in the step's inputs
``theta = (p, v, a_cmd, d, p_ref, v_ref, a_ref, floor, 1)`` (rows 0..Np flattened;
``MpcTracker.theta``) and in the solved jerks. With ``exact_unconstrained`` (what
``mission_setup.load_mission`` sets) a problem whose unconstrained optimum with its slacks at 0
meets every jerk, acceleration and floor row is not handed to OSQP: that point is its exact
solution (KKT, :class:`MpcTracker`), cheaper and more accurate than the ADMM iterate; on the
bundled mission 98 % of the steps are such (all three axes). Measured numbers:
``benchmarks/bench_control_step.py`` and ``bench_mpc.py``.

A ``solved inaccurate`` or ``maximum iterations reached`` iterate is used only if it violates
no constraint row by more than ``violation_tol``; any other status, a non-finite input or an
OSQP exception gives the braking fallback (``fallback=True``): the acceleration is driven toward
``-v / fallback_brake_time_s`` (clipped to the boxes) with jerk ``(a_des - a) / dt``, clipped to
``jerk_max``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import osqp
import scipy.linalg
import scipy.sparse as sp

from mission_service.types import GRAVITY_M_S2, FloatArray, ReferenceWindow

CostForm = Literal["tracking", "thesis"]
QpLayout = Literal["per_axis", "block"]

_SOLVED = int(osqp.SolverStatus.OSQP_SOLVED)
_ACCEPTABLE_WITH_CHECK = frozenset(
    {int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE), int(osqp.SolverStatus.OSQP_MAX_ITER_REACHED)}
)
_OSQP_INFTY = float(osqp.constant("OSQP_INFTY"))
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
    exact_unconstrained: bool = False
    """Take the closed-form optimum of a problem when no jerk, acceleration or floor row binds
    (its exact solution; OSQP is skipped for it; module doc, ``MpcTracker``)."""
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

    @property
    def osqp_settings(self) -> dict[str, Any]:
        """The keyword settings of ``osqp.OSQP.setup`` for the tracker's problems."""
        return {
            "verbose": False,
            "eps_abs": self.eps_abs,
            "eps_rel": self.eps_rel,
            "max_iter": self.max_iter,
            "check_termination": self.check_termination,
            "polishing": self.polish,
            "rho": self.rho,
            "warm_starting": True,
        }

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


@dataclass(frozen=True, eq=False)
class QpData:
    """One OSQP problem of a step: ``min 1/2 z^T P z + q^T z`` subject to
    ``lower <= A z <= upper`` (``P`` the full symmetric matrix, dense; OSQP gets its upper
    triangle). Unbounded rows carry ``+-OSQP_INFTY``."""

    P: FloatArray
    A: FloatArray
    q: FloatArray
    lower: FloatArray
    upper: FloatArray


def _update_and_solve(
    solver: osqp.OSQP, q: FloatArray, lo: FloatArray, hi: FloatArray
) -> tuple[FloatArray, Any]:
    """``update(q, l, u)`` + ``solve()`` on OSQP's extension object, without the wrapper's
    per-call bookkeeping (an ``importlib`` constant lookup and two clips in ``update``, two
    namespaces built in ``solve``: about 20 us per call, several times the solve of one axis).
    The bounds come already clipped to OSQP's infinity (the constant ``c`` of the module doc);
    the solution is a fresh array; ``info`` has ``status_val``, ``status``, ``iter`` and
    ``run_time``."""
    ext = getattr(solver, "_solver", None)
    if ext is None:  # another osqp layout: the public API
        solver.update(q=q, l=lo, u=hi)
        res = solver.solve(raise_error=False)
        return np.asarray(res.x), res.info
    ext.update_data_vec(q=q, l=lo, u=hi)
    ext.solve()
    return ext.solution.x, ext.info


def model_matrices(dt_s: float) -> tuple[FloatArray, FloatArray]:
    """``A`` (3, 3) and ``B`` (3,) of the per-axis model, eq. (2.9)-(2.10)."""
    a = np.array([[1.0, dt_s, dt_s * dt_s / 2.0], [0.0, 1.0, dt_s], [0.0, 0.0, 1.0]])
    b = np.array([dt_s**3 / 6.0, dt_s**2 / 2.0, dt_s])
    return a, b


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

    def affine(self, acc_box: tuple[float, float]) -> tuple[FloatArray, FloatArray]:
        """``(M, c)`` with ``(q, l, u) = M u + c`` (stacked) for the axis inputs
        ``u = (x0 (3), d, ref rows 0..N (N + 1, 3) row-major, floor rows 0..N)``.

        ``x0 = (p, v, a)`` is the physical state (``a = a_cmd + d``), ``ref[k] = (p, v, a)_ref``,
        ``acc_box`` the commanded-acceleration box (the physical box is shifted by ``d``).
        From the cost gradient ``q_j = 2 jmax (sum_k Gam_k^T W_k (Phi_k x0 - ref[k]) - gamma
        j_ref)``, ``j_ref[i] = (a_ref[i+1] - a_ref[i]) / dt`` (zero for the thesis cost), the
        slack costs, and the rows of ``C`` (k = 1..N): jerk ``+-jmax``; acceleration
        ``u = a_max + d - Phi_k[2] x0``, ``l = a_min + d - Phi_k[2] x0``; ``s_a >= 0``; floor
        ``l = floor[k] - Phi_k[0] x0``; ``s_f >= 0``. ``c`` is ``+-inf`` on the unbounded rows
        (``M`` is zero there).
        """
        p = self.params
        n, rows = p.horizon, p.horizon + 1
        ref0, floor0 = 4, 4 + 3 * rows
        n_var, n_con = self.n_var, int(self.C.shape[0])
        lo0, hi0 = n_var, n_var + n_con
        m = np.zeros((n_var + 2 * n_con, 4 + 4 * rows))
        c = np.concatenate([self.lin_const, np.full(n_con, -np.inf), np.full(n_con, np.inf)])
        scale = 2.0 * p.jerk_max_m_s3
        m[:n, 0:3] = scale * np.einsum("kai,kab,kbc->ic", self.gam, self.stage, self.phi)
        ref_w = -scale * np.einsum("kai,kab->ikb", self.gam, self.stage)  # ref rows 1..N
        m[:n, ref0 + 3 : floor0] = ref_w.reshape(n, 3 * n)
        k = np.arange(n)
        if p.cost != "thesis":
            jerk_w = scale * p.gamma / p.dt_s
            m[k, ref0 + 3 * (k + 1) + 2] -= jerk_w
            m[k, ref0 + 3 * k + 2] += jerk_w
        c[lo0 + k], c[hi0 + k] = -p.jerk_max_m_s3, p.jerk_max_m_s3
        free_acc = self.phi[:, 2, :]
        for row, bound, end in ((n + k, acc_box[1], hi0), (2 * n + k, acc_box[0], lo0)):
            m[end + row, 0:3] = -free_acc
            m[end + row, 3] = 1.0
            c[end + row] = bound
        c[lo0 + 3 * n + k] = 0.0
        if self.has_floor:
            m[lo0 + 4 * n + k, 0:3] = -self.phi[:, 0, :]
            m[lo0 + 4 * n + k, floor0 + 1 + k] = 1.0
            c[lo0 + 4 * n + k] = 0.0
            c[lo0 + 5 * n + k] = 0.0
        return m, c

    def slack_dual(self) -> FloatArray:
        """OSQP's dual ``y`` (``P z + q + C^T y = 0``) at a solution with every slack 0 and no
        jerk, acceleration or floor row active: ``-weight`` on the ``s >= 0`` rows, 0 elsewhere."""
        n = self.params.horizon
        y = np.zeros(self.C.shape[0])
        y[3 * n : 4 * n] = -self.params.acc_slack_weight
        if self.has_floor:
            y[5 * n : 6 * n] = -self.params.floor_slack_weight
        return y


def _axis_selection(axis: int, horizon: int) -> FloatArray:
    """``S`` with ``u_axis = S theta``: the inputs of :meth:`AxisQp.affine` from ``theta``
    (:meth:`MpcTracker.theta`); ``x0 = (p, v, a_cmd + d)``."""
    rows = horizon + 1
    s = np.zeros((4 + 4 * rows, _theta_size(horizon)))
    for i, col in enumerate((axis, 3 + axis, 6 + axis, 9 + axis)):
        s[i, col] = 1.0
    s[2, 9 + axis] = 1.0  # a = a_cmd + d
    for k in range(rows):
        for quantity in range(3):
            s[4 + 3 * k + quantity, 12 + 3 * rows * quantity + 3 * k + axis] = 1.0
        s[4 + 3 * rows + k, 12 + 9 * rows + k] = 1.0
    return s


def _theta_size(horizon: int) -> int:
    """``len(theta)``: 12 state entries, 10 per reference row, the constant 1."""
    return 13 + 10 * (horizon + 1)


def _output_map(params: MpcParams, phi: FloatArray, gam: FloatArray) -> FloatArray:
    """``O`` with ``O (theta, w) = (predicted.ravel(), a_cmd + period j[0], j[0], gap)``.

    ``w`` are the scaled jerks axis-major (``j[i, ax] = jerk_max w[ax N + i]``);
    ``predicted[k, q, ax] = (Phi_k x0)[q] + (Gam_k j[:, ax])[q]`` with ``Phi_0 = I``,
    ``Gam_0 = 0``, ``x0 = (p, v, a_cmd + d)`` (eq. 2.8 condensed); ``gap[k-1] = z[k] -
    floor[k]``, k = 1..N."""
    n, rows = params.horizon, params.horizon + 1
    n_theta, jmax = _theta_size(n), params.jerk_max_m_s3
    phi_all = np.concatenate([np.eye(3)[None], phi])
    gam_all = np.concatenate([np.zeros((1, 3, n)), gam])
    out = np.zeros((9 * rows + 6 + n, n_theta + 3 * n))
    for k, q, ax in itertools.product(range(rows), range(3), range(3)):
        row = 9 * k + 3 * q + ax
        for c in range(3):
            out[row, 3 * c + ax] = phi_all[k, q, c]
        out[row, 9 + ax] = phi_all[k, q, 2]  # the disturbance part of a
        out[row, n_theta + n * ax : n_theta + n * (ax + 1)] = jmax * gam_all[k, q]
    for ax in range(3):
        out[9 * rows + ax, 6 + ax] = 1.0
        out[9 * rows + ax, n_theta + n * ax] = params.period_s * jmax
        out[9 * rows + 3 + ax, n_theta + n * ax] = jmax
    for k in range(1, rows):
        out[9 * rows + 5 + k] = out[9 * k + 3 * 0 + _Z_AXIS]
        out[9 * rows + 5 + k, 12 + 9 * rows + k] = -1.0
    return out


@dataclass(frozen=True, eq=False)
class _Group:
    """One OSQP problem: the axes it holds (one, or all three for the block layout; its
    variables are their scaled jerks first, axis-major, then the slacks), where its ``q``,
    ``l``, ``u`` lie in ``Y theta`` (``rows``; ``q``, ``lower``, ``upper`` within them), where
    its closed-form jerks and their constraint residuals lie in ``H theta``, and the primal and
    dual warm start of a closed-form solution."""

    solver: osqp.OSQP
    axes: tuple[int, ...]
    P: FloatArray
    C: FloatArray
    rows: slice
    q: slice
    lower: slice
    upper: slice
    w: slice
    residual: slice
    x_closed: FloatArray
    y_closed: FloatArray


_ONE = np.ones(1)
_min = np.minimum.reduce  # the ufunc method: no Python frames of ndarray.min
_CLOSED_FORM_MARGIN = 1.0e-9
"""A closed-form solution is taken when every residual is at least this (scaled units), so that
rounding cannot put a command past a bound."""


class MpcTracker:
    """Receding-horizon jerk MPC (eq. 3.1-3.7); OSQP problems built once, vectors per step.

    Everything a step needs besides OSQP is affine in ``theta`` (:meth:`theta`, ending in 1),
    so it is one product with a matrix built here:

    * ``Y theta``: ``q``, ``l``, ``u`` of every problem (the constants in the last column,
      OSQP's infinity on the unbounded rows); after the solve, ``O (theta, w)``
      (:func:`_output_map`) gives the prediction, the next command and the floor margin;
    * ``H theta`` (``exact_unconstrained``): the unconstrained optimum of every axis with its
      slacks at 0 (``w = -P_ww^-1 q_w``), the residuals of its jerk, acceleration and floor rows
      (``>= 0`` when met), and ``O`` composed with it. When an axis's residuals are all >= 0
      its QP's exact solution is ``(w, 0)`` (KKT: stationarity holds with the duals of the
      ``s >= 0`` rows at ``-weight <= 0`` and every other dual 0), and OSQP is skipped for its
      problem; OSQP is warm-started from that solution the next time it runs.
    """

    def __init__(self, params: MpcParams) -> None:
        self.params = params
        n, rows = params.horizon, params.horizon + 1
        n_theta = _theta_size(n)
        self._lower, self._upper = params.acc_lower_m_s2, params.acc_upper_m_s2
        self._qps = tuple(AxisQp.build(params, has_floor=(ax == _Z_AXIS)) for ax in range(3))
        axis_maps = [self._axis_map(ax) for ax in range(3)]
        closed = [self._closed_form(ax, axis_maps[ax]) for ax in range(3)]
        n_res = [c[1].shape[0] for c in closed]
        layout = [(0,), (1,), (2,)] if params.layout == "per_axis" else [(0, 1, 2)]
        qp_rows: list[FloatArray] = []
        groups = []
        for axes in layout:
            first, n_ax = axes[0], len(axes)
            start = sum(part.shape[0] for part in qp_rows)
            perm = self._jerks_first(axes)
            for i in range(3):  # q, l, u of every axis of the group
                block = np.vstack([axis_maps[ax][i] for ax in axes])
                qp_rows.append(block[perm] if i == 0 else block)
            n_var = sum(self._qps[ax].n_var for ax in axes)
            n_con = sum(int(self._qps[ax].C.shape[0]) for ax in axes)
            res0 = 3 * n + sum(n_res[:first])
            where = (
                slice(start, start + n_var + 2 * n_con),
                slice(0, n_var),
                slice(n_var, n_var + n_con),
                slice(n_var + n_con, n_var + 2 * n_con),
                slice(n * first, n * (first + n_ax)),
                slice(res0, res0 + sum(n_res[first : first + n_ax])),
            )
            groups.append(self._make_group(axes, perm, where))
        self._groups = tuple(groups)
        self._qp_map = np.vstack(qp_rows)
        out_map = _output_map(params, self._qps[0].phi, self._qps[0].gam)
        w_map = np.vstack([c[0] for c in closed])
        out_closed = out_map[:, :n_theta] + out_map[:, n_theta:] @ w_map
        self._head_map = np.vstack([w_map, *[c[1] for c in closed], out_closed])
        self._all_residuals = slice(3 * n, 3 * n + sum(n_res))
        self._head_out = slice(self._all_residuals.stop, None)
        self._out_map = out_map
        self._n_pred = 9 * rows
        self._floor_cols = slice(12 + 9 * rows + 1, 12 + 10 * rows)
        self._closed_last: list[FloatArray | None] = [None] * len(groups)

    def _axis_map(self, axis: int) -> list[FloatArray]:
        """``[M_q, M_l, M_u]`` of one axis on ``theta``, the constants (OSQP's infinity for
        the unbounded rows) in the last column."""
        qp = self._qps[axis]
        m, c = qp.affine((float(self._lower[axis]), float(self._upper[axis])))
        m = m @ _axis_selection(axis, self.params.horizon)
        m[:, -1] = np.clip(c, -_OSQP_INFTY, _OSQP_INFTY)
        n_var, n_con = qp.n_var, int(qp.C.shape[0])
        cuts = [0, n_var, n_var + n_con, n_var + 2 * n_con]
        return [m[cuts[i] : cuts[i + 1]] for i in range(3)]

    def _closed_form(self, axis: int, maps: list[FloatArray]) -> tuple[FloatArray, FloatArray]:
        """``(K, R)``: the unconstrained scaled jerks ``w = K theta`` (slacks 0) and the
        residuals ``R theta`` (>= 0 when met) of the rows of ``C`` that hold jerks: ``C_w w - l``
        for a finite ``l``, ``u - C_w w`` for a finite ``u``."""
        qp, n = self._qps[axis], self.params.horizon
        m_q, m_l, m_u = maps
        k = np.asarray(-np.linalg.solve(qp.P[:n, :n], m_q[:n]), dtype=np.float64)
        c_w = qp.C[:, :n]
        holds = np.any(c_w != 0.0, axis=1)
        lower_ok = holds & (m_l[:, -1] > -_OSQP_INFTY)
        upper_ok = holds & (m_u[:, -1] < _OSQP_INFTY)
        residuals: FloatArray = np.vstack([(c_w @ k - m_l)[lower_ok], (m_u - c_w @ k)[upper_ok]])
        return k, residuals

    def _jerks_first(self, axes: tuple[int, ...]) -> FloatArray:
        """The permutation of a group's block variables putting every axis's jerks first."""
        offsets = np.cumsum([0] + [self._qps[ax].n_var for ax in axes])
        n = self.params.horizon
        jerks = [np.arange(o, o + n) for o in offsets[:-1]]
        slacks = [np.arange(o + n, e) for o, e in itertools.pairwise(offsets)]
        return np.concatenate(jerks + slacks)

    def _make_group(
        self, axes: tuple[int, ...], perm: FloatArray, where: tuple[slice, ...]
    ) -> _Group:
        """The OSQP problem of ``axes`` (variables permuted by ``perm``), set up once;
        ``where`` = (rows, q, lower, upper, w, residual) of :class:`_Group`."""
        qps = [self._qps[ax] for ax in axes]
        p_mat = scipy.linalg.block_diag(*[qp.P for qp in qps])[np.ix_(perm, perm)]
        c_mat = scipy.linalg.block_diag(*[qp.C for qp in qps])[:, perm]
        n_rows = c_mat.shape[0]
        solver = osqp.OSQP()
        solver.setup(
            sp.triu(sp.csc_matrix(p_mat), format="csc"),
            np.zeros(p_mat.shape[0]),
            sp.csc_matrix(c_mat),
            np.full(n_rows, -np.inf),
            np.full(n_rows, np.inf),
            **self.params.osqp_settings,
        )
        rows, q, lower, upper, w, residual = where
        y_closed = np.concatenate([qp.slack_dual() for qp in qps])
        return _Group(
            solver,
            axes,
            p_mat,
            c_mat,
            rows,
            q,
            lower,
            upper,
            w,
            residual,
            np.zeros(p_mat.shape[0]),
            y_closed,
        )

    def theta(self, state: MpcInput, reference: ReferenceWindow) -> FloatArray:
        """The step's inputs as one vector: ``(p, v, a_cmd, d)``, the reference's position,
        velocity and acceleration (rows 0..Np, row-major), its floor (rows 0..Np), and 1.

        Raises ``ValueError`` when the shapes do not match the horizon."""
        self._check_shapes(reference)
        theta = np.concatenate(
            (
                state.position_m,
                state.velocity_m_s,
                state.acceleration_m_s2,
                state.disturbance_m_s2,
                reference.position_m,
                reference.velocity_m_s,
                reference.acceleration_m_s2,
                reference.floor_z_m,
                _ONE,
            ),
            axis=None,
            dtype=np.float64,
        )
        if theta.shape[0] != self._qp_map.shape[1]:
            raise ValueError("MpcInput position, velocity, acceleration, disturbance must be (3,)")
        return theta

    def qp_data(self, state: MpcInput, reference: ReferenceWindow) -> tuple[QpData, ...]:
        """The OSQP problems ``step`` solves for these inputs (one per axis, or one block; each
        problem's variables are its axes' scaled jerks ``j / jerk_max``, axis-major, then the
        slacks), for baselines and checks. Raises ``ValueError`` on bad shapes or non-finite
        inputs."""
        theta = self.theta(state, reference)
        if not math.isfinite(theta @ theta):
            raise ValueError("MpcTracker.qp_data needs finite inputs")
        y = self._qp_map @ theta
        out = []
        for g in self._groups:
            y_g = y[g.rows]
            out.append(QpData(g.P, g.C, y_g[g.q].copy(), y_g[g.lower].copy(), y_g[g.upper].copy()))
        return tuple(out)

    def step(self, state: MpcInput, reference: ReferenceWindow) -> MpcOutput:
        """Solve the horizon from ``state`` against ``reference`` (rows 0..Np); never raises on
        a solver failure or non-finite input (returns the braking fallback instead)."""
        p = self.params
        theta = self.theta(state, reference)
        if not math.isfinite(theta @ theta):  # sum of squares: no warning on inf or nan
            return self._fallback(theta, "non-finite input", 0, 0.0)
        head: FloatArray | None = None
        y: FloatArray | None = None
        if p.exact_unconstrained:
            head = self._head_map @ theta
        else:
            y = self._qp_map @ theta
        if head is not None and _min(head[self._all_residuals]) >= _CLOSED_FORM_MARGIN:
            self._closed_last = [head] * len(self._groups)
            return self._output(head[self._head_out], "solved", 0, 0.0, False)
        iterations, solve_us = 0, 0.0
        statuses: list[str] = []
        w_parts: list[FloatArray] = []
        for i, group in enumerate(self._groups):
            if head is not None and _min(head[group.residual]) >= _CLOSED_FORM_MARGIN:
                self._closed_last[i] = head
                statuses.append("solved")
                w_parts.append(head[group.w])
                continue
            y_g = (self._qp_map[group.rows] @ theta) if y is None else y[group.rows]
            q, lo, hi = y_g[group.q], y_g[group.lower], y_g[group.upper]
            try:
                self._warm_start_closed(i)
                x, info = _update_and_solve(group.solver, q, lo, hi)
            except Exception as err:  # any solver error becomes the fallback
                return self._fallback(theta, f"osqp error: {err}", iterations, solve_us)
            iterations += info.iter
            solve_us += info.run_time * 1.0e6
            status_val = info.status_val
            usable = status_val == _SOLVED or (
                status_val in _ACCEPTABLE_WITH_CHECK
                and _violation(group.C, x, lo, hi) <= p.violation_tol
            )
            if not usable:
                return self._fallback(theta, str(info.status), iterations, solve_us)
            statuses.append(info.status)
            w_parts.append(x[: p.horizon * len(group.axes)])
        w = w_parts[0] if len(w_parts) == 1 else np.concatenate(w_parts)
        np.minimum(np.maximum(w, -1.0, out=w), 1.0, out=w)
        status = statuses[0] if len(set(statuses)) == 1 else "/".join(statuses)
        out = self._out_map @ np.concatenate((theta, w))
        return self._output(out, status, iterations, solve_us, False)

    def _warm_start_closed(self, i: int) -> None:
        """Warm-start group ``i`` from the closed-form solution of the last step, if that step
        skipped OSQP for it (OSQP's own warm start is its last solve)."""
        head = self._closed_last[i]
        if head is None:
            return
        group = self._groups[i]
        x = group.x_closed.copy()
        x[: self.params.horizon * len(group.axes)] = head[group.w]
        group.solver.warm_start(x=x, y=group.y_closed)
        self._closed_last[i] = None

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
        self, theta: FloatArray, status: str, iterations: int, solve_us: float
    ) -> MpcOutput:
        """Braking: ``a_des = clip(-v / T_brake)``, ``j = clip((a_des - a) / dt, +-jerk_max)``.

        Non-finite inputs read as 0; a NaN or -inf floor row as no floor (-max float), +inf
        as an impossible one (max float)."""
        p = self.params
        safe = np.nan_to_num(theta, nan=0.0, posinf=0.0, neginf=0.0)
        floor = theta[self._floor_cols]
        safe[self._floor_cols] = np.nan_to_num(floor, nan=-np.finfo(np.float64).max)
        a_des = np.clip(-safe[3:6] / p.fallback_brake_time_s, self._lower, self._upper)
        jerk = np.clip((a_des - safe[6:9]) / p.dt_s, -p.jerk_max_m_s3, p.jerk_max_m_s3)
        w = np.repeat(jerk / p.jerk_max_m_s3, p.horizon)  # axis-major
        out = self._out_map @ np.concatenate((safe, w))
        return self._output(out, status, iterations, solve_us, True)

    def _output(
        self, out: FloatArray, status: str, iterations: int, solve_us: float, fallback: bool
    ) -> MpcOutput:
        """The answer from ``out = O (theta, w)`` (:func:`_output_map`): the prediction, the
        next command ``clip(a_cmd + j[0] * period)`` to the boxes, ``j[0]``, the floor margin
        over rows 1..Np."""
        n_pred = self._n_pred
        margin = float(_min(out[n_pred + 6 :]))
        return MpcOutput(
            jerk_m_s3=out[n_pred + 3 : n_pred + 6],
            acceleration_m_s2=np.minimum(
                np.maximum(out[n_pred : n_pred + 3], self._lower), self._upper
            ),
            predicted=out[:n_pred].reshape(self.params.horizon + 1, 3, 3),
            status=status,
            iterations=iterations,
            solve_us=solve_us,
            floor_slack_m=max(0.0, -margin),
            floor_margin_m=margin,
            fallback=fallback,
        )


def _violation(c: FloatArray, x: FloatArray, lo: FloatArray, hi: FloatArray) -> float:
    """Largest constraint-row violation ``max(l - C x, C x - u, 0)`` (inf for a non-finite x)."""
    if not np.isfinite(x).all():
        return math.inf
    cx = c @ x
    return float(max(0.0, float(np.max(lo - cx)), float(np.max(cx - hi))))
