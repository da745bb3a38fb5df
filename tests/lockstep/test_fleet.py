"""Two vehicles on crossing missions, each with its own director and stub, in one process on one
fake clock; their trajectories cross as they would over Zenoh (the published JSON, parsed and
validated by the receiver).

Oracle: the two stubs' TRUE positions (their physics), compared tick by tick; which vehicle gave
way is read from the events each director emitted.
"""

from __future__ import annotations

import json
import math

from mission_service.core.deconflict import DeconflictLimits
from mission_service.core.director_io import PublishedTrajectory, TrafficChanged
from mission_service.core.fleet import (
    FleetDesk,
    parse_trajectory,
    peer_margin_m,
    trajectory_message,
)
from mission_service.core.threats import Rejection
from tests.lockstep_stub import LockstepFlight, lockstep_flight

SEPARATION_M = 5.0


class _Vehicle:
    def __init__(self, vid: str, priority: int, start: list[float], goal: list[float]) -> None:
        self.id = vid
        self.priority = priority
        self.flight: LockstepFlight = lockstep_flight(mission={"start": start, "goal": goal})
        limits = self.flight.director.params.limits
        acc = DeconflictLimits.for_vehicle(limits).acc_xy_m_s2
        self.desk = FleetDesk(
            vid, priority, SEPARATION_M, peer_margin_m(limits.tracking_bound_m, acc)
        )
        self.speed_max = 1.5 * limits.speed_m_s

    def publication(self, trajectory: PublishedTrajectory) -> bytes:
        msg = trajectory_message(
            trajectory.t0_s,
            trajectory.points_m,
            priority=self.priority,
            speed_max_m_s=self.speed_max,
        )
        return json.dumps(msg).encode()

    def receive(self, sender: str, payload: bytes, t_s: float) -> None:
        peer = parse_trajectory(
            sender, payload, received_s=t_s, received_unix_s=t_s, default_speed_max_m_s=3.0
        )
        assert not isinstance(peer, Rejection), peer
        self.desk.update(peer)
        self.flight.run.submit(TrafficChanged(self.desk.tracks(t_s)))


def _fly_together(vehicles: list[_Vehicle], limit_s: float) -> float:
    for v in vehicles:
        v.flight.fly()
    closest = math.inf
    while not all(v.flight.run.events_of("mission_completed") for v in vehicles):
        t = vehicles[0].flight.run.t_s
        for v in vehicles:
            assert abs(v.flight.run.t_s - t) < 1e-9
            result = v.flight.run.step()
            if result.trajectory is not None:
                payload = v.publication(result.trajectory)
                for other in vehicles:
                    if other is not v:
                        other.receive(v.id, payload, t)
        a, b = (v.flight.plant.true_position_enu_m()[:2] for v in vehicles)
        closest = min(closest, math.hypot(*(a - b)))
        assert t < limit_s, "the missions did not complete"
    return closest


def test_two_crossing_vehicles_keep_their_separation_and_the_lower_priority_gives_way() -> None:
    high = _Vehicle("alpha", 1, [5.0, 5.0], [40.0, 40.0])
    low = _Vehicle("bravo", 0, [40.0, 5.0], [5.0, 40.0])
    closest = _fly_together([high, low], 150.0)
    assert closest >= SEPARATION_M, closest
    gave_way = low.flight.run.events_of("deconflict")
    assert gave_way and gave_way[0].get("track") == "alpha"
    assert gave_way[0].get("answer") in ("wait", "slow", "hurry", "replan", "hold")
    assert high.flight.run.events_of("deconflict") == []
    for v, goal in ((high, (40.0, 40.0)), (low, (5.0, 40.0))):
        p = v.flight.plant.true_position_enu_m()
        assert math.hypot(p[0] - goal[0], p[1] - goal[1]) < 0.5
