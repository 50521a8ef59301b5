"""Rig profiles: TOML files describing a web-guiding machine, with units on every value.

A profile is either the name of one shipped with the package (``shelton1968``,
``shelton1968-oversteer``, ``shelton1968-understeer``) or a path to a user's TOML
file. Every numeric value is a string with its unit (``"63 in"``, ``"30 lbf"``,
``"1500 ft/min"``); loading converts to SI. Unknown keys, missing keys, wrong
types and non-physical values raise :class:`~guidectl.errors.RigProfileError`
naming the key (``spans.entering: ...``).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import MISSING, asdict, dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any

from guidectl.errors import ConfigError, PhysicsInputError, RigProfileError
from guidectl.inputs import InputFileError, parse_toml, read_input_text
from guidectl.physics.kinematics import DoubleSlider
from guidectl.physics.span import Span
from guidectl.units import parse_quantity

__all__ = [
    "DEFAULT_PROFILE",
    "TOLERANCE_KEYS",
    "RigProfile",
    "list_profiles",
    "load_profile",
]

DEFAULT_PROFILE = "shelton1968"

# section -> key -> (dimension, required)
_SCHEMA: dict[str, dict[str, tuple[str, bool]]] = {
    "rig": {"name": ("text", True), "description": ("text", False)},
    "web": {
        "modulus": ("pressure", True),
        "thickness": ("length", True),
        "width": ("length", True),
        "density": ("density", False),
        "shear_modulus": ("pressure", False),
        "belt_length": ("length", True),
        "poisson_ratio": ("dimensionless", False),
        "width_variation": ("length", False),
    },
    "machine": {"speed": ("speed", True), "max_speed": ("speed", True), "tension": ("force", True)},
    "spans": {
        "entering": ("length", True),
        "exiting": ("length", True),
        "exit_sensor": ("length", True),
    },
    "guide": {
        "pivot_spacing": ("length", True),
        "ramp_angle": ("angle", True),
        "max_stroke": ("length", True),
    },
    "servo": {
        "corner_frequency": ("frequency", True),
        "max_rate": ("speed", True),
        "max_acceleration": ("acceleration", False),
        "moving_mass": ("mass", False),
        "friction": ("force", False),
        "backlash": ("length", False),
    },
    "sensors": {
        "proportional_band": ("length", True),
        "noise": ("length", True),
        "timeout": ("time", True),
        "lag": ("time", False),
        "mounting_offset": ("length", False),
    },
    "disturbance": {
        "upstream_step": ("length", True),
        "step_period": ("time", True),
        "sine_amplitude": ("length", True),
        "sine_frequency": ("frequency", True),
        "splice_bump": ("length", True),
        "splice_duration": ("time", True),
        "camber_drift": ("length", True),
        "camber_period": ("time", True),
    },
    "loop": {"rate": ("frequency", True)},
    # Model mismatch: the virtual rig draws its truth uniformly within +-these fractions
    # of the nominal values (firmware_sim.truth); the controller designs on the nominal.
    "tolerances": {
        "modulus": ("fraction", False),
        "thickness": ("fraction", False),
        "width": ("fraction", False),
        "tension": ("fraction", False),
        "speed": ("fraction", False),
        "servo_corner": ("fraction", False),
        "servo_friction": ("fraction", False),
        "backlash": ("fraction", False),
        "sensor_lag": ("fraction", False),
    },
}

TOLERANCE_KEYS: tuple[str, ...] = tuple(_SCHEMA["tolerances"])
"""Parameters the virtual rig may draw off nominal (``[tolerances]`` keys)."""

# Values allowed to be zero (everything else numeric must be > 0).
_MAY_BE_ZERO = {
    "sensors.noise",
    "disturbance.upstream_step",
    "disturbance.sine_amplitude",
    "disturbance.splice_bump",
    "disturbance.camber_drift",
    "web.poisson_ratio",
    "web.width_variation",
    "servo.friction",
    "servo.backlash",
    "sensors.lag",
    "sensors.mounting_offset",
    *(f"tolerances.{k}" for k in _SCHEMA["tolerances"]),
}


@dataclass(frozen=True)
class RigProfile:
    """A web-guiding rig in SI units (m, N, m/s, Pa, kg/m^3, rad, Hz, s).

    Attributes are flattened ``section_key`` names of the TOML file, e.g.
    ``spans_entering`` for ``[spans] entering``. Use :func:`load_profile`.
    """

    rig_name: str
    rig_description: str
    web_modulus: float
    web_thickness: float
    web_width: float
    web_density: float | None
    web_shear_modulus: float | None
    web_belt_length: float
    machine_speed: float
    machine_max_speed: float
    machine_tension: float
    spans_entering: float
    spans_exiting: float
    spans_exit_sensor: float
    guide_pivot_spacing: float
    guide_ramp_angle: float
    guide_max_stroke: float
    servo_corner_frequency: float
    servo_max_rate: float
    sensors_proportional_band: float
    sensors_noise: float
    sensors_timeout: float
    disturbance_upstream_step: float
    disturbance_step_period: float
    disturbance_sine_amplitude: float
    disturbance_sine_frequency: float
    disturbance_splice_bump: float
    disturbance_splice_duration: float
    disturbance_camber_drift: float
    disturbance_camber_period: float
    loop_rate: float
    web_poisson_ratio: float | None = None
    web_width_variation: float | None = None
    servo_max_acceleration: float | None = None
    servo_moving_mass: float | None = None
    servo_friction: float | None = None
    servo_backlash: float | None = None
    sensors_lag: float | None = None
    sensors_mounting_offset: float | None = None
    tolerances_modulus: float | None = None
    tolerances_thickness: float | None = None
    tolerances_width: float | None = None
    tolerances_tension: float | None = None
    tolerances_speed: float | None = None
    tolerances_servo_corner: float | None = None
    tolerances_servo_friction: float | None = None
    tolerances_backlash: float | None = None
    tolerances_sensor_lag: float | None = None
    source: str = ""

    # -- physics views -----------------------------------------------------------------
    def entering_span(self, speed: float | None = None, tension: float | None = None) -> Span:
        """The test guide's entering span as a :class:`~guidectl.physics.Span`.

        Parameters
        ----------
        speed, tension : float, optional
            Override the profile's web speed (m/s) and tension (N).

        Returns
        -------
        Span
        """
        return self._span(self.spans_entering, speed, tension)

    def exiting_span(self, speed: float | None = None, tension: float | None = None) -> Span:
        """The span from the guide roller to the next roller."""
        return self._span(self.spans_exiting, speed, tension)

    def _span(self, length: float, speed: float | None, tension: float | None) -> Span:
        return Span(
            modulus=self.web_modulus,
            thickness=self.web_thickness,
            width=self.web_width,
            length=length,
            tension=self.machine_tension if tension is None else tension,
            speed=self.machine_speed if speed is None else speed,
            shear_modulus=self.web_shear_modulus,
            density=self.web_density,
        )

    def guide(self) -> DoubleSlider:
        """The double-slider test steering guide."""
        return DoubleSlider(self.guide_pivot_spacing, self.guide_ramp_angle, self.guide_max_stroke)

    def tolerance(self, key: str) -> float:
        """The ``[tolerances]`` fraction of ``key`` (0 when the profile states none).

        Parameters
        ----------
        key : str
            One of :data:`TOLERANCE_KEYS`.

        Returns
        -------
        float
            A fraction (0.1 for ``"10 %"``).
        """
        if key not in TOLERANCE_KEYS:
            raise ConfigError(f"unknown tolerance {key!r}; expected one of {TOLERANCE_KEYS}")
        value = getattr(self, f"tolerances_{key}")
        return 0.0 if value is None else float(value)

    @property
    def true_shear_modulus(self) -> float | None:
        """Shear modulus of the real web, Pa: ``web.shear_modulus`` if given, else
        ``E / (2 (1 + nu))`` from ``web.poisson_ratio``, else None (shear neglected).

        The design model uses only ``web.shear_modulus``; the virtual rig's ``machine``
        plant uses this, so a profile that gives only the Poisson ratio has a web with
        shear that the design neglects.
        """
        if self.web_shear_modulus is not None:
            return self.web_shear_modulus
        if self.web_poisson_ratio is None:
            return None
        return self.web_modulus / (2.0 * (1.0 + self.web_poisson_ratio))

    @property
    def servo_tau(self) -> float:
        """Time constant of the servo positioner's position loop, s (``1/(2 pi f_c)``)."""
        return 1.0 / (2.0 * math.pi * self.servo_corner_frequency)

    @property
    def L_over_L1(self) -> float:
        """The test guide's steering ratio ``L / L1`` (entering span over the distance to
        the guide's instant centre, App. A); > 1 oversteers."""
        return self.spans_entering / self.guide().L1

    @property
    def exit_sensor_fraction(self) -> float:
        """``x_2 / L2`` of the exiting-span sensing head."""
        return self.spans_exit_sensor / self.spans_exiting

    @classmethod
    def from_header(cls, header: Any, what: str = "header") -> RigProfile:
        """The profile a result file's header describes (the inverse of :meth:`header`).

        Parameters
        ----------
        header : dict
            :meth:`header`'s dictionary, e.g. ``sweep.json``'s ``header.profile``.
        what : str
            Where it comes from, as the error names it.

        Raises
        ------
        RigProfileError
            A field missing or of the wrong type (named), or a number that is not finite.
        """
        if not isinstance(header, dict):
            raise RigProfileError(f"{what}: no rig profile in it")
        kw: dict[str, Any] = {}
        for f in fields(cls):
            optional = f.default is not MISSING
            if f.name not in header:
                if optional:
                    continue
                raise RigProfileError(f"{what}: the rig profile has no {f.name!r}")
            v = header[f.name]
            if f.name in ("rig_name", "rig_description", "source"):
                if not isinstance(v, str):
                    raise RigProfileError(f"{what}: {f.name} must be text (got {v!r})")
            elif v is None and "None" in str(f.type):
                pass
            elif isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise RigProfileError(f"{what}: {f.name} must be a finite number (got {v!r})")
            kw[f.name] = v
        return cls(**kw)

    def header(self) -> dict[str, Any]:
        """A flat, JSON-able description for result-file headers."""
        d = asdict(self)
        span = self.entering_span()
        d.update(
            {
                "KL": span.KL,
                "KeL": span.KeL,
                "shear_parameter": span.shear_parameter,
                "T1_s": span.T1,
                "L1_m": self.guide().L1,
                "L_over_L1": self.L_over_L1,
            }
        )
        return d


