"""Bench scenarios: the TOML file format, parsed into typed events and checks.

A scenario is a TOML file (the shipped library is ``hil/scenarios/``)::

    name = "sensor-silence"
    description = "The exiting-span head goes silent for 300 ms ..."
    duration = "3 s"

    [rig]                      # how the virtual rig runs (all optional)
    profile = "shelton1968"    # or a path
    noise = true               # sensor noise of the profile
    disturbance = false        # the profile's disturbance program
    fidelity = "second"

    [loop]                     # LoopConfig overrides (optional)
    source = "edge1"
    actuator_retry = "0.5 s"

    [[events]]                 # what happens, when (rig time from the start)
    at = "1 s"
    action = "fault"           # fault | clear_faults | guide_point | upstream | speed |
    fault = "sensor_silence"   # speed_ramp | tension | mode
    channel = 3
    duration = "300 ms"

    [[expect]]                 # what must be true
    check = "event_within"     # event_within | no_event | max_abs_error | settles |
    event = "web_lost"         # no_lost_log_records | rejected_frames | within_limits
    after = "1 s"
    within = "25 ms"

Every ``[[events]]`` table becomes one :class:`BenchEvent` subclass (its ``action``
names it), every ``[[expect]]`` table one :class:`Check` subclass (its ``check``);
each parses and validates its own keys, and knows what it does (:meth:`BenchEvent.apply`
on the :class:`Script` that plays the events from the loop's ``on_cycle``) or how it
is judged (:meth:`Check.judge`). :func:`load_scenario` reads a file; errors name the
file and the key.
"""

from __future__ import annotations

import difflib
import math
import re
import tomllib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar, Self

import numpy as np

from guidectl.errors import ConfigError
from guidectl.inputs import load_toml
from guidectl.loop.config import EVENTS, GuideSource, Mode, StaleAction
from guidectl.loop.engine import GuideLoop
from guidectl.protocol.messages import FAULT_CHANNELS, FaultCode, SimControl, SimWeb
from guidectl.units import parse_quantity
from hil.runner import LoopRecord

__all__ = [
    "ACTIONS",
    "CHECKS",
    "BenchEvent",
    "Check",
    "Evidence",
    "Scenario",
    "Script",
    "load_scenario",
    "shipped_scenarios",
]

LOOP_EVENTS = EVENTS
"""Every event the guide loop can emit (:data:`guidectl.loop.config.EVENTS`)."""

NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
"""A scenario name: it becomes a file name in the output directory (``NAME.png``)."""

_TOP_KEYS = ("name", "description", "duration", "rig", "loop", "events", "expect")
_RIG_KEYS = ("profile", "noise", "disturbance", "fidelity")
_FIDELITIES = ("first", "second", "numeric")
# physically sensible ranges of scenario values (SI), with the reason
_RANGES: dict[str, tuple[float, float, str]] = {
    "length": (-0.5, 0.5, "a lateral position beyond 0.5 m is off any web guide"),
    "amplitude": (0.0, 0.5, "a lateral amplitude beyond 0.5 m is off any web guide"),
    "speed": (0.0, 50.0, "web speeds beyond 50 m/s (9800 ft/min) are not a web line"),
    "force": (0.0, 1e5, "a web tension beyond 100 kN (22 000 lbf) tears any web"),
    "frequency": (0.0, 500.0, "500 Hz is the Nyquist frequency of the 1 kHz loop"),
    "time": (0.0, 600.0, "a scenario lasts at most 600 s"),
    "tolerance": (0.0, 0.5, "a tolerance beyond 0.5 m checks nothing"),
}
_LOOP_KEYS: dict[str, tuple[str, Callable[[Any], Any]]] = {
    "source": ("text", GuideSource),
    "mode": ("text", Mode),
    "guide_point": ("length", float),
    "deadband": ("length", float),
    "jog_speed": ("speed", float),
    "sensor_timeout": ("time", float),
    "stale_action": ("text", StaleAction),
    "actuator_retry": ("time", float),
    "actuator_fault_time": ("time", float),
    "link_timeout": ("time", float),
}
"""``[loop]`` keys: the dimension of the value (or ``text``) and its conversion."""
_LOOP_RANGES: dict[str, tuple[float, float, str]] = {
    "guide_point": (-0.1, 0.1, "a guide point beyond 100 mm of centre is off the guide"),
    "deadband": (0.0, 0.01, "a deadband beyond 10 mm stops guiding"),
    "jog_speed": (1e-6, 1.0, "the positioner moves at most 1 m/s"),
    "sensor_timeout": (1e-3, 10.0, "1 ms to 10 s"),
    "actuator_retry": (1e-3, 60.0, "1 ms to 60 s"),
    "actuator_fault_time": (1e-3, 60.0, "1 ms to 60 s"),
    "link_timeout": (1e-3, 60.0, "1 ms to 60 s"),
}


