"""The service's link to its autopilot: newest telemetry, command ACKs, heartbeat out.

A receiver thread parses every message of the endpoint (any transport, see
:mod:`mission_service.adapters.mavlink_link`); only the autopilot of our own system id
(component 1) is believed, everything else is counted and dropped. Telemetry older than what we
already have (reordered datagrams) is dropped; ``time_boot_ms`` going back by more than a second
is a reboot.
The control loop reads :meth:`AutopilotLink.snapshot` without blocking.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any, TypeVar

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mission_service.adapters.mavlink_link import MavlinkEndpoint
from mission_service.types import FloatArray

K = TypeVar("K", int, str)

AUTOPILOT_COMPONENT = mavlink2.MAV_COMP_ID_AUTOPILOT1
REBOOT_BACKSTEP_MS = 1000
"""A time_boot_ms step back larger than this is a reboot; smaller ones are reordering."""


@dataclass(frozen=True, eq=False)
class Telemetry:
    """The newest of everything the autopilot said, with receipt times (the link's clock)."""

    position_ned_m: FloatArray | None = None
    velocity_ned_m_s: FloatArray | None = None
    position_rx_s: float = float("-inf")
    position_boot_ms: int = -1
    attitude_q_ned_frd: FloatArray | None = None
    attitude_rx_s: float = float("-inf")
    heartbeat_rx_s: float = float("-inf")
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = 0
    autopilot_type: int = 0
    landed_state: int = 0
    """EXTENDED_SYS_STATE ``landed_state`` (0: undefined, or never sent)."""
    gps_origin: tuple[float, float, float] | None = None
    """GPS_GLOBAL_ORIGIN (or HOME_POSITION when no origin came): lat, lon (deg), alt AMSL (m) of
    the autopilot's local origin."""
    origin_from_home: bool = False
    """``gps_origin`` came from HOME_POSITION."""
    global_position: tuple[float, float, float] | None = None
    """GLOBAL_POSITION_INT: lat, lon (deg), alt AMSL (m)."""
    global_position_boot_ms: int = -1
    """The ``time_boot_ms`` of ``global_position``."""
    any_rx_s: float = float("-inf")
    reboots: int = 0

    @property
    def armed(self) -> bool:
        """MAV_MODE_FLAG_SAFETY_ARMED in the last heartbeat."""
        return bool(self.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)


@dataclass(frozen=True)
class CommandAck:
    """A COMMAND_ACK from the autopilot."""

    command: int
    result: int
    rx_s: float


@dataclass
class LinkCounters:
    """What the link dropped, and why."""

    foreign_messages: int = 0
    bad_data: int = 0
    stale_telemetry: int = 0
    sent: int = 0
    received: int = 0
    by_reason: dict[str, int] = field(default_factory=dict)


class AutopilotLink:
    """Owns a :class:`MavlinkEndpoint`, a receiver thread and the 1 Hz heartbeat."""

    def __init__(
        self,
        endpoint: MavlinkEndpoint,
        target_system: int,
        clock: Callable[[], float],
        *,
        on_statustext: Callable[[int, str], None] | None = None,
    ) -> None:
        self._ep = endpoint
        self.target_system = target_system
        self._clock = clock
        self._lock = threading.Lock()
        self._acks: deque[CommandAck] = deque(maxlen=64)
        self._params: dict[str, tuple[float, float]] = {}
        """PARAM_VALUE answers: name -> (value, receipt time)."""
        self._intervals: dict[int, tuple[float, float]] = {}
        """MESSAGE_INTERVAL answers: message id -> (interval us, receipt time)."""
        self._ack_cv = threading.Condition(self._lock)
        self._telemetry = Telemetry()
        self.counters = LinkCounters()
        self._on_statustext = on_statustext
        self._stop = threading.Event()
        self._rx_thread = threading.Thread(target=self._rx_loop, name="mavlink-rx", daemon=True)
        self._hb_thread = threading.Thread(target=self._hb_loop, name="mavlink-hb", daemon=True)
        self._send_lock = threading.Lock()
        self.boot_wall_s = clock()

    @property
    def mav(self) -> Any:
        """The codec (to build messages with ``mav.<name>_encode``)."""
        return self._ep.mav

    def start(self) -> None:
        """Start receiving and heartbeating."""
        self._rx_thread.start()
        self._hb_thread.start()

    def close(self) -> None:
        """Stop the threads and close the socket (idempotent)."""
        self._stop.set()
        for t in (self._rx_thread, self._hb_thread):
            if t.is_alive():
                t.join(timeout=2.0)
        self._ep.close()

    def snapshot(self) -> Telemetry:
        """The newest telemetry (an immutable value)."""
        with self._lock:
            return self._telemetry

    def time_boot_ms(self) -> int:
        """Our own time since boot, for outgoing messages."""
        return int((self._clock() - self.boot_wall_s) * 1000) & 0xFFFFFFFF

    def send(self, msg: Any) -> None:
        """Send one message (thread-safe: the codec's sequence number is shared)."""
        with self._send_lock:
            self._ep.send(msg)
            self.counters.sent += 1

    def command_long(
        self, command: int, params: tuple[float, ...], *, timeout_s: float = 1.0, retries: int = 3
    ) -> int | None:
        """Send COMMAND_LONG until a matching COMMAND_ACK arrives; its result or None."""
        p = tuple(params) + (0.0,) * (7 - len(params))
        for attempt in range(retries):
            sent_at = self._clock()
            self.send(
                self.mav.command_long_encode(
                    self.target_system, AUTOPILOT_COMPONENT, command, attempt, *p
                )
            )
            deadline = sent_at + timeout_s
            with self._ack_cv:
                while True:
                    ack = next(
                        (a for a in self._acks if a.command == command and a.rx_s >= sent_at),
                        None,
                    )
                    if ack is not None:
                        self._acks.remove(ack)
                        if ack.result != mavlink2.MAV_RESULT_IN_PROGRESS:
                            return ack.result
                    remaining = deadline - self._clock()
                    if remaining <= 0:
                        break
                    self._ack_cv.wait(timeout=min(remaining, 0.05))
        return None

    def param_set(
        self, name: str, value: float, param_type: int, *, timeout_s: float = 1.0, retries: int = 3
    ) -> float | None:
        """PARAM_SET until a PARAM_VALUE of ``name`` arrives; the value it reports, or None."""
        for _ in range(retries):
            sent_at = self._clock()
            self.send(
                self.mav.param_set_encode(
                    self.target_system, AUTOPILOT_COMPONENT, name.encode(), value, param_type
                )
            )
            answer = self._wait_answer(self._params, name, sent_at, timeout_s)
            if answer is not None:
                return answer
        return None

    def message_interval(self, msg_id: int, *, timeout_s: float = 0.5) -> float | None:
        """The interval (us) the autopilot streams ``msg_id`` at (MAV_CMD_GET_MESSAGE_INTERVAL,
        answered by MESSAGE_INTERVAL: -1 disabled, 0 not available), or None without an answer."""
        sent_at = self._clock()
        self.send(
            self.mav.command_long_encode(
                self.target_system,
                AUTOPILOT_COMPONENT,
                mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL,
                0,
                float(msg_id),
                0,
                0,
                0,
                0,
                0,
                0,
            )
        )
        return self._wait_answer(self._intervals, msg_id, sent_at, timeout_s)

    def statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT from us (ground stations show it); cut to the message's 50 characters."""
        self.send(self.mav.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

    def param_read(self, name: str, *, timeout_s: float = 1.0, retries: int = 3) -> float | None:
        """PARAM_REQUEST_READ by name; the value the autopilot reports, or None."""
        for _ in range(retries):
            sent_at = self._clock()
            self.send(
                self.mav.param_request_read_encode(
                    self.target_system, AUTOPILOT_COMPONENT, name.encode(), -1
                )
            )
            answer = self._wait_answer(self._params, name, sent_at, timeout_s)
            if answer is not None:
                return answer
        return None

    def _wait_answer(
        self, answers: Mapping[K, tuple[float, float]], key: K, sent_at: float, timeout_s: float
    ) -> float | None:
        """The value ``answers[key]`` received after ``sent_at`` (the receive thread fills it and
        notifies), or None after ``timeout_s``."""
        deadline = sent_at + timeout_s
        with self._ack_cv:
            while True:
                got = answers.get(key)
                if got is not None and got[1] >= sent_at:
                    return got[0]
                remaining = deadline - self._clock()
                if remaining <= 0:
                    return None
                self._ack_cv.wait(timeout=min(remaining, 0.05))

    def _hb_loop(self) -> None:
        while not self._stop.is_set():
            self.send(
                self.mav.heartbeat_encode(
                    mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                    mavlink2.MAV_AUTOPILOT_INVALID,
                    0,
                    0,
                    mavlink2.MAV_STATE_ACTIVE,
                )
            )
            self._stop.wait(1.0)

    def _rx_loop(self) -> None:
        while not self._stop.is_set():
            try:
                msgs = self._ep.receive(0.05)
            except OSError:
                if self._stop.is_set():
                    return
                continue
            for msg in msgs:
                self._handle(msg)

    def _count(self, reason: str) -> None:
        self.counters.by_reason[reason] = self.counters.by_reason.get(reason, 0) + 1

    def _handle(self, msg: Any) -> None:
        now = self._clock()
        name = msg.get_type()
        if name == "BAD_DATA":
            self.counters.bad_data += 1
            self._count("bad_data")
            return
        if (msg.get_srcSystem(), msg.get_srcComponent()) != (
            self.target_system,
            AUTOPILOT_COMPONENT,
        ):
            self.counters.foreign_messages += 1
            self._count(f"foreign:{msg.get_srcSystem()}/{msg.get_srcComponent()}")
            return
        if name == "COMMAND_ACK" and getattr(msg, "target_system", 0) not in (
            0,
            self._ep.mav.srcSystem,
        ):
            self.counters.foreign_messages += 1
            self._count("ack_for_other")
            return
        self.counters.received += 1
        with self._lock:
            updated, stale = apply_message(self._telemetry, msg, now)
            self._telemetry = updated
            if stale:
                self.counters.stale_telemetry += 1
            if name == "COMMAND_ACK":
                self._acks.append(CommandAck(int(msg.command), int(msg.result), now))
                self._ack_cv.notify_all()
            elif name == "MESSAGE_INTERVAL":
                self._intervals[int(msg.message_id)] = (float(msg.interval_us), now)
                self._ack_cv.notify_all()
            elif name == "PARAM_VALUE":
                raw = msg.param_id
                pid = (raw if isinstance(raw, str) else str(raw)).rstrip("\x00")
                self._params[pid] = (float(msg.param_value), now)
                self._ack_cv.notify_all()
        if name == "STATUSTEXT" and self._on_statustext is not None:
            raw = msg.text
            text = (raw if isinstance(raw, str) else str(raw)).rstrip("\x00")
            self._on_statustext(int(msg.severity), text)


def apply_message(t: Telemetry, msg: Any, now_s: float) -> tuple[Telemetry, bool]:
    """The telemetry after one autopilot message; True when it was stale (reordered)."""
    t = replace(t, any_rx_s=now_s)
    name = msg.get_type()
    if name == "HEARTBEAT":
        if msg.type in (mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER):
            return t, False
        return (
            replace(
                t,
                heartbeat_rx_s=now_s,
                base_mode=int(msg.base_mode),
                custom_mode=int(msg.custom_mode),
                system_status=int(msg.system_status),
                autopilot_type=int(msg.autopilot),
            ),
            False,
        )
    if name == "LOCAL_POSITION_NED":
        boot = int(msg.time_boot_ms)
        reboots = t.reboots
        if 0 <= boot < t.position_boot_ms:
            if t.position_boot_ms - boot <= REBOOT_BACKSTEP_MS:
                return t, True
            reboots += 1
        return (
            replace(
                t,
                position_ned_m=np.array([msg.x, msg.y, msg.z], dtype=np.float64),
                velocity_ned_m_s=np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64),
                position_rx_s=now_s,
                position_boot_ms=boot,
                reboots=reboots,
            ),
            False,
        )
    if name == "ATTITUDE_QUATERNION":
        q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=np.float64)
        return replace(t, attitude_q_ned_frd=q, attitude_rx_s=now_s), False
    if name == "EXTENDED_SYS_STATE":
        return replace(t, landed_state=int(msg.landed_state)), False
    if name == "GPS_GLOBAL_ORIGIN":
        origin = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        return replace(t, gps_origin=origin, origin_from_home=False), False
    if name == "HOME_POSITION" and (t.gps_origin is None or t.origin_from_home):
        # HOME_POSITION's lat/lon/alt less its local (x, y, z) is the origin; the service asks for
        # it only where GPS_GLOBAL_ORIGIN does not come, and at the origin x = y = z = 0
        home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        if (msg.x, msg.y, msg.z) == (0.0, 0.0, 0.0):
            return replace(t, gps_origin=home, origin_from_home=True), False
        return t, False
    if name == "GLOBAL_POSITION_INT":
        fix = (msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
        return replace(t, global_position=fix, global_position_boot_ms=int(msg.time_boot_ms)), False
    return t, False
