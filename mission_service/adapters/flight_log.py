"""The flight log (CSV with a header row, world frame) and the summary JSON, on disk.

:class:`FlightRecorder` is the one writer of ``run``, ``simulate`` and the lock-step tests: it
turns the director's :class:`~mission_service.core.director_io.TickRecord` into a
:class:`~mission_service.core.metrics.LogRow` (body rates in FRD, as sent), streams it to the CSV
and into the incremental summary. A write failure (a full disk, a folder removed) never reaches
the caller: the rows are counted as lost, the first error is kept, and the summary says so.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import astuple
from pathlib import Path
from types import TracebackType
from typing import Any, TextIO

from mission_service.adapters.frames import flu_to_frd
from mission_service.core.director_io import TickRecord
from mission_service.core.metrics import (
    LOG_COLUMNS,
    OPTIONAL_COLUMNS,
    Limits,
    LogRow,
    ReplanRecord,
    SummaryAccumulator,
    ThreatRecord,
)
from mission_service.errors import InputError
from mission_service.types import FloatArray

_INT_COLUMNS = frozenset({"plan_version", "fallback"})


def _cell(value: object) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else repr(value)
    return str(value)


def log_row(record: TickRecord, solve_us: float, unix_time: float = math.nan) -> LogRow:
    """One flight-log row from what the director flew (rates converted to FRD, as sent)."""
    cmd = record.command
    rates = flu_to_frd(cmd.setpoint.body_rates_rad_s)
    p, v = record.position_m, record.velocity_m_s
    return LogRow(
        t=record.t_s,
        phase=record.log_phase,
        x=float(p[0]),
        y=float(p[1]),
        z=float(p[2]),
        vx=float(v[0]),
        vy=float(v[1]),
        vz=float(v[2]),
        ref_x=float(cmd.reference_m[0]),
        ref_y=float(cmd.reference_m[1]),
        ref_z=float(cmd.reference_m[2]),
        ax=float(cmd.acceleration_m_s2[0]),
        ay=float(cmd.acceleration_m_s2[1]),
        az=float(cmd.acceleration_m_s2[2]),
        jx=float(cmd.jerk_m_s3[0]),
        jy=float(cmd.jerk_m_s3[1]),
        jz=float(cmd.jerk_m_s3[2]),
        thrust=float(cmd.setpoint.thrust_norm),
        roll_rate=float(rates[0]),
        pitch_rate=float(rates[1]),
        yaw_rate=float(rates[2]),
        terrain_z=record.terrain_z_m,
        solve_us=solve_us,
        floor_z=cmd.floor_z_m,
        path_dev_m=record.path_dev_m,
        plan_version=record.plan_version,
        fallback=int(cmd.mpc.fallback),
        time_boot_ms=float(record.sample_id) if record.sample_id >= 0 else math.nan,
        unix_time=unix_time,
    )


class FlightLogWriter:
    """Streams rows to a CSV file; flushed every ``flush_every`` rows and on close."""

    def __init__(self, path: Path, flush_every: int = 50) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file: TextIO = path.open("w", newline="", encoding="utf-8")
        self._writer = csv.writer(self._file)
        self._writer.writerow(LOG_COLUMNS)
        self._flush_every = flush_every
        self._pending = 0

    def write(self, row: LogRow) -> None:
        """Append one row."""
        self._writer.writerow([_cell(v) for v in astuple(row)])
        self._pending += 1
        if self._pending >= self._flush_every:
            self.flush()

    def write_all(self, rows: Iterable[LogRow]) -> None:
        """Append many rows."""
        for row in rows:
            self.write(row)

    def flush(self) -> None:
        """Push buffered rows to the file."""
        self._file.flush()
        self._pending = 0

    def close(self) -> None:
        """Flush and close (idempotent)."""
        if not self._file.closed:
            self._file.flush()
            self._file.close()

    def __enter__(self) -> FlightLogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def check_writable(folder: Path, what: str = "--out") -> None:
    """Create ``folder`` and write and remove a probe file in it; InputError naming it if not."""
    probe = folder / ".write-test"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with probe.open("w", encoding="utf-8") as fh:
            fh.write("ok\n")
            fh.flush()
        probe.unlink()
    except OSError as err:
        raise InputError(f"{what} {folder}: cannot write there: {err.strerror or err}") from None


class FlightRecorder:
    """One mission's ``flight.csv`` and ``summary.json`` (module docstring)."""

    def __init__(
        self,
        csv_path: Path,
        summary_path: Path,
        limits: Limits,
        *,
        goal_xyz_m: FloatArray | None = None,
    ) -> None:
        self.csv_path = csv_path
        self.summary_path = summary_path
        self.summary = SummaryAccumulator(limits, goal_xyz_m)
        self.lost_rows = 0
        self.error: str | None = None
        self._writer: FlightLogWriter | None = None
        try:
            self._writer = FlightLogWriter(csv_path)
        except OSError as err:
            self._fail(err)

    def _fail(self, err: OSError) -> None:
        if self.error is None:
            self.error = f"{self.csv_path}: {err.strerror or err}"
        writer, self._writer = self._writer, None
        if writer is not None:
            with contextlib.suppress(OSError):
                writer.close()

    @property
    def healthy(self) -> bool:
        """False once a write failed (the rows after it are lost, the summary still counts)."""
        return self._writer is not None

    def record(self, row: LogRow) -> None:
        """Append a row to the CSV and the summary; a write failure only counts it lost."""
        self.summary.add(row)
        if self._writer is None:
            self.lost_rows += 1
            return
        try:
            self._writer.write(row)
        except OSError as err:
            self.lost_rows += 1
            self._fail(err)

    def add_threat(self, threat: ThreatRecord) -> None:
        """A threat received (see :class:`SummaryAccumulator`)."""
        self.summary.add_threat(threat)

    def add_replan(self, replan: ReplanRecord) -> None:
        """A replan flown."""
        self.summary.add_replan(replan)

    def close(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """Flush and close the CSV, write the summary; returns it (never raises on I/O)."""
        if self._writer is not None:
            try:
                self._writer.close()
            except OSError as err:
                self._fail(err)
            self._writer = None
        doc = self.summary.summary(
            {**(extra or {}), "log": {"lost_rows": self.lost_rows, "error": self.error}}
        )
        try:
            write_summary(self.summary_path, doc)
        except OSError as err:
            if self.error is None:
                self.error = f"{self.summary_path}: {err.strerror or err}"
        return doc


def read_flight_log(path: Path) -> list[LogRow]:
    """Read a flight log written by :class:`FlightLogWriter` (extra columns are ignored)."""
    try:
        with path.open(newline="", encoding="utf-8") as f:
            return list(_parse_rows(csv.DictReader(f), path))
    except OSError as err:
        raise InputError(f"{path}: cannot read flight log: {err.strerror}") from None
    except (UnicodeDecodeError, csv.Error):
        raise InputError(f"{path}: not a flight log (not CSV text)") from None


def _parse_rows(reader: csv.DictReader[str], path: Path) -> Iterator[LogRow]:
    names = reader.fieldnames or []
    missing = [c for c in LOG_COLUMNS if c not in names and c not in OPTIONAL_COLUMNS]
    if missing:
        raise InputError(f"{path}: not a flight log (missing columns: {', '.join(missing)})")
    columns = [c for c in LOG_COLUMNS if c in names]
    for line, raw in enumerate(reader, start=2):
        try:
            values: dict[str, Any] = {}
            for c in columns:
                if c == "phase":
                    values[c] = raw[c]
                elif c in _INT_COLUMNS:
                    values[c] = int(float(raw[c]))
                else:
                    values[c] = float(raw[c])
        except (TypeError, ValueError):
            raise InputError(f"{path}: line {line}: not a number") from None
        yield LogRow(**values)


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def write_summary(path: Path, summary: dict[str, Any]) -> None:
    """Write the summary JSON (non-finite numbers become null: strict JSON)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_json_safe(summary), indent=2) + "\n", encoding="utf-8")
