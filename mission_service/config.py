"""The service configuration: one frozen pydantic model per TOML section.

Defaults are the thesis's Table 3.1 and section 6.2 (gamma = 0.001). Unknown keys are errors.
``MISSION_<SECTION>__<KEY>`` in the environment overrides a key (its value parsed as TOML, so
``MISSION_MISSION__SPEED_M_S=5`` is the float 5 and ``MISSION_MISSION__START='[1, 2]'`` a list).
Relative paths resolve against the folder of the config file.
"""

from __future__ import annotations

import os
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    model_validator,
)

from mission_service.errors import InputError
from mission_service.text_files import read_text
from mission_service.types import DEFAULT_MAX_CELLS, GRAVITY_M_S2

ENV_PREFIX = "MISSION_"

MAX_CONFIG_BYTES = 1 << 20
"""A config file larger than this (1 MiB) is refused before it is parsed."""

MAX_KEY_DEPTH = 8
"""Dotted keys deeper than this are refused before parsing: no key of the schema is deeper than
three (``mission.start.lat``), and ``tomllib``'s time grows with the square of a dotted key's
depth (a 200 kB header of 100,000 parts takes 8 s; 1 MiB of them, minutes)."""
_KEY_DOTS = re.compile(r"^[ \t]*(?:\[\[?([^\[\],=#\n]*)\]|([^\[\]{}=#\n\"']*)=)", re.MULTILINE)


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=False, allow_inf_nan=False)


