"""Native actuator vs the CiA 402 drive: the same rig, seeds and disturbance, in real time.

Each case is what ``guidectl run --seed N --duration S`` does (the virtual rig as a
``firmware-sim`` subprocess on socketcand, ``--fidelity machine``, the profile's default
disturbance, the design controller), once with the rig's own ActuatorCommand
(``--actuator native``) and once with the slider on the simulated CiA 402 drive
(``--actuator cia402``: ``firmware-sim --drive cia402``, guidectl's SYNC, RPDO / TPDO).
The CiA 402 path only runs in real time, so both do. Columns (mean over the seeds):
measured and true error p99 / max (µm) and IAE (mm·s), the true error p99 / max after
the first second (:data:`SETTLED_S`: the drive's run starts off the guide point), the
share of cycles in which the slider moved at its rate limit (from the logged stroke),
faults (events other than mode changes), and for the drive its TPDO in → RPDO out
latency (µs) and the rig's drive faults.

    python benchmarks/cia402_table.py --seconds 25 --seeds 1-3
    python benchmarks/cia402_table.py --trigger clock     # the loop on its own clock

``--trigger sync`` (default for the drive, as ``guidectl run --actuator cia402``): the
loop sends SYNC and runs on the drive's TPDO (:class:`guidectl.canopen.clock.SyncClock`);
``clock``: the loop's free-running clock and the actuator's own SYNC thread.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import logging
import math
import os
import re
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from controller_table import _read_log, _seeds  # noqa: E402

from guidectl.canopen import Cia402Config, open_cia402_actuator  # noqa: E402
from guidectl.canopen.clock import SyncClock  # noqa: E402
from guidectl.canopen.port import Cia402Port  # noqa: E402
from guidectl.design import design_for_profile  # noqa: E402
from guidectl.link import open_link  # noqa: E402
from guidectl.link.port import LinkPort, Plausibility  # noqa: E402
from guidectl.loop.clock import RIG_CYCLE_US  # noqa: E402
from guidectl.loop.engine import LOG_COLUMNS, GuideLoop, LoopConfig  # noqa: E402
from guidectl.loop.recorder import CycleLog  # noqa: E402
from guidectl.loop.timing import RealtimeClock  # noqa: E402
from guidectl.rig import load_profile  # noqa: E402
from guidectl.rig.virtual import VirtualRig  # noqa: E402

NODE_ID = 5
SETTLED_S = 1.0
"""The settled columns leave out the first second: the drive's bring-up (NMT, SDO, the 402
state machine) happens before the loop's t = 0 while the rig's web already runs unguided, so
the drive's run starts off the guide point (~0.2 mm) where the native one starts on it."""


def _metrics(summary: dict[str, Any], log_path: Path, max_rate: float) -> dict[str, Any]:
    cols = _read_log(log_path)
    t, stroke = cols["t_s"], cols["stroke_m"]
    ok = np.isfinite(stroke[1:]) & np.isfinite(stroke[:-1]) & (np.diff(t) > 0)
    rate = np.abs(np.diff(stroke))[ok] / np.diff(t)[ok]
    em, te = summary["error_mm"], summary["true_error_mm"]
    faults = [f["name"] for f in summary["faults"]]
    true = cols["true_error_m"]
    settled = np.abs(true[(t >= SETTLED_S) & np.isfinite(true)]) * 1e6
    return {
        "settled_true_p99_um": float(np.percentile(settled, 99)) if settled.size else math.nan,
        "settled_true_max_um": float(settled.max()) if settled.size else math.nan,
        "measured_p99_um": em["p99"] * 1e3,
        "measured_max_um": em["max"] * 1e3,
        "measured_iae_mm_s": em["iae"],
        "true_p99_um": te["p99"] * 1e3,
        "true_max_um": te["max"] * 1e3,
        "true_iae_mm_s": te["iae"],
        "rate_limit_share": float(np.mean(rate >= 0.98 * max_rate)) if rate.size else 0.0,
        "faults": len(faults),
        "fault_names": dict(collections.Counter(faults)),
        "loop": summary["loop"],
    }


def _fifo_process(pid: int, priority: int) -> None:
    """SCHED_FIFO for every thread of process ``pid`` (threads it starts later inherit
    it): the rig is the machine, which the host's other load does not slow down."""
    for tid in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(ProcessLookupError):  # a thread that ended meanwhile
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(priority))


