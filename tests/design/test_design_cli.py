"""``guidectl design`` and the Design object (JSON, plot, bad input)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from guidectl.cli.design import parse_speed
from guidectl.cli.main import main
from guidectl.design import Controller, design_for_profile
from guidectl.errors import ConfigError
from guidectl.units import FT_PER_MIN

KEYS = ("phase_margin_deg", "gain_margin_db", "crossover_hz")


@pytest.mark.slow
def test_cli_json_keys(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["design", "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    d = json.loads(out[0])
    for k in (
        *KEYS,
        "zn_pid",
        "compensator",
        "step",
        "disturbance",
        "speed",
        "T1",
        "KL",
        "L_over_L1",
        "schedule",
    ):
        assert k in d, k
    for k in KEYS:
        assert isinstance(d["zn_pid"][k], float)
        assert isinstance(d[k], float)
    assert d["profile"] == "shelton1968"
    assert d["phase_margin_deg"] >= 45 and d["gain_margin_db"] >= 6
    # the crossover comes from the budget, which reports what binds there
    assert d["crossover_hz"] == pytest.approx(d["rule"]["crossover_hz"], rel=0.02)
    assert d["rule"]["binding"] in ("sampling", "margins", "robust", "rate", "noise")
    assert d["worst_case"]["worst_pm_deg"] >= 45 and d["worst_case"]["worst_gm_db"] >= 6
    assert set(d["worst_case"]["worst_pm_draw"]) == set(d["tolerances"])
    assert d["budget"]["noise_ok"] and d["budget"]["rate_ok"]
    assert set(d["controllers"]) == {"design", "pi-lead", "simc-pi", "zn-pid"}
    assert d["simc_pi"]["fopdt"]["theta"] > 0
    assert {"Kp", "Ti", "Ki", "lead_phase_deg", "Ta", "alpha", "prewarp"} <= set(d["compensator"])
    assert {"Kp", "Ti", "Td", "N"} <= set(d["zn_pid"]["compensator"]) and "Ku" in d["zn_pid"]
    for metrics in (d["step"], d["disturbance"], d["zn_pid"]["step"], d["zn_pid"]["disturbance"]):
        assert {"settling_time", "peak", "iae"} <= set(metrics)
    assert "overshoot_pct" in d["step"]
    assert d["schedule"]["worst_phase_margin_deg"] >= 45
    assert d["schedule"]["worst_gain_margin_db"] >= 6
    assert d["rate_check"]["ok"] is True


@pytest.mark.slow
def test_cli_speed_units_rig_plot_and_text(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    png = tmp_path / "loop.png"
    argv = ["design", "--rig", "shelton1968-oversteer", "--speed", "750 ft/min", "--json"]
    assert main([*argv, "--plot", str(png)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["speed"] == pytest.approx(750 * FT_PER_MIN)
    assert d["T1"] == pytest.approx(63 * 0.0254 / (750 * FT_PER_MIN))
    assert d["profile"] == "shelton1968-oversteer"
    assert png.stat().st_size > 20_000
    assert main(["design"]) == 0
    text = capsys.readouterr().out
    assert "zn-pid" in text and "PM deg" in text and "1 cycle delay" in text


@pytest.mark.parametrize(
    ("speed", "message"),
    [("-1", "error: speed:"), ("2000 ft/min", "error: speed:"), ("fast", "error: speed:")],
)
def test_cli_bad_speed_is_one_line(
    speed: str, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["design", "--speed", speed]) == 2
    err = capsys.readouterr().err
    assert err.startswith(message) and "Traceback" not in err


def test_cli_bad_rig_and_delay(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["design", "--rig", "nope"]) == 2
    assert "unknown rig profile" in capsys.readouterr().err
    assert main(["design", "--delay-cycles", "-1"]) == 2
    assert capsys.readouterr().err.startswith("error: delay_cycles:")


def test_parse_speed() -> None:
    assert parse_speed("7.62") == 7.62
    assert parse_speed("1500 ft/min") == pytest.approx(7.62)


@pytest.mark.parametrize("speed", [-1.0, 0.0, 7.8, float("inf")])
def test_design_for_profile_bad_speed_names_the_field(speed: float) -> None:
    # 7.8 m/s: beyond max_speed (7.62 m/s) and its 2 % speed tolerance (7.77 m/s)
    with pytest.raises(ConfigError, match="^speed:"):
        design_for_profile("shelton1968", speed)


def test_a_measured_speed_within_the_speed_tolerance_above_max_speed_is_designed_for() -> None:
    """A sweep on a rig whose drive runs 1 % fast at top speed measures 7.7 m/s."""
    assert design_for_profile("shelton1968", 7.7).to_dict()["speed"] == 7.7


def test_design_object(tmp_path: Path) -> None:
    d = design_for_profile("shelton1968", 3.0)
    data = d.to_dict()
    json.dumps(data, allow_nan=False)
    assert data["speed"] == 3.0
    assert d.design.margins.meets(45.0, 6.0)
    assert not d.zn.margins.meets(45.0, 6.0)
    for which, name in (
        ("design", "design"),
        ("pi-lead", "design"),
        ("zn-pid", "zn-pid"),
        ("simc-pi", "simc-pi"),
    ):
        ctrl = d.controller(which)
        assert isinstance(ctrl, Controller) and ctrl.name == name
        assert ctrl.limits == (-d.profile.guide_max_stroke, d.profile.guide_max_stroke)
    with pytest.raises(ConfigError, match="^controller:"):
        d.controller("lqr")
    out = d.plot(tmp_path / "d.png")
    assert out.stat().st_size > 20_000
    # below crawl the schedule reaches down to the requested speed
    slow = design_for_profile("shelton1968", 0.5, points=3)
    assert slow.schedule.speeds[0] == pytest.approx(0.5)
    assert slow.design.margins.meets(45.0, 6.0)


def test_cli_bad_tolerances_and_shares_are_named(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["design", "--tolerances", "modulus=0.1,bogus=2"]) == 2
    assert "tolerances:" in capsys.readouterr().err
    assert main(["design", "--tolerances", "modulus=1.5"]) == 2
    assert "tolerances.modulus" in capsys.readouterr().err
    assert main(["design", "--noise-share", "0"]) == 2
    assert "noise_share" in capsys.readouterr().err
