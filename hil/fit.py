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
nuisance parameter (``skew=False`` leaves it out). The idealised virtual rig needs it: its
plant steps at 0.5 ms and the web sees each new input for the step that ends with it, a
0.25 ms lead of the output channel that shifts the phase by ``omega * 0.25 ms``
(0.55 deg at ``omega T1 = 8``). Without the skew term the fit absorbs that lead in
``KL`` (about +1.5 % on the §4.7 web); with it the fit returns the skew (0.25 ms) and
the web's parameters to about 0.02 %. A real rig's heads have their own skew.

The real web (:class:`WebModel`): on a real rig, and on the virtual rig's default
``machine`` plant, the web is not the thesis' idealised one. ``KL`` is then ``K L =
L sqrt(T/EI)`` (Eq. 2.1.9, what ``rig.truth`` states) and the model adds what follows
from it with the profile's web (thickness, width, density, shear modulus or Poisson
ratio) and the measured tension: the shear ``nT/AG = n T / (A G)`` (Eq. 4.3.8 / 4.5.5,
``G = E / (2 (1 + nu))`` when only ``nu`` is given), the velocity-corrected tension
``K_v = K sqrt(1 - rho A V^2 / T)`` (Eq. 2.5.4, ``V = L / T1``) and the web mass of
Ch. V with ``W4`` (Eq. 5.1.30): the translation moment ratio ``MR_tr`` scales the span's
lateral stiffness, so the massless ``N/D`` (``D(0) = 1``) becomes ``N/(D + MR_tr - 1)``
for the steering guide (the form of Eq. 5.2.2) and ``(N + MR_tr - 1)/(D + MR_tr - 1)``
for the fixed roller (the stiffness acts on ``y_L - y_0``). The channels: the ``y_L``
head is fixed in space and lags (``skew`` on the whole output, ``H exp(j omega tau)``,
for both experiments); the virtual rig's web also leads its slider feedback by half its
plant step (``rig.plant_step_s``), which the steering guide's model includes. Measured
on the machine rig (lockstep, default noise, seeds 1-5): the idealised model misses
``KL`` by 9-12 % (fixed roller) and 80-125 % (steering guide); this one by < 2 %
(``tests/hil/test_fit_mismatched_rig.py``).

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
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import stats
from scipy.optimize import least_squares

from guidectl.errors import ConfigError, ExperimentError, PhysicsInputError, StoredSweepError
from guidectl.physics import dynamics
from guidectl.physics.mass import moment_ratios
from guidectl.physics.static import curvature_factor
from hil.sweep_results import SweepResult, json_safe
from hil.theory import WebParameters, web_response

__all__ = ["FIT_PARAMETERS", "FitParameter", "FitResult", "WebModel", "fit_sweep"]

FIT_PARAMETERS: dict[str, tuple[str, ...]] = {
    "fixed-roller": ("KL", "T1"),
    "steering-guide": ("KL", "T1", "L_over_L1"),
}
"""Parameters fitted per experiment (``shear`` is added on request)."""

_TRUTH_KEYS = {"KL": "KL", "T1": "T1_s", "L_over_L1": "L_over_L1"}
_UNITS = {"KL": "", "T1": "s", "L_over_L1": "", "shear": "", "skew": "s"}
_LOG = {"KL", "T1", "L_over_L1"}
N_SHEAR = 1.2
IDEAL_FIDELITIES = ("first", "second", "numeric")
"""The virtual rig's idealised webs (what :func:`hil.theory.web_response` describes; the
same as :data:`firmware_sim.plant.IDEAL_FIDELITIES`, which a test checks)."""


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


def _num_den(
    experiment: str, omega: NDArray[np.float64], p: WebParameters, order: int
) -> tuple[NDArray[np.complex128], NDArray[np.complex128]]:
    """Numerator and denominator (constant term 1) of Eq. 4.2.7 / 4.4.4 at ``omega``."""
    if experiment == "fixed-roller":
        tf = dynamics.fixed_roller(p.KL, p.T1, shear=p.shear, order=order)
    else:
        tf = dynamics.steering_guide(p.KL, p.T1, p.L_over_L1, shear=p.shear, order=order)
    s = 1j * omega
    num = np.polyval(np.asarray(tf.num[0][0], dtype=float), s)
    den = np.polyval(np.asarray(tf.den[0][0], dtype=float), s)
    return np.asarray(num, dtype=np.complex128), np.asarray(den, dtype=np.complex128)


