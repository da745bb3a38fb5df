"""Control-step benchmark (issue 14): ``FlightController.step`` vs bare OSQP vs parametric cvxpy.

The bundled mission (``configs/default.toml``: the 50 x 50 m arena, alpha 2, 2 m/s, 50 Hz, dt
0.1 s, Np 5) is planned and its reference built as ``mission_service.simulate`` does, then flown
in closed loop on the ideal model (the MPC's own triple integrator, eq. 2.8, integrated exactly
over each control period); the measured attitude handed to the step is the one it commanded last
(ideal attitude tracking), so the setpoint conversion runs its attitude feedback as in the
daemon. Passes over the mission repeat until ``--steps`` steps are timed. Per pass, in order:

* ``beside_bare.step_us``: a pass of the mission as configured (the parameters
  ``load_mission`` builds: the closed form when no bound binds, OSQP otherwise) with the bare
  OSQP solve of each step's QP run right after the step (below), so that load on the shared
  machine hits both alike: the p99 goal is read from this pair;
* for each variant, ``mission`` (as configured) and ``osqp_every_step`` (the same with
  ``exact_unconstrained`` off), a clean pass (only the ideal model between steps: the medians
  and the cvxpy ratio): ``step_us``, the wall time of ``FlightController.step``
  (``time.perf_counter``), and its breakdown, the pass replayed through separate parts in the
  same order with the same inputs (the replayed jerks equal the step's:
  ``replay_max_jerk_diff_m_s3``): ``window_us`` (``FlightController.window``, i.e.
  ``Trajectory.window``), ``observer_us``, ``mpc_us`` (``MpcTracker.step``),
  ``mpc_osqp_run_us`` (OSQP's ``run_time`` inside it), ``setpoint_us``;
* ``bare_osqp_us``: right after each step of the ``beside_bare`` pass, that step's QPs
  (``MpcTracker.qp_data`` of a shadow tracker fed by a shadow observer: the same inputs, untimed)
  given to ``osqp.OSQP`` objects set up as the tracker's and called as an OSQP user does,
  ``update(q=, l=, u=)`` then ``solve()``, warm-started from step to step (wall time;
  ``bench_mpc.BareOsqp``); ``bare_osqp_run_us`` is OSQP's ``run_time`` of those solves;
* ``cvxpy_us``: ``bench_mpc.CvxpyMpc`` (one ``Problem`` with ``Parameter``s, DPP, OSQP,
  ``warm_start=True``, the tracker's tolerances) on the ``mission`` variant's steps, in order
  (all, or ``--cvxpy-steps`` consecutive ones in total); its first solve per pass (OSQP's setup)
  is left out; ``cvxpy_jerk_diff_m_s3`` its first jerks against the step's;
* with ``--baseline-tree DIR``: ``baseline.step_us`` and its replayed parts, the same number of
  steps flown by the code in ``DIR`` (main's files: ``git archive main mission_service | tar -x
  -C DIR``), in a child process with ``DIR`` first on ``PYTHONPATH`` running this script with
  ``--step-only`` (public API only).

Goals (ratios within the run): ``beside_bare.step_us`` p99 <= 3 x ``bare_osqp_us`` p99, and
``mission.step_us`` >= 30 x faster than cvxpy (median ratio; the p99 ratio is reported too).
The JSON's top-level ``step_us``, ``osqp_us`` and ``speedup_vs_cvxpy_median`` (read by
``run_all.py``) are the ``beside_bare`` step, the bare OSQP and the ``mission`` median ratio.

Usage: ``python benchmarks/bench_control_step.py [--out DIR] [--steps 3000] [--cvxpy-steps N]
[--baseline-tree DIR]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from _common import TimingStats, format_table, stats_ms, write_json
from bench_mpc import BareOsqp, consecutive, cvxpy_run

from mission_service.config import load_config
from mission_service.core.estimator import DisturbanceObserver
from mission_service.core.flatness import attitude_rate_setpoint
from mission_service.core.mpc import MpcInput, MpcTracker
from mission_service.core.reference import Trajectory
from mission_service.core.route import RoutePlanner
from mission_service.mission_setup import MissionSetup, load_mission
from mission_service.simulate import IdealVehicle
from mission_service.types import FloatArray, ReferenceWindow

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "default.toml"
WARMUP_STEPS = 20
"""Steps at the start of each process's first pass left out of the statistics."""
LEVEL_Q = np.array([1.0, 0.0, 0.0, 0.0])


@dataclass(frozen=True, eq=False)
class StepSample:
    """What one step saw and decided, kept to replay its parts."""

    t_s: float
    position_m: FloatArray
    velocity_m_s: FloatArray
    attitude_q: FloatArray
    acceleration_cmd_m_s2: FloatArray
    jerk_m_s3: FloatArray
    step_us: float
    bare_us: float = math.nan
    bare_run_us: float = math.nan


