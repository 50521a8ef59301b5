"""The in-process lockstep rig against the cross-process one (firmware-sim over socketcand).

The reference is the rig in its own process behind python-can's socketcand client: the
same GuideLoop, profile, controller and seed must give the same cycle log, bit for bit
(tolerance zero), on the codec-free in-process rig (``inproc``, the default: values
quantised by the DBC's own conversions, no frame packed) and on the one that packs every
frame (``inproc-codec``).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import can
import pytest

from firmware_sim.inproc import DirectLink, InprocLink, InprocStepper, open_inproc_rig
from guidectl.design import design_for_profile
from guidectl.errors import LinkError, LinkTimeoutError, ProtocolError
from guidectl.link import open_link
from guidectl.loop.clock import LockstepClock
from guidectl.loop.engine import LOG_COLUMNS, GuideLoop, LoopConfig
from guidectl.loop.recorder import CycleLog
from guidectl.protocol.messages import (
    ActuatorCommand,
    ActuatorMode,
    FaultCode,
    Heartbeat,
    NodeState,
    SimControl,
)
from guidectl.rig import load_profile
from guidectl.rig.virtual import VirtualRig

PROFILE = load_profile()
DESIGN = design_for_profile(PROFILE)
SEED = 3


class Rows:
    """A cycle recorder keeping the exact row values (the CycleLog contract)."""

    def __init__(self) -> None:
        self.rows: list[tuple[Any, ...]] = []

    def append(self, values: Any) -> None:
        self.rows.append(tuple(values))

    def close(self) -> None:
        pass


class Both:
    """Forward rows to the exact recorder and a CycleLog file."""

    def __init__(self, rows: Rows, log: CycleLog) -> None:
        self.rows, self.log = rows, log

    def append(self, values: Any) -> None:
        self.rows.append(values)
        self.log.append(values)

    def close(self) -> None:
        self.log.close()


def _run(link: Any, clock: Any, path: Path, which: str, duration: float) -> tuple[Rows, GuideLoop]:
    rows = Rows()
    log = CycleLog(path, LOG_COLUMNS, {"test": "inproc equivalence"})
    loop = GuideLoop(
        link,
        PROFILE,
        DESIGN.controller(which),
        LoopConfig(sensor_timeout=PROFILE.sensors_timeout),
        clock=clock,
        cycle_log=Both(rows, log),  # type: ignore[arg-type]
    )
    loop.run(duration)
    return rows, loop


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or a == b
    return bool(a == b)


@pytest.mark.integration
@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("fidelity", "which"), [("second", "design"), ("numeric", "zn-pid"), ("machine", "design")]
)
def test_inproc_equals_cross_process_lockstep(tmp_path: Path, fidelity: str, which: str) -> None:
    duration = 2.0
    rig = VirtualRig(
        "socketcand", clock="lockstep", fidelity=fidelity, extra_args=["--seed", str(SEED)]
    )
    with rig:
        cfg = rig.link_config()
        link = open_link(cfg.pop("kind"), **cfg)
        try:
            ref, ref_loop = _run(
                link, LockstepClock(link), tmp_path / "socketcand.csv", which, duration
            )
        finally:
            link.shutdown()
    # both in-process kinds: codec-free (the default) and every frame through cantools
    for kind in ("inproc", "inproc-codec"):
        with open_inproc_rig(PROFILE, seed=SEED, fidelity=fidelity, kind=kind) as ip:
            assert isinstance(ip.link, DirectLink) == (kind == "inproc")
            got, got_loop = _run(ip.link, ip.clock, tmp_path / f"{kind}.csv", which, duration)
            assert ip.node.stats.rx_messages["ActuatorCommand"] == len(got.rows) + 1  # + stop
            assert ip.node.stats.ignored_repeats == 0 and not ip.node.stats.drive_faults

        assert len(ref.rows) == len(got.rows) == round(duration * PROFILE.loop_rate)
        for k, (a, b) in enumerate(zip(ref.rows, got.rows, strict=True)):
            diff = [c for c, x, y in zip(LOG_COLUMNS, a, b, strict=True) if not _same(x, y)]
            assert not diff, f"{kind} cycle {k}: columns {diff} differ: {a} vs {b}"
        # the files are identical too (header, every row): tolerance zero
        ref_bytes = (tmp_path / "socketcand.csv").read_bytes()
        assert ref_bytes == (tmp_path / f"{kind}.csv").read_bytes()
        # and the run did something: the loop guided with noise and disturbance
        assert got_loop.error_stats.n > 0.9 * len(got.rows)
        assert got_loop.error_stats.max_abs > 0
        assert [e.to_dict() for e in ref_loop.events] == [e.to_dict() for e in got_loop.events]


def test_same_seed_same_run_other_seed_other_run() -> None:
    def errors(seed: int) -> list[float]:
        with open_inproc_rig(PROFILE, seed=seed) as ip:
            rows = Rows()
            GuideLoop(
                ip.link,
                PROFILE,
                DESIGN.controller(),
                LoopConfig(sensor_timeout=PROFILE.sensors_timeout),
                clock=ip.clock,
                cycle_log=rows,  # type: ignore[arg-type]
            ).run(0.3)
            return [r[LOG_COLUMNS.index("error_m")] for r in rows.rows]

    assert errors(5) == errors(5)
    assert errors(5) != errors(6)


def test_frames_go_through_the_codec_both_ways() -> None:
    with open_inproc_rig(PROFILE, seed=0, noise=False, disturbances=False) as ip:
        seen: list[tuple[int, bool]] = []
        ip.link.add_frame_tap(lambda fid, data, ts, rx: seen.append((fid, rx)))
        assert ip.link.send(
            "ActuatorCommand",
            {
                "StrokeSetpoint": 500,
                "VelocityCommand": 0,
                "Enable": 1,
                "Mode": "position",
                "Counter": 1,
            },
        )
        assert ip.clock.step(1000) == 1000 and ip.clock.steps == 1
        assert ip.clock.sim_time == pytest.approx(1e-3)
        # the node decoded and applied the command (latched at the next cycle)
        assert ip.node.stats.rx_messages["ActuatorCommand"] == 1
        ip.clock.step(9000)  # to 10 ms: the 10 ms WebState is due
        assert ip.plant.setpoint == pytest.approx(500e-6)
        # the rig's frames were decoded by the link (counters, latest, recv)
        latest = ip.link.latest("EdgeSensor3")
        assert latest is not None and latest.signals["Status"] == "valid"
        names = set()
        while (r := ip.link.recv(timeout=0)) is not None:
            names.add(r.name)
        assert {"EdgeSensor1", "EdgeSensor4", "SliderFeedback", "WebState"} <= names
        stats = ip.link.stats
        assert stats.rx_messages == stats.rx_frames > 0 and not stats.counter_lost
        assert stats.tx_messages == 1
        codec = ip.link.codec
        assert (codec.frame_id("ActuatorCommand"), False) in seen
        assert (codec.frame_id("EdgeSensor1"), True) in seen
        # strict encoding still applies on the in-process link
        with pytest.raises(ProtocolError):
            ip.link.send("ActuatorCommand", {"StrokeSetpoint": 1e12})


def test_sim_control_over_the_link_and_fault_injection() -> None:
    """hil's runner talks SimControl over the link: advance + ack, and faults."""
    with open_inproc_rig(PROFILE, seed=0, noise=False) as ip:
        # the link stamps the counter (its first SimControl: 0) and says which it used
        counter = ip.link.send_numbered("SimControl", SimControl.advance(5000, 7))
        status = ip.link.latest("SimStatus")
        assert status is not None and counter == 0
        assert int(status.signals["StepAck"]) == counter
        assert int(status.signals["SimTimeUs"]) == 5000
        ip.link.send("SimControl", SimControl.inject(FaultCode.SENSOR_SILENCE, 8, channel=3))
        before = ip.link.latest("EdgeSensor3")
        ip.clock.step(3000)
        assert ip.link.latest("EdgeSensor3") == before  # silenced
        assert ip.link.latest("EdgeSensor4") != before


