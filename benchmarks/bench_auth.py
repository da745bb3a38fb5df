"""What authenticating a threat message costs on Zenoh's callback thread (issue 15).

Per message, timed round-robin (``time_interleaved``) on a 200-byte report:

* ``copy_us``: the baseline, what the callback did before it authenticated: ``bytes`` copies of
  the payload and attachment and a ``ThreatEvent`` pushed into a ``ThreatInbox``;
* ``old_hmac_us``: the previous scheme's check as it was written, ``json.loads`` then
  ``HMAC-SHA256`` over ``json.dumps(sort_keys=True, separators=(",", ":"))`` and a constant-time
  compare (run in the service's drain, after coalescing);
* ``unsigned_us``: :meth:`Authenticator.check` of an unsigned report (the flood's case: decoded,
  refused for its missing ``hmac`` before any canonicalisation);
* ``forged_us``: a report with a well-formed but wrong tag (RFC 8785 canonical form + HMAC);
* ``valid_us``: a signed report with a new ``seq`` (the above, then the replay memory).

The headline is ``flood_msgs_per_s = 1e6 / forged_us`` (median): the rate of forged reports one
callback thread can refuse, against the 1,000 a second of the issue's flood.

Usage: ``python benchmarks/bench_auth.py [--out DIR] [--repeats 20000]``.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import json
import sys
from itertools import count
from pathlib import Path

from _common import format_table, time_interleaved, write_json

from mission_service.adapters.message_auth import Authenticator
from mission_service.adapters.zenoh_bus import ThreatEvent, ThreatInbox
from mission_service.core.signed import sign_message

KEY = bytes(range(32))
KEY_EXPR = "fleet/threats/radar-7"
NOW = 1_700_000_000.0
REPORT = {"id": "radar-7", "x": 123.25, "y": -42.5, "radius_m": 15.0, "ttl_s": 600.0}


def _old_check(payload: bytes) -> bool:
    obj = json.loads(payload)
    tag = obj.pop("hmac", "")
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    expected = hmac.new(KEY, text.encode("ascii"), hashlib.sha256).hexdigest()
    return hmac.compare_digest(expected, str(tag))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/bench")
    parser.add_argument("--repeats", type=int, default=20_000)
    args = parser.parse_args(argv)

    auth = Authenticator(KEY)
    inbox: ThreatInbox[ThreatEvent] = ThreatInbox()
    seqs = count(1)
    signed = sign_message(
        REPORT, operation="put", key_expr=KEY_EXPR, key=KEY, sender="op", seq=1, stamp=NOW
    )
    forged = json.dumps({**signed, "hmac": "0" * 64}).encode()
    unsigned = json.dumps(REPORT).encode()
    valid = [
        json.dumps(
            sign_message(
                REPORT, operation="put", key_expr=KEY_EXPR, key=KEY, sender="op", seq=k, stamp=NOW
            )
        ).encode()
        for k in range(1, args.repeats + 3)
    ]

    def copy() -> None:  # one key: every push after the first coalesces, memory stays flat
        inbox.push(ThreatEvent(KEY_EXPR, "radar-7", "put", bytes(unsigned), 0.0, NOW, b""))

    timings = time_interleaved(
        {
            "copy_us": copy,
            "old_hmac_us": lambda: _old_check(forged),
            "unsigned_us": lambda: auth.check("put", KEY_EXPR, unsigned, NOW),
            "forged_us": lambda: auth.check("put", KEY_EXPR, forged, NOW),
            "valid_us": lambda: auth.check("put", KEY_EXPR, valid[next(seqs)], NOW),
        },
        repeats=args.repeats,
    )
    rows = [
        {
            "case": name,
            "median_us": t.median_ms * 1e3,
            "p99_us": t.p99_ms * 1e3,
            "x_copy": t.median_ms / timings["copy_us"].median_ms,
            "x_old_hmac": t.median_ms / timings["old_hmac_us"].median_ms,
        }
        for name, t in timings.items()
    ]
    flood = 1e6 / (timings["forged_us"].median_ms * 1e3)
    print(format_table(rows))
    print(f"forged reports refused per second on one callback thread: {flood:.0f} (goal >= 1000)")
    write_json(
        Path(args.out),
        "bench_auth",
        {
            "repeats": args.repeats,
            "cases": rows,
            "flood_msgs_per_s": flood,
            "goal_flood_msgs_per_s": 1000.0,
            "met": flood >= 1000.0,
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
