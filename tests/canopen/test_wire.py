"""The drive's socketcand wire (:mod:`guidectl.canopen.wire`) against firmware-sim's
socketcand server and python-can's own socketcand client, and the SYNC-driven loop that
reads the sensors' link in its own thread."""

from __future__ import annotations

import random
import socket
import time
from collections.abc import Iterator

import can
import pytest
from can.interfaces.socketcand.socketcand import convert_ascii_message_to_can_message

from firmware_sim.transports import SocketcandServerBus
from guidectl.canopen import Cia402Config, open_cia402_actuator
from guidectl.canopen.clock import TPDO_TO_RPDO_TARGET_US, SyncClock
from guidectl.canopen.port import Cia402Port
from guidectl.canopen.wire import SocketcandWire, bus_fileno, bus_pending
from guidectl.link import open_link
from guidectl.link.port import LinkPort, Plausibility
from guidectl.loop.clock import RIG_CYCLE_US
from guidectl.port import RigCommand
from guidectl.protocol.messages import ActuatorMode
from guidectl.rig import load_profile
from guidectl.rig.virtual import VirtualRig

pytestmark = pytest.mark.timeout(120)


def _frames(n: int, seed: int = 0) -> list[can.Message]:
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        ext = rng.random() < 0.6  # the rig's 29-bit frames among CANopen's
        out.append(
            can.Message(
                arbitration_id=rng.randrange(1 << 29) if ext else rng.randrange(0x800),
                is_extended_id=ext,
                data=bytes(rng.randrange(256) for _ in range(rng.randrange(9))),
                timestamp=1.7e9 + rng.random(),
            )
        )
    return out


@pytest.fixture
def pair() -> Iterator[tuple[socket.socket, socket.socket]]:
    a, b = socket.socketpair()
    try:
        yield a, b
    finally:
        a.close()
        b.close()


def test_wire_reads_the_11_bit_frames_the_server_sends_split_anywhere(pair) -> None:
    ours, server = pair
    msgs = _frames(300)
    text = "".join(SocketcandServerBus._frame_text(m) for m in msgs)
    text += "< error 20000004 1.0 >< ok >"  # an error frame and a reply: not data frames
    wire = SocketcandWire(ours)
    data = text.encode()
    rng = random.Random(1)
    got = []
    while data:
        cut = rng.randrange(1, 120)
        server.sendall(data[:cut])
        data = data[cut:]
        while (frame := wire.read(0.05)) is not None:
            got.append(frame)
    while (frame := wire.read(0.01)) is not None:
        got.append(frame)
    # what python-can's own parser makes of the same text, 11-bit frames only
    want = [convert_ascii_message_to_can_message(SocketcandServerBus._frame_text(m)) for m in msgs]
    want = [m for m in want if not m.is_extended_id]
    assert len(want) > 50
    assert [(i, bytes(d)) for i, d, _ in got] == [(m.arbitration_id, bytes(m.data)) for m in want]
    assert [s for _, _, s in got] == pytest.approx([m.timestamp for m in want], abs=1e-6)
    assert not wire.pending()


def test_wire_reports_a_closed_connection(pair) -> None:
    ours, server = pair
    wire = SocketcandWire(ours)
    server.close()
    with pytest.raises(OSError, match="closed"):
        wire.read(0.5)


def test_wire_sends_what_the_server_reads_and_refuses_a_29_bit_frame(pair) -> None:
    ours, server = pair
    wire = SocketcandWire(ours)
    frames = ((0x080, b""), (0x205, bytes([0x0F, 0, 0x10, 0x27, 0, 0])), (0x7FF, bytes(8)))
    for cob_id, data in frames:
        wire.send(cob_id, data)
        line = server.recv(256).decode()
        msg = SocketcandServerBus._parse_send(line.strip("<> ").split())
        assert (msg.arbitration_id, bytes(msg.data), msg.is_extended_id) == (cob_id, data, False)
    with pytest.raises(ValueError, match="11-bit"):
        wire.send(0x800, b"")


