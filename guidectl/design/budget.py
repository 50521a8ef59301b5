"""The crossover budget: margins (nominal and every tolerance corner), stroke rate, noise.

The automatic design (:func:`design_budgeted`) tries crossovers from the sampling
ceiling ``omega_s / sample_ratio`` downwards (steps of ``step_ratio``); at each it takes
the PI-lead with the largest integral gain that meets the nominal margins
(:func:`~guidectl.design.compensator.design_pi_lead`'s inner search) and keeps the
first crossover at which all of these hold:

``margins``
    PM >= ``pm_deg + pm_slack``, GM >= ``gm_db + gm_slack`` on the nominal plant;
``robust``
    PM >= ``pm_deg``, GM >= ``gm_db`` and a stable closed loop on every corner of the
    tolerance box (:class:`Tolerances`: web modulus, thickness, tension, servo corner);
``rate``
    the stroke rate the servo is asked for by the profile's disturbance amplitudes
    (an upstream step, the sine's steady amplitude, the splice bump, peaks added) plus
    three standard deviations of the rate the sensor noise causes stays below
    ``rate_share`` of ``servo.max_rate``;
``noise``
    the sensor noise reaching the slider moves the *true* web at the sensing head by
    at most ``noise_share`` of the sensor's own noise (rms, ``T(z) n``): beyond it the
    guide shakes the web more than it rejects. The default 0.15 is chosen for the loop
    with its feed-forward, which carries the measured upstream disturbance (measured
    with the earlier integral-dominant PI on the mismatched linear plant,
    ``benchmarks/controller_table.py --path model``: true p99 12.9 um at 0.25, 8.1 um at
    0.15; without feed-forward the trend reverses). With the 30 deg PI lag cap it binds
    at 3.2 Hz on the default and the oversteering rig.

The constraint that failed at the next higher crossover is the one that **binds**
(``sampling`` if the ceiling itself passes). Noise figures are exact H2 norms of the
discrete closed loop (discrete Lyapunov equation), white noise of the profile's
``sensors.noise`` per sample.
"""

from __future__ import annotations

import itertools
import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import control
import numpy as np
from scipy.linalg import solve_discrete_lyapunov

from guidectl.design.analysis import closed_loop, fast_margins, frequency_grid
from guidectl.design.compensator import Compensator, DesignSpec, best_pi_lead
from guidectl.design.model import LoopPlant
from guidectl.errors import ConfigError
from guidectl.rig.profile import RigProfile

