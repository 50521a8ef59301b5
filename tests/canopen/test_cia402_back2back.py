"""The simulated CiA 402 drive, tested the canopen way: canopen's own ``RemoteNode`` /
``BaseNode402`` client (not guidectl's) takes it through bring-up and the state machine."""

from __future__ import annotations

import time

import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from guidectl.canopen import DEFAULT_EDS

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

SYNC_S = 0.002


def _wait(predicate, timeout: float = 2.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


def _patient(node: BaseNode402) -> BaseNode402:
    """canopen's timeouts (0.2 s for a TPDO, 0.3 s for an SDO answer) are tight on a
    loaded 2-core CI machine; the protocol is the same with longer ones."""
    node.TIMEOUT_CHECK_TPDO = 3.0
    node.TIMEOUT_SWITCH_STATE_SINGLE = 3.0
    node.TIMEOUT_SWITCH_STATE_FINAL = 8.0
    node.TIMEOUT_RESET_FAULT = 2.0
    node.sdo.RESPONSE_TIMEOUT = 2.0
    return node


def _bring_up(
    master: canopen.Network, mode: int, node_id: int, sync_loss: int = 1000
) -> BaseNode402:
    """``sync_loss``: the drive's SYNC-loss tolerance (0x2000, SYNC periods); 2 s unless a
    test loses SYNC on purpose (a loaded CI machine stalls canopen's SYNC thread)."""
    node = _patient(BaseNode402(node_id, DEFAULT_EDS))
    master.add_node(node)
    node.nmt.wait_for_heartbeat(2.0)  # the EDS default: 100 ms heartbeat
    node.nmt.state = "PRE-OPERATIONAL"
    node.sdo[0x2000].raw = sync_loss
    node.sdo[0x1006].raw = round(SYNC_S * 1e6)
    node.sdo[0x6060].raw = mode
    node.tpdo.read()
    node.rpdo.read()
    node.nmt.state = "OPERATIONAL"
    master.sync.start(SYNC_S)
    node.setup_402_state_machine(read_pdos=False)
    node.rpdo[1].start(SYNC_S)  # synchronous RPDO: the master sends it every cycle
    node.check_statusword(timeout=1.0)  # the first TPDO after a SYNC
    return node


def test_device_type_identity_and_default_mapping_over_sdo(sim_rig, master) -> None:
    node = canopen.RemoteNode(sim_rig.drive.node_id, DEFAULT_EDS)
    node.sdo.RESPONSE_TIMEOUT = 2.0
    master.add_node(node)
    node.nmt.wait_for_heartbeat(2.0)
    assert node.nmt.state == "PRE-OPERATIONAL"
    assert node.sdo[0x1000].raw == 0x00020192  # profile 402, servo drive
    assert node.sdo[0x1018][2].raw == 0x402
    assert node.sdo[0x6502].raw & 0x81 == 0x81  # CSP and PP
    node.tpdo.read()
    node.rpdo.read()
    assert [v.index for v in node.rpdo[1].map] == [0x6040, 0x607A]
    assert [v.index for v in node.tpdo[1].map] == [0x6041, 0x6064]
    with pytest.raises(canopen.SdoAbortedError):
        node.sdo[0x6060].raw = 3  # profile velocity: not supported by this drive
    with pytest.raises(canopen.SdoAbortedError):
        node.sdo[0x6041].raw = 0  # statusword is read-only


def test_state_machine_csp_target_moves_the_slider(sim_rig, master) -> None:
    node = _bring_up(master, mode=8, node_id=sim_rig.drive.node_id)
    assert node.state == "SWITCH ON DISABLED"
    node.state = "OPERATION ENABLED"  # BaseNode402 walks 2, 3, 4
    assert node.op_mode == "CYCLIC SYNCHRONOUS POSITION"
    start = node.tpdo[1][0x6064].raw
    node.rpdo[1][0x607A].raw = start + 5000  # 5 mm at 1 um per count
    assert _wait(lambda: abs(node.tpdo[1][0x6064].raw - (start + 5000)) < 50, 3.0)
    assert sim_rig.plant.stroke == pytest.approx((start + 5000) * 1e-6, abs=1e-4)
    assert _wait(lambda: node.statusword & 0x0400, 2.0)  # target reached (20 counts)
    node.state = "SWITCHED ON"  # transition 5: the slider is held, not moved
    held = sim_rig.plant.stroke
    node.rpdo[1][0x607A].raw = start
    time.sleep(0.2)
    assert sim_rig.plant.stroke == pytest.approx(held, abs=2e-6)
    assert sim_rig.drive.stats.syncs > 100 and sim_rig.drive.stats.tpdos > 100


def test_lost_sync_faults_the_drive_with_emcy_and_fault_reset_recovers(sim_rig, master) -> None:
    node = _bring_up(master, mode=8, node_id=sim_rig.drive.node_id, sync_loss=100)
    node.state = "OPERATION ENABLED"
    master.sync.stop()  # SYNC lost: 0x2000 (100) x 0x1006 (2 ms) = 0.2 s
    emcy = node.emcy.wait(0x8700, 2.0)
    assert emcy is not None and emcy.register & 0x10
    assert node.sdo[0x6041].raw & 0x4F == 0x08  # FAULT (over SDO: no SYNC, no TPDO)
    assert node.sdo[0x603F].raw == 0x8700
    master.sync.start(SYNC_S)
    node.check_statusword(timeout=1.0)  # TPDOs again: the master sees FAULT
    assert node.state == "FAULT"
    node.reset_from_fault()  # canopen: 0 then bit 7 (rising edge), then to OE
    assert node.state == "OPERATION ENABLED"
    assert node.sdo[0x603F].raw == 0
    assert sim_rig.drive.stats.faults == ["sync_lost"]


def test_lost_host_heartbeat_faults_the_drive(sim_rig, master) -> None:
    host_id = 100
    node = _bring_up(master, mode=8, node_id=sim_rig.drive.node_id)
    node.sdo[0x1016][1].raw = (host_id << 16) | 500  # consume node 100's heartbeat, 500 ms
    beat = master.send_periodic(0x700 + host_id, bytes([0x05]), 0.05)
    node.state = "OPERATION ENABLED"
    time.sleep(0.8)
    assert node.state == "OPERATION ENABLED"  # heartbeats arrive: all well
    beat.stop()
    emcy = node.emcy.wait(0x8130, 2.0)
    assert emcy is not None
    node.check_statusword()
    assert node.is_faulted()
    assert sim_rig.drive.stats.faults == ["heartbeat_lost"]


def test_profile_position_mode_moves_at_the_profile_velocity(sim_rig, master) -> None:
    node = _patient(BaseNode402(sim_rig.drive.node_id, DEFAULT_EDS))
    master.add_node(node)
    node.nmt.wait_for_heartbeat(2.0)
    node.nmt.state = "PRE-OPERATIONAL"
    node.sdo[0x6060].raw = 1
    node.sdo[0x6081].raw = 20_000  # counts/s = 20 mm/s
    node.tpdo.read()
    node.rpdo.read()
    node.rpdo[1].trans_type = 255  # set points are events in PP
    node.rpdo[1].save()
    node.nmt.state = "OPERATIONAL"
    master.sync.start(SYNC_S)  # TPDO1 stays synchronous
    node.setup_402_state_machine(read_pdos=False)
    node.state = "OPERATION ENABLED"
    start = node.tpdo[1][0x6064].raw
    node.rpdo[1][0x607A].raw = start + 4000
    node.controlword = 0x0F | 0x10 | 0x20  # new set point, change immediately
    t0 = time.monotonic()
    assert _wait(lambda: node.statusword & 0x1000, 1.0)  # set-point acknowledge
    node.controlword = 0x0F
    assert _wait(lambda: abs(node.tpdo[1][0x6064].raw - (start + 4000)) < 30, 3.0)
    took = time.monotonic() - t0
    assert took > 0.15  # lower bound: 4 mm at 20 mm/s = 0.2 s (plus the servo's lag)
