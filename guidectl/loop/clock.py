"""The loop's clocks: one :class:`Clock` protocol, real time or the virtual rig's lockstep.

* :class:`~guidectl.loop.timing.RealtimeClock` -- absolute deadlines on the monotonic
  clock (sleep, then spin);
* :class:`LockstepClock` -- the virtual rig's time: each :meth:`~LockstepClock.wait`
  asks the rig to advance one cycle and waits for its acknowledgement, through the one
  :class:`LockstepStepper` that the hil runner uses too.

The rig's ``SimControl advance`` is answered by a ``SimStatus`` whose ``StepAck``
echoes the request's rolling counter (stamped by the link); the rig's frames for that
instant precede the acknowledgement on the link.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from enum import StrEnum
from typing import Any, Protocol, runtime_checkable

from guidectl.errors import LinkTimeoutError
from guidectl.link.base import Latest, Received, RigLink
from guidectl.loop.timing import LatencyHistogram, RealtimeClock, ThreadScheduling
from guidectl.protocol.messages import SimControl

__all__ = [
    "RIG_CYCLE_US",
    "Clock",
    "ClockKind",
    "LockstepClock",
    "LockstepStepper",
    "RealtimeClock",
    "SampleTriggeredClock",
    "Stepper",
]

log = logging.getLogger(__name__)


class ClockKind(StrEnum):
    """Which clock drives the loop (and the hil runner)."""

    REALTIME = "realtime"
    LOCKSTEP = "lockstep"


RIG_CYCLE_US = 1000
"""The rig's cycle, µs: the period of its 1 ms messages in rig.dbc (checked by a test)."""


@runtime_checkable
class Clock(Protocol):
    """What the guide loop needs from a clock."""

    rate_hz: float

    def start(self) -> None:
        """Cycle 0 starts now."""
        ...

    def now_s(self) -> float:
        """Loop time, s."""
        ...

    def wait(self) -> int:
        """End the cycle and wait for the next one; its lateness, ns. A lockstep clock
        raises :class:`~guidectl.errors.LinkError` when the rig does not answer."""
        ...

    def settle(self) -> None:
        """After the last command: let the rig act on it (lockstep: one more step)."""
        ...

    def summary(self) -> dict[str, Any]:
        """The ``loop`` object of the run summary."""
        ...


# A clock may also have ``finish()``: called once when the run ends, after the last
# command (the real-time clocks restore the loop thread's scheduling there). Optional,
# so that clocks written before it still satisfy :class:`Clock`.


class Stepper(Protocol):
    """One lockstep step of a virtual rig: :class:`LockstepStepper` over a link, or an
    in-process rig's own (``firmware_sim.inproc.InprocStepper``)."""

    link: RigLink
    steps: int
    sim_time_us: int
    timeout: float

    def step(self, advance_us: int, on_message: Callable[[Received], None] | None = None) -> int:
        """Advance ``advance_us`` µs and wait until the rig has; its sim time, µs."""
        ...

    @property
    def sim_time(self) -> float:
        """Sim time at the last step, s."""
        ...


