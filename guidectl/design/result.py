"""Designs as objects: :class:`Design` and its plain-function twin :func:`design_for_profile`."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from guidectl.design.analysis import (
    DisturbanceMetrics,
    Margins,
    StepMetrics,
    closed_loop,
    disturbance_response,
    frequency_grid,
    loop_margins,
    reference_step,
)
from guidectl.design.baselines import FOPDT, fit_fopdt, simc_pi
from guidectl.design.budget import (
    Budget,
    PointBudgetDesign,
    Tolerances,
    design_budgeted,
    robust_margins,
)
from guidectl.design.compensator import (
    Compensator,
    DesignSpec,
    ultimate_gain,
    ziegler_nichols,
)
from guidectl.design.controller import Controller
from guidectl.design.feedforward import FeedForward
from guidectl.design.model import LoopPlant, build_plant, check_speed
from guidectl.design.schedule import GainSchedule, ScheduleCheck, build_schedule
from guidectl.errors import ConfigError
from guidectl.jsonsafe import json_safe
from guidectl.rig.profile import RigProfile, load_profile

__all__ = [
    "CONTROLLERS",
    "Design",
    "LoopResult",
    "RobustCheck",
    "design_for_profile",
    "design_schedules",
    "profile_from_fit",
]

CONTROLLERS: tuple[str, ...] = ("design", "pi-lead", "simc-pi", "zn-pid")
"""Names :meth:`Design.controller` accepts (``pi-lead`` is an alias of ``design``)."""


@dataclass(frozen=True)
class RobustCheck:
    """Worst margins of a schedule over speeds x tolerance corners.

    Attributes
    ----------
    worst_pm_deg, worst_gm_db : float
    worst_pm_speed, worst_gm_speed : float
        m/s.
    worst_pm_draw, worst_gm_draw : dict
        Relative deviations of the corner.
    all_stable : bool
    cases : int
        Speeds x corners checked.
    passed : bool
        PM >= target, GM >= target and stable everywhere.
    """

    worst_pm_deg: float
    worst_gm_db: float
    worst_pm_speed: float
    worst_gm_speed: float
    worst_pm_draw: dict[str, float]
    worst_gm_draw: dict[str, float]
    all_stable: bool
    cases: int
    passed: bool

    def to_dict(self) -> dict[str, Any]:
        """JSON-able."""
        return {
            "worst_pm_deg": self.worst_pm_deg,
            "worst_pm_speed_m_per_s": self.worst_pm_speed,
            "worst_pm_draw": self.worst_pm_draw,
            "worst_gm_db": self.worst_gm_db,
            "worst_gm_speed_m_per_s": self.worst_gm_speed,
            "worst_gm_draw": self.worst_gm_draw,
            "all_stable": self.all_stable,
            "cases": self.cases,
            "passed": self.passed,
        }


def robust_check(
    schedule: GainSchedule,
    corners_at: Any,
    speeds: list[float],
    pm_deg: float,
    gm_db: float,
) -> RobustCheck:
    """:func:`~guidectl.design.budget.robust_margins` of a schedule at each speed."""
    wp: tuple[float, float, dict[str, float]] = (math.inf, math.nan, {})
    wg: tuple[float, float, dict[str, float]] = (math.inf, math.nan, {})
    stable = True
    n = 0
    for v in speeds:
        corners = corners_at(v)
        n += len(corners)
        pm, gm, pd, gd, st = robust_margins(schedule.at(v), corners)
        stable &= st
        if pm < wp[0]:
            wp = (pm, v, pd)
        if gm < wg[0]:
            wg = (gm, v, gd)
    return RobustCheck(
        worst_pm_deg=wp[0],
        worst_gm_db=wg[0],
        worst_pm_speed=wp[1],
        worst_gm_speed=wg[1],
        worst_pm_draw=wp[2],
        worst_gm_draw=wg[2],
        all_stable=stable,
        cases=n,
        passed=stable and wp[0] >= pm_deg and wg[0] >= gm_db,
    )


@dataclass(frozen=True)
class LoopResult:
    """One compensator on the plant: margins and time responses.

    Attributes
    ----------
    compensator : Compensator
    margins : Margins
    step : StepMetrics
        Guide-point step.
    disturbance : DisturbanceMetrics
        1 mm upstream step.
    """

    compensator: Compensator
    margins: Margins
    step: StepMetrics
    disturbance: DisturbanceMetrics

    def to_dict(self) -> dict[str, Any]:
        """JSON-able, margins at the top level."""
        m = self.margins
        return {
            "phase_margin_deg": m.phase_margin_deg,
            "gain_margin_db": m.gain_margin_db,
            "crossover_hz": m.crossover_hz,
            "phase_crossover_hz": m.phase_crossover / (2.0 * math.pi),
            "peak_sensitivity": m.peak_sensitivity,
            "stable": m.stable,
            "compensator": self.compensator.to_dict(),
            "step": self.step.to_dict(),
            "disturbance": self.disturbance.to_dict(),
        }


def _evaluate(comp: Compensator, plant: LoopPlant, step: float, dist: float) -> LoopResult:
    margins = loop_margins(comp, plant)
    if not margins.stable:  # time responses of an unstable loop say nothing
        return LoopResult(
            comp, margins, StepMetrics.unstable(step), DisturbanceMetrics.unstable(dist)
        )
    cl = closed_loop(comp, plant)
    return LoopResult(
        compensator=comp,
        margins=margins,
        step=reference_step(comp, plant, step, cl=cl),
        disturbance=disturbance_response(comp, plant, dist, cl=cl),
    )


@dataclass(frozen=True)
class Design:
    """A complete guide-loop design for one rig at one speed, with its baselines.

    Attributes
    ----------
    profile : RigProfile
    plant : LoopPlant
        At the design speed.
    spec : DesignSpec
    budget : Budget
    tolerances : Tolerances
    point : PointBudgetDesign
        The budget rule's outcome at the design speed (crossover, what binds, budget use,
        worst tolerance corner).
    design : LoopResult
        The scheduled PI-lead compensator at the design speed (feedback only).
    zn : LoopResult
        The Ziegler-Nichols PID at the design speed.
    simc : LoopResult
        The SIMC PI at the design speed.
    fopdt : FOPDT
        The first-order-plus-delay fit SIMC is tuned on (design speed).
    Ku, Pu : float
        Ultimate gain and period of the discrete loop at the design speed.
    schedule, zn_schedule, simc_schedule : GainSchedule
    schedule_check, zn_schedule_check, simc_schedule_check : ScheduleCheck
        Worst cases over the speed range (grid points and between them), nominal plant.
    robust : RobustCheck
        The design schedule's worst margins over speeds x tolerance corners.
    points : tuple of PointBudgetDesign
        The budget outcome at each grid speed of the design schedule.
    feedforward : FeedForward
        The upstream feed-forward (nominal web).
    standstill_speed : float
        Below this speed the controllers hold, m/s.
    key : tuple
        What the schedules were built from (the lru-cache key of the builders).
    step_size, disturbance_size : float
        The guide-point and upstream steps of the step metrics, m.

    Notes
    -----
    ``zn``, ``simc``, ``fopdt``, their schedules and checks, and ``robust`` are computed
    when first read (and cached): a run of the design controller needs none of them.
    """

    profile: RigProfile
    plant: LoopPlant
    spec: DesignSpec
    budget: Budget
    tolerances: Tolerances
    point: PointBudgetDesign
    design: LoopResult
    Ku: float
    Pu: float
    schedule: GainSchedule
    schedule_check: ScheduleCheck
    points: tuple[PointBudgetDesign, ...]
    feedforward: FeedForward
    standstill_speed: float
    key: _ScheduleKey = field(repr=False, compare=False)
    step_size: float = field(default=1e-3, repr=False, compare=False)
    disturbance_size: float = field(default=1e-3, repr=False, compare=False)

    # -- the baselines and the robustness check: computed when first asked for ------------
    # (a run of the design controller needs none of them: about half a design's time)
    @functools.cached_property
    def zn_schedule(self) -> GainSchedule:
        """The Ziegler-Nichols PID schedule (computed on first use)."""
        return _baseline_schedules(self.key, "zn-pid")[0]

    @functools.cached_property
    def zn_schedule_check(self) -> ScheduleCheck:
        """Its worst cases over the speed range."""
        return _baseline_schedules(self.key, "zn-pid")[1]

    @functools.cached_property
    def simc_schedule(self) -> GainSchedule:
        """The SIMC PI schedule (computed on first use)."""
        return _baseline_schedules(self.key, "simc-pi")[0]

    @functools.cached_property
    def simc_schedule_check(self) -> ScheduleCheck:
        """Its worst cases over the speed range."""
        return _baseline_schedules(self.key, "simc-pi")[1]

    @functools.cached_property
    def zn(self) -> LoopResult:
        """The Ziegler-Nichols PID at the design speed."""
        return _evaluate(
            self.zn_schedule.at(self.plant.speed),
            self.plant,
            self.step_size,
            self.disturbance_size,
        )

    @functools.cached_property
    def simc(self) -> LoopResult:
        """The SIMC PI at the design speed."""
        return _evaluate(
            self.simc_schedule.at(self.plant.speed),
            self.plant,
            self.step_size,
            self.disturbance_size,
        )

    @functools.cached_property
    def fopdt(self) -> FOPDT:
        """The first-order-plus-delay fit SIMC is tuned on (design speed)."""
        return fit_fopdt(self.plant)

    @functools.cached_property
    def robust(self) -> RobustCheck:
        """The design schedule's worst margins over speeds x tolerance corners."""
        return _robust(self.key)

    # -- controllers -----------------------------------------------------------------------
    def controller(
        self,
        which: str = "design",
        *,
        feedforward: bool | None = None,
        soft_deadband: float = 0.0,
        deadband_gain: float = 0.25,
    ) -> Controller:
        """A runtime :class:`Controller` limited to the slider's travel.

        Parameters
        ----------
        which : {"design", "pi-lead", "simc-pi", "zn-pid"}
            The scheduled automatic design (``pi-lead`` is its alias) or a baseline
            (:data:`CONTROLLERS`).
        feedforward : bool, optional
            Upstream feed-forward on/off (default: on for the design, off for baselines,
            which get none by construction; asking a baseline for it is an error).
        soft_deadband, deadband_gain : float
            Reduced-gain dead band (m, gain inside); default off.

        Raises
        ------
        ConfigError
            For an unknown name, or feed-forward on a baseline.
        """
        if which in ("design", "pi-lead"):
            sched, name = self.schedule, "design"
            ff = True if feedforward is None else bool(feedforward)
        elif which in ("zn-pid", "simc-pi"):
            sched = self.zn_schedule if which == "zn-pid" else self.simc_schedule
            name = which
            if feedforward:
                raise ConfigError(f"controller: the {which} baseline has no feed-forward")
            ff = False
        else:
            raise ConfigError(
                f"controller: expected one of {', '.join(CONTROLLERS)} (got {which!r})"
            )
        ms = self.profile.guide_max_stroke
        return Controller(
            sched,
            limits=(-ms, ms),
            name=name,
            feedforward=self.feedforward if ff else None,
            soft_deadband=soft_deadband,
            deadband_gain=deadband_gain,
            standstill_speed=self.standstill_speed,
        )

    # -- outputs ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Everything as JSON-able data (infinities and nans become None)."""
        p = self.plant
        d = self.design.to_dict()
        zn = self.zn.to_dict()
        zn.update(Ku=self.Ku, Pu_s=self.Pu)
        simc = self.simc.to_dict()
        simc.update(fopdt=self.fopdt.to_dict(), tau_c_s=self.fopdt.theta)
        out: dict[str, Any] = {
            "profile": self.profile.rig_name,
            "speed_m_per_s": p.speed,
            "speed": p.speed,
            "T1": p.T1,
            "T2": p.T2,
            "KL": p.KL,
            "KeL": p.KeL,
            "L_over_L1": p.L_over_L1,
            "Kc": p.Kc,
            "dc_gain": p.dc_gain,
            "loop_rate_hz": p.loop_rate,
            "delay_cycles": p.delay_cycles,
            "structure": "pi-lead",
            "controllers": list(CONTROLLERS),
            **{k: d[k] for k in ("phase_margin_deg", "gain_margin_db", "crossover_hz")},
            "phase_crossover_hz": d["phase_crossover_hz"],
            "peak_sensitivity": d["peak_sensitivity"],
            "stable": d["stable"],
            "compensator": d["compensator"],
            "step": d["step"],
            "disturbance": d["disturbance"],
            "rule": {
                "crossover_hz": self.point.crossover / (2.0 * math.pi),
                "ceiling_hz": self.point.ceiling / (2.0 * math.pi),
                "binding": self.point.binding,
                "crossover_limited_by": self.point.binding,
                "pm_target_deg": self.spec.pm_deg,
                "gm_target_db": self.spec.gm_db,
                "max_lead_deg": self.spec.max_lead_deg,
                "rejected": self.point.to_dict()["rejected"],
            },
            "budget": {
                **self.budget.to_dict(),
                **self.point.budget.to_dict(),
            },
            "tolerances": self.tolerances.to_dict(),
            "worst_case": self.robust.to_dict(),
            "rate_check": {
                "upstream_step_m": self.spec.rate_step,
                "peak_stroke_rate_m_per_s": self.design.disturbance.peak_stroke_rate,
                "servo_max_rate_m_per_s": p.servo_max_rate,
                "ok": bool(self.design.disturbance.peak_stroke_rate <= p.servo_max_rate),
                "reference_step_peak_rate_m_per_s": self.design.step.peak_stroke_rate,
                "servo_linear_step_limit_m": p.linear_step_limit,
            },
            "feedforward": {
                **self.feedforward.to_dict(),
                "T1_s": p.T1,
                "scheduled_on": "T1 = L/V",
            },
            "standstill_speed_m_per_s": self.standstill_speed,
            "zn_pid": zn,
            "simc_pi": simc,
            "schedule": {
                "speeds_m_per_s": list(self.schedule.speeds),
                "worst_phase_margin_deg": self.schedule_check.worst_phase_margin_deg,
                "worst_gain_margin_db": self.schedule_check.worst_gain_margin_db,
                **self.schedule_check.to_dict(),
                "table": self.schedule.table(),
                "points": [
                    {"speed_m_per_s": v, **pt.to_dict()}
                    for v, pt in zip(self.schedule.speeds, self.points, strict=False)
                ],
            },
            "zn_schedule": self.zn_schedule_check.to_dict(),
            "simc_schedule": self.simc_schedule_check.to_dict(),
            "plant": p.summary(),
        }
        return json_safe(out)

    def plot(self, path: str | Path) -> Path:
        """Loop Bode (magnitude, phase) and Nyquist of the design and the ZN baseline (PNG).

        Parameters
        ----------
        path : str or Path
            File to write.

        Returns
        -------
        Path
        """
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        p = self.plant
        omega = frequency_grid(p, None, 1200)
        pr = p.frequency_response(omega)
        curves = [
            ("PI-lead (design)", self.design, "C0"),
            ("SIMC PI (baseline)", self.simc, "C2"),
            ("ZN PID (baseline)", self.zn, "C3"),
        ]
        fig = Figure(figsize=(12, 7.5), layout="constrained")
        FigureCanvasAgg(fig)
        gs = fig.add_gridspec(2, 2, width_ratios=(1.3, 1))
        ax_m = fig.add_subplot(gs[0, 0])
        ax_p = fig.add_subplot(gs[1, 0], sharex=ax_m)
        ax_n = fig.add_subplot(gs[:, 1])
        hz = omega / (2.0 * math.pi)
        for label, res, color in curves:
            L = res.compensator.response(omega, p.Ts) * pr
            m = res.margins
            ax_m.semilogx(hz, 20 * np.log10(np.abs(L)), color=color, label=label)
            ax_p.semilogx(hz, np.degrees(np.unwrap(np.angle(L))), color=color)
            ax_m.axvline(m.crossover_hz, color=color, ls=":", lw=0.8)
            ax_n.plot(L.real, L.imag, color=color, label=label)
            ax_n.plot(L.real, -L.imag, color=color, ls="--", lw=0.6)
            desc = f"PM {m.phase_margin_deg:.1f} deg, GM {m.gain_margin_db:.1f} dB"
            ax_n.plot([], [], " ", label=f"  {desc}, fc {m.crossover_hz:.3g} Hz")
        ax_m.axhline(0.0, color="k", lw=0.6)
        ax_p.axhline(-180.0, color="k", lw=0.6)
        ax_m.set_ylabel("|L| (dB)")
        ax_p.set_ylabel("arg L (deg)")
        ax_p.set_xlabel("frequency (Hz)")
        ax_m.legend(loc="lower left")
        ax_m.grid(True, which="both", alpha=0.3)
        ax_p.grid(True, which="both", alpha=0.3)
        t = np.linspace(0, 2 * math.pi, 200)
        ax_n.plot(np.cos(t), np.sin(t), color="0.6", lw=0.6)
        ax_n.plot([-1], [0], "k+", ms=12)
        ax_n.set_xlim(-3, 1.5)
        ax_n.set_ylim(-3, 3)
        ax_n.set_aspect("equal")
        ax_n.set_xlabel("Re L")
        ax_n.set_ylabel("Im L")
        ax_n.legend(loc="upper left", fontsize=8)
        ax_n.grid(True, alpha=0.3)
        fig.suptitle(
            f"{self.profile.rig_name}: discrete loop at V = {p.speed:.3g} m/s "
            f"(T1 = {p.T1:.3g} s), {p.loop_rate:g} Hz, {p.delay_cycles} cycle delay"
        )
        from guidectl.plots import save_figure  # atomic: the PNG is complete or absent

        return save_figure(fig, Path(path), dpi=110)


