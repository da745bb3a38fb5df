"""``mission-service report``: the thesis's flight figures (Figs. 5.2, 6.3-6.7) from a flight log,
and on request (``--guidance``) the guidance figures of chapter 4 (Figs. 4.2-4.6), as PNG files
(matplotlib, Agg, headless).

Inputs: the flight log CSV (:func:`~mission_service.adapters.flight_log.read_flight_log`) and,
when present, the ``summary.json`` beside it: ``plans`` (every plan version's waypoints),
``threats`` (disks with their receipt time), ``terrain`` (a path or ``"bundled"``),
``obstacles`` (the world file of the buildings, a path or null) and optionally
``limits`` (the fields of :class:`~mission_service.core.metrics.Limits`; absent ones take the
defaults of Table 3.1: jerk 70 m/s^3, the thrust-derived acceleration boxes of eq. 3.6, the
default clearance). Without a summary or terrain the figures that need only the log are still
written: the logged reference stands in for the plan and the logged ``terrain_z`` profile for the
terrain surface. A bad log or a malformed summary is an :class:`InputError`.

Figures:

- ``fig5_2_urban3d.png`` (only with buildings): the buildings (green cuboids), the desired 3-D
  trajectory (the reference, black dots), the planned path (blue dashed), the flown track (red),
  start (*) and goal (o).
- ``fig6_3_path3d.png``: terrain surface, planned path(s) (blue), flown track (red), start (*)
  and goal (o).
- ``fig6_4_error_jerk.png``: the distance error ``e = |p - p_ref|`` and the commanded jerk per
  axis with the bound ``|j| <= jerk_max`` (eq. 3.4), phases shaded, threat receipts marked.
- ``fig6_5_error_acc.png``: ``e`` and the commanded acceleration with the boxes of eq. (3.6).
- ``fig6_6_threat_top.png`` / ``fig6_7_threat_3d.png`` (only with threats): old plans (blue
  dashed), the last plan (blue), the flown track (red), each threat disk (magenta) and centre (*),
  the buildings if any.
- ``clearance.png``: ``z - terrain_z`` with the clearance line (eq. 3.7) and the histogram of
  the MPC step time ``solve_us`` over the ``track`` rows.
- :func:`write_guidance_figures`: ``fig4_2_vtp_line.png`` ... ``fig4_6_nlgl_sine.png``, the
  closed loop of :func:`~mission_service.core.guidance_sim.simulate_guidance`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from mission_service.adapters.flight_log import read_flight_log
from mission_service.adapters.terrain_files import BUNDLED_TERRAIN, load_terrain
from mission_service.adapters.world_files import load_world
from mission_service.config import MissionConfig
from mission_service.core.guidance import (
    GuidanceLaw,
    LoiterOrbit,
    Nlgl,
    Path2D,
    StraightLine,
    Vtp,
    sine_wave,
)
from mission_service.core.guidance_sim import GuidanceRun, GuidanceSimSettings, simulate_guidance
from mission_service.core.metrics import Limits, LogRow, ThreatRecord
from mission_service.core.mpc import MpcParams
from mission_service.core.terrain import Terrain
from mission_service.errors import InputError
from mission_service.plots import (
    block_corners,
    draw_blocks_3d,
    draw_top_background,
    equal_aspect_3d,
    pyplot,
)
from mission_service.types import Block, FloatArray, NoFlyZone

DEFAULT_DPI = 110
_PHASE_COLOURS = {"takeoff": "tab:grey", "hold": "tab:green", "land": "tab:orange"}
_AXES = ("x", "y", "z")
_AXIS_COLOURS = ("tab:red", "tab:green", "tab:blue")
_SURFACE_CELLS = 60
"""At most this many rows/columns of the terrain surface are drawn (plot_surface is slow)."""


@dataclass(frozen=True, eq=False)
class PlanRecord:
    """One plan version of the summary: ``waypoints_m`` is ``(N, 3)`` world ENU."""

    version: int
    reason: str
    waypoints_m: FloatArray


@dataclass(frozen=True, eq=False)
class FlightSeries:
    """The log as columns: ``t_s`` (n,), ``position_m``/``reference_m``/``acceleration_m_s2``/
    ``jerk_m_s3`` (n, 3), ``terrain_z_m``/``solve_us`` (n,), ``phase`` (n,) strings."""

    t_s: FloatArray
    phase: tuple[str, ...]
    position_m: FloatArray
    reference_m: FloatArray
    acceleration_m_s2: FloatArray
    jerk_m_s3: FloatArray
    terrain_z_m: FloatArray
    solve_us: FloatArray

    @classmethod
    def from_rows(cls, rows: Sequence[LogRow]) -> FlightSeries:
        """Stack the rows' columns."""

        def cols(*names: str) -> FloatArray:
            return np.array([[getattr(r, n) for n in names] for r in rows], dtype=np.float64)

        return cls(
            t_s=cols("t")[:, 0],
            phase=tuple(r.phase for r in rows),
            position_m=cols("x", "y", "z"),
            reference_m=cols("ref_x", "ref_y", "ref_z"),
            acceleration_m_s2=cols("ax", "ay", "az"),
            jerk_m_s3=cols("jx", "jy", "jz"),
            terrain_z_m=cols("terrain_z")[:, 0],
            solve_us=cols("solve_us")[:, 0],
        )

    @property
    def error_m(self) -> FloatArray:
        """``e = |p - p_ref|`` per row (the distance error of Figs. 6.4-6.5)."""
        return np.asarray(np.linalg.norm(self.position_m - self.reference_m, axis=1))