# -- reading tables ----------------------------------------------------------------------------
def _nearest(key: str, known: Iterable[str]) -> str:
    close = difflib.get_close_matches(key, list(known), n=1)
    return f"; did you mean {close[0]!r}?" if close else ""


def _check_keys(table: Mapping[str, Any], known: Iterable[str], where: str) -> None:
    known = tuple(known)
    for key in table:
        if key not in known:
            raise ConfigError(
                f"{where}: unknown key {key!r}{_nearest(key, known)} "
                f"(known: {', '.join(known) or 'none'})"
            )


def _table(data: Mapping[str, Any], key: str, where: str) -> dict[str, Any]:
    value = data.get(key, {})
    if not isinstance(value, dict):
        raise ConfigError(f"{where}.{key} must be a table ([{key}])")
    return value


def _tables(data: Mapping[str, Any], key: str, where: str) -> list[dict[str, Any]]:
    value = data.get(key, [])
    if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        raise ConfigError(f"{where}.{key} must be an array of tables ([[{key}]])")
    return value


def _bool(table: Mapping[str, Any], key: str, where: str, default: bool) -> bool:
    value = table.get(key, default)
    if not isinstance(value, bool):
        raise ConfigError(
            f"{where}.{key} must be a TOML boolean, true or false without quotes (got {value!r})"
        )
    return value


def _q(table: Mapping[str, Any], key: str, dim: str, where: str, default: Any = None) -> Any:
    if key not in table:
        if default is None:
            raise ConfigError(f"{where}: missing key {key!r}")
        return default
    return parse_quantity(table[key], dim, f"{where}.{key}")


def _ranged(
    table: Mapping[str, Any],
    key: str,
    dim: str,
    where: str,
    default: Any = None,
    kind: str | None = None,
) -> float:
    v = float(_q(table, key, dim, where, default))
    lo, hi, why = _RANGES[kind or dim]
    if not lo <= v <= hi:
        raise ConfigError(f"{where}.{key} = {table.get(key)!r} is outside [{lo:g}, {hi:g}]: {why}")
    return v


def _loop_event(table: Mapping[str, Any], w: str) -> str:
    event = table.get("event")
    if not isinstance(event, str) or event not in LOOP_EVENTS:
        raise ConfigError(
            f"{w}.event must name a loop event{_nearest(str(event), LOOP_EVENTS)} "
            f"(got {event!r}; known: {', '.join(LOOP_EVENTS)})"
        )
    return event


