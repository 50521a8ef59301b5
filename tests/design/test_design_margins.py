"""Margins of the scheduled design on the discrete loop (delay included), all shipped rigs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from guidectl.design import (
    DesignSpec,
    build_plant,
    design_pi_lead,
    loop_margins,
    ultimate_gain,
)
from guidectl.design.analysis import fast_margins, frequency_grid
from guidectl.rig import RigProfile, list_profiles

PROFILES = list_profiles()


def _speeds(sched) -> list[float]:
    v = sched.speeds
    mids = [math.sqrt(a * b) for a, b in zip(v, v[1:], strict=False)]
    # crawl, mid-range and top speed, plus points strictly between grid speeds
    return [v[0], mids[0], mids[len(mids) // 2], v[len(v) // 2], 0.97 * v[-1], v[-1]]


@pytest.mark.parametrize("name", PROFILES)
def test_scheduled_margins_hold_across_speed_range(
    name: str, profiles: dict[str, RigProfile], schedules
) -> None:
    p = profiles[name]
    sched, check, _, _ = schedules[name]
    assert sched.speeds[0] == pytest.approx(0.1 * p.machine_max_speed)
    assert sched.speeds[-1] == pytest.approx(p.machine_max_speed)
    assert check.passed and check.all_stable
    assert check.worst_phase_margin_deg >= 45.0
    assert check.worst_gain_margin_db >= 6.0
    for v in _speeds(sched):
        plant = build_plant(p, v)
        m = loop_margins(sched.at(v), plant)
        assert m.stable, v
        assert m.phase_margin_deg >= 45.0, (v, m)
        assert m.gain_margin_db >= 6.0, (v, m)
        # the crossover stays under the sampling ceiling of the budget (omega_s / 20)
        assert m.crossover <= 2 * math.pi * plant.loop_rate / 20.0 * 1.01


def test_fast_margins_agree_with_python_control(profiles: dict[str, RigProfile], schedules) -> None:
    p = profiles["shelton1968-oversteer"]
    sched = schedules["shelton1968-oversteer"][0]
    zn = schedules["shelton1968-oversteer"][2]
    plant = build_plant(p)
    omega = frequency_grid(plant, None, 1500)
    for comp in (sched.at(plant.speed), zn.at(plant.speed)):
        pm, gm, _, ms = fast_margins(
            comp.response(omega, plant.Ts) * plant.frequency_response(omega), omega
        )
        m = loop_margins(comp, plant)
        assert pm == pytest.approx(m.phase_margin_deg, abs=0.3)
        assert gm == pytest.approx(m.gain_margin_db, abs=0.1)
        assert ms == pytest.approx(m.peak_sensitivity, rel=0.02)


@pytest.mark.parametrize("name", PROFILES)
def test_zn_baseline_is_ultimate_gain_pid_and_misses_the_spec(
    name: str, profiles: dict[str, RigProfile], schedules
) -> None:
    p = profiles[name]
    plant = build_plant(p)
    ku, pu = ultimate_gain(plant)
    # at Ku the P loop sits on the stability boundary
    wu = 2 * math.pi / pu
    resp = complex(plant.frequency_response(np.array([wu]))[0]) * ku
    assert resp == pytest.approx(-1.0, abs=1e-6)
    zn = schedules[name][2].at(plant.speed)
    assert (zn.Kp, zn.Ti, zn.Td) == pytest.approx((0.6 * ku, pu / 2, pu / 8), rel=1e-6)
    # the derivative filter: Tf = Td/N = max(Td/10, 2 T'), no faster than two samples
    tf = zn.Td / zn.N
    tp = zn.warped_period(plant.Ts)
    assert tp >= plant.Ts
    assert tf == pytest.approx(max(pu / 8 / 10.0, 2 * tp), rel=1e-9)
    # and its Tustin pole is positive real (no ringing at Nyquist): z = 0.6 at the bound
    assert (2 * tf - tp) / (2 * tf + tp) >= 0.6 - 1e-12
    m = loop_margins(zn, plant)
    # honest: ZN is stable here but below both targets, crossing far above the servo
    assert m.stable
    assert m.phase_margin_deg < 45.0 and m.gain_margin_db < 6.0
    assert m.crossover > plant.servo_corner


def test_lead_engages_when_the_delay_eats_the_phase(profiles: dict[str, RigProfile]) -> None:
    p = profiles["shelton1968-oversteer"]
    # the mechanism with the linear model's own optimum, an 80 deg PI lag cap (the default
    # 30 deg cap leaves so much phase that even this slow loop needs no lead)
    spec = DesignSpec(max_pi_lag_deg=80.0)
    short = design_pi_lead(build_plant(p), spec).compensator
    assert short.lead_phase_deg == 0.0  # plenty of phase at the capped crossover
    plant = build_plant(p, loop_rate=100.0, delay_cycles=3)
    d = design_pi_lead(plant, spec)
    assert 0.0 < d.compensator.lead_phase_deg <= DesignSpec().max_lead_deg
    assert d.limited_by == "margins"
    m = loop_margins(d.compensator, plant)
    assert m.stable and m.phase_margin_deg >= 45.0 and m.gain_margin_db >= 6.0