@dataclass(frozen=True, eq=False)
class ReportInputs:
    """Everything the flight figures draw."""

    series: FlightSeries
    plans: tuple[PlanRecord, ...]
    threats: tuple[ThreatRecord, ...]
    terrain: Terrain | None
    limits: Limits
    blocks: tuple[Block, ...] = ()


def default_limits() -> Limits:
    """Table 3.1 bounds through :class:`MpcParams` (eq. 3.4, 3.6) and the default clearance."""
    p = MpcParams()
    return Limits(
        jerk_max_m_s3=p.jerk_max_m_s3,
        acc_xy_max_m_s2=p.acc_xy_max_m_s2,
        acc_z_min_m_s2=p.acc_z_min_m_s2,
        acc_z_max_m_s2=p.acc_z_max_m_s2,
        clearance_m=MissionConfig().clearance_m,
    )


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise InputError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _parse_plans(raw: Any, source: str) -> tuple[PlanRecord, ...]:
    if not isinstance(raw, list):
        raise InputError(f"{source}: plans: expected a list")
    plans = []
    for k, plan in enumerate(raw):
        where = f"{source}: plans[{k}]"
        if not isinstance(plan, dict):
            raise InputError(f"{where}: expected an object")
        try:
            wps = np.asarray(plan["waypoints"], dtype=np.float64)
        except (KeyError, TypeError, ValueError):
            raise InputError(f"{where}: waypoints: expected a list of [x, y, z]") from None
        if wps.ndim != 2 or wps.shape[1] != 3 or len(wps) < 1 or not np.isfinite(wps).all():
            raise InputError(f"{where}: waypoints: expected a non-empty list of finite [x, y, z]")
        version = int(_number(plan.get("version", k), f"{where}.version"))
        plans.append(PlanRecord(version, str(plan.get("reason", "")), wps))
    return tuple(sorted(plans, key=lambda p: p.version))


def _parse_threats(raw: Any, source: str) -> tuple[ThreatRecord, ...]:
    if not isinstance(raw, list):
        raise InputError(f"{source}: threats: expected a list")
    threats = []
    for k, th in enumerate(raw):
        where = f"{source}: threats[{k}]"
        if not isinstance(th, dict):
            raise InputError(f"{where}: expected an object")
        values = {n: _number(th.get(n), f"{where}.{n}") for n in ("x", "y", "radius_m")}
        t_received = th.get("t_received")
        threats.append(
            ThreatRecord(
                id=str(th.get("id", k)),
                t_received=math.nan if t_received is None else _number(t_received, where),
                **values,
            )
        )
    return tuple(threats)


def _parse_limits(raw: Any, source: str) -> Limits:
    base = default_limits()
    if raw is None:
        return base
    if not isinstance(raw, dict):
        raise InputError(f"{source}: limits: expected an object")
    values = {
        f.name: _number(raw[f.name], f"{source}: limits.{f.name}")
        if f.name in raw
        else getattr(base, f.name)
        for f in fields(Limits)
    }
    return Limits(**values)


