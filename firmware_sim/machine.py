"""The parts of the ``machine`` plant the design model leaves out.

* :class:`ServoDrive` -- the slider as a real drive: a P position loop around a P
  velocity loop (motor encoder), the commanded acceleration limited, Coulomb friction
  (stick below the breakaway), backlash between the screw and the slider, end stops.
* :class:`MachineWeb` -- the entering and exiting spans from the numeric beam model
  (:class:`guidectl.physics.numeric.NumericSpan`, with shear and the velocity-corrected
  tension of Eq. 2.5.4) and the web-mass correction of Ch. V
  (:func:`guidectl.physics.mass.moment_ratios`), integrated in plain floats.

No physics is written here: the span's state equation is *probed* from the numeric
model once per speed / tension (it is linear, so its coefficients are the accelerations
it returns for unit states and inputs), and only integrated here (exact zero-order hold
of a 2-state system, a handful of float operations per step).

Web mass: for a steady sine the end moment of a span with mass is the massless one times
``MR_tr`` (translation) and ``MR_ro`` (rotation), both ``1 + c (omega T1)^2 W4 + ...`` at
low frequency. The translation term is realised in the time domain with
``(omega T1)^2 -> -T1^2 d^2/dt^2``, i.e. an added inertia of the span end
``mu = -(a_y T1^2) c_tr W4``; ``c_tr`` is read off :func:`~guidectl.physics.mass.moment_ratios`
at ``omega T1 = 0.1``. The rotation ratio (a third derivative in the time domain) is
left out; at the W4 of a plastic belt (1e-4) both corrections are below 1 % up to
``omega T1 = 3``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from guidectl.physics.mass import moment_ratios
from guidectl.physics.numeric import NumericSpan, SpanInput
from guidectl.physics.span import Span

__all__ = ["MachineWeb", "ServoDrive"]

VELOCITY_LOOP_RATIO = 10.0
"""Velocity-loop gain / position-loop corner (rad/s per rad/s)."""
DRIVE_SUBSTEPS = 2
"""Drive integration sub-steps per plant step."""


class ServoDrive:
    """The slider drive: position loop, acceleration limit, friction, backlash, stops.

    Parameters
    ----------
    corner_hz : float
        Corner of the closed position loop (the dominant pole is placed there).
    max_rate : float
        Velocity limit, m/s.
    max_acceleration : float or None
        Limit of the commanded acceleration, m/s^2 (None: unlimited).
    friction_accel : float
        Coulomb friction force / moving mass, m/s^2 (0: none).
    backlash : float
        Total lost motion between the screw and the slider, m.
    """

    def __init__(
        self,
        corner_hz: float,
        max_rate: float,
        max_acceleration: float | None,
        friction_accel: float = 0.0,
        backlash: float = 0.0,
    ) -> None:
        wc = 2.0 * math.pi * corner_hz
        self.kv = VELOCITY_LOOP_RATIO * wc
        # s^2 + kv s + kv kp has its slow root at -wc: kp = wc (kv - wc) / kv
        self.kp = wc * (self.kv - wc) / self.kv
        self.max_rate = max_rate
        self.max_acc = math.inf if max_acceleration is None else max_acceleration
        self.friction = friction_accel
        self.half_gap = 0.5 * backlash
        self.reset()

    def reset(self) -> None:
        """Power-on: at rest, centred, the nut in the middle of its gap."""
        self.motor = 0.0
        self.velocity = 0.0
        self.position = 0.0
        """Slider (load) position, m: what SliderFeedback reports."""
        self.load_velocity = 0.0
        self.acceleration = 0.0
        """Slider acceleration over the last step, m/s^2."""

    def step(self, dt: float, target: float, enabled: bool, travel: float) -> None:
        """Advance ``dt`` s towards ``target`` (m); a disabled drive brakes to a stop."""
        x0 = self.position
        h = dt / DRIVE_SUBSTEPS
        for _ in range(DRIVE_SUBSTEPS):
            self._substep(h, target, enabled, travel)
        v_new = (self.position - x0) / dt
        self.acceleration = (v_new - self.load_velocity) / dt
        self.load_velocity = v_new

    def _substep(self, h: float, target: float, enabled: bool, travel: float) -> None:
        v = self.velocity
        if enabled:
            v_dem = self.kp * (target - self.motor)
            v_dem = min(max(v_dem, -self.max_rate), self.max_rate)
            a_cmd = self.kv * (v_dem - v)
        else:
            a_cmd = -v / h  # brake: stop within the acceleration limit
        a_cmd = min(max(a_cmd, -self.max_acc), self.max_acc)
        f = self.friction
        if f > 0.0:
            if v == 0.0:
                if abs(a_cmd) <= f:
                    a_cmd = 0.0  # stuck: the drive cannot break away
                else:
                    a_cmd -= math.copysign(f, a_cmd)
            else:
                a_cmd -= math.copysign(f, v)
        v_new = v + a_cmd * h
        if f > 0.0 and v != 0.0 and v * v_new <= 0.0:
            v_new = 0.0  # friction stops it within the step
        self.motor += 0.5 * (v + v_new) * h
        self.velocity = v_new
        # the slider follows the nut through the backlash gap, up to the end stops
        x = self.position
        gap = self.motor - x
        if gap > self.half_gap:
            x = self.motor - self.half_gap
        elif gap < -self.half_gap:
            x = self.motor + self.half_gap
        if x > travel:
            x = travel
            if self.motor > travel + self.half_gap:
                self.motor, self.velocity = travel + self.half_gap, min(self.velocity, 0.0)
        elif x < -travel:
            x = -travel
            if self.motor < -travel - self.half_gap:
                self.motor, self.velocity = -travel - self.half_gap, max(self.velocity, 0.0)
        self.position = x

    def stall(self) -> None:
        """A seized slider: nothing moves."""
        self.velocity = self.load_velocity = self.acceleration = 0.0


def _zoh(a_y: float, a_v: float, dt: float) -> tuple[float, float, float, float, float, float]:
    """Exact discretisation of ``y'' = a_y y + a_v y' + f`` (f held): Ad (2x2), Bd (2)."""
    m = np.zeros((3, 3))
    m[0, 1] = 1.0
    m[1, 0], m[1, 1], m[1, 2] = a_y, a_v, 1.0
    e = expm(m * dt)
    return (
        float(e[0, 0]),
        float(e[0, 1]),
        float(e[1, 0]),
        float(e[1, 1]),
        float(e[0, 2]),
        float(e[1, 2]),
    )


