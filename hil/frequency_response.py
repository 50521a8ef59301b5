"""Frequency-response analysis of one measurement window, as a frequency-response analyser.

Each channel of a window is fitted, by linear least squares at the known excitation
frequency ``omega``, with

    x(t) = c0 + c1 (t - t_mid) + sum_k=1..3 [a_k cos(k omega t) + b_k sin(k omega t)] + noise

and its *phasor* at harmonic ``k`` is ``X_k = a_k - j b_k`` (so that the ``k``-th term
is ``Re(X_k exp(j k omega t))``). Over a window of an exact whole number of cycles with
uniform samples and no trend term, these are exactly the single-bin DFTs
``X_k = (2/n) sum x exp(-j k omega t)`` of the fundamental and of the 2nd and 3rd
harmonics. The least-squares form keeps that exactness when the window cannot be an
integer number of 1 ms samples long (the exciter's frequency has a 0.001 Hz
resolution, the rig samples at 1 kHz), when a frame was lost, and with a slow drift
(the trend term; for a pure sine over ``N`` whole cycles it raises the noise
variance of the sine coefficient only by ``1/(1 - 6/(pi N)^2)``, 18 % at 2 cycles).

Per channel it gives the fundamental, the residual noise ``sigma`` (rms of what the
model leaves, per sample) and the harmonic distortion
``THD = sqrt(|X_2|^2 + |X_3|^2 - 2 * 4 sigma^2/n) / |X_1|`` (the noise's expected
share of the two harmonic bins removed). The random error of a phasor is
``E|dX|^2 = 4 sigma^2 / n`` for ``n`` samples, so the signal-to-noise ratio in the
analysis bin is ``SNR = |X_1|^2 n / (4 sigma^2)``.

For a transfer function ``H = Y/X`` (:func:`ratio`):

* ``mag_err_db`` and ``phase_err_deg`` are the 1-sigma random errors from that noise
  (``sqrt(1/SNR_x + 1/SNR_y) / sqrt(2)`` per component, in dB and degrees);
* ``coherence`` is the coherence expected between input and output at the
  excitation frequency, ``gamma^2 = 1 / ((1 + 1/SNR_x)(1 + 1/SNR_y))``: 1 for a clean
  linear measurement, falling as uncorrelated noise takes over the bin (the value a
  Welch estimate over windows of this length converges to).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from guidectl.errors import ExperimentError

__all__ = ["Ratio", "SineFit", "fit_sine", "ratio"]

DB_PER_NEPER = 20.0 / math.log(10.0)


@dataclass(frozen=True)
class SineFit:
    """The harmonic least-squares fit of one channel.

    Attributes
    ----------
    phasors : tuple of complex
        ``X_1, X_2, X_3``: fundamental and harmonics (same unit as the samples).
    offset : float
        Mean value ``c0`` at the window's middle.
    drift : float
        Linear trend ``c1`` per second.
    sigma : float
        Residual rms per sample.
    n : int
        Samples used.
    """

    phasors: tuple[complex, ...]
    offset: float
    drift: float
    sigma: float
    n: int

    @property
    def fundamental(self) -> complex:
        """``X_1``."""
        return self.phasors[0]

    @property
    def amplitude(self) -> float:
        """``|X_1|``, the fundamental's peak amplitude."""
        return abs(self.phasors[0])

    @property
    def thd(self) -> float:
        """``sqrt(sum_k>=2 |X_k|^2 - noise) / |X_1|``, the noise's share removed.

        Each harmonic bin holds ``4 sigma^2 / n`` of noise power on average, which is
        subtracted (a noise-only bin would otherwise read as distortion).
        """
        a1 = abs(self.phasors[0])
        if a1 == 0.0:
            return math.inf
        power = sum(abs(p) ** 2 for p in self.phasors[1:])
        noise = (len(self.phasors) - 1) * 4.0 * self.sigma**2 / self.n
        return math.sqrt(max(0.0, power - noise)) / a1

    @property
    def snr(self) -> float:
        """Power signal-to-noise ratio in the analysis bin, ``|X_1|^2 n / (4 sigma^2)``."""
        if self.sigma == 0.0:
            return math.inf
        return self.amplitude**2 * self.n / (4.0 * self.sigma**2)


