"""guidectl's Cia402Actuator against the simulated drive (in process on a virtual bus, and
across processes through firmware-sim's socketcand server)."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator

import canopen
import pytest

from guidectl.canopen import Cia402Actuator, Cia402Config, open_cia402_actuator
from guidectl.errors import ConfigError
from guidectl.link import contracts
from guidectl.protocol.messages import ActuatorMode, SliderStatus
from guidectl.rig.virtual import VirtualRig

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

RATE_HZ = 500.0


def _patient(act: Cia402Actuator) -> Cia402Actuator:
    node = act.node
    node.TIMEOUT_CHECK_TPDO = 3.0
    node.TIMEOUT_SWITCH_STATE_SINGLE = 3.0
    node.TIMEOUT_SWITCH_STATE_FINAL = 8.0
    node.TIMEOUT_RESET_FAULT = 2.0
    node.sdo.RESPONSE_TIMEOUT = 2.0
    return act


def _drive_to(act: Cia402Actuator, stroke_m: float, seconds: float) -> float:
    """A SYNC-driven loop: wait for each TPDO, answer with the RPDO."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        act.wait_feedback(0.1)
        act.command(stroke_m)
    fb = act.feedback()
    assert fb is not None
    return fb.value.stroke_m


@pytest.fixture
def actuator(sim_rig, master) -> Iterator[Cia402Actuator]:
    # patient heartbeat watchdogs both ways (a loaded CI machine stalls threads)
    cfg = Cia402Config(
        node_id=sim_rig.drive.node_id, heartbeat_timeout_s=1.0, host_heartbeat_timeout_s=1.0
    )
    act = _patient(
        Cia402Actuator(master, cfg, sync_period_s=1 / RATE_HZ, travel_m=sim_rig.plant.guide_travel)
    )
    master.nodes[cfg.node_id].sdo.RESPONSE_TIMEOUT = 2.0
    try:
        act.start()
        act.node.sdo[0x2000].raw = 250  # the drive's SYNC-loss tolerance: CI stalls
        yield act
    finally:
        act.shutdown()


def test_bring_up_and_position_the_slider(sim_rig, actuator: Cia402Actuator) -> None:
    assert isinstance(actuator, contracts.Actuator)
    assert actuator.mode == "csp"
    assert actuator.identity["product_code"] == 0x402
    assert actuator.state == "OPERATION ENABLED"
    assert actuator.link_ok()
    assert actuator.node.sdo[0x1006].raw == 2000  # the SYNC period, µs
    assert actuator.node.sdo[0x1016][1].raw == (127 << 16) | 1000  # host 127, 1 s
    got = _drive_to(actuator, 3e-3, 1.5)
    assert got == pytest.approx(3e-3, abs=50e-6)
    assert sim_rig.plant.stroke == pytest.approx(3e-3, abs=50e-6)
    fb = actuator.feedback()
    assert fb is not None and fb.value.status == SliderStatus.OK and fb.age() < 1.0
    timing = actuator.timing()
    assert timing.samples > 10 and timing.p50_us > 0  # (few on a loaded CI machine)
    # centre mode and disable
    assert _drive_to_mode(actuator, ActuatorMode.CENTRE, 1.0) == pytest.approx(0.0, abs=50e-6)
    assert actuator.events() == []


def _drive_to_mode(act: Cia402Actuator, mode: ActuatorMode, seconds: float) -> float:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        act.wait_feedback(0.1)
        act.command(1e-3, mode=mode)
    fb = act.feedback()
    assert fb is not None
    return fb.value.stroke_m


def test_emcy_is_an_actuator_fault_and_reset_recovers(sim_rig, actuator) -> None:
    actuator._hb_task.stop()  # guidectl's heartbeat stops: the drive's consumer times out
    deadline = time.monotonic() + 3.0
    events: list[tuple[str, str]] = []
    while time.monotonic() < deadline and not any(e[0] == "actuator_fault" for e in events):
        actuator.wait_feedback(0.1)
        actuator.command(0.0)
        events += actuator.events()
    assert ("actuator_fault", "EMCY 0x8130 Monitoring") in events, events
    fault = actuator.fault()
    assert fault is not None and fault.code == 0x8130
    deadline = time.monotonic() + 2.0
    fb = actuator.feedback()
    while (fb is None or fb.value.status != SliderStatus.FAULT) and time.monotonic() < deadline:
        fb = actuator.wait_feedback(0.1)
    assert fb is not None and fb.value.status == SliderStatus.FAULT
    actuator._hb_task = actuator.network.send_periodic(0x700 + 127, bytes([5]), 0.1)
    assert actuator.reset_fault()
    assert actuator.state == "OPERATION ENABLED"
    actuator.wait_feedback(0.5)
    assert actuator.fault() is None
    assert ("fault_cleared", "") in actuator.events()


