"""Fit the web's parameters to a measured sweep (``hil fit``).

The model is the second-order theory of the sweep's experiment (Eq. 4.2.7 for the
fixed roller, Eq. 4.4.4 for the steering guide; 4.3.8 / 4.5.5 when ``nT/AG`` is
fitted too) or, with ``order=1``, Chapter III's. Its parameters ``KL`` (``K_e L``
with shear), ``T1`` and, for the steering guide, ``L/L1`` are found by nonlinear
least squares (:func:`scipy.optimize.least_squares`) on the complex response in
logarithmic form: for each point the residual is ``log(H_model / H_measured)``,
whose real part is the amplitude error in nepers and whose imaginary part the phase
error in radians, each divided by the point's 1-sigma noise (from
:mod:`hil.frequency_response`) combined with a floor of ``floor`` (0.3 %, 0.026 dB / 0.17 deg)
for what the noise figure does not cover (the rig's own discretisation, residual
transients). The parameters are fitted as logarithms (they are positive and span
decades), starting from the best point of a coarse grid, so no prior value is needed.

By default a *timing skew* between the input and output channels is fitted as well, a
nuisance parameter (``skew=False`` leaves it out). The virtual rig needs it: its plant
steps at 0.5 ms and the web sees each new input for the step that ends with it, a
0.25 ms lead of the output channel that shifts the phase by ``omega * 0.25 ms``
(0.55 deg at ``omega T1 = 8``). Without the skew term the fit absorbs that lead in
``KL`` (about +1.5 % on the §4.7 web); with it the fit returns the skew (0.25 ms) and
the web's parameters to about 0.02 %. A real rig's heads have their own skew.

Confidence intervals come from the Jacobian at the solution: ``cov = s^2 (J^T J)^-1``
with ``s^2`` the residual variance per degree of freedom, and Student's ``t``.

What the fit implies (:attr:`FitResult.implied`):

* ``EI = T (L / KL)^2`` from ``K = sqrt(T / EI)`` (Eq. 2.1.9) with the measured tension
  and the span length ``L`` (with shear, ``KL = K_e L sqrt(1 + nT/AG)``, Eq. 2.4.9),
  and ``E = EI / I`` with ``I = t W^3 / 12``;
* the web speed ``V = L / T1`` (Eq. 3.2.4), to compare with the measured one;
* for the steering guide the instant-centre distance ``L1 = L / (L/L1)``;
* with shear, the shear modulus ``G = n T / (A nT/AG)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import stats
from scipy.optimize import least_squares

from guidectl.errors import ConfigError, ExperimentError, PhysicsInputError
from guidectl.physics.static import curvature_factor
from hil.sweep_results import SweepResult, json_safe
from hil.theory import WebParameters, web_response

__all__ = ["FIT_PARAMETERS", "FitParameter", "FitResult", "fit_sweep"]

FIT_PARAMETERS: dict[str, tuple[str, ...]] = {
    "fixed-roller": ("KL", "T1"),
    "steering-guide": ("KL", "T1", "L_over_L1"),
}
"""Parameters fitted per experiment (``shear`` is added on request)."""

_TRUTH_KEYS = {"KL": "KL", "T1": "T1_s", "L_over_L1": "L_over_L1"}
_UNITS = {"KL": "", "T1": "s", "L_over_L1": "", "shear": "", "skew": "s"}
_LOG = {"KL", "T1", "L_over_L1"}
N_SHEAR = 1.2


@dataclass(frozen=True)
class FitParameter:
    """One fitted parameter.

    Attributes
    ----------
    name : str
        ``KL``, ``T1``, ``L_over_L1`` or ``shear``.
    value, std : float
        Estimate and its standard error.
    ci : (float, float)
        Confidence interval.
    truth : float, optional
        The value the virtual rig ran with (from the sweep's header).
    unit : str
        SI unit.
    """

    name: str
    value: float
    std: float
    ci: tuple[float, float]
    truth: float | None = None
    unit: str = ""

    @property
    def rel_error(self) -> float | None:
        """``value / truth - 1`` when the truth is known."""
        if self.truth is None or self.truth == 0:
            return None
        return self.value / self.truth - 1.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "value": self.value,
            "std": self.std,
            "ci": list(self.ci),
            "truth": self.truth,
            "rel_error": self.rel_error,
            "unit": self.unit,
        }


@dataclass(frozen=True)
class FitResult:
    """The outcome of :func:`fit_sweep`.

    Attributes
    ----------
    experiment : str
        The sweep's experiment.
    order : int
        Theory order of the model.
    parameters : dict of str to FitParameter
        The fitted parameters.
    implied : dict
        Derived physical quantities (see the module docstring), each with a
        ``value`` and ``std`` (and, where the rig's value is known, ``expected``).
    rms_db, rms_deg : float
        Rms amplitude and phase misfit of the model at the points.
    points, dof : int
        Points used and degrees of freedom.
    confidence : float
        Level of :attr:`FitParameter.ci`.
    success : bool
        The optimiser's verdict.
    message : str
        The optimiser's message.
    """

    experiment: str
    order: int
    parameters: dict[str, FitParameter]
    implied: dict[str, dict[str, Any]]
    rms_db: float
    rms_deg: float
    points: int
    dof: int
    confidence: float
    success: bool
    message: str
    residuals_db: list[float] = field(default_factory=list)
    residuals_deg: list[float] = field(default_factory=list)

    def __getitem__(self, name: str) -> float:
        return self.parameters[name].value

    def to_dict(self) -> dict[str, Any]:
        """JSON-able."""
        return json_safe(
            {
                "experiment": self.experiment,
                "order": self.order,
                "parameters": {k: p.to_dict() for k, p in self.parameters.items()},
                "implied": self.implied,
                "rms_db": self.rms_db,
                "rms_deg": self.rms_deg,
                "points": self.points,
                "dof": self.dof,
                "confidence": self.confidence,
                "success": self.success,
                "message": self.message,
                "residuals_db": self.residuals_db,
                "residuals_deg": self.residuals_deg,
            }
        )


def _exp(v: float) -> float:
    """``exp`` that saturates to inf instead of overflowing (an unbounded interval)."""
    return math.inf if v > 700.0 else (math.nan if math.isnan(v) else math.exp(v))


def _params(names: tuple[str, ...], x: NDArray[np.float64], fixed_ratio: float) -> WebParameters:
    v = {n: (math.exp(x[i]) if n in _LOG else float(x[i])) for i, n in enumerate(names)}
    return WebParameters(
        KL=v["KL"],
        T1=v["T1"],
        L_over_L1=v.get("L_over_L1", fixed_ratio),
        shear=v.get("shear", 0.0),
    )


def fit_sweep(
    source: SweepResult | str | Path,
    *,
    shear: bool = False,
    skew: bool = True,
    order: int = 2,
    confidence: float = 0.95,
    floor: float = 3e-3,
) -> FitResult:
    """Fit ``KL``, ``T1`` (and ``L/L1``, optionally ``nT/AG``) to a measured sweep.

    Parameters
    ----------
    source : SweepResult or path
        The sweep, or its result directory.
    shear : bool
        Also fit ``nT/AG`` (second order only).
    skew : bool
        Also fit (default) a timing skew ``tau`` between the two recorded channels, a
        nuisance parameter in s: the measured output channel leads by ``tau``, so the
        model is
        ``H exp(j omega tau)`` for the fixed roller and ``1 + (H - 1) exp(j omega tau)``
        for the steering guide (whose output channel is the web relative to the roller,
        ``(Y_L - Z)/Z = H - 1``). The virtual rig's plant step shows as ``tau`` of half
        its 0.5 ms step (the web sees each input sample for the step that ends with it).
    order : {1, 2}
        Theory order of the model (1 cannot identify ``KL``; it is then left out).
    confidence : float
        Level of the confidence intervals.
    floor : float
        Relative error added (in quadrature) to every point's noise figure.

    Returns
    -------
    FitResult

    Raises
    ------
    ConfigError
        For an experiment without a web model (closed loop) or bad options.
    ExperimentError
        For too few points.
    """
    res = source if isinstance(source, SweepResult) else SweepResult.load(source)
    exp = res.experiment
    if exp not in FIT_PARAMETERS:
        raise ConfigError(f"hil fit fits web sweeps (fixed-roller, steering-guide), not {exp!r}")
    if order not in (1, 2):
        raise ConfigError(f"order must be 1 or 2 (got {order!r})")
    if not (0 < confidence < 1):
        raise ConfigError(f"confidence must lie in (0, 1) (got {confidence!r})")
    if shear and order == 1:
        raise ConfigError("shear needs the second-order model")
    names = FIT_PARAMETERS[exp]
    if order == 1:
        names = tuple(n for n in names if n != "KL")
    if shear:
        names = (*names, "shear")
    H = res.response
    w = res.omega
    ok = np.isfinite(H) & np.isfinite(w) & (np.abs(H) > 0)
    H, w = H[ok], w[ok]
    notes = []
    if skew and 2 * H.size > len(names) + 1:
        names = (*names, "skew")
    elif skew:
        notes.append("skew not fitted (too few points)")
    rel_noise = res.column("mag_err_db")[ok] / (20.0 / math.log(10.0))
    rel_noise = np.where(np.isfinite(rel_noise), rel_noise, 0.0)
    sigma = np.sqrt(rel_noise**2 + floor**2)
    n = int(H.size)
    if 2 * n <= len(names):
        raise ExperimentError(f"{n} points cannot determine {len(names)} parameters")
    theory = res.header.get("theory", {})
    fixed_ratio = float(theory.get("L_over_L1") or 1.0)
    fixed_kl = float(theory.get("KL") or 1.0)
    logH = np.log(H)

    def residual(x: NDArray[np.float64]) -> NDArray[np.float64]:
        p = _params(names, x, fixed_ratio)
        if "KL" not in names:
            p = WebParameters(fixed_kl, p.T1, p.L_over_L1, p.shear)
        try:
            Hm = web_response(exp, w, p, order)
        except PhysicsInputError:
            return np.full(2 * n, 1e6)
        if skew:
            lead = np.exp(1j * w * x[-1])
            Hm = Hm * lead if exp == "fixed-roller" else 1.0 + (Hm - 1.0) * lead
        d = np.log(Hm) - logH
        im = (d.imag + math.pi) % (2 * math.pi) - math.pi
        return np.concatenate([d.real / sigma, im / sigma])

    # -- start: the best point of a coarse grid (no prior value needed)
    T1_grid = np.geomspace(0.3 / float(np.max(w)), 3.0 / float(np.min(w)), 24)
    KL_grid = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0) if "KL" in names else (fixed_kl,)
    low = int(np.argmin(w))
    best: tuple[float, NDArray[np.float64]] | None = None
    for kl in KL_grid:
        kc = float(curvature_factor(kl)) if order == 2 else 1.0
        r0 = max(abs(H[low]) / kc, 1e-3)
        for t1 in T1_grid:
            vals = {
                "KL": math.log(kl),
                "T1": math.log(t1),
                "L_over_L1": math.log(r0),
                "shear": 0.05,
                "skew": 0.0,
            }
            x0 = np.array([vals[nm] for nm in names])
            c = float(np.sum(residual(x0) ** 2))
            if best is None or c < best[0]:
                best = (c, x0)
    assert best is not None
    lower = {"KL": math.log(0.05), "shear": 0.0, "skew": -0.01}
    upper = {"KL": math.log(500.0), "shear": 2.0, "skew": 0.01}
    lo = np.array([lower.get(nm, -np.inf) for nm in names])
    hi = np.array([upper.get(nm, np.inf) for nm in names])
    x0 = np.clip(best[1], lo + 1e-9, hi - 1e-9)
    sol = least_squares(residual, x0, bounds=(lo, hi), method="trf", x_scale="jac")
    dof = 2 * n - len(names)
    J = sol.jac
    s2 = 2.0 * sol.cost / dof if dof > 0 else math.nan
    try:
        cov = np.linalg.inv(J.T @ J) * s2
    except np.linalg.LinAlgError:
        cov = np.full((len(names), len(names)), math.nan)
    tq = float(stats.t.ppf(0.5 * (1.0 + confidence), dof)) if dof > 0 else math.nan
    truth = res.header.get("rig", {})
    params: dict[str, FitParameter] = {}
    for i, nm in enumerate(names):
        sd = math.sqrt(cov[i, i]) if np.isfinite(cov[i, i]) and cov[i, i] >= 0 else math.nan
        if nm in _LOG:
            val = math.exp(sol.x[i])
            ci = (_exp(sol.x[i] - tq * sd), _exp(sol.x[i] + tq * sd))
            std = val * sd
        else:
            val = float(sol.x[i])
            ci = (val - tq * sd, val + tq * sd)
            std = sd
        t = truth.get(_TRUTH_KEYS.get(nm, ""))
        params[nm] = FitParameter(nm, val, std, ci, None if t is None else float(t), _UNITS[nm])
    if "KL" not in params:
        params["KL"] = FitParameter("KL", fixed_kl, math.nan, (math.nan, math.nan), None, "")
    r = residual(sol.x) * np.concatenate([sigma, sigma])
    res_db = (20.0 / math.log(10.0)) * r[:n]
    res_deg = np.degrees(r[n:])
    implied = _implied(res, params, cov, names)
    return FitResult(
        experiment=exp,
        order=order,
        parameters=params,
        implied=implied,
        rms_db=float(np.sqrt(np.mean(res_db**2))),
        rms_deg=float(np.sqrt(np.mean(res_deg**2))),
        points=n,
        dof=dof,
        confidence=confidence,
        success=bool(sol.success),
        message="; ".join(
            ["converged" if sol.success else f"did not converge ({sol.message})", *notes]
        ),
        residuals_db=[float(v) for v in res_db],
        residuals_deg=[float(v) for v in res_deg],
    )


def _implied(
    res: SweepResult,
    params: dict[str, FitParameter],
    cov: NDArray[np.float64],
    names: tuple[str, ...],
) -> dict[str, dict[str, Any]]:
    """EI, E, V (and L1, G) from the fit, with delta-method standard errors."""
    h = res.header
    web = h.get("web", {})
    start = h.get("start", {})
    span = float(web.get("span_m") or h.get("theory", {}).get("span_m") or math.nan)
    tension = float(start.get("tension_N") or math.nan)
    speed = float(start.get("speed_m_s") or math.nan)
    inertia = float(web.get("I_m4") or math.nan)
    area = float(web.get("thickness_m") or math.nan) * float(web.get("width_m") or math.nan)
    idx = {nm: i for i, nm in enumerate(names)}

    def var(*terms: tuple[str, float]) -> float:
        """Variance of a log-linear combination: sum of coef * log(param)."""
        g = np.zeros(len(names))
        for nm, coef in terms:
            if nm in idx:
                g[idx[nm]] = coef
        v = float(g @ cov @ g)
        return v if v >= 0 else math.nan

    out: dict[str, dict[str, Any]] = {}
    kel = params["KL"].value
    phi = params["shear"].value if "shear" in params else 0.0
    kl = kel * math.sqrt(1.0 + phi)
    if "KL" in names:
        ei = tension * (span / kl) ** 2
        rel = math.sqrt(var(("KL", -2.0)))
        out["EI_N_m2"] = {"value": ei, "std": ei * rel}
        out["E_Pa"] = {
            "value": ei / inertia,
            "std": ei / inertia * rel,
            "expected": web.get("material_modulus_Pa"),
        }
    t1 = params["T1"].value
    v = span / t1
    out["speed_m_s"] = {"value": v, "std": v * math.sqrt(var(("T1", -1.0))), "expected": speed}
    if "L_over_L1" in params:
        ratio = params["L_over_L1"].value
        out["L1_m"] = {
            "value": span / ratio,
            "std": span / ratio * math.sqrt(var(("L_over_L1", -1.0))),
            "expected": h.get("profile", {}).get("L1_m"),
        }
        kc = float(curvature_factor(kel, phi)) if kel > 0 else math.nan
        out["Kc_L_over_L1"] = {"value": kc * ratio, "std": math.nan}
    if "shear" in params and phi > 0:
        g = N_SHEAR * tension / (area * phi)
        out["G_Pa"] = {"value": g, "std": g * params["shear"].std / phi}
    return out
