"""A full disk and a crash at any write: every file is complete or absent, nothing is lost.

Two kinds of failing file system: a real 64 KiB tmpfs when the tests run as root (the
kernel's own ENOSPC), otherwise (and in addition) an ``opener`` handed in through the
writers' parameter that fails the way a full disk does.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import json
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np
import pytest

from guidectl.atomicio import atomic_write_text
from guidectl.plots import BodeCurve, bode_figure
from hil.sweep_results import CSV_NAME, JSON_NAME, ResultWriter, SweepResult

ROOT = Path(__file__).resolve().parents[2]


class Crash(BaseException):
    """A simulated kill -9 at a write point (not an Exception: nothing may catch it)."""


class FailingOpener:
    """``open`` that fails the ``fail_at``-th call (0-based) after ``partial`` bytes.

    ``exc`` is raised from the first write once ``partial`` bytes went through, like a
    disk that fills in the middle of a file. ``fail_at=None`` never fails.
    """

    def __init__(
        self, fail_at: int | None, exc: BaseException | None = None, partial: int = 10
    ) -> None:
        self.fail_at = fail_at
        self.calls = 0
        self.exc = exc or OSError(errno.ENOSPC, "No space left on device")
        self.partial = partial

    def __call__(self, path: Any, mode: str = "r", **kw: Any) -> IO[Any]:
        n = self.calls
        self.calls += 1
        fh = open(path, mode, **kw)  # noqa: SIM115 - returned to the caller
        if self.fail_at is not None and n == self.fail_at:
            return _Filling(fh, self.exc, self.partial)  # type: ignore[return-value]
        return fh


class _Filling:
    def __init__(self, fh: IO[Any], exc: BaseException, partial: int) -> None:
        self._fh, self._exc, self._left = fh, exc, partial

    def write(self, data: Any) -> int:
        if len(data) > self._left:
            self._fh.write(data[: self._left])
            self._fh.flush()
            self._left = 0
            raise self._exc
        self._left -= len(data)
        return self._fh.write(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._fh, name)

    def __enter__(self) -> _Filling:
        return self

    def __exit__(self, *exc: object) -> None:
        self._fh.close()


@contextlib.contextmanager
def tmpfs(size: str = "64k") -> Iterator[Path]:
    """A small tmpfs (root only); always unmounted."""
    if os.geteuid() != 0:
        pytest.skip("a tmpfs needs root; the fake-ENOSPC tests cover this case")
    d = Path(tempfile.mkdtemp(prefix="robust-tmpfs-"))
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)], capture_output=True
    )
    if r.returncode != 0:
        d.rmdir()
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode(errors='replace')}")
    try:
        yield d
    finally:
        subprocess.run(["umount", str(d)], check=False)
        d.rmdir()


def _fill(d: Path, leave: int = 0) -> None:
    """Fill the file system of ``d`` up to ``leave`` bytes."""
    fd = os.open(d / "filler", os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    try:
        with contextlib.suppress(OSError):
            while os.write(fd, b"\0" * 1024):
                pass
    finally:
        os.close(fd)
    if leave:
        size = (d / "filler").stat().st_size
        os.truncate(d / "filler", max(0, size - leave))


def _leftovers(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir() if p.name.endswith(".tmp"))


# -- the atomic writer ------------------------------------------------------------------------


def test_atomic_write_keeps_the_old_file(tmp_path: Path) -> None:
    target = tmp_path / "a.json"
    atomic_write_text(target, "old")
    with pytest.raises(OSError) as err:
        atomic_write_text(target, "x" * 100, opener=FailingOpener(0))
    assert err.value.errno == errno.ENOSPC
    assert target.read_text() == "old" and _leftovers(tmp_path) == []


@pytest.mark.integration
def test_atomic_write_on_a_full_tmpfs() -> None:
    with tmpfs() as d:
        atomic_write_text(d / "a.txt", "old")
        _fill(d)
        with pytest.raises(OSError) as err:
            atomic_write_text(d / "a.txt", "new" * 10_000)
        assert err.value.errno == errno.ENOSPC
        assert (d / "a.txt").read_text() == "old" and _leftovers(d) == []


# -- plots ------------------------------------------------------------------------------------


def _curve() -> list[BodeCurve]:
    x = np.logspace(-1, 1, 50)
    return [BodeCurve(x, 1 / (1 + 1j * x), "first order")]


def test_plot_fake_enospc_leaves_no_png(tmp_path: Path) -> None:
    out = tmp_path / "bode.png"
    with pytest.raises(OSError):
        bode_figure(_curve(), out, opener=FailingOpener(0, partial=0))
    assert not out.exists() and _leftovers(tmp_path) == []


@pytest.mark.integration
def test_plot_full_tmpfs_leaves_no_png() -> None:
    with tmpfs() as d:
        _fill(d, leave=4096)
        with pytest.raises(OSError) as err:
            bode_figure(_curve(), d / "bode.png")
        assert err.value.errno == errno.ENOSPC
        assert not (d / "bode.png").exists() and _leftovers(d) == []


@pytest.mark.integration
def test_plot_cli_full_tmpfs_one_error_line() -> None:
    with tmpfs() as d:
        _fill(d, leave=4096)
        r = subprocess.run(
            [sys.executable, "-m", "guidectl.cli.main", "web", "bode", "--KL", "2",
             "--L-over-L1", "2", "--out", str(d / "b.png")],
            capture_output=True, text=True, timeout=120, cwd=ROOT,
        )  # fmt: skip
        assert r.returncode == 2, r.stderr
        assert "Traceback" not in r.stderr
        assert r.stderr.strip().splitlines()[-1].startswith("error: No space left on device")
        assert not (d / "b.png").exists() and _leftovers(d) == []


# -- sweep results ----------------------------------------------------------------------------

HEADER = {"experiment": "fixed-roller", "plan": {"frequencies": [1, 2, 3, 4]}, "rig": {}}


def _rec(i: int) -> dict[str, Any]:
    return {"index": i, "wT1": 0.5 * (i + 1), "mag": 1.0 / (i + 1), "phase_deg": -10.0 * i}


def _csv_indices(out: Path) -> list[int]:
    lines = [ln for ln in (out / CSV_NAME).read_text().splitlines() if not ln.startswith("#")]
    rows = list(csv.DictReader(lines))
    return [int(r["index"]) for r in rows]


def _json_indices(out: Path) -> list[int]:
    doc = json.loads((out / JSON_NAME).read_text())
    return [int(p["index"]) for p in doc["points"]]


def _run(out: Path, opener: Any, todo: list[int], resume: bool) -> ResultWriter:
    w = ResultWriter(out, resume=resume, opener=opener)
    w.start(HEADER)
    have = {p["index"] for p in w.records}
    for i in todo:
        if i not in have:
            w.point(_rec(i))
    w.stop("complete")
    return w


def _consistent(out: Path) -> list[int]:
    """The JSON and the CSV agree (when both exist); the JSON's indices."""
    if not (out / JSON_NAME).exists():
        assert not (out / CSV_NAME).exists() or _csv_indices(out) == []
        return []
    j = _json_indices(out)
    if (out / CSV_NAME).exists():
        c = _csv_indices(out)
        # the CSV is written after the JSON: it may lag a crash behind, never lead
        assert c == j or c == j[:-1], (c, j)
    assert len(set(j)) == len(j)
    return j


