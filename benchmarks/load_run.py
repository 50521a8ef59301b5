"""A real-time ``guidectl run`` with one core kept busy: refused samples and web_lost, explained.

The virtual rig (``firmware-sim``, real time, socketcand) is started here, on its own;
an **independent python-can logger** on a second socketcand connection records every
frame with the timestamp the *rig* stamped on it when it put the frame on its bus
(socketcand's ``< frame id sec.usec data >``), beside the logger's own receive time;
a spinning process keeps one core busy; then ``guidectl run --link can --interface
socketcand ... --duration N --json`` drives the rig. Afterwards the script prints:

* the loop's cycles, and the valid samples it refused (``rejected_samples``: a repeated
  counter or an impossible jump; the target is 0 -- the port checks every frame as it
  arrives, so a loop that was itself late takes the newest valid sample instead);
* every ``web_lost`` event (placed in wall time by the loop's first command in its own
  CAN log) with the rig-side evidence: the largest gap between the rig's own timestamps
  of consecutive guiding-head (``EdgeSensor3``) frames around the event, and how many
  frames the logger missed across it (its rolling counter; a missed frame counts as
  sent). A gap longer than the sensor timeout in the *rig's* stamps is a real rig stall:
  the rig put no head frame on its bus for that long (the controller's scheduling cannot
  make the rig's clock skip).
  A ``web_lost`` without one would be the controller's own fault;
* the rig stalls longer than the timeout that did *not* end in a ``web_lost`` (a stall
  shorter than the timeout in loop cycles, or the loop late through the same stall).

Usage::

    python benchmarks/load_run.py --seconds 60            # one core busy
    python benchmarks/load_run.py --seconds 60 --no-busy  # baseline
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import can

from guidectl.protocol import get_codec
from guidectl.rig import load_profile
from guidectl.rig.virtual import VirtualRig

FRAME_MS = 1.0
"""The rig's head frame period, ms."""
WINDOW = (0.1, 0.05)
"""Search window for an event's gap: this long before and after the event, s."""


def _busy() -> None:
    while True:
        pass


def log_frames(host: str, port: int, channel: str, out: str) -> None:
    """The independent logger (its own process): every frame on the rig's bus until
    SIGTERM, one line each: rig timestamp, own receive time, id (hex), data (hex)."""
    stop = False

    def _term(*_: object) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, _term)
    # python-can's socketcand client logs every TCP read that splits a frame: noise here
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
    bus = can.Bus(interface="socketcand", channel=channel, host=host, port=port, tcp_tune=True)
    try:
        with open(out, "w") as fh:
            print("ready", flush=True)
            while not stop:
                msg = bus.recv(0.2)
                if msg is not None:
                    fh.write(
                        f"{msg.timestamp:.6f} {time.time():.6f} "
                        f"{msg.arbitration_id:X} {bytes(msg.data).hex()}\n"
                    )
    finally:
        bus.shutdown()


def _read_log(path: Path) -> list[tuple[float, float, int]]:
    """(rig stamp, logger receive time, counter) of every ``EdgeSensor3`` frame."""
    codec = get_codec()
    head_id = codec.frame_id("EdgeSensor3")
    frames: list[tuple[float, float, int]] = []
    for line in path.read_text().splitlines():
        ts, rx, ident, data = line.split()
        if int(ident, 16) == head_id:
            _, sig = codec.decode(head_id, bytes.fromhex(data))
            frames.append((float(ts), float(rx), int(sig["Counter"])))
    if not frames:
        sys.exit("the independent logger saw no EdgeSensor3 frame")
    return frames


def _loop_start(blf: Path) -> float:
    """Wall time of the loop's time 0: its first ``ActuatorCommand`` in its own CAN log
    (cycle 0; the log stamps frames with ``time.time()`` as they are sent)."""
    cmd_id = get_codec().frame_id("ActuatorCommand")
    for msg in can.BLFReader(str(blf)):
        if msg.arbitration_id == cmd_id and not msg.is_rx:
            return float(msg.timestamp)
    sys.exit("guidectl's CAN log has no ActuatorCommand")


def _gap_at(frames: list[tuple[float, float, int]], t: float) -> dict[str, Any]:
    """The largest gap in the rig's stamps of consecutive head frames near wall time
    ``t``, with the logger's own receive gap and the counter gap across it."""
    best: dict[str, Any] = {"rig_gap_ms": 0.0, "logger_gap_ms": 0.0, "counter_gap": 0, "at": t}
    for (ta, ra, ca), (tb, rb, cb) in zip(frames, frames[1:], strict=False):
        if t - WINDOW[0] <= tb and ta <= t + WINDOW[1] and (tb - ta) * 1e3 > best["rig_gap_ms"]:
            best = {
                "rig_gap_ms": (tb - ta) * 1e3,
                "logger_gap_ms": (rb - ra) * 1e3,
                "counter_gap": (cb - ca) % 16 - 1,
                "at": ta,
            }
    return best


def _stalls(frames: list[tuple[float, float, int]], timeout: float) -> list[float]:
    """Rig stamps at which the rig put no head frame on its bus for longer than ``timeout``."""
    return [
        ta for (ta, _, _), (tb, _, _) in zip(frames, frames[1:], strict=False) if tb - ta > timeout
    ]


