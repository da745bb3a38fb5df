"""Zenoh security with real sessions: TLS on 127.0.0.1 with a test CA made here by ``openssl``,
user/password authentication and access control (the shipped ``configs/zenoh-tls.json5``: only
the operator may put threats and query commands), the loopback rule on config files, and signed
threat reports and removals authenticated before the inbox: replays, old reports and unsigned
floods on the same key change nothing."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zenoh

from mission_service.adapters.zenoh_bus import (
    ThreatEvent,
    ZenohBus,
    config_from_file,
    publish_threat,
    remove_threat,
    zenoh_config,
)
from mission_service.config import ZenohConfig
from mission_service.core.signed import sign_message
from mission_service.core.threats import Threat, ThreatBook, check_removal, parse_threat
from mission_service.demo import free_port
from mission_service.errors import InputError
from tests.support import wait_for

pytestmark = pytest.mark.timeout(90)

SAMPLE = Path(__file__).resolve().parents[2] / "configs" / "zenoh-tls.json5"
PLACEHOLDER_DIR = "/etc/mission-service/zenoh/"
USERS = {"vehicle": "change-me-vehicle", "operator": "op-secret-1", "observer": "ob-secret-2"}
EXTENT = (0.0, 100.0, 0.0, 100.0)
HMAC_HEX = "5e" * 32
HMAC_KEY = bytes.fromhex(HMAC_HEX)


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


@dataclass(frozen=True)
class Pki:
    folder: Path
    port: int

    def config(
        self, name: str, user: str, password: str, listen: str | None = None, acl: bool = True
    ) -> Path:
        """The shipped sample with this folder, port and user (text substitution only); the
        operator's copy turns access control off, as the sample says."""
        text = SAMPLE.read_text()
        if not acl:
            assert text.count("enabled: true,") == 1
            text = text.replace("enabled: true,", "enabled: false,")
        text = text.replace(PLACEHOLDER_DIR, f"{self.folder}/")
        text = text.replace("tls/127.0.0.1:7448", listen or f"tls/127.0.0.1:{self.port}")
        text = text.replace('user: "vehicle"', f'user: "{user}"')
        text = text.replace('password: "change-me-vehicle"', f'password: "{password}"')
        path = self.folder / f"{name}.json5"
        path.write_text(text)
        return path


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    assert shutil.which("openssl"), "the openssl CLI makes the test CA"
    d = tmp_path_factory.mktemp("pki")
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    _openssl("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
             "-subj", "/CN=test-ca", cwd=d)  # fmt: skip
    _openssl("req", *ec, "-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=localhost",
             cwd=d)  # fmt: skip
    (d / "ext").write_text(
        "subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth,clientAuth\n"
    )
    _openssl("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
             "-CAcreateserial", "-out", "server.pem", "-days", "2", "-extfile", "ext",
             cwd=d)  # fmt: skip
    (d / "users.txt").write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    return Pki(d, free_port(socket.SOCK_STREAM))


def _status() -> dict[str, str]:
    return {"phase": "track"}


@pytest.fixture
def secure_bus(pki: Pki) -> Iterator[ZenohBus]:
    cfg = ZenohConfig(config_file=pki.config("vehicle", "vehicle", USERS["vehicle"]))
    with ZenohBus(cfg, "uav1", _status) as bus:
        yield bus


def _events(bus: ZenohBus, into: list[ThreatEvent]) -> Callable[[], list[str]]:
    def ids() -> list[str]:
        into.extend(bus.drain_threat_events())
        return [e.threat_id for e in into]

    return ids


def _publisher(pki: Pki, user: str, password: str) -> ZenohConfig:
    path = pki.config(f"pub-{user}-{password}", user, password, acl=False)
    return ZenohConfig(config_file=path)


def test_authenticated_operator_threat_arrives_over_tls(pki: Pki, secure_bus: ZenohBus) -> None:
    seen: list[ThreatEvent] = []
    ids = _events(secure_bus, seen)
    assert publish_threat(_publisher(pki, "operator", USERS["operator"]), "t1", 10.0, 20.0, 5.0)
    assert wait_for(lambda: "t1" in ids())
    parsed = parse_threat(
        "t1", seen[-1].payload, received_s=0.0, received_unix_s=time.time(), extent=EXTENT
    )
    assert isinstance(parsed, Threat) and (parsed.x_m, parsed.radius_m) == (10.0, 5.0)


