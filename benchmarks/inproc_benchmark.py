"""Benchmark: the closed loop on the in-process lockstep rig, and where its time goes.

Prints, on this machine, in one run:

1. the codec per frame (encode, decode; µs): the codec **before** (``guidectl/protocol/
   codec.py`` as of commit ``BEFORE``, loaded from git) and **now**;
2. the closed loop (``GuideLoop`` + ``InprocRig``, shelton1968, design controller, noise
   and disturbance on, ``--seconds`` simulated): CPU µs per 1 ms cycle and the real-time
   factor per CPU second (and wall), with the old codec and with the new one -- same
   seed, and the two cycle logs must agree (the codecs are equivalent). CPU time, not
   wall time, is the figure on a shared machine;
3. the cycle split, timed without a profiler: the loop's cycle, the rig's step, the plant;
4. the hot spots: a cProfile of the closed loop, own time per part (loop, rig node,
   plant, link, codec, cantools, python-can, rest) in µs per cycle.

The target of issue 12 is >= 100x real time (10 µs per cycle for everything).

    python3 benchmarks/inproc_benchmark.py [--seconds 5] [--fidelity second] [--json]
"""

from __future__ import annotations

import argparse
import cProfile
import importlib.util
import json
import math
import pstats
import subprocess
import sys
import tempfile
import time
import timeit
from pathlib import Path
from typing import Any

from firmware_sim.inproc import open_inproc_rig
from firmware_sim.plant import Plant
from guidectl.design import design_for_profile
from guidectl.loop.engine import GuideLoop, LoopConfig
from guidectl.protocol.codec import Codec
from guidectl.protocol.messages import (
    ActuatorCommand,
    ActuatorMode,
    EdgeReading,
    EdgeStatus,
    SliderFeedback,
    SliderStatus,
)
from guidectl.rig import load_profile

BEFORE = "934f396"
"""The commit whose codec is the baseline (the codec before issue 12)."""
TARGET_US = 10.0
ROOT = Path(__file__).resolve().parents[1]

PARTS = (
    ("loop", "guidectl/loop/"),
    ("rig node", "firmware_sim/node.py"),
    ("plant", "firmware_sim/plant.py"),
    ("physics", "guidectl/physics/"),
    ("kinematics", "guidectl/physics/kinematics.py"),
    ("design/controller", "guidectl/design/"),
    ("link", "guidectl/link/"),
    ("inproc", "firmware_sim/inproc.py"),
    ("codec", "guidectl/protocol/"),
    ("cantools", "cantools/"),
    ("python-can", "/can/"),
    ("numpy", "numpy/"),
)


