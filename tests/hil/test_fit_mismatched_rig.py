"""``hil fit`` on the mismatched virtual rig recovers the drawn KL and T1 within 2 %.

The rig's default plant (``machine``) is not the fit's model: the numeric beam with shear,
the velocity-corrected tension and the web mass, lagging heads with drawn lags, a real
drive, and a truth drawn from the profile's tolerances with the seed (``rig.truth``). The
sweeps run on the in-process rig in lockstep (:mod:`firmware_sim.inproc`), with sensor
noise, for three seeds; the thesis' idealised model fitted to the same points misses.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from firmware_sim.inproc import open_inproc_rig
from firmware_sim.plant import IDEAL_FIDELITIES
from guidectl.rig import load_profile
from hil import SweepResult, fit_sweep, sweep
from hil.experiments import DEFAULT_PROFILES
from hil.fit import IDEAL_FIDELITIES as FIT_IDEAL
from hil.plans import SweepSettings

# a sweep takes 30-160 s on a loaded 2-core machine
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]

SEEDS = (1, 2, 3)
FIXED_ROLLER = SweepSettings(level=5e-3, max_amplitude=20e-3, rate_fraction=1.0)
"""The fixed roller says little about KL (|d ln H / d ln KL| < 0.45 up to omega T1 = 8):
the excitation is raised to the rate and band caps so that noise stays well below 2 %."""


def _sweep(experiment: str, seed: int, out: Path, settings: SweepSettings | None) -> SweepResult:
    name = DEFAULT_PROFILES[experiment]
    with open_inproc_rig(load_profile(name), seed=seed, disturbances=False) as rig:
        info: dict[str, Any] = {"virtual": True, "name": name, "noise": True}
        info.update(rig.info["truth"])
        return sweep(
            experiment,
            out,
            rig=name,
            link=rig.link,
            rig_info=info,
            clock="lockstep",
            plot=False,
            settings=settings,
        )


def _as_ideal(res: SweepResult) -> SweepResult:
    """The same points, said to come from the thesis' idealised (second-order) rig."""
    return SweepResult(
        header={**res.header, "rig": {**res.header["rig"], "fidelity": "second"}},
        points=res.points,
    )


@pytest.mark.parametrize(
    ("experiment", "settings"),
    [("steering-guide", None), ("fixed-roller", FIXED_ROLLER)],
)
@pytest.mark.parametrize("seed", SEEDS)
def test_fit_recovers_the_drawn_kl_and_t1_of_a_mismatched_rig(
    experiment: str, settings: SweepSettings | None, seed: int, tmp_path: Path
) -> None:
    res = _sweep(experiment, seed, tmp_path, settings)
    truth = res.header["rig"]
    assert truth["fidelity"] == "machine" and truth["nominal"] is False
    # the drawn web is not the profile's nominal one, which the design assumes
    assert abs(truth["KL"] / res.header["profile"]["KL"] - 1) > 0.02
    fit = fit_sweep(res)
    assert fit.success
    names = ("KL", "T1", "L_over_L1") if experiment == "steering-guide" else ("KL", "T1")
    for name in names:
        p = fit.parameters[name]
        assert p.truth == pytest.approx(truth[{"T1": "T1_s"}.get(name, name)])
        assert p.rel_error is not None and abs(p.rel_error) < 0.02, (name, p.rel_error)
    # the thesis' massless, shear-free model with its skew misses the same points
    ideal = fit_sweep(_as_ideal(res))
    worst = max(abs(ideal.parameters[n].rel_error or 0.0) for n in ("KL", "T1"))
    assert worst > 0.02, ideal.parameters


def test_the_fit_knows_the_rigs_idealised_fidelities() -> None:
    # the fit takes a sweep of these for the thesis' idealised web, any other for the real one
    assert FIT_IDEAL == IDEAL_FIDELITIES
