"""The ``hil`` command: experiments against a real or virtual rig.

``hil sweep``   stepped-sine sweeps (thesis §4.7: fixed roller, steering guide; and the
                closed guide loop), results point by point, ``--resume``, Bode PNG;
``hil fit``     KL, T1 (L/L1) from a measured sweep, with confidence intervals;
``hil reproduce`` the §4.7 verification on the virtual rig, figures and summary;
``hil bench``   bench-test scenarios on the virtual rig: verdicts, report, traces.

Units at this edge: amplitudes in mm, frequencies as omega T1 or Hz; SI inside.
"""

from __future__ import annotations

import argparse
import math
import signal
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from guidectl.cli.common import (
    add_common_options,
    emit_json,
    int_range,
    port_number,
    run_main,
    seed_value,
)
from guidectl.errors import ConfigError, ExperimentError
from guidectl.rig import list_profiles
from hil import autotune
from hil.campaign import add_campaign_parser
from hil.experiments import DEFAULT_PROFILES, sweep
from hil.fit import fit_sweep
from hil.kinds import Experiment, Lock
from hil.plans import SweepSettings
from hil.progress import ProgressBar
from hil.reproduce import ITEMS, reproduce
from hil.sweep_results import ResultWriter, SweepResult

__all__ = ["build_parser", "main"]

MM = 1e-3


def _floats(text: str) -> list[float]:
    try:
        vals = [float(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated numbers, got {text!r}"
        ) from None
    if not vals or not all(math.isfinite(v) and v > 0 for v in vals):
        raise argparse.ArgumentTypeError(f"expected positive numbers, got {text!r}")
    return vals


def _add_sweep(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep",
        help="stepped-sine sweep (fixed-roller, steering-guide, closed-loop)",
        description="Measure a frequency response like a frequency-response analyser: per "
        "point settle, integrate over whole cycles (single-bin DFT), check distortion, noise "
        "and coherence; save every point as it finishes (sweep.json, points.csv) and draw "
        "bode.png. With no --link the virtual rig runs in this process, in lockstep "
        "(--virtual-link socketcand|slcan|serial starts firmware-sim in its own).",
        epilog="defaults with no --rig: "
        + ", ".join(f"{k} on {v}" for k, v in DEFAULT_PROFILES.items())
        + f". Shipped profiles: {', '.join(list_profiles())}.",
    )
    add_common_options(p)
    p.add_argument("--experiment", required=True, choices=[e.value for e in Experiment])
    p.add_argument("--rig", help="rig profile: shipped name or TOML path")
    fq = p.add_mutually_exclusive_group()
    fq.add_argument(
        "--points", type=_floats, help="omega T1 points, e.g. 0.25,0.5,1,2,4,8 (the default)"
    )
    fq.add_argument("--freqs", type=_floats, help="frequencies in Hz instead, e.g. 0.1,0.5,2")
    p.add_argument("--out", required=True, type=Path, help="result directory")
    p.add_argument("--json", action="store_true", help="end with one JSON line on stdout")
    p.add_argument("--resume", action="store_true", help="continue the sweep stored in --out")
    p.add_argument("--realtime", action="store_true", help="virtual rig in real time")
    p.add_argument(
        "--fidelity",
        choices=["machine", "first", "second", "numeric"],
        default="second",
        help="the virtual rig's plant: the thesis' ideal models (second, the default) or "
        "machine (its truth drawn off the nominal profile with --seed, as `hil fit` meets it)",
    )
    p.add_argument(
        "--noise",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the virtual rig's sensor noise (default on)",
    )
    p.add_argument(
        "--disturbance", action="store_true", help="keep the virtual rig's disturbance program"
    )
    p.add_argument("--seed", type=seed_value, default=0, help="the virtual rig's noise seed")
    p.add_argument(
        "--virtual-link",
        choices=["inproc", "inproc-codec", "socketcand", "slcan", "serial"],
        help="the virtual rig in this process (inproc: codec-free, the default in lockstep; "
        "inproc-codec: every frame through cantools) or a firmware-sim subprocess on "
        "socketcand (the default with --realtime), slcan or serial",
    )
    _add_measurement_options(p)
    _add_real_rig_options(p)
    p.add_argument("--no-plot", action="store_true", help="do not draw bode.png")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=sweep_command)


