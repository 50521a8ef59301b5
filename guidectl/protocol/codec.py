"""Encode and decode the rig's messages, through cantools and ``rig.dbc`` only.

The DBC next to this module is the single definition of every message; this module
adds nothing to it but checks. It is direction-agnostic: the controller encodes
commands and decodes sensor frames, the virtual rig (``firmware_sim``) does the
opposite with the very same :class:`Codec`.

Encoding always goes through cantools with ``strict=True`` (every signal of the message
given, none unknown, each within its DBC range). Decoding goes through cantools too and
then checks what cantools does not (``cantools`` decodes out-of-range raw values and
accepts longer payloads silently). Every failure raises
:class:`~guidectl.errors.ProtocolError` whose ``reason`` is one of :data:`ENCODE_REASONS`
or :data:`DECODE_REASONS`.

Decoded values are in the DBC's units (µm, µm/s, mm/s, N, ms, µs); value-table signals
come back as the plain ``str`` of their choice name. :mod:`guidectl.protocol.messages`
turns them into typed, SI-unit dataclasses.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import Any

import cantools
from cantools.database import Database, Message
from cantools.database.conversion import IdentityConversion
from cantools.database.errors import DecodeError, EncodeError
from cantools.database.namedsignalvalue import NamedSignalValue

from guidectl.errors import ConfigError, ProtocolError

SignalValue = int | float | str
"""A signal value as given to :meth:`Codec.encode` or returned by :meth:`Codec.decode`."""

DECODE_REASONS = ("unknown_id", "bad_dlc", "undecodable", "bad_enum", "out_of_range")
"""``ProtocolError.reason`` tags raised by :meth:`Codec.decode`."""

ENCODE_REASONS = (
    "unknown_message",
    "unknown_signal",
    "missing_signal",
    "bad_type",
    "bad_enum",
    "out_of_range",
)
"""``ProtocolError.reason`` tags raised by :meth:`Codec.encode`."""

COUNTER_SIGNAL = "Counter"
"""Name of the rolling-counter signal; every message in rig.dbc has one."""

MAX_STANDARD_ID = 0x7FF
MAX_EXTENDED_ID = 0x1FFFFFFF

ID_BASE = 0x0FF
"""Base (top 11 bits) of every project identifier: the 29-bit ID is ``ID_BASE << 18 | n``.

