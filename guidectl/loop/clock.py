"""Clocks of the guide loop: absolute-deadline real time, or the virtual rig's lockstep.

:class:`LockstepClock` is the controller's side of ``SimControl advance``: each
:meth:`~LockstepClock.step` asks the virtual rig to advance N microseconds and waits
for the ``SimStatus`` whose ``StepAck`` echoes the request's counter, after which the
rig's frames for that instant have arrived (they precede the SimStatus on the link).
"""

from __future__ import annotations

import logging
import time

from guidectl.errors import LinkTimeoutError
from guidectl.link.base import RigLink
from guidectl.protocol.messages import SimControl

__all__ = ["LockstepClock"]

log = logging.getLogger(__name__)


class LockstepClock:
    """Drive a virtual rig in lockstep.

    Parameters
    ----------
    link : RigLink
        An open link to a rig started with ``--lockstep``.
    cycle_us : int
        Default advance per :meth:`step`, microseconds.
    timeout : float
        Seconds to wait for each acknowledgement.
    first_timeout : float
        Seconds to wait for the first acknowledgement (connection set-up).
    """

    def __init__(
        self, link: RigLink, cycle_us: int = 1000, timeout: float = 0.5, first_timeout: float = 3.0
    ) -> None:
        self.link = link
        self.cycle_us = int(cycle_us)
        self.timeout = float(timeout)
        self.first_timeout = float(first_timeout)
        self._counter = 0
        self.sim_time_us = 0
        self.steps = 0

    def step(self, advance_us: int | None = None) -> int:
        """Advance the rig and wait until it has; returns the rig's sim time in µs.

        Raises
        ------
        LinkTimeoutError
            If no acknowledgement arrives within :attr:`timeout`.
        """
        n = self.cycle_us if advance_us is None else int(advance_us)
        self._counter = (self._counter + 1) % 256
        counter = self._counter
        since = time.monotonic()
        self.link.send("SimControl", SimControl.advance(n, counter))
        try:
            latest = self.link.wait_for(
                "SimStatus",
                self.timeout if self.steps else max(self.timeout, self.first_timeout),
                lambda s: int(s["StepAck"]) == counter,
                since=since,
            )
        except LinkTimeoutError:
            log.warning("lockstep: no acknowledgement of step %d", counter)
            raise
        self.sim_time_us = int(latest.signals["SimTimeUs"])
        self.steps += 1
        return self.sim_time_us

    @property
    def sim_time(self) -> float:
        """The rig's sim time at the last acknowledged step, s."""
        return self.sim_time_us * 1e-6
