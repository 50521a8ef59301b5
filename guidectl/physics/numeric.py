"""An independent numeric model of the massless web span (thesis Ch. IV, ERRATA check).

The massless theory of Chapter IV says that at every instant the free span is the
static beam of Eq. 2.4.10 (2.1.8 without shear)::

    y'''' - K_e**2 y'' = 0,        K_e**2 = K**2 / (1 + phi),   phi = nT/AG

under its current end conditions, and that the downstream end obeys the steering laws::

    dy_L/dt   = V (theta_r - y'(L)) + dz/dt                          (4.1.2)
    d2y_L/dt2 = V**2 y''(L) + d2z/dt2 - V d(gamma_L)/dt              (4.1.5 / 4.1.6)

This module solves that problem *numerically*; it uses none of the closed-form
functions (``f1``, ``f2``, ``g1``, ``g2``, ``K_c``) of :mod:`guidectl.physics.ends` and
:mod:`guidectl.physics.static`, so that the transfer functions of
:mod:`guidectl.physics.dynamics` can be checked against it.

Beam problem
------------
With ``xi = x/L``, ``Y = y/L`` and ``u = K_e L`` the beam is ``Y'''' = u**2 Y''`` on
``0 <= xi <= 1`` with (shifting ``y`` by ``y_0``, which the equation does not see)::

    Y(0) = 0,                  psi(0) = Y'(0) - gamma(0) = 0   (zero bending slope)
    Y(1) = (y_L - y_0)/L,      Y'(1) = theta_L                 (total slope)

and the thesis' own shear model (the one that reproduces §2.4, see
:mod:`guidectl.physics.static`): the shear angle is
``gamma = -(phi/(1+phi)) y'''/K_e**2 = -(phi/(1+phi)) Y'''/u**2``.

It is discretised by Chebyshev spectral *integration* (not differentiation, which is
badly conditioned for a fourth-order problem): the unknown is the curvature
``p = Y''`` at ``N + 1`` Chebyshev-Lobatto points plus three constants,
``Y'''/u**2 = delta + J p``, ``Y' = b + c xi + u**2 delta xi**2/2 + u**2 J^3 p``, ...
where ``J^m`` is the exact ``m``-fold integral (from 0) of the Chebyshev interpolant.
The ODE collocated at every node, ``p - u**2 J^2 p - c - u**2 delta xi = 0``, and the
three non-trivial boundary conditions give a square, well-conditioned linear system.
No term divides by ``u``, so small ``K_e L`` is as accurate as large. The problem is
linear, so the two unit solutions (pure end translation, pure end rotation) are
solved once at construction; they give the influence coefficients::

    L**2 y''(L) = I11 (y_L - y_0) + I12 L theta_L
    gamma_L     = I21 (y_L - y_0)/L + I22 theta_L

and the web shape ``y(xi) = y_0 + P(xi) (y_L - y_0) + Q(xi) L theta_L``.

Time stepping
-------------
``theta_L = theta_r - (dy_L/dt - dz/dt)/V`` from Eq. 4.1.2, with ``theta_r = z/L1``
(steering guide) or 0 (fixed roller, ``z = 0``). ``d(gamma_L)/dt`` contains
``d(theta_L)/dt = (dz/dt)/L1 - (d2y_L/dt2 - d2z/dt2)/V``, i.e. the unknown
acceleration itself; solving Eq. 4.1.6 for it gives, with ``w1 = 1/T1 = V/L`` and
``r = L/L1``::

    (1 - I22) d2y_L/dt2 = w1**2 I11 (y_L - y_0) + w1**2 I12 r z
                          - w1 I12 (dy_L/dt - dz/dt) - w1 I21 (dy_L/dt - dy_0/dt)
                          - w1 r I22 dz/dt + (1 - I22) d2z/dt2

The state ``(y_L, dy_L/dt)`` is integrated with the classical fixed-step RK4.
The span length ``L`` drops out of the response; it is only needed to express
``theta_L`` and ``y''`` in SI units.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal, NamedTuple

import numpy as np
from numpy.polynomial import chebyshev as cheb
from numpy.typing import ArrayLike, NDArray

from guidectl.errors import PhysicsInputError
from guidectl.physics._hyper import check_finite

__all__ = ["NumericSpan", "SpanInput", "default_nodes", "simulate_frequency_response"]


class SpanInput(NamedTuple):
    """Inputs of a span at one instant (SI units).

    Attributes
    ----------
    y0 : float
        Web position at the upstream roller in m.
    dy0 : float
        Its rate in m/s (needed with shear only).
    z : float
        Lateral position of the downstream (guide) roller in m; 0 for a fixed roller.
    dz : float
        Its rate in m/s.
    ddz : float
        Its acceleration in m/s^2.
    theta_r : float
        Roller angle in rad *in addition to* ``z/L1`` (give ``L_over_L1=0`` to drive the
        angle and the lateral position independently, as a nonlinear mechanism does).
    dtheta_r : float
        Its rate in rad/s (enters only with shear).
    """

    y0: float = 0.0
    dy0: float = 0.0
    z: float = 0.0
    dz: float = 0.0
    ddz: float = 0.0
    theta_r: float = 0.0
    dtheta_r: float = 0.0


_finite = check_finite


def _positive(name: str, value: float) -> float:
    v = _finite(name, value)
    if v <= 0.0:
        raise PhysicsInputError(f"{name} must be > 0 (got {value!r})")
    return v


def _unit_interval(name: str, value: ArrayLike) -> NDArray[np.float64]:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise PhysicsInputError(f"{name} must be a number or an array (got {value!r})") from exc
    if not np.all(np.isfinite(arr)) or np.any(arr < 0.0) or np.any(arr > 1.0):
        raise PhysicsInputError(f"{name} must lie in [0, 1] (got {value!r})")
    return arr


def default_nodes(KL: float) -> int:
    """Number of Chebyshev intervals used when ``nodes`` is not given.

    Parameters
    ----------
    KL : float
        ``K_e L`` of the span.

    Returns
    -------
    int
        ``max(24, ceil(K_e L) + 16)``, capped at 256; this resolves the boundary layer
        of width ``1/(K_e L)``: the influence coefficients are converged to about 1e-12
        (relative) up to ``K_e L = 100`` and 3e-11 up to 500.
    """
    return int(min(256, max(24, math.ceil(float(KL)) + 16)))


class _Discretisation(NamedTuple):
    xi: NDArray[np.float64]
    # Chebyshev coefficients (on x = 2 xi - 1) of the m-fold integrals of the interpolant
    # of nodal values: shape (N + 1 + m, N + 1), applied to nodal values.
    integral_coeffs: dict[int, NDArray[np.float64]]
    # Values at the nodes of the m-fold integrals: (N + 1, N + 1).
    integral_nodes: dict[int, NDArray[np.float64]]


def _discretise(N: int) -> _Discretisation:
    """Chebyshev-Lobatto points on [0, 1] and exact integration operators from xi = 0."""
    j = np.arange(N + 1)
    x = -np.cos(np.pi * j / N)  # ascending, -1 .. 1
    x[0], x[-1] = -1.0, 1.0
    if N % 2 == 0:
        x[N // 2] = 0.0
    vinv = np.linalg.inv(cheb.chebvander(x, N))
    coeffs: dict[int, NDArray[np.float64]] = {}
    nodal: dict[int, NDArray[np.float64]] = {}
    for m in (1, 2, 3, 4):
        # m-fold integral of T_k from x = -1 (xi = 0); each integration in xi = (1 + x)/2
        # is half of one in x, hence scl = 1/2.
        cm = cheb.chebint(np.eye(N + 1), m=m, lbnd=-1.0, scl=0.5)
        coeffs[m] = cm @ vinv
        nodal[m] = cheb.chebvander(x, N + m) @ coeffs[m]
    return _Discretisation(0.5 * (1.0 + x), coeffs, nodal)


class _UnitSolution(NamedTuple):
    p: NDArray[np.float64]  # Y'' at the nodes
    b: float  # Y'(0)
    c: float  # Y''(0)
    delta: float  # Y'''(0) / u**2


class NumericSpan:
    """Massless web span, solved numerically at every instant and stepped with RK4.

    Parameters
    ----------
    KL : float
        ``K L`` without shear, ``K_e L = K L / sqrt(1 + nT/AG)`` with shear; > 0.
    T1 : float
        Span time constant ``L/V`` in s; > 0.
    shear : float, optional
        ``phi = nT/AG`` (>= 0).
    L_over_L1 : float or None, optional
        ``None`` (default): the downstream roller is fixed (``theta_r = 0``, ``z = 0``;
        the input is ``y_0``). Otherwise the downstream roller is a steering guide of
        lateral position ``z`` and angle ``theta_r = z/L1``; ``L_over_L1`` > 1
        oversteers, < 1 understeers, 0 is a pure lateral shift.
    nodes : int or None, optional
        Number ``N`` of Chebyshev intervals of the beam discretisation (>= 8);
        ``None`` chooses :func:`default_nodes`.
    L : float, optional
        Span length in m (keyword only, default 1). The response does not depend on it;
        it only converts ``theta_L`` and ``y''`` to SI units.

    Notes
    -----
    Inputs are supplied with their derivatives (see :class:`SpanInput`): ``y_0``
    with ``dy_0/dt`` (enters only with shear), ``z`` with ``dz/dt`` and ``d2z/dt2``.
    Use :meth:`advance` with a callable excitation (exact values at the RK4 stages),
    :meth:`advance_stages` with explicit stage values, or :meth:`step` with the
    values at the start of the step (and optionally at its end; see :meth:`step`).
    The state starts at rest at zero; see :meth:`reset`.
    """

    def __init__(
        self,
        KL: float,
        T1: float,
        shear: float = 0.0,
        L_over_L1: float | None = None,
        nodes: int | None = None,
        *,
        L: float = 1.0,
    ) -> None:
        self._u = _positive("KL", KL)
        self._T1 = _positive("T1", T1)
        self._phi = _finite("shear", shear)
        if self._phi < 0.0:
            raise PhysicsInputError(f"shear (nT/AG) must be >= 0 (got {shear!r})")
        self._L = _positive("L", L)
        self._r = 0.0 if L_over_L1 is None else _finite("L_over_L1", L_over_L1)
        self._steering = L_over_L1 is not None
        if nodes is None:
            n = default_nodes(self._u)
        else:
            if isinstance(nodes, bool) or not isinstance(nodes, (int, np.integer)):
                raise PhysicsInputError(f"nodes must be an integer (got {nodes!r})")
            n = int(nodes)
            if not 8 <= n <= 1024:
                raise PhysicsInputError(f"nodes must lie in [8, 1024] (got {nodes!r})")
        self._N = n
        self._disc = _discretise(n)
        self._trans, self._rot = self._solve_units()
        infl = self._influence_from_units()
        self._infl = infl
        (i11, i12), (i21, i22) = infl
        m = 1.0 - i22
        if not m > 0.0:
            raise PhysicsInputError(
                f"shear={shear!r}, KL={KL!r}: 1 - gamma_L/theta_L = {m!r} <= 0; "
                "the steering law 4.1.6 has no solution"
            )
        w1 = 1.0 / self._T1
        r = self._r
        # d2y_L/dt2 = a_y y_L + a_v dy_L/dt + forcing(inputs)
        self._a_y = w1 * w1 * i11 / m
        self._a_v = -w1 * (i12 + i21) / m
        self._c_y0 = -w1 * w1 * i11 / m
        self._c_dy0 = w1 * i21 / m
        self._c_z = w1 * w1 * i12 * r / m
        self._c_dz = w1 * (i12 - r * i22) / m
        # An independent roller angle theta_r (beyond z/L1): the same derivation with
        # theta_L = theta_r - (dy_L/dt - dz/dt)/V gives these two terms.
        self._c_th = w1 * w1 * i12 * self._L / m
        self._c_dth = -(self._L * w1) * i22 / m
        self._yL = 0.0
        self._v = 0.0
        self._t = 0.0
        self._inputs = SpanInput()

    # -- the beam ------------------------------------------------------------------------

    def _solve_units(self) -> tuple[_UnitSolution, _UnitSolution]:
        """Solve the discretised beam for unit end translation and unit end rotation."""
        u2 = self._u * self._u
        xi = self._disc.xi
        J = self._disc.integral_nodes
        n = self._N + 1
        ib, ic, idl = n, n + 1, n + 2
        A = np.zeros((n + 3, n + 3))
        rhs = np.zeros((n + 3, 2))
        # ODE at every node: p - u^2 J^2 p - c - u^2 delta xi = 0.
        A[:n, :n] = np.eye(n) - u2 * J[2]
        A[:n, ic] = -1.0
        A[:n, idl] = -u2 * xi
        # Zero bending slope at xi = 0: Y'(0) + (phi/(1+phi)) Y'''(0)/u^2 = b + k delta = 0.
        A[n, ib] = 1.0
        A[n, idl] = self._phi / (1.0 + self._phi)
        # Y(1) = b + c/2 + u^2 delta/6 + u^2 (J^4 p)(1)
        A[n + 1, :n] = u2 * J[4][-1]
        A[n + 1, ib], A[n + 1, ic], A[n + 1, idl] = 1.0, 0.5, u2 / 6.0
        rhs[n + 1, 0] = 1.0
        # Y'(1) = b + c + u^2 delta/2 + u^2 (J^3 p)(1)
        A[n + 2, :n] = u2 * J[3][-1]
        A[n + 2, ib], A[n + 2, ic], A[n + 2, idl] = 1.0, 1.0, u2 / 2.0
        rhs[n + 2, 1] = 1.0
        sol = np.asarray(np.linalg.solve(A, rhs), dtype=np.float64)
        units = tuple(
            _UnitSolution(
                np.array(sol[:n, k], dtype=np.float64),
                float(sol[ib, k]),
                float(sol[ic, k]),
                float(sol[idl, k]),
            )
            for k in (0, 1)
        )
        return units[0], units[1]

    def _influence_from_units(self) -> tuple[tuple[float, float], tuple[float, float]]:
        k = self._phi / (1.0 + self._phi)
        j1_end = self._disc.integral_nodes[1][-1]

        def curv_gamma(s: _UnitSolution) -> tuple[float, float]:
            return float(s.p[-1]), float(-k * (s.delta + j1_end @ s.p))

        (c11, g21), (c12, g22) = curv_gamma(self._trans), curv_gamma(self._rot)
        return (c11, c12), (g21, g22)

    @property
    def influence(self) -> NDArray[np.float64]:
        """Dimensionless influence matrix ``[[I11, I12], [I21, I22]]`` (see module notes).

        ``L^2 y''(L) = I11 (y_L - y_0) + I12 L theta_L`` and
        ``gamma_L = I21 (y_L - y_0)/L + I22 theta_L``; computed from the discretised BVP.
        """
        return np.array(self._infl, dtype=float)

    def curvature_and_shear(self, yL_minus_y0: float, theta_L: float) -> tuple[float, float]:
        """End curvature and end shear angle of the static beam for given end conditions.

        Parameters
        ----------
        yL_minus_y0 : float
            End translation ``y_L - y_0`` in m.
        theta_L : float
            Total end slope ``y'(L)`` in rad.

        Returns
        -------
        (curvature, gamma_L) : tuple of float
            ``y''(L)`` in 1/m and the shear angle ``gamma_L`` in rad. With ``L = 1``
            and unit arguments these are the columns of :attr:`influence`.
        """
        d = _finite("yL_minus_y0", yL_minus_y0)
        th = _finite("theta_L", theta_L)
        (i11, i12), (i21, i22) = self._infl
        L = self._L
        return (i11 * d + i12 * L * th) / (L * L), i21 * d / L + i22 * th

    def shape_coefficients(
        self, x_over_L: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Interpolation functions of the web shape: ``y = y_0 + P (y_L - y_0) + Q L theta_L``.

        Parameters
        ----------
        x_over_L : array_like
            Points ``x/L`` in [0, 1].

        Returns
        -------
        (P, Q) : tuple of ndarray
            Dimensionless, shaped like ``x_over_L``; ``P(0) = Q(0) = 0``, ``P(1) = 1``,
            ``Q(1) = 0``. (Without shear ``P = f5`` and ``Q = -f4`` of Eq. 4.6.4.)
        """
        xi = _unit_interval("x_over_L", x_over_L)
        x = 2.0 * xi - 1.0
        u2 = self._u * self._u
        c4 = self._disc.integral_coeffs[4]

        def shape(s: _UnitSolution) -> NDArray[np.float64]:
            j4p = cheb.chebval(x, c4 @ s.p)
            return s.b * xi + 0.5 * s.c * xi**2 + u2 * s.delta * xi**3 / 6.0 + u2 * j4p

        return np.asarray(shape(self._trans)), np.asarray(shape(self._rot))

    # -- state and parameters ------------------------------------------------------------

    @property
    def KL(self) -> float:
        """``K L`` (``K_e L`` with shear)."""
        return self._u

    @property
    def T1(self) -> float:
        """Span time constant ``L/V`` in s."""
        return self._T1

    @property
    def shear(self) -> float:
        """``nT/AG``."""
        return self._phi

    @property
    def L(self) -> float:
        """Span length in m (only scales ``theta_L`` and curvatures)."""
        return self._L

    @property
    def L_over_L1(self) -> float | None:
        """``L/L1`` of the steering guide, or ``None`` for a fixed roller."""
        return self._r if self._steering else None

    @property
    def steering(self) -> bool:
        """True for a steering guide, False for a fixed downstream roller."""
        return self._steering

    @property
    def nodes(self) -> int:
        """Number of Chebyshev intervals of the beam discretisation."""
        return self._N

    @property
    def time(self) -> float:
        """Simulated time in s."""
        return self._t

    @property
    def yL(self) -> float:
        """Web position at the downstream roller in m."""
        return self._yL

    @property
    def yL_dot(self) -> float:
        """Lateral velocity of the web at the downstream roller in m/s."""
        return self._v

    @property
    def inputs(self) -> SpanInput:
        """The inputs at :attr:`time` (the last ones applied, at the end of the step)."""
        return self._inputs

    @property
    def theta_L(self) -> float:
        """Total web slope at the downstream roller ``y'(L)`` in rad (Eq. 4.1.2)."""
        inp = self._inputs
        return (self._r * inp.z - (self._v - inp.dz) * self._T1) / self._L + inp.theta_r

    def poles(self) -> NDArray[np.complex128]:
        """Eigenvalues of the linear state equation in 1/s (from the numeric coefficients).

        Returns
        -------
        ndarray of complex
            The two roots of ``s^2 - a_v s - a_y = 0``, where the state equation is
            ``d2y_L/dt2 = a_y y_L + a_v dy_L/dt + forcing(inputs)`` (module notes).
        """
        return np.roots([1.0, -self._a_v, -self._a_y]).astype(complex)

    def reset(
        self,
        yL: float = 0.0,
        yL_dot: float = 0.0,
        time: float = 0.0,
        inputs: SpanInput | None = None,
    ) -> None:
        """Set the state.

        Parameters
        ----------
        yL : float, optional
            Web position at the downstream roller in m.
        yL_dot : float, optional
            Its rate in m/s.
        time : float, optional
            Simulation time in s.
        inputs : SpanInput, optional
            Inputs at that time (default all zero).
        """
        self._yL = _finite("yL", yL)
        self._v = _finite("yL_dot", yL_dot)
        self._t = _finite("time", time)
        self._inputs = SpanInput() if inputs is None else self._check_inputs(inputs)

    # -- dynamics ------------------------------------------------------------------------

    def _check_inputs(self, inp: SpanInput) -> SpanInput:
        inp = SpanInput(*(float(v) for v in inp))
        if not math.isfinite(sum(inp)):
            raise PhysicsInputError(f"inputs must be finite (got {inp!r})")
        if not self._steering and any(
            v != 0.0 for v in (inp.z, inp.dz, inp.ddz, inp.theta_r, inp.dtheta_r)
        ):
            raise PhysicsInputError(
                f"z, dz, ddz, theta_r, dtheta_r must be 0 for a fixed downstream roller "
                f"(got {inp!r}); give L_over_L1 for a steering guide"
            )
        return inp

    def forcing(
        self,
        y0: ArrayLike = 0.0,
        dy0: ArrayLike = 0.0,
        z: ArrayLike = 0.0,
        dz: ArrayLike = 0.0,
        ddz: ArrayLike = 0.0,
    ) -> NDArray[np.float64] | float:
        """Input part of the end acceleration ``d2y_L/dt2`` in m/s^2 (vectorised).

        Parameters
        ----------
        y0, dy0, z, dz, ddz : array_like
            As in :class:`SpanInput`.

        Returns
        -------
        float or ndarray
            ``c_y0 y0 + c_dy0 dy0 + c_z z + c_dz dz + ddz``.
        """
        out = (
            self._c_y0 * np.asarray(y0, dtype=float)
            + self._c_dy0 * np.asarray(dy0, dtype=float)
            + self._c_z * np.asarray(z, dtype=float)
            + self._c_dz * np.asarray(dz, dtype=float)
            + np.asarray(ddz, dtype=float)
        )
        return float(out) if out.ndim == 0 else out

    def _forcing_of(self, inp: SpanInput) -> float:
        y0, dy0, z, dz, ddz, th, dth = inp
        return (
            self._c_y0 * y0
            + self._c_dy0 * dy0
            + self._c_z * z
            + self._c_dz * dz
            + ddz
            + self._c_th * th
            + self._c_dth * dth
        )

    def acceleration(self, yL: float, yL_dot: float, inputs: SpanInput) -> float:
        """End acceleration ``d2y_L/dt2`` in m/s^2 from Eqs. 4.1.2 and 4.1.6 solved jointly.

        Parameters
        ----------
        yL, yL_dot : float
            End position (m) and velocity (m/s).
        inputs : SpanInput
            Inputs at the same instant.

        Returns
        -------
        float
            The acceleration.
        """
        return self._a_y * yL + self._a_v * yL_dot + self._forcing_of(inputs)

    def _rk4(self, h: float, f0: float, fm: float, f1: float) -> None:
        """One RK4 step of ``y'' = a_y y + a_v y' + f(t)`` with stage forcings."""
        ay, av = self._a_y, self._a_v
        y, v = self._yL, self._v
        k1y, k1v = v, ay * y + av * v + f0
        y2, v2 = y + 0.5 * h * k1y, v + 0.5 * h * k1v
        k2y, k2v = v2, ay * y2 + av * v2 + fm
        y3, v3 = y + 0.5 * h * k2y, v + 0.5 * h * k2v
        k3y, k3v = v3, ay * y3 + av * v3 + fm
        y4, v4 = y + h * k3y, v + h * k3v
        k4y, k4v = v4, ay * y4 + av * v4 + f1
        self._yL = y + h * (k1y + 2.0 * (k2y + k3y) + k4y) / 6.0
        self._v = v + h * (k1v + 2.0 * (k2v + k3v) + k4v) / 6.0
        self._t += h

    def advance_stages(self, dt: float, start: SpanInput, mid: SpanInput, end: SpanInput) -> None:
        """Advance one RK4 step with the inputs at ``t``, ``t + dt/2`` and ``t + dt``.

        Parameters
        ----------
        dt : float
            Step in s; > 0.
        start, mid, end : SpanInput
            Inputs at the three RK4 stage times.
        """
        h = _positive("dt", dt)
        s, m, e = (self._check_inputs(i) for i in (start, mid, end))
        f = self._forcing_of
        self._rk4(h, f(s), f(m), f(e))
        self._inputs = e

    def advance(self, dt: float, excitation: Callable[[float], SpanInput]) -> None:
        """Advance one RK4 step, evaluating ``excitation(t)`` at the stage times.

        Parameters
        ----------
        dt : float
            Step in s; > 0.
        excitation : callable
            ``excitation(t) -> SpanInput`` at absolute time ``t`` in s.
        """
        h = _positive("dt", dt)
        t = self._t
        self.advance_stages(h, excitation(t), excitation(t + 0.5 * h), excitation(t + h))

    def step(
        self,
        dt: float,
        y0: float = 0.0,
        z: float = 0.0,
        dy0: float = 0.0,
        dz: float = 0.0,
        ddz: float = 0.0,
        theta_r: float = 0.0,
        dtheta_r: float = 0.0,
        *,
        end: SpanInput | None = None,
    ) -> float:
        """Advance one RK4 step from the inputs (and their derivatives) at the step start.

        Pass the true derivatives (analytic for a sine, or the actuator model's state);
        never estimate them by differencing. Inside the step the inputs are taken as:

        * ``end`` not given: their Taylor polynomials, ``y0(t+s) = y0 + dy0 s`` and
          ``z(t+s) = z + dz s + ddz s^2/2``. This is exact for an actuator with constant
          acceleration over the step, but only first-order accurate for a smooth input
          whose ``dy0`` (with shear) or ``ddz`` varies within the step.
        * ``end`` given (the inputs at ``t + dt``): cubic Hermite interpolation of
          ``(y0, dy0)``, ``(z, dz)`` and ``(dz, ddz)`` between the two ends, which keeps
          the step third-order accurate or better for any smooth input.

        Parameters
        ----------
        dt : float
            Step in s; > 0.
        y0 : float
            Web position at the upstream roller in m.
        z : float
            Guide roller position in m (0 for a fixed roller).
        dy0, dz, ddz : float
            ``dy0/dt`` (m/s), ``dz/dt`` (m/s), ``d2z/dt2`` (m/s^2).
        theta_r, dtheta_r : float
            Extra roller angle (rad) and its rate (rad/s), see :class:`SpanInput`.
        end : SpanInput, optional
            The inputs at the end of the step.

        Returns
        -------
        float
            ``y_L`` in m at the end of the step.
        """
        h = _positive("dt", dt)
        a = SpanInput(
            float(y0), float(dy0), float(z), float(dz), float(ddz), float(theta_r), float(dtheta_r)
        )
        if end is None:
            mid, b = _taylor(a, 0.5 * h), _taylor(a, h)
        else:
            b = SpanInput(*end)
            mid = _hermite_mid(a, b, h)
        self.advance_stages(h, a, mid, b)
        return self._yL

    def position(self, x_over_L: ArrayLike) -> NDArray[np.float64] | float:
        """Web position ``y`` in m at points ``x/L`` of the span, for the current state.

        For a span between two fixed rollers (``L_over_L1=None``) driven by ``y_0`` this
        is the response at a sensing head between the rollers (thesis §4.6).

        Parameters
        ----------
        x_over_L : array_like
            Points in [0, 1].

        Returns
        -------
        float or ndarray
            ``y_0 + P (y_L - y_0) + Q L theta_L``.
        """
        P, Q = self.shape_coefficients(x_over_L)
        y0 = self._inputs.y0
        out = y0 + P * (self._yL - y0) + Q * self._L * self.theta_L
        return float(out) if np.ndim(out) == 0 else out