A standard CANopen frame with an 11-bit ID ``<= 0x0FF`` (NMT, SYNC, every EMCY) wins
arbitration against all of the project's frames; the project's frames win against TIME,
PDOs, SDOs, heartbeats and LSS. See docs/protocol.md, "ID plan"."""
ID_PREFIX = ID_BASE << 18
"""``0x03FC0000``: the project's 29-bit identifiers are ``ID_PREFIX | n``, ``n < 0x800``
(the message's number in the old 11-bit plan, which keeps the order of priority)."""

_MISSING = object()
_REAL = (int, float)  # numpy's float64 is a float


def default_dbc_path() -> str:
    """Path of the packaged ``rig.dbc``."""
    return str(resources.files("guidectl.protocol").joinpath("rig.dbc"))


@dataclass(frozen=True)
class SignalInfo:
    """One signal of a message, as rig.dbc defines it."""

    name: str
    unit: str
    minimum: float | None
    maximum: float | None
    scale: float
    offset: float
    length: int
    is_signed: bool
    choices: Mapping[int, str] | None
    is_multiplexer: bool
    multiplexer_ids: tuple[int, ...] | None
    comment: str | None


@dataclass(frozen=True)
class MessageInfo:
    """One message of rig.dbc: identity, timing, direction and signals."""

    name: str
    frame_id: int
    is_extended_id: bool
    """``True`` for a 29-bit identifier (every message of rig.dbc, see :data:`ID_PREFIX`)."""
    length: int
    cycle_time_s: float | None
    """``GenMsgCycleTime`` in seconds, ``None`` for a pure event message."""
    send_type: str | None
    senders: tuple[str, ...]
    receivers: tuple[str, ...]
    signals: tuple[SignalInfo, ...]
    counter_modulo: int | None
    """``2**bits`` of the ``Counter`` signal, or ``None`` if the message has none."""
    comment: str | None

    def signal(self, name: str) -> SignalInfo:
        for sig in self.signals:
            if sig.name == name:
                return sig
        raise KeyError(name)


def _message_info(msg: Message) -> MessageInfo:
    signals = tuple(
        SignalInfo(
            name=s.name,
            unit=s.unit or "",
            minimum=s.minimum,
            maximum=s.maximum,
            scale=s.scale,
            offset=s.offset,
            length=s.length,
            is_signed=s.is_signed,
            choices={int(k): str(v) for k, v in s.choices.items()} if s.choices else None,
            is_multiplexer=s.is_multiplexer,
            multiplexer_ids=tuple(s.multiplexer_ids) if s.multiplexer_ids else None,
            comment=s.comment,
        )
        for s in msg.signals
    )
    counter = next((s for s in signals if s.name == COUNTER_SIGNAL), None)
    receivers = sorted({r for s in msg.signals for r in s.receivers})
    return MessageInfo(
        name=msg.name,
        frame_id=msg.frame_id,
        is_extended_id=bool(msg.is_extended_frame),
        length=msg.length,
        cycle_time_s=msg.cycle_time / 1000.0 if msg.cycle_time else None,
        send_type=msg.send_type,
        senders=tuple(msg.senders),
        receivers=tuple(receivers),
        signals=signals,
        counter_modulo=2**counter.length if counter is not None else None,
        comment=msg.comment,
    )


class _Entry:
    """Per-message data prepared once at load (the hot paths use only this).

    The strict checks of cantools' ``encode(strict=True)`` (every signal given, none
    unknown, each within its DBC range, choice names known) are done here against
    tables built once, then cantools packs the frame (``strict=False``): the same
    checks, the same tolerance, without cantools re-deriving them per call. Decoding
    asks cantools for raw choice values (``decode_choices=False``) and maps them with a
    table, instead of building a ``NamedSignalValue`` per signal.
    """

    __slots__ = (
        "message",
        "info",
        "signals",
        "choice_names",
        "limits",
        "frame_id",
        "length",
        "is_extended",
        "plain_keys",
        "choice_by_raw",
        "checks",
        "conversions",
    )

    def __init__(self, message: Message) -> None:
        self.message = message
        self.info = _message_info(message)
        self.frame_id = message.frame_id
        self.length = message.length
        self.is_extended = bool(message.is_extended_frame)
        self.signals = {s.name: s for s in message.signals}
        self.choice_names = {
            s.name: frozenset(str(v) for v in s.choices.values())
            for s in message.signals
            if s.choices
        }
        # Range check, on decode and encode: tolerance as cantools' own encode check.
        self.limits = {
            s.name: (
                -math.inf if s.minimum is None else s.minimum - abs(s.scale) * 1e-6,
                math.inf if s.maximum is None else s.maximum + abs(s.scale) * 1e-6,
            )
            for s in message.signals
        }
        # The exact key set of a non-multiplexed message (None: multiplexed, the set
        # depends on the multiplexer's value -- cantools' strict check decides).
        self.plain_keys = (
            None if message.is_multiplexed() else frozenset(s.name for s in message.signals)
        )
        self.choice_by_raw = {
            s.name: {int(k): str(v) for k, v in s.choices.items()}
            for s in message.signals
            if s.choices
        }
        # (name, low, high, choice names or None) per signal, for the encode fast path
        self.checks = tuple(
            (s.name, *self.limits[s.name], self.choice_names.get(s.name)) for s in message.signals
        )

        # quantise's table: (name, low, high, choice names, rule, conversion) per signal;
        # rule 0 a choice (the name is kept), 1 an integer identity (round, as cantools'
        # IdentityConversion), 2 any other integer conversion (cantools' own methods).
        # A float signal (packed as IEEE bits) leaves the table None: the round trip.
        def rule(s: Any) -> int:
            if s.choices:
                return 0
            return 1 if type(s.conversion) is IdentityConversion else 2

        self.conversions = (
            None
            if any(s.conversion.is_float for s in message.signals)
            else tuple(
                (s.name, *self.limits[s.name], self.choice_names.get(s.name), rule(s), s.conversion)
                for s in message.signals
            )
        )


class Codec:
    """The rig protocol: ``rig.dbc`` loaded once, encode/decode with checks.

    Parameters
    ----------
    dbc:
        Path of a DBC file; the packaged ``rig.dbc`` if omitted.
    """

    def __init__(self, dbc: str | os.PathLike[str] | None = None) -> None:
        path = os.fspath(dbc) if dbc is not None else default_dbc_path()
        try:
            db = cantools.database.load_file(path, strict=True)
        except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
            raise ConfigError(f"cannot load DBC {path!r}: {exc}") from exc
        if not isinstance(db, Database):
            raise ConfigError(f"{path!r} is not a CAN database")
        self._db = db
        self.path = path
        self._by_name: dict[str, _Entry] = {}
        self._by_id: dict[int, _Entry] = {}
        for msg in self._db.messages:
            limit = MAX_EXTENDED_ID if msg.is_extended_frame else MAX_STANDARD_ID
            if not 0 <= msg.frame_id <= limit:
                raise ConfigError(
                    f"{path}: message {msg.name}: frame ID 0x{msg.frame_id:X} too big"
                )
            if msg.frame_id in self._by_id:
                raise ConfigError(f"{path}: frame ID 0x{msg.frame_id:X} used twice")
            entry = _Entry(msg)
            self._by_name[msg.name] = entry
            self._by_id[msg.frame_id] = entry

    # -- introspection -------------------------------------------------------------
    @property
    def database(self) -> Database:
        """The underlying cantools database (read-only use, please)."""
        return self._db

    @property
    def names(self) -> tuple[str, ...]:
        """Message names in frame-ID order."""
        return tuple(e.info.name for _, e in sorted(self._by_id.items()))

    @property
    def messages(self) -> tuple[MessageInfo, ...]:
        """Every message, in frame-ID order."""
        return tuple(e.info for _, e in sorted(self._by_id.items()))

    def info(self, name_or_id: str | int) -> MessageInfo:
        """The :class:`MessageInfo` of a message given by name or frame ID."""
        table: Mapping[Any, _Entry] = self._by_id if isinstance(name_or_id, int) else self._by_name
        try:
            return table[name_or_id].info
        except KeyError:
            raise ProtocolError(
                f"no message {name_or_id!r} in {self.path}", "unknown_message"
            ) from None

    def frame_id(self, name: str) -> int:
        return self.info(name).frame_id

    def name_of(self, frame_id: int) -> str:
        return self.info(frame_id).name

    def is_extended_id(self, frame_id: int) -> bool:
        """Whether frames with ID ``frame_id`` go on the bus with a 29-bit identifier.

        A message of rig.dbc: as the DBC says. Any other ID (never sent by the project's
        links): extended if it does not fit 11 bits.
        """
        entry = self._by_id.get(frame_id)
        if entry is None:
            return frame_id > MAX_STANDARD_ID
        return entry.info.is_extended_id

    # -- encode --------------------------------------------------------------------
    def encode(self, name: str, signals: Mapping[str, Any]) -> tuple[int, bytes]:
        """Encode ``signals`` (DBC units) as message ``name``.

        Returns ``(arbitration_id, payload)``. Raises :class:`ProtocolError` with reason
        ``unknown_message``, ``unknown_signal``, ``missing_signal``, ``bad_type``,
        ``bad_enum`` or ``out_of_range``; nothing is encoded unless every check of
        cantools' ``strict=True`` passes.
        """
        entry = self._by_name.get(name)
        if entry is None:
            raise ProtocolError(f"no message named {name!r}", "unknown_message")
        if entry.plain_keys is not None and self._checked(entry, signals):
            try:
                data = entry.message.encode(signals, scaling=True, padding=False, strict=False)
            except (EncodeError, ValueError, OverflowError, KeyError) as exc:
                raise ProtocolError(f"{name}: {exc}", "out_of_range") from exc
            return entry.frame_id, data
        return self._encode_strict(entry, signals)

    @staticmethod
    def _checked(entry: _Entry, signals: Mapping[str, Any]) -> bool:
        """The fast path's checks: ``True`` if ``signals`` is plainly valid, ``False`` to
        let the general path decide (and classify the error)."""
        if len(signals) != len(entry.checks):
            return False
        for key, low, high, choices in entry.checks:
            value = signals.get(key, _MISSING)
            vt = type(value)
            if vt is str:
                if choices is None or value not in choices:
                    return False
            elif vt is float or vt is int or (vt is not bool and isinstance(value, _REAL)):
                if choices is not None or not low <= value <= high:  # NaN fails too
                    return False
            else:  # missing, bool, NamedSignalValue, wrong type
                return False
        return True

    def _encode_strict(self, entry: _Entry, signals: Mapping[str, Any]) -> tuple[int, bytes]:
        """The general path: multiplexed messages, unusual types, and every error."""
        name = entry.info.name
        values = dict(signals)
        for key, value in values.items():
            if key not in entry.signals:
                raise ProtocolError(f"{name}: no signal named {key!r}", "unknown_signal")
            if isinstance(value, NamedSignalValue):
                continue
            if isinstance(value, str):
                if value not in entry.choice_names.get(key, ()):
                    raise ProtocolError(f"{name}.{key}: {value!r} is not a choice", "bad_enum")
            elif isinstance(value, int | float):
                if not math.isfinite(value):
                    raise ProtocolError(f"{name}.{key}: {value!r} is not finite", "out_of_range")
            else:
                raise ProtocolError(
                    f"{name}.{key}: cannot encode a {type(value).__name__}", "bad_type"
                )
        try:
            data = entry.message.encode(values, scaling=True, padding=False, strict=True)
        except (EncodeError, ValueError, OverflowError, KeyError) as exc:
            raise ProtocolError(f"{name}: {exc}", self._encode_reason(entry, values)) from exc
        return entry.frame_id, data

    @staticmethod
    def _encode_reason(entry: _Entry, values: dict[str, Any]) -> str:
        """Classify a cantools encode failure (error path only)."""
        try:
            used = entry.message.gather_signals(values)
        except EncodeError:
            return "missing_signal"
        except (KeyError, ValueError):
            return "bad_enum"
        if set(values) - set(used):
            return "unknown_signal"
        return "out_of_range"

    # -- quantise (encode + decode without the bits) -----------------------------------
    def quantise(self, name: str, signals: Mapping[str, Any]) -> dict[str, SignalValue]:
        """What ``decode(*encode(name, signals))`` returns, without packing the frame.

        Every signal goes through its own cantools conversion (the DBC's scale and
        offset: ``raw_to_scaled(numeric_scaled_to_raw(v))``), so the values are those a
        receiver decodes, to the last bit; choice names stay names. For an in-process
        peer that shares this codec (``firmware_sim.inproc``). The checks are
        :meth:`encode`'s: an invalid message raises the :class:`ProtocolError` that
        :meth:`encode` raises; a multiplexed message takes the encode/decode path.
        """
        entry = self._by_name.get(name)
        if entry is None:
            raise ProtocolError(f"no message named {name!r}", "unknown_message")
        table = entry.conversions
        if entry.plain_keys is None or table is None or len(signals) != len(table):
            return self._round_trip(entry, signals)
        out: dict[str, SignalValue] = {}
        for key, low, high, choices, rule, conversion in table:  # _checked's checks, inline
            value = signals.get(key, _MISSING)
            vt = type(value)
            if vt is str:
                if choices is None or value not in choices:
                    return self._round_trip(entry, signals)
                out[key] = value
            elif vt is float or vt is int or (vt is not bool and isinstance(value, _REAL)):
                if choices is not None or not low <= value <= high:  # NaN fails too
                    return self._round_trip(entry, signals)
                if rule == 1:
                    out[key] = round(value)
                else:
                    out[key] = conversion.raw_to_scaled(  # type: ignore[assignment]
                        conversion.numeric_scaled_to_raw(value), decode_choices=False
                    )  # a number: without choices, never a NamedSignalValue
            else:
                return self._round_trip(entry, signals)
        return out

    def _round_trip(self, entry: _Entry, signals: Mapping[str, Any]) -> dict[str, SignalValue]:
        """quantise's general path: encode (raising its errors), then decode."""
        return self.decode(*self.encode(entry.info.name, signals), is_extended_id=None)[1]

    # -- decode --------------------------------------------------------------------
    def decode(
        self,
        arbitration_id: int,
        data: bytes | bytearray,
        *,
        is_extended_id: bool | None = None,
    ) -> tuple[str, dict[str, SignalValue]]:
        """Decode one frame; returns ``(name, signals)`` in DBC units.

        ``is_extended_id`` is the frame's IDE flag as received; ``None`` (a transport
        without one) skips that check. Raises :class:`ProtocolError` with reason
        ``unknown_id`` (not in rig.dbc, or the right number with the wrong ID format, e.g.
        a standard 11-bit CANopen frame), ``bad_dlc`` (payload length differs from the
        DBC's), ``undecodable`` (cantools cannot decode it, e.g. an undefined multiplexer
        value), ``bad_enum`` (raw value not in the signal's value table) or
        ``out_of_range`` (outside the DBC's [min, max]).
        """
        entry = self._by_id.get(arbitration_id)
        if entry is None or (is_extended_id is not None and is_extended_id != entry.is_extended):
            kind = {True: "extended ", False: "standard ", None: ""}[is_extended_id]
            raise ProtocolError(f"unknown {kind}frame ID 0x{arbitration_id:X}", "unknown_id")
        if len(data) != entry.length:
            raise ProtocolError(
                f"{entry.info.name}: {len(data)} data bytes, DBC says {entry.length}", "bad_dlc"
            )
        try:
            decoded = entry.message.decode_simple(
                data if type(data) is bytes else bytes(data),
                decode_choices=False,
                scaling=True,
                allow_truncated=False,
                allow_excess=False,
            )
        except (DecodeError, ValueError) as exc:
            raise ProtocolError(f"{entry.info.name}: {exc}", "undecodable") from exc
        limits = entry.limits
        choice_by_raw = entry.choice_by_raw
        for key, value in decoded.items():
            names = choice_by_raw.get(key)
            if names is not None:
                choice = names.get(value)  # type: ignore[arg-type]
                if choice is None:
                    raise ProtocolError(
                        f"{entry.info.name}.{key}: raw {value!r} is not in the value table",
                        "bad_enum",
                    )
                decoded[key] = choice
                continue
            low, high = limits[key]
            if not low <= value <= high:  # type: ignore[operator]
                raise ProtocolError(
                    f"{entry.info.name}.{key}: {value!r} outside "
                    f"[{entry.signals[key].minimum}, {entry.signals[key].maximum}]",
                    "out_of_range",
                )
        return entry.info.name, decoded  # type: ignore[return-value]


@cache
def get_codec() -> Codec:
    """The process-wide codec of the packaged ``rig.dbc`` (loaded on first use)."""
    return Codec()


def encode(name: str, signals: Mapping[str, Any]) -> tuple[int, bytes]:
    """:meth:`Codec.encode` with the packaged ``rig.dbc``."""
    return get_codec().encode(name, signals)


def decode(arbitration_id: int, data: bytes | bytearray) -> tuple[str, dict[str, SignalValue]]:
    """:meth:`Codec.decode` with the packaged ``rig.dbc``."""
    return get_codec().decode(arbitration_id, data)
