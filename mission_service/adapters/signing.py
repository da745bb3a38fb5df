"""Shared secrets (MAVLink 2 signing, threat-report HMAC) and MAVLink signing policy.

Keys come from a file or an environment variable, never both. Their bytes never appear in a
log line, an exception or a ``repr``: errors name the file or variable and the rule broken.

* A key file holds the key as hex digits (surrounding whitespace ignored) or, when it is not
  hex, as exactly 32 raw bytes; an environment variable holds hex digits.
* MAVLink signing keys are 32 bytes (64 hex digits), as MAVLink 2 defines them; threat HMAC
  keys are at least 16 bytes (32 hex digits).
* A key file that its group or others may read or write (``mode & 0o077``, checked on the file
  opened, after symlinks) is warned about, naming the file; with ``strict`` (``[zenoh]
  strict_key_permissions``, ``[mavlink] strict_key_permissions``) it is refused (InputError).

MAVLink 2 signing (https://mavlink.io/en/guide/message_signing.html): the signature is the first
6 bytes of ``SHA-256(secret_key + header + payload + CRC + link_id + timestamp)``; the timestamp
counts 10 microseconds since 2015-01-01 00:00 UTC. A message is accepted when its signature is
right and its timestamp is newer than the last one accepted on its stream ``(link_id, system,
component)``; a new stream must be at most 60 s behind the receiver's own timestamp (pymavlink's
rules). Unlike pymavlink's ``check_signature``, the signature is verified (in constant time)
*before* the stream's timestamp is advanced, so a forged message with a far-future timestamp
cannot lock a genuine sender out.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import re
import stat
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mission_service.errors import InputError

MAVLINK_KEY_BYTES = 32
"""A MAVLink 2 signing key is 32 bytes."""

RAW_KEY_BYTES = 32
"""A key file of exactly this many bytes that is not hex digits is the raw key."""

MIN_HMAC_KEY_BYTES = 16
"""The shortest threat-report HMAC key accepted."""

SIGNING_EPOCH_UNIX_S = 1420070400.0
"""2015-01-01 00:00:00 UTC, the origin of MAVLink 2 signing timestamps."""

NEW_STREAM_WINDOW = 6_000_000
"""A new stream may start at most this many timestamp units (10 us: 60 s) behind ours."""

MAX_KEY_FILE_BYTES = 4096
"""A key file larger than this is not a key file."""

_HEX_RE = re.compile(rb"(?:[0-9a-fA-F]{2})+")

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SecretKey:
    """Key bytes that never show in ``repr`` or ``str``."""

    value: bytes = field(repr=False)
    source: str
    """Where it came from (a file path or ``$VARIABLE``), for messages."""


def _decode(raw: bytes, source: str, *, raw_ok: bool, min_bytes: int, exact: bool) -> bytes:
    """Hex digits first (whitespace around them ignored), else ``RAW_KEY_BYTES`` raw bytes."""
    text = raw.strip()
    if _HEX_RE.fullmatch(text) is not None:
        key = bytes.fromhex(text.decode("ascii"))
        if len(key) < min_bytes or (exact and len(key) != min_bytes):
            need = f"exactly {min_bytes}" if exact else f"at least {min_bytes}"
            raise InputError(f"{source}: the key has {len(key)} bytes, needs {need}")
        return key
    if raw_ok and len(raw) == RAW_KEY_BYTES:
        return raw
    need = f"{2 * min_bytes} hex digits" if exact else f"at least {2 * min_bytes} hex digits"
    raw_form = f" or {RAW_KEY_BYTES} raw bytes" if raw_ok else ""
    raise InputError(f"{source}: not a key ({need}{raw_form})")


def load_key(
    key_file: Path | None,
    key_env: str | None,
    environ: Mapping[str, str],
    *,
    labels: tuple[str, str],
    min_bytes: int,
    exact: bool,
    strict: bool = False,
) -> SecretKey | None:
    """The key named by ``key_file`` or ``key_env`` (None when neither is set).

    ``labels`` name the two settings in messages (``("mavlink.signing_key_file",
    "mavlink.signing_key_env")``); ``exact`` asks for exactly ``min_bytes`` bytes. InputError
    for both set, an unreadable file, an unset variable or a malformed key, and with ``strict``
    a file its group or others may read or write (else a warning); the message never holds key
    material.
    """
    if key_file is not None and key_env is not None:
        raise InputError(f"{labels[0]} and {labels[1]}: set only one of them")
    if key_file is not None:
        source = f"{labels[0]} {key_file}"
        try:
            with key_file.open("rb") as handle:
                _check_mode(os.fstat(handle.fileno()).st_mode, source, strict)
                raw = handle.read(MAX_KEY_FILE_BYTES + 1)
        except OSError as err:
            raise InputError(f"{source}: cannot read: {err.strerror}") from None
        if len(raw) > MAX_KEY_FILE_BYTES:
            raise InputError(f"{source}: not a key (over {MAX_KEY_FILE_BYTES} bytes)")
        value = _decode(raw, source, raw_ok=True, min_bytes=min_bytes, exact=exact)
        return SecretKey(value, str(key_file))
    if key_env is not None:
        source = f"{labels[1]} ${key_env}"
        text = environ.get(key_env)
        if text is None:
            raise InputError(f"{source}: the variable is not set")
        value = _decode(text.encode(), source, raw_ok=False, min_bytes=min_bytes, exact=exact)
        return SecretKey(value, f"${key_env}")
    return None


def _check_mode(mode: int, source: str, strict: bool) -> None:
    """Warn about (or with ``strict`` refuse) a key file open to its group or others."""
    if mode & 0o077 == 0:
        return
    problem = (
        f"{source}: the key file may be read or written by its group or others "
        f"(mode {stat.S_IMODE(mode):04o})"
    )
    if strict:
        raise InputError(f"{problem}: refused (strict_key_permissions); chmod 600 it")
    log.warning("%s; chmod 600 it", problem)


def signing_timestamp(unix_s: float) -> int:
    """MAVLink 2 signing timestamp of a Unix time: ``(unix_s - 2015-01-01) / 10 us``."""
    return int((max(unix_s, SIGNING_EPOCH_UNIX_S) - SIGNING_EPOCH_UNIX_S) * 100_000)


@dataclass
class SignatureCounters:
    """Incoming messages refused (or let through) by the signing policy."""

    unsigned_rejected: int = 0
    bad_signature_rejected: int = 0
    """Wrong key, tampered, replayed or too old (pymavlink counts all of these as bad)."""
    unsigned_accepted: int = 0


class SignaturePolicy:
    """pymavlink's ``allow_unsigned_callback``: decides on unsigned and badly signed messages.

    pymavlink calls it for an unsigned message, and for a signed one whose check failed (just
    after incrementing ``signing.badsig_count``, which is how the two cases are told apart). A
    bad signature is always refused; an unsigned message is refused when signing is required.
    """

    def __init__(self, require: bool) -> None:
        self.require = require
        self.counters = SignatureCounters()
        self._badsig_seen = 0

    def __call__(self, mav: Any, msg_id: int) -> bool:
        badsig = int(mav.signing.badsig_count)
        bad, self._badsig_seen = badsig != self._badsig_seen, badsig
        if bad:
            self.counters.bad_signature_rejected += 1
            return False
        if self.require:
            self.counters.unsigned_rejected += 1
            return False
        self.counters.unsigned_accepted += 1
        return True


def _check_signature(mav: Any, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """pymavlink's timestamp rules, applied only once the signature has been verified."""
    signing = mav.signing
    expected = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
    if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
        return False
    low, high = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
    timestamp = low + (high << 32)
    stream = (msgbuf[-13], src_system, src_component)
    last = signing.stream_timestamps.get(stream)
    if last is not None and timestamp <= last:
        return False
    if last is None and timestamp + NEW_STREAM_WINDOW < signing.timestamp:
        return False
    signing.stream_timestamps[stream] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    return True


