"""The simulated 1968 web guiding test machine (thesis §2.2, §4.7).

What is simulated, in the order the web meets it:

* **error-input displacement guide** -- positions the web entering the test span
  (``y0``) through its own servo (a first-order lag) from a command made of the
  disturbance program (upstream steps, a sine, the splice bump once per belt
  revolution, slow camber drift) and the §4.7 sine oscillator (exciter), whose
  frequency may be locked to the web speed so that ``omega T1`` stays fixed;
* **test steering guide** -- a double slider (App. A, exact nonlinear kinematics,
  not its slope) driven by a servo positioner with a 15 Hz corner, a rate limit and
  end stops; the slider stroke sets the roller angle ``theta_r`` and lateral shift
  ``z`` independently;
* **entering span** -- the web at the guide roller, ``y_L``, from the steering laws
  (Ch. III first order, Ch. IV second order with shear, or the numeric beam model);
* **exiting span** -- from the guide roller to the next roller, sensed at ``x_2``
  (Eq. 3.4.4 / 4.6.10, or the numeric beam model);
* **sensing heads** at the input span (``y0``), at the guide roller (``y_L``) and on
  both edges of the exiting span (``y_2``): a proportional band (saturating), noise.

Fidelities
----------
``first``, ``second``, ``numeric`` are the thesis' ideal models (what the design
linearises; ``hil reproduce`` runs them on the nominal profile). ``machine`` (the
default) is the adversary the controller does not assume (:mod:`firmware_sim.machine`):

* the web from the numeric beam model with shear (``web.poisson_ratio``), the
  velocity-corrected tension and the web-mass correction of Ch. V;
* the slider as a real drive: position loop with an acceleration limit, Coulomb
  friction, backlash and end stops (``[servo]`` fields);
* heads with their own first-order lag and mounting offset (``[sensors]``); head 4 sees
  the opposite edge, whose distance from head 3's edge varies along the belt
  (``web.width_variation``), with its own noise, lag and offset;
* disturbances on the web, not on the clock: the splice once per belt length and the
  camber as a drift per metre travelled (so they scale with speed, and stop with it);
  speed 0 is valid: the web then does not move laterally, the heads still report;
* the truth drawn from the profile's ``[tolerances]`` with the seed
  (:mod:`firmware_sim.truth`, :meth:`Plant.truth`).

Physics comes from :mod:`guidectl.physics` (transfer functions, numeric beam) and
:mod:`guidectl.physics.kinematics`; this module only connects the blocks and integrates
them. The linear blocks are realised with states that keep their meaning when the
web speed or tension changes (filtered inputs ``x, x'``), and discretised exactly
(zero-order hold) at the plant step.
"""

from __future__ import annotations

import logging
import math
import random
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm

from firmware_sim.machine import MachineWeb, ServoDrive
from firmware_sim.truth import Truth, draw_truth, seed_streams
from guidectl.errors import ConfigError
from guidectl.physics import dynamics
from guidectl.physics.numeric import NumericSpan
from guidectl.protocol.messages import (
    EDGE_SENSOR_MESSAGES,
    FAULT_CHANNELS,
    ActuatorMode,
    EdgeStatus,
    ExciterTarget,
    SliderStatus,
)
from guidectl.rig.profile import RigProfile

__all__ = ["FIDELITIES", "Fidelity", "Plant", "PlantOutputs", "SensorReading"]

log = logging.getLogger(__name__)

Fidelity = Literal["machine", "first", "second", "numeric"]
FIDELITIES: tuple[str, ...] = ("machine", "first", "second", "numeric")
IDEAL_FIDELITIES: tuple[str, ...] = ("first", "second", "numeric")
"""The thesis' models: nominal truth unless asked otherwise, ideal servo and heads."""
DEFAULT_FIDELITY = "machine"
WIDTH_WAVES_PER_BELT = 3
"""Periods of the web-width variation along one belt length."""
DISTURBANCES: tuple[str, ...] = ("steps", "sine", "splice", "camber")
N_SENSORS = len(EDGE_SENSOR_MESSAGES)
LIMIT_SWITCH_BAND = 0.1e-3
"""The end-of-travel switches close this far (m) before the stop: the servo approaches a
stop exponentially, so a switch at the stop itself would close only after ~16 time
constants while the controller keeps commanding into it."""