def test_not_a_402_device_is_refused(sim_rig, master) -> None:
    cfg = Cia402Config(node_id=sim_rig.drive.node_id)
    act = _patient(Cia402Actuator(master, cfg, sync_period_s=0.002))
    # the simulated drive says 402; pretend it does not, through its own object dictionary
    sim_rig.drive.node.data_store.setdefault(0x1000, {})[0] = (0x00000191).to_bytes(4, "little")
    with pytest.raises(ConfigError, match="not a CiA 402 drive"):
        act.start()
    act.shutdown()


def test_config_from_a_section_with_units() -> None:
    cfg = Cia402Config.from_section(
        {"node_id": 9, "mode": "pp", "position_resolution": "0.0001 in", "polarity": -1,
         "position_offset": "1 mm", "heartbeat": "50 ms", "heartbeat_timeout": "0.2 s"}
    )  # fmt: skip
    assert cfg.position_resolution_m == pytest.approx(2.54e-6)
    assert cfg.counts(1e-3 + 2.54e-3) == -1000
    assert cfg.stroke(-1000) == pytest.approx(1e-3 + 2.54e-3)
    for bad, match in (
        ({"node_id": 0}, "1-127"),
        ({"node_id": 5, "mode": "velocity"}, "mode"),
        ({"node_id": 5, "position_resolution": "1 kg"}, "position_resolution"),
        ({"node_id": 5, "speed": 1}, "unknown key"),
        ({"node_id": 5, "heartbeat": "1 s", "heartbeat_timeout": "0.5 s"}, "longer"),
    ):
        with pytest.raises(ConfigError, match=match):
            Cia402Config.from_section(bad)


@pytest.mark.integration
def test_firmware_sim_drive_over_socketcand() -> None:
    rig = VirtualRig(
        "socketcand",
        clock="realtime",
        extra_args=["--no-noise", "--no-disturbance", "--drive", "cia402", "--node-id", "7"],
    )
    rig.start()
    try:
        assert rig.info["drive"] == {
            "profile": "cia402", "node_id": 7, "eds": rig.info["drive"]["eds"]
        }  # fmt: skip
        cfg = rig.link_config()
        cfg.pop("kind")
        act = open_cia402_actuator(
            Cia402Config(node_id=7, heartbeat_timeout_s=1.0, host_heartbeat_timeout_s=1.0),
            cfg, loop_rate_hz=RATE_HZ,
            start=False,
        )  # fmt: skip
        try:
            _patient(act).start()
            act.node.sdo[0x2000].raw = 250
            assert _drive_to(act, -2e-3, 1.5) == pytest.approx(-2e-3, abs=50e-6)
            os.kill(rig.proc.pid, signal.SIGSTOP)  # the rig (and its drive) hangs
            try:
                deadline = time.monotonic() + 3.0
                while act.link_ok() and time.monotonic() < deadline:
                    time.sleep(0.02)
                assert not act.link_ok()
                assert ("link_lost", "drive heartbeat timed out") in act.events()
                assert not act.command(0.0)
            finally:
                os.kill(rig.proc.pid, signal.SIGCONT)
            deadline = time.monotonic() + 3.0
            while not act.link_ok() and time.monotonic() < deadline:
                time.sleep(0.02)
            assert act.link_ok()
            assert ("link_restored", "") in act.events()
        finally:
            act.shutdown()
    finally:
        rig.stop()
    assert not rig.running()


def test_network_must_be_given_a_positive_period(master) -> None:
    with pytest.raises(ConfigError):
        Cia402Actuator(master, Cia402Config(node_id=5), sync_period_s=0.0)
    assert isinstance(master, canopen.Network)
