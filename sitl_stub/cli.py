"""``sitl-stub``: the simulated quadrotor and its autopilot on a MAVLink endpoint.

``--mavlink`` takes pymavlink's connection strings: ``udpout:HOST:PORT`` (default, dial the
service), ``udpin:`` / ``udp:HOST:PORT`` (listen, answer the last sender obeyed),
``tcpin:HOST:PORT`` (serve one TCP client at a time, as ArduPilot SITL's port 5760 does),
``tcp:HOST:PORT`` (dial, redial after a close) and serial devices ``/dev/ttyX[,BAUD]`` (raw 8N1,
default 115200 baud; a pseudo-terminal works too).

Positions are local to the autopilot's origin: ``--start X,Y[,Z]`` in ENU metres (east, north,
height above the origin; without Z, or with Z below the ground there, it rests on the ground).
With ``--terrain PATH --home X,Y`` the origin is the terrain point ``home`` (world ENU) and the
ground under local ``(n, e)`` is ``d = -(H(home + (e, n)) - H(home))``; else the ground is d = 0.
``--origin LAT,LON,ALT_AMSL`` puts the origin on WGS84 (:mod:`sitl_stub.geodesy`): the stub then
sends GPS_GLOBAL_ORIGIN, HOME_POSITION and GLOBAL_POSITION_INT. A georeferenced terrain (a
raster with a CRS) needs ``--origin`` instead of ``--home``: its ground under local ``(n, e)`` is
``d = ALT_AMSL - H(lat, lon)`` at the WGS84 point of ``(n, e)``. ``--ground-offset-m M`` raises
the true ground M metres above the terrain it is given (both signs; the origin stays on the
terrain): ``d_true = d - M``, so that a service flying the plain terrain has it wrong by M.
The autopilot reports its hover thrust ``--hover-thrust`` as MPC_THR_HOVER (PX4) or
MOT_THST_HOVER (ArduPilot), and its landed state (its own land detector) in EXTENDED_SYS_STATE
unless ``--no-landed-state``. ``--statustext-log F`` writes every STATUSTEXT it is sent (CSV),
``--state-log F`` a JSON line of its stream intervals and parameters at start, on each change
and at exit.
MAVLink 2 signing: ``--signing-key-file F`` (64 hex digits or 32 raw bytes) or
``--signing-key-env VAR`` (64 hex digits) signs everything sent and drops badly signed messages;
``--require-signing`` drops unsigned ones too. The key is never printed.
Bad input exits 2 with one line on stderr; SIGINT / SIGTERM stop it cleanly (exit 0).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from types import FrameType

import numpy as np

from sitl_stub.autopilot import Autopilot, AutopilotConfig, Flavour
from sitl_stub.dynamics import (
    DEFAULT_RATE_HZ,
    GroundFn,
    QuadState,
    Simulator,
    flat_ground,
    quat_from_yaw,
)
from sitl_stub.errors import StubInputError
from sitl_stub.geodesy import GlobalOrigin
from sitl_stub.link import SitlLink
from sitl_stub.params import VehicleParams
from sitl_stub.signing import read_key
from sitl_stub.terrain import DemTerrain, GridTerrain, read_terrain


def _floats(flag: str, text: str, counts: tuple[int, ...]) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) not in counts or not np.all(np.isfinite(values)):
        raise StubInputError(
            f"{flag}: expected {' or '.join(map(str, counts))} numbers, got {text!r}"
        )
    return values


def terrain_ground(terrain: GridTerrain, home_x_m: float, home_y_m: float) -> GroundFn:
    """Local ground ``d(n, e) = -(H(home_x + e, home_y + n) - H(home))`` of a terrain."""
    home_h = terrain.height_at(home_x_m, home_y_m)

    def ground_down_m(north_m: float, east_m: float) -> float:
        return home_h - terrain.height_at(home_x_m + east_m, home_y_m + north_m)

    return ground_down_m


def dem_ground(dem: DemTerrain, origin: GlobalOrigin) -> GroundFn:
    """Local ground ``d(n, e) = alt0 - H(lat, lon)`` of a DEM, at the WGS84 point of (n, e)."""

    def ground_down_m(north_m: float, east_m: float) -> float:
        lat, lon, _ = origin.global_from_local(north_m, east_m, 0.0)
        return origin.alt_amsl_m - dem.height_at_wgs84(lat, lon)

    return ground_down_m


def offset_ground(ground: GroundFn, offset_m: float) -> GroundFn:
    """The ground ``offset_m`` above ``ground`` (NED down: ``d - offset_m``)."""
    if offset_m == 0.0:
        return ground

    def ground_down_m(north_m: float, east_m: float) -> float:
        return ground(north_m, east_m) - offset_m

    return ground_down_m


def _ground(args: argparse.Namespace, origin: GlobalOrigin | None) -> GroundFn:
    if not math.isfinite(args.ground_offset_m):
        raise StubInputError(f"--ground-offset-m {args.ground_offset_m}: must be finite")
    return offset_ground(_terrain_ground(args, origin), args.ground_offset_m)


def _terrain_ground(args: argparse.Namespace, origin: GlobalOrigin | None) -> GroundFn:
    if args.terrain is None:
        return flat_ground
    terrain = read_terrain(args.terrain)
    if isinstance(terrain, DemTerrain):
        if origin is None or args.home is not None:
            raise StubInputError(
                f"--terrain {args.terrain}: georeferenced: place the origin with --origin "
                "LAT,LON,ALT_AMSL (not --home)"
            )
        return dem_ground(terrain, origin)
    if args.home is None:
        raise StubInputError("--terrain needs --home X,Y (the origin on the terrain)")
    home_x, home_y = _floats("--home", args.home, (2,))
    if not terrain.contains(home_x, home_y):
        raise StubInputError(f"--home {args.home}: outside the terrain {args.terrain}")
    return terrain_ground(terrain, home_x, home_y)


def build_parser() -> argparse.ArgumentParser:
    """The command line (see the module docstring)."""
    p = argparse.ArgumentParser(prog="sitl-stub", description=__doc__.splitlines()[0])
    p.add_argument(
        "--mavlink",
        default="udpout:127.0.0.1:14540",
        help="udpin:/udpout:/udp:/tcpin:/tcp:HOST:PORT or /dev/DEVICE[,BAUD]",
    )
    p.add_argument("--start", default="0,0", help="X,Y[,Z] ENU metres local to the origin")
    p.add_argument(
        "--yaw-deg",
        type=float,
        default=0.0,
        help="heading at boot, ENU degrees from east counter-clockwise (NED yaw = 90 - it)",
    )
    p.add_argument("--autopilot", choices=[f.value for f in Flavour], default="px4")
    p.add_argument(
        "--hover-thrust",
        type=float,
        default=0.5,
        help="the vehicle's; reported as MPC_THR_HOVER (PX4) or MOT_THST_HOVER (ArduPilot)",
    )
    p.add_argument("--offboard-loss-s", type=float, default=1.0, help="PX4 COM_OF_LOSS_T")
    p.add_argument("--terrain", type=Path, help=".npy/.npz/.asc/raster; needs --home or --origin")
    p.add_argument("--home", help="X,Y world ENU metres of the origin on the terrain")
    p.add_argument(
        "--ground-offset-m",
        type=float,
        default=0.0,
        help="the true ground this far above the terrain given (m, either sign)",
    )
    p.add_argument(
        "--origin", metavar="LAT,LON,ALT_AMSL", help="the origin on WGS84 (degrees, metres AMSL)"
    )
    p.add_argument(
        "--rate-hz", type=float, default=DEFAULT_RATE_HZ, help="physics rate (>= 250, default 250)"
    )
    p.add_argument("--speed", type=float, default=1.0, help="sim time per wall second")
    p.add_argument("--lockstep", action="store_true", help="advance only on SET_ATTITUDE_TARGET")
    p.add_argument("--lockstep-rate-hz", type=float, default=50.0, help="sim advance per setpoint")
    p.add_argument("--log", type=Path, help="CSV of the true state at 50 Hz")
    p.add_argument("--statustext-log", type=Path, help="CSV of the STATUSTEXTs received")
    p.add_argument("--state-log", type=Path, help="JSON lines of stream intervals and parameters")
    p.add_argument(
        "--no-landed-state",
        action="store_true",
        help="never send EXTENDED_SYS_STATE (an autopilot without a landed state)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    p.add_argument("--noise-m", type=float, default=0.0, help="position noise std, metres")
    p.add_argument("--wind", default="0,0,0", help="N,E,D constant wind, m/s")
    p.add_argument("--drag", type=float, default=0.05, help="linear drag, 1/s")
    p.add_argument("--system-id", type=int, default=1)
    key = p.add_mutually_exclusive_group()
    key.add_argument("--signing-key-file", type=Path, help="MAVLink 2 signing key file")
    key.add_argument("--signing-key-env", metavar="VAR", help="variable holding the key (hex)")
    p.add_argument("--require-signing", action="store_true", help="drop unsigned messages")
    return p


def build_link(args: argparse.Namespace) -> SitlLink:
    """The simulator, autopilot and link the arguments describe; StubInputError on bad input."""
    key = read_key(args.signing_key_file, args.signing_key_env, os.environ)
    if args.require_signing and key is None:
        raise StubInputError("--require-signing needs --signing-key-file or --signing-key-env")
    wind = _floats("--wind", args.wind, (3,))
    try:
        params = VehicleParams(
            hover_thrust=args.hover_thrust,
            drag_1_s=args.drag,
            wind_ned_m_s=(wind[0], wind[1], wind[2]),
            noise_m=args.noise_m,
        )
        origin = None
        if args.origin is not None:
            origin = GlobalOrigin(*_floats("--origin", args.origin, (3,)))
    except ValueError as err:
        raise StubInputError(str(err)) from None
    ground = _ground(args, origin)
    start = _floats("--start", args.start, (2, 3))
    height = start[2] if len(start) == 3 else -np.inf
    if not math.isfinite(args.yaw_deg):
        raise StubInputError(f"--yaw-deg {args.yaw_deg}: must be finite")
    state = QuadState(
        position_ned_m=np.array([start[1], start[0], -height]),
        attitude_q=quat_from_yaw(math.radians(90.0 - args.yaw_deg)),
    )
    config = AutopilotConfig(flavour=Flavour(args.autopilot), offboard_loss_s=args.offboard_loss_s)
    try:
        sim = Simulator(
            params, state=state, ground_down_m=ground, rate_hz=args.rate_hz, seed=args.seed
        )
        return SitlLink(
            sim,
            Autopilot(config, params),
            args.mavlink,
            system_id=args.system_id,
            speed=args.speed,
            lockstep_rate_hz=args.lockstep_rate_hz if args.lockstep else None,
            log_path=args.log,
            signing_key=key,
            require_signing=args.require_signing,
            origin=origin,
            landed_state=not args.no_landed_state,
            statustext_log=args.statustext_log,
            state_log=args.state_log,
        )
    except (ValueError, OSError) as err:
        raise StubInputError(str(err)) from None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sitl-stub`` console script."""
    args = build_parser().parse_args(argv)
    try:
        link = build_link(args)
    except StubInputError as err:
        print(f"sitl-stub: {err}", file=sys.stderr)
        return 2

    def on_signal(signum: int, frame: FrameType | None) -> None:
        link.stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    link.run()
    return 0