class SensorReading(NamedTuple):
    """One sensing head: position in m (clipped to the band) and status."""

    position: float
    status: EdgeStatus



class _NormalStream:
    """``rng.normal(mu, sigma)``, one float per call, drawn from ``rng`` in blocks.

    numpy's Generator draws the same standard normals whether asked one at a time or a
    block at a time, and ``mu + sigma * z`` is its own arithmetic, so the stream is that
    of successive scalar ``rng.normal`` calls to the last bit
    (``tests/firmware_sim/test_plant_noise.py``), without numpy's ~1.5 µs per scalar call.
    """

    BLOCK = 1024

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._block: list[float] = []
        self._next = 0

    def __call__(self, mu: float, sigma: float) -> float:
        if self._next >= len(self._block):
            self._block = self._rng.standard_normal(self.BLOCK).tolist()
            self._next = 0
        z = self._block[self._next]
        self._next += 1
        return mu + sigma * z


class PlantOutputs(NamedTuple):
    """Everything the rig reports (and the true values, for tests and sweeps)."""

    time: float
    sensors: tuple[SensorReading, SensorReading, SensorReading, SensorReading]
    stroke: float
    slider_status: SliderStatus
    speed: float
    tension: float
    # true (noise-free) values; true_heads goes out only in SimTruth
    true_heads: tuple[float, float, float, float]
    y0: float
    yL: float
    y2: float
    z: float
    theta_r: float
    exciter_phase: float


_Coefficients = Sequence[float] | NDArray[np.float64]
"""Polynomial coefficients, descending powers of s."""


class _Filter2:
    """A proper SISO transfer function of order <= 2, realised as ``a x'' + b x' + c x = u``,
    ``y = d u + e1 x' + e0 x`` so that ``(x, x')`` keeps its meaning when the coefficients
    change; ZOH-discretised at ``dt``. The state and the discrete coefficients are plain
    floats (computed once per :meth:`set`): a step is a handful of float operations."""

    def __init__(self, num: _Coefficients, den: _Coefficients, dt: float) -> None:
        self.dt = dt
        self.x0 = 0.0
        self.x1 = 0.0
        self.set(num, den)

    @property
    def x(self) -> tuple[float, float]:
        """The state ``(x, x')`` (first order: ``(x, 0)``)."""
        return self.x0, self.x1

    def set(self, num: _Coefficients, den: _Coefficients) -> None:
        num = np.atleast_1d(np.asarray(num, dtype=float))
        den = np.atleast_1d(np.asarray(den, dtype=float))
        if den.size == 2:  # first order: b x' + c x = u
            den = np.concatenate([[0.0], den])
        num = np.concatenate([np.zeros(3 - num.size), num])
        a, b, c = (float(v) for v in den)
        n0, n1, n2 = (float(v) for v in num)
        if a == 0.0:  # first order
            self._order = 1
            self.d = n1 / b
            self.e1, self.e0 = 0.0, n2 - self.d * c
            A = np.array([[-c / b]])
            B = np.array([[1.0 / b]])
        else:
            self._order = 2
            self.d = n0 / a
            self.e1 = n1 - self.d * b
            self.e0 = n2 - self.d * c
            A = np.array([[0.0, 1.0], [-c / a, -b / a]])
            B = np.array([[0.0], [1.0 / a]])
        n = A.shape[0]
        M = np.zeros((n + 1, n + 1))
        M[:n, :n] = A * self.dt
        M[:n, n:] = B * self.dt
        E = expm(M)
        if n == 1:
            self._a = (float(E[0, 0]), 0.0, 0.0, 0.0)
            self._b = (float(E[0, 1]), 0.0)
        else:
            self._a = (float(E[0, 0]), float(E[0, 1]), float(E[1, 0]), float(E[1, 1]))
            self._b = (float(E[0, 2]), float(E[1, 2]))

    def step(self, u: float) -> float:
        """Advance one step with ``u`` held; return the output at the end of the step."""
        a00, a01, a10, a11 = self._a
        b0, b1 = self._b
        x0, x1 = self.x0, self.x1
        if self._order == 1:
            x0 = a00 * x0 + b0 * u
            self.x0 = x0
            return self.d * u + self.e0 * x0
        n0 = a00 * x0 + a01 * x1 + b0 * u
        n1 = a10 * x0 + a11 * x1 + b1 * u
        self.x0, self.x1 = n0, n1
        return self.d * u + self.e1 * n1 + self.e0 * n0

    def reset(self) -> None:
        self.x0 = self.x1 = 0.0


