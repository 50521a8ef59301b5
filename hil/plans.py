"""Experiment plans: the thesis' §4.7 tests and the closed-loop measurement.

Every plan is a generator of :mod:`hil.steps` steps run by :class:`hil.runner.Runner`:

* :func:`web_sweep_plan` -- stepped-sine sweeps of the open web:

  - ``fixed-roller`` (Fig. 4.7.4): the error-input guide is oscillated, the test
    guide is locked at centre (``ActuatorCommand`` position 0, enabled); input
    ``y_0`` (EdgeSensor1), output ``y_L`` (EdgeSensor2); theory Eq. 4.2.7 (3.2.3);
  - ``steering-guide`` (Figs. 4.7.7 / 4.7.8): the test steering guide is oscillated
    (the exciter adds to the slider's stroke set point); input the guide's lateral
    position ``z`` from the slider feedback through the double-slider kinematics
    (App. A), output the web *relative to the roller*, ``y_L - z``, as the thesis'
    servo-positioned head saw it; ``Y_L/Z`` is recovered by Eq. 4.7.1,
    ``Y_L/Z = (Y_L - Z)/Z + 1``; theory Eq. 4.4.4 (3.3.4).

* :func:`closed_loop_plan` -- the guide loop (:class:`guidectl.loop.engine.GuideLoop`
  with the design's controller) runs while its guide point is modulated,
  ``r(t) = A sin(omega t)``, from the loop's ``on_cycle`` hook; from ``r``, the
  guiding sensor ``y`` and the error ``e = r - y`` the plan measures the
  sensitivity ``S = E/R``, the complementary sensitivity ``T = Y/R`` and the loop
  gain ``L = T/S = Y/E``, and compares them with the design's prediction; from the
  command ``u`` also the compensator ``C = U/E`` and the plant ``P = Y/U``.

Per point (:func:`measure_point`), as a frequency-response analyser does:

1. the frequency: ``omega T1`` points are converted with the *measured* web speed
   (``WebState``, ``T1 = L/V``) and the exciter is run at that fixed frequency
   (``lock="host"``, quantised to the exciter's 0.001 Hz), or the rig's exciter locks
   ``omega T1`` itself (``lock="rig"``, ``ExciterCommand.omega_t1``); if the measured
   speed moves by more than ``speed_tolerance`` during a window the point is
   re-locked and measured again;
2. the amplitude (auto-level): the output is aimed at ``level`` using the gain
   measured at the previous point, within ``[min_amplitude, max_amplitude]``, below
   ``rate_fraction`` of the servo's rate limit (``A omega``) and well inside the
   sensing heads' band; after the measurement a level far off target, a saturated
   head or distortion above ``thd_limit`` re-measures at a corrected amplitude;
3. settle ``max(settle_cycles periods, settle_T1 * T1)`` of rig time, then integrate
   over ``max(cycles, ceil(min_time f))`` whole cycles (:mod:`hil.frequency_response`: the
   single-bin DFT of every channel, ratio, 2nd/3rd-harmonic distortion, noise and
   coherence); the two halves of the window are compared, and a point that is still
   moving is measured again (``retries``);
4. optionally the point is repeated at ``linearity`` times the amplitude and the
   change of the response is recorded (``linearity_db``, ``linearity_deg``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Generator, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from guidectl.design.controller import Controller
from guidectl.design.schedule import GainSchedule
from guidectl.errors import ConfigError, ExperimentError
from guidectl.loop.engine import GuideLoop, GuideSource, LoopConfig, Mode
from guidectl.physics.kinematics import DoubleSlider
from guidectl.protocol.messages import (
    ActuatorCommand,
    ActuatorMode,
    ExciterCommand,
    ExciterTarget,
)
from guidectl.rig.profile import RigProfile
from hil.frequency_response import Ratio, SineFit, fit_sine, ratio
from hil.kinds import Experiment, Lock
from hil.runner import Block, LoopRecord, LoopRun, RigState
from hil.steps import (
    Msg,
    acquire,
    close_run,
    hold,
    log,
    open_run,
    progress,
    release,
    run_loop,
    save,
    send,
    state,
    wait,
)
from hil.sweep_results import SweepPoint
from hil.theory import LoopPrediction, WebParameters, loop_prediction, web_response

__all__ = [
    "THESIS_POINTS",
    "Frequency",
    "SweepSettings",
    "closed_loop_plan",
    "measure_point",
    "web_sweep_plan",
]

THESIS_POINTS: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
"""The thesis' six gearbox ratios, a factor of two apart, as ``omega T1``."""

EXCITER_HZ_RESOLUTION = 1e-3
EXCITER_WT1_RESOLUTION = 1e-3
EXCITER_MAX_AMPLITUDE = 0.05  # rig.dbc: Amplitude 0..50000 um

Plan = Generator[Msg, Any, Any]


@dataclass(frozen=True)
class Frequency:
    """One point of a sweep: ``omega T1`` (dimensionless) or a frequency in Hz."""

    wT1: float | None = None
    hz: float | None = None

    def __post_init__(self) -> None:
        if (self.wT1 is None) == (self.hz is None):
            raise ConfigError("a sweep point needs exactly one of wT1 and hz")
        v = self.wT1 if self.wT1 is not None else self.hz
        if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
            raise ConfigError(f"sweep frequencies must be finite and > 0 (got {v!r})")

    @property
    def label(self) -> str:
        """``wT1=2`` or ``0.5 Hz``."""
        return f"wT1={self.wT1:g}" if self.wT1 is not None else f"{self.hz:g} Hz"

    def hz_at(self, T1: float) -> float:
        """The frequency in Hz for a web whose ``T1`` is ``T1`` s."""
        if self.hz is not None:
            return self.hz
        assert self.wT1 is not None  # __post_init__: exactly one of the two
        return self.wT1 / (2 * math.pi * T1)

    def to_dict(self) -> dict[str, float | None]:
        return {"wT1": self.wT1, "hz": self.hz}


