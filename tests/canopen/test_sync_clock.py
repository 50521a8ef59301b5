"""The SYNC-driven loop: :class:`SyncClock` against the simulated drive, the non-blocking
fault reset, and ``guidectl run --actuator cia402`` end to end on the virtual rig."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest

from guidectl.canopen import Cia402Actuator, Cia402Config
from guidectl.canopen.clock import SyncClock
from guidectl.errors import ConfigError

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

RATE_HZ = 500.0


@pytest.fixture
def actuator(sim_rig, master) -> Iterator[Cia402Actuator]:
    # patient watchdogs both ways: these test the clock on a loaded CI machine
    cfg = Cia402Config(
        node_id=sim_rig.drive.node_id, heartbeat_timeout_s=1.0, host_heartbeat_timeout_s=2.0
    )
    act = Cia402Actuator(
        master, cfg, sync_period_s=1 / RATE_HZ, travel_m=sim_rig.plant.guide_travel,
        sdo_timeout_s=2.0, state_timeout_s=3.0,
    )  # fmt: skip
    master.nodes[cfg.node_id].sdo.RESPONSE_TIMEOUT = 2.0
    try:
        act.start()
        act.node.sdo[0x2000].raw = 250  # the drive's SYNC-loss tolerance: CI stalls
        yield act
    finally:
        act.shutdown()


def _run(
    clock: SyncClock, act: Cia402Actuator, stroke_m: float, seconds: float, syncs: int = 0
) -> int:
    """Cycles for ``seconds``, or (``syncs``) until that many SYNCs, at most 10 s (a
    starved CI process gets few)."""
    cycles = 0
    end = time.monotonic() + (10.0 if syncs else seconds)
    while time.monotonic() < end and not (syncs and clock.syncs >= syncs):
        clock.wait()
        act.command(stroke_m)
        cycles += 1
    return cycles


def _settle(clock: SyncClock, act: Cia402Actuator, stroke_m: float, plant) -> None:
    end = time.monotonic() + 5.0
    while time.monotonic() < end and abs(plant.stroke - stroke_m) > 20e-6:
        clock.wait()
        act.command(stroke_m)


@pytest.mark.parametrize("pump", [True, False])
def test_sync_clock_sends_sync_and_runs_on_the_tpdo(sim_rig, actuator, pump: bool) -> None:
    clock = SyncClock(actuator, RATE_HZ, pump=pump, switch_interval_s=5e-4)
    clock.start()
    try:
        assert actuator._sync_thread is None  # guidectl's SYNC now comes from this thread
        syncs0 = sim_rig.drive.stats.syncs
        cycles = _run(clock, actuator, 2e-3, 0.0, syncs=600)
        assert sys.getswitchinterval() == pytest.approx(5e-4)
        syncs = clock.syncs
        elapsed_ns = time.perf_counter_ns() - clock.origin_ns  # since the first SYNC
        _settle(clock, actuator, 2e-3, sim_rig.plant)
    finally:
        clock.close()
    assert sys.getswitchinterval() == pytest.approx(0.005)
    # SYNC on the grid (missed deadlines are skipped, never bunched: a loaded CI machine
    # skips many) and seen by the drive. The grid starts at the first SYNC, inside
    # start(): SYNC k goes no earlier than k periods after it, so n SYNCs need at least
    # n - 1 periods (timing from after start() flaked on CI: 600 SYNCs in "1.196 s")
    # lower bound: the SYNCs need at least this long; a loaded machine only takes longer
    assert syncs >= 600 and (syncs - 1) * clock.period_ns <= elapsed_ns
    assert sim_rig.drive.stats.syncs - syncs0 >= 0.8 * (syncs - 2)
    assert cycles >= 0.7 * syncs  # one cycle per TPDO
    fb = actuator.feedback()
    assert fb is not None and fb.value.stroke_m == pytest.approx(2e-3, abs=50e-6)
    timing = actuator.timing()
    assert timing.samples >= 0.7 * cycles and 0 < timing.p50_us < 1e4
    s = clock.summary()
    assert s["clock"] == "sync" and s["cycles"] >= cycles and s["syncs"] == clock.syncs
    assert 0 < s["sync_to_tpdo_p50_us"] < 1e4
    if pump:  # canopen's notifier stopped: the TPDO was read on this thread
        assert actuator._pumping
    assert actuator.link_ok() and actuator.events() == []


def test_fault_reset_from_the_loop_survives_several_rpdos_per_sync(sim_rig, actuator) -> None:
    """The drive applies only the last RPDO before each SYNC: the reset's 0 -> 0x80 edge
    must last several SYNCs, whatever the loop's rate."""
    actuator.node.sdo[0x2000].raw = 50  # SYNC-loss tolerance: 50 x 2 ms
    clock = SyncClock(actuator, RATE_HZ)
    clock.start()  # from now on no SDO: this thread reads the bus only in clock.wait()
    try:
        _run(clock, actuator, 1e-3, 0.3)
        time.sleep(0.5)  # the loop stalls: no SYNC, the drive faults (EMCY 0x8700)
        deadline = time.monotonic() + 2.0
        while actuator.statusword & 0x8 == 0 and time.monotonic() < deadline:
            clock.wait()
            actuator.command(1e-3)
        assert actuator.fault() is not None and actuator.state == "FAULT"
        actuator.request_fault_reset()
        end = time.monotonic() + 2.0
        while time.monotonic() < end and actuator.state != "OPERATION ENABLED":
            clock.wait()
            for _ in range(3):  # a loop faster than SYNC: 3 RPDOs per SYNC
                actuator.command(1e-3)
        assert actuator.state == "OPERATION ENABLED"
        assert actuator.fault() is None
        _settle(clock, actuator, 1.5e-3, sim_rig.plant)
        assert sim_rig.plant.stroke == pytest.approx(1.5e-3, abs=50e-6)
    finally:
        clock.close()
    events = [e[0] for e in actuator.events()]
    assert events.count("actuator_fault") >= 1 and "fault_cleared" in events


