"""Virtual rigs for the hil tests, shared per module and always stopped.

Starting and stopping firmware-sim costs more than a short sweep, so a module's sweeps
share rig processes (each sweep's shutdown leaves the exciter and the actuator off),
and a module that needs several rigs starts and stops them concurrently.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import pytest

from guidectl.link import open_link
from guidectl.link.base import RigLink
from guidectl.rig.virtual import VirtualRig
from hil import virtual_rig_info

# python-can's socketcand client warns whenever a TCP read splits a frame: noise
logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)


@dataclass
class Rig:
    """A started virtual rig and a link to it."""

    vr: VirtualRig
    link: RigLink
    info: dict[str, Any]
    profile: str
    clock: str


Spec = tuple[str, tuple[tuple[str, Any], ...]]


def _spec(profile: str, **kw: Any) -> Spec:
    return profile, tuple(sorted(kw.items()))


def _start(spec: Spec) -> Rig:
    profile, items = spec
    kw = dict(items)
    noise = bool(kw.get("noise", False))
    fidelity = str(kw.get("fidelity", "second"))
    clock = str(kw.get("clock", "lockstep"))
    extra = ["--no-disturbance", "--seed", str(kw.get("seed", 0))]
    if not noise:
        extra.append("--no-noise")
    vr = VirtualRig("socketcand", rig=profile, clock=clock, fidelity=fidelity, extra_args=extra)
    vr.start()
    try:
        cfg = vr.link_config(rx_buffer_size=16384)
        link = open_link(cfg.pop("kind"), **cfg)
    except BaseException:
        vr.stop()
        raise
    return Rig(vr, link, virtual_rig_info(vr, noise=noise, fidelity=fidelity), profile, clock)


def _stop(rig: Rig) -> None:
    try:
        rig.link.shutdown()
    finally:
        rig.vr.stop()
        assert not rig.vr.running()


class RigPool:
    """Rigs by configuration; :meth:`prestart` starts several at once."""

    def __init__(self) -> None:
        self.rigs: dict[Spec, Rig] = {}

    def prestart(self, *configs: tuple[str, dict[str, Any]]) -> None:
        """Start rigs ``(profile, {noise: ..., ...})`` concurrently."""
        specs = [_spec(p, **kw) for p, kw in configs]
        to_start = [s for s in dict.fromkeys(specs) if s not in self.rigs]
        with ThreadPoolExecutor(max_workers=max(1, len(to_start))) as ex:
            futures = {s: ex.submit(_start, s) for s in to_start}
        errors = []
        for s, f in futures.items():
            try:
                self.rigs[s] = f.result()
            except Exception as exc:  # start the others, then report
                errors.append(exc)
        if errors:
            raise errors[0]

    def __call__(self, profile: str, **kw: Any) -> Rig:
        spec = _spec(profile, **kw)
        if spec not in self.rigs:
            self.rigs[spec] = _start(spec)
        return self.rigs[spec]

    def close(self) -> None:
        with ThreadPoolExecutor(max_workers=max(1, len(self.rigs))) as ex:
            list(ex.map(_stop, self.rigs.values()))
        self.rigs.clear()


@pytest.fixture(scope="module")
def rig_factory() -> Iterator[RigPool]:
    """``rig_factory(profile, noise=..., fidelity=..., clock=..., seed=...)``: module rigs."""
    pool = RigPool()
    try:
        yield pool
    finally:
        pool.close()
