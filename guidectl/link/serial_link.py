"""Serial link: a microcontroller rig speaking the COBS framing of
:mod:`guidectl.protocol.framing` over pyserial.

The port is opened with :func:`serial.serial_for_url`, so a device (``/dev/ttyUSB0``,
a pseudo-terminal such as ``/dev/pts/3``) and pyserial's URLs (``socket://127.0.0.1:PORT``,
``rfc2217://127.0.0.1:PORT``, ``loop://``) all work. A reader thread feeds what arrives
into a :class:`~guidectl.protocol.framing.FrameDecoder` and hands each frame to
:meth:`RigLink._on_frame`.

Bandwidth: a frame with a d-byte payload takes d + 10 bytes on the wire (d + 8 framed,
one COBS overhead byte, one delimiter). The 1 ms messages (4 × EdgeSensor, SliderFeedback,
ActuatorCommand) need 86 kB/s (:func:`guidectl.protocol.budget.link_budget`) — about
860 kBd with 8N1 — so a real UART must run at 1 MBd or more (the default here); USB CDC
ports ignore the baud rate.
"""

from __future__ import annotations

import contextlib
import threading
import time
from typing import Any

import serial

from guidectl.errors import ConfigError, LinkError
from guidectl.link.base import RigLink, _check_timeout
from guidectl.protocol.counters import CounterCheck
from guidectl.protocol.framing import DELIMITER, FrameDecoder, encode_frame
from guidectl.scheduling import ThreadScheduling


class SerialLink(RigLink):
    """A rig on a serial port (or pyserial URL) with COBS/CRC-16 framing.

    Parameters
    ----------
    url:
        Port name or pyserial URL (``port=`` is accepted as an alias).
    baudrate:
        Line rate; ignored by pseudo-terminals, USB CDC and ``socket://``.
    read_timeout:
        Seconds the reader blocks per read (also its shutdown latency).
    write_timeout:
        Seconds a write may block before it is abandoned and counted in ``tx_errors``;
        the next frame then starts with an extra delimiter so the rig resynchronises.
    serial_port:
        An already open pyserial-like port object (``in_waiting``, ``read``, ``write``,
        ``close``, optionally ``cancel_read``) to use instead of opening ``url``; the link
        owns it from then on and closes it on shutdown. For test doubles.
    serial_options:
        Passed on to :func:`serial.serial_for_url` (``rtscts``, ``exclusive``, …).
    """

    kind = "serial"

    def __init__(
        self,
        url: str | None = None,
        *,
        port: str | None = None,
        serial_port: Any = None,
        baudrate: int = 1_000_000,
        read_timeout: float = 0.02,
        write_timeout: float = 0.1,
        codec: Any = None,
        rx_buffer_size: int = 4096,
        tx_queue_size: int = 256,
        max_rx_errors: int = 5,
        drain_timeout: float = 0.5,
        **serial_options: Any,
    ) -> None:
        if url is None:
            url = port
        elif port is not None and port != url:
            raise ConfigError(f"give url or port, not both ({url!r}, {port!r})")
        if serial_port is not None:
            url = url or str(getattr(serial_port, "name", None) or type(serial_port).__name__)
        if not isinstance(url, str) or not url:
            raise ConfigError(f"serial link needs url= (a port or pyserial URL), got {url!r}")
        self._read_timeout = _check_timeout("read_timeout", read_timeout) or 0.001
        self._write_timeout = _check_timeout("write_timeout", write_timeout)
        super().__init__(
            codec=codec,
            rx_buffer_size=rx_buffer_size,
            tx_queue_size=tx_queue_size,
            max_rx_errors=max_rx_errors,
            drain_timeout=drain_timeout,
        )
        self.url = url
        if serial_port is not None:
            self._ser = serial_port
        else:
            self._ser = self._open(url, baudrate, serial_options)
        self._decoder = FrameDecoder()
        self._tx_seq = 0
        self._rx_seq = CounterCheck(256)  # the framing's sequence number
        self._resync = True  # a leading delimiter cuts off whatever the rig has pending
        self._stop = threading.Event()
        self._reader = threading.Thread(
            target=self._read_loop, name=f"guidectl-serial-rx {url}", daemon=True
        )
        self._start()
        self._reader.start()

    def _open(self, url: str, baudrate: int, options: dict[str, Any]) -> Any:
        try:
            return serial.serial_for_url(
                url,
                baudrate=baudrate,
                timeout=self._read_timeout,
                write_timeout=self._write_timeout,
                **options,
            )
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"bad serial configuration for {url!r}: {exc}") from exc
        except (serial.SerialException, OSError) as exc:
            raise LinkError(f"cannot open serial port {url!r}: {exc}") from exc

    def describe(self) -> str:
        return f"serial:{self.url}"

    # -- receive -------------------------------------------------------------------
    def _read_loop(self) -> None:
        ser = self._ser
        sched: ThreadScheduling | None = None
        while not self._stop.is_set():
            if self._worker_priority != (None if sched is None else sched.priority):
                sched = self._follow_priority(sched, "receive")
            try:
                waiting = ser.in_waiting
                chunk = ser.read(waiting if waiting > 0 else 1)
            except Exception as exc:  # pyserial raises SerialException, OSError, TypeError
                if self._stop.is_set():
                    return
                if isinstance(exc, serial.PortNotOpenError):
                    self._fail(exc)
                    return
                if self._on_rx_error(exc):
                    return
                self._stop.wait(self._read_timeout)
                continue
            if not chunk:
                continue
            t_rx = time.monotonic()
            for frame in self._decoder.feed(chunk):
                self._rx_seq.check(frame.seq)
                self._on_frame(
                    frame.can_id, frame.data, t_rx, is_extended_id=frame.is_extended_id
                )

    def _extra_stats(self) -> dict[str, Any]:
        return {
            "framing_rejected": dict(self._decoder.rejected),
            "seq_lost": self._rx_seq.lost,
            "seq_repeats": self._rx_seq.repeats,
        }

    # -- transmit ------------------------------------------------------------------
    def _send_internal(self, arbitration_id: int, data: bytes) -> None:
        frame = encode_frame(
            self._tx_seq, arbitration_id, data, self.codec.is_extended_id(arbitration_id)
        )
        self._tx_seq = (self._tx_seq + 1) % 256
        if self._resync:
            frame = DELIMITER + frame
        try:
            written = self._ser.write(frame)
        except Exception:
            self._resync = True
            raise
        if written is not None and written != len(frame):
            self._resync = True
            raise LinkError(f"short write: {written} of {len(frame)} bytes")
        self._resync = False

    # -- shutdown ------------------------------------------------------------------
    def _shutdown_internal(self) -> None:
        self._stop.set()
        cancel = getattr(self._ser, "cancel_read", None)
        if cancel is not None:
            with contextlib.suppress(Exception):
                cancel()
        self._reader.join(self._read_timeout + 1.0)
        self._ser.close()
