"""Control-step benchmark (issue 3): one full ``FlightController.step`` vs bare OSQP vs cvxpy.

The bundled mission (``configs/default.toml``: the 50 x 50 m arena, alpha 2, 2 m/s, 50 Hz, dt
0.1 s, Np 5) is planned and its reference built as ``mission_service.simulate`` does, then flown
in closed loop on the ideal model (the MPC's own triple integrator, eq. 2.8, integrated exactly
over each control period). Passes over the mission repeat until ``--steps`` steps are timed.

* ``step_us``: wall time of ``FlightController.step`` (reference window, disturbance observer,
  MPC vectors + three OSQP update/solve, rollout, setpoint conversion eq. 2.3-2.5),
  ``time.perf_counter``;
* ``osqp_us``: ``MpcOutput.solve_us`` of the same steps (sum over axes of OSQP's
  ``info.run_time``, the bare solve);
* ``window_us`` / ``setpoint_us``: the reference window and the setpoint conversion of the same
  steps timed again on their own (both pure), to show where the rest of the step goes;
* ``cvxpy_us``: the same per-axis QPs in cvxpy (``bench_mpc.cvxpy_step``: built with
  ``Variable``/``Problem`` and solved with OSQP every call) on ``--cvxpy-steps`` states sampled
  from each pass, run right after that pass (runs interleaved by block: load drift hits both).

Goals (ratios measured in the same run): ``step_us`` p99 <= 3 x ``osqp_us`` p99, and the step
>= 30 x faster than cvxpy (median ratio).

Usage: ``python benchmarks/bench_control_step.py [--out DIR] [--steps 3000] [--cvxpy-steps 100]``.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from _common import format_table, stats_ms, write_json
from bench_mpc import cvxpy_step

from mission_service.config import load_config
from mission_service.core.controller import FlightController
from mission_service.core.flatness import attitude_rate_setpoint
from mission_service.core.mpc import MpcInput
from mission_service.core.reference import Trajectory
from mission_service.core.route import RoutePlanner
from mission_service.mission_setup import MissionSetup, load_mission
from mission_service.simulate import IdealVehicle
from mission_service.types import FloatArray, ReferenceWindow

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "default.toml"
WARMUP_STEPS = 20
"""Steps at the start of the first pass left out of the statistics (cold caches, first solve)."""


@dataclass(frozen=True, eq=False)
class StepSample:
    """What one step saw and decided, kept to re-time its parts and to feed cvxpy."""

    t_s: float
    position_m: FloatArray
    velocity_m_s: FloatArray
    acceleration_cmd_m_s2: FloatArray
    jerk_m_s3: FloatArray
    acceleration_out_m_s2: FloatArray
    step_us: float
    osqp_us: float
    fallback: bool


def fly_pass(setup: MissionSetup, trajectory: Trajectory, max_steps: int) -> list[StepSample]:
    """One closed-loop pass over the reference on the ideal model (fresh controller)."""
    controller = setup.controller()
    period = setup.mpc.period_s
    vehicle = IdealVehicle(trajectory.sample(trajectory.t0_s)[0], period)
    t = trajectory.t0_s
    samples: list[StepSample] = []
    while t <= trajectory.t_end_s + setup.cfg.mission.hold_s and len(samples) < max_steps:
        position, velocity, attitude = vehicle.state()
        a_prev = controller.last_acceleration_m_s2.copy()
        tic = time.perf_counter()
        cmd = controller.step(t, position, velocity, trajectory, attitude)
        step_us = (time.perf_counter() - tic) * 1e6
        samples.append(
            StepSample(
                t,
                position,
                velocity,
                a_prev,
                cmd.jerk_m_s3,
                cmd.acceleration_m_s2,
                step_us,
                cmd.mpc.solve_us,
                cmd.mpc.fallback,
            )
        )
        vehicle.apply(cmd.jerk_m_s3)
        t += period
    return samples


def time_parts(
    setup: MissionSetup, controller: FlightController, trajectory: Trajectory, s: StepSample
) -> tuple[float, float]:
    """The reference window and the setpoint conversion of one recorded step, in microseconds."""
    tic = time.perf_counter()
    controller.window(trajectory, s.t_s)
    mid = time.perf_counter()
    attitude_rate_setpoint(setup.flatness, s.acceleration_out_m_s2, s.jerk_m_s3, 0.0, 0.0)
    return (mid - tic) * 1e6, (time.perf_counter() - mid) * 1e6


def cvxpy_batch(
    setup: MissionSetup,
    controller: FlightController,
    trajectory: Trajectory,
    picks: list[StepSample],
) -> tuple[list[float], list[float]]:
    """cvxpy solve times (us) and |jerk - ours| (m/s^3) on the picked steps' states."""
    times, diffs = [], []
    for s in picks:
        window: ReferenceWindow = controller.window(trajectory, s.t_s)
        state = MpcInput(s.position_m, s.velocity_m_s, s.acceleration_cmd_m_s2)
        tic = time.perf_counter()
        jerk = cvxpy_step(setup.mpc, state, window)
        times.append((time.perf_counter() - tic) * 1e6)
        diffs.append(float(np.max(np.abs(jerk - s.jerk_m_s3))))
    return times, diffs


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print the table, write ``DIR/bench_control_step.json``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--cvxpy-steps", type=int, default=100, help="in total, over all passes")
    args = parser.parse_args(argv)

    setup = load_mission(load_config(args.config))
    route = RoutePlanner(setup.terrain, setup.route)
    goal = setup.cfg.mission.goal
    assert goal is not None, "the benchmark needs a configured goal"
    trajectory = route.trajectory(route.plan(setup.cfg.mission.start, goal))
    parts_controller = setup.controller()

    timed: list[StepSample] = []
    window_us, setpoint_us, cvx_us, cvx_diff = [], [], [], []
    passes = 0
    while len(timed) < args.steps:
        skip = WARMUP_STEPS if passes == 0 else 0
        kept = fly_pass(setup, trajectory, args.steps - len(timed) + skip)[skip:]
        passes += 1
        timed += kept
        for s in kept:
            w, c = time_parts(setup, parts_controller, trajectory, s)
            window_us.append(w)
            setpoint_us.append(c)
        n_pick = max(1, round(args.cvxpy_steps * len(kept) / args.steps))
        picks = [kept[int(i)] for i in np.linspace(0, len(kept) - 1, n_pick)]
        ct, cd = cvxpy_batch(setup, parts_controller, trajectory, picks)
        cvx_us += ct
        cvx_diff += cd

    st = stats_ms([s.step_us for s in timed])  # samples in us: the fields read as us
    so = stats_ms([s.osqp_us for s in timed])
    sw, sc, sx = stats_ms(window_us), stats_ms(setpoint_us), stats_ms(cvx_us)
    payload: dict[str, Any] = {
        "config": str(args.config),
        "rate_hz": setup.cfg.mpc.rate_hz,
        "steps": len(timed),
        "passes": passes,
        "fallbacks": int(sum(s.fallback for s in timed)),
        "step_us": st.as_dict(),
        "osqp_us": so.as_dict(),
        "window_us": sw.as_dict(),
        "setpoint_us": sc.as_dict(),
        "cvxpy_us": sx.as_dict(),
        "cvxpy_max_jerk_diff_m_s3": max(cvx_diff),
        "p99_ratio_step_over_osqp": st.p99_ms / so.p99_ms,
        "median_ratio_step_over_osqp": st.median_ms / so.median_ms,
        "speedup_vs_cvxpy_median": sx.median_ms / st.median_ms,
        "goals": {"step_p99_over_osqp_p99_max": 3.0, "speedup_vs_cvxpy_min": 30.0},
    }
    payload["goals_met"] = {
        "step_p99_le_3x_osqp_p99": payload["p99_ratio_step_over_osqp"] <= 3.0,
        "ge_30x_faster_than_cvxpy": payload["speedup_vs_cvxpy_median"] >= 30.0,
    }
    rows: list[dict[str, object]] = [
        {"what": name, "n": s.n, "median_us": s.median_ms, "p95_us": s.p95_ms, "p99_us": s.p99_ms}
        for name, s in (
            ("control step", st),
            ("bare OSQP (3 axes)", so),
            ("  window alone", sw),
            ("  setpoint alone", sc),
            ("cvxpy (3 axes)", sx),
        )
    ]
    print(format_table(rows))
    print(
        f"step p99 / OSQP p99 = {payload['p99_ratio_step_over_osqp']:.2f} (goal <= 3); "
        f"cvxpy median / step median = {payload['speedup_vs_cvxpy_median']:.0f}x (goal >= 30); "
        f"max |jerk - cvxpy jerk| = {payload['cvxpy_max_jerk_diff_m_s3']:.2e} m/s^3; "
        f"fallbacks {payload['fallbacks']}"
    )
    if args.out is not None:
        print(f"wrote {write_json(args.out, 'bench_control_step', payload)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