def test_wrong_password_cannot_connect(pki: Pki, secure_bus: ZenohBus) -> None:
    seen: list[ThreatEvent] = []
    ids = _events(secure_bus, seen)
    wrong = _publisher(pki, "operator", "not-the-password")
    assert not publish_threat(wrong, "t2", 10.0, 20.0, match_timeout_s=1.0)  # never matched
    assert publish_threat(_publisher(pki, "operator", USERS["operator"]), "ok2", 1.0, 1.0)
    assert wait_for(lambda: "ok2" in ids())
    assert "t2" not in ids()


def test_authenticated_user_without_the_right_cannot_publish_threats(
    pki: Pki, secure_bus: ZenohBus
) -> None:
    seen: list[ThreatEvent] = []
    ids = _events(secure_bus, seen)
    # the observer authenticates and sees the subscriber, but its PUT is denied on ingress
    assert publish_threat(_publisher(pki, "observer", USERS["observer"]), "t3", 10.0, 20.0)
    assert publish_threat(_publisher(pki, "operator", USERS["operator"]), "ok3", 1.0, 1.0)
    assert wait_for(lambda: "ok3" in ids())
    time.sleep(0.2)  # a margin for a late sample that must not come
    assert "t3" not in ids()


def test_key_outside_the_allowed_expression_does_not_arrive(pki: Pki, secure_bus: ZenohBus) -> None:
    seen: list[ThreatEvent] = []
    ids = _events(secure_bus, seen)
    conf = zenoh.Config.from_file(
        str(pki.config("raw-op", "operator", USERS["operator"], acl=False))
    )
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("connect/endpoints", json.dumps([f"tls/127.0.0.1:{pki.port}"]))
    with zenoh.open(conf) as session:
        assert wait_for(lambda: bool(list(session.info.peers_zid())))
        session.put("fleet/threats/deep/t4", b'{"id": "t4", "x": 1, "y": 1}')  # two chunks
        session.put("fleet/threats/ok4", b'{"id": "ok4", "x": 1, "y": 1}')
        assert wait_for(lambda: "ok4" in ids())
    time.sleep(0.2)
    assert not any("t4" in i for i in ids())


def test_only_the_operator_may_query_a_vehicles_command(pki: Pki) -> None:
    vehicle_conf = config_from_file(pki.config("cmd-vehicle", "vehicle", USERS["vehicle"]))
    asked: list[str] = []

    def answer(query: zenoh.Query) -> None:
        asked.append(str(query.key_expr))
        query.reply(query.key_expr, b'{"accepted": true}')

    with zenoh.open(vehicle_conf) as vehicle:
        vehicle.declare_queryable("fleet/vehicles/uav1/command", answer)
        vehicle.declare_queryable("fleet/vehicles/uav1/status", answer)
        for user, may_command in (("operator", True), ("observer", False)):
            conf = zenoh.Config.from_file(
                str(pki.config(f"cmd-{user}", user, USERS[user], acl=False))
            )
            conf.insert_json5("listen/endpoints", "[]")
            conf.insert_json5("connect/endpoints", json.dumps([f"tls/127.0.0.1:{pki.port}"]))
            with zenoh.open(conf) as session:

                def status_answered(s: zenoh.Session = session) -> bool:  # both may read status
                    return any(r.ok for r in s.get("fleet/vehicles/uav1/status", timeout=1.0))

                assert wait_for(status_answered)
                replies = list(session.get("fleet/vehicles/uav1/command", timeout=1.0))
                assert bool([r for r in replies if r.ok]) == may_command, user
    assert asked.count("fleet/vehicles/uav1/command") == 1  # the observer's never arrived