def test_corrupt_frames_are_refused_and_counted_by_the_link() -> None:
    with open_inproc_rig(PROFILE, seed=2, noise=False) as ip:
        ip.node.inject(FaultCode.CORRUPT_FRAMES, 0, 200)
        for _ in range(200):
            ip.clock.step()
        rejected = ip.link.stats.rx_rejected
        assert ip.node.stats.corrupted_sent > 0
        assert sum(rejected.values()) > 0 and set(rejected) <= {
            "bad_dlc",
            "unknown_id",
            "bad_enum",
            "out_of_range",
            "undecodable",
        }


def test_a_silent_rig_does_not_acknowledge() -> None:
    with open_inproc_rig(PROFILE, seed=0, step_timeout=0.01) as ip:
        # 500 ms of wall time in lockstep: long enough that a stalled test still steps
        # inside it
        ip.node.inject(FaultCode.LINK_DROP, 0, 500)
        with pytest.raises(LinkTimeoutError):
            ip.clock.step()
        import time

        time.sleep(0.55)
        assert ip.clock.step() == 1000


def test_closed_rig_refuses() -> None:
    ip = open_inproc_rig(PROFILE)
    ip.close()
    ip.close()  # idempotent
    with pytest.raises(LinkError):
        ip.link.send("CtrlHeartbeat", Heartbeat(NodeState.RUNNING))
    with pytest.raises(LinkError):
        ip.clock.step()
    assert isinstance(ip.clock, LockstepClock) and isinstance(ip.clock.stepper, InprocStepper)
    assert isinstance(ip.link, InprocLink)
    with pytest.raises(can.CanOperationError):
        ip.bus.send(can.Message(arbitration_id=0x100, data=b"\0\0\0\0", is_extended_id=False))


