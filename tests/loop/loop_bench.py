"""The closed-loop bench of the loop tests: a virtual rig in another process and a factory of
guide loops on it (imported by the tests by name: ``from loop_bench import Bench``; a test
module importing ``conftest`` gets whichever directory's conftest pytest loaded last)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from guidectl.design import design_for_profile
from guidectl.link import open_link
from guidectl.link.base import RigLink
from guidectl.loop.clock import LockstepClock
from guidectl.loop.engine import LOG_COLUMNS, GuideLoop, LoopConfig
from guidectl.loop.recorder import CycleLog, FrameRecorder
from guidectl.rig import load_profile
from guidectl.rig.virtual import VirtualRig

PROFILE = load_profile()
DESIGN = design_for_profile(PROFILE)


class Bench:
    """A virtual rig (subprocess) + a factory of guide loops on it."""

    def __init__(self, rig: VirtualRig) -> None:
        self.rig = rig
        cfg = rig.link_config()
        self.kind = cfg.pop("kind")
        self.cfg = cfg
        self.links: list[RigLink] = []

    def open(self) -> RigLink:
        link = open_link(self.kind, **self.cfg)
        self.links.append(link)
        return link

    def loop(
        self,
        config: LoopConfig | None = None,
        which: str = "design",
        logdir: Path | None = None,
        feedforward: bool | None = None,
    ) -> GuideLoop:
        link = self.open()
        cycle_log = frame_log = None
        if logdir is not None:
            cycle_log = CycleLog(logdir / "cycles.csv", LOG_COLUMNS, {"test": True})
            frame_log = FrameRecorder(logdir / "can.asc")
        return GuideLoop(
            link,
            PROFILE,
            DESIGN.controller(which, feedforward=feedforward),
            config or LoopConfig(),
            clock=LockstepClock(link, timeout=0.25),
            cycle_log=cycle_log,
            frame_log=frame_log,
            link_factory=self.open,
        )

    def close(self) -> None:
        for link in self.links:
            link.shutdown()


def open_bench(link: str, *extra: str) -> Iterator[Bench]:
    """Start a lockstep firmware-sim on ``link`` (its extra options), yield its bench, stop it."""
    rig = VirtualRig(link, clock="lockstep", extra_args=list(extra))
    rig.start()
    bench = Bench(rig)
    try:
        yield bench
    finally:
        bench.close()
        rig.stop()
        assert not rig.running()