@dataclass(frozen=True)
class SweepSettings:
    """How each point is measured (SI units).

    Attributes
    ----------
    cycles : int
        Integration cycles per point, at least (whole cycles of the excitation).
    min_time : float
        Shortest integration window, s (more cycles at high frequencies, where they
        are cheap; ``cycles = max(cycles, ceil(min_time f))``).
    settle_cycles : float
        Settling, in periods of the excitation ...
    settle_T1 : float
        ... but at least this many ``T1`` (the web's slowest time constant is ~T1).
    level : float
        Auto-level target for the output amplitude (closed loop: the guide-point
        amplitude), m.
    amplitude : float, optional
        A fixed excitation amplitude, m (disables auto-level).
    min_amplitude, max_amplitude : float
        Excitation amplitude bounds, m (>= 1 mm keeps the 1 um quantisation of the
        heads and the slider feedback below 0.1 %).
    rate_fraction : float
        Largest ``A omega`` as a fraction of the servo's rate limit.
    linearity : float, optional
        Repeat each point at this fraction of its amplitude (linearity check).
    thd_limit : float
        Distortion above this re-measures at half the amplitude (auto-level).
    lock : Lock
        Who keeps ``omega T1`` locked to the speed (see :mod:`hil.plans`; the strings
        ``"host"`` and ``"rig"`` are accepted).
    speed_tolerance : float
        Relative speed change that re-locks a point.
    retries : int
        Re-measurements allowed per point (level, saturation, settling, re-lock).
    """

    cycles: int = 1
    min_time: float = 1.0
    settle_cycles: float = 1.0
    settle_T1: float = 6.0
    level: float = 2e-3
    amplitude: float | None = None
    min_amplitude: float = 1e-3
    max_amplitude: float = 10e-3
    rate_fraction: float = 0.5
    linearity: float | None = None
    thd_limit: float = 0.05
    lock: Lock = Lock.HOST
    speed_tolerance: float = 2e-3
    retries: int = 2

    LIMITS: ClassVar[dict[str, tuple[float, str]]] = {
        "cycles": (1000, "a point integrates at most 1000 excitation cycles"),
        "min_time": (600.0, "a point's integration window is at most 600 s"),
        "settle_cycles": (1000, "a point settles for at most 1000 periods"),
        "settle_T1": (1000, "a point settles for at most 1000 T1"),
        "speed_tolerance": (0.5, "a 50 % speed change is no longer the same point"),
        "rate_fraction": (1.0, "the servo's rate limit is the ceiling"),
        "thd_limit": (1.0, "a distortion limit above 100 % checks nothing"),
        "retries": (20, "at most 20 re-measurements per point"),
    }
    """Upper bounds (value, reason): each keeps one point's run time bounded."""

    def __post_init__(self) -> None:
        if isinstance(self.cycles, bool) or int(self.cycles) != self.cycles or self.cycles < 1:
            raise ConfigError(f"cycles must be an integer >= 1 (got {self.cycles!r})")
        for name, (hi, why) in self.LIMITS.items():
            v = getattr(self, name)
            if isinstance(v, int | float) and not isinstance(v, bool) and v > hi:
                raise ConfigError(f"{name} = {v:g} is above {hi:g}: {why}")
        for name in ("min_time", "settle_cycles", "settle_T1", "speed_tolerance"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be finite and >= 0 (got {v!r})")
        for name in ("level", "min_amplitude", "max_amplitude", "rate_fraction", "thd_limit"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be finite and > 0 (got {v!r})")
        if self.min_amplitude > self.max_amplitude:
            raise ConfigError("min_amplitude must not exceed max_amplitude")
        if self.max_amplitude > EXCITER_MAX_AMPLITUDE:
            raise ConfigError(f"max_amplitude must be <= {EXCITER_MAX_AMPLITUDE} m (rig.dbc)")
        if self.amplitude is not None and not (
            math.isfinite(self.amplitude) and 0 < self.amplitude <= EXCITER_MAX_AMPLITUDE
        ):
            raise ConfigError(f"amplitude must lie in (0, 0.05] m (got {self.amplitude!r})")
        if self.linearity is not None and not (0 < self.linearity < 10 and self.linearity != 1):
            raise ConfigError(f"linearity must be a positive factor != 1 (got {self.linearity!r})")
        object.__setattr__(self, "lock", Lock.parse(self.lock))  # e.g. "rig" from sweep.json
        if isinstance(self.retries, bool) or int(self.retries) != self.retries or self.retries < 0:
            raise ConfigError(f"retries must be an integer >= 0 (got {self.retries!r})")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# -- helpers ------------------------------------------------------------------------------------
def _deg(z: complex) -> float:
    return math.degrees(math.atan2(z.imag, z.real))


def _wrap_deg(d: float) -> float:
    return (d + 180.0) % 360.0 - 180.0


def _speed(st: RigState, profile: RigProfile) -> tuple[float, float]:
    if not (math.isfinite(st.speed) and st.speed > 0):
        raise ExperimentError("the rig reports no web speed (WebState): is the web running?")
    tension = (
        st.tension if math.isfinite(st.tension) and st.tension > 0 else profile.machine_tension
    )
    return st.speed, tension


@dataclass(frozen=True)
class _Lock:
    """The exciter frequency for one point at one measured speed."""

    f_hz: float  # analysis frequency
    omega: float
    wT1: float  # with the measured T1
    T1: float
    omega_t1_cmd: float | None  # rig lock: the commanded omega T1

    def command(self, amplitude: float, target: ExciterTarget) -> ExciterCommand:
        if self.omega_t1_cmd is not None:
            return ExciterCommand(amplitude, omega_t1=self.omega_t1_cmd, enable=True, target=target)
        return ExciterCommand(amplitude, frequency_hz=self.f_hz, enable=True, target=target)


def _lock(freq: Frequency, speed: float, span_length: float, lock: Lock) -> _Lock:
    T1 = span_length / speed
    if freq.hz is not None:
        f = round(freq.hz / EXCITER_HZ_RESOLUTION) * EXCITER_HZ_RESOLUTION
        if f <= 0:
            raise ConfigError(f"{freq.hz} Hz is below the exciter's 0.001 Hz resolution")
        omega = 2 * math.pi * f
        return _Lock(f, omega, omega * T1, T1, None)
    assert freq.wT1 is not None
    if lock is Lock.RIG:
        wq = round(freq.wT1 / EXCITER_WT1_RESOLUTION) * EXCITER_WT1_RESOLUTION
        omega = wq / T1
        return _Lock(omega / (2 * math.pi), omega, wq, T1, wq)
    f = round(freq.wT1 / (2 * math.pi * T1) / EXCITER_HZ_RESOLUTION) * EXCITER_HZ_RESOLUTION
    if f <= 0:
        raise ConfigError(f"wT1={freq.wT1} is below the exciter's 0.001 Hz resolution")
    omega = 2 * math.pi * f
    return _Lock(f, omega, omega * T1, T1, None)


def _round_um(a: float) -> float:
    return max(1e-6, round(a * 1e6) * 1e-6)


def _amplitude(
    s: SweepSettings,
    omega: float,
    gain: float | None,
    profile: RigProfile,
    in_per_cmd: float,
) -> tuple[float, list[str]]:
    """Excitation amplitude (m of the excited guide's command) for the next measurement.

    ``gain`` is the expected |output / input| and ``in_per_cmd`` the input per unit of
    exciter command (``dz/dd`` for the steering guide, 1 for the error-input guide).
    """
    notes: list[str] = []
    rate_cap = s.rate_fraction * profile.servo_max_rate / omega
    band_cap = 0.4 * 0.5 * profile.sensors_proportional_band
    if s.amplitude is not None:
        a = s.amplitude
        if a > rate_cap:
            notes.append(f"fixed amplitude {a * 1e3:.3g} mm exceeds the rate cap")
        return _round_um(a), notes
    g = gain if gain is not None and math.isfinite(gain) and gain > 0 else 1.0
    a = s.level / (g * in_per_cmd)
    a = min(max(a, s.min_amplitude), s.max_amplitude)
    a = min(a, band_cap / max(g * in_per_cmd, 1e-6), band_cap)
    if a > rate_cap:
        a = rate_cap
        if a < s.min_amplitude:
            notes.append(
                f"amplitude {a * 1e3:.3g} mm below the minimum: the servo rate limits it here"
            )
    return _round_um(a), notes


def _halves_agree(
    t: NDArray[np.float64],
    x: NDArray[np.float64],
    y: NDArray[np.float64],
    omega: float,
    H: complex,
    rel_err: float,
) -> tuple[bool, float]:
    """Compare the response over the first and the second half of the window.

    A point still settling (a transient decaying) shows as a difference well above
    what the noise explains. Halves shorter than a cycle are fitted with the
    fundamental and the offset only.
    """
    mid = 0.5 * (t[0] + t[-1])
    whole = (t[-1] - t[0]) * omega / (2 * math.pi) >= 1.98
    kw: dict[str, Any] = {} if whole else {"harmonics": 1, "drift": False}
    a, b = t <= mid, t > mid
    try:
        Ha = ratio(fit_sine(t[a], x[a], omega, **kw), fit_sine(t[a], y[a], omega, **kw)).H
        Hb = ratio(fit_sine(t[b], x[b], omega, **kw), fit_sine(t[b], y[b], omega, **kw)).H
    except ExperimentError:
        return True, 0.0
    d = abs(Ha - Hb) / abs(H) if H != 0 else math.inf
    return d <= 6.0 * math.sqrt(2.0) * rel_err + 2e-3, float(d)


@dataclass(frozen=True)
class _Measured:
    H: complex
    quality: Ratio
    fx: SineFit
    fy: SineFit
    rel: complex | None  # steering guide: (Y_L - Z)/Z
    settled: bool
    drift: float


def _analyse(experiment: Experiment, blk: Block, omega: float, guide: DoubleSlider) -> _Measured:
    """Fit the window: ``Y_L/Y_0`` or, via Eq. 4.7.1, ``Y_L/Z``."""
    if experiment is Experiment.FIXED_ROLLER:
        ok = blk.valid("y0", "yL")
        t, x, y = blk.t[ok], blk["y0"][ok], blk["yL"][ok]
        fx, fy = fit_sine(t, x, omega), fit_sine(t, y, omega)
        q = ratio(fx, fy)
        settled, drift = _halves_agree(t, x, y, omega, q.H, q.rel_err)
        return _Measured(q.H, q, fx, fy, None, settled, drift)
    ok = blk.valid("yL", "stroke")
    t, stroke, yL = blk.t[ok], blk["stroke"][ok], blk["yL"][ok]
    z = np.array([guide.pose(float(d))[1] for d in stroke])
    w = yL - z  # the web relative to the roller (the servo-positioned head)
    fz, fw, fy = fit_sine(t, z, omega), fit_sine(t, w, omega), fit_sine(t, yL, omega)
    rel = ratio(fz, fw).H
    H = rel + 1.0  # Eq. 4.7.1
    q = ratio(fz, fy)  # the same H; its noise figures
    settled, drift = _halves_agree(t, z, yL, omega, H, q.rel_err)
    return _Measured(complex(H), q, fz, fy, complex(rel), settled, drift)


@dataclass(frozen=True)
class PointContext:
    """What :func:`measure_point` needs to know about the experiment."""

    experiment: Experiment
    profile: RigProfile
    settings: SweepSettings
    total: int = 1

    def __post_init__(self) -> None:
        if not Experiment.parse(self.experiment).is_web:
            raise ConfigError(f"measure_point measures web sweeps, not {self.experiment!r}")
        object.__setattr__(self, "experiment", Experiment(self.experiment))

    @property
    def target(self) -> ExciterTarget:
        if self.experiment is Experiment.FIXED_ROLLER:
            return ExciterTarget.ERROR_INPUT_GUIDE
        return ExciterTarget.STEERING_GUIDE

    @property
    def input_per_command(self) -> float:
        """Input per unit exciter amplitude (``dz/dd`` at mid-stroke for the steering guide)."""
        if self.experiment is Experiment.FIXED_ROLLER:
            return 1.0
        return float(self.profile.guide().pose(0.0)[3])


def _window(s: SweepSettings, f_hz: float, T1: float) -> tuple[int, float]:
    """Integration cycles and settling time (s) of a point at ``f_hz`` on a web of ``T1``."""
    cycles = max(s.cycles, math.ceil(s.min_time * f_hz - 1e-9))
    settle = max(s.settle_cycles / f_hz, s.settle_T1 * T1)
    return int(cycles), settle


def _db(measured: complex, theory: complex) -> float:
    return 20 * math.log10(abs(measured) / abs(theory))


def _err_deg(measured: complex, theory: complex) -> float:
    return _wrap_deg(_deg(measured) - _deg(theory))


@dataclass
class _Attempts:
    """One web-sweep point while it is measured (and re-measured)."""

    lk: _Lock
    amp: float
    speed: float
    notes: list[str]
    attempts: int = 0
    cycles: int = 0
    settle: float = 0.0
    need_settle: bool = True
    result: _Measured | None = None
    blk: Block | None = None

    @property
    def window(self) -> float:
        """The integration window, s."""
        return self.cycles / self.lk.f_hz

    def measured(self) -> tuple[_Measured, Block]:
        """The last analysed window and its block."""
        assert self.result is not None and self.blk is not None
        return self.result, self.blk


def measure_point(
    ctx: PointContext,
    index: int,
    freq: Frequency,
    gain_estimate: float | None,
) -> Generator[Msg, Any, SweepPoint]:
    """Plan piece: measure one point of a web sweep; returns it.

    Parameters
    ----------
    ctx : PointContext
        Experiment, rig and settings.
    index : int
        Position in the frequency list.
    freq : Frequency
        The point.
    gain_estimate : float, optional
        Expected ``|output/input|`` (the previous point's), for auto-level.

    Returns
    -------
    SweepPoint
        The point (a row of ``points.csv``).
    """
    st: RigState = yield state()
    speed, tension = _speed(st, ctx.profile)
    run = _first_attempt(ctx, freq, speed, gain_estimate)
    yield from _measure_until_good(ctx, index, freq, run)
    point = _web_point(ctx, index, freq, run, st.t, tension)
    if ctx.settings.linearity is not None:
        point = yield from _linearity(ctx, index, freq, run, point)
    return point


def _first_attempt(
    ctx: PointContext, freq: Frequency, speed: float, gain_estimate: float | None
) -> _Attempts:
    """Lock the frequency at the measured speed and choose the first amplitude."""
    s = ctx.settings
    lk = _lock(freq, speed, ctx.profile.spans_entering, s.lock)
    notes: list[str] = []
    requested = freq.hz_at(lk.T1)
    if abs(lk.f_hz - requested) > 0.01 * requested:
        notes.append(f"frequency quantised to {lk.f_hz:.3f} Hz (asked {requested:.4g} Hz)")
    amp, n = _amplitude(s, lk.omega, gain_estimate, ctx.profile, ctx.input_per_command)
    return _Attempts(lk, amp, speed, notes + n)


def _measure_until_good(
    ctx: PointContext, index: int, freq: Frequency, run: _Attempts
) -> Generator[Msg, Any, None]:
    """Settle, integrate and analyse until the window is good or the retries are used up."""
    s = ctx.settings
    guide = ctx.profile.guide()
    while True:
        run.attempts += 1
        run.cycles, run.settle = _window(s, run.lk.f_hz, run.lk.T1)
        span = (run.settle if run.need_settle else 0.0) + run.window
        yield progress(index, ctx.total, freq.label, span)
        yield hold("ExciterCommand", run.lk.command(run.amp, ctx.target))
        if run.need_settle:
            yield wait(run.settle)
        blk: Block = yield acquire(run.window)
        run.blk, run.need_settle = blk, True
        last = run.attempts > s.retries
        if not last and _relocked(ctx, freq, run, blk):
            continue
        if _halved_for_saturation(ctx, run, blk, last):
            continue
        run.result = _analyse(ctx.experiment, blk, run.lk.omega, guide)
        if last or not _measure_again(ctx, run, run.result):
            return


def _relocked(ctx: PointContext, freq: Frequency, run: _Attempts, blk: Block) -> bool:
    """If the web speed moved during the window: lock the frequency again."""
    v = float(np.nanmedian(blk.speed))
    if not (math.isfinite(v) and abs(v - run.speed) > ctx.settings.speed_tolerance * run.speed):
        return False
    run.notes.append(f"speed moved {run.speed:.4g} -> {v:.4g} m/s: re-locked")
    run.speed = v
    run.lk = _lock(freq, v, ctx.profile.spans_entering, ctx.settings.lock)
    return True


def _halved_for_saturation(ctx: PointContext, run: _Attempts, blk: Block, last: bool) -> bool:
    """If a head or the slider saturated: halve the amplitude (unless it is fixed or final)."""
    chans = ("y0", "yL") if ctx.experiment is Experiment.FIXED_ROLLER else ("yL",)
    if not (blk.saturated(*chans) or blk.saturated("stroke")):
        return False
    if last or ctx.settings.amplitude is not None:
        run.notes.append("a sensing head or the slider saturated")
        return False
    run.notes.append(f"saturation at {run.amp * 1e3:.3g} mm: halved")
    run.amp = _round_um(run.amp / 2)
    return True


def _measure_again(ctx: PointContext, run: _Attempts, result: _Measured) -> bool:
    """Auto-level (distortion, level far off target) and settling: measure once more?"""
    s = ctx.settings
    if s.amplitude is None:
        out = result.fy.amplitude
        thd = max(result.quality.thd_in, result.quality.thd_out)
        if thd > s.thd_limit and run.amp / 2 >= s.min_amplitude:
            run.notes.append(f"THD {thd:.1%} at {run.amp * 1e3:.3g} mm: halved")
            run.amp = _round_um(run.amp / 2)
            return True
        new_amp, _ = _amplitude(s, run.lk.omega, abs(result.H), ctx.profile, ctx.input_per_command)
        if (out < s.level / 4 or out > s.level * 4) and abs(new_amp - run.amp) > 0.2 * run.amp:
            run.notes.append(f"level {out * 1e3:.3g} mm at {run.amp * 1e3:.3g} mm: re-levelled")
            run.amp = new_amp
            return True
    if not result.settled:
        run.notes.append(f"not settled (halves differ by {result.drift:.2%}): measured again")
        run.need_settle = False
        return True
    return False


def _web_point(
    ctx: PointContext,
    index: int,
    freq: Frequency,
    run: _Attempts,
    t_start: float,
    tension: float,
) -> SweepPoint:
    """The measured point beside the theory at the speed and tension of its window."""
    result, blk = run.measured()
    notes, lk, q = run.notes, run.lk, result.quality
    if not result.settled:
        notes.append(f"not settled: halves differ by {result.drift:.2%}")
    if q.thd_out > ctx.settings.thd_limit or q.thd_in > ctx.settings.thd_limit:
        notes.append("harmonic distortion above the limit")
    v = float(np.nanmedian(blk.speed))
    tn = float(np.nanmedian(blk.tension))
    if not (math.isfinite(tn) and tn > 0):
        tn = tension
    params = WebParameters.from_profile(ctx.profile, v, tn)
    th2 = complex(web_response(ctx.experiment, [lk.omega], params, 2)[0])
    th1 = complex(web_response(ctx.experiment, [lk.omega], params, 1)[0])
    H, rel = result.H, result.rel
    return SweepPoint(
        index=index,
        wT1=lk.omega * params.T1,
        wT1_requested=freq.wT1,
        hz_requested=freq.hz,
        freq_hz=lk.f_hz,
        omega_rad_s=lk.omega,
        mag=abs(H),
        phase_deg=_deg(H),
        theory_mag=abs(th2),
        theory_phase_deg=_deg(th2),
        theory1_mag=abs(th1),
        theory1_phase_deg=_deg(th1),
        err_db=_db(H, th2),
        err_deg=_err_deg(H, th2),
        mag_err_db=q.mag_err_db,
        phase_err_deg=q.phase_err_deg,
        coherence=q.coherence,
        thd=max(q.thd_out, q.thd_in),
        thd_in=q.thd_in,
        amplitude_m=run.amp,
        input_amp_m=result.fx.amplitude,
        output_amp_m=result.fy.amplitude,
        noise_in_m=result.fx.sigma,
        noise_out_m=result.fy.sigma,
        cycles=run.cycles,
        samples=len(blk),
        lost_samples=blk.lost,
        settle_s=run.settle,
        settled=result.settled,
        halves_differ=result.drift,
        attempts=run.attempts,
        speed_m_s=v,
        tension_N=tn,
        T1_s=params.T1,
        KL=params.KL,
        exciter="rig-locked wT1" if lk.omega_t1_cmd is not None else "fixed Hz",
        rel_mag=None if rel is None else abs(rel),
        rel_phase_deg=None if rel is None else _deg(rel),
        t_start_s=t_start,
        notes=notes,
    )


def _linearity(
    ctx: PointContext, index: int, freq: Frequency, run: _Attempts, point: SweepPoint
) -> Generator[Msg, Any, SweepPoint]:
    """Plan piece: the point again at ``linearity`` times its amplitude; the change."""
    factor = ctx.settings.linearity
    assert factor is not None
    first, _ = run.measured()
    amp2 = _round_um(run.amp * factor)
    yield hold("ExciterCommand", run.lk.command(amp2, ctx.target))
    yield progress(index, ctx.total, f"{freq.label} x{factor:g}", run.settle + run.window)
    yield wait(run.settle)
    blk2 = yield acquire(run.window)
    again = _analyse(ctx.experiment, blk2, run.lk.omega, ctx.profile.guide())
    q1, q2 = first.quality, again.quality
    return dataclasses.replace(
        point,
        linearity_amplitude_m=amp2,
        linearity_db=_db(again.H, first.H),
        linearity_deg=_err_deg(again.H, first.H),
        linearity_err_db=math.hypot(q1.mag_err_db, q2.mag_err_db),
        linearity_err_deg=math.hypot(q1.phase_err_deg, q2.phase_err_deg),
    )


def _exciter_off() -> ExciterCommand:
    return ExciterCommand(0.0, frequency_hz=0.0, enable=False)


MeasureFn = Callable[[int, Frequency, Mapping[str, Any] | None], Generator[Msg, Any, SweepPoint]]
"""``measure(index, frequency, previous record)``: a plan piece measuring one point."""


def _each_point(
    freqs: Sequence[Frequency], done: Sequence[Mapping[str, Any]], measure: MeasureFn
) -> Generator[Msg, Any, list[dict[str, Any]]]:
    """Plan piece: measure every point not ``done``, saving each as it finishes.

    ``measure`` gets the previous point's record (measured now or before a resume), from
    which a point takes its estimates (the gain for auto-level, the command amplitude).
    Returns every record (old and new) in frequency-list order.
    """
    records = [dict(r) for r in done]
    by_index = {int(r["index"]): r for r in records}
    total = len(freqs)
    previous: Mapping[str, Any] | None = None
    for i, fr in enumerate(freqs):
        if i in by_index:
            previous = by_index[i]
            continue
        yield progress(i, total, fr.label)
        point = yield from measure(i, fr, previous)
        for note in point.notes:
            yield log(f"{fr.label}: {note}")
        rec = point.to_record()
        yield save(rec)
        records.append(rec)
        previous = rec
    yield progress(total, total, "done")
    return sorted(records, key=lambda r: int(r["index"]))


def _web_header(
    experiment: Experiment, profile: RigProfile, header: Mapping[str, Any], st: RigState
) -> dict[str, Any]:
    """The run header with the measured start state and the theory's parameters."""
    speed, tension = _speed(st, profile)
    params = WebParameters.from_profile(profile, speed, tension)
    steering = experiment is Experiment.STEERING_GUIDE
    full = dict(header)
    full["start"] = {"speed_m_s": speed, "tension_N": tension, "t_s": st.t}
    full["theory"] = {
        "KL": params.KL,
        "T1_s": params.T1,
        "L_over_L1": params.L_over_L1 if steering else None,
        "Kc_L_over_L1": (
            float(abs(web_response(experiment, [1e-9], params, 2)[0])) if steering else None
        ),
        "shear": params.shear,
        "span_m": profile.spans_entering,
    }
    return full


def web_sweep_plan(
    experiment: Experiment | str,
    profile: RigProfile,
    freqs: Sequence[Frequency],
    settings: SweepSettings,
    header: Mapping[str, Any],
    done: Sequence[Mapping[str, Any]] = (),
) -> Plan:
    """The fixed-roller (Fig. 4.7.4) or steering-guide (Figs. 4.7.7/4.7.8) sweep.

    Parameters
    ----------
    experiment : Experiment
        ``FIXED_ROLLER`` or ``STEERING_GUIDE`` (or their strings).
    profile : RigProfile
        The rig.
    freqs : sequence of Frequency
        The points, in order.
    settings : SweepSettings
        How to measure.
    header : mapping
        Run description; the plan adds the measured start state and theory parameters.
    done : sequence of dict
        Records already measured (``--resume``): their points are skipped.

    Returns
    -------
    list of dict
        Every record (old and new), via ``StopIteration.value``.
    """
    exp = Experiment.parse(experiment)
    if not exp.is_web:
        raise ConfigError(f"web_sweep_plan: {exp} is not a web sweep")
    ctx = PointContext(exp, profile, settings, len(freqs))
    # guide locked at centre (fixed roller) / servo holding centre, exciter on top (steering)
    yield hold("ActuatorCommand", ActuatorCommand(0.0, enable=True, mode=ActuatorMode.POSITION))
    st: RigState = yield wait(0.05)
    yield open_run(_web_header(exp, profile, header, st))

    def measure(
        i: int, fr: Frequency, previous: Mapping[str, Any] | None
    ) -> Generator[Msg, Any, SweepPoint]:
        gain = None if previous is None or previous.get("mag") is None else previous["mag"]
        return measure_point(ctx, i, fr, None if gain is None else float(gain))

    records = yield from _each_point(freqs, done, measure)
    yield release("ExciterCommand")
    yield send("ExciterCommand", _exciter_off())
    yield close_run("complete")
    return records


# -- the closed loop ----------------------------------------------------------------------------
@dataclass(frozen=True)
class _LoopContext:
    """What a closed-loop point needs: the rig, the design and how to measure."""

    profile: RigProfile
    schedule: GainSchedule
    controller: Controller
    settings: SweepSettings
    total: int
    rate: float
    delay_cycles: int

    def predict(
        self, omega: Sequence[float] | NDArray[np.float64], speed: float, tension: float
    ) -> LoopPrediction:
        """The design's ``L, S, T, C, P`` at ``omega`` (rad/s) for the measured web."""
        return loop_prediction(
            self.profile,
            self.schedule,
            omega,
            speed=speed,
            tension=tension,
            loop_rate=self.rate,
            delay_cycles=self.delay_cycles,
        )


@dataclass(frozen=True)
class _GuidePointSine:
    """The ``on_cycle`` hook: the guide point ``r(t) = A sin(omega t)``."""

    amplitude: float
    omega: float

    def __call__(self, loop: GuideLoop, t: float) -> None:
        loop.config.guide_point = self.amplitude * math.sin(self.omega * t)


@dataclass(frozen=True)
class _LoopFit:
    """Sine fits of the guide point ``r``, the guiding sensor ``y``, ``e`` and ``u``."""

    r: SineFit
    y: SineFit
    e: SineFit
    u: SineFit
    samples: int

    @classmethod
    def of(cls, rec: LoopRecord, settle: float, sine: _GuidePointSine, label: str) -> _LoopFit:
        """Fit the cycles after ``settle`` s of the loop's log."""
        sel = (rec.t >= rec.t[0] + settle - 1e-9) & np.isfinite(rec.y)
        t = rec.t[sel]
        if t.size < 10:
            raise ExperimentError(f"{label}: the guide loop logged no usable cycles")
        w = sine.omega
        r = sine.amplitude * np.sin(w * t)
        return cls(
            r=fit_sine(t, r, w),
            y=fit_sine(t, rec.y[sel], w),
            e=fit_sine(t, rec.error[sel], w),
            u=fit_sine(t, rec.command[sel], w),
            samples=int(t.size),
        )

    @property
    def L(self) -> Ratio:
        """Loop gain ``Y/E``."""
        return ratio(self.e, self.y)

    @property
    def S(self) -> Ratio:
        """Sensitivity ``E/R``."""
        return ratio(self.r, self.e)

    @property
    def T(self) -> Ratio:
        """Complementary sensitivity ``Y/R``."""
        return ratio(self.r, self.y)

    @property
    def C(self) -> complex:
        """Compensator ``U/E``."""
        return complex(self.u.fundamental / self.e.fundamental)

    @property
    def P(self) -> complex:
        """Plant ``Y/U``."""
        return complex(self.y.fundamental / self.u.fundamental)

    @property
    def u_per_r(self) -> float:
        """Command amplitude per guide-point amplitude."""
        return float(abs(self.u.fundamental / self.r.fundamental))


def _closed_loop_header(
    ctx: _LoopContext, header: Mapping[str, Any], st: RigState
) -> dict[str, Any]:
    """The run header with the start state and the design's predicted curves."""
    speed, tension = _speed(st, ctx.profile)
    fr_grid = np.logspace(-1.5, 2.0, 240)
    pred = ctx.predict(2 * math.pi * fr_grid, speed, tension)
    full = dict(header)
    full["start"] = {"speed_m_s": speed, "tension_N": tension, "t_s": st.t}
    full["theory"] = {
        "T1_s": ctx.profile.spans_entering / speed,
        "delay_cycles": ctx.delay_cycles,
        "loop_rate_hz": ctx.rate,
    }
    full["prediction_curve"] = {
        "freq_hz": fr_grid,
        **{f"{k}_mag": np.abs(getattr(pred, k)) for k in "LST"},
        **{f"{k}_phase_deg": np.degrees(np.unwrap(np.angle(getattr(pred, k)))) for k in "LST"},
    }
    return full


def closed_loop_plan(
    profile: RigProfile,
    schedule: GainSchedule,
    controller: Controller,
    freqs: Sequence[Frequency],
    settings: SweepSettings,
    header: Mapping[str, Any],
    done: Sequence[Mapping[str, Any]] = (),
    *,
    delay_cycles: int = 1,
    loop_rate: float | None = None,
) -> Plan:
    """Loop gain, sensitivity and complementary sensitivity of the running guide loop.

    The guide point of :class:`~guidectl.loop.engine.GuideLoop` is modulated from its
    ``on_cycle`` hook (``loop.config.guide_point = r(t)``); the loop's own cycle log
    gives ``y`` (the guiding head, EdgeSensor3), ``e = r - y`` and the command ``u``.

    Parameters
    ----------
    profile : RigProfile
        The rig.
    schedule : GainSchedule
        The design's schedule (for the prediction).
    controller : Controller
        The controller the loop runs (``design.controller("design")``).
    freqs : sequence of Frequency
        The points.
    settings : SweepSettings
        ``level`` is the guide-point amplitude.
    header : mapping
        Run description.
    done : sequence of dict
        Records already measured.
    delay_cycles : int
        Link delay of the prediction's plant beyond the hold (the rig latches a command
        at its next cycle: 1, in lockstep as in real time).
    loop_rate : float, optional
        Loop rate, Hz (default the profile's).

    Returns
    -------
    list of dict
    """
    rate = float(profile.loop_rate if loop_rate is None else loop_rate)
    ctx = _LoopContext(profile, schedule, controller, settings, len(freqs), rate, int(delay_cycles))
    yield release("ActuatorCommand")
    st: RigState = yield wait(0.05)
    yield open_run(_closed_loop_header(ctx, header, st))

    def measure(
        i: int, fr: Frequency, previous: Mapping[str, Any] | None
    ) -> Generator[Msg, Any, SweepPoint]:
        u_per_r = None if previous is None else previous.get("u_per_r")
        return _loop_point(ctx, i, fr, None if u_per_r is None else float(u_per_r))

    records = yield from _each_point(freqs, done, measure)
    yield close_run("complete")
    return records


def _loop_point(
    ctx: _LoopContext, index: int, fr: Frequency, u_per_r: float | None
) -> Generator[Msg, Any, SweepPoint]:
    """Plan piece: run the loop with the guide point modulated at one frequency; fit it."""
    s, profile = ctx.settings, ctx.profile
    st: RigState = yield state()
    speed, tension = _speed(st, profile)
    T1 = profile.spans_entering / speed
    f = fr.hz_at(T1)
    omega = 2 * math.pi * f
    amp = s.amplitude if s.amplitude is not None else s.level
    notes: list[str] = []
    if u_per_r is not None and s.amplitude is None:
        cap = s.rate_fraction * profile.servo_max_rate / (omega * max(u_per_r, 1e-6))
        if cap < amp:
            amp = cap
            notes.append(f"guide-point amplitude {amp * 1e3:.3g} mm (servo rate)")
    cycles, settle = _window(s, f, T1)
    cfg = LoopConfig(
        rate_hz=ctx.rate,
        mode=Mode.AUTO,
        source=GuideSource.EDGE1,
        sensor_timeout=profile.sensors_timeout,
    )
    sine = _GuidePointSine(float(amp), float(omega))
    span = settle + cycles / f
    yield progress(index, ctx.total, fr.label, span)
    rec: LoopRecord = yield run_loop(LoopRun(ctx.controller, cfg, span, sine))
    fit = _LoopFit.of(rec, settle, sine, fr.label)
    notes += [
        f"loop event {e['name']} at {e['t']:.3f} s" for e in rec.events if e.get("name") != "mode"
    ]
    pred = ctx.predict([sine.omega], speed, tension)
    return _loop_sweep_point(
        index, fr, f, sine, fit, pred, cycles, settle, speed, tension, T1, st.t, notes
    )


def _loop_sweep_point(
    index: int,
    fr: Frequency,
    f: float,
    sine: _GuidePointSine,
    fit: _LoopFit,
    pred: LoopPrediction,
    cycles: int,
    settle: float,
    speed: float,
    tension: float,
    T1: float,
    t_start: float,
    notes: list[str],
) -> SweepPoint:
    """The closed-loop point: ``L`` in the common columns, ``S, T, C, P`` beside it."""
    q_L, q_S, q_T = fit.L, fit.S, fit.T
    Lm, Sm, Tm, Cm, Pm = q_L.H, q_S.H, q_T.H, fit.C, fit.P
    Lp, Sp, Tp = complex(pred.L[0]), complex(pred.S[0]), complex(pred.T[0])
    Cp, Pp = complex(pred.C[0]), complex(pred.P[0])
    return SweepPoint(
        index=index,
        wT1=sine.omega * T1,
        wT1_requested=fr.wT1,
        hz_requested=fr.hz,
        freq_hz=f,
        omega_rad_s=sine.omega,
        mag=abs(Lm),
        phase_deg=_deg(Lm),
        theory_mag=abs(Lp),
        theory_phase_deg=_deg(Lp),
        err_db=_db(Lm, Lp),
        err_deg=_err_deg(Lm, Lp),
        mag_err_db=q_L.mag_err_db,
        phase_err_deg=q_L.phase_err_deg,
        coherence=q_L.coherence,
        thd=max(fit.y.thd, fit.e.thd),
        thd_in=fit.e.thd,
        amplitude_m=sine.amplitude,
        input_amp_m=fit.e.amplitude,
        output_amp_m=fit.y.amplitude,
        cycles=cycles,
        samples=fit.samples,
        settle_s=settle,
        settled=True,
        attempts=1,
        speed_m_s=speed,
        tension_N=tension,
        T1_s=T1,
        S_mag=abs(Sm),
        S_phase_deg=_deg(Sm),
        T_mag=abs(Tm),
        T_phase_deg=_deg(Tm),
        theory_S_mag=abs(Sp),
        theory_S_phase_deg=_deg(Sp),
        theory_T_mag=abs(Tp),
        theory_T_phase_deg=_deg(Tp),
        S_err_db=_db(Sm, Sp),
        S_err_deg=_err_deg(Sm, Sp),
        T_err_db=_db(Tm, Tp),
        T_err_deg=_err_deg(Tm, Tp),
        S_coherence=q_S.coherence,
        T_coherence=q_T.coherence,
        C_mag=abs(Cm),
        C_phase_deg=_deg(Cm),
        theory_C_mag=abs(Cp),
        theory_C_phase_deg=_deg(Cp),
        P_mag=abs(Pm),
        P_phase_deg=_deg(Pm),
        theory_P_mag=abs(Pp),
        theory_P_phase_deg=_deg(Pp),
        u_per_r=fit.u_per_r,
        t_start_s=t_start,
        notes=notes,
    )
