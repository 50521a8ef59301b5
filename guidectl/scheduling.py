"""Real-time scheduling of one thread: ``SCHED_FIFO`` entered and left by the thread itself.

The guide loop's thread (:class:`~guidectl.loop.timing.RealtimeClock`,
``guidectl run --rt-priority N``) and, one step below it, the rig link's own worker
threads (:meth:`RigLink.set_worker_priority <guidectl.link.base.RigLink.set_worker_priority>`:
transmit and receive) each put themselves in ``SCHED_FIFO`` with a
:class:`ThreadScheduling` and give their normal policy back with it. Lower than the
link: it imports nothing of guidectl but the errors.
"""

from __future__ import annotations

import logging
import os
import threading

from guidectl.errors import ConfigError, SchedulingError

__all__ = ["ThreadScheduling"]

log = logging.getLogger(__name__)


class ThreadScheduling:
    """``SCHED_FIFO`` for the calling thread, and back (Linux: pid 0 is the thread).

    Parameters
    ----------
    priority : int
        ``SCHED_FIFO`` priority, 1..99 (a lab gives the control loop e.g. 80, above the
        kernel's IRQ threads at 50 and below the watchdog at 99).
    what : str
        The thread, as messages name it.
    """

    def __init__(self, priority: int, what: str = "the loop thread") -> None:
        if isinstance(priority, bool) or not isinstance(priority, int):
            raise ConfigError(f"real-time priority must be an int 1..99 (got {priority!r})")
        lo = os.sched_get_priority_min(os.SCHED_FIFO) if hasattr(os, "SCHED_FIFO") else 1
        hi = os.sched_get_priority_max(os.SCHED_FIFO) if hasattr(os, "SCHED_FIFO") else 99
        if not lo <= priority <= hi:
            raise ConfigError(f"real-time priority must lie in {lo}..{hi} (got {priority})")
        self.priority = priority
        self.what = what
        self._saved: tuple[int, int, int] | None = None  # (thread ident, policy, priority)

    @property
    def active(self) -> bool:
        return self._saved is not None

    def enter(self) -> None:
        """Put the calling thread in ``SCHED_FIFO``; :class:`SchedulingError` if refused."""
        if not hasattr(os, "sched_setscheduler") or not hasattr(os, "SCHED_FIFO"):
            raise SchedulingError("SCHED_FIFO is not available on this OS")
        policy = os.sched_getscheduler(0)
        prio = os.sched_getparam(0).sched_priority
        flags = getattr(os, "SCHED_RESET_ON_FORK", 0)  # threads it starts stay normal
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO | flags, os.sched_param(self.priority))
        except OSError as exc:
            raise SchedulingError(
                f"the OS refused SCHED_FIFO priority {self.priority} for {self.what} "
                f"({exc.strerror or exc}); it needs root, CAP_SYS_NICE or an rtprio limit "
                "(ulimit -r), and a cgroup with real-time budget"
            ) from exc
        self._saved = (threading.get_ident(), policy & ~flags, prio)
        log.info("%s in SCHED_FIFO at priority %d", self.what, self.priority)

    def leave(self) -> None:
        """Restore the policy :meth:`enter` replaced (only from the same thread)."""
        saved = self._saved
        if saved is None:
            return
        ident, policy, prio = saved
        if ident != threading.get_ident():
            return  # only the loop's own thread can give its priority back
        self._saved = None
        try:
            os.sched_setscheduler(0, policy, os.sched_param(prio))
        except OSError as exc:  # lowering one's own priority is always allowed
            log.warning("could not restore the scheduling of %s: %s", self.what, exc)
