"""``guidectl console``: the guide loop plus a local web page and HTTP API to run it.

Takes the options of ``guidectl run`` (virtual rig by default, a real one with
``--link``); ``--port`` is the web page's port here (the socketcand port of a real rig
is ``--can-port``). Prints one JSON line when the page is up::

    {"ready": true, "url": "http://127.0.0.1:PORT/?token=...", "token": "...", "port": PORT, ...}
"""

from __future__ import annotations

import argparse
import copy
import datetime as dt
import math
import signal
import sys
from pathlib import Path
from typing import Any

from guidectl.cli.common import emit_json
from guidectl.cli.run import _rig_links, log_header
from guidectl.cli.run import add_parser as add_run_parser
from guidectl.console.bridge import (
    ConsoleBridge,
    GatedCycleLog,
    LoopSettings,
    build_loop,
    log_columns,
    loop_config,
)
from guidectl.console.experiments import ExperimentManager
from guidectl.console.server import ConsoleServer, check_bind
from guidectl.design import design_for_profile
from guidectl.errors import ConfigError
from guidectl.loop.recorder import CycleLog, FrameRecorder
from guidectl.loop.timing import MAX_LOOP_RATE
from guidectl.rig import RigProfile, load_profile

__all__ = ["add_parser", "console_command"]

SWITCH_INTERVAL = 0.0005
"""Interpreter thread switch interval while the console serves, s."""

