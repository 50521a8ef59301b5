"""Device contracts: what the control loop needs from the rig, and nothing more.

Structural (``typing.Protocol``) so that the loop can be driven by a link
(:mod:`guidectl.link.devices`), by a test double, or by a pure simulation, without
inheriting from anything. Values are SI (m, m/s, N); ``t_rx`` is ``time.monotonic()``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar, runtime_checkable

from guidectl.protocol.messages import ActuatorMode, EdgeReading, SliderFeedback, WebStateReading

T_co = TypeVar("T_co", covariant=True)


@dataclass(frozen=True)
class Timed(Generic[T_co]):
    """A value with the monotonic time it was received."""

    value: T_co
    t_rx: float

    def age(self, now: float | None = None) -> float:
        return (time.monotonic() if now is None else now) - self.t_rx


@runtime_checkable
class EdgeSensor(Protocol):
    """One edge-position sensing head (y0, yL or y2)."""

    def read(self) -> Timed[EdgeReading] | None:
        """The latest sample, or ``None`` if none has arrived."""
        ...


@runtime_checkable
class Actuator(Protocol):
    """The guide's slider: take a command, report its stroke."""

    def command(
        self,
        stroke_m: float,
        velocity_m_s: float = 0.0,
        *,
        mode: ActuatorMode = ActuatorMode.POSITION,
        enable: bool = True,
    ) -> bool:
        """Send one command; ``False`` if it could not be queued (link not draining)."""
        ...

    def feedback(self) -> Timed[SliderFeedback] | None:
        """The latest stroke feedback, or ``None`` if none has arrived."""
        ...


@runtime_checkable
class WebState(Protocol):
    """Web transport: speed and tension."""

    def read(self) -> Timed[WebStateReading] | None:
        """The latest web state, or ``None`` if none has arrived."""
        ...
