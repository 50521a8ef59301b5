"""Bench testing on the virtual rig: scripted scenarios with expectations and a verdict.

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

Scenarios are plans (:mod:`hil.plans` vocabulary) executed by the one
:class:`~hil.runner.Runner`, so startup / execute / shutdown (actuator stopped,
results closed) always run. :func:`run_bench` starts a fresh virtual rig for each
scenario, runs it (lockstep by default), writes ``report.json`` and one PNG trace
per scenario (web error, guide position, events), and returns the verdicts.
"""

from __future__ import annotations

import json
import logging
import math
import re
import tomllib
from collections.abc import Callable, Generator, Iterable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from guidectl.atomicio import Opener, atomic_write_text  # noqa: E402
from guidectl.design import design_for_profile  # noqa: E402
from guidectl.errors import ConfigError, GuidectlError  # noqa: E402
from guidectl.link import open_link  # noqa: E402
from guidectl.loop.config import EVENTS  # noqa: E402
from guidectl.loop.engine import GuideLoop, GuideSource, LoopConfig, Mode  # noqa: E402
from guidectl.plots import save_figure  # noqa: E402
from guidectl.protocol.messages import FAULT_CHANNELS, FaultCode, SimControl, SimWeb  # noqa: E402
from guidectl.rig import load_profile  # noqa: E402
from guidectl.rig.virtual import VirtualRig  # noqa: E402
from guidectl.units import parse_quantity  # noqa: E402
from hil.runner import LoopRecord, LoopRun, Runner  # noqa: E402
from hil.steps import Msg, close_run, open_run, run_loop, save  # noqa: E402

__all__ = [
    "CheckResult",
    "Scenario",
    "ScenarioResult",
    "load_scenario",
    "run_bench",
    "scenario_plan",
    "shipped_scenarios",
]

log = logging.getLogger(__name__)

ACTIONS = (
    "fault",
    "clear_faults",
    "guide_point",
    "upstream",
    "speed",
    "speed_ramp",
    "tension",
    "mode",
)
CHECKS = (
    "event_within",
    "no_event",
    "max_abs_error",
    "settles",
    "no_lost_log_records",
    "rejected_frames",
    "within_limits",
)
LOOP_EVENTS = EVENTS
"""Every event the guide loop can emit (:data:`guidectl.loop.config.EVENTS`)."""

_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
"""A scenario name: it becomes a file name in the output directory (``NAME.png``)."""

_TOP_KEYS = ("name", "description", "duration", "rig", "loop", "events", "expect")
_RIG_KEYS = ("profile", "noise", "disturbance", "fidelity")
_FIDELITIES = ("first", "second", "numeric")
_EVENT_KEYS: dict[str, tuple[str, ...]] = {
    "fault": ("fault", "channel", "duration"),
    "clear_faults": (),
    "guide_point": ("value", "sine_amplitude", "sine_frequency"),
    "upstream": ("value", "sine_amplitude", "sine_frequency"),
    "speed": ("value",),
    "speed_ramp": ("value", "ramp"),
    "tension": ("value",),
    "mode": ("value",),
}
_CHECK_KEYS: dict[str, tuple[str, ...]] = {
    "event_within": ("event", "after", "within"),
    "no_event": ("event", "after"),
    "max_abs_error": ("limit", "from", "to"),
    "settles": ("after", "within", "tolerance", "to"),
    "no_lost_log_records": (),
    "rejected_frames": ("min",),
    "within_limits": (),
}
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


def _nearest(key: str, known: Iterable[str]) -> str:
    import difflib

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
            f"{where}.{key} must be a TOML boolean, true or false without quotes "
            f"(got {value!r})"
        )
    return value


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


_LOOP_KEYS = {
    "source": ("text", lambda v: GuideSource(v)),
    "mode": ("text", lambda v: Mode(v)),
    "guide_point": ("length", float),
    "deadband": ("length", float),
    "jog_speed": ("speed", float),
    "sensor_timeout": ("time", float),
    "stale_action": ("text", str),
    "actuator_retry": ("time", float),
    "actuator_fault_time": ("time", float),
    "link_timeout": ("time", float),
}


