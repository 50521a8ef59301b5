"""Double-slider steering-guide kinematics (thesis Appendix A).

Geometry (Fig. A.1.2): the two slider pivots, a distance ``L`` apart on the
roller frame, run in straight raceways that make the ramp angle ``phi`` with the
roller axis (at mid-stroke) and meet at a point ``Q`` downstream of the roller.
The pivots, ``Q`` and the raceways form a triangle with base ``L``, apex angle
``180 deg - 2 phi`` and, at a stroke ``d`` of the first slider along its raceway,
sides ``L/(2 cos phi) - d`` and ``L sin(phi + theta)/sin(2 phi)``. The law of sines
gives Eq. A.1.4::

    theta = phi - arcsin[ sin(phi) (1 - 2 (d/L) cos(phi)) ]

The instant centre of the roller is where the normals to the two raceways at
the pivots meet: at mid-stroke it lies on the web centre line a distance
``L1 = (L/2) cot(phi)`` upstream of the roller, so that ``d theta / d z = 1 / L1``
for the lateral roller motion ``z`` (``dz/dd = cos phi`` there).

All lengths in metres, angles in radians.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from guidectl.errors import PhysicsInputError, StrokeRangeError
from guidectl.physics._hyper import as_result

__all__ = ["DoubleSlider"]

Result = float | NDArray[np.float64]


@dataclass(frozen=True)
class DoubleSlider:
    """A double-slider steering guide.

    Parameters
    ----------
    pivot_spacing : float
        Distance ``L`` between the slider pivots, m (13.75 in on the thesis machine).
    ramp_angle : float
        Raceway (ramp) angle ``phi`` in rad, 0 < phi < pi/4 (15 deg on the thesis machine).
    max_stroke : float, optional
        Travel of the slider along its raceway either side of centre, m. Defaults to
        the geometric reach of the triangle (``|theta| < phi``).

    Examples
    --------
    >>> import math
    >>> g = DoubleSlider(13.75 * 0.0254, math.radians(15))
    >>> round(g.roller_angle(1.5 * 0.0254), 5)
    0.05607
    """

    pivot_spacing: float
    ramp_angle: float
    max_stroke: float | None = None
    _trig: tuple[float, float, float] = field(init=False, repr=False, compare=False)
    """``sin(phi), cos(phi), sin(2 phi)``, computed once for :meth:`pose`."""

    def __post_init__(self) -> None:
        L = float(self.pivot_spacing)
        phi = float(self.ramp_angle)
        if not math.isfinite(L) or L <= 0:
            raise PhysicsInputError(f"pivot_spacing must be finite and > 0 m (got {L!r})")
        if not math.isfinite(phi) or not 0.0 < phi < math.pi / 4:
            raise PhysicsInputError(
                f"ramp_angle must lie in (0, pi/4) rad (got {phi!r}); is it in degrees?"
            )
        object.__setattr__(self, "pivot_spacing", L)
        object.__setattr__(self, "ramp_angle", phi)
        object.__setattr__(self, "_trig", (math.sin(phi), math.cos(phi), math.sin(2.0 * phi)))
        lo, hi = self._geometric_reach()
        if self.max_stroke is not None:
            m = float(self.max_stroke)
            if not math.isfinite(m) or m <= 0:
                raise PhysicsInputError(f"max_stroke must be finite and > 0 m (got {m!r})")
            if m >= min(-lo, hi):
                raise PhysicsInputError(
                    f"max_stroke {m:.4g} m exceeds the geometric reach "
                    f"({lo:.4g} m, {hi:.4g} m) of this mechanism"
                )
            object.__setattr__(self, "max_stroke", m)

    @classmethod
    def from_instant_center(
        cls, pivot_spacing: float, instant_center_distance: float, max_stroke: float | None = None
    ) -> DoubleSlider:
        """Build the mechanism whose mid-stroke instant centre lies ``L1`` upstream.

        Parameters
        ----------
        pivot_spacing : float
            Pivot spacing ``L`` in m.
        instant_center_distance : float
            Wanted ``L1`` in m; the ramp angle is ``atan(L / (2 L1))``.
        max_stroke : float, optional
            Slider travel either side of centre, m.

        Returns
        -------
        DoubleSlider
        """
        L1 = float(instant_center_distance)
        if not math.isfinite(L1) or L1 <= 0:
            raise PhysicsInputError(f"instant_center_distance must be > 0 m (got {L1!r})")
        return cls(pivot_spacing, math.atan(pivot_spacing / (2.0 * L1)), max_stroke)

    # -- reach --------------------------------------------------------------------------
    def _geometric_reach(self) -> tuple[float, float]:
        L, phi = self.pivot_spacing, self.ramp_angle
        half = L / (2.0 * math.cos(phi))
        return half - L, half  # theta -> +-phi at the ends

    @property
    def stroke_limits(self) -> tuple[float, float]:
        """Usable stroke range ``(min, max)`` in m."""
        if self.max_stroke is not None:
            return -self.max_stroke, self.max_stroke
        return self._geometric_reach()

    def _check_stroke(self, stroke: ArrayLike) -> NDArray[np.float64]:
        d = np.asarray(stroke, dtype=float)
        lo, hi = self.stroke_limits
        bad = (
            ~np.isfinite(d) | (d <= lo) | (d >= hi)
            if self.max_stroke is None
            else (~np.isfinite(d) | (d < lo) | (d > hi))
        )
        if np.any(bad):
            raise StrokeRangeError(
                f"stroke {stroke!r} m is beyond the mechanism's reach ({lo:.6g} m, {hi:.6g} m)"
            )
        return d

    # -- Eq. A.1.4 and its inverse --------------------------------------------------------
    def roller_angle(self, stroke: ArrayLike) -> Result:
        """Roller angle for a slider stroke (Eq. A.1.4).

        Parameters
        ----------
        stroke : array_like
            Slider displacement ``d`` along its raceway from centre, m.

        Returns
        -------
        float or ndarray
            ``theta`` in rad, positive for positive stroke.

        Raises
        ------
        StrokeRangeError
            If the stroke is beyond the mechanism's reach.
        """
        L, phi = self.pivot_spacing, self.ramp_angle
        if type(stroke) is float:  # the loop's per-cycle call: plain floats, same checks
            lo, hi = self.stroke_limits
            inside = lo < stroke < hi if self.max_stroke is None else lo <= stroke <= hi
            if not inside:  # also nan
                self._check_stroke(stroke)  # raises with the message
            return phi - math.asin(math.sin(phi) * (1.0 - 2.0 * stroke / L * math.cos(phi)))
        d = self._check_stroke(stroke)
        return as_result(phi - np.arcsin(math.sin(phi) * (1.0 - 2.0 * d / L * math.cos(phi))))

    def stroke(self, roller_angle: ArrayLike) -> Result:
        """Slider stroke that sets a roller angle (inverse of Eq. A.1.4).

        Parameters
        ----------
        roller_angle : array_like
            ``theta`` in rad.

        Returns
        -------
        float or ndarray
            ``d = L (1 - sin(phi - theta)/sin(phi)) / (2 cos(phi))`` in m.

        Raises
        ------
        StrokeRangeError
            If no stroke within reach gives this angle.
        """
        th = np.asarray(roller_angle, dtype=float)
        L, phi = self.pivot_spacing, self.ramp_angle
        if not np.all(np.isfinite(th)) or np.any(np.abs(th) >= phi):
            raise StrokeRangeError(
                f"roller angle {roller_angle!r} rad is beyond the mechanism's reach (|theta| < "
                f"ramp angle {phi:.6g} rad)"
            )
        d = L * (1.0 - np.sin(phi - th) / math.sin(phi)) / (2.0 * math.cos(phi))
        self._check_stroke(d)
        return as_result(d)

    def gain(self, stroke: ArrayLike) -> Result:
        """Slope ``d theta / d(d/L)`` of Eq. A.1.4 (Eq. A.1.5).

        Parameters
        ----------
        stroke : array_like
            Slider stroke in m.

        Returns
        -------
        float or ndarray
            ``2 sin(phi) cos(phi) / sqrt(1 - sin^2(phi) (1 - 2 (d/L) cos(phi))^2)``;
            ``2 sin(phi)`` at mid-stroke (Eq. A.1.6). Divide by ``L`` for rad/m.
        """
        d = self._check_stroke(stroke)
        L, phi = self.pivot_spacing, self.ramp_angle
        arg = math.sin(phi) * (1.0 - 2.0 * d / L * math.cos(phi))
        return as_result(2.0 * math.sin(phi) * math.cos(phi) / np.sqrt(1.0 - arg * arg))

    # -- exact planar geometry -----------------------------------------------------------
    def pivots(self, stroke: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Positions of the two pivots for a stroke, in the guide frame.

        The frame has ``x`` along the roller axis at mid-stroke (lateral, positive
        towards the first slider's direction of positive stroke) and ``y`` along the
        machine direction, positive upstream; the roller midpoint is at the origin at
        mid-stroke and the raceways meet at ``Q = (0, -(L/2) tan phi)``.

        Parameters
        ----------
        stroke : float
            Stroke of the first slider, m.

        Returns
        -------
        (p1, p2) : tuple of ndarray
            ``(x, y)`` of each pivot, m.
        """
        d = float(self._check_stroke(stroke))
        L, phi = self.pivot_spacing, self.ramp_angle
        q = np.array([0.0, -0.5 * L * math.tan(phi)])
        u1 = np.array([-math.cos(phi), math.sin(phi)])  # from Q towards pivot 1
        u2 = np.array([math.cos(phi), math.sin(phi)])  # from Q towards pivot 2
        r1 = L / (2.0 * math.cos(phi)) - d
        theta = float(self.roller_angle(d))
        r2 = L * math.sin(phi + theta) / math.sin(2.0 * phi)
        return q + r1 * u1, q + r2 * u2

    def lateral_displacement(self, stroke: float) -> float:
        """Lateral shift ``z`` of the roller midpoint for a stroke, m.

        Parameters
        ----------
        stroke : float
            Slider stroke, m.

        Returns
        -------
        float
            ``x`` of the midpoint of the pivots (``~ d cos phi`` near centre).
        """
        p1, p2 = self.pivots(stroke)
        return float(0.5 * (p1[0] + p2[0]))

    def instant_center_distance(self, stroke: float = 0.0) -> float:
        """Distance ``L1`` from the roller to its instant centre, m.

        The instant centre is the intersection of the normals to the raceways at the
        two pivots; ``L1`` is its distance upstream of the roller midpoint, measured
        along the machine direction (the web's centre line), so that a small lateral
        roller motion ``dz`` turns the roller by exactly ``dz / L1``.

        Parameters
        ----------
        stroke : float, optional
            Slider stroke, m (default mid-stroke, where ``L1 = (L/2) cot phi``).

        Returns
        -------
        float
            ``L1`` in m.
        """
        p1, p2 = self.pivots(stroke)
        phi = self.ramp_angle
        n1 = np.array([math.sin(phi), math.cos(phi)])  # normal to raceway 1
        n2 = np.array([-math.sin(phi), math.cos(phi)])  # normal to raceway 2
        a = np.column_stack([n1, -n2])
        s = np.linalg.solve(a, p2 - p1)
        ic = p1 + s[0] * n1
        mid = 0.5 * (p1 + p2)
        return float(ic[1] - mid[1])

    def pose(self, stroke: float) -> tuple[float, float, float, float]:
        """Roller angle, lateral shift and their slopes for one stroke (fast scalar path).

        Parameters
        ----------
        stroke : float
            Slider stroke in m (must be within reach; not re-checked here beyond
            finiteness, for use inside a simulation step).

        Returns
        -------
        (theta, z, dtheta_dd, dz_dd) : tuple of float
            Roller angle (rad, Eq. A.1.4), lateral shift of the roller midpoint (m,
            :meth:`lateral_displacement`), and their derivatives with respect to the
            stroke (rad/m, dimensionless).
        """
        L, phi = self.pivot_spacing, self.ramp_angle
        sp, cp, s2p = self._trig
        arg = sp * (1.0 - 2.0 * stroke / L * cp)
        theta = phi - math.asin(arg)
        dth = 2.0 * sp * cp / (L * math.sqrt(1.0 - arg * arg))
        r1 = L / (2.0 * cp) - stroke
        r2 = L * math.sin(phi + theta) / s2p
        z = 0.5 * (r2 - r1) * cp
        dr2 = L * math.cos(phi + theta) / s2p * dth
        dz = 0.5 * (dr2 + 1.0) * cp
        return theta, z, dth, dz

    @property
    def L1(self) -> float:
        """Mid-stroke instant-centre distance ``(L/2) cot(phi)``, m."""
        return 0.5 * self.pivot_spacing / math.tan(self.ramp_angle)
