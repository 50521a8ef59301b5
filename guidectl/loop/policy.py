"""The mode/limit policy: from the mode and the active faults to one command a cycle.

One place decides what drives the slider (:class:`Source`), applies the limits -- travel,
the roller-angle limit of the slack-edge critical angle (Eq. 2.4.20) for the present
tension, the end stop the slider is held by, and the servo's rate (reduced while the
guiding head is saturated) -- and keeps the controller bumpless:

* while the controller does not drive the slider it is told the command actually sent
  (``controller.manual``), so its output tracks it;
* on the cycle it takes over again (a mode change, a fault's recovery) it is started
  from the present command and the present error (``controller.automatic``): no kick;
* while it drives, anti-windup sees the command after every limit (``controller.track``).

=====================================================  ==============================
condition (first that holds)                           source
=====================================================  ==============================
mode off, actuator fault, rig fault (drive off phase)  ``off``: drive disabled
mode servo-centre, or web lost with ``stale_action``   ``centre``: to mid-stroke
centre
web lost, sensor stuck, rig fault (Enable edge phase)  ``hold``: keep the command
implausible feedback                                   ``hold``
mode manual                                            ``manual``: jog at ``jog_speed``
mode auto                                              ``auto``: the controller
=====================================================  ==============================
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from guidectl.design.controller import Controller
from guidectl.errors import PhysicsInputError
from guidectl.loop.config import LoopConfig, Mode, StaleAction
from guidectl.physics import static
from guidectl.physics.kinematics import DoubleSlider
from guidectl.port import RigCommand
from guidectl.protocol.messages import ActuatorMode
from guidectl.rig.profile import RigProfile

__all__ = ["STOP_MARGIN", "AngleLimits", "Faults", "ModePolicy", "Source"]

STOP_MARGIN = 1e-4
"""How far (m) a command may lead the slider into an end stop; a larger gap counts as
the stop holding the slider back (anti-windup tracks the stroke then)."""


class Source(enum.StrEnum):
    """What drives the slider this cycle."""

    OFF = "off"
    CENTRE = "centre"
    HOLD = "hold"
    MANUAL = "manual"
    AUTO = "auto"


@dataclass(slots=True)
class Faults:
    """The monitors' present states, as the policy needs them."""

    web_lost: bool = False
    stuck: bool = False
    saturated: bool = False
    actuator: bool = False
    rig_fault: bool = False
    rig_off: bool = False
    at_limit: bool = False
    implausible: bool = False


class AngleLimits:
    """Command limits: the travel, intersected with the slack-edge critical roller angle
    (Eq. 2.4.20) for the web at the present tension, through the double slider."""

    def __init__(self, profile: RigProfile, guide: DoubleSlider, config: LoopConfig) -> None:
        self.profile = profile
        self.guide = guide
        self.enabled = config.angle_limit
        self.margin = config.angle_margin
        self.travel = profile.guide_max_stroke
        self.tension = float("nan")
        self.lo, self.hi = -self.travel, self.travel

    def update(self, speed: float, tension: float) -> bool:
        """Recompute when the tension moved by more than 1 %; ``True`` if recomputed."""
        if abs(tension - self.tension) <= 0.01 * self.tension:
            return False
        lo, hi = -self.travel, self.travel
        if self.enabled and tension > 0:
            p = self.profile
            span = p.entering_span(speed=max(speed, 1e-3), tension=tension)
            w_over_l = p.web_width / p.spans_entering
            try:
                theta = self.margin * float(
                    static.critical_angle(span.KeL, w_over_l, span.shear_parameter)
                )
            except PhysicsInputError:  # a tension so small that KL underflows to 0
                theta = 0.0  # the slack web's limit, as the trend towards it says
            # the mechanism's own reach bounds the angle too (asymmetric double slider): an
            # angle the travel cannot reach leaves the travel as the limit, never a stroke
            # converted back from the reach's own angle (a hair past it in floating point)
            if theta < float(self.guide.roller_angle(self.travel)):
                hi = min(hi, float(self.guide.stroke(theta)))
            if theta < -float(self.guide.roller_angle(-self.travel)):
                lo = max(lo, float(self.guide.stroke(-theta)))
            lo, hi = min(max(lo, -self.travel), 0.0), max(min(hi, self.travel), 0.0)
        self.lo, self.hi = lo, hi
        self.tension = tension
        return True


