"""Transfer functions (Ch. III, IV) against the thesis' statements and limits."""

from __future__ import annotations

import control
import numpy as np
import pytest

from guidectl.errors import PhysicsInputError
from guidectl.physics import dynamics, static

W = np.logspace(-2, 2, 81)  # omega T1 values


def freq(sys: control.TransferFunction, wT1: np.ndarray, T1: float = 1.0) -> np.ndarray:
    return np.array([complex(sys(1j * w / T1)) for w in wT1])


def test_first_order_forms() -> None:
    """Eqs. 3.2.3, 3.3.4, 3.4.4, 3.7.3 exactly."""
    T1 = 0.7
    s = control.tf("s")
    for sys, ref in [
        (dynamics.fixed_roller(1.0, T1, order=1), 1 / (T1 * s + 1)),
        (dynamics.steering_guide(1.0, T1, 2.5, order=1), (T1 * s + 2.5) / (T1 * s + 1)),
        (dynamics.between_rollers(1.0, T1, 0.3, order=1), (T1 * 0.7 * s + 1) / (T1 * s + 1)),
        (dynamics.center_pivoted_steering_guide(T1, 4.0), 4.0 / (T1 * s + 1)),
    ]:
        np.testing.assert_allclose(freq(sys, W), freq(ref, W), rtol=1e-12)


def test_fixed_roller_4_2_7_coefficients_and_dc_gain() -> None:
    """Eq. 4.2.7: 1 / (T1^2/f1 s^2 + Kc T1 s + 1)."""
    sys = dynamics.fixed_roller(2.0, 0.5)
    kc = static.curvature_factor(2.0)
    f1 = 4.0 * np.sinh(2.0) / (2.0 * (np.cosh(2.0) + 1) - 2 * np.sinh(2.0))
    np.testing.assert_allclose(sys.den[0][0], [0.25 / f1, kc * 0.5, 1.0], rtol=1e-12)
    assert control.dcgain(sys) == pytest.approx(1.0)


@pytest.mark.parametrize("shear", [0.0, 0.01, 0.1, 0.25])
@pytest.mark.parametrize("KL", [0.3, 1.0, 10.0])
def test_steering_guide_dc_gain_is_static_steering_factor(KL: float, shear: float) -> None:
    """The dynamic theory agrees with the static theory: DC gain = L K_c / L1 (2.4.17)."""
    sys = dynamics.steering_guide(KL, 1.3, 2.0, shear=shear)
    assert control.dcgain(sys) == pytest.approx(2.0 * static.curvature_factor(KL, shear), rel=1e-12)
    assert control.dcgain(dynamics.fixed_roller(KL, 1.3, shear=shear)) == pytest.approx(1.0)


def test_steering_guide_high_frequency_gain_is_one() -> None:
    """§3.3, §4.4: the amplitude ratio approaches unity at high frequency."""
    for order in (1, 2):
        g = dynamics.steering_guide(3.0, 1.0, 3.47, order=order)
        assert abs(complex(g(1e5j))) == pytest.approx(1.0, rel=1e-3)


def test_section_4_7_steering_factors() -> None:
    """§4.7, Figs. 4.7.7 / 4.7.8: KL = 10 with K_c L/L1 = 3.12 and 0.25."""
    kc = static.curvature_factor(10.0)
    assert kc * 3.47 == pytest.approx(3.12, abs=0.01)
    assert control.dcgain(dynamics.steering_guide(10.0, 1.0, 0.25 / kc)) == pytest.approx(0.25)


def test_oversteering_lags_understeering_leads() -> None:
    """§3.3: phase lag with oversteering, phase lead with understeering (both orders, KL=10)."""
    for order in (1, 2):
        over = freq(dynamics.steering_guide(10.0, 1.0, 3.47, order=order), W[:50])
        under = freq(dynamics.steering_guide(10.0, 1.0, 0.28, order=order), W[:50])
        assert np.all(np.angle(over) <= 1e-12)
        assert np.all(np.angle(under) >= -1e-12)


def test_second_order_tends_to_first_order_as_KL_grows() -> None:
    """§4.2, §4.4: as KL grows the second-order response approaches the first-order one
    at low omega T1."""
    low = W[W <= 2.0]
    errs = []
    for KL in (3.0, 10.0, 30.0, 100.0):
        g2 = freq(dynamics.steering_guide(KL, 1.0, 2.0), low)
        g1 = freq(dynamics.steering_guide(KL, 1.0, 2.0, order=1), low)
        f2 = freq(dynamics.fixed_roller(KL, 1.0), low)
        f1 = freq(dynamics.fixed_roller(KL, 1.0, order=1), low)
        errs.append(max(np.max(np.abs(g2 - g1)), np.max(np.abs(f2 - f1))))
    assert all(b < a for a, b in zip(errs, errs[1:], strict=False))
    assert errs[-1] < 0.03


