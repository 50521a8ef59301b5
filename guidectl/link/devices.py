"""The device contracts implemented on top of a :class:`~guidectl.link.base.RigLink`."""

from __future__ import annotations

from guidectl.errors import ConfigError
from guidectl.link.base import RigLink
from guidectl.link.contracts import Timed
from guidectl.protocol.messages import (
    EDGE_SENSOR_MESSAGES,
    ActuatorCommand,
    ActuatorMode,
    EdgeReading,
    SliderFeedback,
    WebStateReading,
)


class LinkEdgeSensor:
    """:class:`~guidectl.link.contracts.EdgeSensor` for head ``index``.

    1: input span (y0), 2: at the guide roller (yL), 3: exiting span, edge 1 (y2),
    4: exiting span, edge 2.
    """

    def __init__(self, link: RigLink, index: int) -> None:
        if index not in range(1, len(EDGE_SENSOR_MESSAGES) + 1):
            raise ConfigError(f"edge sensor index must be 1-4, got {index!r}")
        self.link = link
        self.message = EDGE_SENSOR_MESSAGES[index - 1]

    def read(self) -> Timed[EdgeReading] | None:
        latest = self.link.latest(self.message)
        if latest is None:
            return None
        return Timed(EdgeReading.from_signals(latest.signals), latest.t_rx)


class LinkActuator:
    """:class:`~guidectl.link.contracts.Actuator` over ActuatorCommand / SliderFeedback
    (the link stamps the command's rolling counter)."""

    def __init__(self, link: RigLink) -> None:
        self.link = link

    def command(
        self,
        stroke_m: float,
        velocity_m_s: float = 0.0,
        *,
        mode: ActuatorMode = ActuatorMode.POSITION,
        enable: bool = True,
    ) -> bool:
        cmd = ActuatorCommand(stroke_m, velocity_m_s, enable, ActuatorMode(mode))
        return self.link.send("ActuatorCommand", cmd)

    def feedback(self) -> Timed[SliderFeedback] | None:
        latest = self.link.latest("SliderFeedback")
        if latest is None:
            return None
        return Timed(SliderFeedback.from_signals(latest.signals), latest.t_rx)


class LinkWebState:
    """:class:`~guidectl.link.contracts.WebState` over the WebState message."""

    def __init__(self, link: RigLink) -> None:
        self.link = link

    def read(self) -> Timed[WebStateReading] | None:
        latest = self.link.latest("WebState")
        if latest is None:
            return None
        return Timed(WebStateReading.from_signals(latest.signals), latest.t_rx)
