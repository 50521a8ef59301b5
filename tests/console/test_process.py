"""The web server's own process: it does not hold up the loop when it stalls, and it
never outlives the loop (a clean stop, and a loop process that is killed)."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import time
from pathlib import Path

import pytest

from guidectl.loop.recorder import read_cycle_log

from .conftest import Console, start_console, stop_console

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _gone(pid: int, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while _alive(pid):
        if time.monotonic() > end:
            return False
        time.sleep(0.1)
    return True


def _port_closed(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(2.0)
        return s.connect_ex(("127.0.0.1", port)) != 0


def _last_t(log: Path, timeout: float = 20.0) -> float:
    """Loop time of the cycle log's last row (its rows are written in blocks)."""
    end = time.monotonic() + timeout
    while True:
        _, cols, rows = read_cycle_log(log)
        if rows:
            return float(rows[-1][cols.index("t_s")])
        assert time.monotonic() < end, "the cycle log has no row"  # liveness
        time.sleep(0.2)


def test_server_in_its_own_process_and_a_clean_stop(tmp_path: Path) -> None:
    c = start_console(tmp_path)
    try:
        server = int(c.ready["server_pid"])
        assert server != c.proc.pid and _alive(server)
        with open(f"/proc/{server}/stat") as f:
            assert int(f.read().rsplit(")", 1)[1].split()[1]) == c.proc.pid  # its child
        c.wait_state(lambda s: s["seq"] > 0, timeout=30)
    finally:
        stop_console(c.proc)
    assert c.proc.returncode == 0
    assert _gone(server, 30), "the web server outlived the console"
    assert _port_closed(c.ready["port"])


def test_a_stalled_server_does_not_hold_up_the_loop_and_dies_with_it(tmp_path: Path) -> None:
    c: Console = start_console(tmp_path)
    server = int(c.ready["server_pid"])
    try:
        c.wait_state(lambda s: s["seq"] > 0, timeout=30)
        t0 = _last_t(c.cycle_log)
        os.kill(server, signal.SIGSTOP)  # the whole server process stops answering
        try:
            time.sleep(4.0)
            t1 = _last_t(c.cycle_log)
        finally:
            os.kill(server, signal.SIGCONT)
        assert t1 - t0 > 2.5, "the loop stopped while its web server was stalled"
        # it comes back: the samples of the stall were kept or dropped, never waited for
        st = c.wait_state(lambda s: s["t"] > t1, timeout=15)
        assert c.post("/api/deadband", {"mm": 0.0}).status_code == 200
        assert st["mode"] == "auto"
        # the loop's process dies without cleaning up: its web server follows it
        os.kill(c.proc.pid, signal.SIGKILL)
        c.proc.wait(10)
        assert _gone(server, 20), "the web server outlived a killed console"
        assert _port_closed(c.ready["port"])
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(server, signal.SIGCONT)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(c.proc.pid, signal.SIGKILL)  # the virtual rig of the killed console
        stop_console(c.proc)
