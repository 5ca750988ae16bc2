"""The nonlinear Rolling Spider model (docs/model.md §3), its hover equilibria and Jacobians
(docs/model.md §4), and the physics of one step in its array and scalar forms: the vector
field, RK4 and the floor, each written once per form (the scalar form is what the offline
simulator and the software plant run and what numba compiles; the array form serves the
vectorised batch and is the scalar form's oracle in the tests).

Everything here is a plain function of ``(x, u, airframe)``: no state, no IO. Arrays follow
:mod:`spider_hil.conventions` (state order ``[x, y, z, φ, θ, ψ, ẋ, ẏ, ż, p, q, r]``, input
``u = ω²`` per rotor in rad²/s²). Batched calls take any leading shape ``(..., 12)``.
"""

from __future__ import annotations

import math

import numpy as np

from .airframe import ROLLING_SPIDER, Airframe
from .conventions import N_INPUTS, N_STATES, State

__all__ = [
    "dynamics",
    "dynamics_scalar",
    "rk4_scalar",
    "hover_equilibrium",
    "jacobians",
    "rk4_step",
    "RowsRK4",
    "plant_step",
    "PlantConstants",
    "plant_constants",
    "forcing_rows",
    "dynamics_rows",
    "ground_contact",
    "ground_contact_rows",
    "ground_contact_scalar",
]


