"""``guidectl design``: design the guide loop for a rig and compare it with the baselines
(Skogestad's SIMC PI and Ziegler-Nichols' PID)."""

from __future__ import annotations

import argparse
import math
from typing import Any

from guidectl.cli.common import emit_json, finite_float
from guidectl.errors import ConfigError
from guidectl.rig.profile import DEFAULT_PROFILE, RigProfile, load_profile
from guidectl.units import parse_quantity

__all__ = ["MAX_DELAY_CYCLES", "MAX_LOOP_RATE", "MIN_LOOP_RATE", "add_parser", "parse_speed"]

MIN_LOOP_RATE = 10.0
"""Lowest loop rate, Hz (the web's time constants are tenths of a second)."""
MAX_LOOP_RATE = 20_000.0
"""Highest loop rate, Hz."""
MAX_DELAY_CYCLES = 20
"""Longest link delay, loop cycles."""


def parse_speed(text: str) -> float:
    """``"7.62"`` (m/s) or a quantity with a unit (``"1500 ft/min"``) -> m/s.

    Raises
    ------
    ConfigError
        ``speed: ...`` if it cannot be read.
    """
    t = str(text).strip()
    try:
        v = float(t)
    except ValueError:
        v = parse_quantity(t, "speed", "speed")
    if not (math.isfinite(v) and 0 < v <= 50):
        raise ConfigError(
            f"speed: {text!r} must be a finite speed in (0, 50] m/s (50 m/s = 9840 ft/min, "
            "beyond any web line)"
        )
    return v


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``guidectl design``."""
    p = sub.add_parser(
        "design",
        help="design the guide loop (PI-lead, gain-scheduled) and compare with SIMC PI and ZN PID",
        description="Linearise the rig's guide loop (servo, double slider, web at the guide "
        "roller, exiting span to the sensing head, link delay), design a PI-with-lead "
        "compensator for PM >= 45 deg and GM >= 6 dB on the discrete loop, schedule it on "
        "web speed, check it over the profile's tolerances, and compare with the baselines: "
        "Skogestad's SIMC PI on a first-order-plus-delay fit and the Ziegler-Nichols "
        "ultimate-gain PID.",
    )
    p.add_argument(
        "--rig", default=None, help=f"rig profile name or TOML (default {DEFAULT_PROFILE})"
    )
    p.add_argument(
        "--speed",
        default=None,
        help="web speed in m/s or with a unit, e.g. '1500 ft/min' (default machine.speed)",
    )
    p.add_argument(
        "--loop-rate",
        type=finite_float(
            MIN_LOOP_RATE,
            MAX_LOOP_RATE,
            why=f"the design's discrete loop model grows with the rate; {MAX_LOOP_RATE:g} Hz is "
            "far beyond what a CAN or serial link carries",
        ),
        default=None,
        help="loop rate, Hz (default loop.rate)",
    )
    p.add_argument(
        "--delay-cycles", type=int, default=1, help="link delay in loop cycles (default 1)"
    )
    p.add_argument(
        "--noise-share",
        type=float,
        default=0.15,
        help="largest rms true-web motion from sensor noise, as a share of the sensor's "
        "noise (default 0.15, chosen with the feed-forward on: it carries the measured "
        "disturbance, so the feedback is set by the noise; 0.25 suits a loop without it)",
    )
    p.add_argument(
        "--rate-share",
        type=float,
        default=0.5,
        help="share of servo.max_rate the disturbances + 3 sigma noise may use (default 0.5)",
    )
    p.add_argument(
        "--tolerances",
        default=None,
        metavar="K=V,...",
        help="relative tolerances for the robustness check, e.g. "
        "modulus=0.1,thickness=0.05,tension=0.1,servo_corner=0.2 (the defaults)",
    )
    p.add_argument(
        "--from-sweep",
        default=None,
        metavar="DIR",
        help="design for the web a `hil sweep` result directory measured (fitted by "
        "`hil fit`) instead of the profile's nominal web, on the rig the sweep ran on "
        "(its sweep.json header; a --rig that differs from it is refused)",
    )
    p.add_argument("--json", action="store_true", help="print the design as one JSON line")
    p.add_argument("--plot", default=None, help="write loop Bode + Nyquist to this PNG")
    p.set_defaults(func=_design)


def _or_inf(x: float | None) -> float:
    return math.inf if x is None else x  # JSON keeps an infinite margin as null


def _fmt(x: Any, spec: str = ".4g") -> str:
    width = "".join(ch for ch in spec.split(".")[0] if ch.isdigit())
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return format("-" if x is None else str(x), f">{width}" if width else "")
    return format(x, spec)


def _um(x: float | None) -> float | None:
    return None if x is None else x * 1e6


def _tolerances(text: str | None) -> Any:
    """``"modulus=0.1,servo_corner=0.2"`` -> :class:`~guidectl.design.budget.Tolerances`."""
    from dataclasses import fields

    from guidectl.design.budget import Tolerances

    if text is None:
        return None
    names = {f.name for f in fields(Tolerances)}
    kw: dict[str, float] = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        key, sep, val = item.partition("=")
        key = key.strip()
        if not sep or key not in names:
            raise ConfigError(
                f"tolerances: expected K=V with K one of {', '.join(sorted(names))} (got {item!r})"
            )
        try:
            kw[key] = float(val)
        except ValueError:
            raise ConfigError(f"tolerances: {key} needs a number (got {val!r})") from None
    return Tolerances(**kw)


# what a design depends on: a sweep on a rig that differs in any of these measured another loop
_GEOMETRY = (
    "spans_entering",
    "spans_exiting",
    "spans_exit_sensor",
    "guide_pivot_spacing",
    "guide_ramp_angle",
    "guide_max_stroke",
    "web_thickness",
    "web_width",
    "machine_tension",
    "servo_corner_frequency",
    "servo_max_rate",
)


def _sweep_profile(directory: str, rig: str | None) -> RigProfile:
    """The rig a sweep ran on, from its ``sweep.json`` header; with ``--rig``, that
    profile, once it is checked to be the sweep's rig (a design for one rig from a sweep
    on another would be for neither)."""
    from pathlib import Path

    path = Path(directory) / "sweep.json"
    from guidectl.inputs import load_json

    try:
        doc = load_json(path, "stored sweep")
    except (OSError, ValueError) as exc:
        raise ConfigError(f"from-sweep: cannot read {path}: {exc}") from exc
    header = doc.get("header") if isinstance(doc, dict) else None
    swept = RigProfile.from_header(
        header.get("profile") if isinstance(header, dict) else None, f"from-sweep: {path}"
    )
    if rig is None:
        return swept
    given = load_profile(rig)
    differ = [
        k for k in _GEOMETRY if not math.isclose(getattr(given, k), getattr(swept, k), rel_tol=1e-9)
    ]
    if differ:
        raise ConfigError(
            f"from-sweep: the sweep in {directory} ran on rig {swept.rig_name!r}; --rig {rig} "
            f"differs in {', '.join(differ)} (leave out --rig to design for the sweep's rig)"
        )
    return given


def _fit_sweep(directory: str) -> dict[str, Any]:
    """``hil fit DIR --json`` in its own process (guidectl does not import hil)."""
    import json
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", "hil.cli", "fit", str(directory), "--json"],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        raise ConfigError(
            f"from-sweep: hil fit {directory} failed: {proc.stderr.strip()[-500:] or proc.stdout}"
        )
    fit: dict[str, Any] = json.loads(lines[-1])
    return fit


def _design(args: argparse.Namespace) -> int:
    from guidectl.design.result import design_for_profile

    fit = None
    if args.from_sweep is not None:
        from guidectl.design.result import profile_from_fit

        profile = _sweep_profile(args.from_sweep, args.rig)
        fit = _fit_sweep(args.from_sweep)
        profile = profile_from_fit(profile, fit)
    else:
        profile = load_profile(args.rig)
    speed = None if args.speed is None else parse_speed(args.speed)
    if not 0 <= args.delay_cycles <= MAX_DELAY_CYCLES:
        raise ConfigError(
            f"delay_cycles: must be an integer in 0..{MAX_DELAY_CYCLES} (got "
            f"{args.delay_cycles!r}): each cycle of delay adds a state to the discrete loop "
            "model, and beyond that no compensator holds the margins"
        )
    from guidectl.design.budget import Budget

    for name in ("noise_share", "rate_share"):
        v = getattr(args, name)
        if not (math.isfinite(v) and v > 0):
            raise ConfigError(f"{name}: must be finite and > 0 (got {v!r})")
    design = design_for_profile(
        profile,
        speed,
        loop_rate=args.loop_rate,
        delay_cycles=args.delay_cycles,
        budget=Budget.from_profile(
            profile, rate_share=args.rate_share, noise_share=args.noise_share
        ),
        tolerances=_tolerances(args.tolerances),
    )
    if args.plot:
        design.plot(args.plot)
    d = design.to_dict()
    if fit is not None:
        d["from_sweep"] = {
            "dir": str(args.from_sweep),
            "web_modulus_Pa": profile.web_modulus,
            "parameters": fit.get("parameters"),
            "rms_db": fit.get("rms_db"),
            "rms_deg": fit.get("rms_deg"),
        }
    if args.plot:
        d["plot"] = str(args.plot)
    if args.json:
        emit_json(d)
        return 0
    _print_text(d)
    if args.plot:
        print(f"wrote {args.plot}")
    return 0


def _print_text(d: dict[str, Any]) -> None:
    c = d["compensator"]
    rule = d["rule"]
    print(
        f"{d['profile']}: V = {d['speed_m_per_s']:.4g} m/s, T1 = {d['T1']:.4g} s, "
        f"KL = {d['KL']:.4g}, L/L1 = {d['L_over_L1']:.4g}, plant DC gain {d['dc_gain']:.4g}, "
        f"{d['loop_rate_hz']:g} Hz loop, {d['delay_cycles']} cycle delay"
    )
    b = d["budget"]
    w = d["worst_case"]
    print(
        f"rule: crossover {rule['crossover_hz']:.3g} Hz (ceiling {rule['ceiling_hz']:.3g} Hz), "
        f"binding: {rule['binding']}; PM >= {rule['pm_target_deg']:g} deg, "
        f"GM >= {rule['gm_target_db']:g} dB nominal and at every tolerance corner"
    )
    print(
        f"budget: noise moves the true web {b['noise_y2_rms'] * 1e6:.3g} um rms "
        f"(allowed {b['noise_allowed'] * 1e6:.3g}); stroke rate used "
        f"{b['rate_used'] * 1e3:.3g} mm/s of {b['rate_allowed'] * 1e3:.3g} allowed "
        f"(disturbances {b['disturbance_peak_rate'] * 1e3:.3g} + 3 sigma noise "
        f"{3 * b['noise_rate_rms'] * 1e3:.3g})"
    )
    print(
        f"worst case over {w['cases']} speed x tolerance cases: PM "
        f"{_fmt(w['worst_pm_deg'], '.1f')} deg at {_fmt(w['worst_pm_speed_m_per_s'], '.3g')} m/s "
        f"{w['worst_pm_draw']}, GM {_fmt(w['worst_gm_db'], '.1f')} dB at "
        f"{_fmt(w['worst_gm_speed_m_per_s'], '.3g')} m/s ({'pass' if w['passed'] else 'FAIL'})"
    )
    print(
        f"design PI-lead (+ feed-forward from head 1): Kp = {c['Kp']:.4g}, "
        f"Ti = {c['Ti']:.4g} s (Ki = {c['Ki']:.4g}/s), "
        f"lead {c['lead_phase_deg']:.0f} deg at {c['lead_frequency'] / (2 * math.pi):.3g} Hz, "
        f"Tustin prewarp {c['prewarp_hz']:.3g} Hz"
    )
    zc = d["zn_pid"]["compensator"]
    print(
        f"baseline ZN PID: Ku = {d['zn_pid']['Ku']:.4g}, Pu = {d['zn_pid']['Pu_s'] * 1e3:.4g} ms "
        f"-> Kp = {zc['Kp']:.4g}, Ti = {zc['Ti'] * 1e3:.4g} ms, Td = {zc['Td'] * 1e3:.4g} ms, "
        f"N = {zc['N']:g}"
    )
    sc = d["simc_pi"]
    f = sc["fopdt"]
    print(
        f"baseline SIMC PI: FOPDT k = {f['k']:.4g}, tau1 = {f['tau1'] * 1e3:.4g} ms, "
        f"theta = {f['theta'] * 1e3:.3g} ms (tau_c = theta) -> Kc = "
        f"{sc['compensator']['Kp']:.4g}, tau_I = {sc['compensator']['Ti'] * 1e3:.4g} ms"
    )
    print(
        f"{'':10s}{'PM deg':>9s}{'GM dB':>9s}{'fc Hz':>9s}{'Ms':>7s}"
        f"{'OS %':>8s}{'step ts s':>10s}{'dist pk um':>12s}{'dist IAE um.s':>15s}"
        f"{'dist ts s':>10s}"
    )
    for label, r in (("design", d), ("simc-pi", sc), ("zn-pid", d["zn_pid"])):
        st, di = r["step"], r["disturbance"]
        print(
            f"{label:10s}{_fmt(r['phase_margin_deg'], '9.1f')}{_fmt(r['gain_margin_db'], '9.1f')}"
            f"{_fmt(r['crossover_hz'], '9.3g')}{_fmt(r['peak_sensitivity'], '7.2f')}"
            f"{_fmt(st['overshoot_pct'], '8.1f')}{_fmt(st['settling_time'], '10.3f')}"
            f"{_fmt(_um(di['peak']), '12.2f')}{_fmt(_um(di['iae']), '15.3f')}"
            f"{_fmt(di['settling_time'], '10.3f')}"
            + ("" if r["stable"] else "  UNSTABLE closed loop")
        )
    s = d["schedule"]
    rc = d["rate_check"]
    print(
        f"schedule: designs at {len(s['speeds_m_per_s'])} speeds "
        f"{s['speeds_m_per_s'][0]:.3g}..{s['speeds_m_per_s'][-1]:.3g} m/s, interpolated; "
        f"checked at {s['speeds_checked']} speeds: worst PM "
        f"{_fmt(s['worst_phase_margin_deg'], '.1f')} deg, worst GM "
        f"{_fmt(_or_inf(s['worst_gain_margin_db']), '.1f')} dB "
        f"({'pass' if s['passed'] else 'FAIL'})"
    )
    print(
        f"rate check: 1 mm upstream step asks {rc['peak_stroke_rate_m_per_s'] * 1e3:.3g} mm/s "
        f"of the servo's {rc['servo_max_rate_m_per_s'] * 1e3:.3g} mm/s "
        f"({'ok' if rc['ok'] else 'OVER'}); a 1 mm guide-point step asks "
        f"{rc['reference_step_peak_rate_m_per_s'] * 1e3:.3g} mm/s"
    )
