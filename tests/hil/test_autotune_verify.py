"""``hil autotune``'s verification on its own: the achieved margins of a closed-loop sweep
against python-control's margins of the same loop, and the checks that must fail when
the achievement misses the prediction (no rig here: these run in well under a second)."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
from scipy.optimize import brentq

from guidectl.design import DesignSpec, build_plant
from guidectl.design.compensator import best_pi_lead
from guidectl.errors import ConfigError
from guidectl.rig import load_profile
from hil.autotune import achieved_margins, verify
from hil.sweep_results import SweepResult


def _sweep_of_loop(freqs_hz: np.ndarray, loop: np.ndarray) -> SweepResult:
    """A closed-loop sweep result whose points carry the loop gain ``L(j omega)``."""
    pts = [
        {
            "index": i,
            "freq_hz": float(f),
            "mag": float(abs(v)),
            "phase_deg": math.degrees(np.angle(v)),
        }
        for i, (f, v) in enumerate(zip(freqs_hz, loop, strict=True))
    ]
    return SweepResult({"experiment": "closed-loop"}, pts)


@pytest.fixture(scope="module")
def design_loop():
    """The design rule's PI at 3.2 Hz (the default rig's crossover) on the default plant."""
    p = build_plant(load_profile("shelton1968"))
    comp = best_pi_lead(p, DesignSpec(), 2 * math.pi * 3.2)
    assert comp is not None
    # the discrete loop as python-control sees it (not the design's own margin code); its
    # gain crossing between 1.6 and 6.4 Hz (the verify points) found exactly by brentq
    L = control.ss(comp.discrete(p.Ts)) * control.ss(p.discrete())

    def resp(f: float) -> complex:
        return complex(np.asarray(L(np.exp(2j * math.pi * f * p.Ts))).ravel()[0])

    fc = brentq(lambda f: abs(resp(f)) - 1.0, 1.6, 6.4, xtol=1e-9)
    pm = math.degrees(np.angle(resp(fc))) % 360.0 - 180.0
    return p, L, float(pm), float(fc)


def test_achieved_margins_match_python_control_on_the_verify_points(design_loop) -> None:
    p, L, pm_ref, fc_ref = design_loop
    # the points autotune sweeps: multiples of the predicted crossover (3.2 Hz)
    ratios = np.array([0.5, 0.7, 0.85, 1.0, 1.2, 1.4, 2.0])
    f = ratios * 3.2
    resp = np.asarray(L(np.exp(1j * 2 * math.pi * f * p.Ts))).ravel()
    got = achieved_margins(_sweep_of_loop(f, resp))
    assert got["crossover_hz"] == pytest.approx(fc_ref, rel=0.01)
    assert got["phase_margin_deg"] == pytest.approx(pm_ref, abs=1.0)


def test_achieved_margins_refuses_a_sweep_that_never_crosses_one() -> None:
    f = np.array([1.0, 2.0, 4.0])
    with pytest.raises(ConfigError, match="does not cross 1"):
        achieved_margins(_sweep_of_loop(f, np.array([3.0, 2.0, 1.5]) * np.exp(-1j)))


def _pred(fc: float = 3.0, pm: float = 100.0) -> dict:
    return {"crossover_hz": fc, "phase_margin_deg": pm, "gain_margin_db": 20.0, "binding": "noise"}


@pytest.mark.parametrize(
    ("fc", "pm", "ok_fc", "ok_pm"),
    [
        (3.0 * 1.09, 104.9, True, True),
        (3.0 * 0.91, 95.1, True, True),
        (3.0 * 1.12, 100.0, False, True),  # crossover 12 % high: fails
        (3.0 * 0.85, 100.0, False, True),
        (3.0, 106.0, True, False),  # PM 6 deg off: fails
        (3.0, 93.0, True, False),
    ],
)
def test_verify_fails_when_the_loop_misses_its_prediction(fc, pm, ok_fc, ok_pm) -> None:
    truth = {"KL": 9.6, "T1_s": 0.21}
    checks = verify(
        {"KL": 9.6, "T1": 0.21}, truth, _pred(), {"crossover_hz": fc, "phase_margin_deg": pm}
    )
    assert checks["crossover_within"] is ok_fc
    assert checks["phase_margin_within"] is ok_pm
    assert checks["KL_within_0.02"] and checks["T1_within_0.02"]


def test_verify_fails_a_fit_off_the_truth_or_without_one() -> None:
    ach = {"crossover_hz": 3.0, "phase_margin_deg": 100.0}
    off = verify({"KL": 9.6 * 1.03, "T1": 0.21}, {"KL": 9.6, "T1_s": 0.21}, _pred(), ach)
    assert not off["KL_within_0.02"] and off["T1_within_0.02"]
    missing = verify({"KL": 9.6, "T1": 0.21}, {"KL": None, "T1_s": None}, _pred(), ach)
    assert not missing["KL_within_0.02"] and not missing["T1_within_0.02"]
    nofit = verify({}, {"KL": 9.6, "T1_s": 0.21}, _pred(), ach)
    assert not nofit["KL_within_0.02"]
