"""A canopen master with a CiA 402 node and the guidectl link on one bus: neither side
takes the other's traffic for its own."""

from __future__ import annotations

import time

import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from guidectl.canopen import DEFAULT_EDS
from guidectl.canopen.cia301 import cia301_owner
from guidectl.link.can_link import VirtualLink
from guidectl.protocol import get_codec
from guidectl.protocol.messages import ActuatorCommand, Heartbeat, NodeState

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]


def test_canopen_network_and_guidectl_link_share_a_bus(sim_rig, master) -> None:
    drive_id = sim_rig.drive.node_id
    frames: list[tuple[int, bool]] = []
    link = VirtualLink(channel=sim_rig.channel)
    link.add_frame_tap(lambda i, d, t, rx: frames.append((i, rx)))
    node = BaseNode402(drive_id, DEFAULT_EDS)
    node.sdo.RESPONSE_TIMEOUT = 2.0
    node.TIMEOUT_CHECK_TPDO = 3.0
    node.TIMEOUT_SWITCH_STATE_SINGLE = 3.0
    node.TIMEOUT_SWITCH_STATE_FINAL = 8.0
    master.add_node(node)
    try:
        node.nmt.wait_for_heartbeat(2.0)
        node.nmt.state = "PRE-OPERATIONAL"
        node.sdo[0x1006].raw = 2000
        node.sdo[0x2000].raw = 250  # SYNC-loss tolerance 0.5 s: a loaded CI machine stalls
        node.sdo[0x6060].raw = 8
        node.tpdo.read()
        node.rpdo.read()
        node.nmt.state = "OPERATIONAL"
        master.sync.start(0.002)
        node.setup_402_state_machine(read_pdos=False)
        node.rpdo[1].start(0.002)
        node.state = "OPERATION ENABLED"
        # guidectl's own traffic at the same time, on the same bus
        for _ in range(100):
            link.send("ActuatorCommand", ActuatorCommand(0.0, enable=False))
            link.send("CtrlHeartbeat", Heartbeat(NodeState.RUNNING, uptime_s=1.0))
            time.sleep(0.005)
        assert link.wait_for("EdgeSensor1", 2.0) is not None
        assert node.state == "OPERATION ENABLED", sim_rig.drive.stats
        stats = link.stats
    finally:
        link.shutdown()

    # the guidectl link: CANopen frames refused by ID, nothing else wrong
    assert stats.rx_rejected.get("unknown_id", 0) > 100  # SYNC, PDOs, heartbeats, SDOs
    assert set(stats.rx_rejected) == {"unknown_id"}, stats.rx_rejected
    assert not any(stats.counter_lost.values()) and not any(stats.counter_repeats.values())
    codec = get_codec()
    rx_ids = {i for i, rx in frames if rx}
    canopen_ids = {i for i in rx_ids if not codec.is_extended_id(i) and i <= 0x7FF}
    assert {0x080, 0x180 + drive_id, 0x200 + drive_id, 0x700 + drive_id} <= canopen_ids
    assert all(cia301_owner(i) for i in canopen_ids)  # only CiA 301 objects, as sent
    # the canopen master: one node on the bus, none made up from guidectl's 29-bit frames
    assert master.scanner.nodes == [drive_id]
    assert {codec.frame_id("RigHeartbeat"), codec.frame_id("EdgeSensor1")} <= rx_ids
    # the rig's firmware: it never saw the CANopen frames (they are not its IDs)
    assert sim_rig.node.stats.rejected.get("unknown_id", 0) == 0
    assert sim_rig.node.stats.rx_messages["ActuatorCommand"] >= 50  # (the link coalesces a backlog)


def test_canopen_library_ignores_29_bit_frames_only_by_their_low_bits() -> None:
    """Why the ID plan keeps the low 11 bits clean too: canopen 2.4 dispatches and scans
    on the number alone, ignoring the IDE flag (a 29-bit 0x...701 counts as node 1)."""
    network = canopen.Network()
    network.notify(0x1FFF0701, bytearray([5]), 0.0)  # not our plan: low bits = heartbeat
    assert network.scanner.nodes == [1]
    network.scanner.reset()
    for info in get_codec().messages:  # our plan: nothing a CANopen stack would take
        network.notify(info.frame_id, bytearray(info.length), 0.0)
        assert cia301_owner(info.frame_id & 0x7FF) is None
    assert network.scanner.nodes == []
