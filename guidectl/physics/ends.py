"""End-condition functions of the massless span (thesis §4.1), re-derived.

At every instant the massless span is the static beam of Eq. 2.1.8 / 2.4.10
under its current end conditions: at the upstream roller (x = 0) displacement
``y_0`` and zero bending slope; at the downstream roller (x = L) displacement
``y_L`` and *total* slope ``theta_L`` (the slope that the steering law 4.1.2
governs). The curvature and the shear angle at x = L are linear in the two end
quantities::

    y''(L)     = -f1 (y_L - y_0) / L**2 + f2 theta_L / L
    gamma_L    =  g1 (y_L - y_0) / L    - g2 theta_L          (shear angle, 4.3.2)

These four functions of ``u = K_e L`` and ``phi = nT/AG`` replace the garbled
Eqs. 4.1.25 - 4.1.47 of the OCR text. They were derived symbolically (the test
suite repeats the derivation with sympy); with ``c = cosh(u/2)``, ``s = sinh(u/2)``,
``v = u/2`` and ``Delta = 2 (1 + 2 phi)(v c - s) + phi s``::

    f1 = u**2 [phi + 2 (1 + 2 phi) s**2] / (2 s Delta)
    f2 = K_c f1,  K_c from Eq. 2.4.17 (so the dynamic theory has the static gain)
    g1 = phi (1 + 2 phi) u c / ((1 + phi) Delta)
    g2 = phi [(1 + 2 phi) u c - (1 + phi) s] / ((1 + phi) Delta)

Without shear ``f1 = (KL)^2 sinh KL / [KL (cosh KL + 1) - 2 sinh KL]`` (Eq. 4.1.13
corrected), ``f2`` is Eq. 4.1.24, and ``g1 = g2 = 0``; ``f1 -> 6``, ``f2 -> 4`` as
``KL -> 0``.

The shear model is the thesis' own (§2.4): the shear angle is ``n N / AG`` with
``N = -EI y'''``; see :mod:`guidectl.physics.static`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from guidectl.errors import PhysicsInputError
from guidectl.physics._hyper import as_result, check_kl, check_shear, sech, x_minus_tanh
from guidectl.physics.static import curvature_factor

__all__ = ["EndFunctions", "end_functions", "f1", "f2", "span_point_functions"]

Result = float | NDArray[np.float64]


class EndFunctions(NamedTuple):
    """The end-condition functions ``f1, f2, g1, g2`` of one span (see module notes)."""

    f1: Result
    f2: Result
    g1: Result
    g2: Result


def end_functions(KL: ArrayLike, shear: ArrayLike = 0.0) -> EndFunctions:
    """Return ``f1, f2, g1, g2`` for ``K_e L`` and ``nT/AG``.

    Parameters
    ----------
    KL : array_like
        ``K L`` (no shear) or ``K_e L``; > 0.
    shear : array_like, optional
        ``nT/AG`` (>= 0).

    Returns
    -------
    EndFunctions
        Named tuple ``(f1, f2, g1, g2)``.
    """
    u = check_kl(KL)
    phi = check_shear(shear)
    v = 0.5 * u
    t = np.tanh(v)
    sv = sech(v)
    # Everything divided by cosh(v)**2 to avoid overflow.
    delta = 2.0 * (1.0 + 2.0 * phi) * x_minus_tanh(v) + phi * t  # Delta / c
    f1v = u * u * (phi * sv * sv + 2.0 * (1.0 + 2.0 * phi) * t * t) / (2.0 * t * delta)
    kc = np.asarray(curvature_factor(u, phi))
    f2v = kc * f1v
    g1v = phi * (1.0 + 2.0 * phi) * u / ((1.0 + phi) * delta)
    g2v = phi * ((1.0 + 2.0 * phi) * u - (1.0 + phi) * t) / ((1.0 + phi) * delta)
    return EndFunctions(as_result(f1v), as_result(f2v), as_result(g1v), as_result(g2v))


def f1(KL: ArrayLike, shear: ArrayLike = 0.0) -> Result:
    """End-translation curvature function ``f1`` (Eq. 4.1.13 corrected; 4.1.32 re-derived).

    Parameters
    ----------
    KL : array_like
        ``K L`` or ``K_e L``; > 0.
    shear : array_like, optional
        ``nT/AG`` (>= 0).

    Returns
    -------
    float or ndarray
        ``f1``; tends to 6 as KL -> 0 without shear.
    """
    return end_functions(KL, shear).f1


def f2(KL: ArrayLike, shear: ArrayLike = 0.0) -> Result:
    """End-rotation curvature function ``f2`` (Eq. 4.1.24; 4.1.47 re-derived).

    Parameters
    ----------
    KL : array_like
        ``K L`` or ``K_e L``; > 0.
    shear : array_like, optional
        ``nT/AG`` (>= 0).

    Returns
    -------
    float or ndarray
        ``f2``; tends to 4 as KL -> 0 without shear, and ``f2/f1 = K_c``.
    """
    return end_functions(KL, shear).f2


def span_point_functions(KL: ArrayLike, x_over_L: ArrayLike) -> tuple[Result, Result]:
    """The interpolation functions ``f4, f5`` of a point inside the span (Eqs. 4.6.2, 4.6.3).

    The massless, shear-free span with ``y(0) = y_0``, ``y'(0) = 0``, ``y(L) = y_L``
    and ``y'(L) = theta_L`` has, at ``x_2``, ``y_2 = y_0 - f4 L theta_L + f5 (y_L - y_0)``
    (Eq. 4.6.4).

    Parameters
    ----------
    KL : array_like
        ``K L``; > 0.
    x_over_L : array_like
        ``x_2 / L`` in [0, 1].

    Returns
    -------
    (f4, f5) : tuple of float or ndarray
        ``f4 = -[(cosh u - 1)(sinh(u xi)/u - xi) - (sinh u - u)(cosh(u xi) - 1)/u]
        / [u sinh u - 2 (cosh u - 1)]`` and
        ``f5 = [(cosh u + 1)(u xi - sinh(u xi)) + sinh u (cosh(u xi) - 1)]
        / [u (cosh u + 1) - 2 sinh u]``.
    """
    u = check_kl(KL)
    xi = np.asarray(x_over_L, dtype=float)
    if not np.all(np.isfinite(xi)) or np.any(xi < 0) or np.any(xi > 1):
        raise PhysicsInputError(f"x_over_L must lie in [0, 1] (got {x_over_L!r})")
    # Rewritten with sinh(a)cosh(b) identities so that every term is a single
    # exponential; all terms are then scaled by exp(-u) against overflow.
    e = np.exp(-u)

    def sc(z: NDArray[np.float64]) -> NDArray[np.float64]:
        return 0.5 * (np.exp(z - u) - np.exp(-z - u))  # sinh(z) e^-u

    def cc(z: NDArray[np.float64]) -> NDArray[np.float64]:
        return 0.5 * (np.exp(z - u) + np.exp(-z - u))  # cosh(z) e^-u

    ux = u * xi
    rest = u * (1.0 - xi)
    num4 = (sc(u) - sc(ux) - sc(rest)) / u - xi * (cc(u) - e) + cc(ux) - e
    den4 = u * sc(u) - 2.0 * (cc(u) - e)
    f4 = -num4 / den4
    num5 = ux * (cc(u) + e) + sc(rest) - sc(ux) - sc(u)
    den5 = u * (cc(u) + e) - 2.0 * sc(u)
    f5 = num5 / den5
    return as_result(f4), as_result(f5)
