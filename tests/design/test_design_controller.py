"""The 1 kHz controller: exact discretisation, bumpless transfer, anti-windup, cost."""

from __future__ import annotations

import math
import time

import control
import numpy as np
import pytest

from guidectl.design import Compensator, Controller, GainSchedule, build_plant
from guidectl.errors import ConfigError
from guidectl.rig import RigProfile

TS = 1e-3
LEAD = Compensator("pi-lead", 0.3, 0.02, lead_phase_deg=40.0, lead_frequency=31.4, prewarp=31.4)
PID = Compensator("pid", 9.5, 2.9e-3, Td=7.2e-4, N=10.0, prewarp=1095.0)


@pytest.mark.parametrize("comp", [LEAD, PID])
def test_difference_equation_is_the_tustin_prewarped_compensator(comp: Compensator) -> None:
    rng = np.random.default_rng(3)
    e = rng.normal(0.0, 1e-3, 400)
    ctrl = Controller(comp)
    u = np.array([ctrl.update(x, 5.0, TS) for x in e])
    t = np.arange(e.size) * TS
    ref = control.forced_response(control.ss(comp.discrete(TS)), t, e).outputs
    np.testing.assert_allclose(u, ref, rtol=1e-9, atol=1e-15)


def _two_point_schedule() -> GainSchedule:
    slow = Compensator("pi-lead", 0.1, 0.05, 20.0, 20.0, prewarp=20.0)
    fast = Compensator("pi-lead", 1.0, 0.1, 0.0, 30.0, prewarp=30.0)
    return GainSchedule("pi-lead", (1.0, 8.0), (slow, fast))


def _normal_increment(ctrl: Controller, e: float) -> float:
    """|du| one step would give with the present gains and a constant error."""
    g = ctrl.gains()
    return abs(g["Ki_h"] * 2 * e) + 1e-12


def test_bumpless_across_a_speed_change() -> None:
    sched = _two_point_schedule()
    e = 0.5e-3
    ctrl = Controller(sched)
    for _ in range(200):
        u_before = ctrl.update(e, 1.0, TS)
    kp_old = ctrl.gains()["Kp"]
    u_after = ctrl.update(e, 8.0, TS)  # the gains jump tenfold
    kp_new = ctrl.gains()["Kp"]
    assert kp_new == pytest.approx(10 * kp_old)
    jump = abs(u_after - u_before)
    assert jump <= 1.01 * _normal_increment(ctrl, e)
    naive = abs(kp_new - kp_old) * e  # what a plain gain swap would add
    assert jump < 0.1 * naive
    # and back down, and through interpolated speeds
    us = [ctrl.update(e, v, TS) for v in np.geomspace(8.0, 1.0, 50)]
    steps = np.abs(np.diff([u_after, *us]))
    assert np.all(steps <= 1.01 * max(_normal_increment(ctrl, e), 2 * 0.01 * e) + 0.02 * e)


def test_bumpless_with_the_real_schedule(profiles: dict[str, RigProfile], schedules) -> None:
    p = profiles["shelton1968-understeer"]
    sched = schedules["shelton1968-understeer"][0]
    ctrl = Controller(sched, limits=(-p.guide_max_stroke, p.guide_max_stroke))
    e = 0.2e-3
    for _ in range(100):
        u0 = ctrl.update(e, sched.speeds[0], TS)
    u1 = ctrl.update(e, p.machine_max_speed, TS)
    # exactly the integrator's increment: no proportional bump from the new Kp
    assert u1 - u0 == pytest.approx(ctrl.gains()["Ki_h"] * 2 * e, rel=1e-9)


def test_manual_to_automatic_tracks_the_actuator() -> None:
    ctrl = Controller(LEAD)
    ctrl.manual(2e-3)
    e = 0.3e-3
    for _ in range(300):
        assert ctrl.update(e, 5.0, TS) == 2e-3
    assert not ctrl.is_auto
    ctrl.automatic()
    u = ctrl.update(e, 5.0, TS)
    assert abs(u - 2e-3) <= 1.01 * _normal_increment(ctrl, e)
    # switching in with an explicit actuator command and present error
    ctrl.manual(0.0)
    ctrl.automatic(command=-1e-3, error=-0.1e-3)
    u = ctrl.update(-0.1e-3, 5.0, TS)
    assert abs(u + 1e-3) <= 1.01 * _normal_increment(ctrl, 0.1e-3)
    assert ctrl.is_auto