# -- events: what happens, when ------------------------------------------------------------------
class Script:
    """The scenario's events as an ``on_cycle`` hook of the guide loop.

    It holds what the events set (the web's speed, tension and upstream offset, the
    guide point) and sends the web to the virtual rig (``SimWeb``) whenever it changes.

    Parameters
    ----------
    events : iterable of BenchEvent
        In time order.
    speed, tension : float
        The web at the start, m/s and N.
    """

    def __init__(self, events: Iterable[BenchEvent], speed: float, tension: float) -> None:
        self.pending = list(events)
        self.speed, self.tension = speed, tension
        self.offset = 0.0
        self.offset_sine: tuple[float, float, float] = (0.0, 0.0, 0.0)  # amp, f, t0
        self.point_sine: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.base_point = 0.0
        self.ramp: tuple[float, float, float, float] | None = None  # t0, t1, v0, v1
        self.counter = 0
        self.last_web: tuple[float, float, float] | None = None

    def __call__(self, loop: GuideLoop, t: float) -> None:
        while self.pending and t >= self.pending[0].at:
            self.pending.pop(0).apply(self, loop, t)
        if self.ramp is not None:
            t0, t1, v0, v1 = self.ramp
            a = min(1.0, (t - t0) / (t1 - t0))
            self.speed = v0 + a * (v1 - v0)
            if a >= 1.0:
                self.ramp = None
        amp, f, t0 = self.point_sine
        loop.config.guide_point = self.base_point + (
            amp * math.sin(2 * math.pi * f * (t - t0)) if amp else 0.0
        )
        amp, f, t0 = self.offset_sine
        offset = self.offset + (amp * math.sin(2 * math.pi * f * (t - t0)) if amp else 0.0)
        web = (round(self.speed, 3), round(self.tension, 1), round(offset, 6))
        if web != self.last_web:
            self.last_web = web
            self.counter = (self.counter + 1) % 16
            loop.link.send("SimWeb", SimWeb(self.speed, self.tension, offset))


@dataclass(frozen=True)
class BenchEvent:
    """A scripted event at ``at`` s of rig time (one ``[[events]]`` table)."""

    action: ClassVar[str]
    """The table's ``action``."""
    KEYS: ClassVar[tuple[str, ...]] = ()
    """The table's keys besides ``at`` and ``action``."""

    at: float

    @classmethod
    def parse(cls, table: Mapping[str, Any], at: float, w: str) -> Self:
        """The event of ``table`` (its keys checked already); ``w`` names it in errors."""
        return cls(at=at)

    def apply(self, script: Script, loop: GuideLoop, t: float) -> None:
        """Make it happen at loop time ``t``."""
        raise NotImplementedError


@dataclass(frozen=True)
class FaultEvent(BenchEvent):
    """``fault``: a ``SimControl`` fault injection on a sensor channel for ``duration`` s."""

    action: ClassVar[str] = "fault"
    KEYS: ClassVar[tuple[str, ...]] = ("fault", "channel", "duration")

    fault: FaultCode
    channel: int
    duration: float

    @classmethod
    def parse(cls, table: Mapping[str, Any], at: float, w: str) -> Self:
        try:
            fault = FaultCode(str(table.get("fault")))
        except ValueError:
            raise ConfigError(f"{w}.fault: unknown fault {table.get('fault')!r}") from None
        channel = table.get("channel", 0)
        if (
            isinstance(channel, bool)
            or not isinstance(channel, int)
            or channel not in FAULT_CHANNELS
        ):
            raise ConfigError(
                f"{w}.channel must be 0 (all sensors) or 1-4 (EdgeSensor1-4), got {channel!r}"
            )
        duration = _ranged(table, "duration", "time", w, 0.0)
        if round(duration * 1000) > 65535:
            raise ConfigError(f"{w}.duration: at most 65.535 s (a 16-bit count of ms)")
        return cls(at=at, fault=fault, channel=channel, duration=duration)

    def apply(self, script: Script, loop: GuideLoop, t: float) -> None:
        script.counter = (script.counter + 1) % 256
        loop.link.send(
            "SimControl",
            SimControl.inject(
                self.fault, script.counter, self.channel, round(self.duration * 1000)
            ),
        )


@dataclass(frozen=True)
class ClearFaultsEvent(BenchEvent):
    """``clear_faults``: every injected fault ends."""

    action: ClassVar[str] = "clear_faults"

    def apply(self, script: Script, loop: GuideLoop, t: float) -> None:
        loop.link.send("SimControl", SimControl.clear_faults(1))


