"""Bench testing on the virtual rig: scripted scenarios with expectations and a verdict.

A scenario (:mod:`hil.scenario`: the TOML format, its typed events and checks) is a
plan (:mod:`hil.steps` vocabulary) executed by the one :class:`~hil.runner.Runner`,
so startup / execute / shutdown (actuator stopped, results closed) always run.
:func:`run_bench` starts a fresh virtual rig for each scenario, runs it (lockstep by
default), writes ``report.json`` and one PNG trace per scenario (web error, guide
position, events), and returns the verdicts.
"""

from __future__ import annotations

import concurrent.futures
import json
import logging
import multiprocessing
import os
from collections.abc import Callable, Generator, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from guidectl.atomicio import Opener, atomic_write_text  # noqa: E402
from guidectl.design import Design, design_for_profile  # noqa: E402
from guidectl.design.controller import Controller  # noqa: E402
from guidectl.errors import ConfigError, GuidectlError  # noqa: E402
from guidectl.link import open_link  # noqa: E402
from guidectl.link.base import RigLink  # noqa: E402
from guidectl.loop.engine import LoopConfig  # noqa: E402
from guidectl.plots import save_figure  # noqa: E402
from guidectl.rig import load_profile  # noqa: E402
from guidectl.rig.profile import RigProfile  # noqa: E402
from guidectl.rig.virtual import VirtualRig  # noqa: E402
from hil.runner import LoopRecord, LoopRun, Runner  # noqa: E402
from hil.scenario import (  # noqa: E402
    NAME_RE,
    Check,
    Evidence,
    Scenario,
    Script,
    load_scenario,
    shipped_scenarios,
)
from hil.steps import Msg, close_run, open_run, run_loop, save  # noqa: E402

