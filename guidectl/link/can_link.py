"""CAN links: any python-can interface (``can``), and python-can's in-process ``virtual``.

Receiving runs on a :class:`can.Notifier` whose listener hands every frame to
:meth:`RigLink._on_frame`; the receive time is ``time.monotonic()`` when the listener
runs (``can.Message.timestamp`` means different things on different interfaces: wall
clock on ``virtual`` and ``slcan``, the server's clock on ``socketcand``).

Behaviour of python-can 4.6 that this module works around or documents:

* A listener without ``on_error`` lets a receive error kill the Notifier thread; ours
  records the error, sleeps ``receive_poll`` (so a permanently broken bus cannot spin)
  and the link is declared failed after ``max_rx_errors`` errors in a row.
* ``slcanBus.shutdown()`` is not idempotent (the second call writes to a closed port);
  :meth:`RigLink.shutdown` calls it exactly once.
* ``socketcand`` connects over IPv4 only (use ``host="127.0.0.1"``) and ignores the
  send timeout. Two of its behaviours are fixed here by :class:`SocketcandBus`, the
  python-can client with two additions, which the ``can`` kind uses for
  ``interface="socketcand"``: python-can retries a refused connection in a busy loop
  for 10 s (measured: ~900 000 log warnings and a full core), so the link first waits
  (``connect_timeout``, default 5 s, polling every 50 ms) until something listens; and
  after the server closes the connection python-can's ``recv`` returns ``None`` in a
  busy loop without ever raising (a full core, and the link never notices), so a
  closed connection now raises ``CanOperationError`` and the link fails.
* ``slcan`` sleeps ``sleep_after_open`` (default 2 s) after opening the port; pass
  ``sleep_after_open=0`` for a pseudo-terminal. Its reader takes the port one byte per
  ``read`` call, which tops out near 2 700 frames/s in a separate process (measured,
  2 cores), about half of the rig's 1 ms traffic; :class:`SlcanBus`, which the ``can``
  kind uses for ``interface="slcan"``, reads whatever has arrived in one call instead.
"""

from __future__ import annotations

import logging
import os
import select
import socket
import time
from typing import Any

import can
from can.exceptions import error_check
from can.interfaces.slcan import slcanBus
from can.interfaces.socketcand import SocketCanDaemonBus

from guidectl.errors import ConfigError, LinkError
from guidectl.link.base import ANY_FRAME, RigLink, _check_timeout
from guidectl.scheduling import ThreadScheduling


class _Listener(can.Listener):
    def __init__(self, link: CanLink) -> None:
        self._link = link
        self._sched: ThreadScheduling | None = None  # the Notifier thread's, set there

    def on_message_received(self, msg: can.Message) -> None:
        link = self._link
        if link._worker_priority != (None if self._sched is None else self._sched.priority):
            self._sched = link._follow_priority(self._sched, "receive")
        link._on_frame(
            msg.arbitration_id,
            msg.data,
            time.monotonic(),
            is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame,
            is_error_frame=msg.is_error_frame,
            is_fd=msg.is_fd,
        )

    def on_error(self, exc: Exception) -> None:
        # Handled, so the Notifier keeps its thread; throttle a bus that keeps failing.
        self._link._on_rx_error(exc)
        time.sleep(self._link._receive_poll)


def wait_for_listener(host: str, port: int, timeout: float, poll: float = 0.05) -> None:
    """Return once a TCP connection to ``host:port`` succeeds; ``CanInitializationError``
    after ``timeout`` s. (The probe connection is closed at once.)"""
    deadline = time.monotonic() + timeout
    while True:
        remaining = deadline - time.monotonic()
        try:
            with socket.create_connection((host, port), timeout=max(remaining, poll)):
                return
        except OSError as exc:
            if time.monotonic() + poll >= deadline:
                raise can.CanInitializationError(
                    f"nothing accepts connections on {host}:{port} after {timeout} s: {exc}"
                ) from exc
            time.sleep(poll)


