"""The one runner of hil plans: startup, execute, shutdown (always).

:class:`Runner` executes any plan (a generator of :class:`~hil.steps.Msg`, see
:mod:`hil.steps` for the vocabulary) against one open rig link, in either clock:

* **lockstep** (the virtual rig): rig time advances only when the runner asks
  (``SimControl advance``), in steps of at most ``max_step_s`` (80 ms by default,
  below the rig's 100 ms command watchdog); before every step the held commands
  are sent, after it every frame the rig published is read from the link's
  receive buffer, in order;
* **realtime** (a real rig, or the virtual rig in real time): the runner drains
  the link every couple of milliseconds and re-sends the held commands every 5 ms.

Either way the samples are the rig's own 1 ms cycles: a new cycle starts with each
``EdgeSensor1`` frame (its rolling counter tells lost frames), and the cycle's
``EdgeSensor2..4`` and ``SliderFeedback`` values complete it. Sample times are
rig time (exact in lockstep, from the rig's ``SimTimeUs``; the cycle count in real
time), never the host's receive times.

Shutdown runs whatever happens (normal end, exception, Ctrl-C): the held
commands are dropped, the exciter is switched off (``ExciterCommand`` enable 0),
the actuator disabled (``ActuatorCommand`` mode off), in lockstep one more rig
cycle is run so that the rig has applied both, and every subscriber's open run is
closed with the final status.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Callable, Generator, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from guidectl.design.controller import Controller
from guidectl.errors import ExperimentError, GuidectlError, LinkError, LinkTimeoutError
from guidectl.link.base import Received, RigLink
from guidectl.loop.clock import ClockKind, LockstepClock, LockstepStepper, Stepper
from guidectl.loop.engine import LOG_COLUMNS, GuideLoop, LoopConfig
from guidectl.loop.timing import RealtimeClock
from guidectl.protocol.messages import (
    MESSAGE_TYPES,
    UM,
    ActuatorCommand,
    ActuatorMode,
    ExciterCommand,
    Heartbeat,
    NodeState,
    SimControl,
    from_signals,
)
from guidectl.rig.profile import RigProfile
from hil.steps import Command, Msg

__all__ = [
    "CHANNELS",
    "MISSING",
    "Block",
    "LoopRecord",
    "LoopRun",
    "ProgressCallback",
    "RigState",
    "Runner",
    "Subscriber",
]

log = logging.getLogger(__name__)

CYCLE_S = 1e-3
"""The rig's base cycle (the 1 ms frames of rig.dbc)."""

CHANNELS: tuple[str, ...] = ("y0", "yL", "y2a", "y2b", "stroke")
"""Sample channels, m: EdgeSensor1 (input span ``y0``), EdgeSensor2 (web at the guide
roller ``y_L``), EdgeSensor3/4 (exiting span ``y_2``, both edges), SliderFeedback stroke."""

_SOURCES = {
    "EdgeSensor1": 0,
    "EdgeSensor2": 1,
    "EdgeSensor3": 2,
    "EdgeSensor4": 3,
    "SliderFeedback": 4,
}
_SIGNAL = ("Position", "Position", "Position", "Position", "Stroke")
_EDGE_CODES = {"valid": 0, "saturated": 1, "no_web": 2, "fault": 3}
MISSING = 4
"""Status code of a channel whose frame did not arrive in a cycle."""
_SLIDER_CODES = {"ok": 0, "left_limit": 1, "right_limit": 2, "fault": 3}

DEFAULT_PERIODS_S = {"ActuatorCommand": 1e-3, "ExciterCommand": 0.1, "CtrlHeartbeat": 0.1}
"""Re-send periods of held commands (the DBC cycle times)."""


class ProgressCallback(Protocol):
    """``progress(done, total, label)``: ``done`` (fractional) of ``total`` units."""

    def __call__(self, done: float, total: float, label: str) -> None: ...


class Subscriber(Protocol):
    """Receives the run's documents (the result writer)."""

    def start(self, header: Mapping[str, Any]) -> None: ...

    def point(self, record: Mapping[str, Any]) -> None: ...

    def stop(self, status: str) -> None: ...


