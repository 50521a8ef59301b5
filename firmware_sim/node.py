"""The rig's node: the plant behind the rig protocol, on any python-can bus.

:class:`RigNode` mirrors guidectl's :class:`~guidectl.link.base.RigLink` the way
canopen's ``LocalNode`` mirrors ``RemoteNode``: the same codec
(:mod:`guidectl.protocol`), the other direction. It

* decodes every incoming frame with the DBC (strictly); undecodable frames are
  counted by reason in :attr:`RigNode.rejected` and otherwise ignored;
* checks the rolling counter of every controller message
  (:class:`~guidectl.protocol.counters.CounterCheck`; repeats and gaps per message in
  :attr:`RigNodeStats.counters`);
* enforces the firmware rules of :mod:`firmware_sim.guard` (heartbeat watchdog, stuck
  controller, power-on and re-enable rules; docs/protocol.md "Firmware rules");
* applies ActuatorCommand / ExciterCommand to the :class:`~firmware_sim.plant.Plant`,
  with a command watchdog (a stale command holds the slider, as a servo amplifier
  does);
* publishes the sensing heads, slider feedback, web state, heartbeat, sim status and
  the virtual-rig-only SimTruth at the DBC's cycle times;
* runs in one of two clocks: **realtime** (wall clock, absolute deadlines) or
  **lockstep** (the plant advances only when a ``SimControl advance`` arrives, then
  every due frame is published and ``SimStatus.StepAck`` echoes the request's
  counter) -- deterministic and faster than real time;
* injects the faults of ``SimControl inject_fault``: ``sensor_silence``,
  ``sensor_stuck``, ``slider_stall``, ``actuator_saturation`` (in the plant),
  ``corrupt_frames``, ``link_drop`` and ``rig_restart`` (here), each for a duration
  (0 = until ``clear_faults``).
"""

from __future__ import annotations

import contextlib
import logging
import random
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import can

from firmware_sim.guard import DriveGuard
from firmware_sim.plant import Plant
from guidectl.errors import ConfigError, GuidectlError, ProtocolError
from guidectl.protocol.codec import Codec, get_codec
from guidectl.protocol.counters import CounterCheck, CounterEvent, CounterGen
from guidectl.protocol.messages import (
    EDGE_SENSOR_MESSAGES,
    FAULT_CHANNELS,
    ActuatorCommand,
    EdgeReading,
    ExciterCommand,
    FaultCode,
    Heartbeat,
    NodeState,
    SimCommand,
    SimControl,
    SimMode,
    SimTruth,
    SimWeb,
    SliderFeedback,
    SliderStatus,
    WebStateReading,
)

__all__ = ["Clock", "RigNode", "RigNodeStats"]

log = logging.getLogger(__name__)

Clock = Literal["realtime", "lockstep"]

CYCLE_US = 1000
"""The rig's base cycle (the 1 ms messages of rig.dbc)."""
COMMAND_WATCHDOG_S = 0.1
"""An ActuatorCommand older than this (sim time) makes the servo hold position."""
RESTART_S = 0.2
"""How long a rig restart keeps the rig silent."""
CONTROLLER_MESSAGES = ("ActuatorCommand", "ExciterCommand", "CtrlHeartbeat", "SimControl", "SimWeb")
"""Messages the rig receives; each one's rolling counter is checked."""
_NEVER_CORRUPTED = frozenset({"SimStatus", "SimTruth"})
PLANT_FAULTS = {
    FaultCode.SENSOR_STUCK: "sensor_stuck",
    FaultCode.SLIDER_STALL: "slider_stall",
    FaultCode.ACTUATOR_SATURATION: "actuator_saturation",
}


