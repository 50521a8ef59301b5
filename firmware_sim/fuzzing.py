"""Drive every decoder of both sides of the link with arbitrary input (fuzz targets).

Each target takes raw bytes, feeds them to one decoder the way its transport would,
and returns the reason the input was refused (or ``"accepted"``). A target must never
raise: any exception is a bug. Used by the hypothesis tests and by
``benchmarks/fuzz_campaign.py``.
"""

from __future__ import annotations

import contextlib
import random
from collections import Counter
from collections.abc import Callable, Sequence

import can

from firmware_sim.node import RigNode
from firmware_sim.plant import Plant
from firmware_sim.transports import SlcanAdapterBus, SocketcandServerBus
from guidectl.errors import ProtocolError
from guidectl.link.can_link import VirtualLink
from guidectl.protocol.codec import ID_PREFIX, get_codec
from guidectl.protocol.framing import FrameDecoder
from guidectl.rig import load_profile

__all__ = ["FuzzTargets", "biased_raws", "structured_frame"]


def fuzz_id(data: bytes) -> tuple[int, bool]:
    """``(can_id, is_extended_id)`` from a fuzz input's first two bytes (LE): bits 0–10
    the number, bit 11 clear = the project's extended ID ``ID_PREFIX | n``, set = the
    standard 11-bit ID ``n`` (CANopen's range, which the codec must refuse)."""
    raw = int.from_bytes(data[:2], "little")
    if raw & 0x800:
        return raw & 0x7FF, False
    return ID_PREFIX | (raw & 0x7FF), True


def fuzz_id_bytes(frame_id: int) -> bytes:
    """The two leading bytes :func:`fuzz_id` maps back to rig.dbc's ``frame_id``."""
    if frame_id & ~0x7FF != ID_PREFIX:
        raise ValueError(f"0x{frame_id:X} is not in the project's ID plan")
    return (frame_id & 0x7FF).to_bytes(2, "little")


def biased_raws(frame_id: int, rng: random.Random) -> list[int]:
    """Raw signal values for :func:`structured_frame`, mostly inside each DBC range.

    Per signal: a DBC-range end, the value just beyond either end, one of its enum values, a
    random in-range value, or any value of its width -- so that most frames decode and the
    rest probe the edges.
    """
    msg = get_codec().database.get_message_by_frame_id(frame_id)
    out = []
    for sig in msg.signals:
        lo_raw = -(1 << (sig.length - 1)) if sig.is_signed else 0
        hi_raw = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
        lo = lo_raw if sig.minimum is None else round((sig.minimum - sig.offset) / sig.scale)
        hi = hi_raw if sig.maximum is None else round((sig.maximum - sig.offset) / sig.scale)
        lo, hi = min(lo, hi), max(lo, hi)
        pick = rng.random()
        if pick < 0.15:
            v = rng.choice((lo, hi))
        elif pick < 0.25:
            v = rng.choice((lo - 1, hi + 1))
        elif pick < 0.45 and sig.choices:
            v = int(rng.choice(list(sig.choices)))
        elif pick < 0.9:
            v = rng.randint(lo, hi)
        else:
            v = rng.randint(lo_raw, hi_raw)
        out.append(v)
    return out


def structured_frame(frame_id: int, raws: Sequence[int]) -> bytes:
    """A well-formed frame of a DBC message whose signals carry arbitrary raw values.

    Random bytes rarely get past the decoder's DLC, enum and range checks, so they seldom
    reach the code that acts on a decoded message. This builds frames that do: every signal
    gets a raw value anywhere in its bit width (so in range, at the range ends and beyond
    them), packed by cantools (``scaling=False``, ``strict=False``). A multiplexer signal
    takes one of its multiplexer IDs.

    Parameters
    ----------
    frame_id : int
        A frame ID of the DBC.
    raws : sequence of int
        One arbitrary integer per signal, in DBC signal order (recycled if short; reduced
        modulo the signal's width).

    Returns
    -------
    bytes
        The 11-bit ID (2 bytes, little-endian) followed by the payload: the targets' input.
    """
    msg = get_codec().database.get_message_by_frame_id(frame_id)
    values: dict[str, int] = {}
    for i, sig in enumerate(msg.signals):
        r = raws[i % len(raws)] if raws else 0
        if sig.multiplexer_ids is None and sig.is_multiplexer:
            ids = sorted({i for s in msg.signals for i in (s.multiplexer_ids or ())})
            values[sig.name] = ids[r % len(ids)] if ids else 0
            continue
        v = r % (1 << sig.length)
        if sig.is_signed and v >= 1 << (sig.length - 1):
            v -= 1 << sig.length
        values[sig.name] = v
    payload = msg.encode(values, scaling=False, strict=False)
    return fuzz_id_bytes(frame_id) + bytes(payload)