def _count_opens() -> int:
    probe = FailingOpener(None)
    with tempfile.TemporaryDirectory() as d:
        _run(Path(d), probe, [0, 1, 2, 3], resume=False)
    return probe.calls


@pytest.mark.parametrize("kind", ["kill", "enospc"])
def test_sweep_resume_after_a_failure_at_every_write_point(tmp_path: Path, kind: str) -> None:
    total = _count_opens()
    assert total >= 10  # start (2), 4 points (2 each), stop (2)
    for k in range(total):
        out = tmp_path / f"{kind}-{k}"
        exc: BaseException = Crash() if kind == "kill" else OSError(errno.ENOSPC, "full")
        with pytest.raises(type(exc)):
            w = _run(out, FailingOpener(k, exc), [0, 1, 2, 3], resume=False)
            if kind == "enospc" and w.write_failed is not None:
                raise w.write_failed  # stop() reports a full disk instead of raising
        assert _leftovers(out) == [] if out.exists() else True
        before = _consistent(out)
        assert before == sorted(before)
        # resume with a healthy disk: every point once, CSV == JSON
        _run(out, FailingOpener(None), [0, 1, 2, 3], resume=bool(before) or out.exists())
        assert _json_indices(out) == [0, 1, 2, 3], k
        assert _csv_indices(out) == [0, 1, 2, 3], k
        res = SweepResult.load(out)
        assert res.status == "complete"
        doc = json.loads((out / JSON_NAME).read_text())
        assert all(h["status"] != "running" for h in doc["history"])  # the dead run: stale


