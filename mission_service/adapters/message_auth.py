"""Signed messages at the edges: a thread-safe verifier, a signer's sequence, rate-limited logs.

The scheme (canonical form, replay rule) is :mod:`mission_service.core.signed`. This module adds
what needs a lock, a clock, a file or a logger:

* :class:`Authenticator`: decode, check the tag and the stamp, then the sender's ``seq``, under
  one lock (Zenoh calls back on several threads). The bus uses one for threat PUTs and DELETEs;
  the command queryable uses another, with the command key::

      auth = Authenticator(command_key)
      verdict = auth.check("get", str(query.key_expr), query.payload.to_bytes(), time.time())
      if isinstance(verdict, Rejection): refuse with verdict.reason
      else: validate verdict.body (the command without its signature fields)

* :class:`SeqFile`: a signer's ``seq``, persisted across restarts of the CLI (below);
* :func:`sign_for_sending`: what ``mission-service threat add|remove`` (and ``command``) send;
* :class:`RejectionLog`: counts every rejection by reason, logs at most a few lines a second.

A signer's ``seq`` is ``max(unix_time_us, last + 1)``, where ``last`` is the value recorded in a
small state file (``[zenoh] seq_file``, default ``$XDG_STATE_HOME/mission-service/seq``, else
``~/.local/state/mission-service/seq``) under an exclusive ``flock``, written and flushed before
the message leaves. The Unix time in microseconds keeps it increasing across machines sharing a
sender id and after the file is lost; the file keeps it increasing when the clock steps back
(NTP) and between two sends in the same microsecond or from concurrent processes.
"""

from __future__ import annotations

import fcntl
import getpass
import logging
import os
import re
import socket
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mission_service.core.rate_limit import TokenBucket
from mission_service.core.signed import (
    DEFAULT_MAX_SENDERS,
    MAX_SEQ,
    SIGNATURE_FIELDS,
    Operation,
    Rejection,
    ReplayGuard,
    Signature,
    check_signature,
    decode_object,
    sign_message,
)
from mission_service.core.threats import MAX_PAYLOAD_BYTES
from mission_service.errors import InputError

Clock = Callable[[], float]

DEFAULT_SENDER = "operator"
"""The sender id when neither ``[zenoh] sender`` nor a user and host name give one."""

MAX_SEQ_FILE_BYTES = 64
"""A sequence file holds one decimal integer."""


@dataclass(frozen=True)
class Verified:
    """An authenticated message: the decoded object as received, and its signature."""

    message: dict[str, Any]
    signature: Signature

    @property
    def body(self) -> dict[str, Any]:
        """The message without its signature fields (``sender``, ``seq``, ``stamp``, ``hmac``)."""
        return {k: v for k, v in self.message.items() if k not in SIGNATURE_FIELDS}


class Authenticator:
    """Verifies signed messages for one key; thread-safe.

    ``check`` decodes (at most ``max_bytes``), checks the signature and freshness
    (:func:`~mission_service.core.signed.check_signature`) and only then, under the lock, the
    sender's ``seq`` (:class:`~mission_service.core.signed.ReplayGuard`, at most ``max_senders``
    senders): nothing unauthenticated touches the replay memory.
    """

    def __init__(
        self,
        key: bytes,
        *,
        max_senders: int = DEFAULT_MAX_SENDERS,
        max_bytes: int = MAX_PAYLOAD_BYTES,
    ) -> None:
        self._key = key
        self._max_bytes = max_bytes
        self._guard = ReplayGuard(max_senders)
        self._lock = threading.Lock()

    def check(
        self,
        operation: Operation,
        key_expr: str,
        raw: bytes,
        received_unix_s: float,
        *,
        exact_fields: frozenset[str] | None = None,
    ) -> Verified | Rejection:
        """The verified message in ``raw`` (sent with ``operation`` on ``key_expr``), or why not.

        ``exact_fields``, when given, is the set of members the message must have (``schema``
        otherwise, checked before the replay memory is touched).
        """
        decoded = decode_object(raw, self._max_bytes)
        if isinstance(decoded, Rejection):
            return decoded
        signature = check_signature(
            decoded,
            operation=operation,
            key_expr=key_expr,
            key=self._key,
            received_unix_s=received_unix_s,
        )
        if isinstance(signature, Rejection):
            return signature
        if exact_fields is not None and set(decoded) != exact_fields:
            return Rejection("schema", f"expected the fields {sorted(exact_fields)}")
        with self._lock:
            replay = self._guard.admit(signature)
        return replay if replay is not None else Verified(decoded, signature)