class LockstepStepper:
    """``SimControl advance`` and its acknowledgement: the one lockstep step.

    Parameters
    ----------
    link : RigLink
        A link to a rig in lockstep.
    timeout, first_timeout : float
        Seconds to wait for each acknowledgement, and for the first one (set-up).
    """

    def __init__(self, link: RigLink, timeout: float = 1.0, first_timeout: float = 3.0) -> None:
        self.link = link
        self.timeout = float(timeout)
        self.first_timeout = float(first_timeout)
        self.sim_time_us = 0
        self.steps = 0

    def step(self, advance_us: int, on_message: Callable[[Received], None] | None = None) -> int:
        """Advance the rig ``advance_us`` µs and wait until it has; the rig's sim time, µs.

        With ``on_message`` every message received until the acknowledgement is handed
        to it in order (the hil runner's sampler); without, only the acknowledgement is
        waited for (the loop reads the newest values through its port).

        Raises
        ------
        LinkTimeoutError
            If no acknowledgement arrives in time.
        """
        timeout = self.timeout if self.steps else max(self.timeout, self.first_timeout)
        since = time.monotonic()
        counter = self.link.send_numbered("SimControl", SimControl.advance(int(advance_us), 0))
        if on_message is None:
            try:
                ack = self.link.wait_for(
                    "SimStatus", timeout, lambda s: int(s["StepAck"]) == counter, since=since
                )
            except LinkTimeoutError:
                log.warning("lockstep: no acknowledgement of step %d", counter)
                raise
            self.sim_time_us = int(ack.signals["SimTimeUs"])
        else:
            self.sim_time_us = self._consume(counter, timeout, on_message)
        self.steps += 1
        return self.sim_time_us

    def _consume(self, counter: int, timeout: float, on_message: Callable[[Received], None]) -> int:
        deadline = time.monotonic() + timeout
        recv = self.link.recv
        while True:
            r = recv(timeout=max(0.0, deadline - time.monotonic()))
            if r is None:
                raise LinkTimeoutError(
                    f"the rig did not acknowledge a lockstep advance within {timeout:g} s"
                )
            if r.name == "SimStatus":
                if int(r.signals["StepAck"]) == counter:
                    return int(r.signals["SimTimeUs"])
            else:
                on_message(r)

    @property
    def sim_time(self) -> float:
        """The rig's sim time at the last acknowledged step, s."""
        return self.sim_time_us * 1e-6


class LockstepClock:
    """The loop's clock in lockstep with a virtual rig.

    Parameters
    ----------
    stepper : Stepper or RigLink
        The stepper (a link is wrapped in a :class:`LockstepStepper`).
    cycle_us : int
        Advance per cycle, µs.
    timeout, first_timeout : float
        See :class:`LockstepStepper` (used when a link is given).
    """

    def __init__(
        self,
        stepper: Stepper | RigLink,
        cycle_us: int = RIG_CYCLE_US,
        timeout: float = 1.0,
        first_timeout: float = 3.0,
    ) -> None:
        if isinstance(stepper, RigLink):
            stepper = LockstepStepper(stepper, timeout, first_timeout)
        self.stepper: Stepper = stepper
        self.cycle_us = int(cycle_us)
        self.rate_hz = 1e6 / self.cycle_us
        self.compute = LatencyHistogram()
        self._k = 0
        self._wall0 = 0.0
        self._cycle_start = 0

    @property
    def link(self) -> RigLink:
        return self.stepper.link

    @link.setter
    def link(self, link: RigLink) -> None:
        self.stepper.link = link

    def start(self) -> None:
        self._k = 0
        self._wall0 = time.perf_counter()
        self._cycle_start = time.perf_counter_ns()

    def now_s(self) -> float:
        return self._k * self.cycle_us * 1e-6

    def wait(self) -> int:
        self.compute.add(time.perf_counter_ns() - self._cycle_start)
        self._k += 1
        self.step()
        self._cycle_start = time.perf_counter_ns()
        return 0

    def step(self, advance_us: int | None = None) -> int:
        """Advance the rig one cycle (or ``advance_us``); its sim time, µs."""
        return self.stepper.step(self.cycle_us if advance_us is None else int(advance_us))

    def settle(self) -> None:
        self.stepper.step(self.cycle_us)

    @property
    def steps(self) -> int:
        return self.stepper.steps

    @property
    def sim_time(self) -> float:
        return self.stepper.sim_time

    def summary(self) -> dict[str, Any]:
        wall = time.perf_counter() - self._wall0 if self._wall0 else 0.0
        sim = self._k * self.cycle_us * 1e-6
        return {
            "clock": "lockstep",
            "rate_hz": self.rate_hz,
            "cycles": self._k,
            "p50_us": 0.0,
            "p99_us": 0.0,
            "max_us": 0.0,
            "overruns": 0,
            "compute_p50_us": self.compute.percentile_us(50),
            "compute_p99_us": self.compute.percentile_us(99),
            "wall_s": wall,
            "realtime_factor": sim / wall if wall > 0 else 0.0,
        }


