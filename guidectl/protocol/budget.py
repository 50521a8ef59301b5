"""Bandwidth the protocol needs, computed from the DBC's cycle times.

CAN frames are counted at their worst case: an 11-bit data frame with *n* payload bytes has
``47 + 8n`` bits (start of frame to the end of the interframe space) plus up to one stuff
bit per four of the ``34 + 8n`` bits from the start of frame to the end of the CRC (95 bits
for 4 bytes, 105 for 5, 115 for 6); a 29-bit frame (every message of rig.dbc) has 20
more bits, all stuffable (120, 130, 140). A serial frame takes ``n + 10`` bytes on the wire (the
framing of :mod:`guidectl.protocol.framing` plus one COBS overhead byte and the
delimiter); a UART with 8N1 spends 10 bit times per byte.

``docs/protocol.md`` quotes these figures; a test checks that it quotes them right.
"""

from __future__ import annotations

from dataclasses import dataclass

from guidectl.protocol.codec import Codec, get_codec

__all__ = ["VIRTUAL_RIG_MESSAGES", "LinkBudget", "can_frame_bits", "link_budget"]

VIRTUAL_RIG_MESSAGES = ("SimControl", "SimStatus", "SimWeb", "SimTruth")
"""Messages only the virtual rig uses; never on a real rig's bus."""


def can_frame_bits(dlc: int, extended: bool = False) -> int:
    """Worst-case length in bits of a classic CAN data frame, interframe space included.

    Parameters
    ----------
    dlc : int
        Payload bytes, 0-8.
    extended : bool
        A 29-bit identifier (20 more bits, all of them stuffable).

    Returns
    -------
    int
        Bits on the bus, with the maximum number of stuff bits.
    """
    if not (isinstance(dlc, int) and 0 <= dlc <= 8):
        raise ValueError(f"dlc must be an int in 0..8, got {dlc!r}")
    unstuffed = 47 + 8 * dlc + (20 if extended else 0)
    stuffable = 34 + 8 * dlc + (20 if extended else 0)
    return unstuffed + (stuffable - 1) // 4


@dataclass(frozen=True)
class LinkBudget:
    """What the cyclic traffic of a real rig (virtual-rig messages excluded) needs."""

    fast_messages: tuple[str, ...]
    """Messages with the shortest cycle time (the control loop's)."""
    fast_cycle_s: float
    """That cycle time, s."""
    can_fast_bit_s: float
    """Worst-case CAN bit rate of the fast messages, bit/s."""
    can_total_bit_s: float
    """Worst-case CAN bit rate of every cyclic message, bit/s."""
    serial_fast_byte_s: float
    """Serial bytes per second of the fast messages."""
    serial_total_byte_s: float
    """Serial bytes per second of every cyclic message."""

    def can_load(self, bitrate: float) -> float:
        """Worst-case bus load (0-1) at ``bitrate`` bit/s."""
        return self.can_total_bit_s / bitrate


def link_budget(codec: Codec | None = None) -> LinkBudget:
    """The bandwidth a real rig's cyclic traffic needs on CAN and on the serial link.

    Parameters
    ----------
    codec : Codec, optional
        The protocol; the packaged rig.dbc by default.

    Returns
    -------
    LinkBudget
    """
    codec = codec or get_codec()
    cyclic = [
        m
        for m in codec.messages
        if m.cycle_time_s is not None and m.name not in VIRTUAL_RIG_MESSAGES
    ]
    fast_cycle = min(m.cycle_time_s for m in cyclic if m.cycle_time_s is not None)
    fast = [m for m in cyclic if m.cycle_time_s == fast_cycle]

    def can_rate(ms: list) -> float:
        return sum(can_frame_bits(m.length, m.is_extended_id) / m.cycle_time_s for m in ms)

    def serial_rate(ms: list) -> float:
        return sum((m.length + 10) / m.cycle_time_s for m in ms)

    return LinkBudget(
        fast_messages=tuple(m.name for m in fast),
        fast_cycle_s=fast_cycle,
        can_fast_bit_s=can_rate(fast),
        can_total_bit_s=can_rate(cyclic),
        serial_fast_byte_s=serial_rate(fast),
        serial_total_byte_s=serial_rate(cyclic),
    )
