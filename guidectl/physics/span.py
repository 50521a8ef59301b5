"""A free web span in SI units and the dimensionless groups of the thesis."""

from __future__ import annotations

import math
from dataclasses import dataclass

from guidectl.errors import PhysicsInputError
from guidectl.physics._hyper import check_positive
from guidectl.units import INCH, LB_PER_IN3_WEIGHT, LBF, PSI

__all__ = ["Span"]


_positive = check_positive


@dataclass(frozen=True)
class Span:
    """A taut free web span between two rollers.

    Parameters
    ----------
    modulus : float
        Young's modulus ``E`` in Pa.
    thickness : float
        Web thickness ``t`` in m.
    width : float
        Web width ``W`` in m.
    length : float
        Free span length ``L`` in m.
    tension : float
        Total web tension ``T`` in N.
    speed : float
        Web speed ``V`` in m/s.
    shear_modulus : float, optional
        Shear modulus ``G`` in Pa; None neglects shear deflection (``nT/AG = 0``).
    density : float, optional
        Mass density ``rho`` in kg/m^3; needed for :attr:`W4` and :attr:`KvL`.
    n : float, optional
        Shear stress averaging factor (1.2 for a rectangular section).

    Raises
    ------
    PhysicsInputError
        (a ``ValueError``) naming the field, for any non-physical input.

    Examples
    --------
    The §4.7 test web (painted polystyrene, 1.5 in wide, 30 lb, 63 in span):

    >>> s = Span.from_inch_units(modulus=510_000, thickness=0.009, width=1.5,
    ...                          length=63, tension=30, speed=25 * 12)
    >>> round(s.KL, 2)
    9.6
    """

    modulus: float
    thickness: float
    width: float
    length: float
    tension: float
    speed: float
    shear_modulus: float | None = None
    density: float | None = None
    n: float = 1.2

    def __post_init__(self) -> None:
        for name in ("modulus", "thickness", "width", "length", "tension", "speed", "n"):
            object.__setattr__(self, name, _positive(name, getattr(self, name)))
        if self.shear_modulus is not None:
            object.__setattr__(
                self, "shear_modulus", _positive("shear_modulus", self.shear_modulus)
            )
        if self.density is not None:
            object.__setattr__(self, "density", _positive("density", self.density))

    @classmethod
    def from_inch_units(
        cls,
        *,
        modulus: float,
        thickness: float,
        width: float,
        length: float,
        tension: float,
        speed: float,
        shear_modulus: float | None = None,
        density: float | None = None,
        n: float = 1.2,
    ) -> Span:
        """Build a span from the thesis' units.

        Parameters
        ----------
        modulus, shear_modulus : float
            psi.
        thickness, width, length : float
            inches.
        tension : float
            pounds force.
        speed : float
            inches per second.
        density : float, optional
            *weight* density in lb/in^3, as the thesis gives it (e.g. steel 0.283).
        n : float, optional
            Shear stress averaging factor.

        Returns
        -------
        Span
            The span in SI units.
        """
        return cls(
            modulus=modulus * PSI,
            thickness=thickness * INCH,
            width=width * INCH,
            length=length * INCH,
            tension=tension * LBF,
            speed=speed * INCH,
            shear_modulus=None if shear_modulus is None else shear_modulus * PSI,
            density=None if density is None else density * LB_PER_IN3_WEIGHT,
            n=n,
        )

    # -- derived quantities -------------------------------------------------------------
    @property
    def area(self) -> float:
        """Cross-sectional area ``A = t W`` in m^2."""
        return self.thickness * self.width

    @property
    def inertia(self) -> float:
        """Lateral second moment of area ``I = t W^3 / 12`` in m^4."""
        return self.thickness * self.width**3 / 12.0

    @property
    def stress(self) -> float:
        """Average tensile stress ``S1 = T / (t W)`` in Pa."""
        return self.tension / self.area

    @property
    def K(self) -> float:
        """``K = sqrt(T / EI)`` in 1/m (Eq. 2.1.9)."""
        return math.sqrt(self.tension / (self.modulus * self.inertia))

    @property
    def KL(self) -> float:
        """The span parameter ``K L`` (dimensionless)."""
        return self.K * self.length

    @property
    def shear_parameter(self) -> float:
        """``nT / AG``; 0 when no shear modulus is given."""
        if self.shear_modulus is None:
            return 0.0
        return self.n * self.tension / (self.area * self.shear_modulus)

    @property
    def KeL(self) -> float:
        """``K_e L = K L / sqrt(1 + nT/AG)`` (Eq. 2.4.9)."""
        return self.KL / math.sqrt(1.0 + self.shear_parameter)

    @property
    def T1(self) -> float:
        """Span time constant ``T1 = L / V`` in s (Eq. 3.2.4)."""
        return self.length / self.speed

    def _need_density(self, what: str) -> float:
        if self.density is None:
            raise PhysicsInputError(f"density is required for {what}")
        return self.density

    @property
    def W4(self) -> float:
        """Web-mass parameter ``W4 = rho W^2 E / (12 T1^2 S1^2)`` (Eq. 5.1.30, SI form).

        The thesis writes ``rho W^2 E / (12 * 386 * T1^2 * S1^2)`` with a weight
        density in lb/in^3; dividing by g turns weight into mass density.
        """
        rho = self._need_density("W4")
        return rho * self.width**2 * self.modulus / (12.0 * self.T1**2 * self.stress**2)

    @property
    def velocity_effect(self) -> float:
        """Ratio of the inertia term to the tension term, ``rho V^2 / S1`` (§2.5)."""
        rho = self._need_density("the velocity effect")
        return rho * self.speed**2 / self.stress

    @property
    def KvL(self) -> float:
        """Velocity-corrected span parameter ``K_v L`` (Eq. 2.5.4).

        ``K_v^2 = (T - rho A V^2) / EI``.

        Raises
        ------
        PhysicsInputError
            If the speed reaches the lateral wave speed ``sqrt(S1 / rho)``.
        """
        rho = self._need_density("KvL")
        net = self.tension - rho * self.area * self.speed**2
        if net <= 0.0:
            raise PhysicsInputError(
                f"speed {self.speed} m/s reaches the wave speed sqrt(S1/rho) = "
                f"{math.sqrt(self.stress / rho):.4g} m/s: K_v is not real"
            )
        return self.length * math.sqrt(net / (self.modulus * self.inertia))
