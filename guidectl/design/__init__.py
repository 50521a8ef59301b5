"""Loop design for the steering guide (thesis plant, PI-lead design, ZN baseline, schedule).

* :mod:`~guidectl.design.model` -- the linearised loop plant of a rig profile
  (:func:`build_plant` -> :class:`LoopPlant`), with the exact ``z^-k`` link delay;
* :mod:`~guidectl.design.compensator` -- the automatic PI-with-lead design (and why
  that structure), the Ziegler-Nichols PID baseline, Tustin pre-warped discretisation;
* :mod:`~guidectl.design.analysis` -- discrete-loop margins, step / disturbance metrics;
* :mod:`~guidectl.design.schedule` -- the gain schedule on web speed and its check;
* :mod:`~guidectl.design.controller` -- the 1 kHz :class:`Controller` (bumpless,
  anti-windup);
* :mod:`~guidectl.design.budget` -- the crossover budget (margins nominal and over the
  tolerance corners, stroke rate, sensor noise) and what binds;
* :mod:`~guidectl.design.baselines` -- SIMC PI on a FOPDT fit (Skogestad 2003);
* :mod:`~guidectl.design.feedforward` -- feed-forward from the upstream head, on ``T1 = L/V``;
* :mod:`~guidectl.design.result` -- :class:`Design` and :func:`design_for_profile`.
"""

from guidectl.design.analysis import (
    DisturbanceMetrics,
    Margins,
    StepMetrics,
    closed_loop,
    disturbance_response,
    loop_margins,
    reference_step,
)
from guidectl.design.baselines import FOPDT, fit_fopdt, simc_pi
from guidectl.design.budget import Budget, Tolerances, design_budgeted
from guidectl.design.compensator import (
    Compensator,
    DesignSpec,
    PointDesign,
    design_pi_lead,
    ultimate_gain,
    ziegler_nichols,
)
from guidectl.design.controller import Controller
from guidectl.design.feedforward import FeedForward
from guidectl.design.model import LoopPlant, build_plant, check_speed
from guidectl.design.result import (
    CONTROLLERS,
    Design,
    LoopResult,
    design_for_profile,
    design_schedules,
    profile_from_fit,
)
from guidectl.design.schedule import GainSchedule, ScheduleCheck, build_schedule, verify_schedule

__all__ = [
    "CONTROLLERS",
    "FOPDT",
    "Budget",
    "FeedForward",
    "Tolerances",
    "design_budgeted",
    "fit_fopdt",
    "profile_from_fit",
    "simc_pi",
    "Compensator",
    "Controller",
    "Design",
    "DesignSpec",
    "DisturbanceMetrics",
    "GainSchedule",
    "LoopPlant",
    "LoopResult",
    "Margins",
    "PointDesign",
    "ScheduleCheck",
    "StepMetrics",
    "build_plant",
    "build_schedule",
    "check_speed",
    "closed_loop",
    "design_for_profile",
    "design_pi_lead",
    "design_schedules",
    "disturbance_response",
    "loop_margins",
    "reference_step",
    "ultimate_gain",
    "verify_schedule",
    "ziegler_nichols",
]
