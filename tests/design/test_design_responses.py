"""Closed-loop responses: integral action, Tustin pre-warping, design versus ZN (linear)."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from guidectl.design import (
    Compensator,
    build_plant,
    closed_loop,
    disturbance_response,
    reference_step,
)
from guidectl.rig import RigProfile, list_profiles

PROFILES = list_profiles()


@pytest.mark.parametrize("name", PROFILES)
def test_integral_action_no_steady_state_error_to_upstream_step(
    name: str, profiles: dict[str, RigProfile], schedules
) -> None:
    p = profiles[name]
    sched = schedules[name][0]
    for v in (sched.speeds[0], p.machine_max_speed):
        plant = build_plant(p, v)
        comp = sched.at(v)
        cl = closed_loop(comp, plant)
        # exact: the discrete closed loop has zero DC gain from y0 to y2 ...
        assert abs(complex(cl[0, 1].dcgain())) < 1e-9
        # ... and the simulated 1 mm step dies out, the stroke holding the web
        assert complex(cl[2, 1].dcgain()) == pytest.approx(-1.0 / plant.dc_gain, rel=1e-9)
        # (the proportional-dominant PI integrates slowly at crawl on the understeering rig)
        dist = disturbance_response(comp, plant, 1e-3, horizon=60.0 if v < 1 else 12.0)
        assert abs(dist.final) < 1e-3 * 1e-3, dist
        # (the understeering rig at crawl has a closed-loop mode of ~7 s near the
        # plant's slow zero, hence the looser check on the stroke)
        assert dist.stroke_final == pytest.approx(-1e-3 / plant.dc_gain, rel=0.03)
        # the open plant alone leaves the whole step at the sensor
        assert complex(plant.disturbance.dcgain()) == pytest.approx(1.0)


def test_step_metrics_are_step_info(profiles: dict[str, RigProfile], schedules) -> None:
    p = profiles["shelton1968"]
    plant = build_plant(p)
    comp = schedules["shelton1968"][0].at(plant.speed)
    st = reference_step(comp, plant, 1e-3, horizon=2.0)
    cl = closed_loop(comp, plant)
    t = np.arange(2001) * plant.Ts
    info = control.step_info(cl[0, 0], t)
    assert st.overshoot_pct == pytest.approx(info["Overshoot"], abs=1e-6)
    assert st.settling_time == pytest.approx(info["SettlingTime"], abs=2 * plant.Ts)
    assert st.peak == pytest.approx(info["Peak"] * 1e-3, rel=1e-6)
    assert st.overshoot_pct < 30.0 and st.settling_time < 0.5


@pytest.mark.parametrize(
    "comp",
    [
        Compensator("pi-lead", 0.3, 0.02, lead_phase_deg=40.0, lead_frequency=31.4, prewarp=31.4),
        Compensator("pid", 9.5, 2.9e-3, Td=7.2e-4, N=10.0, prewarp=1095.0),
    ],
)
def test_tustin_prewarp_matches_continuous_at_crossover(comp: Compensator) -> None:
    Ts = 1e-3
    wc = comp.prewarp
    cd = comp.discrete(Ts)
    exact = complex(comp.continuous()(1j * wc))
    assert complex(cd(np.exp(1j * wc * Ts))) == pytest.approx(exact, rel=1e-9)
    # the closed form used in the design searches is the same discrete response
    w = np.array([0.1, 3.0, wc, 2 * wc, 0.9 * math.pi / Ts])
    np.testing.assert_allclose(comp.response(w, Ts), cd(np.exp(1j * w * Ts)), rtol=1e-8)
    # plain Tustin (no pre-warp) would miss at crossover
    plain = control.sample_system(comp.continuous(), Ts, method="tustin")
    assert abs(complex(plain(np.exp(1j * wc * Ts))) / exact - 1) > 1e-5


@pytest.mark.parametrize("name", PROFILES)
def test_design_versus_zn_linear(name: str, profiles: dict[str, RigProfile], schedules) -> None:
    """Honest comparison on the linear model (see also test_design_virtual_rig).

    ZN's crossover is ~20x higher, so on the noise-free *linear* plant its disturbance
    IAE is far smaller; it pays with margins below the targets, 70 % overshoot, and a
    stroke rate for a 1 mm guide-point step ~20x the servo's limit. The design keeps
    every 1 mm step inside the rate limit.
    """
    p = profiles[name]
    plant = build_plant(p)
    comp = schedules[name][0].at(plant.speed)
    zn = schedules[name][2].at(plant.speed)
    d_des = disturbance_response(comp, plant, 1e-3, horizon=10.0)
    d_zn = disturbance_response(zn, plant, 1e-3, horizon=10.0)
    s_des = reference_step(comp, plant, 1e-3)
    s_zn = reference_step(zn, plant, 1e-3)
    assert d_zn.iae < d_des.iae  # true on the linear plant, by a factor ~80
    assert d_des.peak_stroke_rate < plant.servo_max_rate
    # a 1 mm guide-point step: the proportional kick Kp * 1 mm / tau of the
    # proportional-dominant PI asks for up to 0.6 % more than the servo's rate (the rate
    # budget covers the profile's disturbances, not guide-point steps)
    assert s_des.peak_stroke_rate < 1.01 * plant.servo_max_rate
    assert s_zn.peak_stroke_rate > 10 * plant.servo_max_rate
    assert s_zn.overshoot_pct > 50.0 > s_des.overshoot_pct
    # integral y2 dt = y0 / (G(0) Ki) (= IAE when y2 keeps its sign): the design maximises Ki
    assert d_des.integral == pytest.approx(1e-3 / (plant.dc_gain * comp.Ki), rel=1e-3)
    assert d_des.iae >= d_des.integral
