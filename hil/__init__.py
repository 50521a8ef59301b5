"""hil: automated experiments (sine sweeps, bench scenarios) against a real or virtual rig.

* :mod:`hil.steps` -- the plan vocabulary (:class:`~hil.steps.Msg` and its
  constructors);
* :mod:`hil.runner` -- :class:`~hil.runner.Runner`, the one executor of plans
  (startup, execute, shutdown always);
* :mod:`hil.plans` -- the §4.7 experiments (fixed roller, steering guide) and the
  closed-loop measurement as plans;
* :mod:`hil.frequency_response` -- the frequency-response analyser's arithmetic;
* :mod:`hil.kinds` -- :class:`~hil.kinds.Experiment` and :class:`~hil.kinds.Lock`;
* :mod:`hil.sweep_results` -- :class:`~hil.sweep_results.SweepResult`, the point schema
  :class:`~hil.sweep_results.SweepPoint` and the point-by-point writer;
* :mod:`hil.experiments` -- :func:`~hil.experiments.sweep`, one experiment from start to result;
* :mod:`hil.fit` -- :func:`~hil.fit.fit_sweep`, KL / T1 / L/L1 from a sweep;
* :mod:`hil.scenario` / :mod:`hil.bench` -- bench scenarios (typed events and checks)
  and running them.

See docs/hil.md.

Importing :mod:`hil` (through :mod:`guidectl`, :mod:`guidectl._threads`) limits the BLAS /
OpenMP thread pools to one thread (unless the environment already says otherwise), as
Dask does for its workers: every matrix here is
tiny (a 3x3 ``expm`` of the virtual rig's plant, the design's state-space models), and
OpenBLAS's threads made such a call cost ~4 ms of wall and ~1 ms of CPU instead of
0.02 ms on a shared 2-core machine (the design of a rig: 12 s wall, 8 s CPU instead of
3.6 s, 2.8 s). It takes effect if :mod:`numpy` is not imported yet (the ``hil`` command,
its forked bench workers, a campaign's client).
"""

import guidectl  # noqa: F401  (first: one BLAS thread per process, see guidectl._threads)
from hil.experiments import sweep, virtual_rig_info
from hil.fit import FitParameter, FitResult, fit_sweep
from hil.kinds import Experiment, Lock
from hil.plans import THESIS_POINTS, Frequency, SweepSettings
from hil.runner import Block, LoopRecord, LoopRun, RigState, Runner
from hil.steps import COMMANDS, Msg
from hil.sweep_results import ResultWriter, SweepPoint, SweepResult

__all__ = [
    "COMMANDS",
    "THESIS_POINTS",
    "Block",
    "Experiment",
    "FitParameter",
    "FitResult",
    "Frequency",
    "Lock",
    "LoopRecord",
    "LoopRun",
    "Msg",
    "ResultWriter",
    "RigState",
    "Runner",
    "SweepPoint",
    "SweepResult",
    "SweepSettings",
    "fit_sweep",
    "sweep",
    "virtual_rig_info",
]
