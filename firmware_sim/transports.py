"""The rig side of each link, as python-can buses (``can.BusABC``).

Each class is the server-side mirror of a client interface that guidectl uses
unchanged:

* :class:`SocketcandServerBus` -- a loopback TCP server speaking the socketcand
  raw-mode protocol (``< hi >``, ``< open ch >``, ``< rawmode >``, ``< frame ... >``,
  ``< send ... >``), so that python-can's own ``socketcand`` client connects. Any
  number of clients share the bus: every frame (the rig's and each client's) reaches
  every other client, as on a real bus.
* :class:`SlcanAdapterBus` -- a Lawicel/CANable slcan adapter emulated on a
  pseudo-terminal, so that python-can's ``slcan`` interface with
  ``channel=/dev/pts/N`` works unchanged.
* :class:`SerialFramedBus` -- the guidectl serial framing (COBS + CRC-16 + sequence
  number, :mod:`guidectl.protocol.framing`) on a pseudo-terminal, as a
  microcontroller rig would speak it.

The rig node (:mod:`firmware_sim.node`) talks to any ``can.BusABC`` -- these, or
python-can's ``virtual`` bus in-process, or a real CAN interface.

Malformed input on every link is counted by reason in ``rejected`` and refused;
the server keeps running. Only loopback addresses are bound unless
``allow_remote=True`` is given explicitly.
"""

from __future__ import annotations

import abc
import contextlib
import errno
import ipaddress
import logging
import math
import os
import queue
import random
import select
import socket
import threading
import time
import tty
from collections import Counter
from collections.abc import Callable
from typing import Any

import can

from guidectl.errors import ConfigError, ProtocolError
from guidectl.protocol.budget import can_frame_bits
from guidectl.protocol.counters import CounterCheck
from guidectl.protocol.framing import FrameDecoder, encode_frame

__all__ = ["SerialFramedBus", "SlcanAdapterBus", "SocketcandServerBus", "check_bind_address"]

log = logging.getLogger(__name__)

_HANDSHAKE_SETTLE = 0.05
"""Seconds between the rawmode ``< ok >`` and the first frame: python-can's client
reads each handshake reply with one ``recv`` and compares it exactly, so a frame
must not share that TCP segment."""


_SNDBUF = 256 * 1024
"""Kernel send buffer per socketcand client, bytes."""


def check_bind_address(host: str, allow_remote: bool = False) -> str:
    """Refuse non-loopback bind addresses unless explicitly allowed.

    Parameters
    ----------
    host : str
        Address to bind.
    allow_remote : bool
        The explicit opt-in for a non-loopback address.

    Returns
    -------
    str
        ``host``.

    Raises
    ------
    ConfigError
        For a non-loopback (or unparsable) address without ``allow_remote``.
    """
    try:
        addr = ipaddress.ip_address(host)
    except ValueError:
        if host == "localhost":
            return "127.0.0.1"
        raise ConfigError(f"bind address must be a numeric IP address (got {host!r})") from None
    if not addr.is_loopback and not allow_remote:
        raise ConfigError(
            f"refusing to bind {host}: not a loopback address (pass --allow-remote to override)"
        )
    return host


DEFAULT_BITRATE = 1_000_000
"""Bit rate of the emulated CAN bus, bit/s (socketcand and slcan)."""
SLCAN_BITRATES = {
    "S0": 10_000,
    "S1": 20_000,
    "S2": 50_000,
    "S3": 100_000,
    "S4": 125_000,
    "S5": 250_000,
    "S6": 500_000,
    "S7": 800_000,
    "S8": 1_000_000,
}
"""The Lawicel ``S`` codes."""


def slcan_btr_bitrate(btr0: int, btr1: int) -> float:
    """Bit rate of a Lawicel ``sxxyy`` setting (SJA1000 BTR0/BTR1 at 16 MHz), bit/s."""
    brp = btr0 & 0x3F
    tseg1 = btr1 & 0x0F
    tseg2 = (btr1 >> 4) & 0x07
    return 16e6 / (2 * (brp + 1) * (3 + tseg1 + tseg2))


