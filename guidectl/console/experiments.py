"""Experiments started from the console: ``hil sweep`` and ``hil bench`` in their own process.

A sweep needs a rig of its own (it excites the web and measures open-loop responses, or
drives the guide loop with its own controller), so it never runs on the console's live
rig: each experiment is the ``hil`` command on a fresh *virtual* rig in lockstep, in a
child process (``python -m hil.cli ...``; guidectl does not import ``hil``), at a lower
CPU priority than the console. The live loop keeps running and keeps its thread and
its interpreter to itself: the experiment shares neither the GIL nor the loop's rig.

Progress is what ``hil`` already writes as it goes -- ``sweep.json`` after every point,
``report.json`` after every scenario, both rewritten atomically -- read back when the
console is asked (:meth:`Experiment.snapshot`).

Results are complete or absent: the child writes into ``ROOT/.ID.partial/``; when it
ends well the directory is renamed to ``ROOT/ID`` in one step, otherwise (failure,
cancel, a console that stops) it is removed. ``ROOT`` is the configured directory; a
request may name its result directory (one plain name) but never leaves ``ROOT``.
One experiment runs at a time (:class:`BusyError`, the API's 409).
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as dt
import enum
import importlib.util
import itertools
import json
import logging
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from guidectl.console.bridge import BadValueError
from guidectl.errors import ConfigError, GuidectlError
from guidectl.protocol.codec import get_codec
from guidectl.rig import list_profiles

__all__ = [
    "SWEEP_EXPERIMENTS",
    "BusyError",
    "Experiment",
    "ExperimentKind",
    "ExperimentManager",
    "ExperimentStatus",
    "shipped_scenarios",
]

log = logging.getLogger(__name__)

SWEEP_EXPERIMENTS = ("fixed-roller", "steering-guide", "closed-loop")
"""``hil sweep --experiment`` values (``hil`` refuses any other with exit 2)."""

FIDELITIES = ("first", "second", "numeric")
"""The virtual rig's web models a sweep may run on (``hil sweep --fidelity``)."""

MAX_POINTS = 100
"""Most frequencies in one sweep (``hil sweep``'s own limit)."""

MIN_FREQUENCY = 0.01
"""Lowest omega T1 or Hz (``hil sweep``'s own limit)."""

EXPERIMENT_NICE = 10
"""How much lower the experiment's CPU priority is than the console's (the loop first)."""

CANCEL_GRACE_S = 10.0
"""Seconds a cancelled experiment has to shut its rig down before it is killed."""

NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
"""A result directory name a request may give (one path component, no dot first)."""


class BusyError(GuidectlError, RuntimeError):
    """An experiment is already running (the API's 409)."""


class ExperimentKind(enum.StrEnum):
    """What runs."""

    SWEEP = "sweep"
    BENCH = "bench"


class ExperimentStatus(enum.StrEnum):
    """Where an experiment is."""

    RUNNING = "running"
    CANCELLING = "cancelling"
    COMPLETE = "complete"
    FAILED = "failed"
    CANCELLED = "cancelled"


def shipped_scenarios() -> dict[str, Path]:
    """The bench scenarios shipped with ``hil`` (name -> file), found without importing it."""
    spec = importlib.util.find_spec("hil")
    if spec is None or not spec.submodule_search_locations:
        return {}
    root = Path(next(iter(spec.submodule_search_locations))) / "scenarios"
    return {p.stem: p for p in sorted(root.glob("*.toml"))}


# -- request validation (the API's 422) ------------------------------------------------------


def _check_fields(
    body: Any, allowed: Sequence[str], required: Sequence[str] = ()
) -> dict[str, Any]:
    if not isinstance(body, dict):
        raise BadValueError("body must be a JSON object")
    extra = sorted(set(body) - set(allowed))
    if extra:
        raise BadValueError(f"unknown field(s): {', '.join(extra)} (known: {', '.join(allowed)})")
    missing = [k for k in required if k not in body]
    if missing:
        raise BadValueError(f"missing field(s): {', '.join(missing)}")
    return body


