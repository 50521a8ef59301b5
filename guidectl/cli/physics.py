"""``guidectl web``: look at the thesis' physics (Bode plots, the static table)."""

from __future__ import annotations

import argparse
import math
import warnings

import numpy as np

from guidectl.cli.common import emit_json, finite_float, int_range
from guidectl.errors import ConfigError
from guidectl.physics import dynamics, static
from guidectl.physics.ends import end_functions
from guidectl.plots import BodeCurve, bode_figure

__all__ = ["MAX_POINTS", "add_parser"]

MAX_POINTS = 100_000
"""Most frequencies of ``web bode`` (each is a complex evaluation of two models)."""

_WT1 = finite_float(1e-6, 1e6, why="omega T1 of a Bode plot lies within 1e-6 .. 1e6")


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``web bode`` and ``web static``."""
    web = sub.add_parser("web", help="web physics of the thesis: Bode plots, static table")
    wsub = web.add_subparsers(dest="web_cmd", required=True)

    bode = wsub.add_parser(
        "bode",
        help="first- vs second-order steering-guide Bode plot (Figs. 3.3.2 / 4.4.3)",
        description="Draw Y_L/Z of a steering guide against omega*T1 by Eq. 3.3.4 (first "
        "order) and Eq. 4.4.4 / 4.5.5 (second order).",
    )
    bode.add_argument("--KL", type=float, required=True, help="K L (K_e L with --shear)")
    bode.add_argument("--L-over-L1", type=float, required=True, help="L / L1 of the guide")
    bode.add_argument("--shear", type=float, default=0.0, help="nT/AG (default 0)")
    bode.add_argument("--wT1-min", type=_WT1, default=0.01)
    bode.add_argument("--wT1-max", type=_WT1, default=100.0)
    bode.add_argument(
        "--points",
        type=int_range(2, MAX_POINTS, why=f"a Bode plot needs 2 to {MAX_POINTS} frequencies"),
        default=200,
        help=f"number of frequencies (2..{MAX_POINTS})",
    )
    bode.add_argument("--out", help="PNG file to write")
    bode.add_argument("--json", action="store_true", help="print the curves as one JSON line")
    bode.set_defaults(func=_bode)

    st = wsub.add_parser(
        "static",
        help="print the static table of Ch. II for one or more KL values",
        description="Curvature factor, side force, entry moment and critical correction "
        "(Eqs. 2.1.17-2.1.24, 2.4.17-2.4.21).",
    )
    st.add_argument("--KL", type=float, nargs="+", required=True, help="K L (K_e L with shear)")
    st.add_argument("--shear", type=float, default=0.0, help="nT/AG (default 0)")
    st.add_argument("--W-over-L", type=float, help="W/L, to print the critical angle too")
    st.add_argument("--json", action="store_true", help="print one JSON line")
    st.set_defaults(func=_static)


def _bode(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.L_over_L1) and args.L_over_L1 > 0):
        raise ConfigError(f"--L-over-L1 must be finite and > 0 (got {args.L_over_L1!r})")
    if not args.wT1_min < args.wT1_max:
        raise ConfigError(
            f"--wT1-min ({args.wT1_min:g}) must be below --wT1-max ({args.wT1_max:g})"
        )
    wT1 = np.logspace(math.log10(args.wT1_min), math.log10(args.wT1_max), args.points)
    with np.errstate(all="ignore"), warnings.catch_warnings():  # an overflow is named below
        warnings.simplefilter("ignore", RuntimeWarning)
        g1 = dynamics.steering_guide(args.KL, 1.0, args.L_over_L1, order=1)
        g2 = dynamics.steering_guide(args.KL, 1.0, args.L_over_L1, shear=args.shear, order=2)
        r1 = np.array([complex(g1(1j * w)) for w in wT1])
        r2 = np.array([complex(g2(1j * w)) for w in wT1])
        ssf = float(static.curvature_factor(args.KL, args.shear)) * args.L_over_L1
    if not (np.all(np.isfinite(r1)) and np.all(np.isfinite(r2)) and math.isfinite(ssf)):
        raise ConfigError(
            f"--KL {args.KL:g}: the transfer functions overflow in floating point there "
            "(results not finite); the web's KL lies far below it (the thesis: 0.1-20)"
        )
    if args.out:
        bode_figure(
            [
                BodeCurve(wT1, r1, "first order (3.3.4)", "--"),
                BodeCurve(wT1, r2, f"second order ({'4.5.5' if args.shear else '4.4.4'})"),
            ],
            args.out,
            title=f"Steering guide, KL = {args.KL:g}, L/L1 = {args.L_over_L1:g}, "
            f"Kc L/L1 = {ssf:.3g}",
        )
    if args.json:
        emit_json(
            {
                "KL": args.KL,
                "L_over_L1": args.L_over_L1,
                "shear": args.shear,
                "static_steering_factor": ssf,
                "out": args.out,
                "points": [
                    {
                        "wT1": float(w),
                        "first": {"mag_db": _db(a), "phase_deg": _deg(a)},
                        "second": {"mag_db": _db(b), "phase_deg": _deg(b)},
                    }
                    for w, a, b in zip(wT1, r1, r2, strict=True)
                ],
            }
        )
    elif not args.out:
        print(f"static steering factor Kc*L/L1 = {ssf:.4f}")
        for w, a, b in list(zip(wT1, r1, r2, strict=True))[:: max(1, args.points // 12)]:
            print(
                f"wT1={w:9.3f}  1st {_db(a):7.2f} dB {_deg(a):7.1f} deg   "
                f"2nd {_db(b):7.2f} dB {_deg(b):7.1f} deg"
            )
    else:
        print(f"wrote {args.out} (Kc*L/L1 = {ssf:.4f})")
    return 0


def _db(z: complex) -> float:
    return float(20 * np.log10(abs(z)))


def _deg(z: complex) -> float:
    return float(np.degrees(np.angle(z)))


def _static(args: argparse.Namespace) -> int:
    rows = []
    for kl in args.KL:
        with np.errstate(all="ignore"):  # an overflow is found below, and named
            row = _static_row(kl, args)
        bad = [k for k, v in row.items() if isinstance(v, float) and not math.isfinite(v)]
        if bad:
            raise ConfigError(
                f"--KL {kl:g}: {', '.join(bad)} overflow in floating point there (not "
                "finite); the web's KL lies far below it (the thesis: 0.1-20)"
            )
        rows.append(row)
    if args.json:
        emit_json({"rows": rows})
        return 0
    keys = list(rows[0])
    print("  ".join(f"{k:>16}" for k in keys))
    for row in rows:
        print("  ".join(f"{row[k]:>16.6g}" for k in keys))
    return 0


def _static_row(kl: float, args: argparse.Namespace) -> dict[str, float | bool]:
    """One row of the Ch. II table for ``kl``."""
    ef = end_functions(kl, args.shear)
    row: dict[str, float | bool] = {
        "KL": kl,
        "shear": args.shear,
        "Kc": float(static.curvature_factor(kl, args.shear)),
        "NL_over_T_thetaL": float(static.normal_force_ratio(kl, args.shear)),
        "M0_over_T_yL": float(static.max_moment_ratio(kl, args.shear)),
        "yL_over_W_cr": float(static.critical_correction(kl, args.shear)),
        "f1": float(ef.f1),
        "f2": float(ef.f2),
    }
    if args.W_over_L is not None:
        row["thetaL_cr_rad"] = float(static.critical_angle(kl, args.W_over_L, args.shear))
    return row
