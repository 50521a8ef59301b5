"""Fixed-rate timing for the guide loop: absolute deadlines, sleep-then-spin, statistics.

The loop never sleeps a relative ``period``: cycle ``k`` is due at
``t0 + k * period`` on :func:`time.perf_counter_ns`, so that lateness does not
accumulate. The clock sleeps until ``spin`` before the deadline, then spins. A
cycle that starts more than one period late is an *overrun*; the missed deadlines
are skipped (never bunched up).

Timing statistics are kept in constant memory (1 µs histogram bins up to 100 ms,
plus the exact maximum), so a long soak does not grow the process.
"""

from __future__ import annotations

import gc
import logging
import os
import time
from dataclasses import dataclass

import numpy as np

from guidectl.errors import ConfigError

__all__ = ["MAX_LOOP_RATE", "LatencyHistogram", "RealtimeClock", "TimingStats"]

log = logging.getLogger(__name__)

MAX_LOOP_RATE = 20_000.0
"""Highest loop rate a :class:`RealtimeClock` accepts, Hz."""


class LatencyHistogram:
    """Constant-memory histogram of durations in nanoseconds (1 µs bins)."""

    def __init__(self, max_us: int = 100_000) -> None:
        self._bins = np.zeros(max_us + 1, dtype=np.int64)
        self._max_us = max_us
        self.count = 0
        self.max_ns = 0

    def add(self, ns: int) -> None:
        """Record one duration (negative values count as 0)."""
        ns = max(0, int(ns))
        us = ns // 1000
        self._bins[us if us < self._max_us else self._max_us] += 1
        self.count += 1
        if ns > self.max_ns:
            self.max_ns = ns

    def percentile_us(self, q: float) -> float:
        """The ``q``-th percentile in µs (bin upper edge; exact max for the top bin)."""
        if self.count == 0:
            return 0.0
        target = q / 100.0 * self.count
        cum = np.cumsum(self._bins)
        idx = int(np.searchsorted(cum, target, side="left"))
        if idx >= self._max_us:
            return self.max_ns / 1000.0
        return float(min(idx + 1, self.max_ns / 1000.0 if self.max_ns else idx + 1))

    def reset(self) -> None:
        self._bins[:] = 0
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
    sched_fifo : int or None
        Try ``SCHED_FIFO`` at this priority (needs privileges; a failure is logged).
    cpu : int or None
        Pin the process to this CPU if permitted.
    freeze_gc : bool
        ``gc.freeze()`` at :meth:`start`, so start-up objects are never scanned again.
    """

    def __init__(
        self,
        rate_hz: float = 1000.0,
        spin_us: float = 150.0,
        sched_fifo: int | None = None,
        cpu: int | None = None,
        freeze_gc: bool = True,
    ) -> None:
        if not (rate_hz > 0 and rate_hz <= MAX_LOOP_RATE):
            raise ConfigError(f"loop rate must lie in (0, {MAX_LOOP_RATE:g}] Hz (got {rate_hz!r})")
        self.rate_hz = float(rate_hz)
        self.period_ns = round(1e9 / rate_hz)
        self.spin_ns = int(spin_us * 1000)
        self.sched_fifo = sched_fifo
        self.cpu = cpu
        self.freeze_gc = freeze_gc
        self.lateness = LatencyHistogram()
        self.compute = LatencyHistogram()
        self.overruns = 0
        self._t0 = 0
        self._k = 0
        self._cycle_start = 0

    def start(self) -> None:
        """Apply the scheduling options and set cycle 0 to now."""
        if self.cpu is not None:
            try:
                os.sched_setaffinity(0, {self.cpu})
            except (OSError, AttributeError) as exc:
                log.warning("cannot pin to CPU %s: %s", self.cpu, exc)
        if self.sched_fifo is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.sched_fifo))
                log.info("SCHED_FIFO priority %d", self.sched_fifo)
            except (OSError, AttributeError) as exc:
                log.warning("SCHED_FIFO not permitted (%s); running SCHED_OTHER", exc)
        if self.freeze_gc:
            gc.collect()
            gc.freeze()
        self._t0 = time.perf_counter_ns()
        self._k = 0
        self._cycle_start = self._t0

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
        deadline = self._t0 + self._k * self.period_ns
        if end_of_work > deadline:  # late already: skip the missed deadlines
            missed = (end_of_work - deadline) // self.period_ns
            if missed > 0:
                self.overruns += 1
                self._k += int(missed)
                deadline = self._t0 + self._k * self.period_ns
        sleep_ns = deadline - self.spin_ns - time.perf_counter_ns()
        if sleep_ns > 0:
            time.sleep(sleep_ns * 1e-9)
        now = time.perf_counter_ns()
        while now < deadline:
            now = time.perf_counter_ns()
        late = now - deadline
        if late > self.period_ns:
            self.overruns += 1
        self.lateness.add(late)
        self._cycle_start = now
        return late

    def settle(self) -> None:
        """Real time passes by itself: nothing to do after the last command."""

    def summary(self) -> dict[str, object]:
        """The ``loop`` object of the run summary."""
        return {"clock": "realtime", **self.stats().to_dict()}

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