def test_take_and_give_back_hand_python_can_its_buffers() -> None:
    """python-can's client and the wire read one connection in turn: nothing is lost or
    read twice across either hand-over, frames split across it included."""
    server = SocketcandServerBus(channel="wire-test")
    bus = None
    try:
        bus = can.Bus(interface="socketcand", channel="wire-test", host="127.0.0.1",
                      port=server.port, tcp_tune=True)  # fmt: skip
        deadline = time.monotonic() + 5
        while server.clients < 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        msgs = [m for m in _frames(60, seed=3) if not m.is_extended_id]
        for m in msgs[:10]:
            server.send(m)
        first = bus.recv(2.0)  # python-can reads a segment: the rest wait in its buffer
        assert first is not None
        wire = SocketcandWire.of(bus)
        assert wire is not None and bus_fileno(bus) == wire.fileno()
        got = [(first.arbitration_id, bytes(first.data))]
        got += [(m.arbitration_id, bytes(m.data)) for m in wire.take()]
        for m in msgs[10:40]:
            server.send(m)
        deadline = time.monotonic() + 5
        while len(got) < 35 and time.monotonic() < deadline:
            if (frame := wire.read(0.05)) is not None:
                got.append((frame[0], bytes(frame[1])))
        got += [(i, bytes(d)) for i, d, _ in wire.give_back()]
        for m in msgs[40:]:
            server.send(m)
        while len(got) < len(msgs) and (m := bus.recv(1.0)) is not None:
            got.append((m.arbitration_id, bytes(m.data)))
        assert got == [(m.arbitration_id, bytes(m.data)) for m in msgs]
        assert not bus_pending(bus)
    finally:
        if bus is not None:
            bus.shutdown()
        server.shutdown()


def test_of_is_none_for_a_bus_that_is_not_socketcand() -> None:
    bus = can.Bus(interface="virtual", channel="wire-none", ignore_config=True)
    try:
        assert SocketcandWire.of(bus) is None
        assert bus_fileno(bus) is None
    finally:
        bus.shutdown()


@pytest.mark.integration
def test_sync_clock_reads_the_sensors_link_in_its_thread() -> None:
    """The SYNC-driven loop over firmware-sim's socketcand: the sensors' link has no
    receive thread while the clock runs (its frames still arrive), gets it back after;
    one cycle per TPDO, the run JSON's TPDO -> RPDO figures."""
    profile = load_profile()
    rig = VirtualRig(
        "socketcand", clock="realtime",
        extra_args=["--no-noise", "--no-disturbance", "--drive", "cia402", "--node-id", "6"],
    )  # fmt: skip
    with rig:
        cfg = rig.link_config()
        link = open_link(cfg.pop("kind"), **cfg)
        sensors = LinkPort(link, Plausibility.for_profile(profile, RIG_CYCLE_US * 1e-6))
        drive = open_cia402_actuator(
            Cia402Config(node_id=6, heartbeat_timeout_s=1.0, host_heartbeat_timeout_s=2.0),
            cfg, loop_rate_hz=500.0, travel_m=profile.guide_max_stroke,
        )  # fmt: skip
        port = Cia402Port(sensors, drive)
        clock = SyncClock(drive, 500.0, sensors=sensors)
        try:
            drive.node.sdo[0x2000].raw = 250  # the drive's SYNC-loss tolerance: CI stalls
            clock.start()
            assert link.caller_driven and clock.link is link
            frames0 = link.stats.rx_messages
            fresh = 0
            end = time.monotonic() + 10.0
            while clock.syncs < 1000 and time.monotonic() < end:
                clock.wait()
                inputs = port.read()
                fresh += inputs.heads[0].fresh
                port.write(clock.now_s(), RigCommand(1e-3, True, ActuatorMode.POSITION))
            summary = clock.summary()
        finally:
            clock.close()
            assert not link.caller_driven  # its receive thread is back
            port.close()
            link.shutdown()
    assert summary["sensors_in_thread"] and summary["sensor_pumps"] > 0
    assert link.stats.rx_messages - frames0 > 500  # the rig's frames kept coming in
    assert fresh > 100, summary
    assert summary["cycles"] > 300, summary
    assert 0 < summary["tpdo_to_rpdo_p50_us"] <= summary["tpdo_to_rpdo_p99_us"]
    assert summary["tpdo_to_rpdo_target_p99_us"] == TPDO_TO_RPDO_TARGET_US


def test_sync_clock_leaves_a_virtual_link_its_thread(sim_rig, master) -> None:
    """python-can's virtual bus has no descriptor to wait on: the link keeps its thread."""
    link = open_link("virtual", channel=sim_rig.channel)
    sensors = LinkPort(link, Plausibility.for_profile(load_profile(), RIG_CYCLE_US * 1e-6))
    from guidectl.canopen import Cia402Actuator

    act = Cia402Actuator(
        master, Cia402Config(node_id=sim_rig.drive.node_id, heartbeat_timeout_s=1.0),
        sync_period_s=1 / 500, sdo_timeout_s=2.0, state_timeout_s=3.0,
    )  # fmt: skip
    clock = SyncClock(act, 500.0, sensors=sensors)
    try:
        act.start()
        clock.start()
        assert clock.link is None and not link.caller_driven
        for _ in range(50):
            clock.wait()
            act.command(0.0)
        assert not clock.summary()["sensors_in_thread"]
    finally:
        clock.close()
        act.shutdown()
        link.shutdown()
