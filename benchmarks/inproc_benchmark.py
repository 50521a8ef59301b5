"""Benchmark: the closed loop in lockstep, codec-free vs codec vs cross-process, and where
its time goes.

Prints, on this machine, in one run (shelton1968, design controller, noise and
disturbance on, ``--seconds`` simulated, same seed for every rig):

1. the closed loop (``GuideLoop`` in lockstep) on the in-process rig without the codec
   (``inproc``, the default), with every frame packed and unpacked by cantools
   (``inproc-codec``) and on a firmware-sim subprocess over socketcand (``socketcand``,
   ``--cross`` to include it): CPU µs per 1 ms cycle, real-time factor per CPU second
   and per wall second, and whether the cycle logs are identical (they must be);
2. the cycle split, timed without a profiler: the loop's own work, the port's read and
   write (command through to the firmware), the rig's step, and in it the plant;
3. the hot spots: a cProfile of the codec-free closed loop, own time per part.

The target of issue 12 is >= 100x real time (10 µs per cycle for everything). CPU time,
not wall time, is the figure on a shared machine (the load average is printed).

    python3 benchmarks/inproc_benchmark.py [--seconds 5] [--fidelity machine] [--cross]
        [--json]
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import sys
import time
from pathlib import Path
from typing import Any

from firmware_sim.inproc import open_inproc_rig
from firmware_sim.plant import FIDELITIES, Plant
from guidectl.design import design_for_profile
from guidectl.link import open_link
from guidectl.loop.clock import LockstepClock
from guidectl.loop.engine import GuideLoop, LoopConfig
from guidectl.rig import load_profile
from guidectl.rig.virtual import VirtualRig

TARGET_US = 10.0
ROOT = Path(__file__).resolve().parents[1]
SEED = 1

PARTS = (
    ("loop", "guidectl/loop/"),
    ("rig node", "firmware_sim/node.py"),
    ("plant", "firmware_sim/plant.py"),
    ("physics", "guidectl/physics/"),
    ("kinematics", "guidectl/physics/kinematics.py"),
    ("design/controller", "guidectl/design/"),
    ("link", "guidectl/link/"),
    ("inproc", "firmware_sim/inproc.py"),
    ("hil", "/hil/"),
    ("codec", "guidectl/protocol/"),
    ("cantools", "cantools/"),
    ("python-can", "/can/"),
    ("numpy", "numpy/"),
)


class _Rows:
    def __init__(self) -> None:
        self.rows: list[tuple[Any, ...]] = []

    def append(self, values: Any) -> None:
        self.rows.append(tuple(values))

    def close(self) -> None:
        pass


def _loop(link: Any, clock: Any, fidelity: str) -> tuple[GuideLoop, _Rows]:
    prof = load_profile()
    rows = _Rows()
    loop = GuideLoop(
        link,
        prof,
        design_for_profile(prof).controller(),
        LoopConfig(sensor_timeout=prof.sensors_timeout),
        clock=clock,
        cycle_log=rows,  # type: ignore[arg-type]
    )
    return loop, rows


def closed_loop(
    kind: str, seconds: float, fidelity: str, profile_run: bool = False
) -> tuple[float, float, list[tuple[Any, ...]], pstats.Stats | None]:
    """Wall and CPU s (this process and its children) of ``seconds`` of closed loop on the
    rig ``kind``; its cycle log; the profile if asked."""
    if kind == "socketcand":
        t0, c0 = time.perf_counter(), os.times()
        rig = VirtualRig(
            "socketcand", clock="lockstep", fidelity=fidelity, extra_args=["--seed", str(SEED)]
        )
        with rig:
            cfg = rig.link_config()
            link = open_link(cfg.pop("kind"), **cfg)
            loop, rows = _loop(link, LockstepClock(link), fidelity)
            t0, c0 = time.perf_counter(), os.times()  # the run, not the rig's start
            loop.run(seconds)
            wall = time.perf_counter() - t0
            link.shutdown()
        c1 = os.times()  # the rig's CPU is counted once it has exited
        cpu = c1.user + c1.system + c1.children_user + c1.children_system
        cpu -= c0.user + c0.system + c0.children_user + c0.children_system
        return wall, cpu, rows.rows, None
    prof = load_profile()
    with open_inproc_rig(prof, seed=SEED, fidelity=fidelity, kind=kind) as rig:
        loop, rows = _loop(rig.link, rig.clock, fidelity)
        profiler = cProfile.Profile() if profile_run else None
        t0, c0 = time.perf_counter(), time.process_time()
        if profiler is not None:
            profiler.runcall(loop.run, seconds)
        else:
            loop.run(seconds)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    stats = pstats.Stats(profiler) if profiler is not None else None
    return wall, cpu, rows.rows, stats


def breakdown(seconds: float, fidelity: str) -> dict[str, float]:
    """CPU µs per cycle of the codec-free closed loop's parts (a per-part timer, no
    profiler): the loop's own work, the port's read and write, the rig's step; the plant
    alone (same options, no protocol). Drives ``cycle(t)`` then ``clock.step()`` as
    ``GuideLoop.run`` does in lockstep."""
    prof = load_profile()
    n = round(seconds * 1000)
    ct = time.process_time
    spent = {"read": 0.0, "write": 0.0}
    with open_inproc_rig(prof, seed=SEED, fidelity=fidelity) as rig:
        loop, _ = _loop(rig.link, rig.clock, fidelity)
        port = loop.port
        read, write = port.read, port.write

        def timed_read() -> Any:
            a = ct()
            r = read()
            spent["read"] += ct() - a
            return r

        def timed_write(t: float, c: Any) -> None:
            a = ct()
            write(t, c)
            spent["write"] += ct() - a

        port.read, port.write = timed_read, timed_write  # type: ignore[method-assign]
        t_cycle = t_step = 0.0
        for k in range(n):
            a = ct()
            loop.cycle(k * 1e-3)
            b = ct()
            rig.clock.step(1000)
            t_cycle += b - a
            t_step += ct() - b
        loop.shutdown()
    plant = Plant(prof, fidelity=fidelity, seed=SEED)
    plant.command_actuator("position", 0.0)
    a = ct()
    for _ in range(n):
        plant.advance(1e-3)
        plant.outputs()
    t_plant = ct() - a
    u = 1e6 / n
    own = t_cycle - spent["read"] - spent["write"]
    return {
        "loop cycle, all": t_cycle * u,
        "  loop's own work (engine, monitors, policy, controller, recorder)": own * u,
        "  port read (RigInputs from the checked frames)": spent["read"] * u,
        "  port write (command + heartbeat to the firmware)": spent["write"] * u,
        "rig step, all": t_step * u,
        "  plant advance + outputs (alone)": t_plant * u,
        "  firmware + frames to the link and port checks": (t_step - t_plant) * u,
        "total": (t_cycle + t_step) * u,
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
    p.add_argument("--fidelity", default="machine", choices=list(FIDELITIES))
    p.add_argument("--cross", action="store_true", help="also the socketcand subprocess rig")
    p.add_argument("--json", action="store_true", help="end with one JSON line")
    args = p.parse_args(argv)
    cycles = round(args.seconds * 1000)
    result: dict[str, Any] = {
        "seconds": args.seconds,
        "fidelity": args.fidelity,
        "load_average": os.getloadavg(),
    }
    print(
        f"closed loop, {args.seconds:g} s simulated in lockstep ({args.fidelity}); "
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs"
    )
    runs: dict[str, Any] = {}
    logs = {}
    kinds = ["inproc", "inproc-codec"] + (["socketcand"] if args.cross else [])
    for kind in kinds:
        wall, cpu, rows, _ = closed_loop(kind, args.seconds, args.fidelity)
        us = cpu / cycles * 1e6
        runs[kind] = {
            "wall_s": wall,
            "cpu_s": cpu,
            "cpu_us_per_cycle": us,
            "realtime_factor_cpu": args.seconds / cpu,
            "realtime_factor_wall": args.seconds / wall,
        }
        logs[kind] = rows
        print(
            f"  {kind:<13} {cpu:6.2f} s CPU ({wall:6.2f} s wall)  {us:7.1f} µs CPU/cycle"
            f"  {args.seconds / cpu:6.1f}x real time per CPU s ({args.seconds / wall:.1f}x wall)"
        )
    base = runs["inproc"]["cpu_s"]
    for kind in kinds[1:]:
        print(f"  inproc is {runs[kind]['cpu_s'] / base:.2f}x faster (CPU) than {kind}")
    same = all(logs[k] == logs["inproc"] for k in kinds)
    print(f"  cycle logs identical across {', '.join(kinds)}: {same}")
    runs["identical_logs"] = same
    result["closed_loop"] = runs

    parts = breakdown(min(args.seconds, 3.0), args.fidelity)
    print("\nper cycle, CPU µs (codec-free; timed, no profiler)")
    for name, v in parts.items():
        print(f"  {name:<68} {v:7.1f}")
    result["breakdown_cpu_us"] = parts

    _, _, _, stats = closed_loop("inproc", min(args.seconds, 2.0), args.fidelity, True)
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
    us_now = runs["inproc"]["cpu_us_per_cycle"]
    print(
        f"\ntarget {TARGET_US:g} µs per cycle (100x real time): "
        f"{'reached' if us_now <= TARGET_US else f'not reached ({us_now:.0f} µs)'}"
    )
    if args.json:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
