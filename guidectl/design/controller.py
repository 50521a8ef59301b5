"""The discrete guide controller for the 1 kHz loop (plain floats, no python-control).

:class:`Controller` runs ``C(s) = Kp [ (1 + 1/(Ti s)) Lead(s) + Td s/(1 + Td s/N) ]``
(:class:`~guidectl.design.compensator.Compensator`) discretised by Tustin with
pre-warping at the design crossover ``w``. That is Tustin at the warped period
``T' = 2 tan(w dt/2)/w``, so every block reduces to a first-order recursion::

    lead        v[n]  = b0 e[n] + b1 e[n-1] - a1 v[n-1]       (direct form I)
    derivative  dd[n] = c0 (e[n] - e[n-1]) - c1 dd[n-1]
    integrator  I[n]  = I[n-1] + (Kp/Ti)(T'/2)(v[n] + v[n-1])
    output      u[n]  = Kp (v[n] + dd[n]) + I[n],  clipped to limit(lo, hi)

The states are past inputs and outputs, which keep their meaning when the gains
change. The gains follow the measured speed through a :class:`GainSchedule`
(recomputed only when the speed moves by more than a dead band or ``dt`` changes).

* **Bumpless gain changes**: when ``Kp`` changes, the integrator is re-initialised,
  ``I += (Kp_old - Kp_new)(v[n-1] + dd[n-1])``, so the output the new gains would
  have given at the last sample equals the one actually given; ``u`` then moves
  only by the normal increment.
* **Manual / automatic**: in manual the output is the manual command and the
  integrator tracks it (``I = u_manual - Kp (v + dd)``) while the filters keep
  following the error, so switching to automatic continues from the actuator's
  command. :meth:`automatic` may also be given the current actuator command.
* **Feed-forward** (optional, :class:`~guidectl.design.feedforward.FeedForward`): the
  measured upstream web ``y0`` (head 1) passes through ``F(z)``, Tustin of
  ``-(tau s + 1) W_e0 / (y_L/d)`` rescheduled on ``T1 = L/V``, and adds to the output.
  When ``upstream`` is ``None`` (head unavailable) the feed-forward's last contribution
  is moved into the integrator and the filter stops (no bump); when the head comes back
  the filter restarts at rest on it and the integrator absorbs its first output.
* **Reduced-gain dead band** (``soft_deadband``, ``deadband_gain``), as commercial
  guides have it: inside ``+-b`` the error is scaled by ``g``, outside it is
  ``e - sign(e) (1 - g) b`` (continuous, slope 1). The loop's hard dead band is separate.
* **Standstill inhibit**: below ``standstill_speed`` the output is held, the
  integrator and the feed-forward frozen, the filters keep following the error; when
  the web moves again the controller resumes from the held command with the filters at
  rest on the present error (bumpless, like :meth:`automatic`).
* **Anti-windup** by back-calculation: when the output is clipped,
  ``I += min(1, dt/Tt)(u_sat - u)`` (``Tt`` = ``Ti`` for PI-lead,
  ``sqrt(Ti Td)`` for PID, or ``tracking_time``). :meth:`track` applies the same
  correction for a saturation that happened downstream (rate limit, end stop).
"""

from __future__ import annotations

import math

from guidectl.design.compensator import Compensator
from guidectl.design.feedforward import FeedForward
from guidectl.design.schedule import GainSchedule
from guidectl.errors import ConfigError

__all__ = ["Controller"]


