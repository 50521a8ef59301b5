"""Gain schedule on web speed.

``T1 = L/V`` (and ``T2``) move the web's poles with every change of speed, so the
compensator is designed afresh on a grid of speeds from crawl (10 % of
``machine.max_speed`` by default) to top speed, log-spaced because the web dynamics
scale with ``1/V``. Between grid points the parameters are interpolated linearly in
``log V``: gains, times and frequencies in their logarithms, the lead phase and the
derivative filter ratio linearly.

The schedule is then *verified*: the discrete loop (plant at the actual speed,
interpolated compensator) is checked at every grid point and at ``per_interval``
speeds inside every interval; an interval that misses the targets is split (a new
grid point designed at its geometric middle) until it passes.
"""

from __future__ import annotations

import bisect
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from guidectl.design.analysis import closed_loop, fast_margins, frequency_grid
from guidectl.design.compensator import Compensator
from guidectl.design.model import LoopPlant
from guidectl.errors import ConfigError

__all__ = ["GainSchedule", "ScheduleCheck", "build_schedule", "verify_schedule"]

log = logging.getLogger(__name__)

# Parameters interpolated in log (when positive at both ends) and linearly.
_LOG_FIELDS = ("Kp", "Ti", "lead_frequency", "Td", "prewarp")
_LIN_FIELDS = ("lead_phase_deg", "N")


def _lerp_param(a: float, b: float, f: float, log_ok: bool) -> float:
    if log_ok and a > 0.0 and b > 0.0:
        return math.exp(math.log(a) + f * (math.log(b) - math.log(a)))
    return a + f * (b - a)


@dataclass(frozen=True)
class GainSchedule:
    """Compensators designed on a speed grid, interpolated in ``log V``.

    Attributes
    ----------
    kind : str
        ``"pi-lead"`` (the automatic design) or ``"pid"`` (Ziegler-Nichols).
    speeds : tuple of float
        Grid speeds, m/s, increasing.
    compensators : tuple of Compensator
        One per grid speed.
    """

    kind: str
    speeds: tuple[float, ...]
    compensators: tuple[Compensator, ...]

    def __post_init__(self) -> None:
        if len(self.speeds) != len(self.compensators) or not self.speeds:
            raise ConfigError("schedule: need one compensator per grid speed")
        if any(b <= a for a, b in zip(self.speeds, self.speeds[1:], strict=False)):
            raise ConfigError("schedule: grid speeds must increase")

    @property
    def speed_range(self) -> tuple[float, float]:
        """``(lowest, highest)`` grid speed, m/s."""
        return self.speeds[0], self.speeds[-1]

    def locate(self, speed: float) -> tuple[int, float]:
        """Interval index ``i`` and fraction ``f`` in ``log V`` (clamped to the grid)."""
        v = self.speeds
        if not (speed > v[0]):  # also nan / <= 0
            return 0, 0.0
        if speed >= v[-1]:
            return max(len(v) - 2, 0), 1.0 if len(v) > 1 else 0.0
        i = bisect.bisect_right(v, speed) - 1
        f = math.log(speed / v[i]) / math.log(v[i + 1] / v[i])
        return i, f

    def at(self, speed: float) -> Compensator:
        """The compensator at a speed (interpolated; clamped outside the grid)."""
        i, f = self.locate(speed)
        if len(self.speeds) == 1:
            return self.compensators[0]
        a, b = self.compensators[i], self.compensators[i + 1]
        if f == 0.0:
            return a
        if f == 1.0:
            return b
        kw: dict[str, Any] = {}
        for name in _LOG_FIELDS:
            kw[name] = _lerp_param(getattr(a, name), getattr(b, name), f, True)
        for name in _LIN_FIELDS:
            kw[name] = _lerp_param(getattr(a, name), getattr(b, name), f, False)
        return replace(a, **kw)

    def table(self) -> list[dict[str, Any]]:
        """The grid as JSON-able rows."""
        return [
            {"speed_m_per_s": v, **c.to_dict()}
            for v, c in zip(self.speeds, self.compensators, strict=True)
        ]


@dataclass(frozen=True)
class ScheduleCheck:
    """Worst case of the scheduled loop over the speed range.

    Attributes
    ----------
    worst_phase_margin_deg, worst_gain_margin_db : float
        Smallest margins found.
    worst_pm_speed, worst_gm_speed : float
        Speeds (m/s) where they occur.
    max_crossover : float
        Highest gain crossover found, rad/s.
    all_stable : bool
        Every checked closed loop is stable.
    speeds_checked : int
        Number of speeds checked.
    passed : bool
        The targets hold everywhere checked.
    """

    worst_phase_margin_deg: float
    worst_gain_margin_db: float
    worst_pm_speed: float
    worst_gm_speed: float
    max_crossover: float
    all_stable: bool
    speeds_checked: int
    passed: bool

    def to_dict(self) -> dict[str, Any]:
        """JSON-able."""
        return {
            "worst_phase_margin_deg": self.worst_phase_margin_deg,
            "worst_gain_margin_db": self.worst_gain_margin_db,
            "worst_pm_speed_m_per_s": self.worst_pm_speed,
            "worst_gm_speed_m_per_s": self.worst_gm_speed,
            "max_crossover_hz": self.max_crossover / (2.0 * math.pi),
            "all_stable": self.all_stable,
            "speeds_checked": self.speeds_checked,
            "passed": self.passed,
        }


