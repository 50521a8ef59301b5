"""The emulated CAN bus carries what its bit rate allows, and says so (slcan ``F``)."""

from __future__ import annotations

import time

import can
import pytest
import serial

from firmware_sim.transports import BusCapacity, SlcanAdapterBus, slcan_btr_bitrate
from guidectl.protocol.budget import can_frame_bits
from guidectl.protocol.codec import get_codec
from guidectl.rig.virtual import VirtualRig

FLAG_RX_FULL, FLAG_OVERRUN = 0x01, 0x08


def _read_reply(bus: can.BusABC, cmd: str, timeout: float = 2.0) -> str:
    """Send an slcan command through python-can's slcan bus and read its reply line
    (frames in between are skipped)."""
    bus._write(cmd)  # python-can's own line writer
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = bus._read(deadline - time.monotonic())
        if line and line[0] == cmd[0]:
            return line
    raise AssertionError(f"no reply to {cmd!r}")


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_slcan_at_500_kbit_reports_overruns_instead_of_carrying_the_1ms_traffic() -> None:
    """At 500 kbit/s the rig's 1 ms traffic (6 frames, ~610 kbit/s worst case) does not
    fit: python-can's slcan client receives at most what 500 kbit/s carries, and the
    adapter's ``F`` reply flags the data overrun.

    The emulated bus runs on the rig's sim clock, so the carried bits are bounded over the
    sim time between two ``SimStatus`` frames (exempt from the bus, like the real rig's
    lockstep channel), not over the test's wall time: a realtime rig that catches up after
    a stall sends a burst of sim time in little wall time."""
    codec = get_codec()
    status_id = codec.info("SimStatus").frame_id
    with VirtualRig("slcan", clock="realtime", fidelity="machine") as rig:
        bus = can.Bus(
            interface="slcan", channel=rig.info["tty"], sleep_after_open=0, bitrate=500_000
        )
        try:
            _read_reply(bus, "F")  # clear the flags
            t0 = time.monotonic()
            sim_us: list[int] = []
            bits = frames = pending_bits = pending_frames = 0
            while time.monotonic() - t0 < 2.0:
                msg = bus.recv(0.1)
                if msg is None:
                    continue
                if msg.arbitration_id == status_id:  # frames up to here: within the span
                    sim_us.append(int(codec.decode(status_id, msg.data)[1]["SimTimeUs"]))
                    bits, frames = bits + pending_bits, frames + pending_frames
                    pending_bits = pending_frames = 0
                elif sim_us:
                    pending_frames += 1
                    pending_bits += can_frame_bits(len(msg.data), msg.is_extended_id)
            flags = int(_read_reply(bus, "F")[1:3], 16)
        finally:
            bus.shutdown()
    assert frames > 1000, "the rig sent nearly nothing"
    assert sim_us == sorted(sim_us) and len(sim_us) >= 2
    span_s = (sim_us[-1] - sim_us[0]) * 1e-6
    queued_bits = (BusCapacity.QUEUE_FRAMES + 1) * can_frame_bits(8, True)  # at the start
    assert bits <= 500_000 * span_s + queued_bits, (bits, span_s)
    assert frames < 5000 * span_s + BusCapacity.QUEUE_FRAMES + 1
    assert flags & FLAG_OVERRUN


def test_bus_capacity_carries_its_bitrate_and_queues_then_drops() -> None:
    cap = BusCapacity(500_000)
    now = [0.0]
    cap.clock = lambda: now[0]
    msg = can.Message(arbitration_id=0x100, data=bytes(4), is_extended_id=False)
    frame_s = can_frame_bits(4) / 500_000
    delays = [cap.admit(msg) for _ in range(cap.QUEUE_FRAMES + 5)]
    assert delays[0] == pytest.approx(frame_s) and cap.delayed == cap.QUEUE_FRAMES
    assert delays[cap.QUEUE_FRAMES] == pytest.approx((cap.QUEUE_FRAMES + 1) * frame_s)
    assert delays[-1] is None and cap.dropped == 4
    now[0] = 1.0  # the bus drained
    assert cap.admit(msg) == pytest.approx(frame_s)
    # 1 s of 4-byte frames offered at 10 kHz: the bus carries bitrate / frame bits of them
    cap = BusCapacity(500_000)
    cap.clock = lambda: now[0]
    for k in range(10_000):
        now[0] = k * 1e-4
        cap.admit(msg)
    assert cap.carried == pytest.approx(500_000 / can_frame_bits(4), rel=0.01)


def test_slcan_btr_registers_give_the_lawicel_bitrates() -> None:
    assert slcan_btr_bitrate(0x03, 0x1C) == pytest.approx(125_000)  # Lawicel's example
    assert slcan_btr_bitrate(0x00, 0x1C) == pytest.approx(500_000)


def test_slcan_never_drops_a_command_reply_when_the_host_reads_slowly() -> None:
    """Flood the adapter's terminal while the host (pyserial) does not read; the frames
    that do not fit are lost and flagged (F bit 0), but every command reply arrives."""
    adapter = SlcanAdapterBus(bitrate=1_000_000)
    host = serial.Serial(adapter.tty, timeout=0.5)
    try:
        host.write(b"O\r")
        assert host.read_until(b"\r") == b"\r"
        msg = can.Message(arbitration_id=0x100, data=bytes(4), is_extended_id=False)
        now = [0.0]
        adapter.capacity.clock = lambda: now[0]
        for k in range(30_000):  # 30 s of 1 kHz traffic, nobody reading
            now[0] = k * 1e-3
            adapter.send(msg)
        assert adapter.dropped > 0
        commands = [b"V\r", b"F\r", b"N\r", b"t1001AA\r", b"F\r"]
        host.write(b"".join(commands))
        got = b""
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            got += host.read(host.in_waiting or 1)
            if sum(ln.startswith(b"F") for ln in got.split(b"\r")) >= 2:
                break
        lines = [ln for ln in got.split(b"\r") if ln and not ln.startswith(b"t")]
        assert lines[:1] == [b"V1013"]
        replies = [ln for ln in lines if ln[:1] in (b"V", b"F", b"N")]
        assert replies[0] == b"V1013" and replies[2] == b"NA123"
        first_f, second_f = int(replies[1][1:], 16), int(replies[3][1:], 16)
        assert first_f & FLAG_RX_FULL
        assert second_f == 0  # flags clear once read
        assert b"z" in got.split(b"\r")  # the transmit was acknowledged too
    finally:
        host.close()
        adapter.shutdown()