_LOOP_RANGES: dict[str, tuple[float, float, str]] = {
    "guide_point": (-0.1, 0.1, "a guide point beyond 100 mm of centre is off the guide"),
    "deadband": (0.0, 0.01, "a deadband beyond 10 mm stops guiding"),
    "jog_speed": (1e-6, 1.0, "the positioner moves at most 1 m/s"),
    "sensor_timeout": (1e-3, 10.0, "1 ms to 10 s"),
    "actuator_retry": (1e-3, 60.0, "1 ms to 60 s"),
    "actuator_fault_time": (1e-3, 60.0, "1 ms to 60 s"),
    "link_timeout": (1e-3, 60.0, "1 ms to 60 s"),
}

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
    events: list[dict[str, Any]]
    expect: list[dict[str, Any]]
    source: str = ""


def _q(table: Mapping[str, Any], key: str, dim: str, where: str, default: Any = None) -> Any:
    if key not in table:
        if default is None:
            raise ConfigError(f"{where}: missing key {key!r}")
        return default
    return parse_quantity(table[key], dim, f"{where}.{key}")


def load_scenario(path: str | Path) -> Scenario:
    """Parse a scenario file; errors name the file and the key.

    Raises
    ------
    ConfigError
        For bad TOML, unknown actions or checks, missing keys, bad units.
    """
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror})") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{p}: not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset {exc.start}); "
            "save the scenario as UTF-8"
        ) from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from exc
    where = p.name
    _check_keys(data, _TOP_KEYS, where)
    name = data.get("name")
    if not isinstance(name, str) or not name:
        raise ConfigError(f"{where}: 'name' must be a non-empty string")
    if not _NAME_RE.fullmatch(name):
        raise ConfigError(
            f"{where}: name {name!r} must be 1-64 letters, digits, '.', '_' or '-' (starting "
            "with a letter or digit): it names the trace file in the output directory"
        )
    description = data.get("description", "")
    if not isinstance(description, str):
        raise ConfigError(f"{where}.description must be a string")
    duration = _q(data, "duration", "time", where)
    if not 0 < duration <= 600:
        raise ConfigError(f"{where}.duration must lie in (0, 600] s")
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
    noise = _bool(rig, "noise", f"{where}.rig", True)
    loop: dict[str, Any] = {}
    for key, raw in _table(data, "loop", where).items():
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
            raise ConfigError(f"{where}.loop.{key}: {exc}") from None
        lo, hi, why = _LOOP_RANGES.get(key, (None, None, ""))
        if lo is not None and not lo <= loop[key] <= hi:
            raise ConfigError(f"{where}.loop.{key} = {raw!r} is outside [{lo:g}, {hi:g}] SI: {why}")
    if loop.get("stale_action", "hold") not in ("hold", "centre"):
        raise ConfigError(f"{where}.loop.stale_action must be hold or centre")
    events = []
    for i, ev in enumerate(_tables(data, "events", where)):
        w = f"{where}.events[{i}]"
        action = ev.get("action")
        if action not in ACTIONS:
            raise ConfigError(f"{w}.action must be one of {', '.join(ACTIONS)} (got {action!r})")
        _check_keys(ev, ("at", "action", *_EVENT_KEYS[action]), f"{w} ({action})")
        e: dict[str, Any] = {"action": action, "at": _ranged(ev, "at", "time", w)}
        if e["at"] >= duration:
            raise ConfigError(f"{w}.at = {ev['at']!r} is not before the end of the run")
        if action == "fault":
            try:
                e["fault"] = FaultCode(ev.get("fault"))
            except ValueError:
                raise ConfigError(f"{w}.fault: unknown fault {ev.get('fault')!r}") from None
            channel = ev.get("channel", 0)
            if (
                isinstance(channel, bool)
                or not isinstance(channel, int)
                or channel not in FAULT_CHANNELS
            ):
                raise ConfigError(
                    f"{w}.channel must be 0 (all sensors) or 1-4 (EdgeSensor1-4), got {channel!r}"
                )
            e["channel"] = channel
            e["duration"] = _ranged(ev, "duration", "time", w, 0.0)
            if round(e["duration"] * 1000) > 65535:
                raise ConfigError(f"{w}.duration: at most 65.535 s (a 16-bit count of ms)")
        elif action in ("guide_point", "upstream"):
            e["value"] = _ranged(ev, "value", "length", w)
            e["sine_amplitude"] = _ranged(ev, "sine_amplitude", "length", w, 0.0, "amplitude")
            e["sine_frequency"] = _ranged(ev, "sine_frequency", "frequency", w, 0.0)
        elif action == "speed":
            e["value"] = _ranged(ev, "value", "speed", w)
        elif action == "speed_ramp":
            e["value"] = _ranged(ev, "value", "speed", w)
            e["ramp"] = _ranged(ev, "ramp", "time", w)
            if e["ramp"] <= 0:
                raise ConfigError(f"{w}.ramp must be > 0 s")
        elif action == "tension":
            e["value"] = _ranged(ev, "value", "force", w)
        elif action == "mode":
            try:
                e["value"] = Mode(ev.get("value"))
            except ValueError:
                raise ConfigError(f"{w}.value: unknown mode {ev.get('value')!r}") from None
        events.append(e)
    expect = []
    for i, ex in enumerate(_tables(data, "expect", where)):
        w = f"{where}.expect[{i}]"
        check = ex.get("check")
        if check not in CHECKS:
            raise ConfigError(f"{w}.check must be one of {', '.join(CHECKS)} (got {check!r})")
        _check_keys(ex, ("check", *_CHECK_KEYS[check]), f"{w} ({check})")
        c: dict[str, Any] = {"check": check}
        if check in ("event_within", "no_event"):
            event = ex.get("event")
            if not isinstance(event, str) or event not in LOOP_EVENTS:
                raise ConfigError(
                    f"{w}.event must name a loop event{_nearest(str(event), LOOP_EVENTS)} "
                    f"(got {event!r}; known: {', '.join(LOOP_EVENTS)})"
                )
            c["event"] = event
            c["after"] = _ranged(ex, "after", "time", w, 0.0)
            if c["after"] >= duration:
                raise ConfigError(
                    f"{w}.after = {ex.get('after')!r} is not before the end of the run "
                    f"({duration:g} s): the check could never fail"
                )
            if check == "event_within":
                c["within"] = _ranged(ex, "within", "time", w)
                if c["after"] + c["within"] > duration:
                    raise ConfigError(
                        f"{w}: the window after + within ends after the run ({duration:g} s)"
                    )
        elif check == "max_abs_error":
            c["limit"] = _ranged(ex, "limit", "length", w, kind="tolerance")
            c["from"] = _ranged(ex, "from", "time", w, 0.0)
            c["to"] = _ranged(ex, "to", "time", w, duration)
            if not c["from"] < c["to"] <= duration:
                raise ConfigError(f"{w}: need from < to <= the duration ({duration:g} s)")
        elif check == "settles":
            c["after"] = _ranged(ex, "after", "time", w)
            c["within"] = _ranged(ex, "within", "time", w)
            c["tolerance"] = _ranged(ex, "tolerance", "length", w, kind="tolerance")
            c["to"] = _ranged(ex, "to", "time", w, duration)
            if not c["after"] + c["within"] < c["to"] <= duration:
                raise ConfigError(
                    f"{w}: need after + within < to <= the duration ({duration:g} s)"
                )
        elif check == "rejected_frames":
            m = ex.get("min", 1)
            if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= 1_000_000:
                raise ConfigError(f"{w}.min must be an integer in 1..1000000 (got {m!r})")
            c["min"] = m
        expect.append(c)
    if not expect:
        raise ConfigError(f"{where}: a scenario needs at least one [[expect]]")
    return Scenario(
        name=name,
        description=description,
        duration=duration,
        profile=profile,
        noise=noise,
        disturbance=_disturbance(rig.get("disturbance", False), where),
        fidelity=fidelity,
        loop=loop,
        events=sorted(events, key=lambda e: e["at"]),
        expect=expect,
        source=str(p),
    )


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


