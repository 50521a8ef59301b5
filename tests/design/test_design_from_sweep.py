"""Design from measurement: the fitted web replaces the nominal one; the autotune's
profile writer and its achieved-margin reading (against python-control's margins)."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from guidectl.design import profile_from_fit
from guidectl.errors import ConfigError
from guidectl.rig import load_profile
from hil.autotune import achieved_margins, write_fitted_profile
from hil.sweep_results import SweepResult


def test_profile_from_fit_takes_the_fitted_modulus() -> None:
    p = load_profile()
    fit = {"success": True, "implied": {"E_Pa": {"value": 1.1 * p.web_modulus}}}
    q = profile_from_fit(p, fit)
    assert q.web_modulus == pytest.approx(1.1 * p.web_modulus)
    kl_fitted = q.entering_span().KL
    assert kl_fitted == pytest.approx(p.entering_span().KL / math.sqrt(1.1))
    with pytest.raises(ConfigError, match="^from-sweep:"):
        profile_from_fit(p, {"success": True, "implied": {}})
    with pytest.raises(ConfigError, match="^from-sweep:"):
        profile_from_fit(p, {"success": False, "implied": {"E_Pa": {"value": 1e9}}})


def test_fitted_profile_round_trips(tmp_path) -> None:
    p = load_profile("shelton1968-oversteer")
    path = write_fitted_profile("shelton1968-oversteer", 4.0e9, tmp_path / "p.toml", "test")
    q = load_profile(path)
    assert q.web_modulus == pytest.approx(4.0e9)
    assert q.rig_name == "shelton1968-oversteer-autotuned"
    # everything else as it was
    assert (q.spans_entering, q.servo_corner_frequency, q.machine_speed) == (
        p.spans_entering,
        p.servo_corner_frequency,
        p.machine_speed,
    )


def test_achieved_margins_match_python_control() -> None:
    # a known loop: L = 40 / (s (s/30 + 1)(s/200 + 1)), sampled at a few points
    L = control.tf([40.0], np.polymul([1.0, 0.0], np.polymul([1 / 30, 1.0], [1 / 200, 1.0])))
    gm, pm, _, _, wc, _ = control.stability_margins(L)
    fc = wc / (2 * math.pi)
    pts = []
    for i, r in enumerate((0.5, 0.8, 0.95, 1.05, 1.3, 2.0)):
        f = r * fc
        h = complex(L(1j * 2 * math.pi * f))
        pts.append(
            {"index": i, "freq_hz": f, "mag": abs(h), "phase_deg": math.degrees(np.angle(h))}
        )
    got = achieved_margins(SweepResult({"experiment": "closed-loop"}, pts))
    assert got["crossover_hz"] == pytest.approx(fc, rel=0.01)
    assert got["phase_margin_deg"] == pytest.approx(pm, abs=0.5)


# -- the rig the sweep ran on -------------------------------------------------------------
def _sweep_dir(tmp_path, profile_name: str):
    import json

    d = tmp_path / "sweep"
    d.mkdir()
    header = {"experiment": "steering-guide", "profile": load_profile(profile_name).header()}
    (d / "sweep.json").write_text(json.dumps({"header": header, "points": []}))
    return d


@pytest.mark.parametrize("name", ["shelton1968", "shelton1968-oversteer"])
def test_a_profile_round_trips_through_its_header(name: str) -> None:
    import json

    from guidectl.rig.profile import RigProfile

    p = load_profile(name)
    assert RigProfile.from_header(json.loads(json.dumps(p.header()))) == p


def test_design_from_sweep_takes_the_sweeps_rig_and_refuses_another(tmp_path) -> None:
    from guidectl.cli.design import _sweep_profile
    from guidectl.errors import RigProfileError

    d = _sweep_dir(tmp_path, "shelton1968-oversteer")
    swept = _sweep_profile(str(d), None)
    assert swept.rig_name == "shelton1968-oversteer"
    assert swept.L_over_L1 == pytest.approx(load_profile("shelton1968-oversteer").L_over_L1)
    assert _sweep_profile(str(d), "shelton1968-oversteer") == swept
    with pytest.raises(ConfigError, match=r"ran on rig 'shelton1968-oversteer'.*differs in"):
        _sweep_profile(str(d), "shelton1968")
    # a header without a profile, a broken one, no sweep.json: one clear error each
    (d / "sweep.json").write_text('{"header": {"profile": {"rig_name": "x"}}}')
    with pytest.raises(RigProfileError, match="has no 'rig_description'"):
        _sweep_profile(str(d), None)
    (d / "sweep.json").write_text("{not json")
    with pytest.raises(ConfigError, match="cannot read"):
        _sweep_profile(str(d), None)
    with pytest.raises(ConfigError, match="cannot read"):
        _sweep_profile(str(tmp_path / "nowhere"), None)
