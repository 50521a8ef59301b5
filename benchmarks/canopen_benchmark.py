"""CiA 402 drive timing: in a SYNC-driven loop, the drive's TPDO in → guidectl's RPDO out.

guidectl produces SYNC at the loop rate; the (simulated) drive answers each SYNC with
TPDO1 (statusword + position actual); the loop wakes on that TPDO
(:meth:`Cia402Actuator.wait_feedback`), computes the next set point (a sine trajectory
and a proportional correction on the feedback, standing in for the guide controller) and
sends RPDO1 (controlword + target position). The latency is measured inside the
actuator from the TPDO's arrival (canopen callback) to the return of the RPDO send.

    python benchmarks/canopen_benchmark.py                       # virtual bus, in process
    python benchmarks/canopen_benchmark.py --link socketcand     # firmware-sim subprocess
    python benchmarks/canopen_benchmark.py --link socketcand --sync-clock --sched-fifo 50 \
        --switch-interval-us 200 --rig-fifo 40                    # guidectl run's loop

Prints the figures (µs) and, with ``--json``, one JSON line.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import threading
import time

import can
import canopen

from firmware_sim.cia402 import Cia402Drive
from firmware_sim.node import RigNode
from firmware_sim.plant import Plant
from guidectl.canopen import Cia402Actuator, Cia402Config, open_cia402_actuator
from guidectl.canopen.clock import SyncClock
from guidectl.link.contracts import Timed
from guidectl.protocol.messages import SliderFeedback
from guidectl.rig import load_profile
from guidectl.rig.virtual import VirtualRig

NODE_ID = 9
OPTS = argparse.Namespace(sync_clock=False, sched_fifo=None, switch_interval_us=None, rig_fifo=None)


def _loop(
    act: Cia402Actuator, seconds: float, rate_hz: float, in_callback: bool
) -> dict[str, float]:
    t0 = time.monotonic()
    missed = 0
    cycles = 0
    refused = 0
    err_max = 0.0

    def step(fb: Timed[SliderFeedback]) -> None:
        nonlocal cycles, err_max, refused
        t = time.monotonic() - t0
        ref = 2e-3 * math.sin(2 * math.pi * 0.5 * t)
        if not act.command(ref + 0.2 * (ref - fb.value.stroke_m)):
            refused += 1
        cycles += 1
        if t > 1.0:
            err_max = max(err_max, abs(ref - fb.value.stroke_m))

    if OPTS.sync_clock:  # guidectl run's SYNC-driven loop: SyncClock
        clock = SyncClock(
            act, rate_hz, sched_fifo=OPTS.sched_fifo,
            switch_interval_s=OPTS.switch_interval_us * 1e-6 if OPTS.switch_interval_us else None,
        )  # fmt: skip
        clock.start()
        try:
            while time.monotonic() - t0 < seconds:
                clock.wait()
                fb = act.feedback()
                if fb is not None:
                    step(fb)
        finally:
            clock.close()
        missed = clock.missed
    elif in_callback:
        act.add_feedback_callback(step)
        time.sleep(seconds)
    else:
        while time.monotonic() - t0 < seconds:
            fb = act.wait_feedback(0.05)
            if fb is None:
                missed += 1
                continue
            step(fb)
    timing = act.timing()
    events = [e[0] for e in act.events()]
    return {
        "commands_refused": refused,
        "events": {name: events.count(name) for name in sorted(set(events))},
        "rate_hz": rate_hz,
        "cycles": cycles,
        "missed_tpdo": missed,
        "syncs_sent": act.syncs_sent,
        "samples": timing.samples,
        "p50_us": timing.p50_us,
        "p99_us": timing.p99_us,
        "max_us": timing.max_us,
        "tracking_error_max_mm": err_max * 1e3,
    }


def run_virtual(seconds: float, rate_hz: float, in_callback: bool) -> dict[str, float]:
    channel = "canopen-benchmark"
    # the ideal servo: these test the protocol and the 402 state machine, not drive physics
    plant = Plant(
        load_profile(), fidelity="second", dt=5e-4, seed=0, disturbances=False, noise=False
    )
    drive = Cia402Drive(plant, NODE_ID)
    tap = drive.attach(can.Bus(interface="virtual", channel=channel, ignore_config=True))
    node = RigNode(tap, plant, clock="realtime")
    thread = threading.Thread(target=node.run, daemon=True)
    thread.start()
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel, ignore_config=True)
    act = Cia402Actuator(network, Cia402Config(node_id=NODE_ID), sync_period_s=1 / rate_hz)
    try:
        act.start()
        act.node.sdo[0x2000].raw = 500
        return _loop(act, seconds, rate_hz, in_callback)
    finally:
        act.shutdown()
        network.disconnect()
        node.stop()
        thread.join(5)
        tap.shutdown()


def run_socketcand(seconds: float, rate_hz: float, in_callback: bool) -> dict[str, float]:
    rig = VirtualRig(
        "socketcand",
        clock="realtime",
        extra_args=["--no-noise", "--no-disturbance", "--drive", "cia402", "--node-id",
                    str(NODE_ID)],
    )  # fmt: skip
    rig.start()
    try:
        if OPTS.rig_fifo:  # the rig is the machine: the host's load does not slow it
            for tid in os.listdir(f"/proc/{rig.proc.pid}/task"):
                with contextlib.suppress(ProcessLookupError):
                    os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(OPTS.rig_fifo))
        cfg = rig.link_config()
        cfg.pop("kind")
        act = open_cia402_actuator(Cia402Config(node_id=NODE_ID), cfg, loop_rate_hz=rate_hz)
        try:
            act.node.sdo[0x2000].raw = 500
            return _loop(act, seconds, rate_hz, in_callback)
        finally:
            act.shutdown()
    finally:
        rig.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--link", choices=["virtual", "socketcand"], default="virtual")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=1000.0, help="SYNC / loop rate, Hz")
    parser.add_argument(
        "--in-callback",
        action="store_true",
        help="compute and send the RPDO in the TPDO callback (receive thread) instead of "
        "waking a loop thread",
    )
    parser.add_argument(
        "--sync-clock", action="store_true",
        help="the loop on guidectl.canopen.clock.SyncClock (SYNC from the loop thread, the "
        "TPDO read on it), as guidectl run --actuator cia402",
    )  # fmt: skip
    parser.add_argument("--sched-fifo", type=int, help="with --sync-clock: SCHED_FIFO priority")
    parser.add_argument("--switch-interval-us", type=float, help="with --sync-clock")
    parser.add_argument("--rig-fifo", type=int, help="socketcand: SCHED_FIFO for the rig")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    OPTS.__dict__.update(vars(args))
    run = run_virtual if args.link == "virtual" else run_socketcand
    out = {"link": args.link, **run(args.seconds, args.rate, args.in_callback)}
    if args.json:
        print(json.dumps(out))
        return
    where = "in the TPDO callback" if args.in_callback else "loop thread woken by the TPDO"
    if args.sync_clock:
        where = (
            f"SyncClock, SCHED_FIFO {args.sched_fifo}, switch interval "
            f"{args.switch_interval_us or 5000:g} us, rig SCHED_FIFO {args.rig_fifo}"
        )
    print(f"CiA 402 SYNC-driven loop ({where}), {args.link}, {args.rate:g} Hz, {args.seconds:g} s")
    print(f"  cycles {out['cycles']}, SYNC sent {out['syncs_sent']}, "
          f"TPDO waits timed out {out['missed_tpdo']}")  # fmt: skip
    print(f"  TPDO in -> RPDO out: p50 {out['p50_us']:.0f} us, p99 {out['p99_us']:.0f} us, "
          f"max {out['max_us']:.0f} us ({out['samples']} samples)")  # fmt: skip
    print(
        f"  tracking error (after 1 s) max {out['tracking_error_max_mm']:.3f} mm; "
        f"commands refused (link lost) {out['commands_refused']}; events {out['events']}"
    )


if __name__ == "__main__":
    main()
