"""Zenoh security with real sessions: TLS on 127.0.0.1 with a test CA made here by ``openssl``,
user/password authentication and access control (the shipped ``configs/zenoh-tls.json5``), the
loopback rule on config files, and HMAC-signed threat reports and removals."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from mission_service.adapters.zenoh_bus import (
    ThreatEvent,
    ZenohBus,
    config_from_file,
    publish_threat,
    remove_threat,
)
from mission_service.config import ZenohConfig
from mission_service.core.threats import Rejection, Threat, check_removal, parse_threat
from mission_service.demo import free_port
from mission_service.errors import InputError
from tests.support import wait_for

pytestmark = pytest.mark.timeout(90)

SAMPLE = Path(__file__).resolve().parents[2] / "configs" / "zenoh-tls.json5"
PLACEHOLDER_DIR = "/etc/mission-service/zenoh/"
USERS = {"vehicle": "change-me-vehicle", "operator": "op-secret-1", "observer": "ob-secret-2"}
EXTENT = (0.0, 100.0, 0.0, 100.0)
HMAC_HEX = "5e" * 32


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


# --- HMAC over a real (plain loopback) bus --------------------------------------------------------


@pytest.fixture
def hmac_pair() -> Iterator[tuple[ZenohBus, ZenohConfig, dict[str, str]]]:
    port = free_port(socket.SOCK_STREAM)
    environ = {"THREAT_KEY": HMAC_HEX}
    cfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",), threat_hmac_key_env="THREAT_KEY")
    with ZenohBus(cfg, "uav1", _status, environ=environ) as bus:
        yield bus, cfg, environ


def _parse(bus: ZenohBus, ev: ThreatEvent) -> Threat | Rejection:
    return parse_threat(
        ev.threat_id,
        ev.payload,
        received_s=ev.received_s,
        received_unix_s=ev.received_unix_s,
        extent=EXTENT,
        hmac_key=bus.threat_hmac_key,
    )


def test_signed_report_and_removal_verify_unsigned_ones_do_not(
    hmac_pair: tuple[ZenohBus, ZenohConfig, dict[str, str]],
) -> None:
    bus, cfg, environ = hmac_pair
    assert bus.threat_hmac_key == bytes.fromhex(HMAC_HEX)
    seen: list[ThreatEvent] = []
    ids = _events(bus, seen)
    assert publish_threat(cfg, "s1", 5.0, 6.0, 7.0, environ=environ)
    plain = ZenohConfig(listen=cfg.listen)  # the same bus, no key: unsigned
    assert publish_threat(plain, "u1", 5.0, 6.0, 7.0)
    assert wait_for(lambda: {"s1", "u1"} <= set(ids()))
    by_id = {e.threat_id: e for e in seen}
    signed = _parse(bus, by_id["s1"])
    assert isinstance(signed, Threat) and (signed.x_m, signed.y_m, signed.radius_m) == (5, 6, 7)
    unsigned = _parse(bus, by_id["u1"])
    assert isinstance(unsigned, Rejection) and unsigned.reason == "hmac"
    seen.clear()
    assert remove_threat(cfg, "s1", environ=environ)
    assert remove_threat(plain, "u1")
    assert wait_for(lambda: {"s1", "u1"} <= set(ids()))
    removals = {e.threat_id: e for e in seen}
    assert all(e.kind == "delete" for e in removals.values())
    key = bus.threat_hmac_key
    ok = check_removal("s1", removals["s1"].attachment, received_unix_s=time.time(), hmac_key=key)
    assert ok is None
    refused = check_removal(
        "u1", removals["u1"].attachment, received_unix_s=time.time(), hmac_key=key
    )
    assert refused is not None and refused.reason == "hmac"
