"""Reading a user's text file; every failure is an :class:`InputError` naming the file."""

from __future__ import annotations

from pathlib import Path

from mission_service.errors import InputError


def read_text(path: Path, what: str) -> str:
    """The file's UTF-8 text; ``what`` names the kind of file in the error (``"config"``)."""
    try:
        return path.read_text(encoding="utf-8")
    except OSError as err:
        raise InputError(f"{path}: cannot read {what}: {err.strerror}") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: {what} is not UTF-8 text") from None
