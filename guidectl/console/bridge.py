"""The console's one adapter to the guide loop.

Everything the console knows about :class:`guidectl.loop.engine.GuideLoop` is in this
module; the HTTP server and the page only see :class:`ConsoleBridge`. The loop API used:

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

Threads: :meth:`ConsoleBridge.on_cycle` runs in the loop's thread, once per cycle. It
never blocks: commands arrive through a :class:`queue.SimpleQueue` (``get_nowait``, at
most :data:`COMMANDS_PER_CYCLE` a cycle), samples leave through a bounded
:class:`collections.deque` (the oldest is dropped), and readers copy the deque without a
lock (a copy that races an append is retried by the reader, never by the loop).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import enum
import itertools
import logging
import math
import queue
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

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
    "GatedCycleLog",
    "LoopSettings",
    "build_loop",
    "loop_config",
]

log = logging.getLogger(__name__)

MODES = tuple(m.value for m in Mode)
"""Mode names the console accepts (off, manual, servo-centre, auto)."""

COMMANDS_PER_CYCLE = 4
"""Most operator commands one cycle applies (a flood of requests waits, the cycle not)."""

HEADS = ("EdgeSensor1", "EdgeSensor2", "EdgeSensor3", "EdgeSensor4")
"""The four sensing heads: two at the entering span, two at the exiting span."""


class BadValueError(ConfigError):
    """A console request with a value the loop cannot take (the HTTP API's 422)."""


class Command(enum.StrEnum):
    """What a console request asks the loop to do."""

    MODE = "mode"
    GUIDE_POINT = "guide_point"
    JOG = "jog"
    DEADBAND = "deadband"
    CONTROLLER = "controller"
    RECORD = "record"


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


def _finite(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise BadValueError(f"{what} must be a number (got {value!r})")
    v = float(value)
    if not math.isfinite(v):
        raise BadValueError(f"{what} must be finite (got {value!r})")
    return v


@dataclasses.dataclass
class _Pending:
    command: Command
    value: Any
    future: concurrent.futures.Future[dict[str, Any]]


class ConsoleBridge:
    """Live samples out of, and operator commands into, a running :class:`GuideLoop`.

    Parameters
    ----------
    loop : GuideLoop
        The loop (not yet running); pass :meth:`on_cycle` to its ``run``.
    profile : RigProfile
        The rig (ranges of the settings).
    controllers : mapping of str to Controller
        The controllers the operator may choose from, by name.
    design : mapping
        Per controller name, its design's margins and compensator (shown on the page).
    cycle_log : GatedCycleLog, optional
        The loop's cycle log, for start/stop.
    sample_hz : float
        Live-sample rate (decimated from the loop rate).
    history_s : float
        Seconds of samples kept (the page's longest trace window).
    info : mapping
        Rig and link description (shown on the page).
    """

    def __init__(
        self,
        loop: GuideLoop,
        profile: RigProfile,
        controllers: Mapping[str, Controller],
        design: Mapping[str, Any] | None = None,
        cycle_log: GatedCycleLog | None = None,
        sample_hz: float = 20.0,
        history_s: float = 60.0,
        info: Mapping[str, Any] | None = None,
    ) -> None:
        if not (math.isfinite(sample_hz) and sample_hz > 0):
            raise ConfigError(f"sample_hz must be > 0 (got {sample_hz!r})")
        self.loop = loop
        self.profile = profile
        self.controllers = dict(controllers)
        self.design = dict(design or {})
        self.cycle_log = cycle_log
        self.info = dict(info or {})
        rate = float(loop.config.rate_hz)
        self.sample_hz = min(float(sample_hz), rate)
        self._every = max(1, round(rate / self.sample_hz))
        self.samples: deque[dict[str, Any]] = deque(maxlen=round(history_s * self.sample_hz) + 1)
        self._seq = itertools.count(1)
        self._cycles = 0
        self._commands: queue.SimpleQueue[_Pending] = queue.SimpleQueue()
        self._n_events = 0
        self.events: deque[dict[str, Any]] = deque(maxlen=500)
        self.latest: dict[str, Any] | None = None
        self.running = False
        self.finished = False
        self.controller_name = next(
            (n for n, c in self.controllers.items() if c is loop.controller), loop.controller.name
        )
        self.limits_ranges = {
            "guide_point_mm": profile.sensors_proportional_band / 2 * 1e3,
            "jog_mm_s": profile.servo_max_rate * 1e3,
            "deadband_mm": profile.sensors_proportional_band / 4 * 1e3,
        }

    # -- from the server's thread ------------------------------------------------------
    def validate(self, command: Command, value: Any) -> Any:
        """Check a request's value; return it in SI units or raise :class:`BadValueError`."""
        r = self.limits_ranges
        if command == Command.MODE:
            if value not in MODES:
                raise BadValueError(f"mode must be one of {', '.join(MODES)} (got {value!r})")
            return Mode(value)
        if command == Command.GUIDE_POINT:
            v = _finite(value, "guide point (mm)")
            if abs(v) > r["guide_point_mm"]:
                raise BadValueError(
                    f"guide point must lie within ±{r['guide_point_mm']:.4g} mm, the sensors' "
                    f"half proportional band (got {v:g} mm)"
                )
            return v * 1e-3
        if command == Command.JOG:
            v = _finite(value, "jog speed (mm/s)")
            if abs(v) > r["jog_mm_s"]:
                raise BadValueError(
                    f"jog speed must lie within ±{r['jog_mm_s']:.4g} mm/s, the servo's rate "
                    f"(got {v:g} mm/s)"
                )
            return v * 1e-3
        if command == Command.DEADBAND:
            v = _finite(value, "dead band (mm)")
            if not 0 <= v <= r["deadband_mm"]:
                raise BadValueError(
                    f"dead band must lie in [0, {r['deadband_mm']:.4g}] mm (got {v:g} mm)"
                )
            return v * 1e-3
        if command == Command.CONTROLLER:
            if value not in self.controllers:
                raise BadValueError(
                    f"controller must be one of {', '.join(self.controllers)} (got {value!r})"
                )
            return value
        if command == Command.RECORD:
            if not isinstance(value, bool):
                raise BadValueError(f"record must be true or false (got {value!r})")
            if self.cycle_log is None:
                raise BadValueError("this console runs without a cycle log")
            return value
        raise BadValueError(f"unknown command {command!r}")

    def guide_point_mm(self) -> float:
        """The loop's present guide point, mm."""
        return float(self.loop.config.guide_point) * 1e3

    def submit(self, command: Command, value: Any) -> concurrent.futures.Future[dict[str, Any]]:
        """Queue a validated command for the loop's thread; the future ends with the
        state after the loop applied it (or an exception)."""
        fut: concurrent.futures.Future[dict[str, Any]] = concurrent.futures.Future()
        if self.finished:
            fut.set_exception(GuidectlError("the guide loop has ended"))
            return fut
        self._commands.put(_Pending(command, self.validate(command, value), fut))
        return fut

    def history(self, since: int = 0) -> list[dict[str, Any]]:
        """Samples with ``seq > since`` (oldest first; their ``seq`` are consecutive)."""
        latest = self.latest
        if latest is None or latest["seq"] <= since:
            return []
        for _ in range(100):
            try:
                items = list(self.samples)
                break
            except RuntimeError:  # the loop appended during the copy
                time.sleep(0)
        else:  # pragma: no cover - a loop appending 100 times in a row
            return []
        if not items:
            return []
        n = items[-1]["seq"] - since
        return items[-n:] if 0 < n < len(items) else (items if n > 0 else [])

    def state(self) -> dict[str, Any]:
        """The latest sample plus settings, limits, faults and the design (JSON-able)."""
        latest = self.latest
        out: dict[str, Any] = dict(latest) if latest is not None else {"seq": 0}
        out.update(
            running=self.running,
            finished=self.finished,
            controller=self.controller_name,
            controllers=list(self.controllers),
            modes=list(MODES),
            design=self.design.get(self.controller_name, {}),
            ranges=self.limits_ranges,
            recording=None if self.cycle_log is None else self.cycle_log.recording,
            cycle_log=None if self.cycle_log is None else str(self.cycle_log.path),
            events=list(self.events),
            sample_hz=self.sample_hz,
            rig=self.info,
        )
        return out

    # -- in the loop's thread ----------------------------------------------------------
    def on_cycle(self, loop: GuideLoop, t: float) -> None:
        """Apply queued commands and take a sample every few cycles (never blocks)."""
        self.running = True
        done: list[_Pending] = []
        for _ in range(COMMANDS_PER_CYCLE):
            try:
                p = self._commands.get_nowait()
            except queue.Empty:
                break
            try:
                self._apply(loop, p.command, p.value)
            except Exception as exc:  # the request fails, the loop goes on
                log.warning("console command %s failed: %s", p.command, exc)
                p.future.set_exception(exc)
            else:
                done.append(p)
        if len(loop.events) != self._n_events:
            for ev in loop.events[self._n_events :]:
                self.events.append(ev.to_dict())
            self._n_events = len(loop.events)
        if done:
            self._cycles = 0  # sample now: the reply shows the change
            s = self._sample(loop)
            self.samples.append(s)
            self.latest = s
            for p in done:
                p.future.set_result(self.latest)
        self._cycles += 1
        if self._cycles >= self._every:
            self._cycles = 0
            s = self._sample(loop)
            self.samples.append(s)
            self.latest = s

    def ended(self) -> None:
        """Mark the loop as ended; pending requests fail."""
        self.running = False
        self.finished = True
        while True:
            try:
                p = self._commands.get_nowait()
            except queue.Empty:
                break
            p.future.set_exception(GuidectlError("the guide loop has ended"))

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
