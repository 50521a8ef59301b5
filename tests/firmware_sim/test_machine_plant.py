"""The ``machine`` plant: what the design model leaves out, checked against what we did
not write here (closed-form thesis theory in guidectl.physics, kinematics, the profile's own
numbers), and the truth drawn from the tolerances."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from firmware_sim.plant import Plant
from firmware_sim.truth import draw_truth
from guidectl.physics import dynamics, static
from guidectl.protocol.messages import EdgeStatus, ExciterTarget
from guidectl.rig import load_profile
from guidectl.rig.profile import TOLERANCE_KEYS
from guidectl.rig.virtual import VirtualRig
from guidectl.units import INCH

PROFILE = load_profile()
IDEAL_PARTS = dataclasses.replace(
    PROFILE,
    servo_max_acceleration=None,
    servo_friction=0.0,
    servo_backlash=0.0,
    sensors_lag=0.0,
    sensors_mounting_offset=0.0,
    web_width_variation=0.0,
    web_density=None,  # no web mass, no velocity effect
    web_poisson_ratio=None,  # no shear
)
"""The machine with friction, backlash, acceleration limit, lag, offsets and mass off."""


def machine(profile=PROFILE, **kw) -> Plant:
    kw.setdefault("disturbances", False)
    kw.setdefault("noise", False)
    return Plant(profile, fidelity="machine", **kw)


def sine_ratio(p: Plant, wT1: float, amp: float, target: ExciterTarget, signals) -> np.ndarray:
    p.command_actuator("position", 0.0, enable=True)  # the drive must be enabled to excite
    p.set_exciter(True, amp, wT1=wT1, target=target)
    period = 2 * math.pi / p.exciter_omega()
    p.advance(max(3.0, 2 * period))
    acc = np.zeros(len(signals), dtype=complex)
    for _ in range(round(4 * period / p.dt)):
        p.advance(p.dt)
        out = p.outputs()
        acc += np.array([s(out) for s in signals]) * np.exp(-1j * out.exciter_phase)
    return acc


# -- with its extra parts off, the machine is the thesis' web ---------------------------------
def test_ideal_parts_machine_settles_at_the_static_steering_factor() -> None:
    p = machine(IDEAL_PARTS, nominal=True)
    d = 0.5 * INCH
    p.command_actuator("position", d, enable=True)
    p.advance(6.0)
    out = p.outputs()
    span = IDEAL_PARTS.entering_span()
    assert out.stroke == pytest.approx(d, rel=1e-6)
    expected = static.curvature_factor(span.KL) * span.length * p.guide.roller_angle(d)
    assert out.yL == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("wT1", [0.5, 2.0])
def test_ideal_parts_machine_steering_guide_matches_eq_4_4_4(wT1: float) -> None:
    p = machine(IDEAL_PARTS, nominal=True)
    acc = sine_ratio(
        p, wT1, 0.02 * INCH, ExciterTarget.STEERING_GUIDE, [lambda o: o.z, lambda o: o.yL]
    )
    span = IDEAL_PARTS.entering_span()
    g = dynamics.steering_guide(span.KL, span.T1, span.length / p.guide.L1)
    ref = complex(g(1j * wT1 / span.T1))
    ratio = acc[1] / acc[0]
    assert abs(ratio) == pytest.approx(abs(ref), rel=0.01)
    assert math.degrees(np.angle(ratio / ref)) == pytest.approx(0.0, abs=1.0)


def test_ideal_parts_machine_fixed_roller_and_exit_span() -> None:
    p = machine(IDEAL_PARTS, nominal=True)
    wT1 = 1.0
    acc = sine_ratio(
        p,
        wT1,
        1e-3,
        ExciterTarget.ERROR_INPUT_GUIDE,
        [lambda o: o.y0, lambda o: o.yL, lambda o: o.y2],
    )
    span, ext = IDEAL_PARTS.entering_span(), IDEAL_PARTS.exiting_span()
    s = 1j * wT1 / span.T1
    ref_2 = complex(dynamics.between_rollers(ext.KL, ext.T1, PROFILE.exit_sensor_fraction)(s))
    # the slider is held by its (enabled) drive at 0: the guide is a fixed roller
    assert abs(acc[1] / acc[0]) == pytest.approx(
        abs(complex(dynamics.fixed_roller(span.KL, span.T1)(s))), rel=0.01
    )
    assert abs(acc[2] / acc[1]) == pytest.approx(abs(ref_2), rel=0.01)


def test_the_true_web_is_not_the_design_model_but_closed_form_theory_of_the_truth() -> None:
    """With a drawn truth, the steady web shift is K_c(K_v L, nT/AG) L theta_r of the drawn
    web (closed form, Eq. 2.4 with shear and the velocity-corrected tension of Eq. 2.5.4,
    computed here), not the design's K_c(K L) of the nominal profile."""
    p = machine(seed=7)
    d = 0.5 * INCH
    p.command_actuator("position", d, enable=True)
    p.advance(6.0)
    t = p.truth()
    E, th, w, T, V = t["modulus_Pa"], t["thickness_m"], t["width_m"], t["tension_N"], t["speed_m_s"]
    L = PROFILE.spans_entering
    kvl = L * math.sqrt((T - PROFILE.web_density * w * th * V**2) / (E * th * w**3 / 12))
    theta = p.guide.roller_angle(p.stroke)
    true_gain = static.curvature_factor(kvl, t["shear_parameter"]) * L * theta
    # 0.08 % is the existing gap between the steady state of the shear dynamics and the
    # closed-form static factor with shear (the ideal "numeric" and "second" show it too)
    assert p.outputs().yL == pytest.approx(true_gain, rel=2e-3)
    span = PROFILE.entering_span()
    design = static.curvature_factor(span.KL) * span.length * theta
    y = p.outputs().yL
    assert abs(y / design - 1) > 2 * abs(y / true_gain - 1)  # closer to its truth


