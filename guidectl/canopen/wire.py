"""The drive's frames on python-can's socketcand connection, without python-can's frame code.

python-can's socketcand client formats every frame with per-byte f-strings, logs it at
DEBUG (the f-string is built whether or not DEBUG is on) and sets ``TCP_QUICKACK`` after
each write: ~30 µs per RPDO on this machine, in the loop's TPDO → RPDO path. On receive
it builds a ``can.Message`` for every frame of every TCP segment, and in raw mode the
drive's connection carries the whole bus, the rig's 29-bit sensor frames too: the TPDO
paid for the parsing of every frame that came with it.

:class:`SocketcandWire` writes the same ``< send ... >`` line (socketcand's raw-mode
protocol) on the same TCP connection in one ``send``, and (:meth:`~SocketcandWire.take`
... :meth:`~SocketcandWire.give_back`, while the loop's thread reads the drive's bus)
reads the connection itself, decoding only the 11-bit frames (CANopen's) and skipping
29-bit and error frames unparsed. It needs python-can's connection socket and buffers,
which python-can keeps private: :meth:`SocketcandWire.of` returns ``None`` when there
are none (another interface, another python-can), and the caller uses python-can as
before.

:func:`bus_fileno` and :func:`bus_pending` let one thread wait on several buses with
:func:`select.select`: the descriptor to wait on, and whether python-can has already
parsed frames that no ``select`` would see (socketcand reads a TCP segment of several
frames at once and hands them out one per ``recv``).
"""

from __future__ import annotations

import binascii
import select
import socket
from collections import deque
from typing import Any

from can.interfaces.socketcand import SocketCanDaemonBus

__all__ = ["SocketcandWire", "bus_fileno", "bus_pending"]

_SOCKET = "_SocketCanDaemonBus__socket"
_BUFFER = "_SocketCanDaemonBus__message_buffer"
_TEXT = "_SocketCanDaemonBus__receive_buffer"
_FRAME = b"< frame "
READ_SIZE = 65536
"""Bytes read from the connection at once (whatever has arrived, up to this)."""

_DONTWAIT = getattr(socket, "MSG_DONTWAIT", 0)
Frame = tuple[int, bytearray, float]
"""An 11-bit data frame: (CAN ID, data, the server's time stamp)."""


class SocketcandWire:
    """Frames straight onto a python-can socketcand bus's TCP connection.

    Parameters
    ----------
    sock : socket.socket
        The bus's connection (already in raw mode).
    """

    def __init__(self, sock: socket.socket, bus: Any = None) -> None:
        self._sock = sock
        self._bus = bus
        self._heads: dict[tuple[int, int], bytes] = {}
        self._tail = b""
        self._frames: deque[Frame] = deque()
        self.reading = False
        """:meth:`take` ... :meth:`give_back`: this wire, not python-can, reads."""

    @classmethod
    def of(cls, bus: Any) -> SocketcandWire | None:
        """The wire of a python-can socketcand bus, or ``None`` for any other bus."""
        if not isinstance(bus, SocketCanDaemonBus):
            return None
        sock = getattr(bus, _SOCKET, None)
        if not isinstance(sock, socket.socket) or not isinstance(getattr(bus, _TEXT, None), str):
            return None
        if not isinstance(getattr(bus, _BUFFER, None), deque):
            return None
        return cls(sock, bus)

    # -- receiving ---------------------------------------------------------------------------
    def take(self) -> list[Any]:
        """Read the connection here from now on (nobody may call the bus's ``recv``
        until :meth:`give_back`); returns the ``can.Message`` s python-can had parsed
        but not handed out, for the caller to dispatch first."""
        bus = self._bus
        pending: deque[Any] = getattr(bus, _BUFFER)
        old = list(pending)
        pending.clear()
        self._tail = getattr(bus, _TEXT).encode("ascii", "replace")
        setattr(bus, _TEXT, "")
        self.reading = True
        return old

    def give_back(self) -> list[Frame]:
        """python-can reads again (it gets the unfinished frame text); returns the
        frames decoded here but not read, for the caller to dispatch."""
        self.reading = False
        setattr(self._bus, _TEXT, self._tail.decode("ascii", "replace") + getattr(self._bus, _TEXT))
        self._tail = b""
        left = list(self._frames)
        self._frames.clear()
        return left

    def fileno(self) -> int:
        return self._sock.fileno()

    def pending(self) -> bool:
        """Frames decoded and not read yet (:meth:`read` returns one at once)."""
        return bool(self._frames)

    def read(self, timeout: float) -> Frame | None:
        """The next 11-bit data frame, waiting up to ``timeout`` s for the connection;
        ``None`` if nothing (or only frames that are skipped) came. ``OSError`` when the
        server has closed the connection."""
        if self._frames:
            return self._frames.popleft()
        if timeout <= 0 and _DONTWAIT:  # what has arrived, in one call
            try:
                chunk = self._sock.recv(READ_SIZE, _DONTWAIT)
            except BlockingIOError:
                return None
        else:
            ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout))
            if not ready:
                return None
            chunk = self._sock.recv(READ_SIZE)
        if not chunk:
            raise OSError("socketcand server closed the connection")
        self._feed(chunk)
        return self._frames.popleft() if self._frames else None

    def _feed(self, chunk: bytes) -> None:
        text = self._tail + chunk
        end = text.rfind(b">")
        if end < 0:
            self._tail = text[-512:]  # no frame is that long: junk, keep only the end
            return
        self._tail = text[end + 1 :]
        frames = self._frames
        for item in text[:end].split(b">"):
            start = item.find(_FRAME)
            if start < 0:
                continue  # "< error ... >" or another reply: not a data frame
            fields = item[start + 8 :].split()
            # socketcand: an 8-digit identifier is extended (the project's own frames)
            if len(fields) < 2 or len(fields[0]) == 8:
                continue
            try:
                can_id = int(fields[0], 16)
                data = bytearray(binascii.unhexlify(b"".join(fields[2:])))
                stamp = float(fields[1])
            except (ValueError, binascii.Error):
                continue  # as python-can: an unparsable frame is dropped
            if can_id <= 0x7FF and len(data) <= 8:
                frames.append((can_id, data, stamp))

    # -- sending -----------------------------------------------------------------------------

    def send(self, cob_id: int, data: bytes) -> None:
        """Send one 11-bit data frame (``OSError`` if the connection is gone)."""
        key = (cob_id, len(data))
        head = self._heads.get(key)
        if head is None:
            if not 0 <= cob_id <= 0x7FF or len(data) > 8:
                raise ValueError(f"not a classic 11-bit frame: 0x{cob_id:X}, {len(data)} bytes")
            head = self._heads[key] = b"< send %03X %X " % key
        self._sock.sendall(head + data.hex(" ").encode() + b" >")


def bus_fileno(bus: Any) -> int | None:
    """The descriptor that becomes readable when ``bus`` receives (``None``: none
    known; the caller cannot wait on it with ``select``)."""
    sock = getattr(bus, _SOCKET, None) if isinstance(bus, SocketCanDaemonBus) else None
    if isinstance(sock, socket.socket):
        fd = sock.fileno()
        return fd if fd >= 0 else None
    try:
        fd = int(bus.fileno())
    except (AttributeError, NotImplementedError, OSError, TypeError, ValueError):
        return None
    return fd if fd >= 0 else None


def bus_pending(bus: Any) -> bool:
    """Frames python-can has parsed but not handed out yet (``recv`` returns one at once)."""
    return bool(getattr(bus, _BUFFER, None))
