"""The autopilot's MAVLink 2 side: one UDP socket, the sim clock and the I/O loop.

Messages are parsed and packed with a ``pymavlink.dialects.v20.common.MAVLink`` instance (no
global dialect state); garbage is counted (SYS_STATUS ``errors_comm``), never fatal. Only
messages from the vehicle's own system id (any component) or a ground station (255) are obeyed;
others are counted (``errors_count2``). Refused setpoints are in ``errors_count1``.

MAVLink 2 signing (``signing_key``, 32 bytes, :mod:`sitl_stub.signing`): everything sent is
signed; an incoming message with a bad signature (wrong key, tampered, replayed or stale
timestamp) is dropped, and so is an unsigned one when ``require_signing``. Both are counted in
SYS_STATUS ``errors_count3`` and :attr:`SitlLink.signature_counters`, never obeyed, and never
latch the reply address.

A global origin (``origin``, :class:`sitl_stub.geodesy.GlobalOrigin`) adds GPS_GLOBAL_ORIGIN and
HOME_POSITION (both the origin, local position 0) and GLOBAL_POSITION_INT (the local position
and velocity on WGS84, :meth:`GlobalOrigin.global_from_local`) to the streams, each one also
sent once on MAV_CMD_REQUEST_MESSAGE (after its COMMAND_ACK), like every other stream.

Time: ``speed`` > 0 runs the fixed physics steps against the wall clock scaled by ``speed``
(1 = real time). Lock-step (``lockstep_rate_hz`` set): physics only advances when told; every
obeyed SET_ATTITUDE_TARGET is applied and then advances the sim by ``1 / lockstep_rate_hz`` s
(rounded to whole physics steps), emitting the telemetry due on the way. While no setpoint
arrives, HEARTBEAT, LOCAL_POSITION_NED and ATTITUDE_QUATERNION still go out once per wall
second with the frozen sim time, so that a client can find the vehicle. The offboard-loss timer
runs on sim time, so in lock-step it never fires.
"""

from __future__ import annotations

import csv
import ipaddress
import math
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sitl_stub.autopilot import (
    DEFAULT_STREAMS_S,
    GLOBAL_STREAMS_S,
    Autopilot,
    Control,
    Flavour,
    StreamSchedule,
)
from sitl_stub.dynamics import Simulator
from sitl_stub.geodesy import GlobalOrigin
from sitl_stub.signing import SignatureCounters, StubSigning, is_refused

GCS_SYSTEM_ID = 255
LOG_RATE_HZ = 50.0
LOG_COLUMNS = (
    "t",
    "mode",
    "armed",
    "n",
    "e",
    "d",
    "vn",
    "ve",
    "vd",
    "qw",
    "qx",
    "qy",
    "qz",
    "p",
    "q",
    "r",
    "thrust",
    "thrust_cmd",
)
"""The --log CSV: sim time, mode, armed, true NED state, FRD rates, actual and commanded thrust."""


@dataclass(frozen=True)
class Endpoint:
    """``udpin:HOST:PORT`` (bind, answer the last sender) or ``udpout:HOST:PORT`` (send there)."""

    listen: bool
    host: str
    port: int


def parse_url(url: str) -> Endpoint:
    """Parse a pymavlink-style UDP URL (``udp:`` is ``udpin:``, as in mavutil)."""
    scheme, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in ("udpin", "udpout", "udp") or not host or not port.isdigit():
        raise ValueError(f"--mavlink: expected udpin:HOST:PORT or udpout:HOST:PORT, got {url!r}")
    if not 0 < int(port) < 65536:
        raise ValueError(f"--mavlink: port out of range in {url!r}")
    return Endpoint(listen=scheme != "udpout", host=host, port=int(port))


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