def default_sender() -> str:
    """``user@host`` with every character outside ``[A-Za-z0-9_.@-]`` dropped, at most 64."""
    try:
        user = getpass.getuser()
    except (KeyError, OSError):
        user = ""
    raw = f"{user}@{socket.gethostname()}" if user else socket.gethostname()
    cleaned = re.sub(r"[^A-Za-z0-9_.@\-]", "", raw)[:64]
    return cleaned or DEFAULT_SENDER


def default_seq_file(environ: Mapping[str, str]) -> Path:
    """``$XDG_STATE_HOME/mission-service/seq``, else ``$HOME/.local/state/mission-service/seq``;
    InputError when neither variable is set (then ``[zenoh] seq_file`` must be)."""
    if state := environ.get("XDG_STATE_HOME"):
        return Path(state) / "mission-service" / "seq"
    if home := environ.get("HOME"):
        return Path(home) / ".local" / "state" / "mission-service" / "seq"
    raise InputError("zenoh.seq_file: not set, and neither $XDG_STATE_HOME nor $HOME is")


class SeqFile:
    """A signer's ``seq``: ``max(unix_clock() in us, last recorded + 1)``, recorded (module doc)."""

    def __init__(self, path: Path, unix_clock: Clock = time.time) -> None:
        self.path = path
        self._unix_clock = unix_clock

    def next(self) -> int:
        """The next ``seq``, recorded in the file before it is returned.

        InputError naming the file when it cannot be created, read or written, or does not hold
        a decimal integer (a file edited by hand: delete it, the clock takes over).
        """
        where = f"zenoh.seq_file {self.path}"
        try:
            self.path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        except OSError as err:
            raise InputError(f"{where}: cannot open: {err.strerror}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            text = os.read(fd, MAX_SEQ_FILE_BYTES + 1).strip()
            if text and (len(text) > MAX_SEQ_FILE_BYTES or not text.isdigit()):
                raise InputError(f"{where}: does not hold a sequence number; delete it")
            last = int(text) if text else 0
            seq = max(int(self._unix_clock() * 1e6), last + 1)
            if seq > MAX_SEQ:
                raise InputError(f"{where}: the sequence is exhausted (above 2**53 - 1)")
            os.lseek(fd, 0, os.SEEK_SET)
            os.ftruncate(fd, 0)
            os.write(fd, f"{seq}\n".encode())
            os.fsync(fd)
        except OSError as err:
            raise InputError(f"{where}: cannot update: {err.strerror}") from None
        finally:
            os.close(fd)  # also releases the lock
        return seq


def sign_for_sending(
    message: Mapping[str, Any],
    *,
    operation: Operation,
    key_expr: str,
    key: bytes,
    sender: str,
    seq_source: Callable[[], int],
    unix_clock: Clock = time.time,
) -> dict[str, Any]:
    """``message`` signed for ``operation`` on ``key_expr``, stamped now, with the next ``seq``.

    InputError for a sender that is not 1 to 64 of ``[A-Za-z0-9_.@-]`` or a message that cannot
    be signed (a non-finite number, an integer beyond 2**53 - 1).
    """
    try:
        return sign_message(
            message,
            operation=operation,
            key_expr=key_expr,
            key=key,
            sender=sender,
            seq=seq_source(),
            stamp=unix_clock(),
        )
    except ValueError as err:
        raise InputError(f"cannot sign the message on {key_expr}: {err}") from None


class RejectionLog:
    """Counts rejected messages by reason and logs at most ``lines_per_s`` lines (burst ``burst``).

    A line left out is counted; the next line logged says how many were. Thread-safe.
    """

    def __init__(
        self,
        logger: logging.Logger,
        what: str,
        *,
        lines_per_s: float = 1.0,
        burst: int = 10,
        clock: Clock = time.monotonic,
    ) -> None:
        self._logger = logger
        self._what = what
        self._bucket = TokenBucket(lines_per_s, burst)
        self._clock = clock
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._unlogged = 0
        self.unlogged_total = 0
        """Rejections counted but not logged, since the log was made."""

    def note(self, rejection: Rejection, where: str) -> None:
        """Count ``rejection`` (of a message on ``where``) and log it if the rate allows."""
        with self._lock:
            self._counts[rejection.reason] = self._counts.get(rejection.reason, 0) + 1
            if not self._bucket.take(self._clock()):
                self._unlogged += 1
                self.unlogged_total += 1
                return
            left_out, self._unlogged = self._unlogged, 0
        more = f" ({left_out} more rejections not logged)" if left_out else ""
        self._logger.warning(
            "%s rejected on %r: %s %s%s",
            self._what,
            where[:120],
            rejection.reason,
            rejection.detail[:200],
            more,
        )

    def counts(self) -> dict[str, int]:
        """Rejections by reason since the log was made."""
        with self._lock:
            return dict(self._counts)
