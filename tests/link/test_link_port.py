"""The rig port over a link, checked by an independent python-can client on the same bus.

The port checks every received frame (not the latest one per cycle), produces the
controller heartbeat at its DBC cycle time, and the link stamps each message's counter.
"""

from __future__ import annotations

import itertools
import time

import can
import pytest

from guidectl.errors import LinkError
from guidectl.link import open_link
from guidectl.link.port import LinkPort, Plausibility
from guidectl.port import RigCommand
from guidectl.protocol import get_codec
from guidectl.protocol.messages import ActuatorMode, EdgeStatus, NodeState

pytestmark = pytest.mark.timeout(30)

CODEC = get_codec()
LIMITS = Plausibility(edge_jump=50e-6, slider_jump=20e-6, max_speed=10.0, tension_range=(1, 1e3))
_chan = itertools.count()


@pytest.fixture
def bus_pair():
    channel = f"port-test-{next(_chan)}"
    link = open_link("virtual", channel=channel)
    peer = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        yield link, peer
    finally:
        link.shutdown()
        peer.shutdown()


def send(peer: can.BusABC, name: str, **signals: object) -> None:
    frame_id, data = CODEC.encode(name, signals)
    peer.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=frame_id > 0x7FF))


def settle(link, n: int, timeout: float = 2.0) -> None:
    deadline = time.monotonic() + timeout
    while link.stats.rx_messages < n and time.monotonic() < deadline:
        time.sleep(0.005)
    assert link.stats.rx_messages >= n


def test_a_late_reader_gets_the_newest_valid_sample_and_refuses_none(bus_pair):
    link, peer = bus_pair
    port = LinkPort(link, LIMITS)
    # ten frames arrive between two reads of a late loop, each a plausible step
    for k in range(10):
        send(peer, "EdgeSensor3", Position=10 * k, Status="valid", Counter=k)
    settle(link, 10)
    inputs = port.read()
    head = inputs.heads[2]
    assert head.position == pytest.approx(90e-6) and head.fresh and head.age == 0
    assert head.status == EdgeStatus.VALID
    assert port.rejected == {}
    again = port.read()
    assert not again.heads[2].fresh and again.heads[2].age == 1


def test_a_repeated_counter_and_an_impossible_jump_are_refused_then_believed(bus_pair):
    link, peer = bus_pair
    port = LinkPort(link, LIMITS)
    send(peer, "EdgeSensor3", Position=0, Status="valid", Counter=0)
    send(peer, "EdgeSensor3", Position=0, Status="valid", Counter=0)  # repeat
    send(peer, "EdgeSensor3", Position=5000, Status="valid", Counter=1)  # 5 mm in 1 ms
    settle(link, 3)
    assert port.read().heads[2].position == 0.0
    assert port.rejected == {"EdgeSensor3:counter": 1, "EdgeSensor3:jump": 1}
    for k in range(2, 8):  # the new value persists: after 5 refusals it is believed
        send(peer, "EdgeSensor3", Position=5000, Status="valid", Counter=k)
    settle(link, 9)
    assert port.read().heads[2].position == pytest.approx(5e-3)


def test_a_head_fault_and_the_reading_after_it_are_not_refused_as_jumps(bus_pair):
    link, peer = bus_pair
    port = LinkPort(link, LIMITS)
    send(peer, "EdgeSensor3", Position=5000, Status="valid", Counter=0)
    send(peer, "EdgeSensor3", Position=0, Status="fault", Counter=1)  # no position
    settle(link, 2)
    assert port.read().heads[2].status == EdgeStatus.FAULT  # at once, not 5 frames late
    send(peer, "EdgeSensor3", Position=7000, Status="valid", Counter=2)  # back, elsewhere
    settle(link, 3)
    head = port.read().heads[2]
    assert head.status == EdgeStatus.VALID and head.position == pytest.approx(7e-3)
    assert port.rejected == {}
    send(peer, "EdgeSensor3", Position=12000, Status="valid", Counter=3)  # a real jump
    settle(link, 4)
    assert port.read().heads[2].position == pytest.approx(7e-3)
    assert port.rejected == {"EdgeSensor3:jump": 1}


def test_speed_zero_is_a_web_standing_still_not_implausible(bus_pair):
    link, peer = bus_pair
    port = LinkPort(link, LIMITS)
    send(peer, "WebState", Speed=0, Tension=100.0, Counter=0)
    settle(link, 1)
    web = port.read().web
    assert web.speed == 0.0 and web.fresh and port.implausible_web_state == 0
    send(peer, "WebState", Speed=19000, Tension=100.0, Counter=1)  # 19 m/s > max_speed
    settle(link, 2)
    assert port.read().web.speed == 0.0 and port.implausible_web_state == 1


def test_rig_heartbeat_state_reaches_the_snapshot(bus_pair):
    link, peer = bus_pair
    port = LinkPort(link, LIMITS)
    send(peer, "RigHeartbeat", State="fault", UptimeMs=1000, Counter=0)
    settle(link, 1)
    assert port.read().rig_state == NodeState.FAULT


