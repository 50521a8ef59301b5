"""Numerically stable hyperbolic building blocks shared by the web formulas.

The thesis' formulas are ratios of differences such as ``KL cosh KL - sinh KL``
that cancel catastrophically for small KL and overflow for large KL. They are
rewritten here in terms of ``x - tanh x`` and ``1 - sech x`` (series below a
threshold) and ``tanh``/``sech`` (which never overflow).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from guidectl.errors import PhysicsInputError

_SERIES_LIMIT = 0.05

# Taylor coefficients of x - tanh x (odd powers 3..13) and 1 - sech x (even 2..12).
_X_MINUS_TANH = (1 / 3, -2 / 15, 17 / 315, -62 / 2835, 1382 / 155925, -21844 / 6081075)
_ONE_MINUS_SECH = (
    1 / 2,
    -5 / 24,
    61 / 720,
    -277 / 8064,
    50521 / 3628800,
    -540553 / 95800320,
)


def x_minus_tanh(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """Return ``x - tanh(x)`` without cancellation for small ``x``."""
    x = np.asarray(x, dtype=float)
    small = np.abs(x) < _SERIES_LIMIT
    x2 = x * x
    series = np.zeros_like(x)
    power = x * x2
    for c in _X_MINUS_TANH:
        series = series + c * power
        power = power * x2
    return np.where(small, series, x - np.tanh(x))


def one_minus_sech(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """Return ``1 - sech(x)`` without cancellation for small ``x``."""
    x = np.asarray(x, dtype=float)
    small = np.abs(x) < _SERIES_LIMIT
    x2 = x * x
    series = np.zeros_like(x)
    power = x2
    for c in _ONE_MINUS_SECH:
        series = series + c * power
        power = power * x2
    return np.where(small, series, 1.0 - sech(x))


def sech(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """Return ``1 / cosh(x)`` without overflow."""
    ax = np.abs(np.asarray(x, dtype=float))
    e = np.exp(-ax)
    return 2.0 * e / (1.0 + e * e)


def check_kl(KL: ArrayLike, name: str = "KL") -> NDArray[np.float64]:
    """Validate a dimensionless span parameter: finite and strictly positive."""
    arr = np.asarray(KL, dtype=float)
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0.0):
        raise PhysicsInputError(
            f"{name} must be finite and > 0 (got {KL!r}); for the KL -> 0 limit of the "
            "thesis figures use a small value such as 1e-3"
        )
    return arr


def check_shear(shear: ArrayLike) -> NDArray[np.float64]:
    """Validate the shear parameter nT/AG: finite and >= 0."""
    arr = np.asarray(shear, dtype=float)
    if not np.all(np.isfinite(arr)) or np.any(arr < 0.0):
        raise PhysicsInputError(f"shear (nT/AG) must be finite and >= 0 (got {shear!r})")
    return arr


def check_finite(name: str, value: object) -> float:
    """A finite float, or :class:`PhysicsInputError` naming ``name``."""
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise PhysicsInputError(f"{name} must be a number (got {value!r})") from exc
    if not np.isfinite(v):
        raise PhysicsInputError(f"{name} must be finite (got {value!r})")
    return v


def check_positive(name: str, value: object, unit: str = "") -> float:
    """A finite float > 0, or :class:`PhysicsInputError` naming ``name``."""
    v = check_finite(name, value)
    if v <= 0.0:
        suffix = f" {unit}" if unit else ""
        raise PhysicsInputError(f"{name} must be finite and > 0{suffix} (got {value!r})")
    return v


def as_result(value: NDArray[np.float64]) -> float | NDArray[np.float64]:
    """Return a Python float for 0-d results, the array otherwise."""
    value = np.asarray(value, dtype=float)
    return float(value) if value.ndim == 0 else value
