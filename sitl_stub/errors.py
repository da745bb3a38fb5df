"""The stub's own error type: bad command-line input, exit status 2 with one line."""

from __future__ import annotations


class StubInputError(Exception):
    """A flag or a file the stub cannot use; the message names it."""