def _run_loop(plant, ctrl: Controller, y0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The discrete plant (delay included) closed with the controller, plain numpy."""
    sysd = plant.discrete_mimo()
    A, B, C, D = (np.asarray(m) for m in (sysd.A, sysd.B, sysd.C, sysd.D))
    x = np.zeros(A.shape[0])
    y2 = np.zeros(y0.size)
    u = np.zeros(y0.size)
    for n, w in enumerate(y0):
        y2[n] = C[0] @ x + D[0, 1] * w
        u[n] = ctrl.update(-y2[n], plant.speed, plant.Ts)
        x = A @ x + B[:, 0] * u[n] + B[:, 1] * w
    return y2, u


def test_anti_windup_no_overshoot_after_long_saturation(
    profiles: dict[str, RigProfile], schedules
) -> None:
    p = profiles["shelton1968"]
    plant = build_plant(p)
    comp = schedules["shelton1968"][0].at(plant.speed)
    lim = 0.2e-3  # the 1 mm step needs ~0.47 mm of stroke: saturated for the whole step
    y0 = np.zeros(6000)
    y0[:3000] = 1e-3
    runs = {}
    for label, limits, tt in (
        ("unlimited", (-1.0, 1.0), None),
        ("back-calculation", (-lim, lim), None),
        ("none", (-lim, lim), 1e9),
    ):
        ctrl = Controller(comp, limits=limits, tracking_time=tt)
        runs[label] = _run_loop(plant, ctrl, y0)
    y_lin, _ = runs["unlimited"]
    y_aw, u_aw = runs["back-calculation"]
    y_wu, u_wu = runs["none"]
    assert np.all(u_aw[2000:3000] == -lim)  # saturated, holding the limit
    after = slice(3000, 6000)
    natural = -np.min(y_lin[after])  # the unsaturated loop's dip when y0 drops back
    # with back-calculation the web comes back with no more dip than that ...
    assert -np.min(y_aw[after]) <= natural
    assert np.sum(u_aw[after] == -lim) < 250
    assert np.max(np.abs(y_aw[5500:])) < 1e-6
    # ... without it the wound-up integrator holds the stroke at the stop and overshoots
    # (2.5x: the proportional-dominant PI winds up less than an integral-dominant one)
    assert -np.min(y_wu[after]) > 2.5 * natural
    assert np.all(u_wu[after] == -lim)


def test_track_back_calculates_an_external_saturation() -> None:
    ctrl = Controller(LEAD)
    for _ in range(50):
        u = ctrl.update(1e-3, 5.0, TS)
        ctrl.track(min(u, 0.1e-3))  # downstream limit the controller does not know
    assert ctrl.saturated
    assert ctrl.command == pytest.approx(0.1e-3)
    assert ctrl.integrator < 0.2e-3  # held near the applied command, not wound up


def test_limits_speed_and_dt_handling(schedules) -> None:
    sched = schedules["shelton1968"][0]
    ctrl = Controller(sched)
    ctrl.limit(-1e-3, 1e-3)
    assert ctrl.limits == (-1e-3, 1e-3)
    assert ctrl.update(1.0, sched.speeds[-1], TS) == 1e-3 and ctrl.saturated
    # out-of-range speeds clamp to the schedule; nan keeps the gains in use
    ctrl.update(0.0, -5.0, TS)
    assert ctrl.gains()["speed"] == sched.speeds[0]
    ctrl.update(0.0, math.nan, TS)
    assert ctrl.gains()["speed"] == sched.speeds[0]
    ctrl.update(0.0, 1e3, TS)
    assert ctrl.gains()["speed"] == sched.speeds[-1]
    with pytest.raises(ConfigError, match="^limit:"):
        ctrl.limit(1.0, -1.0)
    with pytest.raises(ConfigError, match="^dt:"):
        ctrl.update(0.0, 5.0, 0.0)
    with pytest.raises(ConfigError, match="^tracking_time:"):
        Controller(sched, tracking_time=-1.0)


def test_update_is_cheap(schedules) -> None:
    sched = schedules["shelton1968"][0]
    ctrl = Controller(sched, limits=(-0.038, 0.038))
    speeds = np.linspace(sched.speeds[0], sched.speeds[-1], 5000).tolist()
    t0 = time.thread_time()  # the CPU it costs (a shared machine's wall time is noise)
    for v in speeds:  # a speed ramp: the gains are recomputed every few steps
        ctrl.update(1e-4, v, TS)
    per_update = (time.thread_time() - t0) / len(speeds)
    assert per_update < 100e-6  # a small fraction of the 1 ms loop
