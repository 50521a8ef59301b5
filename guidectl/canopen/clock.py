"""The loop's clock on a CiA 402 drive's SYNC: :class:`SyncClock` (a SYNC-driven loop).

Each :meth:`SyncClock.wait` sleeps to the cycle's deadline (absolute, on the loop's
:class:`~guidectl.loop.timing.RealtimeClock` with no spin), sends SYNC and waits for the
drive's TPDO1 answering it; the loop's cycle then reads that feedback, computes and
sends RPDO1, which the drive applies at the next SYNC (CSP). guidectl is the SYNC
producer: the actuator's own SYNC thread stops (:meth:`Cia402Actuator.take_sync`).

With ``pump`` (the default) this thread also reads the drive's bus
(:meth:`Cia402Actuator.take_receive` / :meth:`~Cia402Actuator.pump`): the TPDO is
received, decoded and answered on one thread, with no hand-off from canopen's notifier
thread. Frames that arrive while the cycle computes (heartbeats, EMCY) wait in the
socket until the next :meth:`wait`, less than a period.

Given the rig port's ``sensors`` (a :class:`~guidectl.link.port.LinkPort`), it reads the
sensors' link too (:meth:`~guidectl.link.base.RigLink.receive_in_caller`, the link's
receive thread stops; again after a reconnect), so when the TPDO arrives no other Python
thread is busy receiving and the cycle reads, computes and sends its RPDO without
waiting for the interpreter. With descriptors on both connections (socketcand,
SocketCAN) it waits on both at once (``select``): the drive's frames first
(:meth:`Cia402Actuator.poll`), then turns of the sensors' link
(:meth:`~guidectl.link.base.RigLink.pump`, :data:`LINK_POLL_S` at a time, while frames
keep coming, at most :data:`LINK_BUDGET_S` a turn); it never idles while frames wait.
Without (python-can's ``virtual``) it waits in slices: it blocks on the drive's bus for
at most :data:`WAIT_SLICE_S` and hands the sensors' link what has arrived between them.
A TPDO that arrives while the link is pumped waits for that pump. Sensor frames that
arrive with or after the TPDO wait until the RPDO is out. A link kind with its own
receive thread only (serial) keeps it.

The thread parses every frame of both connections: on a loaded machine it may not keep
up, and the frames that wait in the socket look fresh when they are handed up (their
receive time is then). A sensors' link whose receive lag
(:meth:`~guidectl.link.can_link.CanLink.receive_lag`) stays above
:data:`LINK_LAG_LIMIT_S` for :data:`LINK_BEHIND_LIMIT_S` gets its receive thread back
for the rest of the run (:attr:`SyncClock.link_returned_s`).

Options for the tail of TPDO in → RPDO out: ``sched_fifo`` (SCHED_FIFO for this thread;
needs root or CAP_SYS_NICE, a refusal is logged) and ``switch_interval_s``
(:func:`sys.setswitchinterval` for the process while the clock runs: how long another
Python thread may keep the interpreter before this one gets it; CPython's default is
5 ms).
"""

from __future__ import annotations

import gc
import logging
import select
import sys
import time
from typing import Any

from guidectl.canopen.drive import Cia402Actuator
from guidectl.errors import ConfigError, LinkError
from guidectl.link.base import RigLink
from guidectl.link.contracts import Timed
from guidectl.link.port import LinkPort
from guidectl.loop.timing import LatencyHistogram, RealtimeClock
from guidectl.protocol.messages import SliderFeedback

__all__ = ["TPDO_TO_RPDO_TARGET_US", "SyncClock"]

log = logging.getLogger(__name__)

TPDO_TO_RPDO_TARGET_US = 300.0
"""Issue 14's target for the drive's TPDO in → RPDO out, p99, µs."""

WAIT_SLICE_S = 100e-6
"""Longest block on the drive's bus before the sensors' link is served (s). Measured
(cia402_table, 3 seeds x 20 s, SCHED_FIFO, load 6-9): 100 µs with a 60 µs budget gave
TPDO -> RPDO p99 214 µs and true error p99 129 µm, 150 µs with 30 µs 223 µs and 192 µm."""

