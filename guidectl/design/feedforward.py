"""Feed-forward from the upstream sensing head (y0, EdgeSensor1) through the span dynamics.

The web at the sensing head is ``y2 = P(s) u + Pd(s) y0`` with (see
:mod:`guidectl.design.model`)::

    P  = S(s) (y_L/d)(s) W2(s),   y_L/d = dz (1 - W_e0) + L dth W_Ltheta
    Pd = W_e0(s) W2(s)

(``S = 1/(tau s + 1)`` the servo, ``W_e0``, ``W_Ltheta`` the thesis' web-at-the-roller
transfer functions, :func:`guidectl.physics.dynamics.web_at_roller`, ``W2`` the exiting span).
The stroke that cancels the upstream web's effect on ``y2`` is therefore::

    u_ff = F(s) y0,   F = -Pd/P = -(tau s + 1) W_e0 / (y_L/d)
                       = -(tau s + 1) n_e0(T1 s) / num_yl(T1 s)

and, because the stroke arrives ``D`` late (the upstream head's lag, the link's delay,
half a sample of the hold: about 3.5 ms on the shipped rigs, against ``T1`` of
0.2 s), the servo factor is widened to ``(tau + D) s + 1`` (first-order prediction
``e^{sD} ~ 1 + sD``; :attr:`FeedForward.lead_time`).

``W2`` cancels (the feed-forward acts before the exiting span), and ``F`` is proper
(``deg num_yl >= deg n_e0 + 1`` for the second-order model, biproper for the first)
with its poles at the zeros of ``y_L/d``, which are in the left half plane for a
guide whose ``L dth`` and ``dz`` have the same sign (every double slider here). The
entering span's transport (the web takes ``T1 = L/V`` to cross it) sits in ``T1``:
the web polynomials are kept in the dimensionless variable ``T1 s``, so the filter is
rescheduled exactly from the measured speed, ``T1 = L/V``, without redesign.

Run time: :meth:`FeedForward.coefficients` gives the Tustin discretisation
(``z``-domain ``b, a``) at a speed and sample time, in plain numpy (no
python-control in the 1 kHz loop). What is not compensated: the link's one-cycle
delay, the error of the model (tolerances), and the stroke the rate limit refuses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import control
import numpy as np
from numpy.typing import NDArray

from guidectl.errors import ConfigError
from guidectl.physics import dynamics
from guidectl.rig.profile import RigProfile

__all__ = ["FeedForward", "bilinear"]


def _pad(p: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    return np.concatenate([np.zeros(n - p.size), p])


def bilinear(
    num: NDArray[np.float64], den: NDArray[np.float64], dt: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Tustin ``s = (2/dt)(z-1)/(z+1)`` of ``num(s)/den(s)`` (descending powers, proper).

    Returns ``(b, a)`` in descending powers of ``z`` with ``a[0] == 1`` (the same
    numbers as ``control.sample_system(..., method="tustin")``).
    """
    num = np.atleast_1d(np.asarray(num, dtype=float))
    den = np.atleast_1d(np.asarray(den, dtype=float))
    n = den.size - 1
    if num.size - 1 > n:
        raise ConfigError("feed-forward: the filter must be proper")
    num = _pad(num, n + 1)
    k = 2.0 / dt
    zm = np.array([1.0, -1.0])  # z - 1
    zp = np.array([1.0, 1.0])  # z + 1
    b = np.zeros(n + 1)
    a = np.zeros(n + 1)
    for i in range(n + 1):  # coefficient of s^(n-i)
        p = n - i
        term = np.array([k**p])
        for _ in range(p):
            term = np.polymul(term, zm)
        for _ in range(n - p):
            term = np.polymul(term, zp)
        b += num[i] * term
        a += den[i] * term
    return b / a[0], a / a[0]