__all__ = [
    "CheckResult",
    "Scenario",
    "ScenarioResult",
    "default_jobs",
    "design_of",
    "evaluate",
    "load_scenario",
    "run_bench",
    "scenario_plan",
    "shipped_scenarios",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CheckResult:
    """One expectation and its outcome."""

    check: str
    passed: bool
    detail: str
    spec: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def of(cls, check: Check, ev: Evidence) -> CheckResult:
        """Judge ``check`` on the evidence."""
        ok, detail = check.judge(ev)
        return cls(check.check, bool(ok), detail, check.spec())

    def to_dict(self) -> dict[str, Any]:
        spec = {
            k: (str(v) if not isinstance(v, int | float | str | bool) else v)
            for k, v in self.spec.items()
        }
        return {"check": self.check, "passed": self.passed, "detail": self.detail, **spec}


@dataclass
class ScenarioResult:
    """A scenario's verdict, the record it was judged on, and its files."""

    name: str
    passed: bool
    checks: list[CheckResult]
    record: LoopRecord | None
    trace: str | None = None
    error: str | None = None
    link_rejected: int = 0

    def to_dict(self) -> dict[str, Any]:
        """The entry of ``hil bench --json``."""
        return {
            "name": self.name,
            "passed": self.passed,
            "checks": [c.to_dict() for c in self.checks],
            "trace": self.trace,
            "error": self.error,
            "events": [] if self.record is None else self.record.events,
        }


def evaluate(
    sc: Scenario, rec: LoopRecord, rate_hz: float, link_rejected: int
) -> list[CheckResult]:
    """Judge a loop record (its command limits included) against the expectations."""
    ev = Evidence(rec, rate_hz, sc.duration, link_rejected)
    return [CheckResult.of(c, ev) for c in sc.expect]


def scenario_plan(
    sc: Scenario,
    loop_config: LoopConfig,
    controller: Controller,
    *,
    speed: float,
    tension: float,
) -> Generator[Msg, Any, LoopRecord]:
    """The scenario as a plan: header, the guide loop with the script, the record.

    ``speed`` and ``tension`` are the web's at the start (the script changes them).
    """
    yield open_run(
        {
            "kind": "hil bench",
            "scenario": sc.name,
            "description": sc.description,
            "source": sc.source,
            "duration_s": sc.duration,
            "rig": sc.profile,
            "noise": sc.noise,
            "disturbance": sc.disturbance,
        }
    )
    script = Script(sc.events, speed, tension)
    rec: LoopRecord = yield run_loop(LoopRun(controller, loop_config, sc.duration, script))
    yield save({"scenario": sc.name, "cycles": int(rec.t.size), "events": len(rec.events)})
    yield close_run("complete")
    return rec


def output_path(out: Path, name: str, suffix: str) -> Path:
    """``out/name+suffix``, refused unless it stays inside ``out``.

    Raises
    ------
    ConfigError
        If ``name`` is not a plain file name or the path would leave ``out``.
    """
    if not NAME_RE.fullmatch(name):
        raise ConfigError(f"output name {name!r} is not a plain file name")
    base = out.resolve()
    path = (base / f"{name}{suffix}").resolve()
    if path.parent != base:
        raise ConfigError(f"output {name + suffix!r} would be written outside {out}")
    return path


def _trace(res: ScenarioResult, sc: Scenario, path: Path, opener: Opener = open) -> str:
    rec = res.record
    assert rec is not None
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(8, 5.5))
    ax1.plot(rec.t, rec.error * 1e3, lw=0.8, label="web error at the sensor")
    ax1.set_ylabel("error (mm)")
    ax2.plot(rec.t, rec.command * 1e3, lw=0.8, label="stroke command")
    ax2.plot(rec.t, rec.stroke * 1e3, lw=0.8, label="slider stroke")
    ax2.set_ylabel("guide (mm)")
    ax2.set_xlabel("time (s)")
    for ev in rec.events:
        for ax in (ax1, ax2):
            ax.axvline(ev["t"], color="r", lw=0.6, alpha=0.6)
        ax1.annotate(
            ev["name"],
            (ev["t"], 0),
            xycoords=("data", "axes fraction"),
            rotation=90,
            fontsize=7,
            va="bottom",
            color="r",
        )
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    verdict = "PASS" if res.passed else "FAIL"
    ax1.set_title(f"{sc.name}: {verdict}")
    fig.tight_layout()
    save_figure(fig, path, dpi=100, opener=opener)
    return str(path)


BenchPlan = Generator[Msg, Any, LoopRecord]


def _run_inproc(
    sc: Scenario, profile: RigProfile, plan: BenchPlan, kind: str = "inproc"
) -> tuple[LoopRecord, int]:
    """The scenario on the virtual rig in this process (lockstep; ``inproc``, codec-free,
    the default, or ``inproc-codec``)."""
    from firmware_sim.inproc import open_inproc_rig  # the virtual rig, as the CLI starts it

    disturbances: bool | list[str] = (
        sc.disturbance if isinstance(sc.disturbance, bool) else list(sc.disturbance)
    )
    with open_inproc_rig(
        profile,
        seed=1,
        fidelity=sc.fidelity,
        noise=sc.noise,
        disturbances=disturbances,
        kind=kind,
    ) as ip:
        runner = Runner(ip.link, profile, clock="lockstep", stepper=ip.clock.stepper)
        rec: LoopRecord = runner.run(plan)
        return rec, sum(ip.link.stats.rx_rejected.values())


def _rig_args(sc: Scenario) -> list[str]:
    """``firmware-sim`` options for the scenario's rig."""
    extra = ["--seed", "1"]
    if not sc.noise:
        extra.append("--no-noise")
    if sc.disturbance is False:
        extra.append("--no-disturbance")
    elif isinstance(sc.disturbance, list):
        extra += ["--disturbances", ",".join(sc.disturbance)]
    return extra