def run_case(actuator: str, seed: int, seconds: float, args: argparse.Namespace) -> dict[str, Any]:
    """One real-time run on a firmware-sim subprocess -> metrics."""
    profile = load_profile(args.rig)
    rate = profile.loop_rate
    controller = design_for_profile(profile, loop_rate=rate).controller("design")
    extra = ["--seed", str(seed)]
    if actuator == "cia402":
        extra += ["--drive", "cia402", "--node-id", str(NODE_ID)]
    rig = VirtualRig("socketcand", rig=args.rig, fidelity="machine", extra_args=extra)
    with rig, tempfile.TemporaryDirectory() as tmp:
        if args.rig_fifo:
            rig.run_in_fifo(args.rig_fifo)
        cfg = rig.link_config()

        def factory() -> Any:
            c = dict(cfg)
            return open_link(c.pop("kind"), **c)

        port: Any = LinkPort(
            factory(), Plausibility.for_profile(profile, RIG_CYCLE_US * 1e-6), factory
        )
        clock: Any = RealtimeClock(rate, sched_fifo=args.sched_fifo)
        if actuator == "cia402":
            drive = open_cia402_actuator(
                Cia402Config(node_id=NODE_ID), cfg, loop_rate_hz=rate,
                travel_m=profile.guide_max_stroke,
            )  # fmt: skip
            port = Cia402Port(port, drive)
            if args.trigger == "sync":
                clock = SyncClock(
                    drive, rate, pump=not args.no_pump, sched_fifo=args.sched_fifo,
                    switch_interval_s=args.switch_interval_us * 1e-6
                    if args.switch_interval_us else None,
                )  # fmt: skip
        if args.host_fifo:  # this process's other threads (receive, heartbeats, logs)
            _fifo_process(os.getpid(), args.host_fifo)
        log_path = Path(tmp) / "cycles.csv"
        loop = GuideLoop(
            port, profile, controller,
            LoopConfig(rate_hz=rate, sensor_timeout=profile.sensors_timeout), clock=clock,
            cycle_log=CycleLog(log_path, LOG_COLUMNS, {"kind": "cia402_table"}),
        )  # fmt: skip
        try:
            loop.run(seconds)
        finally:
            getattr(clock, "close", lambda: None)()
        out = _metrics(loop.summary(log_path), log_path, profile.servo_max_rate)
        if isinstance(port, Cia402Port):
            out["tpdo_to_rpdo"] = port.timing()
            out["drive_events"] = dict(collections.Counter(e[0] for e in port.drive_events))
        rig_log = rig.stderr_text()  # before the rig's log file goes with the block
    out["rig_drive_faults"] = re.findall(r"drive \d+: fault 0x\w+ \((\w+)\)", rig_log)
    out.update(actuator=actuator, seed=seed)
    return out


def _row(name: str, rs: list[dict[str, Any]]) -> str:
    def m(k: str) -> float:
        return float(np.mean([r[k] for r in rs]))

    timing = ""
    if rs[0].get("tpdo_to_rpdo"):
        p50 = np.median([r["tpdo_to_rpdo"]["p50_us"] for r in rs])
        p99 = np.median([r["tpdo_to_rpdo"]["p99_us"] for r in rs])
        issue = np.median([r["tpdo_to_rpdo"]["issue_p99_us"] for r in rs])
        timing = f"{p50:.0f} / {p99:.0f} (to the send call: p99 {issue:.0f})"
    return (
        f"| {name} | {m('measured_p99_um'):.1f} / {m('measured_max_um'):.1f} | "
        f"{m('measured_iae_mm_s'):.2f} | {m('true_p99_um'):.1f} / {m('true_max_um'):.1f} | "
        f"{m('true_iae_mm_s'):.2f} | "
        f"{m('settled_true_p99_um'):.1f} / {m('settled_true_max_um'):.1f} | "
        f"{m('rate_limit_share') * 100:.1f} % | "
        f"{m('faults'):.1f} | {timing or '–'} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", default="shelton1968")
    ap.add_argument("--seconds", type=float, default=25.0)
    ap.add_argument("--seeds", default="1-3")
    ap.add_argument("--actuators", default="native,cia402")
    ap.add_argument("--trigger", choices=["sync", "clock"], default="sync")
    ap.add_argument("--no-pump", action="store_true", help="SyncClock without pump")
    ap.add_argument("--sched-fifo", type=int, help="SCHED_FIFO priority for the loop thread")
    ap.add_argument(
        "--rig-fifo", type=int, help="SCHED_FIFO priority for the rig subprocess (all threads)"
    )
    ap.add_argument(
        "--host-fifo", type=int,
        help="SCHED_FIFO priority for all of this process's threads before the loop starts "
        "(the loop thread then takes --sched-fifo)",
    )  # fmt: skip
    ap.add_argument("--switch-interval-us", type=float, help="sys.setswitchinterval, µs")
    ap.add_argument("--out", type=Path, help="also write the rows as JSON")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR)
    if args.switch_interval_us:  # both actuators: the same interpreter settings
        sys.setswitchinterval(args.switch_interval_us * 1e-6)
    load = os.getloadavg()
    rows = []
    for seed in _seeds(args.seeds):  # alternate: both see the same machine load
        for name in args.actuators.split(","):
            r = run_case(name, seed, args.seconds, args)
            rows.append(r)
            print(json.dumps({k: v for k, v in r.items() if k != "loop"}), file=sys.stderr)
    load_end = os.getloadavg()
    print(
        f"{args.rig}, {args.seconds:g} s x seeds {args.seeds}, real time, trigger "
        f"{args.trigger}, loop SCHED_FIFO {args.sched_fifo}, rig SCHED_FIFO {args.rig_fifo}, "
        f"other threads SCHED_FIFO {args.host_fifo}, "
        f"switch interval {args.switch_interval_us or 5000:g} us; load average "
        f"{load[0]:.1f} at start, {load_end[0]:.1f} at end"
    )
    print("| actuator | measured p99 / max µm | measured IAE mm·s | true p99 / max µm | "
          f"true IAE mm·s | true p99 / max µm after {SETTLED_S:g} s | at rate limit | faults | "
          "TPDO→RPDO p50 / p99 µs (median) |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.actuators.split(","):
        print(_row(name, [r for r in rows if r["actuator"] == name]))
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1, default=str))
    if any(math.isnan(r["true_p99_um"]) for r in rows):
        print("warning: a run had no true error", file=sys.stderr)


if __name__ == "__main__":
    main()
