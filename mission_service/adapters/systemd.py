"""systemd's notify protocol, spoken directly (``sd_notify(3)``): one datagram per message on the
AF_UNIX socket named by ``$NOTIFY_SOCKET`` (a leading ``@`` is Linux's abstract namespace).

The service says ``READY=1`` once its link and sessions are up and ``WATCHDOG=1`` at least every
half of ``$WATCHDOG_USEC`` while its control loop is healthy (``Type=notify``, ``WatchdogSec=``).
Without ``$NOTIFY_SOCKET`` (not under systemd) every call does nothing. A failed send is
ignored: the watchdog then restarts the service, which is what it is for.
"""

from __future__ import annotations

import contextlib
import math
import socket
from collections.abc import Mapping


class Notifier:
    """``notify("READY=1")``; ``watchdog_interval_s`` is half of ``$WATCHDOG_USEC`` (or None)."""

    def __init__(self, environ: Mapping[str, str]) -> None:
        path = environ.get("NOTIFY_SOCKET", "")
        self._address = "\0" + path[1:] if path.startswith("@") else path
        self._sock: socket.socket | None = None
        if path:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._sock.setblocking(False)  # a slow or absent reader never blocks the service
        usec = environ.get("WATCHDOG_USEC", "")
        interval = int(usec) / 2e6 if usec.isdigit() and int(usec) > 0 else math.nan
        self.watchdog_interval_s: float | None = None if math.isnan(interval) else interval

    @property
    def enabled(self) -> bool:
        """True under systemd (``$NOTIFY_SOCKET`` set)."""
        return self._sock is not None

    def notify(self, message: str) -> None:
        """Send one state line (``READY=1``, ``WATCHDOG=1``, ``STATUS=...``, ``STOPPING=1``)."""
        if self._sock is None:
            return
        with contextlib.suppress(OSError):
            self._sock.sendto(message.encode(), self._address)

    def close(self) -> None:
        """Close the socket (idempotent)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
