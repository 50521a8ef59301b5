"""Start the virtual rig (``firmware-sim``) as a subprocess and connect to it.

guidectl does not import firmware_sim: it runs ``python -m firmware_sim`` in its
own process, reads the one JSON line the sim prints when ready, and gives the
link configuration for :func:`guidectl.link.open_link`. The process is always
stopped (SIGTERM, then SIGKILL) when the context exits.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import selectors
import signal
import subprocess
import sys
import tempfile
import time
import weakref
from pathlib import Path
from types import TracebackType
from typing import Any, Self

from guidectl.errors import ConfigError, LinkError, LinkTimeoutError

__all__ = ["VirtualRig"]

log = logging.getLogger(__name__)


def _remove(path: str) -> None:
    with contextlib.suppress(OSError):
        os.unlink(path)


LINKS = ("socketcand", "slcan", "serial")


class VirtualRig:
    """The virtual rig in another process.

    Parameters
    ----------
    link : {"socketcand", "slcan", "serial"}
        Which rig-side link the sim serves.
    rig : str, optional
        Rig profile (shipped name or TOML path).
    clock : {"realtime", "lockstep"}
        The sim's clock.
    fidelity : {"first", "second", "numeric"}
        The sim's web model.
    extra_args : list of str
        More ``firmware-sim`` options (``--no-noise``, ``--seed 3``, ...).
    ready_timeout : float
        Seconds to wait for the ready line.

    Examples
    --------
    >>> with VirtualRig("socketcand", clock="lockstep") as rig:     # doctest: +SKIP
    ...     link = open_link(**rig.link_config())
    """

    def __init__(
        self,
        link: str = "socketcand",
        rig: str | None = None,
        clock: str = "realtime",
        fidelity: str = "second",
        extra_args: list[str] | None = None,
        ready_timeout: float = 20.0,
    ) -> None:
        if link not in LINKS:
            raise ConfigError(f"virtual rig link must be one of {', '.join(LINKS)} (got {link!r})")
        if clock not in ("realtime", "lockstep"):
            raise ConfigError(f"clock must be realtime or lockstep (got {clock!r})")
        self.link = link
        self.args = [
            sys.executable,
            "-m",
            "firmware_sim",
            "--link",
            link,
            f"--{clock}",
            "--fidelity",
            fidelity,
            # the sim stops when our end of its stdin closes, even if we are killed -9
            "--exit-with-stdin",
        ]
        if rig is not None:
            self.args += ["--rig", str(rig)]
        self.args += list(extra_args or [])
        self.ready_timeout = ready_timeout
        self.proc: subprocess.Popen[str] | None = None
        self.info: dict[str, Any] = {}
        self._stderr = tempfile.NamedTemporaryFile(  # noqa: SIM115 - closed in stop()
            prefix="firmware-sim-", suffix=".log", delete=False
        )
        # the log outlives stop() (its final statistics are read after it) and goes with
        # this object or the end of its ``with`` block (after a failure its last lines
        # are logged first)
        self._cleanup = weakref.finalize(self, _remove, self._stderr.name)

    @property
    def stderr_path(self) -> Path:
        """File receiving the sim's stderr (its log and final statistics)."""
        return Path(self._stderr.name)

    def start(self) -> dict[str, Any]:
        """Start the process and wait for its ready line; return the line's fields."""
        log.info("starting virtual rig: %s", " ".join(self.args))
        self.proc = subprocess.Popen(
            self.args,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            text=True,
            start_new_session=True,
        )
        assert self.proc.stdout is not None
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + self.ready_timeout
        line = ""
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                break
            if sel.select(timeout=0.1):
                line = self.proc.stdout.readline()
                break
        sel.close()
        if not line:
            err = self.stderr_text()
            self.stop()
            if time.monotonic() >= deadline:
                raise LinkTimeoutError(f"virtual rig not ready in {self.ready_timeout} s: {err}")
            raise LinkError(f"virtual rig failed to start: {err.strip()[-2000:]}")
        self.info = json.loads(line)
        log.info("virtual rig ready: %s", self.info)
        return self.info

    def stderr_text(self) -> str:
        """What the sim wrote on stderr so far."""
        try:
            return self.stderr_path.read_text(errors="replace")
        except OSError:
            return ""

    def link_config(self, **overrides: Any) -> dict[str, Any]:
        """Keyword arguments for :func:`guidectl.link.open_link` reaching this rig."""
        i = self.info
        if self.link == "socketcand":
            cfg: dict[str, Any] = {
                "kind": "can",
                "interface": "socketcand",
                "host": i["host"],
                "port": i["port"],
                "channel": i["channel"],
                # TCP_NODELAY: without it Nagle + delayed ACK add ~40 ms per round trip
                "tcp_tune": True,
            }
        elif self.link == "slcan":
            cfg = {
                "kind": "can",
                "interface": "slcan",
                "channel": i["tty"],
                "sleep_after_open": 0,
                "bitrate": 1_000_000,
            }
        else:
            cfg = {"kind": "serial", "url": i["tty"]}
        cfg.update(overrides)
        return cfg

    def run_in_fifo(self, priority: int) -> None:
        """Put every thread of the rig's process in ``SCHED_FIFO`` at ``priority``.

        A real rig's firmware runs on its own controller, which the host's other load
        cannot slow down; this lets the virtual rig stand for it on a shared machine, so
        that what a benchmark measures is the host's loop, not a starved rig.

        Raises
        ------
        LinkError
            If the rig is not running, or the OS refuses (needs root or CAP_SYS_NICE).
        """
        if self.proc is None or self.proc.poll() is not None:
            raise LinkError("the virtual rig is not running")
        try:
            for tid in os.listdir(f"/proc/{self.proc.pid}/task"):
                with contextlib.suppress(ProcessLookupError):  # a thread that ended meanwhile
                    os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(priority))
        except (OSError, ValueError) as exc:
            raise LinkError(f"cannot run the virtual rig in SCHED_FIFO {priority}: {exc}") from exc

    def running(self) -> bool:
        """Whether the process is alive."""
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 5.0) -> int | None:
        """Stop the sim (SIGTERM, then SIGKILL); idempotent. Returns its exit code."""
        proc = self.proc
        rc = None
        if proc is not None:
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(timeout=timeout)
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(timeout=timeout)
            rc = proc.returncode
            for pipe in (proc.stdout, proc.stdin):
                if pipe is not None:
                    with contextlib.suppress(OSError):
                        pipe.close()
        if not self._stderr.closed:
            self._stderr.close()
        return rc

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
        if exc_type is not None:
            # the run failed: the rig's last words go to the log, the file does not stay
            # behind in the temp directory
            tail = self.stderr_text().strip().splitlines()[-20:]
            if tail:
                log.warning("virtual rig's last log lines:\n%s", "\n".join(tail))
        self._cleanup()