def test_an_independent_client_sees_counters_step_by_one_and_the_heartbeat_at_10_hz(bus_pair):
    link, peer = bus_pair
    port = LinkPort(link, LIMITS)
    cmd = RigCommand(1e-3, True, ActuatorMode.POSITION)
    for k in range(1000):  # 1 s of loop time at 1 kHz (a stall cannot thin the heartbeat)
        port.write(k * 1e-3, cmd)
        time.sleep(0.001)
    link.flush(1.0)
    got: dict[str, list[tuple[float, int]]] = {"ActuatorCommand": [], "CtrlHeartbeat": []}
    while (msg := peer.recv(0.05)) is not None:
        name, signals = CODEC.decode(msg.arbitration_id, bytes(msg.data))
        got[name].append((msg.timestamp, int(signals["Counter"])))
    commands, beats = got["ActuatorCommand"], got["CtrlHeartbeat"]
    steps = [(b[1] - a[1]) % 16 for a, b in itertools.pairwise(commands)]
    assert len(commands) > 300 and sum(s == 1 for s in steps) / len(steps) >= 0.99
    assert len(beats) == 10  # 10 Hz for 1 s of loop time
    assert all((b[1] - a[1]) % 16 == 1 for a, b in itertools.pairwise(beats))


def test_reconnect_attempts_back_off_instead_of_hammering(bus_pair):
    """The loop asks for a reconnect every cycle while the link is lost; the port tries
    at once, then after 0.1 s, 0.2 s, ... (it used to try twice within 54 ms)."""
    link, _peer = bus_pair
    attempts: list[float] = []

    def failing_factory():
        attempts.append(time.monotonic())
        raise LinkError("rig not there")

    port = LinkPort(link, LIMITS, failing_factory, reconnect_backoff=(0.1, 2.0))
    t0 = time.monotonic()
    while len(attempts) < 4 and time.monotonic() - t0 < 10.0:
        port.reconnect()  # as the loop does, once a cycle
        time.sleep(0.001)
    gaps = [b - a for a, b in itertools.pairwise(attempts)]
    assert len(attempts) == 4  # at 0, then 0.1, 0.2, 0.4 s after each attempt ended
    # doubling: a stall can only lengthen a gap, so lower bounds tell back-off from hammering
    assert all(g >= 0.09 * 2**i for i, g in enumerate(gaps)), gaps


def test_recv_all_returns_what_repeated_recv_would_in_order_and_then_refuses(bus_pair):
    link, peer = bus_pair
    assert link.recv_all() == []
    for k in range(5):
        send(peer, "EdgeSensor1", Position=k, Status="valid", Counter=k)
    settle(link, 5)
    got = link.recv_all()
    assert [int(r.signals["Counter"]) for r in got] == [0, 1, 2, 3, 4]
    assert all(r.name == "EdgeSensor1" for r in got)
    assert link.recv_all() == [] and link.recv(timeout=0) is None  # the buffer was emptied
    send(peer, "EdgeSensor1", Position=5, Status="valid", Counter=5)
    settle(link, 6)
    link.shutdown()
    with pytest.raises(LinkError, match="shut down"):
        link.recv_all()  # as recv: a shut-down link refuses, even with frames buffered


def test_a_head_beyond_its_band_and_a_stroke_beyond_the_travel_are_never_believed(bus_pair):
    """A head can report no more than half its proportional band (it saturates there): a
    'valid' 100 mm from a 4 in head is no reading, however often it comes; the same for a
    stroke past the travel. Each is counted as implausible for the loop's monitor."""
    link, peer = bus_pair
    limits = Plausibility(
        edge_jump=50e-6, slider_jump=20e-6, max_speed=10.0, tension_range=(1, 1e3),
        edge_range=51e-3, stroke_range=39e-3,
    )  # fmt: skip
    port = LinkPort(link, limits)
    send(peer, "EdgeSensor3", Position=100, Status="valid", Counter=0)
    send(peer, "SliderFeedback", Stroke=0, Status="ok", Counter=0)
    for k in range(1, 11):  # ten times: never believed (a jump would be after 5)
        send(peer, "EdgeSensor3", Position=100_000, Status="valid", Counter=k)
        send(peer, "SliderFeedback", Stroke=-30_000 if k < 6 else 45_000, Status="ok", Counter=k)
    settle(link, 22)
    inputs = port.read()
    assert inputs.heads[2].position == pytest.approx(100e-6)
    assert port.rejected["EdgeSensor3:range"] == 10
    assert port.rejected["SliderFeedback:range"] == 5
    assert inputs.implausible == port.implausible >= 15
    assert inputs.implausible_what in ("EdgeSensor3:range", "SliderFeedback:range")
    # no-web and fault frames carry no position: never out of range
    send(peer, "EdgeSensor3", Position=100_000, Status="no_web", Counter=11)
    settle(link, 23)
    assert port.rejected["EdgeSensor3:range"] == 10
