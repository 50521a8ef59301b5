"""The rig enforces the protocol as strict firmware would (docs/protocol.md, "Firmware rules").

firmware-sim runs in its own process, in lockstep (its watchdogs then run on sim time, so
the figures are exact); python-can's own socketcand client drives it, every frame encoded
and decoded with cantools through the DBC.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import can
import pytest

from guidectl.protocol.codec import get_codec
from guidectl.protocol.counters import CounterGen
from guidectl.rig.virtual import VirtualRig

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

CODEC = get_codec()
MM = 1e-3
STEP_US = 5000


class LockstepClient:
    """A controller written against the DBC only: python-can + cantools."""

    def __init__(self, info: dict[str, Any]) -> None:
        self.bus = can.Bus(
            interface="socketcand",
            host=info["host"],
            port=info["port"],
            channel=info["channel"],
            tcp_tune=True,
        )
        self.gens = {n: CounterGen(256 if n == "SimControl" else 16) for n in CODEC.names}
        self.latest: dict[str, dict[str, Any]] = {}
        self.sim_us = 0
        self.heartbeat_on = True
        self.command: dict[str, Any] = {
            "StrokeSetpoint": 0,
            "VelocityCommand": 0,
            "Enable": 1,
            "Mode": "position",
        }
        self.counter_override: int | None = None

    def send(self, name: str, signals: dict[str, Any], counter: int | None = None) -> None:
        signals = dict(signals, Counter=next(self.gens[name]) if counter is None else counter)
        frame_id, data = CODEC.encode(name, signals)
        self.bus.send(
            can.Message(
                arbitration_id=frame_id, data=data, is_extended_id=CODEC.is_extended_id(frame_id)
            )
        )

    def advance(self, us: int) -> None:
        n = self.gens["SimControl"].peek()
        self.send(
            "SimControl",
            {
                "Command": "advance",
                "AdvanceUs": us,
                "FaultCode": "none",
                "FaultChannel": 0,
                "FaultDurationMs": 0,
            },
        )
        while True:
            msg = self.bus.recv(5.0)
            assert msg is not None, "no SimStatus acknowledgement"
            name, signals = CODEC.decode(msg.arbitration_id, bytes(msg.data))
            self.latest[name] = signals
            if name == "SimStatus" and signals["StepAck"] == n:
                self.sim_us += us
                return

    def cycle(self) -> None:
        """One controller step: heartbeat every 100 ms, the command, then advance."""
        if self.heartbeat_on and self.sim_us % 100_000 == 0:
            self.send("CtrlHeartbeat", {"State": "running", "UptimeMs": self.sim_us // 1000})
        self.send("ActuatorCommand", self.command, counter=self.counter_override)
        self.advance(STEP_US)

    def run(self, seconds: float) -> list[tuple[float, float, str, str]]:
        """Cycle for ``seconds`` of sim time; (t, stroke m, slider status, rig state) each."""
        out = []
        for _ in range(round(seconds * 1e6 / STEP_US)):
            self.cycle()
            out.append(
                (
                    self.sim_us * 1e-6,
                    self.latest["SliderFeedback"]["Stroke"] * 1e-6,
                    str(self.latest["SliderFeedback"]["Status"]),
                    str(self.latest.get("RigHeartbeat", {}).get("State", "none")),
                )
            )
        return out

    def set_point(self, stroke_m: float, enable: int = 1) -> None:
        self.command = dict(self.command, StrokeSetpoint=round(stroke_m * 1e6), Enable=enable)


@pytest.fixture
def rig() -> Iterator[tuple[VirtualRig, LockstepClient]]:
    vr = VirtualRig(
        "socketcand",
        clock="lockstep",
        fidelity="machine",
        extra_args=["--no-noise", "--no-disturbance", "--seed", "5"],
    )
    vr.start()
    client = LockstepClient(vr.info)
    try:
        yield vr, client
    finally:
        client.bus.shutdown()
        vr.stop()


def final_stats(vr: VirtualRig) -> dict[str, Any]:
    vr.stop()
    lines = [ln for ln in vr.stderr_text().splitlines() if ln.startswith('{"stopped"')]
    assert lines, vr.stderr_text()[-2000:]
    return json.loads(lines[-1])["stats"]


def test_drive_stays_off_at_power_on_until_heartbeat_and_enable(rig) -> None:
    vr, c = rig
    c.heartbeat_on = False
    c.set_point(1 * MM)
    quiet = c.run(0.5)  # commands with Enable = 1 but no heartbeat: nothing moves
    assert max(abs(s) for _, s, _, _ in quiet) < 1e-6
    assert {st for *_, st in quiet} <= {"ready", "running", "none"}  # not a fault
    c.heartbeat_on = True
    moving = c.run(1.0)
    assert moving[-1][1] == pytest.approx(1 * MM, abs=50e-6)
    assert moving[-1][3] == "running"


def test_heartbeat_loss_disables_the_drive_within_half_a_second_and_the_slider_stops(rig) -> None:
    vr, c = rig
    c.set_point(0.0)
    c.run(1.0)
    c.heartbeat_on = False  # the last heartbeat went out at t = 0.9 s
    t_stop = c.sim_us * 1e-6 - 0.1
    after = []
    for k in range(200):  # the controller keeps commanding a ramp of 2 mm/s
        c.set_point(2 * MM * (k + 1) * STEP_US * 1e-6)
        after += c.run(STEP_US * 1e-6)
    fault_t = next(t for t, _, status, state in after if status == "fault")
    assert 0.3 <= fault_t - t_stop <= 0.5
    assert all(st == "fault" for t, _, _, st in after if t >= fault_t + 0.1)
    moving = [s for t, s, _, _ in after if t < fault_t]
    assert moving[-1] - moving[0] > 0.25 * MM  # it was following the ramp ...
    held = [s for t, s, _, _ in after if t >= fault_t + 0.05]
    assert max(held) - min(held) < 1e-6, "the slider kept moving after the fault"
    assert held[-1] < 0.6 * MM  # ... and stopped, while the ramp went on to 2 mm


def test_reenable_needs_heartbeats_back_and_an_enable_edge(rig) -> None:
    vr, c = rig
    c.set_point(1 * MM)
    c.run(0.5)
    c.heartbeat_on = False
    c.run(0.6)
    assert c.latest["RigHeartbeat"]["State"] == "fault"
    c.set_point(-1 * MM, enable=0)
    c.run(0.2)  # an Enable 0 -> 1 edge without heartbeats does not count
    c.set_point(-1 * MM, enable=1)
    c.run(0.3)
    assert c.latest["RigHeartbeat"]["State"] == "fault"
    c.heartbeat_on = True  # heartbeats back, Enable stays 1: still no edge
    stuck = c.run(0.6)
    assert all(status == "fault" for _, _, status, _ in stuck)
    assert stuck[-1][1] > 0.5 * MM
    c.set_point(-1 * MM, enable=0)
    c.run(0.05)
    c.set_point(-1 * MM, enable=1)
    back = c.run(1.0)
    assert back[-1][3] == "running" and back[-1][2] != "fault"
    assert back[-1][1] == pytest.approx(-1 * MM, abs=50e-6)
    stats = final_stats(vr)
    assert stats["drive_faults"] == {"heartbeat_lost": 1}


def test_repeated_command_counters_are_ignored_then_fault_as_a_stuck_controller(rig) -> None:
    vr, c = rig
    c.set_point(1 * MM)
    c.run(1.0)
    c.counter_override = 7  # the controller's loop is stuck: the same counter every time
    c.set_point(-1 * MM)
    stuck = c.run(0.8)
    assert min(s for _, s, _, _ in stuck) > 0.5 * MM, "a repeated set point was applied"
    fault_t = next(t for t, _, status, _ in stuck if status == "fault")
    assert 0.3 <= fault_t - 1.0 <= 0.35
    stats = final_stats(vr)
    assert stats["drive_faults"] == {"stuck_controller": 1}
    assert stats["ignored_repeats"] >= 150
    assert stats["counters"]["ActuatorCommand"]["repeats"] >= 150


def test_counter_gaps_and_repeats_are_counted_per_message(rig) -> None:
    vr, c = rig
    for k in range(40):
        c.send("ActuatorCommand", c.command, counter=(2 * k) % 16)  # every other one lost
        c.send("CtrlHeartbeat", {"State": "running", "UptimeMs": k}, counter=3)  # repeats
        c.advance(STEP_US)
    stats = final_stats(vr)
    cmd, hb = stats["counters"]["ActuatorCommand"], stats["counters"]["CtrlHeartbeat"]
    assert cmd["received"] == 40 and cmd["gaps"] == 39 and cmd["lost"] == 39
    assert cmd["repeats"] == 0
    assert hb["received"] == 40 and hb["repeats"] == 39 and hb["gaps"] == 0
    assert stats["counters"]["SimControl"]["gaps"] == 0
    assert stats["counters"]["SimControl"]["repeats"] == 0
