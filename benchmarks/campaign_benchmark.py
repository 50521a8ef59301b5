"""Benchmark: a parameter campaign on a Dask LocalCluster, wall time including cluster start.

Builds a campaign of ``--runs`` plain guiding runs of ``--duration`` simulated seconds
each (grid: controller x 3 speeds; replicates with the web's tolerances drawn per run),
runs it with ``hil.campaign.run_campaign`` on a LocalCluster of ``--workers`` processes
(cluster start, the designs, every run, results.parquet and summary included), and
prints runs/s, the real-time factor per core and, from the measured rate, the time
1000 runs x 10 s would take. The target of issue 12: 1000 x 10 s on 2 cores < 120 s.

    python3 benchmarks/campaign_benchmark.py [--runs 24] [--duration 10] [--workers 2]
        [--out DIR] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

from hil.campaign import run_campaign

TARGET_RUNS, TARGET_DURATION, TARGET_S = 1000, 10.0, 120.0

SPEC = """\
[campaign]
name = "benchmark"
scenario = "run"
duration = "{duration} s"
seed = 2026
seeds = {seeds}
[grid]
controller = ["design", "zn-pid"]
speed = ["500 ft/min", "1000 ft/min", "1500 ft/min"]
[random]
modulus = {{ normal = "510000 psi", rel_sd = 0.05 }}
thickness = {{ normal = "0.009 in", rel_sd = 0.03 }}
"""


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print the figures."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=24, help="runs (rounded up to a multiple of 6)")
    p.add_argument("--duration", type=float, default=10.0, help="simulated s per run")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    p.add_argument("--out", type=Path, help="output directory (default: a temporary one)")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    seeds = max(1, math.ceil(args.runs / 6))
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "campaign"
        spec = Path(tmp) / "benchmark.toml"
        spec.write_text(SPEC.format(duration=args.duration, seeds=seeds))
        t0 = time.perf_counter()
        res = run_campaign(spec, out, workers=args.workers, progress=sys.stderr, plot=False)
        wall = time.perf_counter() - t0
    s = res.summary
    runs = res.ran
    sim = s["simulated_s"]
    cores = max(res.workers, 1)
    rtf_core = sim / wall / cores
    projected = TARGET_RUNS * TARGET_DURATION / (sim / wall) if sim > 0 else math.inf
    print(f"campaign: {runs} runs x {args.duration:g} s simulated on {cores} worker(s)")
    print(f"  wall (cluster start, designs, runs, files) {wall:8.1f} s")
    print(f"  runs/s                                      {runs / wall:8.3f}")
    print(f"  simulated s / wall s                        {sim / wall:8.2f}")
    print(f"  real-time factor per core                   {rtf_core:8.2f}x")
    print(
        f"  real-time factor per CPU second (runs only) {s['realtime_factor_per_cpu_s'] or 0:8.2f}x"
    )
    print(f"  errors                                      {res.errors:8d}")
    print(
        f"  1000 x 10 s at this rate: {projected:.0f} s "
        f"(target < {TARGET_S:g} s on 2 cores: {'met' if projected < TARGET_S else 'not met'}; "
        f"it needs {TARGET_RUNS * TARGET_DURATION / TARGET_S / 2:.0f}x real time per core)"
    )
    if args.json:
        print(
            json.dumps(
                {
                    "runs": runs,
                    "duration_s": args.duration,
                    "workers": cores,
                    "wall_s": wall,
                    "runs_per_s": runs / wall,
                    "realtime_factor_per_core": rtf_core,
                    "realtime_factor_per_cpu_s": s["realtime_factor_per_cpu_s"],
                    "projected_1000x10s_s": projected,
                    "errors": res.errors,
                }
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
