"""Bad threat reports: property tests (hypothesis), a 10,000-payload fuzz run through
``parse_threat`` and a ThreatBook, signed reports (core.signed), and floods through a real Zenoh
bus: unsigned reports on other keys, and unsigned reports on the very key of a signed one."""

from __future__ import annotations

import json
import math
import socket
import threading
import time
from typing import Any

import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from mission_service.adapters.zenoh_bus import ZenohBus, zenoh_config
from mission_service.config import ZenohConfig
from mission_service.core.signed import sign_message
from mission_service.core.threats import Rejection, Threat, ThreatBook, parse_threat
from mission_service.demo import free_port

EXTENT = (0.0, 490.0, 0.0, 490.0)
KEY = b"k" * 32
NOW_UNIX = 1_700_000_000.0


def _parse(tid: str, payload: bytes, hmac_key: bytes | None = None) -> Threat | Rejection:
    return parse_threat(
        tid,
        payload,
        received_s=5.0,
        received_unix_s=NOW_UNIX,
        extent=EXTENT,
        max_radius_m=100.0,
        hmac_key=hmac_key,
        key_expr=f"fleet/threats/{tid}",
    )


def _sign(body: dict[str, Any], tid: str = "t1", seq: int = 1, **kw: Any) -> dict[str, Any]:
    fields = {"sender": "op", "seq": seq, "stamp": NOW_UNIX, **kw}
    key_expr = fields.pop("key_expr", f"fleet/threats/{tid}")
    key = fields.pop("key", KEY)
    return sign_message(body, operation="put", key_expr=key_expr, key=key, **fields)


def _distance_to_extent(x: float, y: float) -> float:
    """The oracle: per-axis overshoot of the rectangle, then Pythagoras."""
    xmin, xmax, ymin, ymax = EXTENT
    return math.hypot(max(xmin - x, 0.0, x - xmax), max(ymin - y, 0.0, y - ymax))


def _check_invariants(tid: str, result: Threat | Rejection) -> None:
    if isinstance(result, Rejection):
        assert result.reason
        return
    assert result.id == tid
    assert all(math.isfinite(v) for v in (result.x_m, result.y_m, result.radius_m))
    assert 0.0 < result.radius_m <= 100.0
    assert _distance_to_extent(result.x_m, result.y_m) <= result.radius_m
    assert result.expires_s is None or result.expires_s > 5.0


json_values = st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=20),
    lambda kids: (
        st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=8), kids, max_size=4)
    ),
    max_leaves=12,
)
numbers = st.floats(allow_nan=True, allow_infinity=True) | st.integers(-(10**30), 10**30)
fields = st.fixed_dictionaries(
    {"id": st.just("t1") | st.text(max_size=70)},
    optional={
        "x": numbers | json_values,
        "y": numbers | json_values,
        "radius_m": numbers | json_values,
        "stamp": numbers,
        "ttl_s": numbers,
        "extra": json_values,
    },
)


@given(st.binary(max_size=600), st.text(max_size=80))
def test_any_bytes_under_any_key_never_raise(payload: bytes, tid: str) -> None:
    _check_invariants(tid, _parse(tid, payload))


@given(json_values)
def test_any_json_value_never_raises(value: Any) -> None:
    _check_invariants("t1", _parse("t1", json.dumps(value).encode()))


@given(fields)
def test_reports_of_random_types_and_values_obey_the_rules(report: dict[str, Any]) -> None:
    payload = json.dumps(report).encode()  # NaN and Infinity go out as such: must be rejected
    _check_invariants("t1", _parse("t1", payload))


@given(
    st.floats(-1e3, 1e3),
    st.floats(-1e3, 1e3),
    st.floats(0.01, 100.0),
    st.permutations(["id", "x", "y", "radius_m", "stamp", "sender", "seq"]),
)
@settings(max_examples=200)
def test_signed_reports_verify_in_any_key_order_and_spacing(
    x: float, y: float, r: float, order: list[str]
) -> None:
    signed = _sign({"id": "t1", "x": x, "y": y, "radius_m": r})
    shuffled = {k: signed[k] for k in [*order, "hmac"]}
    payload = json.dumps(shuffled, indent=2).encode()  # spacing and order are not signed
    result = _parse("t1", payload, KEY)
    expected_ok = _distance_to_extent(x, y) <= r
    assert isinstance(result, Threat) == expected_ok
    if not expected_ok:
        assert isinstance(result, Rejection) and result.reason == "off_terrain"


