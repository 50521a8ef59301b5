"""``guidectl run``: the main job -- automatic guiding on a real or the virtual rig."""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import math
import os
import signal
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from guidectl.canopen import Cia402Config, load_canopen_config, open_cia402_actuator
from guidectl.canopen.clock import SyncClock
from guidectl.canopen.port import Cia402Port
from guidectl.cli.common import (
    emit_json,
    finite_float,
    int_range,
    nonneg_int,
    port_number,
    seed_value,
)
from guidectl.cli.design import MIN_LOOP_RATE
from guidectl.design import CONTROLLERS, design_for_profile
from guidectl.errors import ConfigError
from guidectl.link import open_link
from guidectl.link.base import RigLink
from guidectl.link.port import LinkPort, Plausibility
from guidectl.loop.clock import RIG_CYCLE_US, Clock, LockstepClock, SampleTriggeredClock
from guidectl.loop.config import SOURCE_HEADS
from guidectl.loop.engine import LOG_COLUMNS, GuideLoop, GuideSource, LoopConfig, Mode
from guidectl.loop.recorder import CycleLog, FrameRecorder
from guidectl.loop.timing import MAX_LOOP_RATE, RealtimeClock
from guidectl.port import RigPort
from guidectl.protocol.messages import EDGE_SENSOR_MESSAGES
from guidectl.rig import DEFAULT_PROFILE, RigProfile, load_profile
from guidectl.rig.virtual import VirtualRig

