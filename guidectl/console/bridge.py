"""The console's one adapter to the guide loop, in the loop's process.

Everything the console knows about :class:`guidectl.loop.engine.GuideLoop` is in this
module; the web server runs in a process of its own (:mod:`guidectl.console.process`)
and only sees what :class:`ConsoleBridge` sends it. The loop API used:

* ``GuideLoop(link, profile, controller, config, clock=..., cycle_log=..., frame_log=...,
  link_factory=...)`` and ``LoopConfig(...)`` / ``Mode`` (in :func:`build_loop`);
* ``loop.run(duration, on_cycle=callback)``, ``loop.stop()``, ``loop.summary(path)``;
* ``loop.set_mode(mode)``; ``loop.set_guide_point(m)`` / ``loop.set_jog(m_s)`` /
  ``loop.set_deadband(m)`` when the loop has them, otherwise the fields
  ``loop.config.guide_point`` / ``.jog_speed`` / ``.deadband``;
* ``loop.status`` (t, mode, y_mm, error_mm, command_mm, flags; optional extra keys
  ``stroke_mm``, ``speed_m_s``, ``tension_n``, ``true_error_mm`` are used when present),
  ``loop.events`` (``LoopEvent.to_dict()``), ``loop.limits``, ``loop.mode``;
* ``loop.link.latest(name)`` for the readings the status does not carry (the web
  position at each head, the slider feedback, the web state) -- already decoded by the
  link, so no signal is decoded here;
* the controller choice: ``loop.set_controller(c)`` when the loop has it; otherwise
  ``loop.controller`` is swapped (and ``loop.policy.controller`` / ``.engaged`` /
  ``.command`` of a loop with a mode policy), the new controller getting
  ``limit(*loop.limits)`` and ``manual(command)`` so that it engages bumpless; and
  ``loop.event(name, detail)`` records the swap.

:meth:`ConsoleBridge.on_cycle` runs in the loop's thread, once per cycle, and never
waits (see :mod:`guidectl.console.channel`): it reads the commands that have arrived
(at most :data:`COMMANDS_PER_CYCLE` applied a cycle, each checked with
:meth:`ConsoleRules.validate <guidectl.console.rules.ConsoleRules.validate>` first),
writes a sample every few cycles (dropped when the server's pipe is full) and the new
events, settings and replies (kept, in order, in a bounded backlog until the pipe takes
them). The loop's process runs no thread for the console.
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from guidectl.console.channel import Inlet, Outlet
from guidectl.console.rules import MODES, BadValueError, Command, ConsoleRules
from guidectl.design.controller import Controller
from guidectl.errors import ConfigError, GuidectlError
from guidectl.link.base import RigLink
from guidectl.loop.clock import Clock, LockstepClock
from guidectl.loop.engine import (
    LOG_COLUMNS,
    GuideLoop,
    GuideSource,
    LoopConfig,
    Mode,
    StaleAction,
)
from guidectl.loop.recorder import CycleLog, FrameRecorder
from guidectl.loop.timing import RealtimeClock
from guidectl.rig.profile import RigProfile

__all__ = [
    "MODES",
    "BadValueError",
    "Command",
    "ConsoleBridge",
    "ConsoleRules",
    "GatedCycleLog",
    "LoopSettings",
    "build_loop",
    "loop_config",
]

log = logging.getLogger(__name__)

COMMANDS_PER_CYCLE = 4
"""Most operator commands one cycle applies (a flood of requests waits, the cycle not)."""

MAX_WAITING = 64
"""Most commands waiting in the loop's process; more are refused (503)."""

HEADS = ("EdgeSensor1", "EdgeSensor2", "EdgeSensor3", "EdgeSensor4")
"""The four sensing heads: two at the entering span, two at the exiting span."""


