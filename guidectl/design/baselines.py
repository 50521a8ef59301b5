"""The SIMC PI baseline: Skogestad's rule on a first-order-plus-delay fit of the loop plant.

Reference: S. Skogestad, "Simple analytic rules for model reduction and PID controller
tuning", *J. Process Control* 13 (2003) 291-309 (SIMC; the half rule, section 3).

Model (:func:`fit_fopdt`): ``G(s) ~ k e^{-theta s} / (tau1 s + 1)``.

* ``theta`` by the half rule: the delays of the discrete loop (the link's ``k`` cycles
  and half a sample for the zero-order hold) plus half of the smallest lag that is
  dropped, the servo's ``tau`` (the other half would go to ``tau1``, which is fitted);
* ``k`` and ``tau1`` by least squares on the discrete plant's step response over
  ``8 T1`` (the plant's immediate jump -- the lateral shift of the roller -- and its
  slow rise on the web's poles do not fit one lag exactly; the fit is the practitioner's).

Rule (:func:`simc_pi`), for the default ``tau_c = theta`` ("tight control")::

    Kc = tau1 / (k (tau_c + theta)),   tau_I = min(tau1, 4 (tau_c + theta))

The PI gets the same limits, anti-windup and no feed-forward as every
:class:`~guidectl.design.controller.Controller`; it is discretised by Tustin pre-warped
at ``1/(tau_c + theta)``, the SIMC loop's crossover.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import control
import numpy as np
from numpy.typing import ArrayLike
from scipy.optimize import least_squares

from guidectl.design.compensator import Compensator
from guidectl.design.model import LoopPlant
from guidectl.errors import ConfigError

__all__ = ["FOPDT", "fit_fopdt", "fit_fopdt_step", "simc_pi"]


@dataclass(frozen=True)
class FOPDT:
    """``k e^{-theta s} / (tau1 s + 1)``.

    Attributes
    ----------
    k : float
        Static gain.
    tau1 : float
        Time constant, s.
    theta : float
        Effective delay, s.
    rms_residual : float
        RMS misfit of the step response (same unit as ``k``), nan if not fitted.
    """

    k: float
    tau1: float
    theta: float
    rms_residual: float = math.nan

    def step(self, t: ArrayLike) -> Any:
        """Unit-step response at times ``t``."""
        t = np.asarray(t, dtype=float)
        return np.where(t > self.theta, self.k * (1.0 - np.exp(-(t - self.theta) / self.tau1)), 0.0)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able."""
        return asdict(self)


def fit_fopdt_step(t: ArrayLike, y: ArrayLike, theta: float | None = None) -> FOPDT:
    """Least-squares FOPDT fit of a unit-step response.

    Parameters
    ----------
    t, y : array_like
        Times (s) and the response to a unit step at ``t = 0``.
    theta : float, optional
        Fix the delay (s); fitted if omitted.

    Returns
    -------
    FOPDT
    """
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if t.shape != y.shape or t.size < 10:
        raise ConfigError("fopdt: need matching t and y with at least 10 samples")
    k0 = float(y[-1]) if y[-1] != 0 else float(np.max(np.abs(y)))
    span = float(t[-1] - t[0])
    # initial guess: the 63 % time
    i63 = int(np.argmax(np.abs(y) >= 0.632 * abs(k0))) if k0 else 0
    tau0 = max(float(t[i63]), span / 100.0)
    if theta is None:

        def res3(p: Any) -> Any:
            return FOPDT(p[0], p[1], p[2]).step(t) - y

        sol = least_squares(
            res3,
            [k0, tau0, 0.0],
            bounds=([-np.inf, 1e-9, 0.0], [np.inf, np.inf, span / 2]),
            x_scale=[abs(k0) or 1.0, tau0, tau0],
        )
        k, tau1, th = (float(v) for v in sol.x)
    else:
        th = float(theta)

        def res2(p: Any) -> Any:
            return FOPDT(p[0], p[1], th).step(t) - y

        sol = least_squares(
            res2,
            [k0, tau0],
            bounds=([-np.inf, 1e-9], [np.inf, np.inf]),
            x_scale=[abs(k0) or 1.0, tau0],
        )
        k, tau1 = (float(v) for v in sol.x)
    return FOPDT(k, tau1, th, float(np.sqrt(np.mean(sol.fun**2))))


def fit_fopdt(plant: LoopPlant, Ts: float | None = None) -> FOPDT:
    """FOPDT fit of the loop plant (``theta`` by the half rule, see the module notes)."""
    Ts = plant.Ts if Ts is None else float(Ts)
    theta = plant.delay_cycles * Ts + 0.5 * Ts + 0.5 * plant.servo_tau
    t = np.arange(0.0, 8.0 * max(plant.T1, plant.T2), Ts)
    y = control.forced_response(plant.discrete(Ts), t, np.ones_like(t)).outputs
    return fit_fopdt_step(t, np.asarray(y, dtype=float), theta=theta)


def simc_pi(model: FOPDT, tau_c: float | None = None) -> Compensator:
    """SIMC PI: ``Kc = tau1/(k (tau_c + theta))``, ``tau_I = min(tau1, 4 (tau_c + theta))``.

    Parameters
    ----------
    model : FOPDT
    tau_c : float, optional
        Closed-loop time constant, s (default ``theta``, Skogestad's tight setting).

    Returns
    -------
    Compensator
        ``kind="simc-pi"``.
    """
    tc = model.theta if tau_c is None else float(tau_c)
    if not (tc > 0 and math.isfinite(tc)) and model.theta <= 0:
        raise ConfigError("simc: tau_c + theta must be > 0 (a model without delay needs tau_c)")
    if model.k == 0 or not model.tau1 > 0:
        raise ConfigError(f"simc: need k != 0 and tau1 > 0 (got {model.k!r}, {model.tau1!r})")
    s = tc + model.theta
    kc = model.tau1 / (model.k * s)
    ti = min(model.tau1, 4.0 * s)
    return Compensator("simc-pi", kc, ti, prewarp=1.0 / s)
