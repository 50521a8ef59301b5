"""The virtual rig in the controller's own process: lockstep without socket, thread or subprocess.

The cross-process lockstep (``guidectl run --lockstep --virtual-link socketcand``,
``firmware-sim``) sends every 1 ms ``SimControl advance`` over a socket to the rig process
and waits for its acknowledgement: a round trip per cycle, slower than real time. Here
the very same :class:`~firmware_sim.node.RigNode` (the firmware: counter checks, drive
guard with its heartbeat watchdog, command latch and watchdog, faults, the DBC's
publishing schedule) and :class:`~firmware_sim.plant.Plant` are driven directly, in one
of two kinds:

* ``inproc`` (the default) -- **codec-free**: :class:`DirectLink` and
  :class:`DirectNode` hand each message over as the values the receiver would decode,
  quantised by :meth:`Codec.quantise <guidectl.protocol.codec.Codec.quantise>` (each
  signal's own cantools conversion, the DBC's scale and range, the strict checks of
  encoding) without packing a frame. The link's bookkeeping (rolling counters, the rig
  port's per-frame checks, ``latest()``, ``recv()``, statistics) is that of any link, so
  :class:`~guidectl.link.port.LinkPort` -- the :class:`~guidectl.port.RigPort` the loop
  reads -- and the hil runner work unchanged. While ``corrupt_frames`` is active, and for
  a frame tap (CAN log), the frames are packed as on a wire;
* ``inproc-codec`` -- every frame packed and unpacked by cantools, both directions
  (:class:`InprocLink`: its :meth:`send` encodes and hands the frame at once to
  :meth:`RigNode.handle <firmware_sim.node.RigNode.handle>`; :class:`NodeBus`, the node's
  python-can bus, delivers the node's frames into the link's decode path).

:class:`InprocStepper` is the lockstep step behind
:class:`~guidectl.loop.clock.LockstepClock` (the :class:`guidectl.loop.clock.Stepper`
contract) advancing the node directly
(:meth:`RigNode.advance_us <firmware_sim.node.RigNode.advance_us>`) instead of
round-tripping ``SimControl`` / ``SimStatus``.

Order of events per cycle is the cross-process one (the command sent in a cycle reaches
the rig before the advance that follows it; the rig's messages of that step are received
before ``step`` returns), so for one seed the cycle log of either kind equals the
socketcand lockstep run's to the last bit -- tolerance zero
(``tests/firmware_sim/test_inproc.py``, fidelities second, numeric and machine).

One difference is kept on purpose and stated: the rig's wall-time silences in lockstep
(``link_drop`` and ``rig_restart`` faults, which a silent rig cannot measure in sim
time) make :meth:`InprocStepper.step` wait its ``timeout`` and raise
:class:`~guidectl.errors.LinkTimeoutError`, as an unacknowledged step does across
processes; a link drop does not close the link (there is no connection to drop).

Examples
--------
>>> from guidectl.rig import load_profile
>>> rig = open_inproc_rig(load_profile(), seed=1)
>>> rig.clock.step(1000)
1000
>>> rig.link.latest("EdgeSensor1") is not None
True
>>> rig.close()
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Self

import can

from firmware_sim.node import RigNode
from firmware_sim.plant import DEFAULT_FIDELITY, Plant
from guidectl.errors import ConfigError, LinkError, LinkTimeoutError, ProtocolError
from guidectl.link.base import Received, RigLink
from guidectl.loop.clock import LockstepClock
from guidectl.protocol.codec import COUNTER_SIGNAL, Codec, get_codec
from guidectl.protocol.messages import FaultCode, NodeState
from guidectl.rig.profile import RigProfile

__all__ = [
    "INPROC_KINDS",
    "DirectLink",
    "DirectNode",
    "InprocLink",
    "InprocRig",
    "InprocStepper",
    "NodeBus",
    "open_inproc_rig",
]

INPROC_KINDS = ("inproc", "inproc-codec")
"""The in-process rig's link kinds: ``inproc`` codec-free (:class:`DirectLink`, the
default), ``inproc-codec`` every frame packed and unpacked by cantools
(:class:`InprocLink`)."""

log = logging.getLogger(__name__)


class NodeBus(can.BusABC):
    """The rig node's python-can bus: every frame it sends is received by ``link`` at once.

    Nothing is ever queued for :meth:`recv` (the link calls the node directly), so
    ``recv`` returns ``None``.
    """

    def __init__(self, link: InprocLink, channel: str = "inproc", **kwargs: Any) -> None:
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"in-process rig bus {channel!r}"
        self._deliver = link._from_rig

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Deliver ``msg`` to the link's decode path (raises ``can.CanError`` once shut down)."""
        if self._is_shutdown:
            raise can.CanOperationError("in-process bus is shut down")
        self._deliver(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return None, False


class InprocLink(RigLink):
    """A rig link to a :class:`RigNode` in this process (see the module docstring).

    Parameters
    ----------
    codec : Codec, optional
        The protocol; the packaged rig.dbc by default.
    **kwargs
        Further :class:`RigLink` options (``rx_buffer_size``, ...).

    Notes
    -----
    :meth:`attach` connects the node; until then frames sent go nowhere (counted as
    transmit errors). :meth:`send` never queues: it returns once the node has handled
    the frame, so :meth:`flush` is always immediate.
    """

    kind = "inproc"

    def __init__(self, *, codec: Codec | None = None, **kwargs: Any) -> None:
        super().__init__(codec=codec, **kwargs)
        self._node: RigNode | None = None
        self._monotonic = time.monotonic
        self._extended = {
            m.frame_id: bool(m.is_extended_frame) for m in self.codec.database.messages
        }

    def attach(self, node: RigNode) -> None:
        """Connect ``node``: frames sent on this link go to ``node.handle``."""
        self._node = node

    # -- rig -> controller ---------------------------------------------------------------
    def _from_rig(self, msg: can.Message) -> None:
        if self._closed:
            raise can.CanOperationError("in-process link is shut down")
        self._on_frame(
            msg.arbitration_id,
            msg.data,
            self._monotonic(),
            is_extended_id=msg.is_extended_id,
            is_remote_frame=msg.is_remote_frame,
            is_error_frame=msg.is_error_frame,
            is_fd=msg.is_fd,
        )

    # -- controller -> rig ---------------------------------------------------------------
    def _queue(self, name: str, signals: Mapping[str, Any] | Any) -> int | None:
        """Stamp the rolling counter (the link owns it, as on every link), encode
        (strictly) and deliver one message to the node now; the counter used.

        :meth:`send` and :meth:`send_numbered` come here. Raises
        :class:`~guidectl.errors.ProtocolError` for a bad value and
        :class:`~guidectl.errors.LinkError` once the link is shut down.
        """
        if hasattr(signals, "to_signals"):
            signals = signals.to_signals()
        gen = self._tx_counters.get(name)
        counter = -1 if gen is None else gen.peek()
        arbitration_id, data = self.codec.encode(
            name, signals if gen is None else {**signals, COUNTER_SIGNAL: counter}
        )
        if self._closed or self._link_error is not None:
            with self._cond:
                self._raise_if_unusable()
        if gen is not None:
            next(gen)
        self._send_internal(arbitration_id, data)
        return counter

    def _send_internal(self, arbitration_id: int, data: bytes) -> None:
        node = self._node
        if node is None:
            self._tx_errors += 1
            self._tx_failing = True
            return
        if self._taps:
            self._tap(arbitration_id, data, False)
        node.handle(
            can.Message(
                arbitration_id=arbitration_id,
                data=data,
                is_extended_id=self._extended[arbitration_id],
                timestamp=0.0,
                check=False,
            )
        )
        self._tx_messages += 1
        self._tx_failing = False

    def flush(self, timeout: float = 1.0) -> bool:
        """Nothing is ever queued: ``True``."""
        return True

    def _shutdown_internal(self) -> None:
        self._node = None

    def describe(self) -> str:
        return "in-process virtual rig"


class DirectNode(RigNode):
    """A :class:`RigNode` whose frames reach an in-process link without being packed.

    Each message is stamped with its rolling counter and checked exactly as for the
    wire, then quantised to the DBC's resolution
    (:meth:`~guidectl.protocol.codec.Codec.quantise`: what the receiver would decode,
    bit for bit) and handed to :meth:`DirectLink.deliver`. While a ``corrupt_frames``
    fault is active the frames go the wire's way (packed, damaged, decoded by the link),
    so the damage and its random draws are the codec path's own.
    """

    def __init__(self, link: DirectLink, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._deliver = link.deliver

    def _send(self, name: str, signals: dict[str, Any]) -> None:
        if self.faults and self._active(FaultCode.CORRUPT_FRAMES):
            super()._send(name, signals)  # on the wire: packed, maybe damaged
            return
        if self._link_down():
            return
        # signals is the caller's fresh dict (RigNode._send's contract): stamped in place
        if COUNTER_SIGNAL in signals:
            signals[COUNTER_SIGNAL] = next(self._counters[name])
        try:
            values = self.codec.quantise(name, signals)
        except ProtocolError as exc:
            self.stats.rejected[f"tx_{exc.reason}"] += 1
            log.warning("could not encode %s: %s", name, exc)
            return
        try:
            self._deliver(name, values)
        except can.CanError as exc:
            self.stats.rejected["tx_error"] += 1
            log.debug("send failed: %s", exc)
            return
        self.stats.tx_frames += 1


class DirectLink(InprocLink):
    """An :class:`InprocLink` that skips the bits: no frame is packed or unpacked.

    A command is checked and quantised by the codec
    (:meth:`~guidectl.protocol.codec.Codec.quantise`, the DBC's scale and range) and
    applied by :meth:`RigNode.receive <firmware_sim.node.RigNode.receive>`; the node's
    messages arrive through :meth:`deliver` with the bookkeeping of any link (rolling
    counters, listeners -- the rig port's checks --, ``latest()``, ``recv()``,
    statistics). The values are those of the codec path to the last bit, so a run equals
    the :class:`InprocLink` run and the cross-process one. Frame taps (CAN logs) still
    see every frame: it is encoded for them, only when a tap is attached.
    """

    kind = "inproc"

    def deliver(self, name: str, signals: dict[str, Any]) -> None:
        """A message from the node (quantised, counter stamped) arrives now."""
        if self._closed:
            raise can.CanOperationError("in-process link is shut down")
        if self._taps:
            self._tap(self.codec.frame_id(name), self.codec.encode(name, signals)[1], True)
        # synchronous: the caller's thread delivers, so no thread can be waiting
        self._on_decoded(name, signals, self._monotonic(), notify=False)

    def _queue(self, name: str, signals: Mapping[str, Any] | Any) -> int | None:
        """Stamp the counter, check and quantise, apply at the node now; the counter."""
        if hasattr(signals, "to_signals"):
            signals = signals.to_signals()
        gen = self._tx_counters.get(name)
        counter = -1 if gen is None else gen.peek()
        values = self.codec.quantise(
            name, signals if gen is None else {**signals, COUNTER_SIGNAL: counter}
        )
        if self._closed or self._link_error is not None:
            with self._cond:
                self._raise_if_unusable()
        if gen is not None:
            next(gen)
        node = self._node
        if node is None:
            self._tx_errors += 1
            self._tx_failing = True
            return counter
        if self._taps:
            self._tap(*self.codec.encode(name, values), False)
        node.receive(name, values)
        self._tx_messages += 1
        self._tx_failing = False
        return counter

    def describe(self) -> str:
        return "in-process virtual rig (codec-free)"


class InprocStepper:
    """The lockstep step of an in-process :class:`RigNode`: the
    :class:`~guidectl.loop.clock.LockstepStepper` contract (``step``, ``steps``,
    ``sim_time_us``, ``sim_time``, ``link``) without a ``SimControl`` round trip -- the
    node is advanced directly, its frames arrive on the link synchronously.

    Parameters
    ----------
    link : InprocLink
        The link the node's frames arrive on.
    node : RigNode
        The node to advance.
    timeout : float
        Seconds an unacknowledged step waits (the rig silent in wall time, as after a
        ``link_drop`` or ``rig_restart`` in lockstep) before raising.
    """

    def __init__(self, link: RigLink, node: RigNode, timeout: float = 0.5) -> None:
        self.link = link
        self.node = node
        self.timeout = float(timeout)
        self.sim_time_us = node.sim_us
        self.steps = 0

    def step(self, advance_us: int, on_message: Callable[[Received], None] | None = None) -> int:
        """Advance the rig ``advance_us`` µs; return its sim time.

        With ``on_message`` the frames the node published are handed to it in order
        (drained from the link's receive buffer), as the cross-process stepper does.

        Raises
        ------
        LinkTimeoutError
            The rig is silent (a lockstep link drop or restart): after :attr:`timeout`.
        LinkError
            The link is shut down.
        """
        if self.link.closed:
            raise LinkError(f"{self.link} is shut down")
        node = self.node
        if node._link_down():  # the SimControl would be dropped: no acknowledgement
            time.sleep(self.timeout)
            log.warning("lockstep: no acknowledgement (the in-process rig is silent)")
            raise LinkTimeoutError("in-process rig silent: step not acknowledged")
        node.advance_us(int(advance_us))
        if on_message is not None:
            for r in self.link.recv_all():
                if r.name != "SimStatus":
                    on_message(r)
        self.sim_time_us = node.sim_us
        self.steps += 1
        return self.sim_time_us

    @property
    def sim_time(self) -> float:
        """The rig's sim time at the last step, s."""
        return self.sim_time_us * 1e-6


@dataclass
class InprocRig:
    """The in-process virtual rig: what :func:`open_inproc_rig` returns.

    Attributes
    ----------
    link : InprocLink
        The controller's link (hand it to ``GuideLoop`` or ``hil.runner.Runner``).
    clock : LockstepClock
        The lockstep clock for ``GuideLoop(..., clock=rig.clock)`` (over an
        :class:`InprocStepper`).
    node : RigNode
        The rig's firmware logic (faults: ``node.inject(...)``; statistics).
    plant : Plant
        The simulated machine (true values: ``plant.y0``, ``plant.yL``, ``plant.y2``).
    bus : NodeBus
        The node's python-can bus.
    """

    link: InprocLink
    clock: LockstepClock
    node: RigNode
    plant: Plant
    bus: NodeBus

    @property
    def info(self) -> dict[str, Any]:
        """What a ``firmware-sim`` ready line says about the rig, for run headers."""
        p = self.plant.profile
        return {
            "link": "inproc" if isinstance(self.link, DirectLink) else "inproc-codec",
            "clock": "lockstep",
            "rig": p.rig_name,
            "fidelity": self.plant.fidelity,
            "truth": self.plant.truth(),
        }

    def close(self) -> None:
        """Shut the link and the bus down (idempotent)."""
        self.link.shutdown()
        self.bus.shutdown()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def open_inproc_rig(
    profile: RigProfile,
    *,
    seed: int = 0,
    fidelity: str = DEFAULT_FIDELITY,
    noise: bool = True,
    disturbances: bool | Iterable[str] = True,
    dt: float | None = None,
    cycle_us: int | None = None,
    codec: Codec | None = None,
    step_timeout: float = 0.5,
    kind: str = "inproc",
) -> InprocRig:
    """Build the virtual rig in this process, in lockstep, and a link and clock to it.

    The arguments are those of ``firmware-sim --lockstep``: ``seed`` seeds both the plant
    (sensor noise) and the node (frame corruption), as ``--seed`` does, so a run equals
    the cross-process run with the same options.

    Parameters
    ----------
    profile : RigProfile
        The rig (``firmware-sim --rig``).
    seed : int
        ``--seed``.
    fidelity : {"first", "second", "numeric"}
        ``--fidelity``.
    noise : bool
        ``not --no-noise``.
    disturbances : bool or iterable of str
        ``True`` (the profile's program), ``False`` (``--no-disturbance``) or the parts
        (``--disturbances steps,sine``).
    dt : float, optional
        Plant step, s (``--dt``; default the plant's own: 1 ms for ``machine``, 0.5 ms
        for the ideal fidelities).
    cycle_us : int, optional
        The clock's default advance; one loop period of the profile's rate by default.
    codec : Codec, optional
        The protocol (packaged rig.dbc by default), shared by link and node.
    step_timeout : float
        See :class:`InprocStepper`.
    kind : {"inproc", "inproc-codec"}
        ``inproc`` (default): codec-free (:class:`DirectLink` / :class:`DirectNode`,
        values quantised to the DBC's resolution, no frame packed); ``inproc-codec``:
        every frame packed and unpacked by cantools (:class:`InprocLink`). Same seed,
        same cycle log, bit for bit.

    Returns
    -------
    InprocRig

    Raises
    ------
    ConfigError
        For bad plant options (named).
    """
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed must be an int >= 0 (got {seed!r})")
    codec = codec if codec is not None else get_codec()
    plant = Plant(
        profile, fidelity=fidelity, dt=dt, seed=seed, disturbances=disturbances, noise=noise
    )
    if kind not in INPROC_KINDS:
        raise ConfigError(f"in-process rig kind must be one of {INPROC_KINDS} (got {kind!r})")
    link: InprocLink
    node: RigNode
    if kind == "inproc":
        link = DirectLink(codec=codec)
        bus = NodeBus(link)
        node = DirectNode(link, bus, plant, clock="lockstep", codec=codec, seed=seed)
    else:
        link = InprocLink(codec=codec)
        bus = NodeBus(link)
        node = RigNode(bus, plant, clock="lockstep", codec=codec, seed=seed)
    node.state = NodeState.RUNNING  # what RigNode.run() does when the process serves
    link.attach(node)
    if cycle_us is None:
        cycle_us = round(1e6 / profile.loop_rate)
    clock = LockstepClock(InprocStepper(link, node, timeout=step_timeout), cycle_us=cycle_us)
    return InprocRig(link=link, clock=clock, node=node, plant=plant, bus=bus)