class GatedCycleLog:
    """A :class:`CycleLog` whose recording the console can stop and restart.

    Rows appended while stopped are dropped (counted in :attr:`rows_dropped`); the file
    stays one self-describing CSV, its ``t_s`` column shows the gaps.
    """

    def __init__(self, log: CycleLog, recording: bool = True) -> None:
        self.log = log
        self.path = log.path
        self.columns = log.columns
        self.recording = recording
        self.rows_dropped = 0

    def append(self, values: Sequence[Any]) -> None:
        """Add one row when recording."""
        if self.recording:
            self.log.append(values)
        else:
            self.rows_dropped += 1

    def flush(self) -> None:
        """Write buffered rows now."""
        self.log.flush()

    def close(self) -> None:
        """Flush and close (idempotent)."""
        self.log.close()

    @property
    def rows_written(self) -> int:
        """Rows in the file so far."""
        return self.log.rows_written


@dataclasses.dataclass(frozen=True)
class LoopSettings:
    """What :func:`build_loop` needs (SI units), as ``guidectl run`` takes it."""

    rate_hz: float
    mode: str = "auto"
    source: str = "edge1"
    guide_point: float = 0.0
    deadband: float = 0.0
    jog_speed: float = 0.0
    stale_action: str = "hold"
    controller: str = "pi-lead"
    lockstep: bool = False
    sched_fifo: int | None = None
    cpu: int | None = None


def loop_config(settings: LoopSettings, profile: RigProfile) -> LoopConfig:
    """The loop's configuration for these settings on this rig."""
    return LoopConfig(
        rate_hz=settings.rate_hz,
        mode=Mode(settings.mode),
        source=GuideSource(settings.source),
        guide_point=settings.guide_point,
        deadband=settings.deadband,
        jog_speed=settings.jog_speed,
        stale_action=StaleAction(settings.stale_action),
        sensor_timeout=profile.sensors_timeout,
    )


def build_loop(
    link: RigLink,
    profile: RigProfile,
    controllers: Mapping[str, Controller],
    settings: LoopSettings,
    cycle_log: GatedCycleLog | None,
    frame_log: FrameRecorder | None,
    link_factory: Callable[[], RigLink] | None,
    rig_clock: Clock | None = None,
) -> GuideLoop:
    """Make the guide loop the way ``guidectl run`` does (the one place that does it
    for the console)."""
    config = loop_config(settings, profile)
    clock: Clock = rig_clock or (
        LockstepClock(link, cycle_us=round(1e6 / settings.rate_hz))
        if settings.lockstep
        else RealtimeClock(settings.rate_hz, sched_fifo=settings.sched_fifo, cpu=settings.cpu)
    )
    return GuideLoop(
        link,
        profile,
        controllers[settings.controller],
        config,
        clock=clock,
        cycle_log=cycle_log,
        frame_log=frame_log,
        link_factory=None if settings.lockstep else link_factory,
    )


def log_columns() -> tuple[str, ...]:
    """Columns of the loop's cycle log."""
    return tuple(LOG_COLUMNS)


