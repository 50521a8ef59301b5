"""hil campaign: spec parsing, seeding per run, Dask execution, failures, resume after kill -9."""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from guidectl.errors import ConfigError
from hil.campaign import METRICS, execute, expand, load_spec, run_campaign
from hil.cli import build_parser

SMALL = """
[campaign]
name = "small"
scenario = "run"
duration = "{duration}"
seed = 11
seeds = 2
[grid]
controller = ["design", "zn-pid"]
"spans.exit_sensor" = ["10 in", "40 in"]   # 40 in lies beyond the 30 in exiting span: fails
[random]
modulus = {{ normal = "510000 psi", rel_sd = 0.05 }}
sensor_noise = {{ choice = ["10 um", "25 um"] }}
"""


def _spec(tmp_path: Path, duration: str = "0.3 s", text: str = SMALL) -> Path:
    p = tmp_path / "small.toml"
    p.write_text(text.format(duration=duration))
    return p


def _rows(path: Path) -> dict[int, dict[str, str]]:
    with path.open(newline="") as f:
        return {int(r["run"]): r for r in csv.DictReader(f)}


def _comparable(rows: dict[int, dict[str, str]]) -> dict[int, dict[str, str]]:
    return {
        i: {k: v for k, v in r.items() if k not in ("wall_s", "cpu_s")} for i, r in rows.items()
    }


# -- the spec ---------------------------------------------------------------------------------