def _summary_terrain(raw: Any, summary_path: Path) -> Terrain | None:
    """``"bundled"`` or a path (relative: to the summary's folder); None if it is not there."""
    if raw is None:
        return None
    if not isinstance(raw, str):
        raise InputError(f'{summary_path}: terrain: expected a path or "bundled"')
    path = BUNDLED_TERRAIN if raw == "bundled" else Path(raw)
    if not path.is_absolute():
        path = summary_path.parent / path
    return load_terrain(path) if path.is_file() else None


def _summary_blocks(raw: Any, summary_path: Path) -> tuple[Block, ...]:
    """The buildings of the world file ``raw`` names (relative: to the summary's folder); none
    when it is null or not there."""
    if raw is None:
        return ()
    if not isinstance(raw, str):
        raise InputError(f"{summary_path}: obstacles: expected a path or null")
    path = Path(raw)
    if not path.is_absolute():
        path = summary_path.parent / path
    return load_world(path).blocks if path.is_file() else ()


def load_report_inputs(log_path: Path) -> ReportInputs:
    """Read the log, the ``summary.json`` beside it (if any) and the terrain it names (if found).

    Raises :class:`InputError` for an unreadable or empty log and for a malformed summary.
    """
    rows = read_flight_log(log_path)
    if not rows:
        raise InputError(f"{log_path}: flight log has no rows")
    summary_path = log_path.parent / "summary.json"
    summary: dict[str, Any] = {}
    if summary_path.is_file():
        try:
            loaded = json.loads(summary_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise InputError(f"{summary_path}: not a summary JSON ({err})") from None
        if not isinstance(loaded, dict):
            raise InputError(f"{summary_path}: not a summary JSON (expected an object)")
        summary = loaded
    source = str(summary_path)
    return ReportInputs(
        series=FlightSeries.from_rows(rows),
        plans=_parse_plans(summary.get("plans", []), source),
        threats=_parse_threats(summary.get("threats", []), source),
        terrain=_summary_terrain(summary.get("terrain"), summary_path),
        limits=_parse_limits(summary.get("limits"), source),
        blocks=_summary_blocks(summary.get("obstacles"), summary_path),
    )


# -- drawing helpers -------------------------------------------------------------------------


def _save(fig: Any, out: Path, dpi: int) -> Path:
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, bbox_inches="tight")
    pyplot().close(fig)
    return out


def _shade_phases(ax: Any, series: FlightSeries) -> None:
    """A light band over every contiguous run of a non-track phase (one legend entry each)."""
    t, phase = series.t_s, series.phase
    labelled: set[str] = set()
    start = 0
    for k in range(1, len(phase) + 1):
        if k < len(phase) and phase[k] == phase[start]:
            continue
        name = phase[start]
        colour = _PHASE_COLOURS.get(name)
        if colour is not None:
            ax.axvspan(
                t[start],
                t[min(k, len(t) - 1)],
                color=colour,
                alpha=0.12,
                label=None if name in labelled else name,
            )
            labelled.add(name)
        start = k


def _mark_threats(ax: Any, threats: Sequence[ThreatRecord]) -> None:
    for k, th in enumerate(threats):
        if math.isfinite(th.t_received):
            ax.axvline(
                th.t_received,
                color="m",
                lw=1.0,
                ls=":",
                label="threat received" if k == 0 else None,
            )


def _error_axis(ax: Any, inputs: ReportInputs) -> None:
    s = inputs.series
    ax.plot(s.t_s, s.error_m, "k-", lw=1.2, label="|p - p_ref|")
    _shade_phases(ax, s)
    _mark_threats(ax, inputs.threats)
    ax.set_ylim(bottom=0.0)
    ax.set_ylabel("distance error [m]")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=7)


def _per_axis(ax: Any, t: FloatArray, values: FloatArray, name: str) -> None:
    for k, (axis, colour) in enumerate(zip(_AXES, _AXIS_COLOURS, strict=True)):
        ax.plot(t, values[:, k], "-", color=colour, lw=1.0, label=f"{name}{axis}")


