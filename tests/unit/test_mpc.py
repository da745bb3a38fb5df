"""MPC tracker: QP vs an independent scipy solution, bounds, closed loop, failures, thrust box."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

import mission_service.core.mpc as mpc_module
from mission_service.config import Config
from mission_service.core.estimator import DisturbanceObserver
from mission_service.core.mpc import MpcInput, MpcParams, MpcTracker
from mission_service.core.mpc_stability import closed_loop_spectral_radius, unconstrained_gain
from mission_service.mission_setup import mpc_params
from mission_service.types import GRAVITY_M_S2, FloatArray, ReferenceWindow

NP = 5
DT = 0.1


def _step_matrices(dt: float) -> tuple[FloatArray, FloatArray]:
    """Exact zero-order-hold integration of p''' = j over dt (the test's own plant)."""
    a = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    b = np.array([dt**3 / 6.0, dt**2 / 2.0, dt])
    return a, b


def _window(rng: np.random.Generator, x0: FloatArray, floor_offset: float) -> ReferenceWindow:
    pos = x0[0] + rng.normal(0.0, 1.0, (NP + 1, 3))
    vel = rng.normal(0.0, 2.0, (NP + 1, 3))
    acc = rng.normal(0.0, 2.0, (NP + 1, 3))
    floor = x0[0, 2] + floor_offset + rng.normal(0.0, 0.3, NP + 1)
    return ReferenceWindow(0.0, DT, pos, vel, acc, floor)


def _reference_axis_solve(
    params: MpcParams, x0: FloatArray, win: ReferenceWindow, axis: int
) -> FloatArray:
    """The per-axis QP written from the module doc, built densely by superposition of unit-jerk
    responses of the test's own plant, solved with scipy SLSQP (analytic gradients)."""
    a, b = _step_matrices(params.dt_s)
    q = np.diag([params.w_pos, params.w_vel, params.w_acc])
    p_f = scipy.linalg.solve_discrete_are(a, b[:, None], q, np.array([[params.gamma]]))
    ref = np.stack(
        [win.position_m[1:, axis], win.velocity_m_s[1:, axis], win.acceleration_m_s2[1:, axis]], 1
    )
    jref = np.diff(win.acceleration_m_s2[:, axis]) / params.dt_s
    lo, hi = params.acc_lower_m_s2[axis], params.acc_upper_m_s2[axis]
    floor_axis = axis == 2
    n_slack = 2 * NP if floor_axis else NP

    def states(x_init: FloatArray, jerks: FloatArray) -> FloatArray:
        xs, x = [], x_init
        for k in range(NP):
            x = a @ x + b * jerks[k]
            xs.append(x)
        return np.array(xs)  # (NP, 3)

    free = states(x0[:, axis], np.zeros(NP))
    resp = np.stack([states(np.zeros(3), np.eye(NP)[i]) for i in range(NP)], -1)  # (NP, 3, NP)
    weights = [q] * (NP - 1) + [p_f]
    hess = 2.0 * params.gamma * np.eye(NP)
    grad = -2.0 * params.gamma * jref
    for k in range(NP):
        hess = hess + 2.0 * resp[k].T @ weights[k] @ resp[k]
        grad = grad + 2.0 * resp[k].T @ weights[k] @ (free[k] - ref[k])
    slack_w = np.array(
        [params.acc_slack_weight] * NP + [params.floor_slack_weight] * (n_slack - NP)
    )
    big_h = scipy.linalg.block_diag(hess, 2.0 * params.slack_quadratic_weight * np.eye(n_slack))
    big_g = np.concatenate([grad, slack_w])
    eye, zero = np.eye(NP), np.zeros((NP, n_slack - NP))
    acc_rows = resp[:, 2, :]
    # rows >= 0: hi - a + s_a, a - lo + s_a [, z + s_f - floor]
    g_mat = [np.hstack([-acc_rows, eye, zero]), np.hstack([acc_rows, eye, zero])]
    g_off = [hi - free[:, 2], free[:, 2] - lo]
    if floor_axis:
        g_mat.append(np.hstack([resp[:, 0, :], np.zeros((NP, NP)), eye]))
        g_off.append(free[:, 0] - win.floor_z_m[1:])
    c_mat, c_off = np.vstack(g_mat), np.concatenate(g_off)
    bounds = [(-params.jerk_max_m_s3, params.jerk_max_m_s3)] * NP + [(0.0, np.inf)] * n_slack
    res = scipy.optimize.minimize(
        lambda z: 0.5 * z @ big_h @ z + big_g @ z,
        np.zeros(NP + n_slack),
        jac=lambda z: big_h @ z + big_g,
        hess=lambda z: big_h,
        method="trust-constr",
        bounds=scipy.optimize.Bounds(*np.array(bounds, dtype=float).T),
        constraints=[scipy.optimize.LinearConstraint(c_mat, -c_off, np.inf)],
        options={"gtol": 1e-10, "xtol": 1e-12, "maxiter": 5000},
    )
    assert res.status in (1, 2), res.message
    return np.asarray(res.x[:NP])


def _random_state(rng: np.random.Generator, params: MpcParams) -> FloatArray:
    pos = rng.uniform(-10.0, 10.0, 3)
    vel = rng.normal(0.0, 2.0, 3)
    acc = rng.uniform(params.acc_lower_m_s2, params.acc_upper_m_s2)
    return np.stack([pos, vel, acc])


@pytest.mark.parametrize(
    "params",
    [MpcParams(), MpcParams(layout="block", eps_abs=1e-7, eps_rel=1e-7)],
    ids=["per_axis-default", "block-eps1e-7"],
)
def test_first_jerk_matches_dense_scipy_solution(params: MpcParams) -> None:
    tracker = MpcTracker(params)
    rng = np.random.default_rng(7)
    for case in range(8):
        x0 = _random_state(rng, params)
        win = _window(rng, x0, floor_offset=0.5 if case % 3 == 0 else -3.0)
        out = tracker.step(MpcInput(x0[0], x0[1], x0[2]), win)
        assert not out.fallback, out.status
        for axis in range(3):
            expected = _reference_axis_solve(params, x0, win, axis)
            assert out.jerk_m_s3[axis] == pytest.approx(expected[0], abs=1e-3), (case, axis)


def test_commands_stay_in_bounds_on_random_inputs() -> None:
    params = MpcParams(control_period_s=0.02)
    tracker = MpcTracker(params)
    rng = np.random.default_rng(3)
    lo, hi = params.acc_lower_m_s2, params.acc_upper_m_s2
    for _ in range(200):
        x0 = np.stack(
            [rng.uniform(-50, 50, 3), rng.normal(0, 10, 3), rng.uniform(lo - 8.0, hi + 8.0)]
        )
        win = _window(rng, x0, floor_offset=rng.uniform(-5.0, 5.0))
        big = ReferenceWindow(
            0.0,
            DT,
            win.position_m * 5.0,
            win.velocity_m_s * 5.0,
            win.acceleration_m_s2 * 5.0,
            win.floor_z_m,
        )
        out = tracker.step(MpcInput(x0[0], x0[1], x0[2]), big)
        assert np.all(np.abs(out.jerk_m_s3) <= params.jerk_max_m_s3)
        assert np.all(out.acceleration_m_s2 >= lo) and np.all(out.acceleration_m_s2 <= hi)
        thrust = np.linalg.norm(out.acceleration_m_s2 + np.array([0.0, 0.0, GRAVITY_M_S2]))
        assert params.f_min_m_s2 - 1e-9 <= thrust <= params.f_max_m_s2 + 1e-9


def _circle(t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """10 m circle at 2 m/s, z = 5 + sin(0.5 t)."""
    r, w = 10.0, 0.2
    p = np.stack([r * np.cos(w * t), r * np.sin(w * t), 5.0 + np.sin(0.5 * t)], -1)
    v = np.stack([-r * w * np.sin(w * t), r * w * np.cos(w * t), 0.5 * np.cos(0.5 * t)], -1)
    a = np.stack(
        [-r * w * w * np.cos(w * t), -r * w * w * np.sin(w * t), -0.25 * np.sin(0.5 * t)], -1
    )
    return p, v, a


def _closed_loop(
    params: MpcParams,
    duration_s: float,
    disturbance: FloatArray | None = None,
    observer: DisturbanceObserver | None = None,
    reference: str = "circle",
) -> FloatArray:
    """Ideal plant v' = a_cmd + d, a_cmd' = j; returns |p - p_ref| at every control instant."""
    tc = params.period_s
    a_mat, b_vec = _step_matrices(tc)
    d = np.zeros(3) if disturbance is None else disturbance
    tracker = MpcTracker(params)
    hover = np.array([1.0, 2.0, 3.0])

    def ref_at(t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        if reference == "circle":
            return _circle(t)
        z = np.zeros((np.size(t), 3))
        return z + hover, z, z

    p0, v0, a0 = (
        _circle(np.array(0.0)) if reference == "circle" else (hover, np.zeros(3), np.zeros(3))
    )
    pos, vel, acc_cmd = p0.copy(), v0.copy(), a0.copy()
    d_hat = np.zeros(3)
    errors = []
    for i in range(round(duration_s / tc)):
        t = i * tc
        rp, rv, ra = ref_at(t + params.dt_s * np.arange(NP + 1))
        win = ReferenceWindow(t, params.dt_s, rp, rv, ra, np.full(NP + 1, -100.0))
        out = tracker.step(MpcInput(pos, vel, acc_cmd, d_hat), win)
        assert not out.fallback, out.status
        jerk = out.jerk_m_s3
        # exact integration over tc of p''' = j with a = a_cmd + d (d constant)
        x = np.stack([pos, vel, acc_cmd + d])
        x = a_mat @ x + np.outer(b_vec, jerk)
        pos, vel, acc_cmd_next = x[0], x[1], x[2] - d
        if observer is not None:
            d_hat = observer.update(vel, acc_cmd, tc).disturbance_m_s2
        acc_cmd = acc_cmd_next
        errors.append(float(np.linalg.norm(pos - ref_at(np.array(t + tc))[0].reshape(3))))
    return np.array(errors)


