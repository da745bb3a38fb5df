"""The stub's MAVLink 2 signing (https://mavlink.io/en/guide/message_signing.html).

Key: 32 bytes, from ``--signing-key-file`` (64 hex digits, whitespace around them ignored, or
the 32 raw bytes) or ``--signing-key-env VAR`` (64 hex digits); never printed.

A signed frame ends with ``link_id (1) | timestamp (6, little-endian, 10 us since 2015-01-01)
| signature (6)``, the signature being the first 6 bytes of ``SHA-256(key + frame without it)``.
:class:`StubSigning` is the check pymavlink calls on each signed frame and its
``allow_unsigned_callback``: the signature is compared in constant time first, and only a right
one may then pass the replay rule (its timestamp above the last accepted on its stream ``(link,
system, component)``, a new stream at most 60 s behind ours) and advance that stream.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sitl_stub.errors import StubInputError

KEY_BYTES = 32
EPOCH_2015_UNIX_S = 1_420_070_400.0
NEW_STREAM_BEHIND = 60 * 100_000
"""A new stream may start 60 s (in 10 us units) behind our own timestamp."""


def read_key(
    key_file: Path | None, key_env: str | None, environ: Mapping[str, str]
) -> bytes | None:
    """The signing key the flags name (None without one); StubInputError, without key bytes."""
    if key_file is not None:
        try:
            raw = key_file.read_bytes()[:4097]
        except OSError as err:
            raise StubInputError(f"--signing-key-file {key_file}: {err.strerror}") from None
        return _parse(raw, f"--signing-key-file {key_file}", raw_ok=True)
    if key_env is not None:
        text = environ.get(key_env)
        if text is None:
            raise StubInputError(f"--signing-key-env {key_env}: the variable is not set")
        return _parse(text.encode(), f"--signing-key-env {key_env}", raw_ok=False)
    return None


def _parse(raw: bytes, source: str, *, raw_ok: bool) -> bytes:
    digits = raw.strip()
    if re.fullmatch(rb"[0-9a-fA-F]{64}", digits):
        return bytes.fromhex(digits.decode())
    if raw_ok and len(raw) == KEY_BYTES:
        return raw
    raise StubInputError(
        f"{source}: not a key (64 hex digits{' or 32 raw bytes' if raw_ok else ''})"
    )


@dataclass
class SignatureCounters:
    """Incoming frames refused by the signing rules."""

    unsigned_rejected: int = 0
    bad_signature_rejected: int = 0
    """Wrong key, tampered, replayed or too old."""


class StubSigning:
    """Signs what the stub sends and judges what it receives (see the module docstring)."""

    def __init__(self, key: bytes, *, require: bool) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"a MAVLink signing key has {KEY_BYTES} bytes")
        self.key = key
        self.require = require
        self.counters = SignatureCounters()
        self._last_bad = 0

    def attach(self, tx: Any, rx: Any) -> None:
        """Sign everything ``tx`` packs; check everything ``rx`` parses."""
        stamp = int((max(time.time(), EPOCH_2015_UNIX_S) - EPOCH_2015_UNIX_S) * 100_000)
        for codec, sign in ((tx, True), (rx, False)):
            codec.signing.secret_key = self.key
            codec.signing.sign_outgoing = sign
            codec.signing.timestamp = stamp
        rx.signing.allow_unsigned_callback = self._unsigned_or_bad
        rx.check_signature = lambda frame, system, component: self._verify(
            rx.signing, bytes(frame), system, component
        )

    def _verify(self, state: Any, frame: bytes, system: int, component: int) -> bool:
        digest = hashlib.sha256(self.key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(digest, frame[-6:]):
            return False
        stamp = int.from_bytes(frame[-12:-6], "little")
        stream = (frame[-13], system, component)
        last: int | None = state.stream_timestamps.get(stream)
        ours = int(state.timestamp)
        fresh = stamp > last if last is not None else stamp + NEW_STREAM_BEHIND >= ours
        if fresh:
            state.stream_timestamps[stream] = stamp
            state.timestamp = max(ours, stamp)
        return fresh

    def _unsigned_or_bad(self, mav: Any, msg_id: int) -> bool:
        """pymavlink asks after a failed check (its badsig_count just went up) or for an
        unsigned frame; only the latter, and only when signing is not required, passes."""
        bad = int(mav.signing.badsig_count)
        if bad != self._last_bad:
            self._last_bad = bad
            self.counters.bad_signature_rejected += 1
            return False
        if self.require:
            self.counters.unsigned_rejected += 1
            return False
        return True


def is_refused(msg: Any) -> bool:
    """True for the BAD_DATA pymavlink makes of a frame the signing rules refused."""
    return bool(msg.get_type() == "BAD_DATA" and getattr(msg, "reason", "") == "Invalid signature")