@dataclass(frozen=True)
class _SineStep(BenchEvent):
    """A position step to ``value`` with an optional sine on top (m, Hz)."""

    KEYS: ClassVar[tuple[str, ...]] = ("value", "sine_amplitude", "sine_frequency")

    value: float
    sine_amplitude: float
    sine_frequency: float

    @classmethod
    def parse(cls, table: Mapping[str, Any], at: float, w: str) -> Self:
        return cls(
            at=at,
            value=_ranged(table, "value", "length", w),
            sine_amplitude=_ranged(table, "sine_amplitude", "length", w, 0.0, "amplitude"),
            sine_frequency=_ranged(table, "sine_frequency", "frequency", w, 0.0),
        )


@dataclass(frozen=True)
class GuidePointEvent(_SineStep):
    """``guide_point``: the loop's guide point."""

    action: ClassVar[str] = "guide_point"

    def apply(self, script: Script, loop: GuideLoop, t: float) -> None:
        script.base_point = self.value
        script.point_sine = (self.sine_amplitude, self.sine_frequency, t)


@dataclass(frozen=True)
class UpstreamEvent(_SineStep):
    """``upstream``: the web's lateral offset entering the span (``SimWeb``)."""

    action: ClassVar[str] = "upstream"

    def apply(self, script: Script, loop: GuideLoop, t: float) -> None:
        script.offset = self.value
        script.offset_sine = (self.sine_amplitude, self.sine_frequency, t)


@dataclass(frozen=True)
class SpeedEvent(BenchEvent):
    """``speed``: the web speed steps to ``value`` m/s."""

    action: ClassVar[str] = "speed"
    KEYS: ClassVar[tuple[str, ...]] = ("value",)

    value: float

    @classmethod
    def parse(cls, table: Mapping[str, Any], at: float, w: str) -> Self:
        return cls(at=at, value=_ranged(table, "value", "speed", w))

    def apply(self, script: Script, loop: GuideLoop, t: float) -> None:
        script.speed = self.value


@dataclass(frozen=True)
class SpeedRampEvent(BenchEvent):
    """``speed_ramp``: the web speed ramps to ``value`` m/s in ``ramp`` s."""

    action: ClassVar[str] = "speed_ramp"
    KEYS: ClassVar[tuple[str, ...]] = ("value", "ramp")

    value: float
    ramp: float

    @classmethod
    def parse(cls, table: Mapping[str, Any], at: float, w: str) -> Self:
        value = _ranged(table, "value", "speed", w)
        ramp = _ranged(table, "ramp", "time", w)
        if ramp <= 0:
            raise ConfigError(f"{w}.ramp must be > 0 s")
        return cls(at=at, value=value, ramp=ramp)

    def apply(self, script: Script, loop: GuideLoop, t: float) -> None:
        script.ramp = (t, t + self.ramp, script.speed, self.value)


@dataclass(frozen=True)
class TensionEvent(BenchEvent):
    """``tension``: the web tension steps to ``value`` N."""

    action: ClassVar[str] = "tension"
    KEYS: ClassVar[tuple[str, ...]] = ("value",)

    value: float

    @classmethod
    def parse(cls, table: Mapping[str, Any], at: float, w: str) -> Self:
        return cls(at=at, value=_ranged(table, "value", "force", w))

    def apply(self, script: Script, loop: GuideLoop, t: float) -> None:
        script.tension = self.value


@dataclass(frozen=True)
class ModeEvent(BenchEvent):
    """``mode``: the operator switches the loop's mode."""

    action: ClassVar[str] = "mode"
    KEYS: ClassVar[tuple[str, ...]] = ("value",)

    value: Mode

    @classmethod
    def parse(cls, table: Mapping[str, Any], at: float, w: str) -> Self:
        raw = table.get("value")
        try:
            return cls(at=at, value=Mode(str(raw)))
        except ValueError:
            raise ConfigError(f"{w}.value: unknown mode {raw!r}") from None

    def apply(self, script: Script, loop: GuideLoop, t: float) -> None:
        loop.set_mode(self.value)


