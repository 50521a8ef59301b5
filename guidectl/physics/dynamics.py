"""Lateral web transfer functions (thesis Ch. III first order, Ch. IV second order).

Every model is a continuous-time :class:`control.TransferFunction` in seconds,
built from the span time constant ``T1 = L/V`` (or ``T2``, ``T3``) in seconds and
the dimensionless span parameter ``KL`` (``K_e L`` when ``shear = nT/AG > 0``).

The second-order (massless) theory rests on the steering laws::

    dy_L/dt     = V (theta_r - dy/dx|_L) + dz/dt                       (4.1.2)
    d2y_L/dt2   = V^2 d2y/dx2|_L + d2z/dt2 - V d(gamma_L)/dt           (4.1.5 / 4.1.6)

with the span's end curvature and end shear angle given, at every instant, by
the static beam under the current end conditions (:mod:`guidectl.physics.ends`).
For the steering guide this gives (re-derived, it agrees with Eq. 4.5.5)::

    Y_L     (1+g2)/f1 T1^2 s^2 + (Kc + (L/L1) g2/f1) T1 s + L Kc/L1
    ---  =  -------------------------------------------------------
     Z      (1+g2)/f1 T1^2 s^2 + (Kc + g1/f1) T1 s + 1

and for the web at a fixed roller (Eq. 4.3.8)::

    Y_L     g1/f1 T1 s + 1
    ---  =  -----------------------------------------------
    Y_0     (1+g2)/f1 T1^2 s^2 + (Kc + g1/f1) T1 s + 1

which reduce to Eqs. 4.4.4 and 4.2.7 when ``g1 = g2 = 0``.
"""

from __future__ import annotations

import math

import control
import numpy as np
from numpy.typing import ArrayLike, NDArray

from guidectl.errors import PhysicsInputError
from guidectl.physics._hyper import check_finite, check_positive
from guidectl.physics.ends import end_functions, span_point_functions
from guidectl.physics.static import curvature_factor

__all__ = [
    "between_rollers",
    "between_rollers_coefficients",
    "center_pivoted_steering_guide",
    "fixed_roller",
    "steering_guide",
    "steering_guide_disturbance",
    "steering_guide_mimo",
    "transport_lag_guide",
    "transport_lag_guide_response",
    "two_roller_displacement_guide",
    "web_at_roller",
    "web_at_roller_coefficients",
]


def _time_constant(name: str, value: float) -> float:
    return check_positive(name, value, "s")


_finite = check_finite


def _order(order: int) -> int:
    if order not in (1, 2):
        raise PhysicsInputError(f"order must be 1 (Ch. III) or 2 (Ch. IV) (got {order!r})")
    return order


def _second_order_coefficients(KL: float, shear: float) -> tuple[float, float, float, float]:
    """Return ``(A, Kc, B, g2/f1)``: ``A = (1+g2)/f1``, ``B = Kc + g1/f1``."""
    ef = end_functions(KL, shear)
    f1, g1, g2 = float(ef.f1), float(ef.g1), float(ef.g2)
    kc = float(curvature_factor(KL, shear))
    return (1.0 + g2) / f1, kc, kc + g1 / f1, g2 / f1


def fixed_roller(
    KL: float, T1: float, shear: float = 0.0, order: int = 2
) -> control.TransferFunction:
    """Web at a fixed roller for an input at the previous roller, ``Y_L/Y_0``.

    Parameters
    ----------
    KL : float
        ``K L`` (``K_e L`` with shear); > 0. Ignored for ``order=1``.
    T1 : float
        Span time constant ``L/V`` in s.
    shear : float, optional
        ``nT/AG`` (>= 0); only used by the second-order model (Eq. 4.3.8).
    order : {1, 2}
        1: Eq. 3.2.3 ``1/(T1 s + 1)``; 2: Eq. 4.2.7 (no shear) or 4.3.8 (shear).

    Returns
    -------
    control.TransferFunction
        Continuous-time, unity DC gain.
    """
    T1 = _time_constant("T1", T1)
    if _order(order) == 1:
        return control.tf([1.0], [T1, 1.0])
    A, _kc, B, _ = _second_order_coefficients(KL, shear)
    ef = end_functions(KL, shear)
    g1_f1 = float(ef.g1) / float(ef.f1)
    num = [g1_f1 * T1, 1.0] if g1_f1 > 0 else [1.0]
    return control.tf(num, [A * T1**2, B * T1, 1.0])