class BareBeside:
    """The bare OSQP solve of each step's QP, run right after the step (so that load on the
    machine hits both alike): a shadow observer reproduces the controller's disturbance
    estimate from the same inputs, a shadow tracker gives the QPs (``qp_data``, untimed)."""

    def __init__(self, setup: MissionSetup) -> None:
        self.observer, self.tracker = DisturbanceObserver(), MpcTracker(setup.mpc)
        self.params, self.period = setup.mpc, setup.mpc.period_s
        self.bare: BareOsqp | None = None

    def solve(
        self, state: tuple[FloatArray, FloatArray, FloatArray], window: ReferenceWindow
    ) -> tuple[float, float]:
        """``state`` = (position, velocity, acceleration commanded last)."""
        position, velocity, a_prev = state
        d = self.observer.update(velocity, a_prev, self.period).disturbance_m_s2
        problems = self.tracker.qp_data(MpcInput(position, velocity, a_prev, d), window)
        if self.bare is None:
            self.bare = BareOsqp(self.params, problems)
        return self.bare.solve(problems)


def mission(config: Path) -> tuple[MissionSetup, Trajectory]:
    """The bundled mission's setup and reference, built as ``simulate`` does."""
    setup = load_mission(load_config(config))
    route = RoutePlanner(setup.terrain, setup.route)
    goal = setup.cfg.mission.goal
    if goal is None:
        raise SystemExit(f"{config}: the benchmark needs a configured goal")
    trajectory = route.trajectory(route.plan(setup.cfg.mission.start, goal))
    return setup, trajectory


def fly_pass(
    setup: MissionSetup, trajectory: Trajectory, max_steps: int, bare: bool = False
) -> list[StepSample]:
    """One closed-loop pass over the reference on the ideal model (fresh controller), with the
    bare OSQP solve of each step's QP beside it when ``bare``. Without it only the public
    ``FlightController`` API is used, so that it also runs on another tree's code."""
    controller = setup.controller()
    beside = BareBeside(setup) if bare else None
    period = setup.mpc.period_s
    vehicle = IdealVehicle(trajectory.sample(trajectory.t0_s)[0], period)
    t, attitude = trajectory.t0_s, LEVEL_Q
    samples: list[StepSample] = []
    while t <= trajectory.t_end_s + setup.cfg.mission.hold_s and len(samples) < max_steps:
        position, velocity, _ = vehicle.state()
        a_prev = controller.last_acceleration_m_s2.copy()
        tic = time.perf_counter()
        cmd = controller.step(t, position, velocity, trajectory, attitude)
        step_us = (time.perf_counter() - tic) * 1e6
        bare_us = (math.nan, math.nan)
        if beside is not None:
            bare_us = beside.solve((position, velocity, a_prev), controller.window(trajectory, t))
        samples.append(
            StepSample(t, position, velocity, attitude, a_prev, cmd.jerk_m_s3, step_us, *bare_us)
        )
        attitude = cmd.setpoint.attitude_q
        vehicle.apply(cmd.jerk_m_s3)
        t += period
    return samples


@dataclass
class Replay:
    """The parts of a pass timed on their own, and what the MPC saw (for the baselines)."""

    window_us: list[float]
    observer_us: list[float]
    mpc_us: list[float]
    mpc_osqp_run_us: list[float]
    setpoint_us: list[float]
    jerk_diff_m_s3: list[float]
    inputs: list[tuple[MpcInput, ReferenceWindow]]


def replay_parts(setup: MissionSetup, trajectory: Trajectory, samples: list[StepSample]) -> Replay:
    """Replay a pass through a fresh observer, tracker and the setpoint conversion, in order."""
    controller = setup.controller()
    observer, tracker = DisturbanceObserver(), MpcTracker(setup.mpc)
    yaw_deg = setup.cfg.mission.yaw_deg
    yaw = 0.0 if yaw_deg is None else float(np.deg2rad(yaw_deg))  # first attitude is level
    period = setup.mpc.period_s
    out = Replay([], [], [], [], [], [], [])
    for s in samples:
        t0 = time.perf_counter()
        window = controller.window(trajectory, s.t_s)
        t1 = time.perf_counter()
        estimate = observer.update(s.velocity_m_s, s.acceleration_cmd_m_s2, period)
        t2 = time.perf_counter()
        state = MpcInput(
            s.position_m, s.velocity_m_s, s.acceleration_cmd_m_s2, estimate.disturbance_m_s2
        )
        t3 = time.perf_counter()
        mpc = tracker.step(state, window)
        t4 = time.perf_counter()
        attitude_rate_setpoint(
            setup.flatness, mpc.acceleration_m_s2, mpc.jerk_m_s3, yaw, 0.0, s.attitude_q
        )
        t5 = time.perf_counter()
        out.window_us.append((t1 - t0) * 1e6)
        out.observer_us.append((t2 - t1) * 1e6)
        out.mpc_us.append((t4 - t3) * 1e6)
        out.setpoint_us.append((t5 - t4) * 1e6)
        out.mpc_osqp_run_us.append(mpc.solve_us)
        out.jerk_diff_m_s3.append(float(np.max(np.abs(mpc.jerk_m_s3 - s.jerk_m_s3))))
        out.inputs.append((state, window))
    return out