def simulate_frequency_response(
    model_factory: Callable[[], NumericSpan],
    wT1_values: ArrayLike,
    *,
    drive: Literal["auto", "z", "y0"] = "auto",
    x_over_L: float | None = None,
    steps_per_cycle: int = 256,
    measure_cycles: int = 2,
    settle_tolerance: float = 1e-9,
    max_stiffness: float = 0.1,
) -> NDArray[np.complex128]:
    """Frequency response of a :class:`NumericSpan` by time simulation and a single-bin DFT.

    For each ``w T1`` a fresh model is driven from rest by a unit sine, integrated until
    the transient has decayed to ``settle_tolerance`` (from the model's own slowest pole,
    rounded up to whole cycles), and the output is then correlated with
    ``exp(-j w t)`` over ``measure_cycles`` whole cycles.

    Parameters
    ----------
    model_factory : callable
        ``model_factory() -> NumericSpan``; called once per frequency.
    wT1_values : array_like
        Dimensionless frequencies ``w T1`` (> 0), ``T1`` being the model's.
    drive : {"auto", "z", "y0"}, optional
        The input: ``z`` (guide roller) or ``y0`` (upstream web). ``"auto"`` drives ``z``
        for a steering guide and ``y0`` for a fixed roller.
    x_over_L : float, optional
        Output point; ``None`` (default) is ``y_L``. Otherwise :meth:`NumericSpan.position`.
    steps_per_cycle : int, optional
        RK4 steps per period (>= 16); raised if needed so that ``|pole| dt <= max_stiffness``.
    measure_cycles : int, optional
        Whole cycles in the DFT window (>= 1).
    settle_tolerance : float, optional
        Residual transient, relative, at the start of the window; in (0, 1).
    max_stiffness : float, optional
        Largest ``|pole| dt`` allowed (> 0).

    Returns
    -------
    ndarray of complex
        ``Y(jw)/U(jw)``, shaped like ``wT1_values``.
    """
    w_arr = np.asarray(wT1_values, dtype=float)
    if w_arr.size == 0 or not np.all(np.isfinite(w_arr)) or np.any(w_arr <= 0.0):
        raise PhysicsInputError(f"wT1_values must be finite and > 0 (got {wT1_values!r})")
    if drive not in ("auto", "z", "y0"):
        raise PhysicsInputError(f"drive must be 'auto', 'z' or 'y0' (got {drive!r})")
    if int(steps_per_cycle) < 16:
        raise PhysicsInputError(f"steps_per_cycle must be >= 16 (got {steps_per_cycle!r})")
    if int(measure_cycles) < 1:
        raise PhysicsInputError(f"measure_cycles must be >= 1 (got {measure_cycles!r})")
    tol = _finite("settle_tolerance", settle_tolerance)
    if not 0.0 < tol < 1.0:
        raise PhysicsInputError(f"settle_tolerance must lie in (0, 1) (got {settle_tolerance!r})")
    stiff = _positive("max_stiffness", max_stiffness)
    xi = None if x_over_L is None else float(_unit_interval("x_over_L", x_over_L))

    out = np.empty(w_arr.shape, dtype=complex)
    for idx, wT1 in np.ndenumerate(w_arr):
        model = model_factory()
        if not isinstance(model, NumericSpan):
            raise PhysicsInputError(f"model_factory must return a NumericSpan (got {model!r})")
        use_z = model.steering if drive == "auto" else drive == "z"
        if use_z and not model.steering:
            raise PhysicsInputError("drive='z' needs a steering guide (L_over_L1 given)")
        out[idx] = _one_frequency(
            model, float(wT1), use_z, xi, int(steps_per_cycle), int(measure_cycles), tol, stiff
        )
    return out