def test_tracking_cost_follows_circle_closely() -> None:
    errors = _closed_loop(MpcParams(control_period_s=0.02), duration_s=40.0)
    # measured: 0.31 mm max (reference is a model trajectory; only solver tolerance remains)
    assert errors.max() <= 0.05


def test_thesis_cost_loses_the_reference() -> None:
    """Eq. (3.1) as printed, Np = 5: measured max error 2.3 m (dt 0.1) and 83 m (dt 0.05) in
    30 s; the tracking form stays below 1 mm on the same loop."""
    coarse = _closed_loop(MpcParams(control_period_s=0.02, cost="thesis"), duration_s=30.0)
    fine = _closed_loop(MpcParams(control_period_s=0.02, dt_s=0.05, cost="thesis"), duration_s=30.0)
    assert coarse.max() > 1.0
    assert fine.max() > 20.0
    assert fine[-250:].min() > 10.0  # it does not come back


def test_disturbance_observer_removes_steady_error() -> None:
    params = MpcParams(control_period_s=0.02)
    d = np.array([0.5, -0.5, 0.5])
    plain = _closed_loop(params, 15.0, disturbance=d, reference="hover")
    observed = _closed_loop(
        params, 15.0, disturbance=d, observer=DisturbanceObserver(), reference="hover"
    )
    # without the observer the acceleration state hides the disturbance: a steady offset
    assert plain[-50:].min() > 0.01
    assert observed[-50:].max() < 1e-3


