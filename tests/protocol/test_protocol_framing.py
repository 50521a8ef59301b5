"""Serial framing: CRC and COBS vectors, round trips, resync, rejects by reason,
and a scripted exchange (pymeasure ``expected_protocol`` style) that must be consumed."""

from __future__ import annotations

import contextlib
import struct
from collections.abc import Iterator

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from guidectl.errors import ProtocolError
from guidectl.protocol import get_codec
from guidectl.protocol.framing import (
    MAX_ENCODED,
    REJECT_REASONS,
    Frame,
    FrameDecoder,
    cobs_decode,
    cobs_encode,
    crc16_ccitt_false,
    encode_frame,
    pack_frame,
    unpack_frame,
)


def crc16_reference(data: bytes) -> int:
    """Bit-by-bit CRC-16/CCITT-FALSE, written from the definition."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


# -- CRC ------------------------------------------------------------------------------
def test_crc_check_value():
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc16_reference(b"123456789") == 0x29B1
    assert crc16_ccitt_false(b"") == 0xFFFF


@given(st.binary(max_size=64))
def test_crc_matches_the_reference(data):
    assert crc16_ccitt_false(data) == crc16_reference(data)


# -- COBS (vectors of Cheshire & Baker / Wikipedia "Consistent Overhead Byte Stuffing") --
SEQ_01_FE = bytes(range(0x01, 0xFF))  # 01 02 ... FE (254 bytes)
COBS_VECTORS = [
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x00\x11\x00", b"\x01\x02\x11\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (SEQ_01_FE, b"\xff" + SEQ_01_FE),
    (b"\x00" + SEQ_01_FE, b"\x01\xff" + SEQ_01_FE),
    (SEQ_01_FE + b"\xff", b"\xff" + SEQ_01_FE + b"\x02\xff"),
    (bytes(range(0x02, 0x100)) + b"\x00", b"\xff" + bytes(range(0x02, 0x100)) + b"\x01\x01"),
    (bytes(range(0x03, 0x100)) + b"\x00\x01", b"\xfe" + bytes(range(0x03, 0x100)) + b"\x02\x01"),
]


@pytest.mark.parametrize(("raw", "stuffed"), COBS_VECTORS, ids=range(1, 12))
def test_cobs_vectors(raw, stuffed):
    assert cobs_encode(raw) == stuffed
    assert cobs_decode(stuffed) == raw


@pytest.mark.parametrize("block", [b"\x05\x11", b"\x03\x11\x00\x22", b"\x00"])
def test_cobs_decode_errors(block):
    with pytest.raises(ProtocolError) as err:
        cobs_decode(block)
    assert err.value.reason == "bad_cobs"


# -- frames ---------------------------------------------------------------------------
def test_worked_example_of_docs():
    codec = get_codec()
    can_id, data = codec.encode(
        "EdgeSensor1", {"Position": -1234, "Status": "saturated", "Counter": 5}
    )
    assert can_id == 0x03FC06B0
    # can_id 0x03FC06B0 | EFF flag (bit 31) = 0x83FC06B0, u32 little-endian
    body = bytes.fromhex("07 B0 06 FC 83 04 2E FB 1F 50")
    assert crc16_reference(body) == 0x1782
    assert pack_frame(7, can_id, data) == body + bytes.fromhex("82 17")
    wire = encode_frame(7, can_id, data)
    assert wire == bytes.fromhex("0D 07 B0 06 FC 83 04 2E FB 1F 50 82 17 00")
    assert FrameDecoder().feed(wire) == [Frame(7, 0x03FC06B0, data, True)]


def test_standard_and_extended_ids_are_told_apart():
    std = FrameDecoder().feed(encode_frame(1, 0x100, b"\x01"))
    ext = FrameDecoder().feed(encode_frame(1, 0x100, b"\x01", is_extended_id=True))
    assert std == [Frame(1, 0x100, b"\x01", False)]
    assert ext == [Frame(1, 0x100, b"\x01", True)]
    assert encode_frame(1, 0x03FC0100, b"") == encode_frame(1, 0x03FC0100, b"", True)


@pytest.mark.parametrize(
    ("seq", "can_id", "data", "reason"),
    [
        (256, 1, b"", "bad_seq"),
        (-1, 1, b"", "bad_seq"),
        (0, 0x20000000, b"", "unknown_id"),
        (0, 1, bytes(9), "bad_dlc"),
    ],
)
def test_pack_frame_refuses_bad_fields(seq, can_id, data, reason):
    with pytest.raises(ProtocolError) as err:
        pack_frame(seq, can_id, data)
    assert err.value.reason == reason


def test_pack_frame_refuses_a_standard_id_above_11_bits():
    with pytest.raises(ProtocolError) as err:
        pack_frame(0, 0x800, b"", is_extended_id=False)
    assert err.value.reason == "unknown_id"


frames_st = st.builds(
    Frame,
    seq=st.integers(0, 255),
    can_id=st.integers(0, 0x7FF),
    data=st.binary(max_size=8),
)


@st.composite
def chunked(draw: st.DrawFn, data: bytes) -> list[bytes]:
    cuts = sorted(draw(st.lists(st.integers(0, len(data)), max_size=8)))
    bounds = [0, *cuts, len(data)]
    return [data[a:b] for a, b in zip(bounds, bounds[1:], strict=False)]


@settings(max_examples=200, deadline=None)
@given(frames=st.lists(frames_st, max_size=20), data=st.data())
def test_round_trip_in_any_chunking(frames, data):
    encoded = [encode_frame(f.seq, f.can_id, f.data) for f in frames]
    for enc in encoded:  # one 0x00, at the end, and never longer than MAX_ENCODED + 1
        assert enc.index(0) == len(enc) - 1 <= MAX_ENCODED
    wire = b"".join(encoded)
    decoder = FrameDecoder()
    out = []
    for chunk in data.draw(chunked(wire)):
        out.extend(decoder.feed(chunk))
    assert out == frames
    assert decoder.frames == len(frames) and decoder.rejected_total == 0
    assert decoder.pending == 0


@settings(max_examples=200, deadline=None)
@given(
    garbage=st.lists(st.binary(min_size=1, max_size=40), max_size=5),
    frames=st.lists(frames_st, min_size=1, max_size=5),
)
def test_resynchronises_after_delimited_garbage(garbage, frames):
    decoder = FrameDecoder()
    good = []
    for i, frame in enumerate(frames):
        if i < len(garbage):
            decoder.feed(garbage[i] + b"\x00")  # garbage, then a delimiter
        good.extend(decoder.feed(encode_frame(frame.seq, frame.can_id, frame.data)))
    assert good == frames


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_feed_never_raises_and_accounts_for_every_block(noise):
    decoder = FrameDecoder()
    frames = decoder.feed(noise)
    *delimited, tail = noise.split(b"\x00")
    blocks = [b for b in delimited if b]
    # one outcome per non-empty delimited block: a frame or one counted reject
    # (a still undelimited tail counts only once it is too long)
    assert len(frames) + decoder.rejected_total == len(blocks) + (len(tail) > MAX_ENCODED)
    assert decoder.pending == (len(tail) if len(tail) <= MAX_ENCODED else 0)


def _cobs_frame(raw: bytes) -> bytes:
    return cobs_encode(raw) + b"\x00"


def _with_crc(body: bytes) -> bytes:
    return body + struct.pack("<H", crc16_ccitt_false(body))


GOOD = encode_frame(1, 0x03FC0101, b"\x01\x02\x03\x04")


@pytest.mark.parametrize(
    ("bad", "reason"),
    [
        (b"\x05\x11\x00", "bad_cobs"),
        (_cobs_frame(b"\x01\x02\x03"), "truncated"),
        (_cobs_frame(b"\x07\x00\x01\xfc\x83\x04\x2e"), "truncated"),
        (_cobs_frame(bytes.fromhex("07 00 01 FC 83 04 2E FB 1F 51 2A 9B")), "bad_crc"),
        (_cobs_frame(_with_crc(b"\x07\x00\x01\xfc\x83\x09" + bytes(8))), "bad_dlc"),
        (_cobs_frame(_with_crc(b"\x07\x00\x01\xfc\x83\x04" + bytes(3))), "bad_dlc"),
        (_cobs_frame(_with_crc(b"\x07\x00\x01\xfc\x83\x02" + bytes(3))), "bad_dlc"),
        (_cobs_frame(_with_crc(b"\x07\x00\x01\xfc\xa3\x00")), "bad_id"),  # bit 29 set
        (_cobs_frame(_with_crc(b"\x07\x00\x08\x00\x00\x00")), "bad_id"),  # std 0x800
        (b"\x11" * (MAX_ENCODED + 1) + b"\x00", "too_long"),
        (b"\x11" * 500 + b"\x00", "too_long"),
    ],
)
def test_each_reject_is_counted_by_reason_and_the_next_frame_survives(bad, reason):
    decoder = FrameDecoder()
    assert decoder.feed(bad) == []
    assert decoder.rejected == {r: int(r == reason) for r in REJECT_REASONS}
    assert decoder.feed(GOOD) == [unpack_frame(cobs_decode(GOOD[:-1]))]
    assert decoder.frames == 1


def test_too_long_spanning_chunks_is_counted_once():
    decoder = FrameDecoder()
    for _ in range(10):
        decoder.feed(b"\x11" * 7)
    assert decoder.feed(b"\x00" + GOOD) == [Frame(1, 0x03FC0101, b"\x01\x02\x03\x04", True)]
    assert decoder.rejected["too_long"] == 1


def test_empty_blocks_are_skipped_silently():
    decoder = FrameDecoder()
    assert len(decoder.feed(b"\x00\x00" + GOOD + b"\x00" + GOOD)) == 2
    assert decoder.rejected_total == 0


def test_a_frame_cut_short_costs_it_and_is_counted():
    decoder = FrameDecoder()
    cut = encode_frame(5, 0x100, b"\xaa\xbb\xcc\xdd")[:6]  # lost tail (no delimiter)
    frames = decoder.feed(b"\x00" + cut + b"\x00" + GOOD)  # leading 0x00: sender resync
    assert frames == [Frame(1, 0x03FC0101, b"\x01\x02\x03\x04", True)]
    assert decoder.rejected_total == 1
    decoder.reset()
    assert decoder.pending == 0


# -- scripted exchange ------------------------------------------------------------------
class ScriptedRig:
    """A rig double built from the protocol modules alone: it decodes what the
    controller wrote, checks it against the next expected message and answers with
    the scripted reply."""

    def __init__(self, script: list[tuple[tuple[str, dict], list[tuple[str, dict]]]]) -> None:
        self.codec = get_codec()
        self.script = list(script)
        self.decoder = FrameDecoder()
        self.seq = 0

    def write(self, data: bytes) -> bytes:
        replies = b""
        for frame in self.decoder.feed(data):
            name, signals = self.codec.decode(frame.can_id, frame.data)
            assert self.script, f"unexpected {name} {signals}: the script is used up"
            (want_name, want_signals), answer = self.script.pop(0)
            assert (name, signals) == (want_name, want_signals)
            for reply_name, reply_signals in answer:
                replies += encode_frame(self.seq, *self.codec.encode(reply_name, reply_signals))
                self.seq = (self.seq + 1) % 256
        assert self.decoder.rejected_total == 0
        return replies


@contextlib.contextmanager
def expected_exchanges(script) -> Iterator[ScriptedRig]:
    rig = ScriptedRig(script)
    yield rig
    assert not rig.script, f"exchanges left over: {rig.script}"


def controller_step(
    rig: ScriptedRig, decoder: FrameDecoder, seq: int, name: str, signals: dict
) -> list[tuple[str, dict]]:
    codec = get_codec()
    reply = rig.write(encode_frame(seq, *codec.encode(name, signals)))
    return [codec.decode(f.can_id, f.data) for f in decoder.feed(reply)]


def test_scripted_lockstep_exchange_is_fully_consumed():
    advance = {
        "Command": "advance",
        "Counter": 1,
        "AdvanceUs": 1000,
        "FaultCode": "none",
        "FaultChannel": 0,
        "FaultDurationMs": 0,
    }
    edge = {"Position": 250, "Status": "valid", "Counter": 0}
    status = {
        "SimTimeUs": 1000,
        "StepAck": 1,
        "Mode": "lockstep",
        "ActiveFault": "none",
        "Counter": 0,
    }
    heartbeat = {"State": "running", "Counter": 0, "UptimeMs": 100}
    script = [
        (("SimControl", advance), [("EdgeSensor1", edge), ("SimStatus", status)]),
        (("CtrlHeartbeat", heartbeat), []),
    ]
    decoder = FrameDecoder()
    with expected_exchanges(script) as rig:
        got = controller_step(rig, decoder, 0, "SimControl", advance)
        assert got == [("EdgeSensor1", edge), ("SimStatus", status)]
        assert controller_step(rig, decoder, 1, "CtrlHeartbeat", heartbeat) == []


def test_scripted_exchange_left_over_fails():
    script = [(("CtrlHeartbeat", {"State": "ready", "Counter": 0, "UptimeMs": 0}), [])]
    with pytest.raises(AssertionError, match="left over"), expected_exchanges(script):
        pass
