"""Bad input gets one clear error: CLI options, rig profiles, scenario files."""

from __future__ import annotations

import argparse
import errno
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from guidectl.cli.common import finite_float, port_number, run_main, seed_value
from guidectl.errors import ConfigError, RigProfileError
from guidectl.rig import load_profile
from hil.bench import evaluate, load_scenario, output_path
from hil.experiments import _frequencies
from hil.plans import SweepSettings
from hil.runner import LoopRecord
from hil.scenario import LOOP_EVENTS, FaultEvent

ROOT = Path(__file__).resolve().parents[2]

GOOD = """\
name = "probe"
duration = "2 s"
[rig]
noise = false
[[events]]
at = "0.5 s"
action = "fault"
fault = "sensor_silence"
channel = 1
duration = "100 ms"
[[expect]]
check = "no_event"
event = "web_lost"
"""


def _write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


# -- argparse types -------------------------------------------------------------------------


@pytest.mark.parametrize("text", ["nan", "inf", "-inf", "1e12", "-3", "x"])
def test_finite_float_refuses(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError):
        finite_float(0, 10)(text)


def test_finite_float_range_and_reason() -> None:
    f = finite_float(0, 1, lo_open=True, why="a fraction")
    assert f("0.5") == 0.5
    assert f("1") == 1.0
    with pytest.raises(argparse.ArgumentTypeError, match=r"outside \(0, 1\]: a fraction"):
        f("0")


@pytest.mark.parametrize("text", ["-1", "65536", "70000", "1.5", "http"])
def test_port_refused(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError):
        port_number(text)


@pytest.mark.parametrize("text", ["-1", str(2**32), "0x10"])
def test_seed_refused(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError):
        seed_value(text)
    assert seed_value("0") == 0 and seed_value(str(2**32 - 1)) == 2**32 - 1


def test_run_main_disk_full_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--debug", action="store_true")

    def dispatch(_args: argparse.Namespace) -> int:
        raise OSError(errno.ENOSPC, "No space left on device")

    assert run_main(parser, [], dispatch) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: No space left on device") and err.count("\n") == 1
    with pytest.raises(OSError):
        run_main(parser, ["--debug"], dispatch)


def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


@pytest.mark.parametrize(
    "args",
    [
        ("firmware_sim", "--port", "-1"),
        ("firmware_sim", "--port", "70000"),
        ("firmware_sim", "--seed", "-1"),
        ("firmware_sim", "--dt", "nan"),
        ("hil.cli", "sweep", "--experiment", "fixed-roller", "--out", "x", "--seed", "-1"),
    ],
)
@pytest.mark.integration
def test_cli_refuses_without_traceback(args: tuple[str, ...]) -> None:
    r = _cli(*args)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and "error:" in r.stderr


# -- rig profiles -----------------------------------------------------------------------------


@pytest.mark.integration
def test_profile_not_utf8(tmp_path: Path) -> None:
    p = tmp_path / "latin1.toml"
    p.write_bytes("[rig]\nname = \"M\xfcller\"\n".encode("latin-1"))
    with pytest.raises(RigProfileError, match=r"not UTF-8 text \(byte 0xfc"):
        load_profile(p)
    r = _cli("guidectl.cli.main", "design", "--rig", str(p))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("error:")


# -- scenario files ---------------------------------------------------------------------------


def test_good_scenario_loads(tmp_path: Path) -> None:
    sc = load_scenario(_write(tmp_path, GOOD))
    fault = sc.events[0]
    assert sc.noise is False and isinstance(fault, FaultEvent) and fault.channel == 1