def list_profiles() -> list[str]:
    """Names of the rig profiles shipped with guidectl."""
    root = resources.files("guidectl.rig") / "profiles"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


_UPPER: dict[str, tuple[float, str]] = {
    "pressure": (1e12, "1000 GPa is stiffer than diamond"),
    "length": (1e4, "10 km is beyond any web line"),
    "speed": (50.0, "50 m/s (9840 ft/min) is beyond any web line"),
    "force": (1e5, "a web tension beyond 100 kN (22 000 lbf) tears any web"),
    "density": (3e4, "denser than any material"),
    "angle": (3.141592653589793, "an angle beyond 180 deg"),
    "frequency": (2e4, "above 20 kHz no link carries the loop"),
    "time": (1e5, "more than a day"),
}
"""Upper bound (SI) of each dimension of a profile value, with the reason."""


def load_profile(profile: str | Path | None = None) -> RigProfile:
    """Load a rig profile by shipped name or path.

    Parameters
    ----------
    profile : str or Path, optional
        A shipped name (see :func:`list_profiles`) or a TOML path; default
        ``shelton1968``.

    Returns
    -------
    RigProfile

    Raises
    ------
    RigProfileError
        For an unknown name, unreadable file, bad TOML, or any invalid key (named).
    """
    name = DEFAULT_PROFILE if profile is None else str(profile)
    path = Path(name)
    if path.suffix == ".toml" or path.exists():
        try:
            text = read_input_text(path, "profile")
        except InputFileError as exc:
            raise RigProfileError(str(exc)) from None
        except OSError as exc:
            raise RigProfileError(f"rig profile {name!r}: cannot read ({exc.strerror})") from exc
        source = str(path)
    else:
        res = resources.files("guidectl.rig") / "profiles" / f"{name}.toml"
        if not res.is_file():
            raise RigProfileError(
                f"unknown rig profile {name!r}; shipped: {', '.join(list_profiles())}, "
                "or give a path to a .toml file"
            )
        text = res.read_text(encoding="utf-8")
        source = f"guidectl:{name}"
    return parse_profile(text, source)


