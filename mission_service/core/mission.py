"""The mission's flight phases as a pure state machine: ``advance(state, inputs) -> state``.

takeoff -> track -> hold (at the goal, ``hold_s``) -> land -> done. A track that no path can
continue (every route blocked by threats, or a brake waiting for its replan) holds in place with
``blocked`` set and goes back to track once a new plan arrives; it never lands because of a block.
``pause`` is a hover that only a command (or, after an escape from a zone, a clear path) ends: an
operator's hold, or the wait outside a zone that covered the vehicle. The flight director
(:mod:`mission_service.core.flight_director`) drives it and adds the vehicle supervision around it.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from mission_service.types import FloatArray

ARRIVAL_TOLERANCE_M = 0.3
"""How close to the end of the take-off reference the vehicle must be to start tracking."""
LANDED_HEIGHT_M = 0.15
LANDED_SPEED_M_S = 0.2


class Phase(StrEnum):
    """The flight's phases; the log shows them through :attr:`MissionState.log_phase`."""

    TAKEOFF = "takeoff"
    TRACK = "track"
    HOLD = "hold"
    PAUSE = "pause"
    LAND = "land"
    DONE = "done"


@dataclass(frozen=True)
class MissionState:
    """Where the mission is: phase, when it began, whether the track is blocked."""

    phase: Phase
    phase_start_s: float
    blocked: bool = False

    @property
    def log_phase(self) -> str:
        """The flight log's phase column: takeoff, track, hold or land (a blocked track and a
        pause hold; done is the end of the landing)."""
        if self.phase is Phase.PAUSE or (self.phase is Phase.TRACK and self.blocked):
            return Phase.HOLD.value
        return Phase.LAND.value if self.phase is Phase.DONE else self.phase.value


@dataclass(frozen=True, eq=False)
class MissionInputs:
    """What the phase logic looks at on one step (world ENU).

    ``landed``: the autopilot's own verdict (EXTENDED_SYS_STATE ON_GROUND), or None where it does
    not say; then the terrain model decides (:func:`is_landed`).
    """

    t_s: float
    position_m: FloatArray
    velocity_m_s: FloatArray
    ground_z_m: float
    reference_end_s: float
    reference_end_m: FloatArray
    hold_s: float
    landed: bool | None = None


def advance(state: MissionState, inputs: MissionInputs) -> MissionState:
    """The next mission state; the same state when nothing changes."""
    t = inputs.t_s
    at_end = t >= inputs.reference_end_s
    near_end = float(np.linalg.norm(inputs.position_m - inputs.reference_end_m)) <= (
        ARRIVAL_TOLERANCE_M
    )
    if state.phase is Phase.TAKEOFF and at_end and near_end:
        return MissionState(Phase.TRACK, t)
    if state.phase is Phase.TRACK and not state.blocked and at_end and near_end:
        return MissionState(Phase.HOLD, t)
    if state.phase is Phase.HOLD and t - state.phase_start_s >= inputs.hold_s:
        return MissionState(Phase.LAND, t)
    if state.phase is Phase.LAND and is_landed(inputs):
        return MissionState(Phase.DONE, t)
    return state


def is_landed(inputs: MissionInputs) -> bool:
    """On the ground: the autopilot says so; where it does not say, within ``LANDED_HEIGHT_M``
    of the terrain model and nearly still."""
    if inputs.landed is not None:
        return inputs.landed
    height = float(inputs.position_m[2]) - inputs.ground_z_m
    speed = float(np.linalg.norm(inputs.velocity_m_s))
    return height <= LANDED_HEIGHT_M and speed <= LANDED_SPEED_M_S


def set_blocked(state: MissionState, blocked: bool, t_s: float) -> MissionState:
    """Mark the track blocked (hold in place) or free again."""
    if state.phase is not Phase.TRACK or state.blocked == blocked:
        return state
    return replace(state, blocked=blocked, phase_start_s=t_s)
