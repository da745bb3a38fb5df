"""MPC step benchmark: ``MpcTracker.step`` (both QP layouts, with and without the closed form)
vs bare OSQP on the same QPs vs parametric cvxpy.

A closed loop on the ideal model (exact integration of the triple integrator at the control
period, 0.02 s, dt 0.1 s, Np 5) tracks a 10 m circle at 2 m/s with z = 5 + sin(0.5 t). Per
variant (``per_axis``, ``block``, and each with ``exact_unconstrained``) and step:

* ``step_us``: wall time of ``MpcTracker.step`` (``time.perf_counter``); ``osqp_run_us`` OSQP's
  own ``run_time`` inside it (0 on a closed-form step);
* ``osqp_us``: right after each step, its QPs (``MpcTracker.qp_data`` of a shadow tracker,
  untimed) solved by ``osqp.OSQP`` objects set up as the tracker's and called through OSQP's
  public API, ``update(q, l, u)`` + ``solve()``, warm-started along the loop (wall time;
  :class:`BareOsqp`);
* ``cvxpy_us``: :class:`CvxpyMpc` (one ``Problem`` with ``Parameter``s, DPP, OSQP,
  ``warm_start=True``, the tracker's tolerances) on ``--cvxpy-steps`` consecutive steps of the
  ``per_axis`` loop (all by default), in order; its jerks are compared with the tracker's.

Goals: ``step_us`` p99 <= 3 x ``osqp_us`` p99, and >= 30 x faster than cvxpy (median ratio).

Usage: ``python benchmarks/bench_mpc.py [--out DIR] [--steps 2000] [--cvxpy-steps N]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import sys
import time
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import osqp
import scipy.sparse as sp
from _common import format_table, stats_ms, write_json

from mission_service.core.mpc import (
    MpcInput,
    MpcOutput,
    MpcParams,
    MpcTracker,
    model_matrices,
)
from mission_service.types import FloatArray, ReferenceWindow

if TYPE_CHECKING:  # not in older trees, whose step --baseline-tree times
    from mission_service.core.mpc import QpData

Steps = list[tuple[MpcInput, ReferenceWindow]]


def circle(t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """10 m circle at 2 m/s, z = 5 + sin(0.5 t): position, velocity, acceleration (..., 3)."""
    r, w = 10.0, 0.2
    p = np.stack([r * np.cos(w * t), r * np.sin(w * t), 5.0 + np.sin(0.5 * t)], -1)
    v = np.stack([-r * w * np.sin(w * t), r * w * np.cos(w * t), 0.5 * np.cos(0.5 * t)], -1)
    a = np.stack(
        [-r * w * w * np.cos(w * t), -r * w * w * np.sin(w * t), -0.25 * np.sin(0.5 * t)], -1
    )
    return p, v, a


def closed_loop(
    params: MpcParams, steps: int
) -> tuple[list[float], list[float], list[float], Steps, list[MpcOutput]]:
    """Run the loop with the bare OSQP solve of each step's QPs right after the step (so that
    load on the shared machine hits both alike); step wall times (us), OSQP run times inside the
    step (us), bare OSQP wall times (us), the inputs and the outputs."""
    tracker, shadow = MpcTracker(params), MpcTracker(params)
    bare: BareOsqp | None = None
    tc, n = params.period_s, params.horizon
    a_mat, b_vec = model_matrices(tc)
    p0, v0, a0 = circle(np.zeros(()))
    x = np.stack([p0, v0, a0])
    floor = np.full(n + 1, -100.0)
    step_us, osqp_us, bare_us, inputs, outputs = [], [], [], [], []
    for i in range(steps):
        t = i * tc
        rp, rv, ra = circle(np.asarray(t + params.dt_s * np.arange(n + 1), dtype=np.float64))
        window = ReferenceWindow(t, params.dt_s, rp, rv, ra, floor)
        state = MpcInput(x[0].copy(), x[1].copy(), x[2].copy())
        t0 = time.perf_counter()
        out = tracker.step(state, window)
        step_us.append((time.perf_counter() - t0) * 1e6)
        problems = shadow.qp_data(state, window)
        bare = BareOsqp(params, problems) if bare is None else bare
        bare_us.append(bare.solve(problems)[0])
        osqp_us.append(out.solve_us)
        inputs.append((state, window))
        outputs.append(out)
        x = a_mat @ x + np.outer(b_vec, out.jerk_m_s3)
    return step_us, osqp_us, bare_us, inputs, outputs


class BareOsqp:
    """OSQP objects set up as the tracker's (its matrices and settings, and its setup vectors:
    OSQP's scaling depends on the setup's ``q``), called through OSQP's public API as an OSQP
    user does: ``update(q=, l=, u=)`` then ``solve()``, warm-started from call to call."""

    def __init__(self, params: MpcParams, problems: tuple[QpData, ...]) -> None:
        self.solvers = []
        for qp in problems:
            solver = osqp.OSQP()
            n_var, n_con = qp.q.shape[0], qp.lower.shape[0]
            solver.setup(
                sp.triu(sp.csc_matrix(qp.P), format="csc"),
                np.zeros(n_var),
                sp.csc_matrix(qp.A),
                np.full(n_con, -np.inf),
                np.full(n_con, np.inf),
                **params.osqp_settings,
            )
            self.solvers.append(solver)

    def solve(self, problems: tuple[QpData, ...]) -> tuple[float, float]:
        """Wall time (us) of updating and solving a step's problems, and OSQP's ``run_time``
        (us) of those solves."""
        run_s = 0.0
        tic = time.perf_counter()
        for solver, qp in zip(self.solvers, problems, strict=True):
            solver.update(q=qp.q, l=qp.lower, u=qp.upper)
            run_s += solver.solve(raise_error=False).info.run_time
        return (time.perf_counter() - tic) * 1e6, run_s * 1e6


def consecutive(n_total: int, n_pick: int | None) -> range:
    """``n_pick`` consecutive indices centred in ``range(n_total)`` (all when None)."""
    if n_pick is None or n_pick >= n_total:
        return range(n_total)
    start = (n_total - n_pick) // 2
    return range(start, start + max(1, n_pick))


def cvxpy_run(
    params: MpcParams, inputs: Steps, jerks: list[FloatArray], picks: range
) -> tuple[list[float], list[float]]:
    """:class:`CvxpyMpc` wall times (us) and ``|jerk - ours|`` (m/s^3) on ``picks``, in order."""
    model = CvxpyMpc(params)
    times, diffs = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "solution may be inaccurate": counted in the diffs
        for i in picks:
            state, window = inputs[i]
            tic = time.perf_counter()
            jerk = model.solve(state, window)
            times.append((time.perf_counter() - tic) * 1e6)
            diffs.append(float(np.max(np.abs(jerk - jerks[i]))))
    return times, diffs


class CvxpyMpc:
    """The tracking QP of the three axes as a cvxpy user writes it today: one ``Problem`` with
    ``Parameter``s for the state, the reference, the floor and the disturbance estimate (DPP:
    canonicalised once, each solve only maps the parameters to the solver's data), solved by OSQP
    with ``warm_start=True`` and the tracker's tolerances. Model, cost, slacks and bounds are
    those of :mod:`mission_service.core.mpc` (states as expressions of the jerks, eq. 2.8)."""

    def __init__(self, params: MpcParams) -> None:
        import scipy.linalg

        if params.cost != "tracking":
            raise ValueError("CvxpyMpc writes the tracking cost only")
        cp: Any = importlib.import_module("cvxpy")
        self._cp, self.params = cp, params
        a_mat, b_vec = model_matrices(params.dt_s)
        n = params.horizon
        w = np.diag([params.w_pos, params.w_vel, params.w_acc])
        p_f = scipy.linalg.solve_discrete_are(a_mat, b_vec[:, None], w, np.array([[params.gamma]]))
        self.x0 = cp.Parameter((3, 3))  # rows p, v, physical a; columns x, y, z
        self.ref = [cp.Parameter((n + 1, 3)) for _ in range(3)]  # position, velocity, acc
        self.floor = cp.Parameter(n)  # rows 1..N
        self.d = cp.Parameter(3)
        self.jerk = cp.Variable((n, 3))
        s_a = cp.Variable((n, 3), nonneg=True)
        s_f = cp.Variable(n, nonneg=True)
        jref = (self.ref[2][1:] - self.ref[2][:-1]) / params.dt_s
        cost = params.gamma * cp.sum_squares(self.jerk - jref)
        cost += params.acc_slack_weight * cp.sum(s_a) + params.floor_slack_weight * cp.sum(s_f)
        cost += params.slack_quadratic_weight * (cp.sum_squares(s_a) + cp.sum_squares(s_f))
        cons = [cp.abs(self.jerk) <= params.jerk_max_m_s3]
        lo, hi = params.acc_lower_m_s2, params.acc_upper_m_s2
        x = self.x0
        for k in range(n):
            x = a_mat @ x + b_vec[:, None] @ self.jerk[k : k + 1, :]
            r = cp.vstack([self.ref[q][k + 1] for q in range(3)])
            chol = np.linalg.cholesky(p_f if k == n - 1 else w)  # W = L L^T
            cost += cp.sum_squares(chol.T @ (x - r))
            cons += [
                x[2, :] <= hi + self.d + s_a[k],
                x[2, :] >= lo + self.d - s_a[k],
                x[0, 2] + s_f[k] >= self.floor[k],
            ]
        self.problem = cp.Problem(cp.Minimize(cost), cons)
        if not self.problem.is_dpp():
            raise RuntimeError("the cvxpy baseline must be DPP")

    def solve(self, state: MpcInput, window: ReferenceWindow) -> FloatArray:
        """Set the parameters, solve warm-started; the first jerk of each axis (3,)."""
        d = np.asarray(state.disturbance_m_s2, dtype=np.float64)
        self.x0.value = np.stack(
            [state.position_m, state.velocity_m_s, state.acceleration_m_s2 + d]
        )
        for param, values in zip(
            self.ref,
            (window.position_m, window.velocity_m_s, window.acceleration_m_s2),
            strict=True,
        ):
            param.value = values
        self.floor.value = window.floor_z_m[1:]
        self.d.value = d
        p = self.params
        self.problem.solve(
            solver=self._cp.OSQP,
            warm_start=True,
            eps_abs=p.eps_abs,
            eps_rel=p.eps_rel,
            max_iter=p.max_iter,
            polishing=p.polish,
        )
        return np.asarray(self.jerk.value[0], dtype=np.float64)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print the table, write ``DIR/bench_mpc.json``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--cvxpy-steps", type=int, default=None)
    args = parser.parse_args(argv)

    base = MpcParams(control_period_s=0.02)
    variants = {
        "per_axis": base,
        "block": dataclasses.replace(base, layout="block"),
        "per_axis+closed_form": dataclasses.replace(base, exact_unconstrained=True),
        "block+closed_form": dataclasses.replace(base, layout="block", exact_unconstrained=True),
    }
    rows: list[dict[str, Any]] = []
    payload: dict[str, Any] = {"steps": args.steps, "layouts": {}}
    loops = {}
    for name, params in variants.items():
        step_us, run_us, bare_us, inputs, outputs = closed_loop(params, args.steps)
        loops[name] = (inputs, outputs)
        st, so, sr = stats_ms(step_us), stats_ms(bare_us), stats_ms(run_us)  # us: fields read as us
        iters = np.array([o.iterations for o in outputs])
        entry = {
            "step_us": st.as_dict(),
            "osqp_us": so.as_dict(),
            "osqp_run_us": sr.as_dict(),
            "iterations_median": float(np.median(iters)),
            "iterations_p99": float(np.percentile(iters, 99)),
            "osqp_skipped_fraction": float(np.mean(iters == 0)),
            "fallbacks": int(sum(o.fallback for o in outputs)),
            "p99_ratio_step_over_osqp": st.p99_ms / so.p99_ms,
        }
        payload["layouts"][name] = entry
        rows.append(
            {
                "variant": name,
                "step_med_us": st.median_ms,
                "step_p99_us": st.p99_ms,
                "osqp_med_us": so.median_ms,
                "osqp_p99_us": so.p99_ms,
                "p99_ratio": entry["p99_ratio_step_over_osqp"],
                "iter_med": entry["iterations_median"],
                "skipped": entry["osqp_skipped_fraction"],
                "fallbacks": entry["fallbacks"],
            }
        )

    inputs, outputs = loops["per_axis"]
    picks = consecutive(len(inputs), args.cvxpy_steps)
    cvx_us, diffs = cvxpy_run(base, inputs, [o.jerk_m_s3 for o in outputs], picks)
    sc = stats_ms(cvx_us)
    payload["cvxpy_us"] = sc.as_dict()
    payload["cvxpy_jerk_diff_m_s3"] = {
        "median": float(np.median(diffs)),
        "p99": float(np.percentile(diffs, 99)),
        "max": float(np.max(diffs)),
    }
    payload["speedup_vs_cvxpy_median"] = (
        sc.median_ms / payload["layouts"]["per_axis"]["step_us"]["median_ms"]
    )
    payload["speedup_vs_cvxpy_median_by_variant"] = {
        name: sc.median_ms / e["step_us"]["median_ms"] for name, e in payload["layouts"].items()
    }
    rows.append(
        {"variant": "cvxpy DPP, warm", "step_med_us": sc.median_ms, "step_p99_us": sc.p99_ms}
    )
    print(format_table(rows))
    print(
        "cvxpy median / step median: "
        + ", ".join(
            f"{k} {v:.0f}x" for k, v in payload["speedup_vs_cvxpy_median_by_variant"].items()
        )
        + f"; |jerk - cvxpy jerk| p99 {payload['cvxpy_jerk_diff_m_s3']['p99']:.1e} m/s^3"
    )
    if args.out is not None:
        print(f"wrote {write_json(args.out, 'bench_mpc', payload)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
