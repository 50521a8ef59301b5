"""The controller table: design, simc-pi and zn-pid on the same rig, seeds and disturbance.

Each case is one call of :func:`run_case` ``(profile, controller, seed, duration) ->
metrics``; the table is the mean over the seeds. Columns: measured p99 / max of the
guiding error (µm), its IAE (mm·s), the share of cycles in which the slider moved at
its rate limit (from the logged stroke), and the *true* web error (p99 / max / IAE) --
the last only when the path used can see the true web (see :data:`PATH`).

Path used on this branch (``PATH = "lockstep-subprocess"``): the virtual rig
(firmware-sim) started as a subprocess in lockstep (:class:`guidectl.rig.virtual.VirtualRig`)
and :class:`guidectl.loop.engine.GuideLoop` with a :class:`~guidectl.loop.clock.LockstepClock`,
i.e. what ``guidectl run --lockstep --json`` does. That path logs only what the
controller measures, so the true-error columns print ``-``. When the in-process
lockstep rig exists, :func:`run_case` is the one function to re-point.

Usage::

    python benchmarks/controller_table.py --rig shelton1968 --seconds 60 --seeds 1-5
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from guidectl.design import design_for_profile
from guidectl.link import open_link
from guidectl.loop.clock import LockstepClock
from guidectl.loop.engine import LOG_COLUMNS, GuideLoop, LoopConfig
from guidectl.loop.recorder import CycleLog
from guidectl.rig import load_profile
from guidectl.rig.virtual import VirtualRig

PATH = "lockstep-subprocess"
CONTROLLERS = ("design", "simc-pi", "zn-pid")


def _read_log(path: Path) -> dict[str, np.ndarray]:
    rows = [ln for ln in path.read_text().splitlines() if ln and not ln.startswith("#")]
    reader = csv.DictReader(rows)
    cols: dict[str, list[float]] = {}
    for r in reader:
        for k in ("t_s", "error_m", "stroke_m", "mode"):
            v = r.get(k, "")
            try:
                cols.setdefault(k, []).append(float(v))
            except ValueError:
                cols.setdefault(k, []).append(math.nan)
    return {k: np.asarray(v) for k, v in cols.items()}


def run_case(rig: str, controller: str, seed: int, duration: float) -> dict[str, Any]:
    """One run: the rig profile, a controller name, the sim's seed, seconds -> metrics."""
    profile = load_profile(rig)
    design = design_for_profile(profile)
    ctrl = design.controller(controller)
    rate = profile.loop_rate
    with tempfile.TemporaryDirectory() as tmp, VirtualRig(
        "socketcand", rig=rig, clock="lockstep", extra_args=["--seed", str(seed)]
    ) as vr:
        cfg = vr.link_config()
        link = open_link(cfg.pop("kind"), **cfg)
        log_path = Path(tmp) / "cycles.csv"
        loop = GuideLoop(
            link,
            profile,
            ctrl,
            LoopConfig(rate_hz=rate, sensor_timeout=profile.sensors_timeout),
            clock=LockstepClock(link, cycle_us=round(1e6 / rate)),
            cycle_log=CycleLog(log_path, LOG_COLUMNS, {"kind": "controller_table"}),
        )
        try:
            loop.run(duration)
        finally:
            link.shutdown()
        summary = loop.summary(log_path)
        cols = _read_log(log_path)
    e = cols["error_m"]
    ok = np.isfinite(e)
    dt = 1.0 / rate
    stroke = cols["stroke_m"]
    rate_abs = np.abs(np.diff(stroke)) / dt
    at_limit = float(np.mean(rate_abs >= 0.98 * profile.servo_max_rate)) if rate_abs.size else 0.0
    em = summary["error_mm"]
    return {
        "controller": controller,
        "seed": seed,
        "measured_p99_um": em["p99"] * 1e3,
        "measured_max_um": em["max"] * 1e3,
        "measured_iae_mm_s": float(np.sum(np.abs(e[ok])) * dt * 1e3),
        "rate_limit_share": at_limit,
        "true_p99_um": None,
        "true_max_um": None,
        "true_iae_mm_s": None,
        "path": PATH,
    }


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in text.split(",")]


def _fmt(x: Any, spec: str) -> str:
    width = int(spec.split(".")[0])
    return f"{'-':>{width}s}" if x is None else format(x, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", default="shelton1968")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--seeds", default="1-5")
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    ap.add_argument("--out", type=Path, help="also write the rows as JSON")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    rows = []
    for name in args.controllers.split(","):
        for seed in _seeds(args.seeds):
            rows.append(run_case(args.rig, name, seed, args.seconds))
    keys = (
        "measured_p99_um",
        "measured_max_um",
        "measured_iae_mm_s",
        "true_p99_um",
        "true_max_um",
        "true_iae_mm_s",
        "rate_limit_share",
    )
    print(f"{args.rig}, {args.seconds:g} s, seeds {args.seeds}, path {PATH} (mean over seeds)")
    print(
        f"{'controller':12s}{'meas p99 um':>12s}{'meas max um':>12s}{'meas IAE mm.s':>14s}"
        f"{'true p99 um':>12s}{'true max um':>12s}{'true IAE mm.s':>14s}{'at rate lim':>12s}"
    )
    for name in args.controllers.split(","):
        rs = [r for r in rows if r["controller"] == name]
        m = {
            k: (None if rs[0][k] is None else float(np.mean([r[k] for r in rs]))) for k in keys
        }
        print(
            f"{name:12s}{_fmt(m['measured_p99_um'], '12.1f')}{_fmt(m['measured_max_um'], '12.1f')}"
            f"{_fmt(m['measured_iae_mm_s'], '14.3f')}{_fmt(m['true_p99_um'], '12.1f')}"
            f"{_fmt(m['true_max_um'], '12.1f')}{_fmt(m['true_iae_mm_s'], '14.3f')}"
            f"{m['rate_limit_share'] * 100:11.1f}%"
        )
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