def test_scenario_not_utf8(tmp_path: Path) -> None:
    p = tmp_path / "s.toml"
    p.write_bytes(GOOD.replace("probe", "pr\xf6be").encode("latin-1"))
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_scenario(p)


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        ("[rig]\n", "[rig]\nnoize = true\n", r"rig: unknown key 'noize'; did you mean 'noise'"),
        ('duration = "100 ms"', 'durration = "100 ms"', r"unknown key 'durration'; did you mean"),
        ('event = "web_lost"', 'event = "web_lost"\nwithin = "1 s"', r"unknown key 'within'"),
        ("noise = false", 'noise = "false"', r"must be a TOML boolean"),
        ('event = "web_lost"', 'event = "web_lots"', r"did you mean 'web_lost'"),
        ('event = "web_lost"', 'event = "web_lost"\nafter = "5 s"', r"not before the end"),
        ('at = "0.5 s"', 'at = "9 s"', r"not before the end"),
        ('name = "probe"', 'name = "../escape"', r"letters, digits"),
        ('name = "probe"', 'name = "/tmp/abs"', r"letters, digits"),
        ("[rig]\n", '[rig]\nfidelity = "third"\n', r"fidelity must be one of"),
        ('duration = "100 ms"', 'duration = "100 h"', r"unknown time unit"),
    ],
)
def test_scenario_refusals(tmp_path: Path, old: str, new: str, match: str) -> None:
    assert old in GOOD
    with pytest.raises(ConfigError, match=match):
        load_scenario(_write(tmp_path, GOOD.replace(old, new, 1)))


def test_scenario_tension_bounded(tmp_path: Path) -> None:
    text = GOOD + '[[events]]\nat = "1 s"\naction = "tension"\nvalue = "1e12 lbf"\n'
    with pytest.raises(ConfigError, match=r"tension beyond 100 kN"):
        load_scenario(_write(tmp_path, text))


def test_scenario_loop_sensor_timeout_is_accepted(tmp_path: Path) -> None:
    text = GOOD.replace("[rig]", '[loop]\nsensor_timeout = "50 ms"\n[rig]')
    sc = load_scenario(_write(tmp_path, text))
    assert sc.loop == {"sensor_timeout": pytest.approx(0.05)}
    from guidectl.loop.engine import LoopConfig

    # what run_scenario does: the scenario overrides the profile's default
    cfg = LoopConfig(**{"sensor_timeout": 0.02, **sc.loop})
    assert cfg.sensor_timeout == pytest.approx(0.05)


def test_loop_events_list_matches_the_loop() -> None:
    names: set[str] = set()
    pattern = re.compile(
        r'(?:\.event|\.emit)\(\s*("[a-z_]+"(?:\s+if\s+[\w.]+\s+else\s+"[a-z_]+")?)'
    )
    for f in (ROOT / "guidectl" / "loop").glob("*.py"):
        for m in pattern.finditer(f.read_text(encoding="utf-8")):
            names.update(re.findall(r'"([a-z_]+)"', m.group(1)))
    assert names and names == set(LOOP_EVENTS)


def test_output_path_confined(tmp_path: Path) -> None:
    assert output_path(tmp_path, "ok-name", ".png") == (tmp_path / "ok-name.png").resolve()
    for bad in ("../x", "/etc/passwd", "a/b", "..", ""):
        with pytest.raises(ConfigError):
            output_path(tmp_path, bad, ".png")


# -- every check kind can fail ----------------------------------------------------------------


def _record(
    n: int = 2000,
    rate: float = 1000.0,
    err: float = 0.0,
    events: list | None = None,
    limits: tuple[float, float] = (-1.0, 1.0),
) -> LoopRecord:
    t = np.arange(n) / rate
    e = np.full(n, err)
    z = np.zeros(n)
    return LoopRecord(t, z, e, z, z, np.ones(n), z, [""] * n, list(events or []), limits)


def _checks(tmp_path: Path, expect: str, duration: str = "2 s") -> object:
    text = f'name = "c"\nduration = "{duration}"\n' + expect
    return load_scenario(_write(tmp_path, text))