def test_shear_response_lies_between_first_and_second_order() -> None:
    """§4.3: Eq. 4.3.8 "generally" lies between Eqs. 3.2.3 and 4.2.7 for a given K_eL.

    Magnitude: up to about omega T1 = 1.5; above ~2 the shear response dips slightly
    (3 % at omega T1 = 3) below the first-order one. Phase: up to omega T1 ~ 0.6; the
    shear phase lag passes the first-order one near 0.8. The thesis says "generally".
    """
    for kel, phi in [(0.3, 0.1), (0.5, 0.25), (1.0, 0.05)]:
        wts = np.logspace(-1, np.log10(1.5), 20)
        first = freq(dynamics.fixed_roller(kel, 1.0, order=1), wts)
        second = freq(dynamics.fixed_roller(kel, 1.0), wts)
        shear = freq(dynamics.fixed_roller(kel, 1.0, shear=phi), wts)
        lo = np.minimum(np.abs(first), np.abs(second))
        hi = np.maximum(np.abs(first), np.abs(second))
        assert np.all((np.abs(shear) >= lo - 1e-12) & (np.abs(shear) <= hi + 1e-12))
        keep = wts <= 0.6  # the shear phase crosses the first-order one near omega T1 = 0.8
        ph = np.unwrap(np.angle(shear))[keep]
        p1, p2 = np.unwrap(np.angle(first))[keep], np.unwrap(np.angle(second))[keep]
        assert np.all((ph >= np.minimum(p1, p2) - 1e-12) & (ph <= np.maximum(p1, p2) + 1e-12))


def test_shear_dynamics_reduce_to_bending_dynamics() -> None:
    """4.3.8 -> 4.2.7 and 4.5.5 -> 4.4.4 as nT/AG -> 0."""
    for KL in (0.3, 2.0):
        np.testing.assert_allclose(
            freq(dynamics.fixed_roller(KL, 1.0, shear=1e-12), W),
            freq(dynamics.fixed_roller(KL, 1.0), W),
            rtol=1e-7,
        )
        np.testing.assert_allclose(
            freq(dynamics.steering_guide(KL, 1.0, 3.0, shear=1e-12), W),
            freq(dynamics.steering_guide(KL, 1.0, 3.0), W),
            rtol=1e-7,
        )


def test_between_rollers_end_points_and_limits() -> None:
    """4.6.10: at x = 0 the input, at x = L the fixed-roller response; -> 3.4.4 as KL grows."""
    np.testing.assert_allclose(freq(dynamics.between_rollers(2.0, 1.0, 0.0), W), 1.0, atol=1e-12)
    np.testing.assert_allclose(
        freq(dynamics.between_rollers(2.0, 1.0, 1.0), W),
        freq(dynamics.fixed_roller(2.0, 1.0), W),
        rtol=1e-9,
        atol=1e-12,
    )
    low = W[W <= 2.0]
    g2 = freq(dynamics.between_rollers(60.0, 1.0, 0.5), low)
    g1 = freq(dynamics.between_rollers(60.0, 1.0, 0.5, order=1), low)
    assert np.max(np.abs(g2 - g1)) < 0.03
    # "a sensing head in the exiting span always results in a phase lag" (§3.4)
    assert np.all(np.angle(freq(dynamics.between_rollers(1.0, 1.0, 0.5), W)) <= 1e-12)


def test_two_roller_displacement_guide_factors_and_limit() -> None:
    """3.8.4: denominator (T3 L/L3 s + 1)(T3 s + 1); -> 3.3.4 as L/L3 -> 0."""
    T3 = 0.8
    sys = dynamics.two_roller_displacement_guide(T3, 0.5, 2.0)
    np.testing.assert_allclose(sorted(np.real(sys.poles())), sorted([-1 / T3, -1 / (0.5 * T3)]))
    assert control.dcgain(sys) == pytest.approx(2.0)
    lim = dynamics.two_roller_displacement_guide(T3, 1e-9, 2.0)
    # With L/L3 -> 0 the span L has time constant T = T3 L/L3 -> 0; compare with 3.3.4 for T1 = T.
    np.testing.assert_allclose(
        freq(lim, W[:40], T1=T3),
        freq(dynamics.steering_guide(1.0, T3, 2.0, order=1), W[:40], T1=T3),
        rtol=1e-6,
    )


