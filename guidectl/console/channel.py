"""The wire between the loop's process and the console's web-server process.

Two OS pipes carry one JSON object per line:

* loop -> server: samples, events, settings (``meta``), replies to commands, ``end``;
* server -> loop: ``ready`` once, then commands.

Every message is at most :data:`MAX_MESSAGE` bytes (``PIPE_BUF``), so one ``write`` of it
to a pipe is atomic: with the write end non-blocking it either goes whole or fails with
``EAGAIN`` and nothing is written -- never half a line. The loop's side never waits:
:class:`Outlet` drops a sample the pipe has no room for and keeps a bounded backlog of
the messages that must arrive (events, replies, settings); :class:`Inlet` reads what
is there and returns.

Message kinds (``"k"``): loop -> server ``s`` (``"s"``: one sample), ``e`` (``"e"``: one
loop event), ``m`` (settings: ``controller``, ``recording``, ``running``), ``r`` (reply:
``id`` and ``ok`` or ``error`` with ``status``), ``end``; server -> loop ``ready``, ``c``
(command: ``id``, ``c`` the command name, ``v`` the request's value).
"""

from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import select
from collections import deque
from typing import Any

from guidectl.jsonsafe import json_safe

__all__ = ["MAX_MESSAGE", "Inlet", "Outlet", "clean", "encode", "grow_pipe"]

log = logging.getLogger(__name__)

MAX_MESSAGE = select.PIPE_BUF
"""Longest message, bytes (one atomic pipe write)."""

BACKLOG = 2000
"""Most must-arrive messages the loop keeps while the server does not read."""

PIPE_SIZE = 1 << 20
"""Pipe capacity asked for (Linux ``F_SETPIPE_SZ``; 64 KiB elsewhere), bytes."""

_F_SETPIPE_SZ = getattr(fcntl, "F_SETPIPE_SZ", 1031)


def grow_pipe(fd: int, size: int = PIPE_SIZE) -> int:
    """Ask for a larger pipe buffer (best effort); the capacity it has, bytes."""
    try:
        return int(fcntl.fcntl(fd, _F_SETPIPE_SZ, size))
    except OSError:
        return 65536


clean = json_safe
"""JSON-able with non-finite floats as null (:func:`guidectl.jsonsafe.json_safe`)."""


def encode(msg: dict[str, Any]) -> bytes:
    """One message as a JSON line (non-finite floats as null).

    Raises
    ------
    ValueError
        When the line is longer than :data:`MAX_MESSAGE`.
    """
    line = json.dumps(clean(msg), separators=(",", ":"), allow_nan=False).encode() + b"\n"
    if len(line) > MAX_MESSAGE:
        raise ValueError(f"console message of {len(line)} bytes (most {MAX_MESSAGE})")
    return line


class Outlet:
    """The writing end of a pipe that never blocks its caller.

    Parameters
    ----------
    fd : int
        The pipe's write end (made non-blocking here; owned: :meth:`close` closes it).
    backlog : int
        Most must-arrive messages kept while the reader is behind (the oldest is
        dropped beyond, and counted).
    """

    def __init__(self, fd: int, backlog: int = BACKLOG) -> None:
        os.set_blocking(fd, False)
        self.fd = fd
        self.backlog: deque[bytes] = deque()
        self.backlog_max = backlog
        self.dropped = 0
        self.lost = 0
        self.closed = False

    def _encode(self, msg: dict[str, Any]) -> bytes | None:
        """The message's line, or ``None`` (logged) for one that cannot be sent: the
        loop's thread must not fail on a message."""
        try:
            return encode(msg)
        except (TypeError, ValueError) as exc:
            self.lost += 1
            log.error("console channel: message not sent (%s)", exc)
            return None

    def _write(self, line: bytes) -> bool:
        """One atomic write; ``False`` if the pipe is full (or gone)."""
        if self.closed:
            return False
        try:
            os.write(self.fd, line)
        except BlockingIOError:
            return False
        except OSError as exc:  # the reader has gone (EPIPE)
            if exc.errno != errno.EPIPE:
                log.error("console channel: %s", exc)
            self.closed = True
            return False
        return True

    def offer(self, msg: dict[str, Any]) -> bool:
        """Send a message that may be lost (a sample): dropped when the pipe is full or
        must-arrive messages are still waiting."""
        if self.backlog and not self.flush():
            self.dropped += 1
            return False
        line = self._encode(msg)
        if line is not None and self._write(line):
            return True
        self.dropped += 1
        return False

    def send(self, msg: dict[str, Any]) -> None:
        """Send a message that must arrive: written now, or kept (in order) for
        :meth:`flush`."""
        line = self._encode(msg)
        if line is None or (not self.backlog and self._write(line)) or self.closed:
            return
        if len(self.backlog) >= self.backlog_max:
            self.backlog.popleft()
            self.lost += 1
        self.backlog.append(line)

    def flush(self) -> bool:
        """Write what the backlog holds, while the pipe takes it; ``True`` when empty."""
        while self.backlog:
            if not self._write(self.backlog[0]):
                return False
            self.backlog.popleft()
        return True

    def close(self) -> None:
        """Close the pipe (the reader sees the end of the file)."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
        self.closed = True


class Inlet:
    """The reading end of a pipe: whole messages, without waiting (``blocking=False``)
    or waiting for the next ones (``blocking=True``, for the server's reader thread).

    Parameters
    ----------
    fd : int
        The pipe's read end (owned: :meth:`close` closes it).
    blocking : bool
        Whether :meth:`read` waits for data.
    """

    def __init__(self, fd: int, blocking: bool = False) -> None:
        os.set_blocking(fd, blocking)
        self.fd = fd
        self._partial = b""
        self.eof = False

    def read(self) -> list[dict[str, Any]]:
        """The whole messages that have arrived (an empty list when none; :attr:`eof`
        once the writer has closed its end). A line that is not a JSON object is
        logged and skipped."""
        if self.eof or self.fd < 0:
            return []
        try:
            data = os.read(self.fd, 1 << 16)
        except BlockingIOError:
            return []
        if not data:
            self.eof = True
            return []
        *lines, self._partial = (self._partial + data).split(b"\n")
        out = []
        for line in lines:
            try:
                msg = json.loads(line)
            except ValueError:
                msg = None
            if isinstance(msg, dict):
                out.append(msg)
            else:
                log.error("console channel: not a message: %.80r", line)
        return out

    def close(self) -> None:
        """Close the pipe."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1