def test_config_file_listening_beyond_loopback_is_refused(pki: Pki) -> None:
    wide = pki.config("wide", "vehicle", USERS["vehicle"], listen="tls/0.0.0.0:7448")
    with pytest.raises(InputError, match=r"not loopback.*allow_non_loopback"):
        ZenohBus(ZenohConfig(config_file=wide), "uav1", _status)
    ZenohBus(ZenohConfig(config_file=wide), "uav1", _status, allow_non_loopback=True)  # no open
    bare = pki.folder / "bare.json5"
    bare.write_text('{ mode: "peer" }')  # Zenoh's default listens on every interface
    with pytest.raises(InputError, match="not loopback"):
        ZenohBus(ZenohConfig(config_file=bare), "uav1", _status)
    broken = pki.folder / "broken.json5"
    broken.write_text("{ mode: ")
    with pytest.raises(InputError, match=r"broken\.json5: cannot load"):
        ZenohBus(ZenohConfig(config_file=broken), "uav1", _status)


def test_config_file_forces_multicast_scouting_off(pki: Pki) -> None:
    loud = pki.folder / "loud.json5"
    loud.write_text(
        '{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:0"] },'
        " scouting: { multicast: { enabled: true } } }"
    )
    assert json.loads(config_from_file(loud).get_json("scouting/multicast/enabled")) is False


# --- signed threats over a real (plain loopback) bus ----------------------------------------------


class Applier:
    """What the service does with drained events: parse them without a key (the bus has
    authenticated them) and apply them to a threat book."""

    def __init__(self, bus: ZenohBus) -> None:
        self.bus = bus
        self.book = ThreatBook()
        self.events: list[ThreatEvent] = []

    def step(self) -> None:
        for ev in self.bus.drain_threat_events():
            self.events.append(ev)
            if ev.kind == "delete":
                refused = check_removal(ev.threat_id, ev.attachment, received_unix_s=time.time())
                assert refused is None  # without a key every drained DELETE may lift its zone
                self.book.remove(ev.threat_id)
                continue
            parsed = parse_threat(
                ev.threat_id,
                ev.payload,
                received_s=ev.received_s,
                received_unix_s=ev.received_unix_s,
                extent=EXTENT,
            )
            if isinstance(parsed, Threat):
                self.book.apply(parsed)
            else:
                self.book.reject(parsed)

    def zone(self, threat_id: str) -> tuple[float, float, float] | None:
        self.step()
        found = [t for t in self.book.active() if t.id == threat_id]
        return (found[0].x_m, found[0].y_m, found[0].radius_m) if found else None


@dataclass
class SignedBus:
    bus: ZenohBus
    cfg: ZenohConfig
    environ: dict[str, str]
    applier: Applier
    session: zenoh.Session
    """A plain session on the bus: the operator's (with the key) or an attacker's (without)."""

    def put(self, body: dict[str, Any], seq: int, **kw: Any) -> bytes:
        key_expr = f"fleet/threats/{body['id']}"
        fields = {"sender": "op", "seq": seq, "stamp": time.time(), **kw}
        signed = sign_message(body, operation="put", key_expr=key_expr, key=HMAC_KEY, **fields)
        payload = json.dumps(signed).encode()
        self.session.put(key_expr, payload)
        return payload

    def delete(self, threat_id: str, seq: int) -> bytes:
        key_expr = f"fleet/threats/{threat_id}"
        signed = sign_message(
            {}, operation="delete", key_expr=key_expr, key=HMAC_KEY, sender="op", seq=seq,
            stamp=time.time(),
        )  # fmt: skip
        attachment = json.dumps(signed).encode()
        self.session.delete(key_expr, attachment=attachment)
        return attachment

    def rejected(self, reason: str) -> int:
        return self.bus.inbox_stats().rejected.get(reason, 0)


@pytest.fixture
def signed_bus(tmp_path: Path) -> Iterator[SignedBus]:
    port = free_port(socket.SOCK_STREAM)
    environ = {"THREAT_KEY": HMAC_HEX}
    cfg = ZenohConfig(
        listen=(f"tcp/127.0.0.1:{port}",),
        threat_hmac_key_env="THREAT_KEY",
        seq_file=tmp_path / "seq",
        sender="cli-op",
    )
    with (
        ZenohBus(cfg, "uav1", _status, environ=environ) as bus,
        zenoh.open(zenoh_config("peer", (), cfg.listen)) as session,
    ):
        assert wait_for(lambda: bool(list(session.info.peers_zid())))
        yield SignedBus(bus, cfg, environ, Applier(bus), session)


