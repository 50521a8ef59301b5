"""The rig-side transports in-process: behaviour that needs no second process."""

from __future__ import annotations

import os
import re

import can

from firmware_sim.transports import SlcanAdapterBus, _Pty


def test_pty_writes_whole_lines_or_none_when_the_reader_is_slow() -> None:
    """A full terminal buffer must not cut a line in two (the reader would glue halves)."""
    pty = _Pty()
    try:
        lines = [f"t{0x100 + i % 0x600:03X}8{i:016X}\r".encode() for i in range(20_000)]
        accepted = sum(pty.write(line) for line in lines)
        assert pty.dropped > 0 and accepted + pty.dropped == len(lines)
        received = b""
        os.set_blocking(pty.slave, False)
        while True:
            try:
                chunk = os.read(pty.slave, 1 << 16)
            except BlockingIOError:
                if not pty.write(b"t7FF0\r"):  # flush the kept tail, then a last line
                    continue
                break
            if not chunk:
                break
            received += chunk
        while True:
            try:
                received += os.read(pty.slave, 1 << 16)
            except BlockingIOError:
                break
        got = received.split(b"\r")
        assert got[-1] == b""
        assert all(re.fullmatch(rb"t[0-9A-F]{3}8[0-9A-F]{16}|t7FF0", g) for g in got[:-1])
        assert len(got) - 1 == accepted + 1
    finally:
        pty.close()


def _adapter_reply(bus: SlcanAdapterBus, line: str) -> bytes:
    return bus._handle(line.encode())


def test_slcan_adapter_follows_the_lawicel_rules() -> None:
    bus = SlcanAdapterBus()
    try:
        assert _adapter_reply(bus, "Z1") == b"\r"
        assert _adapter_reply(bus, "L") == b"\r"
        assert _adapter_reply(bus, "t1001AA") == b"\a"  # listen only: no transmit
        assert _adapter_reply(bus, "O") == b"\a"  # already open
        assert _adapter_reply(bus, "S6") == b"\a" and _adapter_reply(bus, "Z0") == b"\a"
        assert _adapter_reply(bus, "C") == b"\r"
        assert _adapter_reply(bus, "O") == b"\r"
        assert _adapter_reply(bus, "t1001AA") == b"z\r"
        assert _adapter_reply(bus, "T000001001AA") == b"Z\r"
        assert bus.rejected["listen_only"] == 1 and bus.rejected["already_open"] == 1
        # frames to the host: remote frames as r/R, a 4-digit timestamp after Z1
        bus.send(
            can.Message(arbitration_id=0x123, is_extended_id=False, is_remote_frame=True, dlc=2)
        )
        bus.send(can.Message(arbitration_id=0x100, is_extended_id=False, data=b"\x01\x02"))
        os.set_blocking(bus._pty.slave, True)
        got = b""
        while got.count(b"\r") < 2:
            got += os.read(bus._pty.slave, 256)
        remote, data = got.decode().split("\r")[:2]
        assert re.fullmatch(r"r1232[0-9A-F]{4}", remote), remote
        assert re.fullmatch(r"t10020102[0-9A-F]{4}", data), data
        assert int(data[-4:], 16) < 60000
    finally:
        bus.shutdown()
