"""Reading a user's text file; every failure is an :class:`InputError` naming the file."""

from __future__ import annotations

from pathlib import Path

from mission_service.errors import InputError


def read_text(path: Path, what: str, *, max_bytes: int) -> str:
    """The file's UTF-8 text; ``what`` names the kind of file in the error (``"config"``).

    A file larger than ``max_bytes`` is refused without being read whole.
    """
    try:
        with path.open("rb") as handle:
            raw = handle.read(max_bytes + 1)
    except OSError as err:
        raise InputError(f"{path}: cannot read {what}: {err.strerror}") from None
    except ValueError as err:  # a NUL character in the path
        raise InputError(f"{path!r}: cannot read {what}: {err}") from None
    if len(raw) > max_bytes:
        raise InputError(f"{path}: {what} is larger than {max_bytes} bytes")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{path}: {what} is not UTF-8 text") from None
