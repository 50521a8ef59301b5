"""Soak test: the guide loop closed in real time against the virtual rig for minutes.

Runs ``guidectl``'s loop (1 kHz, designed controller, default disturbance and sensor
noise) against firmware-sim in another process over socketcand, with the cycle log
and the CAN log on, and reports: loop lateness p50/p99/max and overruns, guiding error
statistics, faults, and the controller's resident memory at the start (after a
warm-up) and at the end -- the goal is < 5 MB growth over 10 minutes.

Usage::

    python benchmarks/soak.py --minutes 10 --out soak.json
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path
from typing import Any

from guidectl.design import design_for_profile
from guidectl.link import open_link
from guidectl.loop.engine import LOG_COLUMNS, GuideLoop, LoopConfig
from guidectl.loop.recorder import CycleLog, FrameRecorder
from guidectl.loop.timing import RealtimeClock
from guidectl.rig import load_profile
from guidectl.rig.virtual import VirtualRig


def rss_mb() -> float:
    """Resident set size of this process, MB (Linux /proc)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--warmup", type=float, default=15.0, help="seconds before the first RSS")
    ap.add_argument("--out", default="soak.json")
    ap.add_argument("--log-dir", help="keep the run logs here (default: a temp dir)")
    args = ap.parse_args()
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
    profile = load_profile()
    design = design_for_profile(profile)
    logdir = Path(args.log_dir or tempfile.mkdtemp(prefix="guidectl-soak-"))
    samples: list[tuple[float, float]] = []
    with VirtualRig("socketcand", clock="realtime") as rig:
        cfg = rig.link_config()
        kind = cfg.pop("kind")

        def factory() -> Any:
            return open_link(kind, **cfg)

        link = factory()
        link.wait_for("EdgeSensor3", 5.0)
        clock = RealtimeClock(1000.0)
        loop = GuideLoop(
            link,
            profile,
            design.controller(),
            LoopConfig(),
            clock=clock,
            cycle_log=CycleLog(logdir / "cycles.csv", LOG_COLUMNS, {"kind": "soak"}),
            frame_log=FrameRecorder(logdir / "can.asc"),
            link_factory=factory,
        )
        next_sample = [args.warmup]

        def on_cycle(lp: GuideLoop, t: float) -> None:
            if t >= next_sample[0]:
                samples.append((t, rss_mb()))
                next_sample[0] = t + 10.0

        t0 = time.monotonic()
        loop.run(args.minutes * 60.0, on_cycle=on_cycle)
        wall = time.monotonic() - t0
        loop.link.shutdown()
    samples.append((wall, rss_mb()))
    st = clock.stats()
    growth = samples[-1][1] - samples[0][1] if len(samples) > 1 else 0.0
    result = {
        "minutes": args.minutes,
        "loop": st.to_dict(),
        "error_mm": loop.error_stats.to_dict_mm(),
        "faults": [e.to_dict() for e in loop.events],
        "rss_mb_start": samples[0][1],
        "rss_mb_end": samples[-1][1],
        "rss_growth_mb": growth,
        "rss_samples": samples,
        "logs": str(logdir),
    }
    Path(args.out).write_text(json.dumps(result, indent=2))
    print(
        f"soak {args.minutes:g} min: lateness p50 {st.lateness_p50_us:.0f} us, p99 "
        f"{st.lateness_p99_us:.0f} us, max {st.lateness_max_us:.0f} us, overruns {st.overruns} "
        f"of {st.cycles}; error rms {result['error_mm']['rms']:.4f} mm, max "
        f"{result['error_mm']['max']:.4f} mm; faults {len(loop.events)}; RSS "
        f"{samples[0][1]:.1f} -> {samples[-1][1]:.1f} MB (growth {growth:+.2f} MB)"
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
