"""Designs as objects: :class:`Design` and its plain-function twin :func:`design_for_profile`."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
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
from guidectl.design.compensator import (
    Compensator,
    DesignSpec,
    PointDesign,
    design_pi_lead,
    ultimate_gain,
    ziegler_nichols,
)
from guidectl.design.controller import Controller
from guidectl.design.plant import LoopPlant, build_plant, check_speed
from guidectl.design.schedule import GainSchedule, ScheduleCheck, build_schedule
from guidectl.errors import ConfigError
from guidectl.rig.profile import RigProfile, load_profile

__all__ = ["Design", "LoopResult", "design_for_profile", "design_schedules"]


def _json_safe(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, bool | str) or obj is None:
        return obj
    if isinstance(obj, int | float | np.floating | np.integer):
        v = float(obj) if not isinstance(obj, int | np.integer) else int(obj)
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v
    return obj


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
    """A complete guide-loop design for one rig at one speed, with its ZN baseline.

    Attributes
    ----------
    profile : RigProfile
    plant : LoopPlant
        At the design speed.
    spec : DesignSpec
    point : PointDesign
        The rule's outcome at the design speed (crossover cap and its reason, rate check).
    design : LoopResult
        The scheduled PI-lead compensator at the design speed.
    zn : LoopResult
        The Ziegler-Nichols PID at the design speed.
    Ku, Pu : float
        Ultimate gain and period of the discrete loop at the design speed.
    schedule, zn_schedule : GainSchedule
    schedule_check, zn_schedule_check : ScheduleCheck
        Worst cases over the speed range (grid points and between them).
    """

    profile: RigProfile
    plant: LoopPlant
    spec: DesignSpec
    point: PointDesign
    design: LoopResult
    zn: LoopResult
    Ku: float
    Pu: float
    schedule: GainSchedule
    schedule_check: ScheduleCheck
    zn_schedule: GainSchedule
    zn_schedule_check: ScheduleCheck

    # -- controllers -----------------------------------------------------------------------
    def controller(self, which: str = "design") -> Controller:
        """A runtime :class:`Controller` limited to the slider's travel.

        Parameters
        ----------
        which : {"design", "pi-lead", "zn-pid"}
            The scheduled automatic design or the Ziegler-Nichols baseline.
        """
        if which in ("design", "pi-lead"):
            sched, name = self.schedule, "pi-lead"
        elif which == "zn-pid":
            sched, name = self.zn_schedule, "zn-pid"
        else:
            raise ConfigError(f"controller: expected 'design' or 'zn-pid' (got {which!r})")
        ms = self.profile.guide_max_stroke
        return Controller(sched, limits=(-ms, ms), name=name)

    # -- outputs ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Everything as JSON-able data (infinities and nans become None)."""
        p = self.plant
        d = self.design.to_dict()
        zn = self.zn.to_dict()
        zn.update(Ku=self.Ku, Pu_s=self.Pu)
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
            **{k: d[k] for k in ("phase_margin_deg", "gain_margin_db", "crossover_hz")},
            "phase_crossover_hz": d["phase_crossover_hz"],
            "peak_sensitivity": d["peak_sensitivity"],
            "stable": d["stable"],
            "compensator": d["compensator"],
            "step": d["step"],
            "disturbance": d["disturbance"],
            "rule": {
                "crossover_cap_hz": self.point.crossover_cap / (2.0 * math.pi),
                "cap_reason": self.point.cap_reason,
                "crossover_limited_by": self.point.limited_by,
                "pm_target_deg": self.spec.pm_deg,
                "gm_target_db": self.spec.gm_db,
                "max_lead_deg": self.spec.max_lead_deg,
            },
            "rate_check": {
                "upstream_step_m": self.spec.rate_step,
                "peak_stroke_rate_m_per_s": self.design.disturbance.peak_stroke_rate,
                "servo_max_rate_m_per_s": p.servo_max_rate,
                "ok": bool(self.design.disturbance.peak_stroke_rate <= p.servo_max_rate),
                "reference_step_peak_rate_m_per_s": self.design.step.peak_stroke_rate,
                "servo_linear_step_limit_m": p.linear_step_limit,
            },
            "zn_pid": zn,
            "schedule": {
                "speeds_m_per_s": list(self.schedule.speeds),
                "worst_phase_margin_deg": self.schedule_check.worst_phase_margin_deg,
                "worst_gain_margin_db": self.schedule_check.worst_gain_margin_db,
                **self.schedule_check.to_dict(),
                "table": self.schedule.table(),
            },
            "zn_schedule": self.zn_schedule_check.to_dict(),
            "plant": p.summary(),
        }
        return _json_safe(out)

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
        out = Path(path)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=110)
        return out