@given(
    st.sampled_from(["x", "y", "radius_m", "stamp", "id", "seq", "sender"]), st.floats(0.001, 5.0)
)
def test_any_tampered_field_fails_the_hmac(field: str, delta: float) -> None:
    signed = _sign({"id": "t1", "x": 10.0, "y": 10.0, "radius_m": 5.0})
    if field in ("id", "sender"):
        signed[field] += "2"
    elif field == "seq":
        signed[field] += 1
    else:
        signed[field] += delta
    result = _parse(str(signed["id"]), json.dumps(signed).encode(), KEY)
    assert isinstance(result, Rejection) and result.reason == "hmac"


@pytest.mark.parametrize(
    "key_expr", ["fleet/threats/t2", "other/threats/t1", "fleet/threats/t1/x", "fleet/threats"]
)
def test_a_report_signed_for_another_key_fails_the_hmac(key_expr: str) -> None:
    signed = _sign({"id": "t1", "x": 10.0, "y": 10.0}, key_expr=key_expr)
    result = _parse("t1", json.dumps(signed).encode(), KEY)
    assert isinstance(result, Rejection) and result.reason == "hmac"


@pytest.mark.parametrize(
    ("mutate", "reason"),
    [
        (lambda r: r.pop("hmac"), "hmac"),
        (lambda r: r.update(hmac="zz" * 32), "hmac"),
        (lambda r: r.update(hmac=r["hmac"][:-2]), "hmac"),
        (lambda r: r.update(hmac=17), "hmac"),
        (lambda r: r.pop("sender"), "hmac"),
        (lambda r: r.pop("seq"), "hmac"),
        (lambda r: r.update(seq=1.0), "hmac"),
        (lambda r: r.update(seq=True), "hmac"),
        (lambda r: r.update(seq=0), "hmac"),
        (lambda r: r.update(seq=2**53), "hmac"),
        (lambda r: r.update(sender="a b"), "hmac"),
        (lambda r: r.update(stamp="1700000000"), "hmac"),
    ],
)
def test_missing_or_malformed_signature_fields_are_rejected(mutate: Any, reason: str) -> None:
    signed = _sign({"id": "t1", "x": 10.0, "y": 10.0})
    mutate(signed)
    result = _parse("t1", json.dumps(signed).encode(), KEY)
    assert isinstance(result, Rejection) and result.reason == reason


def test_wrong_key_unsigned_and_stale_reports_are_rejected() -> None:
    body = {"id": "t1", "x": 10.0, "y": 10.0, "stamp": NOW_UNIX}
    cases = [
        (_sign(body, key=b"w" * 32), "hmac"),
        (body, "hmac"),
        (_sign(body, stamp=NOW_UNIX - 61.0), "stale"),
        (_sign(body, stamp=NOW_UNIX + 61.0), "stale"),
    ]
    for report, reason in cases:
        result = _parse("t1", json.dumps(report).encode(), KEY)
        assert isinstance(result, Rejection) and result.reason == reason, report
    fresh = _parse("t1", json.dumps(_sign(body, stamp=NOW_UNIX - 59.0)).encode(), KEY)
    assert isinstance(fresh, Threat)
    ignored = _parse("t1", json.dumps(_sign(body)).encode())  # no key: the fields are ignored
    assert isinstance(ignored, Threat)


def test_checking_a_signature_needs_the_key_expression() -> None:
    payload = json.dumps(_sign({"id": "t1", "x": 10.0, "y": 10.0})).encode()
    with pytest.raises(ValueError, match="key expression"):
        parse_threat("t1", payload, received_s=0.0, received_unix_s=NOW_UNIX, extent=EXTENT,
                     hmac_key=KEY)  # fmt: skip


# --- the fuzz run -------------------------------------------------------------------------------


def _fuzz_payload(rng: np.random.Generator, i: int) -> tuple[str, bytes, bool]:
    """(key id, payload, known valid) for case ``i``: a mix of garbage and extreme values."""
    tid = f"f{i % 300}"
    kind = i % 10
    if kind == 0:
        return tid, rng.integers(0, 256, int(rng.integers(0, 400)), dtype=np.uint8).tobytes(), False
    if kind == 1:
        wrong: Any = rng.choice(np.array(['"1"', "null", "[]", "{}", "true"], dtype=object))
        return tid, f'{{"id": "{tid}", "x": {wrong}, "y": 1}}'.encode(), False
    if kind == 2:
        bad = rng.choice(np.array(["NaN", "Infinity", "-Infinity", "1e999"], dtype=object))
        return tid, f'{{"id": "{tid}", "x": 1, "y": {bad}}}'.encode(), False
    if kind == 3:
        r = float(rng.choice([-5.0, 0.0, 100.001, 1e12, -1e300]))
        return tid, json.dumps({"id": tid, "x": 1.0, "y": 1.0, "radius_m": r}).encode(), False
    if kind == 4:
        far = float(rng.choice([1e6, -1e9, 1e300, -1e308]))
        return tid, json.dumps({"id": tid, "x": far, "y": far, "radius_m": 50.0}).encode(), False
    if kind == 5:
        long_id = "a" * int(rng.integers(65, 5000))
        return long_id, json.dumps({"id": long_id, "x": 1.0, "y": 1.0}).encode(), False
    if kind == 6:
        return tid, b'{"id": "' + tid.encode() + b'", "x": 1, "x": 2, "y": 3}', False
    if kind == 7:
        return tid, b"[" * 5000 + b"]" * 5000, False
    tid = f"v{i}"  # every valid report a new id: they press on the cap
    x, y = (float(v) for v in rng.uniform(0.0, 490.0, 2))
    r = float(rng.uniform(0.5, 100.0))
    return tid, json.dumps({"id": tid, "x": x, "y": y, "radius_m": r}).encode(), True


