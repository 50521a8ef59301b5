"""The loop plant from a rig profile: gains, the exact delay, the disturbance path."""

from __future__ import annotations

import math

import numpy as np
import pytest

from guidectl.design import build_plant
from guidectl.errors import ConfigError
from guidectl.physics import dynamics
from guidectl.rig import RigProfile


def test_dc_gain_is_the_static_steering_factor(profiles: dict[str, RigProfile]) -> None:
    for p in profiles.values():
        lp = build_plant(p)
        assert lp.dc_gain == pytest.approx(lp.Kc * lp.L_over_L1 * lp.dz_dd, rel=1e-9)
        assert lp.L_over_L1 == pytest.approx(p.spans_entering / p.guide().L1, rel=1e-9)
        # y0 -> y2 with the guide still: unity at DC (the guide alone removes nothing)
        assert complex(lp.disturbance.dcgain()) == pytest.approx(1.0)


def test_continuous_tf_and_block_state_space_agree(profiles: dict[str, RigProfile]) -> None:
    p = profiles["shelton1968"]
    lp = build_plant(p, 0.3 * p.machine_max_speed)
    ss = lp.state_space
    ent = p.entering_span(speed=lp.speed)
    ext = p.exiting_span(speed=lp.speed)
    w0 = dynamics.fixed_roller(ent.KeL, ent.T1)
    w2 = dynamics.between_rollers(ext.KeL, ext.T1, p.exit_sensor_fraction)
    for w in (0.05, 1.0, 10.0, 100.0, 1000.0):
        s = 1j * w
        assert complex(ss[0, 0](s)) == pytest.approx(complex(lp.continuous(s)), rel=1e-9)
        assert complex(ss[0, 1](s)) == pytest.approx(complex(w0(s) * w2(s)), rel=1e-9)
        assert complex(lp.disturbance(s)) == pytest.approx(complex(w0(s) * w2(s)), rel=1e-9)


@pytest.mark.parametrize("k", [0, 1, 3])
def test_delay_is_exactly_z_to_the_minus_k(profiles: dict[str, RigProfile], k: int) -> None:
    p = profiles["shelton1968"]
    base = build_plant(p, delay_cycles=0).discrete()
    lp = build_plant(p, delay_cycles=k)
    pd = lp.discrete()
    at_origin = int(np.sum(np.abs(pd.poles()) < 1e-12))
    assert at_origin == k + int(np.sum(np.abs(base.poles()) < 1e-12))
    assert pd.nstates == base.nstates + k  # no Pade states
    omega = np.array([1.0, 31.4, 300.0, 3000.0])
    ratio = lp.frequency_response(omega) / build_plant(p, delay_cycles=0).frequency_response(omega)
    np.testing.assert_allclose(ratio, np.exp(-1j * omega * k * lp.Ts), rtol=1e-9)


def test_delay_in_loop_cycles_follows_loop_rate(profiles: dict[str, RigProfile]) -> None:
    lp = build_plant(profiles["shelton1968"], loop_rate=250.0, delay_cycles=2)
    assert lp.discrete().dt == pytest.approx(4e-3)
    assert int(np.sum(np.abs(lp.discrete().poles()) < 1e-12)) == 2


def test_rate_limit_is_reported(profiles: dict[str, RigProfile]) -> None:
    lp = build_plant(profiles["shelton1968"])
    assert lp.servo_corner == pytest.approx(2 * math.pi * 15.0)
    assert lp.linear_step_limit == pytest.approx(lp.servo_max_rate / lp.servo_corner)
    assert lp.summary()["servo_linear_step_limit_m"] == pytest.approx(lp.linear_step_limit)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"speed": -1.0}, "speed"),
        ({"speed": 0.0}, "speed"),
        ({"speed": 100.0}, "speed"),
        ({"speed": math.nan}, "speed"),
        ({"loop_rate": 0.0}, "loop_rate"),
        ({"delay_cycles": -1}, "delay_cycles"),
        ({"delay_cycles": 1.5}, "delay_cycles"),
        ({"stroke": 1.0}, "stroke"),
        ({"order": 3}, "order"),
    ],
)
def test_bad_plant_input_names_the_field(
    profiles: dict[str, RigProfile], kwargs: dict[str, float], field: str
) -> None:
    with pytest.raises(ConfigError, match=rf"^{field}:"):
        build_plant(profiles["shelton1968"], **kwargs)
