"""Fixtures that start firmware-sim as a subprocess and always stop it."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from guidectl.link import open_link
from guidectl.link.base import RigLink
from guidectl.rig.virtual import VirtualRig

LINKS = ["socketcand", "slcan", "serial"]


def _open(rig: VirtualRig) -> RigLink:
    cfg = rig.link_config()
    return open_link(cfg.pop("kind"), **cfg)


@pytest.fixture(params=LINKS)
def lockstep_rig(request: pytest.FixtureRequest) -> Iterator[tuple[VirtualRig, RigLink]]:
    """A quiet (no noise, no disturbance) lockstep rig on each link, with a link to it."""
    rig = VirtualRig(request.param, clock="lockstep", extra_args=["--no-noise", "--no-disturbance"])
    rig.start()
    try:
        link = _open(rig)
        try:
            yield rig, link
        finally:
            link.shutdown()
    finally:
        rig.stop()
        assert not rig.running()


@pytest.fixture
def realtime_socketcand() -> Iterator[VirtualRig]:
    rig = VirtualRig("socketcand", clock="realtime", extra_args=["--no-noise"])
    rig.start()
    try:
        yield rig
    finally:
        rig.stop()
