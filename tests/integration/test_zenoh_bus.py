"""The Zenoh bus against real Zenoh sessions: peer mode, multicast and gossip scouting off,
loopback TCP, 1 MiB messages, the inbox's per-sender caps and the rate-limited status snapshot;
each limit shown against a control session with Zenoh's own defaults."""

from __future__ import annotations

import json
import math
import socket
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import zenoh

from mission_service.adapters.zenoh_bus import (
    MAX_MESSAGE_BYTES,
    STATUS_BURST,
    STATUS_PROVIDER_PERIOD_S,
    STATUS_QUERIES_PER_S,
    ThreatEvent,
    ThreatInbox,
    ZenohBus,
    config_from_file,
    is_loopback_endpoint,
    publish_threat,
    remove_threat,
    send_command,
    signer,
    to_json_bytes,
    zenoh_config,
)
from mission_service.config import ZenohConfig
from mission_service.core.threats import MAX_PAYLOAD_BYTES, Threat, parse_threat
from mission_service.demo import free_port
from mission_service.errors import InputError
from tests.support import wait_for

pytestmark = pytest.mark.timeout(60)

PREFIX = "itest"
VEHICLE = "uav7"
STATUS = {"phase": "track", "replans": 2, "position": [1.0, 2.0, 3.0]}


def _matched_publisher(
    session: zenoh.Session, key: str, congestion: zenoh.CongestionControl | None = None
) -> zenoh.Publisher:
    pub = session.declare_publisher(key, congestion_control=congestion)

    def matching() -> bool:
        status: Any = pub.matching_status  # the stub says bool; it is a MatchingStatus
        return bool(status.matching)

    assert wait_for(matching), f"no subscriber for {key}"
    return pub


class _Drainer:
    """Drains a bus until an event for ``key`` shows up (the service's loop, in miniature)."""

    def __init__(self, bus: ZenohBus) -> None:
        self.bus = bus
        self.seen: list[ThreatEvent] = []

    def until(self, key: str, timeout_s: float = 5.0) -> ThreatEvent:
        def found() -> bool:
            self.seen.extend(self.bus.drain_threat_events())
            return any(e.key == key for e in self.seen)

        assert wait_for(found, timeout_s), f"nothing on {key}"
        return [e for e in self.seen if e.key == key][-1]


@pytest.fixture
def cfg() -> ZenohConfig:
    return ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}",), prefix=PREFIX)


@pytest.fixture
def bus(cfg: ZenohConfig) -> Iterator[ZenohBus]:
    with ZenohBus(cfg, VEHICLE, lambda: STATUS) as b:
        yield b


@pytest.fixture
def peer(cfg: ZenohConfig, bus: ZenohBus) -> Iterator[zenoh.Session]:
    """A second session connected to the bus's endpoint."""
    with zenoh.open(zenoh_config("peer", (), cfg.listen)) as session:
        yield session


# --- config ---------------------------------------------------------------------------------


