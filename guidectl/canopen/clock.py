"""The loop's clock on a CiA 402 drive's SYNC: :class:`SyncClock` (a SYNC-driven loop).

Each :meth:`SyncClock.wait` sleeps to the cycle's deadline (absolute, on the loop's
:class:`~guidectl.loop.timing.RealtimeClock` with no spin), sends SYNC and waits for the
drive's TPDO1 answering it; the loop's cycle then reads that feedback, computes and
sends RPDO1, which the drive applies at the next SYNC (CSP). guidectl is the SYNC
producer: the actuator's own SYNC thread stops (:meth:`Cia402Actuator.take_sync`).

With ``pump`` (the default) this thread also reads the drive's bus
(:meth:`Cia402Actuator.take_receive` / :meth:`~Cia402Actuator.pump`): the TPDO is
received, decoded and answered on one thread, with no hand-off from canopen's notifier
thread. Frames that arrive while the cycle computes or sleeps (heartbeats, EMCY) wait
in the socket until the next :meth:`wait`, less than a period.

Options for the tail of TPDO in → RPDO out: ``sched_fifo`` (SCHED_FIFO for this thread;
needs root or CAP_SYS_NICE, a refusal is logged) and ``switch_interval_s``
(:func:`sys.setswitchinterval` for the process while the clock runs: how long another
Python thread may keep the interpreter before this one gets it; CPython's default is
5 ms).
"""

from __future__ import annotations

import logging
import sys
import time
from typing import Any

from guidectl.canopen.drive import Cia402Actuator
from guidectl.errors import ConfigError
from guidectl.loop.timing import LatencyHistogram, RealtimeClock

__all__ = ["SyncClock"]

log = logging.getLogger(__name__)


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
        #: ``perf_counter_ns`` of the SYNC grid's origin: SYNC k goes at or after
        #: ``origin_ns + k * period_ns``, never before (0 until :meth:`start`)
        self.origin_ns = 0
        self._timeout_ns = 3 * self.period_ns
        self._old_interval: float | None = None
        self._next_sync = 0
        self._last_sync = 0
        self._cycle_start = 0
        self._k = 0
        self._seq = 0

    def start(self) -> None:
        """Take SYNC (and the bus) from the drive's threads; the first SYNC goes now."""
        if self.pump:  # first: stopping the notifier takes up to its cycle (1 s)
            self.drive.take_receive()
        self.drive.take_sync()
        if self.switch_interval_s is not None:
            self._old_interval = sys.getswitchinterval()
            sys.setswitchinterval(self.switch_interval_s)
        self._sched.start()
        self._next_sync = self.origin_ns = time.perf_counter_ns()
        self._k = 0
        self._seq = self.drive.feedback_seq
        self._await_tpdo()
        self._cycle_start = time.perf_counter_ns()

    def now_s(self) -> float:
        return self._sched.now_s()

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
        while True:
            now = time.perf_counter_ns()
            self._sync_if_due(now)
            if now - since > self._timeout_ns:
                self.missed += 1
                return 0
            wait_s = max(0, min(self._next_sync, since + self._timeout_ns) - now) * 1e-9
            if self.pump:
                fb = self.drive.pump(wait_s, self._seq)
            else:
                fb = self.drive.wait_feedback(wait_s, self._seq)
            if fb is not None:
                self._seq = self.drive.feedback_seq
                t_in = self.drive.tpdo_perf_ns
                self.sync_to_tpdo.add(t_in - self._last_sync)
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
        frozen objects) back, as from :meth:`RealtimeClock.finish`."""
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
        TPDO (the drive's answer), TPDO waits that timed out (``overruns``)."""

        def pct(h: LatencyHistogram, q: float) -> float:
            return h.percentile_us(q)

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
            "switch_interval_s": self.switch_interval_s or sys.getswitchinterval(),
        }
