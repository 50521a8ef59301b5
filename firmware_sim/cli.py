"""The ``firmware-sim`` command: the virtual rig as its own process."""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Any

import can

from firmware_sim.cia402 import Cia402Drive, parse_node_id
from firmware_sim.guard import HEARTBEAT_TIMEOUT_US, STUCK_TIMEOUT_US, DriveGuard
from firmware_sim.node import RigNode
from firmware_sim.plant import DEFAULT_FIDELITY, DISTURBANCES, FIDELITIES, Plant
from firmware_sim.transports import (
    DEFAULT_BITRATE,
    SerialFramedBus,
    SlcanAdapterBus,
    SocketcandServerBus,
)
from guidectl.canopen.config import DEFAULT_EDS
from guidectl.cli.common import finite_float, int_range, port_number, seed_value
from guidectl.errors import ConfigError, GuidectlError
from guidectl.rig import DEFAULT_PROFILE, list_profiles, load_profile
from guidectl.rig.profile import RigProfile

__all__ = ["build_parser", "main", "open_server_bus"]

log = logging.getLogger("firmware_sim")

EPILOG = """\
links (all bind loopback only):
  socketcand  TCP server speaking the socketcand raw-mode protocol; connect with
              python-can: can.Bus(interface="socketcand", host=HOST, port=PORT,
              channel=CHANNEL). Several clients may connect; each sees every frame.
  slcan       a Lawicel/CANable slcan adapter on a pseudo-terminal; connect with
              can.Bus(interface="slcan", channel=TTY, sleep_after_open=0).
  serial      guidectl's serial framing (COBS + CRC-16 + seq, docs/protocol.md) on a
              pseudo-terminal; open TTY with pyserial (guidectl link kind "serial").
  virtual     python-can's in-process virtual bus (channel CHANNEL); only useful when
              the sim runs inside the test process (firmware_sim.node.RigNode).

clocks:
  --realtime  the plant follows the wall clock (1 ms cycle on absolute deadlines)
  --lockstep  the plant advances only on SimControl(advance, N us); each advance is
              acknowledged by SimStatus.StepAck = the request's counter

When ready, one JSON line is printed on stdout, e.g.
  {"link": "socketcand", "host": "127.0.0.1", "port": 29536, "channel": "rig",
   "rig": "shelton1968", "clock": "realtime", "fidelity": "machine", "seed": 0,
   "bitrate": 1000000, "heartbeat_timeout_ms": 300,
   "truth": {"nominal": false, "KL": 10.18, "T1_s": 0.208, "L_over_L1": 2.46,
             "tension_N": 136.7, "speed_m_s": 7.69, "servo_corner_hz": 15.75, ...}}
  {"link": "slcan", "tty": "/dev/pts/5", ...}
"truth" is the true machine the rig runs (firmware_sim.plant.Plant.truth): drawn from
the profile's [tolerances] with --seed for --fidelity machine (the default), nominal for
the ideal fidelities (first, second, numeric) or with --nominal.
SIGINT / SIGTERM stop it cleanly (port closed, final statistics on stderr).

faults (SimControl inject_fault, see docs/protocol.md): sensor_silence, sensor_stuck,
slider_stall, actuator_saturation, corrupt_frames, link_drop, rig_restart.

drive (--drive cia402 --node-id N): a CiA 402 servo drive on the same bus positions the
slider (canopen LocalNode, guidectl/canopen/eds/guidectl-cia402-drive.eds): NMT, SDO,
PDOs, SYNC, heartbeat, EMCY; cyclic synchronous position (8) and profile position (1).
The rig's own messages have 29-bit IDs, the drive's the CiA 301 11-bit ones.

firmware rules (docs/protocol.md "Firmware rules"): the drive stays disabled until
CtrlHeartbeat frames arrive and an ActuatorCommand with Enable=1 comes; no heartbeat for
--heartbeat-timeout (300 ms), or repeated ActuatorCommand counters for 300 ms, disable
it (RigHeartbeat.State = fault, SliderFeedback.Status = fault) until heartbeats are back
and Enable goes 0 -> 1. Every controller message's rolling counter is checked.
"""