@dataclass
class _Faults:
    """Faults the plant itself models (transport faults live in the server)."""

    slider_stall: bool = False
    actuator_saturation: float | None = None  # reduced travel, m
    sensor_stuck: dict[int, float] = field(default_factory=dict)  # channel -> frozen value
    sensor_fault: set[int] = field(default_factory=set)


class Plant:
    """The virtual 1968 test machine.

    Parameters
    ----------
    profile : RigProfile
        The rig (see :func:`guidectl.rig.load_profile`).
    fidelity : {"machine", "first", "second", "numeric"}
        ``machine`` (default): the richer model of the module notes. The ideal ones:
        Ch. III, Ch. IV (massless, with shear when the profile gives a shear modulus),
        or the numeric beam model of :mod:`guidectl.physics.numeric`.
    dt : float
        Plant integration step in s (default 1 ms for ``machine``, whose parts are
        discretised exactly or sub-stepped, 0.5 ms for the ideal fidelities).
    seed : int
        Seeds the truth draw, the sensor noise and the disturbance phases (independent
        streams, :func:`firmware_sim.truth.seed_streams`).
    nominal : bool, optional
        Run the nominal profile instead of a truth drawn from its tolerances. Default:
        False for ``machine``, True for the ideal fidelities.
    disturbances : bool or iterable of str
        Apply the profile's disturbance program: True (all), False (none), or a subset of
        ``{"steps", "sine", "splice", "camber"}``.
    noise : bool
        Add the profile's sensor noise.
    """

    def __init__(
        self,
        profile: RigProfile,
        fidelity: str = DEFAULT_FIDELITY,
        dt: float | None = None,
        seed: int = 0,
        disturbances: bool | Iterable[str] = True,
        noise: bool = True,
        nominal: bool | None = None,
    ) -> None:
        if fidelity not in FIDELITIES:
            raise ConfigError(f"fidelity must be one of {', '.join(FIDELITIES)} (got {fidelity!r})")
        if dt is None:
            dt = 1e-3 if fidelity == "machine" else 5e-4
        if not (math.isfinite(dt) and 0 < dt <= 0.01):
            raise ConfigError(f"dt must lie in (0, 0.01] s (got {dt!r})")
        self.profile = profile
        self.fidelity = fidelity
        self.dt = float(dt)
        if disturbances is True:
            chosen = set(DISTURBANCES)
        elif disturbances is False:
            chosen = set()
        else:
            chosen = set(disturbances)
            unknown = chosen - set(DISTURBANCES)
            if unknown:
                raise ConfigError(
                    f"unknown disturbance(s) {sorted(unknown)}; choose from {DISTURBANCES}"
                )
        self.disturbances = frozenset(chosen)
        self.noise = noise
        self.seed = int(seed)
        if nominal is None:
            nominal = fidelity in IDEAL_FIDELITIES
        self.machine = fidelity == "machine"
        self.true: Truth = draw_truth(profile, self.seed, nominal=nominal)
        tp = self.true.profile
        _, noise_seed, phase_seed = seed_streams(self.seed)
        self._noise_seed = noise_seed
        phases = random.Random(phase_seed)
        self._camber_phase = phases.uniform(0.0, 2.0 * math.pi)
        self._width_phase = phases.uniform(0.0, 2.0 * math.pi)
        self._belt_start = phases.uniform(0.0, profile.web_belt_length) if self.machine else 0.0
        self.guide = tp.guide()
        self._servo_tau = tp.servo_tau
        self._servo_alpha = math.exp(-self.dt / self._servo_tau)  # the ideal servo's lag, per step
        self._error_guide_tau = profile.servo_tau  # the error-input guide's hydraulic servo
        self._error_guide_alpha = math.exp(-self.dt / self._error_guide_tau)
        self.reset()

    # -- state ----------------------------------------------------------------------------
    def reset(self) -> None:
        """Return to power-on state (rig restart): web centred, slider centred, t = 0."""
        p = self.profile
        self._gauss: Callable[[float, float], float]
        if self.machine:
            self._gauss = random.Random(self._noise_seed).gauss
        else:  # the ideal fidelities keep their historical noise stream (seed as given)
            self._gauss = _NormalStream(np.random.default_rng(self.seed))
        self.time = 0.0
        self.speed = p.machine_speed * self.true.speed_factor
        self.tension = p.machine_tension * self.true.tension_factor
        self.stroke = 0.0
        self.stroke_rate = 0.0
        self.mode = ActuatorMode.OFF
        self.enable = False
        self.setpoint = 0.0
        self.velocity_cmd = 0.0
        self.y0 = 0.0
        self.y0_rate = 0.0
        self.yL = 0.0
        self.y2 = 0.0
        self.faults = _Faults()
        self.exciter_on = False
        self.exciter_amplitude = 0.0
        self.exciter_target = ExciterTarget.ERROR_INPUT_GUIDE
        self.exciter_hz: float | None = None
        self.exciter_wT1: float | None = None
        self.exciter_phase = 0.0
        self.extra_offset = 0.0  # scenario-driven upstream error
        self._belt_pos = self._belt_start
        self._theta, self._z, _, _ = self.guide.pose(0.0)
        self._num_ent: NumericSpan | None = None
        self._f_e0: _Filter2 | None = None
        self._mweb: MachineWeb | None = None
        self._w_state = (0.0, 0.0)
        self._e_state = (0.0, 0.0)
        tp = self.true.profile
        self._drive = ServoDrive(
            tp.servo_corner_frequency,
            tp.servo_max_rate,
            tp.servo_max_acceleration,
            (tp.servo_friction or 0.0) / tp.servo_moving_mass if tp.servo_moving_mass else 0.0,
            tp.servo_backlash or 0.0,
        )
        self._heads = [0.0] * N_SENSORS  # lagged head outputs
        self._head_alpha = tuple(
            1.0 - math.exp(-self.dt / lag) if lag > 0 else 1.0 for lag in self.true.head_lags
        )
        self._true_heads = (0.0, 0.0, 0.0, 0.0)
        self._built_for = (-1.0, -1.0)
        self._build_web()

    def _build_web(self) -> None:
        """(Re)build the span models for the current speed and tension."""
        self._built_for = (self.speed, self.tension)
        if self.speed <= 0.0:  # a standing web: nothing to build, states are kept
            self._T1 = math.inf
            return
        p = self.true.profile
        if self.machine:
            ent = self.true.span(p.spans_entering, self.speed, self.tension)
            ext = self.true.span(p.spans_exiting, self.speed, self.tension)
            self._L, self._T1 = ent.length, ent.T1
            old_web, self._mweb = self._mweb, MachineWeb(ent, ext, p.exit_sensor_fraction, self.dt)
            if old_web is not None:
                self._mweb.carry_state(old_web)
            return
        ent = p.entering_span(speed=self.speed, tension=self.tension)
        ext = p.exiting_span(speed=self.speed, tension=self.tension)
        self._L = ent.length
        self._T1 = ent.T1
        order = 1 if self.fidelity == "first" else 2
        if self.fidelity == "numeric":
            old = self._num_ent
            self._num_ent = NumericSpan(ent.KeL, ent.T1, ent.shear_parameter, 0.0, L=ent.length)
            self._num_ext = NumericSpan(ext.KeL, ext.T1, ext.shear_parameter, None, L=ext.length)
            if old is not None:  # keep the physical state across a speed / tension change
                self._num_ent.reset(yL=self._w_state[0], yL_dot=self._w_state[1])
                self._num_ext.reset(yL=self._e_state[0], yL_dot=self._e_state[1])
            return
        # the coefficients dynamics.web_at_roller / between_rollers build their transfer
        # functions from, without python-control's object (a speed ramp rebuilds per step)
        (n_e0, n_th), den = dynamics.web_at_roller_coefficients(
            ent.KeL, ent.T1, ent.shear_parameter, order=order
        )
        n_ext, d_ext = dynamics.between_rollers_coefficients(
            ext.KeL, ext.T1, p.exit_sensor_fraction, order=order
        )
        blocks = [(n_e0, den), (n_th, den), (n_ext, d_ext)]
        if self._f_e0 is None:
            self._f_e0, self._f_th, self._f_ext = (_Filter2(n, d, self.dt) for n, d in blocks)
        else:
            for f, (n, d) in zip((self._f_e0, self._f_th, self._f_ext), blocks, strict=True):
                f.set(n, d)

    @property
    def T1(self) -> float:
        """Entering-span time constant ``L/V`` at the current speed, s."""
        return self._T1

    # -- commands ---------------------------------------------------------------------------
    def command_actuator(
        self,
        mode: ActuatorMode | str,
        stroke_setpoint: float,
        velocity: float = 0.0,
        enable: bool = True,
    ) -> None:
        """Apply an ActuatorCommand (mode, stroke setpoint m, velocity m/s, enable)."""
        self.mode = ActuatorMode(mode)
        self.enable = bool(enable)
        if self.mode == ActuatorMode.POSITION:
            self.setpoint = float(stroke_setpoint)
        self.velocity_cmd = float(velocity)

    def set_exciter(
        self,
        enable: bool,
        amplitude: float = 0.0,
        *,
        frequency_hz: float | None = None,
        wT1: float | None = None,
        target: ExciterTarget | str = ExciterTarget.ERROR_INPUT_GUIDE,
    ) -> None:
        """Configure the §4.7 oscillator: a fixed frequency, or ``omega T1`` locked to speed."""
        if enable and (frequency_hz is None) == (wT1 is None):
            raise ConfigError("exciter: give exactly one of frequency_hz or wT1")
        self.exciter_on = bool(enable)
        self.exciter_amplitude = float(amplitude)
        self.exciter_hz = frequency_hz
        self.exciter_wT1 = wT1
        self.exciter_target = ExciterTarget(target)

    def exciter_omega(self) -> float:
        """Current oscillator angular frequency, rad/s."""
        if self.exciter_wT1 is not None:
            return self.exciter_wT1 / self._T1  # 0 for a standing web (T1 = inf)
        return 2.0 * math.pi * (self.exciter_hz or 0.0)

    def set_speed(self, speed: float) -> None:
        """Set the web speed (m/s; 0 stops the belt); models are rebuilt, states carried
        over. The belt runs at the set speed times the drawn speed factor."""
        if not (math.isfinite(speed) and 0 <= speed <= self.profile.machine_max_speed * 1.0001):
            raise ConfigError(f"speed must lie in [0, max_speed] (got {speed!r} m/s)")
        self.speed = float(speed) * self.true.speed_factor

    def set_tension(self, tension: float) -> None:
        """Set the web tension (N); the true tension is this times the drawn factor."""
        if not (math.isfinite(tension) and tension > 0):
            raise ConfigError(f"tension must be > 0 N (got {tension!r})")
        self.tension = float(tension) * self.true.tension_factor

    def truth(self) -> dict[str, object]:
        """The true machine now (drawn parameters at the current speed and tension).

        Returns
        -------
        dict
            JSON-able: ``KL``, ``KeL``, ``shear_parameter``, ``T1_s``, ``W4``,
            ``L_over_L1``, ``speed_m_s``, ``tension_N``, ``modulus_Pa``, ``thickness_m``,
            ``width_m``, ``servo_corner_hz``, ``servo_tau_s``,
            ``servo_max_acceleration_m_s2``, ``servo_friction_N``, ``servo_backlash_m``,
            ``head_offsets_m``, ``head_lags_s``, ``factors`` (1 + delta per tolerance
            key), ``nominal``, ``seed``, ``fidelity``, ``plant_step_s`` (the integration step:
            the web leads the slider feedback by half of it).
        """
        out = self.true.describe(self.speed, self.tension)
        out["fidelity"] = self.fidelity
        out["plant_step_s"] = self.dt  # the web sees each input for the step ending with it
        if not self.machine:  # the ideal models: the profile's own web, ideal drive and heads
            if self.speed > 0:
                span = self.true.profile.entering_span(speed=self.speed, tension=self.tension)
                out.update(
                    KL=span.KL,
                    KeL=span.KeL,
                    shear_parameter=span.shear_parameter,
                    T1_s=span.T1,
                    W4=span.W4 if span.density is not None else 0.0,
                )
            out.update(
                servo_max_acceleration_m_s2=None,
                servo_friction_N=0.0,
                servo_backlash_m=0.0,
                head_offsets_m=[0.0] * N_SENSORS,
                head_lags_s=[0.0] * N_SENSORS,
            )
        return out

    def inject(self, fault: str, channel: int = 0, active: bool = True) -> None:
        """Start (or clear) a plant-level fault.

        Parameters
        ----------
        fault : str
            ``slider_stall``, ``actuator_saturation``, ``sensor_stuck`` or ``sensor_fault``.
        channel : int
            Sensor faults only: 1-4 for EdgeSensor1-4, 0 for every channel (as the DBC's
            ``SimControl.FaultChannel`` says); ignored by the slider faults.
        active : bool
            True starts the fault, False clears it.

        Raises
        ------
        ConfigError
            An unknown fault, or a channel outside 0-4.
        """
        f = self.faults
        if fault in ("sensor_stuck", "sensor_fault"):
            if not (isinstance(channel, int) and channel in FAULT_CHANNELS):
                raise ConfigError(
                    f"fault channel must be 0 (all) or 1-{N_SENSORS} for {fault} (got {channel!r})"
                )
            channels = range(1, N_SENSORS + 1) if channel == 0 else (channel,)
        if fault == "slider_stall":
            f.slider_stall = active
        elif fault == "actuator_saturation":
            f.actuator_saturation = 0.2 * self.guide_travel if active else None
        elif fault == "sensor_stuck":
            true = self._head_values()
            for ch in channels:
                if active:
                    f.sensor_stuck[ch] = true[ch - 1]
                else:
                    f.sensor_stuck.pop(ch, None)
        elif fault == "sensor_fault":
            for ch in channels:
                (f.sensor_fault.add if active else f.sensor_fault.discard)(ch)
        else:
            raise ConfigError(f"unknown plant fault {fault!r}")

    @property
    def guide_travel(self) -> float:
        """Slider travel either side of centre, m."""
        return self.profile.guide_max_stroke

    # -- integration ------------------------------------------------------------------------
    def advance(self, duration: float) -> None:
        """Integrate for ``duration`` seconds in steps of :attr:`dt`."""
        n = max(1, round(duration / self.dt)) if duration > 0 else 0
        for _ in range(n):
            self._step()

    def _upstream_command(self, t: float) -> float:
        """The error-input guide's position command (disturbance + exciter), m."""
        p = self.profile
        e = self.extra_offset
        d = self.disturbances
        if "steps" in d and p.disturbance_upstream_step > 0:
            e += p.disturbance_upstream_step * (int(t // p.disturbance_step_period) % 2)
        if "sine" in d:
            e += p.disturbance_sine_amplitude * math.sin(
                2 * math.pi * p.disturbance_sine_frequency * t
            )
        if "camber" in d:
            if self.machine:  # a drift per metre travelled: the camber lives on the web
                wavelength = p.disturbance_camber_period * p.machine_speed
                e += p.disturbance_camber_drift * math.sin(
                    2 * math.pi * self._belt_pos / wavelength + self._camber_phase
                )
            else:
                e += p.disturbance_camber_drift * math.sin(
                    2 * math.pi * t / p.disturbance_camber_period
                )
        if "splice" in d:
            # the splice travels with the belt: once per revolution of the belt length
            # (its length on the belt: the profile's duration at the nominal speed)
            splice_len = p.disturbance_splice_duration * p.machine_speed
            pos = self._belt_pos % p.web_belt_length
            if pos < splice_len:
                e += p.disturbance_splice_bump * math.sin(math.pi * pos / splice_len)
        if self.exciter_on and self.exciter_target == ExciterTarget.ERROR_INPUT_GUIDE:
            e += self.exciter_amplitude * math.sin(self.exciter_phase)
        return e

    def _servo(self, dt: float) -> None:
        """Servo positioner: first-order lag (15 Hz corner), rate limit, end stops, faults."""
        travel = self.guide_travel
        if self.faults.actuator_saturation is not None:
            travel = self.faults.actuator_saturation
        target = self.stroke
        if self.enable:
            if self.mode == ActuatorMode.POSITION:
                target = self.setpoint
            elif self.mode == ActuatorMode.CENTRE:
                target = 0.0
            elif self.mode == ActuatorMode.VELOCITY:
                self.setpoint = min(max(self.setpoint + self.velocity_cmd * dt, -travel), travel)
                target = self.setpoint
        if self.exciter_on and self.exciter_target == ExciterTarget.STEERING_GUIDE:
            target = target + self.exciter_amplitude * math.sin(self.exciter_phase)
        target = min(max(target, -travel), travel)
        if self.faults.slider_stall:
            self.stroke_rate = 0.0
            return
        a = self._servo_alpha if dt == self.dt else math.exp(-dt / self._servo_tau)
        new = target + (self.stroke - target) * a
        max_step = self.profile.servo_max_rate * dt
        new = min(max(new, self.stroke - max_step), self.stroke + max_step)
        new = min(max(new, -travel), travel)
        self.stroke_rate = (new - self.stroke) / dt
        self.stroke = new

    def _drive_target(self, travel: float) -> float:
        """The drive's position target (mode, exciter) within ``travel``."""
        target = self._drive.position
        if self.enable:
            if self.mode == ActuatorMode.POSITION:
                target = self.setpoint
            elif self.mode == ActuatorMode.CENTRE:
                target = 0.0
            elif self.mode == ActuatorMode.VELOCITY:
                self.setpoint = min(
                    max(self.setpoint + self.velocity_cmd * self.dt, -travel), travel
                )
                target = self.setpoint
        if self.exciter_on and self.exciter_target == ExciterTarget.STEERING_GUIDE:
            target = target + self.exciter_amplitude * math.sin(self.exciter_phase)
        return min(max(target, -travel), travel)

    def _machine_step(self) -> None:
        """One step of the ``machine`` plant (plain floats)."""
        dt = self.dt
        travel = self.guide_travel
        if self.faults.actuator_saturation is not None:
            travel = self.faults.actuator_saturation
        drive = self._drive
        if self.faults.slider_stall:
            drive.stall()
        else:
            drive.step(dt, self._drive_target(travel), self.enable, travel)
        self.stroke, self.stroke_rate = drive.position, drive.load_velocity
        theta, z, dth, dzd = self.guide.pose(self.stroke)
        self._theta, self._z = theta, z
        web = self._mweb
        if self.speed > 0.0 and web is not None:
            z_rate = dzd * self.stroke_rate
            self.yL, self.y2 = web.step(
                self.y0 - z, self.y0_rate - z_rate, theta, dth * self.stroke_rate, z, z_rate
            )
        p = self.profile
        half_w = 0.5 * (p.web_width_variation or 0.0)
        edge4 = self.y2
        if half_w:
            edge4 += half_w * math.sin(
                2 * math.pi * WIDTH_WAVES_PER_BELT * self._belt_pos / p.web_belt_length
                + self._width_phase
            )
        true = (self.y0, self.yL, self.y2, edge4)
        self._true_heads = true
        h, alpha = self._heads, self._head_alpha
        for i in range(N_SENSORS):
            h[i] += (true[i] - h[i]) * alpha[i]

    def _step(self) -> None:
        dt = self.dt
        if (self.speed, self.tension) != self._built_for:
            self._build_web()
        self.exciter_phase = (self.exciter_phase + self.exciter_omega() * dt) % (2 * math.pi)
        t = self.time + dt
        self._belt_pos += self.speed * dt
        if self.speed <= 0.0:
            # a standing web does not move laterally: only the slider moves
            self.y0_rate = 0.0
            if self.machine:
                self._machine_step()
            else:
                self._servo(dt)
                self._theta, self._z, _, _ = self.guide.pose(self.stroke)
            self.time = t
            return
        # error-input guide (first-order hydraulic servo)
        cmd = self._upstream_command(t)
        a = self._error_guide_alpha
        y0_new = cmd + (self.y0 - cmd) * a
        self.y0_rate = (y0_new - self.y0) / dt
        self.y0 = y0_new
        if self.machine:
            self._machine_step()
            self.time = t
            return
        # test steering guide
        self._servo(dt)
        theta, z, dth, dzd = self.guide.pose(self.stroke)
        self._theta, self._z = theta, z
        e0 = self.y0 - z
        if self.fidelity == "numeric":
            ent, ext = self._num_ent, self._num_ext
            assert ent is not None
            de0 = self.y0_rate - dzd * self.stroke_rate
            w = ent.step(dt, y0=e0, dy0=de0, theta_r=theta, dtheta_r=dth * self.stroke_rate)
            yL = z + w
            yL_rate = ent.yL_dot + dzd * self.stroke_rate
            ext.step(dt, y0=yL, dy0=yL_rate)
            self._w_state = (ent.yL, ent.yL_dot)
            self._e_state = (ext.yL, ext.yL_dot)
            y2 = float(ext.position(self.profile.exit_sensor_fraction))
        else:
            assert self._f_e0 is not None
            w = self._f_e0.step(e0) + self._f_th.step(self._L * theta)
            yL = z + w
            y2 = self._f_ext.step(yL)
        self.yL, self.y2 = yL, y2
        self.time = t

    # -- outputs ----------------------------------------------------------------------------
    def _true_positions(self) -> tuple[float, float, float, float]:
        # heads: input span, guide roller, exiting span edge 1, exiting span edge 2
        if self.machine:
            return self._true_heads
        return (self.y0, self.yL, self.y2, self.y2)

    def _head_values(self) -> tuple[float, ...]:
        """What each head measures before noise: its lagged view plus its offset."""
        if not self.machine:
            return self._true_positions()
        off = self.true.head_offsets
        h = self._heads
        return (h[0] + off[0], h[1] + off[1], h[2] + off[2], h[3] + off[3])

    def outputs(self) -> PlantOutputs:
        """Sensor readings (noisy, saturating) plus the true values."""
        half_band = 0.5 * self.profile.sensors_proportional_band
        sigma = self.profile.sensors_noise if self.noise else 0.0
        readings = []
        gauss = self._gauss
        broken, stuck = self.faults.sensor_fault, self.faults.sensor_stuck
        for ch, true in enumerate(self._head_values(), start=1):
            if broken and ch in broken:
                readings.append(SensorReading(0.0, EdgeStatus.FAULT))
                continue
            value = stuck.get(ch, true) if stuck else true
            if sigma > 0 and (not stuck or ch not in stuck):
                value += gauss(0.0, sigma)
            if abs(value) >= half_band:
                readings.append(
                    SensorReading(math.copysign(half_band, value), EdgeStatus.SATURATED)
                )
            else:
                readings.append(SensorReading(value, EdgeStatus.VALID))
        travel = self.guide_travel
        if self.faults.actuator_saturation is not None:
            travel = self.faults.actuator_saturation
        if self.faults.slider_stall:
            sstat = SliderStatus.FAULT
        elif self.stroke <= -travel + LIMIT_SWITCH_BAND:
            sstat = SliderStatus.LEFT_LIMIT
        elif self.stroke >= travel - LIMIT_SWITCH_BAND:
            sstat = SliderStatus.RIGHT_LIMIT
        else:
            sstat = SliderStatus.OK
        return PlantOutputs(
            time=self.time,
            sensors=(readings[0], readings[1], readings[2], readings[3]),
            stroke=self.stroke,
            slider_status=sstat,
            speed=self.speed,
            tension=self.tension,
            true_heads=self._true_positions(),
            y0=self.y0,
            yL=self.yL,
            y2=self.y2,
            z=self._z,
            theta_r=self._theta,
            exciter_phase=self.exciter_phase,
        )
