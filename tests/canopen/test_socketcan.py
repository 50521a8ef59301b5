"""The link, the virtual rig and the CiA 402 drive on a real Linux CAN interface (vcan0).

Runs when the kernel has ``vcan0`` (set up with the two ``ip link`` lines of
docs/protocol.md, "SocketCAN"); skips, saying why, when it does not.
"""

from __future__ import annotations

import subprocess
import threading
import time

import can
import pytest

from firmware_sim.cia402 import Cia402Drive
from firmware_sim.node import RigNode
from firmware_sim.plant import Plant
from guidectl.canopen import Cia402Config, open_cia402_actuator
from guidectl.link import open_link
from guidectl.protocol.messages import ActuatorCommand
from guidectl.rig import load_profile

CHANNEL = "vcan0"
pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]


def _vcan_missing() -> str | None:
    try:
        bus = can.Bus(interface="socketcan", channel=CHANNEL, ignore_config=True)
    except (OSError, can.CanError) as exc:
        try:
            probe = subprocess.run(
                ["ip", "link", "show", CHANNEL], capture_output=True, text=True, timeout=5
            )
            why = (probe.stderr or probe.stdout).strip()
        except (OSError, subprocess.SubprocessError) as ip_exc:
            why = f"ip: {ip_exc}"
        return (
            f"no SocketCAN interface {CHANNEL} ({exc}; {why}); set it up with "
            "'sudo ip link add dev vcan0 type vcan' and 'sudo ip link set up vcan0' "
            "(needs the vcan kernel module)"
        )
    bus.shutdown()
    return None


MISSING = _vcan_missing()
needs_vcan = pytest.mark.skipif(MISSING is not None, reason=MISSING or "")


@needs_vcan
def test_link_and_rig_on_vcan0() -> None:
    # the ideal servo: these test the protocol and the 402 state machine, not drive physics
    plant = Plant(
        load_profile(), fidelity="second", dt=5e-4, seed=0, disturbances=False, noise=False
    )
    rig_bus = can.Bus(interface="socketcan", channel=CHANNEL, ignore_config=True)
    drive = Cia402Drive(plant, 11)
    tap = drive.attach(rig_bus)
    node = RigNode(tap, plant, clock="realtime")
    thread = threading.Thread(target=node.run, daemon=True)
    thread.start()
    try:
        with open_link("can", interface="socketcan", channel=CHANNEL) as link:
            assert link.wait_for("EdgeSensor2", 2.0) is not None
            for _ in range(20):
                link.send("ActuatorCommand", ActuatorCommand(1e-3, enable=True))
                time.sleep(0.002)
            act = open_cia402_actuator(
                Cia402Config(node_id=11, heartbeat_timeout_s=0.5),
                {"interface": "socketcan", "channel": CHANNEL},
                loop_rate_hz=500.0,
            )
            try:
                end = time.monotonic() + 1.0
                while time.monotonic() < end:
                    act.wait_feedback(0.1)
                    act.command(2e-3)
                fb = act.feedback()
                assert fb is not None and abs(fb.value.stroke_m - 2e-3) < 1e-4
            finally:
                act.shutdown()
            assert set(link.stats.rx_rejected) <= {"unknown_id"}
        assert node.stats.rx_messages["ActuatorCommand"] >= 10
    finally:
        node.stop()
        thread.join(5)
        tap.shutdown()


def test_the_skip_reason_is_stated() -> None:
    if MISSING is None:
        pytest.skip("vcan0 exists: the SocketCAN test above ran")
    assert "vcan" in MISSING and "ip link add dev vcan0 type vcan" in MISSING
