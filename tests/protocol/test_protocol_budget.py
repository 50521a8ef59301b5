"""The bandwidth figures: textbook CAN frame lengths, and the docs quote the DBC's."""

from __future__ import annotations

from pathlib import Path

import pytest

from guidectl.protocol.budget import can_frame_bits, link_budget
from guidectl.protocol.framing import encode_frame

DOC = (Path(__file__).parents[2] / "docs/protocol.md").read_text()


def test_worst_case_can_frame_lengths_are_the_textbook_ones() -> None:
    # Davis et al. (2007), "CAN schedulability analysis refuted, revisited": 135 bits for
    # a standard 8-byte frame, 160 for an extended one, 55 for a standard empty frame
    assert can_frame_bits(8) == 135
    assert can_frame_bits(8, extended=True) == 160
    assert can_frame_bits(0) == 55
    assert [can_frame_bits(n) for n in (4, 5, 6)] == [95, 105, 115]
    assert [can_frame_bits(n, extended=True) for n in (4, 5, 6)] == [120, 130, 140]
    with pytest.raises(ValueError, match="dlc"):
        can_frame_bits(9)


def test_serial_frame_size_is_payload_plus_ten() -> None:
    for n in range(9):
        assert len(encode_frame(7, 0x03FC0100, bytes([1]) * n)) == n + 10


def test_docs_quote_the_budget_of_the_dbc() -> None:
    b = link_budget()
    assert set(b.fast_messages) == {
        "ActuatorCommand", "EdgeSensor1", "EdgeSensor2", "EdgeSensor3", "EdgeSensor4",
        "SliderFeedback",
    }  # fmt: skip
    assert f"need {b.can_fast_bit_s / 1e3:.0f} kbit/s" in DOC
    assert f"a real rig {b.can_total_bit_s / 1e3:.0f} kbit/s" in DOC
    assert f"about {100 * b.can_load(1e6):.0f} % load" in DOC
    assert b.can_load(500e3) > 1.0  # "at 500 kbit/s the 1 ms cycle does not fit"
    assert f"messages need {b.serial_fast_byte_s / 1e3:.0f} kB/s" in DOC
    assert f"≈ {b.serial_fast_byte_s * 10 / 1e3:.0f} kBd at 8N1" in DOC
