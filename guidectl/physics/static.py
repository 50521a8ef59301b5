"""Static behaviour of a steered web span (thesis Ch. II).

All functions are dimensionless and numpy-vectorised. The first argument ``KL``
is the span parameter of the thesis: ``K L = L sqrt(T / EI)`` when ``shear`` is 0
(§2.1), and ``K_e L = K L / sqrt(1 + nT/AG)`` when the shear parameter
``shear = nT/AG`` is given (§2.4, Eq. 2.4.9) -- the thesis' figures 2.4.2-2.4.8
are drawn against ``K_e L``, and so are these functions.

Boundary conditions (§2.1, §2.2, §2.4): at the entering roller (x = 0) the web
has zero displacement and zero *bending* slope; at the guide roller (x = L) the
total slope equals the roller angle ``theta_L`` and the moment is zero.

Shear model: the thesis' own (§2.4), in which the shear angle at the entering
roller is ``n N_0 / AG`` with ``N_0 = -EI y'''(0)``. This is what reproduces the
thesis' numbers (K_e L = 0.98, 0.72, 0.32 for (y_L/W)cr = 0.05 at nT/AG = 0,
0.1, 0.25); with ``a = (1 + 2 nT/AG) / (1 + nT/AG)`` the corrected constants
(ERRATA) are ``D = a cosh K_eL - 1``, ``C1 = -theta_L cosh K_eL / (K_e D)``,
``C2 = theta_L sinh K_eL / (K_e D)``, ``C3 = a theta_L cosh K_eL / D``, ``C4 = -C2``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from guidectl.errors import PhysicsInputError
from guidectl.physics._hyper import (
    as_result,
    check_kl,
    check_shear,
    one_minus_sech,
    x_minus_tanh,
)

__all__ = [
    "critical_angle",
    "critical_angle_misaligned",
    "critical_correction",
    "critical_correction_misaligned",
    "curvature_factor",
    "curvature_factor_misaligned",
    "elastic_curve",
    "elastic_curve_misaligned",
    "entry_moment_misaligned",
    "exit_span_error",
    "max_moment_ratio",
    "normal_force_ratio",
    "stress_ratio",
]

Result = float | NDArray[np.float64]


def _normal_force_inverse(u: NDArray[np.float64], phi: NDArray[np.float64]) -> NDArray:
    """``(1 + 2 phi) cosh u - (1 + phi)`` written without cancellation."""
    s = np.sinh(0.5 * u)
    return phi + 2.0 * (1.0 + 2.0 * phi) * s * s


def curvature_factor(KL: ArrayLike, shear: ArrayLike = 0.0) -> Result:
    """Curvature factor ``K_c = y_L / (L theta_L)`` (Eq. 2.1.17, 2.4.17 corrected).

    Parameters
    ----------
    KL : array_like
        ``K L`` (no shear) or ``K_e L`` (with shear); > 0.
    shear : array_like, optional
        Shear parameter ``nT/AG`` (>= 0). Default 0 (Eq. 2.1.17).

    Returns
    -------
    float or ndarray
        ``K_c``; 2/3 as KL -> 0 (no shear), 1 as KL -> infinity.

    Notes
    -----
    ``K_c = (a K_eL cosh K_eL - sinh K_eL) / (K_eL (a cosh K_eL - 1))`` with
    ``a = (1 + 2 nT/AG)/(1 + nT/AG)``.
    """
    u = check_kl(KL)
    phi = check_shear(shear)
    # Divide numerator and denominator by (1 + phi) cosh u.
    num = (1.0 + phi) * x_minus_tanh(u) + phi * u
    den = u * ((1.0 + phi) * one_minus_sech(u) + phi)
    return as_result(num / den)


def normal_force_ratio(KL: ArrayLike, shear: ArrayLike = 0.0) -> Result:
    """Normal (side) force on the guide roller, ``N_L / (T theta_L)`` (Eq. 2.1.21, 2.4.19).

    Parameters
    ----------
    KL : array_like
        ``K L`` or ``K_e L``; > 0.
    shear : array_like, optional
        ``nT/AG`` (>= 0).

    Returns
    -------
    float or ndarray
        ``1 / ((1 + 2 nT/AG) cosh K_eL - (1 + nT/AG))``; ``1/(cosh KL - 1)`` without shear.
    """
    u = check_kl(KL)
    phi = check_shear(shear)
    return as_result(1.0 / _normal_force_inverse(u, phi))


def max_moment_ratio(KL: ArrayLike, shear: ArrayLike = 0.0) -> Result:
    """Maximum (entry) moment ``M_0 / (T y_L)``, thesis sign (Eq. 2.1.22, 2.4.18).

    Parameters
    ----------
    KL : array_like
        ``K L`` or ``K_e L``; > 0.
    shear : array_like, optional
        ``nT/AG`` (>= 0).

    Returns
    -------
    float or ndarray
        ``-sinh K_eL / (K_eL K_c [(1 + 2 nT/AG) cosh K_eL - (1 + nT/AG)])`` (negative
        for a positive correction; Fig. 2.4.7 plots its negative).
    """
    u = check_kl(KL)
    phi = check_shear(shear)
    kc = np.asarray(curvature_factor(u, phi))
    return as_result(-np.sinh(u) / (u * kc * _normal_force_inverse(u, phi)))


def critical_angle(KL: ArrayLike, width_over_length: ArrayLike, shear: ArrayLike = 0.0) -> Result:
    """Critical guide-roller angle ``theta_L,cr`` in radians (Eq. 2.1.23, 2.4.20).

    The roller angle at which the inside edge of the web at the entering roller
    goes slack (``M_0 = -T W / 6``).

    Parameters
    ----------
    KL : array_like
        ``K L`` or ``K_e L``; > 0.
    width_over_length : array_like
        ``W / L`` of the entering span; > 0.
    shear : array_like, optional
        ``nT/AG`` (>= 0).

    Returns
    -------
    float or ndarray
        ``(K_eL/6)(W/L)[(1 + 2 nT/AG) cosh K_eL - (1 + nT/AG)] / sinh K_eL``.
    """
    u = check_kl(KL)
    phi = check_shear(shear)
    wl = np.asarray(width_over_length, dtype=float)
    if not np.all(np.isfinite(wl)) or np.any(wl <= 0):
        raise PhysicsInputError(
            f"width_over_length must be finite and > 0 (got {width_over_length!r})"
        )
    return as_result(u / 6.0 * wl * _normal_force_inverse(u, phi) / np.sinh(u))


def critical_correction(KL: ArrayLike, shear: ArrayLike = 0.0) -> Result:
    """Largest correction without a slack edge, ``(y_L / W)_cr`` (Eq. 2.1.24, 2.4.21).

    Parameters
    ----------
    KL : array_like
        ``K L`` or ``K_e L``; > 0.
    shear : array_like, optional
        ``nT/AG`` (>= 0).

    Returns
    -------
    float or ndarray
        ``(K_eL/6) K_c [(1 + 2 nT/AG) cosh K_eL - (1 + nT/AG)] / sinh K_eL``.
    """
    u = check_kl(KL)
    phi = check_shear(shear)
    kc = np.asarray(curvature_factor(u, phi))
    return as_result(u / 6.0 * kc * _normal_force_inverse(u, phi) / np.sinh(u))


def stress_ratio(KL: ArrayLike, correction_over_width: ArrayLike, shear: ArrayLike = 0.0) -> Result:
    """Peak-to-average stress ratio ``(6|M_0| + W T) / (W T)`` at the entering roller (§6.1).

    Parameters
    ----------
    KL : array_like
        ``K L`` or ``K_e L``; > 0.
    correction_over_width : array_like
        The steady correction ``y_L / W`` (sign ignored).
    shear : array_like, optional
        ``nT/AG`` (>= 0).

    Returns
    -------
    float or ndarray
        Stress on the outside edge divided by the average stress ``T/(tW)``. It is 2
        exactly at the critical correction (the inside edge then carries no stress).
        Valid only while no edge is slack, i.e. up to :func:`critical_correction`.
    """
    m = np.asarray(max_moment_ratio(KL, shear))
    c = np.abs(np.asarray(correction_over_width, dtype=float))
    return as_result(1.0 + 6.0 * np.abs(m) * c)


def elastic_curve(x_over_L: ArrayLike, KL: ArrayLike, shear: ArrayLike = 0.0) -> Result:
    """Static elastic curve ``y / (L theta_L)`` of the entering span (Eq. 2.1.16, 2.4.16).

    Parameters
    ----------
    x_over_L : array_like
        Position along the span, 0 (entering roller) to 1 (guide roller).
    KL : array_like
        ``K L`` or ``K_e L``; > 0 (broadcast against ``x_over_L``).
    shear : array_like, optional
        ``nT/AG`` (>= 0).

    Returns
    -------
    float or ndarray
        ``y/(L theta_L) = [a xi - sinh(u xi)/u + tanh(u)(cosh(u xi) - 1)/u] / (a - sech u)``
        with ``u = K_eL``, ``xi = x/L``; equals ``K_c`` at ``xi = 1``.
    """
    xi = np.asarray(x_over_L, dtype=float)
    if not np.all(np.isfinite(xi)) or np.any(xi < 0) or np.any(xi > 1):
        raise PhysicsInputError(f"x_over_L must lie in [0, 1] (got {x_over_L!r})")
    u = check_kl(KL)
    phi = check_shear(shear)
    a = (1.0 + 2.0 * phi) / (1.0 + phi)
    ux = u * xi
    body = (a - 1.0) * xi + (xi - np.sinh(ux) / u) + np.tanh(u) * 2.0 * np.sinh(0.5 * ux) ** 2 / u
    return as_result(body / ((a - 1.0) + one_minus_sech(u)))


# -- misaligned entering roller (theta_0 != 0), Eqs. 2.1.25 - 2.1.34 (bending only) ----------


def elastic_curve_misaligned(
    x_over_L: ArrayLike, KL: ArrayLike, theta0_over_thetaL: ArrayLike
) -> Result:
    """Elastic curve with a slope ``theta_0`` at the entering roller (Eq. 2.1.25).

    Parameters
    ----------
    x_over_L : array_like
        Position along the span, 0 to 1.
    KL : array_like
        ``K L``; > 0.
    theta0_over_thetaL : array_like
        Ratio of entry slope to guide-roller angle.

    Returns
    -------
    float or ndarray
        ``y/(L theta_L) = (1 - r) * elastic_curve(x/L, KL) + r x/L``, ``r = theta_0/theta_L``.
    """
    r = np.asarray(theta0_over_thetaL, dtype=float)
    xi = np.asarray(x_over_L, dtype=float)
    return as_result((1.0 - r) * np.asarray(elastic_curve(xi, KL)) + r * xi)


def curvature_factor_misaligned(KL: ArrayLike, theta0_over_thetaL: ArrayLike) -> Result:
    """Correction ``y_L / (L theta_L)`` with an entry slope ``theta_0`` (Eq. 2.1.26).

    Parameters
    ----------
    KL : array_like
        ``K L``; > 0.
    theta0_over_thetaL : array_like
        ``theta_0 / theta_L``.

    Returns
    -------
    float or ndarray
        ``(1 - r) K_c + r``.
    """
    r = np.asarray(theta0_over_thetaL, dtype=float)
    return as_result((1.0 - r) * np.asarray(curvature_factor(KL)) + r)


def entry_moment_misaligned(KL: ArrayLike, theta0_over_thetaL: ArrayLike) -> Result:
    """Entry moment ``M_0 / (T L theta_L)`` with an entry slope ``theta_0`` (Eq. 2.1.30).

    Parameters
    ----------
    KL : array_like
        ``K L``; > 0.
    theta0_over_thetaL : array_like
        ``theta_0 / theta_L``.

    Returns
    -------
    float or ndarray
        ``-(sinh KL / (cosh KL - 1)) (1 - r) / KL``.
    """
    u = check_kl(KL)
    r = np.asarray(theta0_over_thetaL, dtype=float)
    return as_result(-(1.0 - r) * np.asarray(normal_force_ratio(u)) * np.sinh(u) / u)


def critical_angle_misaligned(
    KL: ArrayLike, width_over_length: ArrayLike, theta0: ArrayLike
) -> Result:
    """Critical roller angle with an entry slope ``theta_0`` in rad (Eq. 2.1.31).

    Parameters
    ----------
    KL : array_like
        ``K L``; > 0.
    width_over_length : array_like
        ``W / L``.
    theta0 : array_like
        Entry slope in radians.

    Returns
    -------
    float or ndarray
        ``critical_angle(KL, W/L) + theta_0``.
    """
    return as_result(np.asarray(critical_angle(KL, width_over_length)) + np.asarray(theta0))


def critical_correction_misaligned(
    KL: ArrayLike, width_over_length: ArrayLike, theta0: ArrayLike
) -> Result:
    """Critical correction ``(y_L/W)_cr`` with an entry slope ``theta_0`` (Eq. 2.1.32).

    Parameters
    ----------
    KL : array_like
        ``K L``; > 0.
    width_over_length : array_like
        ``W / L``; > 0.
    theta0 : array_like
        Entry slope in radians.

    Returns
    -------
    float or ndarray
        ``critical_correction(KL) + (L/W) theta_0``.
    """
    wl = np.asarray(width_over_length, dtype=float)
    return as_result(np.asarray(critical_correction(KL)) + np.asarray(theta0) / wl)


def exit_span_error(KL: ArrayLike, shear: ArrayLike = 0.0) -> Result:
    """Error at the next roller of a span entered at a slope ``theta``: ``y_L/(L theta)``.

    For an exiting span whose rollers are parallel but whose web leaves the first
    one at an angle ``theta`` (Eqs. 2.1.33, 2.1.34), valid with the shear form of
    ``K_c`` too.

    Parameters
    ----------
    KL : array_like
        ``K L`` or ``K_e L``; > 0.
    shear : array_like, optional
        ``nT/AG`` (>= 0).

    Returns
    -------
    float or ndarray
        ``1 - K_c``.
    """
    return as_result(1.0 - np.asarray(curvature_factor(KL, shear)))
