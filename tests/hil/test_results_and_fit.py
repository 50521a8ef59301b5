"""Result files, SweepResult and the fit, on synthetic sweeps (no rig)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import control
import numpy as np
import pytest

from guidectl.errors import ConfigError, ExperimentError
from guidectl.rig import load_profile
from hil.fit import fit_sweep
from hil.sweep_results import ResultWriter, SweepResult
from hil.theory import WebParameters, web_response


def _synthetic(
    experiment: str,
    params: WebParameters,
    wT1: list[float],
    *,
    noise: float = 0.0,
    seed: int = 0,
    profile: str = "shelton1968",
) -> SweepResult:
    """A sweep whose points are the theory itself (optionally with random errors)."""
    rng = np.random.default_rng(seed)
    prof = load_profile(profile)
    omega = np.array(wT1) / params.T1
    H = web_response(experiment, omega, params, 2)
    if noise:
        H = H * np.exp(rng.normal(0, noise, H.size) + 1j * rng.normal(0, noise, H.size))
    speed = prof.spans_entering / params.T1
    header = {
        "experiment": experiment,
        "rig": {
            "KL": params.KL,
            "T1_s": params.T1,
            "L_over_L1": params.L_over_L1,
            "speed_m_s": speed,
            "tension_N": prof.machine_tension,
        },
        "start": {"speed_m_s": speed, "tension_N": prof.machine_tension},
        "theory": {"KL": 5.0, "T1_s": 0.3, "L_over_L1": 1.0, "shear": 0.0},
        "web": {
            "span_m": prof.spans_entering,
            "I_m4": prof.web_thickness * prof.web_width**3 / 12,
            "thickness_m": prof.web_thickness,
            "width_m": prof.web_width,
            "material_modulus_Pa": prof.web_modulus,
        },
    }
    points: list[dict[str, Any]] = []
    for i, (w, h) in enumerate(zip(omega, H, strict=True)):
        points.append(
            {
                "index": i,
                "wT1": w * params.T1,
                "freq_hz": w / (2 * math.pi),
                "omega_rad_s": w,
                "mag": abs(h),
                "phase_deg": math.degrees(np.angle(h)),
                "theory_mag": abs(h),
                "theory_phase_deg": math.degrees(np.angle(h)),
                "err_db": 0.0,
                "err_deg": 0.0,
                "mag_err_db": 8.686 * noise,
            }
        )
    return SweepResult(header, points)


def test_fit_recovers_exact_parameters_without_a_prior() -> None:
    truth = WebParameters(KL=9.6, T1=0.21, L_over_L1=3.48)
    res = _synthetic("steering-guide", truth, [0.25, 0.5, 1, 2, 4, 8])
    fit = fit_sweep(res)
    assert fit.success
    assert fit["KL"] == pytest.approx(9.6, rel=1e-5)
    assert fit["T1"] == pytest.approx(0.21, rel=1e-6)
    assert fit["L_over_L1"] == pytest.approx(3.48, rel=1e-6)
    assert fit.parameters["KL"].rel_error == pytest.approx(0.0, abs=1e-5)
    # implied: E I = T (L/KL)^2 and V = L/T1 give back the profile's web
    prof = load_profile("shelton1968")
    span = prof.entering_span()
    ei = prof.machine_tension * (prof.spans_entering / 9.6) ** 2
    assert fit.implied["EI_N_m2"]["value"] == pytest.approx(ei, rel=1e-4)
    assert fit.implied["E_Pa"]["value"] == pytest.approx(ei / span.inertia, rel=1e-4)
    assert fit.implied["speed_m_s"]["value"] == pytest.approx(prof.spans_entering / 0.21, rel=1e-5)
    assert fit.implied["L1_m"]["value"] == pytest.approx(prof.spans_entering / 3.48, rel=1e-5)


def test_fit_fixed_roller_with_shear_and_confidence_intervals() -> None:
    truth = WebParameters(KL=2.0, T1=0.1, shear=0.15)
    res = _synthetic("fixed-roller", truth, [0.25, 0.5, 1, 2, 4, 8, 16])
    fit = fit_sweep(res, shear=True)
    assert fit["KL"] == pytest.approx(2.0, rel=1e-4)
    assert fit["shear"] == pytest.approx(0.15, rel=1e-3)
    assert "G_Pa" in fit.implied
    # with random errors of 1 %, the 95 % intervals cover the truth (and are not huge)
    covered = 0
    for seed in range(20):
        noisy = _synthetic(
            "fixed-roller", WebParameters(9.6, 0.21), [0.25, 0.5, 1, 2, 4, 8], noise=0.01, seed=seed
        )
        f = fit_sweep(noisy, floor=1e-6)
        lo, hi = f.parameters["KL"].ci
        covered += lo <= 9.6 <= hi
        assert hi / lo < 1.5
    assert covered >= 16


def test_fit_rejects_what_it_cannot_fit() -> None:
    res = _synthetic("fixed-roller", WebParameters(9.6, 0.21), [1.0])
    with pytest.raises(ExperimentError):
        fit_sweep(res)
    res.header["experiment"] = "closed-loop"
    with pytest.raises(ConfigError):
        fit_sweep(res)


def test_sweep_result_is_python_control_like(tmp_path: Path) -> None:
    res = _synthetic("fixed-roller", WebParameters(9.6, 0.21), [0.5, 2.0, 8.0])
    mag, phase, omega = res
    assert np.allclose(mag, np.abs(res.response))
    assert np.allclose(phase, np.angle(res.response))
    frd = res.to_frd()
    assert isinstance(frd, control.FrequencyResponseData)
    assert np.allclose(frd.omega, omega)
    assert np.allclose(frd.complex.ravel(), res.response)
    assert np.allclose(res.to_frd("theory").complex.ravel(), res.theory)
    assert len(res) == 3
    with pytest.raises(ConfigError):
        res.to_frd("nonsense")
    png = res.plot(tmp_path / "b.png")
    assert png.stat().st_size > 10_000


def test_writer_resume_and_refusals(tmp_path: Path) -> None:
    header = {"experiment": "fixed-roller", "plan": {"a": 1}, "x": math.nan}
    w = ResultWriter(tmp_path)
    w.start(header)
    w.point({"index": 0, "mag": 1.0, "notes": ["a", "b"], "bad": math.inf})
    w.stop("interrupted")
    doc = json.loads((tmp_path / "sweep.json").read_text())
    assert doc["status"] == "interrupted" and doc["points"][0]["bad"] is None
    assert doc["header"]["x"] is None
    lines = (tmp_path / "points.csv").read_text().splitlines()
    assert lines[0].startswith("# experiment:") and lines[-1].startswith("0,")
    with pytest.raises(ConfigError, match="already holds"):
        ResultWriter(tmp_path).start(header)
    with pytest.raises(ConfigError, match="planned differently"):
        ResultWriter(tmp_path, resume=True).start({**header, "plan": {"a": 2}})
    w2 = ResultWriter(tmp_path, resume=True)
    w2.start(header)
    w2.point({"index": 1, "mag": 0.5})
    w2.stop("complete")
    res = SweepResult.load(tmp_path)
    assert [p["index"] for p in res.points] == [0, 1] and res.status == "complete"
    rows = [ln for ln in (tmp_path / "points.csv").read_text().splitlines() if ln[:1].isdigit()]
    assert len(rows) == 2
    assert len(json.loads((tmp_path / "sweep.json").read_text())["history"]) == 2
    with pytest.raises(ExperimentError):
        SweepResult.load(tmp_path / "nowhere")