def test_codec_free_rig_keeps_the_firmware_rules() -> None:
    """The codec-free rig is still strict firmware: heartbeat watchdog, repeated counters,
    power-on rule -- the node's own code, fed quantised values."""
    with open_inproc_rig(PROFILE, seed=0, noise=False, disturbances=False) as ip:
        assert isinstance(ip.link, DirectLink)
        cmd = ActuatorCommand(0.5e-3, 0.0, enable=True, mode=ActuatorMode.POSITION)
        ip.link.send("ActuatorCommand", cmd)  # no heartbeat yet: not armed
        ip.clock.step(2000)
        assert not ip.node.guard.armed and not ip.plant.enable
        ip.link.send("CtrlHeartbeat", Heartbeat(NodeState.RUNNING, 0.0))
        ip.link.send("ActuatorCommand", cmd)
        ip.clock.step(2000)
        assert ip.node.guard.armed and ip.plant.enable
        assert ip.plant.setpoint == pytest.approx(500e-6)
        # the same counter again is a repeat: not applied
        values = ip.link.codec.quantise(
            "ActuatorCommand", {**cmd.to_signals(), "Counter": 7, "StrokeSetpoint": 900}
        )
        ip.node.receive("ActuatorCommand", values)
        ip.node.receive("ActuatorCommand", values)
        assert ip.node.stats.ignored_repeats == 1
        assert ip.node.stats.counters["ActuatorCommand"].repeats == 1
        # heartbeats stop: the watchdog disables the drive and the rig says fault
        for _ in range(40):
            ip.link.send("ActuatorCommand", cmd)
            ip.clock.step(10_000)
        assert ip.node.guard.fault is not None and not ip.plant.enable
        assert ip.node.stats.drive_faults["heartbeat_lost"] == 1
        assert ip.link.latest("RigHeartbeat").signals["State"] == "fault"  # type: ignore[union-attr]
        # a value outside the DBC's range is refused as on the wire
        with pytest.raises(ProtocolError):
            ip.link.send("ActuatorCommand", {**cmd.to_signals(), "StrokeSetpoint": 1e12})


def test_frame_log_sees_the_codec_free_rigs_frames() -> None:
    """A CAN log (frame tap) of the codec-free rig holds the frames the codec would have
    put on a wire: they decode to what the link received."""
    with open_inproc_rig(PROFILE, seed=4) as ip:
        frames: list[tuple[int, bytes, bool]] = []
        ip.link.add_frame_tap(lambda fid, data, ts, rx: frames.append((fid, data, rx)))
        ip.clock.step(1000)
        codec = ip.link.codec
        got = {}
        for fid, data, rx in frames:
            assert rx
            name, signals = codec.decode(fid, data)
            got[name] = signals
        latest = ip.link.latest("EdgeSensor3")
        assert latest is not None and got["EdgeSensor3"] == dict(latest.signals)