class Controller:
    """Gain-scheduled discrete PI-lead / PID guide controller.

    Parameters
    ----------
    schedule : GainSchedule or Compensator
        Gains versus speed (a fixed compensator is a one-point schedule).
    limits : (float, float), optional
        Command limits ``(lo, hi)`` (default unlimited); see :meth:`limit`.
    tracking_time : float, optional
        Back-calculation time constant ``Tt``, s (default from the gains).
    speed_deadband : float, optional
        Relative speed change that triggers a gain update (default 0.2 %).
    name : str, optional
        Label (e.g. ``"design"``, ``"zn-pid"``).
    feedforward : FeedForward, optional
        Upstream feed-forward (default none); see :meth:`update`'s ``upstream``.
    soft_deadband : float, optional
        Half-width ``b`` of the reduced-gain band, m (default 0: none).
    deadband_gain : float, optional
        Gain ``g`` inside it, in ``[0, 1]`` (default 0.25).
    standstill_speed : float, optional
        Below this web speed (m/s) the controller holds (default 0: never).

    Examples
    --------
    >>> from guidectl.design.compensator import Compensator
    >>> c = Controller(Compensator("pi-lead", Kp=0.25, Ti=0.0056, prewarp=31.4))
    >>> c.limit(-0.038, 0.038)
    >>> u = c.update(1e-3, speed=7.6, dt=1e-3)
    """

    def __init__(
        self,
        schedule: GainSchedule | Compensator,
        *,
        limits: tuple[float, float] = (-math.inf, math.inf),
        tracking_time: float | None = None,
        speed_deadband: float = 2e-3,
        name: str = "",
        feedforward: FeedForward | None = None,
        soft_deadband: float = 0.0,
        deadband_gain: float = 0.25,
        standstill_speed: float = 0.0,
    ) -> None:
        if isinstance(schedule, Compensator):
            schedule = GainSchedule(schedule.kind, (1.0,), (schedule,))
        self.schedule = schedule
        self.name = name or schedule.kind
        if tracking_time is not None and not (math.isfinite(tracking_time) and tracking_time > 0):
            raise ConfigError(f"tracking_time: must be finite and > 0 s (got {tracking_time!r})")
        self._tt_fixed = tracking_time
        self._deadband = float(speed_deadband)
        if not (math.isfinite(soft_deadband) and soft_deadband >= 0.0):
            raise ConfigError(f"soft_deadband: must be finite and >= 0 m (got {soft_deadband!r})")
        if not 0.0 <= deadband_gain <= 1.0:
            raise ConfigError(f"deadband_gain: must lie in [0, 1] (got {deadband_gain!r})")
        if not (math.isfinite(standstill_speed) and standstill_speed >= 0.0):
            raise ConfigError(
                f"standstill_speed: must be finite and >= 0 m/s (got {standstill_speed!r})"
            )
        self.feedforward = feedforward
        self.soft_deadband = float(soft_deadband)
        self.deadband_gain = float(deadband_gain)
        self.standstill_speed = float(standstill_speed)
        # feed-forward filter (direct form II transposed), its output and state
        self._ff_b: tuple[float, ...] = ()
        self._ff_a: tuple[float, ...] = ()
        self._ff_z: list[float] = []
        self._ff_u = 0.0
        self._ff_live = False
        self._ff_speed = math.nan
        self._ff_dt = math.nan
        self._standstill = False
        self._lo, self._hi = -math.inf, math.inf
        self.limit(*limits)
        # gains in use
        self._speed_used = math.nan
        self._dt_used = math.nan
        self._kp = 0.0
        self._ki_h = 0.0
        self._b0 = 1.0
        self._b1 = 0.0
        self._a1 = 0.0
        self._c0 = 0.0
        self._c1 = 0.0
        self._kt = 0.0
        self._has_gains = False
        self._auto = True
        self._manual_u = 0.0
        self.reset()

    # -- configuration --------------------------------------------------------------------
    def limit(self, lo: float, hi: float) -> None:
        """Set the command limits (e.g. the slider's ``+-max_stroke``), m.

        Raises
        ------
        ConfigError
            If ``lo > hi`` or either is nan.
        """
        lo, hi = float(lo), float(hi)
        if math.isnan(lo) or math.isnan(hi) or lo > hi:
            raise ConfigError(f"limit: need lo <= hi (got {lo!r}, {hi!r})")
        self._lo, self._hi = lo, hi

    @property
    def limits(self) -> tuple[float, float]:
        """Current command limits."""
        return self._lo, self._hi

    def reset(self, command: float = 0.0, error: float = 0.0) -> None:
        """Forget the history: filters at rest on ``error``, output ``command``."""
        self._e1 = float(error)
        self._v1 = float(error)
        self._d1 = 0.0
        self._u = float(command)
        self._u_unsat = float(command)
        self._i = float(command) - self._kp * self._v1
        self._saturated = False
        self._ff_u = 0.0
        self._ff_live = False

    # -- state ----------------------------------------------------------------------------
    @property
    def command(self) -> float:
        """The last output, m."""
        return self._u

    @property
    def is_auto(self) -> bool:
        """True in automatic, False in manual."""
        return self._auto

    @property
    def saturated(self) -> bool:
        """True if the last output was clipped by the limits."""
        return self._saturated

    @property
    def standstill(self) -> bool:
        """True while the standstill inhibit holds the output."""
        return self._standstill

    @property
    def feedforward_command(self) -> float:
        """The feed-forward's part of the last output, m."""
        return self._ff_u

    @property
    def integrator(self) -> float:
        """The integrator state ``I``, m."""
        return self._i

    def gains(self) -> dict[str, float]:
        """The discrete gains in use (for logging / tests)."""
        return {
            "speed": self._speed_used,
            "dt": self._dt_used,
            "Kp": self._kp,
            "Ki_h": self._ki_h,
            "b0": self._b0,
            "b1": self._b1,
            "a1": self._a1,
            "c0": self._c0,
            "c1": self._c1,
            "kt": self._kt,
            "ff_order": float(max(len(self._ff_a) - 1, 0)),
        }

    # -- modes ----------------------------------------------------------------------------
    def manual(self, command: float) -> None:
        """Switch to (or stay in) manual, holding ``command``; the integrator tracks it."""
        self._auto = False
        self._manual_u = float(command)

    def automatic(self, command: float | None = None, error: float | None = None) -> None:
        """Switch to automatic without a bump.

        Parameters
        ----------
        command : float, optional
            The actuator's present command; the output continues from it (default: the
            last output).
        error : float, optional
            The present error; if given, the filters are put at rest on it so the first
            automatic update adds no proportional kick.
        """
        if error is not None:
            self._e1 = float(error)
            self._v1 = float(error)
            self._d1 = 0.0
        u = self._u if command is None else float(command)
        self._u = self._u_unsat = u
        self._i = u - self._kp * (self._v1 + self._d1) - self._ff_u
        self._auto = True

    def track(self, applied: float) -> None:
        """Back-calculate for a command the actuator did not follow.

        Call after :meth:`update` with the command actually applied (rate-limited,
        stalled, at an end stop); the integrator is pulled towards it with the
        tracking gain ``min(1, dt/Tt)``.
        """
        applied = float(applied)
        if self._auto and applied != self._u:
            self._i += self._kt * (applied - self._u)
            self._u_unsat = self._kp * (self._v1 + self._d1) + self._i + self._ff_u
            self._saturated = True
        self._u = applied

    # -- gains ----------------------------------------------------------------------------
    def _set_gains(self, speed: float, dt: float) -> None:
        c = self.schedule.at(speed)
        w = c.prewarp
        tp = 2.0 * math.tan(0.5 * w * dt) / w  # warped period T'
        kp = c.Kp
        ki_h = kp / c.Ti * 0.5 * tp
        if c.lead_phase_deg > 0.0:
            s = math.sin(math.radians(c.lead_phase_deg))
            alpha = (1.0 - s) / (1.0 + s)
            ta = 1.0 / (c.lead_frequency * math.sqrt(alpha))
            k = 2.0 * ta / tp
            den = alpha * k + 1.0
            b0, b1, a1 = (k + 1.0) / den, (1.0 - k) / den, (1.0 - alpha * k) / den
        else:
            b0, b1, a1 = 1.0, 0.0, 0.0
        if c.Td > 0.0:
            kf = 2.0 * c.Td / (c.N * tp)
            c0 = 2.0 * c.Td / tp / (1.0 + kf)
            c1 = (1.0 - kf) / (1.0 + kf)
        else:
            c0 = c1 = 0.0
        if self._tt_fixed is not None:
            tt = self._tt_fixed
        elif c.Td > 0.0:
            tt = math.sqrt(c.Ti * c.Td)
        else:
            tt = c.Ti
        if self._has_gains and kp != self._kp:
            # bumpless: the new gains reproduce the last (unclipped) output
            self._i += (self._kp - kp) * (self._v1 + self._d1)
        elif not self._has_gains:
            self._i = self._u - kp * (self._v1 + self._d1) - self._ff_u

        self._kp, self._ki_h = kp, ki_h
        self._b0, self._b1, self._a1 = b0, b1, a1
        self._c0, self._c1 = c0, c1
        self._kt = min(1.0, dt / tt)
        self._speed_used, self._dt_used = speed, dt
        self._has_gains = True

    def _set_feedforward(self, speed: float, dt: float) -> None:
        """Tustin coefficients of ``F`` at the measured speed (its own ``T1 = L/V``)."""
        assert self.feedforward is not None
        b, a = self.feedforward.coefficients(speed, dt)
        self._ff_b = tuple(float(x) for x in b)
        self._ff_a = tuple(float(x) for x in a)
        if len(self._ff_z) != len(b) - 1:
            self._ff_z = [0.0] * (len(b) - 1)
            self._ff_live = False
        self._ff_speed, self._ff_dt = speed, dt

    # -- feed-forward filter ----------------------------------------------------------------
    def _ff_rest(self, x: float) -> float:
        """Put the filter at rest on a constant input ``x``; return its output."""
        b, a = self._ff_b, self._ff_a
        y = x * sum(b) / sum(a)
        n = len(b) - 1
        z = [0.0] * n
        acc = 0.0
        for i in range(n, 0, -1):
            acc = b[i] * x - a[i] * y + acc
            z[i - 1] = acc
        self._ff_z = z
        return y

    def _ff_step(self, x: float) -> float:
        b, a, z = self._ff_b, self._ff_a, self._ff_z
        n = len(z)
        if n == 0:
            return b[0] * x
        y = b[0] * x + z[0]
        for i in range(n - 1):
            z[i] = b[i + 1] * x - a[i + 1] * y + z[i + 1]
        z[n - 1] = b[n] * x - a[n] * y
        return y

    def _feedforward(self, upstream: float | None) -> None:
        """Advance the feed-forward; hand its part to the integrator when it starts/stops."""
        if self.feedforward is not None and upstream is not None and math.isfinite(upstream):
            x = float(upstream)
            if self._ff_live:
                self._ff_u = self._ff_step(x)
            else:
                self._ff_u = self._ff_rest(x)
                self._i -= self._ff_u
                self._ff_live = True
        elif self._ff_live or self._ff_u != 0.0:
            self._i += self._ff_u
            self._ff_u = 0.0
            self._ff_live = False

    def _shape(self, e: float) -> float:
        """The reduced-gain dead band."""
        b = self.soft_deadband
        if b <= 0.0:
            return e
        if abs(e) <= b:
            return self.deadband_gain * e
        return e - math.copysign((1.0 - self.deadband_gain) * b, e)

    def _follow_speed(self, speed: float, dt: float) -> bool:
        """Reschedule the gains and the feed-forward on the measured speed (nan: keep
        them); return whether the web moves (not at standstill)."""
        if speed != speed:  # nan: keep the gains in use
            moving = not self._standstill
            speed = self._speed_used if self._has_gains else self.schedule.speeds[0]
            v_ff = self._ff_speed if self._ff_speed == self._ff_speed else speed
        else:
            moving = speed >= self.standstill_speed
            v_ff = speed
        if self.feedforward is not None and moving and v_ff > 0.0:
            # the feed-forward follows T1 = L/V of the measured speed, not the grid's range
            fs = self._ff_speed
            if dt != self._ff_dt or not abs(v_ff - fs) <= self._deadband * fs:
                self._set_feedforward(v_ff, dt)
        lo_v, hi_v = self.schedule.speeds[0], self.schedule.speeds[-1]
        speed = lo_v if speed < lo_v else (hi_v if speed > hi_v else speed)
        su = self._speed_used
        if (
            not self._has_gains
            or dt != self._dt_used
            or abs(speed - su) > self._deadband * su
            or (speed != su and speed in (lo_v, hi_v))
        ):
            self._set_gains(speed, dt)
        return moving

    # -- the loop -------------------------------------------------------------------------
    def update(self, error: float, speed: float, dt: float, upstream: float | None = None) -> float:
        """One loop step: the stroke command for the current web error.

        Parameters
        ----------
        error : float
            Guide-point minus sensed web position (``r - y2``), m.
        speed : float
            Measured web speed, m/s (clamped to the schedule's range for the gains;
            below ``standstill_speed`` the output is held; nan keeps the gains and the
            standstill state).
        dt : float
            Time since the last update, s (> 0).
        upstream : float, optional
            The web position measured at the upstream head (EdgeSensor1), m, same sign
            convention as the guided position; ``None`` (or nan): unavailable, no
            feed-forward this cycle.

        Returns
        -------
        float
            Stroke command, m, within :meth:`limit`.

        Raises
        ------
        ConfigError
            If ``dt`` is not finite and positive.
        """
        if not (dt > 0.0 and dt < math.inf):
            raise ConfigError(f"dt: must be finite and > 0 s (got {dt!r})")
        moving = self._follow_speed(speed, dt)
        e = self._shape(float(error))
        kp = self._kp
        if self._auto and not moving:
            # standstill: hold; the filters rest on the error, the feed-forward stops
            self._standstill = True
            self._feedforward(None)
            self._e1, self._v1, self._d1 = e, e, 0.0
            self._i = self._u - kp * e
            self._saturated = False
            return self._u
        if self._standstill:
            # the web moves again: continue from the held command, no kick
            self._standstill = False
            self._e1, self._v1, self._d1 = e, e, 0.0
            self._i = self._u - kp * e - self._ff_u
        self._feedforward(upstream)
        v = self._b0 * e + self._b1 * self._e1 - self._a1 * self._v1
        d = self._c0 * (e - self._e1) - self._c1 * self._d1
        ff = self._ff_u
        if self._auto:
            i = self._i + self._ki_h * (v + self._v1)
            u_unsat = kp * (v + d) + i + ff
            u = self._lo if u_unsat < self._lo else (self._hi if u_unsat > self._hi else u_unsat)
            self._saturated = u != u_unsat
            if self._saturated:
                i += self._kt * (u - u_unsat)
        else:
            u = self._lo if self._manual_u < self._lo else min(self._manual_u, self._hi)
            u_unsat = u
            i = u - kp * (v + d) - ff
            self._saturated = False
        self._i = i
        self._e1, self._v1, self._d1 = e, v, d
        self._u, self._u_unsat = u, u_unsat
        return u