def fit_sine(
    t: NDArray[np.float64],
    x: NDArray[np.float64],
    omega: float,
    *,
    harmonics: int = 3,
    drift: bool = True,
) -> SineFit:
    """Fit offset, trend and harmonics ``1..harmonics`` of ``omega`` to ``x(t)``.

    Parameters
    ----------
    t : ndarray
        Sample times, s.
    x : ndarray
        Samples.
    omega : float
        Excitation frequency, rad/s (> 0).
    harmonics : int
        Highest harmonic in the model (>= 1).
    drift : bool
        Include the linear trend term.

    Returns
    -------
    SineFit

    Raises
    ------
    ExperimentError
        If there are too few finite samples for the model.
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    ok = np.isfinite(t) & np.isfinite(x)
    t, x = t[ok], x[ok]
    p = 1 + int(drift) + 2 * harmonics
    if t.size < p + 2:
        raise ExperimentError(f"sine fit: {t.size} finite samples for a {p}-term model")
    if not (math.isfinite(omega) and omega > 0):
        raise ExperimentError(f"sine fit: omega must be > 0 rad/s (got {omega!r})")
    tm = 0.5 * (t[0] + t[-1])
    cols = [np.ones_like(t)]
    if drift:
        cols.append(t - tm)
    for k in range(1, harmonics + 1):
        ph = k * omega * t
        cols += [np.cos(ph), np.sin(ph)]
    M = np.column_stack(cols)
    coef, _res, _rank, _sv = np.linalg.lstsq(M, x, rcond=None)
    resid = x - M @ coef
    dof = max(1, t.size - p)
    sigma = float(math.sqrt(float(resid @ resid) / dof))
    j = 1 + int(drift)
    phasors = tuple(complex(coef[j + 2 * i], -coef[j + 2 * i + 1]) for i in range(harmonics))
    return SineFit(
        phasors=phasors,
        offset=float(coef[0]),
        drift=float(coef[1]) if drift else 0.0,
        sigma=sigma,
        n=int(t.size),
    )


@dataclass(frozen=True)
class Ratio:
    """A measured transfer-function value ``H = Y/X`` with its quality figures.

    Attributes
    ----------
    H : complex
        ``Y_1 / X_1``.
    coherence : float
        Expected input-output coherence in the analysis bin (see module docstring).
    mag_err_db, phase_err_deg : float
        1-sigma random errors of ``20 log10 |H|`` and ``arg H`` from the noise.
    thd_in, thd_out : float
        Harmonic distortion of the input and output channels.
    """

    H: complex
    coherence: float
    mag_err_db: float
    phase_err_deg: float
    thd_in: float
    thd_out: float

    @property
    def rel_err(self) -> float:
        """1-sigma relative error of ``H`` per component (``|dH|/|H|/sqrt(2)``)."""
        return self.mag_err_db / DB_PER_NEPER


def ratio(x: SineFit, y: SineFit) -> Ratio:
    """``Y/X`` of two channels fitted over the same window.

    Parameters
    ----------
    x, y : SineFit
        Input and output.

    Returns
    -------
    Ratio

    Raises
    ------
    ExperimentError
        If the input has no fundamental (the exciter did nothing).
    """
    if x.amplitude == 0.0:
        raise ExperimentError("the input channel shows no excitation")
    H = y.fundamental / x.fundamental
    inv = (1.0 / x.snr if x.snr > 0 else math.inf) + (1.0 / y.snr if y.snr > 0 else math.inf)
    rel = math.sqrt(0.5 * inv)  # per component
    coh = 1.0 / ((1.0 + 1.0 / x.snr) * (1.0 + 1.0 / y.snr)) if x.snr > 0 and y.snr > 0 else 0.0
    return Ratio(
        H=complex(H),
        coherence=float(coh),
        mag_err_db=float(DB_PER_NEPER * rel),
        phase_err_deg=float(math.degrees(rel)),
        thd_in=x.thd,
        thd_out=y.thd,
    )