def _run_subprocess(
    sc: Scenario,
    profile: RigProfile,
    plan: BenchPlan,
    link: str,
    realtime: bool,
    profile_override: str | None,
) -> tuple[LoopRecord, int]:
    """The scenario on a firmware-sim subprocess through ``link``."""
    clock = "realtime" if realtime else "lockstep"
    with VirtualRig(
        link,
        rig=profile_override or sc.profile,
        clock=clock,
        fidelity=sc.fidelity,
        extra_args=_rig_args(sc),
    ) as rig:
        lc = rig.link_config()
        kind = lc.pop("kind")
        links: list[RigLink] = []

        def factory() -> RigLink:
            new = open_link(kind, **lc)
            links.append(new)
            return new

        runner = Runner(factory(), profile, clock=clock, link_factory=factory)
        try:
            rec: LoopRecord = runner.run(plan)
            return rec, sum(sum(ln.stats.rx_rejected.values()) for ln in links)
        finally:
            for ln in links:
                ln.shutdown()


def run_scenario(
    sc: Scenario,
    out: Path,
    *,
    link: str | None = None,
    realtime: bool = False,
    profile_override: str | None = None,
    opener: Opener = open,
) -> ScenarioResult:
    """Run one scenario on a fresh virtual rig; write its trace; return the verdict.

    ``opener`` opens the trace's temporary file (see :func:`guidectl.plots.save_figure`).
    """
    trace_path = output_path(out, sc.name, ".png")
    if link is None:  # in lockstep the virtual rig runs in this process by default
        link = "socketcand" if realtime else "inproc"
    if link in ("inproc", "inproc-codec") and realtime:
        raise ConfigError("the in-process virtual rig runs in lockstep only")
    profile = load_profile(profile_override or sc.profile)
    controller = design_of(profile).controller()
    cfg = LoopConfig(**{"sensor_timeout": profile.sensors_timeout, **sc.loop})
    plan = scenario_plan(
        sc, cfg, controller, speed=profile.machine_speed, tension=profile.machine_tension
    )
    try:
        if link in ("inproc", "inproc-codec"):
            rec, rejected = _run_inproc(sc, profile, plan, link)
        else:
            rec, rejected = _run_subprocess(sc, profile, plan, link, realtime, profile_override)
    except (GuidectlError, OSError) as exc:
        log.error("scenario %s could not run: %s", sc.name, exc)
        return ScenarioResult(sc.name, False, [], None, error=str(exc))
    checks = evaluate(sc, rec, cfg.rate_hz, rejected)
    res = ScenarioResult(
        sc.name, all(c.passed for c in checks), checks, rec, link_rejected=rejected
    )
    res.trace = _trace(res, sc, trace_path, opener)
    return res


_DESIGNS: dict[RigProfile, Design] = {}
"""The designs made in this process, per profile (a bench run designs each rig once)."""


def design_of(profile: RigProfile) -> Design:
    """The controller design of ``profile``, made once per process and profile.

    Every scenario takes a fresh :meth:`~guidectl.design.Design.controller` from it, so
    no controller state carries from one scenario to the next.
    """
    design = _DESIGNS.get(profile)
    if design is None:
        design = _DESIGNS[profile] = design_for_profile(profile)
    return design


def _scenario_files(scenarios: Iterable[str | Path]) -> list[Scenario]:
    """Parse every scenario (all errors before anything runs); refuse a name used twice."""
    paths: list[Path] = []
    for s in scenarios:
        p = Path(s)
        paths.extend(sorted(p.glob("*.toml")) if p.is_dir() else [p])
    parsed = [load_scenario(p) for p in paths]
    seen: dict[str, str] = {}
    for sc in parsed:
        if sc.name in seen:
            raise ConfigError(
                f"{sc.source}: scenario name {sc.name!r} is also used by {seen[sc.name]}"
            )
        seen[sc.name] = sc.source
    return parsed


def default_jobs(count: int, realtime: bool) -> int:
    """Processes a bench run uses by default: one per core (at most one per scenario) in
    lockstep, one in real time (parallel timing-true runs would disturb each other's
    timing), one where processes cannot be forked."""
    if realtime or "fork" not in multiprocessing.get_all_start_methods():
        return 1
    return max(1, min(count, os.cpu_count() or 1))