def test_infeasible_floor_is_softened_and_reported() -> None:
    params = MpcParams()
    tracker = MpcTracker(params)
    z = np.zeros((NP + 1, 3))
    win = ReferenceWindow(0.0, DT, z.copy(), z.copy(), z.copy(), np.full(NP + 1, 50.0))
    out = tracker.step(MpcInput(np.zeros(3), np.zeros(3), np.zeros(3)), win)
    assert not out.fallback
    assert out.floor_slack_m > 40.0
    assert out.floor_margin_m == pytest.approx(-out.floor_slack_m)
    # it climbs as hard as the jerk bound allows
    assert out.jerk_m_s3[2] == pytest.approx(params.jerk_max_m_s3, abs=1e-3)


def test_acceleration_outside_box_stays_feasible() -> None:
    params = MpcParams()
    tracker = MpcTracker(params)
    z = np.zeros((NP + 1, 3))
    win = ReferenceWindow(0.0, DT, z.copy(), z.copy(), z.copy(), np.full(NP + 1, -10.0))
    a0 = params.acc_upper_m_s2 + 3.0 * params.dt_s * params.jerk_max_m_s3
    out = tracker.step(MpcInput(np.zeros(3), np.zeros(3), a0), win)
    assert not out.fallback
    np.testing.assert_allclose(out.jerk_m_s3, -params.jerk_max_m_s3, atol=1e-3)