LINK_POLL_S = 10e-6
"""One :meth:`~guidectl.link.base.RigLink.pump` of the sensors' link between slices (s;
it blocks this long when nothing has come: with 0 it would not read at all)."""

LINK_BUDGET_S = 60e-6
"""After a SYNC (its TPDO is due), the sensors' link is pumped again while frames come
for up to this long per slice (s); before the SYNC, until it is due."""
LINK_BUDGET_NS = round(LINK_BUDGET_S * 1e9)

LINK_LAG_LIMIT_S = 20e-3
"""A sensors' link whose frames wait longer than this (s, its
:meth:`~guidectl.link.can_link.CanLink.receive_lag`) before this thread reads them ...
"""
LINK_BEHIND_LIMIT_S = 0.2
"""... for longer than this (s) has fallen behind in the loop's thread: its frames are
older than their receive time (when they are handed up) says, and the controller would
act on late samples without a stale-sensor fault. It gets its receive thread back
(:meth:`SyncClock._return_link`). A stall that the thread catches up on stays here."""
LINK_BEHIND_LIMIT_NS = round(LINK_BEHIND_LIMIT_S * 1e9)

CATCH_UP_S = 1.0
"""At :meth:`SyncClock.start`, at most how long the frames queued on both connections
are read before the first SYNC (s)."""


