"""Symbolic re-derivation (sympy) of the shear end functions and of Eqs. 4.3.8 / 4.5.5.

Nothing here is transcribed from the OCR text: the beam solution, its boundary
conditions and the steering laws are written down and solved from scratch, and
the implementation in guidectl.physics is compared with the result.
"""

from __future__ import annotations

import random

import numpy as np
import pytest
import sympy as sp

from guidectl.physics import dynamics, static
from guidectl.physics.ends import end_functions


@pytest.fixture(scope="module")
def derived() -> dict[str, sp.Expr]:
    """Solve the span BVP symbolically (L = 1): y = C1 sinh kx + C2 cosh kx + C3 x + C4,
    shear angle gamma = -(phi/(1+phi)) y'''/k^2 (thesis §2.4 model), bending slope
    psi = y' - gamma; BCs y(0)=0, psi(0)=0, y(1)=Y, y'(1)=theta."""
    x, k, phi, Y, th = sp.symbols("x k phi Y theta", positive=True)
    C = sp.symbols("C1:5")
    y = C[0] * sp.sinh(k * x) + C[1] * sp.cosh(k * x) + C[2] * x + C[3]
    gamma = -(phi / (1 + phi)) * sp.diff(y, x, 3) / k**2
    psi = sp.diff(y, x) - gamma
    sol = sp.solve(
        [y.subs(x, 0), psi.subs(x, 0), y.subs(x, 1) - Y, sp.diff(y, x).subs(x, 1) - th],
        C,
        dict=True,
    )[0]
    ypp = sp.diff(y, x, 2).subs(x, 1).subs(sol)
    gL = gamma.subs(x, 1).subs(sol)
    return {
        "k": k,
        "phi": phi,
        "f1": sp.simplify(-sp.diff(ypp, Y)),
        "f2": sp.simplify(sp.diff(ypp, th)),
        "g1": sp.simplify(sp.diff(gL, Y)),
        "g2": sp.simplify(-sp.diff(gL, th)),
        # static problem: y''(1) = 0 with theta = 1 -> Kc = Y
        "Kc": sp.simplify(sp.solve(ypp.subs(th, 1), Y)[0]),
    }


@pytest.mark.slow
def test_symbolic_end_functions_match_implementation(derived: dict[str, sp.Expr]) -> None:
    rng = random.Random(7)
    k, phi = derived["k"], derived["phi"]
    for _ in range(12):
        u, p = rng.uniform(0.1, 6.0), rng.choice([0.0, rng.uniform(0.0, 0.5)])
        ef = end_functions(u, p)
        for name, value in zip(("f1", "f2", "g1", "g2"), ef, strict=True):
            ref = float(derived[name].subs({k: u, phi: p}).evalf(30))
            assert value == pytest.approx(ref, rel=1e-10, abs=1e-13), (name, u, p)
        kc = float(derived["Kc"].subs({k: u, phi: p}).evalf(30))
        assert static.curvature_factor(u, p) == pytest.approx(kc, rel=1e-10)


@pytest.mark.slow
def test_symbolic_static_curvature_factor_is_the_errata_form(derived: dict[str, sp.Expr]) -> None:
    """The static limit of the dynamic BVP gives ERRATA's 2.4.17 identically."""
    k, phi = derived["k"], derived["phi"]
    a = (1 + 2 * phi) / (1 + phi)
    errata = (a * k * sp.cosh(k) - sp.sinh(k)) / (k * (a * sp.cosh(k) - 1))
    diff = sp.simplify((derived["Kc"] - errata).rewrite(sp.exp))
    assert diff == 0


