"""The guide loop: one fixed-rate cycle from the rig's sensors to the actuator command.

Each cycle (default 1 kHz):

1. the latest edge-sensor, slider and web-state samples from the link, and how many
   cycles old each is (a sample is *fresh* when a new frame has arrived);
2. slider stroke -> roller angle through :class:`~guidectl.kinematics.DoubleSlider`;
3. the guiding error ``guide point - web position`` (edge 1, edge 2 or centre of the
   two exiting-span heads), with a dead band;
4. the mode: **off**, **manual** (jog at a set speed), **servo-centre** (drive to
   mid-stroke for threading) or **automatic** (the gain-scheduled compensator);
5. limits -- travel, rate, and the roller-angle limit of the slack-edge critical
   angle (Eq. 2.4.20) for the configured web -- with anti-windup on every limit;
6. faults, each a named event: ``web_lost`` (sensor stale beyond its timeout: hold or
   servo-centre), ``sensor_saturated`` (limited correction), ``actuator_fault``
   (slider not following: stop, retry later), ``link_lost`` (stop commanding,
   reconnect with back-off, resume only on fresh data), and their recoveries;
7. the ActuatorCommand, and one row in the cycle log.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from guidectl.design.controller import Controller
from guidectl.errors import ConfigError, GuidectlError, LinkError
from guidectl.link.base import RigLink
from guidectl.loop.clock import LockstepClock
from guidectl.loop.recorder import CycleLog, FrameRecorder
from guidectl.loop.timing import LatencyHistogram, RealtimeClock
from guidectl.protocol.messages import ActuatorCommand, ActuatorMode, EdgeStatus, SliderStatus
from guidectl.rig.profile import RigProfile
from guidectl.web import static

__all__ = ["ErrorStats", "GuideLoop", "GuideSource", "LoopConfig", "LoopEvent", "Mode"]

log = logging.getLogger(__name__)

_STOP_MARGIN = 1e-4
"""How far (m) a command may lead the slider into an end stop; a larger gap counts as
the stop holding the slider back (anti-windup tracks the stroke then)."""

UM = 1e-6


class Mode(enum.StrEnum):
    """Operating modes, as commercial guide controllers have them."""

    OFF = "off"
    MANUAL = "manual"
    SERVO_CENTRE = "servo-centre"
    AUTO = "auto"


class GuideSource(enum.StrEnum):
    """Which exiting-span sensing head(s) the automatic mode guides on."""

    EDGE1 = "edge1"
    EDGE2 = "edge2"
    CENTRE = "centre"


SOURCE_MESSAGES = {
    GuideSource.EDGE1: ("EdgeSensor3",),
    GuideSource.EDGE2: ("EdgeSensor4",),
    GuideSource.CENTRE: ("EdgeSensor3", "EdgeSensor4"),
}


@dataclass
class LoopConfig:
    """Settings of the guide loop (SI units).

    Attributes
    ----------
    rate_hz : float
        Loop rate.
    mode : Mode
        Initial mode.
    source : GuideSource
        Guiding sensor(s).
    guide_point : float
        Wanted web position at the sensor, m.
    deadband : float
        Errors smaller than this are treated as zero, m.
    jog_speed : float
        Manual jog speed, m/s (sign = direction; 0 holds).
    sensor_timeout : float
        A guiding sensor with no new sample for this long is stale (``web_lost``), s.
    stale_action : {"hold", "centre"}
        What ``web_lost`` does with the guide.
    recover_cycles : int
        Fresh valid samples needed to leave ``web_lost`` / ``link_lost``.
    saturated_rate_fraction : float
        While the guiding sensor is saturated the command slews at most this fraction
        of the servo's rate (limited correction).
    actuator_fault_error : float
        Slider-versus-expected discrepancy that counts as not following, m.
    actuator_fault_time : float
        ... for this long, s.
    actuator_retry : float
        After an actuator fault, re-enable after this long, s.
    link_timeout : float
        No frame at all for this long is ``link_lost``, s.
    reconnect_backoff : (float, float)
        First and maximum reconnect delay, s (doubling).
    reconnect_after : float
        A link that is open but silent is re-opened after this long (wall time), s; a
        failed link at once.
    angle_limit : bool
        Apply the slack-edge critical-angle limit (Eq. 2.4.20).
    angle_margin : float
        Fraction of the critical angle allowed (default 0.9).
    startup_timeout : float
        Time allowed for the first guiding sample before ``web_lost``, s.
    stuck_time, stuck_command_change : float
        A guiding reading that stays bit-identical for ``stuck_time`` s while the command
        moves by more than ``stuck_command_change`` m is ``sensor_stuck`` (the web must
        respond to the guide; a frozen head does not).
    """

    rate_hz: float = 1000.0
    mode: Mode = Mode.AUTO
    source: GuideSource = GuideSource.EDGE1
    guide_point: float = 0.0
    deadband: float = 0.0
    jog_speed: float = 0.0
    sensor_timeout: float = 0.02
    stale_action: str = "hold"
    recover_cycles: int = 10
    saturated_rate_fraction: float = 0.25
    actuator_fault_error: float = 1.0e-3
    actuator_fault_time: float = 0.2
    actuator_retry: float = 2.0
    link_timeout: float = 0.1
    reconnect_backoff: tuple[float, float] = (0.1, 2.0)
    reconnect_after: float = 1.0
    angle_limit: bool = True
    angle_margin: float = 0.9
    startup_timeout: float = 1.0
    stuck_time: float = 0.3
    stuck_command_change: float = 0.2e-3

    def __post_init__(self) -> None:
        self.mode = Mode(self.mode)
        self.source = GuideSource(self.source)
        if self.stale_action not in ("hold", "centre"):
            raise ConfigError(
                f"stale_action must be 'hold' or 'centre' (got {self.stale_action!r})"
            )
        for name in ("rate_hz", "sensor_timeout", "link_timeout", "actuator_fault_time"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a finite number > 0 (got {v!r})")
        if not (0 < self.angle_margin <= 1):
            raise ConfigError(f"angle_margin must lie in (0, 1] (got {self.angle_margin!r})")
        if self.deadband < 0:
            raise ConfigError(f"deadband must be >= 0 (got {self.deadband!r})")


@dataclass(frozen=True)
class LoopEvent:
    """A named event of the loop (fault, recovery, mode change)."""

    t: float
    name: str
    detail: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"t": round(self.t, 6), "name": self.name, "detail": self.detail}


class ErrorStats:
    """Running statistics of the guiding error (constant memory)."""

    def __init__(self) -> None:
        self.n = 0
        self.sum_sq = 0.0
        self.iae = 0.0
        self.max_abs = 0.0
        self._hist = LatencyHistogram(max_us=200_000)  # |e| in µm bins ("ns" = nm)

    def add(self, e: float, dt: float) -> None:
        a = abs(e)
        self.n += 1
        self.sum_sq += e * e
        self.iae += a * dt
        if a > self.max_abs:
            self.max_abs = a
        self._hist.add(int(a * 1e9))  # 1 nm resolution, 1 µm bins

    def to_dict_mm(self) -> dict[str, float]:
        """``error_mm`` of the run summary."""
        rms = math.sqrt(self.sum_sq / self.n) if self.n else 0.0
        return {
            "rms": rms * 1e3,
            "p99": self._hist.percentile_us(99) * 1e-3,
            "max": self.max_abs * 1e3,
            "iae": self.iae * 1e3,
            "samples": self.n,
        }


@dataclass
class _Sample:
    value: float | None
    status: str
    fresh: bool
    stale_cycles: int


@dataclass
class _State:
    fault_web_lost: bool = False
    fault_saturated: bool = False
    fault_actuator: bool = False
    fault_link: bool = False
    actuator_fault_since: float | None = None
    actuator_stopped_at: float | None = None
    recover_count: int = 0
    expected_stroke: float = 0.0
    command: float = 0.0
    last_rx: dict[str, float] = field(default_factory=dict)
    stale: dict[str, int] = field(default_factory=dict)
    link_last_fresh: float = 0.0
    seen_web: bool = False
    fault_stuck: bool = False
    stuck_value: float | None = None
    stuck_since: float = 0.0
    stuck_command: float = 0.0
    at_limit: bool = False
    last_error: float | None = None  # the controller's input (deadband applied), last fresh
    # sample; given to the controller on a return to automatic, so there is no kick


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
)


class GuideLoop:
    """The real-time guide loop against one rig link.

    Parameters
    ----------
    link : RigLink
        An open link to the rig.
    profile : RigProfile
        The rig (travel, rate, kinematics, web for the angle limit).
    controller : Controller
        The compensator (see :meth:`guidectl.design.Design.controller`).
    config : LoopConfig
        Loop settings.
    clock : RealtimeClock or LockstepClock
        Real time, or the virtual rig's lockstep.
    cycle_log : CycleLog, optional
        Per-cycle CSV.
    frame_log : FrameRecorder, optional
        CAN traffic log (frames of every link the loop uses).
    link_factory : callable, optional
        Opens a new link; used to reconnect after ``link_lost``.
    """

    def __init__(
        self,
        link: RigLink,
        profile: RigProfile,
        controller: Controller,
        config: LoopConfig | None = None,
        clock: RealtimeClock | LockstepClock | None = None,
        cycle_log: CycleLog | None = None,
        frame_log: FrameRecorder | None = None,
        link_factory: Callable[[], RigLink] | None = None,
    ) -> None:
        self.config = config or LoopConfig()
        self.profile = profile
        self.guide = profile.guide()
        self.controller = controller
        self.clock = clock or RealtimeClock(self.config.rate_hz)
        self.cycle_log = cycle_log
        self.frame_log = frame_log
        self.link_factory = link_factory
        self.dt = 1.0 / self.config.rate_hz
        self.mode = self.config.mode
        self.events: list[LoopEvent] = []
        self.error_stats = ErrorStats()
        self._st = _State()
        self._t = 0.0
        self._speed = profile.machine_speed
        self._tension = profile.machine_tension
        self._servo_tau = 1.0 / (2 * math.pi * profile.servo_corner_frequency)
        self._travel = profile.guide_max_stroke
        self._limits = (-self._travel, self._travel)
        self._limit_tension = math.nan
        self._reconnect: threading.Thread | None = None
        self._new_link: RigLink | None = None
        self._backoff = self.config.reconnect_backoff[0]
        self._next_reconnect = 0.0
        self._lost_wall = 0.0
        self._stop = threading.Event()
        self._shutdown_done = False
        self.link = link
        self._attach(link)
        self._update_limits()
        self.status: dict[str, Any] = {}
        self.implausible_web_state = 0
        self.rejected_samples: Counter[str] = Counter()
        self._accepted: dict[str, tuple[int, float, str]] = {}
        self._last_counter: dict[str, int] = {}
        self._refusals: dict[str, int] = {}
        # plausible motion per rig cycle: the web cannot move faster than the guide can
        # steer it (V times the largest roller angle) plus sensor noise; the slider not
        # faster than its servo
        cyc = 1e-3
        max_angle = float(self.guide.roller_angle(profile.guide_max_stroke))
        self._edge_jump = profile.machine_max_speed * max_angle * cyc + (
            6 * profile.sensors_noise + 10e-6
        )
        self._slider_jump = 3 * profile.servo_max_rate * cyc + 5e-6

    # -- plumbing -------------------------------------------------------------------------
    def _attach(self, link: RigLink) -> None:
        self.link = link
        if isinstance(self.clock, LockstepClock):
            self.clock.link = link
        if self.frame_log is not None:
            link.add_frame_tap(self.frame_log.record)
        self._st.last_rx.clear()
        self._st.stale.clear()

    def event(self, name: str, detail: str = "") -> None:
        """Record a named event (and log it)."""
        ev = LoopEvent(self._t, name, detail)
        self.events.append(ev)
        log.warning("%.3f s %s %s", self._t, name, detail)

    def set_mode(self, mode: Mode | str) -> None:
        """Change mode; going to automatic is bumpless from the present command."""
        mode = Mode(mode)
        if mode == self.mode:
            return
        self.event("mode", f"{self.mode} -> {mode}")
        if mode == Mode.AUTO:
            self.controller.automatic(command=self._st.command, error=self._st.last_error)
        else:
            self.controller.manual(self._st.command)
        self.mode = mode

    def stop(self) -> None:
        """Ask :meth:`run` to end after the current cycle."""
        self._stop.set()

    # -- limits ---------------------------------------------------------------------------
    def _update_limits(self) -> None:
        """Travel limits intersected with the slack-edge critical roller angle."""
        lo, hi = -self._travel, self._travel
        if self.config.angle_limit and self._tension > 0:
            span = self.profile.entering_span(speed=self._speed, tension=self._tension)
            w_over_l = self.profile.web_width / self.profile.spans_entering
            theta_cr = float(static.critical_angle(span.KeL, w_over_l, span.shear_parameter))
            theta = self.config.angle_margin * theta_cr
            # the mechanism's own reach bounds the angle too (asymmetric double slider)
            th_hi = min(theta, float(self.guide.roller_angle(self._travel)))
            th_lo = min(theta, -float(self.guide.roller_angle(-self._travel)))
            lo = max(lo, float(self.guide.stroke(-th_lo)))
            hi = min(hi, float(self.guide.stroke(th_hi)))
        self._limits = (lo, hi)
        self._limit_tension = self._tension
        self.controller.limit(lo, hi)

    @property
    def limits(self) -> tuple[float, float]:
        """Present command limits (m): travel and critical angle."""
        return self._limits

    # -- samples --------------------------------------------------------------------------
    def _sample(self, name: str, signal: str, max_jump: float | None = None) -> _Sample:
        """The latest ``signal`` of ``name`` (m) with its freshness.

        With ``max_jump`` (m per rig cycle) a fresh sample is also checked for
        plausibility: its rolling counter must have advanced by 1..4 and its value may
        not jump further than physically possible; an implausible sample (a corrupted
        frame that still decodes) is refused and counted in :attr:`rejected_samples`,
        and the previous value is kept. After 5 refusals in a row the link is believed
        (re-synchronisation after a genuine jump, e.g. a rig restart).
        """
        latest = self.link.latest(name)
        st = self._st
        if latest is None:
            st.stale[name] = st.stale.get(name, 10**9) + 1
            return _Sample(None, "missing", False, st.stale[name])
        fresh = latest.t_rx != st.last_rx.get(name)
        st.last_rx[name] = latest.t_rx
        raw = latest.signals.get(signal)
        value = None if raw is None else float(raw) * UM
        status = str(latest.signals.get("Status", "valid"))
        if fresh and max_jump is not None and value is not None:
            value, status, fresh = self._plausible(name, latest.signals, value, status, max_jump)
        st.stale[name] = 0 if fresh else st.stale.get(name, 0) + 1
        if not fresh and name in self._accepted:
            value, status = self._accepted[name][1], self._accepted[name][2]
        return _Sample(value, status, fresh, st.stale[name])

    def _plausible(
        self, name: str, signals: Any, value: float, status: str, max_jump: float
    ) -> tuple[float, str, bool]:
        counter = int(signals.get("Counter", 0))
        prev = self._accepted.get(name)
        last_counter = self._last_counter.get(name)
        self._last_counter[name] = counter
        if prev is None:
            self._accepted[name] = (counter, value, status)
            return value, status, True
        step = (counter - last_counter) % 16 if last_counter is not None else 1
        reason = None
        if not 1 <= step <= 4:
            reason = "counter"
        elif abs(value - prev[1]) > max_jump * ((counter - prev[0]) % 16 or 16):
            reason = "jump"
        if reason is None or self._refusals.get(name, 0) >= 5:
            self._refusals[name] = 0
            self._accepted[name] = (counter, value, status)
            return value, status, True
        self._refusals[name] = self._refusals.get(name, 0) + 1
        self.rejected_samples[f"{name}:{reason}"] += 1
        return prev[1], prev[2], False

    def _guiding_position(self) -> tuple[float | None, str, int]:
        """Web position at the guiding head(s), worst status, stale cycles."""
        samples = [
            self._sample(n, "Position", self._edge_jump)
            for n in SOURCE_MESSAGES[self.config.source]
        ]
        timeout = max(1, round(self.config.sensor_timeout * self.config.rate_hz))
        usable = [
            s
            for s in samples
            if s.value is not None
            and s.stale_cycles <= timeout
            and s.status in (EdgeStatus.VALID, EdgeStatus.SATURATED)
        ]
        stale = min(s.stale_cycles for s in samples)
        if not usable:
            bad = [s.status for s in samples if s.status not in ("valid", "saturated")]
            return None, (bad[0] if bad else "stale"), stale
        status = "saturated" if any(s.status == "saturated" for s in usable) else "valid"
        return sum(s.value for s in usable) / len(usable), status, stale  # type: ignore[misc]

    # -- one cycle ------------------------------------------------------------------------
    def cycle(self, t: float, lateness_us: float = 0.0) -> None:
        """Run one loop cycle at loop time ``t`` (s)."""
        self._t = t
        cfg, st = self.config, self._st
        dt = self.dt
        self._check_link(t)
        if st.fault_link:
            self._log_row(t, None, 0.0, None, lateness_us, "link_lost")
            return
        web = self.link.latest("WebState")
        if web is not None and web.t_rx != st.last_rx.get("WebState"):
            st.last_rx["WebState"] = web.t_rx
            speed = float(web.signals["Speed"]) * 1e-3
            tension = float(web.signals["Tension"])
            p = self.profile
            # plausibility: a frame can be in the DBC's range and still be nonsense
            if 0 < speed <= 1.25 * p.machine_max_speed and (
                0.1 * p.machine_tension <= tension <= 10 * p.machine_tension
            ):
                self._speed, self._tension = speed, tension
                if abs(self._tension - self._limit_tension) > 0.01 * self._limit_tension:
                    self._update_limits()
            else:
                self.implausible_web_state += 1
        slider = self._sample("SliderFeedback", "Stroke", self._slider_jump)
        stroke = slider.value if slider.value is not None else st.command
        y, status, stale = self._guiding_position()

        # -- web lost / recovered (not before the first sample: start-up is not a fault)
        if y is not None:
            st.seen_web = True
        if y is None and not st.seen_web and t < cfg.startup_timeout:
            pass
        elif y is None or status in ("no_web", "fault"):
            if not st.fault_web_lost:
                st.fault_web_lost = True
                st.recover_count = 0
                self.event("web_lost", f"guiding sensor {status}, {stale} cycles old")
                self.controller.manual(st.command)
        elif st.fault_web_lost:
            st.recover_count += 1
            if st.recover_count >= cfg.recover_cycles:
                st.fault_web_lost = False
                self.event("web_recovered")
                if self.mode == Mode.AUTO:
                    self.controller.automatic(command=st.command, error=cfg.guide_point - y)
        # -- stuck sensor: the reading does not move although the guide does
        self._check_stuck(t, y)
        if st.fault_stuck:
            y, status = None, "stuck"
        # -- saturated sensor
        sat = y is not None and status == "saturated"
        if sat != st.fault_saturated:
            st.fault_saturated = sat
            self.event("sensor_saturated" if sat else "sensor_unsaturated")

        # -- actuator fault (slider not following the expected servo response)
        self._check_actuator(t, stroke, slider)

        # -- mode logic
        error = 0.0 if y is None else cfg.guide_point - y
        e_ctrl = 0.0 if abs(error) <= cfg.deadband else error
        if y is not None:
            st.last_error = e_ctrl
        enable = True
        mode = ActuatorMode.POSITION
        cmd = st.command
        if st.fault_actuator or self.mode == Mode.OFF:
            enable, mode, cmd = False, ActuatorMode.OFF, stroke
            self.controller.manual(stroke)
        elif self.mode == Mode.SERVO_CENTRE or (st.fault_web_lost and cfg.stale_action == "centre"):
            cmd = 0.0
            self.controller.manual(cmd)
        elif st.fault_web_lost or st.fault_stuck:  # hold
            cmd = st.command
            self.controller.manual(cmd)
        elif self.mode == Mode.MANUAL:
            cmd = st.command + cfg.jog_speed * dt
            self.controller.manual(cmd)
        elif stale > 0:
            # no new sample this cycle: hold the command rather than integrate an old error
            cmd = st.command
        else:
            cmd = self.controller.update(e_ctrl, self._speed, dt)
        # -- limits: travel + critical angle, then rate (limited when saturated)
        lo, hi = self._limits
        cmd = min(max(cmd, lo), hi)
        if st.at_limit:
            # at an end stop, command no further into it than the slider is: a command
            # left far beyond the stop would throw the slider there once it comes free
            cmd = max(cmd, stroke - _STOP_MARGIN) if stroke < 0 else min(cmd, stroke + _STOP_MARGIN)
        rate = self.profile.servo_max_rate * (cfg.saturated_rate_fraction if sat else 1.0)
        step = rate * dt
        cmd = min(max(cmd, st.command - step), st.command + step)
        if self.mode == Mode.AUTO and enable and not (st.fault_web_lost or st.fault_stuck):
            # anti-windup on every limit (travel, angle, rate, and the slider's end stop)
            self.controller.track(
                stroke if st.at_limit and abs(cmd - stroke) > _STOP_MARGIN else cmd
            )
        st.command = cmd
        # expected servo response (for the actuator-fault detector)
        if enable:
            target = st.expected_stroke + (cmd - st.expected_stroke) * (
                1 - math.exp(-dt / self._servo_tau)
            )
            max_step = self.profile.servo_max_rate * dt
            st.expected_stroke = min(
                max(target, st.expected_stroke - max_step), st.expected_stroke + max_step
            )
        else:
            st.expected_stroke = stroke
        self.link.send("ActuatorCommand", ActuatorCommand(cmd, 0.0, enable=enable, mode=mode))
        if y is not None and not st.fault_web_lost:
            self.error_stats.add(error, dt)
        flags = "|".join(
            n
            for n, f in (
                ("web_lost", st.fault_web_lost),
                ("saturated", st.fault_saturated),
                ("actuator_fault", st.fault_actuator),
            )
            if f
        )
        self._log_row(t, y, error, stroke, lateness_us, flags, stale)

    def _check_stuck(self, t: float, y: float | None) -> None:
        cfg, st = self.config, self._st
        if y is None:
            st.stuck_value = None
            return
        if st.stuck_value is None or y != st.stuck_value:
            if st.fault_stuck:
                st.fault_stuck = False
                self.event("sensor_unstuck", "guiding reading moves again")
                if self.mode == Mode.AUTO:
                    self.controller.automatic(command=st.command, error=cfg.guide_point - y)
            st.stuck_value, st.stuck_since, st.stuck_command = y, t, st.command
            return
        if st.at_limit:
            # the guide is held by its end stop: a still reading is expected, not a fault
            st.stuck_since, st.stuck_command = t, st.command
            return
        if (
            not st.fault_stuck
            and t - st.stuck_since >= cfg.stuck_time
            and abs(st.command - st.stuck_command) > cfg.stuck_command_change
        ):
            st.fault_stuck = True
            self.event(
                "sensor_stuck",
                f"reading frozen at {y * 1e3:.3f} mm for {t - st.stuck_since:.2f} s while the "
                f"command moved {abs(st.command - st.stuck_command) * 1e3:.2f} mm",
            )
            self.controller.manual(st.command)

    def _check_actuator(self, t: float, stroke: float, slider: _Sample) -> None:
        cfg, st = self.config, self._st
        at_limit = slider.status in (SliderStatus.LEFT_LIMIT, SliderStatus.RIGHT_LIMIT)
        if at_limit != st.at_limit:
            st.at_limit = at_limit
            self.event(
                "actuator_limit" if at_limit else "actuator_off_limit",
                f"slider {slider.status} at {stroke * 1e3:.3f} mm",
            )
        if at_limit and not st.fault_actuator:
            # an end stop is not a fault: hold the expectation at the slider, and let the
            # controller's anti-windup see the stroke actually reached
            st.expected_stroke = stroke
            st.actuator_fault_since = None
            return
        if st.fault_actuator:
            if (
                st.actuator_stopped_at is not None
                and t - st.actuator_stopped_at >= cfg.actuator_retry
            ):
                st.fault_actuator = False
                st.actuator_fault_since = None
                st.command = st.expected_stroke = stroke
                self.event("actuator_retry", "re-enabling the servo at the present stroke")
                if self.mode == Mode.AUTO:
                    self.controller.automatic(command=stroke, error=st.last_error)
            return
        following = abs(stroke - st.expected_stroke) <= cfg.actuator_fault_error
        if slider.status == SliderStatus.FAULT:
            following = False
        if following or self.mode == Mode.OFF:
            st.actuator_fault_since = None
            return
        if st.actuator_fault_since is None:
            st.actuator_fault_since = t
        elif t - st.actuator_fault_since >= cfg.actuator_fault_time:
            st.fault_actuator = True
            st.actuator_stopped_at = t
            self.event(
                "actuator_fault",
                f"slider at {stroke * 1e3:.3f} mm, expected {st.expected_stroke * 1e3:.3f} mm",
            )

    def _check_link(self, t: float) -> None:
        st, cfg = self._st, self.config
        if self._new_link is not None:  # a reconnect finished
            old, self.link = self.link, self._new_link
            self._new_link = None
            try:
                old.shutdown()
            except GuidectlError as exc:
                log.debug("old link shutdown: %s", exc)
            self._attach(self.link)
            self.event("link_reconnected", self.link.describe())
        failed = self.link.closed or self.link.stats.link_error is not None
        fresh = False
        latest = None if failed else self.link.latest("SliderFeedback")
        if latest is not None and latest.t_rx != st.last_rx.get("_link"):
            st.last_rx["_link"] = latest.t_rx
            fresh = True
        if fresh:
            st.link_last_fresh = t
        lost = (
            failed
            or (st.link_last_fresh and t - st.link_last_fresh > cfg.link_timeout)
            or (not st.link_last_fresh and t > max(1.0, cfg.link_timeout))
        )
        if not st.fault_link and lost:
            self._lost_wall = time.monotonic()
            st.fault_link = True
            st.recover_count = 0
            self._backoff = cfg.reconnect_backoff[0]
            self._next_reconnect = time.monotonic()
            self.event("link_lost", "link failed" if failed else "no frames")
            self.controller.manual(st.command)
        elif st.fault_link:
            if fresh and not failed:
                st.recover_count += 1
                if st.recover_count >= cfg.recover_cycles:
                    st.fault_link = False
                    fb = self.link.latest("SliderFeedback")
                    stroke = float(fb.signals["Stroke"]) * UM if fb else st.command
                    st.command = st.expected_stroke = stroke
                    self.event("link_recovered", "fresh data")
                    if self.mode == Mode.AUTO:
                        self.controller.automatic(command=stroke, error=st.last_error)
            elif (failed or time.monotonic() - self._lost_wall > cfg.reconnect_after) and (
                self.link_factory is not None
                and time.monotonic() >= self._next_reconnect
                and (self._reconnect is None or not self._reconnect.is_alive())
            ):
                # back-off in wall time: a silent rig in lockstep advances no loop time
                self._next_reconnect = time.monotonic() + self._backoff
                self._backoff = min(2 * self._backoff, cfg.reconnect_backoff[1])
                old = self.link
                self._reconnect = threading.Thread(
                    target=self._reconnect_worker,
                    args=(old,),
                    name="guidectl-reconnect",
                    daemon=True,
                )
                self._reconnect.start()

    def _step_failed(self, t: float, exc: BaseException) -> None:
        """Lockstep: the rig did not acknowledge a step -- the link is lost."""
        st = self._st
        if not st.fault_link:
            self._lost_wall = time.monotonic()
            st.fault_link = True
            st.recover_count = 0
            self._backoff = self.config.reconnect_backoff[0]
            self._next_reconnect = time.monotonic()
            self.event("link_lost", f"lockstep step not acknowledged ({type(exc).__name__})")
            self.controller.manual(st.command)
        time.sleep(min(0.01, self.dt * 10))

    def _reconnect_worker(self, old: RigLink) -> None:
        assert self.link_factory is not None
        # release the device first: a pty/serial adapter has one owner (an slcan adapter
        # would be closed by the old link's shutdown after the new one opened it)
        with contextlib.suppress(GuidectlError):
            old.shutdown()
        try:
            link = self.link_factory()
        except (GuidectlError, OSError) as exc:
            log.info("reconnect failed: %s", exc)
            return
        self._new_link = link

    def _log_row(
        self,
        t: float,
        y: float | None,
        error: float,
        stroke: float | None,
        lateness_us: float,
        flags: str,
        stale: int = 0,
    ) -> None:
        theta = math.nan
        if stroke is not None:
            try:
                theta = float(self.guide.roller_angle(stroke))
            except GuidectlError:
                theta = math.nan
        self.status = {
            "t": t,
            "mode": str(self.mode),
            "y_mm": None if y is None else y * 1e3,
            "error_mm": error * 1e3,
            "command_mm": self._st.command * 1e3,
            "flags": flags,
        }
        if self.cycle_log is not None:
            self.cycle_log.append(
                (
                    t,
                    self.mode,
                    math.nan if y is None else y,
                    error,
                    self._st.command,
                    math.nan if stroke is None else stroke,
                    theta,
                    self._speed,
                    self._tension,
                    stale,
                    lateness_us,
                    flags,
                )
            )

    # -- running --------------------------------------------------------------------------
    def run(
        self,
        duration: float,
        status: Callable[[dict[str, Any]], None] | None = None,
        status_period: float = 0.5,
        on_cycle: Callable[[GuideLoop, float], None] | None = None,
    ) -> None:
        """Run for ``duration`` seconds of loop time (or until :meth:`stop`).

        Shutdown (actuator stopped, logs flushed) always runs, even on an exception.
        """
        next_status = 0.0
        try:
            if isinstance(self.clock, RealtimeClock):
                self.clock.start()
                t0 = time.monotonic()
                lateness = 0.0
                while not self._stop.is_set():
                    t = time.monotonic() - t0
                    if t >= duration:
                        break
                    if on_cycle is not None:
                        on_cycle(self, t)
                    self.cycle(t, lateness)
                    if status is not None and t >= next_status:
                        status(self.status)
                        next_status = t + status_period
                    lateness = self.clock.wait() / 1000.0
            else:
                n = round(duration * self.config.rate_hz)
                cycle_us = round(1e6 / self.config.rate_hz)
                for k in range(n):
                    if self._stop.is_set():
                        break
                    t = k * self.dt
                    if on_cycle is not None:
                        on_cycle(self, t)
                    self.cycle(t)
                    if status is not None and t >= next_status:
                        status(self.status)
                        next_status = t + status_period
                    try:
                        self.clock.step(cycle_us)
                    except LinkError as exc:
                        self._step_failed(t, exc)
        finally:
            self.shutdown()

    def shutdown(self) -> None:
        """Command the actuator to stop and close the logs (idempotent)."""
        if self._shutdown_done:
            return
        self._shutdown_done = True
        try:
            if not self.link.closed:
                self.link.send(
                    "ActuatorCommand",
                    ActuatorCommand(self._st.command, 0.0, enable=False, mode=ActuatorMode.OFF),
                )
                self.link.flush(0.5)
                if isinstance(self.clock, LockstepClock):
                    with contextlib.suppress(GuidectlError):
                        self.clock.step(round(1e6 / self.config.rate_hz))
        except GuidectlError as exc:
            log.warning("could not send the stop command: %s", exc)
        finally:
            if self.cycle_log is not None:
                self.cycle_log.close()
            if self.frame_log is not None:
                self.frame_log.close()
            if self._new_link is not None:
                self._new_link.shutdown()

    def summary(self, log_path: str | Path | None = None) -> dict[str, Any]:
        """The JSON summary of ``guidectl run``."""
        loop: dict[str, Any]
        if isinstance(self.clock, RealtimeClock):
            loop = dict(self.clock.stats().to_dict())
        else:
            loop = {
                "rate_hz": self.config.rate_hz,
                "cycles": self.clock.steps,
                "p50_us": 0.0,
                "p99_us": 0.0,
                "max_us": 0.0,
                "overruns": 0,
                "clock": "lockstep",
            }
        return {
            "duration_s": self._t,
            "loop": loop,
            "error_mm": self.error_stats.to_dict_mm(),
            "faults": [e.to_dict() for e in self.events if e.name != "mode"],
            "log": None if log_path is None else str(log_path),
            "controller": self.controller.name,
            "limits_mm": [v * 1e3 for v in self._limits],
            "rejected_samples": dict(self.rejected_samples),
            "implausible_web_state": self.implausible_web_state,
        }