@pytest.mark.parametrize(
    ("expect", "record_kw", "events", "rejected", "limits"),
    [
        ('[[expect]]\ncheck = "event_within"\nevent = "web_lost"\nafter = "0.5 s"\n'
         'within = "25 ms"\n', {}, [{"t": 0.6, "name": "web_lost"}], 0, (-1.0, 1.0)),
        ('[[expect]]\ncheck = "event_within"\nevent = "web_lost"\nafter = "0.5 s"\n'
         'within = "25 ms"\n', {}, [], 0, (-1.0, 1.0)),
        ('[[expect]]\ncheck = "no_event"\nevent = "web_lost"\n', {},
         [{"t": 1.0, "name": "web_lost"}], 0, (-1.0, 1.0)),
        ('[[expect]]\ncheck = "max_abs_error"\nlimit = "0.1 mm"\n', {"err": 2e-4}, [], 0,
         (-1.0, 1.0)),
        ('[[expect]]\ncheck = "settles"\nafter = "0.5 s"\nwithin = "0.5 s"\n'
         'tolerance = "0.1 mm"\n', {"err": 2e-4}, [], 0, (-1.0, 1.0)),
        ('[[expect]]\ncheck = "no_lost_log_records"\n', {"n": 1500}, [], 0, (-1.0, 1.0)),
        ('[[expect]]\ncheck = "rejected_frames"\nmin = 3\n', {}, [], 2, (-1.0, 1.0)),
        ('[[expect]]\ncheck = "within_limits"\n', {}, [], 0, (0.5, 1.0)),
    ],
)
def test_each_check_kind_fails_where_it_should(
    tmp_path: Path,
    expect: str,
    record_kw: dict,
    events: list,
    rejected: int,
    limits: tuple[float, float],
) -> None:
    sc = _checks(tmp_path, expect)
    rec = _record(**record_kw, events=events, limits=limits)
    (res,) = evaluate(sc, rec, 1000.0, rejected)  # type: ignore[arg-type]
    assert res.passed is False, res.detail
    # and the same check passes on a clean trace (the awaited event on time)
    clean = [{"t": 0.51, "name": "web_lost"}] if "event_within" in expect else []
    (ok,) = evaluate(sc, _record(events=clean), 1000.0, 10)  # type: ignore[arg-type]
    assert ok.passed is True, ok.detail


# -- sweep settings ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kw", [{"cycles": 10**9}, {"min_time": 1e9}, {"settle_T1": 1e9}, {"min_time": math.nan}]
)
def test_sweep_settings_bounded(kw: dict) -> None:
    with pytest.raises(ConfigError):
        SweepSettings(**kw)


def test_sweep_frequencies_bounded() -> None:
    with pytest.raises(ConfigError, match="below 0.01"):
        _frequencies([1e-9], None)
    with pytest.raises(ConfigError, match="at most 100"):
        _frequencies([1.0] * 101, None)


@pytest.mark.integration
def test_a_failed_run_leaves_no_virtual_rig_log_behind() -> None:
    """A ``with VirtualRig`` block that fails logs the rig's last lines and removes its
    stderr file from the temp directory (it used to stay, one per failed run)."""
    from guidectl.rig.virtual import VirtualRig

    rig = VirtualRig("socketcand", clock="lockstep", extra_args=["--no-noise"])
    with pytest.raises(RuntimeError, match="the run failed"), rig:
        path = rig.stderr_path
        assert path.exists()
        raise RuntimeError("the run failed")
    assert not path.exists()


@pytest.mark.timeout(120)
def _logged_rows(log_dir: Path) -> int:
    """Data rows (not comments, not the column line) in the run's cycle log so far."""
    logs = list(log_dir.glob("run-*/cycles.csv"))
    if not logs:
        return 0
    lines = logs[0].read_text().splitlines()
    return max(0, sum(1 for line in lines if line and not line.startswith("#")) - 1)


@pytest.mark.integration
def test_lockstep_without_duration_runs_until_interrupted(tmp_path: Path) -> None:
    """``guidectl run --lockstep`` with no ``--duration`` runs until Ctrl-C, as the README
    says (it used to die at once with an OverflowError), then stops cleanly."""
    import json
    import signal
    import subprocess
    import sys
    import time

    proc = subprocess.Popen(
        [sys.executable, "-m", "guidectl.cli.main", "run", "--lockstep", "--json",
         "--can-log", "none", "--log-dir", str(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    try:
        # Ctrl-C only once the loop is guiding: rows in the cycle log (the file itself is
        # created before the loop starts, and a Ctrl-C during start-up is "interrupted", 130)
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and _logged_rows(tmp_path) < 50:
            time.sleep(0.2)
        time.sleep(0.5)
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["duration_s"] > 0.5 and summary["error_mm"]["samples"] > 0