def steering_guide(
    KL: float, T1: float, L_over_L1: float, shear: float = 0.0, order: int = 2
) -> control.TransferFunction:
    """Web at a steering guide for a lateral roller motion, ``Y_L/Z``.

    The roller turns about an instant centre a distance ``L1`` upstream, so its
    angle is ``z / L1``.

    Parameters
    ----------
    KL : float
        ``K L`` (``K_e L`` with shear); > 0. Ignored for ``order=1``.
    T1 : float
        Entering-span time constant ``L/V`` in s.
    L_over_L1 : float
        ``L / L1``; > 1 oversteers (instant centre inside the span), < 1 understeers.
    shear : float, optional
        ``nT/AG`` (>= 0); second order only.
    order : {1, 2}
        1: Eq. 3.3.4; 2: Eq. 4.4.4 (no shear) or 4.5.5 (shear).

    Returns
    -------
    control.TransferFunction
        DC gain (static steering factor) ``L/L1`` (order 1) or ``K_c L/L1`` (order 2).
    """
    T1 = _time_constant("T1", T1)
    r = _finite("L_over_L1", L_over_L1)
    if _order(order) == 1:
        return control.tf([T1, r], [T1, 1.0])
    A, kc, B, g2_f1 = _second_order_coefficients(KL, shear)
    num = [A * T1**2, (kc + r * g2_f1) * T1, r * kc]
    den = [A * T1**2, B * T1, 1.0]
    return control.tf(num, den)


def web_at_roller(
    KL: float, T1: float, shear: float = 0.0, order: int = 2
) -> control.TransferFunction:
    """The web at a moving, turning roller for arbitrary roller motion (2 inputs, 1 output).

    This is the general form behind :func:`steering_guide` for a mechanism whose
    roller angle ``theta_r`` and lateral position ``z`` are not tied by ``theta_r =
    z/L1`` (a real double slider is nonlinear). In coordinates relative to the
    roller, ``w = y_L - z``, the steering laws 4.1.2 and 4.1.6 give (``T1 = L/V``)::

        (1+g2) T1^2 w'' + (f2+g1) T1 w' + f1 w
            = f1 e0 + g1 T1 e0' + f2 (L theta_r) + g2 T1 (L theta_r)'

    with ``e0 = y_0 - z`` (the web at the entering roller relative to the guide
    roller). First order (Ch. III): ``T1 w' + w = e0 + L theta_r``.

    Parameters
    ----------
    KL : float
        ``K L`` (``K_e L`` with shear); > 0. Ignored for ``order=1``.
    T1 : float
        Entering-span time constant ``L/V`` in s.
    shear : float, optional
        ``nT/AG`` (>= 0); second order only.
    order : {1, 2}
        Chapter III or Chapter IV model.

    Returns
    -------
    control.TransferFunction
        Inputs ``["e0", "Ltheta"]`` (m, m), output ``["w"]`` (m). Both paths are
        strictly proper, so no input derivatives are needed to simulate it.
    """
    (e0_num, lt_num), den = web_at_roller_coefficients(KL, T1, shear=shear, order=order)
    return control.tf(
        [[e0_num, lt_num]],
        [[den, den]],
        inputs=["e0", "Ltheta"],
        outputs=["w"],
    )


def web_at_roller_coefficients(
    KL: float, T1: float, shear: float = 0.0, order: int = 2
) -> tuple[tuple[list[float], list[float]], list[float]]:
    """:func:`web_at_roller` as plain coefficients, without building a transfer function.

    For a simulation that rebuilds the span on every speed change (python-control's
    ``TransferFunction`` costs ~0.6 ms to construct): the very numbers
    :func:`web_at_roller` hands to ``control.tf``.

    Parameters
    ----------
    KL, T1, shear, order
        As for :func:`web_at_roller`.

    Returns
    -------
    ((e0_num, Ltheta_num), den)
        Numerators of the ``e0`` and ``L theta_r`` paths and their common denominator,
        descending powers of ``s``.
    """
    T1 = _time_constant("T1", T1)
    if _order(order) == 1:
        return ([1.0], [1.0]), [T1, 1.0]
    ef = end_functions(KL, shear)
    f1, f2, g1, g2 = (float(v) for v in ef)
    return ([g1 * T1, f1], [g2 * T1, f2]), [(1.0 + g2) * T1**2, (f2 + g1) * T1, f1]


