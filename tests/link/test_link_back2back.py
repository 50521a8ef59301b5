"""One suite, run on every link kind against the rig side facing it: python-can's
virtual bus, the serial framing on a pty, slcan on a pty, socketcand on 127.0.0.1."""

from __future__ import annotations

import statistics
import time

import pytest

from guidectl.errors import LinkError, LinkTimeoutError
from guidectl.link import Latest, LinkStats

pytestmark = pytest.mark.timeout(30)

EDGE = {"Position": -1234, "Status": "valid", "Counter": 0}
SLIDER = {"Stroke": 4200, "Status": "ok", "Counter": 0}
WEB = {"Speed": 1500, "Tension": 120.5, "Counter": 0}
COMMAND = {
    "StrokeSetpoint": 2500,
    "VelocityCommand": -1000,
    "Enable": 1,
    "Mode": "position",
    "Counter": 9,
}


def test_latest_values_with_ages(pair):
    link, rig = pair
    assert link.latest("EdgeSensor1") is None and link.age("EdgeSensor1") is None
    t0 = time.monotonic()
    for i, name in enumerate(("EdgeSensor1", "EdgeSensor2", "EdgeSensor3")):
        rig.send(name, {**EDGE, "Position": 1000 * (i + 1)})
    rig.send("SliderFeedback", SLIDER)
    rig.send("WebState", WEB)
    last = link.wait_for("WebState", 5.0, since=t0)
    assert isinstance(last, Latest)
    signals, t_rx = link.latest("WebState")
    assert signals == {"Speed": 1500, "Tension": pytest.approx(120.5), "Counter": 0}
    assert t0 <= t_rx <= time.monotonic()  # lower bound: stamped after the send, before now
    for i, name in enumerate(("EdgeSensor1", "EdgeSensor2", "EdgeSensor3")):
        assert link.wait_for(name, 2.0, since=t0).signals["Position"] == 1000 * (i + 1)
        assert 0 <= link.age(name) < 5.0
    assert link.latest("SliderFeedback").signals == SLIDER
    stats = link.stats
    assert isinstance(stats, LinkStats)
    assert stats.rx_messages == 5 and stats.rx_rejected_total == 0


def test_recv_in_order_and_none_on_timeout(pair):
    link, rig = pair
    assert link.recv(0.05) is None
    for counter in range(5):
        rig.send("EdgeSensor2", {**EDGE, "Counter": counter})
    got = [link.recv(2.0) for _ in range(5)]
    assert [m.name for m in got] == ["EdgeSensor2"] * 5
    assert [m.signals["Counter"] for m in got] == list(range(5))
    assert [m.t_rx for m in got] == sorted(m.t_rx for m in got)
    assert link.recv(0.05) is None
    assert link.stats.counter_lost == {} and link.stats.counter_repeats == {}


def test_send_reaches_the_rig(pair):
    link, rig = pair
    assert link.send("ActuatorCommand", COMMAND) is True
    # the link owns the rolling counter: the caller's 9 is replaced by the link's first, 0
    assert rig.recv(5.0) == ("ActuatorCommand", {**COMMAND, "Counter": 0})
    assert link.flush(2.0)
    assert link.stats.tx_messages == 1 and link.stats.tx_dropped == 0


def test_the_link_steps_each_messages_counter_by_one(pair):
    link, rig = pair
    for _ in range(20):
        assert link.send("ActuatorCommand", COMMAND)
        assert link.flush(2.0)  # one at a time: a cyclic frame waiting may be superseded
    assert link.send_numbered("SimControl", {"Command": "clear_faults", "FaultCode": "none",
                                             "Counter": 77, "AdvanceUs": 0, "FaultChannel": 0,
                                             "FaultDurationMs": 0}) == 0
    got = [rig.recv(5.0) for _ in range(21)]
    assert [s["Counter"] for n, s in got if n == "ActuatorCommand"] == [i % 16 for i in range(20)]
    assert [s["Counter"] for n, s in got if n == "SimControl"] == [0]


def test_rejected_frames_are_counted_by_reason(pair):
    link, rig = pair
    good_id, good = rig.codec.encode("EdgeSensor1", EDGE)
    rig.send_raw(0x333, b"\x01\x02")  # not in rig.dbc
    rig.send_raw(good_id, good[:3])  # DBC says 4 bytes
    rig.send_raw(good_id, bytes.fromhex("FFFF0700"))  # Position out of range
    rig.send_raw(good_id, bytes.fromhex("00005000"))  # Status 5: no such value
    rig.send("EdgeSensor1", EDGE)
    assert link.recv(5.0).signals == EDGE
    stats = link.stats
    assert stats.rx_rejected == {"unknown_id": 1, "bad_dlc": 1, "out_of_range": 1, "bad_enum": 1}
    assert stats.rx_frames == 5 and stats.rx_messages == 1
    assert link.recv(0.05) is None


def test_counter_gaps_and_repeats(pair):
    link, rig = pair
    for counter in (14, 15, 0, 3, 3, 4):
        rig.send("SliderFeedback", {**SLIDER, "Counter": counter})
    for _ in range(6):
        assert link.recv(5.0) is not None
    stats = link.stats
    assert stats.counter_lost == {"SliderFeedback": 2}
    assert stats.counter_repeats == {"SliderFeedback": 1}


def test_wait_for_predicate_and_timeout(pair):
    link, rig = pair
    t0 = time.monotonic()
    rig.send(
        "SimStatus",
        {"SimTimeUs": 1000, "StepAck": 1, "Mode": "lockstep", "ActiveFault": "none", "Counter": 0},
    )
    got = link.wait_for("SimStatus", 5.0, lambda s: s["StepAck"] == 1, since=t0)
    assert got.signals["SimTimeUs"] == 1000
    with pytest.raises(LinkTimeoutError):
        link.wait_for("SimStatus", 0.1, lambda s: s["StepAck"] == 2)
    with pytest.raises(TimeoutError):  # LinkTimeoutError is also the builtin
        link.wait_for("RigHeartbeat", 0.05)


def test_shutdown_is_idempotent_and_final(pair):
    link, _ = pair
    assert not link.closed
    link.shutdown()
    link.shutdown()
    assert link.closed
    with pytest.raises(LinkError):
        link.recv(0.01)
    with pytest.raises(LinkError):
        link.send("CtrlHeartbeat", {"State": "ready", "Counter": 0, "UptimeMs": 0})
    with pytest.raises(LinkError):
        link.wait_for("RigHeartbeat", 0.01)
    assert "closed" in repr(link)


def test_latency_rig_to_link(pair, record_property):
    """Measured, loosely bounded: rig send to link receive timestamp."""
    link, rig = pair
    delays = []
    for i in range(100):
        t0 = time.monotonic()
        rig.send("EdgeSensor3", {**EDGE, "Counter": i % 16})
        delays.append(link.recv(2.0).t_rx - t0)
    median = statistics.median(delays)
    record_property("median_rx_latency_s", median)
    assert median < 0.02