class BusCapacity:
    """The emulated bus's capacity: frames take their worst-case bit time
    (:func:`guidectl.protocol.budget.can_frame_bits`) at :attr:`bitrate`, one after the
    other; a frame that finds the bus busy waits (``delayed``, its timestamp is the time it
    leaves the bus), and one that finds :attr:`QUEUE_FRAMES` frames already waiting is
    lost (``dropped``), as in a CAN controller's transmit queue.

    Time is :attr:`clock` (monotonic seconds by default; the rig node sets it to its sim
    clock, so that in lockstep the bus carries what it would in that much sim time).
    Frames with an identifier in :attr:`exempt_ids` (the virtual rig's own lockstep
    channel) are not counted.

    Parameters
    ----------
    bitrate : float
        Bits per second (> 0).
    """

    QUEUE_FRAMES = 16
    """Frames that may wait for the bus (a CAN controller's transmit queue)."""

    def __init__(self, bitrate: float = DEFAULT_BITRATE) -> None:
        self.set_bitrate(bitrate)
        self.carried = 0
        self.delayed = 0
        self.dropped = 0
        self._done: list[float] = []  # completion times of frames still on / for the bus
        self._lock = threading.Lock()
        self.clock: Callable[[], float] = time.monotonic
        self.exempt_ids: frozenset[int] = frozenset()

    def set_clock(self, clock: Callable[[], float]) -> None:
        """Run on ``clock`` from now on (the rig node's sim time). Frames queued on the
        old clock are forgotten: their completion times mean nothing on the new one (a
        drive's boot-up frames, sent before the node existed, would otherwise wait
        "forever" and fill the queue)."""
        with self._lock:
            self.clock = clock
            self._done = []

    def set_bitrate(self, bitrate: float) -> None:
        """Change the bit rate (bit/s)."""
        if not (isinstance(bitrate, int | float) and bitrate > 0):
            raise ConfigError(f"bitrate must be > 0 bit/s (got {bitrate!r})")
        self.bitrate = float(bitrate)

    def admit(self, msg: can.Message) -> float | None:
        """Put ``msg`` on the bus now; return how long (s) until it has been carried, or
        None when it is lost (queue full)."""
        if msg.arbitration_id in self.exempt_ids:
            return 0.0
        now = self.clock()
        bits = can_frame_bits(0 if msg.is_remote_frame else len(msg.data), msg.is_extended_id)
        with self._lock:
            done = [t for t in self._done if t > now]
            if len(done) > self.QUEUE_FRAMES:
                self._done = done
                self.dropped += 1
                return None
            start = max(now, done[-1]) if done else now
            if start > now:
                self.delayed += 1
            end = start + bits / self.bitrate
            done.append(end)
            self._done = done
            self.carried += 1
            return end - now

    def stats(self) -> dict[str, float]:
        """``bitrate``, ``carried``, ``delayed``, ``dropped`` (JSON-able)."""
        return {
            "bitrate": self.bitrate,
            "carried": self.carried,
            "delayed": self.delayed,
            "dropped": self.dropped,
        }


class _QueueBus(can.BusABC):
    """Common part: an inbox queue filled by reader threads and rejection counters."""

    def __init__(self, channel: str, **kwargs: Any) -> None:
        self._inbox: queue.Queue[can.Message] = queue.Queue(maxsize=100_000)
        self.rejected: Counter[str] = Counter()
        self.received = 0
        self.sent = 0
        self._closed = threading.Event()
        super().__init__(channel=channel, **kwargs)

    def _put(self, msg: can.Message) -> None:
        self.received += 1
        try:
            self._inbox.put_nowait(msg)
        except queue.Full:
            self.rejected["inbox_overflow"] += 1

    def _reject(self, reason: str, detail: object = "") -> None:
        self.rejected[reason] += 1
        log.debug("rejected input (%s): %r", reason, detail)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            return self._inbox.get(
                timeout=timeout
            ) if timeout != 0 else self._inbox.get_nowait(), False
        except queue.Empty:
            return None, False


# -- socketcand ---------------------------------------------------------------------------


class _SocketcandClient:
    """One TCP client of the socketcand server, with its own writer thread.

    The rig thread only queues text (:meth:`send_text` never blocks), so a client that
    stops reading cannot stall the rig or the other clients. When its queue of
    :attr:`QUEUE_LIMIT` items is full, further bus frames are dropped for it and counted
    (:attr:`frames_dropped`), as a CAN socket's receive queue overflows for a reader that
    falls behind; a client whose write stays blocked for :attr:`STALL_TIMEOUT` (it reads
    nothing) is disconnected (``too_slow``), as a socketcand daemon drops a dead peer.
    """

    QUEUE_LIMIT = 8192
    """Queued items before a client counts as too slow (over 1 s of the rig's traffic)."""

    STALL_TIMEOUT = 2.0
    """Seconds one write may stay blocked (the client reads nothing) before the client
    counts as too slow and is dropped."""

    MAX_JOBS = 16
    """BCM ``< add >`` jobs per client."""

    MIN_JOB_INTERVAL = 1e-3
    """Shortest BCM ``< add >`` period, s (bounds the work one client can ask for)."""

    def __init__(self, sock: socket.socket, addr: tuple[str, int]) -> None:
        self.sock = sock
        self.addr = addr
        self.opened = False
        self.raw = False
        self.alive = True
        self.too_slow = False
        self.frames_dropped = 0
        self.drop_reason = ""
        self.connected_at = time.monotonic()
        self.ready_at = 0.0  # frames wait until the handshake has settled
        # BCM mode: periodic send jobs {id: [interval, next_due, msg]} and subscriptions
        # {id: [interval, last_sent]} (both keyed by (can_id, extended))
        self.jobs: dict[tuple[int, bool], list[Any]] = {}
        self.subscriptions: dict[tuple[int, bool], list[float]] = {}
        sock.settimeout(self.STALL_TIMEOUT)
        self._out: queue.Queue[tuple[str, bool]] = queue.Queue(maxsize=self.QUEUE_LIMIT)
        self._writer = threading.Thread(
            target=self._write_loop, name=f"socketcand-tx-{addr[1]}", daemon=True
        )
        self._writer.start()

    def send_text(self, text: str, frame: bool = False) -> None:
        """Queue ``text`` for the client (never blocks); ``frame``: a bus frame."""
        if not self.alive:
            return
        try:
            self._out.put_nowait((text, frame))
        except queue.Full:
            if frame:  # a reader that fell behind loses frames, not its connection
                self.frames_dropped += 1
                return
            self.too_slow = True
            self.close()

    @property
    def bcm(self) -> bool:
        """In BCM mode (the bus opened, not switched to raw mode)."""
        return self.opened and not self.raw

    def close(self) -> None:
        """Drop the connection (the reader and the writer threads then end)."""
        self.alive = False
        with contextlib.suppress(OSError):
            self.sock.shutdown(socket.SHUT_RDWR)

    def _send_all(self, data: bytes) -> None:
        """Send ``data``; :exc:`TimeoutError` only if the client takes *nothing* for
        :attr:`STALL_TIMEOUT` (``sendall``'s timeout is the total time, which would drop a
        client that reads, only slower than a burst is written)."""
        view = memoryview(data)
        while view:
            sent = self.sock.send(view)  # the socket's timeout: STALL_TIMEOUT per call
            view = view[sent:]

    def _write_loop(self) -> None:
        while self.alive:
            try:
                text, frame = self._out.get(timeout=0.1)
            except queue.Empty:
                continue
            if frame:
                delay = self.ready_at - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                # after the handshake, send whatever has queued up in one write
                batch = [text]
                with contextlib.suppress(queue.Empty):
                    while len(batch) < 256:
                        batch.append(self._out.get_nowait()[0])
                text = "".join(batch)
            try:
                self._send_all(text.encode("ascii"))
            except TimeoutError:
                # the client read nothing for STALL_TIMEOUT: drop it, free its slot
                self.too_slow = True
                self.close()
            except OSError:
                self.alive = False


