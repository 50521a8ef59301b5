"""``hil autotune``: sweep -> fit -> design -> closed-loop sweep that checks the design.

1. **Open-loop sweep** of the steering guide (``Y_L/Z``, :func:`hil.experiments.sweep`)
   on the rig -- the virtual rig in lockstep here, whose *true* parameters (which may
   differ from the profile's nominal ones) the sweep header records;
2. **fit** (:func:`hil.fit.fit_sweep`): ``KL``, ``T1``, ``L/L1``, hence the web modulus;
3. **design** (:func:`guidectl.design.design_for_profile`) for the profile with the
   fitted web (:func:`guidectl.design.profile_from_fit`), written as a profile TOML the
   loop can run with (``guidectl run --rig DIR/profile.toml``);
4. **closed-loop sweep** of the running loop on the same rig (same seed: the same
   truth), at frequencies around the predicted crossover, and the achieved crossover and
   phase margin (``|L| = 1`` interpolated in ``log f``) against the design's prediction.

Everything lands in ``DIR``: ``open-loop/``, ``closed-loop/`` (the sweeps),
``profile.toml`` and ``autotune.json`` (fit, prediction, achievement, verdict).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from guidectl.design import design_for_profile, profile_from_fit
from guidectl.errors import ConfigError
from guidectl.inputs import read_input_text
from guidectl.link import open_link
from guidectl.rig.profile import DEFAULT_PROFILE, load_profile
from guidectl.rig.virtual import VirtualRig
from hil.experiments import RX_BUFFER, sweep, virtual_rig_info
from hil.fit import fit_sweep
from hil.plans import SweepSettings
from hil.runner import ProgressCallback
from hil.sweep_results import SweepResult, json_safe

__all__ = [
    "AutotuneResult",
    "achieved_margins",
    "autotune",
    "predicted_margins",
    "verify",
    "write_fitted_profile",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AutotuneResult:
    """The outcome of :func:`autotune` (also written as ``autotune.json``)."""

    out: Path
    profile_path: Path
    fit: dict[str, Any]
    truth: dict[str, Any]
    predicted: dict[str, Any]
    achieved: dict[str, float]
    checks: dict[str, bool]

    @property
    def passed(self) -> bool:
        """Every check holds."""
        return all(self.checks.values())

    def to_dict(self) -> dict[str, Any]:
        """JSON-able."""
        return json_safe(
            {
                "out": str(self.out),
                "profile": str(self.profile_path),
                "fit": self.fit,
                "truth": self.truth,
                "predicted": self.predicted,
                "achieved": self.achieved,
                "checks": self.checks,
                "passed": self.passed,
            }
        )


def _profile_text(rig: str) -> str:
    path = Path(rig)
    if path.suffix == ".toml" or path.exists():
        return read_input_text(path, "profile")
    res = resources.files("guidectl.rig") / "profiles" / f"{rig}.toml"
    if not res.is_file():
        load_profile(rig)  # raises the profile module's error for an unknown name
    return res.read_text(encoding="utf-8")


def write_fitted_profile(rig: str, modulus: float, path: Path, note: str) -> Path:
    """Copy a profile's TOML with ``[web] modulus`` replaced (and ``[rig] name`` marked).

    The other keys and the comments are kept; the result parses back with
    :func:`guidectl.rig.load_profile`.
    """
    section = ""
    out_lines = [f"# {note}"]
    seen = False
    for line in _profile_text(rig).splitlines():
        m = re.match(r"^\s*\[([^\]]+)\]", line)
        if m:
            section = m.group(1).strip()
        elif section == "web" and re.match(r"^\s*modulus\s*=", line):
            line = f'modulus = "{modulus:.8g} Pa"              # fitted by hil autotune'
            seen = True
        elif section == "rig" and re.match(r"^\s*name\s*=", line):
            name = re.search(r'"([^"]*)"', line)
            line = f'name = "{name.group(1) if name else "rig"}-autotuned"'
        out_lines.append(line)
    if not seen:
        raise ConfigError(f"autotune: {rig} has no [web] modulus to replace")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(out_lines) + "\n", encoding="utf-8")
    load_profile(path)  # it must load
    return path


def achieved_margins(result: SweepResult) -> dict[str, float]:
    """Crossover (``|L| = 1``, interpolated in log f) and phase margin of a closed-loop sweep.

    Raises
    ------
    ConfigError
        If the measured ``|L|`` does not cross 1 between the points.
    """
    pts = sorted(
        (p for p in result.points if p.get("mag") and p.get("freq_hz")),
        key=lambda p: p["freq_hz"],
    )
    f = np.array([p["freq_hz"] for p in pts], dtype=float)
    lm = np.log(np.array([p["mag"] for p in pts], dtype=float))
    ph = np.unwrap(np.radians(np.array([p["phase_deg"] for p in pts], dtype=float)))
    idx = np.nonzero((lm[:-1] > 0) & (lm[1:] <= 0))[0]
    if idx.size == 0:
        raise ConfigError("autotune: the measured |L| does not cross 1 between the points")
    i = int(idx[0])
    a = lm[i] / (lm[i] - lm[i + 1])
    fc = math.exp(math.log(f[i]) + a * (math.log(f[i + 1]) - math.log(f[i])))
    phase = ph[i] + a * (ph[i + 1] - ph[i])
    pm = math.degrees(phase) % 360.0 - 180.0
    return {"crossover_hz": fc, "phase_margin_deg": pm}


def autotune(
    out: str | Path,
    *,
    rig: str | None = None,
    seed: int = 0,
    fidelity: str = "second",
    noise: bool = True,
    settings: SweepSettings | None = None,
    points: tuple[float, ...] | None = None,
    verify_ratios: tuple[float, ...] = (0.5, 0.7, 0.85, 1.0, 1.2, 1.4, 2.0),
    progress: ProgressCallback | None = None,
    kl_t1_tolerance: float = 0.02,
    crossover_tolerance: float = 0.10,
    pm_tolerance_deg: float = 5.0,
) -> AutotuneResult:
    """Sweep, fit, design, verify (see the module notes).

    Parameters
    ----------
    out : str or Path
        Result directory (must not hold an earlier autotune's sweeps).
    rig, seed : str, int
        Rig profile the virtual rig runs and the design starts from (default
        ``shelton1968``); the virtual rig's seed (both sweeps: the same truth).
    fidelity, noise : str, bool
        The virtual rig's web model (``first``, ``second``, ``numeric``, ``machine``);
        sensor noise on (default).
    settings, progress : SweepSettings, ProgressCallback, optional
        How each point is measured; progress reports.
    points, verify_ratios : tuple of float
        ``omega T1`` points of the open-loop sweep (default the thesis'); closed-loop
        points as multiples of the predicted crossover.
    kl_t1_tolerance, crossover_tolerance, pm_tolerance_deg : float
        The checks: fitted ``KL`` and ``T1`` against the rig's truth (relative),
        achieved crossover (relative) and phase margin (deg) against the prediction.

    Returns
    -------
    AutotuneResult
    """
    out = Path(out)
    rig_arg = DEFAULT_PROFILE if rig is None else str(rig)
    base = load_profile(rig_arg)
    common: dict[str, Any] = {
        "seed": seed,
        "fidelity": fidelity,
        "noise": noise,
        "settings": settings,
        "progress": progress,
        "plot": False,
        "clock": "lockstep",
    }
    ol = sweep("steering-guide", out / "open-loop", rig=rig_arg, points=points, **common)
    fit = fit_sweep(ol)
    fitted = profile_from_fit(base, fit.to_dict())
    note = f"{base.rig_name} with the web fitted by hil autotune from {out / 'open-loop'}"
    prof_path = write_fitted_profile(rig_arg, fitted.web_modulus, out / "profile.toml", note)
    predicted = predicted_margins(prof_path)
    freqs = [r * predicted["crossover_hz"] for r in verify_ratios]
    cl = _closed_loop_sweep(out, rig_arg, prof_path, freqs, common)
    achieved = achieved_margins(cl)
    truth = {k: ol.header.get("rig", {}).get(k) for k in ("KL", "T1_s", "L_over_L1", "speed_m_s")}
    fitted_kl_t1 = {n: fit[n] if n in fit.parameters else math.nan for n in ("KL", "T1")}
    tol = (kl_t1_tolerance, crossover_tolerance, pm_tolerance_deg)
    checks = verify(fitted_kl_t1, truth, predicted, achieved, *tol)
    res = AutotuneResult(
        out=out,
        profile_path=prof_path,
        fit={k: p.value for k, p in fit.parameters.items()}
        | {"E_Pa": fitted.web_modulus, "rms_db": fit.rms_db, "rms_deg": fit.rms_deg},
        truth=truth,
        predicted=predicted,
        achieved=achieved,
        checks=checks,
    )
    (out / "autotune.json").write_text(json.dumps(res.to_dict(), indent=1), encoding="utf-8")
    log.info("autotune: %s", "passed" if res.passed else "FAILED")
    return res


def predicted_margins(profile_path: str | Path) -> dict[str, Any]:
    """The design's predicted crossover (Hz), phase / gain margin and what binds, for a
    profile (the fitted one): :func:`guidectl.design.design_for_profile` at its speed."""
    design = design_for_profile(load_profile(profile_path))
    m = design.design.margins
    return {
        "crossover_hz": float(m.crossover_hz),
        "phase_margin_deg": float(m.phase_margin_deg),
        "gain_margin_db": float(m.gain_margin_db),
        "binding": design.point.binding,
    }


def _closed_loop_sweep(
    out: Path, rig_arg: str, prof_path: Path, freqs: list[float], common: dict[str, Any]
) -> SweepResult:
    """The fitted design's loop swept on the original rig (its truth: the same seed)."""
    noise = bool(common["noise"])
    fidelity = str(common["fidelity"])
    extra = ["--seed", str(int(common["seed"])), "--no-disturbance"]
    extra += [] if noise else ["--no-noise"]
    with VirtualRig(
        "socketcand", rig=rig_arg, clock="lockstep", fidelity=fidelity, extra_args=extra
    ) as vr:
        cfg = vr.link_config(rx_buffer_size=RX_BUFFER)
        lk = open_link(cfg.pop("kind"), **cfg)
        try:
            return sweep(
                "closed-loop",
                out / "closed-loop",
                rig=str(prof_path),
                freqs=freqs,
                link=lk,
                rig_info=virtual_rig_info(vr, noise=noise, fidelity=fidelity),
                **common,
            )
        finally:
            lk.shutdown()


def verify(
    fitted: dict[str, float],
    truth: dict[str, Any],
    predicted: dict[str, Any],
    achieved: dict[str, float],
    kl_t1_tolerance: float = 0.02,
    crossover_tolerance: float = 0.10,
    pm_tolerance_deg: float = 5.0,
) -> dict[str, bool]:
    """The autotune checks: fit against truth, achieved against predicted margins.

    Parameters
    ----------
    fitted : dict
        Fitted ``KL`` and ``T1`` (s).
    truth : dict
        The rig's true ``KL`` and ``T1_s`` (sweep header; a missing value fails).
    predicted, achieved : dict
        ``crossover_hz`` and ``phase_margin_deg`` of the design and of the closed-loop
        sweep (:func:`achieved_margins`).
    kl_t1_tolerance, crossover_tolerance, pm_tolerance_deg : float
        Relative tolerance of ``KL`` / ``T1`` and of the crossover; phase margin, deg.

    Returns
    -------
    dict of str to bool
        ``KL_within_<tol>``, ``T1_within_<tol>``, ``crossover_within``,
        ``phase_margin_within``.
    """
    checks: dict[str, bool] = {}
    for name, key in (("KL", "KL"), ("T1", "T1_s")):
        tv = truth.get(key)
        fv = float(fitted.get(name, math.nan))
        checks[f"{name}_within_{kl_t1_tolerance:g}"] = bool(
            tv is not None and abs(fv / float(tv) - 1.0) <= kl_t1_tolerance
        )
    fc_p, fc_a = float(predicted["crossover_hz"]), float(achieved["crossover_hz"])
    pm_p, pm_a = float(predicted["phase_margin_deg"]), float(achieved["phase_margin_deg"])
    checks["crossover_within"] = bool(abs(fc_a / fc_p - 1.0) <= crossover_tolerance)
    checks["phase_margin_within"] = bool(abs(pm_a - pm_p) <= pm_tolerance_deg)
    return checks


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``hil autotune``."""
    from guidectl.cli.common import add_common_options

    p = sub.add_parser(
        "autotune",
        help="sweep -> fit -> design -> closed-loop sweep on the virtual rig; writes a profile",
        description="Measure the steering guide's Y_L/Z, fit the web, design the loop for the "
        "fitted web, write DIR/profile.toml, then sweep the closed loop on the same rig and "
        "compare the achieved crossover and phase margin with the design's prediction. "
        "Exit code 0 only when every check passes.",
    )
    add_common_options(p)
    p.add_argument("--out", required=True, type=Path, help="result directory")
    p.add_argument("--rig", help="rig profile (shipped name or TOML path)")
    p.add_argument("--seed", type=int, default=0, help="the virtual rig's seed")
    p.add_argument(
        "--fidelity",
        choices=["machine", "first", "second", "numeric"],
        default="second",
        help="the virtual rig's plant: the thesis' ideal models (second, the default) or "
        "machine (its truth drawn off the nominal profile with --seed)",
    )
    p.add_argument(
        "--noise", action=argparse.BooleanOptionalAction, default=True, help="sensor noise"
    )
    p.add_argument("--json", action="store_true", help="one JSON line on stdout")
    p.set_defaults(func=_command)


def _command(args: argparse.Namespace) -> int:
    from guidectl.cli.common import emit_json

    res = autotune(args.out, rig=args.rig, seed=args.seed, fidelity=args.fidelity, noise=args.noise)
    d = res.to_dict()
    if args.json:
        emit_json(d)
    else:
        pr, ac = d["predicted"], d["achieved"]
        print(f"fit: {d['fit']}")
        print(f"truth: {d['truth']}")
        print(
            f"predicted crossover {pr['crossover_hz']:.4g} Hz, PM {pr['phase_margin_deg']:.1f} deg"
            f" ({pr['binding']} binds); achieved {ac['crossover_hz']:.4g} Hz, "
            f"PM {ac['phase_margin_deg']:.1f} deg"
        )
        for k, v in d["checks"].items():
            print(f"  {k}: {'ok' if v else 'FAIL'}")
        print(f"profile for the loop: {d['profile']}")
    return 0 if res.passed else 1
