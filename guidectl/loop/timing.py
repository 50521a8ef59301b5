"""Fixed-rate timing for the guide loop: absolute deadlines, sleep-then-spin, statistics.

The loop never sleeps a relative ``period``: cycle ``k`` is due at
``t0 + k * period`` on :func:`time.perf_counter_ns`, so that lateness does not
accumulate. The clock sleeps until ``spin`` before the deadline, then spins. A
cycle that starts more than one period late is an *overrun*; the missed deadlines
are skipped (never bunched up).

Timing statistics are kept in constant memory (1 µs histogram bins up to 100 ms,
plus the exact maximum), so a long soak does not grow the process.

Real-time scheduling (``rt_priority``, ``guidectl run --rt-priority N``) puts the loop's
thread -- only that thread -- in ``SCHED_FIFO`` at priority ``N`` for the run, as a lab
controller on a PREEMPT_RT kernel is run, and restores its policy afterwards; the OS
refusing it is a :class:`SchedulingError`, never a silent fallback. A ``SCHED_FIFO``
thread that never blocks starves every normal thread on its core, so in that mode every
cycle sleeps at least ``min_sleep_us`` in the kernel, however late it is, and the spin
before a deadline is bounded by ``spin_us``. New threads do not inherit the priority
(``SCHED_RESET_ON_FORK``). ``mlockall`` (no page faults in the loop) has no binding in
Python's standard library and is not attempted.
"""

from __future__ import annotations

import gc
import logging
import os
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from guidectl.errors import ConfigError, SchedulingError
from guidectl.scheduling import ThreadScheduling

__all__ = [
    "MAX_LOOP_RATE",
    "LatencyHistogram",
    "RealtimeClock",
    "SchedulingError",
    "ThreadScheduling",
    "TimingStats",
]

log = logging.getLogger(__name__)

MAX_LOOP_RATE = 20_000.0
"""Highest loop rate a :class:`RealtimeClock` accepts, Hz."""


class LatencyHistogram:
    """Constant-memory histogram of durations in nanoseconds (1 µs bins).

    The bins are an :class:`array.array` (adding is a plain index increment, ~10x
    cheaper per cycle than a numpy element); percentiles go through numpy.
    """

    def __init__(self, max_us: int = 100_000) -> None:
        self._bins = array("q", bytes(8 * (max_us + 1)))
        self._max_us = max_us
        self.count = 0
        self.max_ns = 0

    def add(self, ns: int) -> None:
        """Record one duration (negative values count as 0)."""
        if ns < 0:
            ns = 0
        us = int(ns) // 1000
        self._bins[us if us < self._max_us else self._max_us] += 1
        self.count += 1
        if ns > self.max_ns:
            self.max_ns = int(ns)

    def percentile_us(self, q: float) -> float:
        """The ``q``-th percentile in µs (bin upper edge; exact max for the top bin)."""
        if self.count == 0:
            return 0.0
        target = q / 100.0 * self.count
        cum = np.cumsum(np.frombuffer(self._bins, dtype=np.int64))
        idx = int(np.searchsorted(cum, target, side="left"))
        if idx >= self._max_us:
            return self.max_ns / 1000.0
        return float(min(idx + 1, self.max_ns / 1000.0 if self.max_ns else idx + 1))

    def reset(self) -> None:
        self._bins = array("q", bytes(8 * (self._max_us + 1)))
        self.count = 0
        self.max_ns = 0


@dataclass(frozen=True)
class TimingStats:
    """Loop timing summary (µs)."""

    rate_hz: float
    cycles: int
    overruns: int
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_max_us: float
    compute_p50_us: float
    compute_p99_us: float
    compute_max_us: float

    def to_dict(self) -> dict[str, float | int]:
        """The ``loop`` object of ``guidectl run --json``."""
        return {
            "rate_hz": self.rate_hz,
            "cycles": self.cycles,
            "p50_us": self.lateness_p50_us,
            "p99_us": self.lateness_p99_us,
            "max_us": self.lateness_max_us,
            "overruns": self.overruns,
            "compute_p50_us": self.compute_p50_us,
            "compute_p99_us": self.compute_p99_us,
            "compute_max_us": self.compute_max_us,
        }