def test_nan_input_returns_braking_fallback() -> None:
    params = MpcParams()
    tracker = MpcTracker(params)
    z = np.zeros((NP + 1, 3))
    win = ReferenceWindow(0.0, DT, z.copy(), z.copy(), z.copy(), np.zeros(NP + 1))
    out = tracker.step(
        MpcInput(np.array([np.nan, 0.0, 0.0]), np.array([3.0, 0.0, -1.0]), np.zeros(3)), win
    )
    assert out.fallback and out.status == "non-finite input"
    # brakes: acceleration against the velocity, within the bounds
    assert out.jerk_m_s3[0] < 0.0 and out.jerk_m_s3[2] > 0.0
    assert np.all(np.abs(out.jerk_m_s3) <= params.jerk_max_m_s3)


def test_max_iter_one_falls_back_without_raising() -> None:
    params = MpcParams(max_iter=1, check_termination=1)
    tracker = MpcTracker(params)
    rng = np.random.default_rng(11)
    x0 = _random_state(rng, params)
    out = tracker.step(MpcInput(x0[0], x0[1], x0[2]), _window(rng, x0, 1.0))
    assert out.fallback
    assert out.status == "maximum iterations reached"
    assert np.all(np.abs(out.jerk_m_s3) <= params.jerk_max_m_s3)


def test_solver_exception_falls_back(monkeypatch: pytest.MonkeyPatch) -> None:
    tracker = MpcTracker(MpcParams())

    def boom(*args: object) -> None:
        raise RuntimeError("solver exploded")

    # The tracker's one call into OSQP (update + solve on the extension object).
    monkeypatch.setattr(mpc_module, "_update_and_solve", boom)
    z = np.zeros((NP + 1, 3))
    win = ReferenceWindow(0.0, DT, z.copy(), z.copy(), z.copy(), np.zeros(NP + 1))
    out = tracker.step(MpcInput(np.ones(3), np.ones(3), np.zeros(3)), win)
    assert out.fallback and "solver exploded" in out.status


@pytest.mark.parametrize("hover", [0.3, 0.5, 0.7])
@pytest.mark.parametrize("acc_max", [3.0, 20.0])
def test_every_box_corner_respects_thrust_limit(hover: float, acc_max: float) -> None:
    params = MpcParams(f_max_m_s2=GRAVITY_M_S2 / hover, acc_max_m_s2=acc_max)
    assert params.acc_z_max_m_s2 < params.f_max_m_s2 - GRAVITY_M_S2
    lo, hi = params.acc_lower_m_s2, params.acc_upper_m_s2
    norms = []
    for corner in itertools.product(*zip(lo, hi, strict=True)):
        norms.append(math.hypot(corner[0], corner[1], corner[2] + GRAVITY_M_S2))
    assert min(norms) >= params.f_min_m_s2 - 1e-9
    assert max(norms) <= params.f_max_m_s2 + 1e-9


def test_default_box_split_is_tight_and_equal() -> None:
    params = mpc_params(Config())
    assert params.f_max_m_s2 == pytest.approx(2.0 * GRAVITY_M_S2)
    assert params.period_s == pytest.approx(0.02)
    assert params.acc_xy_max_m_s2 == pytest.approx(params.acc_z_max_m_s2)
    corner = np.array([params.acc_xy_max_m_s2] * 2 + [params.acc_z_max_m_s2 + GRAVITY_M_S2])
    assert np.linalg.norm(corner) == pytest.approx(params.f_max_m_s2)
    assert params.acc_z_min_m_s2 == pytest.approx(5.0 - GRAVITY_M_S2)


# --- closed form, layouts, the QP handed to OSQP, the prediction --------------------------------

EXACT = MpcParams(exact_unconstrained=True)