@dataclass(frozen=True)
class RigState:
    """The latest values the rig reported.

    Attributes
    ----------
    t : float
        Rig time, s.
    speed, tension : float
        Web speed (m/s) and tension (N), nan before the first ``WebState``.
    values : mapping
        Latest value of each of :data:`CHANNELS`, m.
    status : mapping
        Latest status code of each channel (0 = valid / ok).
    """

    t: float
    speed: float
    tension: float
    values: Mapping[str, float]
    status: Mapping[str, int]


@dataclass(frozen=True)
class Block:
    """Consecutive 1 ms rig samples.

    Attributes
    ----------
    t : ndarray
        Rig time of each sample, s.
    channels : mapping of str to ndarray
        :data:`CHANNELS`, m.
    status : mapping of str to ndarray
        Status codes per channel: edge heads 0 valid, 1 saturated, 2 no web, 3 fault;
        slider 0 ok, 1 left limit, 2 right limit, 3 fault; 4 (:data:`MISSING`) no frame
        of that channel in the cycle (the value is then nan).
    speed, tension : ndarray
        Web speed (m/s) and tension (N) at each sample (the latest ``WebState``).
    lost : int
        Rig cycles missing from the block (rolling-counter gaps).
    """

    t: NDArray[np.float64]
    channels: Mapping[str, NDArray[np.float64]]
    status: Mapping[str, NDArray[np.int8]]
    speed: NDArray[np.float64]
    tension: NDArray[np.float64]
    lost: int = 0

    def __len__(self) -> int:
        return int(self.t.size)

    def __getitem__(self, name: str) -> NDArray[np.float64]:
        return self.channels[name]

    def valid(self, *names: str) -> NDArray[np.bool_]:
        """Samples whose every named channel is valid (status 0) and finite."""
        mask = np.ones(self.t.size, dtype=bool)
        for n in names:
            mask &= (self.status[n] == 0) & np.isfinite(self.channels[n])
        return mask

    def saturated(self, *names: str) -> bool:
        """True if any named edge channel reported ``saturated`` (slider: a limit)."""
        return any(bool(np.any((self.status[n] == 1) | (self.status[n] == 2))) for n in names)


@dataclass
class LoopRun:
    """What ``run_loop`` runs: the guide loop for ``duration_s`` with ``on_cycle``.

    Attributes
    ----------
    controller : Controller
        The compensator (kept across runs, so its state carries over).
    config : LoopConfig
        Loop settings; ``on_cycle`` may change them (e.g. ``guide_point``).
    duration_s : float
        Loop time to run, s.
    on_cycle : callable, optional
        ``on_cycle(loop, t)`` before each cycle (see :meth:`GuideLoop.run`).
    """

    controller: Controller
    config: LoopConfig
    duration_s: float
    on_cycle: Callable[[GuideLoop, float], None] | None = None


@dataclass(frozen=True)
class LoopRecord:
    """The guide loop's per-cycle log of one ``run_loop``.

    Attributes
    ----------
    t, y, error, command, stroke, speed, true_error : ndarray
        Loop time (s), guiding position, error ``guide point - y``, stroke command and
        measured stroke (m), web speed (m/s), and the true error ``guide point - true
        position`` (m, virtual rig only); nan when missing.
    flags : list of str
        The loop's fault flags per cycle.
    events : list of dict
        Named loop events (faults, recoveries).
    limits : tuple of float
        The loop's command limits at the end of the run (m; travel and critical angle).
    """

    t: NDArray[np.float64]
    y: NDArray[np.float64]
    error: NDArray[np.float64]
    command: NDArray[np.float64]
    stroke: NDArray[np.float64]
    speed: NDArray[np.float64]
    true_error: NDArray[np.float64]
    flags: list[str]
    events: list[dict[str, Any]] = field(default_factory=list)
    limits: tuple[float, float] = (-math.inf, math.inf)


