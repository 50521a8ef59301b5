"""The rig port over a :class:`~guidectl.link.base.RigLink`.

:class:`LinkPort` implements :class:`guidectl.loop.port.RigPort` for any link kind:

* **every received frame is checked** on the link's receive side (a
  :meth:`~guidectl.link.base.RigLink.add_listener` hook), not the latest frame per
  cycle: a repeated rolling counter (the same frame again) and a value that jumps
  further than physics allows since the last accepted measurement are refused and counted
  (:attr:`LinkPort.rejected`; a fault or no-web frame and the reading after it are never a
  jump: they carry, or follow, no position); after 5 refusals in a row the sender is believed (a
  genuine jump, e.g. a rig restart). A loop that is itself late therefore never refuses a
  valid newer sample -- it just finds the newest accepted one;
* the ``CtrlHeartbeat`` is produced here, at its DBC cycle time, with the link stamping
  its rolling counter like every other message's (:meth:`RigLink.send`);
* ``RigHeartbeat`` and the virtual rig's ``SimTruth`` are read into the snapshot;
* reconnecting after a lost link happens in a background thread with back-off.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any

from guidectl.errors import GuidectlError
from guidectl.link.base import RigLink
from guidectl.port import HEADS, NEVER, HeadInput, RigCommand, RigInputs, SliderInput
from guidectl.protocol.codec import SignalValue
from guidectl.protocol.messages import (
    EDGE_SENSOR_MESSAGES,
    ActuatorCommand,
    EdgeStatus,
    Heartbeat,
    NodeState,
    SliderStatus,
)

__all__ = ["LinkPort", "Plausibility"]

log = logging.getLogger(__name__)

UM = 1e-6
MM = 1e-3
RESYNC_AFTER = 5
"""Refusals in a row after which a sender's new value is believed."""
_NOT_MEASURING = frozenset({str(EdgeStatus.NO_WEB), str(EdgeStatus.FAULT), str(SliderStatus.FAULT)})
"""Statuses whose frame carries no measured value (never compared for a jump)."""

_EDGE_STATUS = {str(m): m for m in EdgeStatus}
_SLIDER_STATUS = {str(m): m for m in SliderStatus}
"""Decoded choice name -> enum member (a dict lookup; calling the enum costs ~1 µs)."""


class Plausibility:
    """Largest physically possible change of a sampled value per rig frame.

    Parameters
    ----------
    edge_jump : float
        Web position, m per frame (the guide's steering reach per cycle plus noise).
    slider_jump : float
        Slider stroke, m per frame (the servo's rate plus margin).
    max_speed, tension_range : float, (float, float)
        Plausible WebState: 0 <= speed <= max_speed (m/s; 0 = the web stands still),
        tension within the range (N).
    edge_range : float
        Largest |position| a head can report, m: half its proportional band (where it
        saturates) plus noise and mounting offset. A reading beyond it is never believed.
    stroke_range : float
        Largest |stroke| the slider can report, m: the travel plus a margin.
    """

    def __init__(
        self,
        edge_jump: float,
        slider_jump: float,
        max_speed: float,
        tension_range: tuple[float, float],
        edge_range: float = float("inf"),
        stroke_range: float = float("inf"),
    ) -> None:
        self.edge_jump = edge_jump
        self.slider_jump = slider_jump
        self.max_speed = max_speed
        self.tension_range = tension_range
        self.edge_range = edge_range
        self.stroke_range = stroke_range

    @classmethod
    def for_profile(cls, profile: Any, frame_s: float) -> Plausibility:
        """Limits for a :class:`~guidectl.rig.profile.RigProfile` and rig frame period."""
        guide = profile.guide()
        max_angle = float(guide.roller_angle(profile.guide_max_stroke))
        return cls(
            edge_jump=profile.machine_max_speed * max_angle * frame_s
            + 6 * profile.sensors_noise
            + 10e-6,
            slider_jump=3 * profile.servo_max_rate * frame_s + 5e-6,
            max_speed=1.25 * profile.machine_max_speed,
            tension_range=(0.1 * profile.machine_tension, 10 * profile.machine_tension),
            edge_range=0.5 * profile.sensors_proportional_band
            + 6 * profile.sensors_noise
            + (profile.sensors_mounting_offset or 0.0)
            + 0.5e-3,
            stroke_range=profile.guide_max_stroke + 1e-3,
        )


