"""Benchmark: a 12-point lockstep sweep on the virtual rig, wall time from start to result.

Runs ``hil.experiments.sweep`` exactly as ``hil sweep`` does (the virtual rig in this
process, codec-free, lockstep, default settings and sensor noise; ``--virtual-link
socketcand`` for a firmware-sim subprocess), 12 ``omega T1`` points
spaced evenly in log from 0.25 to 8, and prints the wall time (rig start, sweep,
``bode.png``) with the simulated time it covered and the worst deviation from theory.
The target is < 5 s on 2 cores (issue 12).

    python3 benchmarks/sweep_benchmark.py [--experiment steering-guide] [--points 12]
        [--fidelity second] [--no-noise] [--out DIR] [--json] [--cli]
        [--virtual-link inproc|inproc-codec|socketcand]

``--cli`` times the command line instead (``python -m hil.cli sweep ...`` as a new
process: interpreter start and imports included).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hil.experiments import sweep  # first: hil sets one BLAS thread before numpy loads
from hil.sweep_results import SweepResult
from hil.theory import EXPERIMENTS

TARGET_S = 5.0


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print the wall time."""
    import numpy as np  # imported by hil first, with one BLAS thread (hil._threads)

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--experiment", choices=EXPERIMENTS[:2], default="steering-guide")
    p.add_argument("--points", type=int, default=12, help="number of omega T1 points")
    p.add_argument("--fidelity", choices=["first", "second", "numeric"], default="second")
    p.add_argument("--noise", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--out", type=Path, help="keep the results here (default: a temp dir)")
    p.add_argument("--json", action="store_true", help="one JSON line on stdout")
    p.add_argument("--cli", action="store_true", help="time `hil sweep` as a new process")
    p.add_argument(
        "--virtual-link", choices=["inproc", "inproc-codec", "socketcand"], default="inproc"
    )
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
    points = list(np.geomspace(0.25, 8.0, args.points))
    with tempfile.TemporaryDirectory(prefix="hil-bench-") as tmp:
        out = args.out if args.out is not None else Path(tmp) / "sweep"
        t0 = time.perf_counter()
        cpu0 = os.times()
        if args.cli:
            cmd = [
                sys.executable,
                "-m",
                "hil.cli",
                "sweep",
                "--experiment",
                args.experiment,
                "--points",
                ",".join(f"{w:.6g}" for w in points),
                "--fidelity",
                args.fidelity,
                "--noise" if args.noise else "--no-noise",
                "--out",
                str(out),
                "--virtual-link",
                args.virtual_link,
                "--no-progress",
                "--json",
            ]
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
            res = SweepResult.load(out)
        else:
            res = sweep(
                args.experiment,
                out,
                points=points,
                fidelity=args.fidelity,
                noise=args.noise,
                virtual_link=args.virtual_link,
            )
        wall = time.perf_counter() - t0
        cpu1 = os.times()
    err_db, err_deg = res.errors()
    sim_s = sum(float(q["settle_s"]) + q["cycles"] / float(q["freq_hz"]) for q in res.points)
    report = {
        "experiment": args.experiment,
        "points": len(res),
        "fidelity": args.fidelity,
        "noise": args.noise,
        "wall_s": wall,
        "target_s": TARGET_S,
        "simulated_s": sim_s,
        "cpu_s": (cpu1.user + cpu1.system)
        - (cpu0.user + cpu0.system)
        + (cpu1.children_user + cpu1.children_system)
        - (cpu0.children_user + cpu0.children_system),
        "how": "hil sweep (new process)" if args.cli else "hil.experiments.sweep()",
        "virtual_link": args.virtual_link,
        "cpus": os.cpu_count(),
        "load_average": os.getloadavg()[0],
        "worst_err_db": float(np.nanmax(np.abs(err_db))),
        "worst_err_deg": float(np.nanmax(np.abs(err_deg))),
    }
    if args.json:
        print(json.dumps(report))
    else:
        print(
            f"{args.experiment}: {len(res)}-point lockstep sweep ({report['how']}, "
            f"{args.virtual_link}) in "
            f"{wall:.1f} s wall "
            f"(target < {TARGET_S:g} s; {sim_s:.1f} s simulated, CPU "
            f"{report['cpu_s']:.1f} s, {report['cpus']} CPUs, load "
            f"{report['load_average']:.2f}); worst deviation from theory "
            f"{report['worst_err_db']:.3f} dB, {report['worst_err_deg']:.2f} deg"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
