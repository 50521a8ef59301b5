"""Acceptance on the virtual rig, at reduced size (docs/hil.md has the full reproduction).

* noise-free second-order rig: every point within 0.2 dB and 2 deg of Eq. 4.2.7 / 4.4.4;
* default sensor noise (25 um): within 0.5 dB and 5 deg with <= 20 integration cycles;
* ``--fidelity numeric`` (the span's boundary-value problem solved at every step)
  agrees with the second-order theory to the noise-free tolerance;
* ``hil fit`` recovers the true KL, T1 and L/L1 within 2 %;
* the closed loop's L, S and T agree with the design's prediction.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil import SweepResult, fit_sweep, sweep
from hil.sweep_results import POINT_COLUMNS, SweepPoint

pytestmark = pytest.mark.slow

POINTS = (0.5, 1.0, 2.0, 4.0, 8.0)
SHORT = (0.5, 2.0, 8.0)
HIGH = (1.0, 4.0, 8.0)

RIGS = (
    ("shelton1968", {}),
    ("shelton1968-oversteer", {}),
    ("shelton1968-understeer", {}),
    ("shelton1968", {"noise": True, "seed": 3}),
    ("shelton1968-oversteer", {"fidelity": "numeric"}),
)  # (the real-time rig is started by its test, last: it streams frames all the time)


@pytest.fixture(scope="module", autouse=True)
def _rigs(rig_factory: Any) -> None:
    rig_factory.prestart(*RIGS)


def _sweep(rig: Any, experiment: str, points: tuple[float, ...], out: Path, **kw: Any):
    return sweep(
        experiment,
        out,
        rig=rig.profile,
        points=points,
        link=rig.link,
        rig_info=rig.info,
        clock=rig.clock,
        plot=False,
        **kw,
    )


@pytest.fixture(scope="module")
def fixed_quiet(rig_factory: Any, tmp_path_factory: Any) -> SweepResult:
    return _sweep(rig_factory("shelton1968"), "fixed-roller", POINTS, tmp_path_factory.mktemp("f"))


@pytest.fixture(scope="module")
def over_quiet(rig_factory: Any, tmp_path_factory: Any) -> SweepResult:
    rig = rig_factory("shelton1968-oversteer")
    return _sweep(rig, "steering-guide", POINTS, tmp_path_factory.mktemp("o"))


def _worst(res: SweepResult) -> tuple[float, float]:
    e_db, e_deg = res.errors()
    assert np.all(np.isfinite(e_db)) and np.all(np.isfinite(e_deg))
    return float(np.max(np.abs(e_db))), float(np.max(np.abs(e_deg)))


def test_fixed_roller_noise_free_follows_4_2_7(fixed_quiet: SweepResult) -> None:
    res = fixed_quiet
    assert res.status == "complete" and len(res) == len(POINTS)
    assert np.allclose(res.wT1, POINTS, rtol=2e-3)  # converted with the measured speed
    db, deg = _worst(res)
    assert db < 0.2 and deg < 2.0
    # ... and not the first-order theory (3.2.3): 4.2.7 is what is confirmed
    ph1 = res.column("theory1_phase_deg")
    assert abs(res.column("phase_deg")[-1] - ph1[-1]) > 30.0  # -120 deg against -83 deg
    assert all(p["settled"] and p["coherence"] > 0.999999 for p in res.points)
    assert min(p["amplitude_m"] for p in res.points) >= 1e-3  # above the 1 um quantisation
    assert res.header["rig"]["KL"] == pytest.approx(9.6, abs=0.01)


def test_steering_guide_oversteer_follows_4_4_4(over_quiet: SweepResult) -> None:
    res = over_quiet
    db, deg = _worst(res)
    assert db < 0.2 and deg < 2.0
    assert res.header["theory"]["Kc_L_over_L1"] == pytest.approx(3.12, abs=0.01)
    # Eq. 4.7.1: the measured relative response plus one is the response
    for p in res.points:
        rel = p["rel_mag"] * np.exp(1j * math.radians(p["rel_phase_deg"]))
        h = p["mag"] * np.exp(1j * math.radians(p["phase_deg"]))
        assert rel + 1 == pytest.approx(h, rel=1e-9)


def test_steering_guide_understeer_follows_4_4_4(rig_factory: Any, tmp_path: Path) -> None:
    res = _sweep(rig_factory("shelton1968-understeer"), "steering-guide", SHORT, tmp_path)
    assert res.header["theory"]["Kc_L_over_L1"] == pytest.approx(0.25, abs=0.005)
    db, deg = _worst(res)
    assert db < 0.2 and deg < 2.0


def test_default_noise_within_half_a_db_and_5_deg(rig_factory: Any, tmp_path: Path) -> None:
    rig = rig_factory("shelton1968", noise=True, seed=3)
    res = _sweep(rig, "fixed-roller", HIGH, tmp_path)
    assert res.header["rig"]["noise"] is True
    db, deg = _worst(res)
    assert db < 0.5 and deg < 5.0
    assert max(p["cycles"] for p in res.points) <= 20
    assert all(0.99 < p["coherence"] < 1.0 for p in res.points)
    err = res.column("mag_err_db")
    assert np.all(err > 0) and np.all(np.abs(res.errors()[0]) < 5 * err + 0.02)


def test_numeric_fidelity_agrees_with_second_order_theory(rig_factory: Any, tmp_path: Path) -> None:
    rig = rig_factory("shelton1968-oversteer", fidelity="numeric")
    res = _sweep(rig, "steering-guide", HIGH, tmp_path)
    assert res.header["rig"]["fidelity"] == "numeric"
    db, deg = _worst(res)
    assert db < 0.2 and deg < 2.0


def test_fit_recovers_the_true_web(fixed_quiet: SweepResult, over_quiet: SweepResult) -> None:
    for res in (fixed_quiet, over_quiet):
        truth = res.header["rig"]
        fit = fit_sweep(res)
        # the rig's 0.5 ms plant step is a 0.25 ms lead of the output channel: the fit's
        # skew term finds it, and the web comes out almost exactly
        assert fit["skew"] == pytest.approx(2.5e-4, rel=0.05)
        assert fit["KL"] == pytest.approx(truth["KL"], rel=2e-3)
        assert fit["T1"] == pytest.approx(truth["T1_s"], rel=1e-3)
        if res.experiment == "steering-guide":
            assert fit["L_over_L1"] == pytest.approx(truth["L_over_L1"], rel=1e-3)
        assert fit.implied["speed_m_s"]["value"] == pytest.approx(truth["speed_m_s"], rel=1e-3)
        prof_E = res.header["web"]["material_modulus_Pa"]
        assert fit.implied["E_Pa"]["value"] == pytest.approx(prof_E, rel=5e-3)
        lo, hi = fit.parameters["KL"].ci
        assert lo < fit["KL"] < hi
        # without it the lead is taken up by KL: still within 2 %
        plain = fit_sweep(res, skew=False)
        assert "skew" not in plain.parameters
        for name, p in plain.parameters.items():
            assert p.rel_error is not None and abs(p.rel_error) < 0.02, name


def test_closed_loop_matches_the_design(rig_factory: Any, tmp_path: Path) -> None:
    res = _sweep(rig_factory("shelton1968"), "closed-loop", (4.0, 8.0), tmp_path)
    # the rig latches a command at its next cycle: the delay the design assumes
    assert res.header["design"]["prediction_delay_cycles"] == 1
    rows = list(
        csv.DictReader(
            ln for ln in (tmp_path / "points.csv").read_text().splitlines() if ln[:1] != "#"
        )
    )
    assert [r["S_mag"] != "" and r["u_per_r"] != "" for r in rows] == [True, True]
    for p in res.points:
        assert set(p) <= set(POINT_COLUMNS), set(p) - set(POINT_COLUMNS)  # none left out
        assert SweepPoint.from_record(p).to_record() == p
        for key in ("", "S_", "T_"):
            assert abs(p[f"{key}err_db"]) < 0.1, (key, p)
            assert abs(p[f"{key}err_deg"]) < 1.0, (key, p)
        S = p["S_mag"] * np.exp(1j * math.radians(p["S_phase_deg"]))
        T = p["T_mag"] * np.exp(1j * math.radians(p["T_phase_deg"]))
        L = p["mag"] * np.exp(1j * math.radians(p["phase_deg"]))
        assert abs(S + T - 1.0) < 1e-9  # e = r - y exactly
        assert abs(T / S - L) < 1e-9 * abs(L)
        for key in ("C", "P"):  # the compensator U/E and the plant Y/U on their own
            assert p[f"{key}_mag"] == pytest.approx(p[f"theory_{key}_mag"], rel=0.01)
            assert abs(p[f"{key}_phase_deg"] - p[f"theory_{key}_phase_deg"]) < 1.0
    frd = res.to_frd("S")
    assert frd.omega.size == 2
    assert res.plot(tmp_path / "cl.png").stat().st_size > 10_000


@pytest.mark.integration
def test_realtime_sweep(rig_factory: Any, tmp_path: Path) -> None:
    rig = rig_factory("shelton1968-oversteer", noise=True, clock="realtime")
    res = _sweep(rig, "steering-guide", (8.0,), tmp_path)
    assert res.header["clock"] == "realtime"
    db, deg = _worst(res)
    assert db < 0.5 and deg < 5.0