# -- the drive -------------------------------------------------------------------------------
def test_servo_reaches_its_acceleration_and_rate_limits() -> None:
    prof = dataclasses.replace(PROFILE, servo_friction=0.0, servo_backlash=0.0)
    p = machine(prof, nominal=True, dt=2.5e-4)
    p.command_actuator("position", 1.0 * INCH, enable=True)
    xs = []
    for _ in range(round(0.3 / p.dt)):
        p.advance(p.dt)
        xs.append(p.stroke)
    v = np.diff(xs) / p.dt
    a = np.diff(v) / p.dt
    a_max = PROFILE.servo_max_acceleration
    assert a.max() == pytest.approx(a_max, rel=0.02)
    assert np.all(np.abs(a) <= a_max * 1.02)
    assert v.max() == pytest.approx(PROFILE.servo_max_rate, rel=0.01)
    # at 5.08 m/s^2 the 0.1 m/s rate takes ~20 ms: the slider is far behind a first-order lag
    t_rate = PROFILE.servo_max_rate / a_max
    assert np.argmax(v >= 0.99 * PROFILE.servo_max_rate) * p.dt == pytest.approx(t_rate, rel=0.1)


def test_backlash_is_lost_motion_on_reversal() -> None:
    b = 0.002 * INCH
    prof = dataclasses.replace(PROFILE, servo_friction=0.0, servo_backlash=b)
    p = machine(prof, nominal=True)
    p.command_actuator("position", 1e-3, enable=True)
    p.advance(1.0)
    from_below = p.stroke
    p.command_actuator("position", 3e-3, enable=True)
    p.advance(1.0)
    p.command_actuator("position", 1e-3, enable=True)
    p.advance(1.0)
    assert p.stroke - from_below == pytest.approx(b, rel=1e-3)


def test_coulomb_friction_makes_a_dead_band() -> None:
    prof = dataclasses.replace(PROFILE, servo_backlash=0.0)
    p = machine(prof, nominal=True)
    p.command_actuator("position", 1e-3, enable=True)
    p.advance(1.0)
    rest = p.stroke
    assert 0 < 1e-3 - rest < 20e-6  # stuck short of the target
    p.command_actuator("position", rest + 1e-6, enable=True)  # inside the dead band
    p.advance(0.5)
    assert p.stroke == rest


def test_disabled_drive_brakes_and_holds() -> None:
    p = machine(nominal=True)
    p.command_actuator("position", 1.0 * INCH, enable=True)
    p.advance(0.1)
    p.command_actuator("off", 0.0, enable=False)
    p.advance(0.1)
    held = p.stroke
    p.advance(0.5)
    assert p.stroke == held and p.stroke_rate == 0.0


# -- the heads -------------------------------------------------------------------------------
def test_heads_lag_and_offsets_and_head_4_is_not_head_3() -> None:
    p = machine(seed=11)
    true = p.truth()
    lag1, off1 = true["head_lags_s"][0], true["head_offsets_m"][0]
    p.advance(0.5)
    p.extra_offset = 1e-3  # a step of the error-input guide
    t_step = p.time
    before = p.outputs().sensors[0].position - off1
    trace = []
    while p.time < t_step + 0.2:
        p.advance(p.dt)
        o = p.outputs()
        trace.append((p.time - t_step, o.y0, o.sensors[0].position - off1))
    t, y0, head = (np.array(c) for c in zip(*trace, strict=True))
    # the head is y0 through a first-order lag: integrate y0 with that lag independently
    model = np.zeros_like(y0)
    alpha = 1 - math.exp(-p.dt / lag1)
    prev = before
    for i, y in enumerate(y0):
        prev += (y - prev) * alpha
        model[i] = prev
    assert np.max(np.abs(head - model)) < 1e-7
    assert np.max(np.abs(head - y0)) > 50e-6  # the lag is visible
    p.advance(2.0)
    o = p.outputs()
    assert o.true_heads[3] != o.true_heads[2]
    d34 = [(p.advance(0.05), p.outputs().true_heads)[1] for _ in range(200)]
    spread = np.ptp([h[3] - h[2] for h in d34])
    assert spread == pytest.approx(PROFILE.web_width_variation, rel=0.2)


