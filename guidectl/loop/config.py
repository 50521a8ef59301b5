"""Settings, modes and events of the guide loop, and its running error statistics."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, fields
from typing import Any

from guidectl.errors import ConfigError
from guidectl.loop.timing import LatencyHistogram

__all__ = [
    "EVENTS",
    "SOURCE_HEADS",
    "ErrorStats",
    "GuideSource",
    "LoopConfig",
    "LoopEvent",
    "Mode",
    "StaleAction",
]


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


SOURCE_HEADS: dict[GuideSource, tuple[int, ...]] = {
    GuideSource.EDGE1: (3,),
    GuideSource.EDGE2: (4,),
    GuideSource.CENTRE: (3, 4),
}
"""The sensing heads (1-based) each guide source averages: centre guiding averages the
two edges of the exiting span."""


EVENTS: tuple[str, ...] = (
    "actuator_fault",
    "actuator_limit",
    "actuator_off_limit",
    "actuator_retry",
    "controller",
    "feedback_implausible",
    "feedback_plausible",
    "link_lost",
    "link_recovered",
    "mode",
    "rig_fault",
    "rig_recovered",
    "sensor_saturated",
    "sensor_stuck",
    "sensor_unsaturated",
    "sensor_unstuck",
    "web_lost",
    "web_recovered",
)
"""Every named event the loop emits (the monitors' faults and recoveries, mode and
controller changes); a test checks it against the loop's source."""


class StaleAction(enum.StrEnum):
    """What ``web_lost`` does with the guide."""

    HOLD = "hold"
    CENTRE = "centre"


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
    rig_retry : float
        While the rig reports ``fault``, the drive is commanded off this long, then
        asked for again with an Enable 0 -> 1 edge (alternating), s.
    receive_in_loop : bool or None
        Receive the rig's frames in the loop's own thread for the run (the link's
        receive thread stops; :meth:`~guidectl.link.base.RigLink.receive_in_caller`), so
        that decoding never competes with the cycle for the interpreter. ``None``
        (default): only when the loop runs on the guiding head's frame
        (:class:`~guidectl.loop.clock.SampleTriggeredClock`). Links without the
        ability (serial) keep their thread.
    rt_priority : int or None
        ``SCHED_FIFO`` priority (1..99) of the loop's thread during the run, for the
        clock the loop makes itself (``None``, default: normal scheduling); see
        :class:`~guidectl.loop.timing.ThreadScheduling`.
    """

    rate_hz: float = 1000.0
    mode: Mode = Mode.AUTO
    source: GuideSource = GuideSource.EDGE1
    guide_point: float = 0.0
    deadband: float = 0.0
    jog_speed: float = 0.0
    sensor_timeout: float = 0.02
    stale_action: StaleAction = StaleAction.HOLD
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
    rig_retry: float = 0.2
    receive_in_loop: bool | None = None
    rt_priority: int | None = None

    def __post_init__(self) -> None:
        for name, kind in (("mode", Mode), ("source", GuideSource), ("stale_action", StaleAction)):
            try:
                setattr(self, name, kind(getattr(self, name)))
            except ValueError:
                choices = ", ".join(str(m) for m in kind)
                raise ConfigError(
                    f"{name} must be one of {choices} (got {getattr(self, name)!r})"
                ) from None
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                raise ConfigError(f"{f.name} must be a finite number (got {v!r})")
        for name in (
            "rate_hz",
            "sensor_timeout",
            "link_timeout",
            "actuator_fault_time",
            "rig_retry",
            "stuck_time",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a finite number > 0 (got {v!r})")
        if not (0 < self.angle_margin <= 1):
            raise ConfigError(f"angle_margin must lie in (0, 1] (got {self.angle_margin!r})")
        if self.deadband < 0:
            raise ConfigError(f"deadband must be >= 0 (got {self.deadband!r})")
        rt = self.rt_priority
        if rt is not None and (
            isinstance(rt, bool) or not isinstance(rt, int) or not 1 <= rt <= 99
        ):
            raise ConfigError(f"rt_priority must be an int in 1..99 or None (got {rt!r})")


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