def baseline_pass(tree: Path, config: Path, steps: int) -> tuple[dict[str, list[float]], str]:
    """``steps`` step times (us) of the code in ``tree`` and its replayed parts (``PARTS``),
    flown in a child process; and the child's package path."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    cmd = [sys.executable, __file__, "--step-only", "--steps", str(steps), "--config", str(config)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True, cwd=tree)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    package = str(result.pop("package"))
    return {name: [float(v) for v in values] for name, values in result.items()}, package


def step_only(config: Path, steps: int) -> int:
    """Child mode: fly ``steps`` timed steps and replay their parts; print one JSON line with
    ``step_us``, the ``PARTS`` and ``package`` (the path of the code that ran)."""
    import mission_service

    setup, trajectory = mission(config)
    timed: dict[str, list[float]] = defaultdict(list)
    skip = WARMUP_STEPS
    while len(timed["step_us"]) < steps:
        flown = fly_pass(setup, trajectory, steps - len(timed["step_us"]) + skip)
        replay = replay_parts(setup, trajectory, flown)
        timed["step_us"] += [s.step_us for s in flown[skip:]]
        for part in PARTS:
            timed[part] += getattr(replay, part)[skip:]
        skip = 0
    print(json.dumps({**timed, "package": mission_service.__file__}))
    return 0


def _row(name: str, s: TimingStats) -> dict[str, object]:
    return {
        "what": name,
        "n": s.n,
        "median_us": s.median_ms,
        "p95_us": s.p95_ms,
        "p99_us": s.p99_ms,
    }


def variants(setup: MissionSetup) -> dict[str, MissionSetup]:
    """The mission as configured and, when it takes closed-form solutions, the same with OSQP
    on every step (the solver-bound case)."""
    out = {"mission": setup}
    if setup.mpc.exact_unconstrained:
        every = dataclasses.replace(setup.mpc, exact_unconstrained=False)
        out["osqp_every_step"] = dataclasses.replace(setup, mpc=every)
    return out


PARTS = ("window_us", "observer_us", "mpc_us", "mpc_osqp_run_us", "setpoint_us")


def run(args: argparse.Namespace) -> tuple[dict[str, list[float]], dict[str, Any]]:
    """The interleaved passes; the samples by name and the accuracy figures."""
    setup, trajectory = mission(args.config)
    setups = variants(setup)
    samples: dict[str, list[float]] = defaultdict(list)
    replay_diff, cvx_diff, passes, baseline_package = 0.0, [], 0, ""
    while len(samples["mission.step_us"]) < args.steps:
        # whole passes are replayed (same observer and warm-start history); the first steps
        # of the first pass are left out of every statistic
        skip = WARMUP_STEPS if passes == 0 else 0
        n_max = args.steps - len(samples["mission.step_us"]) + skip
        passes += 1
        beside = fly_pass(setup, trajectory, n_max, bare=True)
        samples["beside_bare.step_us"] += [s.step_us for s in beside[skip:]]
        samples["bare_osqp_us"] += [s.bare_us for s in beside[skip:]]
        samples["bare_osqp_run_us"] += [s.bare_run_us for s in beside[skip:]]
        for name, vsetup in setups.items():
            flown = fly_pass(vsetup, trajectory, n_max)
            replay = replay_parts(vsetup, trajectory, flown)
            samples[f"{name}.step_us"] += [s.step_us for s in flown[skip:]]
            for part in PARTS:
                samples[f"{name}.{part}"] += getattr(replay, part)[skip:]
            replay_diff = max(replay_diff, *replay.jerk_diff_m_s3)
            if name == "mission":
                share = None if args.cvxpy_steps is None else args.cvxpy_steps * len(flown)
                picks = consecutive(len(flown), None if share is None else share // args.steps)
                jerks = [s.jerk_m_s3 for s in flown]
                cvx_us, diffs = cvxpy_run(vsetup.mpc, replay.inputs, jerks, picks)
                samples["cvxpy_us"] += cvx_us[1:]
                cvx_diff += diffs
        if args.baseline_tree is not None:
            base, baseline_package = baseline_pass(
                args.baseline_tree.resolve(), args.config.resolve(), len(flown) - skip
            )
            for key, values in base.items():
                samples[f"baseline.{key}"] += values
    info: dict[str, Any] = {
        "rate_hz": setup.cfg.mpc.rate_hz,
        "mpc": {"layout": setup.mpc.layout, "exact_unconstrained": setup.mpc.exact_unconstrained},
        "passes": passes,
        "replay_max_jerk_diff_m_s3": replay_diff,
        "cvxpy_jerk_diff_m_s3": {
            "median": float(np.median(cvx_diff)),
            "p99": float(np.percentile(cvx_diff, 99)),
            "max": float(np.max(cvx_diff)),
        },
        "baseline_package": baseline_package,
    }
    return samples, info


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark, print the table, write ``DIR/bench_control_step.json``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--cvxpy-steps", type=int, default=None, help="in total (default all)")
    parser.add_argument("--baseline-tree", type=Path, default=None)
    parser.add_argument("--step-only", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.step_only:
        return step_only(args.config, args.steps)

    samples, info = run(args)
    stats = {name: stats_ms(v) for name, v in samples.items() if v}  # us: fields read as us
    bare, cvx = stats["bare_osqp_us"], stats["cvxpy_us"]
    labels = {
        "mission": "control step",
        "beside_bare": "control step, bare OSQP beside",
        "osqp_every_step": "control step, OSQP every step",
        "baseline": f"control step, {args.baseline_tree}",
    }
    ratios = {
        name: {
            "p99_step_over_bare_osqp": st.p99_ms / bare.p99_ms,
            "median_step_over_bare_osqp": st.median_ms / bare.median_ms,
            "speedup_vs_cvxpy_median": cvx.median_ms / st.median_ms,
            "speedup_vs_cvxpy_p99": cvx.p99_ms / st.p99_ms,
        }
        for name in labels
        if (st := stats.get(f"{name}.step_us")) is not None
    }
    ours, beside = ratios["mission"], ratios["beside_bare"]
    payload: dict[str, Any] = {
        "config": str(args.config),
        "steps": stats["mission.step_us"].n,
        **info,
        **{name: s.as_dict() for name, s in stats.items()},
        "step_us": stats["beside_bare.step_us"].as_dict(),
        "osqp_us": bare.as_dict(),
        "speedup_vs_cvxpy_median": ours["speedup_vs_cvxpy_median"],
        "ratios": ratios,
        "goals": {"step_p99_over_bare_osqp_p99_max": 3.0, "speedup_vs_cvxpy_min": 30.0},
        "goals_met": {
            "step_p99_le_3x_bare_osqp_p99": beside["p99_step_over_bare_osqp"] <= 3.0,
            "ge_30x_faster_than_cvxpy_median": ours["speedup_vs_cvxpy_median"] >= 30.0,
        },
    }
    if "baseline.step_us" in stats:
        base, st = stats["baseline.step_us"], stats["mission.step_us"]
        payload["speedup_vs_baseline"] = {
            "median": base.median_ms / st.median_ms,
            "p99": base.p99_ms / st.p99_ms,
        }
    part_labels = ("window (reference.py)", "observer", "MPC", "MPC's OSQP run_time", "setpoint")
    rows = []
    for name, label in labels.items():
        if f"{name}.step_us" in stats:
            rows.append(_row(label, stats[f"{name}.step_us"]))
        for part, part_label in zip(PARTS, part_labels, strict=True):
            if f"{name}.{part}" in stats:
                rows.append(_row(f"{label}: {part_label}", stats[f"{name}.{part}"]))
    rows += [
        _row("bare OSQP update+solve", bare),
        _row("bare OSQP run_time", stats["bare_osqp_run_us"]),
        _row("cvxpy DPP, warm start", cvx),
    ]
    print(format_table(rows))
    for name, r in ratios.items():
        print(
            f"{labels[name]}: p99 / bare OSQP p99 = {r['p99_step_over_bare_osqp']:.2f} (goal <= 3);"
            f" cvxpy / step: median {r['speedup_vs_cvxpy_median']:.1f}x (goal >= 30),"
            f" p99 {r['speedup_vs_cvxpy_p99']:.1f}x"
        )
    if "speedup_vs_baseline" in payload:
        sb = payload["speedup_vs_baseline"]
        print(
            f"vs {info['baseline_package']}: {sb['median']:.2f}x (median), {sb['p99']:.2f}x (p99)"
        )
    cd = info["cvxpy_jerk_diff_m_s3"]
    print(
        f"|jerk - cvxpy jerk| median {cd['median']:.1e}, p99 {cd['p99']:.1e}, max {cd['max']:.1e}"
        f" m/s^3; replay |jerk diff| {info['replay_max_jerk_diff_m_s3']:.1e}"
    )
    if args.out is not None:
        print(f"wrote {write_json(args.out, 'bench_control_step', payload)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