def test_config_is_peer_without_multicast_and_listens_on_loopback() -> None:
    conf = zenoh_config("peer", ["tcp/127.0.0.1:7999"], ["tcp/127.0.0.1:7998"])
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7998"]
    default = zenoh_config()
    assert json.loads(default.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    _assert_restricted(conf)


def _assert_restricted(conf: zenoh.Config) -> None:
    gossip = json.loads(conf.get_json("scouting/gossip"))
    assert (gossip["enabled"], gossip["multihop"], gossip["autoconnect"]) == (False, False, [])
    assert json.loads(conf.get_json("transport/link/rx/max_message_size")) == MAX_MESSAGE_BYTES


def test_config_files_get_gossip_off_and_the_message_limit(tmp_path: Path) -> None:
    path = tmp_path / "loose.json5"
    path.write_text(
        '{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:0"] }, scouting: { gossip: {'
        ' enabled: true, multihop: true, autoconnect: { peer: ["router", "peer"] } } },'
        " transport: { link: { rx: { max_message_size: 1073741824 } } } }"
    )
    _assert_restricted(config_from_file(path))
    tight = tmp_path / "tight.json5"
    tight.write_text(
        '{ listen: { endpoints: ["tcp/127.0.0.1:0"] },'
        " transport: { link: { rx: { max_message_size: 65536 } } } }"
    )
    conf = config_from_file(tight)
    assert json.loads(conf.get_json("transport/link/rx/max_message_size")) == 65536  # kept


@pytest.mark.parametrize(
    ("endpoint", "loopback"),
    [
        ("tcp/127.0.0.1:7447", True),
        ("udp/127.3.2.1:7447", True),
        ("tcp/[::1]:7447", True),
        ("tcp/127.0.0.1:7447#iface=lo", True),
        ("unixsock-stream//tmp/zenoh.sock", True),
        ("tcp/0.0.0.0:7447", False),
        ("tcp/[::]:7447", False),
        ("tcp/192.168.1.4:7447", False),
        ("tcp/localhost:7447", False),  # a name may resolve anywhere
    ],
)
def test_loopback_endpoints(endpoint: str, loopback: bool) -> None:
    assert is_loopback_endpoint(endpoint) is loopback


def test_non_loopback_listen_is_refused_unless_allowed() -> None:
    with pytest.raises(InputError, match=r"tcp/0\.0\.0\.0:7447.*not loopback"):
        zenoh_config("peer", ["tcp/0.0.0.0:7447"])
    conf = zenoh_config("peer", ["tcp/0.0.0.0:7447"], allow_non_loopback=True)
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/0.0.0.0:7447"]
    with pytest.raises(InputError, match="not loopback"):
        ZenohBus(ZenohConfig(listen=("tcp/10.0.0.1:7447",)), VEHICLE, dict)
    with pytest.raises(InputError, match="PROTO/HOST:PORT"):
        zenoh_config("peer", [], ["127.0.0.1:7447"])


def test_sample_json5_config_is_loopback_peer_without_multicast() -> None:
    path = Path(__file__).resolve().parents[2] / "configs" / "zenoh-loopback.json5"
    conf = zenoh.Config.from_file(str(path))
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    listen = json.loads(conf.get_json("listen/endpoints"))
    assert listen and all(is_loopback_endpoint(e) for e in listen)
    _assert_restricted(conf)  # the sample itself, before the service forces anything


# --- the inbox (no network) -----------------------------------------------------------------


def _event(key: str, payload: bytes = b"{}", t_s: float = 0.0) -> ThreatEvent:
    return ThreatEvent(key, key.rsplit("/", 1)[-1], "put", payload, t_s, t_s)


def test_inbox_keeps_the_newest_per_key_in_first_arrival_order() -> None:
    inbox = ThreatInbox()
    for i in range(5):
        inbox.push(_event("p/threats/a", str(i).encode()))
    inbox.push(_event("p/threats/b"))
    inbox.push(_event("p/threats/a", b"last"))
    assert [(e.key, e.payload) for e in inbox.drain()] == [
        ("p/threats/a", b"last"),
        ("p/threats/b", b"{}"),
    ]
    assert inbox.drain() == []
    assert inbox.stats().coalesced == 5


def test_inbox_drops_new_keys_beyond_its_cap_and_counts_them() -> None:
    inbox = ThreatInbox(max_keys=3)
    for key in "abcde":
        inbox.push(_event(f"p/threats/{key}"))
    inbox.push(_event("p/threats/a", b"newer"))  # a held key is still updated
    assert [(e.threat_id, e.payload) for e in inbox.drain()] == [
        ("a", b"newer"),
        ("b", b"{}"),
        ("c", b"{}"),
    ]
    assert inbox.stats().dropped == 2


def test_inbox_caps_pending_keys_per_sender() -> None:
    inbox = ThreatInbox(max_keys=2)
    for key in "abc":  # the flooding sender: its third key is dropped
        inbox.push(replace(_event(f"p/threats/{key}"), sender="flood"))
    inbox.push(replace(_event("p/threats/z"), sender="op"))  # another sender still gets in
    inbox.push(replace(_event("p/threats/a", b"op"), sender="op"))  # takes over a pending key
    inbox.push(replace(_event("p/threats/c"), sender="flood"))  # "flood" holds one key now
    assert [(e.threat_id, e.sender) for e in inbox.drain()] == [
        ("a", "op"),
        ("b", "flood"),
        ("z", "op"),
        ("c", "flood"),
    ]
    assert (inbox.stats().dropped, inbox.stats().coalesced) == (1, 1)
    for key in "de":  # a drain frees every sender's slots
        inbox.push(replace(_event(f"p/threats/{key}"), sender="flood"))
    assert len(inbox.drain()) == 2


def test_inbox_is_thread_safe() -> None:
    inbox = ThreatInbox(max_keys=10_000)
    drained: list[ThreatEvent] = []

    def pusher(k: int) -> None:
        for i in range(2000):
            inbox.push(_event(f"p/threats/k{k}-{i}"))

    threads = [threading.Thread(target=pusher, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    while any(t.is_alive() for t in threads):
        drained.extend(inbox.drain())
    for t in threads:
        t.join()
    drained.extend(inbox.drain())
    assert len(drained) + inbox.stats().dropped == 8000
    assert len({e.key for e in drained}) == len(drained)


# --- real sessions --------------------------------------------------------------------------


def test_threat_put_and_delete_arrive_with_their_kind(bus: ZenohBus, peer: zenoh.Session) -> None:
    key = f"{PREFIX}/threats/radar-1"
    report = b'{"id": "radar-1", "x": 20, "y": 25, "radius_m": 8}'
    pub = _matched_publisher(peer, key)
    before_s = bus.clock()
    pub.put(report)
    drainer = _Drainer(bus)
    got = drainer.until(key)
    assert (got.kind, got.threat_id, got.payload) == ("put", "radar-1", report)
    assert before_s <= got.received_s <= bus.clock()
    assert abs(got.received_unix_s - time.time()) < 5.0
    parsed = parse_threat(
        got.threat_id,
        got.payload,
        received_s=got.received_s,
        received_unix_s=got.received_unix_s,
        extent=(0.0, 49.0, 0.0, 49.0),
    )
    assert parsed == Threat("radar-1", 20.0, 25.0, 8.0, None, got.received_s)

    peer.delete(key)
    drainer.seen.clear()
    gone = drainer.until(key)
    assert (gone.kind, gone.payload) == ("delete", b"")


def test_huge_payload_is_cut_before_the_inbox(bus: ZenohBus, peer: zenoh.Session) -> None:
    key = f"{PREFIX}/threats/big"
    _matched_publisher(peer, key, zenoh.CongestionControl.BLOCK).put(b"x" * 1_000_000)
    got = _Drainer(bus).until(key)
    assert len(got.payload) == MAX_PAYLOAD_BYTES + 1  # still detectably too large


def _plain_peer(listen: list[str], connect: list[str]) -> zenoh.Config:
    """A session with Zenoh's own defaults (gossip, 1 GiB messages), multicast off."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    return conf


def test_a_2_mib_put_is_refused_where_zenohs_default_takes_it(
    cfg: ZenohConfig, bus: ZenohBus
) -> None:
    control_port = free_port(socket.SOCK_STREAM)
    control_got: list[int] = []
    with (
        zenoh.open(_plain_peer([f"tcp/127.0.0.1:{control_port}"], [])) as control,
        zenoh.open(_plain_peer(["tcp/127.0.0.1:0"], [*cfg.listen, f"tcp/127.0.0.1:{control_port}"]))
        as sender,
    ):  # fmt: skip
        control.declare_subscriber(
            f"{PREFIX}/threats/**", lambda s: control_got.append(len(s.payload.to_bytes()))
        )
        key = f"{PREFIX}/threats/huge"
        # blocking, not zenoh's default drop: on a loaded machine the 2 MiB's fragments could
        # otherwise be dropped on a full queue and the control would never see them (seen once)
        pub = _matched_publisher(sender, key, zenoh.CongestionControl.BLOCK)

        def control_subscribed() -> bool:  # a probe reaches the control's subscriber
            sender.put(f"{PREFIX}/threats/probe", b"{}")
            return 2 in control_got

        assert wait_for(control_subscribed)
        pub.put(b"x" * (2 * MAX_MESSAGE_BYTES))
        sender.put(f"{PREFIX}/threats/after", b'{"id": "after"}')  # the link stays usable
        drainer = _Drainer(bus)
        drainer.until(f"{PREFIX}/threats/after")
        assert wait_for(lambda: 2 * MAX_MESSAGE_BYTES in control_got)  # the default took it
    drained = [e.key for e in [*drainer.seen, *bus.drain_threat_events()]]
    assert f"{PREFIX}/threats/probe" in drained and key not in drained


def test_peers_told_of_by_gossip_are_not_dialled(cfg: ZenohConfig, bus: ZenohBus) -> None:
    relay_port, told_port = free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    relay_conf = _plain_peer([f"tcp/127.0.0.1:{relay_port}"], [])
    ours_conf = zenoh_config("peer", ["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{relay_port}"])
    default_conf = _plain_peer(["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{relay_port}"])
    told_conf = _plain_peer([f"tcp/127.0.0.1:{told_port}"], [f"tcp/127.0.0.1:{relay_port}"])
    told_conf.insert_json5("scouting/gossip/autoconnect", "[]")  # it never dials anyone itself
    with (
        zenoh.open(relay_conf) as relay,
        zenoh.open(ours_conf) as ours,
        zenoh.open(default_conf) as default,
    ):
        assert wait_for(lambda: len(list(relay.info.peers_zid())) == 2)
        with zenoh.open(told_conf) as told:  # the relay gossips its address to both
            told_zid = str(told.info.zid())

            def peers(session: zenoh.Session) -> set[str]:
                return {str(z) for z in session.info.peers_zid()}

            assert wait_for(lambda: told_zid in peers(default))  # Zenoh's default dials it
            time.sleep(0.5)  # the same gossip reached ours: give it the same chance and more
            assert peers(ours) == {str(relay.info.zid())}
            assert str(ours.info.zid()) not in peers(told)


def _query_status(peer: zenoh.Session) -> list[zenoh.Reply]:
    key = f"{PREFIX}/vehicles/{VEHICLE}/status"
    replies: list[zenoh.Reply] = []

    def answered() -> bool:  # the first query may leave before the queryable is known
        replies[:] = peer.get(key, timeout=1.0)
        return bool(replies)

    assert wait_for(answered)
    return replies


def test_status_query_is_answered_with_the_providers_json(
    bus: ZenohBus, peer: zenoh.Session
) -> None:
    replies = _query_status(peer)
    assert len(replies) == 1 and replies[0].ok is not None
    sample = replies[0].ok
    assert str(sample.key_expr) == f"{PREFIX}/vehicles/{VEHICLE}/status"
    assert str(sample.encoding) == "application/json"
    assert json.loads(sample.payload.to_bytes()) == STATUS


def test_status_provider_failure_is_an_error_reply(cfg: ZenohConfig) -> None:
    def broken() -> Mapping[str, Any]:
        raise RuntimeError("estimator not ready")

    with ZenohBus(cfg, VEHICLE, broken), zenoh.open(zenoh_config("peer", (), cfg.listen)) as s:
        replies = _query_status(s)
    assert len(replies) == 1 and replies[0].err is not None
    assert "estimator not ready" in replies[0].err.payload.to_string()


def test_status_answers_the_snapshot_set_without_a_provider(cfg: ZenohConfig) -> None:
    with ZenohBus(cfg, VEHICLE) as bus, zenoh.open(zenoh_config("peer", (), cfg.listen)) as s:
        replies = _query_status(s)
        assert replies[0].err is not None and "not available" in replies[0].err.payload.to_string()
        bus.set_status_snapshot({"phase": "idle", "position": np.array([1.0, 2.0])})
        replies = _query_status(s)
        assert json.loads(replies[0].ok.payload.to_bytes()) == {
            "phase": "idle",
            "position": [1.0, 2.0],
        }


def test_status_queries_beyond_the_rate_are_refused_and_counted(cfg: ZenohConfig) -> None:
    calls = [0]

    def provider() -> Mapping[str, Any]:
        calls[0] += 1
        return STATUS

    key = f"{PREFIX}/vehicles/{VEHICLE}/status"
    with (
        ZenohBus(cfg, VEHICLE, provider) as bus,
        zenoh.open(zenoh_config("peer", (), cfg.listen)) as s,
    ):
        _query_status(s)  # the queryable is known
        t0 = time.monotonic()
        replies = [r for _ in range(200) for r in s.get(key, timeout=1.0)]
        elapsed_s = time.monotonic() - t0
        stats = bus.status_stats()
    ok = [r for r in replies if r.ok is not None]
    refused = [r for r in replies if r.err is not None]
    assert len(replies) == 200 and stats.answered + stats.refused >= 200
    assert len(ok) <= STATUS_BURST + STATUS_QUERIES_PER_S * elapsed_s
    assert refused and all("rate limited" in r.err.payload.to_string() for r in refused)
    assert stats.refused == len(refused)
    # the provider ran at most once per period, not once per query
    assert calls[0] <= 2 + elapsed_s / STATUS_PROVIDER_PERIOD_S < len(ok)


def test_liveliness_token_is_visible_and_goes_with_close(
    cfg: ZenohConfig, bus: ZenohBus, peer: zenoh.Session
) -> None:
    alive_key = f"{PREFIX}/vehicles/{VEHICLE}/alive"
    changes: list[tuple[str, zenoh.SampleKind]] = []
    peer.liveliness().declare_subscriber(
        f"{PREFIX}/vehicles/*/alive",
        lambda s: changes.append((str(s.key_expr), s.kind)),
        history=True,
    )
    assert wait_for(lambda: (alive_key, zenoh.SampleKind.PUT) in changes)
    tokens = [str(r.ok.key_expr) for r in peer.liveliness().get(f"{PREFIX}/**") if r.ok]
    assert tokens == [alive_key]
    bus.close()
    bus.close()  # idempotent
    assert not bus.started
    assert wait_for(lambda: (alive_key, zenoh.SampleKind.DELETE) in changes)


def test_state_plan_and_events_are_published_as_json(bus: ZenohBus, peer: zenoh.Session) -> None:
    got: dict[str, Any] = {}
    encodings: set[str] = set()

    def on_sample(sample: zenoh.Sample) -> None:
        got[str(sample.key_expr).rsplit("/", 1)[-1]] = json.loads(sample.payload.to_bytes())
        encodings.add(str(sample.encoding))

    peer.declare_subscriber(f"{PREFIX}/vehicles/{VEHICLE}/*", on_sample)
    state = {"t": 1.5, "position": np.array([1.0, 2.0, 3.5]), "solve_us": np.int64(420)}
    plan = {"version": 3, "reason": "threat", "waypoints": [[0.0, 0.0, 2.0], [1.0, 1.0, 2.5]]}
    event = {"event": "replan", "latency_ms": math.nan}

    def publish_all() -> bool:  # the service republishes at 5 Hz / 1 Hz; this is its loop
        bus.publish_state(state)
        bus.publish_plan(plan)
        bus.publish_event(event)
        return len(got) == 3

    assert wait_for(publish_all)
    assert got["state"] == {"t": 1.5, "position": [1.0, 2.0, 3.5], "solve_us": 420}
    assert got["plan"] == plan
    assert got["events"] == {"event": "replan", "latency_ms": None}  # NaN is not JSON
    assert encodings == {"application/json"}


def test_publishing_on_a_closed_bus_is_an_error(cfg: ZenohConfig) -> None:
    bus = ZenohBus(cfg, VEHICLE, dict)
    with pytest.raises(RuntimeError, match="not started"):
        bus.publish_state({})
    bus.close()  # closing a bus never started is fine


# --- flood isolation ------------------------------------------------------------------------


def test_flood_of_invalid_reports_does_not_delay_a_valid_one(
    cfg: ZenohConfig, bus: ZenohBus
) -> None:
    flood_keys = [f"{PREFIX}/threats/flood-{k}" for k in range(10)]
    valid_key = f"{PREFIX}/threats/real"
    rate_hz, duration_s = 1000.0, 1.0
    halfway = threading.Event()
    sent = [0]
    with (
        zenoh.open(zenoh_config("peer", (), cfg.listen)) as flooder,
        zenoh.open(zenoh_config("peer", (), cfg.listen)) as sender,
    ):
        pubs = [_matched_publisher(flooder, k) for k in flood_keys]
        valid_pub = _matched_publisher(sender, valid_key)

        def flood() -> None:
            t0 = time.monotonic()
            n = int(rate_hz * duration_s)
            for i in range(n):
                pubs[i % len(pubs)].put(b'{"id": "bogus", "x": "nan"' + bytes([i % 256]))
                sent[0] = i + 1
                if i == n // 2:
                    halfway.set()
                pause = t0 + (i + 1) / rate_hz - time.monotonic()  # pace to the rate
                if pause > 0:
                    time.sleep(pause)

        thread = threading.Thread(target=flood)
        thread.start()
        try:
            assert halfway.wait(10.0)
            put_s = bus.clock()
            valid_pub.put(b'{"id": "real", "x": 10, "y": 10}')
            drained_s = arrived_s = math.nan
            max_batch = 0
            deadline_s = put_s + 5.0
            while bus.clock() < deadline_s and math.isnan(drained_s):
                batch = bus.drain_threat_events()  # the service drains once per 50 Hz tick
                max_batch = max(max_batch, len(batch))
                mine = [e for e in batch if e.key == valid_key]
                if mine:
                    drained_s, arrived_s = bus.clock(), mine[0].received_s
                else:
                    time.sleep(0.02)
        finally:
            thread.join()
    latency_ms = (drained_s - put_s) * 1e3
    print(
        f"valid report in the inbox {(arrived_s - put_s) * 1e3:.2f} ms and drained "
        f"{latency_ms:.1f} ms after its put, under {sent[0]} flood puts"
    )
    assert latency_ms < 100.0
    assert bus.inbox_stats().coalesced > 0
    assert max_batch <= len(flood_keys) + 1  # memory stays bounded by the keys, not the rate
    assert sent[0] == int(rate_hz * duration_s)


# --- the CLI helpers ------------------------------------------------------------------------


def test_publish_and_remove_threat_end_to_end(cfg: ZenohConfig, bus: ZenohBus) -> None:
    assert publish_threat(cfg, "cli-7", 12.5, 30.0, radius_m=6.0, ttl_s=20.0) is True
    drainer = _Drainer(bus)
    got = drainer.until(f"{PREFIX}/threats/cli-7")
    parsed = parse_threat(
        got.threat_id,
        got.payload,
        received_s=got.received_s,
        received_unix_s=got.received_unix_s,
        extent=(0.0, 49.0, 0.0, 49.0),
        max_radius_m=cfg.max_radius_m,
    )
    assert parsed == Threat("cli-7", 12.5, 30.0, 6.0, got.received_s + 20.0, got.received_s)
    assert remove_threat(cfg, "cli-7") is True
    drainer.seen.clear()
    assert drainer.until(f"{PREFIX}/threats/cli-7").kind == "delete"


def test_publish_threat_without_a_service_reports_no_match() -> None:
    cfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}",), prefix=PREFIX)
    t0 = time.monotonic()
    assert publish_threat(cfg, "lonely", 1.0, 1.0, match_timeout_s=0.3) is False
    assert 0.3 <= time.monotonic() - t0 < 5.0


@pytest.mark.parametrize(
    ("threat_id", "radius_m", "ttl_s", "reason"),
    [
        ("bad id", 5.0, None, "bad_key"),
        ("ok", 0.0, None, "radius"),
        ("ok", 101.0, None, "radius"),
        ("ok", 5.0, -1.0, "ttl"),
        ("ok", math.inf, None, "non_finite"),
    ],
)
def test_publish_threat_refuses_bad_input_before_the_network(
    threat_id: str, radius_m: float, ttl_s: float | None, reason: str
) -> None:
    cfg = ZenohConfig(listen=("tcp/127.0.0.1:9",), prefix=PREFIX)
    with pytest.raises(InputError, match=reason):
        publish_threat(cfg, threat_id, 1.0, 1.0, radius_m=radius_m, ttl_s=ttl_s)
    if reason == "bad_key":
        with pytest.raises(InputError, match=reason):
            remove_threat(cfg, threat_id)


def test_a_busy_listen_port_is_an_input_error(cfg: ZenohConfig, bus: ZenohBus) -> None:
    second = ZenohBus(cfg, "uav8", dict)
    with pytest.raises(InputError, match="cannot open session"):
        second.start()
    assert not second.started


# --- shared airspace ------------------------------------------------------------------------


def test_a_late_joiner_learns_the_trajectories_and_threats_already_out(
    cfg: ZenohConfig, bus: ZenohBus
) -> None:
    """The first bus published its trajectory and holds a threat before the second one exists:
    the second gets the trajectory from the advanced publisher's cache and the threat from the
    first's threat book; a DELETE of the trajectory (a clean exit) follows."""
    bus.publish_trajectory({"t0_unix": 1.0, "dt_s": 0.5, "points": [[1.0, 2.0, 3.0]]})
    report = json.dumps({"id": "old-1", "x": 10.0, "y": 12.0, "radius_m": 4.0}).encode()
    bus.set_threat_book({f"{PREFIX}/threats/old-1": report})
    late_cfg = ZenohConfig(
        listen=(f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}",),
        connect=cfg.listen,
        prefix=PREFIX,
    )
    with ZenohBus(late_cfg, "late", lambda: STATUS) as late:
        trajectories: list[ThreatEvent] = []

        def got_trajectory() -> bool:
            trajectories.extend(late.drain_trajectory_events())
            return bool(trajectories)

        assert wait_for(got_trajectory, 10.0), "the cached trajectory never came"
        first = trajectories[0]
        assert first.key == f"{PREFIX}/vehicles/{VEHICLE}/trajectory"
        assert first.threat_id == VEHICLE and first.kind == "put"
        assert json.loads(first.payload)["points"] == [[1.0, 2.0, 3.0]]
        threat = _Drainer(late).until(f"{PREFIX}/threats/old-1", 10.0)
        assert threat.payload == report
        bus.withdraw_trajectory()
        trajectories.clear()
        assert wait_for(got_trajectory, 5.0)
        assert trajectories[-1].kind == "delete"
        # its own trajectory never comes back to it (a later one of the peer's does)
        late.publish_trajectory({"t0_unix": 1.0, "dt_s": 0.5, "points": [[0.0, 0.0, 0.0]]})
        bus.publish_trajectory({"t0_unix": 2.0, "dt_s": 0.5, "points": [[4.0, 5.0, 6.0]]})
        trajectories.clear()
        assert wait_for(lambda: got_trajectory() and trajectories[-1].kind == "put", 5.0), (
            "the peer's next trajectory never came"
        )
        assert all(e.threat_id == VEHICLE for e in trajectories)


# --- signed commands -------------------------------------------------------------------------


def test_commands_are_authenticated_before_the_service_sees_them(tmp_path: Path) -> None:
    """With ``command_hmac_key_env`` the CLI's signed command reaches the service without its
    signature fields; an unsigned one, one signed with another key, and a replay are refused
    with their reason and never reach it."""
    key_hex = "5e" * 32
    env = {"CMD_KEY": key_hex, "OTHER_KEY": "a5" * 32}
    port = free_port(socket.SOCK_STREAM)
    cfg = ZenohConfig(
        listen=(f"tcp/127.0.0.1:{port}",),
        prefix=PREFIX,
        command_hmac_key_env="CMD_KEY",
        sender="ops-1",
        seq_file=tmp_path / "seq",
    )
    seen: list[dict[str, Any]] = []
    stop = threading.Event()
    with ZenohBus(cfg, VEHICLE, lambda: STATUS, environ=env) as bus:

        def serve() -> None:  # the service's loop, in miniature: answer what was queued
            while not stop.is_set():
                bus.wait_for_input(0.05)
                for request in bus.drain_commands():
                    seen.append(request.body)
                    request.answer({"accepted": True, "mission_id": "m", "reason": "ok"})

        server = threading.Thread(target=serve)
        server.start()
        try:
            reply = send_command(cfg, VEHICLE, {"command": "hold"}, environ=env)
            assert reply["accepted"] is True and seen == [{"command": "hold"}]
            other = cfg.model_copy(update={"command_hmac_key_env": "OTHER_KEY"})
            forged = send_command(other, VEHICLE, {"command": "land"}, environ=env)
            unsigned = cfg.model_copy(update={"command_hmac_key_env": None})
            bare = send_command(unsigned, VEHICLE, {"command": "land"}, environ=env)
            sign = signer(cfg, bytes.fromhex(key_hex), env, seq_source=lambda: 9 * 10**15)
            key_expr = f"{PREFIX}/vehicles/{VEHICLE}/command"
            signed = to_json_bytes(sign({"command": "resume"}, "get", key_expr))
            with zenoh.open(zenoh_config("peer", (), cfg.listen)) as session:
                answers = [
                    json.loads(r.ok.payload.to_bytes())
                    for _ in range(2)
                    for r in session.get(key_expr, payload=signed, timeout=5.0)
                    if r.ok is not None
                ]
        finally:
            stop.set()
            server.join(5.0)
    assert not forged["accepted"] and forged["reason"].startswith("hmac")
    assert not bare["accepted"] and bare["reason"].startswith("hmac")
    assert [a["accepted"] for a in answers] == [True, False]
    assert answers[1]["reason"].startswith("replay")
    assert seen == [{"command": "hold"}, {"command": "resume"}]


def test_a_wake_up_ends_one_wait_and_none_is_lost(bus: ZenohBus, peer: zenoh.Session) -> None:
    """The supervisor's pattern: wait, then drain. A wake-up before the wait ends it at once
    and is consumed; one that comes while draining ends the next wait; nothing else does."""
    bus.wake()
    assert bus.wait_for_input(5.0) is True
    assert bus.wait_for_input(0.05) is False  # consumed
    pub = _matched_publisher(peer, f"{PREFIX}/threats/w1")
    pub.put(json.dumps({"id": "w1", "x": 1.0, "y": 1.0}))
    assert bus.wait_for_input(5.0) is True
    assert wait_for(lambda: bool(bus.drain_threat_events()))
    waker = threading.Thread(target=bus.wake)  # e.g. the control loop, mid-drain
    waker.start()
    waker.join()
    assert bus.wait_for_input(5.0) is True
    assert bus.wait_for_input(0.05) is False