def test_sync_clock_checks_its_switch_interval(actuator) -> None:
    with pytest.raises(ConfigError, match="switch_interval_s"):
        SyncClock(actuator, RATE_HZ, switch_interval_s=0.0)


def test_guidectl_run_on_the_simulated_drive(tmp_path) -> None:
    """``guidectl run --actuator cia402`` guides the virtual rig (real time, firmware-sim
    with the drive): the SYNC-driven loop, the run JSON's TPDO -> RPDO timing, and no
    fault from the rig's native-actuator guard."""
    cmd = [
        sys.executable, "-c", "from guidectl.cli.main import main; main()",
        "run", "--actuator", "cia402", "--node-id", "9",
        "--duration", "5", "--seed", "2", "--json", "--can-log", "none",
        "--log-dir", str(tmp_path), "--switch-interval", "500",
    ]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert summary["loop"]["clock"] == "sync"
    assert summary["loop"]["switch_interval_s"] == pytest.approx(5e-4)
    act = summary["actuator"]
    assert act["kind"] == "cia402" and act["node_id"] == 9 and act["mode"] == "csp"
    timing = act["tpdo_to_rpdo"]
    # one cycle per TPDO: as many as the rig (a Python process) answers SYNCs -- on a
    # loaded 2-core machine far fewer than 1000 a second
    assert timing["samples"] > 300 and 0 < timing["p50_us"] <= timing["p99_us"], summary["loop"]
    names = [f["name"] for f in summary["faults"]]
    assert "rig_fault" not in names  # no ActuatorCommand: the rig's guard stays out of it
    assert summary["error_mm"]["samples"] > 500, summary["loop"]
    # guided (unguided the default disturbance moves the web by mm); a loaded CI machine
    # without SCHED_FIFO starves the rig now and then, hence the loose bound
    assert summary["true_error_mm"]["p99"] < 1.0, (summary["true_error_mm"], summary["faults"])