# -- executing: the scenario as a plan -----------------------------------------------------------


class _Script:
    """The scenario's events as an ``on_cycle`` hook of the guide loop."""

    def __init__(self, sc: Scenario, speed: float, tension: float) -> None:
        self.pending = list(sc.events)
        self.speed, self.tension = speed, tension
        self.offset = 0.0
        self.offset_sine: tuple[float, float, float] = (0.0, 0.0, 0.0)  # amp, f, t0
        self.point_sine: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.base_point = 0.0
        self.ramp: tuple[float, float, float, float] | None = None  # t0, t1, v0, v1
        self.counter = 0
        self.last_web: tuple[float, float, float] | None = None

    def __call__(self, loop: GuideLoop, t: float) -> None:
        while self.pending and t >= self.pending[0]["at"]:
            self._start(loop, self.pending.pop(0), t)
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

    def _start(self, loop: GuideLoop, ev: dict[str, Any], t: float) -> None:
        a = ev["action"]
        if a == "fault":
            self.counter = (self.counter + 1) % 256
            loop.link.send(
                "SimControl",
                SimControl.inject(
                    ev["fault"], self.counter, ev["channel"], round(ev["duration"] * 1000)
                ),
            )
        elif a == "clear_faults":
            loop.link.send("SimControl", SimControl.clear_faults(1))
        elif a == "guide_point":
            self.base_point = ev["value"]
            self.point_sine = (ev["sine_amplitude"], ev["sine_frequency"], t)
        elif a == "upstream":
            self.offset = ev["value"]
            self.offset_sine = (ev["sine_amplitude"], ev["sine_frequency"], t)
        elif a == "speed":
            self.speed = ev["value"]
        elif a == "speed_ramp":
            self.ramp = (t, t + ev["ramp"], self.speed, ev["value"])
        elif a == "tension":
            self.tension = ev["value"]
        elif a == "mode":
            loop.set_mode(ev["value"])


