"""Web mass (Ch. V): moment ratios against an independent numeric BVP and the thesis."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_bvp

from guidectl.errors import PhysicsInputError
from guidectl.physics import dynamics, mass, static
from guidectl.physics.ends import end_functions


def _numeric_end_curvature(KL: float, wT1: float, W4: float, translate: bool) -> float:
    """Solve y'''' - K^2 y'' - n^4 y = 0 on [0, 1] (L = 1) with scipy.solve_bvp."""
    k2 = KL**2
    n4 = (wT1**2 * W4) * KL**4  # (n/K)^4 = (wT1)^2 W4, n^4 L^4 = (n/K)^4 (KL)^4

    def rhs(x, y):
        return np.vstack([y[1], y[2], y[3], k2 * y[2] + n4 * y[0]])

    def bc(ya, yb):
        if translate:
            return np.array([ya[0], ya[1], yb[0] - 1.0, yb[1]])
        return np.array([ya[0], ya[1], yb[0], yb[1] - 1.0])

    x = np.linspace(0, 1, 80)
    guess = np.vstack([x**2, 2 * x, 2 * np.ones_like(x), np.zeros_like(x)])
    sol = solve_bvp(rhs, bc, x, guess, tol=1e-10, max_nodes=200000)
    assert sol.success
    return float(sol.sol(1.0)[2])


@pytest.mark.parametrize(
    ("KL", "wT1", "W4"),
    [(0.98, 50.0, 0.0271), (2.0, 10.0, 0.01), (0.5, 30.0, 0.1), (5.0, 3.0, 0.001)],
)
def test_moment_ratios_against_numeric_bvp(KL: float, wT1: float, W4: float) -> None:
    mr_tr, mr_ro = mass.moment_ratios(KL, wT1, W4)
    ef = end_functions(KL)
    assert mr_tr == pytest.approx(_numeric_end_curvature(KL, wT1, W4, True) / -ef.f1, rel=1e-6)
    assert mr_ro == pytest.approx(_numeric_end_curvature(KL, wT1, W4, False) / ef.f2, rel=1e-6)


def test_moment_ratios_tend_to_one_at_low_frequency() -> None:
    """§5.3: the moment ratios approach unity as omega T1 -> 0."""
    for KL, W4 in [(0.98, 0.0271), (3.0, 0.1), (10.0, 0.0001)]:
        mr_tr, mr_ro = mass.moment_ratios(KL, np.array([0.0, 1e-3]), W4)
        np.testing.assert_allclose(mr_tr, 1.0, atol=1e-8)
        np.testing.assert_allclose(mr_ro, 1.0, atol=1e-8)


def test_moment_ratios_depart_from_unity_in_the_steel_example() -> None:
    """§5.3, Fig. 5.3.1: for W4 = 0.0271 the ratios depart significantly from unity within
    the frequency range of interest (25 rad/s -> omega T1 ~ 150 for T1 = 6.14 s)."""
    mr_tr, mr_ro = mass.moment_ratios(0.98, np.array([10.0, 50.0, 100.0]), 0.0271)
    assert abs(mr_tr[0] - 1) < 0.05
    assert abs(mr_tr[1] - 1) > 0.3
    assert abs(mr_tr[2] - 1) > 1.0


def test_steel_example_steering_guide_with_mass_is_nearly_unity() -> None:
    """§5.3: for L K_c / L1 = 1 the response with mass stays very close to unity up to
    omega T1 = 100 (it is exactly 1 without mass)."""
    KL = 0.98
    r = 1.0 / static.curvature_factor(KL)
    g = mass.steering_guide_with_mass(KL, r, 0.0271, np.logspace(-2, 2, 200))
    assert np.max(np.abs(np.abs(g) - 1.0)) < 0.005
    assert np.max(np.abs(np.angle(g, deg=True))) < 0.1


def test_massless_limit_is_4_4_4() -> None:
    """W4 = 0: Eq. 5.2.2 is Eq. 4.4.4."""
    wT1 = np.logspace(-2, 2, 30)
    g = mass.steering_guide_with_mass(3.0, 2.5, 0.0, wT1)
    ref = np.array([complex(dynamics.steering_guide(3.0, 1.0, 2.5)(1j * w)) for w in wT1])
    np.testing.assert_allclose(g, ref, rtol=1e-9)


def test_root_ratios() -> None:
    """Eqs. 5.1.18/5.1.19: p^2 - q^2 = K^2 and p q = n^2 (in units of K)."""
    pk, qk = mass.root_ratios(np.array([0.5, 5.0, 50.0]), 0.01)
    m = np.array([0.5, 5.0, 50.0]) ** 2 * 0.01
    np.testing.assert_allclose(pk**2 - qk**2, 1.0, rtol=1e-12)
    np.testing.assert_allclose(pk * qk, np.sqrt(m), rtol=1e-12)
    with pytest.raises(PhysicsInputError, match="W4"):
        mass.root_ratios(1.0, -0.1)
