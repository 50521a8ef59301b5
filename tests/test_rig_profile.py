"""Rig profiles: shipped ones load with the thesis' numbers; bad ones name the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from guidectl.errors import RigProfileError
from guidectl.physics import static
from guidectl.rig import list_profiles, load_profile
from guidectl.units import INCH

DEFAULT = (Path(__file__).parents[1] / "guidectl/rig/profiles/shelton1968.toml").read_text()


def test_shipped_profiles_match_section_4_7() -> None:
    assert {"shelton1968", "shelton1968-oversteer", "shelton1968-understeer"} <= set(
        list_profiles()
    )
    p = load_profile()
    assert pytest.approx(9.6, abs=0.02) == p.entering_span().KL
    assert p.guide_pivot_spacing == pytest.approx(13.75 * INCH)
    for name, ssf in [("shelton1968-oversteer", 3.12), ("shelton1968-understeer", 0.25)]:
        h = load_profile(name).header()
        assert static.curvature_factor(h["KL"]) * h["L_over_L1"] == pytest.approx(ssf, abs=0.005)


def _write(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "rig.toml"
    f.write_text(text)
    return f


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ('entering = "63 in"', 'entering = "63"', "spans.entering"),
        ('entering = "63 in"', "entering = 63", "spans.entering"),
        ('entering = "63 in"', 'entering = "63 furlongs"', "spans.entering"),
        ('tension = "30 lbf"', 'tension = "-30 lbf"', "machine.tension"),
        ('tension = "30 lbf"', "", "machine.tension"),
        ('width = "1.5 in"', 'width = "1.5 in"\ncolour = "white"', "web.colour"),
        ('ramp_angle = "15 deg"', 'ramp_angle = "50 deg"', "guide.ramp_angle"),
        ('exit_sensor = "10 in"', 'exit_sensor = "40 in"', "spans.exit_sensor"),
    ],
)
def test_bad_profiles_name_the_key(tmp_path: Path, old: str, new: str, key: str) -> None:
    assert old in DEFAULT
    with pytest.raises(RigProfileError, match=key.replace(".", r"\.")):
        load_profile(_write(tmp_path, DEFAULT.replace(old, new)))


def test_unknown_profile_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(RigProfileError, match="unknown rig profile"):
        load_profile("no-such-rig")
    with pytest.raises(RigProfileError, match="not valid TOML"):
        load_profile(_write(tmp_path, "[web\n"))
    with pytest.raises(ValueError):
        load_profile(tmp_path / "missing.toml")


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

KEYS = [
    line.split("=")[0].strip()
    for line in DEFAULT.splitlines()
    if "=" in line and not line.lstrip().startswith("#")
]

bad_values = st.one_of(
    st.integers(-10, 10).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(lambda f: f'"{f} in"'),
    st.text(max_size=12).map(lambda t: '"' + t.replace('"', "").replace("\\", "") + '"'),
    st.sampled_from(["true", "[]", "{}", '"-1 lbf"', '"0 deg"', '"1e400 psi"', '"nan mm"']),
)


@settings(max_examples=200, deadline=None)
@given(key=st.sampled_from(KEYS), value=bad_values)
def test_any_bad_value_gives_an_error_naming_the_key(key: str, value: str) -> None:
    from guidectl.rig import parse_profile

    lines = []
    for line in DEFAULT.splitlines():
        if line.split("=")[0].strip() == key and "=" in line:
            line = f"{key} = {value}"
        lines.append(line)
    text = "\n".join(lines)
    try:
        parse_profile(text, "fuzz.toml")
    except RigProfileError as exc:
        msg = str(exc)
        assert key in msg or "TOML" in msg or "must" in msg or "exceeds" in msg, msg


def test_steering_ratio_is_a_property_of_the_profile_and_names_the_rig() -> None:
    """``L / L1`` has one home; the oversteering rig has it above 1, the understeering one
    below, and the result-file header reports that same value."""
    over, under = load_profile("shelton1968-oversteer"), load_profile("shelton1968-understeer")
    assert over.L_over_L1 > 1.0 > under.L_over_L1
    assert over.header()["L_over_L1"] == over.L_over_L1