class _LoopRecorder:
    """A :class:`~guidectl.loop.recorder.RowSink` that keeps the rows in memory."""

    _IDX = {name: LOG_COLUMNS.index(name) for name in LOG_COLUMNS}

    def __init__(self) -> None:
        self.rows: list[Sequence[Any]] = []

    def append(self, values: Sequence[Any]) -> None:
        self.rows.append(values)

    def close(self) -> None:
        pass

    def record(
        self, events: list[dict[str, Any]], limits: tuple[float, float] = (-math.inf, math.inf)
    ) -> LoopRecord:
        def col(name: str) -> NDArray[np.float64]:
            i = self._IDX[name]
            return np.array([float(r[i]) for r in self.rows], dtype=float)

        i_flags = self._IDX["flags"]
        return LoopRecord(
            t=col("t_s"),
            y=col("y_m"),
            error=col("error_m"),
            command=col("command_m"),
            stroke=col("stroke_m"),
            speed=col("speed_m_s"),
            true_error=col("true_error_m"),
            flags=[str(r[i_flags]) for r in self.rows],
            events=events,
            limits=limits,
        )


class _Sampler:
    """Turns the rig's frame stream into 1 ms rows, one per rig cycle.

    The rig sends a cycle's frames in DBC order and ``SliderFeedback`` last, so a
    ``SliderFeedback`` closes the cycle's row; its rolling counter numbers the cycles
    (a gap is a lost cycle). A channel whose frame did not come in that cycle (a
    silent head) is ``nan`` with status :data:`MISSING` in the row.
    """

    def __init__(self) -> None:
        self.values = [math.nan] * len(CHANNELS)
        self.status = [0] * len(CHANNELS)
        self._seen = [False] * len(CHANNELS)
        self.speed = math.nan
        self.tension = math.nan
        self.cycle = -1
        self.lost = 0
        self._counter: int | None = None
        self.rows: list[tuple[float, ...]] | None = None
        self.last_frame = time.monotonic()
        self.anchor: tuple[int, float] | None = None  # (cycle, rig time s)

    def feed(self, r: Received) -> None:
        name = r.name
        idx = _SOURCES.get(name)
        if idx is not None:
            s = r.signals
            self.values[idx] = float(s[_SIGNAL[idx]]) * UM
            codes = _SLIDER_CODES if idx == 4 else _EDGE_CODES
            self.status[idx] = codes.get(str(s["Status"]), 3)
            self._seen[idx] = True
            if idx == 4:
                c = int(s["Counter"])
                step = 1 if self._counter is None else (c - self._counter) % 16 or 16
                self._counter = c
                self.lost += step - 1
                self.cycle += step
                self.last_frame = time.monotonic()
                if self.rows is not None:
                    seen = self._seen
                    vals = [v if ok else math.nan for v, ok in zip(self.values, seen, strict=True)]
                    st = [k if ok else MISSING for k, ok in zip(self.status, seen, strict=True)]
                    self.rows.append((float(self.cycle), *vals, *st, self.speed, self.tension))
                self._seen = [False] * len(CHANNELS)
        elif name == "WebState":
            self.speed = float(r.signals["Speed"]) * 1e-3
            self.tension = float(r.signals["Tension"])

    def time_of(self, cycles: NDArray[np.float64]) -> NDArray[np.float64]:
        c0, t0 = self.anchor if self.anchor is not None else (0, 0.0)
        return (cycles - c0) * CYCLE_S + t0

    def rig_time(self) -> float:
        return float(self.time_of(np.array([float(self.cycle)]))[0])

    def block(self, rows: list[tuple[float, ...]], lost: int) -> Block:
        k = len(CHANNELS)
        a = np.array(rows, dtype=float).reshape(len(rows), 1 + 2 * k + 2)
        return Block(
            t=self.time_of(a[:, 0]),
            channels={n: a[:, 1 + i].copy() for i, n in enumerate(CHANNELS)},
            status={n: a[:, 1 + k + i].astype(np.int8) for i, n in enumerate(CHANNELS)},
            speed=a[:, 1 + 2 * k].copy(),
            tension=a[:, 2 + 2 * k].copy(),
            lost=lost,
        )