def _check_point(comp: Compensator, plant: LoopPlant) -> tuple[float, float, float, bool]:
    omega = frequency_grid(plant, None, 800)
    pm, gm, wc, _ = fast_margins(
        comp.response(omega, plant.Ts) * plant.frequency_response(omega), omega
    )
    cl = closed_loop(comp, plant)
    stable = bool(np.max(np.abs(np.linalg.eigvals(np.asarray(cl.A)))) < 1.0 - 1e-12)
    return pm, gm, wc, stable


def verify_schedule(
    schedule: GainSchedule,
    plant_at: Callable[[float], LoopPlant],
    pm_deg: float = 45.0,
    gm_db: float = 6.0,
    per_interval: int = 3,
    speeds: Sequence[float] | None = None,
) -> ScheduleCheck:
    """Check the scheduled loop at the grid speeds and between them.

    Parameters
    ----------
    schedule : GainSchedule
    plant_at : callable
        ``speed -> LoopPlant``.
    pm_deg, gm_db : float
        Targets.
    per_interval : int
        Speeds checked strictly inside each grid interval (log-spaced).
    speeds : sequence of float, optional
        Check exactly these speeds instead.

    Returns
    -------
    ScheduleCheck
    """
    if speeds is None:
        pts: list[float] = []
        v = schedule.speeds
        for a, b in zip(v, v[1:], strict=False):
            pts.append(a)
            pts.extend(a * (b / a) ** (j / (per_interval + 1)) for j in range(1, per_interval + 1))
        pts.append(v[-1])
        speeds = pts
    worst_pm, worst_gm = (math.inf, math.nan), (math.inf, math.nan)
    wmax = 0.0
    stable_all = True
    for s in speeds:
        pm, gm, wc, stable = _check_point(schedule.at(s), plant_at(s))
        stable_all &= stable
        if pm < worst_pm[0]:
            worst_pm = (pm, s)
        if gm < worst_gm[0]:
            worst_gm = (gm, s)
        if math.isfinite(wc):
            wmax = max(wmax, wc)
    passed = stable_all and worst_pm[0] >= pm_deg and worst_gm[0] >= gm_db
    return ScheduleCheck(
        worst_phase_margin_deg=float(worst_pm[0]),
        worst_gain_margin_db=float(worst_gm[0]),
        worst_pm_speed=float(worst_pm[1]),
        worst_gm_speed=float(worst_gm[1]),
        max_crossover=float(wmax),
        all_stable=stable_all,
        speeds_checked=len(speeds),
        passed=passed,
    )


def build_schedule(
    kind: str,
    design_at: Callable[[LoopPlant], Compensator],
    plant_at: Callable[[float], LoopPlant],
    v_min: float,
    v_max: float,
    points: int = 7,
    *,
    refine: bool = True,
    pm_deg: float = 45.0,
    gm_db: float = 6.0,
    per_interval: int = 3,
    max_points: int = 33,
) -> tuple[GainSchedule, ScheduleCheck]:
    """Design on a log-spaced speed grid, verify between the points, refine where needed.

    Parameters
    ----------
    kind : str
        Schedule label.
    design_at : callable
        ``LoopPlant -> Compensator``.
    plant_at : callable
        ``speed -> LoopPlant``.
    v_min, v_max : float
        Speed range, m/s (``0 < v_min <= v_max``).
    points : int
        Initial grid size (>= 2 unless ``v_min == v_max``).
    refine : bool
        Split intervals that fail the check (only sensible for a design meant to meet
        the targets; the Ziegler-Nichols baseline is built with ``refine=False``).
    pm_deg, gm_db : float
        Targets of the check.
    per_interval : int
        Checks inside each interval.
    max_points : int
        Upper bound on the grid size.

    Returns
    -------
    (GainSchedule, ScheduleCheck)
    """
    if not (0.0 < v_min <= v_max):
        raise ConfigError(f"schedule: need 0 < v_min <= v_max (got {v_min!r}, {v_max!r})")
    n = 1 if v_min == v_max else max(int(points), 2)
    grid = [float(v) for v in np.geomspace(v_min, v_max, n)] if n > 1 else [float(v_min)]
    comps = {v: design_at(plant_at(v)) for v in grid}

    def make() -> GainSchedule:
        vs = sorted(comps)
        return GainSchedule(kind, tuple(vs), tuple(comps[v] for v in vs))

    sched = make()
    while True:
        check = verify_schedule(sched, plant_at, pm_deg, gm_db, per_interval)
        if check.passed or not refine or len(comps) >= max_points:
            break
        bad: list[float] = []
        v = sched.speeds
        for a, b in zip(v, v[1:], strict=False):
            inner = [a * (b / a) ** (j / (per_interval + 1)) for j in range(1, per_interval + 1)]
            c = verify_schedule(sched, plant_at, pm_deg, gm_db, speeds=inner)
            if not c.passed:
                bad.append(math.sqrt(a * b))
        if not bad:
            break
        for mid in bad:
            log.info("schedule %s: refining at %.4g m/s", kind, mid)
            comps[mid] = design_at(plant_at(mid))
        sched = make()
    return sched, check
