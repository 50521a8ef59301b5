"""The virtual rig: step cost, firmware fault reactions and bus capacity (in-process).

Usage::

    python benchmarks/rig_fault_benchmark.py [--seconds 5] [--json]

Prints

* the plant step cost per 1 ms rig cycle for each fidelity (plain Python; the ``machine``
  plant at its default 0.5 ms step, i.e. two plant steps per cycle), and the whole rig
  cycle (plant + firmware + encoding and sending the 1 ms frames with cantools) on a bus
  that only counts;
* the firmware's fault reactions, in lockstep sim time: heartbeat loss -> drive fault and
  slider standstill; repeated command counters -> stuck-controller fault;
* what the emulated CAN bus carries of the rig's traffic at 500 kbit/s and 1 Mbit/s.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from typing import Any

import can

from firmware_sim.node import RigNode
from firmware_sim.plant import FIDELITIES, Plant
from firmware_sim.transports import BusCapacity
from guidectl.protocol.codec import get_codec
from guidectl.protocol.counters import CounterGen
from guidectl.rig import load_profile

CODEC = get_codec()


class CountingBus(can.BusABC):
    """A bus that carries frames at a bit rate (BusCapacity) and keeps nothing."""

    def __init__(self, bitrate: float = 1e6) -> None:
        self.capacity = BusCapacity(bitrate)
        super().__init__(channel="count")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.capacity.admit(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


class Controller:
    """Frames a controller would send, fed straight into the node."""

    def __init__(self, node: RigNode) -> None:
        self.node = node
        self.gens = {n: CounterGen() for n in ("ActuatorCommand", "CtrlHeartbeat")}

    def send(self, name: str, signals: dict[str, Any], counter: int | None = None) -> None:
        signals = dict(signals, Counter=next(self.gens[name]) if counter is None else counter)
        fid, data = CODEC.encode(name, signals)
        self.node.handle(
            can.Message(arbitration_id=fid, data=data, is_extended_id=fid > 0x7FF)
        )

    def command(self, stroke_um: int, counter: int | None = None) -> None:
        self.send(
            "ActuatorCommand",
            {"StrokeSetpoint": stroke_um, "VelocityCommand": 0, "Enable": 1, "Mode": "position"},
            counter,
        )

    def heartbeat(self) -> None:
        self.send("CtrlHeartbeat", {"State": "running", "UptimeMs": self.node.sim_us // 1000})


def _min_cost(step, seconds: float, block: int = 200) -> float:
    """Per-call µs of ``step()``: the fastest of many short blocks (the machine is shared;
    the minimum is the cost without other processes' interference)."""
    best = float("inf")
    for _ in range(max(1, round(seconds * 1000 / block))):
        t0 = time.perf_counter()
        for _ in range(block):
            step()
        best = min(best, (time.perf_counter() - t0) / block)
    return best * 1e6


def plant_cost(seconds: float) -> dict[str, float]:
    profile = load_profile()
    out = {}
    for fid in FIDELITIES:
        p = Plant(profile, fidelity=fid, seed=1)
        p.command_actuator("position", 1e-3, enable=True)
        p.advance(0.2)

        def cycle(p: Plant = p) -> None:
            p.advance(1e-3)
            p.outputs()

        out[fid] = _min_cost(cycle, seconds)
    return out


def node_cycle_cost(seconds: float) -> float:
    bus = CountingBus()
    node = RigNode(bus, Plant(load_profile(), seed=1), clock="lockstep")
    ctrl = Controller(node)
    ctrl.heartbeat()
    ctrl.command(1000)
    try:
        return _min_cost(lambda: node.advance_us(1000), seconds)
    finally:
        bus.shutdown()


def run_ms(node: RigNode, ctrl: Controller, ms: int, heartbeat: bool, counter=None) -> list:
    trace = []
    for _ in range(ms):
        if heartbeat and node.sim_us % 100_000 == 0:
            ctrl.heartbeat()
        ctrl.command(-1000 + node.sim_us // 1000 * 2, counter)  # a 2 mm/s ramp
        node.advance_us(1000)
        trace.append((node.sim_us * 1e-6, node.plant.stroke, node.guard.fault))
    return trace


def fault_reactions() -> dict[str, float]:
    logging.getLogger("firmware_sim").setLevel(logging.ERROR)
    out = {}
    node = RigNode(CountingBus(), Plant(load_profile(), seed=1), clock="lockstep")
    ctrl = Controller(node)
    run_ms(node, ctrl, 1000, heartbeat=True)
    last_hb = 0.9
    trace = run_ms(node, ctrl, 1000, heartbeat=False)
    node.bus.shutdown()
    t_fault = next(t for t, _, f in trace if f is not None)
    strokes = [(t, s) for t, s, _ in trace]
    t_still = next(
        t for (t, s), (_, s2) in zip(strokes, strokes[1:], strict=False) if t > t_fault and s == s2
    )
    out["heartbeat_loss_to_fault_ms"] = (t_fault - last_hb) * 1e3
    out["heartbeat_loss_to_standstill_ms"] = (t_still - last_hb) * 1e3
    node = RigNode(CountingBus(), Plant(load_profile(), seed=1), clock="lockstep")
    ctrl = Controller(node)
    run_ms(node, ctrl, 1000, heartbeat=True)
    trace = run_ms(node, ctrl, 1000, heartbeat=True, counter=5)
    t_fault = next(t for t, _, f in trace if f is not None)
    out["repeats_to_stuck_fault_ms"] = (t_fault - 1.0) * 1e3
    out["ignored_repeats"] = node.stats.ignored_repeats
    node.bus.shutdown()
    return out


def bus_capacity(seconds: float) -> dict[str, dict[str, float]]:
    out = {}
    for rate in (500_000, 1_000_000):
        bus = CountingBus(rate)
        node = RigNode(bus, Plant(load_profile(), seed=1), clock="lockstep")
        node.advance_us(round(seconds * 1e6))
        s = bus.capacity.stats()
        bus.shutdown()
        out[f"{rate // 1000} kbit/s"] = {
            "frames_per_s": s["carried"] / seconds,
            "dropped_per_s": s["dropped"] / seconds,
            "delayed_share": s["delayed"] / max(1, s["carried"]),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per figure")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    res = {
        "plant_us_per_1ms_cycle": plant_cost(args.seconds),
        "rig_cycle_us_machine_with_publish": node_cycle_cost(args.seconds),
        "fault_reactions": fault_reactions(),
        "bus": bus_capacity(args.seconds),
    }
    if args.json:
        print(json.dumps(res, indent=2))
        return
    print("plant step per 1 ms rig cycle (plant.advance(1 ms) + outputs())")
    for fid, us in res["plant_us_per_1ms_cycle"].items():
        print(f"  {fid:8s} {us:8.1f} us   ({1000 / us:6.0f}x real time)")
    us = res["rig_cycle_us_machine_with_publish"]
    print(f"whole rig cycle, machine + firmware + 7 frames encoded: {us:.1f} us")
    print("firmware fault reactions (lockstep sim time)")
    for k, v in res["fault_reactions"].items():
        print(f"  {k:34s} {v:8.1f}")
    print("bus capacity (rig traffic in lockstep, 6 frames per 1 ms + 10/100 ms frames)")
    for rate, s in res["bus"].items():
        print(
            f"  {rate:12s} carried {s['frames_per_s']:7.0f} frames/s, dropped "
            f"{s['dropped_per_s']:6.0f}/s, delayed {100 * s['delayed_share']:5.1f} %"
        )


if __name__ == "__main__":
    main()
