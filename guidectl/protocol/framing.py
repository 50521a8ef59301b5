"""Serial framing for a microcontroller rig: one DBC message per COBS frame.

A frame, before stuffing (all integers little-endian)::

    seq (u8) | can_id (u32) | dlc (u8) | payload (dlc bytes) | crc16 (u16)

``can_id`` carries the identifier in bits 0–28 and, in bit 31, the IDE flag (1 = an
extended 29-bit identifier: SocketCAN's ``CAN_EFF_FLAG``); bits 29–30 are 0.

``crc16`` is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final
XOR; ``crc16(b"123456789") == 0x29B1``) over every byte before it. The frame is then
COBS-encoded (Cheshire & Baker, 1999), which removes every 0x00, and a single 0x00
delimiter ends it. ``seq`` counts frames per direction (mod 256), so the receiver can
count frames lost on the wire; ``can_id``/``payload`` are exactly the CAN frame's
arbitration ID and data, so one :class:`~guidectl.protocol.codec.Codec` serves both
links.

:class:`FrameDecoder` is a streaming decoder: feed it any chunks of bytes, it returns
the complete frames, resynchronises on the next 0x00 after any error and counts every
rejected input by reason (:data:`REJECT_REASONS`). It never raises on input. Both sides
(controller and rig) use this module unchanged.

COBS comes from the ``cobs`` package (C extension), CRC-16/CCITT-FALSE from
``crccheck`` (a cantools dependency).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from cobs import cobs
from crccheck.crc import Crc16CcittFalse

from guidectl.errors import ProtocolError

DELIMITER = b"\x00"
HEADER = struct.Struct("<BIB")
"""seq, can_id (with :data:`EFF_FLAG`), dlc."""
CRC = struct.Struct("<H")
MAX_DLC = 8
"""Classic CAN: at most 8 payload bytes."""
MIN_FRAME = HEADER.size + CRC.size
"""Bytes of an unstuffed frame with an empty payload (8)."""
MAX_FRAME = MIN_FRAME + MAX_DLC
"""Bytes of an unstuffed frame with 8 payload bytes (16)."""
MAX_ENCODED = cobs.max_encoded_length(MAX_FRAME)
"""Longest COBS block a valid frame can give (17), delimiter not counted."""
MAX_STANDARD_ID = 0x7FF
MAX_EXTENDED_ID = 0x1FFFFFFF
EFF_FLAG = 0x80000000
"""Bit 31 of the ``can_id`` field: the identifier is extended (29-bit)."""

REJECT_REASONS = ("bad_cobs", "bad_crc", "truncated", "too_long", "bad_dlc", "bad_id")
"""Why :class:`FrameDecoder` rejected input:

``bad_cobs``  the block between two delimiters is not valid COBS;
``truncated`` it decodes to fewer than 8 bytes (no room for header and CRC);
``bad_crc``   the CRC does not match (any corruption, incl. frames cut short);
``bad_dlc``   CRC good, but dlc > 8 or the length disagrees with dlc;
``bad_id``    CRC good, but ``can_id`` has bits 29–30 set, or a standard ID above 0x7FF;
``too_long``  more than :data:`MAX_ENCODED` bytes without a delimiter (counted once per
              run; the decoder then discards up to the next delimiter).
"""


def crc16_ccitt_false(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE (a.k.a. CRC-16/IBM-3740, CRC-16/AUTOSAR) of ``data``."""
    return Crc16CcittFalse.calc(data)


def cobs_encode(data: bytes) -> bytes:
    """COBS-encode ``data`` (no delimiter added)."""
    return cobs.encode(data)


def cobs_decode(block: bytes) -> bytes:
    """Decode one COBS block (no delimiter); raises :class:`ProtocolError` ``bad_cobs``."""
    try:
        return cobs.decode(block)
    except cobs.DecodeError as exc:
        raise ProtocolError(f"bad COBS block: {exc}", "bad_cobs") from exc


@dataclass(frozen=True)
class Frame:
    """One received frame."""

    seq: int
    can_id: int
    data: bytes
    is_extended_id: bool = False