@dataclass
class RigNodeStats:
    """Counters of a running node."""

    rx_messages: Counter[str] = field(default_factory=Counter)
    rejected: Counter[str] = field(default_factory=Counter)
    tx_frames: int = 0
    corrupted_sent: int = 0
    steps: int = 0
    faults_injected: Counter[str] = field(default_factory=Counter)
    counters: dict[str, CounterCheck] = field(default_factory=dict)
    """Counter check per controller message (received, repeats, gaps, lost)."""
    ignored_repeats: int = 0
    """ActuatorCommands not applied because their counter repeated."""
    drive_faults: Counter[str] = field(default_factory=Counter)
    """Drive faults raised by the firmware rules, by kind."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "counters": {
                name: {"received": c.received, "repeats": c.repeats, "gaps": c.gaps, "lost": c.lost}
                for name, c in self.counters.items()
            },
            "ignored_repeats": self.ignored_repeats,
            "drive_faults": dict(self.drive_faults),
            "rx_messages": dict(self.rx_messages),
            "rejected": dict(self.rejected),
            "tx_frames": self.tx_frames,
            "corrupted_sent": self.corrupted_sent,
            "steps": self.steps,
            "faults_injected": dict(self.faults_injected),
        }


@dataclass
class _ActiveFault:
    code: FaultCode
    channel: int
    until_us: int | None  # sim time; None = until cleared
    until_wall: float | None = None  # monotonic; for silences in lockstep (see _link_down)


class RigNode:
    """The virtual rig on a bus.

    Parameters
    ----------
    bus : can.BusABC
        Any python-can bus: a :mod:`firmware_sim.transports` server, python-can's
        ``virtual`` bus, or a real interface.
    plant : Plant
        The simulated machine.
    clock : {"realtime", "lockstep"}
        Initial clock (``SimControl enter_lockstep / leave_lockstep`` switch it).
    codec : Codec, optional
        Defaults to the packaged rig.dbc.
    seed : int
        Seed for the frame-corruption fault.
    guard : callable, optional
        Makes the :class:`~firmware_sim.guard.DriveGuard` (at start and after every rig
        restart); default ``DriveGuard()`` with the protocol's timeouts.
    native_actuator : bool
        The slider takes the rig's own ``ActuatorCommand`` (default). ``False`` when a
        CANopen drive positions it (``firmware-sim --drive cia402``): the guard's rules
        are the native actuator's firmware and do not disable that drive nor put the
        rig in fault (the drive watches SYNC and guidectl's heartbeat itself), and the
        rig sends no ``SliderFeedback`` (the drive's TPDO reports the slider; at 1 kHz
        both would take the 1 Mbit/s bus past its capacity).
    """

    def __init__(
        self,
        bus: can.BusABC,
        plant: Plant,
        clock: Clock = "realtime",
        codec: Codec | None = None,
        seed: int = 0,
        guard: Callable[[], DriveGuard] = DriveGuard,
        native_actuator: bool = True,
    ) -> None:
        self._make_guard = guard
        self.native_actuator = bool(native_actuator)
        self.bus = bus
        self.plant = plant
        self.clock: Clock = clock
        self.codec = codec or get_codec()
        self.stats = RigNodeStats()
        self.stats.counters.update(
            {
                name: CounterCheck(256 if name == "SimControl" else 16)
                for name in CONTROLLER_MESSAGES
            }
        )
        self._rng = random.Random(seed)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._reset_protocol_state()
        capacity = getattr(bus, "capacity", None)
        if capacity is not None:  # the emulated bus runs on the rig's clock
            capacity.set_clock(lambda: self.sim_us * 1e-6)
            capacity.exempt_ids = frozenset(
                self.codec.info(n).frame_id for n in ("SimControl", "SimStatus")
            )
        self._t0 = time.monotonic()
        self.faults: list[_ActiveFault] = []
        self._silent_until_us = -1
        self._silent_until_wall = -1.0

    def _reset_protocol_state(self) -> None:
        self.sim_us = 0
        self._counters = {name: CounterGen() for name in self.codec.names}
        self._step_ack = 0
        self._last_cmd_us: int | None = None
        self._pending_cmd: tuple[ActuatorCommand, int] | None = None
        self.guard = self._make_guard()
        for check in self.stats.counters.values():
            check.reset()  # a restarted rig has not seen the controller's counters
        self.state = NodeState.READY

    # -- inbound --------------------------------------------------------------------------
    def handle(self, msg: can.Message) -> None:
        """Decode and apply one incoming frame (never raises on bad input)."""
        if msg.is_error_frame or msg.is_remote_frame:
            self.stats.rejected["error_or_remote_frame"] += 1
            return
        if self._link_down():
            self.stats.rejected["link_down"] += 1
            return
        try:
            name, signals = self.codec.decode(
                msg.arbitration_id, bytes(msg.data), is_extended_id=msg.is_extended_id
            )
        except ProtocolError as exc:
            self.stats.rejected[exc.reason] += 1
            log.debug("rejected frame 0x%X: %s", msg.arbitration_id, exc)
            return
        self._accept(name, signals)

    def receive(self, name: str, signals: dict[str, Any]) -> None:
        """Apply one message already in decoded form (never raises on bad input).

        For a peer in this process that hands over what :meth:`Codec.decode
        <guidectl.protocol.codec.Codec.decode>` would have returned
        (:meth:`Codec.quantise <guidectl.protocol.codec.Codec.quantise>`): the same
        counter checks, firmware rules and statistics as :meth:`handle`.
        """
        if self._link_down():
            self.stats.rejected["link_down"] += 1
            return
        self._accept(name, signals)

    def _accept(self, name: str, signals: dict[str, Any]) -> None:
        try:
            fresh = self._check_counter(name, signals)
            self._apply(name, signals, fresh)
        except ProtocolError as exc:
            self.stats.rejected[exc.reason] += 1
            log.debug("rejected %s: %s", name, exc)
            return
        except GuidectlError as exc:  # decoded, but a value the rig cannot act on
            self.stats.rejected["bad_value"] += 1
            log.debug("rejected %s: %s", name, exc)
            return
        self.stats.rx_messages[name] += 1

    def _check_counter(self, name: str, signals: dict[str, Any]) -> bool:
        """Check the rolling counter; False for a repeat."""
        check = self.stats.counters.get(name)
        if check is None or "Counter" not in signals:
            return True
        return check.check(int(signals["Counter"])).event != CounterEvent.REPEAT

    def _apply(self, name: str, signals: dict[str, Any], fresh: bool = True) -> None:
        if name == "ActuatorCommand":
            cmd = self.guard.command(ActuatorCommand.from_signals(signals), fresh, self.sim_us)
            if cmd is None:  # a repeated counter: a stale frame or a stuck controller
                self.stats.ignored_repeats += 1
                return
            # latched at the rig's next 1 ms cycle, as a drive that samples its command
            # once a cycle does: the one cycle of delay the controller is designed for
            self._pending_cmd = (cmd, self.sim_us)
            self._last_cmd_us = self.sim_us
        elif name == "ExciterCommand":
            ex = ExciterCommand.from_signals(signals)
            self.plant.set_exciter(
                ex.enable,
                ex.amplitude_m,
                frequency_hz=ex.frequency_hz,
                wT1=ex.omega_t1,
                target=ex.target,
            )
        elif name == "SimControl":
            self._sim_control(SimControl.from_signals(signals))
        elif name == "SimWeb":
            web = SimWeb.from_signals(signals)
            try:
                self.plant.set_speed(web.speed_m_s)
                self.plant.set_tension(web.tension_n)
            except GuidectlError as exc:
                raise ProtocolError(f"SimWeb: {exc}", "bad_value") from exc
            self.plant.extra_offset = web.upstream_offset_m
        elif name == "CtrlHeartbeat":
            Heartbeat.from_signals(signals)
            self.guard.heartbeat(self.sim_us)
        else:
            raise ProtocolError(f"{name} is not a message the rig receives", "wrong_direction")

    def _sim_control(self, sc: SimControl) -> None:
        if sc.command == SimCommand.ADVANCE:
            if self.clock != "lockstep":
                raise ProtocolError("advance outside lockstep", "not_lockstep")
            self.advance_us(sc.advance_us)
            self._step_ack = sc.counter
            self._send("SimStatus", self._sim_status())
        elif sc.command == SimCommand.INJECT_FAULT:
            self.inject(sc.fault, sc.channel, sc.duration_ms)
        elif sc.command == SimCommand.CLEAR_FAULTS:
            self.clear_faults()
        elif sc.command == SimCommand.ENTER_LOCKSTEP:
            self.clock = "lockstep"
        elif sc.command == SimCommand.LEAVE_LOCKSTEP:
            self.clock = "realtime"
            self._t0 = time.monotonic() - self.sim_us * 1e-6

    # -- faults ---------------------------------------------------------------------------
    def inject(self, fault: FaultCode | str, channel: int = 0, duration_ms: int = 0) -> None:
        """Start a fault for ``duration_ms`` of sim time (0: until cleared).

        ``channel`` picks the sensor a sensor fault applies to: 1-4 for EdgeSensor1-4, 0 for
        all of them. A channel outside 0-4 raises :class:`~guidectl.errors.ConfigError`.
        """
        code = FaultCode(fault)
        if code == FaultCode.NONE:
            return
        if channel not in FAULT_CHANNELS:
            raise ConfigError(
                f"fault channel must be 0 (all) or 1-{len(EDGE_SENSOR_MESSAGES)} (got {channel!r})"
            )
        self.stats.faults_injected[str(code)] += 1
        log.info("fault injected: %s channel %d for %d ms", code, channel, duration_ms)
        until = self.sim_us + duration_ms * 1000 if duration_ms > 0 else None
        until_wall = None
        if self.clock == "lockstep" and code == FaultCode.LINK_DROP and duration_ms > 0:
            # A silent rig cannot be advanced, so in lockstep a link drop lasts wall time.
            until_wall, until = time.monotonic() + duration_ms / 1000.0, None
        if code == FaultCode.RIG_RESTART:
            self._restart()
            return
        if code in PLANT_FAULTS:
            self.plant.inject(PLANT_FAULTS[code], channel=channel)
        if code == FaultCode.LINK_DROP:
            disconnect = getattr(self.bus, "disconnect_clients", None)
            if disconnect is not None:
                disconnect()
        self.faults.append(_ActiveFault(code, channel, until, until_wall))

    def clear_faults(self) -> None:
        """End every active fault."""
        for f in list(self.faults):
            self._end_fault(f)

    def _end_fault(self, f: _ActiveFault) -> None:
        if f.code in PLANT_FAULTS:
            self.plant.inject(PLANT_FAULTS[f.code], channel=f.channel, active=False)
        with contextlib.suppress(ValueError):
            self.faults.remove(f)
        log.info("fault cleared: %s", f.code)

    def _restart(self) -> None:
        self.plant.reset()
        for f in list(self.faults):
            self._end_fault(f)
        sim_us = self.sim_us
        self._reset_protocol_state()
        self.sim_us = sim_us  # the sim clock keeps running; the plant's starts over
        self._silent_until_us = sim_us + int(RESTART_S * 1e6)
        if self.clock == "lockstep":  # cannot advance while silent: reboot in wall time
            self._silent_until_us = -1
            self._silent_until_wall = time.monotonic() + RESTART_S
        self.state = NodeState.INIT

    def _active(self, code: FaultCode) -> list[_ActiveFault]:
        return [f for f in self.faults if f.code == code]

    def _link_down(self) -> bool:
        if (  # the common case, without a clock read: no fault, no restart under way
            not self.faults
            and self.state != NodeState.INIT
            and self._silent_until_wall < 0
            and self.sim_us >= self._silent_until_us
        ):
            return False
        now = time.monotonic()
        for f in self._active(FaultCode.LINK_DROP):
            if f.until_wall is not None and now >= f.until_wall:
                self._end_fault(f)
        if (
            self.state == NodeState.INIT
            and now >= self._silent_until_wall
            and (self.sim_us >= self._silent_until_us)
        ):
            self.state = NodeState.READY
        if 0 <= self._silent_until_wall <= now:
            self._silent_until_wall = -1.0  # the restart is over (in wall time)
        return (
            bool(self._active(FaultCode.LINK_DROP))
            or self.sim_us < self._silent_until_us
            or now < self._silent_until_wall
        )

    def _expire_faults(self) -> None:
        for f in list(self.faults):
            if f.until_us is not None and self.sim_us >= f.until_us:
                self._end_fault(f)
        if self.state == NodeState.INIT and self.sim_us >= self._silent_until_us:
            self.state = NodeState.READY

    # -- outbound -------------------------------------------------------------------------
    def _send(self, name: str, signals: dict[str, Any]) -> None:
        """Stamp the rolling counter, encode and send one message (``signals``: a fresh
        dict the caller hands over, stamped in place)."""
        if self._link_down():
            return
        if "Counter" in signals:
            signals["Counter"] = next(self._counters[name])
        try:
            frame_id, data = self.codec.encode(name, signals)
        except ProtocolError as exc:
            self.stats.rejected[f"tx_{exc.reason}"] += 1
            log.warning("could not encode %s: %s", name, exc)
            return
        msg = can.Message(
            arbitration_id=frame_id,
            data=data,
            is_extended_id=self.codec.is_extended_id(frame_id),
            timestamp=time.time(),
        )
        # corrupt the rig's data, never the lockstep acknowledgement (the sim's own
        # control channel: a lost ack would only stall the clock, not test the controller)
        # nor SimTruth (the sim's instrument for the reports, not data a rig sends)
        if (
            name not in _NEVER_CORRUPTED
            and self._active(FaultCode.CORRUPT_FRAMES)
            and self._rng.random() < 0.3
        ):
            self.stats.corrupted_sent += 1
            on_wire = getattr(self.bus, "send_corrupted", None)
            if on_wire is not None and self._rng.random() < 0.5:
                # a transport with its own integrity check (the serial CRC): damage the
                # bytes on the wire, as line noise would
                on_wire(msg, self._rng)
                return
            msg = self._corrupt(msg)
        try:
            self.bus.send(msg)
        except can.CanError as exc:
            self.stats.rejected["tx_error"] += 1
            log.debug("send failed: %s", exc)
            return
        self.stats.tx_frames += 1

    def _corrupt(self, msg: can.Message) -> can.Message:
        """A frame a faulty rig might emit: wrong length, unknown ID or garbage payload."""
        kind = self._rng.choice(("dlc", "id", "payload"))
        data = bytearray(msg.data)
        if kind == "dlc":
            data = data[: max(0, len(data) - 1)] if data else bytearray(b"\x00")
        elif kind == "id":
            return can.Message(arbitration_id=0x7EE, data=bytes(data), is_extended_id=False)
        else:
            data = bytearray(self._rng.getrandbits(8) for _ in data)
        return can.Message(
            arbitration_id=msg.arbitration_id, data=bytes(data), is_extended_id=msg.is_extended_id
        )

    def _sim_status(self) -> dict[str, Any]:
        active = self.faults[0].code if self.faults else FaultCode.NONE
        return {
            "SimTimeUs": self.sim_us % (1 << 40),
            "StepAck": self._step_ack,
            "Mode": str(SimMode.LOCKSTEP if self.clock == "lockstep" else SimMode.FREE_RUN),
            "ActiveFault": str(active),
            "Counter": 0,
        }

    def publish_cycle(self) -> None:
        """Send the frames due at the current sim time (1 ms / 10 ms / 100 ms)."""
        out = self.plant.outputs()
        silenced = {f.channel for f in self._active(FaultCode.SENSOR_SILENCE)}
        for idx, name in enumerate(EDGE_SENSOR_MESSAGES, start=1):
            if idx in silenced or 0 in silenced:
                continue
            r = out.sensors[idx - 1]
            self._send(name, EdgeReading(r.position, r.status).to_signals())
        if self.native_actuator:  # with a CANopen drive its TPDO reports the slider
            slider_status = SliderStatus.FAULT if self.guard.fault else out.slider_status
            self._send("SliderFeedback", SliderFeedback(out.stroke, slider_status).to_signals())
        t1, _, t3, t4 = out.true_heads
        self._send("SimTruth", SimTruth(t1, t3, t4).to_signals())
        ms = self.sim_us // 1000
        if ms % 10 == 0:
            self._send("WebState", WebStateReading(out.speed, out.tension).to_signals())
            if self.clock == "realtime":
                self._send("SimStatus", self._sim_status())
        if ms % 100 == 0:
            state = self.node_state()
            self._send("RigHeartbeat", Heartbeat(state, uptime_s=self.sim_us * 1e-6).to_signals())

    def node_state(self) -> NodeState:
        """What RigHeartbeat.State says: fault while the drive guard is in fault."""
        if self.guard.fault is not None:
            return NodeState.FAULT
        return NodeState.RUNNING if self._last_cmd_us is not None else self.state

    # -- time -----------------------------------------------------------------------------
    def advance_us(self, advance_us: int) -> None:
        """Advance the plant by ``advance_us`` microseconds, publishing every 1 ms cycle."""
        remaining = int(advance_us)
        while remaining > 0:
            step = min(CYCLE_US - self.sim_us % CYCLE_US, remaining)
            self._guard_tick()
            self._watchdog()
            self.plant.advance(step * 1e-6)
            self.sim_us += step
            self._latch_command()
            remaining -= step
            self._expire_faults()
            if self.sim_us % CYCLE_US == 0:
                self.publish_cycle()
        self.stats.steps += 1

    def _latch_command(self) -> None:
        """At a cycle boundary, apply the command that arrived before it."""
        if self._pending_cmd is None or self.sim_us % CYCLE_US:
            return
        cmd, arrived_us = self._pending_cmd
        if arrived_us < self.sim_us:
            self._pending_cmd = None
            self.plant.command_actuator(
                cmd.mode, cmd.stroke_setpoint_m, cmd.velocity_m_s, cmd.enable
            )

    def _guard_tick(self) -> None:
        if not self.native_actuator:
            return  # a CANopen drive positions the slider: its own watchdogs apply
        fault = self.guard.tick(self.sim_us)
        if fault is None:
            return
        self.stats.drive_faults[str(fault)] += 1
        log.warning("drive disabled: %s", fault)
        self._pending_cmd = None
        self.plant.command_actuator("off", self.plant.stroke, 0.0, False)

    def _watchdog(self) -> None:
        if self._last_cmd_us is None:
            return
        if self.sim_us - self._last_cmd_us > COMMAND_WATCHDOG_S * 1e6 and self.plant.enable:
            log.info("actuator command timed out: holding the slider")
            self.plant.command_actuator("off", self.plant.stroke, 0.0, False)

    def _drain(self, timeout: float) -> None:
        msg = self.bus.recv(timeout=timeout)
        while msg is not None:
            self.handle(msg)
            msg = self.bus.recv(timeout=0)

    def run(self) -> None:
        """Serve until :meth:`stop`."""
        self._t0 = time.monotonic()
        self.state = NodeState.RUNNING
        while not self._stop.is_set():
            if self.clock == "lockstep":
                self._drain(0.05)
                continue
            # realtime: absolute 1 ms deadlines on the monotonic clock
            next_us = (self.sim_us // CYCLE_US + 1) * CYCLE_US
            deadline = self._t0 + next_us * 1e-6
            while True:
                left = deadline - time.monotonic()
                if left <= 0 or self._stop.is_set() or self.clock != "realtime":
                    break
                self._drain(min(left, 0.002))
            if self.clock != "realtime" or self._stop.is_set():
                continue
            lag_us = int((time.monotonic() - self._t0) * 1e6) - self.sim_us
            if lag_us > 200_000:  # fell far behind (e.g. suspended): resynchronise
                self._t0 = time.monotonic() - self.sim_us * 1e-6
            # a rig catching up after its own stall must first see what arrived meanwhile
            # (heartbeats queued while it was stalled are not a controller's silence)
            self._drain(0)
            self.advance_us(next_us - self.sim_us)

    def stop(self) -> None:
        """Ask :meth:`run` to return."""
        self._stop.set()
