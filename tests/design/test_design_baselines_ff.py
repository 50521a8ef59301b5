"""Each element of the design on its own: SIMC and its FOPDT fit against the published
formulas, the feed-forward's reduction of an upstream step against the transfer-function
prediction on a mismatched plant, standstill and bumpless resume, the reduced-gain dead
band, and the margins of the budgeted design for random draws within the tolerances."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from guidectl.design import Controller, build_plant, loop_margins
from guidectl.design.baselines import FOPDT, fit_fopdt, fit_fopdt_step, simc_pi
from guidectl.design.budget import Budget, Tolerances, design_budgeted
from guidectl.design.compensator import Compensator, design_pi_lead
from guidectl.design.feedforward import FeedForward
from guidectl.rig import load_profile


def test_simc_pi_is_skogestads_rule() -> None:
    m = FOPDT(k=2.0, tau1=0.5, theta=0.05)
    c = simc_pi(m)  # tau_c = theta
    assert c.Kp == pytest.approx(0.5 / (2.0 * (0.05 + 0.05)))  # 2.5
    assert c.Ti == pytest.approx(min(0.5, 4 * 0.1))  # 0.4
    c = simc_pi(m, tau_c=0.2)
    assert (c.Kp, c.Ti) == pytest.approx((0.5 / (2.0 * 0.25), 0.5))  # tau_I = tau1 here
    assert c.Td == 0.0 and c.lead_phase_deg == 0.0


@pytest.mark.parametrize("fix_theta", [False, True])
def test_fopdt_fit_recovers_a_known_fopdt(fix_theta: bool) -> None:
    k, tau, theta, Ts = 1.7, 0.3, 0.04, 1e-3
    g = control.sample_system(control.tf([k], [tau, 1.0]), Ts, method="zoh")
    t = np.arange(0.0, 3.0, Ts)
    u = (t >= theta - 1e-12).astype(float)  # the delay as a delayed step (ZOH-exact)
    y = np.asarray(control.forced_response(g, t, u).outputs)
    fit = fit_fopdt_step(t, y, theta=theta if fix_theta else None)
    assert fit.k == pytest.approx(k, rel=1e-3)
    assert fit.tau1 == pytest.approx(tau, rel=2e-2)
    assert fit.theta == pytest.approx(theta, abs=1.5 * Ts)


def test_simc_on_the_loop_plant_uses_the_half_rule_delay() -> None:
    plant = build_plant(load_profile())
    fit = fit_fopdt(plant)
    assert fit.theta == pytest.approx(1.5 * plant.Ts + 0.5 * plant.servo_tau)
    assert fit.k == pytest.approx(plant.dc_gain, rel=0.05)
    c = simc_pi(fit)
    assert c.Kp == pytest.approx(fit.tau1 / (fit.k * 2 * fit.theta))
    m = loop_margins(c, plant)
    assert m.stable


def _mismatched():
    p = load_profile()
    true = Tolerances.apply(
        p, {"modulus": 0.1, "thickness": -0.05, "tension": -0.1, "servo_corner": -0.2}
    )
    return p, true


def _simulate(ctrl: Controller, plant, y0: np.ndarray, speed: float) -> np.ndarray:
    """The run-time controller against the discrete plant (inputs [u, y0], delay included)."""
    P = plant.discrete_mimo()
    A, B, C, D = (np.asarray(m) for m in (P.A, P.B, P.C, P.D))
    x = np.zeros(A.shape[0])
    out = np.empty(y0.size)
    for n, w in enumerate(y0):
        y2 = float(C[0] @ x + D[0, 1] * w)
        out[n] = y2
        u = ctrl.update(-y2, speed, plant.Ts, upstream=float(w))
        x = A @ x + B[:, 0] * u + B[:, 1] * w
    return out


def test_feedforward_cuts_an_upstream_step_by_the_predicted_factor() -> None:
    nominal, true = _mismatched()
    v = nominal.machine_speed
    comp = design_pi_lead(build_plant(nominal, v)).compensator
    ff = FeedForward.from_profile(nominal)
    plant = build_plant(true, v)  # the "rig": every parameter off by its tolerance
    n = 3000
    t = np.arange(n) * plant.Ts
    y0 = np.where(t >= 0.01, 1e-3, 0.0)
    runs = {}
    for on in (False, True):
        ctrl = Controller(comp, feedforward=ff if on else None)
        runs[on] = _simulate(ctrl, plant, y0, v)
    iae = {k: float(np.sum(np.abs(r)) * plant.Ts) for k, r in runs.items()}
    # prediction: y2/y0 = (Pd + P F) / (1 + P C), discrete, from python-control
    P = control.ss(plant.discrete_mimo())
    Pu, Pd = P[0, 0], P[0, 1]
    Cz = control.ss(comp.discrete(plant.Ts))
    Fz = control.ss(control.sample_system(ff.continuous(v), plant.Ts, method="tustin"))
    S = control.feedback(control.ss([], [], [], [[1.0]], plant.Ts), Pu * Cz)
    pred = {}
    for on, path in ((False, Pd), (True, Pd + Pu * Fz)):
        r = control.forced_response(S * path, t, y0)
        pred[on] = float(np.sum(np.abs(np.asarray(r.outputs))) * plant.Ts)
    ratio, ratio_pred = iae[True] / iae[False], pred[True] / pred[False]
    assert ratio == pytest.approx(ratio_pred, rel=0.02)
    assert iae[False] == pytest.approx(pred[False], rel=0.01)
    # even 10-20 % off in every parameter, the feed-forward removes most of the error
    assert ratio < 0.3
    # and on the nominal plant it is exact but for the link delay: far smaller still
    exact = _simulate(Controller(comp, feedforward=ff), build_plant(nominal, v), y0, v)
    assert np.sum(np.abs(exact)) * plant.Ts < 0.1 * iae[False]


def test_feedforward_is_rescheduled_on_T1() -> None:
    ff = FeedForward.from_profile(load_profile())
    for v in (0.762, 3.0, 7.62):
        num, den = ff.polynomials(v)
        t1 = ff.span_length / v
        # F(s) at s = j/T1 is the same at every speed apart from the servo term
        s = 1j / t1
        f = np.polyval(num, s) / np.polyval(den, s) / ((ff.servo_tau + ff.lead_time) * s + 1.0)
        f0 = np.polyval(ff.n_e0, 1j) / np.polyval(ff.num_yl, 1j)
        assert f == pytest.approx(-f0, rel=1e-12)
    assert ff.dc_gain == pytest.approx(-ff.n_e0[-1] / ff.num_yl[-1])


def _ctrl(**kw) -> Controller:
    return Controller(Compensator("pi-lead", Kp=0.3, Ti=0.005, prewarp=60.0), **kw)


def test_standstill_holds_and_resumes_without_a_bump() -> None:
    c = _ctrl(standstill_speed=0.1)
    for _ in range(50):
        u = c.update(1e-3, 5.0, 1e-3)
    held = u
    for k in range(200):  # the web stops; the error changes meanwhile
        u = c.update(1e-3 + 1e-5 * k, 0.0, 1e-3)
        assert u == held and c.standstill
    e = 3e-3
    u1 = c.update(e, 5.0, 1e-3)  # moving again
    assert not c.standstill
    g = c.gains()
    # only the integral increment, no proportional kick (Kp e = 0.9 mm)
    assert abs(u1 - held) == pytest.approx(2 * g["Ki_h"] * e, rel=1e-9)
    assert abs(u1 - held) < g["Kp"] * e / 3
    # without the inhibit the integrator would have run on for 0.2 s
    free = _ctrl()
    for _ in range(50):
        free.update(1e-3, 5.0, 1e-3)
    for k in range(200):
        uf = free.update(1e-3 + 1e-5 * k, 0.0, 1e-3)
    assert uf - held > 10 * abs(u1 - held)


def test_feedforward_drop_and_return_are_bumpless() -> None:
    ff = FeedForward.from_profile(load_profile())
    c = _ctrl(feedforward=ff)
    for _ in range(300):
        u = c.update(0.0, 7.62, 1e-3, upstream=1e-3)
    assert c.feedforward_command != 0.0
    u_drop = c.update(0.0, 7.62, 1e-3, upstream=None)
    assert u_drop == pytest.approx(u, abs=1e-12) and c.feedforward_command == 0.0
    u_back = c.update(0.0, 7.62, 1e-3, upstream=2e-3)
    assert u_back == pytest.approx(u_drop, abs=1e-12)
    # from then on the feed-forward acts on the change of the upstream web
    for _ in range(3000):
        u_end = c.update(0.0, 7.62, 1e-3, upstream=3e-3)
    assert u_end - u_back == pytest.approx(ff.dc_gain * 1e-3, rel=1e-3)


def test_reduced_gain_deadband() -> None:
    c = _ctrl(soft_deadband=1e-4, deadband_gain=0.25)
    assert c._shape(5e-5) == pytest.approx(1.25e-5)
    assert c._shape(-1e-4) == pytest.approx(-2.5e-5)
    assert c._shape(3e-4) == pytest.approx(3e-4 - 0.75e-4)  # continuous, slope 1 outside
    # a small error moves the stroke a quarter as fast as without the band
    a, b = _ctrl(soft_deadband=1e-4), _ctrl()
    for _ in range(100):
        ua, ub = a.update(5e-5, 7.62, 1e-3), b.update(5e-5, 7.62, 1e-3)
    assert ua == pytest.approx(0.25 * ub, rel=1e-9)


def test_budgeted_design_keeps_margins_for_random_draws_within_tolerance() -> None:
    p = load_profile()
    tol = Tolerances()
    v = p.machine_speed
    corners = [(d, build_plant(q, v)) for d, q in tol.corners(p)]
    pt = design_budgeted(build_plant(p, v), Budget.from_profile(p), corners)
    assert pt.binding in ("sampling", "margins", "robust", "rate", "noise")
    assert pt.worst_pm_deg >= 45.0 and pt.worst_gm_db >= 6.0
    assert pt.budget.noise_ok and pt.budget.rate_ok
    rng = np.random.default_rng(7)
    for _ in range(12):
        draw = {k: float(rng.uniform(-x, x)) for k, x in tol.to_dict().items()}
        m = loop_margins(pt.compensator, build_plant(Tolerances.apply(p, draw), v))
        # python-control's stability_margins, not the search's interpolation
        assert m.stable and m.phase_margin_deg >= 45.0 - 0.3 and m.gain_margin_db >= 6.0, draw
    # the next crossover up failed for the reported reason
    assert pt.rejected and pt.rejected[-1][1] == pt.binding
    assert pt.crossover < pt.rejected[-1][0] and math.isfinite(pt.crossover)