@pytest.mark.parametrize(
    "params",
    [EXACT, MpcParams(layout="block", exact_unconstrained=True, eps_abs=1e-7, eps_rel=1e-7)],
    ids=["per_axis-closed_form", "block-closed_form"],
)
def test_closed_form_steps_match_dense_scipy_solution(params: MpcParams) -> None:
    """Same oracle as above; the cases alternate between a floor that binds (OSQP, warm-started
    from the last closed-form solution) and one far below (closed form, iterations 0)."""
    tracker = MpcTracker(params)
    rng = np.random.default_rng(7)
    closed_steps = 0
    for case in range(8):
        x0 = _random_state(rng, params)
        win = _window(rng, x0, floor_offset=0.5 if case % 3 == 0 else -3.0)
        out = tracker.step(MpcInput(x0[0], x0[1], x0[2]), win)
        assert not out.fallback, out.status
        closed_steps += out.iterations == 0
        for axis in range(3):
            expected = _reference_axis_solve(params, x0, win, axis)
            # the closed form is exact: only the oracle's own tolerance remains
            tol = 1e-6 if out.iterations == 0 else 1e-3
            assert out.jerk_m_s3[axis] == pytest.approx(expected[0], abs=tol), (case, axis)
    assert closed_steps >= 2


def test_block_and_per_axis_layouts_agree() -> None:
    """The one stacked problem and the three per-axis ones are the same QP: the same first jerks
    to solver tolerance on random states (both checked against scipy above)."""
    per_axis = MpcTracker(MpcParams(eps_abs=1e-8, eps_rel=1e-8, max_iter=100000))
    block = MpcTracker(MpcParams(layout="block", eps_abs=1e-8, eps_rel=1e-8, max_iter=100000))
    rng = np.random.default_rng(12)
    for case in range(20):
        x0 = _random_state(rng, per_axis.params)
        win = _window(rng, x0, floor_offset=rng.uniform(-2.0, 2.0))
        state = MpcInput(x0[0], x0[1], x0[2], rng.normal(0.0, 0.5, 3))
        a, b = per_axis.step(state, win), block.step(state, win)
        assert not (a.fallback or b.fallback)
        np.testing.assert_allclose(a.jerk_m_s3, b.jerk_m_s3, atol=1e-4, err_msg=str(case))
        np.testing.assert_allclose(a.predicted, b.predicted, atol=1e-4, err_msg=str(case))


def _solve_dense_qp(
    p_mat: FloatArray, q: FloatArray, c: FloatArray, lo: FloatArray, hi: FloatArray
) -> FloatArray:
    """``min 1/2 z^T P z + q^T z`` s.t. ``lo <= C z <= hi`` with scipy (interior point, barrier
    driven to 1e-10; rows past 1e20 dropped)."""
    keep_lo, keep_hi = lo > -1e20, hi < 1e20
    res = scipy.optimize.minimize(
        lambda z: 0.5 * z @ p_mat @ z + q @ z,
        np.zeros(q.shape[0]),
        jac=lambda z: p_mat @ z + q,
        hess=lambda z: p_mat,
        method="trust-constr",
        constraints=[
            scipy.optimize.LinearConstraint(c[keep_lo], lo[keep_lo], np.inf),
            scipy.optimize.LinearConstraint(c[keep_hi], -np.inf, hi[keep_hi]),
        ],
        options={"gtol": 1e-12, "xtol": 1e-14, "barrier_tol": 1e-10, "maxiter": 20000},
    )
    assert res.status in (1, 2), res.message
    return np.asarray(res.x)


@pytest.mark.parametrize("layout", ["per_axis", "block"])
def test_qp_data_is_the_documented_qp(layout: str) -> None:
    """The problems ``qp_data`` hands to OSQP (what the benchmark's bare OSQP solves), solved
    by scipy, give the first jerks of the QP written from the module doc."""
    params = MpcParams(layout="block" if layout == "block" else "per_axis")
    tracker = MpcTracker(params)
    rng = np.random.default_rng(9)
    for case in range(2 if layout == "per_axis" else 1):  # the block QP is slow for scipy
        x0 = _random_state(rng, params)
        win = _window(rng, x0, floor_offset=0.5 if case == 0 else -3.0)
        problems = tracker.qp_data(MpcInput(x0[0], x0[1], x0[2]), win)
        assert len(problems) == (3 if layout == "per_axis" else 1)
        first = []
        for qp in problems:
            n_axes = 3 if layout == "block" else 1
            z = _solve_dense_qp(qp.P, qp.q, qp.A, qp.lower, qp.upper)
            first += [z[NP * i] * params.jerk_max_m_s3 for i in range(n_axes)]
        for axis in range(3):
            expected = _reference_axis_solve(params, x0, win, axis)
            assert first[axis] == pytest.approx(expected[0], abs=1e-3), (case, axis)


