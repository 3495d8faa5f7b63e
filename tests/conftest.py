"""Test-session set-up: the tests that fork a reader process run first.

Forking a process that has other threads can deadlock the child (a lock held by a thread that
does not exist in the child). evproc itself forks only without other threads, but the tests force
the reader process on, and the Dask tests leave threads behind; so the forking tests (marker
`fork_first`) run before anything has started a thread."""

from __future__ import annotations

import pytest


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "fork_first: forks a reader process; run before tests that start threads")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    items.sort(key=lambda item: item.get_closest_marker("fork_first") is None)  # stable: order kept otherwise
