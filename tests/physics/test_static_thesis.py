"""Static theory (Ch. II) against the thesis' own numbers, its limits and a numeric BVP."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_bvp
from scipy.optimize import brentq
from thesis_data import TABLE_I

from guidectl.errors import PhysicsInputError
from guidectl.physics import Span, static
from guidectl.physics.ends import end_functions


def test_table_I_normal_force_within_scatter() -> None:
    """Table I: measured N_L/(T theta_L) vs Eq. 2.1.21, within the ~15 % scatter."""
    worst = 0.0
    for T, _L, _W, theta, NL, KL, printed in TABLE_I:
        measured = NL / (T * theta)
        assert measured == pytest.approx(printed, rel=0.01)  # the table's own arithmetic
        theory = static.normal_force_ratio(KL)
        worst = max(worst, abs(measured / theory - 1.0))
    assert worst < 0.15


def test_table_I_KL_column_follows_from_the_polystyrene_web() -> None:
    """The KL column is L sqrt(12 T/(E t W^3)) for the 450 000 psi, 0.009 in polystyrene."""
    for T, L, W, _theta, _NL, KL, _ in TABLE_I:
        span = Span.from_inch_units(
            modulus=450_000, thickness=0.009, width=W, length=L, tension=T, speed=100
        )
        assert pytest.approx(KL, rel=0.02) == span.KL


@pytest.mark.parametrize(
    ("shear", "expected", "tol"),
    [(0.0, 1.0, 0.03), (0.005, 1.0, 0.05), (0.1, 0.72, 0.01), (0.25, 0.31, 0.02)],
)
def test_section_2_4_KeL_for_five_percent_correction(
    shear: float, expected: float, tol: float
) -> None:
    """§2.4: (y_L/W)cr = 0.05 needs K_eL ~ 1 (nT/AG < 0.01), 0.72 (0.1), 0.31 (0.25)."""
    kel = brentq(lambda u: static.critical_correction(u, shear) - 0.05, 0.05, 5.0)
    assert kel == pytest.approx(expected, abs=tol)


def test_section_2_5_velocity_effect_steel() -> None:
    """§2.5: steel at 2500 psi, the velocity effect is 10 % at about 2920 ft/min."""
    ft_min = 2920.0
    span = Span.from_inch_units(
        modulus=2.9e7,
        thickness=0.05,
        width=60,
        length=1840,
        tension=2500 * 0.05 * 60,
        speed=ft_min * 12 / 60,
        density=0.283,
    )
    assert span.velocity_effect == pytest.approx(0.10, rel=0.005)
    assert span.KvL == pytest.approx(span.KL * math.sqrt(1 - span.velocity_effect), rel=1e-12)
    # Paper: 0.02 lb/in^3 at 600 psi gives 10 % at 5400 ft/min.
    paper = Span.from_inch_units(
        modulus=5e5,
        thickness=0.004,
        width=100,
        length=100,
        tension=600 * 0.4,
        speed=5400 * 12 / 60,
        density=0.02,
    )
    assert paper.velocity_effect == pytest.approx(0.10, rel=0.01)


def test_section_5_3_steel_example() -> None:
    """§5.3: 60 in steel at 2500 psi: KL = 5.32e-4 L, L ~ 1840 in for KL = 0.98, T1 = 6.14 s,
    W4 = 0.0271 at 1500 ft/min."""
    t = 0.05
    span = Span.from_inch_units(
        modulus=2.9e7,
        thickness=t,
        width=60,
        length=1840,
        tension=2500 * t * 60,
        speed=1500 * 12 / 60,
        density=0.283,
    )
    # KL = (L/W) sqrt(12 S1/E): 5.36e-4 per inch (the thesis rounds to 5.32e-4).
    assert pytest.approx(5.32e-4, rel=0.01) == span.KL / 1840
    assert pytest.approx(1840, rel=0.01) == 0.98 / (span.KL / 1840)
    assert pytest.approx(6.14, abs=0.01) == span.T1
    assert pytest.approx(0.0271, rel=0.01) == span.W4
    # nT/AG = 0.0003 barely moves the answer, as the thesis says (Fig. 2.4.8).
    assert static.critical_correction(0.98, 0.0003) == pytest.approx(0.05, rel=0.05)


@pytest.mark.parametrize(
    ("width", "tension", "length", "KL"), [(1.5, 30, 63, 9.6), (3.0, 46, 30, 2.0)]
)
def test_section_4_7_test_webs(width: float, tension: float, length: float, KL: float) -> None:
    """§4.7: painted polystyrene, E = 510 000 psi, t = 0.009 in."""
    span = Span.from_inch_units(
        modulus=510_000, thickness=0.009, width=width, length=length, tension=tension, speed=300
    )
    assert pytest.approx(KL, abs=0.02) == span.KL


def test_section_2_4_shear_parameter_of_steel() -> None:
    """§2.4: nT/AG for steel at 2500 psi is 0.0003 (G = E / 2.6)."""
    span = Span.from_inch_units(
        modulus=2.9e7,
        thickness=0.05,
        width=60,
        length=1840,
        tension=2500 * 0.05 * 60,
        speed=300,
        shear_modulus=2.9e7 / 2.6,
    )
    assert span.shear_parameter == pytest.approx(0.0003, rel=0.12)
    assert span.KeL == pytest.approx(span.KL / math.sqrt(1 + span.shear_parameter))


def test_curvature_factor_limits() -> None:
    """K_c -> 2/3 as KL -> 0 and -> 1 as KL -> infinity (§2.1); monotone in between."""
    assert static.curvature_factor(1e-5) == pytest.approx(2 / 3, abs=1e-9)
    assert static.curvature_factor(300.0) == pytest.approx(1 - 1 / 300.0, rel=1e-9)
    kl = np.logspace(-3, 2, 200)
    assert np.all(np.diff(static.curvature_factor(kl)) > 0)


def test_shear_forms_reduce_to_bending_forms() -> None:
    """Every shear form -> its no-shear form as nT/AG -> 0."""
    kl = np.array([0.1, 0.5, 1.0, 3.0, 10.0])
    for fn in (
        static.curvature_factor,
        static.normal_force_ratio,
        static.max_moment_ratio,
        static.critical_correction,
    ):
        np.testing.assert_allclose(fn(kl, 1e-12), fn(kl), rtol=1e-9)
    np.testing.assert_allclose(
        static.critical_angle(kl, 0.1, 1e-12), static.critical_angle(kl, 0.1), rtol=1e-9
    )
    xi = np.linspace(0, 1, 11)
    np.testing.assert_allclose(
        static.elastic_curve(xi, 2.0, 1e-12), static.elastic_curve(xi, 2.0), rtol=1e-9, atol=1e-15
    )


def test_bending_closed_forms_match_thesis_printed_equations() -> None:
    """Eqs. 2.1.17, 2.1.21, 2.1.22, 2.1.24 (which the OCR kept intact) as printed."""
    kl = np.array([0.2, 0.7, 1.5, 4.0])
    ch, sh = np.cosh(kl), np.sinh(kl)
    kc = (kl * ch - sh) / (kl * (ch - 1))
    np.testing.assert_allclose(static.curvature_factor(kl), kc, rtol=1e-12)
    np.testing.assert_allclose(static.normal_force_ratio(kl), 1 / (ch - 1), rtol=1e-12)
    np.testing.assert_allclose(static.max_moment_ratio(kl), -sh / (ch - 1) / (kl * kc), rtol=1e-12)
    np.testing.assert_allclose(static.critical_correction(kl), (kl * ch - sh) / sh / 6, rtol=1e-12)
    np.testing.assert_allclose(
        static.critical_angle(kl, 0.05), kl / 6 * 0.05 * (ch - 1) / sh, rtol=1e-12
    )


def test_stress_ratio_is_two_at_the_critical_correction() -> None:
    """(6M + WT)/(WT) = 2 exactly when the inside edge goes slack."""
    for kl, phi in [(0.5, 0.0), (1.0, 0.1), (3.0, 0.0)]:
        ycr = static.critical_correction(kl, phi)
        assert static.stress_ratio(kl, ycr, phi) == pytest.approx(2.0, rel=1e-12)


def _numeric_static_beam(kel: float, phi: float, theta0: float = 0.0):
    """Solve the static span BVP numerically (scipy.solve_bvp): y'''' = Ke^2 y'' with
    y(0) = 0, bending slope(0) = theta0, total slope(L) = 1, y''(L) = 0; L = 1, theta_L = 1.
    Shear angle (thesis' model) gamma = -(phi/(1+phi)) y''' / Ke^2."""
    k2 = kel**2
    c = phi / (1 + phi)

    def rhs(x, y):
        return np.vstack([y[1], y[2], y[3], k2 * y[2]])

    def bc(ya, yb):
        gamma0 = -c * ya[3] / k2
        return np.array([ya[0], ya[1] - gamma0 - theta0, yb[1] - 1.0, yb[2]])

    x = np.linspace(0, 1, 60)
    guess = np.vstack([x**2 / 2, x, np.ones_like(x), np.zeros_like(x)])
    sol = solve_bvp(rhs, bc, x, guess, tol=1e-10, max_nodes=100000)
    assert sol.success
    return sol


@pytest.mark.parametrize(
    ("kel", "phi"), [(0.3, 0.0), (1.0, 0.0), (4.0, 0.0), (0.5, 0.1), (1.0, 0.25)]
)
def test_static_closed_forms_against_numeric_bvp(kel: float, phi: float) -> None:
    """Elastic curve, K_c, N_L and M_0 against an independent numeric solution."""
    sol = _numeric_static_beam(kel, phi)
    xi = np.linspace(0, 1, 21)
    y = sol.sol(xi)
    np.testing.assert_allclose(static.elastic_curve(xi, kel, phi), y[0], atol=1e-7)
    assert static.curvature_factor(kel, phi) == pytest.approx(y[0][-1], rel=1e-7)
    # Side force: N = Q - T y' and Q constant; with N = -EI y''' (thesis' convention),
    # N/T = -y'''/(K^2) = -y'''/(Ke^2 (1+phi)) and N_L/(T theta_L) at x = L.
    nl = -y[3][-1] / (kel**2 * (1 + phi))
    assert static.normal_force_ratio(kel, phi) == pytest.approx(nl, rel=1e-6)
    # Entry moment, thesis' convention M = -EI y'' (total deflection, §2.4):
    # M0/(T yL) = -y''(0) / (K^2 yL) with K^2 = Ke^2 (1 + phi), L = 1.
    m0 = -y[2][0] / (kel**2 * (1 + phi)) / y[0][-1]
    assert static.max_moment_ratio(kel, phi) == pytest.approx(m0, rel=1e-6)


def test_misaligned_entry_against_numeric_bvp() -> None:
    """Eqs. 2.1.25, 2.1.26, 2.1.30 with an entry slope theta_0 = 0.3 theta_L."""
    kl, r = 1.7, 0.3
    sol = _numeric_static_beam(kl, 0.0, theta0=r)
    xi = np.linspace(0, 1, 11)
    y = sol.sol(xi)
    np.testing.assert_allclose(static.elastic_curve_misaligned(xi, kl, r), y[0], atol=1e-7)
    assert static.curvature_factor_misaligned(kl, r) == pytest.approx(y[0][-1], rel=1e-7)
    assert static.entry_moment_misaligned(kl, r) == pytest.approx(-y[2][0] / kl**2, rel=1e-6)
    # 2.1.31/2.1.32: the critical angle and correction shift by theta_0.
    th0 = 0.001
    assert static.critical_angle_misaligned(kl, 0.1, th0) == pytest.approx(
        static.critical_angle(kl, 0.1) + th0
    )
    assert static.critical_correction_misaligned(kl, 0.1, th0) == pytest.approx(
        static.critical_correction(kl) + th0 / 0.1
    )


def test_exit_span_error_is_one_minus_Kc() -> None:
    """Eq. 2.1.34: y_L/(L theta) = 1 - K_c, with or without shear."""
    assert static.exit_span_error(2.0) == pytest.approx(1 - static.curvature_factor(2.0))
    assert static.exit_span_error(0.5, 0.1) == pytest.approx(1 - static.curvature_factor(0.5, 0.1))


def test_end_functions_limits() -> None:
    """f1 -> 6, f2 -> 4, f2/f1 = K_c -> 2/3 as KL -> 0 (ERRATA, 4.1.13)."""
    ef = end_functions(1e-4)
    assert ef.f1 == pytest.approx(6.0, rel=1e-7)
    assert ef.f2 == pytest.approx(4.0, rel=1e-7)
    kl = np.array([0.3, 1.0, 5.0, 30.0])
    ef = end_functions(kl)
    np.testing.assert_allclose(ef.f2 / ef.f1, static.curvature_factor(kl), rtol=1e-12)
    sh, ch = np.sinh(kl), np.cosh(kl)
    np.testing.assert_allclose(ef.f1, kl**2 * sh / (kl * (ch + 1) - 2 * sh), rtol=1e-10)
    np.testing.assert_allclose(ef.f2, kl * (kl * ch - sh) / (kl * sh - 2 * (ch - 1)), rtol=1e-10)


@pytest.mark.parametrize(
    "call",
    [
        lambda: static.curvature_factor(0.0),
        lambda: static.curvature_factor(-1.0),
        lambda: static.curvature_factor(float("nan")),
        lambda: static.curvature_factor(1.0, -0.1),
        lambda: static.critical_angle(1.0, 0.0),
        lambda: static.elastic_curve(1.5, 1.0),
    ],
)
def test_static_rejects_non_physical_input(call) -> None:
    with pytest.raises(PhysicsInputError):
        call()
    with pytest.raises(ValueError):
        call()