def enable_signing(
    mav: Any,
    key: bytes,
    *,
    unix_s: float,
    link_id: int = 0,
    sign_outgoing: bool,
    policy: SignaturePolicy | None,
) -> None:
    """Give a pymavlink codec the key; its timestamp starts at ``unix_s``.

    ``sign_outgoing`` signs what it packs; ``policy`` (for a parsing codec) judges unsigned and
    badly signed incoming messages, which pymavlink then turns into ``BAD_DATA`` with the reason
    ``Invalid signature``.
    """
    if len(key) != MAVLINK_KEY_BYTES:
        raise ValueError(f"a MAVLink signing key has {MAVLINK_KEY_BYTES} bytes")
    mav.signing.secret_key = key
    mav.signing.link_id = link_id
    mav.signing.sign_outgoing = sign_outgoing
    mav.signing.timestamp = signing_timestamp(unix_s)
    mav.signing.allow_unsigned_callback = policy
    mav.check_signature = lambda buf, system, component: _check_signature(
        mav, buf, system, component
    )


def is_signature_rejection(msg: Any) -> bool:
    """True for the ``BAD_DATA`` pymavlink makes of a message the signing policy refused."""
    return bool(msg.get_type() == "BAD_DATA" and getattr(msg, "reason", "") == "Invalid signature")