def _one_frequency(
    model: NumericSpan,
    wT1: float,
    use_z: bool,
    xi: float | None,
    steps_per_cycle: int,
    measure_cycles: int,
    tol: float,
    stiff: float,
) -> complex:
    w = wT1 / model.T1
    period = 2.0 * math.pi / w
    poles = model.poles()
    lam_max = float(np.max(np.abs(poles)))
    sigma = float(np.min(-poles.real))
    if not sigma > 0.0:
        raise PhysicsInputError(f"the span model is not asymptotically stable (poles {poles})")
    n = max(steps_per_cycle, math.ceil(period * lam_max / stiff))
    dt = period / n
    settle_cycles = math.ceil(math.log(1.0 / tol) / sigma / period)
    n_settle = settle_cycles * n
    n_total = n_settle + measure_cycles * n
    # Inputs on the half-step grid (RK4 stages), t = k dt/2.
    th = w * (0.5 * dt) * np.arange(2 * n_total + 1)
    s, c = np.sin(th), np.cos(th)
    zero = np.zeros_like(th)
    # (y0, dy0, z, dz, ddz) for a unit sine in z or in y0.
    grid = (zero, zero, s, w * c, -w * w * s) if use_z else (s, w * c, zero, zero, zero)
    forcing = np.asarray(model.forcing(*grid), dtype=float).tolist()
    model.reset()
    rk4 = model._rk4
    for k in range(n_settle):
        rk4(dt, forcing[2 * k], forcing[2 * k + 1], forcing[2 * k + 2])
    ys = np.empty(measure_cycles * n)
    vs = np.empty(measure_cycles * n)
    for i, k in enumerate(range(n_settle, n_total)):
        rk4(dt, forcing[2 * k], forcing[2 * k + 1], forcing[2 * k + 2])
        ys[i], vs[i] = model.yL, model.yL_dot
    last = 2 * n_total
    model._inputs = SpanInput(*(float(g[last]) for g in grid))
    k_idx = 2 * np.arange(n_settle + 1, n_total + 1)
    if xi is None:
        y = ys
    else:
        y0, _dy0, z, dz, _ddz = (g[k_idx] for g in grid)
        P, Q = model.shape_coefficients(xi)
        r = model.L_over_L1 or 0.0
        L_theta = r * z - (vs - dz) * model.T1
        y = y0 + float(P) * (ys - y0) + float(Q) * L_theta
    phase = th[k_idx]
    Y = 2.0 / y.size * np.sum(y * np.exp(-1j * phase))
    # The input is sin(w t) = Re(-j exp(j w t)).
    return complex(Y / (-1j))