def _number(body: Mapping[str, Any], key: str, lo: float, hi: float, integer: bool = False) -> Any:
    v = body[key]
    if (
        isinstance(v, bool)
        or not isinstance(v, int | float)
        or (integer and not isinstance(v, int))
    ):
        raise BadValueError(f"{key} must be {'an integer' if integer else 'a number'} (got {v!r})")
    if not (math.isfinite(v) and lo <= v <= hi):
        raise BadValueError(f"{key} must lie in [{lo:g}, {hi:g}] (got {v!r})")
    return v


def _choice(body: Mapping[str, Any], key: str, choices: Sequence[str]) -> str:
    v = body[key]
    if v not in choices:
        raise BadValueError(f"{key} must be one of {', '.join(choices)} (got {v!r})")
    return str(v)


def _frequencies(body: Mapping[str, Any]) -> list[str]:
    """``--points`` / ``--freqs`` arguments from the request (default: hil's own)."""
    if "points" in body and "freqs" in body:
        raise BadValueError("give points (omega T1) or freqs (Hz), not both")
    key = "points" if "points" in body else "freqs" if "freqs" in body else None
    if key is None:
        return []
    vals = body[key]
    if not isinstance(vals, list) or not 1 <= len(vals) <= MAX_POINTS:
        raise BadValueError(f"{key} must be a list of 1 to {MAX_POINTS} numbers (got {vals!r})")
    signal_name = "OmegaT1" if key == "points" else "FrequencyHz"
    top = get_codec().info("ExciterCommand").signal(signal_name).maximum or math.inf
    for v in vals:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise BadValueError(f"{key}: {v!r} is not a finite number")
        if not MIN_FREQUENCY <= v <= top:
            raise BadValueError(
                f"{key}: {v:g} is outside [{MIN_FREQUENCY:g}, {top:g}] (the exciter's range)"
            )
    return [f"--{key}", ",".join(repr(float(v)) for v in vals)]


_SWEEP_FIELDS = (
    "experiment", "points", "freqs", "cycles", "min_time", "settle", "settle_t1", "noise",
    "seed", "fidelity", "rig", "plot", "name",
)  # fmt: skip


def sweep_args(body: Any) -> list[str]:
    """``hil sweep`` arguments for a request body (all but ``--out``); raise
    :class:`BadValueError` naming what is wrong."""
    b = _check_fields(body, _SWEEP_FIELDS, ["experiment"])
    args = ["sweep", "--experiment", _choice(b, "experiment", SWEEP_EXPERIMENTS)]
    args += _frequencies(b)
    if "cycles" in b:
        args += ["--cycles", str(_number(b, "cycles", 1, 1000, integer=True))]
    for key, hi in (("min_time", 600.0), ("settle", 100.0), ("settle_t1", 100.0)):
        if key in b:
            args += [f"--{key.replace('_', '-')}", repr(float(_number(b, key, 0, hi)))]
    if "seed" in b:
        args += ["--seed", str(_number(b, "seed", 0, 2**32 - 1, integer=True))]
    if "fidelity" in b:
        args += ["--fidelity", _choice(b, "fidelity", FIDELITIES)]
    if "rig" in b:
        args += ["--rig", _choice(b, "rig", list_profiles())]
    for key, flag in (("noise", "--no-noise"), ("plot", "--no-plot")):
        if key in b:
            if not isinstance(b[key], bool):
                raise BadValueError(f"{key} must be true or false (got {b[key]!r})")
            if not b[key]:
                args.append(flag)
    return args + ["--json", "--no-progress"]


