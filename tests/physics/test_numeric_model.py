"""The closed-form Ch. IV transfer functions against an independent numeric span model.

:mod:`guidectl.physics.numeric` solves the static beam boundary-value problem numerically
and integrates the steering laws 4.1.2 / 4.1.6 in time (ERRATA, "A check that needs no
formula from the text"); its simulated frequency response must reproduce
:mod:`guidectl.physics.dynamics`.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
import pytest
from scipy.integrate import solve_bvp

from guidectl.errors import PhysicsInputError
from guidectl.physics import dynamics, static
from guidectl.physics.ends import end_functions, span_point_functions
from guidectl.physics.numeric import NumericSpan, SpanInput, simulate_frequency_response

TOL = 1e-3  # relative complex error demanded of the frequency responses
WT1 = np.array([0.3, 1.0, 3.0])
T1 = 0.8  # s; any value, the responses are functions of w T1


def _closed_form(G: object, T: float, wT: np.ndarray) -> np.ndarray:
    return np.array([complex(G(1j * x / T)) for x in wT])  # type: ignore[operator]


def _rel_err(numeric: np.ndarray, closed: np.ndarray) -> float:
    return float(np.max(np.abs(numeric - closed) / np.abs(closed)))


# -- frequency responses (Eqs. 4.2.7, 4.4.4, 4.3.8, 4.5.5, 4.6.10) ----------------------


@pytest.mark.parametrize("KL", [0.5, 2.0, 10.0])
def test_fixed_roller_response_matches_eq_4_2_7(KL: float) -> None:
    H = simulate_frequency_response(lambda: NumericSpan(KL, T1), WT1)
    G = _closed_form(dynamics.fixed_roller(KL, T1, order=2), T1, WT1)
    assert _rel_err(H, G) < TOL


@pytest.mark.parametrize("L_over_L1", [3.47, 0.28])
@pytest.mark.parametrize("KL", [0.5, 2.0, 10.0])
def test_steering_guide_response_matches_eq_4_4_4(KL: float, L_over_L1: float) -> None:
    H = simulate_frequency_response(lambda: NumericSpan(KL, T1, L_over_L1=L_over_L1), WT1)
    G = _closed_form(dynamics.steering_guide(KL, T1, L_over_L1, order=2), T1, WT1)
    assert _rel_err(H, G) < TOL


@pytest.mark.parametrize("shear", [0.1, 0.25])
@pytest.mark.parametrize("KeL", [0.3, 1.0])
def test_fixed_roller_response_with_shear_matches_eq_4_3_8(KeL: float, shear: float) -> None:
    H = simulate_frequency_response(lambda: NumericSpan(KeL, T1, shear), WT1)
    G = _closed_form(dynamics.fixed_roller(KeL, T1, shear=shear, order=2), T1, WT1)
    assert _rel_err(H, G) < TOL


@pytest.mark.parametrize("L_over_L1", [3.47, 0.28])
@pytest.mark.parametrize("shear", [0.1, 0.25])
@pytest.mark.parametrize("KeL", [0.3, 1.0])
def test_steering_guide_response_with_shear_matches_eq_4_5_5(
    KeL: float, shear: float, L_over_L1: float
) -> None:
    H = simulate_frequency_response(lambda: NumericSpan(KeL, T1, shear, L_over_L1=L_over_L1), WT1)
    G = _closed_form(dynamics.steering_guide(KeL, T1, L_over_L1, shear=shear, order=2), T1, WT1)
    assert _rel_err(H, G) < TOL


@pytest.mark.parametrize(("KeL", "shear"), [(0.3, 0.25), (2.0, 0.0), (10.0, 0.1)])
def test_entering_error_at_steering_guide_matches_fixed_roller(KeL: float, shear: float) -> None:
    """``steering_guide_disturbance``: a y_0 input to a steering guide acts as at a fixed roller."""
    H = simulate_frequency_response(
        lambda: NumericSpan(KeL, T1, shear, L_over_L1=3.47), WT1, drive="y0"
    )
    G = _closed_form(dynamics.steering_guide_disturbance(KeL, T1, shear=shear), T1, WT1)
    assert _rel_err(H, G) < TOL


@pytest.mark.parametrize("x_over_L", [0.25, 0.5, 0.9])
@pytest.mark.parametrize("KL", [0.5, 2.0, 10.0])
def test_between_rollers_response_matches_eq_4_6_10(KL: float, x_over_L: float) -> None:
    T2 = 1.7
    H = simulate_frequency_response(lambda: NumericSpan(KL, T2), WT1, x_over_L=x_over_L)
    G = _closed_form(dynamics.between_rollers(KL, T2, x_over_L, order=2), T2, WT1)
    assert _rel_err(H, G) < TOL


# -- steady state ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("KeL", "shear", "L_over_L1"), [(0.5, 0.0, 3.47), (2.0, 0.0, 0.28), (0.3, 0.25, 1.5)]
)
def test_constant_roller_offset_gives_static_steering_factor(
    KeL: float, shear: float, L_over_L1: float
) -> None:
    """y_L -> K_c L z / L1 with K_c of Eq. 2.4.17; the web ends square to the roller."""
    L = 2.5
    span = NumericSpan(KeL, T1, shear, L_over_L1=L_over_L1, L=L)
    z = 0.004
    dt = T1 / 50
    for _ in range(2000):  # 40 T1
        span.step(dt, z=z)
    kc = float(static.curvature_factor(KeL, shear))
    assert span.yL == pytest.approx(kc * L_over_L1 * z, rel=1e-9)
    assert span.yL_dot == pytest.approx(0.0, abs=1e-12)
    assert span.theta_L == pytest.approx(L_over_L1 * z / L, rel=1e-9)  # theta_r = z/L1
    curvature, _gamma = span.curvature_and_shear(span.yL, span.theta_L)
    assert abs(curvature) * L**2 < 1e-10 * z  # zero moment at the guide roller


def test_fixed_roller_steady_state_follows_the_entering_web() -> None:
    span = NumericSpan(1.0, T1, 0.1)
    for _ in range(2000):
        span.step(T1 / 50, y0=0.003)
    assert span.yL == pytest.approx(0.003, rel=1e-9)
    assert span.theta_L == pytest.approx(0.0, abs=1e-12)
    assert span.position(np.linspace(0.0, 1.0, 5)) == pytest.approx(np.full(5, 0.003))


# -- the numeric beam ------------------------------------------------------------------


@pytest.mark.parametrize(("KeL", "shear"), [(0.3, 0.25), (2.0, 0.0), (10.0, 0.1), (40.0, 0.0)])
def test_influence_coefficients_converge_with_node_count(KeL: float, shear: float) -> None:
    ref = NumericSpan(KeL, T1, shear, nodes=96).influence
    errors = [
        float(np.max(np.abs(NumericSpan(KeL, T1, shear, nodes=n).influence - ref)))
        for n in (8, 12, 16, 24, 32, 48, 64)
    ]
    scale = float(np.max(np.abs(ref)))
    assert errors[-1] < 1e-11 * scale
    # Spectral convergence: monotone down to round-off.
    for coarse, fine in zip(errors, errors[1:], strict=False):
        assert fine <= max(coarse, 1e-11 * scale)
    # The default resolution is converged.
    assert np.max(np.abs(NumericSpan(KeL, T1, shear).influence - ref)) < 1e-11 * scale


def _bvp_influence(u: float, phi: float) -> np.ndarray:
    """The same beam problem solved with scipy's collocation BVP solver."""
    k = phi / (1.0 + phi)
    xi = np.linspace(0.0, 1.0, 101)
    cols = []
    for d, theta in ((1.0, 0.0), (0.0, 1.0)):

        def rhs(_x: np.ndarray, Y: np.ndarray) -> np.ndarray:
            return np.vstack([Y[1], Y[2], Y[3], u * u * Y[2]])

        def bc(a: np.ndarray, b: np.ndarray, d: float = d, theta: float = theta) -> np.ndarray:
            return np.array([a[0], u * u * a[1] + k * a[3], b[0] - d, b[1] - theta])

        sol = solve_bvp(rhs, bc, xi, np.zeros((4, xi.size)), tol=1e-10, max_nodes=100_000)
        assert sol.success
        end = sol.sol(1.0)
        cols.append((end[2], -k * end[3] / (u * u)))
    return np.array([[cols[0][0], cols[1][0]], [cols[0][1], cols[1][1]]])