class ModePolicy:
    """Modes, limits, anti-windup and bumpless transfer (see the module docstring).

    Parameters
    ----------
    controller : Controller
    limits : AngleLimits
    config : LoopConfig
    max_rate : float
        The servo's rate limit, m/s.
    """

    def __init__(
        self, controller: Controller, limits: AngleLimits, config: LoopConfig, max_rate: float
    ) -> None:
        self.controller = controller
        self.limits = limits
        self.config = config
        self.max_rate = max_rate
        self.command = 0.0
        self.source = Source.OFF
        self.engaged = False
        controller.limit(limits.lo, limits.hi)

    def update_limits(self, speed: float, tension: float) -> None:
        if self.limits.update(speed, tension):
            self.controller.limit(self.limits.lo, self.limits.hi)

    def reset(self, stroke: float) -> None:
        """Start again from the slider's stroke (after a link loss or an actuator retry),
        inside the limits (the reported stroke may be wrong or spoofed)."""
        self.command = self._within(stroke)

    def choose(self, mode: Mode, f: Faults) -> Source:
        """The source of this cycle's command (the module table)."""
        if mode == Mode.OFF or f.actuator or f.rig_off:
            return Source.OFF
        if mode == Mode.SERVO_CENTRE or (
            f.web_lost and self.config.stale_action == StaleAction.CENTRE
        ):
            return Source.CENTRE
        if f.web_lost or f.stuck or f.rig_fault or f.implausible:
            # a rig in fault is asked to re-enable at the present command (the Enable
            # edge), not driven by the controller until it runs again
            return Source.HOLD
        return Source.MANUAL if mode == Mode.MANUAL else Source.AUTO

    def step(
        self,
        source: Source,
        error: float | None,
        fresh: bool,
        stroke: float,
        f: Faults,
        speed: float,
        dt: float,
        upstream: float | None = None,
    ) -> RigCommand:
        """This cycle's command. ``error`` is the controller's input (dead band applied;
        ``None``: no usable guiding sample); ``fresh``: a new sample arrived."""
        self._engage(source == Source.AUTO, error)
        self.source = source
        cmd = self._raw(source, error, fresh, stroke, speed, dt, upstream)
        if source == Source.OFF:
            cmd = self._within(cmd)
            self.command = cmd
            self.controller.manual(cmd)
            return RigCommand(cmd, False, ActuatorMode.OFF)
        cmd = self._within(self._limit(cmd, stroke, f, dt))
        if self.engaged:
            # anti-windup on every limit (travel, angle, rate, and the slider's end stop)
            held = f.at_limit and abs(cmd - stroke) > STOP_MARGIN
            self.controller.track(stroke if held else cmd)
        else:
            self.controller.manual(cmd)
        self.command = cmd
        return RigCommand(cmd, True, ActuatorMode.POSITION)

    def _engage(self, engage: bool, error: float | None) -> None:
        if engage and not self.engaged:
            self.controller.automatic(command=self.command, error=error)
        self.engaged = engage

    def _raw(
        self,
        source: Source,
        error: float | None,
        fresh: bool,
        stroke: float,
        speed: float,
        dt: float,
        upstream: float | None,
    ) -> float:
        if source == Source.OFF:
            return stroke
        if source == Source.CENTRE:
            return 0.0
        if source == Source.MANUAL:
            return self.command + self.config.jog_speed * dt
        if source == Source.AUTO and fresh and error is not None:
            # the upstream head (y0) feeds the design's feed-forward (None: not fresh)
            return self.controller.update(error, speed, dt, upstream=upstream)
        # hold; or automatic without a new sample: hold rather than integrate an old error
        return self.command

    def _within(self, cmd: float) -> float:
        """The invariant, applied last to every command that leaves the loop: inside the
        present limits (travel and slack-edge angle), whatever the mode, the hold or the
        stroke the rig reported (a spoofed or wrong feedback of 30 mm must not become a set
        point of 30 mm; the rate limit yields to it). A non-finite command becomes the
        nearest safe one: centre."""
        lim = self.limits
        if not math.isfinite(cmd):
            return min(max(0.0, lim.lo), lim.hi)
        return min(max(cmd, lim.lo), lim.hi)

    def _limit(self, cmd: float, stroke: float, f: Faults, dt: float) -> float:
        lim = self.limits
        cmd = min(max(cmd, lim.lo), lim.hi)
        if f.at_limit:
            # at an end stop, command no further into it than the slider is: a command
            # left far beyond the stop would throw the slider there once it comes free
            cmd = max(cmd, stroke - STOP_MARGIN) if stroke < 0 else min(cmd, stroke + STOP_MARGIN)
        rate = self.max_rate * (self.config.saturated_rate_fraction if f.saturated else 1.0)
        step = rate * dt
        return min(max(cmd, self.command - step), self.command + step)
