"""``hil fit`` on a stored sweep it cannot fit: one line naming the point and the key, never a
traceback, and never a "converged" fit on points that cannot determine the parameters."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from hil.cli import main
from hil.sweep_results import ResultWriter

BASE: dict[str, Any] = dict(
    wT1=1.0, freq_hz=0.5, omega_rad_s=math.pi, mag=1.2, phase_deg=-30.0,
    theory_mag=1.19, theory_phase_deg=-30.2, err_db=0.07, err_deg=0.2, mag_err_db=0.01,
    phase_err_deg=0.05, coherence=0.9999, thd=0.001, thd_in=0.0005, amplitude_m=2e-3,
    input_amp_m=2e-3, output_amp_m=2.4e-3, cycles=3, samples=6000, settle_s=12.0,
    settled=True, attempts=1, speed_m_s=7.62, tension_N=133.0, T1_s=0.21, t_start_s=0.05,
)  # fmt: skip


def _sweep(d: Path, change: Callable[[dict[str, Any], int], None]) -> Path:
    w = ResultWriter(d)
    w.start({"experiment": "fixed-roller", "plan": {"a": 1}})
    for i in range(4):
        rec = dict(BASE, index=i, wT1=0.5 * (i + 1), omega_rad_s=math.pi * (i + 1))
        change(rec, i)
        w.point(rec)
    w.stop("complete")
    return d


CASES: dict[str, tuple[Callable[[dict[str, Any], int], None], str]] = {
    "negative frequency": (
        lambda r, i: r.update(wT1=-0.5 * (i + 1), freq_hz=-1.0, omega_rad_s=-1.0),
        "wT1 must be positive",
    ),
    "string magnitude": (lambda r, i: r.update(mag="big"), "mag must be a number"),
    "negative magnitude": (lambda r, i: r.update(mag=-1.0), "mag must be positive"),
    "four identical points": (
        lambda r, i: r.update(wT1=1.0, omega_rad_s=math.pi, freq_hz=0.5),
        "1 distinct frequencies",
    ),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_sweep_that_cannot_be_fitted_is_one_line(
    tmp_path: Path, case: str, capsys: pytest.CaptureFixture[str]
) -> None:
    change, message = CASES[case]
    out = _sweep(tmp_path / "s", change)
    assert main(["fit", str(out)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err


def test_a_sweep_without_a_header_or_not_utf8(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = _sweep(tmp_path / "s", lambda r, i: None)
    doc = json.loads((out / "sweep.json").read_text())
    (out / "sweep.json").write_text(json.dumps({k: v for k, v in doc.items() if k != "header"}))
    assert main(["fit", str(out)]) != 0
    assert "no header" in capsys.readouterr().err
    (out / "sweep.json").write_text(json.dumps(doc), encoding="utf-16")
    assert main(["fit", str(out)]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not UTF-8" in err[0]
