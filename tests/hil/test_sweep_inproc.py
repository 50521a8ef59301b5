"""hil sweep on the in-process rig (the default in lockstep): codec-free and codec paths
give the same points, and the header says which rig ran."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.experiments import sweep
from hil.plans import SweepSettings

SETTINGS = SweepSettings(cycles=2, min_time=0.2, settle_cycles=1, settle_T1=2)


def _points(out: Path, **kw: object) -> tuple[list[dict[str, object]], dict[str, object]]:
    res = sweep("fixed-roller", out, points=[0.5, 2.0], settings=SETTINGS, plot=False, seed=4, **kw)
    return res.points, res.header


def test_sweep_defaults_to_the_codec_free_in_process_rig(tmp_path: Path) -> None:
    got, header = _points(tmp_path / "a")
    assert header["rig"]["link"] == "inproc" and header["rig"]["virtual"]  # type: ignore[index]
    assert header["rig"]["KL"] > 0  # type: ignore[index]  # the rig's true values
    ref, ref_header = _points(tmp_path / "b", virtual_link="inproc-codec")
    assert ref_header["rig"]["link"] == "inproc-codec"  # type: ignore[index]
    assert len(got) == len(ref) == 2
    assert sum(isinstance(v, float) and v != 0 for v in got[0].values()) >= 3  # measured

    def measured(points: list[dict[str, object]]) -> list[dict[str, object]]:
        skip = {"wall_s", "created", "t_wall"}
        return [{k: v for k, v in p.items() if k not in skip} for p in points]

    assert measured(got) == measured(ref)  # bit for bit: the same values reach the runner


def test_the_rigs_own_stepper_gives_the_simcontrol_points(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The default sweep steps the in-process rig directly (its ``InprocStepper``); the
    same rig reached as a caller's link is stepped by ``SimControl advance`` over it. Both
    give the same points to the last bit."""
    from firmware_sim.inproc import InprocStepper, open_inproc_rig
    from guidectl.loop.clock import LockstepStepper
    from guidectl.rig import load_profile
    from hil import runner as runner_module

    used: list[type] = []
    original = runner_module.Runner.__init__

    def spy(self: runner_module.Runner, *args: object, **kwargs: object) -> None:
        original(self, *args, **kwargs)  # type: ignore[arg-type]
        used.append(type(self._stepper))

    monkeypatch.setattr(runner_module.Runner, "__init__", spy)  # records, changes nothing
    direct, _ = _points(tmp_path / "a")
    with open_inproc_rig(
        load_profile("shelton1968"), seed=4, fidelity="second", noise=True, disturbances=False
    ) as ip:
        over, _ = _points(tmp_path / "b", link=ip.link, clock="lockstep")
    assert used == [InprocStepper, LockstepStepper]

    def measured(points: list[dict[str, object]]) -> list[dict[str, object]]:
        skip = {"wall_s", "created", "t_wall"}
        return [{k: v for k, v in p.items() if k not in skip} for p in points]

    assert len(direct) == 2 and measured(direct) == measured(over)
