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

import math
from collections.abc import Generator, Mapping, Sequence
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
from hil.theory import WebParameters, loop_prediction, web_response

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
    lock : {"host", "rig"}
        Who keeps ``omega T1`` locked to the speed (see :mod:`hil.plans`).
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
    lock: str = "host"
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
        if self.lock not in ("host", "rig"):
            raise ConfigError(f"lock must be 'host' or 'rig' (got {self.lock!r})")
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


def _lock(freq: Frequency, speed: float, span_length: float, lock: str) -> _Lock:
    T1 = span_length / speed
    if freq.hz is not None:
        f = round(freq.hz / EXCITER_HZ_RESOLUTION) * EXCITER_HZ_RESOLUTION
        if f <= 0:
            raise ConfigError(f"{freq.hz} Hz is below the exciter's 0.001 Hz resolution")
        omega = 2 * math.pi * f
        return _Lock(f, omega, omega * T1, T1, None)
    assert freq.wT1 is not None
    if lock == "rig":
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


def _analyse(experiment: str, blk: Block, omega: float, guide: DoubleSlider) -> _Measured:
    """Fit the window: ``Y_L/Y_0`` or, via Eq. 4.7.1, ``Y_L/Z``."""
    if experiment == "fixed-roller":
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

    experiment: str
    profile: RigProfile
    settings: SweepSettings
    total: int = 1

    @property
    def target(self) -> ExciterTarget:
        if self.experiment == "fixed-roller":
            return ExciterTarget.ERROR_INPUT_GUIDE
        return ExciterTarget.STEERING_GUIDE

    @property
    def input_per_command(self) -> float:
        """Input per unit exciter amplitude (``dz/dd`` at mid-stroke for the steering guide)."""
        if self.experiment == "fixed-roller":
            return 1.0
        return float(self.profile.guide().pose(0.0)[3])


