"""Minimal rig sides for back-to-back link tests, built on guidectl.protocol only.

Each rig can ``send(name, signals)`` / ``send_raw(can_id, data)`` towards the link and
``recv(timeout) -> (name, signals)`` what the link sent. They speak each transport the
way python-can's / guidectl's client side expects (see docs/protocol.md, "Rig-side
usage"): python-can's virtual bus, the COBS framing on a pty, an slcan adapter on a
pty, and a socketcand server on 127.0.0.1. Everything binds to loopback only.
"""

from __future__ import annotations

import abc
import contextlib
import itertools
import os
import select
import socket
import threading
import time
from typing import Any

import can

from guidectl.link import RigLink, open_link
from guidectl.protocol import FrameDecoder, encode_frame, get_codec

LOOPBACK = "127.0.0.1"
BACK_TO_BACK = ["virtual", "serial-pty", "slcan-pty", "socketcand"]
_channels = itertools.count()


class RigSide(abc.ABC):
    """Common encode/decode on top of ``send_raw`` / ``recv_raw``."""

    def __init__(self) -> None:
        self.codec = get_codec()

    def send(self, name: str, signals: dict[str, Any]) -> None:
        self.send_raw(*self.codec.encode(name, signals))

    def recv(self, timeout: float = 2.0) -> tuple[str, dict[str, Any]]:
        deadline = time.monotonic() + timeout
        while True:
            got = self.recv_raw(max(deadline - time.monotonic(), 0.0))
            if got is not None:
                return self.codec.decode(*got)
            if time.monotonic() >= deadline:
                raise TimeoutError("rig side received nothing")

    @abc.abstractmethod
    def send_raw(self, can_id: int, data: bytes) -> None:
        """Send one frame from the rig side."""

    @abc.abstractmethod
    def recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        """Receive one frame on the rig side (None on timeout)."""

    def close(self) -> None:  # noqa: B027 - optional hook, nothing to release by default
        """Release the rig side's resources (none by default)."""


class VirtualRig(RigSide):
    def __init__(self, channel: str) -> None:
        super().__init__()
        self.bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)

    def send_raw(self, can_id: int, data: bytes, **flags: Any) -> None:
        flags.setdefault("is_extended_id", self.codec.is_extended_id(can_id))
        self.bus.send(can.Message(arbitration_id=can_id, data=data, **flags))

    def recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        msg = self.bus.recv(timeout)
        return None if msg is None else (msg.arbitration_id, bytes(msg.data))

    def close(self) -> None:
        self.bus.shutdown()


class _PtyRig(RigSide):
    """The master end of a pseudo-terminal; the link opens the slave path."""

    def __init__(self) -> None:
        super().__init__()
        self.master, self._slave = os.openpty()
        self.path = os.ttyname(self._slave)
        os.set_blocking(self.master, False)

    def read_available(self, timeout: float) -> bytes:
        ready, _, _ = select.select([self.master], [], [], timeout)
        if not ready:
            return b""
        try:
            return os.read(self.master, 4096)
        except (BlockingIOError, OSError):
            return b""

    def write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            select.select([], [self.master], [], 1.0)
            try:
                n = os.write(self.master, view)
            except BlockingIOError:
                continue
            view = view[n:]

    def close(self) -> None:
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class SerialPtyRig(_PtyRig):
    """COBS framing on a pty: what a microcontroller rig does."""

    def __init__(self) -> None:
        super().__init__()
        self.seq = 0
        self.decoder = FrameDecoder()
        self._frames: list[tuple[int, bytes]] = []

    def send_raw(self, can_id: int, data: bytes) -> None:
        self.write(encode_frame(self.seq, can_id, data))
        self.seq = (self.seq + 1) % 256

    def recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        deadline = time.monotonic() + timeout
        while not self._frames:
            chunk = self.read_available(max(deadline - time.monotonic(), 0.0))
            self._frames += [(f.can_id, f.data) for f in self.decoder.feed(chunk)]
            if not self._frames and time.monotonic() >= deadline:
                return None
        return self._frames.pop(0)


class SlcanPtyRig(_PtyRig):
    """An slcan (LAWICEL) adapter on a pty."""

    def __init__(self) -> None:
        super().__init__()
        self._buf = b""
        self.commands: list[str] = []

    def send_raw(self, can_id: int, data: bytes) -> None:
        extended = self.codec.is_extended_id(can_id)
        head = f"T{can_id:08X}" if extended else f"t{can_id:03X}"
        self.write(f"{head}{len(data):d}{data.hex().upper()}\r".encode())

    def recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        deadline = time.monotonic() + timeout
        while True:
            while b"\r" in self._buf:
                line, self._buf = self._buf.split(b"\r", 1)
                text = line.decode()
                if text[:1] in ("t", "T"):
                    n = 3 if text[0] == "t" else 8  # standard / extended ID digits
                    dlc = int(text[1 + n])
                    return int(text[1 : 1 + n], 16), bytes.fromhex(text[2 + n : 2 + n + 2 * dlc])
                self.commands.append(text)  # C, O, S8 ...: answer OK
                self.write(b"\r")
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            self._buf += self.read_available(remaining)