@functools.lru_cache(maxsize=32)
def _schedules(
    profile: RigProfile,
    loop_rate: float,
    delay_cycles: int,
    stroke: float,
    order: int,
    spec: DesignSpec,
    v_min: float,
    points: int,
) -> tuple[GainSchedule, ScheduleCheck, GainSchedule, ScheduleCheck]:
    def plant_at(v: float) -> LoopPlant:
        return build_plant(
            profile, v, stroke=stroke, loop_rate=loop_rate, delay_cycles=delay_cycles, order=order
        )

    v_max = profile.machine_max_speed
    sched, check = build_schedule(
        "pi-lead",
        lambda pl: design_pi_lead(pl, spec).compensator,
        plant_at,
        v_min,
        v_max,
        points,
        pm_deg=spec.pm_deg,
        gm_db=spec.gm_db,
    )
    zn, zn_check = build_schedule(
        "pid",
        ziegler_nichols,
        plant_at,
        v_min,
        v_max,
        points,
        refine=False,
        pm_deg=spec.pm_deg,
        gm_db=spec.gm_db,
    )
    return sched, check, zn, zn_check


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
) -> tuple[GainSchedule, ScheduleCheck, GainSchedule, ScheduleCheck]:
    """The design and ZN schedules over ``[crawl, max_speed]`` with their worst cases.

    Parameters
    ----------
    profile : RigProfile or str, optional
        The rig or a profile name / path (default ``shelton1968``).
    loop_rate, delay_cycles, stroke, order
        As for :func:`~guidectl.design.plant.build_plant`.
    spec : DesignSpec, optional
    crawl_fraction : float
        Lowest scheduled speed as a fraction of ``machine.max_speed`` (default 0.1).
    points : int
        Initial grid size.
    v_min : float, optional
        Lowest scheduled speed, m/s (overrides ``crawl_fraction``).

    Returns
    -------
    (schedule, check, zn_schedule, zn_check)

    Raises
    ------
    ConfigError
        For a bad argument (named).
    """
    prof = profile if isinstance(profile, RigProfile) else load_profile(profile)
    spec = DesignSpec() if spec is None else spec
    if not (math.isfinite(crawl_fraction) and 0.0 < crawl_fraction <= 1.0):
        raise ConfigError(f"crawl_fraction: must lie in (0, 1] (got {crawl_fraction!r})")
    lo = crawl_fraction * prof.machine_max_speed if v_min is None else check_speed(prof, v_min)
    if isinstance(points, bool) or int(points) != points or points < 2:
        raise ConfigError(f"points: must be an integer >= 2 (got {points!r})")
    rate = float(prof.loop_rate if loop_rate is None else loop_rate)
    build_plant(prof, lo, stroke=stroke, loop_rate=rate, delay_cycles=delay_cycles, order=order)
    return _schedules(
        prof, rate, int(delay_cycles), float(stroke), int(order), spec, lo, int(points)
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
) -> Design:
    """Design the guide loop of a rig: schedule, the design at ``speed``, the ZN baseline.

    Parameters
    ----------
    profile : RigProfile or str, optional
        The rig or a profile name / path (default ``shelton1968``).
    speed : float, optional
        Design (reporting) speed, m/s, in ``(0, max_speed]`` (default ``machine.speed``).
        Below the crawl speed the schedule is extended down to it.
    loop_rate : float, optional
        Controller rate, Hz (default ``loop.rate``).
    delay_cycles : int
        Link delay in loop cycles (default 1).
    stroke : float
        Operating slider stroke, m.
    order : {1, 2}
        Web model.
    spec : DesignSpec, optional
        Targets and rules.
    crawl_fraction : float
        Lowest scheduled speed over ``max_speed``.
    points : int
        Initial schedule grid size.
    step : float
        Guide-point step for the step metrics, m.
    disturbance : float, optional
        Upstream step, m (default ``spec.rate_step``, 1 mm).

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
    v = check_speed(prof, speed)
    if not (math.isfinite(crawl_fraction) and 0.0 < crawl_fraction <= 1.0):
        raise ConfigError(f"crawl_fraction: must lie in (0, 1] (got {crawl_fraction!r})")
    crawl = crawl_fraction * prof.machine_max_speed
    sched, check, zn_sched, zn_check = design_schedules(
        prof,
        loop_rate=loop_rate,
        delay_cycles=delay_cycles,
        stroke=stroke,
        order=order,
        spec=spec,
        points=points,
        v_min=min(crawl, v),
    )
    plant = build_plant(
        prof, v, stroke=stroke, loop_rate=loop_rate, delay_cycles=delay_cycles, order=order
    )
    dist = spec.rate_step if disturbance is None else float(disturbance)
    point = design_pi_lead(plant, spec)
    ku, pu = ultimate_gain(plant)
    return Design(
        profile=prof,
        plant=plant,
        spec=spec,
        point=point,
        design=_evaluate(sched.at(v), plant, step, dist),
        zn=_evaluate(zn_sched.at(v), plant, step, dist),
        Ku=ku,
        Pu=pu,
        schedule=sched,
        schedule_check=check,
        zn_schedule=zn_sched,
        zn_schedule_check=zn_check,
    )
