"""Typed errors. `InputError` is what the CLI turns into exit status 2 and one line on stderr."""

from __future__ import annotations


class InputError(Exception):
    """Bad user input: a file, a flag or a config field. The message names the input."""


class NoPathError(InputError):
    """No path joins start and goal (or a snapped node was removed)."""
