"""The console's web server in a process of its own.

The loop's process (``guidectl console``) binds the listening socket, makes two pipes
(:mod:`guidectl.console.channel`) and starts ``python -m guidectl.console.process`` with
the socket and its ends of the pipes (:class:`ServerProcess`); the settings, the session
token among them, go on its stdin (never on a command line). The child serves the page
and the API (:class:`~guidectl.console.server.ConsoleServer`), runs the experiments
(:class:`~guidectl.console.experiments.ExperimentManager`) and reads the loop's messages
in its main thread (:meth:`~guidectl.console.view.LoopView.pump`). The loop's process
shares no interpreter lock with any of it.

The child ends with the loop: when the loop's process closes its pipe (the loop has
ended, or the process died: the kernel closes it), the child stops serving, cancels a
running experiment and exits; it also asks the kernel for SIGTERM when its parent dies
(Linux ``PR_SET_PDEATHSIG``), and on SIGTERM does the same. It ignores SIGINT: Ctrl-C
on the terminal stops the loop, and the loop's process then ends the server.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import logging
import os
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from typing import Any

from guidectl.console.channel import Inlet, Outlet, grow_pipe
from guidectl.errors import ConfigError, GuidectlError

__all__ = ["ServerProcess", "main"]

log = logging.getLogger(__name__)

READY_TIMEOUT = 120.0
"""Seconds the web server's process has to start serving."""

STOP_TIMEOUT = 25.0
"""Seconds it has to end once the loop has (it cancels a running experiment first)."""

_PR_SET_PDEATHSIG = 1


class ServerProcess:
    """The web server's process, from the loop's side.

    Started at once (its imports overlap the rig's start-up); it serves once
    :meth:`configure` has sent the settings.

    Parameters
    ----------
    sock : socket.socket
        The bound, listening socket (handed to the child and closed here).
    python : str
        The interpreter to run the child.
    """

    def __init__(self, sock: socket.socket, python: str = sys.executable) -> None:
        to_server_r, to_server_w = os.pipe()
        to_loop_r, to_loop_w = os.pipe()
        grow_pipe(to_server_w)
        child_fds = (sock.fileno(), to_server_r, to_loop_w)
        try:
            self.proc = subprocess.Popen(
                [
                    python,
                    "-m",
                    "guidectl.console.process",
                    "--socket",
                    str(sock.fileno()),
                    "--from-loop",
                    str(to_server_r),
                    "--to-loop",
                    str(to_loop_w),
                    "--parent",
                    str(os.getpid()),
                ],  # fmt: skip
                stdin=subprocess.PIPE,
                stdout=_stderr_or_devnull(),  # this process's stdout carries its JSON lines
                pass_fds=child_fds,
                text=True,
            )
        except OSError:
            for fd in (to_server_r, to_server_w, to_loop_r, to_loop_w):
                os.close(fd)
            raise
        finally:
            sock.close()
        os.close(to_server_r)
        os.close(to_loop_w)
        self.outlet = Outlet(to_server_w)
        self.inlet = Inlet(to_loop_r)

    def configure(self, spec: Mapping[str, Any]) -> None:
        """Send the settings (the child imports its libraries meanwhile, and waits for
        them before it serves)."""
        stdin = self.proc.stdin
        if stdin is None or stdin.closed:
            raise GuidectlError("the console's web server has been configured already")
        with contextlib.suppress(BrokenPipeError):
            stdin.write(json.dumps(dict(spec)))
            stdin.close()

    @property
    def pid(self) -> int:
        """The child's process id."""
        return self.proc.pid

    def wait_ready(self, timeout: float = READY_TIMEOUT) -> None:
        """Wait until the child serves.

        Raises
        ------
        GuidectlError
            When it reports an error, ends or takes longer than ``timeout``.
        """
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None and not select.select([self.inlet.fd], [], [], 0)[0]:
                break
            if not select.select([self.inlet.fd], [], [], 0.1)[0]:
                continue
            for msg in self.inlet.read():
                if msg.get("k") == "ready":
                    return
                if msg.get("k") == "error":
                    self.stop()
                    error = ConfigError if msg.get("config") else GuidectlError
                    raise error(str(msg.get("error")))
            if self.inlet.eof:
                break
        self.stop()
        raise GuidectlError("the console's web server did not start")

    def stop(self, timeout: float = STOP_TIMEOUT) -> int | None:
        """Close the pipes (the child ends on its own), then SIGTERM, then SIGKILL;
        the child's exit status."""
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()  # never configured: it ends without serving
        self.outlet.close()
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.terminate()
            try:
                self.proc.wait(5.0)
            except subprocess.TimeoutExpired:
                log.error("the console's web server did not stop: killed")
                self.proc.kill()
                self.proc.wait(5.0)
        self.inlet.close()
        return self.proc.returncode