@pytest.mark.integration
def test_sweep_writer_on_a_full_tmpfs() -> None:
    with tmpfs("64k") as d:
        out = d / "sweep"
        w = ResultWriter(out)
        w.start(HEADER)
        w.point(_rec(0))
        _fill(d)
        with pytest.raises(OSError) as err:
            w.point(_rec(1))
        assert err.value.errno == errno.ENOSPC
        w.stop("aborted: disk full")  # reports, does not raise
        assert w.write_failed is not None
        assert _json_indices(out) == [0] and _csv_indices(out) == [0]
        assert _leftovers(out) == []
        assert SweepResult.load(out).status == "running"  # this process still lives
        (d / "filler").unlink()
        _run(out, None or open, [0, 1, 2], resume=True)
        assert _json_indices(out) == [0, 1, 2] and _csv_indices(out) == [0, 1, 2]


@pytest.mark.integration
def test_killed_writer_reads_back_stale(tmp_path: Path) -> None:
    code = (
        "import os, sys; from hil.sweep_results import ResultWriter; "
        "w = ResultWriter(sys.argv[1]); w.start({'plan': {}}); w.point({'index': 0}); "
        "os.kill(os.getpid(), 9)"
    )
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=ROOT, timeout=60)
    assert r.returncode == -9
    assert json.loads((tmp_path / JSON_NAME).read_text())["status"] == "running"
    assert SweepResult.load(tmp_path).status == "stale"


# -- the commands on a full disk (real tmpfs, real virtual rig) ------------------------------

SHORT = """\
name = "short"
duration = "1 s"
[rig]
noise = false
[[expect]]
check = "no_event"
event = "web_lost"
"""


def _cmd(*args: str, timeout: float = 240) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


def _clean_error(r: subprocess.CompletedProcess[str]) -> str:
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr, r.stderr[-2000:]
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("error: No space left on device"), last
    return last


@pytest.mark.integration
def test_hil_sweep_on_a_full_disk_then_resume(tmp_path: Path) -> None:
    with tmpfs("64k") as d:
        out = d / "s"
        r = _cmd("hil.cli", "sweep", "--experiment", "fixed-roller", "--points", "2,4",
                 "--out", str(out), "--no-progress")  # fmt: skip
        _clean_error(r)  # the 64 KiB hold the results, not the Bode PNG
        assert not (out / "bode.png").exists() and _leftovers(out) == []
        assert _json_indices(out) == _csv_indices(out) and len(_json_indices(out)) == 2
        # a full disk part-way through the points: fill it after the first point
        out2 = d / "s2"
        shutil.rmtree(out)  # make room
        _fill(d, leave=20480)
        r = _cmd("hil.cli", "sweep", "--experiment", "fixed-roller", "--points", "1,2,4,8",
                 "--out", str(out2), "--no-progress", "--no-plot")  # fmt: skip
        if r.returncode == 0:
            pytest.skip("the sweep fit in the space left; nothing failed")
        _clean_error(r)
        done = _consistent(out2) if out2.exists() else []
        assert len(done) < 4 and _leftovers(out2) == [] if out2.exists() else True
        (d / "filler").unlink()
        r = _cmd("hil.cli", "sweep", "--experiment", "fixed-roller", "--points", "1,2,4,8",
                 "--out", str(out2), "--no-progress", "--no-plot", "--resume")  # fmt: skip
        assert r.returncode == 0, r.stderr[-2000:]
        assert _json_indices(out2) == _csv_indices(out2) == [0, 1, 2, 3]
        assert json.loads((out2 / JSON_NAME).read_text())["status"] == "complete"