def _plant_at(
    profile: RigProfile, loop_rate: float, delay_cycles: int, stroke: float, order: int
) -> Any:
    def plant_at(v: float) -> LoopPlant:
        return build_plant(
            profile, v, stroke=stroke, loop_rate=loop_rate, delay_cycles=delay_cycles, order=order
        )

    return plant_at


_ScheduleKey = tuple[
    RigProfile, float, int, float, int, DesignSpec, float, int, Budget, Tolerances
]
"""What the schedules are built from: profile, loop rate, delay cycles, stroke, model
order, spec, lowest speed, grid size, budget, tolerances."""


def _corners_at(key: _ScheduleKey) -> Any:
    profile, loop_rate, delay_cycles, stroke, order, _, _, _, _, tolerances = key
    corner_profiles = tolerances.corners(profile)

    def corners_at(v: float) -> list[tuple[dict[str, float], LoopPlant]]:
        return [
            (draw, _plant_at(q, loop_rate, delay_cycles, stroke, order)(v))
            for draw, q in corner_profiles
        ]

    return corners_at


@functools.lru_cache(maxsize=32)
def _design_schedule(
    key: _ScheduleKey,
) -> tuple[GainSchedule, ScheduleCheck, dict[float, PointBudgetDesign]]:
    """The budgeted PI-lead schedule, its check and the budget outcome per grid speed."""
    profile, loop_rate, delay_cycles, stroke, order, spec, v_min, points, budget, _ = key
    plant_at = _plant_at(profile, loop_rate, delay_cycles, stroke, order)
    corners_at = _corners_at(key)
    pts: dict[float, PointBudgetDesign] = {}

    def design_at(pl: LoopPlant) -> Compensator:
        pt = design_budgeted(pl, budget, corners_at(pl.speed), spec)
        pts[pl.speed] = pt
        return pt.compensator

    sched, check = build_schedule(
        "pi-lead",
        design_at,
        plant_at,
        v_min,
        profile.machine_max_speed,
        points,
        pm_deg=spec.pm_deg,
        gm_db=spec.gm_db,
    )
    return sched, check, pts


