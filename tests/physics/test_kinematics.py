"""Double-slider kinematics (App. A) against Table II and an independent construction."""

from __future__ import annotations

import math

import numpy as np
import pytest
from thesis_data import TABLE_II

from guidectl.errors import PhysicsInputError, StrokeRangeError
from guidectl.physics.kinematics import DoubleSlider
from guidectl.units import INCH

GUIDE = DoubleSlider(13.75 * INCH, math.radians(15.0))


def test_table_II_reproduced_within_0_3_percent() -> None:
    """Table II vs Eq. A.1.4: RMS error 0.25 %, every entry within 0.4 %.

    The table was computed to about three figures: its +-d pairs differ by up to 0.8 %
    (0.00378 vs 0.00375 at d = -+0.1 in) where A.1.4 allows only 0.1 %, so single
    small-angle entries carry ~0.35 % of rounding noise.
    """
    errors = []
    for d_in, theta in TABLE_II:
        computed = GUIDE.roller_angle(d_in * INCH)
        assert computed == pytest.approx(theta, rel=0.004)
        errors.append(theta / computed - 1.0)
    assert math.sqrt(np.mean(np.square(errors))) < 0.003
    assert abs(np.mean(errors)) < 0.001  # no systematic error


def _independent_angle(L: float, phi: float, d: float) -> float:
    """Pivot 1 at r1 = L/(2 cos phi) - d from the raceway intersection; find pivot 2 on the
    other raceway with |P1 P2| = L (law of cosines, apex angle 180 - 2 phi), return the
    angle of P1P2 from the mid-stroke roller axis."""
    r1 = L / (2 * math.cos(phi)) - d
    # L^2 = r1^2 + r2^2 + 2 r1 r2 cos(2 phi)  ->  r2^2 + 2 r1 cos(2phi) r2 + r1^2 - L^2 = 0
    b = 2 * r1 * math.cos(2 * phi)
    r2 = (-b + math.sqrt(b * b - 4 * (r1 * r1 - L * L))) / 2
    p1 = np.array([-math.cos(phi), math.sin(phi)]) * r1
    p2 = np.array([math.cos(phi), math.sin(phi)]) * r2
    v = p2 - p1
    return math.atan2(v[1], v[0])


def test_A_1_4_against_independent_geometry() -> None:
    L, phi = GUIDE.pivot_spacing, GUIDE.ramp_angle
    for d in np.linspace(-2.0, 2.0, 17) * INCH:
        assert GUIDE.roller_angle(d) == pytest.approx(_independent_angle(L, phi, d), abs=1e-12)


def test_inverse_round_trip() -> None:
    d = np.linspace(-1.5, 1.5, 31) * INCH
    np.testing.assert_allclose(GUIDE.stroke(GUIDE.roller_angle(d)), d, atol=1e-12)


def test_gain_A_1_5_is_the_slope_and_A_1_6_at_centre() -> None:
    L = GUIDE.pivot_spacing
    assert GUIDE.gain(0.0) == pytest.approx(2 * math.sin(GUIDE.ramp_angle))
    for d in (-1.0 * INCH, 0.3 * INCH, 1.4 * INCH):
        h = 1e-7
        slope = (GUIDE.roller_angle(d + h) - GUIDE.roller_angle(d - h)) / (2 * h / L)
        assert GUIDE.gain(d) == pytest.approx(slope, rel=1e-6)


def test_instant_center_distance_sets_the_roller_angle_per_lateral_shift() -> None:
    """L1 = (L/2) cot(phi) at centre, and d(theta)/dz = 1/L1 for the exact mechanism."""
    assert GUIDE.instant_center_distance() == pytest.approx(GUIDE.L1, rel=1e-12)
    assert pytest.approx(6.875 / math.tan(math.radians(15))) == GUIDE.L1 / INCH
    for d in (0.0, 0.8 * INCH, -1.2 * INCH):
        h = 1e-7
        dth = GUIDE.roller_angle(d + h) - GUIDE.roller_angle(d - h)
        dz = GUIDE.lateral_displacement(d + h) - GUIDE.lateral_displacement(d - h)
        assert dth / dz == pytest.approx(1 / GUIDE.instant_center_distance(d), rel=1e-5)


def test_lateral_displacement_near_centre() -> None:
    assert GUIDE.lateral_displacement(0.0) == pytest.approx(0.0, abs=1e-15)
    d = 0.01 * INCH
    assert GUIDE.lateral_displacement(d) == pytest.approx(d * math.cos(GUIDE.ramp_angle), rel=1e-3)


def test_from_instant_center_for_section_4_7_oversteering_setup() -> None:
    """§4.7: L = 63 in, K_c L/L1 = 3.12 at KL = 10 -> L1 = 18.2 in."""
    g = DoubleSlider.from_instant_center(13.75 * INCH, 18.2 * INCH)
    assert g.instant_center_distance() == pytest.approx(18.2 * INCH)


def test_stroke_beyond_reach_is_refused() -> None:
    lo, hi = GUIDE.stroke_limits
    with pytest.raises(StrokeRangeError, match="reach"):
        GUIDE.roller_angle(hi + 1e-6)
    with pytest.raises(StrokeRangeError):
        GUIDE.roller_angle(lo - 1e-6)
    with pytest.raises(StrokeRangeError):
        GUIDE.stroke(GUIDE.ramp_angle)
    limited = DoubleSlider(13.75 * INCH, math.radians(15), max_stroke=2 * INCH)
    with pytest.raises(ValueError, match="reach"):
        limited.roller_angle(2.1 * INCH)
    assert limited.roller_angle(2 * INCH) > 0


def test_bad_geometry_is_refused() -> None:
    with pytest.raises(PhysicsInputError, match="ramp_angle"):
        DoubleSlider(0.35, 15.0)  # degrees by mistake
    with pytest.raises(PhysicsInputError, match="pivot_spacing"):
        DoubleSlider(-0.35, 0.2)


def test_pose_fast_path_agrees_with_the_vector_methods() -> None:
    for d in np.linspace(-1.5, 1.5, 13) * INCH:
        th, z, dth, dz = GUIDE.pose(d)
        assert th == pytest.approx(GUIDE.roller_angle(d), abs=1e-15)
        assert z == pytest.approx(GUIDE.lateral_displacement(d), abs=1e-15)
        assert dth == pytest.approx(GUIDE.gain(d) / GUIDE.pivot_spacing, rel=1e-12)
        h = 1e-7
        num = (GUIDE.lateral_displacement(d + h) - GUIDE.lateral_displacement(d - h)) / (2 * h)
        assert dz == pytest.approx(num, rel=1e-6)
