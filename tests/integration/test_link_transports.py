"""Real-time flights over every kind of link: TCP (the service dials, as it would ArduPilot
SITL's port 5760), a serial cable (two pseudo-terminals joined by a null modem), and UDP with an
intruder forging heartbeats from another port. The oracle is the stub's own log and state (its
physics), the service's flight log re-read from CSV, and what the intruder's socket received.
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
import select
import socket
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mission_service.demo import free_port
from tests import flight_harness
from tests.flight_harness import cfg_port, flight

pytestmark = pytest.mark.slow
SHORT = {"start": [5.0, 5.0], "goal": [15.0, 15.0], "hold_s": 0.5}
WITHOUT_LANDED_STATE = ("--no-landed-state",)
"""These flights check the links, not the landing: the stub leaves the landed state to the
terrain model (the director's fallback), and the landing ends by the autopilot's own land mode
when its land detector refuses the disarm (docs/real-autopilots.md, "Landing and disarming")."""


def fly_and_land(tmp_path: Path, url: str | None, *stub_args: str, **kwargs: Any) -> None:
    """Fly SHORT with the service on ``url`` (the harness's UDP one when None) and the stub
    given ``stub_args``; it lands at the goal, the stub's own log says it flew and disarmed."""
    stub_log = tmp_path / "stub.csv"
    mavlink = None if url is None else {"url": url}
    args = (*stub_args, "--log", str(stub_log), *WITHOUT_LANDED_STATE)
    with flight(tmp_path, mission=SHORT, mavlink=mavlink, stub_args=args, **kwargs) as f:
        assert f.finish() == 0
        rows = f.rows()
        gx, gy = f.cfg.mission.goal or (math.nan, math.nan)
        assert rows[0].phase == "takeoff" and math.hypot(rows[-1].x - gx, rows[-1].y - gy) < 0.5
        assert f.events("mission_completed")
    with stub_log.open() as fh:
        truth = list(csv.DictReader(fh))
    assert any(r["armed"] == "1" for r in truth) and truth[-1]["armed"] == "0"
    assert min(float(r["d"]) for r in truth) < -2.0  # it flew: at least 2 m above the origin


def test_a_mission_over_tcp_with_the_stub_serving_like_ardupilot_sitl(tmp_path: Path) -> None:
    port = free_port(socket.SOCK_STREAM)
    fly_and_land(tmp_path, f"tcp:127.0.0.1:{port}", "--mavlink", f"tcpin:127.0.0.1:{port}")


class NullModem:
    """Two pseudo-terminal pairs whose masters are joined by a thread: a cable between the
    slave ends ``a`` and ``b`` (each end sets its own line mode)."""

    def __init__(self) -> None:
        self._pairs = [os.openpty(), os.openpty()]
        self.a, self.b = (os.ttyname(slave) for _, slave in self._pairs)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        (ma, _), (mb, _) = self._pairs
        other = {ma: mb, mb: ma}
        while not self._stop.is_set():
            for fd in select.select([ma, mb], [], [], 0.05)[0]:
                with contextlib.suppress(OSError):  # EIO while no end has its slave open
                    os.write(other[fd], os.read(fd, 4096))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for master, slave in self._pairs:
            os.close(master)
            os.close(slave)


@pytest.fixture
def cable() -> Iterator[NullModem]:
    modem = NullModem()
    yield modem
    modem.close()


def test_a_mission_over_a_serial_cable(
    tmp_path: Path, cable: NullModem, monkeypatch: pytest.MonkeyPatch
) -> None:
    # flight() names the stub's UDP port from the service's URL; a serial URL has none, and
    # the stub is given its own --mavlink (the later flag wins).
    monkeypatch.setattr(flight_harness, "cfg_port", lambda cfg: 9)
    fly_and_land(tmp_path, f"{cable.b},921600", "--mavlink", f"{cable.a},921600")


class Intruder:
    """A socket on another port that forges heartbeats to the service and records what it is
    sent back."""

    def __init__(self, service_port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.port = service_port
        self.received: list[str] = []
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._codecs = [
            mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
            for system, component in ((1, 100), (1, 191), (1, 0), (42, 1), (255, 190))
        ]
        self._rx = mavlink2.MAVLink(None)

    def start(self) -> Intruder:
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            for mav in self._codecs:
                hb = mav.heartbeat_encode(
                    mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 3
                )
                self.sock.sendto(hb.pack(mav), ("127.0.0.1", self.port))
                self.sent += 1
            while select.select([self.sock], [], [], 0.0)[0]:
                data = self.sock.recv(65535)
                self.received += [m.get_type() for m in self._rx.parse_buffer(data) or []]

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.sock.close()


def test_forged_heartbeats_from_another_port_get_no_setpoint_and_the_mission_completes(
    tmp_path: Path,
) -> None:
    """Issue 15: any component of system 1 used to move the reply address. Here every forged
    heartbeat (another component of our system, another system, a ground station) is answered
    with nothing, while the mission flies and lands."""
    intruders: list[Intruder] = []

    def before(cfg: object, relay: object) -> None:
        intruders.append(Intruder(cfg_port(cfg)).start())  # type: ignore[arg-type]

    try:
        fly_and_land(tmp_path, None, before_service=before)
    finally:
        for intruder in intruders:
            intruder.stop()
    assert intruders[0].sent > 500
    assert intruders[0].received == []