@dataclass(frozen=True)
class WebModel:
    """The web the fit's model describes, besides the fitted parameters.

    ``ideal`` (the thesis' idealised rigs, ``--fidelity first|second|numeric``, and
    synthetic sweeps): Eq. 4.2.7 / 4.4.4 with ``KL`` meaning ``K_e L``. Otherwise the
    web of a real machine (and of the virtual rig's ``machine`` plant), with ``KL``
    meaning ``K L = L sqrt(T/EI)`` (Eq. 2.1.9) and, from the profile's web and the
    measured tension, what follows from it (module notes): the shear ``nT/AG``, the
    velocity-corrected tension (Eq. 2.5.4) and the web mass (Ch. V).

    Attributes
    ----------
    experiment : str
        ``fixed-roller`` or ``steering-guide``.
    order : int
        Theory order.
    ideal : bool
        The idealised web (no mass, no velocity effect, shear only if fitted).
    span, tension, area, inertia : float
        ``L`` (m), measured ``T`` (N), ``A = t W`` (m^2), ``I = t W^3/12`` (m^4).
    width, density : float
        ``W`` (m) and the web's density (kg/m^3; 0: massless).
    shear_modulus, poisson_ratio : float or None
        The web's ``G`` (Pa), or ``nu`` for ``G = E / (2 (1 + nu))`` (neither: no shear).
    fit_shear : bool
        ``nT/AG`` is a fitted parameter instead.
    web_lead : float
        The virtual rig's web leads its slider feedback by half its plant step (s; 0 on
        a real rig): the steering guide's ``Y_L - Z`` is modelled with that lead.
    """

    experiment: str
    order: int
    ideal: bool = True
    span: float = math.nan
    tension: float = math.nan
    area: float = math.nan
    inertia: float = math.nan
    width: float = math.nan
    density: float = 0.0
    shear_modulus: float | None = None
    poisson_ratio: float | None = None
    fit_shear: bool = False
    web_lead: float = 0.0

    @classmethod
    def from_header(cls, header: dict[str, Any], order: int, fit_shear: bool) -> WebModel:
        """The model for a sweep's header: ideal for an idealised or unknown web."""
        exp = str(header.get("experiment"))
        prof = header.get("profile") or {}
        web = header.get("web") or {}
        fidelity = (header.get("rig") or {}).get("fidelity")
        if fidelity in IDEAL_FIDELITIES or not prof or order != 2:
            return cls(exp, order, fit_shear=fit_shear)
        t, w = float(web["thickness_m"]), float(web["width_m"])
        return cls(
            exp,
            order,
            ideal=False,
            span=float(web["span_m"]),
            tension=float(header["start"]["tension_N"]),
            area=t * w,
            inertia=t * w**3 / 12.0,
            width=w,
            density=float(prof.get("web_density") or 0.0),
            shear_modulus=prof.get("web_shear_modulus"),
            poisson_ratio=prof.get("web_poisson_ratio"),
            fit_shear=fit_shear,
            web_lead=0.5 * float((header.get("rig") or {}).get("plant_step_s") or 0.0),
        )

    def response(self, omega: NDArray[np.float64], p: WebParameters) -> NDArray[np.complex128]:
        """``Y_L/Y_0`` or ``Y_L/Z`` of the web with parameters ``p`` at ``omega``."""
        if self.ideal:
            return web_response(self.experiment, omega, p, self.order)
        ei = self.tension * (self.span / p.KL) ** 2
        phi = p.shear if self.fit_shear else self.shear_of(ei)
        net = 1.0 - self.density * self.area * (self.span / p.T1) ** 2 / self.tension
        if net <= 0.0:
            raise PhysicsInputError("the web speed reaches the lateral wave speed")
        ke = p.KL * math.sqrt(net / (1.0 + phi))
        num, den = _num_den(self.experiment, omega, replace(p, KL=ke, shear=phi), self.order)
        if self.density > 0.0:  # Ch. V: the translation moment ratio (Eq. 5.2.2's form)
            stress = self.tension / self.area
            w4 = self.density * self.width**2 * (ei / self.inertia) / (12 * (p.T1 * stress) ** 2)
            m = np.asarray(moment_ratios(p.KL, omega * p.T1, w4)[0]) - 1.0
            den = den + m
            if self.experiment == "fixed-roller":
                num = num + m
        return np.asarray(num / den, dtype=complex)

    def shear_of(self, ei: float) -> float:
        """``nT/AG`` of the web with bending stiffness ``ei`` (0 without a shear modulus)."""
        g = self.shear_modulus
        if g is None and self.poisson_ratio is not None:
            g = ei / self.inertia / (2.0 * (1.0 + self.poisson_ratio))
        return 0.0 if g is None else N_SHEAR * self.tension / (self.area * g)

    def effective_kl(self, p: WebParameters) -> tuple[float, float]:
        """``(K L, K_e L)`` of fitted parameters (``K L`` with shear for the ideal web)."""
        if self.ideal:
            return p.KL * math.sqrt(1.0 + p.shear), p.KL
        phi = p.shear if self.fit_shear else self.shear_of(self.tension * (self.span / p.KL) ** 2)
        return p.KL, p.KL / math.sqrt(1.0 + phi)