def parse_profile(text: str, source: str = "<string>") -> RigProfile:
    """Parse the TOML text of a rig profile (see :func:`load_profile`)."""
    try:
        data = parse_toml(text, source)
    except InputFileError as exc:
        raise RigProfileError(str(exc)) from None
    except tomllib.TOMLDecodeError as exc:
        raise RigProfileError(f"{source}: not valid TOML: {exc}") from exc
    for section in data:
        if section not in _SCHEMA:
            raise RigProfileError(
                f"{source}: unknown section [{section}]; expected {', '.join(_SCHEMA)}"
            )
    values: dict[str, Any] = {"source": source}
    for section, keys in _SCHEMA.items():
        table = data.get(section, {})
        if not isinstance(table, dict):
            raise RigProfileError(f"{source}: [{section}] must be a table")
        for key in table:
            if key not in keys:
                raise RigProfileError(
                    f"{source}: unknown key {section}.{key}; expected {', '.join(keys)}"
                )
        for key, (dim, required) in keys.items():
            dotted = f"{section}.{key}"
            field = f"{section}_{key}"
            if key not in table:
                if required:
                    raise RigProfileError(f"{source}: missing key {dotted}")
                values[field] = "" if dim == "text" else None
                continue
            raw = table[key]
            if dim == "text":
                if not isinstance(raw, str):
                    raise RigProfileError(f"{source}: {dotted} must be a string (got {raw!r})")
                values[field] = raw
                continue
            try:
                v = parse_quantity(raw, dim, dotted)
            except ConfigError as exc:
                raise RigProfileError(f"{source}: {exc}") from None
            if v < 0 or (v == 0 and dotted not in _MAY_BE_ZERO) or not math.isfinite(v):
                raise RigProfileError(f"{source}: {dotted} must be > 0 (got {raw!r})")
            hi, why = _UPPER.get(dim, (math.inf, ""))
            if v > hi:
                raise RigProfileError(f"{source}: {dotted} = {raw!r} is too large: {why}")
            values[field] = v
    names = {f.name for f in fields(RigProfile)}
    prof = RigProfile(**{k: v for k, v in values.items() if k in names})
    _check_consistency(prof)
    return prof