def _taylor(a: SpanInput, s: float) -> SpanInput:
    """The inputs ``s`` seconds after ``a`` by their Taylor polynomials (constant ``dy0``,
    ``ddz`` and ``dtheta_r``: exact for an actuator with constant acceleration)."""
    return SpanInput(
        a.y0 + a.dy0 * s,
        a.dy0,
        a.z + (a.dz + 0.5 * a.ddz * s) * s,
        a.dz + a.ddz * s,
        a.ddz,
        a.theta_r + a.dtheta_r * s,
        a.dtheta_r,
    )


def _hermite_mid(a: SpanInput, b: SpanInput, h: float) -> SpanInput:
    """The inputs half-way between the ends ``a`` and ``b`` of a step ``h`` long, by cubic
    Hermite interpolation of ``(y0, dy0)``, ``(z, dz)``, ``(dz, ddz)`` and
    ``(theta_r, dtheta_r)``."""
    return SpanInput(
        0.5 * (a.y0 + b.y0) + 0.125 * h * (a.dy0 - b.dy0),
        1.5 * (b.y0 - a.y0) / h - 0.25 * (a.dy0 + b.dy0),
        0.5 * (a.z + b.z) + 0.125 * h * (a.dz - b.dz),
        0.5 * (a.dz + b.dz) + 0.125 * h * (a.ddz - b.ddz),
        1.5 * (b.dz - a.dz) / h - 0.25 * (a.ddz + b.ddz),
        0.5 * (a.theta_r + b.theta_r) + 0.125 * h * (a.dtheta_r - b.dtheta_r),
        1.5 * (b.theta_r - a.theta_r) / h - 0.25 * (a.dtheta_r + b.dtheta_r),
    )