@dataclass(frozen=True)
class CheckResult:
    """One expectation and its outcome."""

    check: str
    passed: bool
    detail: str
    spec: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        spec = {
            k: (str(v) if not isinstance(v, int | float | str | bool) else v)
            for k, v in self.spec.items()
        }
        return {"check": self.check, "passed": self.passed, "detail": self.detail, **spec}


@dataclass
class ScenarioResult:
    """A scenario's verdict, the record it was judged on, and its files."""

    name: str
    passed: bool
    checks: list[CheckResult]
    record: LoopRecord | None
    trace: str | None = None
    error: str | None = None
    link_rejected: int = 0

    def to_dict(self) -> dict[str, Any]:
        """The entry of ``hil bench --json``."""
        return {
            "name": self.name,
            "passed": self.passed,
            "checks": [c.to_dict() for c in self.checks],
            "trace": self.trace,
            "error": self.error,
            "events": [] if self.record is None else self.record.events,
        }


def evaluate(
    sc: Scenario, rec: LoopRecord, rate_hz: float, limits: tuple[float, float], link_rejected: int
) -> list[CheckResult]:
    """Judge a loop record against the scenario's expectations."""
    out = []
    events = rec.events
    for c in sc.expect:
        kind = c["check"]
        if kind == "event_within":
            times = [e["t"] for e in events if e["name"] == c["event"] and e["t"] >= c["after"]]
            ok = bool(times) and times[0] - c["after"] <= c["within"] + 0.5 / rate_hz
            detail = (
                f"{c['event']} at {times[0]:.3f} s ({(times[0] - c['after']) * 1e3:.0f} ms "
                f"after {c['after']:.3f} s; limit {c['within'] * 1e3:.0f} ms)"
                if times
                else f"no {c['event']} after {c['after']:.3f} s"
            )
        elif kind == "no_event":
            times = [e["t"] for e in events if e["name"] == c["event"] and e["t"] >= c["after"]]
            ok = not times
            detail = "none" if ok else f"{c['event']} at {times[0]:.3f} s"
        elif kind == "max_abs_error":
            m = (rec.t >= c["from"]) & (rec.t <= c["to"]) & np.isfinite(rec.y)
            peak = float(np.max(np.abs(rec.error[m]))) if np.any(m) else math.inf
            ok = peak <= c["limit"]
            detail = f"max |error| {peak * 1e3:.4f} mm (limit {c['limit'] * 1e3:.4f} mm)"
        elif kind == "settles":
            m = (rec.t >= c["after"] + c["within"]) & (rec.t <= c["to"]) & np.isfinite(rec.y)
            peak = float(np.max(np.abs(rec.error[m]))) if np.any(m) else math.inf
            ok = peak <= c["tolerance"]
            detail = (
                f"|error| <= {peak * 1e3:.4f} mm from {c['within'] * 1e3:.0f} ms after "
                f"{c['after']:.3f} s (tolerance {c['tolerance'] * 1e3:.4f} mm)"
            )
        elif kind == "no_lost_log_records":
            expected = round(sc.duration * rate_hz)
            n = rec.t.size
            gaps = int(np.sum(np.diff(rec.t) > 1.5 / rate_hz)) if n > 1 else 0
            ok = n >= expected - 1 and gaps == 0
            detail = f"{n} cycle records of {expected}, {gaps} gaps"
        elif kind == "rejected_frames":
            ok = link_rejected >= c["min"]
            detail = f"{link_rejected} frames refused and counted by the link (min {c['min']})"
        else:  # within_limits
            lo, hi = limits
            cmd = rec.command[np.isfinite(rec.command)]
            ok = bool(np.all(cmd >= lo - 1e-9) and np.all(cmd <= hi + 1e-9))
            detail = (
                f"command {cmd.min() * 1e3:.3f} .. {cmd.max() * 1e3:.3f} mm within "
                f"{lo * 1e3:.3f} .. {hi * 1e3:.3f} mm"
            )
        out.append(CheckResult(kind, bool(ok), detail, dict(c)))
    return out


