"""``hil`` end to end: it starts the virtual rig itself; a killed sweep keeps its points and
``--resume`` continues it; ``hil fit``; ``hil bench`` is not there yet."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil import SweepResult, sweep
from hil.cli import main
from hil.sweep_results import POINT_COLUMNS


class Interrupt:
    """A progress callback that presses Ctrl-C once the first point is saved."""

    def __call__(self, done: float, total: float, label: str) -> None:
        if done >= 1:
            raise KeyboardInterrupt


@pytest.mark.integration
def test_killed_sweep_keeps_its_points_and_resumes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sg"
    with pytest.raises(KeyboardInterrupt):
        sweep("steering-guide", out, points=(8.0, 4.0), progress=Interrupt(), plot=False)
    first = SweepResult.load(out)
    assert first.status == "interrupted" and len(first) == 1
    csv_rows = [ln for ln in (out / "points.csv").read_text().splitlines() if ln[:1].isdigit()]
    assert len(csv_rows) == 1

    rc = main(
        [
            "sweep",
            "--experiment",
            "steering-guide",
            "--out",
            str(out),
            "--resume",
            "--json",
            "--no-progress",
        ]
    )
    assert rc == 0
    doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert doc["out"] == str(out) and doc["status"] == "complete"
    assert [round(p["wT1"]) for p in doc["points"]] == [8, 4]
    keys = {
        "wT1",
        "freq_hz",
        "mag",
        "phase_deg",
        "theory_mag",
        "theory_phase_deg",
        "thd",
        "coherence",
    }
    assert all(keys <= set(p) for p in doc["points"])
    stored = SweepResult.load(out).points
    assert all(set(p) <= set(POINT_COLUMNS) for p in stored)  # points.csv leaves none out
    assert all("rel_mag" in p and "KL" in p for p in stored)  # the steering guide's own
    rig = doc["rig"]
    assert rig["virtual"] and rig["name"] == "shelton1968-oversteer"  # the §4.7 default
    assert rig["KL"] == pytest.approx(9.6, abs=0.01)
    assert {"T1_s", "L_over_L1", "speed_m_s", "tension_N"} <= set(rig)
    done = SweepResult.load(out)
    assert done.points[0] == first.points[0]  # the finished point was kept, not re-measured
    assert all(abs(p["err_db"]) < 0.5 and abs(p["err_deg"]) < 5 for p in done.points)
    assert (out / "bode.png").stat().st_size > 10_000
    history = json.loads((out / "sweep.json").read_text())["history"]
    assert [h["status"] for h in history] == ["interrupted", "complete"]

    assert main(["fit", str(out), "--json"]) == 0
    fit = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(fit["parameters"]) == {"KL", "T1", "L_over_L1"}
    assert main(["fit", str(out)]) == 0
    assert "implied speed_m_s" in capsys.readouterr().out

    # the same directory again without --resume: refused before any rig is started
    rc = main(["sweep", "--experiment", "steering-guide", "--out", str(out), "--no-progress"])
    assert rc == 2 and "already holds a sweep" in capsys.readouterr().err


def test_usage_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(
            [
                "sweep",
                "--experiment",
                "fixed-roller",
                "--out",
                str(tmp_path),
                "--points",
                "1",
                "--freqs",
                "2",
            ]
        )
    assert exc.value.code == 2
    assert (
        main(["sweep", "--experiment", "fixed-roller", "--out", str(tmp_path), "--channel", "can0"])
        == 2
    )
    assert "give --link" in capsys.readouterr().err
    assert (
        main(["sweep", "--experiment", "fixed-roller", "--out", str(tmp_path), "--cycles", "0"])
        == 2
    )
    assert "cycles" in capsys.readouterr().err
    assert main(["fit", str(tmp_path / "missing")]) == 2  # a usage error (issue 15)


def test_bench_refuses_a_missing_scenario(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "no-such-scenario.toml"]) == 2
    assert "no scenario file" in capsys.readouterr().err


def test_progress_bar_lines() -> None:
    import io

    from hil.progress import ProgressBar

    buf = io.StringIO()
    bar = ProgressBar(buf)
    for done, label in ((0, "wT1=1"), (0.4, "wT1=1"), (0, "wT1=1"), (1, "wT1=2"), (2, "done")):
        bar(done, 2, label)
    bar.close()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 3  # a log file gets one line per unit, none for the fractions
    assert lines[0].startswith("[") and "0.0/2" in lines[0] and "wT1=1" in lines[0]
    assert "#" * 30 in lines[-1] and "done" in lines[-1]