@functools.lru_cache(maxsize=64)
def _baseline_schedules(key: _ScheduleKey, which: str) -> tuple[GainSchedule, ScheduleCheck]:
    """The ``zn-pid`` or ``simc-pi`` baseline schedule over the design's speed range."""
    profile, loop_rate, delay_cycles, stroke, order, spec, v_min, points, _, _ = key
    rule: Any = ziegler_nichols if which == "zn-pid" else lambda pl: simc_pi(fit_fopdt(pl))
    return build_schedule(
        "pid" if which == "zn-pid" else "simc-pi",
        rule,
        _plant_at(profile, loop_rate, delay_cycles, stroke, order),
        v_min,
        profile.machine_max_speed,
        points,
        refine=False,
        pm_deg=spec.pm_deg,
        gm_db=spec.gm_db,
    )


@functools.lru_cache(maxsize=32)
def _robust(key: _ScheduleKey) -> RobustCheck:
    """The design schedule's worst margins over its grid speeds, the geometric means
    between them and every tolerance corner."""
    spec = key[5]
    sched = _design_schedule(key)[0]
    v = sched.speeds
    check_speeds = sorted(set(v) | {math.sqrt(a * b) for a, b in zip(v, v[1:], strict=False)})
    return robust_check(sched, _corners_at(key), check_speeds, spec.pm_deg, spec.gm_db)


