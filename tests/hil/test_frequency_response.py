"""The analyser's arithmetic on synthetic signals (no rig)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from guidectl.errors import ExperimentError
from hil.frequency_response import fit_sine, ratio

TS = 1e-3


def _signal(t, amp, phase, omega, offset=0.0, h2=0.0, h3=0.0, drift=0.0):
    return (
        offset
        + drift * (t - t.mean())
        + amp * np.cos(omega * t + phase)
        + h2 * np.cos(2 * omega * t + 0.3)
        + h3 * np.cos(3 * omega * t - 1.1)
    )


def test_fundamental_is_the_single_bin_dft_over_whole_cycles() -> None:
    f = 2.0
    w = 2 * math.pi * f
    t = np.arange(2000) * TS  # exactly 4 cycles
    x = _signal(t, 1e-3, 0.4, w, offset=2e-4, h2=3e-5)
    fit = fit_sine(t, x, w, drift=False)
    dft = 2.0 / t.size * np.sum(x * np.exp(-1j * w * t))
    assert fit.fundamental == pytest.approx(dft, abs=1e-15)
    assert fit.fundamental == pytest.approx(1e-3 * np.exp(0.4j), rel=1e-12)


def test_exact_for_a_fractional_window_harmonics_and_drift() -> None:
    w = 2 * math.pi * 1.517  # 1517 samples are not a whole number of cycles
    t = 3.2 + np.arange(1517) * TS
    x = _signal(t, 2e-3, -1.0, w, offset=1e-3, h2=4e-5, h3=2e-5, drift=5e-4)
    fit = fit_sine(t, x, w)
    assert fit.fundamental == pytest.approx(2e-3 * np.exp(-1.0j), rel=1e-10)
    assert abs(fit.phasors[1]) == pytest.approx(4e-5, rel=1e-8)
    assert abs(fit.phasors[2]) == pytest.approx(2e-5, rel=1e-8)
    assert fit.drift == pytest.approx(5e-4, rel=1e-8)
    assert fit.thd == pytest.approx(math.hypot(4e-5, 2e-5) / 2e-3, rel=1e-6)
    assert fit.sigma < 1e-15


def test_lost_samples_do_not_bias_the_fit() -> None:
    w = 2 * math.pi * 3.0
    t = np.arange(1000) * TS
    x = _signal(t, 1e-3, 0.7, w)
    keep = np.ones(t.size, dtype=bool)
    keep[100:160] = False  # a silent head for 60 cycles
    x = np.where(keep, x, np.nan)
    fit = fit_sine(t, x, w)
    assert fit.n == keep.sum()
    assert fit.fundamental == pytest.approx(1e-3 * np.exp(0.7j), rel=1e-10)


def test_noise_figures_match_monte_carlo() -> None:
    rng = np.random.default_rng(1)
    w = 2 * math.pi * 2.0
    t = np.arange(1000) * TS  # 2 cycles
    H = 0.5 * np.exp(-0.8j)
    sigma = 25e-6
    est, errs, cohs = [], [], []
    for _ in range(400):
        x = _signal(t, 1e-3, 0.0, w)
        y = _signal(t, abs(H) * 1e-3, np.angle(H), w) + rng.normal(0.0, sigma, t.size)
        r = ratio(fit_sine(t, x, w), fit_sine(t, y, w))
        est.append(r.H)
        errs.append(r.mag_err_db)
        cohs.append(r.coherence)
    est = np.array(est)
    mag_db = 20 * np.log10(np.abs(est))
    std_db = float(np.std(mag_db))
    std_deg = float(np.degrees(np.std(np.angle(est))))
    predicted = float(np.mean(errs))
    # the trend term costs 1/(1 - 6/(2 pi)^2) ~ 18 % variance at 2 cycles
    assert predicted == pytest.approx(std_db, rel=0.2)
    assert predicted / (20 / math.log(10)) == pytest.approx(math.radians(std_deg), rel=0.2)
    assert abs(np.mean(mag_db) - 20 * math.log10(abs(H))) < 3 * std_db / math.sqrt(400)
    snr = (abs(H) * 1e-3) ** 2 * t.size / (4 * sigma**2)
    assert np.mean(cohs) == pytest.approx(1 / (1 + 1 / snr), rel=1e-3)


def test_thd_of_pure_noise_harmonics_is_near_zero() -> None:
    rng = np.random.default_rng(2)
    w = 2 * math.pi * 5.0
    t = np.arange(1200) * TS
    vals = []
    for _ in range(200):
        x = _signal(t, 1e-4, 0.0, w) + rng.normal(0.0, 25e-6, t.size)
        vals.append(fit_sine(t, x, w).thd)
    # without the noise correction the mean would be ~ sqrt(2 * 4 sigma^2/n)/A = 5 %
    assert float(np.mean(vals)) < 0.025


def test_errors() -> None:
    t = np.arange(5) * TS
    with pytest.raises(ExperimentError):
        fit_sine(t, np.zeros(5), 10.0)
    t = np.arange(100) * TS
    with pytest.raises(ExperimentError):
        fit_sine(t, np.zeros(100), 0.0)
    flat = fit_sine(t, np.zeros(100), 10.0)
    with pytest.raises(ExperimentError, match="no excitation"):
        ratio(flat, flat)
