"""Loop timing benchmark: guidectl's absolute-deadline clock vs a naive ``sleep(period)`` loop.

Both loops run the same work at 1 kHz against the virtual rig in another process
(firmware-sim, socketcand, real time): read the latest exiting-span sample, run the
designed controller, send the ActuatorCommand. Printed (and written as JSON):

* lateness of each cycle start against the ideal schedule ``t0 + k * period``
  (p50 / p99 / max, µs) and overruns (cycles more than one period late);
* cycles actually run in the time (a relative sleep drifts and loses cycles);
* sensor-in -> command-out latency: from the reception of the sample a cycle used to
  the moment its command was handed to the link (p50 / p99 / max, µs).

Also the guide loop run on the guiding head's frame (``--trigger sensor``), and with
``--busy`` everything again with one core kept busy by another process.

Usage::

    python benchmarks/loop_benchmark.py --seconds 10 --out loop_benchmark.json
    python benchmarks/loop_benchmark.py --seconds 60 --busy
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import multiprocessing
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from guidectl.design import design_for_profile
from guidectl.link import open_link
from guidectl.link.base import RigLink
from guidectl.loop.clock import Clock, SampleTriggeredClock
from guidectl.loop.engine import GuideLoop, LoopConfig
from guidectl.loop.timing import LatencyHistogram, RealtimeClock
from guidectl.protocol.messages import ActuatorCommand, ActuatorMode
from guidectl.rig import load_profile
from guidectl.rig.virtual import VirtualRig


def _hist_dict(h: LatencyHistogram) -> dict[str, float]:
    return {
        "p50_us": h.percentile_us(50),
        "p99_us": h.percentile_us(99),
        "max_us": h.max_ns / 1000.0,
        "n": h.count,
    }


def naive_loop(link: RigLink, seconds: float, rate: float) -> dict[str, Any]:
    """The loop as often written: do the work, then ``time.sleep(period)``."""
    profile = load_profile()
    controller = design_for_profile(profile).controller()
    period = 1.0 / rate
    lateness, latency = LatencyHistogram(), LatencyHistogram()
    overruns = 0
    t0 = time.perf_counter()
    k = 0
    while True:
        now = time.perf_counter()
        if now - t0 >= seconds:
            break
        ideal = t0 + k * period
        late = now - ideal
        lateness.add(int(late * 1e9))
        if late > period:
            overruns += 1
        sample = link.latest("EdgeSensor3")
        if sample is not None:
            y = float(sample.signals["Position"]) * 1e-6
            u = controller.update(-y, profile.machine_speed, period)
            link.send(
                "ActuatorCommand", ActuatorCommand(u, enable=True, mode=ActuatorMode.POSITION)
            )
            latency.add(int((time.monotonic() - sample.t_rx) * 1e9))
        k += 1
        time.sleep(period)
    return {
        "cycles": k,
        "expected_cycles": round(seconds * rate),
        "overruns": overruns,
        "lateness": _hist_dict(lateness),
        "sensor_to_command": _hist_dict(latency),
    }


def guidectl_loop(link: RigLink, seconds: float, rate: float, trigger: str) -> dict[str, Any]:
    """The guide loop engine, on its own clock (``trigger="clock"``: absolute deadlines)
    or on the guiding head's frame (``"sensor"``), timed by the loop itself."""
    profile = load_profile()
    design = design_for_profile(profile)
    clock: Clock = (
        RealtimeClock(rate) if trigger == "clock" else SampleTriggeredClock(link, "EdgeSensor3")
    )
    loop = GuideLoop(link, profile, design.controller(), LoopConfig(rate_hz=rate), clock=clock)
    loop.run(seconds)
    s = loop.summary()
    lp = s["loop"]
    return {
        "cycles": lp["cycles"],
        "expected_cycles": round(seconds * rate),
        "overruns": lp["overruns"],
        "lateness": {"p50_us": lp["p50_us"], "p99_us": lp["p99_us"], "max_us": lp["max_us"]},
        "compute": {"p50_us": lp["compute_p50_us"], "p99_us": lp["compute_p99_us"]},
        "sensor_to_command": {
            "p50_us": lp["sensor_to_command_p50_us"],
            "p99_us": lp["sensor_to_command_p99_us"],
        },
        "error_mm": s["error_mm"],
        "faults": [f["name"] for f in s["faults"]],
        "rejected_samples": s["rejected_samples"],
    }


def _busy() -> None:
    while True:
        pass


def main() -> None:
    """Run the loops against one virtual rig each and print the comparison."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--busy", action="store_true", help="keep one core busy meanwhile")
    ap.add_argument("--out", default="loop_benchmark.json")
    args = ap.parse_args()
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
    logging.getLogger("guidectl").setLevel(logging.ERROR)
    results: dict[str, Any] = {"seconds": args.seconds, "rate_hz": args.rate, "busy": args.busy}
    busy = multiprocessing.Process(target=_busy, daemon=True) if args.busy else None
    if busy is not None:
        busy.start()
    runs: dict[str, Callable[[RigLink], dict[str, Any]]] = {
        "guidectl": lambda link: guidectl_loop(link, args.seconds, args.rate, "clock"),
        "guidectl_sensor_triggered": lambda link: guidectl_loop(
            link, args.seconds, args.rate, "sensor"
        ),
        "naive_sleep": lambda link: naive_loop(link, args.seconds, args.rate),
    }
    try:
        for name, fn in runs.items():
            with VirtualRig("socketcand", clock="realtime") as rig:
                cfg = rig.link_config()
                link = open_link(cfg.pop("kind"), **cfg)
                try:
                    link.wait_for("EdgeSensor3", 5.0)
                    results[name] = fn(link)
                finally:
                    link.shutdown()
    finally:
        if busy is not None:
            busy.terminate()
            busy.join(5)
    g, n = results["guidectl"], results["naive_sleep"]
    results["ratio_p99_lateness_naive_over_guidectl"] = (
        n["lateness"]["p99_us"] / g["lateness"]["p99_us"] if g["lateness"]["p99_us"] else math.inf
    )
    Path(args.out).write_text(json.dumps(results, indent=2))
    for name in runs:
        r = results[name]
        compute = r.get("compute")
        per10k = 1e4 * r["overruns"] / max(1, r["cycles"])
        print(
            f"{name:26s} cycles {r['cycles']}/{r['expected_cycles']}  lateness p50 "
            f"{r['lateness']['p50_us']:.0f} us p99 {r['lateness']['p99_us']:.0f} us  "
            f"overruns {r['overruns']} ({per10k:.1f}/10k)  sensor->command "
            f"p50 {r['sensor_to_command']['p50_us']:.0f} us "
            f"p99 {r['sensor_to_command']['p99_us']:.0f} us"
            + (
                f"  compute p50 {compute['p50_us']:.0f} us p99 {compute['p99_us']:.0f} us"
                if compute
                else ""
            )
            + (f"  faults {r['faults']} refused {r['rejected_samples']}" if "faults" in r else "")
        )
    print(f"naive/guidectl p99 lateness: {results['ratio_p99_lateness_naive_over_guidectl']:.1f}x")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
