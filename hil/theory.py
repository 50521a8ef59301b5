"""Theory curves the sweeps are compared with (and fitted to).

* ``fixed-roller`` -- ``Y_L/Y_0``, Eq. 4.2.7 (second order; 4.3.8 with shear) and
  Eq. 3.2.3 (first order), :func:`guidectl.physics.dynamics.fixed_roller`;
* ``steering-guide`` -- ``Y_L/Z``, Eq. 4.4.4 (4.5.5 with shear) and Eq. 3.3.4,
  :func:`guidectl.physics.dynamics.steering_guide`;
* ``closed-loop`` -- the design's prediction of the discrete loop: loop gain
  ``L = C(z) P(z)``, sensitivity ``S = 1/(1+L)``, complementary sensitivity
  ``T = L/(1+L)`` at ``z = exp(j omega Ts)``, with the compensator the gain schedule
  gives at the measured speed and the plant of :func:`guidectl.design.build_plant`.

All in SI units: ``omega`` in rad/s, ``T1`` in s.
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np
from numpy.typing import ArrayLike, NDArray

from guidectl.design.model import build_plant
from guidectl.design.schedule import GainSchedule
from guidectl.errors import ConfigError
from guidectl.physics import dynamics
from guidectl.rig.profile import RigProfile
from hil.kinds import Experiment

__all__ = [
    "EXPERIMENTS",
    "LoopPrediction",
    "WebParameters",
    "loop_prediction",
    "web_response",
]

EXPERIMENTS: tuple[Experiment, ...] = tuple(Experiment)
"""Every experiment (:class:`hil.kinds.Experiment`)."""


@dataclass(frozen=True)
class WebParameters:
    """The parameters of the web transfer functions of one sweep.

    Attributes
    ----------
    KL : float
        ``K L`` (``K_e L`` with shear) of the entering span.
    T1 : float
        ``L / V``, s.
    L_over_L1 : float
        Steering ratio ``L / L1`` (steering guide only).
    shear : float
        ``nT/AG``.
    """

    KL: float
    T1: float
    L_over_L1: float = 1.0
    shear: float = 0.0

    @classmethod
    def from_profile(cls, profile: RigProfile, speed: float, tension: float) -> WebParameters:
        """The profile's web at a measured speed (m/s) and tension (N)."""
        span = profile.entering_span(speed=speed, tension=tension)
        return cls(
            KL=span.KeL,
            T1=span.T1,
            L_over_L1=profile.L_over_L1,
            shear=span.shear_parameter,
        )


def _tf_response(
    tf: control.TransferFunction, omega: NDArray[np.float64]
) -> NDArray[np.complex128]:
    num = np.asarray(tf.num[0][0], dtype=np.float64)
    den = np.asarray(tf.den[0][0], dtype=np.float64)
    s = np.asarray(1j * omega, dtype=np.complex128)
    return np.asarray(np.polyval(num, s) / np.polyval(den, s), dtype=np.complex128)


def web_response(
    experiment: Experiment | str, omega: ArrayLike, params: WebParameters, order: int = 2
) -> NDArray[np.complex128]:
    """Theoretical ``Y_L/Y_0`` (fixed roller) or ``Y_L/Z`` (steering guide) at ``omega``.

    Parameters
    ----------
    experiment : Experiment
        ``FIXED_ROLLER`` or ``STEERING_GUIDE`` (or their strings): which transfer function.
    omega : array_like
        Angular frequencies, rad/s.
    params : WebParameters
        Web and guide.
    order : {1, 2}
        Chapter III (3.2.3 / 3.3.4) or Chapter IV (4.2.7 / 4.4.4, shear forms 4.3.8 / 4.5.5).

    Returns
    -------
    ndarray of complex
    """
    w = np.atleast_1d(np.asarray(omega, dtype=float))
    if experiment == Experiment.FIXED_ROLLER:
        tf = dynamics.fixed_roller(params.KL, params.T1, shear=params.shear, order=order)
    elif experiment == Experiment.STEERING_GUIDE:
        tf = dynamics.steering_guide(
            params.KL, params.T1, params.L_over_L1, shear=params.shear, order=order
        )
    else:
        raise ConfigError(f"no web theory for experiment {experiment!r}")
    return _tf_response(tf, w)


@dataclass(frozen=True)
class LoopPrediction:
    """The design's discrete-loop prediction at some frequencies.

    Attributes
    ----------
    omega : ndarray
        rad/s.
    L, S, T, C, P : ndarray of complex
        Loop gain, sensitivity, complementary sensitivity, compensator, plant.
    """

    omega: NDArray[np.float64]
    L: NDArray[np.complex128]
    S: NDArray[np.complex128]
    T: NDArray[np.complex128]
    C: NDArray[np.complex128]
    P: NDArray[np.complex128]


def loop_prediction(
    profile: RigProfile,
    schedule: GainSchedule,
    omega: ArrayLike,
    *,
    speed: float,
    tension: float | None = None,
    loop_rate: float | None = None,
    delay_cycles: int = 1,
) -> LoopPrediction:
    """``L, S, T`` of the discrete guide loop as designed.

    Parameters
    ----------
    profile : RigProfile
        The rig.
    schedule : GainSchedule
        The design's gain schedule (the compensator is taken at ``speed``).
    omega : array_like
        rad/s.
    speed : float
        Web speed, m/s.
    tension : float, optional
        Web tension, N.
    loop_rate : float, optional
        Loop rate, Hz (default the profile's).
    delay_cycles : int
        Link delay in loop cycles beyond the zero-order hold (1 for the rig, which
        latches a command at its next cycle, in lockstep as in real time).

    Returns
    -------
    LoopPrediction
    """
    w = np.atleast_1d(np.asarray(omega, dtype=float))
    plant = build_plant(
        profile, speed, loop_rate=loop_rate, delay_cycles=delay_cycles, tension=tension
    )
    comp = schedule.at(plant.speed)
    P = plant.frequency_response(w)
    C = comp.response(w, plant.Ts)
    L = C * P
    return LoopPrediction(omega=w, L=L, S=1.0 / (1.0 + L), T=L / (1.0 + L), C=C, P=P)
