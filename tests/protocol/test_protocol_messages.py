"""Typed SI-unit views: convert at the edge, round-trip through the codec."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from guidectl.errors import ProtocolError
from guidectl.protocol import get_codec
from guidectl.protocol.messages import (
    MESSAGE_TYPES,
    UM,
    ActuatorCommand,
    ActuatorMode,
    EdgeReading,
    EdgeStatus,
    ExciterCommand,
    ExciterTarget,
    FaultCode,
    Heartbeat,
    NodeState,
    SimControl,
    SimMode,
    SimStatus,
    SliderFeedback,
    SliderStatus,
    WebStateReading,
    from_signals,
)

CODEC = get_codec()


def through_wire(name, obj):
    return from_signals(name, CODEC.decode(*CODEC.encode(name, obj.to_signals()))[1])


def test_every_message_has_a_typed_view():
    assert set(MESSAGE_TYPES) == set(CODEC.names)


@given(
    um=st.integers(-100000, 100000),
    status=st.sampled_from(EdgeStatus),
    counter=st.integers(0, 15),
    name=st.sampled_from(["EdgeSensor1", "EdgeSensor2", "EdgeSensor3"]),
)
def test_edge_reading_in_metres(um, status, counter, name):
    obj = EdgeReading(um * UM, status, counter)
    assert through_wire(name, obj) == obj


def test_units_at_the_edge():
    assert EdgeReading(-0.001234, EdgeStatus.SATURATED, 5).to_signals() == {
        "Position": pytest.approx(-1234),
        "Status": "saturated",
        "Counter": 5,
    }
    got = through_wire("WebState", WebStateReading(1.5, 120.5, 3))
    assert got.speed_m_s == pytest.approx(1.5) and got.tension_n == pytest.approx(120.5)
    got = through_wire("SliderFeedback", SliderFeedback(-0.0125, SliderStatus.LEFT_LIMIT, 2))
    assert got == SliderFeedback(pytest.approx(-0.0125), SliderStatus.LEFT_LIMIT, 2)
    assert EdgeStatus.VALID == "valid"


@given(
    stroke=st.integers(-100000, 100000),
    vel=st.integers(-500000, 500000),
    enable=st.booleans(),
    mode=st.sampled_from(ActuatorMode),
    counter=st.integers(0, 15),
)
def test_actuator_command(stroke, vel, enable, mode, counter):
    obj = ActuatorCommand(stroke * UM, vel * UM, enable, mode, counter)
    assert through_wire("ActuatorCommand", obj) == obj


@given(
    amp=st.integers(0, 50000),
    milli=st.integers(0, 65535),
    locked=st.booleans(),
    target=st.sampled_from(ExciterTarget),
)
def test_exciter_command_hz_or_omega_t1(amp, milli, locked, target):
    freq = milli / 1000
    obj = ExciterCommand(
        amp * UM, None if locked else freq, freq if locked else None, True, target, 7
    )
    got = through_wire("ExciterCommand", obj)
    assert got.locked_to_web_speed is locked
    assert got.amplitude_m == pytest.approx(obj.amplitude_m)
    assert (got.omega_t1 if locked else got.frequency_hz) == pytest.approx(freq)


def test_exciter_needs_exactly_one_frequency():
    with pytest.raises(ProtocolError):
        ExciterCommand(0.001)
    with pytest.raises(ProtocolError):
        ExciterCommand(0.001, frequency_hz=1.0, omega_t1=1.0)


def test_heartbeat_uptime_wraps():
    hb = Heartbeat(NodeState.RUNNING, Heartbeat.UPTIME_WRAP_S + 1.5, 4)
    assert through_wire("RigHeartbeat", hb) == Heartbeat(NodeState.RUNNING, 1.5, 4)


def test_sim_control_constructors():
    assert through_wire("SimControl", SimControl.advance(1000, 200)) == SimControl(
        "advance", 200, advance_us=1000
    )
    inj = SimControl.inject("sensor_stuck", 3, channel=2, duration_ms=250)
    assert through_wire("SimControl", inj) == inj and inj.fault is FaultCode.SENSOR_STUCK
    for make in (SimControl.clear_faults, SimControl.enter_lockstep, SimControl.leave_lockstep):
        assert through_wire("SimControl", make(9)) == make(9)


def test_sim_status_time():
    st_ = SimStatus(2**40 + 1_500_000, 17, SimMode.LOCKSTEP, FaultCode.LINK_DROP, 3)
    got = through_wire("SimStatus", st_)
    assert got.sim_time_us == 1_500_000 and got.sim_time_s == pytest.approx(1.5)
    assert got.mode is SimMode.LOCKSTEP and got.active_fault is FaultCode.LINK_DROP


def test_unknown_typed_message():
    with pytest.raises(ProtocolError):
        from_signals("Nope", {})


def test_fault_channels_are_the_dbc_range() -> None:
    from guidectl.protocol.codec import get_codec
    from guidectl.protocol.messages import FAULT_CHANNELS

    sig = get_codec().info("SimControl").signal("FaultChannel")
    assert (sig.minimum, sig.maximum) == (FAULT_CHANNELS[0], FAULT_CHANNELS[-1])
