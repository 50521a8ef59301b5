"""Model mismatch: the virtual rig's true machine, drawn from the profile's tolerances.

The controller designs on the nominal :class:`~guidectl.rig.profile.RigProfile`; the
virtual rig runs on a *truth* drawn from it with a seed: every parameter named in the
profile's ``[tolerances]`` table is multiplied by ``1 + delta`` with ``delta`` uniform in
``[-tol, +tol]``, and each sensing head gets its own mounting offset (uniform within
``sensors.mounting_offset``) and its own lag (``sensors.lag`` times its own factor within
``tolerances.sensor_lag``). The nominal truth (``nominal=True``) keeps every value and
has no mounting offsets.

The seed is split with :class:`numpy.random.SeedSequence` into independent streams for
the draw, the sensor noise and the disturbance phases, so that changing one use (e.g.
switching noise off) never changes the others.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, cast

import numpy as np

from guidectl.physics.span import Span
from guidectl.rig.profile import TOLERANCE_KEYS, RigProfile

__all__ = ["N_HEADS", "Truth", "draw_truth", "seed_streams"]

N_HEADS = 4

# tolerance key -> the RigProfile fields it scales
_SCALES: dict[str, tuple[str, ...]] = {
    "modulus": ("web_modulus",),
    "thickness": ("web_thickness",),
    "width": ("web_width",),
    "tension": ("machine_tension",),
    "speed": ("machine_speed", "machine_max_speed"),
    "servo_corner": ("servo_corner_frequency",),
    "servo_friction": ("servo_friction",),
    "backlash": ("servo_backlash",),
}


def seed_streams(seed: int) -> tuple[int, int, int]:
    """Three independent 63-bit seeds (truth draw, sensor noise, disturbance phases)."""
    children = np.random.SeedSequence(int(seed)).spawn(3)
    a, b, c = (int(ch.generate_state(1, dtype=np.uint64)[0]) >> 1 for ch in children)
    return a, b, c


@dataclass(frozen=True)
class Truth:
    """The true machine behind the virtual rig.

    Attributes
    ----------
    profile : RigProfile
        The nominal profile with the drawn values in place (SI units).
    nominal : bool
        True when nothing was drawn.
    seed : int
        The seed of the draw.
    factors : dict of str to float
        ``1 + delta`` for every tolerance key (1.0 for the nominal truth).
    head_offsets : tuple of float
        Mounting offset of each head, m (added to what it reports).
    head_lags : tuple of float
        First-order lag of each head, s (0: none).
    """

    profile: RigProfile
    nominal: bool
    seed: int
    factors: dict[str, float]
    head_offsets: tuple[float, float, float, float]
    head_lags: tuple[float, float, float, float]

    @property
    def speed_factor(self) -> float:
        """True speed / set speed (the belt drive's calibration)."""
        return self.factors["speed"]

    @property
    def tension_factor(self) -> float:
        """True tension / set tension (the tension roller's calibration)."""
        return self.factors["tension"]

    def span(self, length: float, speed: float, tension: float) -> Span:
        """A span of the true web (with its true shear modulus, see
        :attr:`RigProfile.true_shear_modulus`) at the given *true* speed and tension."""
        p = self.profile
        return Span(
            modulus=p.web_modulus,
            thickness=p.web_thickness,
            width=p.web_width,
            length=length,
            tension=tension,
            speed=speed,
            shear_modulus=p.true_shear_modulus,
            density=p.web_density,
        )

    def describe(self, speed: float, tension: float) -> dict[str, Any]:
        """The drawn values as a JSON-able dict (SI units; names carry the unit).

        Parameters
        ----------
        speed, tension : float
            The true web speed (m/s) and tension (N) the rig runs at now.
        """
        p = self.profile
        out: dict[str, Any] = {
            "nominal": self.nominal,
            "seed": self.seed,
            "speed_m_s": speed,
            "tension_N": tension,
            "modulus_Pa": p.web_modulus,
            "thickness_m": p.web_thickness,
            "width_m": p.web_width,
            "L_over_L1": p.L_over_L1,
            "servo_corner_hz": p.servo_corner_frequency,
            "servo_tau_s": p.servo_tau,
            "servo_max_acceleration_m_s2": p.servo_max_acceleration,
            "servo_friction_N": p.servo_friction or 0.0,
            "servo_backlash_m": p.servo_backlash or 0.0,
            "head_offsets_m": list(self.head_offsets),
            "head_lags_s": list(self.head_lags),
            "factors": dict(self.factors),
        }
        if speed > 0:
            span = self.span(p.spans_entering, speed, tension)
            out.update(
                {
                    "KL": span.KL,
                    "KeL": span.KeL,
                    "shear_parameter": span.shear_parameter,
                    "T1_s": span.T1,
                    "W4": span.W4 if p.web_density is not None else 0.0,
                }
            )
        else:
            out.update({"KL": None, "KeL": None, "shear_parameter": None, "T1_s": math.inf})
        return out


def draw_truth(profile: RigProfile, seed: int = 0, nominal: bool = False) -> Truth:
    """Draw the true machine from ``profile``'s tolerances.

    Parameters
    ----------
    profile : RigProfile
        The nominal rig.
    seed : int
        Seed of the draw (see :func:`seed_streams`).
    nominal : bool
        Keep every nominal value (no draw, no mounting offsets).

    Returns
    -------
    Truth
    """
    lag = profile.sensors_lag or 0.0
    if nominal:
        factors = dict.fromkeys(TOLERANCE_KEYS, 1.0)
        return Truth(profile, True, int(seed), factors, (0.0, 0.0, 0.0, 0.0), (lag, lag, lag, lag))
    rng = np.random.default_rng(seed_streams(seed)[0])
    factors = {
        k: 1.0 + float(rng.uniform(-1.0, 1.0)) * profile.tolerance(k) for k in TOLERANCE_KEYS
    }
    changes: dict[str, float] = {}
    for key, names in _SCALES.items():
        for name in names:
            value = getattr(profile, name)
            if value is not None:
                changes[name] = value * factors[key]
    true_profile = dataclasses.replace(profile, **cast(dict[str, Any], changes))
    mount = profile.sensors_mounting_offset or 0.0
    offsets = tuple(float(rng.uniform(-mount, mount)) for _ in range(N_HEADS))
    tol_lag = profile.tolerance("sensor_lag")
    lags = tuple(lag * (1.0 + float(rng.uniform(-tol_lag, tol_lag))) for _ in range(N_HEADS))
    return Truth(
        true_profile,
        False,
        int(seed),
        factors,
        (offsets[0], offsets[1], offsets[2], offsets[3]),
        (lags[0], lags[1], lags[2], lags[3]),
    )