def _start_goal(ax: Any, inputs: ReportInputs, three_d: bool) -> None:
    """Start (*) and goal (o) in red: the first plan's ends, else the tracked reference's ends."""
    if inputs.plans:
        start, goal = inputs.plans[0].waypoints_m[0], inputs.plans[0].waypoints_m[-1]
    else:
        ref = inputs.series.reference_m
        start, goal = ref[0], ref[-1]
    for point, marker, label in ((start, "r*", "start"), (goal, "ro", "goal")):
        coords = point if three_d else point[:2]
        ax.plot(
            *([c] for c in coords),
            marker,
            ms=12,
            mfc="none" if label == "goal" else None,
            label=label,
        )


def _terrain_surface(ax: Any, inputs: ReportInputs) -> None:
    """The terrain (light alpha), else the logged terrain profile under the flown track."""
    terrain = inputs.terrain
    if terrain is None:
        p = inputs.series.position_m
        ax.plot(
            p[:, 0],
            p[:, 1],
            inputs.series.terrain_z_m,
            "-",
            color="tab:brown",
            lw=1,
            label="terrain under track",
        )
        return
    xmin, xmax, ymin, ymax = terrain.extent_m
    xs, ys = np.meshgrid(np.linspace(xmin, xmax, terrain.nx), np.linspace(ymin, ymax, terrain.ny))
    ax.plot_surface(
        xs,
        ys,
        terrain.heights_m,
        cmap="terrain",
        alpha=0.35,
        linewidth=0,
        rcount=_SURFACE_CELLS,
        ccount=_SURFACE_CELLS,
    )


def _plans(ax: Any, inputs: ReportInputs, three_d: bool, split_last: bool) -> None:
    """Plans in blue (``split_last``: all but the last dashed, "old"); without plans the logged
    reference stands in."""
    if not inputs.plans:
        ref = inputs.series.reference_m
        coords = ref.T if three_d else ref[:, :2].T
        ax.plot(*coords, "b--", lw=1.2, label="reference (no summary)")
        return
    last = len(inputs.plans) - 1
    for k, plan in enumerate(inputs.plans):
        w = plan.waypoints_m
        old = split_last and k < last
        label = f"{'old ' if old else ''}plan v{plan.version} ({plan.reason})"
        coords = w.T if three_d else w[:, :2].T
        ax.plot(*coords, "b--" if old else "b-", lw=1.5, label=label)


def _track(ax: Any, inputs: ReportInputs, three_d: bool) -> None:
    p = inputs.series.position_m
    coords = p.T if three_d else p[:, :2].T
    ax.plot(*coords, "r-", lw=1.2, label="flown")


def _axes_3d(plt: Any, size: tuple[float, float]) -> tuple[Any, Any]:
    fig = plt.figure(figsize=size)
    ax = fig.add_subplot(projection="3d")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_zlabel("z up [m]")
    return fig, ax


# -- flight figures --------------------------------------------------------------------------


def _ground_z(inputs: ReportInputs) -> float:
    """Where the buildings are drawn from: the terrain's lowest height (else the logged one)."""
    if inputs.terrain is not None:
        return inputs.terrain.min_height_m
    return float(np.nanmin(inputs.series.terrain_z_m))