class SocketcandServerBus(_QueueBus):
    """A socketcand server (BCM and raw mode) on a loopback TCP port, as a python-can bus.

    Bounded so that no client can knock it over (see docs/protocol.md, "socketcand
    server bounds"): at most ``max_clients`` connections (more are answered
    ``< error too many clients >`` and closed); a client that has not opened the bus
    within ``handshake_timeout`` is dropped (``idle``); one that reads nothing for
    :attr:`_SocketcandClient.STALL_TIMEOUT` or lets its queue fill is dropped
    (``too_slow``); a wrong bus name is answered ``< error could not open bus >`` and
    closed (``bad_channel``).

    Parameters
    ----------
    channel : str
        The bus name clients ``< open >`` (python-can's ``channel=``).
    host : str
        Bind address; loopback only unless ``allow_remote``.
    port : int
        TCP port; 0 picks a free one (see :attr:`port`).
    allow_remote : bool
        Explicit opt-in to bind a non-loopback address.
    max_clients : int
        Connection limit.
    handshake_timeout : float
        Seconds a client may stay connected without ``< open >``-ing the bus.
    """

    MAX_CLIENTS = 8
    """Default connection limit."""

    HANDSHAKE_TIMEOUT = 5.0
    """Default seconds from connect to ``< open >``."""

    def __init__(
        self,
        channel: str = "rig",
        host: str = "127.0.0.1",
        port: int = 0,
        allow_remote: bool = False,
        bitrate: float = DEFAULT_BITRATE,
        max_clients: int = MAX_CLIENTS,
        handshake_timeout: float = HANDSHAKE_TIMEOUT,
        **kwargs: Any,
    ) -> None:
        self.capacity = BusCapacity(bitrate)
        """The emulated bus's bit rate and what it carried, delayed and dropped."""
        if not 1 <= int(max_clients) <= 1024:
            raise ConfigError(f"max_clients must lie in 1..1024 (got {max_clients!r})")
        if not 0 < float(handshake_timeout) <= 3600:
            raise ConfigError(
                f"handshake_timeout must lie in (0, 3600] s (got {handshake_timeout!r})"
            )
        self.max_clients = int(max_clients)
        self.handshake_timeout = float(handshake_timeout)
        self.host = check_bind_address(host, allow_remote)
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        self._server = socket.socket(family, socket.SOCK_STREAM)
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._server.bind((self.host, port))
        self._server.listen(64)
        self.port: int = self._server.getsockname()[1]
        self._clients: list[_SocketcandClient] = []
        self._clients_lock = threading.Lock()
        self.dropped_clients: Counter[str] = Counter()
        self.channel_name = channel
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"socketcand server {self.host}:{self.port} channel {channel}"
        self._accept_thread = threading.Thread(
            target=self._accept_loop, name="socketcand-accept", daemon=True
        )
        self._accept_thread.start()
        self._bcm_wake = threading.Event()
        self._bcm_thread = threading.Thread(
            target=self._bcm_loop, name="socketcand-bcm", daemon=True
        )
        self._bcm_thread.start()

    @property
    def clients(self) -> int:
        """Number of connected raw-mode clients."""
        with self._clients_lock:
            return sum(1 for c in self._clients if c.raw and c.alive)

    def _accept_loop(self) -> None:
        while not self._closed.is_set():
            try:
                r, _, _ = select.select([self._server], [], [], 0.1)
                if not r:
                    continue
                sock, addr = self._server.accept()
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            # a bounded kernel buffer (about a second of traffic) so that a client that
            # stops reading is noticed in seconds, not after megabytes
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SNDBUF)
            with self._clients_lock:
                full = len(self._clients) >= self.max_clients
            if full:
                # refuse cheaply, in this thread: no reader, no writer, no queue
                self.dropped_clients["limit"] += 1
                with contextlib.suppress(OSError):
                    sock.setblocking(False)
                    sock.send(b"< error too many clients >")
                with contextlib.suppress(OSError):
                    sock.close()
                log.warning(
                    "socketcand client %s refused: %d clients connected (the limit)",
                    addr,
                    self.max_clients,
                )
                continue
            client = _SocketcandClient(sock, addr)
            with self._clients_lock:
                self._clients.append(client)
            threading.Thread(
                target=self._client_loop, args=(client,), name=f"socketcand-{addr[1]}", daemon=True
            ).start()

    def _client_loop(self, client: _SocketcandClient) -> None:
        log.info("socketcand client %s connected", client.addr)
        client.send_text("< hi >")
        buf = ""
        try:
            while not self._closed.is_set() and client.alive:
                if (
                    not client.opened
                    and time.monotonic() - client.connected_at > self.handshake_timeout
                ):
                    client.drop_reason = "idle"
                    break
                r, _, _ = select.select([client.sock], [], [], 0.1)
                if not r:
                    continue
                chunk = client.sock.recv(4096)
                if not chunk:
                    break
                try:
                    buf += chunk.decode("ascii")
                except UnicodeDecodeError:
                    self._reject("bad_encoding", chunk)
                    buf = ""
                    continue
                buf = self._consume(client, buf)
                if client.drop_reason:
                    break
        except OSError:
            pass
        finally:
            client.alive = False
            client.jobs.clear()
            with contextlib.suppress(OSError):
                client.sock.close()
            with self._clients_lock:
                if client in self._clients:
                    self._clients.remove(client)
            if client.drop_reason:
                self.dropped_clients[client.drop_reason] += 1
                log.warning("socketcand client %s dropped (%s)", client.addr, client.drop_reason)
            elif client.too_slow:
                self.dropped_clients["too_slow"] += 1
                log.warning(
                    "socketcand client %s disconnected: it stopped reading (%d frames queued)",
                    client.addr,
                    client.QUEUE_LIMIT,
                )
            else:
                log.info("socketcand client %s disconnected", client.addr)

    def _consume(self, client: _SocketcandClient, buf: str) -> str:
        while True:
            start = buf.find("<")
            if start == -1:
                if buf.strip():
                    self._reject("garbage", buf)
                return ""
            if start > 0 and buf[:start].strip():
                self._reject("garbage", buf[:start])
            end = buf.find(">", start)
            if end == -1:
                if len(buf) - start > 400:
                    self._reject("too_long", buf[start:])
                    return ""
                return buf[start:]
            self._command(client, buf[start + 1 : end].strip())
            buf = buf[end + 1 :]

    def _command(self, client: _SocketcandClient, body: str) -> None:
        """Carry out one ``< ... >`` command (socketcand's doc/protocol.md).

        After ``< hi >`` the client must ``< open BUS >``; a wrong bus name is answered
        ``< error could not open bus >`` and the connection closed. After ``< open >`` the
        client is in BCM mode: ``send``, ``add``, ``update``, ``delete``, ``subscribe``,
        ``unsubscribe``; ``< rawmode >`` switches to raw mode (every frame, ``send``) and
        ``< bcmmode >`` back. ``controlmode`` and ``isotpmode`` are not offered by this
        rig and are answered ``< error ... >`` in any mode.

        Outside raw mode a bad command is answered ``< error ... >``. In raw mode other
        bad input is counted and dropped without a reply, as socketcand does: python-can's
        client reads any ``< error`` line as an error frame and would fail on a text one.
        """
        parts = body.split()
        cmd = parts[0] if parts else ""

        def refuse(reason: str, reply: str) -> None:
            self._reject(reason, body)
            if not client.raw:
                client.send_text(f"< error {reply} >")

        if cmd in ("controlmode", "isotpmode"):
            self._reject("unsupported_mode", body)
            client.send_text(
                f"< error {cmd} is not supported by this rig (use rawmode or bcmmode) >"
            )
        elif cmd == "open" and not client.opened:
            if len(parts) == 2 and parts[1] == self.channel_name:
                client.opened = True
                client.send_text("< ok >")
            else:
                self._reject("bad_channel", body)
                client.drop_reason = "bad_channel"
                with contextlib.suppress(OSError):  # the reply, then the spec's close
                    client.sock.sendall(b"< error could not open bus >")
                client.close()
        elif not client.opened:
            refuse("before_open", "no bus open")
        elif cmd == "rawmode":
            if not client.raw:
                client.send_text("< ok >")
                client.ready_at = time.monotonic() + _HANDSHAKE_SETTLE
                client.raw = True
        elif cmd == "bcmmode":
            client.raw = False
            client.send_text("< ok >")
        elif cmd == "echo":
            client.send_text("< echo >")
        elif cmd == "send":
            try:
                msg = self._parse_frame(parts[1:])
            except ProtocolError as exc:
                refuse(exc.reason, "bad frame")
                return
            if self._on_bus(msg):
                self._put(msg)
                self._broadcast(msg, exclude=client)
            else:
                self._reject("bus_overrun", body)
        elif client.raw:
            refuse("unknown_command", "unknown command")
        elif cmd in ("add", "update", "delete", "subscribe", "unsubscribe"):
            try:
                self._bcm_command(client, cmd, parts[1:])
            except ProtocolError as exc:
                refuse(exc.reason, str(exc))
        elif not cmd:
            refuse("empty_command", "empty command")
        else:
            refuse("unknown_command", "unknown command")

    @staticmethod
    def _parse_interval(secs: str, usecs: str) -> float:
        try:
            s_, u = int(secs, 10), int(usecs, 10)
        except ValueError:
            raise ProtocolError("interval: secs and usecs must be decimal", "bad_syntax") from None
        if s_ < 0 or u < 0 or s_ > 86400 or u > 999_999:
            raise ProtocolError("interval out of range", "bad_syntax")
        return s_ + u * 1e-6

    @staticmethod
    def _parse_key(ident: str) -> tuple[int, bool]:
        try:
            can_id = int(ident, 16)
        except ValueError:
            raise ProtocolError("non-hex identifier", "bad_hex") from None
        if len(ident) not in (1, 2, 3, 8):
            raise ProtocolError("identifier must have 1-3 or 8 hex digits", "bad_id")
        extended = len(ident) == 8
        if (not extended and can_id > 0x7FF) or can_id > 0x1FFFFFFF:
            raise ProtocolError("identifier out of range", "bad_id")
        return can_id, extended

    def _bcm_command(self, client: _SocketcandClient, cmd: str, args: list[str]) -> None:
        if cmd == "add":  # < add secs usecs ID LEN data... >
            if len(args) < 4:
                raise ProtocolError("add needs secs usecs id len [data]", "bad_syntax")
            interval = self._parse_interval(args[0], args[1])
            if interval < client.MIN_JOB_INTERVAL:
                raise ProtocolError(
                    f"add: the period must be at least {client.MIN_JOB_INTERVAL * 1e3:g} ms",
                    "bad_interval",
                )
            msg = self._parse_frame(args[2:])
            key = (msg.arbitration_id, msg.is_extended_id)
            with self._clients_lock:
                if key not in client.jobs and len(client.jobs) >= client.MAX_JOBS:
                    raise ProtocolError(
                        f"add: at most {client.MAX_JOBS} jobs per client", "too_many_jobs"
                    )
                client.jobs[key] = [interval, time.monotonic(), msg]
            self._bcm_wake.set()
        elif cmd == "update":  # < update ID LEN data... >
            msg = self._parse_frame(args)
            key = (msg.arbitration_id, msg.is_extended_id)
            with self._clients_lock:
                job = client.jobs.get(key)
                if job is None:
                    raise ProtocolError("update: no such job", "no_job")
                job[2] = msg
        elif cmd == "delete":  # < delete ID >
            if len(args) != 1:
                raise ProtocolError("delete needs an id", "bad_syntax")
            with self._clients_lock:
                if client.jobs.pop(self._parse_key(args[0]), None) is None:
                    raise ProtocolError("delete: no such job", "no_job")
        elif cmd == "subscribe":  # < subscribe secs usecs ID >
            if len(args) != 3:
                raise ProtocolError("subscribe needs secs usecs id", "bad_syntax")
            interval = self._parse_interval(args[0], args[1])
            with self._clients_lock:
                client.subscriptions[self._parse_key(args[2])] = [interval, -math.inf]
        else:  # unsubscribe < unsubscribe ID >
            if len(args) != 1:
                raise ProtocolError("unsubscribe needs an id", "bad_syntax")
            with self._clients_lock:
                if client.subscriptions.pop(self._parse_key(args[0]), None) is None:
                    raise ProtocolError("unsubscribe: not subscribed", "no_subscription")

    def _bcm_loop(self) -> None:
        """Send every client's due ``< add >`` jobs (one thread for all clients)."""
        while not self._closed.is_set():
            now = time.monotonic()
            due: list[tuple[_SocketcandClient, can.Message]] = []
            next_due = now + 0.1
            with self._clients_lock:
                for c in self._clients:
                    if not c.alive:
                        continue
                    for job in c.jobs.values():
                        if job[1] <= now:
                            due.append((c, job[2]))
                            job[1] = max(job[1] + job[0], now)  # no burst after a stall
                        next_due = min(next_due, job[1])
            for c, msg in due:
                out = can.Message(
                    timestamp=time.time(),
                    arbitration_id=msg.arbitration_id,
                    is_extended_id=msg.is_extended_id,
                    data=msg.data,
                )
                self._put(out)
                self._broadcast(out, exclude=c)
            self._bcm_wake.wait(max(0.0, next_due - time.monotonic()))
            self._bcm_wake.clear()

    @classmethod
    def _parse_send(cls, parts: list[str]) -> can.Message:
        """``["send", ID, LEN, b0, ...]`` as a message (kept for callers of the old name)."""
        return cls._parse_frame(parts[1:])

    @classmethod
    def _parse_frame(cls, parts: list[str]) -> can.Message:
        # ID LEN b0 b1 ...  (of < send ... >, < add s us ... >, < update ... >)
        if len(parts) < 2:
            raise ProtocolError("send needs an id and a length", "bad_syntax")
        ident, length = parts[0], parts[1]
        try:
            int(ident, 16)
            dlc = int(length, 16)
            data = bytes(int(b, 16) for b in parts[2:])
        except ValueError:
            raise ProtocolError("non-hex field in send", "bad_hex") from None
        if dlc != len(data) or dlc > 8 or any(b > 0xFF for b in data):
            raise ProtocolError("length does not match data", "bad_length")
        # socketcand's rule: an 8-digit identifier is extended, up to 3 digits standard
        can_id, extended = cls._parse_key(ident)
        return can.Message(
            timestamp=time.time(), arbitration_id=can_id, is_extended_id=extended, data=data
        )

    @staticmethod
    def _frame_text(msg: can.Message) -> str:
        ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
        ts = msg.timestamp or time.time()
        return f"< frame {ident} {ts:.6f} {bytes(msg.data).hex().upper()} >"

    def _broadcast(self, msg: can.Message, exclude: _SocketcandClient | None = None) -> None:
        text = self._frame_text(msg)
        key = (msg.arbitration_id, msg.is_extended_id)
        now = time.monotonic()
        targets = []
        with self._clients_lock:
            for c in self._clients:
                if not c.alive or c is exclude:
                    continue
                if c.raw:
                    targets.append(c)
                elif (
                    c.opened
                    and (sub := c.subscriptions.get(key)) is not None
                    and now - sub[1] >= sub[0]  # BCM throttle: one frame per interval
                ):
                    sub[1] = now
                    targets.append(c)
        for c in targets:
            c.send_text(text, frame=True)

    def _on_bus(self, msg: can.Message) -> bool:
        """Carry ``msg`` at the bus's bit rate (stamped with the time it left the bus)."""
        delay = self.capacity.admit(msg)
        if delay is None:
            return False
        msg.timestamp = time.time() + delay
        return True

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put a rig frame on the bus (to every connected client), at the bus's bit rate:
        a frame the bus cannot carry is lost (``capacity.dropped``)."""
        if not self._on_bus(msg):
            return
        self.sent += 1
        self._broadcast(msg)

    def disconnect_clients(self) -> None:
        """Drop every client connection (a link-drop fault); clients may reconnect."""
        with self._clients_lock:
            clients = list(self._clients)
        for c in clients:
            c.close()

    def shutdown(self) -> None:
        """Close the server and every client (idempotent)."""
        if self._closed.is_set():
            return
        self._closed.set()
        self._bcm_wake.set()
        self.disconnect_clients()
        with contextlib.suppress(OSError):
            self._server.close()
        super().shutdown()


# -- pseudo-terminal helpers -----------------------------------------------------------------


class _Pty:
    """A pseudo-terminal pair in raw mode; the rig keeps the slave open so that a client
    closing its end never makes the master read fail."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        tty.setraw(self.master)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.dropped = 0
        self._tail = b""  # the unwritten end of a partly written line
        self._must = b""  # replies that must go out (never dropped), after the tail
        self._write_lock = threading.Lock()

    def write(self, data: bytes, must: bool = False) -> bool:
        """Write one whole line or frame without blocking, or drop it.

        When the terminal's buffer takes only part of ``data`` (a slow reader), the rest is
        kept and goes out first on the next write, so the reader never sees half a line
        glued to the next one; while that rest cannot be written, new data is dropped
        (counted in :attr:`dropped`). Returns whether ``data`` was accepted.

        ``must=True`` (command replies): never dropped; kept until the terminal takes it
        (:meth:`flush`), ahead of any later frame.
        """
        with self._write_lock:
            if must:
                self._must += data
                self._flush_locked()
                return True
            if not self._flush_locked():
                self.dropped += 1
                return False
            n = self._write_some(data)
            if n == 0:
                self.dropped += 1
                return False
            self._tail = data[n:]
            return True

    def flush(self) -> bool:
        """Write what is kept (a line's tail, then pending replies); True when all went."""
        with self._write_lock:
            return self._flush_locked()

    def _flush_locked(self) -> bool:
        if self._tail:
            self._tail = self._tail[self._write_some(self._tail) :]
            if self._tail:
                return False
        if self._must:
            self._must = self._must[self._write_some(self._must) :]
            if self._must:
                return False
        return True

    def _write_some(self, data: bytes) -> int:
        try:
            return os.write(self.master, data)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EIO):
                return 0
            raise

    def read(self, timeout: float) -> bytes:
        r, _, _ = select.select([self.master], [], [], timeout)
        if not r:
            return b""
        try:
            return os.read(self.master, 4096)
        except OSError as exc:
            if exc.errno in (errno.EAGAIN, errno.EIO):
                return b""
            raise

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


