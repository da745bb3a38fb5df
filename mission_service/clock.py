"""The clock the service's threads and adapters are handed (never a global ``time`` call).

``monotonic()`` drives deadlines and ages (the mission clock is it minus the start),
``wall()`` is Unix time (for stamps and the log's ``unix_time``), ``sleep()`` waits.
:class:`SystemClock` is the real one; tests hand a clock whose time they control.
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """What the service needs of time."""

    def monotonic(self) -> float:
        """Seconds on a clock that never goes back."""
        ...

    def wall(self) -> float:
        """Unix time, seconds."""
        ...

    def sleep(self, seconds: float) -> None:
        """Wait ``seconds``."""
        ...


class SystemClock:
    """``time.monotonic``, ``time.time`` and ``time.sleep``."""

    def monotonic(self) -> float:
        """``time.monotonic()``."""
        return time.monotonic()

    def wall(self) -> float:
        """``time.time()``."""
        return time.time()

    def sleep(self, seconds: float) -> None:
        """``time.sleep(seconds)``."""
        time.sleep(max(seconds, 0.0))
