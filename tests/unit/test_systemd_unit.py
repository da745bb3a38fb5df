"""The shipped systemd unit (``configs/mission-service.service``) runs what the CLI accepts and
matches what the service does under systemd: notify readiness, a watchdog it pings, no retry of
an input error (exit 2)."""

from __future__ import annotations

import configparser
import shlex
from pathlib import Path

from mission_service.cli import EXIT_INPUT, build_parser

UNIT = Path(__file__).resolve().parents[2] / "configs" / "mission-service.service"


def _unit() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(interpolation=None, strict=True)
    parser.optionxform = str  # type: ignore[assignment,method-assign]  # systemd keys are case-sensitive
    parser.read_string(UNIT.read_text())
    return parser


def test_the_unit_starts_a_staying_run_the_cli_accepts() -> None:
    service = _unit()["Service"]
    argv = shlex.split(service["ExecStart"])
    assert Path(argv[0]).name == "mission-service"
    args = build_parser().parse_args(argv[1:])
    assert args.command == "run" and args.stay
    assert Path(args.config).is_absolute() and Path(args.out).is_absolute()
    assert Path(args.out).is_relative_to(Path(service["ReadWritePaths"]))


def test_notify_watchdog_and_restart_policy() -> None:
    unit = _unit()
    service = unit["Service"]
    assert service["Type"] == "notify" and service["NotifyAccess"] == "main"
    assert service["WatchdogSec"].endswith("s") and float(service["WatchdogSec"][:-1]) > 0
    assert service["Restart"] == "on-failure"
    assert service["RestartPreventExitStatus"].split() == [str(EXIT_INPUT)]
    assert service["User"] not in ("", "root")
    assert unit["Install"]["WantedBy"] == "multi-user.target"
