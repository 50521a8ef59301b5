"""The controller table: design, simc-pi and zn-pid on the same rig, seeds and disturbance.

Each case is one call of :func:`run_case` ``(profile, controller, seed, duration) ->
metrics``; the table is the mean over the seeds. Columns: measured p99 / max of the
guiding error (µm), its IAE (mm·s), the share of cycles in which the slider moved at
its rate limit (from the logged stroke), and the *true* web error (p99 / max / IAE) --
the last only when the path used can see the true web (see :data:`PATH`).

Paths (``--path``):

``rig`` (default): the honest virtual rig (``--fidelity machine``: the numeric web with
web mass, a real drive, lagging heads, a truth drawn from the profile's tolerances by the
seed, strict firmware) in this process, in lockstep, and
:class:`guidectl.loop.engine.GuideLoop` -- what ``guidectl run --lockstep --seed N
--json`` does; the true error comes from the rig's ``SimTruth``.

``model`` (:func:`run_case_model`, an estimate, not a measurement): the run-time
:class:`~guidectl.design.Controller` against the *linear* discrete loop plant of a
parameter draw at the corner of the tolerance box (modulus +10 %, thickness -5 %,
tension -10 %, servo corner -20 %), with the profile's default disturbance (through
the error-input guide's lag) and white sensor noise on heads 1 and 3. It sees the true
web, the upstream head (so ``design`` runs with feed-forward; ``design-noff`` without),
and the commanded stroke rate (``at rate lim`` = share of cycles the linear servo is
asked for more than ``servo.max_rate``), but none of the rig's nonlinearity.

Scoring: the true error carries the heads' drawn mounting offsets (``sensors.mounting_offset``,
up to 50 um per head, drawn by the seed): the loop guides the *measured* edge to the guide
point, so the web settles ``-offset`` away from it, and no controller can see that. The
offset is the same for every controller on the same seed (the same truth draw), so the
comparison is scored on the true error **about its run mean** (``true-mean p99``); the raw
true p99 (offset included) is printed beside it, and so is the mean (``true bias``).

Controllers: ``design``, ``design-noff`` (without feed-forward), ``simc-pi``, ``zn-pid``;
a suffix ``@centre`` guides on the mean of heads 3 and 4 (centre guiding, the fused
exiting-span heads) instead of head 3 alone -- its true error is then the web centre's.

Usage::

    nice -n 5 python benchmarks/controller_table.py --seconds 60 --seeds 1-5 --jobs 2
    python benchmarks/controller_table.py --profile shelton1968-oversteer --seeds 1
"""

from __future__ import annotations

import argparse
import csv
import json
import logging
import math
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from guidectl.design import design_for_profile
from guidectl.loop.config import GuideSource
from guidectl.loop.engine import LOG_COLUMNS, GuideLoop, LoopConfig
from guidectl.loop.recorder import CycleLog
from guidectl.rig import load_profile

log = logging.getLogger("controller_table")

PATH = "rig"
CONTROLLERS = ("design", "design-noff", "simc-pi", "zn-pid", "design@centre", "simc-pi@centre")
"""``design-noff``: the design without its feed-forward from the upstream head; ``@centre``:
guided on the mean of the two exiting-span heads."""
PROFILES = ("shelton1968", "shelton1968-oversteer")
"""The default rig and the oversteering rig of the thesis' section 4.7."""


def _read_log(path: Path) -> dict[str, np.ndarray]:
    rows = [ln for ln in path.read_text().splitlines() if ln and not ln.startswith("#")]
    reader = csv.DictReader(rows)
    cols: dict[str, list[float]] = {}
    for r in reader:
        for k in ("t_s", "error_m", "stroke_m", "mode", "true_error_m"):
            v = r.get(k, "")
            try:
                cols.setdefault(k, []).append(float(v))
            except ValueError:
                cols.setdefault(k, []).append(math.nan)
    return {k: np.asarray(v) for k, v in cols.items()}


_DESIGNS: dict[str, Any] = {}