def steering_guide_disturbance(
    KL: float, T1: float, shear: float = 0.0, order: int = 2
) -> control.TransferFunction:
    """Web at a steering guide for an error ``y_0`` at the entering roller, ``Y_L/Y_0``.

    By superposition (the span equations are linear in ``y_0`` and ``z``) the
    ``y_0`` input enters exactly as at a fixed roller: with ``y_L - y_0`` in place of
    ``y_L`` in the translation component, Eq. 4.4.3 / 4.5.4 gains the terms of
    Eq. 4.2.6 / 4.3.7 and nothing else. So the response equals
    :func:`fixed_roller` and shares its denominator with :func:`steering_guide`.

    Parameters
    ----------
    KL, T1, shear, order
        As for :func:`steering_guide`.

    Returns
    -------
    control.TransferFunction
        Unity DC gain: the guide does not by itself remove an entering error.
    """
    return fixed_roller(KL, T1, shear=shear, order=order)


def steering_guide_mimo(
    KL: float, T1: float, L_over_L1: float, shear: float = 0.0, order: int = 2
) -> control.TransferFunction:
    """The steering guide as a 1x2 system: ``Y_L = G_z Z + G_0 Y_0``.

    Parameters
    ----------
    KL, T1, L_over_L1, shear, order
        As for :func:`steering_guide`.

    Returns
    -------
    control.TransferFunction
        One output (``y_L``), inputs ``[z, y_0]``.
    """
    gz = steering_guide(KL, T1, L_over_L1, shear=shear, order=order)
    g0 = steering_guide_disturbance(KL, T1, shear=shear, order=order)
    return control.tf(
        [[gz.num[0][0], g0.num[0][0]]],
        [[gz.den[0][0], g0.den[0][0]]],
        inputs=["z", "y0"],
        outputs=["yL"],
    )


def between_rollers(
    KL: float, T2: float, x_over_L: float, order: int = 2
) -> control.TransferFunction:
    """Web at a point ``x_2`` between two parallel fixed rollers, ``Y_2/Y_0``.

    Parameters
    ----------
    KL : float
        ``K L`` of the span; > 0. Ignored for ``order=1``.
    T2 : float
        Time constant of the whole span ``L2/V`` in s.
    x_over_L : float
        ``x_2 / L2`` in [0, 1]: 0 at the upstream roller, 1 at the downstream one.
    order : {1, 2}
        1: Eq. 3.4.4; 2: Eq. 4.6.10 (shear-free, as in the thesis).

    Returns
    -------
    control.TransferFunction
        Unity DC gain.
    """
    return control.tf(*between_rollers_coefficients(KL, T2, x_over_L, order=order))


def between_rollers_coefficients(
    KL: float, T2: float, x_over_L: float, order: int = 2
) -> tuple[list[float], list[float]]:
    """:func:`between_rollers` as plain ``(num, den)`` coefficients (descending powers of
    ``s``), without building a transfer function; arguments as for :func:`between_rollers`.
    """
    T2 = _time_constant("T2", T2)
    xi = _finite("x_over_L", x_over_L)
    if not 0.0 <= xi <= 1.0:
        raise PhysicsInputError(f"x_over_L must lie in [0, 1] (got {x_over_L!r})")
    if _order(order) == 1:
        return [T2 * (1.0 - xi), 1.0], [T2, 1.0]
    ef = end_functions(KL)
    f1 = float(ef.f1)
    kc = float(curvature_factor(KL))
    f4, f5 = (float(v) for v in span_point_functions(KL, xi))
    num = [T2**2 / f1 * (1.0 - f5), T2 * (kc * (1.0 - f5) + f4), 1.0]
    den = [T2**2 / f1, kc * T2, 1.0]
    return num, den


