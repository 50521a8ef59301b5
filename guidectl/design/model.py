"""The guide loop's plant, linearised from a rig profile.

The signal chain is the virtual rig's (:mod:`firmware_sim.plant`), linearised::

    u (stroke command, m)
      -> servo positioner: 1 / (tau s + 1), tau = 1 / (2 pi f_corner)
         [+ a stroke-rate limit servo.max_rate: a nonlinearity, reported, not modelled]
      -> double-slider stroke d (m), linearised at the operating stroke d0:
         theta = (dtheta/dd) delta_d,  z = (dz/dd) delta_d          (App. A, DoubleSlider.pose)
      -> web at the guide roller (dynamics.web_at_roller, K_eL, T1 = L/V, shear):
         y_L = z + W_e0 (y_0 - z) + W_Ltheta (L theta)
      -> exiting span to the sensing head at x2 (dynamics.between_rollers(KL2, T2, x2/L2)):
         y_2 = W_2 y_L
      -> transport delay of the link: exactly z^-k in the discrete model (k loop cycles).

The disturbance path (guide held still) is ``y_2 / y_0 = W_2 W_e0``.

Everything is built as python-control objects. The continuous transfer functions are
exact polynomial products of the blocks; the discrete models are zero-order-hold
samplings of a block-wise state-space realisation (never of a high-order polynomial,
whose roots crowd ``z = 1`` at a 1 kHz loop rate), with the delay appended as ``k``
shift-register states (``k`` poles exactly at the origin, no Padé approximant).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import control
import numpy as np
from numpy.typing import NDArray

from guidectl.errors import ConfigError, StrokeRangeError
from guidectl.physics import dynamics
from guidectl.rig.profile import RigProfile

__all__ = ["LoopPlant", "build_plant", "check_speed", "ss_response"]

_SPEED_TOL = 1e-9


def check_speed(profile: RigProfile, speed: float | None) -> float:
    """Validate a web speed against a profile (``None`` gives the profile's speed).

    Parameters
    ----------
    profile : RigProfile
        The rig.
    speed : float or None
        Web speed in m/s.

    Returns
    -------
    float
        The speed in m/s.

    Raises
    ------
    ConfigError
        ``speed: ...`` if the speed is not a finite number in ``(0, machine.max_speed]``
        (widened by the profile's speed tolerance: a measured speed may lie that far above).
    """
    if speed is None:
        return float(profile.machine_speed)
    try:
        v = float(speed)
    except (TypeError, ValueError):
        raise ConfigError(f"speed: expected a number of m/s (got {speed!r})") from None
    # a measured speed (a sweep's, a fit's) may lie above the setting by the machine's
    # speed tolerance: the drive holds its set speed only that well
    vmax = profile.machine_max_speed * (1.0 + profile.tolerance("speed"))
    if not math.isfinite(v) or v <= 0.0:
        raise ConfigError(f"speed: must be finite and > 0 m/s (got {speed!r})")
    if v > vmax * (1.0 + _SPEED_TOL):
        raise ConfigError(
            f"speed: {v:.6g} m/s exceeds machine.max_speed (with its tolerance) {vmax:.6g} m/s"
            f" of {profile.rig_name}"
        )
    return min(v, vmax)


def ss_response(sys: control.StateSpace, omega: NDArray[np.float64]) -> Any:
    """Frequency response of a SISO discrete state-space system at ``exp(j omega dt)``.

    Vectorised (one batched solve); the same numbers as ``sys(z)``.
    """
    A = np.asarray(sys.A, dtype=float)
    B = np.asarray(sys.B, dtype=float)
    C = np.asarray(sys.C, dtype=float)
    D = np.asarray(sys.D, dtype=float)
    z = np.exp(1j * np.atleast_1d(np.asarray(omega, dtype=float)) * sys.dt)
    n = A.shape[0]
    if n == 0:
        return np.full(z.shape, complex(D[0, 0]))
    M = z[:, None, None] * np.eye(n)[None, :, :] - A[None, :, :]
    rhs = np.broadcast_to(B[None, :, :1], (z.size, n, 1)).astype(complex)
    x = np.linalg.solve(M, rhs)
    return (C[:1, :] @ x)[:, 0, 0] + D[0, 0]


def _check_loop(loop_rate: float, delay_cycles: int) -> tuple[float, int]:
    try:
        rate = float(loop_rate)
    except (TypeError, ValueError):
        raise ConfigError(f"loop_rate: expected a number of Hz (got {loop_rate!r})") from None
    if not math.isfinite(rate) or rate <= 0.0:
        raise ConfigError(f"loop_rate: must be finite and > 0 Hz (got {loop_rate!r})")
    if isinstance(delay_cycles, bool) or int(delay_cycles) != delay_cycles or delay_cycles < 0:
        raise ConfigError(f"delay_cycles: must be an integer >= 0 (got {delay_cycles!r})")
    return rate, int(delay_cycles)


def _pad(p: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    return np.concatenate([np.zeros(n - p.size), p])


def _common_den_ss(
    nums: list[NDArray[np.float64]], den: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Observable canonical form of ``y = sum_i n_i(s) u_i / d(s)``, all ``n_i`` strictly proper.

    Returns ``(A, B, C)`` (``D = 0``).
    """
    den = np.asarray(den, dtype=float)
    a = den / den[0]
    n = a.size - 1
    A = np.zeros((n, n))
    A[:, 0] = -a[1:]
    A[: n - 1, 1:] = np.eye(n - 1)
    B = np.zeros((n, len(nums)))
    for j, num in enumerate(nums):
        b = _pad(np.asarray(num, dtype=float) / den[0], n + 1)
        if abs(b[0]) > 0.0:
            raise ValueError("numerator must be strictly proper")
        B[:, j] = b[1:]
    C = np.zeros((1, n))
    C[0, 0] = 1.0
    return A, B, C


def _siso_ss(
    num: NDArray[np.float64], den: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], float]:
    """Observable canonical form of a proper SISO transfer function ``(A, B, C, D)``."""
    den = np.asarray(den, dtype=float)
    num = _pad(np.asarray(num, dtype=float), den.size)
    d = num[0] / den[0]
    A, B, C = _common_den_ss([num - d * den], den)
    return A, B, C, float(d)


@dataclass(frozen=True)
class LoopPlant:
    """The linearised guide loop plant of one rig at one web speed.

    Attributes
    ----------
    profile_name : str
        ``rig.name`` of the profile.
    speed : float
        Web speed ``V``, m/s.
    stroke : float
        Operating slider stroke ``d0``, m.
    theta0, z0 : float
        Roller angle (rad) and lateral shift (m) at the operating stroke.
    dtheta_dd, dz_dd : float
        Kinematic slopes at ``d0`` (rad/m, dimensionless).
    T1, T2 : float
        Entering / exiting span time constants ``L/V``, s.
    KL, KeL, shear : float
        Entering-span ``K L``, ``K_e L`` and ``nT/AG``.
    KL2 : float
        Exiting-span ``K_e L2``.
    L_over_L1 : float
        ``L (dtheta/dd) / (dz/dd)``, the linearised steering ratio (``L/L1`` at mid-stroke).
    Kc : float
        Static curvature factor (``f2/f1``); ``Kc L/L1`` is the static steering factor.
    x2_over_L2 : float
        Sensing-head position in the exiting span.
    servo_tau : float
        Servo time constant ``1/(2 pi f_corner)``, s.
    servo_max_rate : float
        Stroke-rate limit, m/s (not in the linear model).
    max_stroke : float
        Slider travel either side of centre, m.
    loop_rate : float
        Controller loop rate, Hz.
    delay_cycles : int
        Transport delay of the link in loop cycles (``z^-k``).
    order : int
        1 (Ch. III) or 2 (Ch. IV) web model.
    continuous : control.TransferFunction
        ``Y2 / U`` without the delay.
    disturbance : control.TransferFunction
        ``Y2 / Y0`` with the guide held still.
    """

    profile_name: str
    speed: float
    stroke: float
    theta0: float
    z0: float
    dtheta_dd: float
    dz_dd: float
    T1: float
    T2: float
    KL: float
    KeL: float
    shear: float
    KL2: float
    L_over_L1: float
    Kc: float
    x2_over_L2: float
    servo_tau: float
    servo_max_rate: float
    max_stroke: float
    loop_rate: float
    delay_cycles: int
    order: int
    continuous: control.TransferFunction = field(repr=False)
    disturbance: control.TransferFunction = field(repr=False)
    _ss: control.StateSpace = field(repr=False)
    _cache: dict[float, control.StateSpace] = field(
        default_factory=dict, repr=False, compare=False, hash=False
    )

    # -- derived -------------------------------------------------------------------------
    @property
    def Ts(self) -> float:
        """Loop sample time ``1/loop_rate``, s."""
        return 1.0 / self.loop_rate

    @property
    def dc_gain(self) -> float:
        """Static gain ``y2/u``: ``Kc (L/L1) dz/dd``, the static steering factor per stroke."""
        return float(np.real(self.continuous.dcgain()))

    @property
    def servo_corner(self) -> float:
        """Servo corner frequency ``1/tau``, rad/s."""
        return 1.0 / self.servo_tau

    @property
    def linear_step_limit(self) -> float:
        """Largest command step (m) the servo follows without hitting its rate limit.

        A first-order servo starts a step ``a`` at the rate ``a/tau``; the rate limit
        ``r_max`` is therefore reached for steps above ``r_max tau``.
        """
        return self.servo_max_rate * self.servo_tau

    @property
    def state_space(self) -> control.StateSpace:
        """Continuous block-wise realisation, inputs ``[u, y0]``, outputs ``[y2, yL, d, d_rate]``.

        ``d`` is the stroke (deviation from the operating point) and ``d_rate`` the stroke
        rate the servo demands, ``(u - d)/tau``, to compare with its rate limit.
        """
        return self._ss

    def discrete(self, Ts: float | None = None) -> control.StateSpace:
        """Discrete loop plant ``Y2 / U`` at ``Ts``: ZOH sampling times the exact ``z^-k``.

        Parameters
        ----------
        Ts : float, optional
            Sample time, s (default ``1/loop_rate``).

        Returns
        -------
        control.StateSpace
            SISO, ``dt = Ts``; the last ``k`` states are the delay line (poles at 0).
        """
        return self.discrete_mimo(Ts)[0, 0]

    def discrete_mimo(self, Ts: float | None = None) -> control.StateSpace:
        """Discrete plant with the delay on the command input.

        Parameters
        ----------
        Ts : float, optional
            Sample time, s (default ``1/loop_rate``).

        Returns
        -------
        control.StateSpace
            Inputs ``[u, y0]``, outputs ``[y2, yL, d, d_rate]``; ``u`` passes through
            ``k`` unit delays before the zero-order hold.
        """
        Ts = self.Ts if Ts is None else float(Ts)
        cached = self._cache.get(Ts)
        if cached is not None:
            return cached
        sysd = control.sample_system(self._ss, Ts, method="zoh")
        k = self.delay_cycles
        if k == 0:
            self._cache[Ts] = sysd
            return sysd
        A, B, C, D = (np.asarray(m, dtype=float) for m in (sysd.A, sysd.B, sysd.C, sysd.D))
        n = A.shape[0]
        # q[n+1] = shift(q[n]) with q_1 <- u; the plant sees q_k.
        Aq = np.zeros((k, k))
        Aq[1:, :-1] = np.eye(k - 1)
        Ab = np.block([[A, B[:, :1] @ np.eye(1, k, k - 1)], [np.zeros((k, n)), Aq]])
        Bb = np.zeros((n + k, 2))
        Bb[:n, 1] = B[:, 1]
        Bb[n, 0] = 1.0
        Cb = np.hstack([C, D[:, :1] @ np.eye(1, k, k - 1)])
        Db = np.zeros_like(D)
        Db[:, 1] = D[:, 1]
        sysk = control.ss(
            Ab,
            Bb,
            Cb,
            Db,
            Ts,
            inputs=["u", "y0"],
            outputs=["y2", "yL", "d", "d_rate"],
            name="plant",
        )
        self._cache[Ts] = sysk
        return sysk

    def disturbance_discrete(self, Ts: float | None = None) -> control.StateSpace:
        """Discrete disturbance path ``Y2 / Y0`` (guide held still), ZOH.

        Parameters
        ----------
        Ts : float, optional
            Sample time, s (default ``1/loop_rate``).

        Returns
        -------
        control.StateSpace
        """
        return self.discrete_mimo(Ts)[0, 1]

    def frequency_response(self, omega: NDArray[np.float64], Ts: float | None = None) -> Any:
        """Discrete loop plant (with delay) at ``exp(j omega Ts)``, complex array.

        The same numbers as ``self.discrete(Ts)(z)``, by one batched solve.
        """
        return ss_response(self.discrete(Ts), omega)

    def summary(self) -> dict[str, Any]:
        """A flat, JSON-able description of the operating point."""
        return {
            "profile": self.profile_name,
            "speed_m_per_s": self.speed,
            "stroke_m": self.stroke,
            "T1_s": self.T1,
            "T2_s": self.T2,
            "KL": self.KL,
            "KeL": self.KeL,
            "shear": self.shear,
            "KL2": self.KL2,
            "L_over_L1": self.L_over_L1,
            "Kc": self.Kc,
            "static_steering_factor": self.Kc * self.L_over_L1,
            "dc_gain": self.dc_gain,
            "x2_over_L2": self.x2_over_L2,
            "servo_corner_hz": 1.0 / (2.0 * math.pi * self.servo_tau),
            "servo_max_rate_m_per_s": self.servo_max_rate,
            "servo_linear_step_limit_m": self.linear_step_limit,
            "loop_rate_hz": self.loop_rate,
            "delay_cycles": self.delay_cycles,
            "web_model_order": self.order,
        }


def _web_polynomials(ent: Any, ext: Any, xi: float, order: int) -> tuple[NDArray[np.float64], ...]:
    """``(n_e0, n_th, den_w, num2, den2)``: the web at the roller (thesis' ``W_e0``,
    ``W_Ltheta`` over ``den_w``) and the exiting span to the head (``num2/den2``)."""
    war = dynamics.web_at_roller(ent.KeL, ent.T1, ent.shear_parameter, order=order)
    w2 = dynamics.between_rollers(ext.KeL, ext.T1, xi, order=order)
    den_w = np.asarray(war.den[0][0], dtype=float)
    n_e0 = _pad(np.asarray(war.num[0][0], dtype=float), den_w.size)
    n_th = _pad(np.asarray(war.num[0][1], dtype=float), den_w.size)
    num2, den2 = (np.asarray(x[0][0], dtype=float) for x in (w2.num, w2.den))
    return n_e0, n_th, den_w, num2, den2


def _pose(
    profile: RigProfile, stroke: float, order: int
) -> tuple[float, tuple[float, float, float, float]]:
    """The operating stroke (validated, as the web model's order) and the guide's pose
    and slopes there."""
    if order not in (1, 2):
        raise ConfigError(f"order: must be 1 or 2 (got {order!r})")
    guide = profile.guide()
    try:
        d0 = float(stroke)
        guide.roller_angle(d0)
    except (TypeError, ValueError, StrokeRangeError) as exc:
        raise ConfigError(f"stroke: {exc}") from None
    theta0, z0, dth, dzd = guide.pose(d0)
    return d0, (float(theta0), float(z0), float(dth), float(dzd))


def _block_state_space(
    n_e0: NDArray[np.float64],
    n_th: NDArray[np.float64],
    den_w: NDArray[np.float64],
    num2: NDArray[np.float64],
    den2: NDArray[np.float64],
    tau: float,
    dzd: float,
    l_dth: float,
) -> control.StateSpace:
    """Block-wise realisation ``x = [d, x_web, x_exit]`` of the loop plant.

    Inputs ``[u, y0]``, outputs ``[y2, yL, d, d_rate]``: the servo ``1/(tau s + 1)``,
    the web at the roller (inputs ``e0 = y0 - dz d`` and ``L theta = L dth d``, common
    denominator ``den_w``), the exiting span ``num2/den2`` driven by ``y_L``.
    """
    Aw, Bw, Cw = _common_den_ss([n_e0, n_th], den_w)
    Ae, Be, Ce, De = _siso_ss(num2, den2)
    nw, ne = Aw.shape[0], Ae.shape[0]
    n = 1 + nw + ne
    A = np.zeros((n, n))
    B = np.zeros((n, 2))
    iw = slice(1, 1 + nw)
    ie = slice(1 + nw, n)
    A[0, 0] = -1.0 / tau
    B[0, 0] = 1.0 / tau
    # web inputs: e0 = y0 - dz d, Ltheta = L dth d
    A[iw, 0] = -dzd * Bw[:, 0] + l_dth * Bw[:, 1]
    A[iw, iw] = Aw
    B[iw, 1] = Bw[:, 0]
    # y_L = dz d + Cw x_w
    c_yl = np.zeros(n)
    c_yl[0] = dzd
    c_yl[iw] = Cw[0]
    A[ie, :] += np.outer(Be[:, 0], c_yl)
    A[ie, ie] += Ae
    c_y2 = De * c_yl
    c_y2[ie] += Ce[0]
    c_d = np.zeros(n)
    c_d[0] = 1.0
    c_rate = np.zeros(n)
    c_rate[0] = -1.0 / tau
    C = np.vstack([c_y2, c_yl, c_d, c_rate])
    D = np.zeros((4, 2))
    D[3, 0] = 1.0 / tau
    return control.ss(
        A, B, C, D, inputs=["u", "y0"], outputs=["y2", "yL", "d", "d_rate"], name="plant"
    )


def build_plant(
    profile: RigProfile,
    speed: float | None = None,
    *,
    stroke: float = 0.0,
    loop_rate: float | None = None,
    delay_cycles: int = 1,
    order: int = 2,
    tension: float | None = None,
) -> LoopPlant:
    """Linearise the guide loop of a rig at one web speed.

    Parameters
    ----------
    profile : RigProfile
        The rig (:func:`guidectl.rig.load_profile`).
    speed, stroke, tension : float, optional
        Web speed, m/s, in ``(0, machine.max_speed]`` (default ``machine.speed``);
        operating slider stroke, m (default mid-stroke); web tension, N (default
        ``machine.tension``).
    loop_rate, delay_cycles : float, int, optional
        Controller rate, Hz (default ``loop.rate``); transport delay of the link in
        loop cycles (default 1).
    order : {1, 2}
        Web model: Ch. III or Ch. IV (default, the virtual rig's ``"second"``).

    Returns
    -------
    LoopPlant

    Raises
    ------
    ConfigError
        Naming ``speed``, ``stroke``, ``loop_rate``, ``delay_cycles`` or ``order``.
    """
    V = check_speed(profile, speed)
    rate, k = _check_loop(profile.loop_rate if loop_rate is None else loop_rate, delay_cycles)
    d0, (theta0, z0, dth, dzd) = _pose(profile, stroke, order)
    ent = profile.entering_span(speed=V, tension=tension)
    ext = profile.exiting_span(speed=V, tension=tension)
    L = ent.length
    xi = profile.exit_sensor_fraction
    tau = 1.0 / (2.0 * math.pi * profile.servo_corner_frequency)
    n_e0, n_th, den_w, num2, den2 = _web_polynomials(ent, ext, xi, order)
    # y_L / d = dz (1 - W_e0) + L dth W_Ltheta   (common denominator den_w)
    num_yl = dzd * (den_w - n_e0) + L * dth * n_th
    num_p, den_p = np.polymul(num_yl, num2), np.polymul(np.polymul([tau, 1.0], den_w), den2)
    p_cont = control.tf(num_p, den_p, inputs=["u"], outputs=["y2"], name="plant")
    disturbance = control.tf(
        np.polymul(n_e0, num2), np.polymul(den_w, den2), inputs=["y0"], outputs=["y2"]
    )
    ss = _block_state_space(n_e0, n_th, den_w, num2, den2, tau, dzd, L * dth)
    ef_kc = (float(n_th[-1]) / float(den_w[-1])) if order == 2 else 1.0
    return LoopPlant(
        profile_name=profile.rig_name,
        speed=V,
        stroke=d0,
        theta0=float(theta0),
        z0=float(z0),
        dtheta_dd=float(dth),
        dz_dd=float(dzd),
        T1=ent.T1,
        T2=ext.T1,
        KL=ent.KL,
        KeL=ent.KeL,
        shear=ent.shear_parameter,
        KL2=ext.KeL,
        L_over_L1=L * dth / dzd,
        Kc=ef_kc,
        x2_over_L2=xi,
        servo_tau=tau,
        servo_max_rate=profile.servo_max_rate,
        max_stroke=profile.guide_max_stroke,
        loop_rate=rate,
        delay_cycles=k,
        order=order,
        continuous=p_cont,
        disturbance=disturbance,
        _ss=ss,
    )
