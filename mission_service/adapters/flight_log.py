"""The flight log (CSV with a header row, world frame) and the summary JSON, on disk."""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import astuple
from pathlib import Path
from types import TracebackType
from typing import Any, TextIO

from mission_service.core.metrics import LOG_COLUMNS, LogRow
from mission_service.errors import InputError

_INT_COLUMNS = frozenset({"plan_version", "fallback"})


def _cell(value: object) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else repr(value)
    return str(value)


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
    missing = [c for c in LOG_COLUMNS if c not in (reader.fieldnames or [])]
    if missing:
        raise InputError(f"{path}: not a flight log (missing columns: {', '.join(missing)})")
    for line, raw in enumerate(reader, start=2):
        try:
            values: dict[str, Any] = {}
            for c in LOG_COLUMNS:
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