def design_schedules(
    profile: RigProfile | str | None = None,
    *,
    loop_rate: float | None = None,
    delay_cycles: int = 1,
    stroke: float = 0.0,
    order: int = 2,
    spec: DesignSpec | None = None,
    crawl_fraction: float = 0.1,
    points: int = 7,
    v_min: float | None = None,
    budget: Budget | None = None,
    tolerances: Tolerances | None = None,
) -> tuple[GainSchedule, ScheduleCheck, GainSchedule, ScheduleCheck]:
    """The design and ZN schedules over ``[crawl, max_speed]`` with their worst cases.

    Parameters
    ----------
    profile : RigProfile or str, optional
        The rig or a profile name / path (default ``shelton1968``).
    loop_rate, delay_cycles, stroke, order
        As for :func:`~guidectl.design.model.build_plant`.
    spec : DesignSpec, optional
    crawl_fraction : float
        Lowest scheduled speed as a fraction of ``machine.max_speed`` (default 0.1).
    points : int
        Initial grid size.
    v_min : float, optional
        Lowest scheduled speed, m/s (overrides ``crawl_fraction``).
    budget : Budget, optional
        Default :meth:`Budget.from_profile`.
    tolerances : Tolerances, optional
        Default :class:`Tolerances` ().

    Returns
    -------
    (schedule, check, zn_schedule, zn_check)

    Raises
    ------
    ConfigError
        For a bad argument (named).
    """
    key = _schedule_key(
        profile,
        loop_rate=loop_rate,
        delay_cycles=delay_cycles,
        stroke=stroke,
        order=order,
        spec=spec,
        crawl_fraction=crawl_fraction,
        points=points,
        v_min=v_min,
        budget=budget,
        tolerances=tolerances,
    )
    sched, check, _ = _design_schedule(key)
    return (sched, check, *_baseline_schedules(key, "zn-pid"))


