"""Threat report validation and the threat book (core/threats.py), against analytic oracles."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mission_service.core.signed import sign_message
from mission_service.core.threats import (
    MAX_PAYLOAD_BYTES,
    Rejection,
    Threat,
    ThreatBook,
    check_removal,
    disk_touches_rectangle,
    parse_threat,
)

EXTENT = (0.0, 49.0, 0.0, 49.0)
RECV_S = 100.0  # caller's (monotonic) clock
RECV_UNIX_S = 1_700_000_000.0  # the same instant in Unix time


def _parse(key: str, payload: bytes, max_radius_m: float = 100.0) -> Threat | Rejection:
    return parse_threat(
        key,
        payload,
        received_s=RECV_S,
        received_unix_s=RECV_UNIX_S,
        extent=EXTENT,
        max_radius_m=max_radius_m,
    )


def _json(**fields: object) -> bytes:
    return json.dumps(fields).encode()


def _threat(tid: str = "t1", radius_m: float = 5.0, expires_s: float | None = None) -> Threat:
    return Threat(tid, 10.0, 20.0, radius_m, expires_s, RECV_S)


def test_valid_report_is_accepted_with_its_fields_and_default_radius() -> None:
    got = _parse("zone-1.a_b", _json(id="zone-1.a_b", x=12, y=30.5))
    assert got == Threat("zone-1.a_b", 12.0, 30.5, 10.0, None, RECV_S)


@pytest.mark.parametrize(
    ("key", "payload", "reason"),
    [
        ("t", b"{" + b" " * MAX_PAYLOAD_BYTES + b"}", "too_large"),
        ("t", b'{"id": "t", "x": 1, "y": 1, "note": "\xff"}', "not_utf8"),
        ("t", b'{"id": "t", "x": 1,', "not_json"),
        ("t", b"[" * 2000 + b"]" * 2000, "not_json"),
        ("t", b"", "not_json"),
        ("t", b"[1, 2]", "not_object"),
        ("t", b'"t"', "not_object"),
        ("t", b'{"id": "t", "x": 1, "x": 2, "y": 1}', "duplicate_key"),
        ("t", _json(id="t", x=1, y=1, radius=20), "schema"),  # typo of radius_m: unknown field
        ("t", _json(id="t", x=1), "schema"),  # missing y
        ("t", _json(id="t", x="1", y=1), "schema"),  # number as a string
        ("t", _json(id="t", x=True, y=1), "schema"),  # boolean is not a number
        ("t", _json(id=7, x=1, y=1), "schema"),
        ("t", _json(id="t", x=1, y=1, ttl_s=None, stamp=[1]), "schema"),
        ("t", b'{"id": "t", "x": 1' + b"0" * 400 + b', "y": 1}', "schema"),  # int beyond float
        ("", _json(id="", x=1, y=1), "bad_key"),
        ("a" * 65, _json(id="a" * 65, x=1, y=1), "bad_key"),
        ("a b", _json(id="a b", x=1, y=1), "bad_key"),
        ("zone/a", _json(id="zone/a", x=1, y=1), "bad_key"),
        ("t\n", _json(id="t\n", x=1, y=1), "bad_key"),
        ("t", _json(id="u", x=1, y=1), "id_mismatch"),
        ("t", b'{"id": "t", "x": NaN, "y": 1}', "non_finite"),
        ("t", b'{"id": "t", "x": 1, "y": 1e999}', "non_finite"),
        ("t", b'{"id": "t", "x": 1, "y": 1, "ttl_s": Infinity}', "non_finite"),
        ("t", b'{"id": "t", "x": 1, "y": 1, "stamp": -Infinity}', "non_finite"),
        ("t", _json(id="t", x=1, y=1, radius_m=0), "radius"),
        ("t", _json(id="t", x=1, y=1, radius_m=-3), "radius"),
        ("t", _json(id="t", x=1, y=1, radius_m=100.001), "radius"),
        ("t", _json(id="t", x=1, y=1, ttl_s=0), "ttl"),
        ("t", _json(id="t", x=1, y=1, ttl_s=-1), "ttl"),
        ("t", _json(id="t", x=1, y=1, stamp=RECV_UNIX_S - 10, ttl_s=10), "expired"),
        ("t", _json(id="t", x=-20, y=10, radius_m=19.9), "off_terrain"),
        ("t", _json(id="t", x=52, y=53, radius_m=4.99), "off_terrain"),  # corner gap is 5 m
        ("t", _json(id="t", x=1, y=1, vx_m_s=1.0), "schema"),  # half a velocity
        ("t", _json(id="t", x=1, y=1, v_north_m_s=1.0, v_east_m_s=0.0), "schema"),  # wrong frame
        ("t", _json(id="t", x=1, y=1, vx_m_s=1, vy_m_s=0, v_north_m_s=1, v_east_m_s=0), "schema"),
        ("t", _json(id="t", x=1, y=1, vx_m_s="1", vy_m_s=0), "schema"),
        ("t", b'{"id": "t", "x": 1, "y": 1, "vx_m_s": NaN, "vy_m_s": 0}', "non_finite"),
        ("t", _json(id="t", x=1, y=1, vx_m_s=80.0, vy_m_s=60.001), "speed"),
    ],
)
def test_each_rule_rejects_with_its_reason(key: str, payload: bytes, reason: str) -> None:
    got = _parse(key, payload)
    assert isinstance(got, Rejection)
    assert got.reason == reason


def test_signature_fields_are_accepted_and_ignored_without_a_key() -> None:
    signed = _json(id="t", x=1, y=1, sender="op@host", seq=2**53 - 1, hmac="aB" * 32, stamp=1.0)
    assert isinstance(_parse("t", signed), Threat)  # the bus authenticated it (or has no key)


@pytest.mark.parametrize(
    "fields",
    [
        {"sender": "two words"},
        {"sender": ""},
        {"sender": 7},
        {"seq": 0},
        {"seq": 2**53},
        {"seq": 1.5},
        {"seq": "1"},
        {"hmac": "ab"},
        {"hmac": "zz" * 32},
    ],
)
def test_malformed_signature_fields_are_schema_errors(fields: dict[str, object]) -> None:
    got = _parse("t", _json(id="t", x=1, y=1, **fields))
    assert isinstance(got, Rejection) and got.reason == "schema"


def test_a_removal_without_a_key_is_allowed_with_one_it_must_be_signed() -> None:
    kw = {"received_unix_s": RECV_UNIX_S}
    assert check_removal("t", b"", **kw) is None
    key, key_expr = b"k" * 32, "fleet/threats/t"
    signed = sign_message(
        {}, operation="delete", key_expr=key_expr, key=key, sender="op", seq=1, stamp=RECV_UNIX_S
    )
    attachment = json.dumps(signed).encode()
    assert check_removal("t", attachment, hmac_key=key, key_expr=key_expr, **kw) is None
    for bad, reason in (
        (b"", "hmac"),
        (json.dumps({**signed, "extra": 1}).encode(), "schema"),
        (attachment, "hmac"),  # verified against another key below
    ):
        other = "fleet/threats/u" if bad is attachment else key_expr
        got = check_removal("t", bad, hmac_key=key, key_expr=other, **kw)
        assert isinstance(got, Rejection) and got.reason == reason
    put_signed = sign_message(
        {}, operation="put", key_expr=key_expr, key=key, sender="op", seq=2, stamp=RECV_UNIX_S
    )  # a tag for a PUT on the same key is not a removal's
    got = check_removal("t", json.dumps(put_signed).encode(), hmac_key=key, key_expr=key_expr, **kw)
    assert isinstance(got, Rejection) and got.reason == "hmac"


def test_radius_bound_is_inclusive_and_configurable() -> None:
    assert isinstance(_parse("t", _json(id="t", x=1, y=1, radius_m=100)), Threat)
    got = _parse("t", _json(id="t", x=1, y=1, radius_m=30), max_radius_m=20)
    assert isinstance(got, Rejection) and got.reason == "radius"


def test_disk_outside_but_touching_the_corner_is_accepted() -> None:
    # centre (52, 53) is sqrt(3^2 + 4^2) = 5 m from the corner (49, 49)
    assert isinstance(_parse("t", _json(id="t", x=52, y=53, radius_m=5.01)), Threat)


def test_ttl_without_stamp_counts_from_receipt() -> None:
    got = _parse("t", _json(id="t", x=1, y=1, ttl_s=7.5))
    assert isinstance(got, Threat)
    assert got.expires_s == pytest.approx(RECV_S + 7.5)


def test_ttl_with_stamp_counts_from_stamp_on_the_callers_clock() -> None:
    # stamped 2 s before receipt with 10 s to live: 8 s remain after receipt
    got = _parse("t", _json(id="t", x=1, y=1, stamp=RECV_UNIX_S - 2.0, ttl_s=10.0))
    assert isinstance(got, Threat)
    assert got.expires_s == pytest.approx(RECV_S + 8.0)


def test_no_ttl_never_expires_even_with_a_stamp() -> None:
    got = _parse("t", _json(id="t", x=1, y=1, stamp=RECV_UNIX_S - 1e6))
    assert isinstance(got, Threat) and got.expires_s is None


# --- property tests -----------------------------------------------------------------------

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner),
    max_leaves=12,
)
ids = st.text(alphabet="abcXYZ019-_.", min_size=1, max_size=64)


@settings(max_examples=300, deadline=None)
@given(key=st.text(max_size=80), payload=st.binary(max_size=MAX_PAYLOAD_BYTES + 100))
def test_arbitrary_bytes_never_raise(key: str, payload: bytes) -> None:
    assert isinstance(_parse(key, payload), Threat | Rejection)


@settings(max_examples=300, deadline=None)
@given(key=ids, value=json_values, fields=st.dictionaries(st.sampled_from("idxy"), json_values))
def test_arbitrary_json_never_raises(key: str, value: object, fields: dict[str, object]) -> None:
    for doc in (value, fields, {"id": key, "x": 1, "y": 2, **fields}):
        payload = json.dumps(doc).encode()
        assert isinstance(_parse(key, payload), Threat | Rejection)


@settings(max_examples=300, deadline=None)
@given(
    tid=ids,
    x=st.floats(0.0, 49.0),
    y=st.floats(0.0, 49.0),
    radius_m=st.floats(1e-6, 100.0) | st.none(),
    ttl_s=st.floats(1e-3, 1e6) | st.none(),
    stamp_age_s=st.floats(-100.0, 100.0) | st.none(),
)
def test_valid_generated_reports_are_always_accepted(
    tid: str,
    x: float,
    y: float,
    radius_m: float | None,
    ttl_s: float | None,
    stamp_age_s: float | None,
) -> None:
    doc: dict[str, object] = {"id": tid, "x": x, "y": y}
    if radius_m is not None:
        doc["radius_m"] = radius_m
    if ttl_s is not None:
        doc["ttl_s"] = ttl_s
    if stamp_age_s is not None:
        if ttl_s is not None and stamp_age_s >= ttl_s:
            stamp_age_s = ttl_s / 2  # keep it alive at receipt
        doc["stamp"] = RECV_UNIX_S - stamp_age_s
    got = _parse(tid, json.dumps(doc).encode())
    assert isinstance(got, Threat), got
    assert (got.id, got.x_m, got.y_m) == (tid, x, y)
    assert got.radius_m == (10.0 if radius_m is None else radius_m)


def _distance_to_rectangle_by_edges(px: float, py: float, extent: tuple[float, ...]) -> float:
    """Oracle: 0 inside, else the least distance to the four edge segments (projection)."""
    xmin, xmax, ymin, ymax = extent
    if xmin <= px <= xmax and ymin <= py <= ymax:
        return 0.0
    corners = [(xmin, ymin), (xmax, ymin), (xmax, ymax), (xmin, ymax)]
    best = math.inf
    for (ax, ay), (bx, by) in zip(corners, corners[1:] + corners[:1], strict=True):
        ex, ey = bx - ax, by - ay
        s = min(max(((px - ax) * ex + (py - ay) * ey) / (ex * ex + ey * ey), 0.0), 1.0)
        best = min(best, math.hypot(px - (ax + s * ex), py - (ay + s * ey)))
    return best


@settings(max_examples=500, deadline=None)
@given(
    px=st.floats(-200, 200),
    py=st.floats(-200, 200),
    radius_m=st.floats(0.01, 150),
)
def test_disk_touch_matches_edge_distance_oracle(px: float, py: float, radius_m: float) -> None:
    extent = (-10.0, 30.0, 5.0, 25.0)
    d = _distance_to_rectangle_by_edges(px, py, extent)
    if abs(d - radius_m) > 1e-9:
        assert disk_touches_rectangle(px, py, radius_m, extent) == (d < radius_m)


# --- the book -----------------------------------------------------------------------------


def test_new_threat_is_a_change_and_identical_re_report_is_not() -> None:
    book = ThreatBook()
    assert book.apply(_threat(expires_s=110.0)) is True
    assert book.apply(_threat(expires_s=120.0)) is False  # same disk: no replan...
    assert book.active()[0].expires_s == 120.0  # ...but the expiry is refreshed
    assert book.apply(_threat(radius_m=6.0)) is True
    assert book.counters().accepted == 3


def test_expiry_removes_at_and_after_expires_s_only() -> None:
    book = ThreatBook()
    book.apply(_threat("a", expires_s=105.0))
    book.apply(_threat("b", expires_s=110.0))
    book.apply(_threat("c", expires_s=None))
    assert book.expire(104.999) == []
    assert book.expire(105.0) == ["a"]
    assert book.expire(1e9) == ["b"]
    assert [t.id for t in book.active()] == ["c"]
    assert book.counters().expired == 2


def test_remove_lifts_an_active_zone_once() -> None:
    book = ThreatBook()
    book.apply(_threat("a"))
    assert book.remove("a") is True
    assert book.remove("a") is False
    assert book.remove("never") is False
    assert book.active() == ()
    assert book.counters().removed == 1


def test_cap_refuses_new_ids_counts_them_and_keeps_the_old_ones() -> None:
    book = ThreatBook(max_active=3)
    for tid in ("a", "b", "c"):
        assert book.apply(_threat(tid))
    assert book.apply(_threat("d")) is False
    assert [t.id for t in book.active()] == ["a", "b", "c"]
    assert book.apply(_threat("a", radius_m=9.0)) is True  # an active id is still updated
    book.remove("b")
    assert book.apply(_threat("d")) is True
    counters = book.counters()
    assert counters.rejected_count("cap") == 1
    assert counters.accepted == 5


def test_counters_add_up() -> None:
    book = ThreatBook()
    for key, payload in [
        ("a", _json(id="a", x=1, y=1)),
        ("b", b"junk"),
        ("c", _json(id="c", x=1, y=1, radius_m=0)),
        ("d", b"more junk"),
        ("a", _json(id="a", x=1, y=1)),
    ]:
        got = _parse(key, payload)
        if isinstance(got, Threat):
            book.apply(got)
        else:
            book.reject(got)
    c = book.counters()
    assert (c.received, c.accepted) == (5, 2)
    assert c.rejected == (("not_json", 2), ("radius", 1))
    assert c.received == c.accepted + sum(n for _, n in c.rejected)


def test_a_velocity_moves_the_disk_from_its_stamp_or_from_receipt() -> None:
    stamped = _parse("m", _json(id="m", x=10, y=20, vx_m_s=1.5, vy_m_s=-2, stamp=RECV_UNIX_S - 3))
    assert isinstance(stamped, Threat) and stamped.moving
    assert (stamped.vx_m_s, stamped.vy_m_s) == (1.5, -2.0)
    assert stamped.t0_s == pytest.approx(RECV_S - 3.0)  # the stamp on the caller's clock
    unstamped = _parse("m", _json(id="m", x=10, y=20, vx_m_s=1.5, vy_m_s=-2))
    assert isinstance(unstamped, Threat) and unstamped.t0_s == RECV_S
    # the same line reported later from where the disk has got to is the same zone
    later = Threat(
        "m", 10.0 + 1.5 * 4, 20.0 - 2.0 * 4, 10.0, None, RECV_S + 1, 1.5, -2.0, RECV_S + 1
    )
    assert later.same_zone(stamped)
    assert not stamped.same_zone(_parse("m", _json(id="m", x=10, y=20)))  # type: ignore[arg-type]


def test_a_north_east_velocity_is_turned_into_world_components() -> None:
    from pyproj import Geod

    from mission_service.adapters.geodesy import GeoFrame
    from mission_service.types import GeoReference

    frame = GeoFrame(GeoReference(47.0, 11.7))
    lat, lon = (float(v[0]) for v in frame.to_wgs84([30.0], [20.0]))
    got = parse_threat(
        "g",
        _json(id="g", lat=lat, lon=lon, v_north_m_s=3.0, v_east_m_s=4.0),
        received_s=RECV_S,
        received_unix_s=RECV_UNIX_S,
        extent=EXTENT,
        geo=frame,
    )
    assert isinstance(got, Threat)
    # oracle: where pyproj's geodesic puts the disk 1 s later (5 m at azimuth atan2(4, 3))
    lon1, lat1, _ = Geod(ellps="WGS84").fwd(lon, lat, math.degrees(math.atan2(4.0, 3.0)), 5.0)
    x1, y1 = (float(v[0]) for v in frame.to_world([lat1], [lon1]))
    assert got.vx_m_s == pytest.approx(x1 - got.x_m, abs=1e-3)
    assert got.vy_m_s == pytest.approx(y1 - got.y_m, abs=1e-3)