def test_spec_expansion_units_and_seeds(tmp_path: Path) -> None:
    spec = load_spec(_spec(tmp_path))
    assert spec.runs == 8 and spec.parameters == (
        "controller",
        "spans.exit_sensor",
        "modulus",
        "sensor_noise",
    )
    tasks = expand(spec)
    assert [t.index for t in tasks] == list(range(8))
    p0 = tasks[0].parameters()
    assert p0["spans.exit_sensor"] == pytest.approx(10 * 0.0254)
    assert p0["modulus"] == pytest.approx(510000 * 6894.757, rel=0.3)
    assert p0["sensor_noise"] in (pytest.approx(10e-6), pytest.approx(25e-6))
    # every run its own seed and draws, reproducible, independent of the others
    assert len({t.seed for t in tasks}) == 8
    assert expand(spec) == tasks
    assert expand(load_spec(_spec(tmp_path))) == tasks
    moduli = [t.parameters()["modulus"] for t in tasks]
    assert len(set(moduli)) == 8


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ('[campaign]\nscenario = "run"\n', "needs a duration"),
        ('[campaign]\nduration = "1 s"\n[grid]\nspeed = ["500 furlongs"]\n', "unit"),
        ('[campaign]\nduration = "1 s"\n[grid]\nwobble = [1]\n', "unknown parameter 'wobble'"),
        ('[campaign]\nduration = "1 s"\n[grid]\nspeed = ["3000 ft/min"]\n', "max_speed"),
        ('[campaign]\nduration = "1 s"\n[random]\nspan = { normal = "63 in" }\n', "sd or rel_sd"),
        ('[campaign]\nduration = "1 s"\n[grid]\ncontroller = ["lqr"]\n', "controller must be"),
        ('[campaign]\nscenario = "no-such-scenario"\n', "unknown scenario"),
        ('[campaign]\nduration = "1 s"\n[extra]\n', "unknown section"),
        ('[campaign]\nduration = "1 s"\nseeds = 0\n', "seeds must be"),
        ('[campaign]\nduration = "1 s"\nseeds = 1000000000\n', "at most 100000"),
        (
            '[campaign]\nduration = "1 s"\n[grid]\n'
            f"speed = [{', '.join(['1.0'] * 1000)}]\nseed_x = [{', '.join(['1'] * 1000)}]\n",
            "1000000 runs",
        ),
        ('[campaign]\nduration = "1 s"\nmetrics_from = "2 s"\n', "no sample to score"),
        ("[campaign]\nduration = '1 s'\n" + "x = " + "[" * 5000 + "]" * 5000, "nested"),
    ],
)
def test_bad_specs_get_one_clear_error(tmp_path: Path, text: str, match: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_spec(p)


def test_shipped_specs_parse() -> None:
    root = Path(__file__).resolve().parents[2] / "hil" / "campaigns"
    specs = sorted(root.glob("*.toml"))
    assert len(specs) >= 2
    for p in specs:
        spec = load_spec(p)
        assert spec.runs > 1 and expand(spec)


def test_help_documents_the_spec(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        build_parser().parse_args(["campaign", "--help"])
    text = capsys.readouterr().out
    for word in ("[grid]", "[random]", "rel_sd", "--scheduler", "--workers", "results.csv"):
        assert word in text


# -- runs -------------------------------------------------------------------------------------


def test_a_failing_run_is_a_row_with_its_error(tmp_path: Path) -> None:
    tasks = expand(load_spec(_spec(tmp_path, "0.2 s")))
    bad = next(t for t in tasks if t.parameters()["spans.exit_sensor"] > 0.5)
    row = execute(bad)
    assert row["status"] == "error" and "exit_sensor" in row["error"]
    assert row["passed"] is False and math.isnan(row["true_p99_m"])
    assert row["run"] == bad.index and set(METRICS) <= set(row)


def test_every_controller_the_loop_has_runs_in_a_campaign(tmp_path: Path) -> None:
    # the fair baseline the README scores against, SIMC, included
    text = SMALL.replace('controller = ["design", "zn-pid"]', 'controller = ["simc-pi"]')
    tasks = expand(load_spec(_spec(tmp_path, "0.2 s", text)))
    ok = next(t for t in tasks if t.parameters()["spans.exit_sensor"] < 0.3)
    row = execute(ok)
    assert row["status"] == "ok", row["error"]
    assert row["controller"] == "simc-pi" and row["phase_margin_deg"] > 0


@pytest.mark.timeout(300)
@pytest.mark.integration
def test_two_worker_cluster_equals_an_existing_one_worker_cluster_and_records_failures(
    tmp_path: Path,
) -> None:
    spec = _spec(tmp_path)
    # Dask's customary dashboard port taken (another cluster, a notebook): the campaign's
    # own cluster binds loopback on free ports and neither fails nor warns
    with contextlib.ExitStack() as stack:
        taken = stack.enter_context(socket.socket())
        with contextlib.suppress(OSError):
            taken.bind(("127.0.0.1", 8787))
            taken.listen()
        t0 = time.monotonic()
        two = run_campaign(spec, tmp_path / "two", workers=2)
        wall_two = time.monotonic() - t0
    # the same campaign on an existing one-worker cluster, reached by its address
    from dask.distributed import LocalCluster

    with LocalCluster(
        n_workers=1,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",
    ) as cluster:
        one = run_campaign(spec, tmp_path / "one", scheduler=cluster.scheduler_address)
    assert (two.runs, two.ran, two.skipped, two.errors) == (8, 8, 0, 4)
    assert one.workers == 1 and two.workers == 2
    r1, r2 = _rows(one.results_csv), _rows(two.results_csv)
    assert sorted(r2) == list(range(8))
    assert _comparable(r1) == _comparable(r2)  # same parameters, same metrics, bit for bit
    ok = [r for r in r2.values() if r["status"] == "ok"]
    failed = [r for r in r2.values() if r["status"] == "error"]
    assert len(ok) == 4 and all(float(r["spans.exit_sensor"]) < 0.3 for r in ok)
    assert all("exit_sensor" in r["error"] for r in failed)
    assert all(float(r["true_p99_m"]) > 0 and float(r["meas_p99_m"]) > 0 for r in ok)
    # the design guides better than the ZN baseline on the same rigs
    by = {
        c: [float(r["true_p99_m"]) for r in ok if r["controller"] == c]
        for c in ("design", "zn-pid")
    }
    assert max(by["design"]) < min(by["zn-pid"])
    summary = json.loads((tmp_path / "two" / "summary.json").read_text())
    assert summary["runs"] == 8 and summary["errors"] == 4 and summary["workers"] == 2
    assert (tmp_path / "two" / "p99.png").stat().st_size > 1000
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "two" / "results.parquet")
    assert table.num_rows == 8 and table.column("run").to_pylist() == list(range(8))
    print(f"2-worker LocalCluster campaign of 8 runs: {wall_two:.1f} s wall")


@pytest.mark.timeout(300)
@pytest.mark.integration
def test_resume_after_kill_9_keeps_finished_runs(tmp_path: Path) -> None:
    # 5 s runs: the kill must come before the last of them ends, and with 1 s runs the
    # last rows came 0.5 s after the second, closer than a loaded machine's stalls
    spec = _spec(tmp_path, "5 s")
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "hil.cli", "campaign", str(spec), "--out", str(out)]
    proc = subprocess.Popen(
        [*cmd, "--workers", "1", "--no-plot"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # its cluster's processes share its process group
    )
    results = out / "results.csv"
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and proc.poll() is None:
            if results.exists() and len(results.read_text().splitlines()) >= 3:  # header + 2
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the campaign ended before it could be killed"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    before = _rows(results)
    assert 2 <= len(before) < 8
    with results.open("a") as f:  # a line torn by the kill
        f.write("7,123,design,0.25")
    res = run_campaign(spec, out, workers=0, plot=False)
    after = _rows(results)
    assert sorted(after) == list(range(8))
    assert res.skipped == len(before) and res.ran == 8 - len(before)
    for i, row in before.items():  # finished runs kept as they were, not re-run
        assert after[i] == row
    lines = results.read_text().splitlines()
    assert len(lines) == 9 and len({ln.split(",")[0] for ln in lines[1:]}) == 8
    # a fresh run in this process gives the same results as the killed cluster did
    fresh = run_campaign(spec, tmp_path / "fresh", workers=0, plot=False)
    assert _comparable(_rows(fresh.results_csv)) == _comparable(after)


def test_another_spec_in_the_same_out_is_refused(tmp_path: Path) -> None:
    spec = _spec(tmp_path, "0.05 s")
    other = tmp_path / "other.toml"
    other.write_text('[campaign]\nduration = "0.05 s"\n')
    run_campaign(other, tmp_path / "o", workers=0, plot=False)
    with pytest.raises(ConfigError, match="another campaign"):
        run_campaign(spec, tmp_path / "o", workers=0)


@pytest.mark.parametrize("address", ["not a url", "127.0.0.1:8786", "tcp://host", "http://a:1"])
def test_a_scheduler_that_is_no_address_is_one_error(address: str) -> None:
    from hil.campaign import check_scheduler

    with pytest.raises(ConfigError, match="tcp://HOST:PORT"):
        check_scheduler(address)
    assert check_scheduler("tcp://127.0.0.1:8786") == "tcp://127.0.0.1:8786"
