"""MPC step benchmark: our tracker (both QP layouts) vs bare OSQP solve time vs cvxpy.

A closed loop on the ideal model (exact integration of the triple integrator at the control
period, 0.02 s, dt 0.1 s, Np 5) tracks a 10 m circle at 2 m/s with z = 5 + sin(0.5 t). Per step:

* ``step_us``: wall time of ``MpcTracker.step`` (building q, l, u for the three axes, the OSQP
  updates and solves, the rollout of the prediction), ``time.perf_counter``. The setpoint
  conversion is not timed yet: add it inside :func:`control_step`, the timed unit;
* ``osqp_us``: the sum over axes of OSQP's own ``info.run_time`` (the bare solve);
* ``cvxpy_us``: the same per-axis QPs (condensed states written as cvxpy expressions, the same
  cost, slacks and bounds) built with ``Variable``/``Minimize``/``Problem`` and solved with
  ``solve(solver=OSQP)`` at every step, as a CVX user would, on ``--cvxpy-steps`` states
  sampled from the loop. Its jerks are compared with ours (``cvxpy_max_jerk_diff``).

Goals: ``step_us`` p99 <= 3x ``osqp_us`` p99, and >= 30x faster than cvxpy (median ratio).

Usage: ``python benchmarks/bench_mpc.py [--out DIR] [--steps 2000] [--cvxpy-steps 100]``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from _common import format_table, stats_ms, write_json

from mission_service.core.mpc import (
    MpcInput,
    MpcOutput,
    MpcParams,
    MpcTracker,
    model_matrices,
)
from mission_service.types import FloatArray, ReferenceWindow


def circle(t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """10 m circle at 2 m/s, z = 5 + sin(0.5 t): position, velocity, acceleration (..., 3)."""
    r, w = 10.0, 0.2
    p = np.stack([r * np.cos(w * t), r * np.sin(w * t), 5.0 + np.sin(0.5 * t)], -1)
    v = np.stack([-r * w * np.sin(w * t), r * w * np.cos(w * t), 0.5 * np.cos(0.5 * t)], -1)
    a = np.stack(
        [-r * w * w * np.cos(w * t), -r * w * w * np.sin(w * t), -0.25 * np.sin(0.5 * t)], -1
    )
    return p, v, a


def control_step(tracker: MpcTracker, state: MpcInput, window: ReferenceWindow) -> MpcOutput:
    """The timed unit of one control period (the setpoint conversion belongs here too)."""
    return tracker.step(state, window)


def closed_loop(
    params: MpcParams, steps: int
) -> tuple[list[float], list[float], list[tuple[MpcInput, ReferenceWindow]], list[MpcOutput]]:
    """Run the loop; step wall times (us), OSQP run times (us), the inputs and the outputs."""
    tracker = MpcTracker(params)
    tc, n = params.period_s, params.horizon
    a_mat, b_vec = model_matrices(tc)
    p0, v0, a0 = circle(np.zeros(()))
    x = np.stack([p0, v0, a0])
    floor = np.full(n + 1, -100.0)
    step_us, osqp_us, inputs, outputs = [], [], [], []
    for i in range(steps):
        t = i * tc
        rp, rv, ra = circle(np.asarray(t + params.dt_s * np.arange(n + 1), dtype=np.float64))
        window = ReferenceWindow(t, params.dt_s, rp, rv, ra, floor)
        state = MpcInput(x[0].copy(), x[1].copy(), x[2].copy())
        t0 = time.perf_counter()
        out = control_step(tracker, state, window)
        step_us.append((time.perf_counter() - t0) * 1e6)
        osqp_us.append(out.solve_us)
        inputs.append((state, window))
        outputs.append(out)
        x = a_mat @ x + np.outer(b_vec, out.jerk_m_s3)
    return step_us, osqp_us, inputs, outputs


def cvxpy_step(params: MpcParams, state: MpcInput, window: ReferenceWindow) -> FloatArray:
    """The tracking QP of every axis written in cvxpy and solved with OSQP; the first jerks."""
    import scipy.linalg

    cp: Any = importlib.import_module("cvxpy")

    a_mat, b_vec = model_matrices(params.dt_s)
    n = params.horizon
    q = np.diag([params.w_pos, params.w_vel, params.w_acc])
    p_f = scipy.linalg.solve_discrete_are(a_mat, b_vec[:, None], q, np.array([[params.gamma]]))
    lo, hi = params.acc_lower_m_s2, params.acc_upper_m_s2
    first = np.empty(3)
    x0s = np.stack([state.position_m, state.velocity_m_s, state.acceleration_m_s2])
    refs = np.stack([window.position_m, window.velocity_m_s, window.acceleration_m_s2], 1)
    for ax in range(3):
        j = cp.Variable(n)
        s_a = cp.Variable(n, nonneg=True)
        x = [x0s[:, ax]]
        for k in range(n):
            x.append(a_mat @ x[-1] + b_vec * j[k])
        jref = np.diff(refs[:, 2, ax]) / params.dt_s
        cost = params.gamma * cp.sum_squares(j - jref)
        for k in range(1, n + 1):
            w = p_f if k == n else q
            cost += cp.quad_form(x[k] - refs[k, :, ax], w)
        cost += params.acc_slack_weight * cp.sum(s_a)
        cost += params.slack_quadratic_weight * cp.sum_squares(s_a)
        cons = [cp.abs(j) <= params.jerk_max_m_s3]
        for k in range(1, n + 1):
            cons += [x[k][2] <= hi[ax] + s_a[k - 1], x[k][2] >= lo[ax] - s_a[k - 1]]
        if ax == 2:
            s_f = cp.Variable(n, nonneg=True)
            cost += params.floor_slack_weight * cp.sum(s_f)
            cost += params.slack_quadratic_weight * cp.sum_squares(s_f)
            cons += [x[k][0] + s_f[k - 1] >= window.floor_z_m[k] for k in range(1, n + 1)]
        prob = cp.Problem(cp.Minimize(cost), cons)
        prob.solve(solver=cp.OSQP, eps_abs=params.eps_abs, eps_rel=params.eps_rel)
        first[ax] = float(j.value[0])
    return first


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--cvxpy-steps", type=int, default=100)
    args = parser.parse_args(argv)

    rows: list[dict[str, Any]] = []
    payload: dict[str, Any] = {"steps": args.steps, "layouts": {}}
    loop_inputs: list[tuple[MpcInput, ReferenceWindow]] = []
    loop_outputs: list[MpcOutput] = []
    default = MpcParams(control_period_s=0.02)
    for layout in ("per_axis", "block"):
        params = MpcParams(control_period_s=0.02, layout=layout)
        step_us, osqp_us, inputs, outputs = closed_loop(params, args.steps)
        if layout == default.layout:
            loop_inputs, loop_outputs = inputs, outputs
        st, so = stats_ms(step_us), stats_ms(osqp_us)  # samples are us: fields read as us
        iters = np.array([o.iterations for o in outputs])
        entry = {
            "step_us": st.as_dict(),
            "osqp_us": so.as_dict(),
            "iterations_median": float(np.median(iters)),
            "iterations_p99": float(np.percentile(iters, 99)),
            "fallbacks": int(sum(o.fallback for o in outputs)),
            "p99_ratio_step_over_osqp": st.p99_ms / so.p99_ms,
        }
        payload["layouts"][layout] = entry
        rows.append(
            {
                "layout": layout,
                "step_med_us": st.median_ms,
                "step_p99_us": st.p99_ms,
                "osqp_med_us": so.median_ms,
                "osqp_p99_us": so.p99_ms,
                "p99_ratio": entry["p99_ratio_step_over_osqp"],
                "iter_med": entry["iterations_median"],
                "fallbacks": entry["fallbacks"],
            }
        )

    picks = np.linspace(0, len(loop_inputs) - 1, args.cvxpy_steps).astype(int)
    cvx_us, diffs = [], []
    for i in picks:
        state, window = loop_inputs[i]
        t0 = time.perf_counter()
        jerk = cvxpy_step(default, state, window)
        cvx_us.append((time.perf_counter() - t0) * 1e6)
        diffs.append(float(np.max(np.abs(jerk - loop_outputs[i].jerk_m_s3))))
    sc = stats_ms(cvx_us)
    ours = payload["layouts"][default.layout]["step_us"]
    payload["cvxpy_us"] = sc.as_dict()
    payload["cvxpy_max_jerk_diff_m_s3"] = max(diffs)
    payload["speedup_vs_cvxpy_median"] = sc.median_ms / ours["median_ms"]
    rows.append(
        {
            "layout": "cvxpy",
            "step_med_us": sc.median_ms,
            "step_p99_us": sc.p99_ms,
            "p99_ratio": "",
            "fallbacks": "",
        }
    )
    print(format_table(rows))
    print(
        f"speed-up vs cvxpy (median): {payload['speedup_vs_cvxpy_median']:.0f}x; "
        f"max |jerk - cvxpy jerk| = {payload['cvxpy_max_jerk_diff_m_s3']:.2e} m/s^3"
    )
    if args.out is not None:
        print(f"wrote {write_json(args.out, 'bench_mpc', payload)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
