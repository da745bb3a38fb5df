"""The signed-message scheme (core/signed.py) against independent oracles: RFC 8785's own number
samples (its Appendix B) and test data, the ``jcs`` package (the RFC author's reference
implementation), ``openssl dgst -mac HMAC`` for the documented worked example, and the token
bucket's analytic bound."""

from __future__ import annotations

import json
import math
import struct
import subprocess
from typing import Any

import jcs
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mission_service.core.rate_limit import TokenBucket
from mission_service.core.signed import (
    MAX_SEQ,
    Rejection,
    ReplayGuard,
    Signature,
    canonical_json,
    check_signature,
    decode_object,
    es_number,
    sign_message,
    signing_input,
)

KEY = bytes(range(32))
NOW = 1_700_000_000.25

# RFC 8785 Appendix B: IEEE 754 bit patterns and their JSON text.
RFC8785_NUMBERS = [
    ("0000000000000000", "0"),
    ("8000000000000000", "0"),
    ("0000000000000001", "5e-324"),
    ("8000000000000001", "-5e-324"),
    ("7fefffffffffffff", "1.7976931348623157e+308"),
    ("ffefffffffffffff", "-1.7976931348623157e+308"),
    ("4340000000000000", "9007199254740992"),
    ("c340000000000000", "-9007199254740992"),
    ("4430000000000000", "295147905179352830000"),
    ("44b52d02c7e14af5", "9.999999999999997e+22"),
    ("44b52d02c7e14af6", "1e+23"),
    ("44b52d02c7e14af7", "1.0000000000000001e+23"),
    ("444b1ae4d6e2ef4e", "999999999999999700000"),
    ("444b1ae4d6e2ef4f", "999999999999999900000"),
    ("444b1ae4d6e2ef50", "1e+21"),
    ("3eb0c6f7a0b5ed8c", "9.999999999999997e-7"),
    ("3eb0c6f7a0b5ed8d", "0.000001"),
    ("41b3de4355555553", "333333333.3333332"),
    ("41b3de4355555554", "333333333.33333325"),
    ("41b3de4355555555", "333333333.3333333"),
    ("41b3de4355555556", "333333333.3333334"),
    ("41b3de4355555557", "333333333.33333343"),
    ("becbf647612f3696", "-0.0000033333333333333333"),
    ("43143ff3c1cb0959", "1424953923781206.2"),
]


@pytest.mark.parametrize(("bits", "text"), RFC8785_NUMBERS)
def test_numbers_are_written_as_rfc_8785_appendix_b(bits: str, text: str) -> None:
    assert es_number(struct.unpack(">d", bytes.fromhex(bits))[0]) == text


def test_rfc_8785_sample_objects() -> None:
    # the "values" and "weird" test data of the reference implementation (cyberphone)
    values = (
        '{"numbers": [1E30, 4.50, 333333333.33333329, 2e-3, 0.000000000000000000000000001],'
        ' "escaping": "\\u20ac$\\u000F\\u000aA\'\\u0042\\u0022\\u005c\\\\\\"\\/",'
        ' "literals": [null, true, false]}'
    )
    assert canonical_json(json.loads(values)) == (
        '{"escaping":"€$\\u000f\\nA\'B\\"\\\\\\\\\\"/","literals":[null,true,false],'
        '"numbers":[1e+30,4.5,333333333.3333333,0.002,1e-27]}'
    )
    weird = (
        '{"\\u20ac": "Euro Sign", "1": "One", "\\u0080": "Control\\u007f",'
        ' "\\ud83d\\ude02": "Smiley", "\\u00f6": "Latin Small Letter O With Diaeresis",'
        ' "\\ufb33": "Hebrew Letter Dalet With Dagesh", "</script>": "Browser Challenge"}'
    )
    assert canonical_json(json.loads(weird)) == (
        '{"1":"One","</script>":"Browser Challenge","\u0080":"Control\u007f",'
        '"ö":"Latin Small Letter O With Diaeresis","€":"Euro Sign","😂":"Smiley",'
        '"\ufb33":"Hebrew Letter Dalet With Dagesh"}'
    )  # the smiley (UTF-16 d83d) sorts before U+FB33: code units, not code points


