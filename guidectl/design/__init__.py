"""Loop design for the steering guide (thesis plant, PI-lead design, ZN baseline, schedule).

* :mod:`~guidectl.design.plant` -- the linearised loop plant of a rig profile
  (:func:`build_plant` -> :class:`LoopPlant`), with the exact ``z^-k`` link delay;
* :mod:`~guidectl.design.compensator` -- the automatic PI-with-lead design (and why
  that structure), the Ziegler-Nichols PID baseline, Tustin pre-warped discretisation;
* :mod:`~guidectl.design.analysis` -- discrete-loop margins, step / disturbance metrics;
* :mod:`~guidectl.design.schedule` -- the gain schedule on web speed and its check;
* :mod:`~guidectl.design.controller` -- the 1 kHz :class:`Controller` (bumpless,
  anti-windup);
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
from guidectl.design.result import Design, LoopResult, design_for_profile, design_schedules
from guidectl.design.schedule import GainSchedule, ScheduleCheck, build_schedule, verify_schedule

__all__ = [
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
