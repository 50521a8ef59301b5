"""The loop as the web server's process sees it: what the loop's process has sent.

:class:`LoopView` keeps the last ``history_s`` of samples, the events and the settings
the loop's process sends (:mod:`guidectl.console.channel`), read by one thread
(:meth:`LoopView.pump`); the HTTP handlers read it and forward the operator's changes
(:meth:`LoopView.submit`), each answered when the loop's process replies.
"""

from __future__ import annotations

import concurrent.futures
import itertools
import json
import logging
import threading
from collections import deque
from collections.abc import Mapping
from typing import Any

from guidectl.console.channel import Inlet, Outlet, clean
from guidectl.console.rules import MODES, BadValueError, Command, ConsoleRules
from guidectl.errors import GuidectlError

__all__ = ["LoopEndedError", "LoopView", "RefusedError"]

log = logging.getLogger(__name__)

EVENTS_KEPT = 500
"""Most loop events the view keeps (the oldest go)."""


class LoopEndedError(GuidectlError):
    """The guide loop has ended (or cannot be reached): the change was not applied."""


class RefusedError(GuidectlError):
    """The loop's process did not apply a change (the API's 503)."""


class LoopView:
    """The running loop, from the messages of its process.

    Parameters
    ----------
    rules : ConsoleRules
        Checks every change before it is forwarded.
    to_loop : Outlet
        Where changes go (never waits: a full pipe refuses the change).
    design : mapping
        Per controller name, its design's margins and compensator (shown on the page).
    info : mapping
        Rig and link description.
    sample_hz : float
        Live-sample rate.
    history_s : float
        Seconds of samples kept (the page's longest trace window).
    controller : str
        The controller in charge at the start.
    recording : bool or None
        Whether the cycle log records at the start (``None``: no cycle log).
    cycle_log : str or None
        The cycle log's path.
    guide_point_mm : float
        The guide point at the start, mm.
    """

    def __init__(
        self,
        rules: ConsoleRules,
        to_loop: Outlet,
        design: Mapping[str, Any],
        info: Mapping[str, Any],
        sample_hz: float,
        history_s: float = 60.0,
        controller: str = "",
        recording: bool | None = None,
        cycle_log: str | None = None,
        guide_point_mm: float = 0.0,
    ) -> None:
        self.rules = rules
        self.to_loop = to_loop
        self.design = dict(design)
        self.info = dict(info)
        self.sample_hz = float(sample_hz)
        self.samples: deque[dict[str, Any]] = deque(maxlen=round(history_s * sample_hz) + 1)
        self._encoded: deque[tuple[int, str]] = deque(maxlen=self.samples.maxlen)
        """``(seq, JSON text)`` of each sample, encoded once as it arrives (in the reader's
        thread): a stream's event joins these, the server's event loop encodes nothing."""
        self.events: deque[dict[str, Any]] = deque(maxlen=EVENTS_KEPT)
        self.latest: dict[str, Any] | None = None
        self.running = False
        self.finished = False
        self.controller = controller
        self.recording = recording
        self.cycle_log = cycle_log
        self._guide_point_mm = float(guide_point_mm)
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._waiting: dict[int, concurrent.futures.Future[None]] = {}

    # -- the reader thread -------------------------------------------------------------
    def pump(self, inlet: Inlet) -> None:
        """Read the loop's messages until its process closes the pipe (blocking)."""
        while not inlet.eof:
            for msg in inlet.read():
                self.feed(msg)
        self.ended()

    def feed(self, msg: Mapping[str, Any]) -> None:
        """Take one message of the loop's process."""
        kind = msg.get("k")
        if kind == "s":
            text = json.dumps(clean(msg["s"]))
            with self._lock:
                self.samples.append(msg["s"])
                self._encoded.append((int(msg["s"].get("seq", 0)), text))
                self.latest = msg["s"]
        elif kind == "e":
            self.events.append(msg["e"])
        elif kind == "m":
            self.running = bool(msg.get("running"))
            self.controller = str(msg.get("controller", self.controller))
            self.recording = msg.get("recording")
        elif kind == "r":
            self._reply(msg)
        elif kind == "end":
            self.ended()

    def _reply(self, msg: Mapping[str, Any]) -> None:
        with self._lock:
            fut = self._waiting.pop(msg.get("id", -1), None)
        if fut is None or fut.done():
            return  # its request has been answered already (timed out)
        if msg.get("ok"):
            fut.set_result(None)
        elif msg.get("status") == 422:
            fut.set_exception(BadValueError(str(msg.get("error"))))
        else:
            fut.set_exception(RefusedError(str(msg.get("error"))))

    def ended(self) -> None:
        """The loop has ended: waiting changes fail."""
        self.running = False
        self.finished = True
        with self._lock:
            waiting, self._waiting = self._waiting, {}
        for fut in waiting.values():
            if not fut.done():
                fut.set_exception(LoopEndedError("the guide loop has ended"))

    # -- the server's handlers ---------------------------------------------------------
    def submit(self, command: Command, value: Any) -> concurrent.futures.Future[None]:
        """Check a change and forward it to the loop; the future ends when the loop
        has applied it (or with the reason it did not).

        Raises
        ------
        BadValueError
            For a bad value (nothing is forwarded).
        """
        self.rules.validate(command, value)
        fut: concurrent.futures.Future[None] = concurrent.futures.Future()
        if self.finished:
            fut.set_exception(LoopEndedError("the guide loop has ended"))
            return fut
        cmd_id = next(self._ids)
        with self._lock:
            self._waiting[cmd_id] = fut
        if not self.to_loop.offer({"k": "c", "id": cmd_id, "c": str(command), "v": value}):
            with self._lock:
                self._waiting.pop(cmd_id, None)
            fut.set_exception(RefusedError("the loop's process is not taking changes"))
        return fut

    def guide_point_mm(self) -> float:
        """The guide point, mm (the latest sample's, else the one at the start)."""
        latest = self.latest
        if latest is not None and latest.get("guide_point_mm") is not None:
            return float(latest["guide_point_mm"])
        return self._guide_point_mm

    def history(self, since: int = 0) -> list[dict[str, Any]]:
        """Samples with ``seq > since``, oldest first."""
        with self._lock:
            latest = self.latest
            if latest is None or latest["seq"] <= since:
                return []
            items = list(self.samples)
        n = len(items)
        while n > 0 and items[n - 1]["seq"] > since:  # from the end: usually a few new
            n -= 1
        return items[n:]

    def history_json(self, since: int = 0, limit: int | None = None) -> tuple[int, str] | None:
        """The samples with ``seq > since`` as one JSON array text, and the last one's seq;
        ``None`` if there is none. ``limit``: at most the newest ``limit`` of them."""
        with self._lock:
            if not self._encoded or self._encoded[-1][0] <= since:
                return None
            items = list(self._encoded)
        n = len(items)
        while n > 0 and items[n - 1][0] > since:
            n -= 1
        new = items[n:] if limit is None else items[max(n, len(items) - max(1, limit)) :]
        return new[-1][0], "[" + ",".join(t for _, t in new) + "]"

    def state(self) -> dict[str, Any]:
        """The latest sample plus settings, limits, faults and the design (JSON-able)."""
        latest = self.latest
        out: dict[str, Any] = dict(latest) if latest is not None else {"seq": 0}
        out.update(
            running=self.running,
            finished=self.finished,
            controller=self.controller,
            controllers=list(self.rules.controllers),
            modes=list(MODES),
            design=self.design.get(self.controller, {}),
            ranges=dict(self.rules.ranges),
            recording=self.recording,
            cycle_log=self.cycle_log,
            events=list(self.events),
            sample_hz=self.sample_hz,
            rig=self.info,
        )
        return out