class _RecordingClient:
    """Stands in for a TCP client of the socketcand server: records the replies."""

    def __init__(self) -> None:
        self.opened = True
        self.raw = True
        self.alive = True
        self.replies: list[str] = []

    def send_text(self, text: str, frame: bool = False) -> None:
        self.replies.append(text)


class FuzzTargets:
    """The decoders under test, each wrapped as ``target(data: bytes) -> reason``."""

    def __init__(self) -> None:
        self.codec = get_codec()
        self.decoder = FrameDecoder()
        self.slcan = SlcanAdapterBus()
        self.slcan.is_open = True
        self.socketcand = SocketcandServerBus()
        self._client = _RecordingClient()
        self.node_bus = can.Bus(interface="virtual", channel="fuzz-rig", receive_own_messages=False)
        # realtime clock: a fuzzed "advance" is refused instead of running the plant for
        # up to 16 s of sim time per input
        self.node = RigNode(self.node_bus, Plant(load_profile(), noise=False), clock="realtime")
        self.link = VirtualLink(channel="fuzz-link")
        self.targets: dict[str, Callable[[bytes], str]] = {
            "dbc_decode": self.dbc_decode,
            "serial_framing": self.serial_framing,
            "slcan_line": self.slcan_line,
            "socketcand_text": self.socketcand_text,
            "rig_node_frame": self.rig_node_frame,
            "link_frame": self.link_frame,
        }

    def close(self) -> None:
        """Release sockets, ptys and buses."""
        for closer in (
            self.slcan.shutdown,
            self.socketcand.shutdown,
            self.node_bus.shutdown,
            self.link.shutdown,
        ):
            with contextlib.suppress(Exception):
                closer()

    # -- targets --------------------------------------------------------------------------
    def dbc_decode(self, data: bytes) -> str:
        """First two bytes: the ID (:func:`fuzz_id`); the rest (up to 8): payload."""
        if len(data) < 2:
            return "short_input"
        can_id, ext = fuzz_id(data)
        try:
            self.codec.decode(can_id, data[2:10], is_extended_id=ext)
        except ProtocolError as exc:
            return exc.reason
        return "accepted"

    def serial_framing(self, data: bytes) -> str:
        before = dict(self.decoder.rejected)
        frames = self.decoder.feed(data + b"\x00")
        if frames:
            return "accepted"
        for reason, count in self.decoder.rejected.items():
            if count > before.get(reason, 0):
                return reason
        return "empty"

    def slcan_line(self, data: bytes) -> str:
        line = data.replace(b"\r", b"")[:80]
        before = Counter(self.slcan.rejected)
        reply = self.slcan._handle(line)
        self.slcan.is_open = True  # an accepted "C" would close it: keep fuzzing frames
        while self.slcan.recv(timeout=0) is not None:
            pass
        grew = self.slcan.rejected - before
        if grew:
            return next(iter(grew))
        return "accepted" if reply != b"\a" else "refused"

    def socketcand_text(self, data: bytes) -> str:
        text = data.decode("latin-1")
        before = Counter(self.socketcand.rejected)
        rest = self.socketcand._consume(self._client, text)  # type: ignore[arg-type]
        self._client.replies.clear()
        while self.socketcand.recv(timeout=0) is not None:
            pass
        grew = self.socketcand.rejected - before
        if grew:
            return next(iter(grew))
        return "incomplete" if rest else "accepted"

    def rig_node_frame(self, data: bytes) -> str:
        if len(data) < 2:
            return "short_input"
        can_id, ext = fuzz_id(data)
        before = Counter(self.node.stats.rejected)
        self.node.handle(can.Message(arbitration_id=can_id, data=data[2:10], is_extended_id=ext))
        # undo what an accepted SimControl may have switched on, to keep fuzzing decoders
        self.node.clock = "realtime"
        self.node.clear_faults()
        self.node._silent_until_wall = -1.0
        self.node._silent_until_us = -1
        grew = self.node.stats.rejected - before
        return next(iter(grew)) if grew else "accepted"

    def link_frame(self, data: bytes) -> str:
        if len(data) < 2:
            return "short_input"
        can_id, ext = fuzz_id(data)
        before = Counter(self.link.stats.rx_rejected)
        self.link._on_frame(can_id, data[2:10], 0.0, is_extended_id=ext)
        grew = Counter(self.link.stats.rx_rejected) - before
        return next(iter(grew)) if grew else "accepted"