EVENT_TYPES: dict[str, type[BenchEvent]] = {
    cls.action: cls
    for cls in (
        FaultEvent,
        ClearFaultsEvent,
        GuidePointEvent,
        UpstreamEvent,
        SpeedEvent,
        SpeedRampEvent,
        TensionEvent,
        ModeEvent,
    )
}
"""Every event kind, by its ``action``."""
ACTIONS: tuple[str, ...] = tuple(EVENT_TYPES)


# -- checks: what must be true ------------------------------------------------------------------
@dataclass(frozen=True)
class Evidence:
    """What a scenario is judged on.

    Attributes
    ----------
    record : LoopRecord
        The guide loop's log of the run (its command limits included).
    rate_hz : float
        The loop rate.
    duration : float
        The scenario's duration, s.
    link_rejected : int
        Frames the link refused (and counted).
    """

    record: LoopRecord
    rate_hz: float
    duration: float
    link_rejected: int

    def event_times(self, name: str, after: float) -> list[float]:
        """Times of the loop's ``name`` events at or after ``after`` s."""
        return [e["t"] for e in self.record.events if e["name"] == name and e["t"] >= after]

    def peak_error(self, start: float, end: float) -> float:
        """``max |error|`` over ``[start, end]`` s of valid cycles (inf if there are none)."""
        rec = self.record
        m = (rec.t >= start) & (rec.t <= end) & np.isfinite(rec.y)
        return float(np.max(np.abs(rec.error[m]))) if np.any(m) else math.inf


@dataclass(frozen=True)
class Check:
    """An expectation (one ``[[expect]]`` table)."""

    check: ClassVar[str]
    """The table's ``check``."""
    KEYS: ClassVar[tuple[str, ...]] = ()
    """The table's keys besides ``check``."""
    FILE_KEYS: ClassVar[Mapping[str, str]] = {}
    """Fields whose key in the file differs (field -> key)."""

    @classmethod
    def parse(cls, table: Mapping[str, Any], w: str, duration: float) -> Self:
        """The check of ``table`` (its keys checked already) for a run of ``duration`` s."""
        return cls()

    def judge(self, ev: Evidence) -> tuple[bool, str]:
        """Whether it holds, and what was found."""
        raise NotImplementedError

    def spec(self) -> dict[str, Any]:
        """The check as the file states it (SI units): for the report."""
        out: dict[str, Any] = {"check": self.check}
        for f in fields(self):
            out[self.FILE_KEYS.get(f.name, f.name)] = getattr(self, f.name)
        return out


def _after(table: Mapping[str, Any], w: str, duration: float) -> float:
    after = _ranged(table, "after", "time", w, 0.0)
    if after >= duration:
        raise ConfigError(
            f"{w}.after = {table.get('after')!r} is not before the end of the run "
            f"({duration:g} s): the check could never fail"
        )
    return after


@dataclass(frozen=True)
class EventWithin(Check):
    """``event_within``: the loop emits ``event`` within ``within`` s after ``after``."""

    check: ClassVar[str] = "event_within"
    KEYS: ClassVar[tuple[str, ...]] = ("event", "after", "within")

    event: str
    after: float
    within: float

    @classmethod
    def parse(cls, table: Mapping[str, Any], w: str, duration: float) -> Self:
        event, after = _loop_event(table, w), _after(table, w, duration)
        within = _ranged(table, "within", "time", w)
        if after + within > duration:
            raise ConfigError(f"{w}: the window after + within ends after the run ({duration:g} s)")
        return cls(event=event, after=after, within=within)

    def judge(self, ev: Evidence) -> tuple[bool, str]:
        times = ev.event_times(self.event, self.after)
        if not times:
            return False, f"no {self.event} after {self.after:.3f} s"
        delay = times[0] - self.after
        return delay <= self.within + 0.5 / ev.rate_hz, (
            f"{self.event} at {times[0]:.3f} s ({delay * 1e3:.0f} ms after {self.after:.3f} s; "
            f"limit {self.within * 1e3:.0f} ms)"
        )


