"""The ``mission-service`` command line: parse, build adapters, call; no logic of its own.

Exit status: 0 success, 2 bad input (one line on stderr naming it), 3 a mission that ended
otherwise (autopilot failsafe, pilot takeover, link lost).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

from mission_service.errors import InputError
from mission_service.types import DEFAULT_MAX_CELLS

EXIT_INPUT = 2
EXIT_REFUSED = 3
MAX_GENERATED_CELLS = 4096
"""Largest ``terrain generate --size`` (its spectral synthesis holds n^2 complex numbers)."""
PNG_MAX_CELLS = 512
"""``plan --png`` contours the terrain on at most this many cells a side (every k-th cell): the
figure is about 700 px wide, and the full 4096 x 4096 grid took 700 MB and 15 s to contour."""


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error on one line and exits 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_INPUT, f"{self.prog}: {message}\n")


def _floats(text: str, n_min: int, n_max: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"{what}: '{text}' is not comma-separated numbers") from None
    if not n_min <= len(values) <= n_max:
        raise InputError(f"{what}: expected {n_min}..{n_max} numbers, got '{text}'")
    if not all(abs(v) < float("inf") for v in values):
        raise InputError(f"{what}: '{text}' has a non-finite number")
    return values


def _pair(text: str) -> tuple[float, float]:
    """``--velocity VX,VY`` (a bad value is a usage error: one line, exit 2)."""
    try:
        a, b = _floats(text, 2, 2, "--velocity")
    except InputError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return a, b


def _plan_document(path: Any, plan_ms: float, frame: Any) -> dict[str, Any]:
    doc: dict[str, Any] = {
        "planner": path.planner,
        "alpha": path.alpha,
        "cost": path.cost,
        "length_m": path.length_m,
        "plan_ms": plan_ms,
        "waypoints": path.waypoints_m.tolist(),
    }
    if path.nodes is not None:
        doc["nodes"] = path.nodes.tolist()
    if frame is not None:
        doc["waypoints_wgs84"] = frame.waypoints_wgs84(path.waypoints_m)
    return doc


def _write_text(flag: str, out: Path, text: str) -> None:
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text, encoding="utf-8")
    except OSError as err:
        raise InputError(f"{flag}: cannot write '{out}': {err.strerror}") from None


def _png_terrain(terrain: Any) -> Any:
    """The terrain under ``plan --png``: every ``ceil(n / PNG_MAX_CELLS)``-th cell of each axis."""
    from mission_service.core.terrain import Terrain

    if terrain is None or max(terrain.nx, terrain.ny) <= PNG_MAX_CELLS:
        return terrain
    kx, ky = -(-terrain.nx // PNG_MAX_CELLS), -(-terrain.ny // PNG_MAX_CELLS)
    return Terrain(
        heights_m=terrain.heights_m[::ky, ::kx],
        dx_m=terrain.dx_m * kx,
        dy_m=terrain.dy_m * ky,
        origin_x_m=terrain.origin_x_m,
        origin_y_m=terrain.origin_y_m,
        geo=terrain.geo,
    )


def _plan_frame(args: argparse.Namespace, terrain: Any) -> Any:
    """The world's WGS84 frame: the terrain's georeference, else ``--origin``, else None."""
    from mission_service.adapters.geodesy import GeoFrame
    from mission_service.types import GeoReference

    if terrain is not None and terrain.geo is not None:
        return GeoFrame(terrain.geo)
    if args.origin:
        return GeoFrame(GeoReference(*_floats(args.origin, 2, 2, "--origin")))
    if args.wgs84 or args.geojson:
        flag = "--wgs84" if args.wgs84 else "--geojson"
        raise InputError(
            f"{flag}: the world is not georeferenced (a terrain with a CRS, or --origin)"
        )
    return None


def _plan_points(args: argparse.Namespace, frame: Any, n_max: int) -> tuple[Any, Any, list[Any]]:
    """``--start``, ``--goal`` and the ``--no-fly`` zones in world metres."""
    from mission_service.types import NoFlyZone

    start = _floats(args.start, 2, n_max, "--start")
    goal = _floats(args.goal, 2, n_max, "--goal")
    zones_given = [_floats(z, 3, 3, "--no-fly") for z in args.no_fly]
    if any(z[2] <= 0 for z in zones_given):
        raise InputError("--no-fly: radius must be positive")
    if not args.wgs84:
        return start, goal, [NoFlyZone(*z) for z in zones_given]
    for flag, point in (
        ("--start", start),
        ("--goal", goal),
        *(("--no-fly", z) for z in zones_given),
    ):
        if not (-90.0 <= point[0] <= 90.0 and -180.0 <= point[1] <= 180.0):
            raise InputError(f"{flag}: {point[0]},{point[1]} is not a latitude,longitude")

    def world(p: tuple[float, ...]) -> tuple[float, ...]:
        x, y = frame.to_world(p[0], p[1])
        return (float(x), float(y), *p[2:])

    zones = [frame.zone_to_world(*z) for z in zones_given]
    return world(start), world(goal), zones


def _cmd_plan(args: argparse.Namespace) -> int:
    from mission_service.adapters.terrain_files import load_terrain
    from mission_service.adapters.world_files import load_world
    from mission_service.types import GeoReference

    alphas = _floats(args.alpha, 1, 16, "--alpha")
    if any(a < 0 for a in alphas):
        raise InputError("--alpha: must be >= 0")
    if args.max_cells < 4:
        raise InputError("--max-cells: must be at least 4")
    world = load_world(Path(args.obstacles)) if args.obstacles else None
    blocks = world.blocks if world is not None else ()
    plans: list[tuple[Any, float]] = []
    terrain = None
    if args.planner == "grid":
        if not args.terrain:
            raise InputError("--terrain: required by the grid planner")
        origin = GeoReference(*_floats(args.origin, 2, 2, "--origin")) if args.origin else None
        terrain = load_terrain(
            Path(args.terrain), dx_m=args.dx, dy_m=args.dy, origin=origin, max_cells=args.max_cells
        )
    frame = _plan_frame(args, terrain)
    start, goal, zones = _plan_points(args, frame, 3 if args.planner == "visibility" else 2)
    if terrain is None:
        from mission_service.core.visibility import VisibilityPlanner

        if not args.clearance_m >= 0.0:
            raise InputError("--clearance-m: must be >= 0")
        bounds = world.bounds if world is not None else None
        clearance = args.clearance_m
        visibility = VisibilityPlanner(
            blocks, standoff_m=clearance, lift_m=clearance, bounds=bounds
        )
        s3 = (start[0], start[1], start[2] if len(start) > 2 else 0.0)
        g3 = (goal[0], goal[1], goal[2] if len(goal) > 2 else 0.0)
        for alpha in alphas:
            t0 = time.perf_counter()
            path = visibility.plan(s3, g3, alpha, zones)
            plans.append((path, (time.perf_counter() - t0) * 1e3))
    else:
        from mission_service.core.grid_planner import GridPlanner

        for alpha in alphas:
            planner = GridPlanner(terrain, alpha, blocks)
            t0 = time.perf_counter()
            path = planner.plan(
                (start[0], start[1]), (goal[0], goal[1]), no_fly=zones, clearance_m=args.clearance_m
            )
            plans.append((path, (time.perf_counter() - t0) * 1e3))
    docs = [_plan_document(p, ms, frame) for p, ms in plans]
    doc = dict(docs[0])
    if len(docs) > 1:
        doc["alternatives"] = docs[1:]
    if args.json == "-":
        print(json.dumps(doc))
    elif args.json:
        _write_text("--json", Path(args.json), json.dumps(doc, indent=1) + "\n")
    if args.geojson:
        from mission_service.adapters.geojson import plan_geojson

        geojson = plan_geojson(frame, [p for p, _ in plans], zones, blocks)
        _write_text("--geojson", Path(args.geojson), json.dumps(geojson, indent=1) + "\n")
    if args.png and terrain is None:
        from mission_service.plots import plot_visibility_graph

        margins = visibility.obstacles if clearance > 0.0 else ()
        graph = visibility.graph(s3, g3, zones)
        paths = [p for p, _ in plans]
        plot_visibility_graph(Path(args.png), graph, paths, blocks, zones, margins, clearance)
    elif args.png:
        from mission_service.plots import plot_plans_top

        plot_plans_top(Path(args.png), _png_terrain(terrain), [p for p, _ in plans], zones, blocks)
    if not args.json:
        for p, ms in plans:
            print(
                f"{p.planner} alpha={p.alpha:g}: cost {p.cost:.3f}, length {p.length_m:.2f} m, "
                f"{len(p.waypoints_m)} waypoints, plan {ms:.2f} ms"
            )
    return 0


def _cmd_terrain_generate(args: argparse.Namespace) -> int:
    import numpy as np

    from mission_service.core.terrain_gen import fractal_terrain

    if not 2 <= args.size <= MAX_GENERATED_CELLS:
        raise InputError(f"--size: must be between 2 and {MAX_GENERATED_CELLS}")
    if args.cell_m <= 0:
        raise InputError("--cell-m: must be positive")
    out = Path(args.out)
    if out.suffix.lower() != ".npz":
        raise InputError(f"--out: '{out}' must end in .npz")
    terrain = fractal_terrain(args.size, args.seed, cell_m=args.cell_m, relief_m=args.relief_m)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, elevation=terrain.heights_m, dx=terrain.dx_m, dy=terrain.dy_m)
    print(f"wrote {out}: {args.size} x {args.size} cells of {args.cell_m} m, seed {args.seed}")
    return 0


def _scripted_threat(text: str) -> Any:
    """``X,Y,R@T``: a threat of radius R at (X, Y) reported T s after the track phase begins."""
    from mission_service.simulate import ScriptedThreat

    where, at, when = text.partition("@")
    if not at:
        raise InputError(f"--threat: '{text}' is not X,Y,R@T")
    x, y, radius = _floats(where, 3, 3, "--threat")
    (after,) = _floats(when, 1, 1, "--threat")
    if radius <= 0.0:
        raise InputError(f"--threat: '{text}': the radius must be positive")
    if after < 0.0:
        raise InputError(f"--threat: '{text}': the time must be >= 0")
    return ScriptedThreat(x, y, radius, after)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from mission_service.adapters.flight_log import FlightLogWriter, write_summary
    from mission_service.config import load_config
    from mission_service.simulate import run_offline

    cfg = load_config(Path(args.config))
    threats = tuple(_scripted_threat(text) for text in args.threat)
    result = run_offline(cfg, model=args.model, threats=threats)
    log_path = Path(args.log)
    with FlightLogWriter(log_path) as log:
        log.write_all(result.rows)
    write_summary(Path(args.summary), result.summary)
    s = result.summary
    print(
        f"simulate ({args.model}): goal reached {s['reached_goal']}, max error "
        f"{s['max_error_m']:.3f} m, rms {s['rms_error_m']:.3f} m, path deviation "
        f"{s['max_path_deviation_m']:.3f} m, violations {s['constraint_violations']}, "
        f"mpc step median {s['mpc_step_us']['median']:.0f} us -> {log_path}"
    )
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    import logging

    from mission_service.config import load_config
    from mission_service.mission_setup import load_mission
    from mission_service.service import MissionService, install_signal_handlers

    # the log on stdout: stderr carries only the one line that says why the service stopped
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s", stream=sys.stdout
    )
    setup = load_mission(load_config(Path(args.config)))
    service = MissionService(setup, Path(args.out), stay=args.stay)
    install_signal_handlers(service)
    return service.run()


def _cmd_demo(args: argparse.Namespace) -> int:
    if args.vehicles == 1:
        from mission_service.demo import run_demo

        return run_demo(Path(args.out))
    from mission_service.fleet_demo import run_fleet_demo

    return run_fleet_demo(Path(args.out), args.vehicles)


def _zenoh_section(config: str | None) -> Any:
    from mission_service.config import Config, load_config

    return (load_config(Path(config)) if config else Config()).zenoh


def _cmd_threat_add(args: argparse.Namespace) -> int:
    from mission_service.adapters.zenoh_bus import publish_threat

    matched = publish_threat(
        _zenoh_section(args.config),
        args.id,
        args.x,
        args.y,
        args.radius_m,
        args.ttl_s,
        wgs84=args.wgs84,
        velocity=args.velocity,
    )
    print(f"threat {args.id} published{'' if matched else ' (no subscriber matched)'}")
    return 0


def _cmd_threat_remove(args: argparse.Namespace) -> int:
    from mission_service.adapters.zenoh_bus import remove_threat

    matched = remove_threat(_zenoh_section(args.config), args.id)
    print(f"threat {args.id} removed{'' if matched else ' (no subscriber matched)'}")
    return 0


def _service_config(args: argparse.Namespace) -> tuple[Any, str]:
    """The ``[zenoh]`` section and the vehicle id a ``command``/``status`` talks to."""
    from mission_service.config import Config, load_config

    cfg = load_config(Path(args.config)) if args.config else Config()
    return cfg.zenoh, args.vehicle or cfg.vehicle.id


def _cmd_command(args: argparse.Namespace) -> int:
    from mission_service.adapters.zenoh_bus import send_command

    zenoh_cfg, vehicle = _service_config(args)
    body: dict[str, Any] = {"command": args.command_name}
    if args.command_name == "fly":
        a, b = _floats(args.goal, 2, 2, "--goal")
        body["goal"] = {"lat": a, "lon": b} if args.wgs84 else [a, b]
        for name in ("speed_m_s", "alpha", "mission_id"):
            value = getattr(args, name)
            if value is not None:
                body[name] = value
    reply = send_command(zenoh_cfg, vehicle, body)
    accepted = bool(reply.get("accepted"))
    mission = reply.get("mission_id")
    if accepted:
        print(f"{args.command_name}: accepted" + (f" (mission {mission})" if mission else ""))
        return 0
    print(f"{args.command_name}: refused: {reply.get('reason', '')}")
    return EXIT_REFUSED


def _format_status(doc: dict[str, Any]) -> str:
    """The status document as a short readable table."""
    m = doc.get("mission") or {}
    goal = m.get("goal")
    rows = [
        ("vehicle", doc.get("vehicle")),
        ("state", f"{m.get('state')} (stage {doc.get('stage')}, phase {doc.get('phase')})"),
        ("mission", m.get("id") or "-"),
        ("goal", "-" if goal is None else f"({goal[0]:.1f}, {goal[1]:.1f})"),
        ("remaining", f"{m.get('remaining_m', 0.0):.1f} m, eta {m.get('eta_s', 0.0):.1f} s"),
        ("plan version", doc.get("plan_version")),
        ("blocked", doc.get("blocked")),
        ("active threats", ", ".join(doc.get("active_threats") or []) or "-"),
    ]
    return "\n".join(f"{k:<15} {v}" for k, v in rows)


def _cmd_status(args: argparse.Namespace) -> int:
    from mission_service.adapters.zenoh_bus import query_status

    zenoh_cfg, vehicle = _service_config(args)
    doc = query_status(zenoh_cfg, vehicle)
    print(json.dumps(doc) if args.json else _format_status(doc))
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from mission_service.report import write_guidance_figures, write_report

    if args.log is None and not args.guidance:
        raise InputError("report: give a flight log, --guidance, or both")
    written = [] if args.log is None else write_report(Path(args.log), Path(args.out))
    if args.guidance:
        written += write_guidance_figures(Path(args.out))
    for p in written:
        print(p)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The whole command tree."""
    parser = _Parser(prog="mission-service", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("plan", help="plan a path and print/write it")
    p.add_argument("--terrain")
    p.add_argument("--start", required=True, help="X,Y (visibility: X,Y[,Z]; --wgs84: LAT,LON)")
    p.add_argument("--goal", required=True, help="X,Y (visibility: X,Y[,Z]; --wgs84: LAT,LON)")
    p.add_argument("--alpha", default="2", help="A or a list A1,A2,... (one path each)")
    p.add_argument("--clearance-m", type=float, default=2.0)
    p.add_argument("--no-fly", action="append", default=[], metavar="X,Y,R")
    p.add_argument(
        "--wgs84", action="store_true", help="--start, --goal, --no-fly in LAT,LON degrees"
    )
    p.add_argument("--origin", metavar="LAT,LON", help="georeference a terrain without a CRS")
    p.add_argument("--geojson", metavar="OUT", help="the path(s) and zones as RFC 7946 GeoJSON")
    p.add_argument(
        "--max-cells", type=int, default=DEFAULT_MAX_CELLS, help="largest terrain loaded (cells)"
    )
    p.add_argument("--obstacles", help="rotorpy world JSON")
    p.add_argument("--planner", choices=("grid", "visibility"), default="grid")
    p.add_argument("--dx", type=float)
    p.add_argument("--dy", type=float)
    p.add_argument("--json", help="OUT file or - for stdout")
    p.add_argument("--png", help="top view with contours and the path(s)")
    p.set_defaults(func=_cmd_plan)

    t = sub.add_parser("terrain", help="terrain tools")
    tsub = t.add_subparsers(dest="terrain_command", required=True, parser_class=_Parser)
    g = tsub.add_parser("generate", help="a seeded fractal terrain (.npz)")
    g.add_argument("--size", type=int, required=True)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--out", required=True)
    g.add_argument("--cell-m", type=float, default=1.0)
    g.add_argument("--relief-m", type=float, default=10.0)
    g.set_defaults(func=_cmd_terrain_generate)

    s = sub.add_parser("simulate", help="the mission offline, no network")
    s.add_argument("--config", required=True)
    s.add_argument("--model", choices=("ideal", "rigid"), default="ideal")
    s.add_argument("--log", default="out/sim/flight.csv")
    s.add_argument("--summary", default="out/sim/summary.json")
    s.add_argument(
        "--threat",
        action="append",
        default=[],
        metavar="X,Y,R@T",
        help="a threat of radius R m at (X, Y) reported T s after the track phase begins "
        "(repeatable)",
    )
    s.set_defaults(func=_cmd_simulate)

    run = sub.add_parser("run", help="the daemon: fly the mission over MAVLink")
    run.add_argument("--config", required=True)
    run.add_argument("--out", default="out/run")
    run.add_argument("--stay", action="store_true", help="keep serving after the mission")
    run.set_defaults(func=_cmd_run)

    d = sub.add_parser("demo", help="the embedded demo: SITL stub + service + threat on loopback")
    d.add_argument("--out", default="out/demo")
    d.add_argument(
        "--vehicles",
        type=int,
        choices=range(1, 6),
        default=1,
        metavar="N",
        help="N (1..5) vehicles on crossing missions, each with its own stub and service",
    )
    d.set_defaults(func=_cmd_demo)

    th = sub.add_parser("threat", help="publish threat reports over Zenoh")
    thsub = th.add_subparsers(dest="threat_command", required=True, parser_class=_Parser)
    ta = thsub.add_parser("add", help="PUT a threat report")
    ta.add_argument("id")
    ta.add_argument("x", type=float)
    ta.add_argument("y", type=float)
    ta.add_argument("--radius-m", type=float, default=10.0)
    ta.add_argument("--ttl-s", type=float)
    ta.add_argument("--wgs84", action="store_true", help="X Y are LAT LON in degrees")
    ta.add_argument(
        "--velocity",
        type=_pair,
        metavar="VX,VY",
        help="a moving threat: m/s east,north (with --wgs84: north,east)",
    )
    ta.add_argument("--config")
    ta.set_defaults(func=_cmd_threat_add)
    tr = thsub.add_parser("remove", help="DELETE a threat")
    tr.add_argument("id")
    tr.add_argument("--config")
    tr.set_defaults(func=_cmd_threat_remove)

    c = sub.add_parser("command", help="send one operator command over Zenoh")
    csub = c.add_subparsers(dest="command_name", required=True, parser_class=_Parser)
    for name, text in (
        ("fly", "fly to a goal: a new mission on the ground, a new goal in the air"),
        ("hold", "brake to a hover where the vehicle is"),
        ("resume", "go on to the goal after a hold"),
        ("land", "land here and disarm"),
        ("return", "fly back to the take-off point and land"),
    ):
        cp = csub.add_parser(name, help=text)
        cp.add_argument("--config")
        cp.add_argument("--vehicle", help="vehicle id (default: the config's [vehicle] id)")
        if name == "fly":
            cp.add_argument("--goal", required=True, help="X,Y world metres (--wgs84: LAT,LON)")
            cp.add_argument("--wgs84", action="store_true", help="--goal in LAT,LON degrees")
            cp.add_argument("--speed-m-s", type=float)
            cp.add_argument("--alpha", type=float)
            cp.add_argument("--mission-id")
        cp.set_defaults(func=_cmd_command)

    st = sub.add_parser("status", help="the vehicle's status")
    st.add_argument("--json", action="store_true", help="the status document as JSON")
    st.add_argument("--config")
    st.add_argument("--vehicle", help="vehicle id (default: the config's [vehicle] id)")
    st.set_defaults(func=_cmd_status)

    r = sub.add_parser("report", help="plots of a flight log (and the chapter-4 experiments)")
    r.add_argument("log", nargs="?", help="flight.csv (its summary.json beside it)")
    r.add_argument("--out", default="out/report")
    r.add_argument(
        "--guidance", action="store_true", help="also run the VTP/NLGL Figs. 4.2-4.6 (ch. 4)"
    )
    r.add_argument(
        "--skip-guidance", action="store_true", help="accepted for compatibility: the default"
    )
    r.set_defaults(func=_cmd_report)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Console-script entry point."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code: int = args.func(args)
    except InputError as err:
        print(f"mission-service: {err}", file=sys.stderr)
        return EXIT_INPUT
    return code


if __name__ == "__main__":
    sys.exit(main())
