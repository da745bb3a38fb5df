"""What the endpoint's byte-stream parser costs, and what it saves (TCP, serial).

Per second of telemetry (50 LOCAL_POSITION_NED + 50 ATTITUDE_QUATERNION + 1 HEARTBEAT, MAVLink
2, unsigned), timed round-robin (``time_interleaved``):

* ``datagram_us``: the baseline, pymavlink's ``parse_buffer`` on each frame as its own datagram
  (the UDP path, as before);
* ``stream_plain_us``: pymavlink's ``parse_buffer`` on the same bytes in 4096-byte reads (what
  mavutil's TCP and serial files do, a frame may span reads);
* ``stream_resync_us``: :func:`mission_service.adapters.mavlink_link.parse_stream` on the same
  reads (a frame-sized BAD_DATA is parsed again from its second byte).

And the frames parsed from that second of telemetry with a stray MAVLink 1 magic byte (0xFE, as
line noise may make) before every 20th frame: pymavlink's rule (that of the MAVLink C library)
drops the up to 261 bytes each false start swallows; the resync keeps them.

Usage: ``python benchmarks/bench_mavlink_link.py [--out DIR] [--repeats 300]``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from _common import format_table, time_interleaved, write_json
from pymavlink.dialects.v20 import common as mavlink2

from mission_service.adapters.mavlink_link import parse_stream

READ_BYTES = 4096


def _frames() -> list[bytes]:
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    out: list[bytes] = []
    for k in range(50):
        t_ms = 20 * k
        out.append(
            bytes(mav.local_position_ned_encode(t_ms, 1.0, 2.0, -3.0, 0.1, 0.2, 0.3).pack(mav))
        )
        out.append(
            bytes(mav.attitude_quaternion_encode(t_ms, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3).pack(mav))
        )
    out.append(bytes(mav.heartbeat_encode(2, 12, 129, 0, 4).pack(mav)))
    return out


def _parser() -> Any:
    rx = mavlink2.MAVLink(None)
    rx.robust_parsing = True
    return rx


def _reads(stream: bytes) -> list[bytes]:
    return [stream[i : i + READ_BYTES] for i in range(0, len(stream), READ_BYTES)]


def _good(msgs: list[Any]) -> int:
    return sum(1 for m in msgs if m.get_type() != "BAD_DATA")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/bench")
    parser.add_argument("--repeats", type=int, default=300)
    args = parser.parse_args(argv)

    frames = _frames()
    reads = _reads(b"".join(frames))

    def datagrams() -> None:
        rx = _parser()
        for frame in frames:
            rx.parse_buffer(frame)

    def stream_plain() -> None:
        rx = _parser()
        for chunk in reads:
            rx.parse_buffer(chunk)

    def stream_resync() -> None:
        rx = _parser()
        for chunk in reads:
            parse_stream(rx, chunk)

    timings = time_interleaved(
        {
            "datagram_us": datagrams,
            "stream_plain_us": stream_plain,
            "stream_resync_us": stream_resync,
        },
        repeats=args.repeats,
    )
    base = timings["datagram_us"].median_ms
    rows = [
        {
            "case": name,
            "median_us_per_s_of_telemetry": t.median_ms * 1e3,
            "us_per_frame": t.median_ms * 1e3 / len(frames),
            "x_datagram": t.median_ms / base,
        }
        for name, t in timings.items()
    ]
    noisy = b"".join((b"\xfe" if k % 20 == 19 else b"") + f for k, f in enumerate(frames))
    plain_rx, resync_rx = _parser(), _parser()
    plain = sum(_good(plain_rx.parse_buffer(c) or []) for c in _reads(noisy))
    resync = sum(_good(parse_stream(resync_rx, c)) for c in _reads(noisy))
    print(format_table(rows))
    print(
        f"frames parsed from {len(frames)} with {len(frames) // 20} stray magic bytes: "
        f"pymavlink {plain}, resync {resync}"
    )
    write_json(
        Path(args.out),
        "bench_mavlink_link",
        {
            "repeats": args.repeats,
            "frames_per_s": len(frames),
            "cases": rows,
            "noisy_frames_sent": len(frames),
            "noisy_frames_parsed_pymavlink": plain,
            "noisy_frames_parsed_resync": resync,
        },
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