def test_signed_report_and_removal_arrive_unsigned_ones_never_reach_the_inbox(
    signed_bus: SignedBus,
) -> None:
    bus, cfg, environ, applier = (
        signed_bus.bus, signed_bus.cfg, signed_bus.environ, signed_bus.applier
    )  # fmt: skip
    assert bus.authenticates_threats
    assert publish_threat(cfg, "s1", 5.0, 6.0, 7.0, environ=environ)
    plain = ZenohConfig(listen=cfg.listen)  # the same bus, no key: unsigned
    assert publish_threat(plain, "u1", 5.0, 6.0, 7.0)
    assert wait_for(lambda: applier.zone("s1") == (5.0, 6.0, 7.0))
    assert wait_for(lambda: signed_bus.rejected("hmac") == 1)
    assert remove_threat(plain, "s1")  # an unsigned DELETE of a signed zone
    assert wait_for(lambda: signed_bus.rejected("hmac") == 2)
    assert applier.zone("s1") == (5.0, 6.0, 7.0)
    assert remove_threat(cfg, "s1", environ=environ)
    assert wait_for(lambda: applier.zone("s1") is None)
    assert {e.threat_id for e in applier.events} == {"s1"}  # "u1" never reached the inbox
    assert {e.sender for e in applier.events} == {"cli-op"}


def test_a_replayed_delete_and_an_old_put_change_nothing(signed_bus: SignedBus) -> None:
    sb, applier = signed_bus, signed_bus.applier
    first = sb.put({"id": "t1", "x": 10.0, "y": 10.0, "radius_m": 5.0}, seq=1)
    assert wait_for(lambda: applier.zone("t1") == (10.0, 10.0, 5.0))
    sb.put({"id": "t1", "x": 20.0, "y": 20.0, "radius_m": 5.0}, seq=2)  # the zone moves
    assert wait_for(lambda: applier.zone("t1") == (20.0, 20.0, 5.0))
    sb.session.put("fleet/threats/t1", first)  # the old PUT, replayed within its minute
    assert wait_for(lambda: sb.rejected("replay") == 1)
    assert applier.zone("t1") == (20.0, 20.0, 5.0)
    lift = sb.delete("t1", seq=3)
    assert wait_for(lambda: applier.zone("t1") is None)
    sb.put({"id": "t1", "x": 30.0, "y": 30.0, "radius_m": 5.0}, seq=4)  # the operator re-adds it
    assert wait_for(lambda: applier.zone("t1") == (30.0, 30.0, 5.0))
    sb.session.delete("fleet/threats/t1", attachment=lift)  # the recorded DELETE, replayed
    assert wait_for(lambda: sb.rejected("replay") == 2)
    forged = json.loads(lift)
    forged["seq"] = 5  # a fresh seq on the recorded tag
    sb.session.delete("fleet/threats/t1", attachment=json.dumps(forged).encode())
    sb.session.put("fleet/threats/t2", first.replace(b'"t1"', b'"t2"'))  # moved to another key
    assert wait_for(lambda: sb.rejected("hmac") == 2)
    assert applier.zone("t1") == (30.0, 30.0, 5.0) and applier.zone("t2") is None
    sb.put({"id": "t1", "x": 40.0, "y": 40.0, "radius_m": 5.0}, seq=6, stamp=time.time() - 61)
    assert wait_for(lambda: sb.rejected("stale") == 1)
    assert applier.zone("t1") == (30.0, 30.0, 5.0)
    assert [e.kind for e in applier.events] == ["put", "put", "delete", "put"]


