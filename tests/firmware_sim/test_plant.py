"""The virtual rig's plant against guidectl.physics (independent plant, same physics)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_sim.plant import Plant
from guidectl.errors import ConfigError
from guidectl.physics import dynamics, static
from guidectl.protocol.messages import EdgeStatus, ExciterTarget, SliderStatus
from guidectl.rig import load_profile
from guidectl.units import INCH

PROFILE = load_profile()


def quiet(fidelity: str = "second", profile=PROFILE) -> Plant:
    return Plant(profile, fidelity=fidelity, disturbances=False, noise=False)


def measure(plant: Plant, wT1: float, amp: float, target: ExciterTarget, signals, cycles: int = 4):
    """Sine-excite in lockstep and return the complex ratios signals[1]/signals[0] etc."""
    plant.set_exciter(True, amp, wT1=wT1, target=target)
    w = plant.exciter_omega()
    period = 2 * math.pi / w
    plant.advance(max(3.0, 2 * period))  # settle (slowest web pole ~ T1 = 0.21 s)
    n = round(cycles * period / plant.dt)
    acc = np.zeros(len(signals), dtype=complex)
    for _ in range(n):
        plant.advance(plant.dt)
        out = plant.outputs()
        ph = np.exp(-1j * out.exciter_phase)
        acc += np.array([sig(out) for sig in signals]) * ph
    return acc


def test_steady_state_web_shift_is_the_static_steering_factor() -> None:
    """Hold the guide at a stroke: y_L -> K_c L theta_r (static theory, Eq. 2.1.17)."""
    p = quiet()
    d = 0.5 * INCH
    p.command_actuator("position", d, enable=True)
    p.advance(6.0)
    out = p.outputs()
    span = PROFILE.entering_span()
    kc = static.curvature_factor(span.KL)
    theta = p.guide.roller_angle(d)
    assert out.stroke == pytest.approx(d, rel=1e-9)
    assert out.yL == pytest.approx(kc * span.length * theta, rel=1e-6)
    # ... which is the static steering factor K_c L/L1 times the roller shift z (small d)
    assert out.yL == pytest.approx(kc * span.length / p.guide.L1 * out.z, rel=0.01)


@pytest.mark.parametrize(
    "fidelity", ["second", pytest.param("numeric", marks=pytest.mark.slow), "first"]
)
@pytest.mark.parametrize("wT1", [0.5, 2.0])
def test_open_loop_steering_guide_matches_transfer_function(fidelity: str, wT1: float) -> None:
    """Oscillate the test guide (small amplitude), measure Y_L/Z; compare with Eq. 4.4.4
    (3.3.4 for first order) within 1 % in magnitude."""
    p = quiet(fidelity)
    acc = measure(
        p, wT1, 0.02 * INCH, ExciterTarget.STEERING_GUIDE, [lambda o: o.z, lambda o: o.yL]
    )
    ratio = acc[1] / acc[0]
    span = PROFILE.entering_span()
    g = dynamics.steering_guide(
        span.KL, span.T1, span.length / p.guide.L1, order=1 if fidelity == "first" else 2
    )
    ref = complex(g(1j * wT1 / span.T1))
    assert abs(ratio) == pytest.approx(abs(ref), rel=0.01)
    assert math.degrees(np.angle(ratio / ref)) == pytest.approx(0.0, abs=1.0)


@pytest.mark.parametrize("fidelity", ["second", pytest.param("numeric", marks=pytest.mark.slow)])
def test_fixed_roller_and_exit_span(fidelity: str) -> None:
    """Guide locked: y_L/y_0 is Eq. 4.2.7 and y_2/y_L is Eq. 4.6.10."""
    p = quiet(fidelity)
    wT1 = 1.0
    acc = measure(
        p,
        wT1,
        1e-3,
        ExciterTarget.ERROR_INPUT_GUIDE,
        [lambda o: o.y0, lambda o: o.yL, lambda o: o.y2],
    )
    span, ext = PROFILE.entering_span(), PROFILE.exiting_span()
    s = 1j * wT1 / span.T1
    ref_L = complex(dynamics.fixed_roller(span.KL, span.T1)(s))
    ref_2 = complex(dynamics.between_rollers(ext.KL, ext.T1, PROFILE.exit_sensor_fraction)(s))
    assert abs(acc[1] / acc[0]) == pytest.approx(abs(ref_L), rel=0.01)
    assert abs(acc[2] / acc[1]) == pytest.approx(abs(ref_2), rel=0.01)


def test_speed_change_is_bumpless() -> None:
    p = quiet()
    p.command_actuator("position", 0.3 * INCH, enable=True)
    p.advance(5.0)
    before = p.outputs().yL
    p.set_speed(0.8 * p.speed)
    p.advance(p.dt)
    assert p.outputs().yL == pytest.approx(before, rel=1e-4)


def test_servo_rate_limit_and_travel() -> None:
    p = quiet()
    p.command_actuator("position", 10 * INCH, enable=True)  # beyond travel
    p.advance(0.1)
    assert p.outputs().stroke == pytest.approx(PROFILE.servo_max_rate * 0.1, rel=0.02)
    p.advance(3.0)
    out = p.outputs()
    assert out.stroke == pytest.approx(PROFILE.guide_max_stroke)
    assert out.slider_status == SliderStatus.RIGHT_LIMIT


def test_plant_faults() -> None:
    p = quiet()
    p.command_actuator("position", 0.2 * INCH, enable=True)
    p.inject("slider_stall")
    p.advance(0.5)
    assert p.outputs().stroke == 0.0
    assert p.outputs().slider_status == SliderStatus.FAULT
    p.inject("slider_stall", active=False)
    p.inject("actuator_saturation")
    p.command_actuator("position", 1.0 * INCH, enable=True)
    p.advance(2.0)
    assert p.outputs().stroke == pytest.approx(0.2 * PROFILE.guide_max_stroke)
    p.inject("sensor_stuck", channel=2)
    frozen = p.outputs().sensors[1].position
    p.command_actuator("position", -0.2 * INCH, enable=True)
    p.advance(1.0)
    assert p.outputs().sensors[1].position == frozen


def test_sensor_fault_channel_zero_means_every_head_and_others_are_refused() -> None:
    p = quiet()
    p.inject("sensor_fault", channel=0)
    assert {r.status for r in p.outputs().sensors} == {EdgeStatus.FAULT}
    p.inject("sensor_fault", channel=0, active=False)
    assert EdgeStatus.FAULT not in {r.status for r in p.outputs().sensors}
    for bad in (5, -1):
        with pytest.raises(ConfigError, match="fault channel"):
            p.inject("sensor_stuck", channel=bad)


def test_sensor_band_saturates_and_noise_is_as_configured() -> None:
    p = Plant(PROFILE, disturbances=False, noise=True, seed=3)
    vals = []
    for _ in range(2000):
        p.advance(p.dt)
        vals.append(p.outputs().sensors[2].position)
    assert np.std(vals) == pytest.approx(PROFILE.sensors_noise, rel=0.1)
    p.extra_offset = 0.1  # 100 mm: beyond the 2 in half band
    p.advance(1.0)
    r = p.outputs().sensors[0]
    assert r.status == EdgeStatus.SATURATED
    assert r.position == pytest.approx(2 * INCH)