def bench_args(body: Any, library: Mapping[str, Path]) -> list[str]:
    """``hil bench`` arguments for a request body (all but ``--out``)."""
    b = _check_fields(body, ("scenarios", "name"), ["scenarios"])
    names = b["scenarios"]
    if not isinstance(names, list) or not names:  # a string is no list: ["splice"], not "splice"
        raise BadValueError(f"scenarios must be a list of scenario names (got {names!r})")
    for n in names:
        if n not in library:
            raise BadValueError(
                f"scenarios: no scenario {n!r} in the library ({', '.join(library)})"
            )
    if len(set(names)) != len(names):
        raise BadValueError("scenarios: each scenario at most once")
    return ["bench", *(str(library[n]) for n in names), "--json"]


# -- one experiment -----------------------------------------------------------------------


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None  # not written yet (it is replaced atomically: never half-written)


def _db(v: Any) -> float | None:
    return 20 * math.log10(v) if isinstance(v, int | float) and v > 0 else None


def _sweep_progress(doc: Any) -> dict[str, Any]:
    if not isinstance(doc, dict):
        return {"points": [], "done": 0}
    points = [
        {
            "index": p.get("index"),
            "wT1": p.get("wT1"),
            "freq_hz": p.get("freq_hz"),
            "mag_db": _db(p.get("mag")),
            "phase_deg": p.get("phase_deg"),
            "theory_mag_db": _db(p.get("theory_mag")),
            "theory_phase_deg": p.get("theory_phase_deg"),
            "err_db": p.get("err_db"),
            "err_deg": p.get("err_deg"),
            "coherence": p.get("coherence"),
            "settled": p.get("settled"),
        }
        for p in doc.get("points", [])
    ]
    header = doc.get("header", {})
    return {
        "points": points,
        "done": len(points),
        "planned": len(header.get("plan", {}).get("frequencies", [])) or None,
        "title": header.get("title"),
        "file_status": doc.get("status"),
    }


def _bench_progress(doc: Any) -> dict[str, Any]:
    scen = doc.get("scenarios", []) if isinstance(doc, dict) else []
    verdicts = [
        {
            "name": s.get("name"),
            "passed": bool(s.get("passed")),
            "checks": [
                {"check": c.get("check"), "passed": c.get("passed"), "detail": c.get("detail")}
                for c in s.get("checks", [])
            ],
            "error": s.get("error"),
        }
        for s in scen
    ]
    return {"verdicts": verdicts, "done": len(verdicts)}


@dataclasses.dataclass
class Experiment:
    """One ``hil`` run started from the console."""

    id: str
    kind: ExperimentKind
    request: dict[str, Any]
    total: int | None
    work: Path
    final: Path
    proc: subprocess.Popen[str] | None = None
    status: ExperimentStatus = ExperimentStatus.RUNNING
    started: float = dataclasses.field(default_factory=time.time)
    ended: float | None = None
    returncode: int | None = None
    error: str | None = None
    summary: dict[str, Any] | None = None

    @property
    def active(self) -> bool:
        """Still running (or shutting down after a cancel)."""
        return self.status in (ExperimentStatus.RUNNING, ExperimentStatus.CANCELLING)

    @property
    def out(self) -> Path | None:
        """The result directory once complete."""
        return self.final if self.status == ExperimentStatus.COMPLETE else None

    def snapshot(self, detail: bool = True) -> dict[str, Any]:
        """JSON-able state; with ``detail`` the points (sweep) or verdicts (bench) so far."""
        out: dict[str, Any] = {
            "id": self.id,
            "kind": str(self.kind),
            "status": str(self.status),
            "request": self.request,
            "total": self.total,
            "started": self.started,
            "ended": self.ended,
            "elapsed_s": (self.ended or time.time()) - self.started,
            "returncode": self.returncode,
            "error": self.error,
            "out": None if self.out is None else str(self.out),
        }
        if not detail:
            return out
        where = self.final if self.status == ExperimentStatus.COMPLETE else self.work
        if self.kind == ExperimentKind.SWEEP:
            out.update(_sweep_progress(_read_json(where / "sweep.json")))
            planned = out.pop("planned", None)
            if out["total"] is None:  # hil's default frequency list
                out["total"] = planned
        else:
            out.update(_bench_progress(_read_json(where / "report.json")))
        return out


