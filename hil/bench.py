"""Bench testing on the virtual rig: scripted scenarios with expectations and a verdict.

A scenario (:mod:`hil.scenario`: the TOML format, its typed events and checks) is a
plan (:mod:`hil.steps` vocabulary) executed by the one :class:`~hil.runner.Runner`,
so startup / execute / shutdown (actuator stopped, results closed) always run.
:func:`run_bench` starts a fresh virtual rig for each scenario, runs it (lockstep by
default), writes ``report.json`` and one PNG trace per scenario (web error, guide
position, events), and returns the verdicts.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Generator, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from guidectl.atomicio import Opener, atomic_write_text  # noqa: E402
from guidectl.design import design_for_profile  # noqa: E402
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
    controller = design_for_profile(profile).controller()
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


def run_bench(
    scenarios: Iterable[str | Path],
    out: str | Path,
    *,
    link: str | None = None,
    realtime: bool = False,
    profile: str | None = None,
    on_result: Callable[[ScenarioResult], None] | None = None,
    opener: Opener = open,
) -> list[ScenarioResult]:
    """Run scenario files (or directories of them); write ``report.json`` as it goes.

    Every file is written atomically (complete or absent); ``opener`` opens the
    temporary files (default :func:`open`; tests pass one that fails like a full disk).
    Two scenarios with the same name are refused (their traces would collide).
    """
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    for s in scenarios:
        p = Path(s)
        paths.extend(sorted(p.glob("*.toml")) if p.is_dir() else [p])
    parsed = [load_scenario(p) for p in paths]  # all errors before anything runs
    seen: dict[str, str] = {}
    for sc in parsed:
        if sc.name in seen:
            raise ConfigError(
                f"{sc.source}: scenario name {sc.name!r} is also used by {seen[sc.name]}"
            )
        seen[sc.name] = sc.source
        output_path(out_dir, sc.name, ".png")
    results: list[ScenarioResult] = []
    for sc in parsed:
        res = run_scenario(
            sc, out_dir, link=link, realtime=realtime, profile_override=profile, opener=opener
        )
        results.append(res)
        report = {"scenarios": [r.to_dict() for r in results], "out": str(out_dir)}
        atomic_write_text(
            out_dir / "report.json", json.dumps(report, indent=2, default=str), opener=opener
        )
        if on_result is not None:
            on_result(res)
    return results