def _fig_urban3d(inputs: ReportInputs, out: Path, dpi: int) -> Path:
    """Fig. 5.2: the buildings, the desired 3-D trajectory (black dots) and the flight (red)."""
    plt = pyplot()
    fig, ax = _axes_3d(plt, (9, 7))
    s = inputs.series
    draw_blocks_3d(ax, inputs.blocks, _ground_z(inputs))
    tracked = np.array([p in ("track", "hold") for p in s.phase], dtype=bool)
    ref = s.reference_m[tracked] if tracked.any() else s.reference_m
    step = max(1, ref.shape[0] // 400)
    ax.plot(*ref[::step].T, "k.", ms=2.5, label="desired 3-D trajectory (reference)")
    if inputs.plans:
        w = inputs.plans[-1].waypoints_m
        ax.plot(*w.T, "b--", lw=0.8, marker="o", ms=3, label="planned path (visibility graph)")
    _track(ax, inputs, three_d=True)
    _start_goal(ax, inputs, three_d=True)
    equal_aspect_3d(ax, np.vstack([s.position_m, block_corners(inputs.blocks, _ground_z(inputs))]))
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title("Fig. 5.2: desired 3-D trajectory (black dots), UAV with MPC (red line)")
    return _save(fig, out, dpi)


def _fig_path3d(inputs: ReportInputs, out: Path, dpi: int) -> Path:
    plt = pyplot()
    fig, ax = _axes_3d(plt, (8, 6))
    _terrain_surface(ax, inputs)
    draw_blocks_3d(ax, inputs.blocks, _ground_z(inputs))
    _plans(ax, inputs, three_d=True, split_last=False)
    _track(ax, inputs, three_d=True)
    _start_goal(ax, inputs, three_d=True)
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title("Fig. 6.3: planned path (blue) and MPC trajectory (red)")
    return _save(fig, out, dpi)


def _fig_error_and(inputs: ReportInputs, out: Path, dpi: int, what: str) -> Path:
    """Fig. 6.4 (``what="jerk"``) or Fig. 6.5 (``"acc"``): error above, command per axis below."""
    plt = pyplot()
    s, lim = inputs.series, inputs.limits
    fig, (ax_e, ax_c) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    _error_axis(ax_e, inputs)
    if what == "jerk":
        _per_axis(ax_c, s.t_s, s.jerk_m_s3, "j")
        for sign in (1.0, -1.0):
            ax_c.axhline(
                sign * lim.jerk_max_m_s3,
                color="k",
                ls="--",
                lw=0.8,
                label=f"+-jerk_max = {lim.jerk_max_m_s3:g}" if sign > 0 else None,
            )
        ax_c.set_ylabel("jerk [m/s^3]")
        title = "Fig. 6.4: distance error and jerk"
    else:
        _per_axis(ax_c, s.t_s, s.acceleration_m_s2, "a")
        for sign in (1.0, -1.0):
            ax_c.axhline(
                sign * lim.acc_xy_max_m_s2,
                color="k",
                ls="--",
                lw=0.8,
                label=f"x, y bound +-{lim.acc_xy_max_m_s2:.2f}" if sign > 0 else None,
            )
        for k, bound in enumerate((lim.acc_z_min_m_s2, lim.acc_z_max_m_s2)):
            ax_c.axhline(
                bound,
                color="tab:blue",
                ls=":",
                lw=0.8,
                label=f"z bounds [{lim.acc_z_min_m_s2:.2f}, {lim.acc_z_max_m_s2:.2f}]"
                if k == 0
                else None,
            )
        ax_c.set_ylabel("commanded acceleration [m/s^2]")
        title = "Fig. 6.5: distance error and acceleration"
    _shade_phases(ax_c, s)
    ax_c.set_xlabel("t [s]")
    ax_c.grid(alpha=0.3)
    ax_c.legend(loc="upper right", fontsize=7, ncol=2)
    ax_e.set_title(title)
    return _save(fig, out, dpi)


def _zones(inputs: ReportInputs) -> list[NoFlyZone]:
    return [NoFlyZone(t.x, t.y, t.radius_m) for t in inputs.threats]


def _fig_threat_top(inputs: ReportInputs, out: Path, dpi: int) -> Path:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 6))
    draw_top_background(ax, inputs.terrain, _zones(inputs), inputs.blocks)
    _plans(ax, inputs, three_d=False, split_last=True)
    _track(ax, inputs, three_d=False)
    _start_goal(ax, inputs, three_d=False)
    ax.legend(loc="best", fontsize=7)
    ax.set_title("Fig. 6.6: top view of threat avoidance")
    return _save(fig, out, dpi)


def _fig_threat_3d(inputs: ReportInputs, out: Path, dpi: int) -> Path:
    plt = pyplot()
    fig, ax = _axes_3d(plt, (8, 6))
    _terrain_surface(ax, inputs)
    draw_blocks_3d(ax, inputs.blocks, _ground_z(inputs))
    z = inputs.series.position_m[:, 2]
    z_lo = inputs.terrain.min_height_m if inputs.terrain else float(np.nanmin(z))
    z_hi = float(np.nanmax(z)) + 2.0
    ang, height = np.meshgrid(np.linspace(0, 2 * math.pi, 40), np.array([z_lo, z_hi]))
    for th in inputs.threats:
        ax.plot_surface(
            th.x + th.radius_m * np.cos(ang),
            th.y + th.radius_m * np.sin(ang),
            height,
            color="m",
            alpha=0.2,
            linewidth=0,
        )
        ax.plot([th.x], [th.y], [z_hi], "m*", ms=12)
    _plans(ax, inputs, three_d=True, split_last=True)
    _track(ax, inputs, three_d=True)
    _start_goal(ax, inputs, three_d=True)
    ax.legend(loc="upper left", fontsize=7)
    ax.set_title("Fig. 6.7: threat avoidance, 3-D view (no-fly cylinders in magenta)")
    return _save(fig, out, dpi)


