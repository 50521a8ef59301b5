"""``hil reproduce``: the thesis' §4.7 verification on the virtual rig, from one command.

It runs, each on a virtual rig it starts itself,

==================  ==========================  ===============================  =========
item                experiment                  rig                              figure
==================  ==========================  ===============================  =========
``fixed-kl10``      fixed-roller                shelton1968 (KL = 9.6)           4.7.4
``fixed-kl2``       fixed-roller                the KL = 2 web of §4.7 (3.0 in   4.7.4
                                                wide, 46 lbf, 30 in span)
``oversteer``       steering-guide              shelton1968-oversteer            4.7.7
                                                (Kc L/L1 = 3.12)
``understeer``      steering-guide              shelton1968-understeer           4.7.8
                                                (Kc L/L1 = 0.25)
``numeric``         steering-guide, fidelity    shelton1968-oversteer            --
                    numeric
``closed-loop``     closed-loop                 shelton1968                      --
==================  ==========================  ===============================  =========

fits KL, T1 (and L/L1) to every web sweep, and writes ``summary.json`` and
``summary.md`` (worst deviation from theory per item against the tolerance, fit
against the rig's true values, wall time) plus ``fig_4_7_4.png`` (both webs on one
figure, as in the thesis), ``fig_4_7_7.png`` and ``fig_4_7_8.png``.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from guidectl.atomicio import atomic_write_text
from guidectl.errors import ConfigError
from guidectl.rig.profile import load_profile
from hil.experiments import sweep
from hil.fit import fit_sweep
from hil.kinds import Experiment
from hil.plans import SweepSettings
from hil.runner import ProgressCallback
from hil.sweep_results import PLOT_NAME, SweepResult, json_safe
from hil.theory import WebParameters, web_response

__all__ = ["ITEMS", "Item", "kl2_profile", "reproduce"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Item:
    """One sweep of the reproduction."""

    key: str
    experiment: Experiment
    rig: str
    fidelity: str = "second"
    figure: str = ""


ITEMS: tuple[Item, ...] = (
    Item("fixed-kl10", Experiment.FIXED_ROLLER, "shelton1968", figure="4.7.4"),
    Item("fixed-kl2", Experiment.FIXED_ROLLER, "@kl2", figure="4.7.4"),
    Item("oversteer", Experiment.STEERING_GUIDE, "shelton1968-oversteer", figure="4.7.7"),
    Item("understeer", Experiment.STEERING_GUIDE, "shelton1968-understeer", figure="4.7.8"),
    Item("numeric", Experiment.STEERING_GUIDE, "shelton1968-oversteer", fidelity="numeric"),
    Item("closed-loop", Experiment.CLOSED_LOOP, "shelton1968"),
)

_KL2_EDITS = (
    ('name = "shelton1968"', 'name = "shelton1968-kl2"'),
    ('width = "1.5 in"', 'width = "3.0 in"'),
    ('tension = "30 lbf"', 'tension = "46 lbf"'),
    ('entering = "63 in"', 'entering = "30 in"'),
)


def kl2_profile(directory: str | Path) -> Path:
    """Write the §4.7 KL = 2 test web (3.0 in wide, 46 lbf, 30 in span) as a rig profile.

    The rest of the machine is the shipped ``shelton1968`` profile.

    Parameters
    ----------
    directory : str or Path
        Where to write ``shelton1968-kl2.toml``.

    Returns
    -------
    Path
    """
    text = (resources.files("guidectl.rig") / "profiles" / "shelton1968.toml").read_text(
        encoding="utf-8"
    )
    for old, new in _KL2_EDITS:
        if old not in text:
            raise ConfigError(f"the shipped shelton1968 profile has no {old!r} to derive KL = 2")
        text = text.replace(old, new, 1)
    text = text.replace(
        "# The 1968 web guiding test machine",
        "# Derived by hil reproduce: the KL = 2 web of §4.7 (3.0 in, 46 lbf, 30 in span) on\n"
        "# The 1968 web guiding test machine",
        1,
    )
    path = Path(directory) / "shelton1968-kl2.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, text)
    load_profile(path)  # validate
    return path


def _worst(res: SweepResult, prefix: str = "") -> tuple[float, float]:
    db = res.column(f"{prefix}err_db")
    deg = res.column(f"{prefix}err_deg")
    return float(np.nanmax(np.abs(db))), float(np.nanmax(np.abs(deg)))


def _fig_4_7_4(a: SweepResult, b: SweepResult, path: Path) -> Path:
    """Both fixed-roller sweeps over Eq. 4.2.7 for their KL and Eq. 3.2.3."""
    from guidectl.plots import BodeCurve, BodePoints, bode_figure

    x = np.logspace(np.log10(0.1), np.log10(20.0), 300)
    curves, pts = [], []
    for res, style, marker in ((a, "-", "o"), (b, "--", "s")):
        th = res.header["theory"]
        p = WebParameters(KL=float(th["KL"]), T1=float(th["T1_s"]), shear=float(th["shear"]))
        curves.append(
            BodeCurve(
                x,
                web_response(Experiment.FIXED_ROLLER, x / p.T1, p, 2),
                f"Eq. 4.2.7, KL = {p.KL:.2g}",
                style,
            )
        )
        pts.append(BodePoints(res.wT1, res.response, f"measured, KL = {p.KL:.2g}", marker=marker))
    p1 = WebParameters(KL=1.0, T1=1.0)
    curves.append(
        BodeCurve(x, web_response(Experiment.FIXED_ROLLER, x, p1, 1), "Eq. 3.2.3 (1st order)", ":")
    )
    return bode_figure(
        curves,
        path,
        title="Response at a fixed roller (cf. Fig. 4.7.4), virtual rig",
        points=pts,
    )


def reproduce(
    out: str | Path,
    *,
    noise: bool = True,
    points: Sequence[float] | None = None,
    items: Sequence[str] | None = None,
    min_time: float = 3.0,
    progress: ProgressCallback | None = None,
) -> dict[str, Any]:
    """Run the §4.7 reproduction; write the figures and the summary into ``out``.

    Parameters
    ----------
    out : str or Path
        Output directory (one subdirectory per item).
    noise : bool
        The rigs' sensor noise (default on; tolerances 0.5 dB / 5 deg, else 0.2 / 2).
    points : sequence of float, optional
        ``omega T1`` points (default the thesis' six).
    items : sequence of str, optional
        Keys of :data:`ITEMS` to run (default all).
    min_time : float
        Shortest integration window per point, s (3 s: more cycles at the high
        frequencies, where the noise costs the fit most).
    progress : ProgressCallback, optional
        Progress bar (per sweep).

    Returns
    -------
    dict
        The summary (also in ``summary.json``).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    keys = [i.key for i in ITEMS] if items is None else list(items)
    unknown = set(keys) - {i.key for i in ITEMS}
    if unknown:
        raise ConfigError(f"unknown reproduction items {sorted(unknown)}")
    tol = (0.5, 5.0) if noise else (0.2, 2.0)
    settings = SweepSettings(min_time=min_time)
    kl2 = kl2_profile(out)
    summary: dict[str, Any] = {
        "noise": noise,
        "tolerance_db": tol[0],
        "tolerance_deg": tol[1],
        "min_time_s": min_time,
        "items": {},
    }
    results: dict[str, SweepResult] = {}
    for item in ITEMS:
        if item.key not in keys:
            continue
        rig = str(kl2) if item.rig == "@kl2" else item.rig
        t0 = time.perf_counter()
        res = sweep(
            item.experiment,
            out / item.key,
            rig=rig,
            points=points,
            settings=settings,
            fidelity=item.fidelity,
            noise=noise,
            progress=progress,
        )
        results[item.key] = res
        summary["items"][item.key] = _entry(item, res, time.perf_counter() - t0, tol)
    _figures(results, out)
    summary = json_safe(summary)
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
    atomic_write_text(out / "summary.md", _markdown(summary))
    return summary


def _entry(item: Item, res: SweepResult, wall: float, tol: tuple[float, float]) -> dict[str, Any]:
    """One item's summary: worst deviation from theory, and the fit against the truth."""
    db, deg = _worst(res)
    entry: dict[str, Any] = {
        "experiment": item.experiment,
        "rig": res.header["rig"],
        "fidelity": item.fidelity,
        "figure": item.figure,
        "points": len(res),
        "worst_err_db": db,
        "worst_err_deg": deg,
        "within_tolerance": db <= tol[0] and deg <= tol[1],
        "max_cycles": max(int(p["cycles"]) for p in res.points),
        "wall_s": wall,
        "dir": str(res.out),
    }
    if item.experiment.is_web:
        entry.update(_fit_entry(res))
    else:
        for k in ("S_", "T_"):
            entry[f"worst_{k}err_db"], entry[f"worst_{k}err_deg"] = _worst(res, k)
    log.info("%s: worst %.3f dB, %.2f deg, %.1f s", item.key, db, deg, wall)
    return entry


def _fit_entry(res: SweepResult) -> dict[str, Any]:
    """KL, T1 (L/L1) fitted to a web sweep, beside the rig's true values."""
    fit = fit_sweep(res)
    return {
        "fit": {
            name: {"value": p.value, "truth": p.truth, "rel_error": p.rel_error, "ci": p.ci}
            for name, p in fit.parameters.items()
        },
        "fit_implied": fit.implied,
        "fit_rms_db": fit.rms_db,
        "fit_rms_deg": fit.rms_deg,
        "fit_within_2pct": all(
            abs(p.rel_error) <= 0.02 for p in fit.parameters.values() if p.rel_error is not None
        ),
    }


def _figures(results: Mapping[str, SweepResult], out: Path) -> None:
    """Fig. 4.7.4 (both webs on one figure), and the Figs. 4.7.7 / 4.7.8 sweeps' plots."""
    if "fixed-kl10" in results and "fixed-kl2" in results:
        _fig_4_7_4(results["fixed-kl10"], results["fixed-kl2"], out / "fig_4_7_4.png")
    for key, fig in (("oversteer", "fig_4_7_7.png"), ("understeer", "fig_4_7_8.png")):
        res = results.get(key)
        if res is not None and res.out is not None:
            shutil.copyfile(res.out / PLOT_NAME, out / fig)


def _pct(v: Any) -> str:
    return "-" if v is None else f"{100 * v:+.2f} %"


def _markdown(s: dict[str, Any]) -> str:
    lines = [
        f"# §4.7 on the virtual rig ({'with' if s['noise'] else 'without'} sensor noise)",
        "",
        f"Tolerance {s['tolerance_db']} dB / {s['tolerance_deg']} deg.",
        "",
        "| item | experiment | fidelity | points | worst dB | worst deg | ok | max cycles "
        "| fit KL | fit T1 | fit L/L1 | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, e in s["items"].items():
        fit = e.get("fit", {})
        lines.append(
            f"| {key} | {e['experiment']} | {e['fidelity']} | {e['points']} | "
            f"{e['worst_err_db']:.3f} | {e['worst_err_deg']:.2f} | "
            f"{'yes' if e['within_tolerance'] else 'NO'} | {e['max_cycles']} | "
            f"{_pct(fit.get('KL', {}).get('rel_error'))} | "
            f"{_pct(fit.get('T1', {}).get('rel_error'))} | "
            f"{_pct(fit.get('L_over_L1', {}).get('rel_error'))} | {e['wall_s']:.1f} |"
        )
    cl = s["items"].get("closed-loop")
    if cl:
        lines += [
            "",
            f"Closed loop against the design's prediction: L {cl['worst_err_db']:.3f} dB / "
            f"{cl['worst_err_deg']:.2f} deg, S {cl['worst_S_err_db']:.3f} dB / "
            f"{cl['worst_S_err_deg']:.2f} deg, T {cl['worst_T_err_db']:.3f} dB / "
            f"{cl['worst_T_err_deg']:.2f} deg.",
        ]
    lines.append("")
    return "\n".join(lines)
