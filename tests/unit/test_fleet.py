"""Peer trajectories (core/fleet.py): validation, who gives way, stale peers, our publication."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mission_service.core.fleet import (
    MAX_POINTS,
    STALE_LOOKAHEAD_S,
    STALE_S,
    TRAJECTORY_AHEAD_S,
    FleetDesk,
    Peer,
    gives_way,
    parse_trajectory,
    trajectory_message,
    trajectory_times,
)
from mission_service.core.signed import sign_message
from mission_service.core.threats import Rejection

RECV_S = 50.0
RECV_UNIX = 1_700_000_000.0


def _parse(payload: bytes, key: str = "peer-1", **kw: object) -> Peer | Rejection:
    return parse_trajectory(
        key,
        payload,
        received_s=RECV_S,
        received_unix_s=RECV_UNIX,
        default_speed_max_m_s=3.0,
        **kw,  # type: ignore[arg-type]
    )


def _msg(**fields: object) -> bytes:
    base: dict[str, object] = {"t0_unix": RECV_UNIX - 0.2, "dt_s": 0.5, "points": [[1, 2, 3]] * 4}
    base.update(fields)
    return json.dumps(base).encode()


def test_a_valid_publication_is_put_on_the_callers_clock() -> None:
    peer = _parse(_msg(points=[[0, 0, 5], [1, 0, 5], [2, 0, 5]], priority=3))
    assert isinstance(peer, Peer)
    np.testing.assert_allclose(peer.times_s, RECV_S - 0.2 + 0.5 * np.arange(3), atol=1e-6)
    assert peer.priority == 3 and peer.speed_max_m_s == 3.0
    np.testing.assert_allclose(peer.position_at(RECV_S + 0.05), [0.5, 0.0], atol=1e-6)


@pytest.mark.parametrize(
    ("payload", "key", "reason"),
    [
        (b"\xff", "p", "not_utf8"),
        (b"[]", "p", "not_object"),
        (b"x" * (256 * 1024 + 1), "p", "too_large"),
        (_msg(extra=1), "p", "schema"),
        (_msg(points=[]), "p", "schema"),
        (_msg(points=[[1, 2]]), "p", "schema"),
        (_msg(points=[[0, 0, 0]] * (MAX_POINTS + 1)), "p", "schema"),
        (_msg(dt_s=0), "p", "schema"),
        (_msg(priority=1.5), "p", "schema"),
        (_msg(), "a/b", "bad_key"),
        (_msg(), "", "bad_key"),
        (b'{"t0_unix": 1, "dt_s": 0.5, "points": [[NaN, 0, 0]]}', "p", "non_finite"),
        (_msg(t0_unix=RECV_UNIX + 11), "p", "stamp"),
        (_msg(t0_unix=RECV_UNIX - 10, points=[[0, 0, 0]] * 3), "p", "expired"),
        (_msg(speed_max_m_s=0), "p", "speed"),
        (_msg(speed_max_m_s=51), "p", "speed"),
    ],
)
def test_each_rule_rejects_with_its_reason(payload: bytes, key: str, reason: str) -> None:
    got = _parse(payload, key)
    assert isinstance(got, Rejection) and got.reason == reason, got


def test_with_a_key_only_signed_publications_pass() -> None:
    key = b"k" * 32
    expr = "fleet/vehicles/peer-1/trajectory"
    body = json.loads(_msg())
    signed = sign_message(
        body, operation="put", key_expr=expr, key=key, sender="peer-1", seq=1, stamp=RECV_UNIX
    )
    ok = _parse(json.dumps(signed).encode(), hmac_key=key, key_expr=expr)
    assert isinstance(ok, Peer)
    bad = _parse(_msg(), hmac_key=key, key_expr=expr)
    assert isinstance(bad, Rejection) and bad.reason == "hmac"


def test_exactly_one_of_two_vehicles_gives_way() -> None:
    cases = [("a", 0, "b", 1), ("a", 1, "b", 0), ("a", 2, "b", 2), ("b", 2, "a", 2)]
    for own, p_own, other, p_other in cases:
        assert gives_way(own, p_own, other, p_other) != gives_way(other, p_other, own, p_own)
    assert gives_way("a", 0, "b", 1) and not gives_way("a", 1, "b", 0)
    assert gives_way("b", 2, "a", 2)  # a tie: the greater id


def _peer(vid: str, priority: int, received_s: float) -> Peer:
    times = received_s + 0.5 * np.arange(4)
    pts = np.array([[10.0 + k, 20.0, 5.0] for k in range(4)])
    return Peer(vid, priority, times, pts, 2.0, received_s)


def test_tracks_hold_the_peers_to_give_way_to_and_every_stale_one_grown() -> None:
    desk = FleetDesk("me", 1, separation_m=5.0, margin_m=0.5)
    assert not desk.update(_peer("me", 9, 0.0))  # our own echo
    desk.update(_peer("boss", 2, 0.0))
    desk.update(_peer("minion", 0, 0.0))
    (track,) = desk.tracks(1.0)  # we give way to the boss only
    assert track.id == "boss" and track.radius_m == 5.5
    np.testing.assert_allclose(track.centre_at(0.75)[0], [11.5, 20.0])
    np.testing.assert_allclose(track.centre_at(10.0)[0], [13.0, 20.0])  # held at its last point
    age = STALE_S + 1.0
    stale = {t.id: t for t in desk.tracks(age)}
    assert set(stale) == {"boss", "minion"}  # stale: kept clear of whatever the priorities
    for t in stale.values():
        np.testing.assert_allclose(t.centre_at(age)[0], [10.0, 20.0])  # where it was last heard
        assert t.radius_m == pytest.approx(5.5 + 2.0 * (age + STALE_LOOKAHEAD_S))
    assert desk.stale(age) == ("boss", "minion")
    assert desk.counters().rejected == (("self", 1),)


def test_our_publication_covers_the_mission_and_at_least_30_s() -> None:
    ts = trajectory_times(100.0, 180.0)
    assert ts[0] == 100.0 and ts[-1] >= 180.0 and np.allclose(np.diff(ts), 0.5)
    short = trajectory_times(100.0, 101.0)
    assert short[-1] - short[0] >= TRAJECTORY_AHEAD_S
    msg = trajectory_message(
        RECV_UNIX, np.array([[1.0, 2.0, 3.0]] * short.size), priority=2, speed_max_m_s=3.0
    )
    back = _parse(json.dumps(msg).encode())
    assert isinstance(back, Peer) and back.points_m.shape == (short.size, 3)
    assert math.isclose(back.times_s[0], RECV_S)