def _schedule_key(
    profile: RigProfile | str | None,
    *,
    loop_rate: float | None,
    delay_cycles: int,
    stroke: float,
    order: int,
    spec: DesignSpec | None,
    crawl_fraction: float,
    points: int,
    v_min: float | None,
    budget: Budget | None,
    tolerances: Tolerances | None,
) -> _ScheduleKey:
    """Check the schedule options and return the builders' key."""
    prof = profile if isinstance(profile, RigProfile) else load_profile(profile)
    spec = DesignSpec() if spec is None else spec
    if not (math.isfinite(crawl_fraction) and 0.0 < crawl_fraction <= 1.0):
        raise ConfigError(f"crawl_fraction: must lie in (0, 1] (got {crawl_fraction!r})")
    lo = crawl_fraction * prof.machine_max_speed if v_min is None else check_speed(prof, v_min)
    if isinstance(points, bool) or int(points) != points or points < 2:
        raise ConfigError(f"points: must be an integer >= 2 (got {points!r})")
    rate = float(prof.loop_rate if loop_rate is None else loop_rate)
    build_plant(prof, lo, stroke=stroke, loop_rate=rate, delay_cycles=delay_cycles, order=order)
    return (
        prof,
        rate,
        int(delay_cycles),
        float(stroke),
        int(order),
        spec,
        lo,
        int(points),
        Budget.from_profile(prof) if budget is None else budget,
        Tolerances.from_profile(prof) if tolerances is None else tolerances,
    )


