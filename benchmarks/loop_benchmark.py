"""Loop timing benchmark: guidectl's absolute-deadline clock vs a naive ``sleep(period)`` loop.

Both loops run the same work at 1 kHz against the virtual rig in another process
(firmware-sim, socketcand, real time): read the latest exiting-span sample, run the
designed controller, send the ActuatorCommand. Printed (and written as JSON):

* lateness of each cycle start against the ideal schedule ``t0 + k * period``
  (p50 / p99 / max, µs) and overruns (cycles more than one period late);
* cycles actually run in the time (a relative sleep drifts and loses cycles);
* sensor-in -> command-out latency: from the reception of the sample a cycle used to
  the moment its command was handed to the link (p50 / p99 / max, µs).

Usage::

    python benchmarks/loop_benchmark.py --seconds 10 --out loop_benchmark.json
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

from guidectl.design import design_for_profile
from guidectl.link import open_link
from guidectl.link.base import RigLink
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


def guidectl_loop(link: RigLink, seconds: float, rate: float) -> dict[str, Any]:
    """The guide loop engine on :class:`RealtimeClock`."""
    profile = load_profile()
    design = design_for_profile(profile)
    clock = RealtimeClock(rate)
    loop = GuideLoop(link, profile, design.controller(), LoopConfig(rate_hz=rate), clock=clock)
    latency = LatencyHistogram()
    orig_send = link.send

    def timed_send(name: str, signals: Any) -> bool:
        ok = orig_send(name, signals)
        if name == "ActuatorCommand":
            sample = link.latest("EdgeSensor3")
            if sample is not None:
                latency.add(int((time.monotonic() - sample.t_rx) * 1e9))
        return ok

    link.send = timed_send  # type: ignore[method-assign]  # benchmark instrumentation only
    try:
        loop.run(seconds)
    finally:
        link.send = orig_send  # type: ignore[method-assign]
    st = clock.stats()
    return {
        "cycles": st.cycles,
        "expected_cycles": round(seconds * rate),
        "overruns": st.overruns,
        "lateness": {
            "p50_us": st.lateness_p50_us,
            "p99_us": st.lateness_p99_us,
            "max_us": st.lateness_max_us,
            "n": st.cycles,
        },
        "compute": {
            "p50_us": st.compute_p50_us,
            "p99_us": st.compute_p99_us,
            "max_us": st.compute_max_us,
        },
        "sensor_to_command": _hist_dict(latency),
        "error_mm": loop.error_stats.to_dict_mm(),
    }


def main() -> None:
    """Run both loops against one virtual rig each and print the comparison."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--out", default="loop_benchmark.json")
    args = ap.parse_args()
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
    results: dict[str, Any] = {"seconds": args.seconds, "rate_hz": args.rate}
    for name, fn in (("guidectl", guidectl_loop), ("naive_sleep", naive_loop)):
        with VirtualRig("socketcand", clock="realtime") as rig:
            cfg = rig.link_config()
            link = open_link(cfg.pop("kind"), **cfg)
            try:
                link.wait_for("EdgeSensor3", 5.0)
                results[name] = fn(link, args.seconds, args.rate)
            finally:
                link.shutdown()
    g, n = results["guidectl"], results["naive_sleep"]
    results["ratio_p99_lateness_naive_over_guidectl"] = (
        n["lateness"]["p99_us"] / g["lateness"]["p99_us"] if g["lateness"]["p99_us"] else math.inf
    )
    Path(args.out).write_text(json.dumps(results, indent=2))
    for name in ("guidectl", "naive_sleep"):
        r = results[name]
        print(
            f"{name:12s} cycles {r['cycles']}/{r['expected_cycles']}  lateness p50 "
            f"{r['lateness']['p50_us']:.0f} us p99 {r['lateness']['p99_us']:.0f} us max "
            f"{r['lateness']['max_us']:.0f} us  overruns {r['overruns']}  sensor->command "
            f"p50 {r['sensor_to_command']['p50_us']:.0f} us "
            f"p99 {r['sensor_to_command']['p99_us']:.0f} us"
        )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