def test_transport_lag_guide() -> None:
    """3.6.6: DC gain 2, -> 3.3.4 with SSF 2 as D1/L -> 0, Pade model matches at low omega."""
    wT1 = np.logspace(-2, 1, 30)
    exact = dynamics.transport_lag_guide_response(wT1, 1.0, 0.2)
    assert abs(dynamics.transport_lag_guide_response([1e-6], 1.0, 0.2)[0] - 2.0) < 1e-5
    np.testing.assert_allclose(
        dynamics.transport_lag_guide_response(wT1, 1.0, 0.0),
        freq(dynamics.steering_guide(1.0, 1.0, 2.0, order=1), wT1),
    )
    pade = freq(dynamics.transport_lag_guide(1.0, 0.2, pade_order=6), wT1)
    np.testing.assert_allclose(pade, exact, atol=1e-6)
    # D1/L = 1 changes drastically with frequency (Fig. 3.6.3): the delay term rotates.
    big = dynamics.transport_lag_guide_response(np.array([3.0, 4.0]), 1.0, 1.0)
    assert abs(big[0] - big[1]) > 0.05


def test_steering_guide_disturbance_and_mimo() -> None:
    """y0 enters a steering guide like a fixed roller; the 1x2 model stacks both paths."""
    g0 = dynamics.steering_guide_disturbance(2.0, 1.0, shear=0.05)
    np.testing.assert_allclose(freq(g0, W), freq(dynamics.fixed_roller(2.0, 1.0, shear=0.05), W))
    mimo = dynamics.steering_guide_mimo(2.0, 1.0, 3.0)
    assert mimo.ninputs == 2 and mimo.noutputs == 1
    gz = dynamics.steering_guide(2.0, 1.0, 3.0)
    assert complex(mimo(0.7j)[0, 0]) == pytest.approx(complex(gz(0.7j)))


@pytest.mark.parametrize(
    "call",
    [
        lambda: dynamics.fixed_roller(1.0, 0.0),
        lambda: dynamics.fixed_roller(1.0, 1.0, order=3),
        lambda: dynamics.steering_guide(-1.0, 1.0, 2.0),
        lambda: dynamics.steering_guide(1.0, 1.0, float("inf")),
        lambda: dynamics.between_rollers(1.0, 1.0, 1.2),
        lambda: dynamics.transport_lag_guide_response([1.0], 1.0, -0.1),
    ],
)
def test_dynamics_reject_non_physical_input(call) -> None:
    with pytest.raises(PhysicsInputError, match=r"\w"):
        call()


@pytest.mark.parametrize(("order", "shear"), [(1, 0.0), (2, 0.0), (2, 0.1)])
def test_web_at_roller_recovers_the_steering_guide(order: int, shear: float) -> None:
    """With theta_r = z/L1 and y0 = 0: y_L = z + W_e0 (-z) + W_Lth (L z/L1) = G_z z."""
    KL, T1, r = 1.5, 0.9, 2.7
    model = dynamics.web_at_roller(KL, T1, shear=shear, order=order)
    gz = dynamics.steering_guide(KL, T1, r, shear=shear, order=order)
    g0 = dynamics.fixed_roller(KL, T1, shear=shear, order=order)
    for w in (0.05, 0.5, 2.0, 20.0):
        h = model(1j * w)
        assert 1 - h[0, 0] + r * h[0, 1] == pytest.approx(complex(gz(1j * w)), rel=1e-12)
        assert h[0, 0] == pytest.approx(complex(g0(1j * w)), rel=1e-12)


@pytest.mark.parametrize(("order", "shear"), [(1, 0.0), (2, 0.0), (2, 0.1)])
def test_the_plain_coefficients_are_the_transfer_functions(order: int, shear: float) -> None:
    """What the virtual rig rebuilds on a speed change without python-control is what the
    transfer functions hold, and their responses agree with the steering guide's (above)."""
    KL, T1 = 1.5, 0.9
    (n_e0, n_th), den = dynamics.web_at_roller_coefficients(KL, T1, shear=shear, order=order)
    tf = dynamics.web_at_roller(KL, T1, shear=shear, order=order)
    for got, want in ((n_e0, tf.num[0][0]), (n_th, tf.num[0][1]), (den, tf.den[0][0])):
        # the same polynomial: control.tf drops leading zeros (g1 = g2 = 0 without shear)
        np.testing.assert_array_equal(np.trim_zeros(np.asarray(got, dtype=float), "f"), want)
    num, den2 = dynamics.between_rollers_coefficients(KL, 1.3, 0.4, order=order)
    between = dynamics.between_rollers(KL, 1.3, 0.4, order=order)
    np.testing.assert_array_equal(np.asarray(num, dtype=float), between.num[0][0])
    np.testing.assert_array_equal(np.asarray(den2, dtype=float), between.den[0][0])
    with pytest.raises(PhysicsInputError, match="x_over_L"):
        dynamics.between_rollers_coefficients(KL, 1.3, 1.5, order=order)