def _fig_clearance(inputs: ReportInputs, out: Path, dpi: int) -> Path:
    plt = pyplot()
    s = inputs.series
    fig, (ax_c, ax_h) = plt.subplots(1, 2, figsize=(10, 3.5), width_ratios=(2, 1))
    ax_c.plot(s.t_s, s.position_m[:, 2] - s.terrain_z_m, "k-", lw=1.0, label="z - terrain_z")
    ax_c.axhline(
        inputs.limits.clearance_m,
        color="r",
        ls="--",
        lw=0.8,
        label=f"clearance {inputs.limits.clearance_m:g} m",
    )
    _shade_phases(ax_c, s)
    ax_c.set_xlabel("t [s]")
    ax_c.set_ylabel("height above terrain [m]")
    ax_c.grid(alpha=0.3)
    ax_c.legend(loc="best", fontsize=7)
    ax_c.set_title("clearance above terrain (eq. 3.7)")
    tracked = s.solve_us[np.array([p == "track" for p in s.phase], dtype=bool)]
    tracked = tracked[np.isfinite(tracked)]
    if tracked.size:
        positive = tracked[tracked > 0]
        lo, hi = (float(positive.min()), float(positive.max())) if positive.size else (1.0, 1.0)
        ax_h.hist(tracked, bins=np.geomspace(lo, max(hi, 2 * lo), 40), color="tab:blue", alpha=0.8)
        ax_h.set_xscale("log")
        for q, ls in ((50, "-"), (99, "--")):
            value = float(np.percentile(tracked, q))
            ax_h.axvline(value, color="k", ls=ls, lw=0.8, label=f"p{q} {value:.0f} us")
        ax_h.legend(fontsize=7)
    else:
        ax_h.text(0.5, 0.5, "no track rows", ha="center", transform=ax_h.transAxes)
    ax_h.set_xlabel("MPC step [us]")
    ax_h.set_ylabel("track rows")
    ax_h.set_title("MPC step time (track)")
    return _save(fig, out, dpi)


def write_report(log_path: Path, out_dir: Path, *, dpi: int = DEFAULT_DPI) -> list[Path]:
    """Write the flight figures of ``log_path`` into ``out_dir``; returns the files written.

    The threat figures (6.6, 6.7) are written only when the summary lists threats, Fig. 5.2
    only when it names a world file with buildings.
    """
    inputs = load_report_inputs(log_path)
    written = (
        [] if not inputs.blocks else [_fig_urban3d(inputs, out_dir / "fig5_2_urban3d.png", dpi)]
    )
    written += [
        _fig_path3d(inputs, out_dir / "fig6_3_path3d.png", dpi),
        _fig_error_and(inputs, out_dir / "fig6_4_error_jerk.png", dpi, "jerk"),
        _fig_error_and(inputs, out_dir / "fig6_5_error_acc.png", dpi, "acc"),
    ]
    if inputs.threats:
        written.append(_fig_threat_top(inputs, out_dir / "fig6_6_threat_top.png", dpi))
        written.append(_fig_threat_3d(inputs, out_dir / "fig6_7_threat_3d.png", dpi))
    written.append(_fig_clearance(inputs, out_dir / "clearance.png", dpi))
    return written


# -- guidance figures (chapter 4) ------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class GuidanceCase:
    """One guidance figure: a desired path (``drawn_m`` its (N, 2) samples), a start at rest,
    and one panel per ``(label, law)``."""

    filename: str
    title: str
    path: Path2D
    drawn_m: FloatArray
    start_m: tuple[float, float]
    duration_s: float
    laws: tuple[tuple[str, GuidanceLaw], ...]