def run_case(rig: str, controller: str, seed: int, duration: float) -> dict[str, Any]:
    """One run on the honest virtual rig, in this process, in lockstep (what ``guidectl
    run --lockstep --seed N --controller C --json`` does): the rig profile, a controller
    name, the rig's seed (its truth draw, noise and disturbance phases), seconds ->
    metrics, the true web error (the rig's SimTruth) beside the measured one."""
    from firmware_sim.inproc import open_inproc_rig

    profile = load_profile(rig)
    design = _DESIGNS.get(rig) or _DESIGNS.setdefault(rig, design_for_profile(profile))
    name, _, source = controller.partition("@")
    name, ff = (name[:-5], False) if name.endswith("-noff") else (name, None)
    ctrl = design.controller(name, feedforward=ff)
    rate = profile.loop_rate
    with tempfile.TemporaryDirectory() as tmp, open_inproc_rig(profile, seed=seed) as ip:
        log_path = Path(tmp) / "cycles.csv"
        loop = GuideLoop(
            ip.link,
            profile,
            ctrl,
            LoopConfig(
                rate_hz=rate,
                sensor_timeout=profile.sensors_timeout,
                source=GuideSource(source or "edge1"),
            ),
            clock=ip.clock,
            cycle_log=CycleLog(log_path, LOG_COLUMNS, {"kind": "controller_table"}),
        )
        loop.run(duration)
        summary = loop.summary(log_path)
        cols = _read_log(log_path)
    dt = 1.0 / rate
    stroke = cols["stroke_m"]
    rate_abs = np.abs(np.diff(stroke)) / dt
    at_limit = float(np.mean(rate_abs >= 0.98 * profile.servo_max_rate)) if rate_abs.size else 0.0
    em, te = summary["error_mm"], summary["true_error_mm"]
    true = cols["true_error_m"][np.isfinite(cols["true_error_m"])]
    bias = float(np.mean(true)) if true.size else math.nan
    return {
        "rig": rig,
        "controller": controller,
        "seed": seed,
        "measured_p99_um": em["p99"] * 1e3,
        "measured_max_um": em["max"] * 1e3,
        "measured_iae_mm_s": em["iae"],
        "rate_limit_share": at_limit,
        "true_p99_um": te["p99"] * 1e3,
        "true_max_um": te["max"] * 1e3,
        "true_iae_mm_s": te["iae"],
        # the part of the true error no controller can remove: the heads' drawn mounting
        # offsets (the loop guides the measured edge), and what remains around it
        "true_bias_um": bias * 1e6,
        "true_dyn_p99_um": float(np.percentile(np.abs(true - bias), 99)) * 1e6,
        "faults": len(summary["faults"]),
        "path": PATH,
    }


