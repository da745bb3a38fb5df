"""A token bucket: at most ``burst`` events at once and ``rate_per_s`` on average.

The bucket holds ``tokens`` (at most ``burst``, full at the start); between two calls it gains
``rate_per_s * (now_s - last_s)``; an event is allowed when a whole token is there to take. Over
any interval of ``T`` seconds it allows at most ``burst + rate_per_s * T`` events. The caller
passes the time (any monotonic clock), so the bucket itself reads none.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class TokenBucket:
    """Explicit mutable state; not thread-safe (the caller holds its own lock)."""

    rate_per_s: float
    burst: float
    _tokens: float = field(init=False, repr=False)
    _last_s: float | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if not (self.rate_per_s > 0.0 and self.burst >= 1.0):
            raise ValueError("a token bucket needs rate_per_s > 0 and burst >= 1")
        self._tokens = self.burst

    def take(self, now_s: float) -> bool:
        """True (and one token taken) when an event at ``now_s`` is allowed."""
        if self._last_s is not None and now_s > self._last_s:
            gained = (now_s - self._last_s) * self.rate_per_s
            self._tokens = min(self.burst, self._tokens + gained)
        if self._last_s is None or now_s > self._last_s:
            self._last_s = now_s
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True