__all__ = [
    "Budget",
    "BudgetReport",
    "PointBudgetDesign",
    "Tolerances",
    "design_budgeted",
    "evaluate_budget",
    "robust_margins",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Tolerances:
    """Relative tolerances of the rig's parameters (``0.1`` = +-10 %).

    :meth:`from_profile` reads a profile's ``[tolerances]``; the defaults (modulus
    +-10 %, thickness +-5 %, tension +-10 %, servo corner +-20 %, the shipped profiles'
    values) stand in for a profile without that section.
    """

    modulus: float = 0.10
    thickness: float = 0.05
    tension: float = 0.10
    servo_corner: float = 0.20

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            if not (math.isfinite(v) and 0.0 <= v < 1.0):
                raise ConfigError(f"tolerances.{k}: must lie in [0, 1) (got {v!r})")

    @classmethod
    def from_profile(cls, profile: RigProfile) -> Tolerances:
        """The profile's ``[tolerances]`` of the four parameters the linear model has.

        A profile without a ``[tolerances]`` section (every fraction 0) gets the class
        defaults, so the design is still checked off its nominal point.
        """
        values = {k: profile.tolerance(k) for k in ("modulus", "thickness", "tension")}
        values["servo_corner"] = profile.tolerance("servo_corner")
        if not any(values.values()):
            return cls()
        return cls(**values)

    def corners(self, profile: RigProfile) -> list[tuple[dict[str, float], RigProfile]]:
        """Every corner of the tolerance box: ``(relative draw, profile)`` pairs."""
        names = [k for k, v in asdict(self).items() if v > 0.0]
        out = []
        for signs in itertools.product((-1.0, 1.0), repeat=len(names)):
            draw = {n: s * getattr(self, n) for n, s in zip(names, signs, strict=True)}
            out.append((draw, self.apply(profile, draw)))
        return out

    @staticmethod
    def apply(profile: RigProfile, draw: dict[str, float]) -> RigProfile:
        """The profile with relative deviations ``draw`` applied."""
        return replace(
            profile,
            web_modulus=profile.web_modulus * (1.0 + draw.get("modulus", 0.0)),
            web_thickness=profile.web_thickness * (1.0 + draw.get("thickness", 0.0)),
            machine_tension=profile.machine_tension * (1.0 + draw.get("tension", 0.0)),
            servo_corner_frequency=profile.servo_corner_frequency
            * (1.0 + draw.get("servo_corner", 0.0)),
        )

    def to_dict(self) -> dict[str, float]:
        """JSON-able."""
        return asdict(self)


@dataclass(frozen=True)
class Budget:
    """What the crossover has to respect besides the margins.

    Attributes
    ----------
    noise_sigma : float
        Sensor noise, m (1 sigma per sample).
    upstream_step, sine_amplitude, sine_frequency, splice_bump, splice_duration : float
        The profile's disturbance amplitudes (m), sine frequency (Hz), splice duration
        at the profile's machine speed (s).
    machine_speed : float
        Speed at which ``splice_duration`` holds, m/s (the splice is a length of web).
    rate_share : float
        Share of ``servo.max_rate`` the disturbances plus 3 sigma of noise may use.
    noise_share : float
        Largest rms true-web motion from sensor noise, as a share of ``noise_sigma``.
    """

    noise_sigma: float
    upstream_step: float
    sine_amplitude: float
    sine_frequency: float
    splice_bump: float
    splice_duration: float
    machine_speed: float
    rate_share: float = 0.5
    noise_share: float = 0.15

    @classmethod
    def from_profile(
        cls, profile: RigProfile, rate_share: float = 0.5, noise_share: float = 0.15
    ) -> Budget:
        """The budget of a rig profile's sensor noise and default disturbance."""
        return cls(
            noise_sigma=profile.sensors_noise,
            upstream_step=profile.disturbance_upstream_step,
            sine_amplitude=profile.disturbance_sine_amplitude,
            sine_frequency=profile.disturbance_sine_frequency,
            splice_bump=profile.disturbance_splice_bump,
            splice_duration=profile.disturbance_splice_duration,
            machine_speed=profile.machine_speed,
            rate_share=rate_share,
            noise_share=noise_share,
        )

    def to_dict(self) -> dict[str, float]:
        """JSON-able."""
        return asdict(self)


@dataclass(frozen=True)
class BudgetReport:
    """One compensator against the rate and noise budget (SI units)."""

    noise_y2_rms: float
    noise_stroke_rms: float
    noise_rate_rms: float
    disturbance_peak_rate: float
    rate_used: float
    rate_allowed: float
    noise_allowed: float

    @property
    def rate_ok(self) -> bool:
        """Disturbances + 3 sigma noise within the rate share."""
        return self.rate_used <= self.rate_allowed

    @property
    def noise_ok(self) -> bool:
        """Noise-driven true web motion within its share."""
        return self.noise_y2_rms <= self.noise_allowed

    def to_dict(self) -> dict[str, Any]:
        """JSON-able."""
        d = asdict(self)
        d.update(rate_ok=self.rate_ok, noise_ok=self.noise_ok)
        return d


def _h2(cl: control.StateSpace, out: int, inp: int, gram: np.ndarray | None = None) -> float:
    A = np.asarray(cl.A)
    C = np.asarray(cl.C)[out : out + 1, :]
    D = float(np.asarray(cl.D)[out, inp])
    if gram is None:
        B = np.asarray(cl.B)[:, inp : inp + 1]
        gram = solve_discrete_lyapunov(A, B @ B.T)
    return math.sqrt(max(float((C @ gram @ C.T)[0, 0]) + D * D, 0.0))


def evaluate_budget(
    comp: Compensator, plant: LoopPlant, budget: Budget, noise_only: bool = False
) -> BudgetReport:
    """Noise H2 norms and the disturbance's peak stroke rate of one loop.

    Parameters
    ----------
    comp : Compensator
    plant : LoopPlant
    budget : Budget
    noise_only : bool
        Skip the disturbance simulations (the rate figures are then nan).

    Returns
    -------
    BudgetReport
    """
    cl = closed_loop(comp, plant)
    A = np.asarray(cl.A)
    if np.max(np.abs(np.linalg.eigvals(A))) >= 1.0:
        inf = math.inf
        return BudgetReport(inf, inf, inf, inf, inf, 0.0, 0.0)
    B = np.asarray(cl.B)[:, 0:1]
    gram = solve_discrete_lyapunov(A, B @ B.T)
    s = budget.noise_sigma
    # the sensor noise enters as -r: outputs y2 (true web), d (stroke), d_rate
    ny = s * _h2(cl, 0, 0, gram)
    nd = s * _h2(cl, 2, 0, gram)
    nr = s * _h2(cl, 3, 0, gram)
    rate_allowed = budget.rate_share * plant.servo_max_rate
    noise_allowed = budget.noise_share * budget.noise_sigma
    peak = _disturbance_peak_rate(cl, plant, budget) if not noise_only else math.nan
    return BudgetReport(
        noise_y2_rms=ny,
        noise_stroke_rms=nd,
        noise_rate_rms=nr,
        disturbance_peak_rate=peak,
        rate_used=peak + 3.0 * nr,
        rate_allowed=rate_allowed,
        noise_allowed=noise_allowed,
    )


def _disturbance_peak_rate(cl: control.StateSpace, plant: LoopPlant, budget: Budget) -> float:
    """Peak stroke rate of the profile's disturbances (step, sine, splice; peaks added)."""
    Ts = plant.Ts
    peak = 0.0
    if budget.upstream_step > 0:
        n = int(min(plant.T1 + plant.T2 + 0.5, 5.0) / Ts)
        t = np.arange(n) * Ts
        r = control.forced_response(
            cl, t, np.vstack([np.zeros(n), np.full(n, budget.upstream_step)])
        )
        peak += float(np.max(np.abs(r.outputs[3])))
    if budget.sine_amplitude > 0:
        w = 2.0 * math.pi * budget.sine_frequency
        g = cl[3, 1](np.exp(1j * w * Ts))
        peak += budget.sine_amplitude * float(abs(complex(np.asarray(g).ravel()[0])))
    if budget.splice_bump > 0 and budget.splice_duration > 0:
        dur = budget.splice_duration * budget.machine_speed / plant.speed
        n = int((dur + 0.3) / Ts)
        t = np.arange(n) * Ts
        bump = np.where(t < dur, budget.splice_bump * np.sin(np.pi * t / dur), 0.0)
        r = control.forced_response(cl, t, np.vstack([np.zeros(n), bump]))
        peak += float(np.max(np.abs(r.outputs[3])))
    return peak


def robust_margins(
    comp: Compensator, plants: Sequence[tuple[dict[str, float], LoopPlant]]
) -> tuple[float, float, dict[str, float], dict[str, float], bool]:
    """Worst margins of one compensator over a set of plants (tolerance corners).

    Returns
    -------
    (worst_pm_deg, worst_gm_db, pm_draw, gm_draw, all_stable)
    """
    worst_pm, worst_gm = math.inf, math.inf
    pm_at: dict[str, float] = {}
    gm_at: dict[str, float] = {}
    stable = True
    for draw, pl in plants:
        omega = frequency_grid(pl, None, 500)
        pm, gm, _wc, _ms = fast_margins(
            comp.response(omega, pl.Ts) * pl.frequency_response(omega), omega
        )
        cl = closed_loop(comp, pl)
        stable &= bool(np.max(np.abs(np.linalg.eigvals(np.asarray(cl.A)))) < 1.0 - 1e-12)
        if pm < worst_pm:
            worst_pm, pm_at = pm, draw
        if gm < worst_gm:
            worst_gm, gm_at = gm, draw
    return float(worst_pm), float(worst_gm), pm_at, gm_at, stable


@dataclass(frozen=True)
class PointBudgetDesign:
    """Outcome of :func:`design_budgeted` at one speed.

    Attributes
    ----------
    compensator : Compensator
    crossover : float
        Design crossover, rad/s.
    ceiling : float
        The sampling ceiling ``omega_s / sample_ratio``, rad/s.
    binding : str
        ``"sampling"``, ``"margins"``, ``"robust"``, ``"rate"`` or ``"noise"``: what
        stopped the next higher crossover.
    budget : BudgetReport
        At the chosen crossover.
    worst_pm_deg, worst_gm_db : float
        Over the tolerance corners.
    worst_pm_draw, worst_gm_draw : dict
        The corner (relative deviations) where each occurs.
    rejected : list of (float, str)
        Crossovers tried above (rad/s) and why each failed.
    """

    compensator: Compensator
    crossover: float
    ceiling: float
    binding: str
    budget: BudgetReport
    worst_pm_deg: float
    worst_gm_db: float
    worst_pm_draw: dict[str, float]
    worst_gm_draw: dict[str, float]
    rejected: tuple[tuple[float, str], ...]

    def to_dict(self) -> dict[str, Any]:
        """JSON-able."""
        return {
            "crossover_hz": self.crossover / (2.0 * math.pi),
            "ceiling_hz": self.ceiling / (2.0 * math.pi),
            "binding": self.binding,
            "budget": self.budget.to_dict(),
            "worst_pm_deg": self.worst_pm_deg,
            "worst_gm_db": self.worst_gm_db,
            "worst_pm_draw": self.worst_pm_draw,
            "worst_gm_draw": self.worst_gm_draw,
            "rejected": [
                {"crossover_hz": w / (2.0 * math.pi), "failed": why} for w, why in self.rejected
            ],
            "compensator": self.compensator.to_dict(),
        }


def design_budgeted(
    plant: LoopPlant,
    budget: Budget,
    corners: Sequence[tuple[dict[str, float], LoopPlant]] = (),
    spec: DesignSpec | None = None,
) -> PointBudgetDesign:
    """PI-lead at the highest crossover the budget allows (rule in the module notes).

    Parameters
    ----------
    plant : LoopPlant
        Nominal plant at one speed.
    budget : Budget
    corners : sequence of (draw, LoopPlant)
        The tolerance corners at the same speed (empty: nominal only).
    spec : DesignSpec, optional

    Returns
    -------
    PointBudgetDesign

    Raises
    ------
    ConfigError
        If no crossover down to ``1/(10 T1)`` fits the budget.
    """
    spec = DesignSpec() if spec is None else spec
    ceiling = 2.0 * math.pi / plant.Ts / spec.sample_ratio
    wc = ceiling
    floor = 0.1 / plant.T1
    rejected: list[tuple[float, str]] = []
    while wc >= floor:
        comp = best_pi_lead(plant, spec, wc)
        why = ""
        rep: BudgetReport | None = None
        rob: tuple[float, float, dict[str, float], dict[str, float], bool] | None = None
        if comp is None:
            why = "margins"
        else:
            rep = evaluate_budget(comp, plant, budget, noise_only=True)
            if rep.noise_ok:
                rep = evaluate_budget(comp, plant, budget)
            if not rep.noise_ok:
                why = "noise"
            elif not rep.rate_ok:
                why = "rate"
            else:
                rob = robust_margins(comp, corners) if corners else None
                if rob is not None and not (
                    rob[4] and rob[0] >= spec.pm_deg and rob[1] >= spec.gm_db
                ):
                    why = "robust"
        if not why:
            assert comp is not None and rep is not None
            if rob is None:
                rob = (math.nan, math.nan, {}, {}, True)
            binding = rejected[-1][1] if rejected else "sampling"
            log.debug("V=%.4g m/s: crossover %.4g rad/s, binding %s", plant.speed, wc, binding)
            return PointBudgetDesign(
                compensator=comp,
                crossover=wc,
                ceiling=ceiling,
                binding=binding,
                budget=rep,
                worst_pm_deg=rob[0],
                worst_gm_db=rob[1],
                worst_pm_draw=rob[2],
                worst_gm_draw=rob[3],
                rejected=tuple(rejected),
            )
        rejected.append((wc, why))
        wc *= spec.step_ratio
    raise ConfigError(
        f"design: no crossover between {floor:.3g} and {ceiling:.3g} rad/s fits the budget at "
        f"speed {plant.speed:.4g} m/s (last failure: {rejected[-1][1] if rejected else '-'})"
    )
