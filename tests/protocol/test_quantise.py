"""Codec.quantise: decode(encode(x)) without the bits -- against the real round trip."""

from __future__ import annotations

import random

import pytest

from guidectl.errors import ProtocolError
from guidectl.protocol.codec import get_codec

CODEC = get_codec()


def _random_signals(name: str, rng: random.Random) -> dict[str, object]:
    out: dict[str, object] = {}
    for sig in CODEC.info(name).signals:
        if sig.choices:
            out[sig.name] = rng.choice(sorted(sig.choices.values()))
        else:
            lo = sig.minimum if sig.minimum is not None else -1e3
            hi = sig.maximum if sig.maximum is not None else 1e3
            v = rng.uniform(lo, hi)
            out[sig.name] = round(v) if sig.scale == 1 and rng.random() < 0.5 else v
    return out


@pytest.mark.parametrize(
    "name", [m.name for m in CODEC.messages if not any(s.is_multiplexer for s in m.signals)]
)
def test_quantise_is_the_round_trip_bit_for_bit(name: str) -> None:
    rng = random.Random(name)
    for _ in range(300):
        signals = _random_signals(name, rng)
        expected = CODEC.decode(*CODEC.encode(name, signals))[1]
        got = CODEC.quantise(name, signals)
        assert got == expected
        assert {k: type(v) for k, v in got.items()} == {k: type(v) for k, v in expected.items()}


def test_quantise_refuses_what_encode_refuses() -> None:
    good = {"StrokeSetpoint": 10.0, "VelocityCommand": 0, "Enable": 1, "Mode": "position"}
    for bad, reason in (
        ({**good, "Counter": 1, "StrokeSetpoint": 1e12}, "out_of_range"),
        ({**good, "Counter": 1, "Mode": "sideways"}, "bad_enum"),
        (good, "missing_signal"),
        ({**good, "Counter": 1, "Extra": 1}, "unknown_signal"),
    ):
        with pytest.raises(ProtocolError) as enc:
            CODEC.encode("ActuatorCommand", bad)
        with pytest.raises(ProtocolError) as q:
            CODEC.quantise("ActuatorCommand", bad)
        assert q.value.reason == enc.value.reason == reason


def test_multiplexed_message_takes_the_round_trip() -> None:
    from guidectl.protocol.messages import SimControl

    signals = SimControl.advance(5000, 3).to_signals()
    assert (
        CODEC.quantise("SimControl", signals)
        == CODEC.decode(*CODEC.encode("SimControl", signals))[1]
    )