@pytest.mark.slow
def test_symbolic_no_shear_limits(derived: dict[str, sp.Expr]) -> None:
    """phi -> 0 gives Eqs. 4.1.13 (corrected) and 4.1.24, and g1 = g2 = 0."""
    k, phi = derived["k"], derived["phi"]
    f1_ref = k**2 * sp.sinh(k) / (k * (sp.cosh(k) + 1) - 2 * sp.sinh(k))
    f2_ref = k * (k * sp.cosh(k) - sp.sinh(k)) / (k * sp.sinh(k) - 2 * (sp.cosh(k) - 1))
    assert sp.simplify((derived["f1"].subs(phi, 0) - f1_ref).rewrite(sp.exp)) == 0
    assert sp.simplify((derived["f2"].subs(phi, 0) - f2_ref).rewrite(sp.exp)) == 0
    assert derived["g1"].subs(phi, 0) == 0
    assert derived["g2"].subs(phi, 0) == 0
    assert sp.limit(f1_ref, k, 0) == 6
    assert sp.limit(f2_ref, k, 0) == 4


def test_symbolic_transfer_functions_from_the_steering_laws() -> None:
    """Eliminate the end state from 4.1.2 + 4.1.6 and compare with dynamics.py."""
    s, T1, r = sp.symbols("s T1 r", positive=True)  # r = L/L1
    f1, f2, g1, g2 = sp.symbols("f1 f2 g1 g2", positive=True)
    YL, Z, Y0 = sp.symbols("Y_L Z Y_0")
    V, L = 1 / T1, 1  # L = 1, V = L/T1
    # Steering law 4.1.2: theta_L = theta_r + (dz - dyL)/V, theta_r = z r.
    theta = Z * r + (s * Z - s * YL) / V
    curv = -f1 * (YL - Y0) / L**2 + f2 * theta / L
    gam = g1 * (YL - Y0) / L - g2 * theta
    # 4.1.6: s^2 YL = V^2 curv + s^2 Z - V s gamma
    eq = sp.Eq(s**2 * YL, V**2 * curv + s**2 * Z - V * s * gam)
    yl = sp.solve(eq, YL)[0]
    gz = sp.simplify(yl.subs(Y0, 0) / Z)
    g0 = sp.simplify(yl.subs(Z, 0) / Y0)
    vals = {T1: 0.8, r: 2.7, f1: 0.0, f2: 0.0, g1: 0.0, g2: 0.0}
    for KL, phi in [(0.4, 0.1), (2.0, 0.0), (1.0, 0.25)]:
        ef = end_functions(KL, phi)
        vals.update({f1: ef.f1, f2: ef.f2, g1: ef.g1, g2: ef.g2})
        sys_z = dynamics.steering_guide(KL, 0.8, 2.7, shear=phi)
        sys_0 = dynamics.fixed_roller(KL, 0.8, shear=phi)
        for w in (0.1, 1.0, 4.0):
            ref_z = complex(gz.subs(vals).subs(s, 1j * w).evalf())
            ref_0 = complex(g0.subs(vals).subs(s, 1j * w).evalf())
            assert complex(sys_z(1j * w)) == pytest.approx(ref_z, rel=1e-10)
            assert complex(sys_0(1j * w)) == pytest.approx(ref_0, rel=1e-10)


def test_symbolic_two_roller_displacement_guide() -> None:
    """Eq. 3.8.4 from the span equations 3.8.1 and 3.8.2."""
    s, T3, a, b = sp.symbols("s T3 a b", positive=True)  # a = L/L3, b = L/L1
    YL3, YL, Z = sp.symbols("Y_L3 Y_L Z")
    T = T3 * a  # time constant of span L
    e1 = sp.Eq(T3 * s * YL3, -YL3 + (1 - b) * T3 * s * Z)
    e2 = sp.Eq(T * s * YL, -(YL - YL3) + b * Z + T * s * Z)
    sol = sp.solve([e1, e2], [YL3, YL], dict=True)[0]
    g = sp.simplify(sol[YL] / Z)
    for va, vb in [(0.5, 2.0), (2.0, 0.5)]:
        sys = dynamics.two_roller_displacement_guide(0.6, va, vb)
        for w in (0.3, 3.0):
            ref = complex(g.subs({T3: 0.6, a: va, b: vb, s: 1j * w}).evalf())
            assert complex(sys(1j * w)) == pytest.approx(ref, rel=1e-12)
    assert np.isfinite(float(g.subs({T3: 0.6, a: 0.5, b: 2.0, s: 0})))