def _stderr_or_devnull() -> int:
    """This process's stderr (the child's prints go there, not on the JSON stdout)."""
    try:
        os.fstat(2)
    except OSError:
        return subprocess.DEVNULL
    return 2


# -- the child ------------------------------------------------------------------------


class _StopError(Exception):
    """SIGTERM in the child."""


def _raise_stop(_signum: int, _frame: object) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # once: the clean-up is not cut short
    raise _StopError


def _die_with_parent(parent: int) -> None:
    """SIGTERM when the parent dies (Linux), and end now if it already has."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    if os.getppid() != parent:
        raise SystemExit(0)


def _serve(spec: Mapping[str, Any], sock: socket.socket, to_loop: Outlet, inlet: Inlet) -> None:
    """Build the server, tell the loop it is ready, read the loop's messages until the
    loop's process closes its pipe (or SIGTERM)."""
    from guidectl.console.experiments import ExperimentManager
    from guidectl.console.rules import ConsoleRules
    from guidectl.console.server import ConsoleServer
    from guidectl.console.view import LoopView

    view = LoopView(
        ConsoleRules.from_dict(spec["rules"]),
        to_loop,
        design=spec["design"],
        info=spec["info"],
        sample_hz=spec["sample_hz"],
        controller=spec["controller"],
        recording=spec["recording"],
        cycle_log=spec["cycle_log"],
        guide_point_mm=spec["guide_point_mm"],
    )
    experiments = (
        None if spec.get("experiments_dir") is None else ExperimentManager(spec["experiments_dir"])
    )
    server = ConsoleServer(
        view,
        spec["host"],
        token=spec["token"],
        allow_remote=spec["allow_remote"],
        window_s=spec["window_s"],
        experiments=experiments,
        sock=sock,
    )
    try:
        server.start()
        to_loop.send({"k": "ready"})
        view.pump(inlet)
    finally:
        server.stop()
        if experiments is not None:
            experiments.shutdown()


def main(argv: Sequence[str] | None = None) -> int:
    """The web server's process: ``python -m guidectl.console.process --socket FD
    --from-loop FD --to-loop FD --parent PID``, the settings as one JSON object on stdin
    (``rules``, ``design``, ``info``, ``sample_hz``, ``controller``, ``recording``,
    ``cycle_log``, ``guide_point_mm``, ``experiments_dir``, ``host``, ``token``,
    ``allow_remote``, ``window_s``, ``log_level``)."""
    ap = argparse.ArgumentParser(prog="python -m guidectl.console.process")
    for name in ("--socket", "--from-loop", "--to-loop", "--parent"):
        ap.add_argument(name, type=int, required=True)
    args = ap.parse_args(argv)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _raise_stop)
    _die_with_parent(args.parent)
    to_loop = Outlet(args.to_loop)
    inlet = Inlet(args.from_loop, blocking=True)
    sock = socket.socket(fileno=args.socket)
    try:
        import guidectl.console.server  # noqa: F401 - the slow imports, while the rig starts

        text = sys.stdin.read()
        if not text:  # the loop's process ended before it configured this one
            return 0
        spec = json.loads(text)
        logging.basicConfig(
            level=getattr(logging, spec.get("log_level", "WARNING")),
            format="%(asctime)s %(levelname)s %(name)s [console server]: %(message)s",
        )
        _serve(spec, sock, to_loop, inlet)
    except _StopError:
        return 0
    except GuidectlError as exc:
        to_loop.send({"k": "error", "error": str(exc), "config": isinstance(exc, ConfigError)})
        return 1
    finally:
        to_loop.close()
        inlet.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