class SocketcandRig(RigSide):
    """A socketcand server (rawmode only) on 127.0.0.1, one client."""

    def __init__(self, channel: str = "vcan0") -> None:
        super().__init__()
        self.channel = channel
        self.server = socket.create_server((LOOPBACK, 0))
        self.port = self.server.getsockname()[1]
        self.conn: socket.socket | None = None
        self._buf = ""
        self.handshake_error: BaseException | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._handshake, name="socketcand-rig", daemon=True)
        self._thread.start()

    def _expect(self, conn: socket.socket, text: str) -> None:
        got = conn.recv(256).decode()
        if got != text:
            raise AssertionError(f"socketcand rig expected {text!r}, got {got!r}")

    def _handshake(self) -> None:
        try:
            self.server.settimeout(10)
            while True:
                conn, _ = self.server.accept()
                conn.settimeout(5)
                try:
                    conn.sendall(b"< hi >")
                    first = conn.recv(256).decode()
                except OSError:  # the link's probe connects and resets at once
                    first = ""
                if not first:  # a client that only probed: wait for the next one
                    conn.close()
                    continue
                if first != f"< open {self.channel} >":
                    conn.close()
                    raise AssertionError(f"socketcand rig expected open, got {first!r}")
                break
            conn.sendall(b"< ok >")
            self._expect(conn, "< rawmode >")
            conn.sendall(b"< ok >")
            self.conn = conn
        except BaseException as exc:  # reported by wait_ready
            self.handshake_error = exc
        finally:
            self._ready.set()

    def wait_ready(self) -> None:
        self._ready.wait(10)
        self._thread.join(1)
        if self.handshake_error is not None:
            raise self.handshake_error
        assert self.conn is not None

    def send_raw(self, can_id: int, data: bytes) -> None:
        assert self.conn is not None
        now = time.time()
        ident = f"{can_id:08X}" if self.codec.is_extended_id(can_id) else f"{can_id:03X}"
        self.conn.sendall(f"< frame {ident} {now:.6f} {data.hex().upper()} >".encode())

    def recv_raw(self, timeout: float) -> tuple[int, bytes] | None:
        assert self.conn is not None
        deadline = time.monotonic() + timeout
        while True:
            start = self._buf.find("<")
            end = self._buf.find(">", start)
            if start >= 0 and end > start:
                text, self._buf = self._buf[start + 1 : end].split(), self._buf[end + 1 :]
                assert text[0] == "send", text
                can_id, dlc = int(text[1], 16), int(text[2], 16)
                return can_id, bytes(int(b, 16) for b in text[3 : 3 + dlc])
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            ready, _, _ = select.select([self.conn], [], [], remaining)
            if ready:
                self._buf += self.conn.recv(4096).decode()

    def close(self) -> None:
        self._thread.join(1)
        for sock in (self.conn, self.server):
            if sock is not None:
                with contextlib.suppress(OSError):
                    sock.close()


def open_pair(kind: str, **link_options) -> tuple[RigLink, RigSide]:
    """Open a rig side and a link of ``kind`` facing it."""
    rig: RigSide
    if kind == "virtual":
        channel = f"test-{next(_channels)}"
        rig = VirtualRig(channel)
        config = {"kind": "virtual", "channel": channel}
    elif kind == "serial-pty":
        rig = SerialPtyRig()
        config = {"kind": "serial", "url": rig.path}
    elif kind == "slcan-pty":
        rig = SlcanPtyRig()
        config = {
            "kind": "can",
            "interface": "slcan",
            "channel": rig.path,
            "bitrate": 1_000_000,
            "sleep_after_open": 0,
        }
    elif kind == "socketcand":
        rig = SocketcandRig()
        config = {
            "kind": "can",
            "interface": "socketcand",
            "host": LOOPBACK,
            "port": rig.port,
            "channel": rig.channel,
        }
    else:  # pragma: no cover
        raise ValueError(kind)
    try:
        link = open_link(**config, **link_options)
        if isinstance(rig, SocketcandRig):
            rig.wait_ready()
    except BaseException:
        rig.close()
        raise
    return link, rig
