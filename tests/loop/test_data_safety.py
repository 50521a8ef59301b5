"""kill -9 the controller mid-run: the cycle log and the CAN log stay readable up to the
last flushed block, and the virtual rig it started goes away with it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from guidectl.loop.recorder import read_cycle_log

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        if ppid == pid:
            out.append(int(entry.name))
    return out


def test_kill_9_leaves_readable_logs_and_no_orphan_rig(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "guidectl.cli.main",
            "run",
            "--lockstep",
            "--virtual-link",  # a rig in another process: it must not outlive a kill -9
            "socketcand",
            "--duration",
            "600",
            "--log-dir",
            str(tmp_path),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        csv = None
        while time.monotonic() < deadline:
            runs = list(tmp_path.glob("run-*/cycles.csv"))
            if runs and runs[0].stat().st_size > 200_000:
                csv = runs[0]
                break
            time.sleep(0.2)
        assert csv is not None, "the run did not start logging"
        sims = _children(proc.pid)
        assert sims, "no virtual rig child"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    header, cols, rows = read_cycle_log(csv)
    assert header["kind"] == "guidectl run" and header["rig"] == "shelton1968"
    assert len(rows) >= 1000 and cols[0] == "t_s"
    times = [float(r[0]) for r in rows]
    assert times == sorted(times)
    frames = list(can.LogReader(str(csv.parent / "can.asc")))
    assert len(frames) > 1000
    # the rig noticed its parent's death (stdin closed) and stopped
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(Path(f"/proc/{p}").exists() for p in sims):
        time.sleep(0.1)
    alive = [
        p
        for p in sims
        if Path(f"/proc/{p}").exists()
        and "Z" not in Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1][:3]
    ]
    assert not alive, f"virtual rig left running: {alive}"