class _PtyBus(_QueueBus):
    """Common part of the rig sides on a pseudo-terminal: the pty, its reader thread,
    dropped-frame count and an idempotent shutdown. Subclasses handle what arrives in
    :meth:`_on_chunk`."""

    _pty: _Pty
    _thread: threading.Thread

    def _start_reader(self, name: str) -> None:
        self._thread = threading.Thread(target=self._reader, name=name, daemon=True)
        self._thread.start()

    def _reader(self) -> None:
        while not self._closed.is_set():
            try:
                chunk = self._pty.read(0.05)
            except OSError:
                return
            if chunk:
                self._on_chunk(chunk)
            self._pty.flush()

    @abc.abstractmethod
    def _on_chunk(self, chunk: bytes) -> None:
        """Handle bytes the host wrote (reader thread)."""

    @property
    def dropped(self) -> int:
        """Frames dropped because nobody was reading the terminal."""
        return self._pty.dropped

    def shutdown(self) -> None:
        """Close the terminal (idempotent)."""
        if self._closed.is_set():
            return
        self._closed.set()
        self._thread.join(timeout=1.0)
        self._pty.close()
        super().shutdown()


class SlcanAdapterBus(_PtyBus):
    """A Lawicel / CANable slcan USB-CAN adapter on a pseudo-terminal.

    The path of the terminal to give python-can (``interface="slcan",
    channel=<path>``) is :attr:`tty`. The adapter answers the Lawicel commands
    (``O``, ``L``, ``C``, ``S0``-``S8``, ``sxxyy``, ``V``, ``v``, ``N``, ``F``, ``Z0``/``Z1``,
    ``t``/``T``/``r``/``R`` frames) with ``CR`` or ``BEL``, and forwards bus frames to the
    host only while the channel is open, as a real adapter does: a second ``O``, a
    transmit after ``L`` (listen only) and ``S``/``Z`` while open are refused with BEL;
    ``Z1`` appends the 4-hex-digit millisecond timestamp (0-59999) to every frame.
    """

    VERSION = "V1013"
    SERIAL = "NA123"
    FLAG_RX_FULL = 0x01
    """``F`` bit 0: frames for the host were lost (the host did not read them in time)."""
    FLAG_TX_FULL = 0x02
    """``F`` bit 1: a host frame could not be queued for the bus (refused with BEL)."""
    FLAG_OVERRUN = 0x08
    """``F`` bit 3: data overrun, the bus could not carry the frames offered to it."""

    def __init__(
        self, channel: str = "slcan", bitrate: float = DEFAULT_BITRATE, **kwargs: Any
    ) -> None:
        self._pty = _Pty()
        self.tty: str = self._pty.path
        self.is_open = False
        self.listen_only = False  # opened with L: receive only, transmits refused
        self.timestamps = False  # Z1: a 4-digit millisecond timestamp on every frame
        self.capacity = BusCapacity(bitrate)
        """The bus's bit rate (``S``/``s`` set it) and what it carried, delayed, dropped."""
        self.bitrate_code = next(
            (code for code, rate in SLCAN_BITRATES.items() if rate == bitrate), "s"
        )
        self._flags = 0
        self._seen = (0, 0)  # (capacity.dropped, pty.dropped) at the last F
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"slcan adapter on {self.tty}"
        self._buf = b""
        self._start_reader("slcan-adapter")

    def _on_chunk(self, chunk: bytes) -> None:
        buf = self._buf + chunk
        while True:
            idx = buf.find(b"\r")
            if idx == -1:
                if len(buf) > 64:
                    self._reject("too_long", buf)
                    buf = b""
                break
            line, buf = buf[:idx], buf[idx + 1 :]
            self._pty.write(self._handle(line.lstrip(b"\n")), must=True)
        self._buf = buf

    def _handle(self, line: bytes) -> bytes:
        ok, err = b"\r", b"\a"
        if not line:
            return ok
        try:
            text = line.decode("ascii")
        except UnicodeDecodeError:
            self._reject("bad_encoding", line)
            return err
        c = text[0]
        if c in "OL" and len(text) == 1:
            if self.is_open:  # a real adapter refuses to open twice
                self._reject("already_open", text)
                return err
            self.is_open, self.listen_only = True, c == "L"
            return ok
        if c == "C" and len(text) == 1:
            self.is_open = self.listen_only = False
            return ok
        if c == "S" and len(text) == 2 and text[1] in "012345678":
            if self.is_open:
                self._reject("bitrate_while_open", text)
                return err
            self.bitrate_code = text
            self.capacity.set_bitrate(SLCAN_BITRATES[text])
            return ok
        if c == "s" and len(text) == 5:
            if self.is_open:
                return err
            try:
                rate = slcan_btr_bitrate(int(text[1:3], 16), int(text[3:5], 16))
            except ValueError:
                self._reject("bad_hex", text)
                return err
            self.bitrate_code = text
            self.capacity.set_bitrate(rate)
            return ok
        if text in ("V", "v"):
            return (self.VERSION + "\r").encode()
        if text == "N":
            return (self.SERIAL + "\r").encode()
        if text == "F":
            return f"F{self.status_flags():02X}\r".encode()
        if c == "Z" and text in ("Z0", "Z1"):
            if self.is_open:
                self._reject("timestamps_while_open", text)
                return err
            self.timestamps = text == "Z1"
            return ok
        if c in "tTrR":
            try:
                msg = self._parse_frame(text)
            except ProtocolError as exc:
                self._reject(exc.reason, text)
                return err
            if not self.is_open:
                self._reject("channel_closed", text)
                return err
            if self.listen_only:
                self._reject("listen_only", text)
                return err
            if self.capacity.admit(msg) is None:
                self._flags |= self.FLAG_TX_FULL
                self._reject("bus_overrun", text)
                return err
            self._put(msg)
            return b"z\r" if c in "tr" else b"Z\r"
        self._reject("unknown_command", text)
        return err

    @staticmethod
    def _parse_frame(text: str) -> can.Message:
        c = text[0]
        ext = c in "TR"
        n_id = 8 if ext else 3
        if len(text) < 1 + n_id + 1:
            raise ProtocolError("frame line too short", "truncated")
        try:
            can_id = int(text[1 : 1 + n_id], 16)
            dlc = int(text[1 + n_id])
        except ValueError:
            raise ProtocolError("bad identifier or length", "bad_hex") from None
        if dlc > 8:
            raise ProtocolError("length above 8", "bad_length")
        if (not ext and can_id > 0x7FF) or can_id > 0x1FFFFFFF:
            raise ProtocolError("identifier out of range", "bad_id")
        payload = text[2 + n_id :]
        remote = c in "rR"
        if remote:
            if payload:
                raise ProtocolError("data on a remote frame", "bad_length")
            data = b""
        else:
            if len(payload) != 2 * dlc:
                raise ProtocolError("data length does not match", "bad_length")
            try:
                data = bytes.fromhex(payload)
            except ValueError:
                raise ProtocolError("non-hex data", "bad_hex") from None
        return can.Message(
            timestamp=time.time(),
            arbitration_id=can_id,
            is_extended_id=ext,
            is_remote_frame=remote,
            dlc=dlc,
            data=data,
        )

    def status_flags(self) -> int:
        """The ``F`` reply's flags since the last ``F`` (then cleared, as Lawicel does)."""
        now = (self.capacity.dropped, self._pty.dropped)
        if now[0] > self._seen[0]:
            self._flags |= self.FLAG_OVERRUN
        if now[1] > self._seen[1]:
            self._flags |= self.FLAG_RX_FULL
        flags, self._flags, self._seen = self._flags, 0, now
        return flags

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Forward a bus frame to the host (only while the channel is open), at the bus's
        bit rate: a frame the bus cannot carry is lost and flagged in ``F``."""
        if not self.is_open:
            return
        if self.capacity.admit(msg) is None:
            return
        kind = "r" if msg.is_remote_frame else "t"
        if msg.is_extended_id:
            kind = kind.upper()
        ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
        line = f"{kind}{ident}{msg.dlc:d}"
        if not msg.is_remote_frame:
            line += bytes(msg.data).hex().upper()
        if self.timestamps:
            line += f"{int(time.monotonic() * 1000) % 60000:04X}"
        line += "\r"
        if self._pty.write(line.encode("ascii")):
            self.sent += 1


class SerialFramedBus(_PtyBus):
    """The guidectl serial framing on a pseudo-terminal (the microcontroller rig).

    Frames are ``COBS(seq | can_id | dlc | payload | crc16) 0x00``
    (:mod:`guidectl.protocol.framing`); the host opens :attr:`tty` with pyserial.
    Rejected input is counted by the decoder's reasons in :attr:`rejected`.
    """

    def __init__(self, channel: str = "serial", **kwargs: Any) -> None:
        self._pty = _Pty()
        self.tty: str = self._pty.path
        self._decoder = FrameDecoder()
        self._seq = 0
        self.rx_seq = CounterCheck(256)
        """The host's framing sequence numbers as received (gaps, repeats)."""
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"serial framing on {self.tty}"
        self._start_reader("serial-rig")

    def _on_chunk(self, chunk: bytes) -> None:
        for frame in self._decoder.feed(chunk):
            self.rx_seq.check(frame.seq)
            self._put(
                can.Message(
                    timestamp=time.time(),
                    arbitration_id=frame.can_id,
                    is_extended_id=frame.is_extended_id,
                    data=frame.data,
                )
            )
        for reason, count in self._decoder.rejected.items():
            if count > self.rejected[reason]:
                self.rejected[reason] = count

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send one frame to the host."""
        data = encode_frame(self._seq, msg.arbitration_id, bytes(msg.data), msg.is_extended_id)
        self._seq = (self._seq + 1) % 256
        if self._pty.write(data):
            self.sent += 1

    def send_corrupted(self, msg: can.Message, rng: random.Random) -> None:
        """Send one frame damaged on the wire, as line noise would: a flipped bit (the
        CRC or the COBS structure catches it), a dropped byte, or a cut-off frame."""
        wire = bytearray(
            encode_frame(self._seq, msg.arbitration_id, bytes(msg.data), msg.is_extended_id)
        )
        self._seq = (self._seq + 1) % 256
        body = len(wire) - 1  # keep the closing delimiter: the next frame stays intact
        kind = rng.choice(("flip", "drop", "cut"))
        i = rng.randrange(body)
        if kind == "flip":
            wire[i] ^= 1 << rng.randrange(8)
        elif kind == "drop":
            del wire[i]
        else:
            wire = wire[:i] + wire[-1:]
        if self._pty.write(bytes(wire)):
            self.sent += 1
