"""The rig port: what the guide loop reads from the rig each cycle and what it writes.

The loop sees the world through one :class:`RigPort`: each cycle it reads one
:class:`RigInputs` snapshot (SI units, freshness, status enums) and writes one
:class:`RigCommand`. Everything below the port -- decoding, rolling counters, the
plausibility of each received frame, the controller heartbeat, reconnecting -- belongs to
the port's implementation, never to the loop:

* :class:`guidectl.link.port.LinkPort` -- a rig over a :class:`~guidectl.link.base.RigLink`
  (CAN, serial, the virtual rig in another process or in this one);
* a test fake (``tests/loop/fakes.py``) that scripts the inputs.

Modelled on bluesky's devices-as-protocols: structural typing, nothing to inherit.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from guidectl.protocol.messages import (
    ActuatorMode,
    EdgeStatus,
    NodeState,
    SliderStatus,
)

__all__ = [
    "HEADS",
    "HeadInput",
    "RigCommand",
    "RigInputs",
    "RigPort",
    "SliderInput",
    "WebInput",
]

HEADS = 4
"""Sensing heads: 1 input span (y0), 2 at the guide roller (yL), 3 and 4 the two edges
of the exiting span (y2)."""

NEVER = 10**9
"""``age`` of an input that never arrived, in cycles."""


@dataclass(slots=True)
class HeadInput:
    """One sensing head as the loop sees it this cycle.

    Attributes
    ----------
    position : float or None
        Last accepted web position, m (``None``: none yet).
    status : EdgeStatus or None
        Its status (``None``: none yet).
    fresh : bool
        A new sample was accepted since the last read.
    age : int
        Reads since the last accepted sample (0 when fresh; :data:`NEVER` if none).
    t_rx : float
        ``time.monotonic()`` when the accepted sample arrived (0.0 if none).
    """

    position: float | None = None
    status: EdgeStatus | None = None
    fresh: bool = False
    age: int = NEVER
    t_rx: float = 0.0


@dataclass(slots=True)
class SliderInput:
    """The guide's slider: stroke (m), status, freshness."""

    stroke: float | None = None
    status: SliderStatus | None = None
    fresh: bool = False
    age: int = NEVER


@dataclass(slots=True)
class WebInput:
    """Web transport: speed (m/s) and tension (N), from the last plausible WebState."""

    speed: float | None = None
    tension: float | None = None
    fresh: bool = False


@dataclass(slots=True)
class RigInputs:
    """One cycle's snapshot of the rig.

    Attributes
    ----------
    heads : list of HeadInput
        Heads 1..4 (index 0..3).
    slider : SliderInput
    web : WebInput
    rig_state : NodeState or None
        The rig's own heartbeat state (``fault``: the rig disabled its drive).
    link_ok : bool
        The transport is open and has not failed.
    link_fresh : bool
        A frame arrived since the last read (the link is alive).
    truth : tuple of float or None
        Virtual rig only: the true web position (m) at heads 1, 3 and 4, without
        noise, lag or mounting offset; ``None`` on a real rig.
    implausible : int
        Running count of the frames the port refused as implausible (a head beyond its
        band, a stroke beyond the travel, a jump no physics allows); it only grows.
    implausible_what : str
        ``"<message>:<reason>"`` of the last such frame (``""``: none yet).
    """

    heads: list[HeadInput] = field(default_factory=lambda: [HeadInput() for _ in range(HEADS)])
    slider: SliderInput = field(default_factory=SliderInput)
    web: WebInput = field(default_factory=WebInput)
    rig_state: NodeState | None = None
    link_ok: bool = True
    link_fresh: bool = False
    truth: tuple[float, float, float] | None = None
    implausible: int = 0
    implausible_what: str = ""


@dataclass(slots=True)
class RigCommand:
    """The one command of a cycle: slider set-point (m), drive enable, mode."""

    stroke: float
    enable: bool
    mode: ActuatorMode


@runtime_checkable
class RigPort(Protocol):
    """What the guide loop needs from a rig, and nothing more."""

    def read(self) -> RigInputs:
        """The snapshot for this cycle (freshness relative to the previous read)."""
        ...

    def write(self, t: float, command: RigCommand) -> None:
        """Send this cycle's command at loop time ``t`` (s); the port also sends what is
        due with it (the controller heartbeat)."""
        ...

    def reconnect(self) -> bool:
        """Try to re-open a lost transport (non-blocking; ``True`` once a new one is in
        use); a port that cannot reconnect returns ``False``."""
        ...

    def describe(self) -> str:
        """One line saying what rig this is."""
        ...

    def close(self, command: RigCommand | None = None) -> None:
        """Send ``command`` (the drive switched off) if possible, then release the
        transport (idempotent)."""
        ...
