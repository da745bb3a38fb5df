"""Suite-wide collection order: the ``slow`` tests (real-time flights over UDP and Zenoh, long
fuzz and oracle runs) start first, so that under ``pytest -n 4 --dist load --maxschedchunk 2``
(the Makefile's) they spread over every worker at once and the many short tests fill the
workers around them, instead of one long flight starting last and ending the run alone."""

from __future__ import annotations

import pytest


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)
