"""Typed views of the rig's messages, in SI units.

The wire (rig.dbc) uses µm, µm/s, mm/s, 0.1 N, ms and µs; these dataclasses use metres,
m/s, N and seconds, and convert at this edge only. ``from_signals`` reads the dict that
:meth:`guidectl.protocol.codec.Codec.decode` returns, ``to_signals`` builds the dict
that :meth:`~guidectl.protocol.codec.Codec.encode` takes. Enumerations are
:class:`enum.StrEnum`, so a member compares equal to the DBC's choice name
(``EdgeStatus.VALID == "valid"``).

Lockstep time stays in integer microseconds (``advance_us``, ``sim_time_us``) so that
steps add up exactly; ``SimStatus.sim_time_s`` gives seconds.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, ClassVar

from guidectl.errors import ProtocolError

UM = 1e-6
"""One micrometre in metres."""
MM = 1e-3
"""One millimetre in metres."""

EDGE_SENSOR_MESSAGES = ("EdgeSensor1", "EdgeSensor2", "EdgeSensor3", "EdgeSensor4")
"""Edge sensing heads: input span y0, guide roller yL, exiting span y2 (edge 1), exiting
span y2 (edge 2, the opposite edge)."""

FAULT_CHANNELS = range(len(EDGE_SENSOR_MESSAGES) + 1)
"""``SimControl.FaultChannel`` values: 0 = every head, 1-4 = EdgeSensor1-4 (the DBC's range)."""


class EdgeStatus(StrEnum):
    VALID = "valid"
    SATURATED = "saturated"
    NO_WEB = "no_web"
    FAULT = "fault"


class SliderStatus(StrEnum):
    OK = "ok"
    LEFT_LIMIT = "left_limit"
    RIGHT_LIMIT = "right_limit"
    FAULT = "fault"


class ActuatorMode(StrEnum):
    OFF = "off"
    POSITION = "position"
    VELOCITY = "velocity"
    CENTRE = "centre"


class ExciterTarget(StrEnum):
    ERROR_INPUT_GUIDE = "error_input_guide"
    STEERING_GUIDE = "steering_guide"


class FrequencyRef(StrEnum):
    FIXED_HZ = "fixed_hz"
    LOCKED_OMEGA_T1 = "locked_omega_t1"


class NodeState(StrEnum):
    INIT = "init"
    READY = "ready"
    RUNNING = "running"
    FAULT = "fault"
    SHUTDOWN = "shutdown"


class SimCommand(StrEnum):
    ADVANCE = "advance"
    INJECT_FAULT = "inject_fault"
    CLEAR_FAULTS = "clear_faults"
    ENTER_LOCKSTEP = "enter_lockstep"
    LEAVE_LOCKSTEP = "leave_lockstep"


class FaultCode(StrEnum):
    NONE = "none"
    SENSOR_SILENCE = "sensor_silence"
    SENSOR_STUCK = "sensor_stuck"
    SLIDER_STALL = "slider_stall"
    ACTUATOR_SATURATION = "actuator_saturation"
    CORRUPT_FRAMES = "corrupt_frames"
    LINK_DROP = "link_drop"
    RIG_RESTART = "rig_restart"


class SimMode(StrEnum):
    FREE_RUN = "free_run"
    LOCKSTEP = "lockstep"


def _um(metres: float) -> float:
    return metres / UM


@dataclass(frozen=True)
class EdgeReading:
    """EdgeSensor1..3: one edge-position sample."""

    position_m: float
    status: EdgeStatus
    counter: int = 0

    @classmethod
    def from_signals(cls, s: Mapping[str, Any]) -> EdgeReading:
        return cls(s["Position"] * UM, EdgeStatus(s["Status"]), int(s["Counter"]))

    def to_signals(self) -> dict[str, Any]:
        return {
            "Position": _um(self.position_m),
            "Status": str(self.status),
            "Counter": self.counter,
        }


@dataclass(frozen=True)
class SliderFeedback:
    """SliderFeedback: measured actuator stroke."""

    stroke_m: float
    status: SliderStatus
    counter: int = 0

    @classmethod
    def from_signals(cls, s: Mapping[str, Any]) -> SliderFeedback:
        return cls(s["Stroke"] * UM, SliderStatus(s["Status"]), int(s["Counter"]))

    def to_signals(self) -> dict[str, Any]:
        return {"Stroke": _um(self.stroke_m), "Status": str(self.status), "Counter": self.counter}


@dataclass(frozen=True)
class WebStateReading:
    """WebState: web speed and tension."""

    speed_m_s: float
    tension_n: float
    counter: int = 0

    @classmethod
    def from_signals(cls, s: Mapping[str, Any]) -> WebStateReading:
        return cls(s["Speed"] * MM, float(s["Tension"]), int(s["Counter"]))

    def to_signals(self) -> dict[str, Any]:
        return {"Speed": self.speed_m_s / MM, "Tension": self.tension_n, "Counter": self.counter}


@dataclass(frozen=True)
class ActuatorCommand:
    """ActuatorCommand: slider set point and mode."""

    stroke_setpoint_m: float
    velocity_m_s: float = 0.0
    enable: bool = False
    mode: ActuatorMode = ActuatorMode.OFF
    counter: int = 0

    @classmethod
    def from_signals(cls, s: Mapping[str, Any]) -> ActuatorCommand:
        return cls(
            s["StrokeSetpoint"] * UM,
            s["VelocityCommand"] * UM,
            bool(s["Enable"]),
            ActuatorMode(s["Mode"]),
            int(s["Counter"]),
        )

    def to_signals(self) -> dict[str, Any]:
        return {
            "StrokeSetpoint": _um(self.stroke_setpoint_m),
            "VelocityCommand": _um(self.velocity_m_s),
            "Enable": int(self.enable),
            "Mode": str(self.mode),
            "Counter": self.counter,
        }


@dataclass(frozen=True)
class ExciterCommand:
    """ExciterCommand: the §4.7 sine-wave error input.

    Give exactly one of ``frequency_hz`` (fixed frequency) or ``omega_t1`` (dimensionless
    ωT1, locked to web speed as on the thesis machine, where a crank geared to a roller
    drove the oscillating blade).
    """

    amplitude_m: float
    frequency_hz: float | None = None
    omega_t1: float | None = None
    enable: bool = False
    target: ExciterTarget = ExciterTarget.ERROR_INPUT_GUIDE
    counter: int = 0

    def __post_init__(self) -> None:
        if (self.frequency_hz is None) == (self.omega_t1 is None):
            raise ProtocolError(
                "ExciterCommand needs exactly one of frequency_hz and omega_t1", "bad_signals"
            )

    @property
    def locked_to_web_speed(self) -> bool:
        return self.omega_t1 is not None

    @classmethod
    def from_signals(cls, s: Mapping[str, Any]) -> ExciterCommand:
        locked = FrequencyRef(s["FrequencyRef"]) is FrequencyRef.LOCKED_OMEGA_T1
        return cls(
            amplitude_m=s["Amplitude"] * UM,
            frequency_hz=None if locked else float(s["FrequencyHz"]),
            omega_t1=float(s["OmegaT1"]) if locked else None,
            enable=bool(s["Enable"]),
            target=ExciterTarget(s["Target"]),
            counter=int(s["Counter"]),
        )

    def to_signals(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "Amplitude": _um(self.amplitude_m),
            "Enable": int(self.enable),
            "Target": str(self.target),
            "Counter": self.counter,
        }
        if self.omega_t1 is not None:
            out["FrequencyRef"] = str(FrequencyRef.LOCKED_OMEGA_T1)
            out["OmegaT1"] = self.omega_t1
        else:
            out["FrequencyRef"] = str(FrequencyRef.FIXED_HZ)
            out["FrequencyHz"] = self.frequency_hz
        return out


@dataclass(frozen=True)
class Heartbeat:
    """CtrlHeartbeat / RigHeartbeat."""

    state: NodeState
    uptime_s: float = 0.0
    counter: int = 0

    UPTIME_WRAP_S: ClassVar[float] = 2**32 / 1000.0

    @classmethod
    def from_signals(cls, s: Mapping[str, Any]) -> Heartbeat:
        return cls(NodeState(s["State"]), s["UptimeMs"] / 1000.0, int(s["Counter"]))

    def to_signals(self) -> dict[str, Any]:
        uptime_ms = int(self.uptime_s * 1000.0) % 2**32
        return {"State": str(self.state), "UptimeMs": uptime_ms, "Counter": self.counter}


@dataclass(frozen=True)
class SimControl:
    """SimControl: lockstep clock and fault injection for the virtual rig.

    Use the constructors :meth:`advance`, :meth:`inject`, :meth:`clear_faults`,
    :meth:`enter_lockstep` and :meth:`leave_lockstep`; fields that a command does not
    use are sent as 0 / ``none``.
    """

    command: SimCommand
    counter: int = 0
    advance_us: int = 0
    fault: FaultCode = FaultCode.NONE
    channel: int = 0
    duration_ms: int = 0

    @classmethod
    def advance(cls, advance_us: int, counter: int) -> SimControl:
        return cls(SimCommand.ADVANCE, counter, advance_us=int(advance_us))

    @classmethod
    def inject(
        cls, fault: FaultCode | str, counter: int, channel: int = 0, duration_ms: int = 0
    ) -> SimControl:
        return cls(
            SimCommand.INJECT_FAULT,
            counter,
            fault=FaultCode(fault),
            channel=channel,
            duration_ms=duration_ms,
        )

    @classmethod
    def clear_faults(cls, counter: int) -> SimControl:
        return cls(SimCommand.CLEAR_FAULTS, counter)

    @classmethod
    def enter_lockstep(cls, counter: int) -> SimControl:
        return cls(SimCommand.ENTER_LOCKSTEP, counter)

    @classmethod
    def leave_lockstep(cls, counter: int) -> SimControl:
        return cls(SimCommand.LEAVE_LOCKSTEP, counter)

    @classmethod
    def from_signals(cls, s: Mapping[str, Any]) -> SimControl:
        return cls(
            SimCommand(s["Command"]),
            int(s["Counter"]),
            int(s["AdvanceUs"]),
            FaultCode(s["FaultCode"]),
            int(s["FaultChannel"]),
            int(s["FaultDurationMs"]),
        )

    def to_signals(self) -> dict[str, Any]:
        return {
            "Command": str(self.command),
            "Counter": self.counter,
            "AdvanceUs": self.advance_us,
            "FaultCode": str(self.fault),
            "FaultChannel": self.channel,
            "FaultDurationMs": self.duration_ms,
        }


@dataclass(frozen=True)
class SimWeb:
    """SimWeb: scenario input for the virtual rig (speed, tension, upstream offset)."""

    speed_m_s: float
    tension_n: float
    upstream_offset_m: float = 0.0
    counter: int = 0

    @classmethod
    def from_signals(cls, s: Mapping[str, Any]) -> SimWeb:
        return cls(
            s["Speed"] * MM, float(s["Tension"]), s["UpstreamOffset"] * UM, int(s["Counter"])
        )

    def to_signals(self) -> dict[str, Any]:
        return {
            "Speed": round(self.speed_m_s / MM),
            "Tension": round(self.tension_n, 1),
            "UpstreamOffset": round(_um(self.upstream_offset_m)),
            "Counter": self.counter,
        }


@dataclass(frozen=True)
class SimStatus:
    """SimStatus: the virtual rig's clock and lockstep acknowledgement."""

    sim_time_us: int
    step_ack: int
    mode: SimMode = SimMode.FREE_RUN
    active_fault: FaultCode = FaultCode.NONE
    counter: int = 0

    @property
    def sim_time_s(self) -> float:
        return self.sim_time_us * 1e-6

    @classmethod
    def from_signals(cls, s: Mapping[str, Any]) -> SimStatus:
        return cls(
            int(s["SimTimeUs"]),
            int(s["StepAck"]),
            SimMode(s["Mode"]),
            FaultCode(s["ActiveFault"]),
            int(s["Counter"]),
        )

    def to_signals(self) -> dict[str, Any]:
        return {
            "SimTimeUs": self.sim_time_us % 2**40,
            "StepAck": self.step_ack,
            "Mode": str(self.mode),
            "ActiveFault": str(self.active_fault),
            "Counter": self.counter,
        }


@dataclass(frozen=True)
class SimTruth:
    """SimTruth: the virtual rig's true web position at heads 1, 3 and 4 (no noise, lag
    or mounting offset), m. A real rig never sends it."""

    edge1_m: float
    edge3_m: float
    edge4_m: float
    counter: int = 0

    RANGE_M: ClassVar[float] = 0.1
    """The signals' range, ±m; :meth:`to_signals` clips to it."""

    @classmethod
    def from_signals(cls, s: Mapping[str, Any]) -> SimTruth:
        return cls(s["TrueEdge1"] * UM, s["TrueEdge3"] * UM, s["TrueEdge4"] * UM, int(s["Counter"]))

    def to_signals(self) -> dict[str, Any]:
        r = self.RANGE_M

        def clip(v: float) -> int:
            return round(_um(min(max(v, -r), r)))

        return {
            "TrueEdge1": clip(self.edge1_m),
            "TrueEdge3": clip(self.edge3_m),
            "TrueEdge4": clip(self.edge4_m),
            "Counter": self.counter,
        }


TypedMessage = (
    EdgeReading
    | SliderFeedback
    | WebStateReading
    | ActuatorCommand
    | ExciterCommand
    | Heartbeat
    | SimControl
    | SimWeb
    | SimStatus
    | SimTruth
)

MESSAGE_TYPES: dict[str, type[TypedMessage]] = {
    "EdgeSensor1": EdgeReading,
    "EdgeSensor2": EdgeReading,
    "EdgeSensor3": EdgeReading,
    "EdgeSensor4": EdgeReading,
    "SliderFeedback": SliderFeedback,
    "WebState": WebStateReading,
    "ActuatorCommand": ActuatorCommand,
    "ExciterCommand": ExciterCommand,
    "SimWeb": SimWeb,
    "CtrlHeartbeat": Heartbeat,
    "RigHeartbeat": Heartbeat,
    "SimControl": SimControl,
    "SimStatus": SimStatus,
    "SimTruth": SimTruth,
}
"""Message name → dataclass."""


def from_signals(name: str, signals: Mapping[str, Any]) -> TypedMessage:
    """The typed (SI-unit) view of a decoded message."""
    try:
        cls = MESSAGE_TYPES[name]
    except KeyError:
        raise ProtocolError(f"no typed view for message {name!r}", "unknown_message") from None
    return cls.from_signals(signals)