@pytest.mark.parametrize("params", [MpcParams(control_period_s=0.02), EXACT])
def test_prediction_is_the_model_rollout(params: MpcParams) -> None:
    """``predicted`` starts at the physical state (a = a_cmd + d), follows the test's own plant
    with the jerks it implies, the first of which is ``jerk_m_s3``; the floor margin, slack and
    next command follow from it."""
    a_mat, b_vec = _step_matrices(params.dt_s)
    tracker = MpcTracker(params)
    rng = np.random.default_rng(4)
    for case in range(10):
        x0 = _random_state(rng, params)
        d = rng.normal(0.0, 0.5, 3)
        win = _window(rng, x0, floor_offset=rng.uniform(-3.0, 1.0))
        pos = np.array([np.nan, 0.0, 0.0]) if case == 9 else x0[0]
        out = tracker.step(MpcInput(pos, x0[1], x0[2], d), win)
        assert out.fallback == (case == 9)
        start = np.stack([np.nan_to_num(pos), x0[1], x0[2] + d])
        np.testing.assert_allclose(out.predicted[0], start, atol=1e-12)
        jerks = np.diff(out.predicted[:, 2, :], axis=0) / params.dt_s
        np.testing.assert_allclose(jerks[0], out.jerk_m_s3, atol=1e-9)
        for k in range(NP):
            expected = a_mat @ out.predicted[k] + np.outer(b_vec, jerks[k])
            np.testing.assert_allclose(out.predicted[k + 1], expected, atol=1e-9)
        gap = out.predicted[1:, 0, 2] - win.floor_z_m[1:]
        assert out.floor_margin_m == pytest.approx(gap.min(), abs=1e-9)
        assert out.floor_slack_m == pytest.approx(max(0.0, -gap.min()), abs=1e-9)
        acc = np.clip(
            x0[2] + out.jerk_m_s3 * params.period_s, params.acc_lower_m_s2, params.acc_upper_m_s2
        )
        np.testing.assert_allclose(out.acceleration_m_s2, acc, atol=1e-12)


def test_closed_form_leaves_binding_bounds_to_osqp() -> None:
    """Far from every bound no OSQP iteration runs; a floor 50 m up, or an acceleration past its
    box, binds and goes to OSQP (and is met or softened as without the closed form)."""
    tracker = MpcTracker(EXACT)
    z = np.zeros((NP + 1, 3))
    low = ReferenceWindow(0.0, DT, z.copy(), z.copy(), z.copy(), np.full(NP + 1, -10.0))
    high = ReferenceWindow(0.0, DT, z.copy(), z.copy(), z.copy(), np.full(NP + 1, 50.0))
    rest = MpcInput(np.zeros(3), np.zeros(3), np.zeros(3))
    free = tracker.step(rest, low)
    assert free.iterations == 0 and free.status == "solved" and free.solve_us == 0.0
    np.testing.assert_allclose(free.jerk_m_s3, 0.0, atol=1e-12)
    climb = tracker.step(rest, high)
    assert climb.iterations > 0 and not climb.fallback
    assert climb.floor_slack_m > 40.0
    assert climb.jerk_m_s3[2] == pytest.approx(EXACT.jerk_max_m_s3, abs=1e-3)
    a0 = EXACT.acc_upper_m_s2 + 3.0 * EXACT.dt_s * EXACT.jerk_max_m_s3
    braking = tracker.step(MpcInput(np.zeros(3), np.zeros(3), a0), low)
    assert braking.iterations > 0
    np.testing.assert_allclose(braking.jerk_m_s3, -EXACT.jerk_max_m_s3, atol=1e-3)