@dataclass(frozen=True)
class NoEvent(Check):
    """``no_event``: the loop never emits ``event`` after ``after``."""

    check: ClassVar[str] = "no_event"
    KEYS: ClassVar[tuple[str, ...]] = ("event", "after")

    event: str
    after: float

    @classmethod
    def parse(cls, table: Mapping[str, Any], w: str, duration: float) -> Self:
        return cls(event=_loop_event(table, w), after=_after(table, w, duration))

    def judge(self, ev: Evidence) -> tuple[bool, str]:
        times = ev.event_times(self.event, self.after)
        return (True, "none") if not times else (False, f"{self.event} at {times[0]:.3f} s")


@dataclass(frozen=True)
class MaxAbsError(Check):
    """``max_abs_error``: ``|error| <= limit`` from ``from`` to ``to``."""

    check: ClassVar[str] = "max_abs_error"
    KEYS: ClassVar[tuple[str, ...]] = ("limit", "from", "to")
    FILE_KEYS: ClassVar[Mapping[str, str]] = {"start": "from"}

    limit: float
    start: float
    to: float

    @classmethod
    def parse(cls, table: Mapping[str, Any], w: str, duration: float) -> Self:
        limit = _ranged(table, "limit", "length", w, kind="tolerance")
        start = _ranged(table, "from", "time", w, 0.0)
        to = _ranged(table, "to", "time", w, duration)
        if not start < to <= duration:
            raise ConfigError(f"{w}: need from < to <= the duration ({duration:g} s)")
        return cls(limit=limit, start=start, to=to)

    def judge(self, ev: Evidence) -> tuple[bool, str]:
        peak = ev.peak_error(self.start, self.to)
        return peak <= self.limit, (
            f"max |error| {peak * 1e3:.4f} mm (limit {self.limit * 1e3:.4f} mm)"
        )


@dataclass(frozen=True)
class Settles(Check):
    """``settles``: ``|error| <= tolerance`` from ``within`` s after ``after`` until ``to``."""

    check: ClassVar[str] = "settles"
    KEYS: ClassVar[tuple[str, ...]] = ("after", "within", "tolerance", "to")

    after: float
    within: float
    tolerance: float
    to: float

    @classmethod
    def parse(cls, table: Mapping[str, Any], w: str, duration: float) -> Self:
        after = _ranged(table, "after", "time", w)
        within = _ranged(table, "within", "time", w)
        tolerance = _ranged(table, "tolerance", "length", w, kind="tolerance")
        to = _ranged(table, "to", "time", w, duration)
        if not after + within < to <= duration:
            raise ConfigError(f"{w}: need after + within < to <= the duration ({duration:g} s)")
        return cls(after=after, within=within, tolerance=tolerance, to=to)

    def judge(self, ev: Evidence) -> tuple[bool, str]:
        peak = ev.peak_error(self.after + self.within, self.to)
        return peak <= self.tolerance, (
            f"|error| <= {peak * 1e3:.4f} mm from {self.within * 1e3:.0f} ms after "
            f"{self.after:.3f} s (tolerance {self.tolerance * 1e3:.4f} mm)"
        )


@dataclass(frozen=True)
class NoLostLogRecords(Check):
    """``no_lost_log_records``: one cycle record per loop cycle, no gaps."""

    check: ClassVar[str] = "no_lost_log_records"

    def judge(self, ev: Evidence) -> tuple[bool, str]:
        t = ev.record.t
        expected = round(ev.duration * ev.rate_hz)
        gaps = int(np.sum(np.diff(t) > 1.5 / ev.rate_hz)) if t.size > 1 else 0
        ok = t.size >= expected - 1 and gaps == 0
        return ok, f"{t.size} cycle records of {expected}, {gaps} gaps"