def build_parser() -> argparse.ArgumentParser:
    """Build the ``firmware-sim`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="firmware-sim",
        description="The virtual rig: Shelton's 1968 web guiding test machine (endless "
        "polystyrene belt, error-input guide with a speed-locked oscillator, double-slider "
        "test steering guide, sensing heads, servo positioner) served over the rig "
        "protocol from its own process.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--link",
        choices=["socketcand", "slcan", "serial", "virtual"],
        default="socketcand",
        help="how the rig is reached: a socketcand server on 127.0.0.1 (default), an "
        "slcan or serial-framing TCP port, or python-can's in-process virtual bus",
    )
    parser.add_argument(
        "--rig",
        default=DEFAULT_PROFILE,
        help=f"rig profile: a shipped name ({', '.join(list_profiles())}) or a TOML path",
    )
    clock = parser.add_mutually_exclusive_group()
    clock.add_argument(
        "--realtime",
        dest="clock",
        action="store_const",
        const="realtime",
        help="the plant runs on the wall clock, 1 ms per ms (default)",
    )
    clock.add_argument(
        "--lockstep",
        dest="clock",
        action="store_const",
        const="lockstep",
        help="the plant advances only when the controller sends SimControl advance",
    )
    parser.set_defaults(clock="realtime")
    parser.add_argument(
        "--fidelity",
        choices=FIDELITIES,
        default=DEFAULT_FIDELITY,
        help="plant: machine (default: numeric web with shear and mass, a real drive with "
        "acceleration limit, friction and backlash, lagging heads with offsets, truth drawn "
        "from the profile's tolerances), or the thesis' ideal models: first (Ch. III), "
        "second (Ch. IV, massless, with shear), numeric (the span's boundary-value problem "
        "solved numerically)",
    )
    parser.add_argument(
        "--nominal",
        action="store_true",
        help="run the nominal profile (no draw from [tolerances]); always so for the ideal "
        "fidelities",
    )
    parser.add_argument(
        "--bitrate",
        type=float,
        default=DEFAULT_BITRATE,
        help="CAN bit rate of the socketcand / slcan bus, bit/s (default 1000000; slcan's "
        "S/s commands change it); frames beyond it wait or are lost, and are counted",
    )
    parser.add_argument(
        "--heartbeat-timeout",
        type=float,
        default=HEARTBEAT_TIMEOUT_US / 1000,
        metavar="MS",
        help="CtrlHeartbeat silence that disables the drive, ms of rig time (default 300)",
    )
    _add_socketcand_options(parser)
    _add_plant_and_drive_options(parser)
    parser.add_argument("--debug", action="store_true", help="debug logging, tracebacks")
    return parser


def _add_socketcand_options(parser: argparse.ArgumentParser) -> None:
    """Where the socketcand server listens, and whom it serves."""
    parser.add_argument("--host", default="127.0.0.1", help="socketcand bind address")
    parser.add_argument("--port", type=port_number, default=0, help="socketcand port (0: any free)")
    parser.add_argument(
        "--max-clients",
        type=int_range(1, 256, why="each client costs the rig a writer thread"),
        default=SocketcandServerBus.MAX_CLIENTS,
        help=f"socketcand connection limit (default {SocketcandServerBus.MAX_CLIENTS})",
    )
    parser.add_argument(
        "--idle-timeout",
        type=finite_float(0.1, 3600, why="seconds a client may take to open the bus"),
        default=SocketcandServerBus.HANDSHAKE_TIMEOUT,
        help="seconds a socketcand client may stay connected without opening the bus "
        f"(default {SocketcandServerBus.HANDSHAKE_TIMEOUT:g})",
    )
    parser.add_argument("--channel", default="rig", help="bus / channel name")
    parser.add_argument(
        "--allow-remote",
        action="store_true",
        help="allow a non-loopback --host (off by default; the rig is for this machine)",
    )


def _add_plant_and_drive_options(parser: argparse.ArgumentParser) -> None:
    """The plant's randomness, disturbances and step; the process; a CANopen drive."""
    parser.add_argument(
        "--seed",
        type=seed_value,
        default=0,
        help="seeds the truth draw, sensor noise, disturbance phases and faults (default 0)",
    )
    parser.add_argument("--no-disturbance", action="store_true", help="no disturbance program")
    parser.add_argument(
        "--disturbances",
        help="only these parts of the disturbance program, comma-separated: "
        + ",".join(DISTURBANCES),
    )
    parser.add_argument("--no-noise", action="store_true", help="no sensor noise")
    parser.add_argument(
        "--dt",
        type=finite_float(1e-5, 5e-3, why="the plant step must resolve the 1 kHz loop"),
        default=None,
        help="plant step, s (default 1 ms for machine, 0.5 ms for the ideal fidelities)",
    )
    parser.add_argument(
        "--exit-with-stdin",
        action="store_true",
        help="stop when stdin reaches end of file (the parent that started the sim died)",
    )
    parser.add_argument(
        "--drive",
        choices=["cia402"],
        help="add a CANopen drive positioning the slider: cia402 = a CiA 402 servo drive "
        "(canopen LocalNode, guidectl's EDS) on the same bus (socketcand, slcan, virtual)",
    )
    parser.add_argument(
        "--node-id", type=parse_node_id, default=5, help="CANopen node ID of --drive (1-127)"
    )


