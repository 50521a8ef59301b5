"""The base class of every rig link, modelled on python-can's ``can/bus.py``.

A :class:`RigLink` is "the rig" as the controller sees it. Its transport (a python-can
bus, a serial port) runs a receive thread that hands every frame to
:meth:`RigLink._on_frame`; that one method decodes it with the codec, counts it, keeps
the latest value of each message (with its ``time.monotonic()`` receive time) and queues
it for :meth:`RigLink.recv`. So decoding, filtering and book-keeping happen once, in
the base class, whatever the transport.

Sending never blocks the caller: :meth:`RigLink.send` encodes (strictly, raising
:class:`~guidectl.errors.ProtocolError` on a bad value at once) and puts the frame on a
bounded transmit queue that a transmit thread drains through the transport's
``_send_internal``. If the queue is full (the link is not draining) the frame is
refused, counted in :attr:`LinkStats.tx_dropped` and ``send`` returns ``False``.

:meth:`RigLink.recv` follows python-can: it returns ``None`` when ``timeout`` expires.
:meth:`RigLink.wait_for` is the raising variant (:class:`~guidectl.errors.LinkTimeoutError`).
Both raise :class:`~guidectl.errors.LinkError` once the link is shut down or its receive
side has failed.

A link that supports it (CAN links) can hand receiving to the loop's thread for a run
(:meth:`RigLink.receive_in_caller`): it is then *caller-driven*, with no receive thread;
the loop's thread receives in :meth:`RigLink.pump` while it would otherwise sleep --
frames go through the same :meth:`RigLink._on_frame` (decoding, counters, listeners) --
so decoding never competes with the cycle for the interpreter, and a sample-triggered
cycle starts in the thread that read its frame. :meth:`recv` and :meth:`wait_for` still
work: a waiter pumps (in slices of :data:`PUMP_SLICE` s) when no other thread is pumping.
"""

from __future__ import annotations

import abc
import logging
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType, TracebackType
from typing import Any, ClassVar, NamedTuple, Self

from guidectl.errors import (
    ConfigError,
    LinkError,
    LinkTimeoutError,
    ProtocolError,
    SchedulingError,
)
from guidectl.protocol.codec import COUNTER_SIGNAL, Codec, SignalValue, get_codec
from guidectl.protocol.counters import CounterCheck, CounterGen
from guidectl.scheduling import ThreadScheduling

log = logging.getLogger(__name__)

BUS_REJECT_REASONS = ("error_frame", "remote_frame", "fd_frame")
"""Frames refused before decoding (CAN links); decoding adds the codec's reasons."""

BUS_ERROR_CLASSES = (
    (0x001, "tx_timeout"),
    (0x002, "lost_arbitration"),
    (0x004, "controller"),
    (0x008, "protocol"),
    (0x010, "transceiver"),
    (0x020, "no_ack"),
    (0x040, "bus_off"),
    (0x080, "bus_error"),
    (0x100, "restarted"),
)
"""Error classes of a SocketCAN error frame (``linux/can/error.h``: the class bits of its
identifier), as :attr:`LinkStats.bus_errors` counts them; ``other`` for an error frame
that sets none (interfaces that do not classify)."""


def error_frame_classes(arbitration_id: int) -> list[str]:
    """The error classes an error frame's identifier carries (``["other"]`` if none)."""
    found = [name for bit, name in BUS_ERROR_CLASSES if arbitration_id & bit]
    return found or ["other"]


PUMP_SLICE = 0.002
"""Longest a waiter in :meth:`RigLink.recv` / :meth:`RigLink.wait_for` pumps a
caller-driven link at a time (then it looks again at what it waits for)."""

ANY_FRAME = -1
"""``until_id`` of :meth:`RigLink._pump_internal`: stop after any frame."""

FrameTap = Callable[[int, bytes, float, bool], None]
"""``tap(arbitration_id, data, timestamp, is_rx)``, see :meth:`RigLink.add_frame_tap`."""
FrameListener = Callable[[str, Mapping[str, SignalValue], float], None]
"""``(name, signals, t_rx)`` of one decoded frame (see :meth:`RigLink.add_listener`)."""