class ExperimentManager:
    """Starts, watches and cancels the console's experiments (one at a time).

    Parameters
    ----------
    root : str or Path
        Where results go (created if missing); nothing is written outside it.
    python : str
        The interpreter that runs ``-m hil.cli`` (default this one).
    nice : int
        How much lower the child's CPU priority is.
    """

    def __init__(
        self, root: str | Path, python: str = sys.executable, nice: int = EXPERIMENT_NICE
    ) -> None:
        self.root = Path(root).resolve()
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ConfigError(f"experiments directory {root}: {exc.strerror}") from exc
        for stale in self.root.glob(".*.partial"):  # left by a console that was killed
            shutil.rmtree(stale, ignore_errors=True)
        self.python = python
        self.nice = int(nice)
        self.library = shipped_scenarios()
        self._lock = threading.RLock()  # start() asks for running under it
        self._experiments: dict[str, Experiment] = {}
        self._seq = itertools.count(1)

    # -- queries -----------------------------------------------------------------------
    def get(self, exp_id: str) -> Experiment | None:
        """The experiment of that id, if any."""
        return self._experiments.get(exp_id)

    @property
    def running(self) -> Experiment | None:
        """The active experiment, if any."""
        with self._lock:
            return next((e for e in self._experiments.values() if e.active), None)

    def listing(self) -> dict[str, Any]:
        """What can be started, and every experiment of this console (newest first)."""
        running = self.running
        with self._lock:
            every = list(self._experiments.values())
        return {
            "root": str(self.root),
            "running": None if running is None else running.id,
            "sweep_experiments": list(SWEEP_EXPERIMENTS),
            "scenarios": list(self.library),
            "profiles": list_profiles(),
            "experiments": [e.snapshot(detail=False) for e in reversed(every)],
        }

    # -- control -----------------------------------------------------------------------
    def start(self, kind: ExperimentKind, body: Any) -> Experiment:
        """Validate a request and start its ``hil`` process.

        Raises
        ------
        BadValueError
            For a bad request (nothing started).
        BusyError
            When an experiment is running.
        """
        if kind == ExperimentKind.SWEEP:
            args = sweep_args(body)
            n = len(body.get("points") or body.get("freqs") or []) or None
        else:
            args = bench_args(body, self.library)
            n = len(body["scenarios"])
        with self._lock:
            if (busy := self.running) is not None:
                raise BusyError(f"experiment {busy.id} is running; cancel it or wait")
            exp_id = self._new_id(kind, body.get("name"))
            exp = Experiment(
                exp_id,
                kind,
                dict(body),
                n,
                self.root / f".{exp_id}.partial",
                self.root / exp_id,
            )
            exp.work.mkdir()
            self._experiments[exp_id] = exp
        self._launch(exp, [*args, "--out", str(exp.work)])
        return exp

    def cancel(self, exp_id: str) -> Experiment:
        """Stop a running experiment (SIGTERM: ``hil`` shuts its rig down; then SIGKILL)."""
        exp = self._experiments[exp_id]
        with self._lock:
            if exp.status != ExperimentStatus.RUNNING:
                raise BusyError(f"experiment {exp_id} is {exp.status}, not running")
            exp.status = ExperimentStatus.CANCELLING
        self._signal(exp, signal.SIGTERM)
        threading.Thread(target=self._kill_late, args=(exp,), daemon=True).start()
        return exp

    def shutdown(self, timeout: float = CANCEL_GRACE_S) -> None:
        """Cancel a running experiment and wait for it to end (the console is stopping)."""
        exp = self.running
        if exp is None:
            return
        if exp.status == ExperimentStatus.RUNNING:
            with contextlib.suppress(BusyError):
                self.cancel(exp.id)
        end = time.monotonic() + timeout + 5.0
        while exp.active and time.monotonic() < end:
            time.sleep(0.05)

    # -- internals ---------------------------------------------------------------------
    def _new_id(self, kind: ExperimentKind, name: Any) -> str:
        if name is not None:
            if not isinstance(name, str) or not NAME.fullmatch(name) or name.endswith(".partial"):
                raise BadValueError(
                    f"name must be one plain directory name (letters, digits, '.', '_', '-'; "
                    f"not starting with '.'), got {name!r}"
                )
            if (self.root / name).exists() or any(
                e.final.name == name for e in self._experiments.values()
            ):
                raise BadValueError(f"name {name!r}: {self.root / name} already exists")
            return name
        stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
        while True:
            exp_id = f"{stamp}-{kind}-{next(self._seq)}"
            if not (self.root / exp_id).exists():
                return exp_id

    def _launch(self, exp: Experiment, args: list[str]) -> None:
        cmd = [self.python, "-m", "hil.cli", *args]
        log.info("experiment %s: %s", exp.id, " ".join(cmd))
        try:
            exp.proc = subprocess.Popen(
                cmd,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
                start_new_session=True,  # its own process group: a cancel reaches its rig too
                cwd=exp.work,
            )
        except OSError as exc:
            self._finish(exp, None, "", f"cannot start hil: {exc}")
            return
        with contextlib.suppress(OSError):  # the loop first: the child gets less CPU
            mine = os.getpriority(os.PRIO_PROCESS, 0)
            os.setpriority(os.PRIO_PROCESS, exp.proc.pid, min(19, mine + self.nice))
        threading.Thread(
            target=self._watch, args=(exp,), name=f"experiment-{exp.id}", daemon=True
        ).start()

    def _watch(self, exp: Experiment) -> None:
        assert exp.proc is not None
        out, err = exp.proc.communicate()
        self._finish(exp, exp.proc.returncode, out, err)

    def _finish(self, exp: Experiment, rc: int | None, out: str, err: str) -> None:
        lines = [ln for ln in out.splitlines() if ln.startswith("{")]
        try:
            summary = json.loads(lines[-1]) if lines else None
        except ValueError:
            summary = None
        # hil bench exits 1 when a scenario fails: a complete run with a verdict
        ok = summary is not None and (rc == 0 or (rc == 1 and exp.kind == ExperimentKind.BENCH))
        with self._lock:
            exp.returncode = rc
            exp.summary = summary
            cancelled = exp.status == ExperimentStatus.CANCELLING
            if ok and not cancelled:
                try:
                    os.replace(exp.work, exp.final)  # complete, in one step
                    exp.status = ExperimentStatus.COMPLETE
                except OSError as exc:
                    exp.error = f"cannot move the result to {exp.final}: {exc.strerror}"
                    exp.status = ExperimentStatus.FAILED
            elif cancelled:
                exp.status = ExperimentStatus.CANCELLED
            else:
                tail = [ln for ln in err.strip().splitlines() if ln.strip()]
                exp.error = tail[-1] if tail else f"hil exited with status {rc}"
                exp.status = ExperimentStatus.FAILED
            if exp.status != ExperimentStatus.COMPLETE:
                shutil.rmtree(exp.work, ignore_errors=True)  # absent, not half there
            exp.ended = time.time()
        log.info("experiment %s: %s (exit %s)", exp.id, exp.status, rc)

    @staticmethod
    def _signal(exp: Experiment, sig: int) -> None:
        if exp.proc is not None and exp.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(exp.proc.pid, sig)

    def _kill_late(self, exp: Experiment) -> None:
        assert exp.proc is not None
        try:
            exp.proc.wait(CANCEL_GRACE_S)
        except subprocess.TimeoutExpired:
            log.warning("experiment %s did not stop in %g s: killed", exp.id, CANCEL_GRACE_S)
            self._signal(exp, signal.SIGKILL)