def _circle_points(radius_m: float) -> FloatArray:
    ang = np.linspace(0.0, 2 * math.pi, 200)
    return np.column_stack([radius_m * np.cos(ang), radius_m * np.sin(ang)])


def guidance_cases() -> tuple[GuidanceCase, ...]:
    """Figs. 4.2-4.6: VTP (gamma = pi/6, pi/4, pi/3) on a line and a 10 m circle; NLGL
    (L = 3 m) on a line, the circle and a sine wave (A = 3 m, wavelength 30 m)."""
    line = StraightLine(np.array([0.0, 0.0]), np.array([1.0, 0.0]))
    orbit = LoiterOrbit(np.array([0.0, 0.0]), 10.0)
    sine = sine_wave((0.0, 0.0), 0.0, 3.0, 30.0, 70.0)
    line_drawn = np.array([[-5.0, 0.0], [70.0, 0.0]])
    vtp = tuple((f"VTP gamma = pi/{d}", Vtp(math.pi / d)) for d in (6, 4, 3))
    nlgl = (("NLGL L = 3 m", Nlgl(3.0)),)
    circle = _circle_points(10.0)
    return (
        GuidanceCase(
            "fig4_2_vtp_line.png",
            "Fig. 4.2: VTP, straight line",
            line,
            line_drawn,
            (0.0, 10.0),
            30.0,
            vtp,
        ),
        GuidanceCase(
            "fig4_3_vtp_circle.png",
            "Fig. 4.3: VTP, circular orbit",
            orbit,
            circle,
            (0.0, -18.0),
            40.0,
            vtp,
        ),
        GuidanceCase(
            "fig4_4_nlgl_line.png",
            "Fig. 4.4: NLGL, straight line",
            line,
            line_drawn,
            (0.0, 10.0),
            30.0,
            nlgl,
        ),
        GuidanceCase(
            "fig4_5_nlgl_circle.png",
            "Fig. 4.5: NLGL, circular orbit",
            orbit,
            circle,
            (0.0, -18.0),
            40.0,
            nlgl,
        ),
        GuidanceCase(
            "fig4_6_nlgl_sine.png",
            "Fig. 4.6: NLGL, sine wave",
            sine,
            np.asarray(sine.points_m),
            (0.0, 6.0),
            30.0,
            nlgl,
        ),
    )


def _guidance_figure(case: GuidanceCase, runs: Sequence[GuidanceRun], out: Path, dpi: int) -> Path:
    plt = pyplot()
    n = len(runs)
    traced = np.concatenate([case.drawn_m, *(run.position_m for run in runs)])
    width_m, height_m = np.ptp(traced, axis=0)
    panel_height = float(np.clip(4.5 * height_m / max(width_m, 1e-9), 2.0, 4.5))
    fig, axes = plt.subplots(1, n, figsize=(4.5 * n, panel_height + 1.0), squeeze=False)
    for ax, (label, _), run in zip(axes[0], case.laws, runs, strict=True):
        late = np.abs(run.cross_track_m[run.t_s >= run.t_s[-1] / 2])
        ax.plot(*case.drawn_m.T, "g-", lw=2.0, label="desired path")
        ax.plot(
            *run.position_m.T,
            "r-",
            lw=1.2,
            label=f"traced (2nd half max |e| {float(late.max()):.3f} m)",
        )
        ax.plot(*run.position_m[0], "r*", ms=10)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=7)
    fig.suptitle(case.title)
    fig.tight_layout()
    return _save(fig, out, dpi)


def write_guidance_figures(
    out_dir: Path,
    *,
    dpi: int = DEFAULT_DPI,
    settings: GuidanceSimSettings | None = None,
) -> list[Path]:
    """Run every :func:`guidance_cases` case in closed loop and write its figure.

    ``settings`` overrides the simulation (speed, MPC, duration) for every case; by default each
    case runs its own duration at Table 4.1's values.
    """
    written = []
    for case in guidance_cases():
        sim = settings if settings is not None else GuidanceSimSettings(duration_s=case.duration_s)
        runs = [simulate_guidance(law, case.path, case.start_m, sim) for _, law in case.laws]
        written.append(_guidance_figure(case, runs, out_dir / case.filename, dpi))
    return written