def _upstream(profile: Any, t: np.ndarray, tau: float) -> np.ndarray:
    """The profile's default disturbance program through the error-input guide's lag."""
    p = profile
    cmd = p.disturbance_upstream_step * ((t // p.disturbance_step_period) % 2)
    cmd = cmd + p.disturbance_sine_amplitude * np.sin(2 * np.pi * p.disturbance_sine_frequency * t)
    cmd = cmd + p.disturbance_camber_drift * np.sin(2 * np.pi * t / p.disturbance_camber_period)
    splice_len = p.disturbance_splice_duration * p.machine_speed
    pos = (p.machine_speed * t) % p.web_belt_length
    cmd = cmd + np.where(
        pos < splice_len, p.disturbance_splice_bump * np.sin(np.pi * pos / splice_len), 0.0
    )
    a = math.exp(-(t[1] - t[0]) / tau)
    y = np.empty_like(cmd)
    acc = 0.0
    for i, c in enumerate(cmd):
        acc = c + (acc - c) * a
        y[i] = acc
    return y


def run_case_model(rig: str, controller: str, seed: int, duration: float) -> dict[str, Any]:
    """The ``model`` path: same signature and metrics as :func:`run_case`."""
    from guidectl.design import build_plant
    from guidectl.design.budget import Tolerances

    profile = load_profile(rig)
    design = design_for_profile(profile)
    if controller in ("design", "design-noff"):
        ctrl = design.controller("design", feedforward=controller == "design")
    else:
        ctrl = design.controller(controller)
    truth = Tolerances.apply(
        profile, {"modulus": 0.1, "thickness": -0.05, "tension": -0.1, "servo_corner": -0.2}
    )
    plant = build_plant(truth)
    P = plant.discrete_mimo()
    A, B, C, D = (np.asarray(m) for m in (P.A, P.B, P.C, P.D))
    dt = plant.Ts
    n = int(round(duration / dt))
    t = np.arange(n) * dt
    y0 = _upstream(profile, t, plant.servo_tau)
    rng = np.random.default_rng(seed)
    noise = rng.normal(0.0, profile.sensors_noise, size=(2, n))
    x = np.zeros(A.shape[0])
    true_e = np.empty(n)
    meas_e = np.empty(n)
    rate = np.empty(n)
    v = profile.machine_speed
    for k in range(n):
        out = C @ x + D[:, 1] * y0[k]
        y2 = float(out[0])
        true_e[k] = -y2
        meas_e[k] = -(y2 + noise[1, k])
        u = ctrl.update(meas_e[k], v, dt, upstream=float(y0[k] + noise[0, k]))
        rate[k] = float(out[3]) + float(D[3, 0]) * u
        x = A @ x + B[:, 0] * u + B[:, 1] * y0[k]
    skip = int(1.0 / dt)  # the first second (start-up) is not scored
    te, me = true_e[skip:], meas_e[skip:]
    return {
        "controller": controller,
        "seed": seed,
        "measured_p99_um": float(np.percentile(np.abs(me), 99)) * 1e6,
        "measured_max_um": float(np.max(np.abs(me))) * 1e6,
        "measured_iae_mm_s": float(np.sum(np.abs(me)) * dt * 1e3),
        "rate_limit_share": float(np.mean(np.abs(rate[skip:]) > profile.servo_max_rate)),
        "true_p99_um": float(np.percentile(np.abs(te), 99)) * 1e6,
        "true_max_um": float(np.max(np.abs(te))) * 1e6,
        "true_iae_mm_s": float(np.sum(np.abs(te)) * dt * 1e3),
        "path": "model",
    }


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(x) for x in text.split(",")]


def _fmt(x: Any, spec: str) -> str:
    return "-" if x is None else format(x, spec)


KEYS = (
    "measured_p99_um",
    "measured_max_um",
    "measured_iae_mm_s",
    "true_p99_um",
    "true_max_um",
    "true_iae_mm_s",
    "true_bias_um",
    "true_dyn_p99_um",
    "rate_limit_share",
)


def _case(args: tuple[str, str, int, float, str]) -> dict[str, Any]:
    rig, name, seed, seconds, path = args
    case = run_case if path == PATH else run_case_model
    return case(rig, name, seed, seconds)


def table(rows: list[dict[str, Any]], rig: str, names: list[str]) -> list[str]:
    """The table of one rig (mean over the seeds) as Markdown lines, with the ratios."""
    head = (
        "| controller | meas p99 um | meas max um | meas IAE mm.s | true p99 um (raw) "
        "| true max um | true IAE mm.s | true bias um | **true-mean p99 um** | at rate lim |"
    )
    out = [head, "|" + "---|" * 10]
    means: dict[str, dict[str, float | None]] = {}
    for name in names:
        rs = [r for r in rows if r["controller"] == name and r.get("rig", rig) == rig]
        if not rs:
            continue
        m = {
            k: (None if rs[0].get(k) is None else float(np.mean([r[k] for r in rs]))) for k in KEYS
        }
        means[name] = m
        share = m["rate_limit_share"]
        out.append(
            f"| {name} | {_fmt(m['measured_p99_um'], '.1f')} | {_fmt(m['measured_max_um'], '.1f')}"
            f" | {_fmt(m['measured_iae_mm_s'], '.3f')} | {_fmt(m['true_p99_um'], '.1f')}"
            f" | {_fmt(m['true_max_um'], '.1f')} | {_fmt(m['true_iae_mm_s'], '.3f')}"
            f" | {_fmt(m.get('true_bias_um'), '.1f')} | **{_fmt(m.get('true_dyn_p99_um'), '.1f')}**"
            f" | {_fmt(None if share is None else share * 100, '.1f')} % |"
        )
    d = means.get("design")
    for base in ("simc-pi", "zn-pid"):
        b = means.get(base)
        if d and b and b.get("true_dyn_p99_um") and b.get("true_p99_um"):
            dyn = float(d["true_dyn_p99_um"] or math.nan) / float(b["true_dyn_p99_um"] or math.nan)
            raw = float(d["true_p99_um"] or math.nan) / float(b["true_p99_um"] or math.nan)
            out.append(f"\ndesign / {base}: true-mean p99 {dyn:.2f}, raw true p99 {raw:.2f}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--profile",
        "--rig",
        dest="profiles",
        default=",".join(PROFILES),
        help="rig profile(s), comma-separated (default: the default and the oversteering rig)",
    )
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--seeds", default="1-5")
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    ap.add_argument("--path", choices=["rig", "model"], default=PATH)
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (at most 2 here)")
    ap.add_argument("--out", type=Path, help="also write the rows as JSON")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    names = args.controllers.split(",")
    rigs = args.profiles.split(",")
    cases = [
        (rig, name, seed, args.seconds, args.path)
        for rig in rigs
        for name in names
        for seed in _seeds(args.seeds)
    ]
    rows: list[dict[str, Any]] = []

    def done(row: dict[str, Any]) -> None:
        # each finished case at once (stderr, and the JSON file): a long table that is
        # stopped early still leaves its finished cases
        rows.append(row)
        log.warning(
            "%s %s seed %d: true-mean p99 %.1f um",
            row.get("rig"),
            row["controller"],
            row["seed"],
            row.get("true_dyn_p99_um", math.nan),
        )
        if args.out:
            args.out.write_text(json.dumps(rows, indent=1))

    if args.jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            for row in pool.map(_case, cases):
                done(row)
    else:
        for c in cases:
            done(_case(c))
    for rig in rigs:
        print(
            f"\n{rig}: {args.seconds:g} s, seeds {args.seeds}, path {args.path} (mean over seeds)\n"
        )
        print("\n".join(table(rows, rig, names)))


if __name__ == "__main__":
    main()