def old_codec() -> Codec | None:
    """The codec module of :data:`BEFORE`, imported from git (None without git)."""
    try:
        src = subprocess.run(
            ["git", "-C", str(ROOT), "show", f"{BEFORE}:guidectl/protocol/codec.py"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    path = Path(tempfile.mkdtemp()) / "codec_before.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("codec_before", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod.Codec()  # type: ignore[no-any-return]


def per_frame(codecs: dict[str, Codec], repeat: int = 9) -> dict[str, dict[str, float]]:
    """Best-of-``repeat`` µs per encode / decode of the frames of one cycle, the codecs
    measured alternately (a shared machine's load then hits both alike)."""
    frames = {
        "EdgeSensor3": EdgeReading(1.2e-3, EdgeStatus.VALID).to_signals(),
        "SliderFeedback": SliderFeedback(-0.4e-3, SliderStatus.OK).to_signals(),
        "ActuatorCommand": ActuatorCommand(
            0.7e-3, 0.0, enable=True, mode=ActuatorMode.POSITION
        ).to_signals(),
    }
    out: dict[str, dict[str, float]] = {label: {} for label in codecs}
    n = 2000
    for name, sig in frames.items():
        best: dict[tuple[str, str], float] = {}
        for _ in range(repeat):
            for label, codec in codecs.items():
                fid, data = codec.encode(name, sig)
                for op, fn in (
                    ("encode", lambda c=codec, s=sig, m=name: c.encode(m, s)),
                    ("decode", lambda c=codec, f=fid, d=data: c.decode(f, d)),
                ):
                    t = timeit.timeit(fn, number=n) / n * 1e6
                    best[label, op] = min(best.get((label, op), math.inf), t)
        for (label, op), t in best.items():
            out[label][f"{name} {op}"] = t
    return out


def _rig_and_loop(codec: Codec | None, fidelity: str) -> tuple[Any, GuideLoop, list[Any]]:
    prof = load_profile()
    design = design_for_profile(prof)
    rows: list[tuple[Any, ...]] = []

    class Rows:
        def append(self, values: Any) -> None:
            rows.append(tuple(values))

        def close(self) -> None:
            pass

    rig = open_inproc_rig(prof, seed=1, fidelity=fidelity, codec=codec)
    loop = GuideLoop(
        rig.link,
        prof,
        design.controller(),
        LoopConfig(sensor_timeout=prof.sensors_timeout),
        clock=rig.clock,
        cycle_log=Rows(),  # type: ignore[arg-type]
    )
    return rig, loop, rows


def closed_loop(
    codec: Codec | None, seconds: float, fidelity: str, profile_run: bool = False
) -> tuple[float, float, list[tuple[Any, ...]], pstats.Stats | None]:
    """Wall and CPU s of ``seconds`` of closed loop; its cycle log; the profile if asked."""
    rig, loop, rows = _rig_and_loop(codec, fidelity)
    with rig:
        profiler = cProfile.Profile() if profile_run else None
        t0, c0 = time.perf_counter(), time.process_time()
        if profiler is not None:
            profiler.runcall(loop.run, seconds)
        else:
            loop.run(seconds)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    stats = pstats.Stats(profiler) if profiler is not None else None
    return wall, cpu, rows, stats


def breakdown(seconds: float, fidelity: str) -> dict[str, float]:
    """CPU µs per cycle of: the loop's cycle (with its command through the codec to the
    node), the rig's step (plant + the node's frames through the codec into the link),
    and the plant alone (same options, no protocol). Drives ``cycle(t)`` then
    ``clock.step()`` as ``GuideLoop.run`` does in lockstep."""
    rig, loop, _ = _rig_and_loop(None, fidelity)
    n = round(seconds * 1000)
    ct = time.process_time
    t_cycle = t_step = 0.0
    with rig:
        for k in range(n):
            a = ct()
            loop.cycle(k * 1e-3)
            b = ct()
            rig.clock.step(1000)
            t_cycle += b - a
            t_step += ct() - b
        loop.shutdown()
    prof = load_profile()
    plant = Plant(prof, fidelity=fidelity, seed=1)
    plant.command_actuator("position", 0.0)
    a = ct()
    for _ in range(n):
        plant.advance(1e-3)
        plant.outputs()
    t_plant = ct() - a
    return {
        "loop cycle (+ command encode/decode)": t_cycle / n * 1e6,
        "rig step (plant + 5-6 frames encode/decode)": t_step / n * 1e6,
        "  of which plant advance + outputs": t_plant / n * 1e6,
        "  of which protocol (node, codec, link)": (t_step - t_plant) / n * 1e6,
    }


def hot_spots(stats: pstats.Stats, cycles: int) -> dict[str, float]:
    """Own (tottime) µs per cycle by part of the code."""
    parts: dict[str, float] = {name: 0.0 for name, _ in PARTS}
    parts["rest"] = 0.0
    for (filename, _line, _func), (_cc, _nc, tt, _ct, _callers) in stats.stats.items():  # type: ignore[attr-defined]
        for name, marker in PARTS:
            if marker in filename:
                parts[name] += tt
                break
        else:
            parts["rest"] += tt
    return {k: v / cycles * 1e6 for k, v in sorted(parts.items(), key=lambda kv: -kv[1])}


def top_functions(stats: pstats.Stats, cycles: int, n: int = 15) -> list[tuple[str, float, float]]:
    """The ``n`` functions with most own time: (where, own µs/cycle, calls/cycle)."""
    items = []
    for (filename, line, func), (_cc, nc, tt, _ct, _callers) in stats.stats.items():  # type: ignore[attr-defined]
        short = filename.split("site-packages/")[-1].replace(str(ROOT) + "/", "")
        items.append((f"{short}:{line}({func})", tt / cycles * 1e6, nc / cycles))
    return sorted(items, key=lambda x: -x[1])[:n]


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; print the figures."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per run")
    p.add_argument("--fidelity", default="second", choices=["first", "second", "numeric"])
    p.add_argument("--json", action="store_true", help="end with one JSON line")
    args = p.parse_args(argv)
    cycles = round(args.seconds * 1000)
    result: dict[str, Any] = {"seconds": args.seconds, "fidelity": args.fidelity}

    before = old_codec()
    now = Codec()
    print("codec per frame, µs (best of 9, measured alternately)")
    figures = per_frame({"before": before, "now": now} if before is not None else {"now": now})
    f_now, f_before = figures["now"], figures.get("before", {})
    for key, v in f_now.items():
        b = f_before.get(key)
        print(f"  {key:<26} before {b:6.2f}   now {v:6.2f}" if b else f"  {key:<26} now {v:6.2f}")
    result["codec_us"] = {"before": f_before, "now": f_now}

    print(f"\nclosed loop, {args.seconds:g} s simulated, in-process lockstep ({args.fidelity})")
    runs: dict[str, Any] = {}
    logs = {}
    for label, codec in (("before", before), ("now", now)):
        if codec is None:
            continue
        wall, cpu, rows, _ = closed_loop(codec, args.seconds, args.fidelity)
        us = cpu / cycles * 1e6
        runs[label] = {
            "wall_s": wall,
            "cpu_s": cpu,
            "cpu_us_per_cycle": us,
            "realtime_factor_cpu": args.seconds / cpu,
            "realtime_factor_wall": args.seconds / wall,
        }
        logs[label] = rows
        print(
            f"  codec {label:<7} {cpu:6.2f} s CPU ({wall:6.2f} s wall)  {us:7.1f} µs CPU/cycle"
            f"  {args.seconds / cpu:6.1f}x real time per CPU s ({args.seconds / wall:.1f}x wall)"
        )
    if "before" in logs:
        same = logs["before"] == logs["now"]
        print(f"  cycle logs with both codecs identical: {same}")
        runs["identical_logs"] = same
    result["closed_loop"] = runs

    parts = breakdown(min(args.seconds, 3.0), args.fidelity)
    print("\nper cycle, CPU µs (timed, no profiler)")
    for name, v in parts.items():
        print(f"  {name:<46} {v:7.1f}")
    result["breakdown_cpu_us"] = parts

    _, _, _, stats = closed_loop(now, min(args.seconds, 2.0), args.fidelity, profile_run=True)
    assert stats is not None
    pcycles = round(min(args.seconds, 2.0) * 1000)
    spots = hot_spots(stats, pcycles)
    total = sum(spots.values())
    print(f"\nhot spots (cProfile own time, µs per cycle; profiled total {total:.0f} µs)")
    for name, v in spots.items():
        print(f"  {name:<18} {v:7.1f}  {100 * v / total:5.1f} %")
    print("\ntop functions (own µs per cycle, calls per cycle)")
    for where, us, calls in top_functions(stats, pcycles):
        print(f"  {us:6.2f}  {calls:5.1f}  {where}")
    result["hot_spots_us_per_cycle"] = spots
    us_now = runs["now"]["cpu_us_per_cycle"]
    print(
        f"\ntarget {TARGET_US:g} µs per cycle (100x real time): "
        f"{'reached' if us_now <= TARGET_US else f'not reached ({us_now:.0f} µs)'}"
    )
    if args.json:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