def design_for_profile(
    profile: RigProfile | str | None = None,
    speed: float | None = None,
    *,
    loop_rate: float | None = None,
    delay_cycles: int = 1,
    stroke: float = 0.0,
    order: int = 2,
    spec: DesignSpec | None = None,
    crawl_fraction: float = 0.1,
    points: int = 7,
    step: float = 1e-3,
    disturbance: float | None = None,
    budget: Budget | None = None,
    tolerances: Tolerances | None = None,
    standstill_fraction: float = 0.02,
) -> Design:
    """Design the guide loop of a rig: schedule, the design at ``speed``, the baselines.

    Parameters
    ----------
    profile : RigProfile or str, optional
        The rig or a profile name / path (default ``shelton1968``).
    speed : float, optional
        Design speed, m/s, in ``(0, max_speed]`` (default ``machine.speed``; scheduled to).
    loop_rate, delay_cycles, stroke, order
        As for :func:`~guidectl.design.model.build_plant` (loop rate in Hz, link delay
        in cycles, operating stroke in m, web model 1 or 2).
    spec, budget, tolerances : optional
        Targets and rules (:class:`DesignSpec`); the rate / noise :class:`Budget`
        (default from the profile's noise and disturbance); the :class:`Tolerances` of
        the robustness check (default the profile's ``[tolerances]``).
    crawl_fraction, points : float, int
        Lowest scheduled speed over ``max_speed``; initial schedule grid size.
    step, disturbance : float
        Guide-point step for the step metrics; upstream step (default
        ``spec.rate_step``, 1 mm), m.
    standstill_fraction : float
        Standstill threshold as a fraction of ``machine.max_speed`` (default 2 %).

    Returns
    -------
    Design

    Raises
    ------
    ConfigError
        ``speed: ...`` for a negative, zero or too high speed; other bad arguments named.
    """
    prof = profile if isinstance(profile, RigProfile) else load_profile(profile)
    spec = DesignSpec() if spec is None else spec
    budget = Budget.from_profile(prof) if budget is None else budget
    tolerances = Tolerances.from_profile(prof) if tolerances is None else tolerances
    v = check_speed(prof, speed)
    _check_fractions(crawl_fraction, standstill_fraction)
    opts: dict[str, Any] = {"loop_rate": loop_rate, "delay_cycles": delay_cycles}
    key = _schedule_key(
        prof,
        **opts,
        stroke=stroke,
        order=order,
        spec=spec,
        crawl_fraction=crawl_fraction,
        points=points,
        v_min=min(crawl_fraction * prof.machine_max_speed, v),
        budget=budget,
        tolerances=tolerances,
    )
    plant = build_plant(prof, v, **opts, stroke=stroke, order=order)
    return _assemble(
        prof,
        plant,
        key,
        spec=spec,
        budget=budget,
        tolerances=tolerances,
        step=step,
        disturbance=spec.rate_step if disturbance is None else float(disturbance),
        standstill_speed=standstill_fraction * prof.machine_max_speed,
    )


