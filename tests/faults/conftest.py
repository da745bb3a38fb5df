"""Shared pieces of the fault suite: a ground station on loopback, the flight log's yaw oracle.

The flight itself comes from :mod:`tests.flight_harness` (one copy, shared with the integration
tests).
"""

from __future__ import annotations

import socket
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

GCS_SYSTEM_ID = 255
PX4_POSCTL = 3
PX4_AUTO, PX4_LOITER = 4, 3


class GroundStation:
    """Plain pymavlink, system 255: COMMAND_LONGs sent straight to the stub's UDP address."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.mav = mavlink2.MAVLink(None, srcSystem=GCS_SYSTEM_ID, srcComponent=190)

    def command(self, addr: tuple[str, int], command: int, *params: float) -> None:
        p = tuple(params) + (0.0,) * (7 - len(params))
        msg: Any = self.mav.command_long_encode(1, 1, command, 0, *p)
        self.sock.sendto(msg.pack(self.mav), addr)

    def set_px4_mode(self, addr: tuple[str, int], main: int, sub: int = 0) -> None:
        flag = float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        self.command(addr, mavlink2.MAV_CMD_DO_SET_MODE, flag, float(main), float(sub))

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def gcs() -> Iterator[GroundStation]:
    station = GroundStation()
    try:
        yield station
    finally:
        station.close()
