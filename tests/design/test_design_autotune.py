"""``hil autotune`` end to end on the virtual rig (cross-process, lockstep): a rig whose web
is 10 % stiffer than the shipped profile's, fitted from its own sweep, designed, verified."""

from __future__ import annotations

import json
import re
from importlib import resources

import pytest

from guidectl.design import design_for_profile
from guidectl.rig import load_profile
from hil.autotune import autotune


@pytest.mark.integration
@pytest.mark.timeout(1200)
def test_autotune_recovers_a_stiffer_web_and_meets_its_prediction(tmp_path) -> None:
    text = (resources.files("guidectl.rig") / "profiles" / "shelton1968.toml").read_text()
    stiff, n = re.subn(r'modulus = "510000 psi"', 'modulus = "561000 psi"', text)
    assert n == 1
    rig = tmp_path / "stiff.toml"
    rig.write_text(stiff)
    res = autotune(tmp_path / "at", rig=str(rig), seed=3, points=(0.5, 1.0, 2.0, 4.0, 8.0))
    d = json.loads((tmp_path / "at" / "autotune.json").read_text())
    assert d["passed"] and res.passed, d["checks"]
    # the truth is what the rig process reports it ran with, not what we computed
    assert res.fit["KL"] == pytest.approx(res.truth["KL"], rel=0.02)
    assert res.fit["T1"] == pytest.approx(res.truth["T1_s"], rel=0.02)
    assert res.fit["E_Pa"] == pytest.approx(load_profile(rig).web_modulus, rel=0.05)
    # the written profile is one the loop can run with, and designs the predicted loop
    prof = load_profile(res.profile_path)
    m = design_for_profile(prof).design.margins
    assert m.crossover_hz == pytest.approx(res.predicted["crossover_hz"], rel=1e-6)
    assert abs(res.achieved["crossover_hz"] / m.crossover_hz - 1) <= 0.10
    assert abs(res.achieved["phase_margin_deg"] - m.phase_margin_deg) <= 5.0


@pytest.mark.integration
@pytest.mark.timeout(1200)
def test_autotune_on_the_machine_rig_recovers_its_drawn_truth_and_meets_its_prediction(
    tmp_path,
) -> None:
    """The ``machine`` rig draws its web and drive off the nominal profile (seed 3) and has
    what the design model leaves out (drive friction and backlash, lagging heads, web
    mass): the fit must find the drawn KL and T1 within 2 %, and the closed loop designed
    from it must reach the predicted crossover within 10 % and phase margin within 5 deg."""
    res = autotune(tmp_path / "at", seed=3, fidelity="machine", points=(0.5, 1.0, 2.0, 4.0, 8.0))
    nominal_KL = load_profile("shelton1968").entering_span().KL
    assert res.truth["KL"] != pytest.approx(nominal_KL, rel=0.02)  # the rig is mismatched
    assert res.passed, res.checks
    assert res.fit["KL"] == pytest.approx(res.truth["KL"], rel=0.02)
    assert res.fit["T1"] == pytest.approx(res.truth["T1_s"], rel=0.02)
    assert abs(res.achieved["crossover_hz"] / res.predicted["crossover_hz"] - 1) <= 0.10
    assert abs(res.achieved["phase_margin_deg"] - res.predicted["phase_margin_deg"]) <= 5.0