def test_closed_form_refuses_non_finite_input() -> None:
    tracker = MpcTracker(EXACT)
    z = np.zeros((NP + 1, 3))
    win = ReferenceWindow(0.0, DT, z.copy(), z.copy(), z.copy(), np.zeros(NP + 1))
    win.acceleration_m_s2[3, 1] = np.inf
    out = tracker.step(MpcInput(np.zeros(3), np.array([3.0, 0.0, -1.0]), np.zeros(3)), win)
    assert out.fallback and out.status == "non-finite input"
    with pytest.raises(ValueError, match="finite"):
        tracker.qp_data(MpcInput(np.zeros(3), np.zeros(3), np.zeros(3)), win)


def _thesis_gain_oracle(dt: float) -> FloatArray:
    """Eq. (3.1)'s unconstrained first jerk ``j0 = -K x0`` from the condensed least squares
    ``min |Phi x0 + G j|^2 + gamma |j|^2`` over Np positions, built from the test's own plant."""
    a, b = _step_matrices(dt)
    phi = np.array([np.linalg.matrix_power(a, k)[0] for k in range(1, NP + 1)])
    g = np.array(
        [
            [(np.linalg.matrix_power(a, k - 1 - i) @ b)[0] if i < k else 0.0 for i in range(NP)]
            for k in range(1, NP + 1)
        ]
    )
    k_all = np.linalg.solve(g.T @ g + 0.001 * np.eye(NP), g.T @ phi)
    return np.asarray(k_all[0])


def _radius(dt: float, period: float, gain: FloatArray) -> float:
    a, b = _step_matrices(period)
    return float(np.abs(np.linalg.eigvals(a - np.outer(b, gain))).max())


@pytest.mark.parametrize("dt", [0.05, 0.08, 0.1, 0.11, 0.12, 0.15, 0.2, 0.3])
def test_thesis_cost_closed_loop_radius_matches_the_least_squares_oracle(dt: float) -> None:
    """The tracker's unconstrained gain of eq. (3.1) is the least-squares one, and its closed
    loop (applied every dt and at 50 Hz) has the oracle's spectral radius."""
    oracle = _thesis_gain_oracle(dt)
    gain = unconstrained_gain(MpcParams(dt_s=dt, cost="thesis"))
    np.testing.assert_allclose(gain, oracle, rtol=1e-7)
    for period in (None, 0.02):
        params = MpcParams(dt_s=dt, cost="thesis", control_period_s=period)
        expected = _radius(dt, period or dt, oracle)
        assert closed_loop_spectral_radius(params) == pytest.approx(expected, rel=1e-7)


def test_thesis_cost_is_unstable_below_about_0_11_s_and_the_tracking_cost_never() -> None:
    """Eq. (3.1) with Np = 5, gamma = 0.001 applied every dt: radius 1.042 at dt = 0.1 s (the
    project's dt), 0.983 at 0.12 s, 0.776 at 0.2 s; it crosses 1 between 0.11 and 0.12 s. The
    tracking cost's loop is the infinite-horizon LQR's (scipy's DARE) and stable everywhere."""
    radius = {dt: _radius(dt, dt, _thesis_gain_oracle(dt)) for dt in (0.1, 0.11, 0.12, 0.2)}
    assert radius[0.1] == pytest.approx(1.042, abs=5e-4)
    assert radius[0.12] == pytest.approx(0.983, abs=5e-4)
    assert radius[0.2] == pytest.approx(0.776, abs=5e-4)
    assert radius[0.11] > 1.0 > radius[0.12]
    for dt in (0.05, 0.1, 0.2, 0.3):
        a, b = _step_matrices(dt)
        q = np.diag([1.0, 0.1, 0.001])
        p = scipy.linalg.solve_discrete_are(a, b[:, None], q, np.array([[0.001]]))
        lqr = (b @ p @ a) / (0.001 + b @ p @ b)
        np.testing.assert_allclose(unconstrained_gain(MpcParams(dt_s=dt)), lqr, rtol=1e-6)
        assert _radius(dt, dt, lqr) < 1.0
        assert closed_loop_spectral_radius(MpcParams(dt_s=dt, control_period_s=0.02)) < 1.0
