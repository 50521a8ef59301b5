"""Compensators for the guide loop: automatic PI-with-lead design and the Ziegler-Nichols PID.

Why PI with lead (and not PID with a derivative filter)
-------------------------------------------------------
The plant from stroke command to the exiting-span sensor is **type 0** (static gain
``Kc (L/L1) dz/dd``, about 2.1 on the default rig, 0.25 understeering), with the web's
slow pole pair near ``1/T1`` that moves with speed, the exiting span's lag near
``1/T2``, the 15 Hz servo pole and the link delay. Above the web poles the lateral
shift of the roller passes straight through (``Y_L/Z -> 1``), so from about ``3/T1``
up to the servo corner the plant is a nearly flat gain (0.6-0.8) with modest lag
(20-50 deg at 5 Hz, the servo and the exiting span included).

* An upstream step must leave **no steady-state error**, and a type-0 plant gives
  none only with integral action. For a step ``y0``, ``integral y2 dt =
  y0 / (G(0) Ki)`` exactly, so the integral gain ``Ki = Kp/Ti`` *is* the disturbance
  IAE (when the response does not change sign). The design therefore maximises ``Ki``.
* The crossover is capped by the actuator, not by the plant's phase (see the rule
  below). What is left to shape is the phase at that crossover. A lead
  ``(Ta s + 1)/(alpha Ta s + 1)`` centred on ``omega_c`` adds a *stated* phase
  ``phi_m`` (capped at 60 deg) for a *bounded* high-frequency gain ``1/alpha``: its
  knobs are exactly the loop-shaping quantities of the rule, and its gain above
  crossover, which multiplies the 25 um sensor noise into servo commands and stroke
  rate, is known in advance. A PID's derivative ``Td s/(1 + Td s/N)`` is the same
  pole-zero pair in a less useful parametrisation (``N`` fixes the noise gain
  ``Kp (1+N)`` independently of the phase actually needed, and ZN-style tuning puts it
  far above crossover).
* With ``phi_i`` the PI's phase lag and ``phi_m`` the lead's at ``omega_c``,
  ``Ki = omega_c sin(phi_i) sqrt(alpha) / |P(omega_c)|`` and ``PM = 180 + arg P +
  phi_m - phi_i``. Extra lead lets ``phi_i`` grow but costs ``sqrt(alpha)``; it pays
  (to first order) only while ``180 + arg P - PM < 45 deg``. On the shipped rigs at 1 kHz with one
  delay cycle the plant keeps 130-160 deg at the capped crossover, so the search picks
  **no lead** and the PI lag at its cap; the lead switches in by itself for longer
  delays or slower loops (``--delay-cycles``, ``--loop-rate``), which is why the
  structure has it.
* **The PI lag cap (30 deg: the PI zero at 0.58 omega_c) comes from the drive's lost
  motion**, which the linear model lacks. On the linear plant the largest ``Ki`` is an
  integral-dominant PI (lag 80 deg, zero above crossover). On the honest rig, whose
  ball screw has 25 um of backlash and Coulomb friction, that controller hunts: with
  neither noise nor disturbance the web oscillates at ~2 Hz, 6.4 um rms (backlash's
  describing function adds up to 90 deg of lag at small amplitudes, and an
  integral-dominant loop keeps a phase below -90 deg over the whole band under
  crossover, where the backlash locus lies). Measured (lockstep, seed 1, 12 s, no
  noise, no disturbance; web rms) by cap: 80 deg 6.4 um, 60 deg 3.5, 45 deg 1.7, 30 deg
  1.9 (the SIMC PI: 1.0); true p99 about the mean under the full default disturbance
  and noise: 21.2 / 15.8 / 14.2 / 12.1 um on the default rig, 30.2 / - / 16.2 / 15.2 um
  on the oversteering rig. The feed-forward carries the disturbance, so the feedback
  loses little by giving up integral gain.

Against Ziegler-Nichols
-----------------------
ZN on this plant crosses over near 100 Hz (7x the servo corner) with PM ~34 deg and
GM ~3 dB, below both targets; on the *linear, noise-free* model its disturbance IAE is
~80x smaller than the design's, because its integral gain is. It pays with 70 %
overshoot, ~2 m/s of stroke rate asked for by a 1 mm guide-point step (the servo
gives 0.1 m/s), and a noise gain ``Kp (1 + N)`` ~ 100: on the virtual rig with its
25 um sensor noise the ZN loop rides the servo's rate limit (measured: the command
moves by the full rate step in 94 % of the cycles of a 10 s lockstep run, mostly
alternating: noise amplified ~100x through the derivative) and loses to the design
on IAE (see ``tests/design/test_design_virtual_rig.py``), except on the
understeering rig, whose static gain of 0.25 leaves the design's capped ``Ki`` slow.
Its 3 dB gain margin is also a margin on the delay: ZN tuned for one cycle of delay is
unstable with none or with two (``guidectl design --delay-cycles 0`` / ``2`` shows it),
where the design keeps PM > 58 deg and GM > 30 dB.

Design rule (``design_pi_lead``)
--------------------------------
1. ``omega_c <= min(omega_servo / 3, omega_s / 20)``: a third of the servo corner keeps
   the servo's lag at ``omega_c`` below 18.4 deg and its gain within 0.5 dB, so the
   linear servo model (and the rate limit, which the linear model lacks) matter
   little; a twentieth of the sampling frequency keeps Tustin and the hold honest.
2. Lead ``phi_m`` in ``0..60 deg`` (5 deg steps) centred on ``omega_c``; PI lag
   ``phi_i = min(max_pi_lag (30 deg), 180 + arg P(omega_c) + phi_m - PM_design)``;
   ``Kp`` sets ``|L(omega_c)| = 1``. ``PM_design = 45 + 5`` deg and ``GM_design = 6 + 2`` dB
   on the **discrete** loop with the delay, the slack covering gain-schedule
   interpolation. The ``phi_m`` with the largest ``Ki`` that meets the margins wins.
3. Rate check: the closed loop is simulated for a 1 mm upstream step; the peak stroke
   rate the servo is asked for, ``(u - d)/tau``, must stay below ``servo.max_rate``.
   If no candidate passes 2-3, ``omega_c`` is lowered by 10 % and the search repeats.
4. Discretisation: Tustin with pre-warping at ``omega_c``
   (``control.sample_system(C, Ts, 'tustin', prewarp_frequency=omega_c)``), so the
   discrete compensator equals the continuous one exactly at crossover.

The baseline (``ziegler_nichols``) is the classic ultimate-gain PID on the same discrete
plant: ``Kp = 0.6 Ku, Ti = Pu/2, Td = Pu/8``, derivative filter ``N = 10``.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import asdict, dataclass, replace
from typing import Any

import control
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import brentq

from guidectl.design.analysis import (
    fast_margins,
    frequency_grid,
    peak_rate_for_upstream_step,
)
from guidectl.design.model import LoopPlant
from guidectl.errors import ConfigError

__all__ = [
    "Compensator",
    "DesignSpec",
    "PointDesign",
    "best_pi_lead",
    "design_pi_lead",
    "ultimate_gain",
    "ziegler_nichols",
]

log = logging.getLogger(__name__)


def lead_alpha(phase_deg: float) -> float:
    """``alpha = (1 - sin phi) / (1 + sin phi)`` of a lead with maximum phase ``phi``."""
    s = math.sin(math.radians(phase_deg))
    return (1.0 - s) / (1.0 + s)


@dataclass(frozen=True)
class Compensator:
    """``C(s) = Kp [ (1 + 1/(Ti s)) (Ta s + 1)/(alpha Ta s + 1) + Td s/(1 + Td s/N) ]``.

    The automatic design uses the PI-lead part (``Td = 0``); the Ziegler-Nichols
    baseline the PID part (no lead). The lead is stored by its maximum phase and the
    frequency of that maximum, which interpolate well across a gain schedule.

    Parameters
    ----------
    kind : {"pi-lead", "pid"}
        Label.
    Kp : float
        Proportional gain, m/m (stroke per sensed web error).
    Ti : float
        Integral time, s (``Ki = Kp/Ti``).
    lead_phase_deg : float
        Lead's maximum phase, deg (0: no lead).
    lead_frequency : float
        Frequency of the lead's maximum phase, rad/s.
    Td : float
        Derivative time, s (0: none).
    N : float
        Derivative filter ratio.
    prewarp : float
        Tustin pre-warp frequency, rad/s (the design crossover).
    """

    kind: str
    Kp: float
    Ti: float
    lead_phase_deg: float = 0.0
    lead_frequency: float = 1.0
    Td: float = 0.0
    N: float = 10.0
    prewarp: float = 1.0

    # -- derived -----------------------------------------------------------------------
    @property
    def Ki(self) -> float:
        """Integral gain ``Kp/Ti``, 1/s."""
        return self.Kp / self.Ti

    @property
    def alpha(self) -> float:
        """Lead pole/zero ratio (1 without lead)."""
        return lead_alpha(self.lead_phase_deg)

    @property
    def Ta(self) -> float:
        """Lead zero time constant ``1/(omega_m sqrt(alpha))``, s (0 without lead)."""
        if self.lead_phase_deg <= 0.0:
            return 0.0
        return 1.0 / (self.lead_frequency * math.sqrt(self.alpha))

    @property
    def hf_gain(self) -> float:
        """Gain at infinite frequency of the continuous compensator."""
        return self.Kp * (1.0 / self.alpha + (self.N if self.Td > 0 else 0.0))

    def continuous(self) -> control.TransferFunction:
        """The continuous compensator as a transfer function."""
        pi = control.tf([self.Ti, 1.0], [self.Ti, 0.0])
        if self.lead_phase_deg > 0.0:
            ta = self.Ta
            pi = pi * control.tf([ta, 1.0], [self.alpha * ta, 1.0])
        c = pi
        if self.Td > 0.0:
            c = c + control.tf([self.Td, 0.0], [self.Td / self.N, 1.0])
        c = self.Kp * c
        return control.tf(c.num[0][0], c.den[0][0], inputs=["e"], outputs=["u"], name=self.kind)

    def discrete(self, Ts: float) -> control.TransferFunction:
        """Tustin with pre-warping at :attr:`prewarp` (exact match there); cached."""
        return _tustin(self, float(Ts))

    def warped_period(self, Ts: float) -> float:
        """``T' = 2 tan(w Ts/2)/w``: Tustin at ``Ts`` pre-warped at ``w`` is Tustin at ``T'``."""
        w = self.prewarp
        return 2.0 * math.tan(0.5 * w * Ts) / w

    def response(self, omega: NDArray[np.float64], Ts: float | None = None) -> Any:
        """Frequency response: continuous (``Ts=None``) or of :meth:`discrete` on ``|z| = 1``.

        The Tustin-prewarped discrete response is the continuous one at
        ``s = j (2/T') tan(omega Ts/2)``, evaluated here in closed form.
        """
        omega = np.asarray(omega, dtype=float)
        if Ts is None:
            s = 1j * omega
        else:
            s = 1j * (2.0 / self.warped_period(Ts)) * np.tan(0.5 * omega * Ts)
        c = 1.0 + 1.0 / (self.Ti * s)
        if self.lead_phase_deg > 0.0:
            ta = self.Ta
            c = c * (ta * s + 1.0) / (self.alpha * ta * s + 1.0)
        if self.Td > 0.0:
            c = c + self.Td * s / (1.0 + self.Td * s / self.N)
        return self.Kp * c

    def to_dict(self) -> dict[str, Any]:
        """JSON-able parameters (plus ``Ki``, ``alpha``, ``Ta``)."""
        d = asdict(self)
        d.update(Ki=self.Ki, alpha=self.alpha, Ta=self.Ta, prewarp_hz=self.prewarp / (2 * math.pi))
        return d


@functools.lru_cache(maxsize=512)
def _tustin(comp: Compensator, Ts: float) -> control.TransferFunction:
    return control.sample_system(
        comp.continuous(), Ts, method="tustin", prewarp_frequency=comp.prewarp
    )


@dataclass(frozen=True)
class DesignSpec:
    """Targets and rules of the automatic design (see the module notes).

    Parameters
    ----------
    pm_deg, gm_db : float
        Required phase / gain margins of the discrete loop.
    pm_slack_deg, gm_slack_db : float
        Extra margin designed in (covers interpolation of the schedule).
    servo_ratio : float
        ``omega_c <= omega_servo / servo_ratio``.
    sample_ratio : float
        ``omega_c <= omega_s / sample_ratio``.
    max_lead_deg : float
        Largest lead phase.
    max_pi_lag_deg : float
        Largest PI phase lag at crossover (default 30 deg: a proportional-dominant PI
        that does not hunt with the drive's backlash; see the module notes).
    rate_step : float
        Upstream step for the rate check, m.
    step_ratio : float
        Factor by which ``omega_c`` is lowered when no candidate passes.
    """

    pm_deg: float = 45.0
    gm_db: float = 6.0
    pm_slack_deg: float = 5.0
    gm_slack_db: float = 2.0
    servo_ratio: float = 3.0
    sample_ratio: float = 20.0
    max_lead_deg: float = 60.0
    max_pi_lag_deg: float = 30.0
    rate_step: float = 1e-3
    step_ratio: float = 0.9

    def __post_init__(self) -> None:
        for name in ("pm_deg", "servo_ratio", "sample_ratio", "rate_step"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name}: must be finite and > 0 (got {v!r})")
        if not 0.0 <= self.max_lead_deg < 90.0:
            raise ConfigError(f"max_lead_deg: must lie in [0, 90) (got {self.max_lead_deg!r})")
        if not 0.0 < self.max_pi_lag_deg < 90.0:
            raise ConfigError(f"max_pi_lag_deg: must lie in (0, 90) (got {self.max_pi_lag_deg!r})")
        if not 0.0 < self.step_ratio < 1.0:
            raise ConfigError(f"step_ratio: must lie in (0, 1) (got {self.step_ratio!r})")


@dataclass(frozen=True)
class PointDesign:
    """Result of :func:`design_pi_lead` at one speed.

    Attributes
    ----------
    compensator : Compensator
    crossover_cap : float
        ``min(omega_servo/servo_ratio, omega_s/sample_ratio)``, rad/s.
    cap_reason : str
        Which limit set the cap.
    peak_rate : float
        Peak stroke rate asked for by the rate-check step, m/s.
    limited_by : {"cap", "margins", "rate"}
        What set ``omega_c``: the cap itself, or the margin targets / the rate check
        (at some higher crossover tried first).
    """

    compensator: Compensator
    crossover_cap: float
    cap_reason: str
    peak_rate: float
    limited_by: str


def _phase_at(plant_resp: NDArray[np.complex128], omega: NDArray[np.float64], w: float) -> float:
    """Unwrapped plant phase (deg) at ``w`` by interpolation on the grid."""
    ph = np.unwrap(np.angle(plant_resp))
    return math.degrees(float(np.interp(math.log(w), np.log(omega), ph)))


def best_pi_lead(
    plant: LoopPlant,
    spec: DesignSpec,
    wc: float,
    omega: NDArray[np.float64] | None = None,
    p_resp: NDArray[np.complex128] | None = None,
    Ts: float | None = None,
) -> Compensator | None:
    """The PI-lead with the largest ``Ki`` crossing over at ``wc`` within the margins.

    The one home of the design rule's inner search (step 2 of the module notes): for
    each lead phase ``0..max_lead_deg`` (5 deg steps) the PI lag ``phi_i = min(max_pi_lag,
    180 + arg P(wc) + phi_m - PM_design)``, ``Kp`` for ``|L(wc)| = 1``; a candidate
    counts if the discrete loop has PM >= ``pm_deg + pm_slack``, GM >= ``gm_db +
    gm_slack`` and its gain crossover is not above ``1.05 wc``.

    Parameters
    ----------
    plant : LoopPlant
    spec : DesignSpec
    wc : float
        Crossover, rad/s.
    omega, p_resp : array, optional
        A frequency grid and the plant's response on it (default computed here).
    Ts : float, optional
        Sample time (default the plant's loop period).

    Returns
    -------
    Compensator or None
        None when no lead phase meets the margins at ``wc``.
    """
    Ts = plant.Ts if Ts is None else float(Ts)
    if omega is None or p_resp is None:
        omega = frequency_grid(plant, Ts, 800)
        p_resp = plant.frequency_response(omega, Ts)
    p_c = complex(plant.frequency_response(np.array([wc]), Ts)[0])
    arg_p = _phase_at(np.append(p_resp[omega < wc], p_c), np.append(omega[omega < wc], wc), wc)
    pm_design = spec.pm_deg + spec.pm_slack_deg
    gm_design = spec.gm_db + spec.gm_slack_db
    best: Compensator | None = None
    for lead in np.arange(0.0, spec.max_lead_deg + 1e-9, 5.0):
        phi_i = min(spec.max_pi_lag_deg, 180.0 + arg_p + lead - pm_design)
        if phi_i < 5.0:
            continue
        ti = 1.0 / (wc * math.tan(math.radians(phi_i)))
        trial = Compensator("pi-lead", 1.0, ti, float(lead), wc, prewarp=wc)
        kp = 1.0 / abs(complex(trial.response(np.array([wc]), Ts)[0]) * p_c)
        trial = replace(trial, Kp=kp)
        pm, gm, wgc, _ms = fast_margins(trial.response(omega, Ts) * p_resp, omega)
        if pm < pm_design - 0.5 or gm < gm_design or not wgc <= wc * 1.05:
            continue
        if best is None or trial.Ki > best.Ki:
            best = trial
    return best


def design_pi_lead(
    plant: LoopPlant, spec: DesignSpec | None = None, Ts: float | None = None
) -> PointDesign:
    """Automatic PI-with-lead design for one operating point (rule in the module notes).

    Parameters
    ----------
    plant : LoopPlant
        The plant at one speed.
    spec : DesignSpec, optional
        Targets and rules.
    Ts : float, optional
        Sample time (default the plant's loop period).

    Returns
    -------
    PointDesign

    Raises
    ------
    ConfigError
        If no crossover down to ``1/(10 T1)`` meets the targets.
    """
    spec = DesignSpec() if spec is None else spec
    Ts = plant.Ts if Ts is None else float(Ts)
    w_servo = plant.servo_corner / spec.servo_ratio
    w_samp = 2.0 * math.pi / Ts / spec.sample_ratio
    cap = min(w_servo, w_samp)
    if w_servo <= w_samp:
        reason = f"servo corner / {spec.servo_ratio:g}"
    else:
        reason = f"sampling frequency / {spec.sample_ratio:g}"
    omega = frequency_grid(plant, Ts, 800)
    p_resp = plant.frequency_response(omega, Ts)
    w_floor = 0.1 / plant.T1
    wc = cap
    margins_ok_somewhere = False
    limited_by = "cap"
    while wc >= w_floor:
        comp = best_pi_lead(plant, spec, wc, omega, p_resp, Ts)
        if comp is not None:
            margins_ok_somewhere = True
            rate = peak_rate_for_upstream_step(comp, plant, spec.rate_step, Ts)
            if rate <= plant.servo_max_rate:
                log.debug(
                    "design at V=%.4g m/s: wc=%.4g rad/s, lead %.0f deg, Kp=%.4g, Ti=%.4g s",
                    plant.speed,
                    wc,
                    comp.lead_phase_deg,
                    comp.Kp,
                    comp.Ti,
                )
                return PointDesign(comp, cap, reason, rate, limited_by)
            log.debug("wc=%.4g rad/s: peak stroke rate %.4g m/s over the limit", wc, rate)
            limited_by = "rate"
        elif limited_by == "cap":
            limited_by = "margins"
        wc *= spec.step_ratio
    why = "stroke-rate limit" if margins_ok_somewhere else "margin targets"
    raise ConfigError(
        f"design: no crossover between {w_floor:.3g} and {cap:.3g} rad/s meets the {why} "
        f"(PM >= {spec.pm_deg + spec.pm_slack_deg:g} deg, GM >= "
        f"{spec.gm_db + spec.gm_slack_db:g} dB, servo.max_rate "
        f"{plant.servo_max_rate:g} m/s) at speed {plant.speed:.4g} m/s"
    )


def ultimate_gain(plant: LoopPlant, Ts: float | None = None) -> tuple[float, float]:
    """Ultimate gain and period of the discrete loop under proportional control.

    The first frequency at which the phase of ``P(z) z^-k`` reaches -180 deg gives
    ``Pu = 2 pi / omega_u`` and ``Ku = 1 / |P|`` there.

    Parameters
    ----------
    plant : LoopPlant
    Ts : float, optional

    Returns
    -------
    (Ku, Pu) : tuple of float
        Gain (m/m) and period (s).
    """
    Ts = plant.Ts if Ts is None else float(Ts)
    omega = frequency_grid(plant, Ts, 3000)
    resp = plant.frequency_response(omega, Ts)
    ph = np.unwrap(np.angle(resp))
    below = np.nonzero(ph <= -math.pi)[0]
    if below.size == 0:
        # at Nyquist (z = -1) a discrete loop's response is real: if it is negative, that
        # is where the phase reaches -180 deg (a loop without delay often does it only there)
        w_nyq = math.pi / Ts
        r_nyq = complex(plant.frequency_response(np.array([w_nyq]), Ts)[0])
        if r_nyq.real < 0:
            return float(1.0 / abs(r_nyq)), float(2.0 * Ts)
        raise ConfigError("zn-pid: the loop phase never reaches -180 deg up to Nyquist")
    i = int(below[0])

    def f(w: float) -> float:
        r = complex(plant.frequency_response(np.array([w]), Ts)[0])
        # continuous with the unwrapped branch near -pi
        return float(np.angle(-r))

    wu = brentq(f, omega[i - 1], omega[i], xtol=1e-9 * omega[i])
    ku = 1.0 / abs(complex(plant.frequency_response(np.array([wu]), Ts)[0]))
    return float(ku), float(2.0 * math.pi / wu)


def ziegler_nichols(
    plant: LoopPlant, Ts: float | None = None, N: float = 10.0, min_filter_samples: float = 2.0
) -> Compensator:
    """Ziegler-Nichols ultimate-gain PID with a derivative filter no faster than the sample.

    Rule (Ziegler & Nichols 1942, "Optimum settings for automatic controllers",
    Trans. ASME 64, 759-768; the filter as Astrom & Hagglund 1995, *PID Controllers*,
    ch. 3.3)::

        Kp = 0.6 Ku,  Ti = Pu/2,  Td = Pu/8
        Tf = Td/N_eff = max(Td/N, min_filter_samples * T')

    ``Ku, Pu`` from :func:`ultimate_gain` on the discrete loop (delay included); ``T'``
    is the Tustin period pre-warped at ``2 pi/Pu`` (``>= Ts``). The filter time ``Tf`` is
    at least two (warped) samples: Tustin then places the derivative pole at
    ``z = (2 Tf - T')/(2 Tf + T') >= 0.6`` (positive real, no ringing) and the
    high-frequency gain stays ``Kp (1 + N_eff)``. A plain ``N = 10`` on this plant
    (``Pu`` of a few ms) gave ``Tf = 72 us``, a pole at
    ``z ~ -0.77`` and a 100x noise gain.

    Parameters
    ----------
    plant : LoopPlant
    Ts : float, optional
    N : float
        Nominal derivative filter ratio (default 10).
    min_filter_samples : float
        Smallest ``Tf`` in samples (default 2).

    Returns
    -------
    Compensator
        ``kind="pid"``, pre-warped at the ultimate frequency ``2 pi / Pu``.
    """
    ku, pu = ultimate_gain(plant, Ts)
    Ts = plant.Ts if Ts is None else float(Ts)
    td = pu / 8.0
    # Tustin cannot pre-warp at Nyquist itself (tan(pi/2)): a loop whose ultimate
    # frequency is Nyquist (no delay) is pre-warped at half of it
    prewarp = min(2.0 * math.pi / pu, 0.5 * math.pi / Ts)
    t_warped = 2.0 * math.tan(0.5 * prewarp * Ts) / prewarp
    tf = max(td / float(N), float(min_filter_samples) * t_warped)
    return Compensator("pid", 0.6 * ku, pu / 2.0, Td=td, N=td / tf, prewarp=prewarp)