class _Track:
    """Receive-side state of one sampled message (head or slider)."""

    __slots__ = (
        "counter",
        "counter_at_accept",
        "value",
        "status",
        "seq",
        "refusals",
        "jump",
        "limit",
        "sample",
    )

    def __init__(self, jump: float, limit: float = float("inf")) -> None:
        self.jump = jump
        self.limit = limit
        self.counter: int | None = None
        self.counter_at_accept = 0
        self.value: float | None = None
        self.status: str | None = None
        self.seq = 0
        self.refusals = 0
        self.sample: tuple[float, str, int, float] | None = None
        """(value, status, seq, t_rx) of the last accepted frame, replaced as one object
        so that a reader on another thread never sees half of an update."""


class LinkPort:
    """A :class:`~guidectl.loop.port.RigPort` over a rig link.

    Parameters
    ----------
    link : RigLink
        An open link.
    plausibility : Plausibility
        Per-frame limits (:meth:`Plausibility.for_profile`).
    link_factory : callable, optional
        Opens a new link, for :meth:`reconnect`.
    reconnect_backoff : (float, float)
        First and largest delay between reconnect attempts, s (doubling).
    owns_link : bool
        Shut the link in use down on :meth:`close` (links replaced by :meth:`reconnect`
        are always shut down).
    """

    def __init__(
        self,
        link: RigLink,
        plausibility: Plausibility,
        link_factory: Callable[[], RigLink] | None = None,
        reconnect_backoff: tuple[float, float] = (0.1, 2.0),
        owns_link: bool = False,
    ) -> None:
        self._owns_link = owns_link
        self.plausibility = plausibility
        self.link_factory = link_factory
        self.rejected: Counter[str] = Counter()
        """Frames refused, by ``"<message>:<reason>"`` (reason ``counter``, ``jump`` or
        ``range``)."""
        self.implausible = 0
        """Frames refused as implausible (``jump`` or ``range``), a running count."""
        self.implausible_what = ""
        self.implausible_web_state = 0
        self._backoff0, self._backoff_max = reconnect_backoff
        self._backoff = self._backoff0
        self._next_attempt = 0.0
        self._worker: threading.Thread | None = None
        self._new_link: RigLink | None = None
        self._taps: list[Any] = []
        self._swap_listeners: list[Callable[[RigLink], None]] = []
        self._hb_period = link.codec.info("CtrlHeartbeat").cycle_time_s or 0.1
        self._hb_next = -1.0  # loop time of the next heartbeat (the first goes at once)
        self._closed = False
        self._attach(link)

    # -- receive side (link thread) ---------------------------------------------------
    def _attach(self, link: RigLink) -> None:
        self.link = link
        p = self.plausibility
        self._tracks: dict[str, _Track] = {
            n: _Track(p.edge_jump, p.edge_range) for n in EDGE_SENSOR_MESSAGES
        }
        self._tracks["SliderFeedback"] = _Track(p.slider_jump, p.stroke_range)
        self._seen = {n: 0 for n in self._tracks}
        self._ages = {n: NEVER for n in self._tracks}
        self._web: tuple[float, float, int] | None = None
        self._web_seen = 0
        self._rig_state: NodeState | None = None
        self._truth: tuple[float, float, float] | None = None
        self._frames = 0
        self._frames_seen = 0
        # the snapshot read() fills in place (fresh objects: nothing carries over)
        self._inputs = RigInputs()
        self._heads = [HeadInput() for _ in range(HEADS)]
        self._slider = SliderInput()
        for tap in self._taps:
            link.add_frame_tap(tap)
        link.add_listener(self._on_message)

    def on_swap(self, listener: Callable[[RigLink], None]) -> None:
        """Call ``listener(new_link)`` when a reconnect swaps the link in (a clock that
        talks to the rig, e.g. the lockstep stepper, follows it)."""
        self._swap_listeners.append(listener)

    def add_frame_tap(self, tap: Any) -> None:
        """Log every frame of this port's links (kept across reconnects)."""
        self._taps.append(tap)
        self.link.add_frame_tap(tap)

    def _on_message(self, name: str, signals: Mapping[str, SignalValue], t_rx: float) -> None:
        self._frames += 1
        track = self._tracks.get(name)
        if track is not None:
            self._check_sample(track, name, signals, t_rx)
        elif name == "WebState":
            self._check_web(signals)
        elif name == "RigHeartbeat":
            self._rig_state = NodeState(str(signals["State"]))
        elif name == "SimTruth":
            self._truth = (
                float(signals["TrueEdge1"]) * UM,
                float(signals["TrueEdge3"]) * UM,
                float(signals["TrueEdge4"]) * UM,
            )

    def _check_sample(
        self, tr: _Track, name: str, signals: Mapping[str, SignalValue], t_rx: float
    ) -> None:
        counter = int(signals["Counter"])
        raw = signals["Position"] if "Position" in signals else signals["Stroke"]
        value = float(raw) * UM
        status = str(signals["Status"])
        step = 1 if tr.counter is None else (counter - tr.counter) % 16
        tr.counter = counter
        reason = None
        if status not in _NOT_MEASURING and not abs(value) <= tr.limit:
            # beyond the head's band (or the slider's travel) with a measuring status: no
            # such reading exists, whoever sent it; never believed, however often it comes
            self.rejected[f"{name}:range"] += 1
            self.implausible_what = f"{name}:range"  # the reason first: the loop reads
            self.implausible += 1  # the count, then the reason (another thread)
            return
        if tr.value is not None:
            since = (counter - tr.counter_at_accept) % 16 or 16
            if step == 0:
                reason = "counter"  # the same frame again: stale or duplicated
            elif (
                status not in _NOT_MEASURING
                and tr.status not in _NOT_MEASURING
                and abs(value - tr.value) > tr.jump * since
            ):
                # a jump only between two measurements: a fault or no-web frame carries
                # no position, and the first reading after one has nothing to jump from
                reason = "jump"
        if reason is not None and tr.refusals < RESYNC_AFTER:
            tr.refusals += 1
            self.rejected[f"{name}:{reason}"] += 1
            if reason == "jump":
                self.implausible_what = f"{name}:jump"
                self.implausible += 1
            return
        tr.refusals = 0
        tr.value, tr.status, tr.counter_at_accept = value, status, counter
        tr.seq += 1
        tr.sample = (value, status, tr.seq, t_rx)

    def _check_web(self, signals: Mapping[str, SignalValue]) -> None:
        speed = float(signals["Speed"]) * MM
        tension = float(signals["Tension"])
        p = self.plausibility
        lo, hi = p.tension_range
        # a frame can be in the DBC's range and still be nonsense; speed 0 is a web
        # standing still, which is valid
        if 0.0 <= speed <= p.max_speed and lo <= tension <= hi:
            seq = self._web[2] + 1 if self._web else 1
            self._web = (speed, tension, seq)
        else:
            self.implausible_web_state += 1

    # -- the port ---------------------------------------------------------------------
    def read(self) -> RigInputs:
        """This cycle's snapshot (see :class:`~guidectl.loop.port.RigInputs`).

        The port fills one snapshot object in place every cycle (no allocation per
        cycle): it is valid until the next :meth:`read`."""
        if self._new_link is not None:
            self._swap_link()
        inputs = self._inputs
        heads = self._heads
        inputs.heads = heads
        for i, name in enumerate(EDGE_SENSOR_MESSAGES[:HEADS]):
            self._fill(heads[i], name, _EDGE_STATUS)
        inputs.slider = self._slider
        self._fill(self._slider, "SliderFeedback", _SLIDER_STATUS)
        web = self._web
        if web is not None:
            inputs.web.speed, inputs.web.tension = web[0], web[1]
            inputs.web.fresh = web[2] != self._web_seen
            self._web_seen = web[2]
        inputs.rig_state = self._rig_state
        inputs.truth = self._truth
        inputs.implausible = self.implausible
        inputs.implausible_what = self.implausible_what
        link = self.link
        inputs.link_ok = link.healthy
        inputs.link_fresh = self._frames != self._frames_seen
        self._frames_seen = self._frames
        return inputs

    def _fill(self, slot: HeadInput | SliderInput, name: str, statuses: Mapping[str, Any]) -> None:
        sample = self._tracks[name].sample
        if sample is None:
            return
        value, status, seq, t_rx = sample
        if isinstance(slot, HeadInput):
            slot.position, slot.t_rx = value, t_rx
        else:
            slot.stroke = value
        slot.status = statuses[status]
        slot.fresh = seq != self._seen[name]
        self._seen[name] = seq
        slot.age = 0 if slot.fresh else min(NEVER, self._ages[name] + 1)
        self._ages[name] = slot.age

    def write(self, t: float, command: RigCommand) -> None:
        """Send the cycle's ActuatorCommand, and the CtrlHeartbeat when it is due."""
        if self._closed or self.link.closed:
            return
        try:
            self.link.send(
                "ActuatorCommand",
                ActuatorCommand(command.stroke, 0.0, enable=command.enable, mode=command.mode),
            )
        except GuidectlError as exc:
            log.debug("send failed: %s", exc)
        self.heartbeat(t)

    def heartbeat(self, t: float) -> None:
        """Send the ``CtrlHeartbeat`` if it is due: every DBC cycle time of loop time
        ``t`` (wall time in real time, the rig's time in lockstep, where the rig's
        watchdog counts too)."""
        if self._closed or self.link.closed:
            return
        if self._hb_next - self._hb_period <= t < self._hb_next:
            return  # (a clock that went back, e.g. a new run, sends at once)
        self._hb_next = t + self._hb_period
        try:
            self.link.send("CtrlHeartbeat", Heartbeat(NodeState.RUNNING, max(0.0, t)))
        except GuidectlError as exc:
            log.debug("heartbeat not sent: %s", exc)

    # -- reconnect --------------------------------------------------------------------
    def reconnect(self) -> bool:
        """Start a background re-open of the link unless one is running or the back-off
        since the last attempt has not passed (first delay, doubling to the largest);
        ``False`` (a new link is swapped in by a later :meth:`read`)."""
        if self.link_factory is None or self._closed:
            return False
        busy = self._worker is not None and self._worker.is_alive()
        if busy or time.monotonic() < self._next_attempt:
            return False
        self._worker = threading.Thread(
            target=self._reconnect_worker,
            args=(self.link,),
            name="guidectl-reconnect",
            daemon=True,
        )
        self._worker.start()
        return False

    def reset_backoff(self) -> None:
        """The link is healthy again: the next loss starts at the first delay."""
        self._backoff = self._backoff0
        self._next_attempt = 0.0

    def _reconnect_worker(self, old: RigLink) -> None:
        assert self.link_factory is not None
        try:
            # release the device first: a pty/serial adapter has one owner
            with contextlib.suppress(GuidectlError):
                old.shutdown()
            try:
                link = self.link_factory()
            except (GuidectlError, OSError) as exc:
                log.info("reconnect failed: %s", exc)
                return
            self._new_link = link
        finally:
            # the back-off counts from the end of an attempt, however long it took
            self._next_attempt = time.monotonic() + self._backoff
            self._backoff = min(2 * self._backoff, self._backoff_max)

    def _swap_link(self) -> None:
        new, self._new_link = self._new_link, None
        assert new is not None
        with contextlib.suppress(GuidectlError):
            self.link.shutdown()
        self._attach(new)
        for listener in self._swap_listeners:
            listener(new)
        log.warning("link reconnected: %s", new.describe())

    def describe(self) -> str:
        return self.link.describe()

    def close(self, command: RigCommand | None = None) -> None:
        """Send ``command`` (the stop) and flush; shut down a reconnected link not yet in
        use. The link in use (:attr:`link`, perhaps a reconnected one) stays open for the
        caller, who may go on with it (the hil runner) or shut it down (``guidectl
        run``); ``owns_link`` makes the port shut it down too. Idempotent."""
        if self._closed:
            return
        try:
            if command is not None and not self.link.closed:
                self.link.send(
                    "ActuatorCommand",
                    ActuatorCommand(command.stroke, 0.0, enable=command.enable, mode=command.mode),
                )
                self.link.flush(0.5)
        except GuidectlError as exc:
            log.warning("could not send the stop command: %s", exc)
        finally:
            self._closed = True
            if self._new_link is not None:
                self._new_link.shutdown()
            if self._owns_link:
                self.link.shutdown()
