"""Rolling counters: generation and gap / repeat detection."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from guidectl.errors import ConfigError
from guidectl.protocol.counters import CounterCheck, CounterEvent, CounterGen


def test_gen_wraps():
    gen = CounterGen(16, start=14)
    assert [next(gen) for _ in range(4)] == [14, 15, 0, 1]
    assert gen.peek() == 2


def test_check_classifies_steps():
    check = CounterCheck(16)
    assert check.check(15).event is CounterEvent.FIRST
    assert check.check(0).event is CounterEvent.OK  # wrap
    assert check.check(0).event is CounterEvent.REPEAT
    result = check.check(4)
    assert result.event is CounterEvent.GAP and result.lost == 3
    assert (check.received, check.gaps, check.lost, check.repeats) == (4, 1, 3, 1)
    check.reset()
    assert check.check(9).event is CounterEvent.FIRST
    assert check.lost == 3  # totals survive a reset


@pytest.mark.parametrize("modulo", [0, 1, -4, 2.5, True])
def test_bad_modulo(modulo):
    with pytest.raises(ConfigError):
        CounterCheck(modulo)
    with pytest.raises(ConfigError):
        CounterGen(modulo)


@given(
    modulo=st.sampled_from([16, 256]),
    start=st.integers(0, 255),
    drops=st.lists(st.integers(0, 14), min_size=1, max_size=50),
)
def test_lost_frames_are_counted_while_gaps_are_shorter_than_the_modulo(modulo, start, drops):
    gen = CounterGen(modulo, start)
    check = CounterCheck(modulo)
    check.check(next(gen))
    for n in drops:
        for _ in range(n):
            next(gen)  # lost on the wire
        check.check(next(gen))
    assert check.lost == sum(drops)
    assert check.gaps == sum(1 for n in drops if n)
    assert check.repeats == 0
