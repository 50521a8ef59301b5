"""The hil domain's types: experiment and lock kinds, the sweep point schema, typed
bench events and checks (no rig needed)."""

from __future__ import annotations

import csv
import dataclasses
import fnmatch
import json
import math
from pathlib import Path

import pytest

from guidectl.errors import ConfigError, ExperimentError
from guidectl.protocol.messages import FaultCode
from hil.kinds import Experiment, Lock
from hil.plans import SweepSettings
from hil.scenario import (
    CHECK_TYPES,
    EVENT_TYPES,
    EventWithin,
    FaultEvent,
    MaxAbsError,
    SpeedRampEvent,
    load_scenario,
)
from hil.sweep_results import CSV_NAME, POINT_COLUMNS, ResultWriter, SweepPoint, SweepResult


def _point(**kw: object) -> SweepPoint:
    base: dict[str, object] = dict(
        index=0, wT1=1.0, freq_hz=0.5, omega_rad_s=math.pi, mag=1.2, phase_deg=-30.0,
        theory_mag=1.19, theory_phase_deg=-30.2, err_db=0.07, err_deg=0.2, mag_err_db=0.01,
        phase_err_deg=0.05, coherence=0.9999, thd=0.001, thd_in=0.0005, amplitude_m=2e-3,
        input_amp_m=2e-3, output_amp_m=2.4e-3, cycles=3, samples=6000, settle_s=12.0,
        settled=True, attempts=1, speed_m_s=7.62, tension_N=133.0, T1_s=0.21, t_start_s=0.05,
    )  # fmt: skip
    base.update(kw)
    return SweepPoint(**base)  # type: ignore[arg-type]


def test_kinds_parse_and_compare_as_their_strings() -> None:
    assert Experiment.parse("steering-guide") is Experiment.STEERING_GUIDE
    assert Experiment.FIXED_ROLLER == "fixed-roller" and json.dumps(Lock.RIG) == '"rig"'
    assert not Experiment.CLOSED_LOOP.is_web and Experiment.FIXED_ROLLER.is_web
    with pytest.raises(ConfigError, match="fixed-roller, steering-guide, closed-loop"):
        Experiment.parse("open-loop")
    with pytest.raises(ConfigError, match="lock must be 'host' or 'rig'"):
        SweepSettings(lock="guest")  # type: ignore[arg-type]
    # a stored sweep's settings (plain strings) come back as the enum
    assert SweepSettings(**json.loads(json.dumps(SweepSettings().to_dict()))).lock is Lock.HOST


def test_points_csv_carries_every_value_of_a_point_under_its_name(tmp_path: Path) -> None:
    """A point with every optional field set, written by the ResultWriter and read back by
    the csv module: each field's value is in the column of its name (a writer that dropped,
    renamed or shifted a column fails), and the numpydoc of SweepPoint documents each one."""
    optional = {
        f.name: (f"x{i}" if f.name == "exciter" else 1000.0 + i)
        for i, f in enumerate(dataclasses.fields(SweepPoint))
        if f.default is None
    }
    p = _point(**optional, index=7)
    w = ResultWriter(tmp_path)
    w.start({"experiment": "fixed-roller", "plan": {"a": 1}})
    w.point(p.to_record())
    w.stop("complete")
    lines = [ln for ln in (tmp_path / CSV_NAME).read_text().splitlines() if ln[:1] != "#"]
    (row,) = list(csv.DictReader(lines))
    for f in dataclasses.fields(SweepPoint):
        want = getattr(p, f.name)
        got = row.pop(f.name)
        if isinstance(want, bool | str):
            assert got == str(want), f.name
        elif isinstance(want, int | float):
            assert float(got) == pytest.approx(want), f.name
        else:  # notes: a list, empty here
            assert got in ("", "[]"), (f.name, got)
    assert not row, f"columns that are no field: {sorted(row)}"
    # every key the two sweeps write (before this schema, ~20 were missing from the CSV)
    for key in ("noise_in_m", "lost_samples", "halves_differ", "KL", "exciter", "u_per_r",
                "C_mag", "theory_P_phase_deg", "S_err_db", "linearity_amplitude_m"):  # fmt: skip
        assert key in POINT_COLUMNS
    # the numpydoc's attribute lines (4 spaces in; a group may be a pattern, ``S_*``)
    doc = (SweepPoint.__doc__ or "").split("Attributes\n    ----------\n")[1].splitlines()
    patterns = {
        name.strip()
        for line in doc
        if line.startswith("    ") and not line.startswith("     ") and line.strip()
        for name in line.split(" : ")[0].split(",")
    }
    names = [f.name for f in dataclasses.fields(SweepPoint)]
    assert [n for n in names if not any(fnmatch.fnmatchcase(n, p) for p in patterns)] == []
    assert [p for p in patterns if not any(fnmatch.fnmatchcase(n, p) for n in names)] == []


