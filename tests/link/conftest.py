"""Fixtures for the link tests: a link and the rig side facing it, for every kind
(python-can ``test/back2back_test.py`` style: the suite is written once)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest
from link_rigs import BACK_TO_BACK, RigSide, open_pair

from guidectl.link import RigLink


def _guidectl_threads() -> list[threading.Thread]:
    return [
        t
        for t in threading.enumerate()
        if t.is_alive() and (t.name.startswith("guidectl-") or t.name.startswith("Notifier"))
    ]


@pytest.fixture(autouse=True)
def no_leaked_threads() -> Iterator[None]:
    before = set(_guidectl_threads())
    yield
    deadline = time.monotonic() + 2.0
    while set(_guidectl_threads()) - before and time.monotonic() < deadline:
        time.sleep(0.01)
    leaked = set(_guidectl_threads()) - before
    assert not leaked, f"threads left running: {[t.name for t in leaked]}"


@pytest.fixture(params=BACK_TO_BACK)
def pair(request) -> Iterator[tuple[RigLink, RigSide]]:
    link, rig = open_pair(request.param)
    try:
        yield link, rig
    finally:
        link.shutdown()
        rig.close()