@dataclass(frozen=True)
class RejectedFrames(Check):
    """``rejected_frames``: the link refused (and counted) at least ``min`` frames."""

    check: ClassVar[str] = "rejected_frames"
    KEYS: ClassVar[tuple[str, ...]] = ("min",)

    min: int

    @classmethod
    def parse(cls, table: Mapping[str, Any], w: str, duration: float) -> Self:
        m = table.get("min", 1)
        if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= 1_000_000:
            raise ConfigError(f"{w}.min must be an integer in 1..1000000 (got {m!r})")
        return cls(min=m)

    def judge(self, ev: Evidence) -> tuple[bool, str]:
        n = ev.link_rejected
        return n >= self.min, f"{n} frames refused and counted by the link (min {self.min})"


@dataclass(frozen=True)
class WithinLimits(Check):
    """``within_limits``: every command inside the loop's command limits."""

    check: ClassVar[str] = "within_limits"

    def judge(self, ev: Evidence) -> tuple[bool, str]:
        lo, hi = ev.record.limits
        cmd = ev.record.command[np.isfinite(ev.record.command)]
        ok = bool(np.all(cmd >= lo - 1e-9) and np.all(cmd <= hi + 1e-9))
        return ok, (
            f"command {cmd.min() * 1e3:.3f} .. {cmd.max() * 1e3:.3f} mm within "
            f"{lo * 1e3:.3f} .. {hi * 1e3:.3f} mm"
        )


CHECK_TYPES: dict[str, type[Check]] = {
    cls.check: cls
    for cls in (
        EventWithin,
        NoEvent,
        MaxAbsError,
        Settles,
        NoLostLogRecords,
        RejectedFrames,
        WithinLimits,
    )
}
"""Every check kind, by its ``check``."""
CHECKS: tuple[str, ...] = tuple(CHECK_TYPES)


# -- the scenario file -------------------------------------------------------------------------
@dataclass(frozen=True)
class Scenario:
    """A parsed scenario (SI units). See the module docstring for the file format."""

    name: str
    description: str
    duration: float
    profile: str
    noise: bool
    disturbance: bool | list[str]
    fidelity: str
    loop: dict[str, Any]
    events: list[BenchEvent]
    expect: list[Check]
    source: str = ""


def load_scenario(path: str | Path) -> Scenario:
    """Parse a scenario file; errors name the file and the key.

    Raises
    ------
    ConfigError
        For bad TOML, unknown actions or checks, missing keys, bad units.
    """
    p = Path(path)
    data = _read(p)
    where = p.name
    _check_keys(data, _TOP_KEYS, where)
    name, description, duration = _identity(data, where)
    rig = _table(data, "rig", where)
    _check_keys(rig, _RIG_KEYS, f"{where}.rig")
    profile = rig.get("profile", "shelton1968")
    if not isinstance(profile, str) or not profile:
        raise ConfigError(f"{where}.rig.profile must be a profile name or a TOML path")
    fidelity = rig.get("fidelity", "second")
    if fidelity not in _FIDELITIES:
        raise ConfigError(
            f"{where}.rig.fidelity must be one of {', '.join(_FIDELITIES)} (got {fidelity!r})"
        )
    expect = _expectations(data, where, duration)
    if not expect:
        raise ConfigError(f"{where}: a scenario needs at least one [[expect]]")
    return Scenario(
        name=name,
        description=description,
        duration=duration,
        profile=profile,
        noise=_bool(rig, "noise", f"{where}.rig", True),
        disturbance=_disturbance(rig.get("disturbance", False), where),
        fidelity=fidelity,
        loop=_loop_overrides(_table(data, "loop", where), where),
        events=sorted(_events(data, where, duration), key=lambda e: e.at),
        expect=expect,
        source=str(p),
    )


def _read(p: Path) -> dict[str, Any]:
    try:
        return load_toml(p, "scenario")
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror})") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{p}: not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset {exc.start}); "
            "save the scenario as UTF-8"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from exc