def test_record_round_trip_and_missing_fields() -> None:
    p = _point(rel_mag=0.4, rel_phase_deg=12.0, notes=["re-levelled"])
    rec = p.to_record()
    assert "S_mag" not in rec and rec["rel_mag"] == 0.4  # only what applies
    assert SweepPoint.from_record(json.loads(json.dumps(rec))) == p
    # a non-finite value is stored as null and reads back as nan
    nan_rec = _point(coherence=math.nan).to_record()
    assert nan_rec["coherence"] is None  # kept, as null
    back = SweepPoint.from_record({**rec, "coherence": None})
    assert math.isnan(back.coherence)
    with pytest.raises(ExperimentError, match="lacks mag"):
        SweepPoint.from_record({k: v for k, v in rec.items() if k != "mag"})


def test_points_csv_has_every_column_and_resume_reads_old_records(tmp_path: Path) -> None:
    """A record written before SweepPoint (fewer keys) still resumes; the CSV is rewritten
    with every column."""
    old = _point().to_record()  # the keys every record has always had, no optional ones
    assert not {"wT1_requested", "hz_requested", "KL", "exciter", "u_per_r"} & set(old)
    w = ResultWriter(tmp_path)
    w.start({"experiment": "fixed-roller", "plan": {"a": 1}})
    w.point(old)
    w.stop("interrupted")
    w2 = ResultWriter(tmp_path, resume=True)
    w2.start({"experiment": "fixed-roller", "plan": {"a": 1}})
    w2.point(_point(index=1, KL=9.6, exciter="fixed Hz").to_record())
    w2.stop("complete")
    lines = [ln for ln in (tmp_path / CSV_NAME).read_text().splitlines() if ln[:1] != "#"]
    rows = list(csv.DictReader(lines))
    assert tuple(rows[0]) == POINT_COLUMNS
    assert [r["index"] for r in rows] == ["0", "1"] and rows[1]["KL"] == "9.6"
    res = SweepResult.load(tmp_path)
    assert [p["index"] for p in res.points] == [0, 1]
    typed = res.sweep_points()
    assert typed[1].KL == 9.6 and typed[0].KL is None and typed[0].wT1_requested is None


SCENARIO = """
name = "typed"
duration = "2 s"

[[events]]
at = "0.5 s"
action = "fault"
fault = "sensor_silence"
channel = 3
duration = "300 ms"

[[events]]
at = "0.2 s"
action = "speed_ramp"
value = "1000 ft/min"
ramp = "0.5 s"

[[expect]]
check = "event_within"
event = "web_lost"
after = "0.5 s"
within = "25 ms"

[[expect]]
check = "max_abs_error"
limit = "1 mm"
from = "1 s"
"""


def test_scenario_tables_become_typed_events_and_checks(tmp_path: Path) -> None:
    path = tmp_path / "typed.toml"
    path.write_text(SCENARIO)
    sc = load_scenario(path)
    ramp, fault = sc.events  # in time order
    assert isinstance(ramp, SpeedRampEvent) and ramp.ramp == pytest.approx(0.5)
    assert ramp.value == pytest.approx(1000 * 0.3048 / 60)
    assert isinstance(fault, FaultEvent) and fault.fault is FaultCode.SENSOR_SILENCE
    assert (fault.channel, fault.duration) == (3, pytest.approx(0.3))
    within, peak = sc.expect
    assert isinstance(within, EventWithin) and within.event == "web_lost"
    assert isinstance(peak, MaxAbsError) and (peak.start, peak.to) == (1.0, 2.0)
    # the report states each check as the file did ("from", not the field's name)
    assert peak.spec() == {"check": "max_abs_error", "limit": 1e-3, "from": 1.0, "to": 2.0}
    assert set(EVENT_TYPES) == {
        "fault", "clear_faults", "guide_point", "upstream", "speed", "speed_ramp", "tension",
        "mode",
    }  # fmt: skip
    assert len(CHECK_TYPES) == 7


def test_bad_enum_values_in_a_scenario_name_the_key(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(SCENARIO.replace('fault = "sensor_silence"', 'fault = "gremlins"'))
    with pytest.raises(ConfigError, match=r"events\[0\]\.fault: unknown fault 'gremlins'"):
        load_scenario(path)
    path.write_text(SCENARIO + '\n[loop]\nstale_action = "drop"\n')
    with pytest.raises(ConfigError, match="stale_action must be hold or centre"):
        load_scenario(path)