@pytest.mark.parametrize(("KeL", "shear"), [(0.3, 0.25), (1.0, 0.1), (2.0, 0.0), (10.0, 0.0)])
def test_influence_coefficients_match_scipy_solve_bvp(KeL: float, shear: float) -> None:
    ref = _bvp_influence(KeL, shear)
    got = NumericSpan(KeL, T1, shear).influence
    assert np.max(np.abs(got - ref)) < 1e-6 * np.max(np.abs(ref))


@pytest.mark.parametrize(
    ("KeL", "shear"), [(0.01, 0.0), (0.3, 0.25), (1.0, 0.1), (2.0, 0.0), (10.0, 0.25), (40.0, 0.1)]
)
def test_influence_coefficients_agree_with_end_functions(KeL: float, shear: float) -> None:
    """Cross-check of :mod:`guidectl.physics.ends`: I = [[-f1, f2], [g1, -g2]]."""
    ef = end_functions(KeL, shear)
    closed = np.array([[-ef.f1, ef.f2], [ef.g1, -ef.g2]], dtype=float)
    got = NumericSpan(KeL, T1, shear).influence
    assert got == pytest.approx(closed, rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("KL", [0.5, 2.0, 10.0])
def test_shape_coefficients_are_f5_and_minus_f4(KL: float) -> None:
    xi = np.linspace(0.0, 1.0, 11)
    p, q = NumericSpan(KL, T1).shape_coefficients(xi)
    f4, f5 = span_point_functions(KL, xi)
    assert p == pytest.approx(f5, abs=1e-12)
    assert q == pytest.approx(-np.asarray(f4), abs=1e-12)
    assert (p[0], p[-1], q[0], q[-1]) == pytest.approx((0.0, 1.0, 0.0, 0.0), abs=1e-13)


def test_position_interpolates_between_the_end_states() -> None:
    span = NumericSpan(2.0, T1, 0.1, L_over_L1=1.2, L=3.0)
    for k in range(100):
        t = k * 0.01
        span.step(0.01, y0=0.001 * t, dy0=0.001, z=0.002 * t, dz=0.002)
    assert span.position(1.0) == pytest.approx(span.yL, abs=1e-15)
    assert span.position(0.0) == pytest.approx(span.inputs.y0, abs=1e-15)
    assert span.time == pytest.approx(1.0)


# -- time stepping ---------------------------------------------------------------------


def _sine(w: float, steering: bool) -> Callable[[float], SpanInput]:
    def excitation(t: float) -> SpanInput:
        s, c = np.sin(w * t), np.cos(w * t)
        if steering:
            return SpanInput(0.0, 0.0, s, w * c, -w * w * s)
        return SpanInput(s, w * c)

    return excitation


@pytest.mark.parametrize("L_over_L1", [None, 3.47])
def test_step_with_end_inputs_matches_stagewise_advance(L_over_L1: float | None) -> None:
    w, dt = 2.0 / T1, T1 / 100
    a = NumericSpan(0.5, T1, 0.25, L_over_L1=L_over_L1)
    b = NumericSpan(0.5, T1, 0.25, L_over_L1=L_over_L1)
    ex = _sine(w, L_over_L1 is not None)
    for k in range(500):
        t = k * dt
        a.advance(dt, ex)
        s = ex(t)
        b.step(dt, y0=s.y0, z=s.z, dy0=s.dy0, dz=s.dz, ddz=s.ddz, end=ex(t + dt))
    assert b.yL == pytest.approx(a.yL, abs=1e-7)
    assert b.yL_dot == pytest.approx(a.yL_dot, abs=1e-6)


def test_step_costs_well_under_a_millisecond() -> None:
    span = NumericSpan(2.0, T1, 0.1, L_over_L1=2.0)
    n = 2000
    start = time.thread_time()  # CPU time: a busy machine's scheduler does not count
    for k in range(n):
        span.step(1e-3, z=1e-3 * k, dz=1.0)
    per_step = (time.thread_time() - start) / n
    assert per_step < 2.5e-4


# -- bad input -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"KL": 0.0, "T1": 1.0}, "KL"),
        ({"KL": float("nan"), "T1": 1.0}, "KL"),
        ({"KL": 1.0, "T1": -1.0}, "T1"),
        ({"KL": 1.0, "T1": 1.0, "shear": -0.1}, "shear"),
        ({"KL": 1.0, "T1": 1.0, "L_over_L1": float("inf")}, "L_over_L1"),
        ({"KL": 1.0, "T1": 1.0, "nodes": 4}, "nodes"),
        ({"KL": 1.0, "T1": 1.0, "nodes": 20.5}, "nodes"),
        ({"KL": 1.0, "T1": 1.0, "L": 0.0}, "L"),
    ],
)
def test_non_physical_construction_raises(kwargs: dict, name: str) -> None:
    with pytest.raises(PhysicsInputError, match=name):
        NumericSpan(**kwargs)