def center_pivoted_steering_guide(T1: float, L_over_C: float) -> control.TransferFunction:
    """Centre- or end-pivoted steering guide, ``Y_L/Z`` (Eq. 3.7.3).

    Parameters
    ----------
    T1 : float
        Entering-span time constant in s.
    L_over_C : float
        Span length over the pivot-to-actuator distance ``C``.

    Returns
    -------
    control.TransferFunction
        ``(L/C) / (T1 s + 1)``, where ``z`` is the actuator position.
    """
    T1 = _time_constant("T1", T1)
    return control.tf([_finite("L_over_C", L_over_C)], [T1, 1.0])


def two_roller_displacement_guide(
    T3: float, L_over_L3: float, L_over_L1: float
) -> control.TransferFunction:
    """General two-roller displacement guide, ``Y_L/Z`` (Eq. 3.8.4, first order).

    Parameters
    ----------
    T3 : float
        Time constant ``L3/V`` of the entering span in s.
    L_over_L3 : float
        Ratio of the span between the guide rollers to the entering span; > 0.
    L_over_L1 : float
        Static guiding factor ``L/L1`` (2 for a centre-pivoted guide).

    Returns
    -------
    control.TransferFunction
        ``[T3^2 (L/L3) s^2 + (1 + L/L3) T3 s + L/L1] / [(T3 L/L3 s + 1)(T3 s + 1)]``.
    """
    T3 = _time_constant("T3", T3)
    r3 = _finite("L_over_L3", L_over_L3)
    if r3 <= 0:
        raise PhysicsInputError(f"L_over_L3 must be > 0 (got {L_over_L3!r})")
    r1 = _finite("L_over_L1", L_over_L1)
    return control.tf([T3**2 * r3, (1.0 + r3) * T3, r1], [T3**2 * r3, (1.0 + r3) * T3, 1.0])


def transport_lag_guide_response(
    omega: ArrayLike, T1: float, D1_over_L: float
) -> NDArray[np.complex128]:
    """Exact frequency response of the single-roller centre-pivoted displacement guide.

    Eq. 3.6.6, ``Y_D/Z = (T1 s + 1 + exp(-s tau)) / (T1 s + 1)`` with the transport
    lag across the roller ``tau = pi D1 / (2 V) = (pi/2)(D1/L) T1``.

    Parameters
    ----------
    omega : array_like
        Angular frequencies in rad/s.
    T1 : float
        Entering-span time constant in s.
    D1_over_L : float
        Roller diameter over entering-span length; >= 0.

    Returns
    -------
    ndarray of complex
        ``Y_D(j omega) / Z(j omega)``; DC gain 2.
    """
    T1 = _time_constant("T1", T1)
    d = _finite("D1_over_L", D1_over_L)
    if d < 0:
        raise PhysicsInputError(f"D1_over_L must be >= 0 (got {D1_over_L!r})")
    s = 1j * np.asarray(omega, dtype=float)
    tau = 0.5 * math.pi * d * T1
    return (T1 * s + 1.0 + np.exp(-s * tau)) / (T1 * s + 1.0)


def transport_lag_guide(
    T1: float, D1_over_L: float, pade_order: int = 6
) -> control.TransferFunction:
    """Eq. 3.6.6 as a rational model, the delay replaced by a Padé approximant.

    Parameters
    ----------
    T1 : float
        Entering-span time constant in s.
    D1_over_L : float
        Roller diameter over entering-span length; >= 0.
    pade_order : int, optional
        Order of the Padé approximant of ``exp(-s tau)``.

    Returns
    -------
    control.TransferFunction
        Approximation of :func:`transport_lag_guide_response`.
    """
    T1 = _time_constant("T1", T1)
    d = _finite("D1_over_L", D1_over_L)
    if d < 0:
        raise PhysicsInputError(f"D1_over_L must be >= 0 (got {D1_over_L!r})")
    if int(pade_order) < 1:
        raise PhysicsInputError(f"pade_order must be >= 1 (got {pade_order!r})")
    tau = 0.5 * math.pi * d * T1
    lag = control.tf([1.0], [T1, 1.0])
    if tau == 0.0:
        delay = control.tf([1.0], [1.0])
    else:
        num, den = control.pade(tau, int(pade_order))
        delay = control.tf(num, den)
    return control.minreal(1 + delay * lag, verbose=False)
