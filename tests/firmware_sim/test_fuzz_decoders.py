"""Every decoder of both sides of the link, fuzzed with hypothesis: nothing raises."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_sim.fuzzing import FuzzTargets, biased_raws, fuzz_id_bytes, structured_frame
from guidectl.protocol.codec import get_codec
from guidectl.protocol.framing import encode_frame

pytestmark = pytest.mark.timeout(120)

SETTINGS = settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@pytest.fixture(scope="module")
def targets() -> Iterator[FuzzTargets]:
    t = FuzzTargets()
    yield t
    t.close()


IDS = sorted(m.frame_id for m in get_codec().messages)
frames = st.tuples(
    st.one_of(st.sampled_from(IDS).map(fuzz_id_bytes), st.binary(min_size=2, max_size=2)),
    st.binary(max_size=9),
).map(lambda t: t[0] + t[1])


# well-formed frames with arbitrary raw signal values: these get past the decoder and
# reach the code that acts on the message (hypothesis favours small values and edges)
semantic_frames = st.one_of(
    st.builds(structured_frame, st.sampled_from(IDS), st.lists(st.integers(0, 2**32), min_size=8)),
    st.builds(
        lambda fid, rng: structured_frame(fid, biased_raws(fid, rng)),
        st.sampled_from(IDS),
        st.randoms(use_true_random=False),
    ),
)


@pytest.mark.parametrize("name", ["dbc_decode", "rig_node_frame", "link_frame"])
@SETTINGS
@given(data=st.one_of(frames, semantic_frames))
def test_can_frame_decoders_never_raise(targets: FuzzTargets, name: str, data: bytes) -> None:
    reason = targets.targets[name](data)
    assert isinstance(reason, str) and reason


def test_fault_channel_beyond_the_sensors_is_refused(targets: FuzzTargets) -> None:
    """Regression (found by the fuzzer in CI): inject sensor_stuck on FaultChannel 5."""
    frame = fuzz_id_bytes(get_codec().frame_id("SimControl")) + bytes.fromhex("2100000000050000")
    assert targets.rig_node_frame(frame) == "out_of_range"
    assert targets.dbc_decode(frame) == "out_of_range"


@SETTINGS
@given(
    data=st.one_of(
        st.binary(max_size=40),
        st.builds(
            lambda f, i, b: bytearray(f[:i] + bytes([b]) + f[i + 1 :]),
            st.just(encode_frame(1, get_codec().frame_id("EdgeSensor3"), bytes(4))[:-1]),
            st.integers(0, 8),
            st.integers(0, 255),
        ),
    )
)
def test_serial_framing_never_raises(targets: FuzzTargets, data: bytes) -> None:
    assert targets.serial_framing(bytes(data))


slcan_lines = st.one_of(
    st.binary(max_size=30),
    st.builds(
        lambda c, ident, dlc, payload: f"{c}{ident}{dlc}{payload}".encode(),
        st.sampled_from("tTrRx"),
        st.text("0123456789ABCDEFG", max_size=9),
        st.text("0123456789AB", max_size=2),
        st.text("0123456789abcdefXZ", max_size=18),
    ),
)


@SETTINGS
@given(line=slcan_lines)
def test_slcan_adapter_never_raises(targets: FuzzTargets, line: bytes) -> None:
    assert targets.slcan_line(line)


socketcand_text = st.one_of(
    st.text(max_size=60),
    st.builds(
        lambda cmd, rest: f"< {cmd} {rest} >",
        st.sampled_from(["send", "open", "rawmode", "echo", "frame", "bogus", ""]),
        st.text(max_size=30),
    ),
)


@SETTINGS
@given(text=socketcand_text)
def test_socketcand_server_never_raises(targets: FuzzTargets, text: str) -> None:
    assert targets.socketcand_text(text.encode("utf-8", "replace"))
