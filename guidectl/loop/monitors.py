"""Fault monitors of the guide loop: each one detector, each emitting named events.

A monitor sees the cycle's :class:`~guidectl.port.RigInputs` (and what it needs of the
loop's state), keeps its own small state, and says through ``emit(name, detail)`` when
its fault starts and ends. :attr:`active` is the fault's present state. What a fault does
to the command is decided in one place, :mod:`guidectl.loop.policy`.

=====================  =====================================  ===========================
monitor                fault (event)                          recovery (event)
=====================  =====================================  ===========================
:class:`LinkMonitor`   ``link_lost``: transport failed, no    ``link_recovered`` after
                       frame for ``link_timeout``, or a       ``recover_cycles`` cycles
                       lockstep step not acknowledged         with fresh frames
:class:`WebMonitor`    ``web_lost``: guiding head(s) stale,   ``web_recovered`` after
                       ``no_web`` or ``fault``                ``recover_cycles`` samples
:class:`StuckMonitor`  ``sensor_stuck``: reading frozen       ``sensor_unstuck``
                       while the command moves
:class:`SaturationMonitor` ``sensor_saturated``               ``sensor_unsaturated``
:class:`ActuatorMonitor`  ``actuator_fault``: the slider      ``actuator_retry`` after
                       does not follow the expected servo     ``actuator_retry`` s
                       response (``actuator_limit`` at an
                       end stop is not a fault)
:class:`RigMonitor`    ``rig_fault``: the rig's heartbeat     ``rig_recovered`` once the
                       says ``fault`` (its drive is off)      rig runs again
:class:`FeedbackMonitor` ``feedback_implausible``: a head     ``feedback_plausible`` after
                       beyond its band or a stroke beyond     ``recover_cycles`` cycles
                       the travel, or frames that jump more   with no refused frame
                       than a genuine step would (two
                       sources on the bus)
=====================  =====================================  ===========================
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from guidectl.port import RigInputs
from guidectl.protocol.messages import EdgeStatus, NodeState, SliderStatus

__all__ = [
    "ActuatorMonitor",
    "Emit",
    "FeedbackMonitor",
    "GuideSample",
    "LinkMonitor",
    "RigMonitor",
    "SaturationMonitor",
    "StuckMonitor",
    "WebMonitor",
]

Emit = Callable[[str, str], None]
"""``emit(event_name, detail)``."""


@dataclass(slots=True)
class GuideSample:
    """The web position at the guiding head(s) this cycle (the sample filter's output).

    ``y`` is ``None`` when no head is usable; ``status`` is ``valid``, ``saturated``, the
    bad status of a head (``no_web``, ``fault``) or ``stale``; ``age`` the youngest
    head's age in cycles; ``fresh`` whether any used head brought a new sample.
    """

    y: float | None
    status: str
    age: int
    fresh: bool
    t_rx: float = 0.0


_USABLE = (EdgeStatus.VALID, EdgeStatus.SATURATED)


def guide_sample(inputs: RigInputs, heads: tuple[int, ...], timeout_cycles: int) -> GuideSample:
    """Average the usable guiding heads (1-based indices) of ``inputs``."""
    if len(heads) == 1:  # the common case, edge guiding: no lists, no generators
        h = inputs.heads[heads[0] - 1]
        if h.position is not None and h.age <= timeout_cycles and h.status in _USABLE:
            status = "saturated" if h.status == EdgeStatus.SATURATED else "valid"
            return GuideSample(h.position, status, h.age, h.fresh, h.t_rx)
    samples = [inputs.heads[i - 1] for i in heads]
    usable = [
        h
        for h in samples
        if h.position is not None and h.age <= timeout_cycles and h.status in _USABLE
    ]
    age = min(h.age for h in samples)
    if not usable:
        bad = [str(h.status) for h in samples if h.status in (EdgeStatus.NO_WEB, EdgeStatus.FAULT)]
        return GuideSample(None, bad[0] if bad else "stale", age, False)
    status = "saturated" if any(h.status == EdgeStatus.SATURATED for h in usable) else "valid"
    y = sum(h.position for h in usable) / len(usable)  # type: ignore[misc]
    fresh = any(h.fresh for h in usable)
    return GuideSample(y, status, age, fresh, max(h.t_rx for h in usable))


class LinkMonitor:
    """``link_lost`` / ``link_recovered`` (see the module table)."""

    def __init__(self, link_timeout: float, recover_cycles: int, emit: Emit) -> None:
        self.link_timeout = link_timeout
        self.recover_cycles = recover_cycles
        self.emit = emit
        self.active = False
        self._last_fresh: float | None = None
        self._recover = 0

    def update(self, t: float, inputs: RigInputs) -> bool:
        """Update from this cycle's inputs; ``True`` on the cycle the link recovers."""
        if inputs.link_fresh and inputs.link_ok:
            self._last_fresh = t
        if self.active:
            if not (inputs.link_fresh and inputs.link_ok):
                return False
            self._recover += 1
            if self._recover < self.recover_cycles:
                return False
            self.active = False
            self.emit("link_recovered", "fresh data")
            return True
        if not inputs.link_ok:
            self.lose("link failed")
        elif self._last_fresh is None:
            if t > max(1.0, self.link_timeout):
                self.lose("no frames")
        elif t - self._last_fresh > self.link_timeout:
            self.lose("no frames")
        return False

    def lose(self, why: str) -> None:
        """Enter ``link_lost`` (also used when a lockstep step is not acknowledged)."""
        if not self.active:
            self.active = True
            self._recover = 0
            self.emit("link_lost", why)


class WebMonitor:
    """``web_lost`` / ``web_recovered``; start-up is not a fault until
    ``startup_timeout`` has passed without any guiding sample."""

    def __init__(self, recover_cycles: int, startup_timeout: float, emit: Emit) -> None:
        self.recover_cycles = recover_cycles
        self.startup_timeout = startup_timeout
        self.emit = emit
        self.active = False
        self._seen = False
        self._recover = 0

    def update(self, t: float, g: GuideSample) -> None:
        if g.y is not None:
            self._seen = True
        if g.y is None and not self._seen and t < self.startup_timeout:
            return
        if g.y is None or g.status in ("no_web", "fault"):
            if not self.active:
                self.active = True
                self._recover = 0
                self.emit("web_lost", f"guiding sensor {g.status}, {g.age} cycles old")
        elif self.active:
            self._recover += 1
            if self._recover >= self.recover_cycles:
                self.active = False
                self.emit("web_recovered", "")


class StuckMonitor:
    """``sensor_stuck``: the guiding reading stays bit-identical for ``stuck_time`` while
    the command moves by more than ``command_change`` (the web must respond to the
    guide; a frozen head does not). Rests while the slider is held by an end stop."""

    def __init__(self, stuck_time: float, command_change: float, emit: Emit) -> None:
        self.stuck_time = stuck_time
        self.command_change = command_change
        self.emit = emit
        self.active = False
        self._value: float | None = None
        self._since = 0.0
        self._command = 0.0

    def update(self, t: float, y: float | None, command: float, at_limit: bool) -> None:
        if y is None:
            self._value = None
            return
        if self._value is None or y != self._value:
            if self.active:
                self.active = False
                self.emit("sensor_unstuck", "guiding reading moves again")
            self._value, self._since, self._command = y, t, command
            return
        if at_limit:
            self._since, self._command = t, command
            return
        moved = abs(command - self._command)
        if not self.active and t - self._since >= self.stuck_time and moved > self.command_change:
            self.active = True
            self.emit(
                "sensor_stuck",
                f"reading frozen at {y * 1e3:.3f} mm for {t - self._since:.2f} s while the "
                f"command moved {moved * 1e3:.2f} mm",
            )


class SaturationMonitor:
    """``sensor_saturated``: a guiding head reports the edge beyond its proportional band
    (the policy then slews the guide at a reduced rate: limited correction)."""

    def __init__(self, emit: Emit) -> None:
        self.emit = emit
        self.active = False

    def update(self, g: GuideSample) -> None:
        sat = g.y is not None and g.status == "saturated"
        if sat != self.active:
            self.active = sat
            self.emit("sensor_saturated" if sat else "sensor_unsaturated", "")


class ActuatorMonitor:
    """``actuator_fault``: the slider does not follow the servo response expected from
    the commands (a first-order lag with the servo's time constant and rate limit) by
    more than ``fault_error`` for ``fault_time``; the drive is switched off and re-enabled
    after ``retry`` s. An end stop (``left_limit`` / ``right_limit``) is reported as
    ``actuator_limit`` and is not a fault."""

    def __init__(
        self,
        servo_tau: float,
        max_rate: float,
        fault_error: float,
        fault_time: float,
        retry: float,
        emit: Emit,
    ) -> None:
        self.servo_tau = servo_tau
        self.max_rate = max_rate
        self.fault_error = fault_error
        self.fault_time = fault_time
        self.retry = retry
        self.emit = emit
        self.active = False
        self.at_limit = False
        self.expected = 0.0
        self._since: float | None = None
        self._stopped_at = 0.0

    def update(self, t: float, stroke: float, status: SliderStatus | None, off: bool) -> bool:
        """Check the slider; ``off``: the loop does not drive it (mode off, rig fault).
        ``True`` on the cycle the drive is to be re-enabled after a fault."""
        at_limit = status in (SliderStatus.LEFT_LIMIT, SliderStatus.RIGHT_LIMIT)
        if at_limit != self.at_limit:
            self.at_limit = at_limit
            self.emit(
                "actuator_limit" if at_limit else "actuator_off_limit",
                f"slider {status} at {stroke * 1e3:.3f} mm",
            )
        if self.active:
            if t - self._stopped_at >= self.retry:
                self.active = False
                self._since = None
                self.expected = stroke
                self.emit("actuator_retry", "re-enabling the servo at the present stroke")
                return True
            return False
        if at_limit or off:
            # an end stop holds the slider; a drive not driven follows nothing
            self.expected = stroke
            self._since = None
            return False
        following = abs(stroke - self.expected) <= self.fault_error
        if following and status != SliderStatus.FAULT:
            self._since = None
        elif self._since is None:
            self._since = t
        elif t - self._since >= self.fault_time:
            self.active = True
            self._stopped_at = t
            where = f"slider at {stroke * 1e3:.3f} mm, expected {self.expected * 1e3:.3f} mm"
            why = (
                f"the drive reports fault ({where})"
                if following
                else f"{where}: off by more than {self.fault_error * 1e3:.3g} mm "
                f"for {self.fault_time:g} s"
            )
            self.emit("actuator_fault", why)
        return False

    def expect(self, command: float, enabled: bool, stroke: float, dt: float) -> None:
        """Advance the expected servo response by one cycle of ``command``."""
        if not enabled:
            self.expected = stroke
            return
        target = self.expected + (command - self.expected) * (1 - math.exp(-dt / self.servo_tau))
        step = self.max_rate * dt
        self.expected = min(max(target, self.expected - step), self.expected + step)


class RigMonitor:
    """``rig_fault``: the rig's own heartbeat reports ``fault`` (its firmware disabled
    the drive, e.g. its heartbeat watchdog tripped). The loop then commands the drive off
    for ``off_time`` and asks for it again with an Enable 0 -> 1 edge (the firmware's
    re-enable rule, docs/protocol.md); ``rig_recovered`` once the rig runs again."""

    def __init__(self, off_time: float, emit: Emit) -> None:
        self.off_time = off_time
        self.emit = emit
        self.active = False
        self._since = 0.0

    def update(self, t: float, state: NodeState | None) -> bool:
        """``True`` on the cycle the rig runs again after a fault."""
        fault = state == NodeState.FAULT
        if fault and not self.active:
            self.active = True
            self._since = t
            self.emit("rig_fault", "the rig reports fault: its drive is disabled")
        elif self.active and not fault:
            self.active = False
            self.emit("rig_recovered", f"rig {state}")
            return True
        return False

    def enable_now(self, t: float) -> bool:
        """While in fault: ``False`` for ``off_time`` (drive off), then ``True`` (the
        Enable edge), alternating every ``off_time`` until the rig runs again."""
        if not self.active:
            return True
        return int((t - self._since) / self.off_time) % 2 == 1


class FeedbackMonitor:
    """``feedback_implausible`` / ``feedback_plausible`` (see the module table).

    The port refuses implausible frames one by one (:class:`guidectl.link.port.LinkPort`);
    this monitor turns them into a fault the policy acts on (the guide holds). A reading
    beyond a head's band or the slider's travel is a fault at once. Jumps are a fault
    when more come than a genuine step brings (the port believes a sender after
    ``tolerated // 2`` refusals in a row): more than ``tolerated`` in ``window`` cycles is
    two sources on the bus, or a sensor gone wild.

    Parameters
    ----------
    window : int
        Cycles over which refused jumps are counted.
    tolerated : int
        Refused jumps in the window that are still a genuine step.
    recover_cycles : int
        Cycles with no refused frame before ``feedback_plausible``.
    emit : callable
        ``emit(name, detail)``.
    """

    def __init__(self, window: int, tolerated: int, recover_cycles: int, emit: Emit) -> None:
        self.window = window
        self.tolerated = tolerated
        self.recover_cycles = recover_cycles
        self.emit = emit
        self.active = False
        self._seen = 0
        self._recent: deque[int] = deque(maxlen=window)
        self._sum = 0
        self._clean = 0

    def update(self, inputs: RigInputs) -> None:
        """Update from this cycle's snapshot."""
        count = inputs.implausible
        new = max(0, count - self._seen)
        self._seen = count
        if len(self._recent) == self.window:
            self._sum -= self._recent[0]
        self._recent.append(new)
        self._sum += new
        if new == 0:
            if self.active:
                self._clean += 1
                if self._clean >= self.recover_cycles:
                    self.active = False
                    self.emit("feedback_plausible", f"no refused frame for {self._clean} cycles")
            return
        self._clean = 0
        what = inputs.implausible_what
        if not self.active and (what.endswith(":range") or self._sum > self.tolerated):
            self.active = True
            self.emit(
                "feedback_implausible",
                f"{what}; {self._sum} frames refused in the last {len(self._recent)} cycles",
            )
