"""The scheduled controllers on the virtual rig (firmware_sim's nonlinear plant).

The rig has what the linear design model lacks: the exact double-slider kinematics,
the servo's rate limit and end stops, and 25 um of sensor noise. Noise-free, the rig
reproduces the linear disturbance response; with the noise, the ZN PID (noise gain
``Kp (1 + N)`` ~ 100) rides the servo's rate limit while the design never touches it.
"""

from __future__ import annotations

import numpy as np
import pytest

from firmware_sim.plant import ActuatorMode, Plant
from guidectl.design import Controller, build_plant, disturbance_response
from guidectl.rig import RigProfile

DT = 1e-3


def _run(p: RigProfile, ctrl: Controller, noise: bool, seconds: float = 3.0) -> dict[str, float]:
    """1 kHz loop on sensor 3, one cycle of link delay, a 1 mm upstream step at 0.5 s."""
    plant = Plant(p, fidelity="second", dt=5e-4, seed=7, disturbances=False, noise=noise)
    n = int(seconds / DT)
    y2 = np.zeros(n)
    at_limit = 0
    u_prev = 0.0
    for i in range(n):
        plant.extra_offset = 1e-3 if i >= 500 else 0.0
        out = plant.outputs()
        u = ctrl.update(-out.sensors[2].position, out.speed, DT)
        plant.command_actuator(ActuatorMode.POSITION, u_prev)  # the link's delay
        u_prev = u
        plant.advance(DT)
        y2[i] = plant.y2
        at_limit += abs(plant.stroke_rate) >= 0.999 * p.servo_max_rate
    after = y2[500:]
    return {
        "iae": float(np.sum(np.abs(after)) * DT),
        "rms_before": float(np.std(y2[100:500])),
        "final": float(np.mean(y2[-200:])),
        "at_limit": at_limit / n,
    }


@pytest.mark.parametrize("name", ["shelton1968", "shelton1968-oversteer"])
def test_design_beats_zn_on_the_noisy_rig(name: str, profiles, schedules) -> None:
    p = profiles[name]
    sched, _, zn, _ = schedules[name]
    lim = (-p.guide_max_stroke, p.guide_max_stroke)
    des = _run(p, Controller(sched, limits=lim), noise=True)
    base = _run(p, Controller(zn, limits=lim), noise=True)
    assert des["iae"] < 0.5 * base["iae"]
    assert des["rms_before"] < 0.25 * base["rms_before"]
    assert des["at_limit"] == 0.0 and base["at_limit"] > 0.05
    assert abs(des["final"]) < 5e-6  # integral action (within the noise)


@pytest.mark.parametrize("name", ["shelton1968", "shelton1968-understeer"])
def test_rig_matches_the_linear_design_model(name: str, profiles, schedules) -> None:
    p = profiles[name]
    sched = schedules[name][0]
    res = _run(p, Controller(sched), noise=False)
    lin = disturbance_response(sched.at(p.machine_speed), build_plant(p), 1e-3, horizon=2.5)
    assert res["iae"] == pytest.approx(lin.iae, rel=0.03)