def _mass_inertia(span: Span, a_y_T1sq: float) -> float:
    """``mu`` of the translation moment ratio (module notes); 0 without a density."""
    if span.density is None:
        return 0.0
    w4 = span.W4
    if w4 <= 0.0:
        return 0.0
    wT1 = 0.1
    mr_tr, _ = moment_ratios(span.KL, wT1, w4)
    c_tr = (float(mr_tr) - 1.0) / (wT1 * wT1 * w4)
    return -a_y_T1sq * c_tr * w4


class _LinearSpan:
    """One span's state equation, probed from a :class:`NumericSpan`, stepped by ZOH."""

    def __init__(self, num: NumericSpan, span: Span, dt: float) -> None:
        zero = SpanInput()
        a_y = num.acceleration(1.0, 0.0, zero)
        a_v = num.acceleration(0.0, 1.0, zero)
        unit = [SpanInput(*(1.0 if j == i else 0.0 for j in range(7))) for i in range(7)]
        coeffs = [num.acceleration(0.0, 0.0, u) for u in unit]
        mu = _mass_inertia(span, a_y * span.T1**2)
        self.mu = mu
        g = 1.0 / (1.0 - mu)
        self.c_y0, self.c_dy0 = coeffs[0] * g, coeffs[1] * g
        self.c_th, self.c_dth = coeffs[5] * g, coeffs[6] * g
        self.c_acc = -mu * g  # times the upstream acceleration
        self.ad = _zoh(a_y * g, a_v * g, dt)
        self.y = 0.0
        self.v = 0.0

    def step(self, forcing: float) -> None:
        a00, a01, a10, a11, b0, b1 = self.ad
        y, v = self.y, self.v
        self.y = a00 * y + a01 * v + b0 * forcing
        self.v = a10 * y + a11 * v + b1 * forcing