def _add_measurement_options(p: argparse.ArgumentParser) -> None:
    """``hil sweep``'s measurement options (:class:`~hil.plans.SweepSettings`)."""
    d = SweepSettings()
    m = p.add_argument_group("measurement")
    m.add_argument("--cycles", type=int, help=f"integration cycles per point (default {d.cycles})")
    m.add_argument(
        "--min-time", type=float, help=f"shortest integration window, s (default {d.min_time:g})"
    )
    m.add_argument(
        "--settle", type=float, help=f"settling periods per point (default {d.settle_cycles:g})"
    )
    m.add_argument(
        "--settle-t1", type=float, help=f"... but at least this many T1 (default {d.settle_T1:g})"
    )
    m.add_argument(
        "--level", type=float, help=f"auto-level output target, mm (default {d.level / MM:g})"
    )
    m.add_argument("--amplitude", type=float, help="fixed excitation amplitude, mm (no auto-level)")
    m.add_argument("--min-amplitude", type=float, help=f"mm (default {d.min_amplitude / MM:g})")
    m.add_argument("--max-amplitude", type=float, help=f"mm (default {d.max_amplitude / MM:g})")
    m.add_argument(
        "--linearity",
        type=float,
        help="repeat each point at this fraction of its amplitude (e.g. 0.5)",
    )
    m.add_argument(
        "--lock",
        choices=[k.value for k in Lock],
        help="who locks omega T1 to the measured speed (default host)",
    )
    m.add_argument("--retries", type=int, help=f"re-measurements per point (default {d.retries})")


def _add_real_rig_options(p: argparse.ArgumentParser) -> None:
    """``hil sweep --link ...``: a real rig instead of the virtual one."""
    r = p.add_argument_group("a real rig (instead of the virtual one)")
    r.add_argument("--link", choices=["can", "serial"], help="python-can or serial link")
    r.add_argument("--interface", help="python-can interface (socketcan, pcan, slcan, ...)")
    r.add_argument("--channel", help="python-can channel")
    r.add_argument(
        "--bitrate",
        type=int_range(5_000, 1_000_000, why="classic CAN runs at 5 kbit/s to 1 Mbit/s"),
        help="CAN bitrate",
    )
    r.add_argument("--host", help="socketcand host")
    r.add_argument("--port", type=port_number, help="socketcand port")
    r.add_argument("--url", help="pyserial URL for --link serial")


def _settings(args: argparse.Namespace) -> SweepSettings | None:
    given: dict[str, Any] = {}
    pairs = {
        "cycles": ("cycles", 1.0),
        "min_time": ("min_time", 1.0),
        "settle": ("settle_cycles", 1.0),
        "settle_t1": ("settle_T1", 1.0),
        "level": ("level", MM),
        "amplitude": ("amplitude", MM),
        "min_amplitude": ("min_amplitude", MM),
        "max_amplitude": ("max_amplitude", MM),
        "linearity": ("linearity", 1.0),
        "lock": ("lock", None),
        "retries": ("retries", 1.0),
    }
    for arg, (name, scale) in pairs.items():
        v = getattr(args, arg)
        if v is not None:
            given[name] = v if scale is None or scale == 1.0 else v * scale
    if not given:
        return None
    return SweepSettings(**given)


def _link_config(args: argparse.Namespace) -> dict[str, Any] | None:
    if args.link is None:
        for opt in ("interface", "channel", "bitrate", "host", "port", "url"):
            if getattr(args, opt) is not None:
                raise ConfigError(f"--{opt} is for a real rig: give --link too")
        return None
    if args.realtime:
        raise ConfigError("--realtime is for the virtual rig (a real rig always is)")
    if args.link == "serial":
        if not args.url:
            raise ConfigError("--link serial needs --url")
        return {"kind": "serial", "url": args.url}
    cfg: dict[str, Any] = {"kind": "can"}
    for k in ("interface", "channel", "bitrate", "host", "port"):
        if (v := getattr(args, k)) is not None:
            cfg[k] = v
    if cfg.get("interface") == "slcan":
        cfg.setdefault("sleep_after_open", 0)
    return cfg