def _check_fractions(crawl_fraction: float, standstill_fraction: float) -> None:
    if not (math.isfinite(crawl_fraction) and 0.0 < crawl_fraction <= 1.0):
        raise ConfigError(f"crawl_fraction: must lie in (0, 1] (got {crawl_fraction!r})")
    if not (math.isfinite(standstill_fraction) and 0.0 <= standstill_fraction < crawl_fraction):
        raise ConfigError(
            f"standstill_fraction: must lie in [0, crawl_fraction) (got {standstill_fraction!r})"
        )


def _assemble(
    prof: RigProfile,
    plant: LoopPlant,
    key: _ScheduleKey,
    *,
    spec: DesignSpec,
    budget: Budget,
    tolerances: Tolerances,
    step: float,
    disturbance: float,
    standstill_speed: float,
) -> Design:
    """The :class:`Design` at the plant's speed from the schedules built for ``key``
    (the baselines and the robustness check follow when first read)."""
    sched, check, pts = _design_schedule(key)
    v = plant.speed
    point = pts.get(v)
    if point is None:
        corners = [
            (draw, _plant_at(q, plant.loop_rate, plant.delay_cycles, plant.stroke, plant.order)(v))
            for draw, q in tolerances.corners(prof)
        ]
        point = design_budgeted(plant, budget, corners, spec)
    ku, pu = ultimate_gain(plant)
    return Design(
        profile=prof,
        plant=plant,
        spec=spec,
        budget=budget,
        tolerances=tolerances,
        point=point,
        design=_evaluate(sched.at(v), plant, step, disturbance),
        Ku=ku,
        Pu=pu,
        schedule=sched,
        schedule_check=check,
        points=tuple(pts[s] for s in sched.speeds if s in pts),
        feedforward=FeedForward.from_profile(
            prof, order=plant.order, stroke=plant.stroke, delay_cycles=plant.delay_cycles
        ),
        standstill_speed=standstill_speed,
        key=key,
        step_size=step,
        disturbance_size=disturbance,
    )