def dynamics(x: np.ndarray, u: np.ndarray, af: Airframe = ROLLING_SPIDER,
             force_ned_n: np.ndarray | None = None) -> np.ndarray:
    """State derivative ``ẋ = f(x, u)`` of docs/model.md §3.

    Parameters
    ----------
    x : ndarray, shape (..., 12)
        State(s), docs/model.md §1 order (m, rad, m/s, rad/s).
    u : ndarray, shape (..., 4)
        Rotor speeds squared ω² (rad²/s²); broadcast against ``x``'s leading shape.
    af : Airframe
        Airframe parameters.
    force_ned_n : ndarray, shape (..., 3), optional
        External force on the body in NED (N), e.g. a wind disturbance.

    Returns
    -------
    ndarray, shape (..., 12)
        ``ẋ``.

    Notes
    -----
    A wrapper of :func:`dynamics_rows` (the one implementation of the vector field for
    arrays), which works on component-first arrays.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    c = plant_constants(af)
    xr = np.moveaxis(np.broadcast_to(x, shape + (N_STATES,)), -1, 0)
    ur = np.moveaxis(np.broadcast_to(u, shape + (N_INPUTS,)), -1, 0)
    out = np.empty((N_STATES,) + shape)
    dynamics_rows(xr, forcing_rows(ur, c), c, out)
    if force_ned_n is not None:
        out[6:9] += np.moveaxis(np.asarray(force_ned_n, dtype=float), -1, 0) / c.m
    return np.moveaxis(out, 0, -1)


class PlantConstants:
    """Airframe numbers unpacked for the fast paths: plain floats, or arrays of shape (N,)
    when built from per-vehicle airframes (any object with :class:`Airframe`'s field names
    holding arrays).

    Attributes
    ----------
    ka_m : float
        ``ka / m`` (N per rad²/s² per kg).
    kad_ixx, kad_iyy : float
        ``ka d / Ixx``, ``ka d / Iyy`` (angular acceleration per rad²/s²).
    km_izz : float
        ``km / Izz``.
    g : float
        Gravity (m/s²).
    a_p, a_q, a_r : float
        Gyroscopic coefficients ``(Iyy − Izz)/Ixx``, ``(Izz − Ixx)/Iyy``, ``(Ixx − Iyy)/Izz``.
    m : float
        Mass (kg).
    kad_pq : ndarray, shape (2,) or (2, N)
        ``[kad_ixx, kad_iyy]`` stacked.
    a_pqr : ndarray, shape (3,) or (3, N)
        ``[a_p, a_q, a_r]`` stacked.
    """

    __slots__ = ("ka_m", "kad_ixx", "kad_iyy", "km_izz", "g", "a_p", "a_q", "a_r", "m",
                 "kad_pq", "a_pqr")

    def __init__(self, af: Airframe = ROLLING_SPIDER):
        ixx, iyy, izz = af.ixx_kgm2, af.iyy_kgm2, af.izz_kgm2
        self.ka_m = af.ka / af.mass_kg
        self.kad_ixx = af.ka * af.arm_m / ixx
        self.kad_iyy = af.ka * af.arm_m / iyy
        self.km_izz = af.km / izz
        self.g = af.g_mps2
        self.a_p = (iyy - izz) / ixx
        self.a_q = (izz - ixx) / iyy
        self.a_r = (ixx - iyy) / izz
        self.m = af.mass_kg
        # stacked forms for the row kernels: shape (2,) / (3,) for floats, (2, N) / (3, N)
        # for per-vehicle arrays
        self.kad_pq = np.array([self.kad_ixx, self.kad_iyy], dtype=float)
        self.a_pqr = np.array([self.a_p, self.a_q, self.a_r], dtype=float)

    def tiled(self, n: int) -> PlantConstants:
        """A copy whose stacked constants are full ``(k, n)`` rows (no broadcasting in the
        row kernels: numpy buffers a broadcast operand, a copy per call)."""
        c = PlantConstants.__new__(PlantConstants)
        for name in self.__slots__:
            setattr(c, name, getattr(self, name))
        for name in ("kad_pq", "a_pqr"):
            v = getattr(self, name)
            setattr(c, name, np.ascontiguousarray(np.broadcast_to(
                v if v.ndim == 2 else v[:, None], (len(v), n))))
        return c


_CONSTANTS: dict[Airframe, PlantConstants] = {}


def plant_constants(af) -> PlantConstants:
    """:class:`PlantConstants` of an airframe, cached for (hashable) :class:`Airframe` s."""
    if not isinstance(af, Airframe):
        return PlantConstants(af)
    c = _CONSTANTS.get(af)
    if c is None:
        if len(_CONSTANTS) > 256:
            _CONSTANTS.clear()
        c = _CONSTANTS[af] = PlantConstants(af)
    return c


def forcing_rows(u: np.ndarray, c: PlantConstants, out: np.ndarray | None = None
                 ) -> np.ndarray:
    """Specific thrust and angular accelerations produced by the rotors.

    Parameters
    ----------
    u : ndarray, shape (4, ...)
        ω² per rotor (rad²/s²), component first.
    c : PlantConstants
    out : ndarray, shape (4, ...), optional
        Written in place when given.

    Returns
    -------
    ndarray, shape (4, ...)
        ``[T/m (m/s²), τx/Ixx, τy/Iyy, τz/Izz (rad/s²)]``: the input's whole effect on
        :func:`dynamics_rows` (constant over a zero-order-hold step, so computed once).
    """
    if out is None:
        out = np.empty((4,) + np.broadcast_shapes(u.shape[1:], np.shape(c.ka_m)))
    # few whole-row operations (this runs once per step for every vehicle at once):
    # pair sums [u1 + u3, u2 + u4] and differences [u4 − u2, u1 − u3] on strided row views
    pair = np.add(u[0:2], u[2:4])
    np.add(pair[0], pair[1], out=out[0, ...])
    out[0, ...] *= c.ka_m
    np.subtract(u[3::-3], u[1:3], out=out[1:3, ...])
    out[1:3, ...] *= _stacked(c.kad_pq, out.ndim)
    np.subtract(pair[0], pair[1], out=out[3, ...])
    out[3, ...] *= c.km_izz
    return out


def dynamics_rows(x: np.ndarray, f: np.ndarray, c: PlantConstants,
                  out: np.ndarray, trig: np.ndarray | None = None,
                  work: np.ndarray | None = None) -> np.ndarray:
    """docs/model.md §3's vector field on component-first arrays (the batched simulator's layout).

    Parameters
    ----------
    x : ndarray, shape (12, ...)
        State, component first (``x[3]`` holds every vehicle's roll), docs/model.md §1 order.
    f : ndarray, shape (4, ...)
        :func:`forcing_rows` of the input.
    c : PlantConstants
        Floats, or arrays broadcasting against ``x[0]``.
    out : ndarray, shape (12, ...)
        Written with ``ẋ``; must not alias ``x``.
    trig : ndarray, shape (6, ...), optional
        Work buffer, left holding ``[sin φ, sin θ, sin ψ, cos φ, cos θ, cos ψ]``.
    work : ndarray, shape (6, ...), optional
        Scratch rows (allocated when omitted).

    Returns
    -------
    ndarray
        ``out``.
    """
    shape = x.shape[1:]
    if trig is None:
        trig = np.empty((6,) + shape)
    if work is None:
        work = np.empty((6,) + shape)
    # Whole-row (and two-row, on strided views of trig) operations: the batched simulator
    # is bound by the count of numpy calls, ~23 here.
    np.sin(x[3:6], out=trig[0:3])
    np.cos(x[3:6], out=trig[3:6])
    sf, st, _, cf, ct, _ = trig
    pair, pair2, cfst, tm = work[0:2], work[2:4], work[4, ...], work[5, ...]
    np.copyto(out[0:3], x[6:9])
    qr = x[10:12]
    np.multiply(trig[0::3], qr, out=pair)  # [sφ q, cφ r]
    np.multiply(trig[3::-3], qr, out=pair2)  # [cφ q, sφ r]
    np.add(pair[0], pair[1], out=out[5, ...])
    out[5, ...] /= ct  # ψ̇ = (sφ q + cφ r) / cθ
    np.subtract(pair2[0], pair2[1], out=out[4, ...])  # θ̇ = cφ q − sφ r
    np.multiply(st, out[5], out=out[3, ...])
    out[3, ...] += x[9]  # φ̇ = p + tθ (sφ q + cφ r)
    np.multiply(cf, st, out=cfst)
    np.multiply(cfst, trig[5::-3], out=out[6:8])  # [cφ sθ cψ, cφ sθ sψ]
    np.multiply(sf, trig[2::3], out=pair)  # [sφ sψ, sφ cψ]
    out[6, ...] += pair[0]
    out[7, ...] -= pair[1]
    np.multiply(cf, ct, out=out[8, ...])
    np.negative(f[0], out=tm)
    out[6:9] *= tm
    out[8, ...] += c.g
    np.multiply(x[10:8:-1], x[11], out=out[9:11])  # [q r, p r]
    np.multiply(x[9], x[10], out=out[11, ...])  # p q
    out[9:12] *= _stacked(c.a_pqr, out.ndim)
    out[9:12] += f[1:4]
    return out


def _stacked(a: np.ndarray, ndim: int) -> np.ndarray:
    """Stacked constants ``(k,)`` or ``(k, N)`` shaped to broadcast over ``(k, ...)`` rows:
    singleton axes go after the stacking axis, so a per-vehicle ``(k, N)`` lines up with
    the *last* axis, as the ``(N,)`` constants do."""
    if a.ndim == ndim:
        return a
    return a.reshape(a.shape[:1] + (1,) * (ndim - a.ndim) + a.shape[1:])


def dynamics_scalar(x, u, c: PlantConstants, fx: float = 0.0, fy: float = 0.0,
                    fz: float = 0.0) -> tuple:
    """:func:`dynamics` for one vehicle on plain floats (the single-vehicle hot path).

    Parameters
    ----------
    x : sequence of 12 float
        State, docs/model.md §1 order.
    u : sequence of 4 float
        ω² per rotor (rad²/s²).
    c : PlantConstants
        Unpacked airframe.
    fx, fy, fz : float
        External force in NED (N).

    Returns
    -------
    tuple of 12 float
        ``ẋ``.

    Notes
    -----
    Written in the subset of Python that numba compiles (a tuple out, only ``math``):
    :mod:`spider_hil.kernels` compiles this very function for its vehicle loop, so the
    single-vehicle simulator, the software plant and the compiled batch share one source.
    ``c`` may be any object with the :class:`PlantConstants` float fields (the kernel
    passes a named tuple).
    """
    _, _, _, phi, th, psi, vx, vy, vz, p, q, r = x
    u1, u2, u3, u4 = u
    sf, cf = math.sin(phi), math.cos(phi)
    st, ct = math.sin(th), math.cos(th)
    sp, cp = math.sin(psi), math.cos(psi)
    tt = st / ct
    tm = c.ka_m * (u1 + u2 + u3 + u4)
    inv_m = 1.0 / c.m
    return (
        vx,
        vy,
        vz,
        p + sf * tt * q + cf * tt * r,
        cf * q - sf * r,
        (sf * q + cf * r) / ct,
        -tm * (cf * st * cp + sf * sp) + fx * inv_m,
        -tm * (cf * st * sp - sf * cp) + fy * inv_m,
        c.g - tm * cf * ct + fz * inv_m,
        c.kad_ixx * (u4 - u2) + c.a_p * q * r,
        c.kad_iyy * (u1 - u3) + c.a_q * p * r,
        c.km_izz * (u1 - u2 + u3 - u4) + c.a_r * p * q,
    )


def rk4_scalar(x, u, c: PlantConstants, h: float, substeps: int, fx: float = 0.0,
               fy: float = 0.0, fz: float = 0.0) -> tuple:
    """``substeps`` classical RK4 steps of :func:`dynamics_scalar` on plain floats, the
    input held (unrolled: the one-vehicle hot path).

    The one scalar RK4: the single-vehicle simulator and the software plant
    (:class:`sim_backend.physics.ScalarPhysics`) run it interpreted, and
    :mod:`spider_hil.kernels` compiles this very function (its call of
    :func:`dynamics_scalar` bound to the compiled vector field) for the numba engines.
    Written in the subset of Python numba compiles: tuples, ``math``, no closures. The
    array RK4 (:func:`rk4_step`) is written apart and is its oracle in the tests.

    Parameters
    ----------
    x : sequence of 12 float
        State (docs/model.md §1 order).
    u : sequence of 4 float
        ω² applied (rad²/s²).
    c : PlantConstants
        Or any object with its float fields.
    h : float
        RK4 step (s).
    substeps : int
    fx, fy, fz : float
        External force (N, NED).

    Returns
    -------
    tuple of 12 float
    """
    # dynamics_scalar is called by its global name: kernels rebinds it to the compiled
    # vector field, which numba then inlines (a local alias would be called, not inlined)
    hh, h6 = 0.5 * h, h / 6.0
    for _ in range(substeps):
        # classical RK4, unrolled on local floats (no per-stage list building)
        x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11 = x
        a0, a1, a2, a3, a4, a5, a6, a7, a8, a9, a10, a11 = dynamics_scalar(x, u, c, fx, fy, fz)
        b0, b1, b2, b3, b4, b5, b6, b7, b8, b9, b10, b11 = dynamics_scalar(
            (x0 + hh * a0, x1 + hh * a1, x2 + hh * a2, x3 + hh * a3, x4 + hh * a4, x5 + hh * a5,
             x6 + hh * a6, x7 + hh * a7, x8 + hh * a8,
             x9 + hh * a9, x10 + hh * a10, x11 + hh * a11),
            u, c, fx, fy, fz)
        c0, c1, c2, c3, c4, c5, c6, c7, c8, c9, c10, c11 = dynamics_scalar(
            (x0 + hh * b0, x1 + hh * b1, x2 + hh * b2, x3 + hh * b3, x4 + hh * b4, x5 + hh * b5,
             x6 + hh * b6, x7 + hh * b7, x8 + hh * b8,
             x9 + hh * b9, x10 + hh * b10, x11 + hh * b11),
            u, c, fx, fy, fz)
        d0, d1, d2, d3, d4, d5, d6, d7, d8, d9, d10, d11 = dynamics_scalar(
            (x0 + h * c0, x1 + h * c1, x2 + h * c2, x3 + h * c3, x4 + h * c4, x5 + h * c5,
             x6 + h * c6, x7 + h * c7, x8 + h * c8,
             x9 + h * c9, x10 + h * c10, x11 + h * c11),
            u, c, fx, fy, fz)
        x = (
            x0 + h6 * (a0 + 2.0 * (b0 + c0) + d0),
            x1 + h6 * (a1 + 2.0 * (b1 + c1) + d1),
            x2 + h6 * (a2 + 2.0 * (b2 + c2) + d2),
            x3 + h6 * (a3 + 2.0 * (b3 + c3) + d3),
            x4 + h6 * (a4 + 2.0 * (b4 + c4) + d4),
            x5 + h6 * (a5 + 2.0 * (b5 + c5) + d5),
            x6 + h6 * (a6 + 2.0 * (b6 + c6) + d6),
            x7 + h6 * (a7 + 2.0 * (b7 + c7) + d7),
            x8 + h6 * (a8 + 2.0 * (b8 + c8) + d8),
            x9 + h6 * (a9 + 2.0 * (b9 + c9) + d9),
            x10 + h6 * (a10 + 2.0 * (b10 + c10) + d10),
            x11 + h6 * (a11 + 2.0 * (b11 + c11) + d11),
        )
    return x


def hover_equilibrium(yaw_rad: float = 0.0, position_ned_m=(0.0, 0.0, 0.0),
                      af: Airframe = ROLLING_SPIDER) -> tuple[np.ndarray, np.ndarray]:
    """Hover equilibrium ``(x_eq, u_eq)`` at a yaw and position (docs/model.md §4).

    Parameters
    ----------
    yaw_rad : float
        ψ of the equilibrium (rad).
    position_ned_m : sequence of 3 float
        ``(x, y, z)`` in NED (m); altitude 2 m is ``z = -2``.
    af : Airframe
        Airframe.

    Returns
    -------
    x_eq : ndarray, shape (12,)
    u_eq : ndarray, shape (4,)
        Every rotor at ``m g / (4 ka)`` rad²/s².
    """
    x_eq = np.zeros(N_STATES)
    x_eq[0:3] = np.asarray(position_ned_m, dtype=float)
    x_eq[State.YAW] = float(yaw_rad)
    u_eq = np.full(N_INPUTS, af.hover_omega_sq)
    return x_eq, u_eq


def jacobians(yaw_rad: float = 0.0, af: Airframe = ROLLING_SPIDER
              ) -> tuple[np.ndarray, np.ndarray]:
    """Analytic Jacobians ``A = ∂f/∂x`` and ``B = ∂f/∂u`` at hover with yaw ψ (docs/model.md §4).

    A depends on ψ only (the ẍ, ÿ rows); B not at all. Checked against central finite
    differences in the tests (the thesis's eq. (70)/(71) are wrong; see docs/model.md §3).

    Parameters
    ----------
    yaw_rad : float
        ψ (rad).
    af : Airframe
        Airframe.

    Returns
    -------
    A : ndarray, shape (12, 12)
    B : ndarray, shape (12, 4)
        Units: per rad²/s² of input.
    """
    g = af.g_mps2
    sp, cp = math.sin(yaw_rad), math.cos(yaw_rad)
    a = np.zeros((N_STATES, N_STATES))
    a[State.X, State.VX] = a[State.Y, State.VY] = a[State.Z, State.VZ] = 1.0
    a[State.ROLL, State.P] = a[State.PITCH, State.Q] = a[State.YAW, State.R] = 1.0
    a[State.VX, State.ROLL] = -g * sp
    a[State.VX, State.PITCH] = -g * cp
    a[State.VY, State.ROLL] = g * cp
    a[State.VY, State.PITCH] = -g * sp
    b = np.zeros((N_STATES, N_INPUTS))
    ka_m = af.ka / af.mass_kg
    b[State.VZ, :] = -ka_m
    lp = af.ka * af.arm_m / af.ixx_kgm2
    lq = af.ka * af.arm_m / af.iyy_kgm2
    lr = af.km / af.izz_kgm2
    b[State.P, 1], b[State.P, 3] = -lp, lp
    b[State.Q, 0], b[State.Q, 2] = lq, -lq
    b[State.R, :] = (lr, -lr, lr, -lr)
    return a, b


class RowsRK4:
    """Classical RK4 on component-first arrays ``(12, ...)`` with its work buffers kept:
    the one array RK4 (:func:`rk4_step` for any shape, the batched simulator's numpy
    engine for ``(12, N)``).

    Each step does the IEEE operations of :func:`rk4_scalar` (stage ``x + (h/2) k``, sum
    ``x + (h/6)(k1 + 2 (k2 + k3) + k4)``) on whole rows, over the array vector field
    :func:`dynamics_rows`: the two RK4s are written apart and are each other's oracle in
    the tests, as are the two vector fields.

    Parameters
    ----------
    shape : tuple of int
        Trailing shape of the rows (``(N,)`` for N vehicles, ``()`` for one).
    c : PlantConstants
        Floats, or arrays broadcasting against ``shape``.
    acc_ned : ndarray, shape (3, ...), optional
        Constant external acceleration ``F / m`` (m/s², NED), added to ẍ, ÿ, z̈.

    Attributes
    ----------
    cos_tilt : ndarray, shape ``shape``
        ``cos φ cos θ`` of the state at the start of the last :meth:`step` (the first
        stage's trigonometry, free).
    """

    def __init__(self, shape: tuple, c: PlantConstants, acc_ned: np.ndarray | None = None):
        self.c = c
        self.acc_ned = acc_ned
        self.k1, self.k2, self.k3, self.k4 = (np.empty((N_STATES,) + shape) for _ in range(4))
        self.tmp = np.zeros((N_STATES,) + shape)  # stage state; rows 0..2 stay unused
        self.frc = np.empty((4,) + shape)
        self.trig = np.empty((6,) + shape)
        self.work = np.empty((6,) + shape)
        self.cos_tilt = np.empty(shape)

    def _f(self, x: np.ndarray, out: np.ndarray) -> np.ndarray:
        dynamics_rows(x, self.frc, self.c, out, self.trig, self.work)
        if self.acc_ned is not None:
            out[6:9] += self.acc_ned
        return out

    def step(self, x: np.ndarray, u: np.ndarray, h: float, substeps: int = 1) -> np.ndarray:
        """``substeps`` RK4 steps of length ``h`` (s), the input ``u`` held.

        Parameters
        ----------
        x : ndarray, shape (12, ...)
            State rows (docs/model.md §1 order); not modified.
        u : ndarray, shape (4, ...)
            ω² per rotor (rad²/s²).
        h : float
            Step (s).
        substeps : int

        Returns
        -------
        ndarray, shape (12, ...)
            A new array.
        """
        forcing_rows(u, self.c, out=self.frc)
        k1, k2, k3, k4, tmp = self.k1, self.k2, self.k3, self.k4, self.tmp
        for sub in range(substeps):
            self._f(x, k1)
            if sub == 0:
                np.multiply(self.trig[3], self.trig[4], out=self.cos_tilt)
            # stage states: rows 3..11 only (the vector field never reads the position)
            np.multiply(k1[3:], 0.5 * h, out=tmp[3:])
            tmp[3:] += x[3:]
            self._f(tmp, k2)
            np.multiply(k2[3:], 0.5 * h, out=tmp[3:])
            tmp[3:] += x[3:]
            self._f(tmp, k3)
            np.multiply(k3[3:], h, out=tmp[3:])
            tmp[3:] += x[3:]
            self._f(tmp, k4)
            k2 += k3
            k2 *= 2.0
            k2 += k1
            k2 += k4
            k2 *= h / 6.0
            x = x + k2
        return x


def rk4_step(x: np.ndarray, u: np.ndarray, dt_s: float, af: Airframe = ROLLING_SPIDER,
             substeps: int = 1, force_ned_n: np.ndarray | None = None) -> np.ndarray:
    """Integrate ``ẋ = f(x, u)`` over ``dt_s`` with ``substeps`` classical RK4 steps.

    Parameters
    ----------
    x : ndarray, shape (..., 12)
    u : ndarray, shape (..., 4)
        Held constant over the interval (zero-order hold).
    dt_s : float
        Interval (s).
    af : Airframe
    substeps : int
        RK4 steps per interval (≥ 1).
    force_ned_n : ndarray, shape (..., 3), optional
        Constant external force over the interval (N, NED).

    Returns
    -------
    ndarray, shape (..., 12)
        State at the end of the interval (no ground contact; see :func:`plant_step`).

    Notes
    -----
    A wrapper of :class:`RowsRK4` (the one array RK4), as :func:`dynamics` is of
    :func:`dynamics_rows`.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    shape = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    if force_ned_n is not None:
        force_ned_n = np.asarray(force_ned_n, dtype=float)
        shape = np.broadcast_shapes(shape, force_ned_n.shape[:-1])
    c = plant_constants(af)
    xr = np.moveaxis(np.broadcast_to(x, shape + (N_STATES,)), -1, 0)
    ur = np.moveaxis(np.broadcast_to(u, shape + (N_INPUTS,)), -1, 0)
    acc = None
    if force_ned_n is not None:
        acc = np.moveaxis(np.broadcast_to(force_ned_n, shape + (3,)), -1, 0) / c.m
    out = RowsRK4(shape, c, acc).step(xr, ur, dt_s / substeps, substeps)
    return np.moveaxis(out, 0, -1)


def plant_step(x: np.ndarray, u_cmd: np.ndarray, dt_s: float, af: Airframe = ROLLING_SPIDER,
               substeps: int = 1, force_ned_n: np.ndarray | None = None,
               omega_radps: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One plant step as people fly it: rotor limits, optional motor lag, ground contact.

    The rotor command is clipped to ``0 ≤ ω ≤ ω_max``. With ``af.motor_tau_s > 0`` the actual
    rotor speeds follow the command through a first-order lag (exact exponential update over
    ``dt_s``). The ground is the plane ``z = 0`` (NED): a vehicle resting on it whose thrust
    does not exceed its weight stays put (level, at rest, yaw kept), and no step ends below it.

    Parameters
    ----------
    x : ndarray, shape (..., 12)
        State.
    u_cmd : ndarray, shape (..., 4)
        Commanded ω² (rad²/s²), clipped here.
    dt_s : float
        Step (s).
    af : Airframe
    substeps : int
        RK4 sub-steps.
    force_ned_n : ndarray, shape (..., 3), optional
        External force (N, NED) over the step.
    omega_radps : ndarray, shape (..., 4), optional
        Actual rotor speeds before the step (motor-lag state); defaults to the command.

    Returns
    -------
    x_next : ndarray, shape (..., 12)
    omega_next_radps : ndarray, shape (..., 4)
        Actual rotor speeds over the step (the motor-lag state to pass back in).
    """
    u_cmd = np.clip(np.asarray(u_cmd, dtype=float), 0.0, af.omega_sq_max)
    w_cmd = np.sqrt(u_cmd)
    if af.motor_tau_s > 0.0 and omega_radps is not None:
        alpha = 1.0 - math.exp(-dt_s / af.motor_tau_s)
        w = np.asarray(omega_radps, dtype=float)
        w_next = w + alpha * (w_cmd - w)
        u = (0.5 * (w + w_next)) ** 2
    else:
        w_next = w_cmd
        u = u_cmd
    x = np.asarray(x, dtype=float)
    x_next = rk4_step(x, u, dt_s, af, substeps, force_ned_n)
    x_next = ground_contact(x, x_next, u, af, force_ned_n)
    return x_next, w_next


def ground_contact(x_prev: np.ndarray, x_next: np.ndarray, u: np.ndarray,
                   af: Airframe = ROLLING_SPIDER,
                   force_ned_n: np.ndarray | None = None) -> np.ndarray:
    """Apply the floor ``z ≤ 0`` to a step from ``x_prev`` to ``x_next``.

    A vehicle that was on the floor and whose net vertical force points down stays landed
    (position kept, level, at rest, yaw kept); a vehicle that would end below the floor is
    put on it, landed.

    Parameters
    ----------
    x_prev, x_next : ndarray, shape (..., 12)
    u : ndarray, shape (..., 4)
        ω² applied over the step.
    af : Airframe
    force_ned_n : ndarray, shape (..., 3), optional

    Returns
    -------
    ndarray, shape (..., 12)
        ``x_next`` itself when no vehicle touches the floor, else a new array.
    """
    fz = None if force_ned_n is None else np.asarray(force_ned_n, dtype=float)[..., 2]
    out = ground_contact_rows(np.moveaxis(np.asarray(x_prev), -1, 0),
                              np.moveaxis(np.asarray(x_next), -1, 0),
                              np.moveaxis(np.asarray(u, dtype=float), -1, 0), af, fz)
    return x_next if out is None else np.moveaxis(out, 0, -1)


def ground_contact_rows(x_prev: np.ndarray, x_next: np.ndarray, u: np.ndarray, af,
                        force_down_n=None) -> np.ndarray | None:
    """:func:`ground_contact` on component-first arrays.

    Parameters
    ----------
    x_prev, x_next : ndarray, shape (12, ...)
    u : ndarray, shape (4, ...)
        ω² applied over the step (rad²/s²).
    af : Airframe
        Or an object with its fields as arrays broadcasting against ``x[0]``.
    force_down_n : float or ndarray, optional
        External force's NED z component (N).

    Returns
    -------
    ndarray, shape (12, ...) or None
        The corrected state, or None when no vehicle touches the floor (``x_next`` stands).
    """
    weight = af.mass_kg * af.g_mps2
    if force_down_n is not None:
        weight = weight + force_down_n
    below = x_next[State.Z] > 0.0
    on_floor = x_prev[State.Z] >= -1e-9
    if not (np.any(below) or np.any(on_floor)):
        return None
    thrust = af.ka * (((u[0] + u[1]) + u[2]) + u[3])
    stays = on_floor & (thrust <= weight)
    landed = stays | below
    if not np.any(landed):
        return None
    pinned = np.where(stays, x_prev, x_next)
    _pin(pinned)
    return np.where(landed, pinned, x_next)


def ground_contact_scalar(x_prev, x_next, u, ka: float, mass_kg: float, g_mps2: float,
                          fz: float = 0.0) -> tuple:
    """:func:`ground_contact` for one vehicle on plain floats (the scalar hot paths).

    The one scalar form of the floor rule: the single-vehicle simulator and the software
    plant run it interpreted, :mod:`spider_hil.kernels` compiles it (numba subset). A vehicle
    that was on the floor (``z ≥ −1e-9``) and whose thrust does not exceed its weight stays
    landed; one that would end below the floor (``z > 0``) is put on it; landed means
    ``z = 0``, level, at rest, x, y and yaw kept.

    Parameters
    ----------
    x_prev, x_next : sequence of 12 float
        State before and after the step (docs/model.md §1 order).
    u : sequence of 4 float
        ω² applied over the step (rad²/s²).
    ka : float
        Thrust coefficient (N per rad²/s²).
    mass_kg, g_mps2 : float
        Mass (kg) and gravity (m/s²): the weight ``m g``.
    fz : float
        External force's NED z component (N), added to the weight.

    Returns
    -------
    tuple of 12 float or sequence
        The landed state, or ``x_next`` itself when the floor is not touched.
    """
    thrust = ka * (((u[0] + u[1]) + u[2]) + u[3])
    stays = x_prev[2] >= -1e-9 and thrust <= mass_kg * g_mps2 + fz
    if stays or x_next[2] > 0.0:
        src = x_prev if stays else x_next
        return (src[0], src[1], 0.0, 0.0, 0.0, src[5], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    return x_next


def _pin(x: np.ndarray) -> None:
    """Put state(s) (component first) on the floor at rest, level, keeping x, y and yaw."""
    x[State.Z] = 0.0
    x[State.ROLL] = 0.0
    x[State.PITCH] = 0.0
    x[6:12] = 0.0