def _run(
    seconds: float, busy: bool, tmp: Path, rt: int | None = None, rig_fifo: int | None = None
) -> tuple[dict[str, Any], Path, int | None]:
    """Rig, logger, busy core, ``guidectl run``; everything started is stopped by its PID.

    ``rt``: ``guidectl run --rt-priority rt --receive-in-loop``; ``rig_fifo``: the rig's
    process in SCHED_FIFO (a real rig's firmware has its own controller)."""
    log_path = tmp / "frames.txt"
    loop_args = [] if rt is None else ["--rt-priority", str(rt), "--receive-in-loop"]
    with VirtualRig("socketcand", clock="realtime", fidelity="machine") as rig:
        if rig_fifo is not None:
            rig.run_in_fifo(rig_fifo)
        cfg = rig.link_config()
        logger = subprocess.Popen(
            [sys.executable, __file__, "--log-frames", cfg["host"], str(cfg["port"]),
             cfg["channel"], str(log_path)],
            stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        spinner = multiprocessing.Process(target=_busy, daemon=True) if busy else None
        try:
            assert logger.stdout is not None
            if logger.stdout.readline().strip() != "ready":
                sys.exit("the independent logger did not start")
            if spinner is not None:
                spinner.start()
            r = subprocess.run(
                [sys.executable, "-m", "guidectl.cli.main", "run", "--link", "can",
                 "--interface", "socketcand", "--host", cfg["host"], "--port", str(cfg["port"]),
                 "--channel", cfg["channel"], "--duration", str(seconds), "--json",
                 "--can-log", "blf", "--log-dir", str(tmp), *loop_args],
                capture_output=True, text=True, timeout=seconds + 300,
            )  # fmt: skip
        finally:
            pid = None
            if spinner is not None and spinner.pid is not None:
                pid = spinner.pid
                os.kill(pid, signal.SIGTERM)
                spinner.join(5)
            logger.send_signal(signal.SIGTERM)
            logger.wait(10)
    if r.returncode != 0:
        sys.exit(f"guidectl run failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1]), log_path, pid


def _report(summary: dict[str, Any], log_path: Path, seconds: float, busy_pid: int | None) -> None:
    frames = _read_log(log_path)
    t0 = _loop_start(Path(summary["can_log"]))
    timeout = load_profile().sensors_timeout
    lost = [f for f in summary["faults"] if f["name"] == "web_lost"]
    rejected = summary["rejected_samples"]
    loop = summary["loop"]
    load = os.getloadavg()
    print(
        f"{seconds:g} s real time, "
        f"{f'one core busy (spinner PID {busy_pid}, killed)' if busy_pid else 'no busy core'}, "
        f"load average {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f}"
    )
    print(
        f"cycles: {loop['cycles']} (lateness p99 {loop['p99_us']:.0f} us, overruns "
        f"{loop['overruns']})"
    )
    print(f"valid samples refused: {sum(rejected.values())} {rejected or ''}")
    print(f"web_lost events: {len(lost)}")
    explained, matched = 0, set()
    for ev in lost:
        g = _gap_at(frames, t0 + ev["t"])
        # frames the logger lost could fill the gap: count them as sent (1 ms apart)
        real = g["rig_gap_ms"] - g["counter_gap"] * FRAME_MS > timeout * 1e3
        explained += real
        matched.add(round(g["at"], 6))
        print(
            f"  t = {ev['t']:7.3f} s: rig stamped no EdgeSensor3 frame for "
            f"{g['rig_gap_ms']:6.1f} ms (logger's receive gap {g['logger_gap_ms']:6.1f} ms, "
            f"{g['counter_gap']} frames missing in the logger) -> "
            f"{'rig stall' if real else 'NOT a rig stall'}"
        )
    print(
        f"web_lost coinciding with a rig stall (> {timeout * 1e3:g} ms): {explained} of {len(lost)}"
    )
    stalls = _stalls(frames, timeout)
    quiet = [s for s in stalls if round(s, 6) not in matched]
    print(
        f"rig stalls > {timeout * 1e3:g} ms in the run: {len(stalls)}, "
        f"without a web_lost: {len(quiet)}"
    )


def main() -> None:
    """Run, then print the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--no-busy", action="store_true", help="without the busy core (baseline)")
    ap.add_argument("--rt-priority", type=int, help="run --rt-priority N --receive-in-loop")
    ap.add_argument("--rig-fifo", type=int, help="the rig's process in SCHED_FIFO at this priority")
    ap.add_argument("--log-frames", nargs=4, metavar=("HOST", "PORT", "CHANNEL", "OUT"),
                    help=argparse.SUPPRESS)  # fmt: skip
    args = ap.parse_args()
    if args.log_frames:
        host, port, channel, out = args.log_frames
        log_frames(host, int(port), channel, out)
        return
    with tempfile.TemporaryDirectory() as tmp:
        summary, log_path, pid = _run(
            args.seconds, not args.no_busy, Path(tmp), args.rt_priority, args.rig_fifo
        )
        _report(summary, log_path, args.seconds, pid)


if __name__ == "__main__":
    main()