def measure_point(
    ctx: PointContext,
    index: int,
    freq: Frequency,
    gain_estimate: float | None,
) -> Generator[Msg, Any, dict[str, Any]]:
    """Plan piece: measure one point of a web sweep; returns its record.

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
    dict
        The record (see :data:`hil.sweep_results.POINT_COLUMNS`).
    """
    s = ctx.settings
    profile = ctx.profile
    guide = profile.guide()
    L = profile.spans_entering
    notes: list[str] = []
    st: RigState = yield state()
    speed, tension = _speed(st, profile)
    lk = _lock(freq, speed, L, s.lock)
    requested = freq.hz if freq.hz is not None else freq.wT1 / (2 * math.pi * lk.T1)
    if abs(lk.f_hz - requested) > 0.01 * requested:
        notes.append(f"frequency quantised to {lk.f_hz:.3f} Hz (asked {requested:.4g} Hz)")
    amp, n = _amplitude(s, lk.omega, gain_estimate, profile, ctx.input_per_command)
    notes += n
    t_start = st.t
    attempts = 0
    result: _Measured | None = None
    cycles = settle = 0.0
    blk: Block | None = None
    need_settle = True
    while True:
        attempts += 1
        cycles = max(s.cycles, math.ceil(s.min_time * lk.f_hz - 1e-9))
        window = cycles / lk.f_hz
        settle = max(s.settle_cycles / lk.f_hz, s.settle_T1 * lk.T1)
        yield progress(index, ctx.total, freq.label, (settle if need_settle else 0.0) + window)
        yield hold("ExciterCommand", lk.command(amp, ctx.target))
        if need_settle:
            yield wait(settle)
        blk = yield acquire(window)
        need_settle = True
        v = float(np.nanmedian(blk.speed))
        last = attempts > s.retries
        if math.isfinite(v) and abs(v - speed) > s.speed_tolerance * speed and not last:
            notes.append(f"speed moved {speed:.4g} -> {v:.4g} m/s: re-locked")
            speed = v
            lk = _lock(freq, speed, L, s.lock)
            continue
        chans = ("y0", "yL") if ctx.experiment == "fixed-roller" else ("yL",)
        if blk.saturated(*chans) or blk.saturated("stroke"):
            if last or s.amplitude is not None:
                notes.append("a sensing head or the slider saturated")
            else:
                notes.append(f"saturation at {amp * 1e3:.3g} mm: halved")
                amp = _round_um(amp / 2)
                continue
        result = _analyse(ctx.experiment, blk, lk.omega, guide)
        if last:
            break
        if s.amplitude is None:
            out = result.fy.amplitude
            thd = max(result.quality.thd_in, result.quality.thd_out)
            if thd > s.thd_limit and amp / 2 >= s.min_amplitude:
                notes.append(f"THD {thd:.1%} at {amp * 1e3:.3g} mm: halved")
                amp = _round_um(amp / 2)
                continue
            g = abs(result.H)
            new_amp, _ = _amplitude(s, lk.omega, g, profile, ctx.input_per_command)
            if (out < s.level / 4 or out > s.level * 4) and abs(new_amp - amp) > 0.2 * amp:
                notes.append(f"level {out * 1e3:.3g} mm at {amp * 1e3:.3g} mm: re-levelled")
                amp = new_amp
                continue
        if not result.settled:
            notes.append(f"not settled (halves differ by {result.drift:.2%}): measured again")
            need_settle = False
            continue
        break
    assert result is not None and blk is not None
    if not result.settled:
        notes.append(f"not settled: halves differ by {result.drift:.2%}")
    if result.quality.thd_out > s.thd_limit or result.quality.thd_in > s.thd_limit:
        notes.append("harmonic distortion above the limit")
    v = float(np.nanmedian(blk.speed))
    tn = float(np.nanmedian(blk.tension))
    if not (math.isfinite(tn) and tn > 0):
        tn = tension
    params = WebParameters.from_profile(profile, v, tn)
    th2 = complex(web_response(ctx.experiment, [lk.omega], params, 2)[0])
    th1 = complex(web_response(ctx.experiment, [lk.omega], params, 1)[0])
    H = result.H
    rec: dict[str, Any] = {
        "index": index,
        "wT1": lk.omega * params.T1,
        "wT1_requested": freq.wT1,
        "hz_requested": freq.hz,
        "freq_hz": lk.f_hz,
        "omega_rad_s": lk.omega,
        "mag": abs(H),
        "phase_deg": _deg(H),
        "theory_mag": abs(th2),
        "theory_phase_deg": _deg(th2),
        "theory1_mag": abs(th1),
        "theory1_phase_deg": _deg(th1),
        "err_db": 20 * math.log10(abs(H) / abs(th2)),
        "err_deg": _wrap_deg(_deg(H) - _deg(th2)),
        "mag_err_db": result.quality.mag_err_db,
        "phase_err_deg": result.quality.phase_err_deg,
        "coherence": result.quality.coherence,
        "thd": max(result.quality.thd_out, result.quality.thd_in),
        "thd_in": result.quality.thd_in,
        "amplitude_m": amp,
        "input_amp_m": result.fx.amplitude,
        "output_amp_m": result.fy.amplitude,
        "noise_in_m": result.fx.sigma,
        "noise_out_m": result.fy.sigma,
        "cycles": int(cycles),
        "samples": len(blk),
        "lost_samples": blk.lost,
        "settle_s": settle,
        "settled": result.settled,
        "halves_differ": result.drift,
        "attempts": attempts,
        "speed_m_s": v,
        "tension_N": tn,
        "T1_s": params.T1,
        "KL": params.KL,
        "exciter": "rig-locked wT1" if lk.omega_t1_cmd is not None else "fixed Hz",
        "t_start_s": t_start,
        "notes": notes,
    }
    if result.rel is not None:
        rec["rel_mag"] = abs(result.rel)
        rec["rel_phase_deg"] = _deg(result.rel)
    if s.linearity is not None:
        amp2 = _round_um(amp * s.linearity)
        yield hold("ExciterCommand", lk.command(amp2, ctx.target))
        yield progress(
            index, ctx.total, f"{freq.label} x{s.linearity:g}", settle + cycles / lk.f_hz
        )
        yield wait(settle)
        blk2 = yield acquire(cycles / lk.f_hz)
        r2 = _analyse(ctx.experiment, blk2, lk.omega, guide)
        rec["linearity_amplitude_m"] = amp2
        rec["linearity_db"] = 20 * math.log10(abs(r2.H) / abs(H))
        rec["linearity_deg"] = _wrap_deg(_deg(r2.H) - _deg(H))
        rec["linearity_err_db"] = math.hypot(result.quality.mag_err_db, r2.quality.mag_err_db)
        rec["linearity_err_deg"] = math.hypot(
            result.quality.phase_err_deg, r2.quality.phase_err_deg
        )
    return rec


def _exciter_off() -> ExciterCommand:
    return ExciterCommand(0.0, frequency_hz=0.0, enable=False)