class SampleTriggeredClock:
    """Run each cycle on the arrival of the guiding head's frame (as a SYNC-driven
    CANopen loop runs on its SYNC): the command follows the sample by the cycle's
    compute time only, instead of up to a period on a free-running clock.

    On a caller-driven link (``receive="caller"``) the loop's own thread receives
    (:meth:`~guidectl.link.base.RigLink.pump`) until the head's frame is in, and the cycle
    starts in that thread at once; otherwise it waits for the receive thread's hand-over.

    Parameters
    ----------
    link : RigLink
        The link the guiding head's frames arrive on.
    message : str
        The guiding head's message (e.g. ``EdgeSensor3``).
    rate_hz : float
        The head's nominal rate; a frame missing for ``3 / rate_hz`` lets the cycle run
        anyway (the loop's monitors then see the head stale). Cycles never start closer
        than half a nominal period apart (a flood of frames cannot make the loop race).
    rt_priority : int or None
        ``SCHED_FIFO`` for the loop's thread during the run (see
        :class:`~guidectl.loop.timing.ThreadScheduling`); ``None``: normal scheduling.
    """

    def __init__(
        self,
        link: RigLink,
        message: str,
        rate_hz: float = 1000.0,
        rt_priority: int | None = None,
    ) -> None:
        self.link = link
        self.message = message
        self.rate_hz = float(rate_hz)
        self.timeout = 3.0 / self.rate_hz
        self.min_interval = 0.5 / self.rate_hz
        self.rt = None if rt_priority is None else ThreadScheduling(rt_priority)
        self.lateness = LatencyHistogram()
        self.compute = LatencyHistogram()
        self.missed = 0
        self.loop_rx_cycles = 0
        """Cycles whose frame the loop's own thread received (a caller-driven link)."""
        self._t0 = 0.0
        self._last_rx = 0.0
        self._cycle_start = 0
        self._k = 0

    def start(self) -> None:
        if self.rt is not None:
            self.rt.enter()
        self._t0 = time.monotonic()
        self._last_rx = self._t0
        self._cycle_start = time.perf_counter_ns()
        self._k = 0

    def finish(self) -> None:
        """The run is over: normal scheduling again."""
        if self.rt is not None:
            self.rt.leave()

    def now_s(self) -> float:
        return time.monotonic() - self._t0

    def wait(self) -> int:
        """Wait for the next frame of the guiding head; lateness = wake-up minus its
        arrival, ns (0 when it timed out: counted in :attr:`missed`)."""
        self.compute.add(time.perf_counter_ns() - self._cycle_start)
        self._k += 1
        early = self.min_interval - (time.perf_counter_ns() - self._cycle_start) * 1e-9
        if early > 0:
            time.sleep(early)
        got = self._next_frame()
        if got is None:
            self.missed += 1
            self._last_rx = time.monotonic()
            self._cycle_start = time.perf_counter_ns()
            return 0
        self._last_rx = got.t_rx
        late = max(0, int((time.monotonic() - got.t_rx) * 1e9))
        self.lateness.add(late)
        self._cycle_start = time.perf_counter_ns()
        return late

    def _next_frame(self) -> Latest | None:
        link = self.link
        if link.caller_driven:
            self.loop_rx_cycles += 1
            return link.pump(self.timeout, until=self.message)
        try:
            return link.wait_for(self.message, self.timeout, since=self._last_rx + 1e-9)
        except LinkTimeoutError:
            return None

    def settle(self) -> None:
        """Real time passes by itself."""

    def summary(self) -> dict[str, Any]:
        return {
            "clock": "sample-triggered",
            "trigger": self.message,
            "rate_hz": self.rate_hz,
            "cycles": self._k,
            "p50_us": self.lateness.percentile_us(50),
            "p99_us": self.lateness.percentile_us(99),
            "max_us": self.lateness.max_ns / 1000.0,
            "overruns": self.missed,
            "compute_p50_us": self.compute.percentile_us(50),
            "compute_p99_us": self.compute.percentile_us(99),
            "compute_max_us": self.compute.max_ns / 1000.0,
            "rt_priority": None if self.rt is None else self.rt.priority,
            "receive": "loop thread" if self.loop_rx_cycles else "receive thread",
        }
