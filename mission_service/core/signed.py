"""Signed messages: one HMAC-SHA256 scheme for threat PUTs, threat DELETEs and operator commands.

A signed message is a JSON object that carries, besides its own fields:

* ``"sender"``: who signed it, 1 to 64 of letters, digits, ``-``, ``_``, ``.``, ``@``;
* ``"seq"``: an integer, ``1 <= seq <= 2**53 - 1``, strictly increasing per sender;
* ``"stamp"``: the Unix time of signing, in seconds (a JSON number);
* ``"hmac"``: 64 hex digits, ``HMAC-SHA256(key, signing_input)``.

It travels as the payload of a PUT (a threat report), as the attachment of a DELETE (the object
``{"sender", "seq", "stamp", "hmac"}`` alone) or as the payload of a GET (a command). The signed
bytes bind the operation and the full key expression, prefix included::

    signing_input = "mission-service/hmac-v1" LF OPERATION LF KEY_EXPR LF JCS(message - "hmac")

in UTF-8, where LF is the byte 0x0A, OPERATION is ``put``, ``delete`` or ``get``, KEY_EXPR the key
expression the message was sent on (``fleet/threats/t1``, ``fleet/vehicles/uav1/command``) and
JCS the JSON Canonicalization Scheme of RFC 8785 applied to the message without its ``hmac``
member: members sorted by their names' UTF-16 code units, no whitespace, strings with only the
escapes JSON requires (``\\"``, ``\\\\``, ``\\b \\f \\n \\r \\t``, other controls as ``\\u00xx``)
and every other character as itself in UTF-8, numbers as ECMAScript's ``Number.prototype.
toString`` writes the IEEE 754 double (``5``, ``1.5``, ``1e+21``, ``1e-7``; JavaScript's
``JSON.stringify`` already writes them so). The tag is compared in constant time, in either case.

Why JCS rather than signing the given bytes verbatim: the signature fields live inside the object
they sign (the contract's ``sender`` field, and the ``stamp`` a threat report's expiry counts
from), so no byte string on the wire can be both what is signed and what carries the tag; the
receiver re-serialises the decoded object. JCS is the one such canonical form with independent
implementations in many languages, and it leaves the sender free in member order and whitespace.
Two restrictions on top of RFC 8785 (both I-JSON, RFC 7493): an integer outside
``±(2**53 - 1)`` (which a double cannot hold exactly, so two values would share a tag) and a
string that is not valid Unicode (a lone surrogate) cannot be signed; a message holding one is
rejected. Binding OPERATION means a signed DELETE cannot be replayed as a PUT or a command on the
same key, and KEY_EXPR that a message signed for one threat, vehicle or prefix cannot be moved to
another.

Freshness and replays. ``stamp`` must lie within :data:`MAX_STAMP_SKEW_S` of the receiver's Unix
time (``stale`` otherwise), and ``seq`` must be above the last ``seq`` accepted from the same
sender (:class:`ReplayGuard`; ``replay`` otherwise). The guard remembers at most ``max_senders``
senders; a new sender beyond that is refused (``senders``), never an old one forgotten (which
would re-open its replays). The memory is per process: in the first minute after a receiver
starts, a message recorded in the minute before can be replayed once, unless a newer one from
its sender has arrived since the start.

Rejection reasons of :func:`check_signature`: ``hmac`` (a signature field missing or malformed, a
message that cannot be canonicalised, a tag that does not verify) and ``stale``; of
:class:`ReplayGuard`: ``replay`` and ``senders``; of :func:`decode_object`: ``too_large``,
``not_utf8``, ``not_json``, ``not_object``, ``duplicate_key``.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

Operation = Literal["put", "delete", "get"]
"""The Zenoh operation a message is signed for."""

SIGNATURE_DOMAIN = "mission-service/hmac-v1"
"""The first line of every signing input (a version, so that a later scheme cannot be confused)."""

HMAC_FIELD = "hmac"
SIGNATURE_FIELDS = frozenset({"sender", "seq", "stamp", HMAC_FIELD})
"""The members a signature adds to a message."""

MAX_SEQ = 2**53 - 1
"""The largest ``seq`` (and the largest integer magnitude that can be signed)."""

SENDER_RE = re.compile(r"[A-Za-z0-9_.@\-]{1,64}")
"""A sender id, matched with ``fullmatch``."""

MAX_STAMP_SKEW_S = 60.0
"""A signed message's ``stamp`` may differ from the receipt's Unix time by at most this."""

DEFAULT_MAX_SENDERS = 64
"""Senders a :class:`ReplayGuard` remembers."""

DECODE_REASONS = frozenset({"too_large", "not_utf8", "not_json", "not_object", "duplicate_key"})
"""The rejection reasons of :func:`decode_object`."""

_TAG_RE = re.compile(r"[0-9a-fA-F]{64}")


@dataclass(frozen=True)
class Rejection:
    """Why a message was not accepted: a short ``reason`` (a counter's name) and a detail."""

    reason: str
    detail: str = ""


# --- decoding -----------------------------------------------------------------------------------


class _DuplicateKeyError(ValueError):
    pass


def _reject_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKeyError(key)
        out[key] = value
    return out


def decode_object(payload: bytes, max_bytes: int) -> dict[str, Any] | Rejection:
    """The JSON object in ``payload``; never raises, whatever the bytes.

    ``too_large`` beyond ``max_bytes`` (checked before decoding, so a huge or deeply nested payload
    costs nothing), ``not_utf8``, ``not_json`` (also nesting deeper than the decoder's recursion
    limit, and integers of more digits than Python converts), ``not_object``, ``duplicate_key``.
    """
    if len(payload) > max_bytes:
        return Rejection("too_large", f"{len(payload)} bytes > {max_bytes}")
    try:
        text = payload.decode("utf-8")
    except UnicodeDecodeError:
        return Rejection("not_utf8", "payload is not UTF-8")
    try:
        data = json.loads(text, object_pairs_hook=_reject_duplicates)
    except _DuplicateKeyError as err:
        return Rejection("duplicate_key", f"field {str(err)[:80]!r} appears twice")
    except (ValueError, RecursionError):
        return Rejection("not_json", "payload is not JSON")
    if not isinstance(data, dict):
        return Rejection("not_object", f"payload is a JSON {type(data).__name__}, not an object")
    return data


# --- RFC 8785 -----------------------------------------------------------------------------------

_ESCAPES = {
    "\b": "\\b",
    "\t": "\\t",
    "\n": "\\n",
    "\f": "\\f",
    "\r": "\\r",
    '"': '\\"',
    "\\": "\\\\",
}
_MUST_ESCAPE = re.compile(r'["\\\x00-\x1f]')


def _string(text: str) -> str:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise ValueError("a string is not valid Unicode (lone surrogate)") from None
    return '"' + _MUST_ESCAPE.sub(lambda m: _ESCAPES.get(m[0], f"\\u{ord(m[0]):04x}"), text) + '"'


def es_number(value: float) -> str:
    """ECMAScript's ``Number.prototype.toString`` of a finite double (RFC 8785 section 3.2.2.3).

    With the shortest digit string ``s`` of ``k`` digits and ``n`` such that the value is
    ``0.s * 10**n`` (Python's ``repr`` gives the same shortest round-trip digits): ``k <= n <= 21``
    writes the digits and ``n - k`` zeros; ``0 < n <= 21`` puts the point after ``n`` digits;
    ``-6 < n <= 0`` writes ``0.`` then ``-n`` zeros and the digits; otherwise an exponent
    ``e+N`` / ``e-N`` of ``n - 1``, after the first digit (and ``.`` and the rest when ``k > 1``).
    Negative zero is ``0``. ValueError for NaN and infinities.
    """
    if not math.isfinite(value):
        raise ValueError("NaN and infinities cannot be signed")
    if value == 0.0:
        return "0"
    if value < 0.0:
        return "-" + es_number(-value)
    mantissa, _, exponent = repr(value).partition("e")
    whole, _, fraction = mantissa.partition(".")
    digits = whole + fraction
    n = len(whole) + (int(exponent) if exponent else 0)
    significant = digits.lstrip("0")
    n -= len(digits) - len(significant)
    digits = significant.rstrip("0")
    k = len(digits)
    if k <= n <= 21:
        return digits + "0" * (n - k)
    if 0 < n <= 21:
        return digits[:n] + "." + digits[n:]
    if -6 < n <= 0:
        return "0." + "0" * -n + digits
    exp = f"e{'+' if n > 0 else '-'}{abs(n - 1)}"
    return (digits if k == 1 else digits[0] + "." + digits[1:]) + exp


def canonical_json(value: Any) -> str:
    """RFC 8785 (JCS) text of a decoded JSON value (dict, list, str, int, float, bool, None).

    ValueError for what cannot be signed: NaN or infinite numbers, integers beyond
    :data:`MAX_SEQ` in magnitude, lone surrogates, other types. Nesting is the caller's bound
    (a decoded payload is already limited by the decoder's recursion limit).
    """
    if value is None:
        return "null"
    if value is True:
        return "true"
    if value is False:
        return "false"
    if isinstance(value, str):
        return _string(value)
    if isinstance(value, int):
        if abs(value) > MAX_SEQ:
            raise ValueError(f"integer beyond +-(2**53 - 1): {str(value)[:40]}")
        return es_number(float(value))
    if isinstance(value, float):
        return es_number(value)
    if isinstance(value, Mapping):
        names = sorted(value, key=lambda name: str(name).encode("utf-16-be", "surrogatepass"))
        if not all(isinstance(name, str) for name in names):
            raise ValueError("object member names must be strings")
        members = (f"{_string(name)}:{canonical_json(value[name])}" for name in names)
        return "{" + ",".join(members) + "}"
    if isinstance(value, list | tuple):
        return "[" + ",".join(canonical_json(item) for item in value) + "]"
    raise ValueError(f"a {type(value).__name__} is not a JSON value")


# --- signing and verifying ----------------------------------------------------------------------


def signing_input(operation: Operation, key_expr: str, message: Mapping[str, Any]) -> bytes:
    """The bytes the tag covers (module docstring): domain, operation, key expression, JCS."""
    body = {name: v for name, v in message.items() if name != HMAC_FIELD}
    text = "\n".join((SIGNATURE_DOMAIN, operation, key_expr, canonical_json(body)))
    return text.encode("utf-8")


def _tag(key: bytes, operation: Operation, key_expr: str, message: Mapping[str, Any]) -> str:
    return hmac.new(key, signing_input(operation, key_expr, message), hashlib.sha256).hexdigest()


def sign_message(
    message: Mapping[str, Any],
    *,
    operation: Operation,
    key_expr: str,
    key: bytes,
    sender: str,
    seq: int,
    stamp: float,
) -> dict[str, Any]:
    """``message`` with ``sender``, ``seq``, ``stamp`` and its ``hmac`` added (replacing any).

    ValueError for a malformed sender or seq, or a message that cannot be canonicalised.
    """
    if SENDER_RE.fullmatch(sender) is None:
        raise ValueError(f"sender {sender[:80]!r} is not 1 to 64 of [A-Za-z0-9_.@-]")
    if isinstance(seq, bool) or not isinstance(seq, int) or not 1 <= seq <= MAX_SEQ:
        raise ValueError(f"seq must be an integer in [1, 2**53 - 1], got {seq!r}")
    body = {**message, "sender": sender, "seq": seq, "stamp": stamp}
    body.pop(HMAC_FIELD, None)
    return {**body, HMAC_FIELD: _tag(key, operation, key_expr, body)}


@dataclass(frozen=True)
class Signature:
    """The verified signature fields of a message."""

    sender: str
    seq: int
    stamp: float


def check_signature(
    message: Mapping[str, Any],
    *,
    operation: Operation,
    key_expr: str,
    key: bytes,
    received_unix_s: float,
) -> Signature | Rejection:
    """The fields' forms, the tag (constant-time compare), then the stamp's freshness.

    Stateless: replays within the stamp window pass; :class:`ReplayGuard` stops them.
    """
    tag, sender, seq, stamp = (message.get(name) for name in ("hmac", "sender", "seq", "stamp"))
    if not isinstance(tag, str) or _TAG_RE.fullmatch(tag) is None:
        return Rejection("hmac", "missing or malformed hmac")
    if not isinstance(sender, str) or SENDER_RE.fullmatch(sender) is None:
        return Rejection("hmac", "missing or malformed sender")
    if isinstance(seq, bool) or not isinstance(seq, int) or not 1 <= seq <= MAX_SEQ:
        return Rejection("hmac", "missing or malformed seq")
    if isinstance(stamp, bool) or not isinstance(stamp, int | float) or not math.isfinite(stamp):
        return Rejection("hmac", "missing or malformed stamp")
    try:
        expected = _tag(key, operation, key_expr, message)
    except ValueError as err:
        return Rejection("hmac", f"cannot be canonicalised: {err}")
    if not hmac.compare_digest(expected, tag.lower()):
        return Rejection("hmac", "hmac does not verify")
    skew_s = received_unix_s - stamp
    if not abs(skew_s) <= MAX_STAMP_SKEW_S:
        return Rejection("stale", f"stamp is {skew_s:.1f} s from the receipt time")
    return Signature(sender, seq, float(stamp))


@dataclass
class ReplayGuard:
    """The last ``seq`` accepted from each sender (explicit state; not thread-safe).

    :meth:`admit` a signature only after :func:`check_signature` accepted it, so that nothing
    unauthenticated can move a sender's ``seq`` or take a sender's slot.
    """

    max_senders: int = DEFAULT_MAX_SENDERS
    _last: dict[str, int] = field(default_factory=dict, init=False, repr=False)

    def admit(self, signature: Signature) -> Rejection | None:
        """None (and ``seq`` remembered) when ``seq`` is above the sender's last one."""
        last = self._last.get(signature.sender)
        if last is None and len(self._last) >= self.max_senders:
            return Rejection("senders", f"{self.max_senders} senders already known")
        if last is not None and signature.seq <= last:
            return Rejection("replay", f"seq {signature.seq} <= {last} from {signature.sender!r}")
        self._last[signature.sender] = signature.seq
        return None

    def last_seq(self, sender: str) -> int | None:
        """The last ``seq`` accepted from ``sender`` (None: none yet)."""
        return self._last.get(sender)