class Latest(NamedTuple):
    """The latest value of one message: unpacks as ``signals, t_rx``."""

    signals: Mapping[str, SignalValue]
    t_rx: float
    """``time.monotonic()`` when the frame was received."""

    def age(self, now: float | None = None) -> float:
        """Seconds since reception."""
        return (time.monotonic() if now is None else now) - self.t_rx


class Received(NamedTuple):
    """One decoded message as :meth:`RigLink.recv` returns it."""

    name: str
    signals: Mapping[str, SignalValue]
    t_rx: float


@dataclass(frozen=True)
class LinkStats:
    """A snapshot of a link's counters (see :attr:`RigLink.stats`)."""

    rx_frames: int = 0
    """Frames handed up by the transport (accepted or not)."""
    rx_messages: int = 0
    """Frames decoded and accepted."""
    rx_rejected: Mapping[str, int] = field(default_factory=dict)
    """Frames refused by reason: :data:`BUS_REJECT_REASONS` and the codec's
    :data:`~guidectl.protocol.codec.DECODE_REASONS`."""
    framing_rejected: Mapping[str, int] = field(default_factory=dict)
    """Serial links: inputs refused by the frame decoder, by reason
    (:data:`~guidectl.protocol.framing.REJECT_REASONS`)."""
    seq_lost: int = 0
    """Serial links: frames lost according to the framing's ``seq``."""
    seq_repeats: int = 0
    """Serial links: frames whose ``seq`` repeated the previous one (duplicates)."""
    rx_overflow: int = 0
    """Messages dropped (oldest first) from the :meth:`RigLink.recv` buffer because it
    was full; :meth:`RigLink.latest` is not affected."""
    counter_lost: Mapping[str, int] = field(default_factory=dict)
    """Per message: frames lost according to its rolling counter (a lower bound)."""
    counter_repeats: Mapping[str, int] = field(default_factory=dict)
    """Per message: frames whose counter repeated the previous one."""
    rx_errors: int = 0
    """Errors raised by the transport while receiving."""
    bus_errors: Mapping[str, int] = field(default_factory=dict)
    """Error frames received, by class (:data:`BUS_ERROR_CLASSES`): ``bus_off``,
    ``no_ack``, ``controller`` (error-passive, overruns), ... They are also counted in
    ``rx_rejected["error_frame"]``."""
    tx_messages: int = 0
    """Frames the transport accepted."""
    tx_dropped: int = 0
    """Frames refused by :meth:`RigLink.send` because the transmit queue was full."""
    tx_superseded: int = 0
    """Queued frames of a cyclic message replaced by a newer one before they went out."""
    tx_errors: int = 0
    """Frames the transport failed to send."""
    tx_failing: bool = False
    """The last frame handed to the transport failed: the rig is not hearing us."""
    link_error: str | None = None
    """Why the receive side stopped, if it did."""

    @property
    def rx_rejected_total(self) -> int:
        return sum(self.rx_rejected.values()) + sum(self.framing_rejected.values())


def _check_positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{name} must be a positive int, got {value!r}")
    return value