json_leaves = (
    st.none()
    | st.booleans()
    | st.integers(-MAX_SEQ, MAX_SEQ)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(st.characters(exclude_categories=["Cs"]), max_size=12)
)
json_values = st.recursive(
    json_leaves,
    lambda kids: (
        st.lists(kids, max_size=4)
        | st.dictionaries(st.text(st.characters(exclude_categories=["Cs"]), max_size=6), kids)
    ),
    max_leaves=20,
)


@given(json_values)
@settings(max_examples=400)
def test_canonical_json_agrees_with_the_reference_implementation(value: Any) -> None:
    assert canonical_json(value).encode("utf-8") == jcs.canonicalize(value)


@given(st.floats(allow_nan=False, allow_infinity=False))
def test_every_number_reads_back_as_the_same_double(value: float) -> None:
    assert float(es_number(value)) == value


@pytest.mark.parametrize(
    "value",
    [math.nan, math.inf, -math.inf, 2**53, -(2**53), "\ud800", {"\udc00": 1}, {1: 2}, b"x"],
)
def test_what_cannot_be_signed_is_a_value_error(value: Any) -> None:
    with pytest.raises(ValueError):
        canonical_json(value)


def test_worked_example_is_reproduced_by_openssl() -> None:
    """The README's example, byte for byte; openssl computes the tag independently."""
    body = {"id": "t1", "x": 120.5, "y": -40, "radius_m": 15, "ttl_s": 600}
    signed = sign_message(
        body,
        operation="put",
        key_expr="fleet/threats/t1",
        key=KEY,
        sender="operator",
        seq=1700000000250000,
        stamp=NOW,
    )
    documented = (
        b"mission-service/hmac-v1\nput\nfleet/threats/t1\n"
        b'{"id":"t1","radius_m":15,"sender":"operator","seq":1700000000250000,'
        b'"stamp":1700000000.25,"ttl_s":600,"x":120.5,"y":-40}'
    )
    assert signing_input("put", "fleet/threats/t1", signed) == documented
    proc = subprocess.run(
        ["openssl", "dgst", "-sha256", "-mac", "HMAC", "-macopt", f"hexkey:{KEY.hex()}"],
        input=documented,
        capture_output=True,
        check=True,
        timeout=30,
    )
    assert proc.stdout.decode().split("= ")[-1].strip() == signed["hmac"]
    assert signed["hmac"] == "5cd72907e530f051b478d724df9009a0b32fadc6003fc93b3efa234b3d1bb38a"


def _check(message: dict[str, Any], **kw: Any) -> Signature | Rejection:
    args: dict[str, Any] = {
        "operation": "put",
        "key_expr": "fleet/threats/t1",
        "key": KEY,
        "received_unix_s": NOW,
    }
    return check_signature(message, **{**args, **kw})


def _signed(**kw: Any) -> dict[str, Any]:
    fields: dict[str, Any] = {"sender": "op", "seq": 7, "stamp": NOW, **kw}
    return sign_message(
        {"id": "t1", "x": 1.0, "y": 2.0},
        operation="put",
        key_expr="fleet/threats/t1",
        key=KEY,
        **fields,
    )


def test_a_signature_binds_the_operation_the_key_expression_and_the_key() -> None:
    message = _signed()
    assert _check(message) == Signature("op", 7, NOW)
    for changed in (
        {"operation": "delete"},
        {"operation": "get"},
        {"key_expr": "fleet/threats/t2"},
        {"key_expr": "fleet2/threats/t1"},
        {"key": bytes(32)},
    ):
        got = _check(message, **changed)
        assert isinstance(got, Rejection) and got.reason == "hmac", changed
    upper = {**message, "hmac": message["hmac"].upper()}
    assert isinstance(_check(upper), Signature)  # hex digits in either case


