"""The control loop's own wiring, in real time with fakes around it: a step that raises sends
nothing and the loop goes on; a step that overruns re-bases the schedule instead of bursting; the
setpoint the director returns is what goes out, as SET_ATTITUDE_TARGET."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mission_service.adapters.autopilot_link import Telemetry
from mission_service.clock import SystemClock
from mission_service.core.director_io import DirectorCounters, MissionStatus, TickResult
from mission_service.core.flight_director import idle_setpoint
from mission_service.core.vehicle import Tick
from mission_service.service import ControlLoop
from tests.support import wait_for

PERIOD_S = 0.01


class FakeLink:
    """What the loop uses of an AutopilotLink; records what is sent."""

    def __init__(self) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
        self.target_system = 1
        self.sent: list[Any] = []

    def snapshot(self) -> Telemetry:
        return Telemetry()

    def time_boot_ms(self) -> int:
        return 0

    def send(self, msg: Any) -> None:
        self.sent.append(msg)


class FakeDirector:
    """Steps ``raise_at`` raise, step ``slow_at`` sleeps 5 periods, the others send the idle
    setpoint."""

    def __init__(self) -> None:
        self.params = type("P", (), {"period_s": PERIOD_S})()
        self.calls = 0
        self.ticks: list[Tick] = []

    def step(self, tick: Tick, commands: Any) -> TickResult:
        self.calls += 1
        self.ticks.append(tick)
        if self.calls in (5, 6, 7):
            raise RuntimeError("injected")
        if self.calls == 20:
            time.sleep(5 * PERIOD_S)
        status = MissionStatus(
            "idle", None, "idle", None, None, 0.0, 0.0, False, 0, True, True, None, (0, 0, 0)
        )
        return TickResult(idle_setpoint(), None, status, DirectorCounters())


def test_raising_and_overrunning_steps_are_counted_and_the_loop_goes_on() -> None:
    link, director = FakeLink(), FakeDirector()
    loop = ControlLoop(director, link, SystemClock(), 0.0, np.zeros(3), "px4")  # type: ignore[arg-type]
    loop.start()
    try:
        assert wait_for(lambda: director.calls >= 60, timeout_s=10.0)
    finally:
        loop.stop()
    assert not loop.alive
    stats = loop.stats
    assert stats.errors == 3
    assert stats.overruns >= 1
    # Every tick that did not raise sent one SET_ATTITUDE_TARGET (rates and thrust, type 128).
    assert len(link.sent) == director.calls - 3
    assert all(m.get_type() == "SET_ATTITUDE_TARGET" and m.type_mask == 128 for m in link.sent)
    # After the overrun the schedule was re-based: no burst of ticks to catch up. Tick 20
    # slept 5 periods; catching up would run those 5 at once and then the regular ones (about
    # 10 ticks in the 5 periods after it), re-basing runs about 5 there (a late tick's neighbour
    # may come early, so spacings alone cannot tell the two apart).
    t = np.array([tick.t_s for tick in director.ticks])
    resumed = t[20]  # tick 21 (index 20) starts after the slow step
    in_window = int(np.count_nonzero((t >= resumed) & (t < resumed + 5 * PERIOD_S)))
    assert in_window <= 7, np.diff(t[18:32])
