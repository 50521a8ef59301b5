"""Bench scenarios: the shipped library passes on the virtual rig; bad files name the key."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from guidectl.errors import ConfigError
from hil.bench import load_scenario, run_bench, shipped_scenarios
from hil.cli import main

pytestmark = [pytest.mark.integration, pytest.mark.timeout(600)]

REQUIRED = {
    "sensor-silence",
    "sensor-stuck",
    "slider-stall",
    "actuator-saturation",
    "link-drop",
    "rig-restart",
    "corrupt-frames",
    "splice",
    "speed-ramp",
    "tension-change",
    "guide-point-step",
    "upstream-step",
    "upstream-sine",
    "camber-drift",
    "sensor-noise",
}


def test_library_covers_every_fault_and_disturbance() -> None:
    names = {load_scenario(p).name for p in shipped_scenarios()}
    assert names >= REQUIRED


def test_shipped_library_passes(tmp_path: Path) -> None:
    results = run_bench(shipped_scenarios(), tmp_path)
    failed = {
        r.name: [c.detail for c in r.checks if not c.passed] or r.error
        for r in results
        if not r.passed
    }
    assert not failed, failed
    report = json.loads((tmp_path / "report.json").read_text())
    assert len(report["scenarios"]) == len(results)
    for r in results:
        assert r.trace and Path(r.trace).stat().st_size > 10_000


def test_cli_json_and_exit_code(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scen = Path(__file__).parents[2] / "hil/scenarios/guide-point-step.toml"
    bad = tmp_path / "impossible.toml"
    bad.write_text(scen.read_text().replace('tolerance = "0.12 mm"', 'tolerance = "0.1 um"'))
    assert main(["bench", str(scen), "--out", str(tmp_path / "a"), "--json"]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["scenarios"][0]["name"] == "guide-point-step" and line["scenarios"][0]["passed"]
    assert main(["bench", str(bad), "--out", str(tmp_path / "b"), "--json"]) == 1


@pytest.mark.parametrize(
    ("old", "new", "key"),
    [
        ('action = "guide_point"', 'action = "teleport"', "action"),
        ('duration = "2 s"', 'duration = "2"', "duration"),
        ('check = "settles"', 'check = "vibes"', "check"),
        ('value = "1 mm"', 'value = "1 parsec"', "value"),
    ],
)
def test_bad_scenarios_name_the_key(tmp_path: Path, old: str, new: str, key: str) -> None:
    text = (Path(__file__).parents[2] / "hil/scenarios/guide-point-step.toml").read_text()
    assert old in text
    f = tmp_path / "s.toml"
    f.write_text(text.replace(old, new))
    with pytest.raises(ConfigError, match=key):
        load_scenario(f)
    assert main(["bench", str(f), "--out", str(tmp_path)]) == 2


@pytest.mark.parametrize("channel", ["7", '"three"', "-1"])
def test_bad_fault_channel_names_the_key(tmp_path: Path, channel: str) -> None:
    text = (Path(__file__).parents[2] / "hil/scenarios/sensor-stuck.toml").read_text()
    assert "channel = 3" in text
    f = tmp_path / "s.toml"
    f.write_text(text.replace("channel = 3", f"channel = {channel}"))
    with pytest.raises(ConfigError, match=r"events\[\d+\]\.channel"):
        load_scenario(f)


def _same_record(a: object, b: object) -> bool:
    import dataclasses

    import numpy as np

    for f in dataclasses.fields(a):  # type: ignore[arg-type]
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            if not np.array_equal(x, y, equal_nan=True):
                return False
        elif x != y:
            return False
    return True


def test_parallel_bench_equals_serial(tmp_path: Path) -> None:
    """Scenarios on two forked processes give the serial run's results to the last bit
    (records, checks, report), in the order given, whichever finishes first."""
    lib = {p.stem: p for p in shipped_scenarios()}
    # link-drop: the rig's wall-time silence; tension-change: a SimWeb change mid-run
    names = ["guide-point-step", "link-drop", "tension-change", "upstream-step"]
    files = [lib[n] for n in names]
    serial = run_bench(files, tmp_path / "serial", jobs=1)
    seen: list[str] = []
    parallel = run_bench(
        files, tmp_path / "parallel", jobs=2, on_result=lambda r: seen.append(r.name)
    )
    assert [r.name for r in parallel] == names and sorted(seen) == sorted(names)
    for s, p in zip(serial, parallel, strict=True):
        assert s.record is not None and p.record is not None
        assert _same_record(s.record, p.record), s.name
        assert [c.to_dict() for c in s.checks] == [c.to_dict() for c in p.checks]
        assert (s.passed, s.error, s.link_rejected) == (p.passed, p.error, p.link_rejected)
        assert p.trace == str((tmp_path / "parallel" / f"{p.name}.png").resolve())
        assert Path(p.trace).stat().st_size > 10_000
    reports = [
        json.loads((tmp_path / d / "report.json").read_text()) for d in ("serial", "parallel")
    ]
    strip = [
        [{k: v for k, v in e.items() if k != "trace"} for e in r["scenarios"]] for r in reports
    ]
    assert strip[0] == strip[1] and [s["name"] for s in reports[1]["scenarios"]] == names


def test_bad_jobs_refused(tmp_path: Path) -> None:
    scen = Path(__file__).parents[2] / "hil/scenarios/guide-point-step.toml"
    with pytest.raises(ConfigError, match="jobs"):
        run_bench([scen], tmp_path, jobs=0)
    assert main(["bench", str(scen), "--out", str(tmp_path), "--jobs", "0"]) == 2