class ConsoleBridge:
    """The loop's side of the console: samples out to, commands in from, the web
    server's process.

    Parameters
    ----------
    loop : GuideLoop
        The loop (not yet running); :meth:`run` runs it with :meth:`on_cycle`.
    controllers : mapping of str to Controller
        The controllers the operator may choose from, by name.
    rules : ConsoleRules
        The ranges and choices; every command is checked with it before it is applied.
    outlet : Outlet
        To the server: samples (dropped when it does not read), events, settings,
        replies (kept, bounded, until it reads).
    inlet : Inlet
        From the server: commands (read without waiting).
    cycle_log : GatedCycleLog, optional
        The loop's cycle log, for start/stop.
    sample_hz : float
        Live-sample rate (decimated from the loop rate).
    """

    def __init__(
        self,
        loop: GuideLoop,
        controllers: Mapping[str, Controller],
        rules: ConsoleRules,
        outlet: Outlet,
        inlet: Inlet,
        cycle_log: GatedCycleLog | None = None,
        sample_hz: float = 20.0,
    ) -> None:
        if not (math.isfinite(sample_hz) and sample_hz > 0):
            raise ConfigError(f"sample_hz must be > 0 (got {sample_hz!r})")
        self.loop = loop
        self.controllers = dict(controllers)
        self.rules = rules
        self.outlet = outlet
        self.inlet = inlet
        self.cycle_log = cycle_log
        rate = float(loop.config.rate_hz)
        self.sample_hz = min(float(sample_hz), rate)
        self._every = max(1, round(rate / self.sample_hz))
        self._seq = itertools.count(1)
        self._cycles = 0
        self._commands: deque[dict[str, Any]] = deque()
        self._n_events = 0
        self.running = False
        self.controller_name = next(
            (n for n, c in self.controllers.items() if c is loop.controller), loop.controller.name
        )
        self._server_gone = False
        self._ended = False

    def meta(self) -> dict[str, Any]:
        """The settings the samples do not carry (the ``m`` message)."""
        return {
            "k": "m",
            "running": self.running,
            "controller": self.controller_name,
            "recording": None if self.cycle_log is None else self.cycle_log.recording,
        }

    # -- in the loop's thread ----------------------------------------------------------
    def on_cycle(self, loop: GuideLoop, t: float) -> None:
        """Apply arrived commands, pass on events, take a sample every few cycles
        (never waits)."""
        if not self.running:
            self.running = True
            self.outlet.send(self.meta())
        self._receive()
        replies = self._apply_waiting(loop) if self._commands else []
        if len(loop.events) != self._n_events:
            for ev in loop.events[self._n_events :]:
                self.outlet.send({"k": "e", "e": ev.to_dict()})
            self._n_events = len(loop.events)
        if replies:
            self._cycles = 0  # sample now, before the replies: they show the change
            self.outlet.send({"k": "s", "s": self._sample(loop)})
            self.outlet.send(self.meta())
            for r in replies:
                self.outlet.send(r)
        self._cycles += 1
        if self._cycles >= self._every:
            self._cycles = 0
            self.outlet.offer({"k": "s", "s": self._sample(loop)})
        elif self.outlet.backlog:
            self.outlet.flush()

    def _receive(self) -> None:
        """Take the commands that have arrived (or notice that the server has gone)."""
        for msg in self.inlet.read():
            if msg.get("k") != "c":
                continue
            if len(self._commands) >= MAX_WAITING:
                self.outlet.send(_refusal(msg, 503, "too many changes waiting for the loop"))
            else:
                self._commands.append(msg)
        if self.inlet.eof and not self._server_gone:
            self._server_gone = True
            log.error("the console's web server has gone; the loop runs on (Ctrl-C stops it)")

    def _apply_waiting(self, loop: GuideLoop) -> list[dict[str, Any]]:
        """Check and apply up to :data:`COMMANDS_PER_CYCLE` commands; their replies."""
        replies = []
        for _ in range(min(COMMANDS_PER_CYCLE, len(self._commands))):
            msg = self._commands.popleft()
            try:
                name = str(msg.get("c"))
                value = self.rules.validate(name, msg.get("v"))  # unknown names too
                self._apply(loop, Command(name), value)
            except BadValueError as exc:
                replies.append(_refusal(msg, 422, str(exc)))
            except Exception as exc:  # noqa: BLE001 - the request fails, the loop goes on
                log.warning("console command %s failed: %s", msg.get("c"), exc)
                replies.append(_refusal(msg, 503, f"the loop refused it: {exc}"))
            else:
                replies.append({"k": "r", "id": msg.get("id"), "ok": True})
        return replies

    def ended(self) -> None:
        """The loop has ended: waiting commands fail, the server is told, the pipes
        close (once)."""
        if self._ended:
            return
        self._ended = True
        self.running = False
        for msg in self._receive_rest():
            self.outlet.send(_refusal(msg, 503, "the guide loop has ended"))
        self.outlet.send({"k": "end"})
        self.outlet.flush()
        self.outlet.close()
        self.inlet.close()

    def _receive_rest(self) -> list[dict[str, Any]]:
        rest = list(self._commands)
        self._commands.clear()
        rest += [m for m in self.inlet.read() if m.get("k") == "c"]
        return rest

    def _apply(self, loop: GuideLoop, command: Command, value: Any) -> None:
        if command == Command.MODE:
            loop.set_mode(value)
        elif command == Command.GUIDE_POINT:
            self._set(loop, "set_guide_point", "guide_point", value)
        elif command == Command.JOG:
            self._set(loop, "set_jog", "jog_speed", value)
        elif command == Command.DEADBAND:
            self._set(loop, "set_deadband", "deadband", value)
        elif command == Command.CONTROLLER:
            new = self.controllers[value]
            if new is loop.controller:
                return
            self._swap_controller(loop, new)
            self.controller_name = value
            loop.event("controller", f"-> {value}")
        elif command == Command.RECORD:
            assert self.cycle_log is not None
            self.cycle_log.recording = bool(value)
            if not value:
                self.cycle_log.flush()

    @staticmethod
    def _swap_controller(loop: GuideLoop, new: Controller) -> None:
        """Put ``new`` in charge, bumpless (it takes over from the present command)."""
        setter = getattr(loop, "set_controller", None)
        if callable(setter):  # the loop's own, when it has one
            setter(new)
            return
        new.limit(*loop.limits)
        policy = getattr(loop, "policy", None)
        if policy is not None:
            # a loop whose mode policy owns the controller: hand it over disengaged, the
            # policy engages it next cycle from the present command and error
            new.manual(policy.command)
            policy.controller = new
            policy.engaged = False
            loop.controller = new
            return
        # leave automatic with the old controller, enter it with the new one
        was = Mode(loop.mode)
        if was == Mode.AUTO:
            loop.set_mode(Mode.MANUAL)
        new.manual(loop.status.get("command_mm", 0.0) * 1e-3)
        loop.controller = new
        if was == Mode.AUTO:
            loop.set_mode(Mode.AUTO)

    @staticmethod
    def _set(loop: GuideLoop, setter: str, field: str, value: float) -> None:
        fn = getattr(loop, setter, None)
        if callable(fn):
            fn(value)
        else:
            setattr(loop.config, field, value)

    def _reading(self, loop: GuideLoop, name: str, signal: str, scale: float) -> float | None:
        try:
            latest = loop.link.latest(name)
        except GuidectlError:
            return None
        if latest is None:
            return None
        raw = latest.signals.get(signal)
        return None if raw is None else float(raw) * scale

    def _sample(self, loop: GuideLoop) -> dict[str, Any]:
        st = loop.status
        cfg = loop.config
        stroke = st.get("stroke_mm")
        if stroke is None:
            stroke = self._reading(loop, "SliderFeedback", "Stroke", 1e-3)
        speed = st.get("speed_m_s")
        if speed is None:
            speed = self._reading(loop, "WebState", "Speed", 1e-3)
        tension = st.get("tension_n")
        if tension is None:
            tension = self._reading(loop, "WebState", "Tension", 1.0)
        lo, hi = loop.limits
        flags = str(st.get("flags", ""))
        return {
            "seq": next(self._seq),
            "t": st.get("t", 0.0),
            "wall": time.time(),
            "mode": str(loop.mode),
            "y_mm": st.get("y_mm"),
            "error_mm": st.get("error_mm"),
            "true_error_mm": st.get("true_error_mm"),
            "command_mm": st.get("command_mm"),
            "stroke_mm": stroke,
            "edges_mm": [self._reading(loop, h, "Position", 1e-3) for h in HEADS],
            "speed_m_s": speed,
            "tension_n": tension,
            "limits_mm": [lo * 1e3, hi * 1e3],
            "flags": flags,
            "faults": [f for f in flags.split("|") if f and f != "ok"],
            "guide_point_mm": cfg.guide_point * 1e3,
            "deadband_mm": cfg.deadband * 1e3,
            "jog_mm_s": cfg.jog_speed * 1e3,
        }

    def run(self, duration: float) -> None:
        """Run the loop (in this thread) with the console's per-cycle hook."""
        try:
            self.loop.run(duration, on_cycle=self.on_cycle)
        finally:
            self.ended()

    def stop(self) -> None:
        """Ask the loop to end after its present cycle."""
        self.loop.stop()

    def summary(self, log_path: str | Path | None = None) -> dict[str, Any]:
        """The loop's run summary."""
        return self.loop.summary(log_path)


def _refusal(msg: Mapping[str, Any], status: int, reason: str) -> dict[str, Any]:
    """The reply to a command that was not applied (the HTTP status it gets)."""
    return {"k": "r", "id": msg.get("id"), "error": reason, "status": status}
