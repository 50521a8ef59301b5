"""A scripted rig behind the rig port, for in-process tests of the loop's state machine.

:class:`FakeRig` is a small, transparent plant -- a servo that follows the command with a
first-order lag and a rate limit, and a web whose position at the guiding heads is
``gain * stroke + disturbance`` after a first-order lag -- plus knobs a test turns to
make the rig misbehave (a silent head, a head status, a frozen reading, a stalled
slider, an end stop, a dead link, a rig in fault). It records every command written.
It is deliberately not the firmware_sim plant: these tests are about the loop's logic.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from guidectl.port import HeadInput, RigCommand, RigInputs, SliderInput, WebInput
from guidectl.protocol.messages import EdgeStatus, NodeState, SliderStatus


@dataclass
class FakeRig:
    """A :class:`~guidectl.port.RigPort` with a toy plant and fault knobs."""

    dt: float = 1e-3
    servo_tau: float = 0.0053
    max_rate: float = 0.1
    web_tau: float = 0.05
    gain: float = 1.0
    speed: float = 7.62
    tension: float = 133.0
    disturbance: float = 0.0
    # knobs
    head_silent: bool = False
    head_status: EdgeStatus = EdgeStatus.VALID
    head_frozen: float | None = None
    slider_stalled: bool = False
    slider_status: SliderStatus = SliderStatus.OK
    link_dead: bool = False
    rig_state: NodeState = NodeState.RUNNING
    # state and records
    stroke: float = 0.0
    web: float = 0.0
    enabled: bool = False
    commands: list[RigCommand] = field(default_factory=list)
    writes_at: list[float] = field(default_factory=list)
    reconnects: int = 0
    closed: bool = False
    closed_with: RigCommand | None = None
    _last_cmd: RigCommand | None = None
    _age_head: int = 10**9
    _age_slider: int = 10**9

    def advance(self) -> None:
        """One rig cycle of the toy plant, driven by the last command."""
        cmd = self._last_cmd
        self.enabled = cmd is not None and cmd.enable and self.rig_state != NodeState.FAULT
        if self.enabled and not self.slider_stalled and cmd is not None:
            target = self.stroke + (cmd.stroke - self.stroke) * (
                1 - math.exp(-self.dt / self.servo_tau)
            )
            step = self.max_rate * self.dt
            self.stroke = min(max(target, self.stroke - step), self.stroke + step)
        goal = self.disturbance + self.gain * self.stroke
        self.web += (goal - self.web) * (1 - math.exp(-self.dt / self.web_tau))

    # -- RigPort --------------------------------------------------------------------------
    def read(self) -> RigInputs:
        self.advance()
        inputs = RigInputs()
        if self.link_dead:
            inputs.link_fresh = False
            return inputs
        inputs.link_fresh = True
        self._age_head = self._age_head + 1 if self.head_silent else 0
        self._age_slider = 0
        position = self.web if self.head_frozen is None else self.head_frozen
        for i in range(4):
            inputs.heads[i] = HeadInput(
                position, self.head_status, not self.head_silent, self._age_head, 0.0
            )
        inputs.slider = SliderInput(self.stroke, self.slider_status, True, 0)
        inputs.web = WebInput(self.speed, self.tension, True)
        inputs.rig_state = self.rig_state
        inputs.truth = (self.web, self.web, self.web)
        return inputs

    def write(self, t: float, command: RigCommand) -> None:
        self._last_cmd = command
        self.commands.append(command)
        self.writes_at.append(t)

    def reconnect(self) -> bool:
        self.reconnects += 1
        return False

    def describe(self) -> str:
        return "fake rig"

    def close(self, command: RigCommand | None = None) -> None:
        self.closed = True
        self.closed_with = command