@dataclass
class _Problem:
    """The least-squares problem: points, their noise, the parameters and the model."""

    experiment: str
    model: WebModel
    names: tuple[str, ...]
    omega: NDArray[np.float64]
    H: NDArray[np.complex128]
    sigma: NDArray[np.float64]
    fixed: WebParameters
    skew: bool

    @property
    def n(self) -> int:
        return int(self.H.size)

    def params(self, x: NDArray[np.float64]) -> WebParameters:
        v = {n: (math.exp(x[i]) if n in _LOG else float(x[i])) for i, n in enumerate(self.names)}
        f = self.fixed
        return WebParameters(
            v.get("KL", f.KL), v["T1"], v.get("L_over_L1", f.L_over_L1), v.get("shear", f.shear)
        )

    def measured(self, x: NDArray[np.float64]) -> NDArray[np.complex128]:
        """What the rig's channels show of the model: output head lag, channel skew."""
        w = self.omega
        Hm = self.model.response(w, self.params(x))
        relative = self.experiment == "steering-guide"
        if relative and self.model.web_lead:
            Hm = 1.0 + (Hm - 1.0) * np.exp(1j * w * self.model.web_lead)
        if self.skew:
            lead = np.exp(1j * w * x[-1])
            Hm = 1.0 + (Hm - 1.0) * lead if relative and self.model.ideal else Hm * lead
        return Hm

    def residual(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        try:
            Hm = self.measured(x)
        except PhysicsInputError:
            return np.full(2 * self.n, 1e6)
        d = np.log(Hm) - np.log(self.H)
        im = (d.imag + math.pi) % (2 * math.pi) - math.pi
        return np.concatenate([d.real / self.sigma, im / self.sigma])


def _check_options(experiment: str, order: int, confidence: float, shear: bool) -> None:
    """One clear error for a sweep or option the fit cannot take."""
    if experiment not in FIT_PARAMETERS:
        raise ConfigError(
            f"hil fit fits web sweeps (fixed-roller, steering-guide), not {experiment!r}"
        )
    if order not in (1, 2):
        raise ConfigError(f"order must be 1 or 2 (got {order!r})")
    if not (0 < confidence < 1):
        raise ConfigError(f"confidence must lie in (0, 1) (got {confidence!r})")
    if shear and order == 1:
        raise ConfigError("shear needs the second-order model")


def _problem(
    res: SweepResult, shear: bool, skew: bool, order: int, floor: float
) -> tuple[_Problem, list[str]]:
    """The points, their 1-sigma noise and the parameters to fit."""
    exp = res.experiment
    names = FIT_PARAMETERS[exp]
    if order == 1:
        names = tuple(n for n in names if n != "KL")
    if shear:
        names = (*names, "shear")
    H, w = res.response, res.omega
    ok = np.isfinite(H) & np.isfinite(w) & (np.abs(H) > 0)
    notes = []
    if skew and 2 * int(np.sum(ok)) > len(names) + 1:
        names = (*names, "skew")
    elif skew:
        notes.append("skew not fitted (too few points)")
        skew = False
    if 2 * int(np.sum(ok)) <= len(names):
        raise ExperimentError(f"{int(np.sum(ok))} points cannot determine {len(names)} parameters")
    distinct = len(np.unique(w[ok]))
    if 2 * distinct <= len(names):
        raise StoredSweepError(
            f"{distinct} distinct frequencies (of {int(np.sum(ok))} points) cannot determine "
            f"{len(names)} parameters ({', '.join(names)})"
        )
    rel_noise = res.column("mag_err_db")[ok] / (20.0 / math.log(10.0))
    rel_noise = np.where(np.isfinite(rel_noise), rel_noise, 0.0)
    theory = res.header.get("theory", {})
    fixed = WebParameters(
        float(theory.get("KL") or 1.0), 1.0, float(theory.get("L_over_L1") or 1.0), 0.0
    )
    model = WebModel.from_header(res.header, order, shear)
    sigma = np.sqrt(rel_noise**2 + floor**2)
    return _Problem(exp, model, names, w[ok], H[ok], sigma, fixed, skew), notes


def _start(pb: _Problem) -> NDArray[np.float64]:
    """The best point of a coarse grid (no prior value needed), within the bounds."""
    w = pb.omega
    T1_grid = np.geomspace(0.3 / float(np.max(w)), 3.0 / float(np.min(w)), 24)
    KL_grid = (0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0) if "KL" in pb.names else (pb.fixed.KL,)
    low = int(np.argmin(w))
    best: tuple[float, NDArray[np.float64]] | None = None
    for kl in KL_grid:
        kc = float(curvature_factor(kl)) if pb.model.order == 2 else 1.0
        r0 = max(abs(pb.H[low]) / kc, 1e-3)
        for t1 in T1_grid:
            vals = {"KL": math.log(kl), "T1": math.log(t1), "L_over_L1": math.log(r0)}
            x0 = np.array([vals.get(nm, 0.05 if nm == "shear" else 0.0) for nm in pb.names])
            c = float(np.sum(pb.residual(x0) ** 2))
            if best is None or c < best[0]:
                best = (c, x0)
    assert best is not None
    lo, hi = _bounds(pb.names)
    return np.clip(best[1], lo + 1e-9, hi - 1e-9)


def _bounds(names: tuple[str, ...]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    lower = {"KL": math.log(0.05), "shear": 0.0, "skew": -0.01}
    upper = {"KL": math.log(500.0), "shear": 2.0, "skew": 0.01}
    lo = np.array([lower.get(nm, -np.inf) for nm in names])
    hi = np.array([upper.get(nm, np.inf) for nm in names])
    return lo, hi


def _solve(pb: _Problem) -> tuple[Any, NDArray[np.float64], int]:
    """Least squares from :func:`_start`; the covariance ``s^2 (J^T J)^-1`` and dof."""
    sol = least_squares(
        pb.residual, _start(pb), bounds=_bounds(pb.names), method="trf", x_scale="jac"
    )
    dof = 2 * pb.n - len(pb.names)
    s2 = 2.0 * sol.cost / dof if dof > 0 else math.nan
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * s2
    except np.linalg.LinAlgError:
        cov = np.full((len(pb.names), len(pb.names)), math.nan)
    return sol, cov, dof


def _parameters(
    pb: _Problem, x: NDArray[np.float64], cov: NDArray[np.float64], tq: float, truth: dict
) -> dict[str, FitParameter]:
    """Estimates, standard errors and intervals (log-fitted ones transformed back)."""
    params: dict[str, FitParameter] = {}
    for i, nm in enumerate(pb.names):
        sd = math.sqrt(cov[i, i]) if np.isfinite(cov[i, i]) and cov[i, i] >= 0 else math.nan
        if nm in _LOG:
            val = math.exp(x[i])
            ci = (_exp(x[i] - tq * sd), _exp(x[i] + tq * sd))
            std = val * sd
        else:
            val = float(x[i])
            ci = (val - tq * sd, val + tq * sd)
            std = sd
        t = truth.get(_TRUTH_KEYS.get(nm, ""))
        params[nm] = FitParameter(nm, val, std, ci, None if t is None else float(t), _UNITS[nm])
    if "KL" not in params:
        params["KL"] = FitParameter("KL", pb.fixed.KL, math.nan, (math.nan, math.nan), None, "")
    return params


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
        Also fit ``nT/AG`` (second order only) instead of taking it from the profile.
    skew : bool
        Also fit (default) a timing skew ``tau`` between the two recorded channels, a
        nuisance parameter in s: the measured output channel leads by ``tau``, so the
        model is ``H exp(j omega tau)`` for the fixed roller and
        ``1 + (H - 1) exp(j omega tau)`` for the steering guide (whose web is computed
        relative to the roller, ``(Y_L - Z)/Z = H - 1``).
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
    _check_options(res.experiment, order, confidence, shear)
    pb, notes = _problem(res, shear, skew, order, floor)
    sol, cov, dof = _solve(pb)
    tq = float(stats.t.ppf(0.5 * (1.0 + confidence), dof)) if dof > 0 else math.nan
    params = _parameters(pb, sol.x, cov, tq, res.header.get("rig", {}))
    r = pb.residual(sol.x) * np.concatenate([pb.sigma, pb.sigma])
    res_db = (20.0 / math.log(10.0)) * r[: pb.n]
    res_deg = np.degrees(r[pb.n :])
    if not pb.model.ideal:
        notes.append("model: the real web (shear, velocity-corrected tension, web mass)")
    return FitResult(
        experiment=res.experiment,
        order=order,
        parameters=params,
        implied=_implied(res, params, cov, pb),
        rms_db=float(np.sqrt(np.mean(res_db**2))),
        rms_deg=float(np.sqrt(np.mean(res_deg**2))),
        points=pb.n,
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
    pb: _Problem,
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
    names = pb.names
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
    phi = params["shear"].value if "shear" in params else 0.0
    kl, kel = pb.model.effective_kl(WebParameters(params["KL"].value, 1.0, 1.0, phi))
    if not pb.model.ideal and "shear" not in params:
        phi = pb.model.shear_of(tension * (span / kl) ** 2)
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
