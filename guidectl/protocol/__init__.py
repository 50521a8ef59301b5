"""The rig protocol: the one definition of every message and of the serial framing.

* ``rig.dbc`` — every CAN message, signal, unit, range and cycle time;
* :mod:`~guidectl.protocol.codec` — encode/decode through cantools (strict), with
  :class:`~guidectl.errors.ProtocolError` reasons;
* :mod:`~guidectl.protocol.messages` — typed SI-unit dataclasses;
* :mod:`~guidectl.protocol.counters` — rolling counters;
* :mod:`~guidectl.protocol.framing` — COBS + CRC-16 framing for serial rigs.

Nothing here does I/O or keeps state beyond one object, and nothing depends on which
side of the link it runs: the virtual rig (``firmware_sim``) imports it unchanged.
See docs/protocol.md.
"""

from guidectl.protocol.codec import (
    Codec,
    MessageInfo,
    SignalInfo,
    decode,
    default_dbc_path,
    encode,
    get_codec,
)
from guidectl.protocol.counters import CounterCheck, CounterEvent, CounterGen, CounterResult
from guidectl.protocol.framing import Frame, FrameDecoder, encode_frame

__all__ = [
    "Codec",
    "CounterCheck",
    "CounterEvent",
    "CounterGen",
    "CounterResult",
    "Frame",
    "FrameDecoder",
    "MessageInfo",
    "SignalInfo",
    "decode",
    "default_dbc_path",
    "encode",
    "encode_frame",
    "get_codec",
]
