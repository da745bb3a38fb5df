"""Small helpers shared by the benchmarks: timing statistics, a text table, JSON output, peak RSS.

Import it from a benchmark script run as ``python benchmarks/bench_x.py`` with
``from _common import ...`` (the script's folder is on ``sys.path``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np


@dataclass(frozen=True)
class TimingStats:
    """Statistics of repeated wall-clock samples, in milliseconds."""

    n: int
    median_ms: float
    p95_ms: float
    p99_ms: float
    min_ms: float
    max_ms: float

    def as_dict(self) -> dict[str, float | int]:
        """The fields as a JSON-ready mapping."""
        return asdict(self)


def stats_ms(samples_ms: Sequence[float]) -> TimingStats:
    """Median, p95, p99 (linear interpolation between order statistics), min and max."""
    if not samples_ms:
        raise ValueError("no samples")
    a = np.asarray(samples_ms, dtype=np.float64)
    p50, p95, p99 = (float(v) for v in np.percentile(a, [50.0, 95.0, 99.0]))
    return TimingStats(
        n=int(a.size),
        median_ms=p50,
        p95_ms=p95,
        p99_ms=p99,
        min_ms=float(a.min()),
        max_ms=float(a.max()),
    )


def time_call(fn: Callable[[], object], repeats: int, warmup: int = 1) -> TimingStats:
    """Run ``fn`` ``warmup`` times untimed, then ``repeats`` times under ``perf_counter``."""
    if repeats < 1:
        raise ValueError("repeats must be >= 1")
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t0) * 1e3)
    return stats_ms(samples)


def time_interleaved(
    fns: Mapping[str, Callable[[], object]], repeats: int, warmup: int = 1
) -> dict[str, TimingStats]:
    """Time several calls round-robin (one of each per repeat), so that load drifting on a shared
    machine biases none of them against the others; returns the statistics by name."""
    if repeats < 1:
        raise ValueError("repeats must be >= 1")
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            samples[name].append((time.perf_counter() - t0) * 1e3)
    return {name: stats_ms(v) for name, v in samples.items()}


def _cell(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.4g}" if abs(value) < 1e4 else f"{value:.0f}"
    return str(value)


def format_table(rows: Sequence[Mapping[str, object]], columns: Sequence[str] | None = None) -> str:
    """A plain-text table, one row per mapping; ``columns`` defaults to the first row's keys."""
    if not rows:
        return ""
    cols = list(columns) if columns is not None else list(rows[0])
    cells = [[_cell(r.get(c, "")) for c in cols] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.rjust(w) for c, w in zip(cols, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(v.rjust(w) for v, w in zip(row, widths, strict=True)) for row in cells]
    return "\n".join(lines)


def write_json(out_dir: Path, name: str, payload: Mapping[str, Any]) -> Path:
    """Write ``payload`` to ``out_dir/name.json`` (folders created); returns the path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{name}.json"
    path.write_text(json.dumps(payload, indent=1, sort_keys=False) + "\n", encoding="utf-8")
    return path


def run_measuring_peak_rss(argv: Sequence[str], timeout_s: float = 600.0) -> tuple[str, float]:
    """Run a child process; return its stdout and its own peak RSS in MB (``wait4`` rusage).

    On Linux ``ru_maxrss`` is in KiB and starts from the parent's RSS at spawn time (exec keeps
    the old address space's high-water mark), so call this while the parent is still small. The
    child is killed if it outlives ``timeout_s``.
    """
    proc = subprocess.Popen(list(argv), stdout=subprocess.PIPE, text=True)
    killer = threading.Timer(timeout_s, proc.kill)
    killer.start()
    try:
        assert proc.stdout is not None
        out = proc.stdout.read()
        proc.stdout.close()
        _, status, usage = os.wait4(proc.pid, 0)
    finally:
        killer.cancel()
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} exited with {proc.returncode}")
    return out, usage.ru_maxrss / 1024.0


_PROBE_CODE = r"""
import json, signal, sys, time
rate = float(sys.argv[1]); period = 1.0 / rate; late = []
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
deadline = time.monotonic()
while not stop:
    now = time.monotonic()
    if now < deadline:
        time.sleep(deadline - now)
        continue
    late.append((now - deadline) * 1e6)
    deadline += period
    if now - deadline > period:
        deadline = now + period
late.sort()
n = len(late)
print(json.dumps({"ticks": n, "p99_us": late[int(0.99 * (n - 1))] if n else None,
                  "max_us": late[-1] if n else None}))
"""


class SleepProbe:
    """A baseline for loop jitter: a separate process that only sleeps to deadlines at
    ``rate_hz`` and measures its own lateness, run beside whatever is being measured. On a
    machine that pauses processes (a shared VM), the service cannot beat this number."""

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz = rate_hz
        self.result: dict[str, float | None] = {}
        self._proc: subprocess.Popen[str] | None = None

    def __enter__(self) -> SleepProbe:
        self._proc = subprocess.Popen(
            [sys.executable, "-c", _PROBE_CODE, str(self.rate_hz)],
            stdout=subprocess.PIPE,
            text=True,
        )
        return self

    def __exit__(self, *exc: object) -> None:
        assert self._proc is not None
        self._proc.send_signal(signal.SIGTERM)
        out, _ = self._proc.communicate(timeout=10.0)
        self.result = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