class RealtimeClock:
    """Absolute-deadline fixed-rate clock.

    Parameters
    ----------
    rate_hz : float
        Cycle rate (default 1 kHz).
    spin_us : float
        Spin (busy-wait) this long before each deadline instead of sleeping.
    rt_priority : int or None
        Run the loop's thread in ``SCHED_FIFO`` at this priority (1..99) from
        :meth:`start` to :meth:`finish`; :class:`SchedulingError` if the OS refuses.
        ``None`` (default): normal scheduling.
    cpu : int or None
        Pin the loop's thread to this CPU if permitted.
    freeze_gc : bool
        ``gc.freeze()`` at :meth:`start`, so start-up objects are never scanned again.
    min_sleep_us : float
        In ``SCHED_FIFO``: the least time each cycle sleeps in the kernel, even when the
        cycle is late (so the loop can never hold its core); default 100 µs.
    sched_fifo : int or None
        Former name of ``rt_priority`` (kept for callers that use it).
    receiver : callable, optional
        ``receiver(timeout_s)`` receives the rig's frames in the loop's own thread while
        the clock waits (a caller-driven link's :meth:`~guidectl.link.base.RigLink.pump`),
        instead of sleeping; it must block for up to ``timeout_s`` when nothing arrives.
    """

    def __init__(
        self,
        rate_hz: float = 1000.0,
        spin_us: float = 150.0,
        rt_priority: int | None = None,
        cpu: int | None = None,
        freeze_gc: bool = True,
        min_sleep_us: float = 100.0,
        sched_fifo: int | None = None,
        receiver: Callable[[float], object] | None = None,
    ) -> None:
        if not (rate_hz > 0 and rate_hz <= MAX_LOOP_RATE):
            raise ConfigError(f"loop rate must lie in (0, {MAX_LOOP_RATE:g}] Hz (got {rate_hz!r})")
        self.rate_hz = float(rate_hz)
        self.period_ns = round(1e9 / rate_hz)
        self.spin_ns = int(spin_us * 1000)
        priority = rt_priority if rt_priority is not None else sched_fifo
        self.rt = None if priority is None else ThreadScheduling(priority)
        self.min_sleep_ns = min(int(min_sleep_us * 1000), self.period_ns // 2)
        self.cpu = cpu
        self.freeze_gc = freeze_gc
        self.receiver = receiver
        self.lateness = LatencyHistogram()
        self.compute = LatencyHistogram()
        self.overruns = 0
        self.loop_rx_waits = 0
        """Waits spent receiving the link's frames in the loop's thread."""
        self._t0 = 0
        self._k = 0
        self._cycle_start = 0

    @property
    def sched_fifo(self) -> int | None:
        """The ``SCHED_FIFO`` priority asked for (``None``: normal scheduling)."""
        return None if self.rt is None else self.rt.priority

    def start(self) -> None:
        """Apply the scheduling options and set cycle 0 to now."""
        if self.cpu is not None:
            try:
                os.sched_setaffinity(0, {self.cpu})
            except (OSError, AttributeError) as exc:
                log.warning("cannot pin to CPU %s: %s", self.cpu, exc)
        if self.rt is not None:
            self.rt.enter()
        if self.freeze_gc:
            gc.collect()
            gc.freeze()
        self._t0 = time.perf_counter_ns()
        self._k = 0
        self._cycle_start = self._t0

    def finish(self) -> None:
        """The run is over: the loop's thread goes back to its normal scheduling, and the
        objects frozen at :meth:`start` back to the collector (a process may run on)."""
        if self.rt is not None:
            self.rt.leave()
        if self.freeze_gc:
            gc.unfreeze()

    @property
    def cycle(self) -> int:
        """Index of the current cycle."""
        return self._k

    def now_s(self) -> float:
        """Seconds since :meth:`start`."""
        return (time.perf_counter_ns() - self._t0) * 1e-9

    def wait(self) -> int:
        """Close the current cycle and wait for the next deadline; returns lateness (ns)."""
        end_of_work = time.perf_counter_ns()
        self.compute.add(end_of_work - self._cycle_start)
        self._k += 1
        period = self.period_ns
        deadline = self._t0 + self._k * period
        if end_of_work > deadline:  # late already: skip the missed deadlines
            missed = (end_of_work - deadline) // period
            if missed > 0:
                self.overruns += 1
                self._k += int(missed)
                deadline = self._t0 + self._k * period
        wake = deadline - self.spin_ns
        if self.rt is not None:  # a SCHED_FIFO thread must block every cycle
            wake = max(wake, time.perf_counter_ns() + self.min_sleep_ns)
        self._sleep_until(wake)
        now = time.perf_counter_ns()
        while now < deadline:
            now = time.perf_counter_ns()
        late = now - deadline
        if late > period:
            self.overruns += 1
        self.lateness.add(late)
        self._cycle_start = now
        return late

    def _sleep_until(self, wake_ns: int) -> None:
        """Block until ``wake_ns`` (perf_counter_ns), receiving frames if a receiver is
        set (it may return early: then it is called again for what is left)."""
        receiver = self.receiver
        left = wake_ns - time.perf_counter_ns()
        while left > 0:
            if receiver is None:
                time.sleep(left * 1e-9)
                return
            self.loop_rx_waits += 1
            receiver(left * 1e-9)
            left = wake_ns - time.perf_counter_ns()

    def settle(self) -> None:
        """Real time passes by itself: nothing to do after the last command."""

    def summary(self) -> dict[str, object]:
        """The ``loop`` object of the run summary."""
        return {
            "clock": "realtime",
            **self.stats().to_dict(),
            "rt_priority": self.sched_fifo,
            "receive": "loop thread" if self.loop_rx_waits else "receive thread",
        }

    def stats(self) -> TimingStats:
        """Summary so far."""
        return TimingStats(
            rate_hz=self.rate_hz,
            cycles=self.lateness.count,
            overruns=self.overruns,
            lateness_p50_us=self.lateness.percentile_us(50),
            lateness_p99_us=self.lateness.percentile_us(99),
            lateness_max_us=self.lateness.max_ns / 1000.0,
            compute_p50_us=self.compute.percentile_us(50),
            compute_p99_us=self.compute.percentile_us(99),
            compute_max_us=self.compute.max_ns / 1000.0,
        )