def _identity(data: Mapping[str, Any], where: str) -> tuple[str, str, float]:
    """``name``, ``description`` and ``duration`` (s)."""
    name = data.get("name")
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{where}: 'name' must be a non-empty string")
    if not NAME_RE.fullmatch(name):
        raise ConfigError(
            f"{where}: name {name!r} must be 1-64 letters, digits, '.', '_' or '-' (starting "
            "with a letter or digit): it names the trace file in the output directory"
        )
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ConfigError(f"{where}.description must be a string")
    duration = float(_q(data, "duration", "time", where))
    if not 0 < duration <= 600:
        raise ConfigError(f"{where}.duration must lie in (0, 600] s")
    return name, description, duration


def _loop_overrides(table: Mapping[str, Any], where: str) -> dict[str, Any]:
    """The ``[loop]`` table as :class:`~guidectl.loop.engine.LoopConfig` keywords (SI)."""
    loop: dict[str, Any] = {}
    for key, raw in table.items():
        if key not in _LOOP_KEYS:
            raise ConfigError(
                f"{where}.loop: unknown key {key!r}{_nearest(key, _LOOP_KEYS)}; "
                f"known: {', '.join(_LOOP_KEYS)}"
            )
        dim, conv = _LOOP_KEYS[key]
        try:
            loop[key] = (
                conv(raw)
                if dim == "text"
                else conv(parse_quantity(raw, dim, f"{where}.loop.{key}"))
            )
        except ValueError as exc:
            if key == "stale_action":
                raise ConfigError(f"{where}.loop.stale_action must be hold or centre") from None
            raise ConfigError(f"{where}.loop.{key}: {exc}") from None
        if key in _LOOP_RANGES:
            lo, hi, why = _LOOP_RANGES[key]
            if not lo <= loop[key] <= hi:
                raise ConfigError(
                    f"{where}.loop.{key} = {raw!r} is outside [{lo:g}, {hi:g}] SI: {why}"
                )
    return loop


def _events(data: Mapping[str, Any], where: str, duration: float) -> list[BenchEvent]:
    events = []
    for i, table in enumerate(_tables(data, "events", where)):
        w = f"{where}.events[{i}]"
        action = table.get("action")
        kind = EVENT_TYPES.get(action) if isinstance(action, str) else None
        if kind is None:
            raise ConfigError(f"{w}.action must be one of {', '.join(ACTIONS)} (got {action!r})")
        _check_keys(table, ("at", "action", *kind.KEYS), f"{w} ({action})")
        at = _ranged(table, "at", "time", w)
        if at >= duration:
            raise ConfigError(f"{w}.at = {table['at']!r} is not before the end of the run")
        events.append(kind.parse(table, at, w))
    return events


def _expectations(data: Mapping[str, Any], where: str, duration: float) -> list[Check]:
    expect = []
    for i, table in enumerate(_tables(data, "expect", where)):
        w = f"{where}.expect[{i}]"
        check = table.get("check")
        kind = CHECK_TYPES.get(check) if isinstance(check, str) else None
        if kind is None:
            raise ConfigError(f"{w}.check must be one of {', '.join(CHECKS)} (got {check!r})")
        _check_keys(table, ("check", *kind.KEYS), f"{w} ({check})")
        expect.append(kind.parse(table, w, duration))
    return expect


def _disturbance(value: Any, where: str) -> bool | list[str]:
    from firmware_sim.plant import DISTURBANCES

    if isinstance(value, bool):
        return value
    if isinstance(value, list) and all(v in DISTURBANCES for v in value):
        return list(value)
    raise ConfigError(
        f"{where}.rig.disturbance: true, false or a list of {', '.join(DISTURBANCES)}"
    )


def shipped_scenarios() -> list[Path]:
    """The scenario library shipped with hil."""
    root = resources.files("hil") / "scenarios"
    return sorted(Path(str(p)) for p in root.iterdir() if p.name.endswith(".toml"))
