"""The guide loop: one fixed-rate cycle from the rig's sensors to the actuator command.

Each cycle (default 1 kHz) :meth:`GuideLoop.cycle`:

1. reads one :class:`~guidectl.port.RigInputs` snapshot through the rig port (the port
   has already checked every received frame's counter and plausibility);
2. watches the link (:class:`~guidectl.loop.monitors.LinkMonitor`): while it is lost,
   nothing is commanded and the port reconnects;
3. takes the web position at the guiding head(s) (:func:`~guidectl.loop.monitors.guide_sample`)
   and the error ``guide point - position``, with a dead band;
4. lets the fault monitors see the cycle (web lost, sensor stuck, saturated, actuator,
   rig fault), each emitting named events;
5. lets the mode/limit policy (:class:`~guidectl.loop.policy.ModePolicy`) turn the mode
   and the faults into one command: off, servo-centre, hold, manual jog or the
   controller, within the travel, critical-angle and rate limits, bumpless;
6. writes the command (and, through the port, the heartbeat) and one cycle-log row.

The run loop is the same for every :class:`~guidectl.loop.clock.Clock`: real time or
the virtual rig's lockstep.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from guidectl.design.controller import Controller
from guidectl.errors import ConfigError, GuidectlError, LinkError
from guidectl.link.base import RigLink
from guidectl.link.port import RESYNC_AFTER, LinkPort, Plausibility
from guidectl.loop.clock import RIG_CYCLE_US, Clock, SampleTriggeredClock
from guidectl.loop.config import (
    SOURCE_HEADS,
    ErrorStats,
    GuideSource,
    LoopConfig,
    LoopEvent,
    Mode,
    StaleAction,
)
from guidectl.loop.monitors import (
    ActuatorMonitor,
    FeedbackMonitor,
    GuideSample,
    LinkMonitor,
    RigMonitor,
    SaturationMonitor,
    StuckMonitor,
    WebMonitor,
    guide_sample,
)
from guidectl.loop.policy import AngleLimits, Faults, ModePolicy
from guidectl.loop.recorder import CycleLog, FrameRecorder, RowSink
from guidectl.loop.timing import LatencyHistogram, RealtimeClock
from guidectl.port import RigCommand, RigInputs, RigPort
from guidectl.protocol.messages import ActuatorMode
from guidectl.rig.profile import RigProfile

__all__ = [
    "LOG_COLUMNS",
    "ErrorStats",
    "GuideLoop",
    "GuideSource",
    "LoopConfig",
    "LoopEvent",
    "Mode",
    "StaleAction",
]

log = logging.getLogger(__name__)

LOG_COLUMNS = (
    "t_s",
    "mode",
    "y_m",
    "error_m",
    "command_m",
    "stroke_m",
    "roller_angle_rad",
    "speed_m_s",
    "tension_n",
    "sensor_stale_cycles",
    "lateness_us",
    "flags",
    "true_error_m",
)
"""Columns of the cycle log (``true_error_m``: virtual rig only, else empty)."""

_TRUTH_INDEX = {3: 1, 4: 2}  # head -> index in RigInputs.truth (heads 1, 3, 4)


class GuideLoop:
    """The guide loop against one rig port.

    Parameters
    ----------
    port : RigPort or RigLink
        The rig (a link is wrapped in a :class:`~guidectl.link.port.LinkPort`).
    profile : RigProfile
        The rig (travel, rate, kinematics, web for the angle limit).
    controller : Controller
        The compensator (see :meth:`guidectl.design.Design.controller`).
    config : LoopConfig
        Loop settings.
    clock : Clock
        Real time (default) or the virtual rig's lockstep.
    cycle_log : RowSink, optional
        Per-cycle rows: a :class:`~guidectl.loop.recorder.CycleLog` CSV, or any sink.
    frame_log : FrameRecorder, optional
        CAN traffic log (frames of every link the loop uses).
    link_factory : callable, optional
        Opens a new link; used to reconnect after ``link_lost`` (with a link only).
    """

    def __init__(
        self,
        port: RigPort | RigLink,
        profile: RigProfile,
        controller: Controller,
        config: LoopConfig | None = None,
        clock: Clock | None = None,
        cycle_log: RowSink | None = None,
        frame_log: FrameRecorder | None = None,
        link_factory: Callable[[], RigLink] | None = None,
    ) -> None:
        self.config = cfg = config or LoopConfig()
        self.profile = profile
        self.guide = profile.guide()
        self.controller = controller
        self._link_priority: int | None = None  # the link threads' SCHED_FIFO in a run
        self._link_rt_asked: int | None = None
        if isinstance(port, RigLink):
            port = LinkPort(
                port,
                Plausibility.for_profile(profile, RIG_CYCLE_US * 1e-6),
                link_factory,
                cfg.reconnect_backoff,
            )
        self.port: RigPort = port
        self._receiving = False  # the loop's thread receives the link's frames (run)
        self.clock: Clock = clock or RealtimeClock(cfg.rate_hz, rt_priority=cfg.rt_priority)
        self.cycle_log = cycle_log
        self.frame_log = frame_log
        if isinstance(port, LinkPort):
            if frame_log is not None:
                port.add_frame_tap(frame_log.record)
            self._follow_link(port.link)
            port.on_swap(self._follow_link)
        self.dt = 1.0 / cfg.rate_hz
        self.mode = cfg.mode
        self.events: list[LoopEvent] = []
        self.error_stats = ErrorStats()
        self.true_error_stats = ErrorStats()
        self.sensor_to_command = LatencyHistogram()
        self._requests: deque[tuple[str, Any]] = deque()
        self._loop_thread: int | None = None
        self._t = 0.0
        self._speed = profile.machine_speed
        self._tension = profile.machine_tension
        self._lost_wall = 0.0
        self._stop = threading.Event()
        self._shutdown_done = False
        self._last: dict[str, Any] = {}
        self._build_parts()

    def _follow_link(self, link: RigLink) -> None:
        """A clock that talks to the rig follows the port's link (also after a
        reconnect); while the loop receives in its own thread, a new link is taken
        over too, and the real-time clock pumps it while it waits."""
        if self._receiving:
            link.receive_in_caller(True)
        link.set_worker_priority(self._link_priority)
        if hasattr(self.clock, "link"):
            self.clock.link = link
        if isinstance(self.clock, RealtimeClock):
            self.clock.receiver = link.pump if link.caller_driven else None

    def _link_threads_rt(self, on: bool) -> None:
        """With the loop's thread in ``SCHED_FIFO`` at ``N`` (``--rt-priority N``), the
        link's own threads -- which carry its command out and its samples in -- run at
        ``N - 1`` (:meth:`RigLink.set_worker_priority
        <guidectl.link.base.RigLink.set_worker_priority>`); back to normal after the run."""
        rt = getattr(self.clock, "rt", None)
        active = on and rt is not None and rt.active
        self._link_priority = max(1, rt.priority - 1) if active and rt is not None else None
        if on:
            self._link_rt_asked = self._link_priority
        link = getattr(self.port, "link", None)
        if isinstance(link, RigLink):
            link.set_worker_priority(self._link_priority)

    def _receive_here(self, on: bool) -> None:
        """Take the link's receiving into the loop's thread for the run (``on``), or
        give it back (see ``LoopConfig.receive_in_loop``)."""
        want = self.config.receive_in_loop
        if want is None:
            want = isinstance(self.clock, SampleTriggeredClock)
        link = getattr(self.port, "link", None)
        if not want or not isinstance(link, RigLink) or on == self._receiving:
            return
        self._receiving = on
        link.receive_in_caller(on)
        self._follow_link(link)

    def _build_parts(self) -> None:
        cfg, p, emit = self.config, self.profile, self.event
        self.link_monitor = LinkMonitor(cfg.link_timeout, cfg.recover_cycles, emit)
        self.web_monitor = WebMonitor(cfg.recover_cycles, cfg.startup_timeout, emit)
        self.stuck_monitor = StuckMonitor(cfg.stuck_time, cfg.stuck_command_change, emit)
        self.saturation_monitor = SaturationMonitor(emit)
        self.actuator_monitor = ActuatorMonitor(
            p.servo_tau,
            p.servo_max_rate,
            cfg.actuator_fault_error,
            cfg.actuator_fault_time,
            cfg.actuator_retry,
            emit,
        )
        self.rig_monitor = RigMonitor(cfg.rig_retry, emit)
        self.feedback_monitor = FeedbackMonitor(
            window=round(1.0 / self.dt),
            tolerated=2 * RESYNC_AFTER,
            recover_cycles=round(0.2 / self.dt),
            emit=emit,
        )
        self.policy = ModePolicy(
            self.controller, AngleLimits(p, self.guide, cfg), cfg, p.servo_max_rate
        )
        self.policy.update_limits(self._speed, self._tension)

    # -- the link, for callers that send rig messages of their own (hil bench, plans) ---
    @property
    def link(self) -> RigLink:
        """The present link of a link-based port."""
        link = getattr(self.port, "link", None)
        if link is None:
            raise GuidectlError(f"{self.port.describe()} has no link")
        return link  # type: ignore[no-any-return]

    # -- runtime control (thread-safe: applied at the start of the next cycle) ----------
    def event(self, name: str, detail: str = "") -> None:
        """Record a named event (and log it)."""
        self.events.append(LoopEvent(self._t, name, detail))
        log.warning("%.3f s %s %s", self._t, name, detail)

    def _request(self, what: str, value: Any) -> None:
        if self._loop_thread is None or self._loop_thread == threading.get_ident():
            self._apply(what, value)
        else:
            self._requests.append((what, value))

    def set_mode(self, mode: Mode | str) -> None:
        """Change mode (bumpless: see :mod:`guidectl.loop.policy`)."""
        self._request("mode", Mode(mode))

    def set_controller(self, controller: Controller) -> None:
        """Put another controller in charge, bumpless (it takes over from the present
        command and error on the next cycle)."""
        self._request("controller", controller)

    def set_guide_point(self, metres: float) -> None:
        """Move the guide point (wanted web position at the guiding head), m."""
        self._request("guide_point", _finite("guide point", metres))

    def set_jog(self, metres_per_s: float) -> None:
        """Manual jog speed, m/s (0 holds)."""
        self._request("jog_speed", _finite("jog speed", metres_per_s))

    def set_deadband(self, metres: float) -> None:
        """Dead band of the guiding error, m (>= 0)."""
        if not (_finite("dead band", metres) >= 0):
            raise ConfigError(f"dead band must be >= 0 (got {metres!r})")
        self._request("deadband", float(metres))

    def _apply(self, what: str, value: Any) -> None:
        if what == "mode":
            if value != self.mode:
                self.event("mode", f"{self.mode} -> {value}")
                self.mode = value
        elif what == "controller":
            if value is not self.controller:
                value.limit(*self.limits)
                value.manual(self.policy.command)
                self.policy.controller = self.controller = value
                self.policy.engaged = False  # engages next cycle: automatic(command, error)
                self.event("controller", value.name)
        else:
            setattr(self.config, what, value)

    def stop(self) -> None:
        """Ask :meth:`run` to end after the current cycle."""
        self._stop.set()

    @property
    def limits(self) -> tuple[float, float]:
        """Present command limits (m): travel and critical angle."""
        return self.policy.limits.lo, self.policy.limits.hi

    # -- one cycle ------------------------------------------------------------------------
    def cycle(self, t: float, lateness_us: float = 0.0) -> None:
        """Run one loop cycle at loop time ``t`` (s)."""
        self._t = t
        while self._requests:
            self._apply(*self._requests.popleft())
        inputs = self.port.read()
        if self._watch_link(t, inputs):
            self._log_row(t, None, 0.0, None, lateness_us, "link_lost", 0, None)
            return
        self._web_state(inputs)
        stroke = inputs.slider.stroke
        stroke = self.policy.command if stroke is None else stroke
        g = guide_sample(inputs, SOURCE_HEADS[self.config.source], self._timeout_cycles)
        faults = self._watch_faults(t, g, stroke, inputs)
        y = None if faults.stuck else g.y
        error = 0.0 if y is None else self.config.guide_point - y
        e_ctrl = 0.0 if abs(error) <= self.config.deadband else error
        source = self.policy.choose(self.mode, faults)
        upstream = inputs.heads[0].position if inputs.heads[0].fresh else None
        command = self.policy.step(
            source,
            None if y is None else e_ctrl,
            g.fresh,
            stroke,
            faults,
            self._speed,
            self.dt,
            upstream,
        )
        self.actuator_monitor.expect(command.stroke, command.enable, stroke, self.dt)
        self.port.write(t, command)
        if g.fresh and g.t_rx:
            self.sensor_to_command.add(int((time.monotonic() - g.t_rx) * 1e9))
        true_error = self._record_error(y, error, inputs, faults)
        self._log_row(t, y, error, stroke, lateness_us, _flags(faults), g.age, true_error)

    @property
    def _timeout_cycles(self) -> int:
        return max(1, round(self.config.sensor_timeout * self.config.rate_hz))

    def _watch_link(self, t: float, inputs: RigInputs) -> bool:
        """Link monitor; ``True`` while the link is lost (nothing is commanded)."""
        was_lost = self.link_monitor.active
        if self.link_monitor.update(t, inputs):  # recovered: start from the slider
            stroke = inputs.slider.stroke
            self.policy.reset(self.policy.command if stroke is None else stroke)
            self.actuator_monitor.expected = self.policy.command
            getattr(self.port, "reset_backoff", lambda: None)()
        if not self.link_monitor.active:
            return False
        if not was_lost:
            self._lost_wall = time.monotonic()
            self.policy.engaged = False
            self.controller.manual(self.policy.command)
        silent = time.monotonic() - self._lost_wall > self.config.reconnect_after
        if not inputs.link_ok or silent:
            self.port.reconnect()
        return True

    def _web_state(self, inputs: RigInputs) -> None:
        web = inputs.web
        if web.fresh and web.speed is not None and web.tension is not None:
            self._speed, self._tension = web.speed, web.tension
            self.policy.update_limits(self._speed, self._tension)

    def _watch_faults(self, t: float, g: GuideSample, stroke: float, inputs: RigInputs) -> Faults:
        self.web_monitor.update(t, g)
        at_limit = self.actuator_monitor.at_limit
        self.stuck_monitor.update(t, g.y, self.policy.command, at_limit)
        stuck = self.stuck_monitor.active
        self.saturation_monitor.update(GuideSample(None, "stuck", g.age, False) if stuck else g)
        if self.rig_monitor.update(t, inputs.rig_state):
            self.policy.reset(stroke)
        rig_off = not self.rig_monitor.enable_now(t)
        off = self.mode == Mode.OFF or self.rig_monitor.active
        if self.actuator_monitor.update(t, stroke, inputs.slider.status, off):
            self.policy.reset(stroke)  # re-enable at the present stroke
        self.feedback_monitor.update(inputs)
        return Faults(
            web_lost=self.web_monitor.active,
            stuck=self.stuck_monitor.active,
            saturated=self.saturation_monitor.active,
            actuator=self.actuator_monitor.active,
            rig_fault=self.rig_monitor.active,
            rig_off=rig_off,
            at_limit=self.actuator_monitor.at_limit,
            implausible=self.feedback_monitor.active,
        )

    def _record_error(
        self, y: float | None, error: float, inputs: RigInputs, faults: Faults
    ) -> float | None:
        true_error = None
        if inputs.truth is not None:
            heads = SOURCE_HEADS[self.config.source]
            true_y = sum(inputs.truth[_TRUTH_INDEX[h]] for h in heads) / len(heads)
            true_error = self.config.guide_point - true_y
        if y is not None and not faults.web_lost:
            self.error_stats.add(error, self.dt)
            if true_error is not None:
                self.true_error_stats.add(true_error, self.dt)
        return true_error

    def _log_row(
        self,
        t: float,
        y: float | None,
        error: float,
        stroke: float | None,
        lateness_us: float,
        flags: str,
        stale: int,
        true_error: float | None,
    ) -> None:
        last = self._last
        last["t"], last["y"], last["error"], last["stroke"] = t, y, error, stroke
        last["flags"], last["true_error"] = flags, true_error
        if self.cycle_log is None:
            return
        theta = math.nan
        if stroke is not None:
            try:
                theta = float(self.guide.roller_angle(stroke))
            except GuidectlError:
                theta = math.nan
        self.cycle_log.append(
            (
                t,
                self.mode,
                math.nan if y is None else y,
                error,
                self.policy.command,
                math.nan if stroke is None else stroke,
                theta,
                self._speed,
                self._tension,
                stale,
                lateness_us,
                flags,
                math.nan if true_error is None else true_error,
            )
        )

    @property
    def status(self) -> dict[str, Any]:
        """The latest cycle in operator units (for the status line and the console)."""
        last = self._last
        y, te, stroke = last.get("y"), last.get("true_error"), last.get("stroke")
        return {
            "t": last.get("t", 0.0),
            "mode": str(self.mode),
            "source": str(self.policy.source),
            "y_mm": None if y is None else y * 1e3,
            "error_mm": last.get("error", 0.0) * 1e3,
            "true_error_mm": None if te is None else te * 1e3,
            "command_mm": self.policy.command * 1e3,
            "stroke_mm": None if stroke is None else stroke * 1e3,
            "speed_m_s": self._speed,
            "tension_n": self._tension,
            "guide_point_mm": self.config.guide_point * 1e3,
            "deadband_mm": self.config.deadband * 1e3,
            "limits_mm": [v * 1e3 for v in self.limits],
            "flags": last.get("flags", ""),
        }

    # -- running --------------------------------------------------------------------------
    def run(
        self,
        duration: float | None,
        status: Callable[[dict[str, Any]], None] | None = None,
        status_period: float = 0.5,
        on_cycle: Callable[[GuideLoop, float], None] | None = None,
    ) -> None:
        """Run for ``duration`` seconds of loop time (``None``: until :meth:`stop`).

        Shutdown (actuator stopped, logs flushed) always runs, even on an exception.
        """
        end = math.inf if duration is None else duration
        next_status = 0.0
        self._loop_thread = threading.get_ident()
        clock = self.clock
        try:
            self._receive_here(True)
            clock.start()
            self._link_threads_rt(True)
            lateness_ns = 0
            while not self._stop.is_set():
                t = clock.now_s()
                if t >= end - 1e-9:
                    break
                self._t = t  # events of on_cycle carry the cycle they take effect in
                if on_cycle is not None:
                    on_cycle(self, t)
                self.cycle(t, lateness_ns / 1000.0)
                if status is not None and t >= next_status:
                    status(self.status)
                    next_status = t + status_period
                try:
                    lateness_ns = clock.wait()
                except LinkError as exc:
                    self._step_failed(exc)
        finally:
            try:
                self.shutdown()
            finally:
                self._finish_clock()
                self._link_threads_rt(False)
                self._receive_here(False)

    def _finish_clock(self) -> None:
        """The clock's optional ``finish()`` (see :class:`~guidectl.loop.clock.Clock`):
        the real-time clocks give the loop thread its normal scheduling back."""
        finish = getattr(self.clock, "finish", None)
        if finish is not None:
            finish()

    def _step_failed(self, exc: BaseException) -> None:
        """Lockstep: the rig did not acknowledge a step -- the link is lost."""
        if not self.link_monitor.active:
            self._lost_wall = time.monotonic()
            self.link_monitor.lose(f"lockstep step not acknowledged ({type(exc).__name__})")
            self.policy.engaged = False
            self.controller.manual(self.policy.command)
        time.sleep(min(0.01, self.dt * 10))

    def shutdown(self) -> None:
        """Command the actuator off, let the rig act on it, close the logs (idempotent)."""
        if self._shutdown_done:
            return
        self._shutdown_done = True
        stop = RigCommand(self.policy.command, False, ActuatorMode.OFF)
        retry: RigCommand | None = stop
        try:
            self.port.write(self._t, stop)
            retry = None  # sent; close() need not send it again
            self.clock.settle()
        except GuidectlError as exc:
            log.warning("could not let the rig take the stop command: %s", exc)
        finally:
            self._finish_clock()
            try:
                self.port.close(retry)
            finally:
                if self.cycle_log is not None:
                    self.cycle_log.close()
                if self.frame_log is not None:
                    self.frame_log.close()

    def summary(self, log_path: str | Path | None = None) -> dict[str, Any]:
        """The JSON summary of ``guidectl run``."""
        loop = dict(self.clock.summary())
        if self._link_rt_asked is not None:
            loop["link_rt_priority"] = self._link_rt_asked
        loop["sensor_to_command_p50_us"] = self.sensor_to_command.percentile_us(50)
        loop["sensor_to_command_p99_us"] = self.sensor_to_command.percentile_us(99)
        true = self.true_error_stats
        return {
            "duration_s": self._t,
            "loop": loop,
            "error_mm": self.error_stats.to_dict_mm(),
            "true_error_mm": true.to_dict_mm() if true.n else None,
            "faults": [e.to_dict() for e in self.events if e.name != "mode"],
            "log": None if log_path is None else str(log_path),
            "log_rows": self.cycle_log.report() if isinstance(self.cycle_log, CycleLog) else None,
            "controller": self.controller.name,
            "limits_mm": [v * 1e3 for v in self.limits],
            "rejected_samples": dict(getattr(self.port, "rejected", {})),
            "implausible_web_state": getattr(self.port, "implausible_web_state", 0),
        }


def _finite(what: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(f"{what} must be a finite number (got {value!r})")
    return v


def _flags(f: Faults) -> str:
    if not (f.web_lost or f.saturated or f.actuator or f.rig_off or f.implausible):
        return ""
    names = (
        ("web_lost", f.web_lost),
        ("saturated", f.saturated),
        ("actuator_fault", f.actuator),
        ("rig_fault", f.rig_off),
        ("feedback_implausible", f.implausible),
    )
    return "|".join(n for n, on in names if on)
