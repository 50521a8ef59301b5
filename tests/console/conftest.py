"""A real ``guidectl console`` (virtual rig, real time) in its own process, and helpers."""

from __future__ import annotations

import contextlib
import json
import os
import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

READY_TIMEOUT = 90.0


@dataclass
class Console:
    """A running console: its ready line and process."""

    proc: subprocess.Popen[str]
    ready: dict[str, Any]

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.ready['port']}"

    @property
    def token(self) -> str:
        return str(self.ready["token"])

    @property
    def cycle_log(self) -> Path:
        return Path(self.ready["log_dir"]) / "cycles.csv"

    def get(self, path: str, **kw: Any) -> httpx.Response:
        return httpx.get(self.base + path, timeout=30.0, **kw)

    def post(
        self, path: str, body: Any, token: str | None = "default", **kw: Any
    ) -> httpx.Response:
        headers = dict(kw.pop("headers", {}))
        if token == "default":
            token = self.token
        if token is not None:
            headers["Authorization"] = f"Bearer {token}"
        content = body if isinstance(body, bytes | str) else json.dumps(body)
        return httpx.post(self.base + path, content=content, headers=headers, timeout=30.0, **kw)

    def state(self) -> dict[str, Any]:
        r = self.get("/api/state")
        r.raise_for_status()
        return dict(r.json())

    def wait_state(self, pred: Any, timeout: float = 10.0) -> dict[str, Any]:
        """Poll /api/state until ``pred(state)``; the last state on timeout (then fail)."""
        end = time.monotonic() + timeout
        st = self.state()
        while not pred(st):
            if time.monotonic() > end:
                pytest.fail(f"state never satisfied the condition; last: {st}")
            time.sleep(0.05)
            st = self.state()
        return st


def start_console(log_dir: Path, *extra: str) -> Console:
    """Start ``guidectl console`` and wait for its ready line."""
    args = [
        sys.executable,
        "-m",
        "guidectl.cli.main",
        "console",
        "--port",
        "0",
        "--log-dir",
        str(log_dir),
        "--can-log",
        "none",
        *extra,
    ]
    proc = subprocess.Popen(
        args,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        start_new_session=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    try:
        if not sel.select(READY_TIMEOUT):
            raise RuntimeError("guidectl console printed no ready line")
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"guidectl console ended (rc {proc.wait(5)}) before ready")
        ready = json.loads(line)
    except BaseException:
        stop_console(proc)
        raise
    finally:
        sel.close()
    return Console(proc, ready)


def stop_console(proc: subprocess.Popen[str]) -> str:
    """SIGTERM (the loop's clean stop), then SIGKILL; return the rest of stdout."""
    out = ""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=10)
    return out or ""


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    """One console per test module (the virtual rig in real time, 1 kHz)."""
    c = start_console(tmp_path_factory.mktemp("console"))
    try:
        c.wait_state(lambda s: s["seq"] > 0 and s["stroke_mm"] is not None, timeout=30)
        yield c
    finally:
        stop_console(c.proc)
