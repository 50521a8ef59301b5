"""Unit conversions for the edges of the program (rig profiles, CLIs, thesis data).

Code inside guidectl works in SI units. The thesis works in inches, pounds force
and seconds; these constants convert at the boundary only.
"""

from __future__ import annotations

INCH = 0.0254
"""One inch in metres."""
FOOT = 12 * INCH
"""One foot in metres."""
FT_PER_MIN = FOOT / 60.0
"""One foot per minute in metres per second."""
LBF = 4.4482216152605
"""One pound force in newtons."""
PSI = LBF / INCH**2
"""One pound per square inch in pascals."""
G_STANDARD = 9.80665
"""Standard gravity, m/s^2 (the thesis uses g = 386 in/s^2)."""
LB_PER_IN3_WEIGHT = 0.45359237 / INCH**3
"""Mass density (kg/m^3) of a material whose weight density is 1 lb/in^3."""
DEG = 3.141592653589793 / 180.0
"""One degree in radians."""


# -- quantities with units, for rig profiles and scenario files --------------------------

_UNITS: dict[str, dict[str, float]] = {
    "length": {"m": 1.0, "mm": 1e-3, "um": 1e-6, "µm": 1e-6, "cm": 1e-2, "in": INCH, "ft": FOOT},
    "speed": {
        "m/s": 1.0,
        "mm/s": 1e-3,
        "um/s": 1e-6,
        "ft/min": FT_PER_MIN,
        "fpm": FT_PER_MIN,
        "in/s": INCH,
        "m/min": 1 / 60.0,
    },
    "force": {"N": 1.0, "kN": 1e3, "lbf": LBF, "lb": LBF},
    "pressure": {"Pa": 1.0, "kPa": 1e3, "MPa": 1e6, "GPa": 1e9, "psi": PSI},
    "density": {"kg/m^3": 1.0, "kg/m3": 1.0, "g/cm^3": 1e3, "lb/in^3": LB_PER_IN3_WEIGHT},
    "angle": {"rad": 1.0, "deg": DEG, "mrad": 1e-3},
    "frequency": {"Hz": 1.0, "kHz": 1e3, "rad/s": 1 / (2 * 3.141592653589793)},
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "min": 60.0},
    "acceleration": {"m/s^2": 1.0, "mm/s^2": 1e-3, "in/s^2": INCH, "g": G_STANDARD},
    "mass": {"kg": 1.0, "g": 1e-3, "lbm": 0.45359237},
    "fraction": {"%": 1e-2, "": 1.0},
    "dimensionless": {"": 1.0},
}


def parse_quantity(value: object, dimension: str, key: str = "value") -> float:
    """Parse ``"63 in"``, ``"1500 ft/min"``, ``"15 deg"`` … into SI.

    Parameters
    ----------
    value : object
        A string ``"<number> <unit>"``; a bare number only for ``dimensionless``.
    dimension : str
        One of ``length, speed, force, pressure, density, angle, frequency, time,
        acceleration, mass, fraction`` (``"10 %"`` or a bare ``0.1``), ``dimensionless``.
    key : str
        The name of the key being parsed, used in error messages.

    Returns
    -------
    float
        The value in SI units (rad for angles, Hz for frequencies).

    Raises
    ------
    guidectl.errors.ConfigError
        Naming ``key`` and the accepted units.
    """
    from guidectl.errors import ConfigError

    units = _UNITS[dimension]
    if isinstance(value, bool):
        raise ConfigError(
            f"{key}: expected a {dimension} such as '{_example(dimension)}', got {value!r}"
        )
    if isinstance(value, int | float):
        if dimension in ("dimensionless", "fraction"):
            return float(value)
        raise ConfigError(
            f"{key}: a {dimension} needs a unit, e.g. '{_example(dimension)}' (got {value!r}); "
            f"units: {', '.join(u for u in units if u)}"
        )
    if not isinstance(value, str):
        raise ConfigError(f"{key}: expected a string like '{_example(dimension)}', got {value!r}")
    text = value.strip()
    number, _, unit = text.partition(" ")
    unit = unit.strip()
    try:
        x = float(number)
    except ValueError:
        raise ConfigError(f"{key}: cannot read a number in {value!r}") from None
    if not unit and "" not in units:
        raise ConfigError(
            f"{key}: a {dimension} needs a unit, e.g. '{_example(dimension)}' (got {value!r}); "
            f"units: {', '.join(u for u in units if u)}"
        )
    if unit not in units:
        raise ConfigError(
            f"{key}: unknown {dimension} unit {unit!r} in {value!r}; "
            f"use one of {', '.join(u for u in units if u) or '(none)'}"
        )
    import math

    if not math.isfinite(x):
        raise ConfigError(f"{key}: {value!r} is not finite")
    return x * units[unit]


def _example(dimension: str) -> str:
    return {
        "length": "63 in",
        "speed": "1500 ft/min",
        "force": "30 lbf",
        "pressure": "510000 psi",
        "density": "1050 kg/m^3",
        "angle": "15 deg",
        "frequency": "15 Hz",
        "time": "10 s",
        "acceleration": "100 in/s^2",
        "mass": "5 kg",
        "fraction": "10 %",
        "dimensionless": "1.2",
    }[dimension]
