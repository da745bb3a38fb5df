"""Operator commands as they arrive on ``{prefix}/vehicles/{id}/command`` (INTERFACE.md
"Missions at run time"), validated with pydantic like the threat reports.

The payload of the GET is one JSON object:

* ``{"command": "fly", "goal": POS, "speed_m_s"?: float, "alpha"?: float, "mission_id"?: str}``
* ``{"command": "hold"}``, ``{"command": "resume"}``, ``{"command": "land"}``,
  ``{"command": "return"}``

with ``POS`` either ``[x, y]`` in world metres or ``{"lat": deg, "lon": deg}``. Unknown commands,
unknown fields, wrong types and non-finite numbers are refused (reason ``schema``); so are a
``mission_id`` that is not 1 to 64 of letters, digits, ``-``, ``_``, ``.`` (it names a folder) and
a ``speed_m_s`` or ``alpha`` out of the config's own range. Signature fields (``sender``, ``seq``,
``stamp``, ``hmac``) are checked by the bus before this and removed. Pure.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from mission_service.core.signed import Rejection, decode_object

MAX_COMMAND_BYTES = 4096
MISSION_ID_PATTERN = r"^[A-Za-z0-9_.\-]{1,64}$"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)


class LatLon(_Strict):
    """A WGS84 position, degrees."""

    lat: float = Field(ge=-90.0, le=90.0)
    lon: float = Field(ge=-180.0, le=180.0)


class FlyCommand(_Strict):
    """Fly to ``goal``: a new mission on the ground, a new goal in the air."""

    command: Literal["fly"]
    goal: Annotated[list[float], Field(min_length=2, max_length=2)] | LatLon
    speed_m_s: float | None = Field(default=None, gt=0.0, le=15.0)
    alpha: float | None = Field(default=None, ge=0.0, le=1000.0)
    mission_id: str | None = Field(default=None, pattern=MISSION_ID_PATTERN)


class SimpleCommand(_Strict):
    """``hold``, ``resume``, ``land`` or ``return``."""

    command: Literal["hold", "resume", "land", "return"]


OperatorCommand = Annotated[FlyCommand | SimpleCommand, Field(discriminator="command")]
_ADAPTER: TypeAdapter[FlyCommand | SimpleCommand] = TypeAdapter(OperatorCommand)


def parse_command(body: dict[str, Any] | bytes) -> FlyCommand | SimpleCommand | Rejection:
    """The command in a decoded object (or raw JSON bytes), or why it is refused; never raises."""
    obj = decode_object(body, MAX_COMMAND_BYTES) if isinstance(body, bytes) else body
    if isinstance(obj, Rejection):
        return obj
    try:
        return _ADAPTER.validate_python(obj)
    except ValidationError as err:
        first = err.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "(object)"
        return Rejection("schema", f"{where[:80]}: {first['msg']}")
