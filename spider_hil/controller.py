"""The gain-scheduled digital tracking controller (docs/design.md §1, §3): the 200 Hz hot
path.

Control law, every T (thesis sign convention)::

    s      = wrap_2π(ψ_measured)  or  wrap_2π(ψ_ref)        (scheduling variable)
    K(s)   = (1 − c) K(ψ_i) + c K(ψ_{i+1}),  i = ⌊s/Δ⌋, c = s/Δ − i, ψ_N ≡ ψ_0   ("grid")
           = K(0) · T(s)⁻¹                                                     ("equivariant")
    u[k]   = ū − K1(s) (x[k] − x̄) + K2(s) xa[k],     then   0 ≤ u ≤ ω_max²
    xa[k+1]= xa[k] + T e[k],  e = (r_x − x, r_y − y, r_z − z, wrap_π(r_ψ − ψ))

The yaw entry of ``x − x̄`` and of ``e`` is the shortest angle, so the integrator sees a
continuous yaw error across ±π and after any number of turns. Anti-windup is conditional
integration: while any rotor command is clipped (``saturated``) or ``freeze_integrator`` is
set (the supervisor sets it on the ground), ``xa`` holds.

Two reference forms choose x̄ and ū:

``thesis``
    x̄ as designed: the schedule's equilibrium position (interpolated over the grid) and the
    yaw of the schedule point, i.e. ``s`` itself; ū = hover. Position references are followed
    by the integrators alone (slow, lags on moving references).
``feedforward``
    x̄ from the reference: position ``r_pos``, velocity ``r_vel``, yaw ``r_ψ``, yaw rate
    ``r_ψ̇`` (as body rate r), plus **attitude and thrust feedforward from the reference
    acceleration** (our addition): roll/pitch and collective thrust that produce the
    specific force ``(ẍ, ÿ, z̈ − g)`` at the reference yaw exactly (``x̄`` roll/pitch, and
    ``ū`` = that thrust shared over the four rotors), and **yaw-acceleration
    feedforward**: the yaw torque ``Izz ψ̈`` (``ψ̈`` from the backward difference of the
    reference yaw rate between successive steps — the controller runs every T — clipped to
    ±``YAW_ACC_FF_MAX`` so that a jump of the reference costs at most a small one-step
    kick) added as the (+, −, +, −) rotor pattern. With a perfect model it tracks a moving
    reference with ~zero error and no integrator action (figure-8: xy RMS ~1 mm, yaw RMS
    ~0.02°; without the yaw-acceleration term 4 mm and 4.7°).

The step runs on plain Python floats (one small numpy mat-vec); :meth:`TrackingController.step`
wraps it for numpy arrays and returns an internal buffer (valid until the next call).

This is the law's source. The batched simulator holds two copies of its per-vehicle part
for speed — vectorised over vehicles (:class:`spider_hil.sim._BatchController`) and a
compiled vehicle loop (:func:`spider_hil.kernels.batch_step`) — kept equal to this one by
tests/test_sim.py::test_batch_equals_single_runs and
::test_batch_with_equivariant_and_reference_scheduling (both engines, both forms, grid and
equivariant schedules, both scheduling variables); what all vehicles share (the
feedforward x̄, ū and their memory) they take from this class. Its oracles are
tests/test_controller.py::test_law_equals_reference_implementation and
::test_law_equals_python_control_gain_scheduled_state_feedback.

Gain lookup (``lookup``, grid schedules): the default ``"interpolate"`` is the law above.
The other modes (:data:`LOOKUP_MODES`) exist only to reproduce the thesis's reported
figures (``spider-hil reproduce``), never to fly: ``"floor"`` takes ``K(ψ_i)``,
``i = ⌊s/Δ⌋``, without interpolation; ``"nearest"`` the grid point nearest to ``s``
(wrap-around); ``"thesis-code"`` indexes the grid with the *unwrapped* scheduling variable,
interpolating inside [0, 2π) and falling back to the first gains ``K(ψ_0)`` outside it (a
pitfall of the thesis's own code); ``"thesis-code-floor"`` is that without interpolation.
Each is the default law run on a rewritten copy of the gain table (the floor table's
differences ``G_{i+1} − G_i`` are zero; the nearest table is the floor table on a half-Δ grid;
``thesis-code*`` swaps to a constant ``K(ψ_0)`` table outside [0, 2π)), so the default path
is the same code at the same speed.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from .conventions import N_INPUTS, N_REF, N_STATES, State
from .schedule import GainSchedule

__all__ = ["TrackingController", "ControllerForm", "schedule_gains_at", "YAW_ACC_FF_MAX",
           "RATE_FF_MAX", "GainLookup", "LOOKUP_MODES"]

#: Bound on the yaw acceleration fed forward (rad/s²); the thesis paths need ≤ 0.9.
YAW_ACC_FF_MAX = 3.0
#: Bound on the roll/pitch rates fed forward (rad/s) (a reference jump costs one small kick).
RATE_FF_MAX = 2.0

ControllerForm = Literal["thesis", "feedforward"]
#: How a grid schedule is read (module docstring); only ``"interpolate"`` is for flight.
GainLookup = Literal["interpolate", "floor", "nearest", "thesis-code", "thesis-code-floor"]
#: Every :data:`GainLookup`, the default first.
LOOKUP_MODES: tuple[str, ...] = ("interpolate", "floor", "nearest", "thesis-code",
                                 "thesis-code-floor")

_TWO_PI = 2.0 * math.pi
_PI = math.pi


def _rotation_inverse_cols(psi: float) -> np.ndarray:
    """``T(ψ)⁻¹`` (16×16): rotates the (x, y), (ẋ, ẏ), (∫x, ∫y) pairs by −ψ."""
    c, s = math.cos(psi), math.sin(psi)
    t = np.eye(N_STATES + 4)
    for i, j in ((State.X, State.Y), (State.VX, State.VY), (12, 13)):
        t[i, i], t[i, j], t[j, i], t[j, j] = c, s, -s, c
    return t


def schedule_gains_at(schedule: GainSchedule, s_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """The interpolated gains ``(K1, K2)`` at scheduling variable ``s_rad`` (reference impl.).

    Parameters
    ----------
    schedule : GainSchedule
    s_rad : float
        Scheduling variable (rad, any value; wrapped into [0, 2π)).

    Returns
    -------
    K1 : ndarray, shape (4, 12)
    K2 : ndarray, shape (4, 4)
    """
    s = float(s_rad) % _TWO_PI
    k = np.concatenate([schedule.K1, schedule.K2], axis=2)
    if schedule.kind == "equivariant":
        kk = k[0] @ _rotation_inverse_cols(s)
    else:
        n = schedule.n_points
        f = s / schedule.spacing_rad
        i = min(int(f), n - 1)
        c = f - i
        kk = (1.0 - c) * k[i] + c * k[(i + 1) % n]
    return kk[:, :N_STATES].copy(), kk[:, N_STATES:].copy()


class TrackingController:
    """Gain-scheduled LQR servo with integral action (docs/design.md §1, §3).

    Parameters
    ----------
    schedule : GainSchedule
        Gains over the yaw circle (``grid`` or ``equivariant``).
    form : {"thesis", "feedforward"}
        Reference form (module docstring).
    scheduling : {"measured_yaw", "reference_yaw"} or None
        What indexes the schedule; ``None`` takes ``schedule.scheduling``.
    lookup : {"interpolate", "floor", "nearest", "thesis-code", "thesis-code-floor"}
        How the grid is read (module docstring). Anything but the default ``"interpolate"``
        reproduces a thesis figure only; an ``equivariant`` schedule takes the default only.

    Attributes
    ----------
    freeze_integrator : bool
        When true the integrators hold (set on the ground: no wind-up).
    saturated : bool
        Whether the last command was clipped to ``[0, ω_max²]``.
    period_s : float
        Sample time T (s).
    """

    def __init__(self, schedule: GainSchedule, form: ControllerForm = "feedforward",
                 scheduling: str | None = None, lookup: GainLookup = "interpolate"):
        if form not in ("thesis", "feedforward"):
            raise ValueError(f"form must be 'thesis' or 'feedforward', got {form!r}")
        scheduling = schedule.scheduling if scheduling is None else scheduling
        if scheduling not in ("measured_yaw", "reference_yaw"):
            raise ValueError("scheduling must be 'measured_yaw' or 'reference_yaw', got "
                             f"{scheduling!r}")
        self.schedule = schedule
        self.form: ControllerForm = form
        self.scheduling = scheduling
        self.period_s = float(schedule.period_s)
        af = schedule.airframe
        self._u_max = float(af.omega_sq_max)
        self._u_hover = float(schedule.u_bar[0])
        self._ff_per_rotor = af.mass_kg / (4.0 * af.ka)  # ω² per (m/s²) of specific force
        self._g = float(af.g_mps2)
        self._yaw_acc_gain = af.izz_kgm2 / (4.0 * af.km)  # ω² per rotor per rad/s² of ψ̈
        self._prev_yaw_rate: float | None = None
        self._prev_att: tuple | None = None
        g = np.concatenate([schedule.K1, -schedule.K2], axis=2)  # u = ū − G [x − x̄; xa]
        self._equivariant = schedule.kind == "equivariant"
        n = schedule.n_points
        self._n = n
        if self._equivariant:
            self._inv_spacing = 0.0
            self._gmat = [np.ascontiguousarray(g[0])]
        else:
            self._inv_spacing = 1.0 / schedule.spacing_rad
            nxt = np.roll(g, -1, axis=0)
            ext = np.concatenate([g, nxt - g], axis=1)  # (N, 8, 16): [G_i; G_{i+1} − G_i]
            self._gmat = [np.ascontiguousarray(ext[i]) for i in range(n)]
        xb = np.asarray(schedule.x_bar[:, :3], dtype=float)
        self._xbar = xb.tolist()
        self._dxbar = (np.roll(xb, -1, axis=0) - xb).tolist()
        self._xa = [0.0, 0.0, 0.0, 0.0]
        self.freeze_integrator = False
        self.saturated = False
        self._u = np.zeros(N_INPUTS)
        self._xbuf = np.zeros(N_STATES)
        self._rbuf = np.zeros(N_REF)
        self.lookup = lookup
        if lookup != "interpolate":
            self._install_lookup(lookup)

    # -- non-default lookups (thesis reproduction only) -----------------------------------
    def _install_lookup(self, lookup: str) -> None:
        """Rewrite the gain tables for a non-default ``lookup`` (class docstring)."""
        if lookup not in LOOKUP_MODES:
            raise ValueError(f"lookup must be one of {', '.join(LOOKUP_MODES)}, got {lookup!r}")
        if self._equivariant:
            raise ValueError(f"lookup {lookup!r} needs a grid schedule; an equivariant one is "
                             "exact and takes 'interpolate' only")
        n = self._n

        def held(i: int) -> np.ndarray:  # [G_i; 0]: the gains of point i, no interpolation
            m = self._gmat[i].copy()
            m[N_INPUTS:] = 0.0
            return m

        zero3 = [[0.0, 0.0, 0.0] for _ in range(n)]
        if lookup in ("floor", "thesis-code-floor"):
            self._gmat = [held(i) for i in range(n)]
            self._dxbar = zero3
        elif lookup == "nearest":
            # floor on a half-Δ grid: cell 2i → point i, cell 2i + 1 → point i + 1
            self._gmat = [held((j + 1) // 2 % n) for j in range(2 * n)]
            self._xbar = [self._xbar[(j + 1) // 2 % n] for j in range(2 * n)]
            self._dxbar = [[0.0, 0.0, 0.0] for _ in range(2 * n)]
            self._n = 2 * n
            self._inv_spacing *= 2.0
        if lookup.startswith("thesis-code"):
            self._tables_in = (self._gmat, self._xbar, self._dxbar)
            self._tables_out = ([held(0)] * n, [self._xbar[0]] * n, zero3)
            self.step_list = self._step_list_thesis_code  # type: ignore[method-assign]

    def _step_list_thesis_code(self, xs: list, rs: list) -> list:
        """:meth:`step_list` with the grid indexed by the unwrapped scheduling variable:
        the default law inside [0, 2π), the first gains ``K(ψ_0)`` outside."""
        s = xs[5] if self.scheduling == "measured_yaw" else rs[3]
        tables = self._tables_in if 0.0 <= s < _TWO_PI else self._tables_out
        self._gmat, self._xbar, self._dxbar = tables
        return TrackingController.step_list(self, xs, rs)

    # -- state ----------------------------------------------------------------------------
    def reset(self) -> None:
        """Zero the integrators and the saturation flag."""
        self._xa = [0.0, 0.0, 0.0, 0.0]
        self.saturated = False
        self._prev_yaw_rate = None
        self._prev_att = None

    @property
    def xa(self) -> np.ndarray:
        """Integrator state (4,): ∫(r − y) dt for x, y, z (m·s) and yaw (rad·s); a copy."""
        return np.array(self._xa)

    @xa.setter
    def xa(self, value) -> None:
        v = [float(a) for a in np.asarray(value, dtype=float).reshape(-1)]
        if len(v) != 4 or not all(math.isfinite(a) for a in v):
            raise ValueError("xa must be 4 finite numbers")
        self._xa = v

    # -- hot path -------------------------------------------------------------------------
    def yaw_acc_ff(self, prev_yaw_rate: float, yaw_rate: float) -> float:
        """ω² added to rotors 1, 3 (and taken from 2, 4) for the reference yaw acceleration.

        ``Izz ψ̈ / (4 km)`` with ``ψ̈ = (ψ̇[k] − ψ̇[k−1]) / T`` clipped to ±``YAW_ACC_FF_MAX``.
        """
        acc = (yaw_rate - prev_yaw_rate) / self.period_s
        if acc > YAW_ACC_FF_MAX:
            acc = YAW_ACC_FF_MAX
        elif acc < -YAW_ACC_FF_MAX:
            acc = -YAW_ACC_FF_MAX
        return self._yaw_acc_gain * acc

    def rate_ff(self, prev_att: tuple | None, bphi: float, bth: float,
                yaw_rate: float) -> tuple[float, float]:
        """Body rates ``(p̄, q̄)`` of the feedforward attitude (rad/s).

        ``φ̄̇, θ̄̇`` from the backward difference of the feedforward roll and pitch (clipped to
        ±``RATE_FF_MAX``), mapped to body rates with the reference yaw rate (Z-Y-X
        kinematics). Without it the rate feedback fights every change of the commanded tilt,
        which costs centimetres whenever the reference's jerk is not small.
        """
        if prev_att is None:
            return 0.0, 0.0
        h = self.period_s
        dphi = (bphi - prev_att[0]) / h
        dth = (bth - prev_att[1]) / h
        dphi = RATE_FF_MAX if dphi > RATE_FF_MAX else (-RATE_FF_MAX if dphi < -RATE_FF_MAX
                                                       else dphi)
        dth = RATE_FF_MAX if dth > RATE_FF_MAX else (-RATE_FF_MAX if dth < -RATE_FF_MAX
                                                     else dth)
        cf, sf = math.cos(bphi), math.sin(bphi)
        return (dphi - math.sin(bth) * yaw_rate,
                cf * dth + sf * math.cos(bth) * yaw_rate)

    def _ff_bar(self, rs: list) -> tuple:
        """Feedforward x̄ entries and ū per rotor from a reference list (Ref order).

        Returns ``(x, y, z, φ, θ, ẋ, ẏ, ż, r, ū)``: position/velocity/yaw rate of the
        reference; roll, pitch and thrust that give the specific force
        ``F = (−ẍ, −ÿ, g − z̈) = (T/m) R e3`` at the reference yaw (exact, Z-Y-X).
        """
        fx, fy, fz = -rs[8], -rs[9], self._g - rs[10]
        rpsi = rs[3]
        cp, sp = math.cos(rpsi), math.sin(rpsi)
        fbx = fx * cp + fy * sp
        fby = fy * cp - fx * sp
        fn = math.sqrt(fbx * fbx + fby * fby + fz * fz)
        if fn < 1e-9:  # free fall commanded: no attitude information, zero thrust
            return rs[0], rs[1], rs[2], 0.0, 0.0, rs[4], rs[5], rs[6], rs[7], 0.0
        bphi = math.asin(max(-1.0, min(1.0, -fby / fn)))
        bth = math.atan2(fbx, fz)
        return (rs[0], rs[1], rs[2], bphi, bth, rs[4], rs[5], rs[6], rs[7],
                self._ff_per_rotor * fn)

    def step(self, x: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """One control period: command from the state and the reference.

        Parameters
        ----------
        x : ndarray, shape (12,)
            State estimate (docs/model.md §1 order; yaw may be unwrapped).
        ref : ndarray, shape (11,)
            Reference (:class:`spider_hil.conventions.Ref` order); the thesis form reads the
            first four entries.

        Returns
        -------
        ndarray, shape (4,)
            ω² command per rotor (rad²/s²), clipped to ``[0, ω_max²]``. An internal buffer,
            overwritten by the next call.
        """
        self._u[:] = self.step_list(x.tolist(), ref.tolist())
        return self._u

    def step_list(self, xs: list, rs: list) -> list:
        """:meth:`step` on plain lists of floats (the simulator's fast path).

        Parameters
        ----------
        xs : list of 12 float
        rs : list of 11 float

        Returns
        -------
        list of 4 float
            Clipped ω² command (rad²/s²).
        """
        x, y, z, phi, th, psi, vx, vy, vz, p, q, r = xs
        rx, ry, rz, rpsi = rs[0], rs[1], rs[2], rs[3]
        s = (psi if self.scheduling == "measured_yaw" else rpsi) % _TWO_PI
        xa = self._xa
        if self.form == "feedforward":
            bx, by, bz, bphi, bth, bvx, bvy, bvz, br, ub = self._ff_bar(rs)
            bpsi = rpsi
            bp, bq = self.rate_ff(self._prev_att, bphi, bth, rs[7])
            self._prev_att = (bphi, bth)
        else:
            if self._equivariant:
                bx, by, bz = self._xbar[0]
            else:
                f = s * self._inv_spacing
                i = int(f)
                if i >= self._n:
                    i = self._n - 1
                c = f - i
                x0, y0, z0 = self._xbar[i]
                dx, dy, dz = self._dxbar[i]
                bx, by, bz = x0 + c * dx, y0 + c * dy, z0 + c * dz
            bpsi, bphi, bth = rpsi, 0.0, 0.0
            bvx = bvy = bvz = br = bp = bq = 0.0
            ub = self._u_hover
        ex, ey = x - bx, y - by
        evx, evy = vx - bvx, vy - bvy
        ixa, iya = xa[0], xa[1]
        if self._equivariant:
            cs, ss = math.cos(s), math.sin(s)
            ex, ey = cs * ex + ss * ey, -ss * ex + cs * ey
            evx, evy = cs * evx + ss * evy, -ss * evx + cs * evy
            ixa, iya = cs * ixa + ss * iya, -ss * ixa + cs * iya
            e = [ex, ey, z - bz, phi - bphi, th - bth, (psi - bpsi + _PI) % _TWO_PI - _PI,
                 evx, evy, vz - bvz, p - bp, q - bq, r - br, ixa, iya, xa[2], xa[3]]
            v = self._gmat[0].dot(e).tolist()
            u0, u1, u2, u3 = ub - v[0], ub - v[1], ub - v[2], ub - v[3]
        else:
            f = s * self._inv_spacing
            i = int(f)
            if i >= self._n:
                i = self._n - 1
            c = f - i
            e = [ex, ey, z - bz, phi - bphi, th - bth, (psi - bpsi + _PI) % _TWO_PI - _PI,
                 evx, evy, vz - bvz, p - bp, q - bq, r - br, ixa, iya, xa[2], xa[3]]
            v = self._gmat[i].dot(e).tolist()
            u0 = ub - v[0] - c * v[4]
            u1 = ub - v[1] - c * v[5]
            u2 = ub - v[2] - c * v[6]
            u3 = ub - v[3] - c * v[7]
        if self.form == "feedforward":
            prev = self._prev_yaw_rate
            self._prev_yaw_rate = rs[7]
            if prev is not None:
                dz = self.yaw_acc_ff(prev, rs[7])
                u0, u1, u2, u3 = u0 + dz, u1 - dz, u2 + dz, u3 - dz
        umax = self._u_max
        sat = False
        if u0 < 0.0:
            u0, sat = 0.0, True
        elif u0 > umax:
            u0, sat = umax, True
        if u1 < 0.0:
            u1, sat = 0.0, True
        elif u1 > umax:
            u1, sat = umax, True
        if u2 < 0.0:
            u2, sat = 0.0, True
        elif u2 > umax:
            u2, sat = umax, True
        if u3 < 0.0:
            u3, sat = 0.0, True
        elif u3 > umax:
            u3, sat = umax, True
        self.saturated = sat
        if not (sat or self.freeze_integrator):
            h = self.period_s
            self._xa = [xa[0] + h * (rx - x), xa[1] + h * (ry - y), xa[2] + h * (rz - z),
                        xa[3] + h * ((rpsi - psi + _PI) % _TWO_PI - _PI)]
        return [u0, u1, u2, u3]
