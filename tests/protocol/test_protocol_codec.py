"""rig.dbc and the codec: every message round-trips; strict encoding; decode rejects."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from guidectl.errors import ConfigError, ProtocolError
from guidectl.protocol import Codec, get_codec
from guidectl.protocol.codec import DECODE_REASONS, ENCODE_REASONS, MessageInfo, SignalInfo

CODEC = get_codec()
NAMES = CODEC.names

# The brief: names, IDs, directions, cycle times (ms; None = event only).
SPEC = {
    "SimControl": (0x03FC0680, "CTRL", None),
    "SimStatus": (0x03FC0688, "RIG", 10),
    "SimTruth": (0x03FC0689, "RIG", 1),
    "SimWeb": (0x03FC0690, "CTRL", None),
    "ActuatorCommand": (0x03FC06A0, "CTRL", 1),
    "ExciterCommand": (0x03FC06A8, "CTRL", 100),
    "EdgeSensor1": (0x03FC06B0, "RIG", 1),
    "EdgeSensor2": (0x03FC06B1, "RIG", 1),
    "EdgeSensor3": (0x03FC06B2, "RIG", 1),
    "EdgeSensor4": (0x03FC06B3, "RIG", 1),
    "SliderFeedback": (0x03FC06B8, "RIG", 1),
    "WebState": (0x03FC06C0, "RIG", 10),
    "CtrlHeartbeat": (0x03FC06D0, "CTRL", 100),
    "RigHeartbeat": (0x03FC06D1, "RIG", 100),
}


def raw_bounds(sig: SignalInfo) -> tuple[int, int]:
    """Raw integer range allowed by both the bit field and the DBC [min, max]."""
    lo_bits = -(2 ** (sig.length - 1)) if sig.is_signed else 0
    hi_bits = 2 ** (sig.length - 1) - 1 if sig.is_signed else 2**sig.length - 1
    lo = math.ceil(round((sig.minimum - sig.offset) / sig.scale, 6))
    hi = math.floor(round((sig.maximum - sig.offset) / sig.scale, 6))
    return max(lo, lo_bits), min(hi, hi_bits)


def signal_value(sig: SignalInfo) -> st.SearchStrategy:
    if sig.choices:
        return st.sampled_from(sorted(sig.choices.values()))
    lo, hi = raw_bounds(sig)
    return st.integers(lo, hi).map(lambda raw: raw * sig.scale + sig.offset)


@st.composite
def message_signals(draw: st.DrawFn, info: MessageInfo) -> dict:
    mux = next((s for s in info.signals if s.is_multiplexer), None)
    mux_id = None
    values: dict = {}
    if mux is not None:
        mux_id = draw(st.sampled_from(sorted(mux.choices)))
        values[mux.name] = mux.choices[mux_id]
    for sig in info.signals:
        if sig.is_multiplexer or (sig.multiplexer_ids and mux_id not in sig.multiplexer_ids):
            continue
        values[sig.name] = draw(signal_value(sig))
    return values


def valid_signals(name: str) -> dict:
    """A fixed valid signal dict (midpoints / first choice)."""
    info = CODEC.info(name)
    mux = next((s for s in info.signals if s.is_multiplexer), None)
    out = {}
    for sig in info.signals:
        if sig.multiplexer_ids and 0 not in sig.multiplexer_ids:
            continue
        if sig.choices:
            out[sig.name] = sig.choices[min(sig.choices)]
        else:
            out[sig.name] = sig.minimum
    if mux is not None:
        out[mux.name] = mux.choices[0]
    return out


# -- the DBC itself ------------------------------------------------------------------
def test_message_table_matches_the_spec():
    assert set(NAMES) == set(SPEC)
    for name, (frame_id, sender, cycle_ms) in SPEC.items():
        info = CODEC.info(name)
        assert info.frame_id == frame_id
        assert info.senders == (sender,)
        other = "RIG" if sender == "CTRL" else "CTRL"
        assert info.receivers == (other,)
        assert info.cycle_time_s == (None if cycle_ms is None else cycle_ms / 1000)
    assert CODEC.info("SimControl").send_type == "Event"


@pytest.mark.parametrize("name", NAMES)
def test_every_message_has_a_counter_and_fitting_ranges(name):
    info = CODEC.info(name)
    assert info.is_extended_id
    assert info.frame_id & ~0x7FF == 0x03FC0000
    assert 0x680 <= info.frame_id & 0x7FF <= 0x6DF
    assert info.counter_modulo in (16, 256)
    for sig in info.signals:
        assert sig.minimum is not None and sig.maximum is not None, sig.name
        lo, hi = raw_bounds(sig)
        # the DBC range is representable in the bit field, exactly
        assert lo * sig.scale + sig.offset == pytest.approx(sig.minimum), sig.name
        assert hi * sig.scale + sig.offset == pytest.approx(sig.maximum), sig.name
        if sig.choices:
            assert set(sig.choices) == set(range(int(sig.minimum), int(sig.maximum) + 1))


def test_edge_sensor_range_covers_the_proportional_band():
    # 4 in proportional band (thesis 4.7) = +-50.8 mm; the brief asks at least +-60000 um
    for name in ("EdgeSensor1", "EdgeSensor2", "EdgeSensor3"):
        pos = CODEC.info(name).signal("Position")
        assert pos.unit == "um" and pos.scale == 1
        assert pos.minimum <= -60000 and pos.maximum >= 60000
        status = CODEC.info(name).signal("Status")
        assert set(status.choices.values()) == {"valid", "saturated", "no_web", "fault"}


def test_enums_of_the_brief():
    assert set(CODEC.info("SliderFeedback").signal("Status").choices.values()) == {
        "ok",
        "left_limit",
        "right_limit",
        "fault",
    }
    assert set(CODEC.info("ActuatorCommand").signal("Mode").choices.values()) == {
        "off",
        "position",
        "velocity",
        "centre",
    }
    assert set(CODEC.info("SimControl").signal("FaultCode").choices.values()) == {
        "none",
        "sensor_silence",
        "sensor_stuck",
        "slider_stall",
        "actuator_saturation",
        "corrupt_frames",
        "link_drop",
        "rig_restart",
    }
    assert set(CODEC.info("ExciterCommand").signal("Target").choices.values()) == {
        "error_input_guide",
        "steering_guide",
    }


def test_codec_is_loaded_once():
    assert get_codec() is get_codec()


def test_bad_dbc_path_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError):
        Codec(tmp_path / "missing.dbc")


def _dbc(tmp_path, std_id: int):
    dbc = tmp_path / "mixed.dbc"
    dbc.write_text(
        'VERSION ""\n\nBS_:\n\nBU_: A\n\nBO_ 2147484672 Ext: 1 A\n'  # 0x80000000 | 0x400
        ' SG_ X : 0|8@1+ (1,0) [0|255] "" A\n\n'
        f'BO_ {std_id} Std: 1 A\n SG_ Y : 0|8@1+ (1,0) [0|255] "" A\n'
    )
    return dbc


def test_a_dbc_may_mix_standard_and_extended_ids(tmp_path):
    codec = Codec(_dbc(tmp_path, 0x401))
    assert [(m.name, m.frame_id, m.is_extended_id) for m in codec.messages] == [
        ("Ext", 0x400, True),
        ("Std", 0x401, False),
    ]
    assert codec.decode(0x400, b"\x01", is_extended_id=True)[0] == "Ext"
    assert codec.decode(0x401, b"\x01", is_extended_id=False)[0] == "Std"
    with pytest.raises(ProtocolError, match="unknown standard"):
        codec.decode(0x400, b"\x01", is_extended_id=False)


def test_one_number_for_a_standard_and_an_extended_message_is_refused(tmp_path):
    with pytest.raises(ConfigError, match="used twice"):
        Codec(_dbc(tmp_path, 0x400))


# -- round trips -----------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_round_trip_every_message(name, data):
    signals = data.draw(message_signals(CODEC.info(name)))
    frame_id, payload = CODEC.encode(name, signals)
    assert frame_id == CODEC.frame_id(name)
    assert len(payload) == CODEC.info(name).length
    got_name, got = CODEC.decode(frame_id, payload)
    assert got_name == name
    assert got.keys() == signals.keys()
    for key, value in signals.items():
        if isinstance(value, str):
            assert got[key] == value and type(got[key]) is str
        else:
            assert got[key] == pytest.approx(value, abs=1e-9), key


def test_known_payload():
    assert CODEC.encode(
        "EdgeSensor1", {"Position": -1234, "Status": "saturated", "Counter": 5}
    ) == (0x03FC06B0, bytes.fromhex("2EFB1F50"))


def test_module_level_helpers_use_the_packaged_dbc():
    from guidectl.protocol import decode, encode

    assert decode(*encode("WebState", {"Speed": 1500, "Tension": 12.3, "Counter": 0})) == (
        "WebState",
        {"Speed": 1500, "Tension": pytest.approx(12.3), "Counter": 0},
    )


def test_enum_as_raw_number_and_bool_are_accepted():
    _, payload = CODEC.encode(
        "ActuatorCommand",
        {"StrokeSetpoint": 1, "VelocityCommand": 0, "Enable": True, "Mode": 2, "Counter": 0},
    )
    assert CODEC.decode(CODEC.frame_id("ActuatorCommand"), payload)[1]["Mode"] == "velocity"


def test_non_integer_values_round_to_the_resolution():
    _, payload = CODEC.encode("EdgeSensor1", {"Position": 10.6, "Status": "valid", "Counter": 0})
    assert CODEC.decode(CODEC.frame_id("EdgeSensor1"), payload)[1]["Position"] == 11


# -- strict encoding -------------------------------------------------------------------
@pytest.mark.parametrize("name", NAMES)
def test_strict_encoding_rejects_out_of_range(name):
    info = CODEC.info(name)
    base = valid_signals(name)
    CODEC.encode(name, base)  # the base is valid
    for sig in info.signals:
        if sig.name not in base or sig.choices:
            continue
        for bad in (sig.minimum - sig.scale, sig.maximum + sig.scale):
            with pytest.raises(ProtocolError) as err:
                CODEC.encode(name, {**base, sig.name: bad})
            assert err.value.reason == "out_of_range", (sig.name, bad)


@pytest.mark.parametrize(
    ("change", "reason"),
    [
        (lambda s: s.pop("Counter"), "missing_signal"),
        (lambda s: s.update(Bogus=1), "unknown_signal"),
        (lambda s: s.update(Status="wobbly"), "bad_enum"),
        (lambda s: s.update(Status=9), "out_of_range"),
        (lambda s: s.update(Position=float("nan")), "out_of_range"),
        (lambda s: s.update(Position=float("inf")), "out_of_range"),
        (lambda s: s.update(Position=b"\x01"), "bad_type"),
        (lambda s: s.update(Position=None), "bad_type"),
    ],
)
def test_strict_encoding_reasons(change, reason):
    signals = {"Position": 0, "Status": "valid", "Counter": 0}
    change(signals)
    with pytest.raises(ProtocolError) as err:
        CODEC.encode("EdgeSensor1", signals)
    assert err.value.reason == reason
    assert reason in ENCODE_REASONS
    assert isinstance(err.value, ValueError)


def test_multiplexed_message_needs_the_selected_branch_only():
    base = {"Amplitude": 100, "Enable": 1, "Target": "steering_guide", "Counter": 1}
    CODEC.encode("ExciterCommand", {**base, "FrequencyRef": "fixed_hz", "FrequencyHz": 2.5})
    with pytest.raises(ProtocolError) as err:  # the other branch's signal as well
        CODEC.encode(
            "ExciterCommand",
            {**base, "FrequencyRef": "fixed_hz", "FrequencyHz": 2.5, "OmegaT1": 1.0},
        )
    assert err.value.reason == "unknown_signal"
    with pytest.raises(ProtocolError) as err:  # the selected branch missing
        CODEC.encode(
            "ExciterCommand", {**base, "FrequencyRef": "locked_omega_t1", "FrequencyHz": 2.5}
        )
    assert err.value.reason in ("missing_signal", "unknown_signal")
    with pytest.raises(ProtocolError) as err:
        CODEC.encode("ExciterCommand", {**base, "FrequencyRef": "sideways", "FrequencyHz": 1})
    assert err.value.reason == "bad_enum"


def test_unknown_message_name():
    with pytest.raises(ProtocolError) as err:
        CODEC.encode("NoSuchMessage", {})
    assert err.value.reason == "unknown_message"
    with pytest.raises(ProtocolError):
        CODEC.info("NoSuchMessage")


# -- decode rejects --------------------------------------------------------------------
@pytest.mark.parametrize(
    "frame_id",
    [0x000, 0x080, 0x100, 0x123, 0x6FF, 0x701, 0x7FF, 0x800, 0x03FC07FF, 0x03FC0100, 0x1FFFFFFF],
)
def test_decode_unknown_id(frame_id):
    with pytest.raises(ProtocolError) as err:
        CODEC.decode(frame_id, bytes(4))
    assert err.value.reason == "unknown_id"


def test_decode_a_known_id_with_the_wrong_id_format_is_unknown():
    frame_id, payload = CODEC.encode(
        "EdgeSensor1", {"Position": 0, "Status": "valid", "Counter": 0}
    )
    assert CODEC.decode(frame_id, payload, is_extended_id=True)[0] == "EdgeSensor1"
    assert CODEC.decode(frame_id, payload)[0] == "EdgeSensor1"  # no IDE flag to check
    for wrong in (frame_id, frame_id & 0x7FF, 0x100):  # as 11-bit: its number, its n, old ID
        with pytest.raises(ProtocolError) as err:
            CODEC.decode(wrong, payload, is_extended_id=False)
        assert err.value.reason == "unknown_id"


@pytest.mark.parametrize("name", NAMES)
def test_decode_wrong_dlc(name):
    frame_id, payload = CODEC.encode(name, valid_signals(name))
    for bad in (payload[:-1], payload + b"\x00", b""):
        with pytest.raises(ProtocolError) as err:
            CODEC.decode(frame_id, bad)
        assert err.value.reason == "bad_dlc"


@pytest.mark.parametrize(
    ("name", "payload", "reason"),
    [
        ("EdgeSensor1", bytes.fromhex("FFFF0700"), "out_of_range"),  # Position +524287 um
        ("EdgeSensor1", bytes.fromhex("00000800"), "out_of_range"),  # Position -524288 um
        ("EdgeSensor1", bytes.fromhex("00005000"), "bad_enum"),  # Status 5
        ("SliderFeedback", bytes.fromhex("0000F000"), "bad_enum"),  # Status 15
        ("WebState", bytes.fromhex("FFFF000000"), "out_of_range"),  # Speed 65535 mm/s
        ("ExciterCommand", bytes.fromhex("0000030000"), "undecodable"),  # FrequencyRef 3
        ("ActuatorCommand", bytes.fromhex("000000000E"), "bad_dlc"),
        ("ActuatorCommand", bytes.fromhex("00000000000E"), "bad_enum"),  # Mode 7
    ],
)
def test_decode_rejects_bad_values(name, payload, reason):
    with pytest.raises(ProtocolError) as err:
        CODEC.decode(CODEC.frame_id(name), payload)
    assert err.value.reason == reason
    assert reason in DECODE_REASONS


@settings(max_examples=300, deadline=None)
@given(
    frame_id=st.sampled_from(sorted(SPEC.values())).map(lambda v: v[0]),
    payload=st.binary(min_size=0, max_size=8),
)
def test_decode_never_raises_anything_but_protocol_error(frame_id, payload):
    try:
        name, signals = CODEC.decode(frame_id, payload)
    except ProtocolError as err:
        assert err.reason in DECODE_REASONS
    else:
        # whatever decodes re-encodes to the same payload (unused bits aside)
        assert CODEC.decode(*CODEC.encode(name, signals)) == (name, signals)