CONTROLLERS = {"pi-lead": "design", "simc-pi": "simc-pi", "zn-pid": "zn-pid"}
"""Controller names offered on the page -> the design's name for them."""


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``guidectl console`` (``guidectl run``'s options plus the web page's)."""
    holder = argparse.ArgumentParser(add_help=False)
    run_sub = holder.add_subparsers()
    add_run_parser(run_sub)
    run_parser = run_sub.choices["run"]
    p = sub.add_parser(
        "console",
        parents=[run_parser],
        conflict_handler="resolve",
        help="run the guide loop with a live web page and an HTTP API to control it",
        description="The guide loop of `guidectl run` plus a local web page: live traces, "
        "mode keys, jog, guide point, dead band, controller choice, cycle-log start/stop, "
        "hil sweeps and bench scenarios (on a virtual rig of their own); "
        "the same HTTP API for scripts. Binds loopback only unless --allow-remote. "
        "Prints one JSON line {ready, url, token, port} when the page is up.",
    )
    p.add_argument("--port", type=int, default=0, help="web page port (0: a free one; default)")
    p.add_argument("--can-port", type=int, help="socketcand port of a real rig (--link can)")
    p.add_argument("--bind", default="127.0.0.1", help="web page address (default loopback)")
    p.add_argument(
        "--allow-remote", action="store_true", help="allow a non-loopback --bind address"
    )
    p.add_argument(
        "--sample-hz", type=float, default=20.0, help="live-sample rate of the page (default 20)"
    )
    p.add_argument(
        "--window", type=float, default=30.0, help="initial trace window, 10-60 s (default 30)"
    )
    p.add_argument(
        "--experiments-dir",
        type=Path,
        help="where sweeps and bench runs started from the page put their results "
        "(default LOG_DIR/experiments)",
    )
    p.add_argument("--json", action="store_true", help="end with one JSON summary line")
    p.set_defaults(func=console_command)


def _check(args: argparse.Namespace, profile: RigProfile) -> tuple[float, str]:
    """Refuse bad options (before anything starts); the loop rate and first controller."""
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration must be > 0 s (got {args.duration!r})")
    rate = args.rate if args.rate is not None else profile.loop_rate
    if not (math.isfinite(rate) and 0 < rate <= MAX_LOOP_RATE):
        raise ConfigError(f"--rate must lie in (0, {MAX_LOOP_RATE:g}] Hz (got {rate!r})")
    if not (math.isfinite(args.sample_hz) and 10 <= args.sample_hz <= 100):
        raise ConfigError(f"--sample-hz must lie in [10, 100] (got {args.sample_hz!r})")
    if not 10 <= args.window <= 60:
        raise ConfigError(f"--window must lie in [10, 60] s (got {args.window!r})")
    check_bind(args.bind, args.allow_remote)
    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port must lie in [0, 65535] (got {args.port})")
    # guidectl run's --controller: "design" (its new name) or "pi-lead" is the design
    first = "pi-lead" if args.controller in ("design", "pi-lead") else args.controller
    if first not in CONTROLLERS:
        raise ConfigError(f"--controller must be one of {', '.join(CONTROLLERS)} (got {first!r})")
    return float(rate), first


def _settings(args: argparse.Namespace, rate: float, first: str) -> LoopSettings:
    return LoopSettings(
        rate_hz=rate,
        mode=args.mode,
        source=args.source,
        guide_point=args.guide_point * 1e-6,
        deadband=args.deadband * 1e-6,
        jog_speed=args.jog_speed * 1e-3,
        stale_action=args.stale_action,
        controller=first,
        lockstep=args.lockstep,
        sched_fifo=args.sched_fifo,
        cpu=args.cpu,
    )


def _serve(bridge: ConsoleBridge, server: ConsoleServer, out: Path, duration: float) -> None:
    """Serve the page while the loop runs in this thread; stop both on a signal."""

    def _stop(_signum: int, _frame: object) -> None:
        bridge.stop()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    # the web server's thread hands the interpreter back within 0.5 ms (default 5 ms)
    # when the loop's thread wakes for its next cycle
    switch = sys.getswitchinterval()
    sys.setswitchinterval(min(switch, SWITCH_INTERVAL))
    try:
        server.start()
        emit_json(
            {
                "ready": True,
                "url": server.url,
                "token": server.token,
                "port": server.port,
                "log_dir": str(out),
                "experiments_dir": None
                if server.experiments is None
                else str(server.experiments.root),
            }
        )
        bridge.run(duration)
    finally:
        server.stop()
        if server.experiments is not None:
            server.experiments.shutdown()
        for s, h in old.items():
            signal.signal(s, h)
        sys.setswitchinterval(switch)
        bridge.loop.link.shutdown()


def console_command(args: argparse.Namespace) -> int:
    """Run the guide loop with the console's web server."""
    profile = load_profile(args.rig)
    rate, first = _check(args, profile)
    design = design_for_profile(profile, loop_rate=rate)
    controllers = {name: design.controller(which) for name, which in CONTROLLERS.items()}
    margins = {
        "pi-lead": design.design.to_dict(),
        "simc-pi": design.simc.to_dict(),
        "zn-pid": design.zn.to_dict(),
    }
    settings = _settings(args, rate, first)
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    out = Path(args.log_dir) / f"console-{stamp}"
    out.mkdir(parents=True, exist_ok=True)
    experiments = ExperimentManager(args.experiments_dir or Path(args.log_dir) / "experiments")
    link_args = copy.copy(args)
    link_args.port = args.can_port  # the socketcand port of guidectl run's --link can
    if link_args.virtual_link is None:  # as guidectl run: in-process in lockstep
        link_args.virtual_link = "inproc" if args.lockstep else "socketcand"
    with _rig_links(link_args, profile) as (factory, rig_info, rig_clock):
        header = log_header(
            profile,
            rig_info,
            controllers[first],
            design,
            loop_config(settings, profile),
            kind="guidectl console",
        )
        cycle_log = GatedCycleLog(CycleLog(out / "cycles.csv", log_columns(), header))
        frame_log = None if args.can_log == "none" else FrameRecorder(out / f"can.{args.can_log}")
        loop = build_loop(
            factory(), profile, controllers, settings, cycle_log, frame_log, factory, rig_clock
        )
        bridge = ConsoleBridge(
            loop,
            profile,
            controllers,
            design=margins,
            cycle_log=cycle_log,
            sample_hz=args.sample_hz,
            info={"rig": profile.rig_name, **rig_info},
        )
        server = ConsoleServer(
            bridge,
            args.bind,
            args.port,
            allow_remote=args.allow_remote,
            window_s=args.window,
            experiments=experiments,
            sched_fifo=args.sched_fifo,
        )
        duration = args.duration if args.duration is not None else float("inf")
        _serve(bridge, server, out, duration)
        summary = bridge.summary(out / "cycles.csv")
        summary["can_log"] = None if frame_log is None else str(frame_log.path)
        summary["rig"] = rig_info
        summary["cycle_log_rows_dropped"] = cycle_log.rows_dropped
    _report(summary, args.json, out)
    return 0


def _report(summary: dict[str, Any], as_json: bool, out: Path) -> None:
    if as_json:
        emit_json(summary)
        return
    e = summary["error_mm"]
    print(
        f"{summary['controller']}: {summary['duration_s']:.1f} s, error rms "
        f"{e['rms']:.4f} mm, p99 {e['p99']:.4f} mm; loop p99 lateness "
        f"{summary['loop']['p99_us']:.0f} us, overruns {summary['loop']['overruns']}; "
        f"faults {len(summary['faults'])}; log {out}"
    )