__all__ = ["add_parser", "log_header"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``guidectl run``."""
    p = sub.add_parser(
        "run",
        help="run the guide loop (default: on the virtual rig, started as a subprocess)",
        description="Automatic web guiding. With no --link the virtual rig (firmware-sim, "
        "socketcand link, real time) is started as a subprocess with the profile's default "
        "disturbance; with --link the loop drives a real rig.",
    )
    _add_rig_options(p)
    _add_controller_options(p)
    _add_loop_options(p)
    p.set_defaults(func=run_command)


def _add_rig_options(p: argparse.ArgumentParser) -> None:
    """Which rig: a real one (its link) or the virtual one (its link, clock and plant)."""
    p.add_argument("--rig", default=DEFAULT_PROFILE, help="rig profile (name or TOML path)")
    p.add_argument(
        "--link",
        choices=["can", "serial"],
        help="a real rig: 'can' (python-can; give --interface/--channel/... or use can.rc) "
        "or 'serial' (give --url)",
    )
    p.add_argument("--interface", help="python-can interface (socketcan, pcan, slcan, ...)")
    p.add_argument("--channel", help="python-can channel")
    p.add_argument("--bitrate", type=int_range(5000, 1_000_000), help="CAN bitrate")
    p.add_argument("--host", help="socketcand host (loopback for the virtual rig)")
    p.add_argument("--port", type=port_number, help="socketcand port")
    p.add_argument("--url", help="pyserial URL for --link serial (/dev/ttyUSB0, socket://...)")
    p.add_argument(
        "--virtual-link",
        choices=["inproc", "inproc-codec", "socketcand", "slcan", "serial"],
        help="link to the virtual rig: inproc (in this process, lockstep only, codec-free: "
        "values quantised to the DBC, no frame packed; the default with --lockstep), "
        "inproc-codec (in this process, every frame packed and unpacked by cantools) or a "
        "firmware-sim subprocess on socketcand (the default in real time), slcan or serial",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="advance a virtual rig in lockstep (fast, deterministic): the one guidectl "
        "starts, or with --link a `firmware-sim --lockstep` started by you",
    )
    p.add_argument(
        "--fidelity",
        choices=["machine", "first", "second", "numeric"],
        default="machine",
        help="the virtual rig's plant: machine (default: the numeric web with web mass, a "
        "real drive, lagging heads, a truth drawn from the profile's tolerances with --seed) "
        "or the thesis' ideal models",
    )


def _add_controller_options(p: argparse.ArgumentParser) -> None:
    """The controller, the virtual rig's seed and the slider's actuator."""
    p.add_argument(
        "--controller",
        choices=list(CONTROLLERS),
        default="design",
        help="the design (default; pi-lead is its old name) or a baseline: simc-pi "
        "(Skogestad's SIMC PI) or zn-pid (Ziegler-Nichols PID)",
    )
    p.add_argument(
        "--no-feedforward",
        action="store_true",
        help="the design without its feed-forward from the upstream head",
    )
    p.add_argument(
        "--soft-deadband",
        type=finite_float(0, 1e4),
        default=0.0,
        help="reduced-gain dead band, um (the gain inside is 0.25)",
    )
    p.add_argument(
        "--seed",
        type=seed_value,
        help="virtual rig: seed of its noise, disturbance phases and truth draw",
    )
    p.add_argument(
        "--actuator",
        choices=["native", "cia402"],
        default="native",
        help="the slider: the rig's own ActuatorCommand (default) or a CiA 402 drive over "
        "CANopen on the same CAN bus (the virtual rig then simulates one)",
    )
    p.add_argument(
        "--node-id", type=int_range(1, 127), default=5, help="the CiA 402 drive's node ID (1-127)"
    )
    p.add_argument(
        "--canopen", metavar="TOML", help="[cia402] settings of the drive (scaling, mode, ...)"
    )


def _add_loop_options(p: argparse.ArgumentParser) -> None:
    """The loop: trigger, duration, mode and set points, rate, logs, scheduling."""
    p.add_argument(
        "--duration",
        type=finite_float(0, 1e6, lo_open=True),
        help="seconds to run (default: until Ctrl-C)",
    )
    p.add_argument(
        "--mode",
        choices=[m.value for m in Mode],
        default="auto",
        help="operating mode at start: auto guides on --source, manual holds the slider "
        "where it is (the console jogs it), servo-centre drives it to the middle of its "
        "stroke, off commands nothing (default auto)",
    )
    p.add_argument(
        "--source",
        choices=[s.value for s in GuideSource],
        default="edge1",
        help="what auto mode guides: edge1 (head 3, the exiting span's first edge), edge2 "
        "(head 4) or centre (their mean; default edge1)",
    )
    p.add_argument(
        "--guide-point",
        type=finite_float(-1e5, 1e5, why="beyond +-100 mm of centre is off the guide"),
        default=0.0,
        help="guide point, um",
    )
    p.add_argument("--deadband", type=finite_float(0, 1e4), default=0.0, help="dead band, um")
    p.add_argument(
        "--jog-speed", type=finite_float(-1000, 1000), default=0.0, help="manual jog speed, mm/s"
    )
    p.add_argument(
        "--stale-action",
        choices=["hold", "centre"],
        default="hold",
        help="when the guiding head's samples stop (sensor timeout): hold the slider where "
        "it is, or drive it to the centre (default hold)",
    )
    p.add_argument(
        "--rate",
        type=finite_float(MIN_LOOP_RATE, MAX_LOOP_RATE),
        help="loop rate, Hz (default: the profile's)",
    )
    p.add_argument("--log-dir", default="guidectl-logs", help="where run logs go")
    p.add_argument(
        "--can-log", choices=["asc", "blf", "none"], default="asc", help="CAN traffic log format"
    )
    _add_timing_arguments(p)
    p.add_argument("--json", action="store_true", help="end with one JSON summary line")


def _add_timing_arguments(p: argparse.ArgumentParser) -> None:
    """What drives the cycle, and how the loop thread is scheduled."""
    p.add_argument(
        "--trigger",
        choices=["clock", "sensor", "sync"],
        help="run each cycle on the loop's own clock (default), on the guiding head's frame, "
        "or (--actuator cia402, its default) SYNC-driven: the loop sends SYNC and runs on "
        "the drive's TPDO",
    )
    p.add_argument(
        "--switch-interval",
        type=finite_float(50, 100_000),
        help="with --trigger sync: the interpreter's thread switch interval while the loop "
        "runs, us (CPython's default 5000; a smaller one shortens the TPDO -> RPDO tail)",
    )
    p.add_argument(
        "--rt-priority",
        "--sched-fifo",
        dest="sched_fifo",
        metavar="N",
        type=int_range(1, 99),
        help="run the loop's thread in SCHED_FIFO at priority N (1-99) for the run; an "
        "error if the OS refuses (needs root or CAP_SYS_NICE)",
    )
    p.add_argument(
        "--receive-in-loop",
        action="store_true",
        help="the loop's thread receives the rig's frames while it waits, instead of the "
        "link's receive thread (always so with --trigger sensor)",
    )
    p.add_argument("--cpu", type=nonneg_int, help="pin the loop to this CPU")


def _real_link_config(args: argparse.Namespace) -> dict[str, Any]:
    if args.link == "serial":
        if not args.url:
            raise ConfigError("--link serial needs --url")
        cfg: dict[str, Any] = {"url": args.url}
    else:
        cfg = {
            k: v
            for k in ("interface", "channel", "bitrate", "host", "port")
            if (v := getattr(args, k)) is not None
        }
        if cfg.get("interface") == "slcan":
            cfg.setdefault("sleep_after_open", 0)
    return {"kind": args.link, **cfg}


def _factory(cfg: dict[str, Any]) -> Callable[[], RigLink]:
    cfg = dict(cfg)
    kind = cfg.pop("kind")

    def factory() -> RigLink:
        return open_link(kind, **cfg)

    return factory


@contextlib.contextmanager
def _rig_links(
    args: argparse.Namespace, profile: RigProfile
) -> Iterator[tuple[Callable[[], RigLink], dict[str, Any], Clock | None]]:
    """The rig: a factory of links to it, what it says of itself, and its own clock
    (the in-process rig's lockstep; ``None``: the loop makes one)."""
    if args.link is not None:
        cfg = _real_link_config(args)
        yield _factory(cfg), {"rig": "real", "link": args.link, "bus": cfg}, None
        return
    seed = 0 if args.seed is None else args.seed
    if args.virtual_link in ("inproc", "inproc-codec"):
        from firmware_sim.inproc import open_inproc_rig  # the CLI starts the virtual rig

        with open_inproc_rig(
            profile, seed=seed, fidelity=args.fidelity, kind=args.virtual_link
        ) as ip:
            yield (lambda: ip.link), {"rig": "virtual", **ip.info}, ip.clock
        return
    extra = ["--seed", str(seed)]
    if getattr(args, "actuator", "native") == "cia402":
        extra += ["--drive", "cia402", "--node-id", str(args.node_id)]
    rig = VirtualRig(
        args.virtual_link,
        rig=args.rig,
        clock="lockstep" if args.lockstep else "realtime",
        fidelity=args.fidelity,
        extra_args=extra,
    )
    with rig:
        cfg = rig.link_config()
        info = {"rig": "virtual", "link": args.virtual_link, **rig.info, "bus": cfg}
        yield _factory(cfg), info, None


def _port(
    args: argparse.Namespace,
    profile: RigProfile,
    link: RigLink,
    factory: Callable[[], RigLink] | None,
    rig_info: dict[str, Any],
    rate: float,
) -> RigPort:
    """The rig port: the link, and with ``--actuator cia402`` the slider on the drive."""
    sensors = LinkPort(link, Plausibility.for_profile(profile, RIG_CYCLE_US * 1e-6), factory)
    if args.actuator != "cia402":
        return sensors
    drive_cfg = Cia402Config(node_id=args.node_id)
    if args.canopen:
        drive_cfg = load_canopen_config(args.canopen)[0] or drive_cfg
    drive = open_cia402_actuator(
        drive_cfg, rig_info["bus"], loop_rate_hz=rate, travel_m=profile.guide_max_stroke
    )
    return Cia402Port(sensors, drive)


def _loop_config(args: argparse.Namespace, profile: RigProfile, rate: float) -> LoopConfig:
    return LoopConfig(
        rate_hz=rate,
        mode=Mode(args.mode),
        source=GuideSource(args.source),
        guide_point=args.guide_point * 1e-6,
        deadband=args.deadband * 1e-6,
        jog_speed=args.jog_speed * 1e-3,
        stale_action=args.stale_action,
        sensor_timeout=profile.sensors_timeout,
        receive_in_loop=True if getattr(args, "receive_in_loop", False) else None,
    )


def log_header(
    profile: RigProfile,
    rig_info: dict[str, Any],
    controller: Any,
    design: Any,
    cfg: LoopConfig,
    kind: str = "guidectl run",
) -> dict[str, Any]:
    """The cycle log's header of a run (``guidectl run``, ``guidectl console``)."""
    span = profile.entering_span()
    return {
        "kind": kind,
        "rig": profile.rig_name,
        "rig_source": profile.source,
        "link": rig_info,
        "controller": controller.name,
        "speed_m_s": profile.machine_speed,
        "tension_N": profile.machine_tension,
        "web": {
            "modulus_Pa": profile.web_modulus,
            "thickness_m": profile.web_thickness,
            "width_m": profile.web_width,
        },
        "KL": span.KL,
        "T1_s": span.T1,
        "loop_rate_hz": cfg.rate_hz,
        "mode": str(cfg.mode),
        "source": str(cfg.source),
        "guide_point_m": cfg.guide_point,
        "design": design.design.to_dict(),
    }


def _clock(args: argparse.Namespace, link: RigLink, cfg: LoopConfig, port: RigPort) -> Clock:
    if args.lockstep:
        return LockstepClock(link, cycle_us=round(1e6 / cfg.rate_hz))
    if args.trigger == "sync" and isinstance(port, Cia402Port):
        interval = None if args.switch_interval is None else args.switch_interval * 1e-6
        return SyncClock(
            port.drive, cfg.rate_hz, sched_fifo=args.sched_fifo, cpu=args.cpu,
            switch_interval_s=interval,
        )  # fmt: skip
    if args.trigger == "sensor":
        head = SOURCE_HEADS[cfg.source][0]
        return SampleTriggeredClock(
            link, EDGE_SENSOR_MESSAGES[head - 1], cfg.rate_hz, rt_priority=args.sched_fifo
        )
    return RealtimeClock(cfg.rate_hz, rt_priority=args.sched_fifo, cpu=args.cpu)


def _check_args(args: argparse.Namespace, profile: RigProfile) -> float:
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise ConfigError(
            f"--duration must be a finite number of seconds > 0 (got {args.duration!r})"
        )
    if args.seed is not None and args.seed < 0:
        raise ConfigError(f"--seed must be an integer >= 0 (got {args.seed!r})")
    rate = args.rate if args.rate is not None else profile.loop_rate
    if not (math.isfinite(rate) and 0 < rate <= MAX_LOOP_RATE):
        raise ConfigError(f"--rate must lie in (0, {MAX_LOOP_RATE:g}] Hz (got {rate!r})")
    if args.virtual_link is None:
        args.virtual_link = "inproc" if args.lockstep else "socketcand"
    if args.virtual_link in ("inproc", "inproc-codec") and not args.lockstep:
        raise ConfigError(
            f"--virtual-link {args.virtual_link} runs in lockstep only: add --lockstep"
        )
    if args.actuator == "cia402":
        if args.lockstep:
            raise ConfigError("--actuator cia402 runs in real time (SYNC-driven), not --lockstep")
        if args.link is None and args.virtual_link != "socketcand":
            raise ConfigError(
                "--actuator cia402 on the virtual rig needs --virtual-link socketcand"
            )
        if args.link == "serial":
            raise ConfigError("--actuator cia402 needs a CAN bus, not --link serial")
        if not 1 <= args.node_id <= 127:
            raise ConfigError(f"--node-id must lie in 1..127 (got {args.node_id})")
    if args.sched_fifo is not None and args.lockstep:
        raise ConfigError("--rt-priority is for a loop in real time, not --lockstep")
    if args.cpu is not None:
        if args.lockstep:
            raise ConfigError("--cpu pins a loop in real time, not --lockstep")
        usable = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        if args.cpu not in usable:
            raise ConfigError(f"--cpu {args.cpu}: this process may run on CPUs {usable} only")
    if args.trigger is None:
        args.trigger = "sync" if args.actuator == "cia402" else "clock"
    if args.trigger == "sync" and args.actuator != "cia402":
        raise ConfigError("--trigger sync runs on a CiA 402 drive's TPDO: add --actuator cia402")
    if args.trigger == "sensor" and args.lockstep:
        raise ConfigError(
            "--trigger sensor runs on the sensor's frames in real time, not --lockstep"
        )
    return float(rate)


def run_command(args: argparse.Namespace) -> int:
    """Run the guide loop and print the summary."""
    profile = load_profile(args.rig)
    rate = _check_args(args, profile)
    design = design_for_profile(profile, loop_rate=rate)
    controller = design.controller(
        args.controller,
        feedforward=False if args.no_feedforward else None,
        soft_deadband=args.soft_deadband * 1e-6,
    )
    config = _loop_config(args, profile, rate)
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S-%f")
    out = Path(args.log_dir) / f"run-{stamp}"
    out.mkdir(parents=True, exist_ok=True)
    with _rig_links(args, profile) as (factory, rig_info, rig_clock):
        link = factory()
        header = log_header(profile, rig_info, controller, design, config)
        cycle_log = CycleLog(out / "cycles.csv", LOG_COLUMNS, header)
        frame_log = None if args.can_log == "none" else FrameRecorder(out / f"can.{args.can_log}")
        port = _port(args, profile, link, None if args.lockstep else factory, rig_info, rate)
        loop = GuideLoop(
            port,
            profile,
            controller,
            config,
            clock=rig_clock or _clock(args, link, config, port),
            cycle_log=cycle_log,
            frame_log=frame_log,
        )
        _run(loop, args)
        summary = loop.summary(out / "cycles.csv")
        if isinstance(port, Cia402Port):
            summary["actuator"] = {
                "kind": "cia402",
                "node_id": port.drive.config.node_id,
                "mode": str(port.drive.mode),
                "tpdo_to_rpdo": port.timing(),
                "events": port.drive_events,
            }
        summary["can_log"] = None if frame_log is None else str(frame_log.path)
        summary["can_frames"] = None if frame_log is None else frame_log.report()
        summary["rig"] = rig_info
    return _report(summary, args, config, out)


def _run(loop: GuideLoop, args: argparse.Namespace) -> None:
    def _stop(_signum: int, _frame: object) -> None:
        loop.stop()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        loop.run(args.duration, status=None if args.json else _StatusLine())
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        loop.link.shutdown()
    if not args.json:
        print(file=sys.stderr)


def _report(summary: dict[str, Any], args: argparse.Namespace, cfg: LoopConfig, out: Path) -> int:
    no_data = cfg.mode == Mode.AUTO and summary["error_mm"]["samples"] == 0
    if args.json:
        emit_json(summary)
    else:
        e, te = summary["error_mm"], summary["true_error_mm"]
        true = "" if te is None else f" (true: rms {te['rms']:.4f} mm, p99 {te['p99']:.4f} mm)"
        print(
            f"{summary['controller']}: {summary['duration_s']:.1f} s, error rms "
            f"{e['rms']:.4f} mm, p99 {e['p99']:.4f} mm, max {e['max']:.4f} mm{true}; "
            f"loop p99 lateness {summary['loop']['p99_us']:.0f} us, overruns "
            f"{summary['loop']['overruns']}; {_events_text(summary['faults'])}; log {out}"
        )
    rows, frames = summary.get("log_rows") or {}, summary.get("can_frames") or {}
    if rows.get("rows_lost") or frames.get("frames_lost"):
        why = rows.get("error") or frames.get("error")
        print(
            f"warning: the logs could not keep everything ({why}): "
            f"{rows.get('rows_lost', 0)} cycle-log rows and {frames.get('frames_lost', 0)} "
            "CAN frames not logged; the guide ran on",
            file=sys.stderr,
        )
    if no_data:
        print(
            "error: no guiding-sensor reading arrived during the run: is the rig running"
            " and sending? (a rig started with `firmware-sim --lockstep` needs --lockstep)",
            file=sys.stderr,
        )
        return 1
    return 0


_NOT_FAULTS = ("_recovered", "_retry", "_off_limit", "_plausible")


def _events_text(events: list[dict[str, Any]]) -> str:
    """``"events 4 (faults 2: web_lost x2)"``: the events, and of them the faults (not
    the recoveries, retries and leaving an end stop)."""
    faults = [e["name"] for e in events if not str(e["name"]).endswith(_NOT_FAULTS)]
    if not faults:
        return f"events {len(events)} (no faults)"
    counts = ", ".join(f"{n} x{faults.count(n)}" for n in sorted(set(faults)))
    return f"events {len(events)} (faults {len(faults)}: {counts})"


STATUS_EVERY_S = 5.0
"""Loop time between status lines when stderr is not a terminal (a log file)."""


class _StatusLine:
    """The live status: rewritten in place on a terminal; a line every
    :data:`STATUS_EVERY_S` of loop time otherwise (a redirected stderr stays readable)."""

    def __init__(self) -> None:
        self.tty = sys.stderr.isatty()
        self.next_t = 0.0

    def __call__(self, status: dict[str, Any]) -> None:
        y = status.get("y_mm")
        ys = "  --   " if y is None else f"{y:+7.3f}"
        text = (
            f"t={status['t']:7.2f} s  mode={status['mode']:<12} web={ys} mm  "
            f"error={status['error_mm']:+7.3f} mm  stroke cmd={status['command_mm']:+7.3f} mm  "
            f"{status['flags']:<20}"
        )
        if self.tty:
            print("\r" + text, end="", file=sys.stderr, flush=True)
            return
        t = float(status["t"])
        if t >= self.next_t:
            self.next_t = t + STATUS_EVERY_S
            print(text.rstrip(), file=sys.stderr, flush=True)