def web_sweep_plan(
    experiment: str,
    profile: RigProfile,
    freqs: Sequence[Frequency],
    settings: SweepSettings,
    header: Mapping[str, Any],
    done: Sequence[Mapping[str, Any]] = (),
) -> Plan:
    """The fixed-roller (Fig. 4.7.4) or steering-guide (Figs. 4.7.7/4.7.8) sweep.

    Parameters
    ----------
    experiment : {"fixed-roller", "steering-guide"}
        Which test.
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
    if experiment not in ("fixed-roller", "steering-guide"):
        raise ConfigError(f"web_sweep_plan: unknown experiment {experiment!r}")
    ctx = PointContext(experiment, profile, settings, len(freqs))
    # guide locked at centre (fixed roller) / servo holding centre, exciter on top (steering)
    yield hold("ActuatorCommand", ActuatorCommand(0.0, enable=True, mode=ActuatorMode.POSITION))
    st: RigState = yield wait(0.05)
    speed, tension = _speed(st, profile)
    params = WebParameters.from_profile(profile, speed, tension)
    full = dict(header)
    full["start"] = {"speed_m_s": speed, "tension_N": tension, "t_s": st.t}
    full["theory"] = {
        "KL": params.KL,
        "T1_s": params.T1,
        "L_over_L1": params.L_over_L1 if experiment == "steering-guide" else None,
        "Kc_L_over_L1": (
            float(abs(web_response(experiment, [1e-9], params, 2)[0]))
            if experiment == "steering-guide"
            else None
        ),
        "shear": params.shear,
        "span_m": profile.spans_entering,
    }
    yield open_run(full)
    records = [dict(r) for r in done]
    by_index = {int(r["index"]): r for r in records}
    gain: float | None = None
    total = len(freqs)
    for i, fr in enumerate(freqs):
        if i in by_index:
            gain = float(by_index[i]["mag"])
            continue
        yield progress(i, total, fr.label)
        rec = yield from measure_point(ctx, i, fr, gain)
        for w in rec["notes"]:
            yield log(f"{fr.label}: {w}")
        yield save(rec)
        records.append(rec)
        gain = float(rec["mag"])
    yield progress(total, total, "done")
    yield release("ExciterCommand")
    yield send("ExciterCommand", _exciter_off())
    yield close_run("complete")
    return sorted(records, key=lambda r: int(r["index"]))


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
    yield release("ActuatorCommand")
    st: RigState = yield wait(0.05)
    speed, tension = _speed(st, profile)
    L = profile.spans_entering
    fr_grid = np.logspace(-1.5, 2.0, 240)
    pred = loop_prediction(
        profile,
        schedule,
        2 * math.pi * fr_grid,
        speed=speed,
        tension=tension,
        loop_rate=rate,
        delay_cycles=delay_cycles,
    )
    full = dict(header)
    full["start"] = {"speed_m_s": speed, "tension_N": tension, "t_s": st.t}
    full["theory"] = {"T1_s": L / speed, "delay_cycles": delay_cycles, "loop_rate_hz": rate}
    full["prediction_curve"] = {
        "freq_hz": fr_grid,
        **{f"{k}_mag": np.abs(getattr(pred, k)) for k in "LST"},
        **{f"{k}_phase_deg": np.degrees(np.unwrap(np.angle(getattr(pred, k)))) for k in "LST"},
    }
    yield open_run(full)
    records = [dict(r) for r in done]
    by_index = {int(r["index"]): r for r in records}
    total = len(freqs)
    s = settings
    u_per_r: float | None = None
    for i, fr in enumerate(freqs):
        if i in by_index:
            u_per_r = by_index[i].get("u_per_r")
            continue
        yield progress(i, total, fr.label)
        st = yield state()
        speed, tension = _speed(st, profile)
        T1 = L / speed
        f = fr.hz if fr.hz is not None else fr.wT1 / (2 * math.pi * T1)
        omega = 2 * math.pi * f
        amp = s.amplitude if s.amplitude is not None else s.level
        notes: list[str] = []
        if u_per_r is not None and s.amplitude is None:
            cap = s.rate_fraction * profile.servo_max_rate / (omega * max(u_per_r, 1e-6))
            if cap < amp:
                amp = cap
                notes.append(f"guide-point amplitude {amp * 1e3:.3g} mm (servo rate)")
        cycles = max(s.cycles, math.ceil(s.min_time * f - 1e-9))
        window = cycles / f
        settle = max(s.settle_cycles / f, s.settle_T1 * T1)
        cfg = LoopConfig(
            rate_hz=rate,
            mode=Mode.AUTO,
            source=GuideSource.EDGE1,
            sensor_timeout=profile.sensors_timeout,
        )
        a, w = float(amp), float(omega)

        def inject(loop: GuideLoop, t: float, a: float = a, w: float = w) -> None:
            loop.config.guide_point = a * math.sin(w * t)

        yield progress(i, total, fr.label, settle + window)
        rec_loop: LoopRecord = yield run_loop(LoopRun(controller, cfg, settle + window, inject))
        sel = (rec_loop.t >= rec_loop.t[0] + settle - 1e-9) & np.isfinite(rec_loop.y)
        t = rec_loop.t[sel]
        if t.size < 10:
            raise ExperimentError(f"{fr.label}: the guide loop logged no usable cycles")
        r = a * np.sin(w * t)
        fr_, fy = fit_sine(t, r, w), fit_sine(t, rec_loop.y[sel], w)
        fe, fu = fit_sine(t, rec_loop.error[sel], w), fit_sine(t, rec_loop.command[sel], w)
        q_L, q_S, q_T = ratio(fe, fy), ratio(fr_, fe), ratio(fr_, fy)
        Lm, Sm, Tm = q_L.H, q_S.H, q_T.H
        p = loop_prediction(
            profile,
            schedule,
            [w],
            speed=speed,
            tension=tension,
            loop_rate=rate,
            delay_cycles=delay_cycles,
        )
        Lp, Sp, Tp = complex(p.L[0]), complex(p.S[0]), complex(p.T[0])
        u_per_r = abs(fu.fundamental / fr_.fundamental)
        faults = [e for e in rec_loop.events if e.get("name") != "mode"]
        notes += [f"loop event {e['name']} at {e['t']:.3f} s" for e in faults]
        rec: dict[str, Any] = {
            "index": i,
            "wT1": w * T1,
            "wT1_requested": fr.wT1,
            "hz_requested": fr.hz,
            "freq_hz": f,
            "omega_rad_s": w,
            "mag": abs(Lm),
            "phase_deg": _deg(Lm),
            "theory_mag": abs(Lp),
            "theory_phase_deg": _deg(Lp),
            "err_db": 20 * math.log10(abs(Lm) / abs(Lp)),
            "err_deg": _wrap_deg(_deg(Lm) - _deg(Lp)),
            "mag_err_db": q_L.mag_err_db,
            "phase_err_deg": q_L.phase_err_deg,
            "coherence": q_L.coherence,
            "thd": max(fy.thd, fe.thd),
            "thd_in": fe.thd,
            "amplitude_m": a,
            "input_amp_m": fe.amplitude,
            "output_amp_m": fy.amplitude,
            "cycles": int(cycles),
            "samples": int(t.size),
            "settle_s": settle,
            "settled": True,
            "attempts": 1,
            "speed_m_s": speed,
            "tension_N": tension,
            "T1_s": T1,
            "S_mag": abs(Sm),
            "S_phase_deg": _deg(Sm),
            "T_mag": abs(Tm),
            "T_phase_deg": _deg(Tm),
            "theory_S_mag": abs(Sp),
            "theory_S_phase_deg": _deg(Sp),
            "theory_T_mag": abs(Tp),
            "theory_T_phase_deg": _deg(Tp),
            "S_err_db": 20 * math.log10(abs(Sm) / abs(Sp)),
            "S_err_deg": _wrap_deg(_deg(Sm) - _deg(Sp)),
            "T_err_db": 20 * math.log10(abs(Tm) / abs(Tp)),
            "T_err_deg": _wrap_deg(_deg(Tm) - _deg(Tp)),
            "S_coherence": q_S.coherence,
            "T_coherence": q_T.coherence,
            "C_mag": abs(fu.fundamental / fe.fundamental),
            "C_phase_deg": _deg(fu.fundamental / fe.fundamental),
            "theory_C_mag": abs(complex(p.C[0])),
            "theory_C_phase_deg": _deg(complex(p.C[0])),
            "P_mag": abs(fy.fundamental / fu.fundamental),
            "P_phase_deg": _deg(fy.fundamental / fu.fundamental),
            "theory_P_mag": abs(complex(p.P[0])),
            "theory_P_phase_deg": _deg(complex(p.P[0])),
            "u_per_r": u_per_r,
            "t_start_s": st.t,
            "notes": notes,
        }
        for note in notes:
            yield log(f"{fr.label}: {note}")
        yield save(rec)
        records.append(rec)
    yield progress(total, total, "done")
    yield close_run("complete")
    return sorted(records, key=lambda r: int(r["index"]))
