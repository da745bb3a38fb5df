"""The autopilot's MAVLink 2 side: a transport (:mod:`sitl_stub.transport`: UDP, TCP or a
serial device), the sim clock and the I/O loop.

Messages are parsed and packed with a ``pymavlink.dialects.v20.common.MAVLink`` instance (no
global dialect state); garbage is counted (SYS_STATUS ``errors_comm``), never fatal. A UDP
datagram holds whole frames (a tail that ends inside a frame is dropped and counted); on a byte
stream (TCP, serial) a frame may span reads, and the parser starts afresh on a new TCP
connection. Only messages from the vehicle's own system id (any component) or a ground station
(255) are obeyed; others are counted (``errors_count2``). Refused setpoints are in
``errors_count1``. On ``udpin`` the stub answers the address of the last message it obeyed.

MAVLink 2 signing (``signing_key``, 32 bytes, :mod:`sitl_stub.signing`): everything sent is
signed; an incoming message with a bad signature (wrong key, tampered, replayed or stale
timestamp) is dropped, and so is an unsigned one when ``require_signing``. Both are counted in
SYS_STATUS ``errors_count3`` and :attr:`SitlLink.signature_counters`, never obeyed, and never
latch the reply address.

A global origin (``origin``, :class:`sitl_stub.geodesy.GlobalOrigin`) adds GPS_GLOBAL_ORIGIN and
HOME_POSITION (both the origin, local position 0) and GLOBAL_POSITION_INT (the local position
and velocity on WGS84, :meth:`GlobalOrigin.global_from_local`) to the streams, each one also
sent once on MAV_CMD_REQUEST_MESSAGE (after its COMMAND_ACK), like every other stream.
EXTENDED_SYS_STATE carries the land detector's ``landed_state`` (``landed_state=False``: never
sent, and SET_MESSAGE_INTERVAL on it is DENIED, as by an autopilot without it).
MAV_CMD_GET_MESSAGE_INTERVAL is answered with MESSAGE_INTERVAL (-1: disabled, 0: not a stream).

What the service says and changes can be read back: ``statustext_log`` gets one CSV row per
STATUSTEXT obeyed (sim time, system, component, severity, text; MAVLink 2 chunks of one ``id``
joined), ``state_log`` one JSON line with every stream interval (us, -1 disabled) and parameter
at start, after every accepted SET_MESSAGE_INTERVAL or PARAM_SET, and at exit.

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
import json
import math
import threading
import time
from collections.abc import Callable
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
from sitl_stub.transport import Transport, open_transport, parse_url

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
STATUSTEXT_COLUMNS = ("t", "system", "component", "severity", "text")
"""The --statustext-log CSV."""
STATUSTEXT_CHUNK = 50
"""Characters per STATUSTEXT; a longer text comes in chunks of one ``id``."""
MAX_PENDING_TEXTS = 16
"""Chunked texts being joined at once (the oldest is dropped beyond)."""


class SitlLink:
    """Runs a :class:`Simulator` and an :class:`Autopilot` behind a MAVLink endpoint.

    ``with SitlLink(sim, ap, "udpout:127.0.0.1:14540").start(): ...`` runs it in a thread;
    ``run()`` blocks in the caller's thread until ``stop()``. ``url`` is any connection string
    of :func:`sitl_stub.transport.parse_url`.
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
        landed_state: bool = True,
        statustext_log: Path | None = None,
        state_log: Path | None = None,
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
        streams = {**DEFAULT_STREAMS_S, **(GLOBAL_STREAMS_S if origin is not None else {})}
        if not landed_state:
            del streams[mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE]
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
        self._after_ack: list[Callable[[], Any]] = []
        self._stream_source: Any = None
        self._pending_texts: dict[tuple[int, int, int], list[str]] = {}
        self._control = Control(0.0, np.zeros(3), sim.state.attitude_q, 128)
        self._stop = threading.Event()
        self._running = False
        self._thread: threading.Thread | None = None
        self._last_heartbeat_wall = -math.inf
        self._ticks = 0
        self._log_every = max(1, round(sim.rate_hz / LOG_RATE_HZ))
        endpoint = parse_url(url)
        self._files: list[IO[str]] = []
        self._log = None if log_path is None else self._csv(log_path, LOG_COLUMNS)
        self._texts = (
            None if statustext_log is None else self._csv(statustext_log, STATUSTEXT_COLUMNS)
        )
        self._state_file = None if state_log is None else self._open(state_log)
        try:
            self._transport: Transport = open_transport(endpoint)
        except OSError:
            for handle in self._files:
                handle.close()
            raise
        self._closed = False
        self._senders: dict[int, Callable[[], Any]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: self._attitude_target,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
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
        self._write_state("start")

    # --- lifecycle ------------------------------------------------------------------------

    def _open(self, path: Path) -> IO[str]:
        handle = path.open("w", newline="", buffering=1)
        self._files.append(handle)
        return handle

    def _csv(self, path: Path, columns: tuple[str, ...]) -> Any:
        writer = csv.writer(self._open(path))
        writer.writerow(columns)
        return writer

    @property
    def local_port(self) -> int:
        """The port this endpoint is bound to (UDP, tcpin; 0 for serial)."""
        return self._transport.local_port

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
        if self._closed:
            return
        self._closed = True
        self._write_state("stop")
        self._transport.close()
        for handle in self._files:
            handle.close()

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
        for data, source in self._transport.read(timeout_s):
            if self._stop.is_set():
                return
            for msg in self._parse(data, source):
                self._handle(msg, source)

    def _parse(self, data: bytes, source: Any) -> list[Any]:
        """The good messages in a datagram, or in a chunk of a byte stream (whose parser starts
        afresh when the source, a TCP connection, changes)."""
        stream = self._transport.stream
        if stream and source != self._stream_source:
            self._stream_source = source
            self._drop_buffered()
        try:
            msgs = self._rx.parse_buffer(data) or []
        except Exception:  # pymavlink raises many types on garbage; none may stop the loop
            self.parse_errors += 1
            self._drop_buffered()
            return []
        if not stream and self._rx.buf_len() > 0:  # a datagram ends inside a frame
            self.parse_errors += 1
            self._drop_buffered()
        kept = [m for m in msgs if not is_refused(m)]
        good = [m for m in kept if m.get_type() != "BAD_DATA"]
        self.parse_errors += len(kept) - len(good)
        return good

    def _handle(self, msg: Any, source: Any) -> None:
        src = msg.get_srcSystem()
        if src not in (self.system_id, GCS_SYSTEM_ID):
            self.foreign_messages += 1
            return
        self._transport.latch(source)
        target = (getattr(msg, "target_system", 0), getattr(msg, "target_component", 0))
        if target[0] not in (0, self.system_id) or target[1] not in (0, self.component_id):
            return
        kind = msg.get_type()
        ap = self.autopilot
        t = self.sim.t_s
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._ack(msg.command, self._command(msg), msg)
            while self._after_ack:
                self._send(self._after_ack.pop(0)())
        elif kind == "SET_ATTITUDE_TARGET":
            rates = np.array([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate])
            ap.attitude_target(t, msg.type_mask, np.array(msg.q), rates, msg.thrust)
            for _ in range(self.lockstep_steps or 0):
                self._tick()
        elif kind == "SET_MODE":
            self._ack(
                mavlink.MAV_CMD_DO_SET_MODE, ap.set_mode(t, msg.base_mode, msg.custom_mode), msg
            )
        elif kind == "PARAM_SET":
            if ap.param_set(msg.param_id, msg.param_value):
                self._send(self._param_value(msg.param_id))
                self._write_state(f"param {msg.param_id}")
        elif kind == "PARAM_REQUEST_READ":
            names = list(ap.params)
            name = names[msg.param_index] if 0 <= msg.param_index < len(names) else msg.param_id
            if name in ap.params:
                self._send(self._param_value(name))
        elif kind == "PARAM_REQUEST_LIST":
            for name in ap.params:
                self._send(self._param_value(name))
        elif kind == "STATUSTEXT":
            self._statustext(msg)

    def _ack(self, command: int, result: int, msg: Any) -> None:
        self._send(
            self._tx.command_ack_encode(
                command,
                result,
                target_system=msg.get_srcSystem(),
                target_component=msg.get_srcComponent(),
            )
        )

    def _command(self, msg: Any) -> int:
        cmd = msg.command
        params = (msg.param1, msg.param2, msg.param3, msg.param4)
        result = self.autopilot.command_long(self.sim.t_s, cmd, params)
        if result is not None:
            return result
        msg_id = int(msg.param1) if math.isfinite(msg.param1) else -1
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            ok = self.schedule.set_interval(msg_id, float(msg.param2))
            if ok:
                self._write_state(f"interval {_message_name(msg_id)}")
            return int(mavlink.MAV_RESULT_ACCEPTED if ok else mavlink.MAV_RESULT_DENIED)
        if cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            self._after_ack.append(
                partial(self._tx.message_interval_encode, max(msg_id, 0), self._interval_us(msg_id))
            )
            return int(mavlink.MAV_RESULT_ACCEPTED)
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            if msg_id not in self._senders:
                return int(mavlink.MAV_RESULT_DENIED)
            self._after_ack.append(self._senders[msg_id])
            return int(mavlink.MAV_RESULT_ACCEPTED)
        return int(mavlink.MAV_RESULT_UNSUPPORTED)

    def _interval_us(self, msg_id: int) -> int:
        """MESSAGE_INTERVAL ``interval_us``: the interval, -1 when disabled, 0 for no stream."""
        if msg_id not in self.schedule.intervals_s():
            return 0
        interval = self.schedule.interval_s(msg_id)
        return -1 if interval is None else round(interval * 1e6)

    def _statustext(self, msg: Any) -> None:
        """Log a STATUSTEXT (its chunks joined: a chunk shorter than 50 characters ends it)."""
        if self._texts is None:
            return
        raw = msg.text
        text = (raw if isinstance(raw, str) else str(raw)).rstrip("\x00")
        key = (msg.get_srcSystem(), msg.get_srcComponent(), int(getattr(msg, "id", 0)))
        if key[2] != 0:
            parts = self._pending_texts.setdefault(key, [])
            parts.append(text)
            if len(text) >= STATUSTEXT_CHUNK:
                while len(self._pending_texts) > MAX_PENDING_TEXTS:
                    del self._pending_texts[next(iter(self._pending_texts))]
                return
            text = "".join(self._pending_texts.pop(key))
        self._texts.writerow([f"{self.sim.t_s:.3f}", key[0], key[1], int(msg.severity), text])

    def _write_state(self, event: str) -> None:
        """One JSON line of the stream intervals (us; -1 disabled) and the parameters."""
        if self._state_file is None:
            return
        intervals = {
            _message_name(msg_id): -1 if interval is None else round(interval * 1e6)
            for msg_id, interval in self.schedule.intervals_s().items()
        }
        line = {
            "t": round(self.sim.t_s, 4),
            "event": event,
            "intervals_us": intervals,
            "params": self.autopilot.param_values(),
        }
        self._state_file.write(json.dumps(line) + "\n")

    # --- sending --------------------------------------------------------------------------

    def _send(self, msg: Any) -> None:
        if msg.get_msgId() == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            self._last_heartbeat_wall = time.monotonic()
        self._transport.write(msg.pack(self._tx))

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

    def _extended_sys_state(self) -> Any:
        return self._tx.extended_sys_state_encode(
            mavlink.MAV_VTOL_STATE_UNDEFINED, self.autopilot.landed_state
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


def _message_name(msg_id: int) -> str:
    """A message's name (its number when the dialect does not know it)."""
    cls = mavlink.mavlink_map.get(msg_id)
    return str(cls.msgname) if cls is not None else str(msg_id)
