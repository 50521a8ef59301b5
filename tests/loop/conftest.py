"""Closed-loop fixtures: a lockstep virtual rig in another process and a guide loop on it."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
from loop_bench import Bench, open_bench

from guidectl.loop.engine import GuideLoop


@pytest.fixture(params=["socketcand", "slcan", "serial"])
def quiet_bench(request: pytest.FixtureRequest) -> Iterator[Bench]:
    """No noise, no disturbance: for step responses and fault tests."""
    yield from open_bench(request.param, "--no-noise", "--no-disturbance")


@pytest.fixture
def noisy_bench() -> Iterator[Bench]:
    """The default disturbance and sensor noise, socketcand."""
    yield from open_bench("socketcand")


Schedule = Callable[[GuideLoop, float], None]