class VehicleConfig(_Section):
    """``[vehicle]``: identity and the thrust that hovers."""

    id: str = Field(default="uav1", pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    hover_thrust: float = Field(default=0.5, gt=0.0, lt=1.0)
    """Normalised thrust (0..1) that holds the vehicle in hover: the fallback when the autopilot
    does not answer MPC_THR_HOVER / MOT_THST_HOVER, or the value used with
    ``hover_thrust_source = "config"``."""
    hover_thrust_source: Literal["autopilot", "config"] = "autopilot"
    """Where the hover thrust comes from: the autopilot's parameter (default) or
    ``hover_thrust``."""


class GeoPoint(_Section):
    """A WGS84 position in a config: ``{lat = .., lon = ..}`` in degrees."""

    lat: float = Field(ge=-90.0, le=90.0)
    lon: float = Field(ge=-180.0, le=180.0)


def _position_kind(value: Any) -> str:
    return "lat_lon" if isinstance(value, dict | GeoPoint) else "xy"


WorldOrGeo = Annotated[
    Annotated[GeoPoint, Tag("lat_lon")] | Annotated[tuple[float, float], Tag("xy")],
    Discriminator(_position_kind),
]
"""A horizontal position as written: world ``[x, y]`` metres or ``{lat, lon}`` degrees."""


def _world_xy(value: WorldOrGeo, name: str) -> tuple[float, float]:
    if isinstance(value, GeoPoint):
        raise InputError(
            f"mission.{name} is given as lat/lon: read it from mission_setup.load_mission(cfg)"
        )
    return value


class MissionConfig(_Section):
    """``[mission]``: where to fly and how.

    ``start``, ``goal`` and ``home`` are written as world ``[x, y]`` or as ``{lat, lon}``
    (``*_given`` hold them as written); :func:`mission_setup.load_mission` resolves lat/lon to
    world metres, and the properties ``start``, ``goal``, ``home`` and ``home_xy`` give world
    ``(x, y)`` tuples from then on.
    """

    model_config = ConfigDict(serialize_by_alias=True)

    terrain: Path | None = None
    obstacles: Path | None = None
    planner: Literal["grid", "visibility"] = "grid"
    """The route source: the terrain grid (thesis ch. 6) or the visibility graph among the
    buildings of ``obstacles`` (ch. 5), flown over the surface of terrain and buildings."""
    origin: GeoPoint | None = None
    """Georeferences a terrain without a CRS (the centre of its south-west cell), or moves the
    world origin of one with a CRS."""
    max_cells: int = Field(default=DEFAULT_MAX_CELLS, ge=4, le=1 << 30)
    """The largest terrain loaded, in cells (checked from the file's header)."""
    start_given: WorldOrGeo = Field(default=(5.0, 5.0), alias="start")
    goal_given: WorldOrGeo | None = Field(default=(45.0, 45.0), alias="goal")
    """Flown at start-up (mission id ``startup``); None: the service waits for commands."""
    home_given: WorldOrGeo | None = Field(default=None, alias="home")
    """The autopilot's local origin; default: the start."""
    alpha: float = Field(default=2.0, ge=0.0)
    speed_m_s: float = Field(default=2.0, gt=0.0, le=15.0)
    clearance_m: float = Field(default=2.0, ge=0.0)
    threat_margin_m: float = Field(default=1.0, ge=0.0)
    yaw_deg: float | None = None
    """Fixed yaw (ENU, degrees from east, counter-clockwise); default keeps the take-off heading."""
    hold_s: float = Field(default=2.0, ge=0.0)
    """How long to hover at the goal before landing."""
    land_timeout_s: float = Field(default=30.0, gt=0.0, le=600.0)
    """A landing not ended (on the ground and disarmed) this long after it began is handed to the
    autopilot's own land mode (MAV_CMD_NAV_LAND)."""
    plan_timeout_s: float = Field(default=2.0, gt=0.0, le=600.0)
    """A plan request unanswered this long (or five recent plan times, if longer) holds the
    vehicle and restarts the planner worker."""

    @property
    def start(self) -> tuple[float, float]:
        """World (x, y) of the start."""
        return _world_xy(self.start_given, "start")

    @property
    def goal(self) -> tuple[float, float] | None:
        """World (x, y) of the goal (None: no mission at start-up)."""
        return None if self.goal_given is None else _world_xy(self.goal_given, "goal")

    @property
    def home(self) -> tuple[float, float] | None:
        """World (x, y) of the autopilot's local origin as configured (None: the start)."""
        return None if self.home_given is None else _world_xy(self.home_given, "home")

    @property
    def home_xy(self) -> tuple[float, float]:
        """The world point of the autopilot's local origin."""
        home = self.home
        return home if home is not None else self.start


class MpcConfig(_Section):
    """``[mpc]``: the tracker (Table 3.1 bounds; eq. 3.1-3.7)."""

    rate_hz: float = Field(default=50.0, gt=0.0, le=1000.0)
    dt: float = Field(default=0.1, gt=0.0, le=1.0)
    horizon: int = Field(default=5, ge=1, le=100)
    gamma: float = Field(default=0.001, gt=0.0)
    cost: Literal["tracking", "thesis"] = "tracking"
    """``tracking`` (default, stable) or ``thesis`` (eq. 3.1 as printed; see core.mpc)."""
    jerk_max: float = Field(default=70.0, gt=0.0)
    acc_max: float = Field(default=20.0, gt=0.0)
    f_min: float = Field(default=5.0, gt=0.0)
    f_max: float | None = Field(default=None, gt=0.0)
    """Max mass-normalised thrust, m/s^2; default g / hover_thrust (full thrust)."""
    omega_max: float = Field(default=20.0, gt=0.0)


class MavlinkConfig(_Section):
    """``[mavlink]``: the autopilot link."""

    url: str = "udpin:127.0.0.1:14540"
    system_id: int = Field(default=1, ge=1, le=255)
    component_id: int = Field(default=191, ge=1, le=255)
    autopilot: Literal["auto", "px4", "ardupilot"] = "auto"
    """``auto``: from the HEARTBEAT's ``autopilot`` (MAV_AUTOPILOT_PX4, _ARDUPILOTMEGA); a flavour
    named here that contradicts the heartbeat is refused (exit 2) before any command."""
    connect_timeout_s: float = Field(default=30.0, gt=0.0)
    state_timeout_s: float = Field(default=0.3, gt=0.0)
    """A telemetry gap shorter than this is bridged on the model's prediction."""
    link_loss_s: float = Field(default=0.5, gt=0.0)
    """A gap longer than this stops the setpoint stream (the autopilot's failsafe takes over)."""
    take_over_airborne: bool = False
    """A vehicle found armed and in the air at start-up: exit 3 leaving its mode alone (False), or
    take control where it is, hold there and replan from there (True)."""
    resume_after_link_loss: bool = False
    """When the link returns: re-enter offboard and resume from where the vehicle is (True) or
    stay passive (False)."""
    signing_key_file: Path | None = None
    """MAVLink 2 signing: a file holding the 32-byte secret (raw, or 64 hex digits)."""
    signing_key_env: str | None = None
    """... or the name of an environment variable holding the 64 hex digits."""
    require_signing: bool = False
    """Drop (and count) every unsigned or wrongly signed incoming message."""
    strict_key_permissions: bool = False
    """Refuse a signing key file its group or others may read or write (default: a warning)."""
    allow_unsigned_remote: bool = False
    """Accept a ``url`` that listens beyond loopback or sends to another host without
    ``require_signing`` (by default refused: anyone on that network could command the vehicle).
    A serial device counts as local."""


class ZenohConfig(_Section):
    """``[zenoh]``: the threat and telemetry bus. Loopback only unless the operator widens it."""

    mode: Literal["peer", "client"] = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    prefix: str = Field(
        default="fleet", max_length=128, pattern=r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*$"
    )
    """Chunks of letters, digits, ``_``, ``.``, ``-`` joined by ``/`` (no empty chunk)."""
    max_radius_m: float = Field(default=100.0, gt=0.0)
    allow_non_loopback: bool = False
    """Listening beyond 127.0.0.1 must be asked for explicitly (Zenoh's default is everywhere)."""
    config_file: Path | None = None
    """A full Zenoh JSON5 config (TLS, user/password, access control) used instead of the
    fields above; the loopback rule still applies to its listen endpoints."""
    threat_hmac_key_file: Path | None = None
    """Threat reports and removals must be signed with this key (core.signed; hex or raw)."""
    threat_hmac_key_env: str | None = None
    command_hmac_key_file: Path | None = None
    """Operator commands must be signed with this key (the same scheme)."""
    command_hmac_key_env: str | None = None
    strict_key_permissions: bool = False
    """Refuse an HMAC key file its group or others may read or write (default: a warning)."""
    sender: str | None = Field(default=None, pattern=r"^[A-Za-z0-9_.@\-]{1,64}$")
    """The ``sender`` this host signs as (``threat``, ``command``); default ``user@host``."""
    seq_file: Path | None = None
    """Where the signer's last ``seq`` is kept; default ``$XDG_STATE_HOME/mission-service/seq``
    (or ``~/.local/state/mission-service/seq``)."""


class FleetConfig(_Section):
    """``[fleet]``: sharing the airspace with the other vehicles on the bus."""

    separation_m: float = Field(default=5.0, gt=0.0, le=1000.0)
    """Kept from every other vehicle's published trajectory at every instant."""
    priority: int = Field(default=0, ge=-(2**31), le=2**31 - 1)
    """Of two vehicles that would come closer, the lower priority gives way (ties: the greater
    vehicle id)."""


class Config(_Section):
    """The whole configuration file."""

    vehicle: VehicleConfig = VehicleConfig()
    mission: MissionConfig = MissionConfig()
    mpc: MpcConfig = MpcConfig()
    mavlink: MavlinkConfig = MavlinkConfig()
    zenoh: ZenohConfig = ZenohConfig()
    fleet: FleetConfig = FleetConfig()

    @model_validator(mode="after")
    def _check_thrust(self) -> Config:
        f_max = self.f_max_m_s2
        if not self.mpc.f_min < GRAVITY_M_S2 < f_max:
            raise ValueError(
                f"mpc: need f_min < g < f_max to hover, got f_min={self.mpc.f_min}, f_max={f_max}"
            )
        return self

    @property
    def f_max_m_s2(self) -> float:
        """``f_max``: the configured value, else g / hover_thrust (full normalised thrust)."""
        if self.mpc.f_max is not None:
            return self.mpc.f_max
        return GRAVITY_M_S2 / self.vehicle.hover_thrust


def _first_line(err: BaseException) -> str:
    return (str(err).splitlines() or [type(err).__name__])[0][:200]


_POSITION_TAGS = frozenset({"xy", "lat_lon"})
"""The discriminator tags of a position (not part of the field's name in an error)."""


def _format_error(err: ValidationError, source: str) -> str:
    first = err.errors()[0]
    loc = ".".join(str(p) for p in first["loc"] if p not in _POSITION_TAGS) or "(top level)"
    msg = first["msg"]
    if first["type"] == "extra_forbidden":
        msg = "unknown key"
    return f"{source}: {loc}: {msg}"


def _apply_env(data: dict[str, Any], environ: Mapping[str, str]) -> dict[str, Any]:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    for name, raw in environ.items():
        if not name.startswith(ENV_PREFIX) or "__" not in name:
            continue
        section, _, key = name[len(ENV_PREFIX) :].partition("__")
        section, key = section.lower(), key.lower()
        try:
            value: Any = tomllib.loads(f"v = {raw}")["v"]
        except (ValueError, RecursionError):
            value = raw
        target = out.setdefault(section, {})
        if not isinstance(target, dict):
            raise InputError(f"environment {name}: [{section}] is not a section")
        target[key] = value
    return out


_PATH_KEYS = {
    "mission": ("terrain", "obstacles"),
    "mavlink": ("signing_key_file",),
    "zenoh": ("config_file", "threat_hmac_key_file", "command_hmac_key_file", "seq_file"),
}


def _resolve_paths(data: dict[str, Any], base: Path) -> dict[str, Any]:
    for section, keys in _PATH_KEYS.items():
        table = data.get(section)
        if not isinstance(table, dict):
            continue
        for key in keys:
            value = table.get(key)
            if isinstance(value, str) and "\0" in value:
                raise InputError(f"{section}.{key}: a path cannot hold a NUL character")
            if isinstance(value, str) and value and not Path(value).is_absolute():
                table[key] = str((base / value).resolve())
    return data


def config_from_mapping(
    data: Mapping[str, Any],
    *,
    base_dir: Path | None = None,
    environ: Mapping[str, str] | None = None,
    source: str = "config",
) -> Config:
    """Validate a parsed TOML mapping (after env overrides and path resolution)."""
    merged = _apply_env(dict(data), environ if environ is not None else {})
    if base_dir is not None:
        merged = _resolve_paths(merged, base_dir)
    try:
        return Config.model_validate(merged)
    except ValidationError as err:
        raise InputError(_format_error(err, source)) from None


def _check_key_depth(text: str, path: Path) -> None:
    """InputError for a table header or key of more than :data:`MAX_KEY_DEPTH` dotted parts
    (one linear scan of the lines that start with a header or a key)."""
    for match in _KEY_DOTS.finditer(text):
        key = match.group(1) if match.group(1) is not None else match.group(2)
        if key.count(".") >= MAX_KEY_DEPTH:
            line = text.count("\n", 0, match.start()) + 1
            raise InputError(
                f"{path}: line {line}: a key of more than {MAX_KEY_DEPTH} dotted parts"
            )


def load_config(path: Path, environ: Mapping[str, str] | None = None) -> Config:
    """Read, override from the environment (default ``os.environ``) and validate a TOML file.

    At most :data:`MAX_CONFIG_BYTES`; nesting deeper than the parser's recursion limit and
    integers of more digits than Python converts are "not valid TOML" (InputError).
    """
    text = read_text(path, "config", max_bytes=MAX_CONFIG_BYTES)
    _check_key_depth(text, path)
    try:
        data = tomllib.loads(text)
    except (ValueError, RecursionError) as err:  # TOMLDecodeError is a ValueError
        raise InputError(f"{path}: not valid TOML: {_first_line(err)}") from None
    return config_from_mapping(
        data,
        base_dir=path.resolve().parent,
        environ=os.environ if environ is None else environ,
        source=str(path),
    )