@dataclass(frozen=True)
class FeedForward:
    """``F(s) = -(tau s + 1) n_e0(T1 s) / num_yl(T1 s)``, scheduled on ``T1 = L/V``.

    Attributes
    ----------
    span_length : float
        Entering span ``L``, m (``T1 = L/V``).
    n_e0, num_yl : tuple of float
        Polynomials in ``sigma = T1 s`` (descending powers).
    servo_tau : float
        Servo time constant, s (0: the servo is not inverted).
    gain : float
        Scale on the whole filter (1 = full cancellation).
    lead_time : float
        How late the feed-forward's stroke arrives against the web it answers, s: the
        upstream head's lag, the link delay and half a sample of the hold. It is
        compensated to first order (``e^{s D} ~ 1 + s D``) in the servo factor, which
        becomes ``(tau + D) s + 1`` (the order of ``F`` does not change).
    """

    span_length: float
    n_e0: tuple[float, ...]
    num_yl: tuple[float, ...]
    servo_tau: float
    gain: float = 1.0
    lead_time: float = 0.0

    @classmethod
    def from_profile(
        cls,
        profile: RigProfile,
        *,
        order: int = 2,
        stroke: float = 0.0,
        invert_servo: bool = True,
        tension: float | None = None,
        delay_cycles: int = 1,
        lead_time: float | None = None,
    ) -> FeedForward:
        """The feed-forward of a rig profile (its nominal web, the guide at ``stroke``).

        Parameters
        ----------
        profile : RigProfile
        order : {1, 2}
            Web model (Ch. III / Ch. IV).
        stroke : float
            Operating stroke, m (the kinematic slopes are taken there).
        invert_servo : bool
            Include the servo's ``tau s + 1`` (default) or not.
        tension : float, optional
            Web tension, N (default ``machine.tension``).
        delay_cycles : int
            Link delay in loop cycles (default 1), part of the default ``lead_time``.
        lead_time : float, optional
            See the class attributes (default ``sensors.lag + (delay_cycles + 1/2) /
            loop.rate``; 0 with ``invert_servo=False``).
        """
        ent = profile.entering_span(tension=tension)
        _, _, dth, dzd = profile.guide().pose(float(stroke))
        war = dynamics.web_at_roller(ent.KeL, 1.0, ent.shear_parameter, order=order)
        den_w = np.asarray(war.den[0][0], dtype=float)
        n_e0 = _pad(np.asarray(war.num[0][0], dtype=float), den_w.size)
        n_th = _pad(np.asarray(war.num[0][1], dtype=float), den_w.size)
        num_yl = dzd * (den_w - n_e0) + ent.length * dth * n_th
        tau = 1.0 / (2.0 * math.pi * profile.servo_corner_frequency) if invert_servo else 0.0
        if lead_time is None:
            lag = profile.sensors_lag or 0.0
            lead_time = lag + (delay_cycles + 0.5) / profile.loop_rate if invert_servo else 0.0
        if not (math.isfinite(lead_time) and lead_time >= 0.0):
            raise ConfigError(f"lead_time: must be finite and >= 0 s (got {lead_time!r})")
        roots = np.roots(np.trim_zeros(num_yl, "f"))
        if np.any(roots.real >= 0.0):
            raise ConfigError(
                "feed-forward: y_L/d has a zero in the right half plane; F would be unstable"
            )
        return cls(
            span_length=float(ent.length),
            n_e0=tuple(float(v) for v in np.trim_zeros(n_e0, "f")),
            num_yl=tuple(float(v) for v in np.trim_zeros(num_yl, "f")),
            servo_tau=float(tau),
            lead_time=float(lead_time),
        )

    # -- the filter --------------------------------------------------------------------
    def polynomials(self, speed: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(num, den)`` of ``F(s)`` at a web speed (descending powers of ``s``)."""
        if not (math.isfinite(speed) and speed > 0.0):
            raise ConfigError(f"speed: must be finite and > 0 m/s (got {speed!r})")
        t1 = self.span_length / speed

        def scaled(p: tuple[float, ...]) -> NDArray[np.float64]:
            n = len(p) - 1
            return np.array([c * t1 ** (n - i) for i, c in enumerate(p)])

        num = -self.gain * np.polymul(scaled(self.n_e0), [self.servo_tau + self.lead_time, 1.0])
        den = scaled(self.num_yl)
        return np.asarray(np.trim_zeros(np.asarray(num, dtype=float), "f"), dtype=float), den

    def continuous(self, speed: float) -> control.TransferFunction:
        """``F(s)`` at a speed as a python-control transfer function (y0 -> u)."""
        num, den = self.polynomials(speed)
        return control.tf(num, den, inputs=["y0"], outputs=["u_ff"], name="feedforward")

    def coefficients(
        self, speed: float, dt: float
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Tustin ``(b, a)`` of ``F`` at a speed and sample time (``a[0] = 1``)."""
        num, den = self.polynomials(speed)
        return bilinear(num, den, dt)

    @property
    def dc_gain(self) -> float:
        """``F(0) = -n_e0(0)/num_yl(0)``: stroke per upstream offset (speed-independent)."""
        return -self.gain * self.n_e0[-1] / self.num_yl[-1]

    def to_dict(self) -> dict[str, Any]:
        """JSON-able."""
        return {
            "span_length_m": self.span_length,
            "n_e0_in_T1s": list(self.n_e0),
            "num_yl_in_T1s": list(self.num_yl),
            "servo_tau_s": self.servo_tau,
            "lead_time_s": self.lead_time,
            "gain": self.gain,
            "dc_gain": self.dc_gain,
        }