def scenario_plan(
    sc: Scenario, loop_config: LoopConfig, controller: Any, holder: dict[str, Any]
) -> Generator[Msg, Any, LoopRecord]:
    """The scenario as a plan: header, the guide loop with the script, the record."""
    yield open_run(
        {
            "kind": "hil bench",
            "scenario": sc.name,
            "description": sc.description,
            "source": sc.source,
            "duration_s": sc.duration,
            "rig": sc.profile,
            "noise": sc.noise,
            "disturbance": sc.disturbance,
        }
    )
    script = _Script(sc, holder["speed"], holder["tension"])

    def on_cycle(loop: GuideLoop, t: float) -> None:
        holder["loop"] = loop
        script(loop, t)

    rec: LoopRecord = yield run_loop(LoopRun(controller, loop_config, sc.duration, on_cycle))
    yield save({"scenario": sc.name, "cycles": int(rec.t.size), "events": len(rec.events)})
    yield close_run("complete")
    return rec


def output_path(out: Path, name: str, suffix: str) -> Path:
    """``out/name+suffix``, refused unless it stays inside ``out``.

    Raises
    ------
    ConfigError
        If ``name`` is not a plain file name or the path would leave ``out``.
    """
    if not _NAME_RE.fullmatch(name):
        raise ConfigError(f"output name {name!r} is not a plain file name")
    base = out.resolve()
    path = (base / f"{name}{suffix}").resolve()
    if path.parent != base:
        raise ConfigError(f"output {name + suffix!r} would be written outside {out}")
    return path


def _trace(res: ScenarioResult, sc: Scenario, path: Path, opener: Opener = open) -> str:
    rec = res.record
    assert rec is not None
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(8, 5.5))
    ax1.plot(rec.t, rec.error * 1e3, lw=0.8, label="web error at the sensor")
    ax1.set_ylabel("error (mm)")
    ax2.plot(rec.t, rec.command * 1e3, lw=0.8, label="stroke command")
    ax2.plot(rec.t, rec.stroke * 1e3, lw=0.8, label="slider stroke")
    ax2.set_ylabel("guide (mm)")
    ax2.set_xlabel("time (s)")
    for ev in rec.events:
        for ax in (ax1, ax2):
            ax.axvline(ev["t"], color="r", lw=0.6, alpha=0.6)
        ax1.annotate(
            ev["name"],
            (ev["t"], 0),
            xycoords=("data", "axes fraction"),
            rotation=90,
            fontsize=7,
            va="bottom",
            color="r",
        )
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    verdict = "PASS" if res.passed else "FAIL"
    ax1.set_title(f"{sc.name}: {verdict}")
    fig.tight_layout()
    save_figure(fig, path, dpi=100, opener=opener)
    return str(path)


def _run_inproc(
    sc: Scenario,
    profile: Any,
    cfg: LoopConfig,
    controller: Any,
    holder: dict[str, Any],
    kind: str = "inproc",
) -> tuple[Any, int]:
    """The scenario on the virtual rig in this process (lockstep; ``inproc``, codec-free,
    the default, or ``inproc-codec``)."""
    from firmware_sim.inproc import open_inproc_rig  # the virtual rig, as the CLI starts it

    disturbances: bool | list[str] = (
        sc.disturbance if isinstance(sc.disturbance, bool) else list(sc.disturbance)
    )
    with open_inproc_rig(
        profile,
        seed=1,
        fidelity=sc.fidelity,
        noise=sc.noise,
        disturbances=disturbances,
        kind=kind,
    ) as ip:
        runner = Runner(ip.link, profile, clock="lockstep", stepper=ip.clock.stepper)
        rec = runner.run(scenario_plan(sc, cfg, controller, holder))
        return rec, sum(ip.link.stats.rx_rejected.values())