def _check_timeout(name: str, value: Any, allow_none: bool = False) -> float | None:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not value >= 0:
        raise ConfigError(f"{name} must be a number >= 0, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(f"{name} must be finite, got {value!r}")
    return float(value)


class RigLink(abc.ABC):
    """Base class of the links to a rig (CAN, serial, virtual).

    Parameters (keyword-only, common to every kind)
    ----------------------------------------------
    codec:
        The :class:`~guidectl.protocol.codec.Codec`; the packaged rig.dbc by default.
    rx_buffer_size:
        Decoded messages kept for :meth:`recv` (oldest dropped first when full).
    tx_queue_size:
        Frames waiting for the transport before :meth:`send` refuses more.
    max_rx_errors:
        Consecutive transport errors (no good frame in between) after which the receive
        side is declared failed.
    drain_timeout:
        Seconds :meth:`shutdown` waits for queued frames to go out.
    """

    kind: ClassVar[str] = "abstract"

    def __init__(
        self,
        *,
        codec: Codec | None = None,
        rx_buffer_size: int = 4096,
        tx_queue_size: int = 256,
        max_rx_errors: int = 5,
        drain_timeout: float = 0.5,
    ) -> None:
        self.codec = codec if codec is not None else get_codec()
        self._rx_buffer_size = _check_positive_int("rx_buffer_size", rx_buffer_size)
        self._tx_queue_size = _check_positive_int("tx_queue_size", tx_queue_size)
        self._max_rx_errors = _check_positive_int("max_rx_errors", max_rx_errors)
        self._drain_timeout = _check_timeout("drain_timeout", drain_timeout)

        self._cond = threading.Condition(threading.Lock())
        self._rxq: deque[Received] = deque()
        self._latest: dict[str, Latest] = {}
        self._counters = {
            info.name: CounterCheck(info.counter_modulo)
            for info in self.codec.messages
            if info.counter_modulo
        }
        self._rx_frames = 0
        self._rx_messages = 0
        self._rx_rejected: Counter[str] = Counter()
        self._rx_overflow = 0
        self._rx_errors = 0
        self._rx_errors_in_row = 0
        self._bus_errors: Counter[str] = Counter()
        self._link_error: BaseException | None = None

        self._txq: deque[list[Any]] = deque()  # [arbitration_id, data, t_queued] slots
        self._tx_waiting: dict[int, list[Any]] = {}  # cyclic message id -> newest queued slot
        self._tx_cycle = {
            info.frame_id: info.cycle_time_s
            for info in self.codec.messages
            if info.cycle_time_s is not None
        }
        self._tx_superseded = 0
        self._tx_counters = {
            info.name: CounterGen(info.counter_modulo)
            for info in self.codec.messages
            if info.counter_modulo
        }
        self._tx_cond = threading.Condition(threading.Lock())
        self._tx_busy = False
        self._tx_failing = False
        self._tx_stop = False
        self._tx_messages = 0
        self._tx_dropped = 0
        self._tx_errors = 0
        self._tx_thread: threading.Thread | None = None
        self._worker_priority: int | None = None  # SCHED_FIFO wanted for the workers

        self._closed = False
        self._shutdown_lock = threading.Lock()
        self._pump_lock = threading.Lock()
        self.caller_driven = False
        """``True``: no receive thread; frames arrive only through :meth:`pump`."""
        self._taps: tuple[FrameTap, ...] = ()
        self._listeners: tuple[FrameListener, ...] = ()

    # -- frame taps (logging) ------------------------------------------------------
    def add_frame_tap(self, tap: FrameTap) -> None:
        """Call ``tap(arbitration_id, data, timestamp, is_rx)`` for every frame received
        (before decoding, so rejected frames too) and every frame sent; ``timestamp`` is
        ``time.time()``. For CAN logs; a tap must be quick and must not raise."""
        self._taps = (*self._taps, tap)

    def add_listener(self, listener: FrameListener) -> None:
        """Call ``listener(name, signals, t_rx)`` for every decoded frame, in arrival
        order, on the receive side (under the link's lock: it must be quick, must not
        call back into the link, and must not raise). The rig port's per-frame counter
        and plausibility checks use it, so a late loop never misses a frame."""
        self._listeners = (*self._listeners, listener)

    def _tap(self, arbitration_id: int, data: bytes | bytearray, is_rx: bool) -> None:
        if not self._taps:
            return
        now = time.time()
        for tap in self._taps:
            try:
                tap(arbitration_id, bytes(data), now, is_rx)
            except Exception:  # a logging tap must never take the link down
                log.exception("frame tap failed")

    # -- worker threads' scheduling ---------------------------------------------------
    @property
    def worker_priority(self) -> int | None:
        """``SCHED_FIFO`` priority the link's own threads run at (``None``: normal)."""
        return self._worker_priority

    def set_worker_priority(self, priority: int | None) -> None:
        """Run the link's own threads -- transmit, and receive where the link has a
        receive thread -- in ``SCHED_FIFO`` at ``priority`` (``None``: back to normal).

        A real-time loop hands its command to the transmit thread and takes its samples
        from the receive thread; at normal priority either waits behind every other
        process on a busy machine, so a loop in ``SCHED_FIFO`` gives them a priority
        just below its own (:class:`~guidectl.loop.engine.GuideLoop`). Each thread
        changes its own scheduling (:class:`~guidectl.scheduling.ThreadScheduling`) when
        it next handles a frame; a thread the OS refuses logs it once and stays normal.
        Raises :class:`~guidectl.errors.ConfigError` for a priority outside 1..99.
        """
        if priority is not None:
            ThreadScheduling(priority)  # validates
        self._worker_priority = priority

    def _follow_priority(
        self, current: ThreadScheduling | None, what: str
    ) -> ThreadScheduling | None:
        """Called by a worker thread: match its scheduling to :attr:`worker_priority`;
        returns the thread's scheduling now (the thread keeps it for the next call)."""
        want = self._worker_priority
        if want == (None if current is None else current.priority):
            return current
        if current is not None:
            current.leave()
        if want is None:
            return None
        sched = ThreadScheduling(want, f"{self} {what} thread")
        try:
            sched.enter()
        except SchedulingError as exc:
            log.warning("%s", exc)
            self._worker_priority = None
            return None
        return sched

    # -- for subclasses ------------------------------------------------------------
    def _start(self) -> None:
        """Start the transmit thread; subclasses call it once their transport is open."""
        self._tx_thread = threading.Thread(
            target=self._tx_loop, name=f"guidectl-{self.kind}-tx", daemon=True
        )
        self._tx_thread.start()

    @abc.abstractmethod
    def _send_internal(self, arbitration_id: int, data: bytes) -> None:
        """Put one frame on the transport (transmit thread only; may block, bounded)."""

    @abc.abstractmethod
    def _shutdown_internal(self) -> None:
        """Stop the receive side and close the transport (called once)."""

    def _extra_stats(self) -> dict[str, Any]:
        """Transport-specific fields of :class:`LinkStats`."""
        return {}

    def _set_caller_driven(self, on: bool) -> bool:
        """Stop (``on``) or restart the receive thread; whether now caller-driven."""
        return False

    def _pump_internal(self, deadline: float, until_id: int | None) -> bool:
        """Caller-driven links: receive frames and hand each to :meth:`_on_frame` until
        ``time.monotonic()`` reaches ``deadline``, blocking while nothing arrives; return
        ``True`` at once after a frame with ID ``until_id`` (:data:`ANY_FRAME`: any) has
        been handed up. Called with the pump lock held. Must not return early with
        nothing received (a real-time caller would spin)."""
        raise NotImplementedError(f"{type(self).__name__} has its own receive thread")

    def _on_frame(
        self,
        arbitration_id: int,
        data: bytes | bytearray,
        t_rx: float,
        *,
        is_extended_id: bool = False,
        is_remote_frame: bool = False,
        is_error_frame: bool = False,
        is_fd: bool = False,
    ) -> None:
        """Hand up one received frame (receive thread). Never raises on bad frames."""
        self._tap(arbitration_id, data, True)
        reason: str | None = None
        name = ""
        signals: dict[str, SignalValue] = {}
        if is_error_frame:
            reason = "error_frame"
        elif is_remote_frame:
            reason = "remote_frame"
        elif is_fd:
            reason = "fd_frame"
        else:
            try:
                name, signals = self.codec.decode(
                    arbitration_id, data, is_extended_id=is_extended_id
                )
            except ProtocolError as exc:
                reason = exc.reason
        with self._cond:
            self._rx_frames += 1
            if is_error_frame:  # the bus reporting trouble: not a sign the link is well
                self._rx_rejected[reason or "error_frame"] += 1
                for cls in error_frame_classes(arbitration_id):
                    if not self._bus_errors[cls] or cls == "bus_off":
                        log.warning("%s: CAN error frame: %s", self, cls)
                    self._bus_errors[cls] += 1
                return
            self._rx_errors_in_row = 0
            if reason is not None:
                self._rx_rejected[reason] += 1
                return
            self._accept_locked(name, signals, t_rx)

    def _on_decoded(
        self, name: str, signals: dict[str, SignalValue], t_rx: float, notify: bool = True
    ) -> None:
        """Hand up one good message in decoded form, as :meth:`_on_frame` does after
        decoding (a peer in this process that quantises instead of packing,
        ``firmware_sim.inproc``, which taps the frame itself if a tap wants it).
        ``notify=False``: no thread can be waiting (the peer runs in the caller's)."""
        with self._cond:
            self._rx_frames += 1
            self._rx_errors_in_row = 0
            self._accept_locked(name, signals, t_rx, notify)

    def _accept_locked(
        self, name: str, signals: dict[str, SignalValue], t_rx: float, notify: bool = True
    ) -> None:
        # caller holds self._cond
        self._rx_messages += 1
        check = self._counters.get(name)
        if check is not None:
            check.check(int(signals[COUNTER_SIGNAL]))
        frozen = MappingProxyType(signals)  # shared by latest() and recv(): read-only
        # listeners see every decoded frame, in order, before latest() does
        for listener in self._listeners:
            try:
                listener(name, frozen, t_rx)
            except Exception:  # a listener must never take the link down
                log.exception("frame listener failed")
        self._latest[name] = Latest(frozen, t_rx)
        if len(self._rxq) >= self._rx_buffer_size:
            self._rxq.popleft()
            self._rx_overflow += 1
        self._rxq.append(Received(name, frozen, t_rx))
        if notify:
            self._cond.notify_all()

    def _on_rx_error(self, exc: BaseException) -> bool:
        """Record a transport error (receive thread); ``True`` once the link has failed."""
        with self._cond:
            self._rx_errors += 1
            self._rx_errors_in_row += 1
            if self._link_error is None and self._rx_errors_in_row >= self._max_rx_errors:
                self._link_error = exc
                log.error("%s: receive side failed: %s", self, exc)
                self._cond.notify_all()
            return self._link_error is not None

    def _fail(self, exc: BaseException) -> None:
        """Declare the receive side failed at once (e.g. the port went away)."""
        with self._cond:
            self._rx_errors += 1
            if self._link_error is None:
                self._link_error = exc
                log.error("%s: receive side failed: %s", self, exc)
            self._cond.notify_all()

    # -- receiving -----------------------------------------------------------------
    def _raise_if_unusable(self) -> None:
        # caller holds self._cond
        if self._closed:
            raise LinkError(f"{self} is shut down")
        if self._link_error is not None:
            raise LinkError(f"{self} failed: {self._link_error}") from self._link_error

    def recv(self, timeout: float | None = None) -> Received | None:
        """The next decoded message, oldest first; ``None`` if ``timeout`` s pass first.

        ``timeout=None`` waits indefinitely. Raises :class:`LinkError` when the link is
        shut down, or has failed and nothing is left in the buffer.
        """
        timeout = _check_timeout("timeout", timeout, allow_none=True)
        return self._recv_internal(timeout)

    def _recv_internal(self, timeout: float | None) -> Received | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._cond:
            while True:
                if self._closed:
                    self._raise_if_unusable()
                if self._rxq:
                    return self._rxq.popleft()
                self._raise_if_unusable()
                if deadline is None:
                    self._block(None)
                    continue
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._block(remaining)

    def recv_all(self) -> list[Received]:
        """Every decoded message buffered now, oldest first (empty if none); never waits.

        What calling ``recv(timeout=0)`` until it returns ``None`` returns, under one
        lock: for a reader that drains the buffer each cycle (the lockstep steppers, the
        hil runner). Raises :class:`LinkError` as :meth:`recv` does: once shut down, or
        failed with nothing left in the buffer.
        """
        with self._cond:
            if self._closed:
                self._raise_if_unusable()
            if not self._rxq:
                self._raise_if_unusable()
                return []
            out = list(self._rxq)
            self._rxq.clear()
            return out

    def latest(self, name: str) -> Latest | None:
        """``(signals, t_rx)`` of the last ``name`` received, or ``None`` if none yet."""
        self.codec.info(name)  # unknown names raise ProtocolError("unknown_message")
        with self._cond:
            return self._latest.get(name)

    def age(self, name: str, now: float | None = None) -> float | None:
        """Seconds since the last ``name`` arrived, or ``None`` if none yet."""
        latest = self.latest(name)
        return None if latest is None else latest.age(now)

    def wait_for(
        self,
        name: str,
        timeout: float,
        predicate: Callable[[Mapping[str, SignalValue]], bool] | None = None,
        *,
        since: float | None = None,
    ) -> Latest:
        """Wait for a ``name`` received at or after ``since`` (default: now) that
        satisfies ``predicate``; raise :class:`LinkTimeoutError` after ``timeout`` s.

        Only the latest value is looked at each time a frame arrives, so with frames
        arriving faster than the waiter wakes an intermediate value can be skipped;
        use :meth:`recv` to see every message. Does not consume the :meth:`recv` buffer.
        """
        self.codec.info(name)
        wait = _check_timeout("timeout", timeout) or 0.0
        now = time.monotonic()
        since = now if since is None else since
        deadline = now + wait
        with self._cond:
            while True:
                if self._closed:
                    self._raise_if_unusable()
                latest = self._latest.get(name)
                if (
                    latest is not None
                    and latest.t_rx >= since
                    and (predicate is None or predicate(latest.signals))
                ):
                    return latest
                self._raise_if_unusable()
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise LinkTimeoutError(f"{self}: no matching {name} within {timeout} s")
                self._block(remaining)

    def _block(self, remaining: float | None) -> None:
        """Wait for a frame (caller holds ``self._cond``): on the condition, or on a
        caller-driven link by pumping it for a slice when no other thread pumps."""
        if not self.caller_driven:
            self._cond.wait(remaining)
            return
        step = PUMP_SLICE if remaining is None else min(remaining, PUMP_SLICE)
        self._cond.release()
        pumping = self._pump_lock.acquire(blocking=False)
        try:
            if pumping and not self._closed:
                self._pump_internal(time.monotonic() + step, ANY_FRAME)
        finally:
            if pumping:
                self._pump_lock.release()
            self._cond.acquire()
        if not pumping:
            self._cond.wait(step)

    def receive_in_caller(self, on: bool = True) -> bool:
        """Hand receiving to the calling thread (``on``: the receive thread stops, and
        from now on frames arrive only while some thread is in :meth:`pump`, or waits in
        :meth:`recv` / :meth:`wait_for`) or give it back to a receive thread (``False``).
        Returns whether the link is now caller-driven: ``False`` for a link kind that
        always has its own receive thread. The caller must then pump continuously (the
        peer's queue fills otherwise)."""
        return self._set_caller_driven(bool(on))

    def pump(self, timeout: float, until: str | None = None) -> Latest | None:
        """Receive in the calling thread for up to ``timeout`` s (caller-driven links).

        Every frame that arrives is handed up as by a receive thread (decoded, its
        counter checked, listeners called, :meth:`latest` updated). With ``until``, return
        as soon as a frame of that message has been accepted: its :class:`Latest`;
        otherwise (and on timeout) ``None``. Blocks while nothing arrives; on a link that
        has failed or is shut down it sleeps out the ``timeout``.

        Raises
        ------
        LinkError
            If the link has its own receive thread (not caller-driven).
        """
        if not self.caller_driven:
            raise LinkError(f"{self} has a receive thread: call receive_in_caller() first")
        until_id = None if until is None else self.codec.frame_id(until)
        deadline = time.monotonic() + timeout
        with self._pump_lock:
            if self._closed or self._link_error is not None:
                time.sleep(max(0.0, timeout))
                return None
            got = self._pump_internal(deadline, until_id)
        return self._latest.get(until) if got and until is not None else None

    # -- sending -------------------------------------------------------------------
    def send(self, name: str, signals: Mapping[str, Any] | Any) -> bool:
        """Encode and queue one message; ``False`` if the transmit queue is full.

        ``signals`` is a mapping in DBC units or a typed message from
        :mod:`guidectl.protocol.messages` (anything with ``to_signals()``). Raises
        :class:`ProtocolError` for a bad value (nothing is sent) and :class:`LinkError`
        if the link is shut down or has failed. Never blocks on the transport.

        A message with a cycle time in the DBC carries state (a set-point, a heartbeat):
        if one of its frames has been waiting in the queue for a cycle time or more (the
        transport is stalled), the new frame takes its place (counted in
        ``tx_superseded``), so a transport that stalls and recovers sends the latest
        set-point, never a backlog of stale ones. Frames sent faster than the cycle, and
        event messages (``SimControl``), queue in order.

        The link owns every message's transmit rolling counter: whatever ``Counter`` the
        caller gives is replaced by the next value of that message's counter, so frames
        of one message step by exactly one on the wire whoever sends them.
        """
        return self._queue(name, signals) is not None

    def send_numbered(self, name: str, signals: Mapping[str, Any] | Any) -> int:
        """Like :meth:`send`, but return the rolling counter the frame carries.

        For requests answered by the counter (``SimControl advance`` / ``StepAck``).
        Raises :class:`LinkError` if the transmit queue refuses the frame.
        """
        counter = self._queue(name, signals)
        if counter is None:
            raise LinkError(f"{self}: transmit queue full, {name} not sent")
        return counter

    def _queue(self, name: str, signals: Mapping[str, Any] | Any) -> int | None:
        """Stamp the rolling counter, encode and queue; the counter used (-1 if the
        message has none), ``None`` if the queue was full."""
        if hasattr(signals, "to_signals"):
            signals = signals.to_signals()
        gen = self._tx_counters.get(name)
        peeked = -1 if gen is None else gen.peek()
        # encoding validates the name and every value before anything is queued
        arbitration_id, data = self.codec.encode(
            name, signals if gen is None else {**signals, COUNTER_SIGNAL: peeked}
        )
        with self._cond:
            self._raise_if_unusable()
        with self._tx_cond:
            if self._tx_stop:
                raise LinkError(f"{self} is shut down")
            now = time.monotonic()
            waiting = self._tx_waiting.get(arbitration_id)
            if waiting is not None and now - waiting[2] >= self._tx_cycle[arbitration_id]:
                # the transport stalled: the newest set-point replaces the one waiting,
                # and takes its counter (the replaced frame never reaches the wire)
                counter = waiting[3]
                if counter != peeked:
                    _, data = self.codec.encode(name, {**signals, COUNTER_SIGNAL: counter})
                waiting[1], waiting[2] = data, now
                self._tx_superseded += 1
                return counter
            if len(self._txq) >= self._tx_queue_size:
                self._tx_dropped += 1  # not sent: the counter is not used up
                return None
            counter = -1
            if gen is not None:
                # the link is the one owner of each message's transmit counter: stamped
                # here, in queue order, whoever sends (loop, runner, bench, plans)
                counter = next(gen)
                if counter != peeked:  # another thread sent this message meanwhile
                    _, data = self.codec.encode(name, {**signals, COUNTER_SIGNAL: counter})
            slot = [arbitration_id, data, now, counter]
            self._txq.append(slot)
            if arbitration_id in self._tx_cycle:
                self._tx_waiting[arbitration_id] = slot
            self._tx_cond.notify_all()
        return counter

    def flush(self, timeout: float = 1.0) -> bool:
        """Wait until every queued frame has been handed to the transport."""
        deadline = time.monotonic() + (_check_timeout("timeout", timeout) or 0.0)
        with self._tx_cond:
            while self._txq or self._tx_busy:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or self._tx_thread is None or not self._tx_thread.is_alive():
                    return False
                self._tx_cond.wait(remaining)
        return True

    def _tx_loop(self) -> None:
        sched: ThreadScheduling | None = None
        while True:
            if self._worker_priority != (None if sched is None else sched.priority):
                sched = self._follow_priority(sched, "transmit")
            with self._tx_cond:
                while not self._txq and not self._tx_stop:
                    self._tx_cond.wait()
                if not self._txq:  # stopping and drained
                    self._tx_cond.notify_all()
                    return
                slot = self._txq.popleft()
                arbitration_id, data = slot[0], slot[1]
                if self._tx_waiting.get(arbitration_id) is slot:
                    del self._tx_waiting[arbitration_id]
                self._tx_busy = True
            try:
                self._send_internal(arbitration_id, data)
                self._tap(arbitration_id, data, False)
            except Exception as exc:  # the transport's own error types vary
                ok = False
                # the first failure of a run at WARNING, the rest at DEBUG (no flood)
                level = logging.DEBUG if self._tx_failing else logging.WARNING
                log.log(level, "%s: send of 0x%X failed: %s", self, arbitration_id, exc)
            else:
                ok = True
            with self._tx_cond:
                self._tx_busy = False
                self._tx_failing = not ok
                if ok:
                    self._tx_messages += 1
                else:
                    self._tx_errors += 1
                self._tx_cond.notify_all()

    # -- state ---------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def healthy(self) -> bool:
        """Open and not failed (cheap: for a per-cycle check, unlike :attr:`stats`)."""
        return not self._closed and self._link_error is None

    @property
    def stats(self) -> LinkStats:
        """A consistent snapshot of the counters."""
        with self._cond:
            rx: dict[str, Any] = {
                "rx_frames": self._rx_frames,
                "rx_messages": self._rx_messages,
                "rx_rejected": dict(self._rx_rejected),
                "rx_overflow": self._rx_overflow,
                "counter_lost": {n: c.lost for n, c in self._counters.items() if c.lost},
                "counter_repeats": {n: c.repeats for n, c in self._counters.items() if c.repeats},
                "rx_errors": self._rx_errors,
                "bus_errors": dict(self._bus_errors),
                "link_error": None if self._link_error is None else repr(self._link_error),
            }
        with self._tx_cond:
            tx: dict[str, Any] = {
                "tx_messages": self._tx_messages,
                "tx_dropped": self._tx_dropped,
                "tx_superseded": self._tx_superseded,
                "tx_errors": self._tx_errors,
                "tx_failing": self._tx_failing,
            }
        return LinkStats(**rx, **tx, **self._extra_stats())

    def shutdown(self) -> None:
        """Send what is queued (up to ``drain_timeout``), stop the threads, close the
        transport. Safe to call more than once, and from any thread."""
        with self._shutdown_lock:
            if self._closed:
                return
            with self._tx_cond:
                self._tx_stop = True
                self._tx_cond.notify_all()
            if self._tx_thread is not None:
                self._tx_thread.join(self._drain_timeout)
                if self._tx_thread.is_alive():
                    with self._tx_cond:
                        self._tx_dropped += len(self._txq)
                        self._txq.clear()
                        self._tx_waiting.clear()
                    log.warning(
                        "%s: transmit thread still busy after %s s", self, self._drain_timeout
                    )
            try:
                self._shutdown_internal()
            finally:
                with self._cond:
                    self._closed = True
                    self._cond.notify_all()
                if self._tx_thread is not None:
                    self._tx_thread.join(1.0)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.shutdown()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"<{type(self).__name__} {self.describe()} ({state})>"

    def describe(self) -> str:
        """A short human-readable description of the transport."""
        return self.kind