class SyncClock:
    """:class:`~guidectl.loop.clock.Clock` that produces SYNC and wakes on the TPDO.

    Parameters
    ----------
    drive : Cia402Actuator
        A started drive.
    rate_hz : float
        SYNC / loop rate (the drive's 0x1006 was set from the same rate).
    pump : bool
        Read the drive's bus in this thread (no notifier thread).
    sched_fifo : int, optional
        SCHED_FIFO priority for this thread.
    cpu : int, optional
        Pin the process to this CPU.
    switch_interval_s : float, optional
        :func:`sys.setswitchinterval` while the clock runs (restored by :meth:`close`).
    sensors : LinkPort, optional
        The rig's sensors: with ``pump``, their link is read in this thread as well.
    """

    def __init__(
        self,
        drive: Cia402Actuator,
        rate_hz: float,
        *,
        pump: bool = True,
        sched_fifo: int | None = None,
        cpu: int | None = None,
        switch_interval_s: float | None = None,
        sensors: LinkPort | None = None,
    ) -> None:
        if switch_interval_s is not None and not 0 < switch_interval_s <= 0.1:
            raise ConfigError(
                f"switch_interval_s must lie in (0, 0.1] s, got {switch_interval_s!r}"
            )
        self.drive = drive
        self.rate_hz = float(rate_hz)
        self.period_ns = round(1e9 / self.rate_hz)
        self.pump = pump
        self.switch_interval_s = switch_interval_s
        # only for its scheduling options (SCHED_FIFO, CPU, gc.freeze) and now_s()
        self._sched = RealtimeClock(rate_hz, spin_us=0.0, sched_fifo=sched_fifo, cpu=cpu)
        self.lateness = LatencyHistogram()
        self.sync_lateness = LatencyHistogram()
        self.sync_to_tpdo = LatencyHistogram()
        self.compute = LatencyHistogram()
        self.missed = 0
        self.syncs = 0
        self._timeout_ns = 3 * self.period_ns
        self._old_interval: float | None = None
        self._next_sync = 0
        self._last_sync = 0
        self._last_tpdo = 0
        self._cycle_start = 0
        self._k = 0
        self._seq = 0
        self.sensors = sensors
        self.link: RigLink | None = None
        """The sensors' link this thread receives for (``None``: its own thread does)."""
        self.link_frames = 0
        """Frames the sensors' link received while this thread read it."""
        self.link_pumps = 0
        self.sensors_in_thread = False
        """The sensors' link was read in this thread (at some time of the run)."""
        self._tapped: RigLink | None = None
        self._taken: RigLink | None = None
        self._following = False
        self._running = False
        self._fd_link: RigLink | None = None
        self._fd_pair: tuple[int, int] | None = None
        self._link_more = False
        self._lag_since = 0
        self.link_lag_max_s = 0.0
        """The largest receive lag of the sensors' link while this thread read it (s;
        :meth:`~guidectl.link.can_link.CanLink.receive_lag`): frames that waited unread,
        sensor data older than its receive time says."""
        self.link_returned_s: float | None = None
        """When (loop time, s) the sensors' link got its receive thread back because it
        fell behind here (``None``: it did not)."""

    def start(self) -> None:
        """Take SYNC (and the bus) from the drive's threads; the first SYNC goes now."""
        if self.pump:  # first: stopping the notifier takes up to its cycle (1 s)
            self.drive.take_receive()
        if self._sched.freeze_gc:
            # the full collection RealtimeClock.start makes takes 0.1-0.2 s with the
            # design's libraries loaded: here, before the catch-up, not after it (the
            # frozen objects are not traversed again there)
            gc.collect()
            gc.freeze()
        self._running = True
        if self.pump and self.sensors is not None:
            self._take_link(self.sensors.link)
            if not self._following:
                self.sensors.on_swap(self._take_link)
                self._following = True
            if self.link is not None:
                self._catch_up()
        self.drive.take_sync()
        if self.switch_interval_s is not None:
            self._old_interval = sys.getswitchinterval()
            sys.setswitchinterval(self.switch_interval_s)
        self._sched.start()
        self._next_sync = time.perf_counter_ns()
        self._k = 0
        self._seq = self.drive.feedback_seq
        self._await_tpdo()
        self._cycle_start = time.perf_counter_ns()

    def now_s(self) -> float:
        return self._sched.now_s()

    # -- the sensors' link ------------------------------------------------------------------
    def _take_link(self, link: RigLink) -> None:
        """Receive for ``link`` in this thread (a reconnect's new link too)."""
        self.link = None
        if not self._running or link.closed:
            return
        if self.link_returned_s is not None:  # it fell behind here once: its own thread
            return
        if not link.caller_driven:
            if not link.receive_in_caller(True):
                log.info("SyncClock: %s keeps its receive thread (it has no other)", link)
                return
            self._taken = link
        if self._tapped is not link:  # counts its frames: pump again while they come
            link.add_frame_tap(self._count_frame)
            self._tapped = link
        self.link = link
        self.sensors_in_thread = True

    def _count_frame(self, arbitration_id: int, data: bytes, stamp: float, is_rx: bool) -> None:
        if is_rx and self.link is not None:  # not the receive thread's, after finish()
            self.link_frames += 1

    def _give_link(self) -> None:
        taken, self._taken, self.link = self._taken, None, None
        if taken is not None and not taken.closed:
            taken.receive_in_caller(False)

    def _return_link(self, lag_s: float) -> None:
        """The sensors' link fell behind in this thread (its frames waited ``lag_s``:
        they are older than their receive time says): it gets its receive thread back
        for the rest of the run (as without ``sensors``)."""
        link = self.link
        self._give_link()
        if link is not None and not link.closed and link.caller_driven:
            link.receive_in_caller(False)  # taken by someone else before: a thread anyway
        self._link_more = False
        self.link_returned_s = self.now_s()
        log.warning(
            "SyncClock: the sensors' link fell %.0f ms behind in the loop's thread (more "
            "frames than it can read); it gets its receive thread back",
            lag_s * 1e3,
        )

    def _catch_up(self) -> None:
        """Before the first SYNC of this thread (the drive's SYNC thread still runs): read
        what both connections queued meanwhile (python-can parses slower than the
        frames come while another thread reads too), until both have nothing left, at most
        :data:`CATCH_UP_S`, so the first cycles do not start behind."""
        end = time.monotonic() + CATCH_UP_S
        while self.link is not None and time.monotonic() < end:
            done = self.drive.catch_up(1e-3)
            seen = self.link_frames
            self._serve_link(time.perf_counter_ns() + 1_000_000, track=False)
            if done and self.link_frames - seen <= 1:
                break
        else:
            if self.link is not None:
                log.warning("SyncClock: still behind after %.1f s of catching up", CATCH_UP_S)
        self._link_more = False
        self.drive.flush_deferred()

    def _serve_link(self, until_ns: int, track: bool = True) -> bool:
        """Hand the sensors' link the frames that have come, pumping again while they
        keep coming, up to ``until_ns`` (:func:`time.perf_counter_ns`); whether it was
        cut there (frames still coming). With ``track``, a link that has not run dry for
        :data:`LINK_BEHIND_LIMIT_S` is handed back to its receive thread
        (:meth:`_return_link`)."""
        link = self.link
        assert link is not None
        if link.closed or not link.healthy:
            self.link = None  # the port reconnects; its new link comes by on_swap
            return False
        more = False
        try:
            while True:
                seen = self.link_frames
                link.pump(LINK_POLL_S)
                self.link_pumps += 1
                if self.link_frames == seen:
                    break
                if time.perf_counter_ns() >= until_ns:
                    more = True
                    break
        except LinkError as exc:
            log.info("SyncClock: %s no longer pumped (%s)", link, exc)
            self.link = None
        self._link_more = more
        if track and self.link is not None:
            self._check_lag(link)
        return more

    def _check_lag(self, link: RigLink) -> None:
        """A link whose frames have waited more than :data:`LINK_LAG_LIMIT_S` for longer
        than :data:`LINK_BEHIND_LIMIT_S` gets its receive thread back."""
        lag_of = getattr(link, "receive_lag", None)
        lag = None if lag_of is None else lag_of()
        if lag is None:
            return
        self.link_lag_max_s = max(self.link_lag_max_s, lag)
        if lag <= LINK_LAG_LIMIT_S:
            self._lag_since = 0
            return
        now = time.perf_counter_ns()
        if not self._lag_since:
            self._lag_since = now
        elif now - self._lag_since > LINK_BEHIND_LIMIT_NS:
            self._return_link(lag)

    def _fds(self) -> tuple[int, int] | None:
        """The descriptors of the drive's bus and the sensors' link, when both have one
        (socketcand, SocketCAN; not python-can's ``virtual``)."""
        link = self.link
        if link is None:
            return None
        if link is not self._fd_link:
            fileno = getattr(link, "fileno", None)
            try:
                pair = None if fileno is None else (self.drive.fileno(), int(fileno()))
            except (NotImplementedError, OSError, ValueError):
                pair = None
            self._fd_link, self._fd_pair = link, pair
        return self._fd_pair

    def _poll_both(self, fds: tuple[int, int], wait_s: float) -> Timed[SliderFeedback] | None:
        """One turn of the wait on both connections: the drive's frames that have come
        (up to the TPDO: its feedback), else one turn of the sensors' link (at most
        :data:`LINK_BUDGET_S`) if it has frames, else block on both until one has
        (``select``), at most ``wait_s``. The thread never idles while frames wait."""
        fb = self.drive.poll(self._seq)
        if fb is not None:
            return fb
        if self._link_more or select.select([fds[1]], [], [], 0)[0]:
            self._serve_link(time.perf_counter_ns() + LINK_BUDGET_NS)
            return None
        if wait_s > 0:
            select.select(list(fds), [], [], wait_s)
        return None

    def _sync_if_due(self, now: int) -> None:
        if now < self._next_sync:
            return
        self.drive.send_sync()
        self.syncs += 1
        self.sync_lateness.add(now - self._next_sync)
        self._last_sync = now
        self._next_sync += self.period_ns
        if now >= self._next_sync:  # fell behind: skip the missed SYNCs (never bunch)
            self._next_sync += (now - self._next_sync) // self.period_ns * self.period_ns
            self._next_sync += self.period_ns

    def _await_tpdo(self) -> int:
        """Send each SYNC at its deadline and wait for the next TPDO; ns from its arrival
        to now (0 on a timeout)."""
        since = time.perf_counter_ns()
        self.drive.flush_deferred()  # canopen sees the last TPDO (the RPDO is out)
        while True:
            now = time.perf_counter_ns()
            self._sync_if_due(now)
            if now - since > self._timeout_ns:
                self.missed += 1
                return 0
            wait_s = max(0, min(self._next_sync, since + self._timeout_ns) - now) * 1e-9
            fds = self._fds()
            if fds is not None:
                fb = self._poll_both(fds, wait_s)
            elif self.link is not None:
                fb = self.drive.pump(min(wait_s, WAIT_SLICE_S), self._seq)
                if fb is None and self.link is not None:
                    # a TPDO is due only after a SYNC: until then the link gets the time
                    # it needs (no backlog builds up), afterwards a short turn
                    awaiting = self._last_sync > self._last_tpdo
                    budget = time.perf_counter_ns() + LINK_BUDGET_NS
                    self._serve_link(budget if awaiting else max(budget, self._next_sync))
            elif self.pump:
                fb = self.drive.pump(wait_s, self._seq)
            else:
                fb = self.drive.wait_feedback(wait_s, self._seq)
            if fb is not None:
                self._seq = self.drive.feedback_seq
                t_in = self.drive.tpdo_perf_ns
                self.sync_to_tpdo.add(t_in - self._last_sync)
                self._last_tpdo = t_in
                late = max(0, time.perf_counter_ns() - t_in)
                self.lateness.add(late)
                return late

    def wait(self) -> int:
        """End the cycle; wait for the drive's next TPDO, sending SYNC at every deadline
        meanwhile (from this thread: no SYNC thread). A TPDO that does not come within 3
        periods lets the cycle run on the old feedback (counted in :attr:`missed`).
        Returns the wake-up lateness after the TPDO's arrival, ns."""
        self.compute.add(time.perf_counter_ns() - self._cycle_start)
        self._k += 1
        late = self._await_tpdo()
        self._cycle_start = time.perf_counter_ns()
        return late

    def settle(self) -> None:
        """One more SYNC: the drive applies the last RPDO."""
        self.drive.send_sync()

    def finish(self) -> None:
        """The run is over: the loop's thread gets its scheduling (and the collector its
        frozen objects) back, as from :meth:`RealtimeClock.finish`; the sensors' link
        gets its receive thread back."""
        self._running = False
        self._give_link()
        self._sched.finish()

    def close(self) -> None:
        """Restore the switch interval (SYNC and the bus go back with the drive's
        shutdown); a clock closed without :meth:`finish` finishes here."""
        self.finish()
        if self._old_interval is not None:
            sys.setswitchinterval(self._old_interval)
            self._old_interval = None

    def summary(self) -> dict[str, Any]:
        """The ``loop`` object of the run summary: cycles (one per TPDO), the wake-up after
        the TPDO (``p50_us`` ...), compute, SYNC lateness against its deadline, SYNC →
        TPDO (the drive's answer), TPDO waits that timed out (``overruns``), and the
        drive's TPDO in → RPDO out (``tpdo_to_rpdo_p50_us`` / ``_p99_us``, against
        :data:`TPDO_TO_RPDO_TARGET_US`; see :meth:`Cia402Actuator.timing`)."""

        def pct(h: LatencyHistogram, q: float) -> float:
            return h.percentile_us(q)

        timing = self.drive.timing()
        return {
            "clock": "sync",
            "rate_hz": self.rate_hz,
            "cycles": self._k,
            "p50_us": pct(self.lateness, 50),
            "p99_us": pct(self.lateness, 99),
            "max_us": self.lateness.max_ns / 1000.0,
            "overruns": self.missed,
            "compute_p50_us": pct(self.compute, 50),
            "compute_p99_us": pct(self.compute, 99),
            "compute_max_us": self.compute.max_ns / 1000.0,
            "syncs": self.syncs,
            "sync_lateness_p50_us": pct(self.sync_lateness, 50),
            "sync_lateness_p99_us": pct(self.sync_lateness, 99),
            "sync_to_tpdo_p50_us": pct(self.sync_to_tpdo, 50),
            "sync_to_tpdo_p99_us": pct(self.sync_to_tpdo, 99),
            "pump": self.pump,
            "tpdo_to_rpdo_p50_us": timing.p50_us,
            "tpdo_to_rpdo_p99_us": timing.p99_us,
            "tpdo_to_rpdo_target_p99_us": TPDO_TO_RPDO_TARGET_US,
            "sensors_in_thread": self.sensors_in_thread,
            "sensor_frames_in_thread": self.link_frames,
            "sensor_pumps": self.link_pumps,
            "sensor_lag_max_ms": self.link_lag_max_s * 1e3,
            "sensor_thread_back_s": self.link_returned_s,
            "switch_interval_s": self.switch_interval_s or sys.getswitchinterval(),
        }