def _run_subprocess(
    sc: Scenario,
    profile: Any,
    cfg: LoopConfig,
    controller: Any,
    holder: dict[str, Any],
    link: str,
    realtime: bool,
    profile_override: str | None,
    extra: list[str],
) -> tuple[Any, int]:
    """The scenario on a firmware-sim subprocess through ``link``."""
    with VirtualRig(
        link,
        rig=profile_override or sc.profile,
        clock="realtime" if realtime else "lockstep",
        fidelity=sc.fidelity,
        extra_args=extra,
    ) as rig:
        lc = rig.link_config()
        kind = lc.pop("kind")
        links: list[Any] = []

        def factory() -> Any:
            new = open_link(kind, **lc)
            links.append(new)
            return new

        runner = Runner(
            factory(),
            profile,
            clock="realtime" if realtime else "lockstep",
            link_factory=factory,
        )
        try:
            rec = runner.run(scenario_plan(sc, cfg, controller, holder))
            return rec, sum(sum(ln.stats.rx_rejected.values()) for ln in links)
        finally:
            for ln in links:
                ln.shutdown()


def run_scenario(
    sc: Scenario,
    out: Path,
    *,
    link: str | None = None,
    realtime: bool = False,
    profile_override: str | None = None,
    opener: Opener = open,
) -> ScenarioResult:
    """Run one scenario on a fresh virtual rig; write its trace; return the verdict.

    ``opener`` opens the trace's temporary file (see :func:`guidectl.plots.save_figure`).
    """
    trace_path = output_path(out, sc.name, ".png")
    if link is None:  # in lockstep the virtual rig runs in this process by default
        link = "socketcand" if realtime else "inproc"
    if link in ("inproc", "inproc-codec") and realtime:
        raise ConfigError("the in-process virtual rig runs in lockstep only")
    profile = load_profile(profile_override or sc.profile)
    extra = ["--seed", "1"]
    if not sc.noise:
        extra.append("--no-noise")
    if sc.disturbance is False:
        extra.append("--no-disturbance")
    elif isinstance(sc.disturbance, list):
        extra += ["--disturbances", ",".join(sc.disturbance)]
    design = design_for_profile(profile)
    controller = design.controller()
    cfg = LoopConfig(**{"sensor_timeout": profile.sensors_timeout, **sc.loop})
    holder: dict[str, Any] = {"speed": profile.machine_speed, "tension": profile.machine_tension}
    try:
        if link in ("inproc", "inproc-codec"):
            rec, rejected = _run_inproc(sc, profile, cfg, controller, holder, link)
        else:
            rec, rejected = _run_subprocess(
                sc, profile, cfg, controller, holder, link, realtime, profile_override, extra
            )
    except (GuidectlError, OSError) as exc:
        log.error("scenario %s could not run: %s", sc.name, exc)
        return ScenarioResult(sc.name, False, [], None, error=str(exc))
    loop = holder.get("loop")
    limits = loop.limits if loop is not None else (-math.inf, math.inf)
    checks = evaluate(sc, rec, cfg.rate_hz, limits, rejected)
    res = ScenarioResult(
        sc.name, all(c.passed for c in checks), checks, rec, link_rejected=rejected
    )
    res.trace = _trace(res, sc, trace_path, opener)
    return res


def run_bench(
    scenarios: Iterable[str | Path],
    out: str | Path,
    *,
    link: str | None = None,
    realtime: bool = False,
    profile: str | None = None,
    on_result: Callable[[ScenarioResult], None] | None = None,
    opener: Opener = open,
) -> list[ScenarioResult]:
    """Run scenario files (or directories of them); write ``report.json`` as it goes.

    Every file is written atomically (complete or absent); ``opener`` opens the
    temporary files (default :func:`open`; tests pass one that fails like a full disk).
    Two scenarios with the same name are refused (their traces would collide).
    """
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    for s in scenarios:
        p = Path(s)
        paths.extend(sorted(p.glob("*.toml")) if p.is_dir() else [p])
    parsed = [load_scenario(p) for p in paths]  # all errors before anything runs
    seen: dict[str, str] = {}
    for sc in parsed:
        if sc.name in seen:
            raise ConfigError(
                f"{sc.source}: scenario name {sc.name!r} is also used by {seen[sc.name]}"
            )
        seen[sc.name] = sc.source
        output_path(out_dir, sc.name, ".png")
    results: list[ScenarioResult] = []
    for sc in parsed:
        res = run_scenario(
            sc, out_dir, link=link, realtime=realtime, profile_override=profile, opener=opener
        )
        results.append(res)
        report = {"scenarios": [r.to_dict() for r in results], "out": str(out_dir)}
        atomic_write_text(
            out_dir / "report.json", json.dumps(report, indent=2, default=str), opener=opener
        )
        if on_result is not None:
            on_result(res)
    return results