def _on_sigterm(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


def sweep_command(args: argparse.Namespace) -> int:
    """``hil sweep``."""
    settings = _settings(args)
    link = _link_config(args)
    if args.resume and ResultWriter.load(args.out) is None:
        raise ConfigError(
            f"--resume: {args.out} holds no sweep to continue (no sweep.json); "
            "drop --resume to start one"
        )
    bar = None if args.no_progress else ProgressBar()
    old = signal.signal(signal.SIGTERM, _on_sigterm)  # a kill also shuts the rig down
    try:
        result = sweep(
            args.experiment,
            args.out,
            rig=args.rig,
            points=args.points,
            freqs=args.freqs,
            settings=settings,
            link=link,
            clock="realtime" if args.realtime else "lockstep",
            fidelity=args.fidelity,
            noise=args.noise,
            disturbance=args.disturbance,
            seed=args.seed,
            virtual_link=args.virtual_link,
            resume=args.resume,
            progress=bar,
            plot=not args.no_plot,
        )
    finally:
        signal.signal(signal.SIGTERM, old)
        if bar is not None:
            bar.close()
    if args.json:
        emit_json(result.summary())
    else:
        _print_sweep(result)
    return 0


def _fmt(v: Any, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def _print_sweep(result: SweepResult) -> None:
    what = {
        Experiment.CLOSED_LOOP: "loop gain L",
        Experiment.STEERING_GUIDE: "Y_L/Z",
        Experiment.FIXED_ROLLER: "Y_L/Y_0",
    }.get(Experiment.parse(result.experiment))
    print(f"{result.experiment}: {what}, {len(result)} points, {result.status}; {result.out}")
    print(
        f"{'wT1':>7} {'f Hz':>8} {'|H| dB':>8} {'deg':>8} {'theory dB':>9} {'deg':>8} "
        f"{'err dB':>7} {'err deg':>7} {'THD %':>6} {'coh':>8} {'A mm':>6} {'cyc':>4}"
    )
    for p in result.points:
        mag = p.get("mag")
        th = p.get("theory_mag")
        print(
            f"{_fmt(p.get('wT1'), '7.3f')} {_fmt(p.get('freq_hz'), '8.4f')} "
            f"{_fmt(None if not mag else 20 * math.log10(mag), '8.3f')} "
            f"{_fmt(p.get('phase_deg'), '8.2f')} "
            f"{_fmt(None if not th else 20 * math.log10(th), '9.3f')} "
            f"{_fmt(p.get('theory_phase_deg'), '8.2f')} {_fmt(p.get('err_db'), '7.3f')} "
            f"{_fmt(p.get('err_deg'), '7.2f')} "
            f"{_fmt(None if p.get('thd') is None else 100 * p['thd'], '6.2f')} "
            f"{_fmt(p.get('coherence'), '8.6f')} "
            f"{_fmt(None if p.get('amplitude_m') is None else p['amplitude_m'] / MM, '6.3f')} "
            f"{_fmt(p.get('cycles'), '4d')}"
        )
    rig = result.header.get("rig", {})
    if rig:
        print(
            f"rig {rig.get('name')}: KL {_fmt(rig.get('KL'), '.4g')}, T1 "
            f"{_fmt(rig.get('T1_s'), '.4g')} s, L/L1 {_fmt(rig.get('L_over_L1'), '.4g')}, "
            f"V {_fmt(rig.get('speed_m_s'), '.4g')} m/s, T {_fmt(rig.get('tension_N'), '.4g')} N"
            f" ({rig.get('values', '')})"
        )


def _add_fit(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "fit",
        help="fit KL, T1 (L/L1) to a measured sweep",
        description="Least-squares fit of the second-order theory (Eq. 4.2.7 / 4.4.4) to a "
        "sweep's complex response, with confidence intervals from the Jacobian, and what the "
        "fit implies: E*I from KL and the tension, the web speed from T1 and the span.",
    )
    add_common_options(p)
    p.add_argument("dir", type=Path, help="a sweep's result directory")
    p.add_argument("--shear", action="store_true", help="also fit nT/AG")
    p.add_argument(
        "--skew",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="fit a channel timing skew (nuisance parameter; default on)",
    )
    p.add_argument("--order", type=int, choices=[1, 2], default=2, help="theory order")
    p.add_argument("--confidence", type=float, default=0.95, help="confidence level")
    p.add_argument("--json", action="store_true", help="one JSON line on stdout")
    p.set_defaults(func=fit_command)


def fit_command(args: argparse.Namespace) -> int:
    """``hil fit``."""
    if not (math.isfinite(args.confidence) and 0 < args.confidence < 1):
        raise ConfigError(f"--confidence must lie in (0, 1), e.g. 0.95 (got {args.confidence:g})")
    try:  # a missing or unreadable result is the user's input: exit 2, not 1
        if ResultWriter.load(args.dir) is None:
            raise ConfigError(f"{args.dir}: no sweep.json here (give a sweep's --out directory)")
    except ExperimentError as exc:
        raise ConfigError(str(exc)) from None
    fit = fit_sweep(
        args.dir, shear=args.shear, skew=args.skew, order=args.order, confidence=args.confidence
    )
    if args.json:
        emit_json(fit.to_dict())
        return 0
    pct = round(100 * fit.confidence)
    print(
        f"{fit.experiment}: order-{fit.order} fit to {fit.points} points (dof {fit.dof}); rms "
        f"misfit {fit.rms_db:.4f} dB, {fit.rms_deg:.3f} deg; {fit.message}"
    )
    print(
        f"{'parameter':<10} {'value':>12} {'std':>10} {f'{pct}% interval':>25} "
        f"{'truth':>10} {'error':>8}"
    )
    for p in fit.parameters.values():
        err = p.rel_error
        print(
            f"{p.name:<10} {p.value:12.6g} {p.std:10.3g} "
            f"{f'[{p.ci[0]:.6g}, {p.ci[1]:.6g}]':>25} {_fmt(p.truth, '10.6g')} "
            f"{'-' if err is None else f'{100 * err:+.2f} %':>8}"
        )
    for name, q in fit.implied.items():
        exp = q.get("expected")
        extra = "" if exp is None else f"  (rig: {exp:.6g})"
        std = q.get("std")
        sd = "" if std is None or not math.isfinite(std) else f" +- {std:.3g}"
        print(f"implied {name}: {q['value']:.6g}{sd}{extra}")
    return 0


def _add_reproduce(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reproduce",
        help="the thesis' §4.7 verification on the virtual rig, from one command",
        description="Fixed roller at KL = 9.6 and 2 (Fig. 4.7.4), oversteering and "
        "understeering guide (Figs. 4.7.7, 4.7.8), the numeric web model against the "
        "second-order theory, the closed guide loop against its design; fits; figures and "
        "summary.md in --out.",
    )
    add_common_options(p)
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument(
        "--noise",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the rigs' sensor noise (default on)",
    )
    p.add_argument("--points", type=_floats, help="omega T1 points (default 0.25 ... 8)")
    p.add_argument("--items", help="comma-separated subset of: " + ", ".join(i.key for i in ITEMS))
    p.add_argument("--json", action="store_true", help="end with the summary as one JSON line")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=reproduce_command)


def reproduce_command(args: argparse.Namespace) -> int:
    """``hil reproduce``."""
    bar = None if args.no_progress else ProgressBar()
    items = None if args.items is None else [k for k in args.items.split(",") if k]
    old = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        summary = reproduce(
            args.out, noise=args.noise, points=args.points, items=items, progress=bar
        )
    finally:
        signal.signal(signal.SIGTERM, old)
        if bar is not None:
            bar.close()
    if args.json:
        emit_json(summary)
    else:
        print((args.out / "summary.md").read_text(encoding="utf-8"))
    return 0


def bench_command(args: argparse.Namespace) -> int:
    """``hil bench``: run scenarios, print the pass/fail table, exit 0 only if all pass."""
    from hil.bench import load_scenario, run_bench, shipped_scenarios

    library = {p.stem: p for p in shipped_scenarios()}
    targets = []
    for t in args.scenarios or [str(p) for p in library.values()]:
        if not Path(t).exists() and t.removesuffix(".toml") in library:
            t = str(library[t.removesuffix(".toml")])  # a scenario of the library, by name
        targets.append(t)
    for t in targets:  # parse everything first: a typo fails before anything runs
        p = Path(t)
        if p.is_dir():
            found = sorted(p.glob("*.toml"))
            if not found:
                raise ConfigError(f"{p}: a directory of scenarios, but it holds no *.toml")
            for f in found:
                load_scenario(f)
        elif not p.exists():
            raise ConfigError(
                f"no scenario file or directory {t!r}, and no scenario of that name in the "
                f"library ({', '.join(library)})"
            )
        else:
            load_scenario(p)
    if args.link in ("inproc", "inproc-codec") and args.realtime:
        raise ConfigError(f"--link {args.link} runs in lockstep only (drop --realtime)")
    if args.jobs is not None and args.jobs < 1:
        raise ConfigError(f"--jobs must be >= 1 (got {args.jobs})")

    def row(res: Any) -> None:
        if args.json:
            return
        mark = "PASS" if res.passed else "FAIL"
        print(f"{mark}  {res.name}", flush=True)
        for c in res.checks:
            print(f"      {'ok ' if c.passed else 'BAD'} {c.check:20s} {c.detail}", flush=True)
        if res.error:
            print(f"      error: {res.error}", flush=True)

    results = run_bench(
        targets,
        args.out,
        link=args.link,
        realtime=args.realtime,
        profile=args.rig,
        on_result=row,
        jobs=args.jobs,
    )
    passed = sum(r.passed for r in results)
    if args.json:
        emit_json(
            {
                "scenarios": [
                    {
                        "name": r.name,
                        "passed": r.passed,
                        "checks": [c.to_dict() for c in r.checks],
                        "trace": r.trace,
                    }
                    for r in results
                ],
                "out": str(args.out),
            }
        )
    else:
        print()
        print(f"{'scenario':24s} {'verdict':7s} checks")
        for r in results:
            ok = sum(c.passed for c in r.checks)
            verdict = "PASS" if r.passed else "FAIL"
            print(f"{r.name:24s} {verdict:7s} {ok}/{len(r.checks)}" + (" (error)" * bool(r.error)))
        print(f"{passed}/{len(results)} scenarios passed; report {Path(args.out) / 'report.json'}")
    return 0 if passed == len(results) else 1


def build_parser() -> argparse.ArgumentParser:
    """Build the ``hil`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="hil",
        description="Automated frequency-response sweeps (thesis §4.7) and bench-test "
        "scenarios against a real rig or the virtual rig (firmware-sim).",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    _add_sweep(sub)
    _add_fit(sub)
    _add_reproduce(sub)
    autotune.add_parser(sub)
    b = sub.add_parser(
        "bench",
        help="run bench-test scenarios on the virtual rig (pass/fail, report, traces)",
        description="Run scenario files (TOML; see hil/scenario.py for the format) or directories "
        "of them against a fresh virtual rig each, through the real link; print a pass/fail "
        "table, write report.json and a PNG trace per scenario. With no SCENARIO the shipped "
        "library runs. Exit code 0 only when every scenario passes.",
    )
    b.add_argument(
        "scenarios",
        nargs="*",
        metavar="SCENARIO",
        help="a scenario file, a directory of them, or a library scenario's name "
        "(e.g. sensor-silence); none: the whole library",
    )
    b.add_argument("--rig", help="rig profile overriding the scenarios' own")
    b.add_argument(
        "--link",
        choices=["inproc", "inproc-codec", "socketcand", "slcan", "serial"],
        help="the virtual rig in this process (inproc: codec-free, the default in lockstep; "
        "inproc-codec: every frame through cantools) or a firmware-sim subprocess on "
        "socketcand (the default with --realtime), slcan or serial",
    )
    b.add_argument("--realtime", action="store_true", help="timing-true run (default lockstep)")
    b.add_argument("--out", type=Path, default=Path("bench-out"), help="report directory")
    b.add_argument(
        "--jobs",
        type=int,
        help="scenarios run at a time, each in its own process (default: one per core in "
        "lockstep, 1 with --realtime); the results are those of --jobs 1",
    )
    b.add_argument("--json", action="store_true", help="end with one JSON line")
    add_common_options(b)
    b.set_defaults(func=bench_command)
    add_campaign_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``hil``."""
    return run_main(build_parser(), argv, lambda args: args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