def open_server_bus(args: argparse.Namespace) -> tuple[can.BusABC, dict[str, Any]]:
    """Open the rig side of the chosen link; return it and the ready-line fields."""
    if args.link == "socketcand":
        sc = SocketcandServerBus(
            channel=args.channel,
            host=args.host,
            port=args.port,
            allow_remote=args.allow_remote,
            bitrate=args.bitrate,
            max_clients=args.max_clients,
            handshake_timeout=args.idle_timeout,
        )
        return sc, {"host": sc.host, "port": sc.port, "channel": args.channel}
    if args.link == "slcan":
        sl = SlcanAdapterBus(channel=args.channel, bitrate=args.bitrate)
        return sl, {"tty": sl.tty}
    if args.link == "serial":
        se = SerialFramedBus(channel=args.channel)
        return se, {"tty": se.tty}
    bus = can.Bus(interface="virtual", channel=args.channel, receive_own_messages=False)
    return bus, {"channel": args.channel, "note": "in-process only"}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``firmware-sim``."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.debug else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        profile, plant, bus, info, drive = _open(args)
    except GuidectlError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # port in use, no permission for a low port, no pty
        if args.debug:
            raise
        print(f"error: cannot open the {args.link} link: {exc.strerror or exc}", file=sys.stderr)
        return 2
    node = RigNode(
        bus,
        plant,
        clock=args.clock,
        seed=args.seed,
        guard=lambda: DriveGuard(round(args.heartbeat_timeout * 1000), STUCK_TIMEOUT_US),
        native_actuator=drive is None,
    )

    def _on_signal(signum: int, _frame: object) -> None:
        node.stop()

    signal.signal(signal.SIGINT, _on_signal)
    signal.signal(signal.SIGTERM, _on_signal)
    if args.exit_with_stdin:
        threading.Thread(target=_watch_stdin, args=(node,), name="stdin-watch", daemon=True).start()
    print(json.dumps(_ready_line(args, info, profile, plant)), flush=True)
    try:
        node.run()
    finally:
        bus.shutdown()
        print(json.dumps(_final_stats(node, bus, drive)), file=sys.stderr, flush=True)
    return 0


def _open(
    args: argparse.Namespace,
) -> tuple[RigProfile, Plant, can.BusABC, dict[str, Any], Cia402Drive | None]:
    """The profile, the plant, the rig's bus (with the drive on it) and the ready fields."""
    if not (args.bitrate > 0 and args.heartbeat_timeout > 0):
        raise ConfigError("--bitrate and --heartbeat-timeout must be > 0")
    profile = load_profile(args.rig)
    plant = Plant(
        profile,
        fidelity=args.fidelity,
        dt=args.dt,
        seed=args.seed,
        disturbances=(
            False
            if args.no_disturbance
            else (args.disturbances.split(",") if args.disturbances else True)
        ),
        noise=not args.no_noise,
        nominal=True if args.nominal else None,
    )
    bus, info = open_server_bus(args)
    drive = None
    if args.drive == "cia402":
        if args.link == "serial":
            bus.shutdown()
            raise ConfigError("--drive needs a CAN link (socketcand, slcan, virtual)")
        drive = Cia402Drive(plant, args.node_id)
        bus = drive.attach(bus)
        info["drive"] = {"profile": "cia402", "node_id": args.node_id, "eds": DEFAULT_EDS}
    return profile, plant, bus, info, drive


def _watch_stdin(node: RigNode) -> None:
    """Stop the rig when stdin reaches end of file (the parent that started it died)."""
    # os.read, not sys.stdin.buffer: a daemon thread blocked inside the buffered
    # reader holds its lock, and the interpreter aborts at exit on SIGTERM
    # ("Fatal Python error: _enter_buffered_busy")
    fd = sys.stdin.fileno()
    while True:
        try:
            if not os.read(fd, 4096):
                break
        except InterruptedError:
            continue
        except OSError:
            break
    log.info("stdin closed: the parent is gone, stopping")
    node.stop()


def _ready_line(
    args: argparse.Namespace, info: dict[str, Any], profile: RigProfile, plant: Plant
) -> dict[str, Any]:
    """The JSON line on stdout once the rig listens."""
    return {
        "link": args.link,
        **info,
        "rig": profile.rig_name,
        "clock": args.clock,
        "fidelity": args.fidelity,
        "seed": args.seed,
        "bitrate": args.bitrate if args.link in ("socketcand", "slcan") else None,
        "heartbeat_timeout_ms": args.heartbeat_timeout,
        "truth": plant.truth(),
    }


def _final_stats(node: RigNode, bus: can.BusABC, drive: Cia402Drive | None) -> dict[str, Any]:
    """The JSON line on stderr when the rig stops."""
    capacity = getattr(bus, "capacity", None)
    return {
        "stopped": True,
        "stats": node.stats.to_dict(),
        "transport_rejected": dict(getattr(bus, "rejected", {})),
        "dropped_clients": dict(getattr(bus, "dropped_clients", {})),
        **({"drive": drive.stats.to_dict()} if drive is not None else {}),
        "bus": capacity.stats() if capacity is not None else None,
    }


if __name__ == "__main__":
    raise SystemExit(main())