def profile_from_fit(profile: RigProfile, fit: dict[str, Any]) -> RigProfile:
    """The profile with the web a sweep fit measured (``hil fit --json`` output).

    The fitted ``KL`` gives ``EI = T (L/KL)^2`` and, with the profile's thickness and
    width, the modulus ``E`` (``implied.E_Pa``); that replaces ``web.modulus``. The
    fitted ``T1`` is reported by the fit as the implied speed and is not needed: the
    design schedules on ``T1 = L/V`` from the measured speed.

    Parameters
    ----------
    profile : RigProfile
        The rig the sweep ran on.
    fit : dict
        :meth:`hil.fit.FitResult.to_dict` (the JSON line of ``hil fit --json``).

    Returns
    -------
    RigProfile

    Raises
    ------
    ConfigError
        If the fit has no modulus (a first-order fit cannot identify ``KL``) or failed.
    """
    try:
        e = float(fit["implied"]["E_Pa"]["value"])
    except (KeyError, TypeError, ValueError):
        raise ConfigError(
            "from-sweep: the fit gives no web modulus (a first-order fit cannot identify KL)"
        ) from None
    if not fit.get("success", False) or not (math.isfinite(e) and e > 0):
        raise ConfigError(f"from-sweep: the fit did not converge (modulus {e!r} Pa)")
    return replace(profile, web_modulus=e, rig_description=f"{profile.rig_description} [fitted]")