_POOL_JOBS: Sequence[tuple[Scenario, dict[str, Any]]] = ()
"""The scenarios of the running parallel bench (inherited by the forked workers)."""


def _pool_run(index: int) -> ScenarioResult:
    sc, kwargs = _POOL_JOBS[index]
    return run_scenario(sc, **kwargs)


def _run_parallel(
    parsed: Sequence[Scenario], kwargs: dict[str, Any], jobs: int
) -> Iterable[tuple[int, ScenarioResult]]:
    """``(index, result)`` of every scenario as it finishes, on ``jobs`` forked processes.

    The designs are made here first (once per profile) and inherited by the workers with
    the scenarios, so nothing but the results is pickled; the longest scenarios start
    first. Each scenario runs exactly as :func:`run_scenario` runs it serially (its own
    rig, seed 1, a fresh controller from the same design), so the results are the same.
    """
    global _POOL_JOBS
    override = kwargs.get("profile_override")
    for sc in parsed:  # designing takes seconds: once, before the workers fork
        design_of(load_profile(override or sc.profile))
    _POOL_JOBS = [(sc, kwargs) for sc in parsed]
    order = sorted(range(len(parsed)), key=lambda i: -parsed[i].duration)
    ctx = multiprocessing.get_context("fork")
    try:
        with concurrent.futures.ProcessPoolExecutor(jobs, mp_context=ctx) as pool:
            futures = {pool.submit(_pool_run, i): i for i in order}
            try:
                for fut in concurrent.futures.as_completed(futures):
                    yield futures[fut], fut.result()
            finally:
                for fut in futures:
                    fut.cancel()
    finally:
        _POOL_JOBS = ()


def run_bench(
    scenarios: Iterable[str | Path],
    out: str | Path,
    *,
    link: str | None = None,
    realtime: bool = False,
    profile: str | None = None,
    on_result: Callable[[ScenarioResult], None] | None = None,
    opener: Opener = open,
    jobs: int | None = None,
) -> list[ScenarioResult]:
    """Run scenario files (or directories of them); write ``report.json`` as it goes.

    Every file is written atomically (complete or absent); ``opener`` opens the
    temporary files (default :func:`open`; tests pass one that fails like a full disk).
    Two scenarios with the same name are refused (their traces would collide).

    ``jobs`` scenarios run at a time, each in a forked process (default
    :func:`default_jobs`: one per core in lockstep, one in real time); the results are
    those of a serial run (``jobs=1``), returned in the order of ``scenarios``, and
    ``report.json`` lists the finished ones in that order. ``on_result`` is called in
    this process as each scenario finishes.

    Raises
    ------
    ConfigError
        A bad scenario file, a name used twice, or ``jobs`` < 1.
    """
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    parsed = _scenario_files(scenarios)
    for sc in parsed:
        output_path(out_dir, sc.name, ".png")
    if jobs is None:
        jobs = default_jobs(len(parsed), realtime)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"jobs must be an integer >= 1 (got {jobs!r})")
    kwargs: dict[str, Any] = {
        "out": out_dir,
        "link": link,
        "realtime": realtime,
        "profile_override": profile,
        "opener": opener,
    }
    finished: dict[int, ScenarioResult] = {}
    stream: Iterable[tuple[int, ScenarioResult]] = (
        _run_parallel(parsed, kwargs, min(jobs, len(parsed)))
        if jobs > 1 and len(parsed) > 1
        else ((i, run_scenario(sc, **kwargs)) for i, sc in enumerate(parsed))
    )
    for i, res in stream:
        finished[i] = res
        done = [finished[k] for k in sorted(finished)]
        report = {"scenarios": [r.to_dict() for r in done], "out": str(out_dir)}
        atomic_write_text(
            out_dir / "report.json", json.dumps(report, indent=2, default=str), opener=opener
        )
        if on_result is not None:
            on_result(res)
    return [finished[i] for i in range(len(parsed))]
