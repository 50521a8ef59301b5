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
