"""Flight-log CSV round trip, rejection of files that are not logs, strict summary JSON."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import astuple, fields
from pathlib import Path
from typing import Any

import pytest

from mission_service.adapters.flight_log import FlightLogWriter, read_flight_log, write_summary
from mission_service.core.metrics import LOG_COLUMNS, LogRow
from mission_service.errors import InputError

CONTRACT_COLUMNS = [
    "t",
    "phase",
    "x",
    "y",
    "z",
    "vx",
    "vy",
    "vz",
    "ref_x",
    "ref_y",
    "ref_z",
    "ax",
    "ay",
    "az",
    "jx",
    "jy",
    "jz",
    "thrust",
    "roll_rate",
    "pitch_rate",
    "yaw_rate",
    "terrain_z",
    "solve_us",
]


def _rows() -> list[LogRow]:
    rows = []
    for k, phase in enumerate(("takeoff", "track", "hold", "land")):
        values: dict[str, Any] = {}
        for i, f in enumerate(fields(LogRow)):
            if f.name == "phase":
                values[f.name] = phase
            elif f.name in ("plan_version", "fallback"):
                values[f.name] = k
            else:
                values[f.name] = (k + 1) * 0.1 + i / 3.0  # not exact in decimal
        rows.append(LogRow(**values))
    rows[0] = LogRow(**{**rows[0].__dict__, "solve_us": math.nan, "ref_x": -1e-300})
    return rows


def _same(a: LogRow, b: LogRow) -> bool:
    return all(
        (isinstance(x, float) and math.isnan(x) and math.isnan(y)) or x == y
        for x, y in zip(astuple(a), astuple(b), strict=True)
    )


def test_columns_include_the_contract() -> None:
    assert LOG_COLUMNS[: len(CONTRACT_COLUMNS)] == tuple(CONTRACT_COLUMNS)


def test_round_trip_keeps_every_value_and_nan(tmp_path: Path) -> None:
    path = tmp_path / "deep" / "flight.csv"
    rows = _rows()
    with FlightLogWriter(path, flush_every=2) as log:
        log.write(rows[0])
        log.write_all(rows[1:])
    back = read_flight_log(path)
    assert len(back) == len(rows)
    assert all(_same(a, b) for a, b in zip(rows, back, strict=True))
    with path.open(newline="", encoding="utf-8") as f:
        table = list(csv.reader(f))
    assert table[0] == list(LOG_COLUMNS)
    assert all(len(r) == len(LOG_COLUMNS) for r in table[1:])
    assert all(cell != "" for r in table[1:] for cell in r)
    assert table[1][LOG_COLUMNS.index("solve_us")] == "nan"


def test_rows_are_on_disk_after_flush_every(tmp_path: Path) -> None:
    path = tmp_path / "flight.csv"
    log = FlightLogWriter(path, flush_every=2)
    try:
        log.write_all(_rows()[:2])
        assert len(read_flight_log(path)) == 2  # readable while still open
    finally:
        log.close()
    log.close()  # idempotent


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"a,b,c\n1,2,3\n", "not a flight log"),
        (b"", "not a flight log"),
        (b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe", "not a flight log"),
    ],
)
def test_a_file_that_is_not_a_log_is_an_input_error(
    tmp_path: Path, content: bytes, message: str
) -> None:
    path = tmp_path / "x.csv"
    path.write_bytes(content)
    with pytest.raises(InputError, match=message):
        read_flight_log(path)


def test_a_non_number_cell_names_the_line(tmp_path: Path) -> None:
    path = tmp_path / "flight.csv"
    with FlightLogWriter(path) as log:
        log.write_all(_rows())
    lines = path.read_text(encoding="utf-8").splitlines()
    lines[3] = lines[3].replace(lines[3].split(",")[2], "oops", 1)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    with pytest.raises(InputError, match="line 4: not a number"):
        read_flight_log(path)
    lines[3] = ",".join(lines[3].split(",")[:5])  # a short row: missing cells
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    with pytest.raises(InputError, match="line 4"):
        read_flight_log(path)


def test_binary_garbage_after_a_valid_header_is_an_input_error(tmp_path: Path) -> None:
    path = tmp_path / "flight.csv"
    path.write_bytes((",".join(LOG_COLUMNS) + "\n").encode() + b"0.0,tr\xffack\x00\n")
    with pytest.raises(InputError, match="not a flight log"):
        read_flight_log(path)


def test_missing_file_is_an_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="cannot read flight log"):
        read_flight_log(tmp_path / "absent.csv")


def test_summary_json_is_strict_with_nan_as_null(tmp_path: Path) -> None:
    summary = {
        "max_error_m": math.nan,
        "rms_error_m": 0.25,
        "mpc_step_us": {"median": math.inf, "p99": 3.0},
        "threats": [{"id": "a", "min_distance_m": -math.inf}],
        "pair": (1.0, math.nan),
        "reached_goal": False,
    }
    path = tmp_path / "out" / "summary.json"
    write_summary(path, summary)

    def reject(name: str) -> None:
        raise AssertionError(f"non-standard JSON constant {name}")

    doc = json.loads(path.read_text(encoding="utf-8"), parse_constant=reject)
    assert doc == {
        "max_error_m": None,
        "rms_error_m": 0.25,
        "mpc_step_us": {"median": None, "p99": 3.0},
        "threats": [{"id": "a", "min_distance_m": None}],
        "pair": [1.0, None],
        "reached_goal": False,
    }
