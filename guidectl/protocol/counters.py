"""Rolling counters: generate them on the sending side, check them on the receiving side.

Every message in rig.dbc carries a ``Counter`` signal that the sender increments by one
(modulo ``2**bits``) for each frame it sends of that message. The receiver checks the
step between consecutive values:

* step 1 — ``ok``;
* step 0 — ``repeat``: the same frame again (a duplicated or stale frame, or a sender
  whose loop is stuck);
* any other step — ``gap``: ``step - 1`` frames were lost. With a 4-bit counter this is
  only known modulo 16 (16 lost frames look like none), so a gap is a lower bound.

The first value after construction or :meth:`CounterCheck.reset` is ``first``.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from guidectl.errors import ConfigError


class CounterEvent(StrEnum):
    FIRST = "first"
    OK = "ok"
    GAP = "gap"
    REPEAT = "repeat"


@dataclass(frozen=True)
class CounterResult:
    event: CounterEvent
    lost: int = 0
    """Frames lost before this one (``gap`` only; modulo the counter's range)."""


# the results that carry nothing but their event, made once (the check runs per frame)
_FIRST = CounterResult(CounterEvent.FIRST)
_OK = CounterResult(CounterEvent.OK)
_REPEAT = CounterResult(CounterEvent.REPEAT)


def _check_modulo(modulo: int) -> int:
    if not isinstance(modulo, int) or isinstance(modulo, bool) or modulo < 2:
        raise ConfigError(f"counter modulo must be an int >= 2, got {modulo!r}")
    return modulo


class CounterGen:
    """The sender's rolling counter: ``next(gen)`` gives 0, 1, …, modulo-1, 0, …"""

    def __init__(self, modulo: int = 16, start: int = 0) -> None:
        self.modulo = _check_modulo(modulo)
        self._next = start % self.modulo

    def __iter__(self) -> CounterGen:
        return self

    def __next__(self) -> int:
        value = self._next
        self._next = (value + 1) % self.modulo
        return value

    def peek(self) -> int:
        """The value the next call will return."""
        return self._next


class CounterCheck:
    """The receiver's check of one message's rolling counter."""

    def __init__(self, modulo: int = 16) -> None:
        self.modulo = _check_modulo(modulo)
        self.last: int | None = None
        self.received = 0
        self.gaps = 0
        """Number of gap events."""
        self.lost = 0
        """Frames lost, summed over all gaps (a lower bound, see module doc)."""
        self.repeats = 0

    def reset(self) -> None:
        """Forget the last value (e.g. after the sender restarted); totals are kept."""
        self.last = None

    def check(self, value: int) -> CounterResult:
        """Record ``value`` and classify the step from the previous one."""
        value = int(value) % self.modulo
        last, self.last = self.last, value
        self.received += 1
        if last is None:
            return _FIRST
        step = (value - last) % self.modulo
        if step == 1:
            return _OK
        if step == 0:
            self.repeats += 1
            return _REPEAT
        self.gaps += 1
        self.lost += step - 1
        return CounterResult(CounterEvent.GAP, lost=step - 1)