def pack_frame(
    seq: int, can_id: int, data: bytes | bytearray, is_extended_id: bool | None = None
) -> bytes:
    """The unstuffed frame (header, payload, CRC).

    ``is_extended_id=None``: extended if ``can_id`` does not fit 11 bits (give it
    explicitly for an extended ID ``<= 0x7FF``; rig.dbc has none).
    """
    if not 0 <= seq <= 0xFF:
        raise ProtocolError(f"seq {seq} outside 0..255", "bad_seq")
    extended = can_id > MAX_STANDARD_ID if is_extended_id is None else is_extended_id
    limit = MAX_EXTENDED_ID if extended else MAX_STANDARD_ID
    if not 0 <= can_id <= limit:
        kind = "an extended 29-bit" if extended else "a standard 11-bit"
        raise ProtocolError(f"can_id 0x{can_id:X} is not {kind} ID", "unknown_id")
    if len(data) > MAX_DLC:
        raise ProtocolError(f"{len(data)} payload bytes, at most {MAX_DLC}", "bad_dlc")
    body = HEADER.pack(seq, can_id | (EFF_FLAG if extended else 0), len(data)) + bytes(data)
    return body + CRC.pack(crc16_ccitt_false(body))


def encode_frame(
    seq: int, can_id: int, data: bytes | bytearray, is_extended_id: bool | None = None
) -> bytes:
    """The bytes to write: COBS(frame) followed by the 0x00 delimiter (see
    :func:`pack_frame` for ``is_extended_id``)."""
    return cobs.encode(pack_frame(seq, can_id, data, is_extended_id)) + DELIMITER


def unpack_frame(raw: bytes) -> Frame:
    """Check and split an unstuffed frame; raises :class:`ProtocolError` with a reason."""
    if len(raw) < MIN_FRAME:
        raise ProtocolError(f"{len(raw)} bytes, a frame has at least {MIN_FRAME}", "truncated")
    (crc,) = CRC.unpack_from(raw, len(raw) - CRC.size)
    if crc != crc16_ccitt_false(memoryview(raw)[: -CRC.size]):
        raise ProtocolError("CRC mismatch", "bad_crc")
    seq, field, dlc = HEADER.unpack_from(raw)
    if dlc > MAX_DLC or len(raw) != MIN_FRAME + dlc:
        raise ProtocolError(f"dlc {dlc} but {len(raw) - MIN_FRAME} payload bytes", "bad_dlc")
    extended = bool(field & EFF_FLAG)
    can_id = field & ~EFF_FLAG
    if can_id > (MAX_EXTENDED_ID if extended else MAX_STANDARD_ID):
        raise ProtocolError(f"can_id field 0x{field:08X} is not a CAN identifier", "bad_id")
    return Frame(seq, can_id, bytes(raw[HEADER.size : HEADER.size + dlc]), extended)


class FrameDecoder:
    """Streaming decoder: bytes in, :class:`Frame` s out, rejects counted by reason.

    Empty blocks (consecutive delimiters) are skipped silently, so a sender may put a
    delimiter *before* a frame as well, to cut off any garbage in front of it.
    """

    def __init__(self, max_encoded: int = MAX_ENCODED) -> None:
        self.max_encoded = max_encoded
        self._buf = bytearray()
        self._discarding = False
        self.frames = 0
        """Frames returned so far."""
        self.rejected: dict[str, int] = dict.fromkeys(REJECT_REASONS, 0)
        """Rejected inputs by reason (see :data:`REJECT_REASONS`)."""

    @property
    def pending(self) -> int:
        """Bytes held while waiting for a delimiter."""
        return len(self._buf)

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def reset(self) -> None:
        """Drop any partial frame (counters are kept)."""
        self._buf.clear()
        self._discarding = False

    def feed(self, chunk: bytes | bytearray | memoryview) -> list[Frame]:
        """Consume ``chunk``; return the frames completed by it, oldest first."""
        out: list[Frame] = []
        view = bytes(chunk)
        start = 0
        while True:
            end = view.find(0, start)
            if end < 0:
                self._append(view[start:])
                return out
            self._append(view[start:end])
            if self._discarding:
                self._discarding = False
            elif self._buf:
                frame = self._finish(bytes(self._buf))
                if frame is not None:
                    out.append(frame)
            self._buf.clear()
            start = end + 1

    def _append(self, part: bytes) -> None:
        if self._discarding or not part:
            return
        if len(self._buf) + len(part) > self.max_encoded:
            self.rejected["too_long"] += 1
            self._buf.clear()
            self._discarding = True
            return
        self._buf += part

    def _finish(self, block: bytes) -> Frame | None:
        try:
            frame = unpack_frame(cobs_decode(block))
        except ProtocolError as exc:
            self.rejected[exc.reason] += 1
            return None
        self.frames += 1
        return frame