def test_unsigned_flood_on_the_key_never_keeps_the_signed_report_out(
    signed_bus: SignedBus,
) -> None:
    sb, applier = signed_bus, signed_bus.applier
    key = "fleet/threats/real"
    fake = json.dumps({"id": "real", "x": 90.0, "y": 90.0, "radius_m": 1.0}).encode()
    stop = threading.Event()
    sent = [0]
    latencies_s: list[float] = []

    def flood() -> None:  # 1,000 unsigned reports a second on the signed report's key
        t0 = time.monotonic()
        while not stop.is_set():
            sb.session.put(key, fake)
            sent[0] += 1
            pause = t0 + sent[0] / 1000.0 - time.monotonic()
            if pause > 0:
                time.sleep(pause)

    flooder = threading.Thread(target=flood, daemon=True)
    flooder.start()
    try:
        for k in range(1, 11):  # a signed report every 0.2 s, each a new position
            x = float(10 * k)
            put_s = time.monotonic()
            sb.put({"id": "real", "x": x, "y": 10.0, "radius_m": 5.0}, seq=k)
            while applier.zone("real") != (x, 10.0, 5.0) and time.monotonic() < put_s + 5.0:
                time.sleep(0.02)  # the service drains once per 50 Hz tick
            latencies_s.append(time.monotonic() - put_s)
            assert applier.zone("real") == (x, 10.0, 5.0)
            time.sleep(max(0.0, put_s + 0.2 - time.monotonic()))
    finally:
        stop.set()
        flooder.join(timeout=5.0)
    print(f"signed reports applied after {max(latencies_s) * 1e3:.1f} ms at most, under "
          f"{sent[0]} unsigned puts on their key")  # fmt: skip
    assert max(latencies_s) < 1.0, latencies_s
    assert sent[0] >= 1500  # the flood did run at its rate for the ~2 s of the test
    assert wait_for(lambda: sb.rejected("hmac") == sent[0])  # each one refused and counted
    assert applier.book.counters().accepted == 10
    assert all(e.sender == "op" for e in applier.events)  # only signed events reached the inbox


def test_unsigned_reports_on_many_keys_never_lock_a_signed_one_out(signed_bus: SignedBus) -> None:
    sb = signed_bus
    for k in range(1500):  # more keys than a sender may hold pending (1,024)
        sb.session.put(f"fleet/threats/junk{k}", b'{"id": "junk", "x": 1, "y": 1}')
    sb.put({"id": "late", "x": 10.0, "y": 10.0, "radius_m": 5.0}, seq=1)
    assert wait_for(lambda: sb.applier.zone("late") == (10.0, 10.0, 5.0))
    assert wait_for(lambda: sb.rejected("hmac") == 1500)
    assert sb.bus.inbox_stats().dropped == 0
    assert {e.threat_id for e in sb.applier.events} == {"late"}


def test_the_cli_signs_with_a_seq_kept_across_runs_and_clock_steps(
    signed_bus: SignedBus, tmp_path: Path
) -> None:
    sb = signed_bus
    now = time.time()
    assert publish_threat(sb.cfg, "c1", 5.0, 5.0, environ=sb.environ, unix_clock=lambda: now)
    assert wait_for(lambda: sb.applier.zone("c1") == (5.0, 5.0, 10.0))
    stepped_back = now - 30.0  # NTP moved the clock back between two runs of the CLI
    assert publish_threat(
        sb.cfg, "c1", 6.0, 5.0, environ=sb.environ, unix_clock=lambda: stepped_back
    )
    assert wait_for(lambda: sb.applier.zone("c1") == (6.0, 5.0, 10.0))
    assert sb.rejected("replay") == 0
    env = {**os.environ, "THREAT_KEY": HMAC_HEX}
    config = tmp_path / "op.toml"
    config.write_text(
        f'[zenoh]\nlisten = ["{sb.cfg.listen[0]}"]\nthreat_hmac_key_env = "THREAT_KEY"\n'
        f'seq_file = "{tmp_path / "seq"}"\nsender = "cli-op"\n'
    )
    for x in ("7", "8"):  # two processes: the second's seq is above the first's
        proc = subprocess.run(
            [sys.executable, "-m", "mission_service", "threat", "add", "c1", x, "5",
             "--config", str(config)],
            capture_output=True, text=True, timeout=60, env=env, check=False,
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr
        assert wait_for(lambda x=x: sb.applier.zone("c1") == (float(x), 5.0, 10.0))
    assert sb.rejected("replay") == 0
    assert int((tmp_path / "seq").read_text()) >= int(now * 1e6) + 3
