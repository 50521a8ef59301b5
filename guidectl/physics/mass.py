"""Web mass (thesis Ch. V): moment ratios and the steering guide with inertia.

For a steady sine motion of frequency ``omega`` the undamped span obeys
``y'''' - K^2 y'' - n^4 y = 0`` (Eq. 5.1.6) with ``n^4 = omega^2 (w/g) / EI``;
in the thesis' groups ``(n/K)^4 = (omega T1)^2 W4`` (Eq. 5.1.29). Its roots are
``+-p, +-iq`` (Eqs. 5.1.7, 5.1.8).

The moment ratios compare the end moment of the span with mass to that of the
massless span under the same end motion (Eqs. 5.1.31, 5.1.32)::

    MR_tr = y''(L) [y(0)=y'(0)=0, y(L)=y_L, y'(L)=0]      / (-f1 y_L / L^2)
    MR_ro = y''(L) [y(0)=y'(0)=0, y(L)=0,   y'(L)=theta_L] / ( f2 theta_L / L)

The OCR text's constants 5.1.10 - 5.1.27 are inconsistent (the denominators of
5.1.20 - 5.1.23 disagree), so the ratios are computed here from the 4x4
boundary-value problem itself, in the basis ``sinh(p x), cosh(p x), sin(q x)/q,
cos(q x)``, which tends smoothly to the massless basis as ``omega -> 0``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from guidectl.errors import PhysicsInputError
from guidectl.physics._hyper import as_result, check_kl
from guidectl.physics.ends import end_functions
from guidectl.physics.static import curvature_factor

__all__ = ["moment_ratios", "root_ratios", "steering_guide_with_mass"]

Result = float | NDArray[np.float64]


def root_ratios(wT1: ArrayLike, W4: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Return ``(p/K, q/K)`` of Eqs. 5.1.18, 5.1.19 for ``(n/K)^4 = (omega T1)^2 W4``.

    Parameters
    ----------
    wT1 : array_like
        Dimensionless frequency ``omega T1`` (>= 0).
    W4 : array_like
        Web-mass parameter (Eq. 5.1.30, >= 0).

    Returns
    -------
    (p_over_K, q_over_K) : tuple of ndarray
    """
    w = np.asarray(wT1, dtype=float)
    m4 = np.asarray(W4, dtype=float)
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise PhysicsInputError(f"wT1 must be finite and >= 0 (got {wT1!r})")
    if not np.all(np.isfinite(m4)) or np.any(m4 < 0):
        raise PhysicsInputError(f"W4 must be finite and >= 0 (got {W4!r})")
    m = w * w * m4
    root = np.sqrt(1.0 + 4.0 * m)
    p = np.sqrt(0.5 * (1.0 + root))
    q = np.sqrt(2.0 * m / (1.0 + root))  # = sqrt((root - 1)/2) without cancellation
    return p, q


def _end_curvatures(
    KL: NDArray[np.float64], wT1: NDArray[np.float64], W4: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``L^2 y''(L)`` for unit end translation and ``L y''(L)`` for unit end rotation."""
    pk, qk = root_ratios(wT1, W4)
    u, pk, qk = np.broadcast_arrays(KL, pk, qk)
    P = u * pk
    Q = u * qk
    zeros = np.zeros_like(P)
    ones = np.ones_like(P)
    sinq_over_q = np.sinc(Q / np.pi)  # sin(Q)/Q, 1 at Q = 0
    # Rows: y(0), y'(0), y(1), y'(1) in xi = x/L; columns: sinh, cosh, sin(Q xi)/Q, cos.
    M = np.stack(
        [
            np.stack([zeros, ones, zeros, ones], axis=-1),
            np.stack([P, zeros, ones, zeros], axis=-1),
            np.stack([np.sinh(P), np.cosh(P), sinq_over_q, np.cos(Q)], axis=-1),
            np.stack([P * np.cosh(P), P * np.sinh(P), np.cos(Q), -Q * np.sin(Q)], axis=-1),
        ],
        axis=-2,
    )
    rhs = np.zeros(P.shape + (4, 2))
    rhs[..., 2, 0] = 1.0  # translation: y(1) = 1
    rhs[..., 3, 1] = 1.0  # rotation:    y'(1) = 1
    coef = np.linalg.solve(M, rhs)
    curv = np.stack(
        [P**2 * np.sinh(P), P**2 * np.cosh(P), -Q * np.sin(Q), -(Q**2) * np.cos(Q)], axis=-1
    )
    ypp = np.einsum("...i,...ij->...j", curv, coef)
    return ypp[..., 0], ypp[..., 1]


def moment_ratios(KL: ArrayLike, wT1: ArrayLike, W4: ArrayLike) -> tuple[Result, Result]:
    """Moment ratios ``(MR_tr, MR_ro)`` of a span with mass (Eqs. 5.1.31, 5.1.32).

    Parameters
    ----------
    KL : array_like
        ``K L``; > 0.
    wT1 : array_like
        ``omega T1`` (>= 0).
    W4 : array_like
        Web-mass parameter (Eq. 5.1.30, >= 0).

    Returns
    -------
    (MR_tr, MR_ro) : tuple of float or ndarray
        Both tend to 1 as ``omega T1 -> 0`` and pass through +-infinity at the
        span's lateral resonances.
    """
    u = check_kl(KL)
    w = np.asarray(wT1, dtype=float)
    m4 = np.asarray(W4, dtype=float)
    u, w, m4 = np.broadcast_arrays(u, w, m4)
    ytr, yro = _end_curvatures(u, w, m4)
    ef = end_functions(u)
    mr_tr = ytr / (-np.asarray(ef.f1))
    mr_ro = yro / np.asarray(ef.f2)
    return as_result(mr_tr), as_result(mr_ro)


def steering_guide_with_mass(
    KL: ArrayLike, L_over_L1: float, W4: float, wT1: ArrayLike
) -> NDArray[np.complex128]:
    """Frequency response ``Y_L/Z`` of a steering guide with web mass (Eq. 5.2.2).

    Parameters
    ----------
    KL : array_like
        ``K L``; > 0.
    L_over_L1 : float
        ``L / L1`` of the guide.
    W4 : float
        Web-mass parameter (>= 0); 0 gives Eq. 4.4.4 exactly.
    wT1 : array_like
        ``omega T1`` values (>= 0).

    Returns
    -------
    ndarray of complex
        ``Y_L(j omega)/Z(j omega)`` at each ``omega T1``.
    """
    w = np.asarray(wT1, dtype=float)
    mr_tr, mr_ro = (np.asarray(v) for v in moment_ratios(KL, w, W4))
    f1 = np.asarray(end_functions(KL).f1)
    kc = np.asarray(curvature_factor(KL))
    r = float(L_over_L1)
    s = 1j * w  # T1 s
    ratio = mr_ro / mr_tr
    a2 = s * s / (mr_tr * f1)
    num = a2 + ratio * kc * s + ratio * r * kc
    den = a2 + ratio * kc * s + 1.0
    return np.asarray(num / den, dtype=complex)