def test_member_order_and_spacing_are_not_signed_but_values_are() -> None:
    message = _signed()
    reordered = json.loads(json.dumps(dict(reversed(list(message.items()))), indent=3))
    assert isinstance(_check(reordered), Signature)
    for name, value in (("x", 1.0000000000000002), ("y", "2"), ("extra", None)):
        got = _check({**message, name: value})
        assert isinstance(got, Rejection) and got.reason == "hmac", name


def test_the_stamp_window_is_60_s_either_way() -> None:
    for skew_s, ok in ((59.9, True), (-59.9, True), (60.1, False), (-60.1, False)):
        got = _check(_signed(stamp=NOW - skew_s))
        assert isinstance(got, Signature) == ok, skew_s
        assert ok or (isinstance(got, Rejection) and got.reason == "stale")


def test_sign_message_refuses_malformed_senders_and_seqs() -> None:
    for fields in ({"sender": ""}, {"sender": "a" * 65}, {"seq": 0}, {"seq": MAX_SEQ + 1}):
        with pytest.raises(ValueError):
            _signed(**fields)


def test_the_replay_guard_wants_a_rising_seq_per_sender_and_caps_senders() -> None:
    guard = ReplayGuard(max_senders=2)
    assert guard.admit(Signature("a", 5, NOW)) is None
    assert guard.admit(Signature("b", 1, NOW)) is None  # seqs are per sender
    for seq in (5, 4):
        got = guard.admit(Signature("a", seq, NOW))
        assert isinstance(got, Rejection) and got.reason == "replay"
    assert guard.admit(Signature("a", 6, NOW)) is None
    full = guard.admit(Signature("c", 1, NOW))
    assert isinstance(full, Rejection) and full.reason == "senders"
    assert (guard.last_seq("a"), guard.last_seq("b"), guard.last_seq("c")) == (6, 1, None)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"x" * 101, "too_large"),
        (b'{"a": "\xff"}', "not_utf8"),
        (b"[" * 5000 + b"]" * 5000, "not_json"),
        (b"[1]", "not_object"),
        (b'{"a": 1, "a": 2}', "duplicate_key"),
    ],
)
def test_decode_object_rejects_without_raising(payload: bytes, reason: str) -> None:
    got = decode_object(payload, max_bytes=100 if reason != "not_json" else 20_000)
    assert isinstance(got, Rejection) and got.reason == reason


def test_decode_object_refuses_integers_of_too_many_digits() -> None:
    got = decode_object(b'{"a": 1' + b"0" * 5000 + b"}", max_bytes=10_000)
    assert isinstance(got, Rejection) and got.reason == "not_json"


@given(
    st.floats(0.5, 100.0),
    st.integers(1, 20),
    st.lists(st.floats(0.0, 0.5), min_size=1, max_size=200),
)
def test_token_bucket_allows_at_most_burst_plus_rate_times_t(
    rate_per_s: float, burst: int, gaps_s: list[float]
) -> None:
    bucket = TokenBucket(rate_per_s, burst)
    times = [sum(gaps_s[: k + 1]) for k in range(len(gaps_s))]
    allowed = [t for t in times if bucket.take(t)]
    for i, start in enumerate(allowed):  # every window from one allowed event to another
        for j in range(i, len(allowed)):
            assert j - i + 1 <= burst + rate_per_s * (allowed[j] - start) + 1e-9
    assert allowed[: min(burst, len(times))] == times[: min(burst, len(times))]


def test_token_bucket_refills_at_its_rate() -> None:
    bucket = TokenBucket(rate_per_s=10.0, burst=2)
    assert [bucket.take(0.0) for _ in range(3)] == [True, True, False]
    assert not bucket.take(0.05)  # half a token
    assert bucket.take(0.1)
    assert [bucket.take(10.0) for _ in range(3)] == [True, True, False]  # full, not more
