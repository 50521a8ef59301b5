"""The rig-side transports in-process: behaviour that needs no second process."""

from __future__ import annotations

import os
import re

from firmware_sim.transports import _Pty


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