def _check_consistency(p: RigProfile) -> None:
    src = p.source
    if p.machine_speed > p.machine_max_speed:
        raise RigProfileError(f"{src}: machine.speed exceeds machine.max_speed")
    if p.spans_exit_sensor >= p.spans_exiting:
        raise RigProfileError(f"{src}: spans.exit_sensor must lie inside spans.exiting")
    if p.servo_friction and not p.servo_moving_mass:
        raise RigProfileError(f"{src}: servo.friction needs servo.moving_mass")
    if p.web_poisson_ratio is not None and not p.web_poisson_ratio < 0.5:
        raise RigProfileError(f"{src}: web.poisson_ratio must lie in [0, 0.5)")
    for key in TOLERANCE_KEYS:
        if not p.tolerance(key) < 0.5:
            raise RigProfileError(f"{src}: tolerances.{key} must be below 50 %")
    if p.guide_ramp_angle >= math.pi / 4:
        raise RigProfileError(f"{src}: guide.ramp_angle must be below 45 deg")
    offset = p.sensors_mounting_offset
    if offset is not None and not abs(offset) <= 0.25 * p.sensors_proportional_band:
        raise RigProfileError(
            f"{src}: sensors.mounting_offset must lie within a quarter of the head's "
            f"proportional band (±{0.25 * p.sensors_proportional_band * 1e3:.4g} mm; got "
            f"{offset * 1e3:.4g} mm): a head mounted that far off sees no edge"
        )
    try:
        p.guide()
        p.entering_span()
    except PhysicsInputError as exc:
        raise RigProfileError(f"{src}: {exc}") from None
