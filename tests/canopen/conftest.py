"""The simulated CiA 402 drive on python-can's virtual bus, with the rig around it."""

from __future__ import annotations

import itertools
import threading
from collections.abc import Iterator
from dataclasses import dataclass

import can
import canopen
import pytest

from firmware_sim.cia402 import Cia402Drive
from firmware_sim.node import RigNode
from firmware_sim.plant import Plant
from guidectl.rig import load_profile

NODE_ID = 5
_channels = itertools.count()


@dataclass
class SimRig:
    """The virtual rig (RigNode + plant) with the drive, serving a virtual bus."""

    channel: str
    plant: Plant
    drive: Cia402Drive
    node: RigNode
    thread: threading.Thread


@pytest.fixture
def sim_rig() -> Iterator[SimRig]:
    channel = f"cia402-{next(_channels)}"
    # the ideal servo: these test the protocol and the 402 state machine, not drive physics
    plant = Plant(
        load_profile(), fidelity="second", dt=5e-4, seed=0, disturbances=False, noise=False
    )
    bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    drive = Cia402Drive(plant, NODE_ID)
    tap = drive.attach(bus)
    node = RigNode(tap, plant, clock="realtime")
    thread = threading.Thread(target=node.run, name="rig", daemon=True)
    thread.start()
    try:
        yield SimRig(channel, plant, drive, node, thread)
    finally:
        node.stop()
        thread.join(5)
        tap.shutdown()
        assert not thread.is_alive()


@pytest.fixture
def master(sim_rig: SimRig) -> Iterator[canopen.Network]:
    """canopen's own master on the rig's bus (an independent client)."""
    network = canopen.Network()
    network.connect(interface="virtual", channel=sim_rig.channel, ignore_config=True)
    try:
        yield network
    finally:
        network.sync.stop()
        network.disconnect()
