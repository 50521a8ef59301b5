"""A real-time ``guidectl run`` with one core kept busy: refused samples and web_lost, explained.

Runs ``guidectl run --duration N --json`` (the virtual rig in its own process, real time)
while another process spins on one core, with the CAN traffic logged. Then it prints:

* the valid samples the loop refused (``rejected_samples``: a repeated counter or an
  impossible jump; the target is 0 -- the port checks every frame as it arrives, so a loop
  that was itself late takes the newest valid sample instead of refusing it);
* for every ``web_lost`` event, the gap in the guiding head's frames around it, from the
  CAN log's receive timestamps, and whether the head's rolling counter continued without a
  gap after it. No frame for longer than the sensor timeout and no counter gap means the
  rig itself stalled (its frames came late, none were lost): the ``web_lost`` was real.

Usage::

    python benchmarks/load_run.py --seconds 60
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import can

from guidectl.protocol import get_codec


def _busy() -> None:
    while True:
        pass


def _head_frames(asc: Path, name: str) -> tuple[list[tuple[float, int]], float]:
    """(timestamp, counter) of every received frame of ``name`` in a python-can ASC log,
    and the timestamp of the loop's first command (its cycle 0: loop time 0)."""
    codec = get_codec()
    frame_id, command_id = codec.frame_id(name), codec.frame_id("ActuatorCommand")
    out: list[tuple[float, int]] = []
    t0 = None
    for msg in can.LogReader(str(asc)):
        if msg.arbitration_id == command_id and not msg.is_rx and t0 is None:
            t0 = msg.timestamp
        if msg.arbitration_id == frame_id and msg.is_rx:
            _, signals = codec.decode(msg.arbitration_id, bytes(msg.data))
            out.append((msg.timestamp, int(signals["Counter"])))
    return out, out[0][0] if t0 is None else t0


def _explain(
    frames: list[tuple[float, int]], t0: float, t_event: float, timeout: float
) -> dict[str, Any]:
    """The largest gap in the head's frames within 100 ms before the event (loop time
    ``t_event``; loop time 0 is ``t0`` in the log)."""
    best = {"gap_ms": 0.0, "counter_gap": 0}
    for (ta, ca), (tb, cb) in zip(frames, frames[1:], strict=False):
        if t_event - 0.1 <= tb - t0 <= t_event + 0.05:
            gap = tb - ta
            if gap * 1e3 > best["gap_ms"]:
                best = {"gap_ms": gap * 1e3, "counter_gap": (cb - ca) % 16 - 1}
    best["rig_stall"] = best["gap_ms"] > timeout * 1e3 and best["counter_gap"] == 0
    return best


def main() -> None:
    """Run, then print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--no-busy", action="store_true", help="without the busy core (baseline)")
    args = ap.parse_args()
    busy = None if args.no_busy else multiprocessing.Process(target=_busy, daemon=True)
    with tempfile.TemporaryDirectory() as tmp:
        if busy is not None:
            busy.start()
        try:
            r = subprocess.run(
                [
                    sys.executable, "-m", "guidectl.cli.main", "run", "--duration",
                    str(args.seconds), "--json", "--can-log", "asc", "--log-dir", tmp,
                ],
                capture_output=True,
                text=True,
                timeout=args.seconds + 300,
            )  # fmt: skip
        finally:
            if busy is not None:
                busy.terminate()
                busy.join(5)
        if r.returncode != 0:
            sys.exit(f"guidectl run failed:\n{r.stderr[-2000:]}")
        summary = json.loads(r.stdout.strip().splitlines()[-1])
        frames, t0 = _head_frames(Path(summary["can_log"]), "EdgeSensor3")
    timeout = 0.02  # the profile's sensors.timeout
    lost = [f for f in summary["faults"] if f["name"] == "web_lost"]
    rejected = summary["rejected_samples"]
    print(
        f"{args.seconds:g} s real time, {'one core busy' if busy else 'quiet'}: "
        f"{summary['loop']['cycles']} cycles, lateness p99 {summary['loop']['p99_us']:.0f} us, "
        f"overruns {summary['loop']['overruns']}"
    )
    print(f"valid samples refused: {sum(rejected.values())} {rejected or ''}")
    print(f"web_lost events: {len(lost)}")
    stalls = 0
    for ev in lost:
        why = _explain(frames, t0, ev["t"], timeout)
        stalls += bool(why["rig_stall"])
        print(
            f"  t = {ev['t']:.3f} s: no EdgeSensor3 frame for {why['gap_ms']:.1f} ms, counter "
            f"gap {why['counter_gap']} -> {'rig stall' if why['rig_stall'] else 'NOT a rig stall'}"
        )
    print(f"web_lost coinciding with a rig stall: {stalls} of {len(lost)}")


if __name__ == "__main__":
    main()