class MachineWeb:
    """Entering and exiting span of the true web, numeric beam model with shear and mass.

    Parameters
    ----------
    entering, exiting : Span
        The true spans (true web, speed, tension, shear modulus, density).
    exit_sensor_fraction : float
        ``x_2 / L_2`` of the exiting-span heads.
    dt : float
        Plant step, s.
    """

    def __init__(self, entering: Span, exiting: Span, exit_sensor_fraction: float, dt: float):
        self.dt = dt
        ke_ent = self._kel(entering)
        ke_ext = self._kel(exiting)
        num_ent = NumericSpan(ke_ent, entering.T1, entering.shear_parameter, 0.0, L=entering.length)
        num_ext = NumericSpan(ke_ext, exiting.T1, exiting.shear_parameter, None, L=exiting.length)
        self.entering = _LinearSpan(num_ent, entering, dt)
        self.exiting = _LinearSpan(num_ext, exiting, dt)
        # the exiting-span head: y(x2) is linear in (y0, y_L, dy_L/dt); probe it
        frac = exit_sensor_fraction

        def at(y0: float, yl: float, v: float) -> float:
            num_ext.reset(yL=yl, yL_dot=v, inputs=SpanInput(y0=y0))
            return float(num_ext.position(frac))

        self.p_y0, self.p_yl, self.p_v = at(1.0, 0.0, 0.0), at(0.0, 1.0, 0.0), at(0.0, 0.0, 1.0)
        self.KeL = ke_ent
        self._prev_e0_rate = 0.0
        self._prev_yl_rate = 0.0

    @staticmethod
    def _kel(span: Span) -> float:
        """``K L`` with the velocity-corrected tension (Eq. 2.5.4) and shear (Eq. 2.4.9)."""
        kl = span.KvL if span.density is not None else span.KL
        return kl / math.sqrt(1.0 + span.shear_parameter)

    def carry_state(self, old: MachineWeb) -> None:
        """Keep the physical state across a rebuild (speed or tension change)."""
        self.entering.y, self.entering.v = old.entering.y, old.entering.v
        self.exiting.y, self.exiting.v = old.exiting.y, old.exiting.v
        self._prev_e0_rate, self._prev_yl_rate = old._prev_e0_rate, old._prev_yl_rate

    def step(
        self, e0: float, e0_rate: float, theta: float, theta_rate: float, z: float, z_rate: float
    ) -> tuple[float, float]:
        """One step; inputs relative to the guide roller (``e0 = y0 - z``).

        Returns
        -------
        (y_L, y_2) : tuple of float
            Web at the guide roller and at the exiting-span heads, m.
        """
        dt = self.dt
        ent, ext = self.entering, self.exiting
        acc0 = (e0_rate - self._prev_e0_rate) / dt
        self._prev_e0_rate = e0_rate
        ent.step(
            ent.c_y0 * e0
            + ent.c_dy0 * e0_rate
            + ent.c_th * theta
            + ent.c_dth * theta_rate
            + ent.c_acc * acc0
        )
        yl = z + ent.y
        yl_rate = z_rate + ent.v
        acc_l = (yl_rate - self._prev_yl_rate) / dt
        self._prev_yl_rate = yl_rate
        ext.step(ext.c_y0 * yl + ext.c_dy0 * yl_rate + ext.c_acc * acc_l)
        y2 = self.p_y0 * yl + self.p_yl * ext.y + self.p_v * ext.v
        return yl, y2