class SitlLink:
    """Runs a :class:`Simulator` and an :class:`Autopilot` behind a MAVLink UDP endpoint.

    ``with SitlLink(sim, ap, "udpout:127.0.0.1:14540").start(): ...`` runs it in a thread;
    ``run()`` blocks in the caller's thread until ``stop()``.
    """

    def __init__(
        self,
        sim: Simulator,
        autopilot: Autopilot,
        url: str,
        *,
        system_id: int = 1,
        component_id: int = 1,
        speed: float = 1.0,
        lockstep_rate_hz: float | None = None,
        log_path: Path | None = None,
        signing_key: bytes | None = None,
        require_signing: bool = False,
        origin: GlobalOrigin | None = None,
    ) -> None:
        if require_signing and signing_key is None:
            raise ValueError("--require-signing needs a signing key")
        if not (math.isfinite(speed) and speed > 0.0):
            raise ValueError(f"--speed must be positive, got {speed}")
        if lockstep_rate_hz is not None and not lockstep_rate_hz > 0.0:
            raise ValueError(f"--lockstep-rate-hz must be positive, got {lockstep_rate_hz}")
        self.sim = sim
        self.autopilot = autopilot
        self.system_id = system_id
        self.component_id = component_id
        self.speed = speed
        self.lockstep_steps = (
            None if lockstep_rate_hz is None else max(1, round(sim.rate_hz / lockstep_rate_hz))
        )
        streams = DEFAULT_STREAMS_S if origin is None else {**DEFAULT_STREAMS_S, **GLOBAL_STREAMS_S}
        self.schedule = StreamSchedule(streams)
        self.parse_errors = 0
        self.foreign_messages = 0
        self._dt_s = 1.0 / sim.rate_hz
        self._tx = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._rx = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=0)
        self._rx.robust_parsing = True
        self._signing = (
            None if signing_key is None else StubSigning(signing_key, require=require_signing)
        )
        if self._signing is not None:
            self._signing.attach(self._tx, self._rx)
        self._requested: list[int] = []
        self._control = Control(0.0, np.zeros(3), sim.state.attitude_q, 128)
        self._stop = threading.Event()
        self._running = False
        self._thread: threading.Thread | None = None
        self._last_heartbeat_wall = -math.inf
        self._ticks = 0
        self._log_every = max(1, round(sim.rate_hz / LOG_RATE_HZ))
        self._log_file: IO[str] | None = None
        self._log: Any = None
        if log_path is not None:
            self._log_file = log_path.open("w", newline="")
            self._log = csv.writer(self._log_file)
            self._log.writerow(LOG_COLUMNS)
        endpoint = parse_url(url)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._peer: tuple[str, int] | None = None
        self._listen = endpoint.listen
        if endpoint.listen:
            self._sock.bind((endpoint.host, endpoint.port))
        else:
            self._sock.bind(("127.0.0.1" if _is_loopback(endpoint.host) else "", 0))
            self._peer = (socket.gethostbyname(endpoint.host), endpoint.port)
        self._sock.setblocking(False)
        self._senders: dict[int, Callable[[], Any]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: self._attitude_target,
        }
        if origin is not None:
            self._senders[mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] = partial(
                self._global_position, origin
            )
            self._senders[mavlink.MAVLINK_MSG_ID_HOME_POSITION] = partial(
                self._home_position, origin
            )
            self._senders[mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN] = partial(
                self._gps_global_origin, origin
            )

    # --- lifecycle ------------------------------------------------------------------------

    @property
    def local_port(self) -> int:
        """The UDP port this endpoint is bound to."""
        return int(self._sock.getsockname()[1])

    def start(self) -> SitlLink:
        """Run the loop in a background thread."""
        self._thread = threading.Thread(target=self.run, name="sitl-link", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the loop (and join its thread); idempotent, safe from a signal handler."""
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        elif not self._running:
            self._close()

    def __enter__(self) -> SitlLink:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def run(self) -> None:
        """The I/O loop, until :meth:`stop`."""
        self._running = True
        try:
            if self.lockstep_steps is None:
                self._run_clocked()
            else:
                self._run_lockstep()
        finally:
            self._close()

    def _close(self) -> None:
        self._running = False
        self._sock.close()
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None

    def _run_clocked(self) -> None:
        wall0, sim0 = time.monotonic(), self.sim.t_s
        while not self._stop.is_set():
            target = sim0 + (time.monotonic() - wall0) * self.speed
            for _ in range(1000):
                if self.sim.t_s + self._dt_s > target + 1e-12:
                    break
                self._tick()
            else:  # too far behind the wall clock: drop the lag instead of spiralling
                wall0, sim0 = time.monotonic(), self.sim.t_s
            wait_s = (self.sim.t_s + self._dt_s - target) / self.speed
            self._receive(min(max(wait_s, 0.0), 0.05))

    def _run_lockstep(self) -> None:
        while not self._stop.is_set():
            self._receive(0.05)
            if time.monotonic() - self._last_heartbeat_wall >= 1.0:
                for msg_id in (
                    mavlink.MAVLINK_MSG_ID_HEARTBEAT,
                    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                ):
                    self._send(self._senders[msg_id]())

    # --- simulation -----------------------------------------------------------------------

    def _tick(self) -> None:
        control = self.autopilot.update(self.sim.t_s, self.sim.state)
        self._control = control
        state = self.sim.step(control.thrust_norm, control.body_rates_frd_rad_s, self._dt_s)
        self._ticks += 1
        for severity, text in self.autopilot.pop_status_texts():
            self._send(self._tx.statustext_encode(severity, text.encode()[:50]))
        for msg_id in self.schedule.due(self.sim.t_s):
            self._send(self._senders[msg_id]())
        if self._log is not None and self._ticks % self._log_every == 0:
            self._log.writerow(
                [
                    f"{self.sim.t_s:.4f}",
                    self.autopilot.mode.name,
                    int(self.autopilot.armed),
                    *(f"{x:.5f}" for x in state.position_ned_m),
                    *(f"{x:.5f}" for x in state.velocity_ned_m_s),
                    *(f"{x:.6f}" for x in state.attitude_q),
                    *(f"{x:.5f}" for x in state.body_rates_frd_rad_s),
                    f"{state.thrust_norm:.5f}",
                    f"{control.thrust_norm:.5f}",
                ]
            )

    # --- receiving ------------------------------------------------------------------------

    @property
    def signature_counters(self) -> SignatureCounters:
        """Incoming messages the signing rules refused (zeros without a key)."""
        return SignatureCounters() if self._signing is None else self._signing.counters

    def _drop_buffered(self) -> None:
        """Drop the parser's buffered bytes; keep its signing state (stream timestamps:
        no replay window) is kept."""
        self._rx.buf = bytearray()
        self._rx.buf_index = 0
        self._rx.expected_length = mavlink.HEADER_LEN_V1 + 2

    def _receive(self, timeout_s: float) -> None:
        readable, _, _ = select.select([self._sock], [], [], timeout_s)
        while readable and not self._stop.is_set():
            try:
                data, addr = self._sock.recvfrom(65535)
            except OSError:  # nothing left (EAGAIN) or an ICMP error: wait for the next round
                return
            for msg in self._parse(data):
                self._handle(msg, addr)

    def _parse(self, data: bytes) -> list[Any]:
        try:
            msgs = self._rx.parse_buffer(data) or []
        except Exception:  # pymavlink raises many types on garbage; none may stop the loop
            self.parse_errors += 1
            self._drop_buffered()
            return []
        if self._rx.buf_len() > 0:  # a datagram ends inside a frame: drop the truncated tail
            self.parse_errors += 1
            self._drop_buffered()
        kept = [m for m in msgs if not is_refused(m)]
        good = [m for m in kept if m.get_type() != "BAD_DATA"]
        self.parse_errors += len(kept) - len(good)
        return good

    def _handle(self, msg: Any, addr: tuple[str, int]) -> None:
        src = msg.get_srcSystem()
        if src not in (self.system_id, GCS_SYSTEM_ID):
            self.foreign_messages += 1
            return
        if self._listen:
            self._peer = addr
        target = (getattr(msg, "target_system", 0), getattr(msg, "target_component", 0))
        if target[0] not in (0, self.system_id) or target[1] not in (0, self.component_id):
            return
        kind = msg.get_type()
        ap = self.autopilot
        t = self.sim.t_s
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            result = self._command(msg)
            ack = self._tx.command_ack_encode(
                msg.command, result, target_system=src, target_component=msg.get_srcComponent()
            )
            self._send(ack)
            while self._requested:
                self._send(self._senders[self._requested.pop(0)]())
        elif kind == "SET_ATTITUDE_TARGET":
            rates = np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate])
            ap.attitude_target(t, msg.type_mask, np.array(msg.q), rates, msg.thrust)
            for _ in range(self.lockstep_steps or 0):
                self._tick()
        elif kind == "SET_MODE":
            result = ap.set_mode(t, msg.base_mode, msg.custom_mode)
            ack = self._tx.command_ack_encode(
                mavlink.MAV_CMD_DO_SET_MODE,
                result,
                target_system=src,
                target_component=msg.get_srcComponent(),
            )
            self._send(ack)
        elif kind == "PARAM_SET":
            if ap.param_set(msg.param_id, msg.param_value):
                self._send(self._param_value(msg.param_id))
        elif kind == "PARAM_REQUEST_READ":
            names = list(ap.params)
            name = names[msg.param_index] if 0 <= msg.param_index < len(names) else msg.param_id
            if name in ap.params:
                self._send(self._param_value(name))
        elif kind == "PARAM_REQUEST_LIST":
            for name in ap.params:
                self._send(self._param_value(name))

    def _command(self, msg: Any) -> int:
        cmd = msg.command
        params = (msg.param1, msg.param2, msg.param3, msg.param4)
        result = self.autopilot.command_long(self.sim.t_s, cmd, params)
        if result is not None:
            return result
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            ok = self.schedule.set_interval(int(msg.param1), float(msg.param2))
            return int(mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED)
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            msg_id = int(msg.param1) if math.isfinite(msg.param1) else -1
            if msg_id not in self._senders:
                return int(mavlink.MAV_RESULT_DENIED)
            self._requested.append(msg_id)
            return int(mavlink.MAV_RESULT_ACCEPTED)
        return int(mavlink.MAV_RESULT_UNSUPPORTED)

    # --- sending --------------------------------------------------------------------------

    def _send(self, msg: Any) -> None:
        if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            self._last_heartbeat_wall = time.monotonic()
        if self._peer is None:
            return
        try:
            self._sock.sendto(msg.pack(self._tx), self._peer)
        except OSError:
            return

    @property
    def _time_boot_ms(self) -> int:
        return int(self.sim.t_s * 1000.0) & 0xFFFFFFFF

    def _heartbeat(self) -> Any:
        ap = self.autopilot
        kind = (
            mavlink.MAV_AUTOPILOT_PX4
            if ap.config.flavour is Flavour.PX4
            else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        )
        return self._tx.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR, kind, ap.base_mode, ap.mode.custom_mode, ap.system_status
        )

    def _sys_status(self) -> Any:
        sig = self.signature_counters
        return self._tx.sys_status_encode(
            0,
            0,
            0,
            0,
            16800,
            -1,
            100,
            0,
            min(self.parse_errors, 0xFFFF),
            min(self.autopilot.refused_setpoints, 0xFFFF),
            min(self.foreign_messages, 0xFFFF),
            min(sig.unsigned_rejected + sig.bad_signature_rejected, 0xFFFF),
            0,
        )

    def _local_position(self) -> Any:
        state = self.sim.measured()
        p, v = state.position_ned_m, state.velocity_ned_m_s
        return self._tx.local_position_ned_encode(
            self._time_boot_ms, p[0], p[1], p[2], v[0], v[1], v[2]
        )

    def _attitude(self) -> Any:
        state = self.sim.state
        q, w = state.attitude_q, state.body_rates_frd_rad_s
        return self._tx.attitude_quaternion_encode(
            self._time_boot_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2]
        )

    def _attitude_target(self) -> Any:
        c = self._control
        r = c.body_rates_frd_rad_s
        return self._tx.attitude_target_encode(
            self._time_boot_ms,
            c.type_mask,
            [float(x) for x in c.attitude_q],
            r[0],
            r[1],
            r[2],
            c.thrust_norm,
        )

    def _global_position(self, origin: GlobalOrigin) -> Any:
        state = self.sim.measured()
        p, v = state.position_ned_m, state.velocity_ned_m_s
        lat, lon, alt = origin.global_from_local(float(p[0]), float(p[1]), float(p[2]))
        return self._tx.global_position_int_encode(
            self._time_boot_ms,
            round(lat * 1e7),
            round(lon * 1e7),
            round(alt * 1000.0),
            round(-float(p[2]) * 1000.0),  # above home, which is the origin
            *(int(np.clip(round(c * 100.0), -32767, 32767)) for c in v),
            65535,  # heading unknown
        )

    def _home_position(self, o: GlobalOrigin) -> Any:
        return self._tx.home_position_encode(
            round(o.lat_deg * 1e7),
            round(o.lon_deg * 1e7),
            round(o.alt_amsl_m * 1000.0),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
        )

    def _gps_global_origin(self, o: GlobalOrigin) -> Any:
        return self._tx.gps_global_origin_encode(
            round(o.lat_deg * 1e7), round(o.lon_deg * 1e7), round(o.alt_amsl_m * 1000.0)
        )

    def _param_value(self, name: str) -> Any:
        params = self.autopilot.params
        names = list(params)
        param = params[name]
        return self._tx.param_value_encode(
            name.encode(), param.value, param.param_type, len(names), names.index(name)
        )