@pytest.mark.integration
def test_hil_bench_on_a_full_disk(tmp_path: Path) -> None:
    sc = tmp_path / "short.toml"
    sc.write_text(SHORT, encoding="utf-8")
    with tmpfs("64k") as d:
        _fill(d, leave=2048)
        r = _cmd("hil.cli", "bench", str(sc), "--out", str(d / "bench"))
        _clean_error(r)
        assert not (d / "bench" / "short.png").exists()
        assert _leftovers(d / "bench") == []
        assert not (d / "bench" / "report.json").exists()


def test_bench_fake_enospc_leaves_no_partial_files(tmp_path: Path) -> None:
    """The same through the opener parameter (no rig needed: the trace fails first)."""
    from hil.bench import CheckResult, Scenario, ScenarioResult, _trace

    n = 100
    t = np.arange(n) / 1000.0
    z = np.zeros(n)
    from hil.runner import LoopRecord

    rec = LoopRecord(t, z, z, z, z, z, [""] * n, [{"t": 0.05, "name": "web_lost"}])
    sc = Scenario("short", "", 0.1, "shelton1968", False, False, "second", {}, [], [])
    res = ScenarioResult("short", True, [CheckResult("no_event", True, "none")], rec)
    with pytest.raises(OSError):
        _trace(res, sc, tmp_path / "short.png", FailingOpener(0, partial=100))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.timeout(180)
def _run_on_a_full_disk(
    duration: str, can_log: str, timeout: float
) -> subprocess.CompletedProcess[str]:
    """``guidectl run --lockstep --json`` with its logs on a 64 KiB tmpfs."""
    import sys

    with tmpfs("64k") as disk:
        return subprocess.run(
            [
                sys.executable, "-m", "guidectl.cli.main", "run", "--lockstep",
                "--duration", duration, "--json", "--can-log", can_log,
                "--log-dir", str(disk),
            ],
            capture_output=True,
            text=True,
            timeout=timeout,
        )  # fmt: skip


@pytest.mark.integration
def test_guidectl_run_keeps_guiding_on_a_full_disk_and_reports_the_lost_rows():
    """The cycle log fills a 64 KiB disk within a second; the loop guides on, says so
    once, and the summary counts the rows that could not be written."""
    import json

    r = _run_on_a_full_disk("5", "none", timeout=150)
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    assert r.stderr.count("can no longer be written") == 1
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    rows = summary["log_rows"]
    assert rows["rows_lost"] > 0 and rows["error"] is not None
    assert rows["rows_written"] + rows["rows_lost"] >= 4990  # every cycle accounted for
    assert summary["error_mm"]["samples"] > 4900  # the guide did not stop


@pytest.mark.integration
def test_the_can_log_on_a_full_disk_never_stops_the_guide():
    """Both logs on a 64 KiB disk, the CAN log the larger: one warning each, the frames and
    rows that could not be written counted in the summary, the loop guiding on, the
    summary printed (the CAN log writer printed ~3 500 tracebacks and the run exited 2)."""
    import json

    r = _run_on_a_full_disk("6", "asc", timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Traceback" not in r.stderr and len(r.stderr.splitlines()) < 10, r.stderr[-2000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    frames = summary["can_frames"]
    assert frames["frames_lost"] > 0 and frames["error"] is not None
    assert summary["error_mm"]["samples"] > 5900  # the guide did not stop