# -- disturbances live on the web --------------------------------------------------------------
@pytest.mark.parametrize("speed_factor", [1.0, 0.5])
def test_splice_comes_once_per_belt_length(speed_factor: float) -> None:
    p = machine(disturbances={"splice"}, nominal=True)
    p.set_speed(PROFILE.machine_speed * speed_factor)
    bumps, was = [], False
    while p.time < 3.5 / speed_factor * PROFILE.web_belt_length / PROFILE.machine_speed:
        p.advance(0.002)
        on = p.y0 > 0.5 * PROFILE.disturbance_splice_bump
        if on and not was:
            bumps.append(p.time)
        was = on
    assert len(bumps) >= 3
    period = np.diff(bumps)
    assert period == pytest.approx(PROFILE.web_belt_length / p.speed, rel=0.01)


def test_standing_web_does_not_move_laterally_but_heads_report() -> None:
    p = machine(disturbances=True, noise=True, seed=2)
    p.advance(1.0)
    p.set_speed(0.0)
    p.advance(0.2)
    before = (p.y0, p.yL, p.y2)
    p.command_actuator("position", 0.3 * INCH, enable=True)
    p.advance(1.0)
    assert (p.y0, p.yL, p.y2) == before
    assert p.stroke == pytest.approx(0.3 * INCH, abs=50e-6)  # the slider still moves
    out = p.outputs()
    assert all(r.status == EdgeStatus.VALID for r in out.sensors)
    assert p.truth()["T1_s"] == math.inf
    p.set_speed(PROFILE.machine_speed)  # and it starts again
    p.advance(1.0)
    assert p.yL != before[1]


# -- model mismatch ------------------------------------------------------------------------
def test_truth_draws_are_seeded_and_within_tolerance() -> None:
    draws = [draw_truth(PROFILE, seed) for seed in range(40)]
    assert draw_truth(PROFILE, 7) == draws[7]
    for key in TOLERANCE_KEYS:
        f = np.array([d.factors[key] for d in draws])
        tol = PROFILE.tolerance(key)
        assert np.all(np.abs(f - 1) <= tol) and np.ptp(f) > tol  # spread over the band
    offsets = np.array([d.head_offsets for d in draws])
    assert np.all(np.abs(offsets) <= PROFILE.sensors_mounting_offset)
    nominal = draw_truth(PROFILE, 7, nominal=True)
    assert set(nominal.factors.values()) == {1.0} and nominal.head_offsets == (0.0,) * 4
    # the reported KL is the drawn web's, computed here from first principles
    t = Plant(PROFILE, seed=7).truth()
    e, th, w, tension = t["modulus_Pa"], t["thickness_m"], t["width_m"], t["tension_N"]
    assert t["modulus_Pa"] == pytest.approx(PROFILE.web_modulus * draws[7].factors["modulus"])
    kl = PROFILE.spans_entering * math.sqrt(tension / (e * th * w**3 / 12))  # in-plane
    assert t["KL"] == pytest.approx(kl, rel=1e-12)
    assert t["T1_s"] == pytest.approx(PROFILE.spans_entering / t["speed_m_s"])
    assert t["servo_corner_hz"] == pytest.approx(
        PROFILE.servo_corner_frequency * draws[7].factors["servo_corner"]
    )


def test_ideal_fidelities_run_the_nominal_profile() -> None:
    for fid in ("first", "second", "numeric"):
        t = Plant(PROFILE, fidelity=fid, seed=7).truth()
        assert t["nominal"] and t["KL"] == pytest.approx(PROFILE.entering_span().KL)


@pytest.mark.integration
@pytest.mark.timeout(60)
def test_ready_line_states_the_drawn_truth() -> None:
    with VirtualRig("socketcand", fidelity="machine", extra_args=["--seed", "9"]) as rig:
        truth = rig.info["truth"]
    expected = Plant(PROFILE, seed=9).truth()
    assert truth.keys() == expected.keys()
    for key in ("KL", "T1_s", "L_over_L1", "tension_N", "speed_m_s", "servo_corner_hz"):
        assert truth[key] == pytest.approx(expected[key], rel=1e-12)
    assert truth["nominal"] is False and truth["seed"] == 9