def test_ten_thousand_fuzzed_payloads_crash_nothing_and_bound_memory() -> None:
    rng = np.random.default_rng(2024)
    book = ThreatBook(max_active=64)
    valid_ids: set[str] = set()
    for i in range(10_000):
        tid, payload, valid = _fuzz_payload(rng, i)
        result = _parse(tid, payload)
        _check_invariants(tid, result)
        assert isinstance(result, Threat) == valid, (i, payload[:80])
        if isinstance(result, Threat):
            book.apply(result)
            valid_ids.add(tid)
        else:
            book.reject(result)
    c = book.counters()
    assert c.received == 10_000 == c.accepted + sum(n for _, n in c.rejected)
    assert len(book.active()) == 64 < len(valid_ids)  # the cap holds the memory bound
    assert c.rejected_count("cap") > 0
    assert {"not_utf8", "schema", "non_finite", "radius", "off_terrain", "bad_key"} <= {
        reason for reason, _ in c.rejected
    }


# --- through a real Zenoh bus -------------------------------------------------------------------


@pytest.mark.timeout(60)
def test_flood_through_zenoh_never_delays_a_valid_report_by_100_ms() -> None:
    port = free_port(socket.SOCK_STREAM)
    cfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",), prefix="fuzz")
    book = ThreatBook()
    latencies_s: list[float] = []
    sent_at: dict[str, float] = {}
    stop = threading.Event()

    with ZenohBus(cfg, "uav1", dict, clock=time.monotonic) as bus:

        def service_loop() -> None:  # what the service does every control tick
            while not stop.is_set():
                for ev in bus.drain_threat_events():
                    result = _parse(ev.threat_id, ev.payload)
                    if isinstance(result, Threat):
                        book.apply(result)
                        if result.id in sent_at:
                            latencies_s.append(ev.received_s - sent_at[result.id])
                    else:
                        book.reject(result)
                stop.wait(0.01)

        worker = threading.Thread(target=service_loop, name="drain", daemon=True)
        worker.start()
        conf = zenoh_config("peer", ["tcp/127.0.0.1:0"], [f"tcp/127.0.0.1:{port}"])
        rng = np.random.default_rng(7)
        try:
            with zenoh.open(conf) as session:
                pubs = [session.declare_publisher(f"fuzz/threats/flood{k}") for k in range(5)]
                valid = session.declare_publisher("fuzz/threats/real")
                deadline = time.monotonic() + 5.0
                status: Any = valid.matching_status  # the stub says bool: a MatchingStatus
                while not bool(status.matching):
                    assert time.monotonic() < deadline, "no subscriber"
                    time.sleep(0.01)
                    status = valid.matching_status
                t0 = time.monotonic()
                for i in range(2000):  # 1,000 reports per second for 2 s
                    _, payload, _ = _fuzz_payload(rng, i)
                    pubs[i % 5].put(payload)
                    if i % 200 == 100:
                        report_id = f"real{i}"
                        sent_at[report_id] = time.monotonic()
                        body = {"id": report_id, "x": 10.0, "y": 10.0, "radius_m": 5.0}
                        session.put(f"fuzz/threats/{report_id}", json.dumps(body).encode())
                    lag = t0 + (i + 1) / 1000.0 - time.monotonic()
                    if lag > 0:
                        time.sleep(lag)
                deadline = time.monotonic() + 2.0
                while len(latencies_s) < len(sent_at) and time.monotonic() < deadline:
                    time.sleep(0.01)
        finally:
            stop.set()
            worker.join(timeout=2.0)
        assert not worker.is_alive()
    assert len(latencies_s) == len(sent_at) == 10
    assert max(latencies_s) < 0.100, latencies_s
    assert {t.id for t in book.active()} >= set(sent_at)
    assert book.counters().received > 10