class _DropSplitFrameWarnings(logging.Filter):
    """python-can's socketcand client logs a WARNING whenever a TCP read ends inside a
    frame -- routine on a busy stream, and it then reads on, losing nothing. Dropped
    here (it flooded stderr: ~1000 lines per sweep); every other record passes."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Got incomplete message")


logging.getLogger(SocketCanDaemonBus.__module__).addFilter(_DropSplitFrameWarnings())


class SocketcandBus(SocketCanDaemonBus):
    """python-can's socketcand client that fails fast: it waits for a listener before
    connecting, and raises ``CanOperationError`` once the server has closed the
    connection (python-can 4.6 busy-loops in both cases).

    ``tcp_tune`` (TCP_NODELAY) is on by default here, off in python-can: without it
    Nagle's algorithm holds a second small frame until the first is acknowledged, and
    the peer's delayed ACK makes that ~40 ms (measured: a lockstep cycle took 43 ms
    instead of under 1 ms).
    """

    def __init__(
        self,
        channel: str,
        host: str,
        port: int,
        *,
        connect_timeout: float = 5.0,
        tcp_tune: bool = os.name != "nt",
        **kwargs: Any,
    ) -> None:
        wait_for_listener(host, int(port), float(connect_timeout))
        try:
            super().__init__(channel, host, int(port), tcp_tune=tcp_tune, **kwargs)
        except BaseException:
            # python-can leaves its socket open when the handshake fails
            sock = getattr(self, "_SocketCanDaemonBus__socket", None)
            if sock is not None:
                sock.close()
            self._is_shutdown = True  # nothing left to shut down (quiet __del__)
            raise

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # python-can keeps these private (name-mangled); without them fall back to its
        # own behaviour rather than guess.
        sock = getattr(self, "_SocketCanDaemonBus__socket", None)
        pending = getattr(self, "_SocketCanDaemonBus__message_buffer", None)
        if sock is None or pending is None or pending:
            return super()._recv_internal(timeout)
        try:
            ready, _, _ = select.select([sock], [], [], timeout)
            if not ready:
                return None, False
            if not sock.recv(1, socket.MSG_PEEK):
                raise can.CanOperationError("socketcand server closed the connection")
        except OSError as exc:
            raise can.CanOperationError(f"socketcand connection failed: {exc}") from exc
        return super()._recv_internal(0)


class SlcanBus(slcanBus):
    """python-can's slcan client, reading the port in blocks instead of byte by byte.

    Same constructor, commands and parsing as :class:`can.interfaces.slcan.slcanBus`;
    only the line reader differs: it takes every byte waiting on the port in one
    ``read`` and hands out the lines (ended by CR, or BEL for an error) one at a time.
    """

    def _read(self, timeout: float | None) -> str | None:
        buf = getattr(self, "_buffer", None)
        if not isinstance(buf, bytearray):  # a python-can without it: its own reader
            return super()._read(timeout)
        port = self.serialPortOrig
        deadline = None if timeout is None else time.monotonic() + timeout
        with error_check("Could not read from serial device"):
            while True:
                ends = [i for i in (buf.find(b"\r"), buf.find(b"\a")) if i >= 0]
                if ends:
                    end = min(ends)
                    line = bytes(buf[: end + 1])
                    del buf[: end + 1]
                    return line.decode("ascii", errors="replace")
                chunk = port.read(max(1, port.in_waiting))
                if chunk:
                    buf.extend(chunk)
                elif deadline is not None and time.monotonic() >= deadline:
                    return None


class CanLink(RigLink):
    """A rig on a CAN bus, through any python-can interface.

    Every keyword that is not a link option is passed to :func:`can.Bus` unchanged
    (``interface``, ``channel``, ``host``, ``port``, ``bitrate``, ``tty_baudrate``, …).
    Without ``interface`` python-can takes it from ``can.rc``, ``CAN_INTERFACE`` or its
    config files, as :func:`can.Bus` always does.

    Link options: ``receive_poll`` (s, how often the Notifier thread checks for
    shutdown), ``tx_timeout`` (s, passed to ``bus.send``) and those of
    :class:`~guidectl.link.base.RigLink`. A :class:`can.Notifier` thread receives, until
    :meth:`~guidectl.link.base.RigLink.receive_in_caller` hands receiving to the loop's
    thread (and back). ``bus=`` hands in an already open
    :class:`can.BusABC` instead (the link owns it and shuts it down), e.g. a test double.
    """

    kind = "can"
    _LINK_OPTIONS = ("codec", "rx_buffer_size", "tx_queue_size", "max_rx_errors", "drain_timeout")

    def __init__(
        self,
        *,
        bus: can.BusABC | None = None,
        receive_poll: float = 0.05,
        tx_timeout: float = 0.1,
        **config: Any,
    ) -> None:
        link_options = {k: config.pop(k) for k in self._LINK_OPTIONS if k in config}
        self._receive_poll = _check_timeout("receive_poll", receive_poll) or 0.001
        self._tx_timeout = _check_timeout("tx_timeout", tx_timeout)
        super().__init__(**link_options)
        if bus is not None and config:
            raise ConfigError(f"give bus= or a bus configuration, not both: {sorted(config)}")
        self._bus = bus if bus is not None else self._open_bus(config)
        self._notifier: can.Notifier | None = None
        try:
            self._notifier = can.Notifier(self._bus, [_Listener(self)], timeout=self._receive_poll)
        except Exception:
            self._bus.shutdown()
            raise
        self._start()

    @staticmethod
    def _open_bus(config: dict[str, Any]) -> can.BusABC:
        try:
            # resolve the configuration as can.Bus does (can.rc, CAN_* variables, files)
            if config.pop("ignore_config", False):
                resolved = dict(config)
            else:
                resolved = dict(can.util.load_config(config=config))
            if resolved.get("interface") is None:
                raise can.CanInterfaceNotImplementedError("no interface given")
            if resolved.get("interface") == "socketcand":
                del resolved["interface"]
                return SocketcandBus(**resolved)
            if resolved.get("interface") == "slcan":
                del resolved["interface"]
                return SlcanBus(**resolved)
            return can.Bus(ignore_config=True, **resolved)
        except (can.CanInterfaceNotImplementedError, NotImplementedError) as exc:
            raise ConfigError(
                f"CAN interface not available ({exc}); give interface=... or set it in can.rc,"
                " CAN_INTERFACE or ~/.canrc"
            ) from exc
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"bad CAN configuration {config!r}: {exc}") from exc
        except (can.CanError, OSError) as exc:  # TimeoutError is an OSError
            raise LinkError(f"cannot open CAN bus {config!r}: {exc}") from exc

    @property
    def bus(self) -> can.BusABC:
        """The python-can bus (for diagnostics; do not ``recv`` on it)."""
        return self._bus

    def describe(self) -> str:
        return f"{self.kind}:{self._bus.channel_info}"

    def _send_internal(self, arbitration_id: int, data: bytes) -> None:
        msg = can.Message(
            arbitration_id=arbitration_id,
            data=data,
            is_extended_id=self.codec.is_extended_id(arbitration_id),
        )
        self._bus.send(msg, timeout=self._tx_timeout)

    def _set_caller_driven(self, on: bool) -> bool:
        with self._pump_lock:
            if on and self._notifier is not None:
                # the Notifier's thread ends within receive_poll; then only pump() receives
                self._notifier.stop(timeout=self._receive_poll + 1.0)
                self._notifier = None
            elif not on and self._notifier is None and not self._closed:
                self._notifier = can.Notifier(
                    self._bus, [_Listener(self)], timeout=self._receive_poll
                )
            self.caller_driven = self._notifier is None
        return self.caller_driven

    def _pump_internal(self, deadline: float, until_id: int | None) -> bool:
        bus = self._bus
        monotonic = time.monotonic
        while True:
            left = deadline - monotonic()
            if left <= 0:
                return False
            if self._closed or self._link_error is not None:
                time.sleep(left)  # nothing to receive: sleep it out, never spin
                return False
            try:
                msg = bus.recv(timeout=left)
            except (can.CanError, OSError) as exc:  # as the Notifier's on_error
                self._on_rx_error(exc)
                time.sleep(min(self._receive_poll, max(0.0, deadline - monotonic())))
                continue
            if msg is None:
                continue  # timed out (the deadline is checked above)
            accepted = self._rx_messages
            self._on_frame(
                msg.arbitration_id,
                msg.data,
                monotonic(),
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
                is_fd=msg.is_fd,
            )
            if (
                until_id is not None
                and self._rx_messages != accepted
                and until_id in (ANY_FRAME, msg.arbitration_id)
            ):
                return True

    def _shutdown_internal(self) -> None:
        if self._notifier is None:  # caller-driven: let a pump in progress end first
            with self._pump_lock:
                self._bus.shutdown()
            return
        try:
            self._notifier.stop(timeout=self._receive_poll + 1.0)
        finally:
            self._bus.shutdown()


class VirtualLink(CanLink):
    """python-can's in-process ``virtual`` bus, for tests: every ``VirtualLink`` or
    ``can.Bus(interface="virtual")`` on the same ``channel`` sees the others' frames.
    Config files are ignored, so a developer's ``~/.canrc`` cannot leak in."""

    kind = "virtual"

    def __init__(self, channel: str = "guidectl", **config: Any) -> None:
        if "interface" in config and config.pop("interface") != "virtual":
            raise ConfigError("the virtual link kind always uses interface='virtual'")
        config.setdefault("ignore_config", True)
        super().__init__(interface="virtual", channel=channel, **config)
