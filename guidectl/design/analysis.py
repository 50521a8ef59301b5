"""Loop analysis: margins of the discrete loop, closed-loop responses and their metrics.

Margins are those of the *discrete* loop ``C(z) P(z) z^-k`` on the unit circle up to
the Nyquist frequency. python-control's polynomial margin method is ill-conditioned
for a 1 kHz loop with poles near ``z = 1`` (it warns and falls back to frequency
data), so the loop is evaluated here from its state-space form on a dense grid and
handed to :func:`control.stability_margins` as :class:`control.FRD` data, which
refines the crossings by root finding. Closed-loop stability is checked separately
from the eigenvalues (margins alone do not prove it).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import control
import numpy as np
from numpy.typing import NDArray

from guidectl.design.model import LoopPlant

__all__ = [
    "DisturbanceMetrics",
    "Margins",
    "StepMetrics",
    "closed_loop",
    "disturbance_response",
    "fast_margins",
    "frequency_grid",
    "loop_margins",
    "reference_step",
]

# A compensator is anything with .discrete(Ts) -> control LTI and .response(omega, Ts).


def frequency_grid(plant: LoopPlant, Ts: float | None = None, points: int = 1000) -> Any:
    """Log-spaced frequencies (rad/s) from well below ``1/T1`` to just below Nyquist."""
    Ts = plant.Ts if Ts is None else Ts
    lo = min(0.01 / plant.T1, 0.01 / plant.T2, 1e-2)
    hi = 0.9995 * math.pi / Ts
    return np.logspace(math.log10(lo), math.log10(hi), points)


@dataclass(frozen=True)
class Margins:
    """Stability margins of a loop.

    Attributes
    ----------
    phase_margin_deg : float
        Smallest phase margin over all gain crossings, deg.
    gain_margin_db : float
        Gain margin at the phase crossing nearest 0 dB, dB (inf if none).
    crossover : float
        Gain-crossover frequency ``omega_c`` (of the reported phase margin), rad/s.
    phase_crossover : float
        Phase-crossover frequency (of the reported gain margin), rad/s (nan if none).
    peak_sensitivity : float
        ``Ms = max |1/(1+L)|`` (the inverse of the stability margin).
    stable : bool
        All closed-loop eigenvalues strictly inside the unit circle.
    """

    phase_margin_deg: float
    gain_margin_db: float
    crossover: float
    phase_crossover: float
    peak_sensitivity: float
    stable: bool

    @property
    def crossover_hz(self) -> float:
        """Gain-crossover frequency, Hz."""
        return self.crossover / (2.0 * math.pi)

    def meets(self, pm_deg: float, gm_db: float) -> bool:
        """True if stable and both margins reach the targets."""
        return self.stable and self.phase_margin_deg >= pm_deg and self.gain_margin_db >= gm_db

    def to_dict(self) -> dict[str, Any]:
        """JSON-able; infinite margins become None."""
        d = asdict(self)
        d["crossover_hz"] = self.crossover_hz
        return {
            k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()
        }


def fast_margins(
    loop: NDArray[np.complex128], omega: NDArray[np.float64]
) -> tuple[float, float, float, float]:
    """Margins from loop frequency-response samples, by linear interpolation (for searches).

    Parameters
    ----------
    loop : ndarray of complex
        ``L(exp(j omega Ts))``.
    omega : ndarray
        Increasing frequencies, rad/s.

    Returns
    -------
    (pm_deg, gm_db, wc_max, ms) : tuple of float
        As :func:`control.stability_margins` picks them: the phase margin of smallest
        magnitude over the gain crossings (inf if none) and the gain margin nearest
        0 dB over the negative-real-axis crossings (inf if none); then the highest
        gain crossover (rad/s, nan if none) and the peak sensitivity.
    """
    mag = np.abs(loop)
    lm = np.log(mag)
    idx = np.nonzero(np.sign(lm[:-1]) != np.sign(lm[1:]))[0]
    pms = []
    wcs = []
    for i in idx:
        f = lm[i] / (lm[i] - lm[i + 1])
        val = loop[i] + f * (loop[i + 1] - loop[i])
        # python-control's convention: arg L mod 360 - 180, the smallest |PM| reported
        pms.append(math.degrees(math.atan2(val.imag, val.real)) % 360.0 - 180.0)
        wcs.append(omega[i] * (omega[i + 1] / omega[i]) ** f)
    im = loop.imag
    jdx = np.nonzero(np.sign(im[:-1]) != np.sign(im[1:]))[0]
    gms = []
    for i in jdx:
        f = im[i] / (im[i] - im[i + 1])
        val = loop[i] + f * (loop[i + 1] - loop[i])
        if val.real < 0:
            # the crossing nearest 0 dB, as python-control reports it
            gms.append(-20.0 * math.log10(max(abs(val.real), 1e-300)))
    ms = float(np.max(1.0 / np.abs(1.0 + loop)))
    return (
        min(pms, key=abs) if pms else math.inf,
        min(gms, key=abs) if gms else math.inf,
        max(wcs) if wcs else math.nan,
        ms,
    )


def closed_loop(compensator: Any, plant: LoopPlant, Ts: float | None = None) -> control.StateSpace:
    """The discrete closed loop ``e = r - y2``, ``u = C(z) e``, plant with delay.

    Parameters
    ----------
    compensator : Compensator
        Anything with ``.discrete(Ts)`` returning a SISO python-control system.
    plant : LoopPlant
        The plant.
    Ts : float, optional
        Sample time (default the plant's loop period).

    Returns
    -------
    control.StateSpace
        Inputs ``[r, y0]``; outputs ``[y2, u, d, d_rate, e]``.
    """
    Ts = plant.Ts if Ts is None else float(Ts)
    P = plant.discrete_mimo(Ts)
    Cd = control.ss(compensator.discrete(Ts))
    Ap, Bp, Cp, Dp = (np.asarray(m, dtype=float) for m in (P.A, P.B, P.C, P.D))
    Ac, Bc, Cc, Dc = (np.asarray(m, dtype=float) for m in (Cd.A, Cd.B, Cd.C, Cd.D))
    if Dp[0, 0] != 0.0:
        raise ValueError("the measured output y2 must not feed through from u")
    n, m = Ap.shape[0], Ac.shape[0]
    bu, b0 = Bp[:, :1], Bp[:, 1:2]
    c2, d02 = Cp[:1, :], Dp[:1, 1:2]
    dc = float(Dc[0, 0])
    # X = [xp, xc], W = [r, y0]:  e = r - c2 xp - d02 y0,  u = Cc xc + dc e
    Ke_x = np.hstack([-c2, np.zeros((1, m))])
    Ke_w = np.hstack([[[1.0]], -d02])
    Ku_x = dc * Ke_x + np.hstack([np.zeros((1, n)), Cc])
    Ku_w = dc * Ke_w
    A = np.vstack(
        [
            np.hstack([Ap, np.zeros((n, m))]) + bu @ Ku_x,
            np.hstack([np.zeros((m, n)), Ac]) + Bc @ Ke_x,
        ]
    )
    B = np.vstack([np.hstack([np.zeros((n, 1)), b0]) + bu @ Ku_w, Bc @ Ke_w])
    # plant outputs y = Cp xp + Dp[:, u] u + Dp[:, y0] y0
    Cy = np.hstack([Cp, np.zeros((Cp.shape[0], m))]) + Dp[:, :1] @ Ku_x
    Dy = np.hstack([np.zeros((Cp.shape[0], 1)), Dp[:, 1:2]]) + Dp[:, :1] @ Ku_w
    C = np.vstack([Cy[:1], Ku_x, Cy[2:4], Ke_x])
    D = np.vstack([Dy[:1], Ku_w, Dy[2:4], Ke_w])
    return control.ss(
        A, B, C, D, Ts, inputs=["r", "y0"], outputs=["y2", "u", "d", "d_rate", "e"], name="loop"
    )


def loop_margins(
    compensator: Any, plant: LoopPlant, Ts: float | None = None, points: int = 600
) -> Margins:
    """Margins of the discrete loop, via :func:`control.stability_margins` on FRD data.

    Parameters
    ----------
    compensator : Compensator
        The controller.
    plant : LoopPlant
        The plant (its delay included).
    Ts : float, optional
        Sample time.
    points : int
        Frequency-grid size.

    Returns
    -------
    Margins
    """
    Ts = plant.Ts if Ts is None else float(Ts)
    omega = frequency_grid(plant, Ts, points)
    resp = compensator.response(omega, Ts) * plant.frequency_response(omega, Ts)
    frd = control.FRD(resp, omega, smooth=True)
    gm, pm, sm, w180, wc, _ = control.stability_margins(frd)
    # the grid stops just short of Nyquist, where L(z = -1) is real: a phase crossing
    # exactly there (common without delay) is checked on its own
    w_nyq = math.pi / Ts
    l_nyq = complex(
        (
            compensator.response(np.array([w_nyq]), Ts)
            * plant.frequency_response(np.array([w_nyq]), Ts)
        )[0]
    )
    if l_nyq.real < 0 and abs(l_nyq) > 0 and (not math.isfinite(gm) or 1 / abs(l_nyq) < gm):
        gm, w180 = 1.0 / abs(l_nyq), w_nyq
    sm = min(sm, abs(1.0 + l_nyq)) if math.isfinite(sm) else abs(1.0 + l_nyq)
    cl = closed_loop(compensator, plant, Ts)
    stable = bool(np.max(np.abs(np.linalg.eigvals(np.asarray(cl.A)))) < 1.0 - 1e-12)
    gm_db = 20.0 * math.log10(gm) if math.isfinite(gm) and gm > 0 else math.inf
    return Margins(
        phase_margin_deg=float(pm),
        gain_margin_db=float(gm_db),
        crossover=float(wc),
        phase_crossover=float(w180),
        peak_sensitivity=float(1.0 / sm) if sm > 0 else math.inf,
        stable=stable,
    )


@dataclass(frozen=True)
class StepMetrics:
    """Response of ``y2`` to a step of the guide point (set point) ``r``.

    Times in s, lengths in m; ``overshoot_pct`` in percent of the step.
    """

    amplitude: float
    rise_time: float
    settling_time: float
    overshoot_pct: float
    peak: float
    peak_time: float
    iae: float
    peak_stroke_rate: float
    peak_command_step: float

    @classmethod
    def unstable(cls, amplitude: float) -> StepMetrics:
        """Metrics of an unstable loop: all nan (None in JSON)."""
        nan = math.nan
        return cls(amplitude, nan, nan, nan, nan, nan, nan, nan, nan)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able."""
        return asdict(self)


@dataclass(frozen=True)
class DisturbanceMetrics:
    """Response of ``y2`` to a step ``y0`` of the web entering the guide.

    ``settling_time`` is the last time ``|y2|`` exceeds 2 % of the step; ``iae`` is
    ``integral |y2| dt`` (m s) and ``integral`` the signed ``integral y2 dt``, which
    with integral action is exactly ``y0 / (G(0) Ki)``; ``final`` the value of ``y2``
    at the end of the run (zero with integral action); ``stroke_final`` the stroke
    that holds the web.
    """

    amplitude: float
    peak: float
    peak_time: float
    settling_time: float
    iae: float
    integral: float
    final: float
    peak_stroke: float
    stroke_final: float
    peak_stroke_rate: float
    horizon: float

    @classmethod
    def unstable(cls, amplitude: float) -> DisturbanceMetrics:
        """Metrics of an unstable loop: all nan (None in JSON)."""
        nan = math.nan
        return cls(amplitude, nan, nan, nan, nan, nan, nan, nan, nan, nan, nan)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able."""
        return asdict(self)


def _horizon(cl: control.StateSpace, plant: LoopPlant, cap: float) -> float:
    rad = np.abs(np.linalg.eigvals(np.asarray(cl.A)))
    rad = rad[(rad > 1e-9) & (rad < 1.0)]
    slow = -cl.dt / math.log(float(np.max(rad))) if rad.size else cl.dt
    return float(min(max(6.0 * slow, 4.0 * plant.T1 + 4.0 * plant.T2, 0.5), cap))


def _simulate(cl: control.StateSpace, r: float, y0: float, horizon: float) -> Any:
    n = int(round(horizon / cl.dt)) + 1
    t = np.arange(n) * cl.dt
    u = np.vstack([np.full(n, r), np.full(n, y0)])
    return control.forced_response(cl, t, u)


def reference_step(
    compensator: Any,
    plant: LoopPlant,
    amplitude: float = 1e-3,
    Ts: float | None = None,
    horizon: float | None = None,
    cl: control.StateSpace | None = None,
) -> StepMetrics:
    """Step of the guide point: :func:`control.step_info` on the simulated ``y2``.

    Parameters
    ----------
    compensator, plant, Ts
        As for :func:`loop_margins`.
    amplitude : float
        Step size, m.
    horizon : float, optional
        Simulated time, s (default 6x the slowest closed-loop time constant, <= 30 s).
    cl : control.StateSpace, optional
        A precomputed :func:`closed_loop`.

    Returns
    -------
    StepMetrics
    """
    cl = closed_loop(compensator, plant, Ts) if cl is None else cl
    horizon = _horizon(cl, plant, 30.0) if horizon is None else horizon
    res = _simulate(cl, amplitude, 0.0, horizon)
    t = res.time
    y = res.outputs[0]
    info = control.step_info(y / amplitude, t, final_output=1.0)
    u = res.outputs[1]
    return StepMetrics(
        amplitude=amplitude,
        rise_time=float(info["RiseTime"]),
        settling_time=float(info["SettlingTime"]),
        overshoot_pct=float(info["Overshoot"]),
        peak=float(info["Peak"]) * amplitude,
        peak_time=float(info["PeakTime"]),
        iae=float(np.sum(np.abs(amplitude - y)) * cl.dt),
        peak_stroke_rate=float(np.max(np.abs(res.outputs[3]))),
        peak_command_step=float(np.max(np.abs(np.diff(np.concatenate([[0.0], u]))))),
    )


def disturbance_response(
    compensator: Any,
    plant: LoopPlant,
    amplitude: float = 1e-3,
    Ts: float | None = None,
    horizon: float | None = None,
    cl: control.StateSpace | None = None,
) -> DisturbanceMetrics:
    """Step ``y0`` of the entering web, closed loop: :func:`control.forced_response`.

    Parameters
    ----------
    compensator, plant, Ts, horizon, cl
        As for :func:`reference_step`.
    amplitude : float
        Upstream step, m (the issue's 1 mm by default).

    Returns
    -------
    DisturbanceMetrics
    """
    cl = closed_loop(compensator, plant, Ts) if cl is None else cl
    horizon = _horizon(cl, plant, 30.0) if horizon is None else horizon
    res = _simulate(cl, 0.0, amplitude, horizon)
    t = res.time
    y = res.outputs[0]
    d = res.outputs[2]
    ay = np.abs(y)
    ipk = int(np.argmax(ay))
    out = np.nonzero(ay > 0.02 * abs(amplitude))[0]
    settle = float(t[min(out[-1] + 1, t.size - 1)]) if out.size else 0.0
    return DisturbanceMetrics(
        amplitude=amplitude,
        peak=float(ay[ipk]),
        peak_time=float(t[ipk]),
        settling_time=settle,
        iae=float(np.sum(ay) * cl.dt),
        integral=float(np.sum(y) * cl.dt),
        final=float(y[-1]),
        peak_stroke=float(np.max(np.abs(d))),
        stroke_final=float(d[-1]),
        peak_stroke_rate=float(np.max(np.abs(res.outputs[3]))),
        horizon=float(t[-1]),
    )


def peak_rate_for_upstream_step(
    compensator: Any, plant: LoopPlant, amplitude: float, Ts: float | None = None
) -> float:
    """Peak stroke rate the servo is asked for after an upstream step (short run), m/s."""
    cl = closed_loop(compensator, plant, Ts)
    # the peak comes within ~0.4 T1 of the step (the web's own response): T1 + T2 + 0.5 s
    horizon = min(plant.T1 + plant.T2 + 0.5, 5.0)
    res = _simulate(cl, 0.0, amplitude, horizon)
    return float(np.max(np.abs(res.outputs[3])))