def _steps(steps: Iterable[Msg]) -> Generator[Msg, Any, None]:
    """A plan from a plain iterable of messages (results are dropped)."""
    for msg in steps:  # noqa: UP028 - yield from would pass the results to a list iterator
        yield msg


@dataclass
class _Held:
    message: Any
    period_s: float
    last_sent: float = -math.inf


class Runner:
    """Execute plans against one rig link.

    Parameters
    ----------
    link : RigLink
        An open link to the rig (the runner does not close it).
    profile : RigProfile
        The rig (for the guide loop of ``run_loop``).
    clock : {"lockstep", "realtime"}
        Lockstep drives the virtual rig's ``SimControl advance``; realtime follows the rig.
    max_step_s : float
        Largest lockstep advance, s (below the rig's 100 ms command watchdog).
    subscribers : sequence of Subscriber
        Receive ``open_run`` / ``save`` / ``close_run``.
    progress : ProgressCallback, optional
        Progress bar.
    timeout_s : float
        Longest silence of the rig (or wait for a lockstep acknowledgement), s.
    link_factory : callable, optional
        Opens a new link to the rig; lets ``run_loop`` reconnect after a link loss (the
        runner then continues on the new link, :attr:`link`).
    stepper : Stepper, optional
        The rig's own lockstep step (an in-process rig's
        ``firmware_sim.inproc.InprocStepper``, ``rig.clock.stepper``) instead of
        ``SimControl advance`` over the link; ``run_loop`` steps it too.

    Examples
    --------
    >>> runner = Runner(link, profile, clock="lockstep")            # doctest: +SKIP
    >>> result = runner.run(my_plan())                               # doctest: +SKIP
    """

    def __init__(
        self,
        link: RigLink,
        profile: RigProfile,
        *,
        clock: ClockKind | str = ClockKind.LOCKSTEP,
        max_step_s: float = 0.08,
        subscribers: Sequence[Subscriber] = (),
        progress: ProgressCallback | None = None,
        timeout_s: float = 5.0,
        link_factory: Callable[[], RigLink] | None = None,
        stepper: Stepper | None = None,
    ) -> None:
        try:
            clock = ClockKind(clock)
        except ValueError:
            raise ExperimentError(f"clock must be lockstep or realtime (got {clock!r})") from None
        if not (0.001 <= max_step_s <= 0.099):
            raise ExperimentError(f"max_step_s must lie in [0.001, 0.099] s (got {max_step_s!r})")
        self.link = link
        self.link_factory = link_factory
        self.profile = profile
        self.clock = clock
        self.max_step_ms = int(round(max_step_s * 1000))
        self.subscribers = list(subscribers)
        self.progress_cb = progress
        self.timeout_s = float(timeout_s)
        self.lockstep = clock == ClockKind.LOCKSTEP
        self._sim_us = 0
        self._own_stepper = stepper is not None
        self._stepper: Stepper = (
            stepper if stepper is not None else LockstepStepper(link, timeout=timeout_s)
        )
        self._sampler = _Sampler()
        self._held: dict[str, _Held] = {}
        self._run_open = False
        self._shut = True
        self._progress: tuple[float, float, str, float, float] | None = None
        self._hb_last = -math.inf
        self._t_start = time.monotonic()
        self.log: list[str] = []

    # -- running ----------------------------------------------------------------------------
    def run(self, plan: Generator[Msg, Any, Any] | Iterable[Msg]) -> Any:
        """Execute ``plan``; return its return value. Shutdown always runs.

        ``plan`` is a generator (results are sent back into it) or any iterable of
        messages (a list of steps; results are dropped).

        Raises
        ------
        ExperimentError
            If the rig does not respond or the plan yields something unknown.
        KeyboardInterrupt
            Passed on after the shutdown (status ``"interrupted"``).
        """
        if not isinstance(plan, Generator):
            plan = _steps(plan)
        self._shut = False
        status = "complete"
        try:
            self.startup()
            result: Any = None
            pending: GuidectlError | None = None
            while True:
                try:
                    msg = plan.send(result) if pending is None else plan.throw(pending)
                except StopIteration as stop:
                    return stop.value
                pending = None
                try:
                    result = self.dispatch(msg)
                except GuidectlError as exc:  # the plan may handle it at its yield
                    result, pending = None, exc
        except KeyboardInterrupt:
            status = "interrupted"
            raise
        except BaseException as exc:
            status = f"aborted: {type(exc).__name__}: {exc}"
            raise
        finally:
            with contextlib.suppress(Exception):
                plan.close()
            self.shutdown(status)

    def startup(self) -> None:
        """Drop stale frames, make sure the rig talks, start safe (exciter off)."""
        self._held.clear()
        self._drain()
        if self.lockstep:
            self._advance(0.010, collect=False)
        else:
            deadline = time.monotonic() + self.timeout_s
            while time.monotonic() < deadline and (
                self._sampler.cycle < 2 or math.isnan(self._sampler.speed)
            ):
                self._pump(0.01)
        missing = [
            n for n in ("EdgeSensor1", "SliderFeedback", "WebState") if self.link.latest(n) is None
        ]
        if missing:
            raise ExperimentError(f"the rig sends no {', '.join(missing)}: is it running?")
        self._send("ExciterCommand", ExciterCommand(0.0, frequency_hz=0.0, enable=False))

    def shutdown(self, status: str = "complete") -> None:
        """Exciter off, actuator off, results closed (idempotent)."""
        if self._shut:
            return
        self._shut = True
        self._held.clear()
        try:
            if not self.link.closed:
                stroke = self._sampler.values[4]
                self.link.send(
                    "ExciterCommand", ExciterCommand(0.0, frequency_hz=0.0, enable=False)
                )
                self.link.send(
                    "ActuatorCommand",
                    ActuatorCommand(
                        0.0 if math.isnan(stroke) else stroke, enable=False, mode=ActuatorMode.OFF
                    ),
                )
                self.link.flush(1.0)
                if self.lockstep:
                    self._step(1000)
        except GuidectlError as exc:
            log.warning("shutdown: could not stop the exciter / actuator: %s", exc)
        finally:
            if self._run_open:
                self._close_run(status)

    # -- dispatch ---------------------------------------------------------------------------
    def dispatch(self, msg: Msg) -> Any:
        """Execute one message (see :mod:`hil.steps`) and return its result."""
        if not isinstance(msg, Msg):
            raise ExperimentError(f"a plan must yield Msg objects (got {msg!r})")
        return self._handlers[msg.command](*msg.args, **msg.kwargs)

    @property
    def _handlers(self) -> dict[Command, Callable[..., Any]]:
        """The handler of each plan command (every :class:`~hil.steps.Command`)."""
        return {
            Command.HOLD: self._do_hold,
            Command.RELEASE: self._do_release,
            Command.SEND: self._do_send,
            Command.WAIT: self._do_wait,
            Command.ACQUIRE: self._do_acquire,
            Command.READ: self._do_read,
            Command.STATE: self._do_state,
            Command.RUN_LOOP: self._do_run_loop,
            Command.INJECT_FAULT: self._do_inject_fault,
            Command.CLEAR_FAULTS: self._do_clear_faults,
            Command.OPEN_RUN: self._do_open_run,
            Command.SAVE: self._do_save,
            Command.CLOSE_RUN: self._do_close_run,
            Command.PROGRESS: self._do_progress,
            Command.LOG: self._do_log,
        }

    def _do_hold(self, name: str, message: Any, period_s: float | None = None) -> None:
        self._check_message(name)
        period = DEFAULT_PERIODS_S.get(name, 0.1) if period_s is None else float(period_s)
        held = _Held(message, period)
        self._held[name] = held
        self._send(name, message)
        held.last_sent = self._rig_time()

    def _do_release(self, name: str) -> None:
        self._held.pop(name, None)

    def _do_send(self, name: str, message: Any) -> None:
        self._check_message(name)
        self._send(name, message)

    def _do_wait(self, duration_s: float) -> RigState:
        self._advance(duration_s, collect=False)
        return self._state()

    def _do_acquire(self, duration_s: float) -> Block:
        return self._advance(duration_s, collect=True)

    def _do_read(self, name: str) -> Any:
        self._check_message(name)
        latest = self.link.latest(name)
        return None if latest is None else from_signals(name, latest.signals)

    def _do_state(self) -> RigState:
        return self._state()

    def _do_run_loop(self, spec: LoopRun) -> LoopRecord:
        rec = _LoopRecorder()
        clock: LockstepClock | RealtimeClock = (
            # a missed acknowledgement inside the loop is a link fault the loop handles:
            # wait up to 1 s (a loaded machine can delay an acknowledgement by a few
            # hundred ms without any fault), not the runner's full timeout
            LockstepClock(self._loop_stepper())
            if self.lockstep
            else RealtimeClock(spec.config.rate_hz)
        )
        loop = GuideLoop(
            self.link,
            self.profile,
            spec.controller,
            spec.config,
            clock=clock,
            cycle_log=rec,
            link_factory=self.link_factory,
        )
        loop.run(spec.duration_s, on_cycle=spec.on_cycle)
        if loop.link is not self.link:
            if self.link_factory is None:
                raise ExperimentError("the guide loop reconnected to another link")
            log.info("the guide loop reconnected; the runner continues on the new link")
            self.link = loop.link
        self._drain()
        if self.lockstep:
            status = self.link.latest("SimStatus")
            if self._own_stepper:  # the rig's own stepper sends no SimStatus
                self._sim_us = self._stepper.sim_time_us
            elif status is not None:
                self._sim_us = int(status.signals["SimTimeUs"])
            self._sampler.anchor = (self._sampler.cycle, self._sim_us * 1e-6)
        # the loop sent ActuatorCommand off at its end; held commands resume now
        for held in self._held.values():
            held.last_sent = -math.inf
        return rec.record([e.to_dict() for e in loop.events], loop.limits)

    def _loop_stepper(self) -> Stepper:
        """The guide loop's lockstep step: the rig's own stepper if the runner was given
        one (an in-process rig), else ``SimControl advance`` over the link."""
        if self._own_stepper:
            self._stepper.timeout = min(self.timeout_s, 1.0)  # as below (reset per _step)
            return self._stepper
        return LockstepStepper(self.link, timeout=min(self.timeout_s, 1.0))

    def _do_inject_fault(self, fault: Any, channel: int = 0, duration_ms: int = 0) -> None:
        self._send("SimControl", SimControl.inject(fault, 0, channel, duration_ms))

    def _do_clear_faults(self) -> None:
        self._send("SimControl", SimControl.clear_faults(0))

    def _do_open_run(self, header: Mapping[str, Any]) -> None:
        if self._run_open:
            raise ExperimentError("open_run: a run is already open")
        for sub in self.subscribers:
            sub.start(header)
        self._run_open = True

    def _do_save(self, record: Mapping[str, Any]) -> None:
        if not self._run_open:
            raise ExperimentError("save: no open run")
        for sub in self.subscribers:
            sub.point(record)

    def _do_close_run(self, status: str = "complete") -> None:
        if not self._run_open:
            raise ExperimentError("close_run: no open run")
        self._close_run(status)

    def _do_progress(self, done: float, total: float, label: str = "", span_s: float = 0.0) -> None:
        self._progress = (done, total, label, span_s, self._rig_time())
        if self.progress_cb is not None:
            self.progress_cb(done, total, label)

    def _do_log(self, text: str, level: str = "info") -> None:
        self.log.append(text)
        log.log(logging.getLevelName(level.upper()), "%s", text)

    # -- internals --------------------------------------------------------------------------
    def _close_run(self, status: str) -> None:
        self._run_open = False
        for sub in self.subscribers:
            try:
                sub.stop(status)
            except Exception:  # one failing subscriber must not stop the others closing
                log.exception("subscriber %r failed to close", sub)

    @staticmethod
    def _check_message(name: str) -> None:
        if name not in MESSAGE_TYPES:
            raise ExperimentError(f"unknown rig message {name!r}")

    def _send(self, name: str, message: Any) -> None:
        if not self.link.send(name, message):
            raise ExperimentError(f"the link refused {name}: transmit queue full")

    def _rig_time(self) -> float:
        if self.lockstep:
            return self._sim_us * 1e-6
        return self._sampler.rig_time()

    def _state(self) -> RigState:
        s = self._sampler
        return RigState(
            t=self._rig_time(),
            speed=s.speed,
            tension=s.tension,
            values=dict(zip(CHANNELS, s.values, strict=True)),
            status=dict(zip(CHANNELS, s.status, strict=True)),
        )

    def _send_due(self, now: float) -> None:
        for name, held in self._held.items():
            if now - held.last_sent >= held.period_s - 1e-9:
                self._send(name, held.message)
                held.last_sent = now
        if now - self._hb_last >= DEFAULT_PERIODS_S["CtrlHeartbeat"] - 1e-9:
            uptime = time.monotonic() - self._t_start
            self._send("CtrlHeartbeat", Heartbeat(NodeState.RUNNING, uptime_s=uptime))
            self._hb_last = now

    def _drain(self) -> None:
        feed = self._sampler.feed
        for r in self.link.recv_all():
            feed(r)

    def _pump(self, timeout: float) -> None:
        r = self.link.recv(timeout=timeout)
        if r is not None:
            self._sampler.feed(r)
            self._drain()

    def _report(self) -> None:
        if self.progress_cb is None or self._progress is None:
            return
        done, total, label, span, t0 = self._progress
        if span > 0:
            frac = min(0.999, max(0.0, (self._rig_time() - t0) / span))
            self.progress_cb(done + frac, total, label)

    def _advance(self, duration_s: float, collect: bool) -> Block:
        """Let ``duration_s`` (whole ms) of rig time pass; keep the rows if ``collect``."""
        if not (math.isfinite(duration_s) and duration_s >= 0):
            raise ExperimentError(f"duration must be finite and >= 0 s (got {duration_s!r})")
        n = int(round(duration_s / CYCLE_S))
        s = self._sampler
        rows: list[tuple[float, ...]] = []
        s.rows = rows if collect else None
        lost0 = s.lost
        try:
            if self.lockstep:
                self._advance_lockstep(n)
            else:
                self._advance_realtime(n)
        finally:
            s.rows = None
        return s.block(rows, s.lost - lost0) if collect else s.block([], 0)

    def _step(self, advance_us: int) -> int:
        """One ``SimControl advance``: read every frame up to its acknowledgement, in order.

        Consuming the receive buffer while waiting (rather than waiting for the
        acknowledgement and reading afterwards) halves the host's share of the cost.
        """
        stepper = self._stepper
        stepper.link, stepper.timeout = self.link, self.timeout_s
        try:
            self._sim_us = stepper.step(advance_us, on_message=self._sampler.feed)
        except LinkTimeoutError as exc:
            raise ExperimentError(str(exc)) from exc
        except LinkError as exc:
            raise ExperimentError(f"the link refused SimControl: {exc}") from exc
        return self._sim_us

    def _advance_lockstep(self, n: int) -> None:
        s = self._sampler
        remaining = n
        while remaining > 0:
            step = min(remaining, self.max_step_ms)
            self._send_due(self._rig_time())
            sim_us = self._step(step * 1000)
            s.anchor = (s.cycle, sim_us * 1e-6)
            remaining -= step
            self._report()

    def _advance_realtime(self, n: int) -> None:
        s = self._sampler
        target = s.cycle + n
        last_send = -math.inf
        if s.anchor is None:
            s.anchor = (max(s.cycle, 0), 0.0)
        while s.cycle < target:
            self._pump(0.002)
            now = time.monotonic()
            if now - last_send >= 0.005:
                self._send_due(s.rig_time())
                last_send = now
                self._report()
            if now - s.last_frame > self.timeout_s:
                raise ExperimentError(f"no frames from the rig for {self.timeout_s:g} s")
