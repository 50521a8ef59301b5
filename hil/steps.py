"""The message vocabulary of hil plans.

A *plan* is a generator that yields :class:`Msg` objects; the one
:class:`~hil.runner.Runner` executes each and sends the result back into the
generator (``result = yield msg``). Plans never touch the link, the clock or the
result files themselves, so the same plan runs on the virtual rig in lockstep, on
the virtual rig in real time and on a real rig, and the runner alone guarantees
the shutdown (exciter off, actuator off, results closed).

Vocabulary
----------
=================  ==========================================  =============================
command            arguments                                   result
=================  ==========================================  =============================
``hold``           ``name``, typed message, ``period_s``       ``None``
``release``        ``name``                                    ``None``
``send``           ``name``, typed message                     ``None``
``wait``           ``duration_s``                              :class:`~hil.runner.RigState`
``acquire``        ``duration_s``                              :class:`~hil.runner.Block`
``read``           ``name``                                    typed message or ``None``
``state``          --                                          :class:`~hil.runner.RigState`
``run_loop``       :class:`~hil.runner.LoopRun`                :class:`~hil.runner.LoopRecord`
``inject_fault``   ``fault``, ``channel``, ``duration_ms``     ``None``
``clear_faults``   --                                          ``None``
``open_run``       ``header`` (JSON-able mapping)              ``None``
``save``           ``record`` (flat JSON-able mapping)         ``None``
``close_run``      ``status``                                  ``None``
``progress``       ``done``, ``total``, ``label``, ``span_s``  ``None``
``log``            ``text``, ``level``                         ``None``
=================  ==========================================  =============================

* ``hold`` keeps a command in force: the runner sends it at once and then again
  every ``period_s`` of rig time (default: the DBC cycle, 1 ms for
  ``ActuatorCommand``, 100 ms for ``ExciterCommand``) until it is replaced by
  another ``hold`` of the same name or ``release``-d. In lockstep a held message
  goes out before every advance, so the rig's command watchdog never trips.
* ``send`` sends once (events, e.g. a one-off ``ExciterCommand``).
* ``wait`` lets ``duration_s`` of rig time pass (rounded to whole 1 ms rig
  cycles) without keeping the samples; ``acquire`` keeps every 1 ms sample of the
  edge sensors, the slider and the web state as a :class:`~hil.runner.Block`.
* ``read`` returns the typed view (:mod:`guidectl.protocol.messages`) of the
  latest frame of a message, e.g. ``WebState``; ``state`` a snapshot of the
  latest values.
* ``run_loop`` runs the real guide loop (:class:`guidectl.loop.engine.GuideLoop`)
  for a while with an ``on_cycle`` hook and returns what it logged per cycle.
* ``inject_fault`` / ``clear_faults`` are ``SimControl`` commands (a real rig
  ignores them, as docs/protocol.md requires).
* ``open_run`` / ``save`` / ``close_run`` go to the runner's subscribers (the
  result writer): the header once, one record per finished point, the final
  status. The runner closes an open run itself on shutdown (``"aborted"`` or
  ``"interrupted"``) if the plan did not.
* ``progress`` and ``log`` are for the user: ``done`` of ``total`` units are
  finished, the current one is expected to take ``span_s`` of rig time (the
  runner interpolates the progress bar while the rig advances).

Plans compose with ``yield from`` (reusable plan pieces such as
:func:`hil.plans.measure_point`). A handler error is thrown into the plan at its
``yield``, so a plan may catch it and carry on; if it does not, the run ends and
the runner shuts down.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from guidectl.protocol.messages import FaultCode

__all__ = [
    "COMMANDS",
    "Command",
    "Msg",
    "acquire",
    "clear_faults",
    "close_run",
    "hold",
    "inject_fault",
    "log",
    "open_run",
    "progress",
    "read",
    "release",
    "run_loop",
    "save",
    "send",
    "state",
    "wait",
]


class Command(StrEnum):
    """Every command the runner understands (the module table)."""

    HOLD = "hold"
    RELEASE = "release"
    SEND = "send"
    WAIT = "wait"
    ACQUIRE = "acquire"
    READ = "read"
    STATE = "state"
    RUN_LOOP = "run_loop"
    INJECT_FAULT = "inject_fault"
    CLEAR_FAULTS = "clear_faults"
    OPEN_RUN = "open_run"
    SAVE = "save"
    CLOSE_RUN = "close_run"
    PROGRESS = "progress"
    LOG = "log"


COMMANDS: tuple[str, ...] = tuple(str(c) for c in Command)
"""Every command the runner understands, by name."""


@dataclass(frozen=True)
class Msg:
    """One step of a plan.

    Parameters
    ----------
    command : Command
        What to do (a plain name is converted; an unknown one raises ``ValueError``).
    args : tuple
        Positional arguments of the command.
    kwargs : mapping
        Keyword arguments of the command.
    """

    command: Command
    args: tuple[Any, ...] = ()
    kwargs: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "command", Command(self.command))

    def __repr__(self) -> str:
        parts = [repr(a) for a in self.args] + [f"{k}={v!r}" for k, v in self.kwargs.items()]
        return f"Msg({self.command}{', ' if parts else ''}{', '.join(parts)})"


def hold(name: str, message: Any, period_s: float | None = None) -> Msg:
    """Keep ``message`` (a typed rig message) in force, re-sent every ``period_s``."""
    return Msg(Command.HOLD, (name, message), {"period_s": period_s})


def release(name: str) -> Msg:
    """Stop re-sending the held ``name``."""
    return Msg(Command.RELEASE, (name,))


def send(name: str, message: Any) -> Msg:
    """Send ``message`` once."""
    return Msg(Command.SEND, (name, message))


def wait(duration_s: float) -> Msg:
    """Let ``duration_s`` of rig time pass; the result is a :class:`~hil.runner.RigState`."""
    return Msg(Command.WAIT, (float(duration_s),))


def acquire(duration_s: float) -> Msg:
    """Record ``duration_s`` of 1 ms rig samples; the result is a :class:`~hil.runner.Block`."""
    return Msg(Command.ACQUIRE, (float(duration_s),))


def read(name: str) -> Msg:
    """The typed view of the latest ``name`` frame (or ``None``)."""
    return Msg(Command.READ, (name,))


def state() -> Msg:
    """A :class:`~hil.runner.RigState` snapshot."""
    return Msg(Command.STATE)


def run_loop(spec: Any) -> Msg:
    """Run the guide loop as ``spec`` (:class:`~hil.runner.LoopRun`) says."""
    return Msg(Command.RUN_LOOP, (spec,))


def inject_fault(fault: FaultCode | str, channel: int = 0, duration_ms: int = 0) -> Msg:
    """Ask the virtual rig for a fault (``SimControl inject_fault``)."""
    return Msg(
        Command.INJECT_FAULT, (FaultCode(fault),), {"channel": channel, "duration_ms": duration_ms}
    )


def clear_faults() -> Msg:
    """End every injected fault."""
    return Msg(Command.CLEAR_FAULTS)


def open_run(header: Mapping[str, Any]) -> Msg:
    """Start a run: ``header`` describes it (written once to the results)."""
    return Msg(Command.OPEN_RUN, (dict(header),))


def save(record: Mapping[str, Any]) -> Msg:
    """Save one finished record (a sweep point, a bench-scenario check)."""
    return Msg(Command.SAVE, (dict(record),))


def close_run(status: str = "complete") -> Msg:
    """End the run with ``status``."""
    return Msg(Command.CLOSE_RUN, (status,))


def progress(done: float, total: float, label: str = "", span_s: float = 0.0) -> Msg:
    """Report progress: ``done`` of ``total`` finished; the current unit takes ``span_s``."""
    return Msg(
        Command.PROGRESS, (float(done), float(total)), {"label": label, "span_s": float(span_s)}
    )


def log(text: str, level: str = "info") -> Msg:
    """Log ``text`` at ``level`` (``debug``, ``info``, ``warning``)."""
    return Msg(Command.LOG, (text,), {"level": level})
