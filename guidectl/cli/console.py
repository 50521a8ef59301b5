"""``guidectl console``: the guide loop plus a local web page and HTTP API to run it.

Takes the options of ``guidectl run`` (virtual rig by default, a real one with
``--link``); ``--port`` is the web page's port here (the socketcand port of a real rig
is ``--can-port``). Prints one JSON line when the page is up::

    {"ready": true, "url": "http://127.0.0.1:PORT/?token=...", "token": "...", "port": PORT, ...}
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import datetime as dt
import logging
import math
import signal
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
from guidectl.console.net import check_bind, listen, new_token
from guidectl.console.process import ServerProcess
from guidectl.console.rules import ConsoleRules
from guidectl.design import design_for_profile
from guidectl.errors import ConfigError
from guidectl.loop.recorder import CycleLog, FrameRecorder
from guidectl.loop.timing import MAX_LOOP_RATE
from guidectl.rig import RigProfile, load_profile

__all__ = ["add_parser", "console_command"]

log = logging.getLogger(__name__)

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
    if args.can_port is not None:
        if args.link != "can":
            raise ConfigError("--can-port is the socketcand port of a real rig: add --link can")
        if not 1 <= args.can_port <= 65535:
            raise ConfigError(f"--can-port must lie in [1, 65535] (got {args.can_port})")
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


def _serve(
    bridge: ConsoleBridge, server: ServerProcess, ready: dict[str, Any], duration: float
) -> None:
    """Run the loop in this thread once the web server's process serves; stop both on
    a signal, and end the server's process with the loop."""

    def _stop(_signum: int, _frame: object) -> None:
        bridge.stop()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        server.wait_ready()
        emit_json({**ready, "server_pid": server.pid})
        bridge.run(duration)
    finally:
        bridge.ended()  # idempotent: the server learns the loop has ended
        rc = server.stop()
        if rc:
            log.warning("the console's web server ended with status %s", rc)
        for s, h in old.items():
            signal.signal(s, h)
        bridge.loop.link.shutdown()


def _server_spec(
    args: argparse.Namespace,
    rules: ConsoleRules,
    margins: dict[str, Any],
    info: dict[str, Any],
    settings: LoopSettings,
    cycle_log: GatedCycleLog,
    token: str,
) -> dict[str, Any]:
    """What the web server's process is told (see :func:`guidectl.console.process.main`)."""
    return {
        "rules": rules.to_dict(),
        "design": margins,
        "info": info,
        "sample_hz": min(args.sample_hz, settings.rate_hz),
        "controller": settings.controller,
        "recording": cycle_log.recording,
        "cycle_log": str(cycle_log.path),
        "guide_point_mm": settings.guide_point * 1e3,
        "experiments_dir": str(args.experiments_dir or Path(args.log_dir) / "experiments"),
        "host": args.bind,
        "token": token,
        "allow_remote": args.allow_remote,
        "window_s": args.window,
        "log_level": logging.getLevelName(logging.getLogger().getEffectiveLevel()),
    }


def console_command(args: argparse.Namespace) -> int:
    """Run the guide loop, with the console's web server in a process of its own."""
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
    sock = listen(args.bind, args.port)  # a port in use is refused before the rig starts
    link_args = copy.copy(args)
    link_args.port = args.can_port  # the socketcand port of guidectl run's --link can
    if link_args.virtual_link is None:  # as guidectl run: in-process in lockstep
        link_args.virtual_link = "inproc" if args.lockstep else "socketcand"
    port = sock.getsockname()[1]
    try:
        server = ServerProcess(sock)  # imports its libraries while the rig starts
    finally:
        sock.close()  # the server's process has it
    with contextlib.ExitStack() as stack:
        stack.callback(server.stop)  # idempotent; ends it on an error before the loop runs
        factory, rig_info, rig_clock = stack.enter_context(_rig_links(link_args, profile))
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
        rules = ConsoleRules.for_rig(profile, controllers, cycle_log=True)
        token = new_token()
        info = {"rig": profile.rig_name, **rig_info}
        spec = _server_spec(args, rules, margins, info, settings, cycle_log, token)
        server.configure(spec)
        bridge = ConsoleBridge(
            loop, controllers, rules, server.outlet, server.inlet, cycle_log, args.sample_hz
        )
        host = f"[{args.bind}]" if ":" in args.bind else args.bind
        ready = {
            "ready": True,
            "url": f"http://{host}:{port}/?token={token}",
            "token": token,
            "port": port,
            "log_dir": str(out),
            "experiments_dir": spec["experiments_dir"],
        }
        duration = args.duration if args.duration is not None else float("inf")
        _serve(bridge, server, ready, duration)
        summary = bridge.summary(out / "cycles.csv")
        summary["can_log"] = None if frame_log is None else str(frame_log.path)
        summary["rig"] = rig_info
        summary["cycle_log_rows_dropped"] = cycle_log.rows_dropped
        summary["console"] = {"samples_dropped": server.outlet.dropped, "lost": server.outlet.lost}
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