def test_non_physical_use_raises() -> None:
    fixed = NumericSpan(1.0, T1)
    with pytest.raises(PhysicsInputError, match="dt"):
        fixed.step(0.0, y0=1.0)
    with pytest.raises(PhysicsInputError, match="z"):
        fixed.step(0.01, z=1.0)  # a fixed roller does not move
    with pytest.raises(PhysicsInputError, match="inputs"):
        fixed.step(0.01, y0=float("nan"))
    with pytest.raises(PhysicsInputError, match="x_over_L"):
        fixed.position(1.5)
    with pytest.raises(PhysicsInputError, match="wT1_values"):
        simulate_frequency_response(lambda: NumericSpan(1.0, T1), [0.0])
    with pytest.raises(PhysicsInputError, match="drive"):
        simulate_frequency_response(lambda: NumericSpan(1.0, T1), [1.0], drive="z")


def test_independent_roller_angle_input_matches_web_at_roller() -> None:
    """theta_r given separately (L_over_L1 = 0) reproduces dynamics.web_at_roller, the
    model a nonlinear double slider needs (angle and lateral shift not proportional)."""
    import numpy as np

    from guidectl.physics import dynamics
    from guidectl.physics.numeric import NumericSpan, SpanInput

    for kl, phi in [(2.0, 0.0), (0.6, 0.2)]:
        T1, L, w = 0.5, 1.3, 2.0  # omega = 2 rad/s, omega T1 = 1
        th_amp = 1e-3
        model = NumericSpan(kl, T1, shear=phi, L_over_L1=0.0, L=L)

        def exc(t: float, _a: float = th_amp, w: float = w) -> SpanInput:
            return SpanInput(theta_r=_a * np.sin(w * t), dtheta_r=_a * w * np.cos(w * t))

        period = 2 * np.pi / w
        n = 512
        dt = period / n
        for _ in range(n * 12):
            model.advance(dt, exc)
        acc = 0j
        for _k in range(n):
            model.advance(dt, exc)
            acc += model.yL * np.exp(-1j * w * model.time)
        measured = 1j * 2 * acc / n / (th_amp * L)  # y_L over the L*theta_r amplitude
        ref = complex(dynamics.web_at_roller(kl, T1, shear=phi)(1j * w)[0, 1])
        assert abs(measured - ref) / abs(ref) < 1e-4
