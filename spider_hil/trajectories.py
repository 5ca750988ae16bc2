"""Reference trajectories (docs/design.md §4): step/hover/goto, figure-8, helix, lemniscate, a
smooth point-to-point segment, the identification manoeuvre :class:`Ident`, and the composites
:class:`Shifted`, :class:`Chain` and :class:`Eased` (ease in from rest and out to rest along
the same path).

Every trajectory is a frozen pydantic model (SI units in the field names, ``extra="forbid"``,
no NaN/inf) with a ``kind`` discriminator, so it round-trips through JSON
(:func:`parse_trajectory`). Each one gives, analytically,

- :meth:`~_TrajectoryBase.sample` — position, velocity, acceleration, yaw and yaw rate,
  vectorised over any array of times (a :class:`TrajectorySample`);
- :meth:`~_TrajectoryBase.fill_ref` — the controller's 11-vector
  (:class:`spider_hil.conventions.Ref`) at one time, written into a caller's buffer;
- :meth:`~_TrajectoryBase.ref_list` — the same as a plain list of floats (the simulator's
  pure-Python fast path).

Time ``t = 0`` is the start of the trajectory. Before it the reference holds the start pose
(at rest); after a finite ``duration_s`` it holds the end pose (at rest). NED: altitude 2 m is
``z = -2`` and climbing means ``z`` decreasing, so the helix and the lemniscate have
``z(t) = z_m − az_mps · t``.

Yaw is either ``"fixed"`` (``yaw_rad``) or ``"tangent"``: ``ψ = atan2(ẏ, ẋ)``, continuous
(unwrapped) in closed form, with its analytic rate ``ψ̇ = (ẋ ÿ − ẏ ẍ)/(ẋ² + ẏ²)``.
"""

from __future__ import annotations

import bisect
import functools
import math
from dataclasses import dataclass
from typing import Annotated, Literal, Union

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, TypeAdapter, ValidationError

from .conventions import N_REF

__all__ = [
    "TrajectorySample",
    "TrajectoryError",
    "Step",
    "Figure8",
    "Helix",
    "Lemniscate",
    "Segment",
    "Shifted",
    "Chain",
    "Eased",
    "Ident",
    "eased",
    "Trajectory",
    "parse_trajectory",
    "join",
    "min_jerk_duration_s",
    "DEFAULTS",
    "make_trajectory",
]

_TWO_PI = 2.0 * math.pi
Pose = tuple[float, float, float, float]


class TrajectoryError(ValueError):
    """Invalid trajectory parameters; the message names the offending field(s)."""


@dataclass(frozen=True)
class TrajectorySample:
    """A trajectory evaluated at times ``t`` of shape ``S``.

    Attributes
    ----------
    t_s : ndarray, shape S
    pos_m : ndarray, shape S + (3,)
        NED position (m).
    vel_mps : ndarray, shape S + (3,)
    acc_mps2 : ndarray, shape S + (3,)
    yaw_rad : ndarray, shape S
        Continuous (unwrapped) yaw (rad).
    yaw_rate_radps : ndarray, shape S
    """

    t_s: np.ndarray
    pos_m: np.ndarray
    vel_mps: np.ndarray
    acc_mps2: np.ndarray
    yaw_rad: np.ndarray
    yaw_rate_radps: np.ndarray

    def as_ref(self) -> np.ndarray:
        """The controller reference vectors, shape ``S + (11,)`` (Ref order)."""
        return np.concatenate(
            [self.pos_m, self.yaw_rad[..., None], self.vel_mps, self.yaw_rate_radps[..., None],
             self.acc_mps2], axis=-1)


class _TrajectoryBase(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    # -- to implement ---------------------------------------------------------------------
    def _eval(self, t: np.ndarray):  # pragma: no cover - abstract
        """Vectorised evaluation at clamped times ``t`` (inside the active interval)."""
        raise NotImplementedError

    def _make_scalar(self):  # pragma: no cover - abstract
        """A closure ``t -> list of 11`` (Ref order) valid inside the active interval."""
        raise NotImplementedError

    def _build_fast(self):
        inner = self._make_scalar()
        d = self.duration_s
        start = inner(0.0)[:4] + [0.0] * 7
        if d is None:
            def f(t: float) -> list:
                return inner(t) if t >= 0.0 else start[:]
        else:
            end = inner(d)[:4] + [0.0] * 7

            def f(t: float) -> list:
                if t < 0.0:
                    return start[:]
                if t > d:
                    return end[:]
                return inner(t)
        return f

    @functools.cached_property
    def fast_ref(self):
        """The scalar fast path: a callable ``t_s -> list of 11 float`` (Ref order).

        Built once per trajectory and cached; no numpy, no allocation beyond the list.
        """
        return self._build_fast()

    def ref_function(self):
        """:attr:`fast_ref` (a callable ``t_s -> list of 11 float``)."""
        return self.fast_ref

    # ``duration_s`` (s, or None = endless) is a field or a property of each kind.

    # -- common API -----------------------------------------------------------------------
    def sample(self, t_s) -> TrajectorySample:
        """Evaluate at times ``t_s`` (s, any shape; vectorised).

        Parameters
        ----------
        t_s : float or array_like, shape S

        Returns
        -------
        TrajectorySample
            Arrays of shape ``S + (3,)`` / ``S``.
        """
        t = np.asarray(t_s, dtype=float)
        d = self.duration_s
        hi = np.inf if d is None else d
        tc = np.clip(t, 0.0, hi)
        active = ((t >= 0.0) & (t <= hi)).astype(float)
        pos, vel, acc, yaw, yaw_rate = self._eval(tc)
        return TrajectorySample(t, pos, vel * active[..., None], acc * active[..., None], yaw,
                                yaw_rate * active)

    def ref_list(self, t_s: float) -> list:
        """The reference 11-vector at one time as a list of floats (Ref order)."""
        return self.fast_ref(t_s)

    def fill_ref(self, t_s: float, out: np.ndarray) -> np.ndarray:
        """Write the reference 11-vector ``[x, y, z, ψ, ẋ, ẏ, ż, ψ̇, ẍ, ÿ, z̈]`` at ``t_s``.

        Parameters
        ----------
        t_s : float
            Time since the trajectory's start (s).
        out : ndarray, shape (11,)
            Buffer written in place (no new array is created).

        Returns
        -------
        ndarray
            ``out``.
        """
        out[:] = self.fast_ref(t_s)
        return out

    def pose(self, t_s: float) -> Pose:
        """``(x, y, z, ψ)`` at ``t_s`` (m, rad)."""
        r = self.ref_list(float(t_s))
        return (r[0], r[1], r[2], r[3])

    def start_pose(self, t0_s: float = 0.0) -> Pose:
        """The pose at ``t0_s`` (default 0: where the trajectory starts)."""
        return self.pose(t0_s)

    def end_pose(self) -> Pose | None:
        """The final pose, or ``None`` for an endless trajectory."""
        d = self.duration_s
        return None if d is None else self.pose(d)


def _yaw_field():
    return Field("tangent", description="'tangent' (ψ = atan2(ẏ, ẋ)) or 'fixed' (yaw_rad)")


def _tangent_rate(vx, vy, ax, ay):
    """ψ̇ of the tangent yaw, ``(ẋ ÿ − ẏ ẍ)/(ẋ² + ẏ²)`` (0 where the speed vanishes)."""
    den = vx * vx + vy * vy
    if isinstance(den, float):
        return (vx * ay - vy * ax) / den if den > 1e-18 else 0.0
    return np.divide(vx * ay - vy * ax, den, out=np.zeros_like(den), where=den > 1e-18)


class Step(_TrajectoryBase):
    """A constant reference ``r = (x, y, z, ψ)`` (step / hover / goto).

    Attributes
    ----------
    x_m, y_m, z_m : float
        NED target (m); default hover at 2 m altitude over the origin.
    yaw_rad : float
    duration_s : float or None
        ``None`` holds forever.
    """

    kind: Literal["step"] = "step"
    x_m: float = 0.0
    y_m: float = 0.0
    z_m: float = -2.0
    yaw_rad: float = 0.0
    duration_s: float | None = Field(None, gt=0)

    def _eval(self, t):
        shape = np.shape(t)
        pos = np.broadcast_to(np.array([self.x_m, self.y_m, self.z_m]), shape + (3,)).copy()
        z3 = np.zeros(shape + (3,))
        return pos, z3, z3.copy(), np.full(shape, self.yaw_rad), np.zeros(shape)

    def _make_scalar(self):
        r = [self.x_m, self.y_m, self.z_m, self.yaw_rad] + [0.0] * 7
        return lambda t: r[:]


class _Eight(_TrajectoryBase):
    """Shared x-y figure-8 ``x = x0 + Ax sin(2t/Tp)``, ``y = y0 + Ay sin(t/Tp)``."""

    ax_m: float = Field(2.0, gt=0)
    ay_m: float = Field(2.0, gt=0)
    period_s: float = Field(10.0, gt=0)
    z_m: float = -2.0
    x0_m: float = 0.0
    y0_m: float = 0.0
    yaw: Literal["tangent", "fixed"] = _yaw_field()
    yaw_rad: float = 0.0
    duration_s: float | None = Field(None, gt=0)

    @property
    def _az(self) -> float:
        """Climb rate (m/s; z decreasing); 0 for the planar figure-8."""
        return getattr(self, "az_mps", 0.0)

    def _eval(self, t):
        w = 1.0 / self.period_s
        tau = t * w
        s1, c1 = np.sin(tau), np.cos(tau)
        s2, c2 = np.sin(2 * tau), np.cos(2 * tau)
        x = self.x0_m + self.ax_m * s2
        y = self.y0_m + self.ay_m * s1
        z = self.z_m - self._az * t
        vx = 2 * self.ax_m * w * c2
        vy = self.ay_m * w * c1
        vz = np.full_like(t, -self._az)
        axx = -4 * self.ax_m * w * w * s2
        ayy = -self.ay_m * w * w * s1
        pos = np.stack([x, y, z], axis=-1)
        vel = np.stack([vx, vy, vz], axis=-1)
        acc = np.stack([axx, ayy, np.zeros_like(t)], axis=-1)
        if self.yaw == "tangent":
            # atan2 jumps by −2π where ẏ changes sign with ẋ < 0 (cos τ = 0); the unwrapped
            # tangent adds 2π while cos τ < 0 (winding number 0 over a loop).
            yaw = np.arctan2(vy, vx) + _TWO_PI * (c1 < 0.0)
            rate = _tangent_rate(vx, vy, axx, ayy)
        else:
            yaw = np.full_like(t, self.yaw_rad)
            rate = np.zeros_like(t)
        return pos, vel, acc, yaw, rate

    def _make_scalar(self):
        w = 1.0 / self.period_s
        ax, ay, x0, y0, z0, az = self.ax_m, self.ay_m, self.x0_m, self.y0_m, self.z_m, self._az
        kvx, kvy, kax, kay = 2 * ax * w, ay * w, -4 * ax * w * w, -ay * w * w
        tangent, yaw0 = self.yaw == "tangent", self.yaw_rad
        sin, cos, atan2 = math.sin, math.cos, math.atan2

        def f(t: float) -> list:
            tau = t * w
            s1, c1 = sin(tau), cos(tau)
            s2, c2 = sin(2.0 * tau), cos(2.0 * tau)
            vx, vy = kvx * c2, kvy * c1
            axx, ayy = kax * s2, kay * s1
            if tangent:
                yaw = atan2(vy, vx) + (_TWO_PI if c1 < 0.0 else 0.0)
                rate = (vx * ayy - vy * axx) / (vx * vx + vy * vy)
            else:
                yaw, rate = yaw0, 0.0
            return [x0 + ax * s2, y0 + ay * s1, z0 - az * t, yaw, vx, vy, -az, rate, axx, ayy,
                    0.0]
        return f

    @property
    def loop_s(self) -> float:
        """Time of one full loop, 2π·Tp (s)."""
        return _TWO_PI * self.period_s


class Figure8(_Eight):
    """Planar figure-8 (docs/design.md §4): ``x = x0 + Ax sin(2t/Tp)``, ``y = y0 + Ay sin(t/Tp)``.

    Thesis: Ax = Ay = 2 m, Tp = 10 s, z = −2 m; one loop every 2π·Tp ≈ 62.8 s.
    """

    kind: Literal["figure8"] = "figure8"


class Lemniscate(_Eight):
    """3-D figure-8 (docs/design.md §4): the figure-8 in x-y while climbing at ``az_mps``.

    ``z(t) = z_m − az_mps · t`` (NED). Thesis: Ax = Ay = 2 m, Az = 0.5 m/s, Tp = 10 s, 70 s.
    """

    kind: Literal["lemniscate"] = "lemniscate"
    az_mps: float = 0.5
    duration_s: float | None = Field(70.0, gt=0)


class Helix(_TrajectoryBase):
    """Helix (docs/design.md §4): ``x = x0 + Ax sin(2t/Tp)``, ``y = y0 + Ay cos(2t/Tp)``, climbing.

    ``z(t) = z_m − az_mps · t`` (NED). Thesis: Ax = Ay = 15 m, Az = 0.5 m/s, Tp = 10 s, 70 s.
    """

    kind: Literal["helix"] = "helix"
    ax_m: float = Field(15.0, gt=0)
    ay_m: float = Field(15.0, gt=0)
    az_mps: float = 0.5
    period_s: float = Field(10.0, gt=0)
    z_m: float = -2.0
    x0_m: float = 0.0
    y0_m: float = 0.0
    yaw: Literal["tangent", "fixed"] = _yaw_field()
    yaw_rad: float = 0.0
    duration_s: float | None = Field(70.0, gt=0)

    def _eval(self, t):
        w = 2.0 / self.period_s
        th = t * w
        s, c = np.sin(th), np.cos(th)
        vx = self.ax_m * w * c
        vy = -self.ay_m * w * s
        axx = -self.ax_m * w * w * s
        ayy = -self.ay_m * w * w * c
        pos = np.stack([self.x0_m + self.ax_m * s, self.y0_m + self.ay_m * c,
                        self.z_m - self.az_mps * t], axis=-1)
        vel = np.stack([vx, vy, np.full_like(t, -self.az_mps)], axis=-1)
        acc = np.stack([axx, ayy, np.zeros_like(t)], axis=-1)
        if self.yaw == "tangent":
            # The tangent of (Ax cos θ, −Ay sin θ) stays within π/2 of −θ.
            yaw = -th + np.mod(np.arctan2(vy, vx) + th + math.pi, _TWO_PI) - math.pi
            rate = _tangent_rate(vx, vy, axx, ayy)
        else:
            yaw, rate = np.full_like(t, self.yaw_rad), np.zeros_like(t)
        return pos, vel, acc, yaw, rate

    def _make_scalar(self):
        w = 2.0 / self.period_s
        ax, ay, x0, y0, z0, az = self.ax_m, self.ay_m, self.x0_m, self.y0_m, self.z_m, self.az_mps
        kvx, kvy, kax, kay = ax * w, -ay * w, -ax * w * w, -ay * w * w
        tangent, yaw0 = self.yaw == "tangent", self.yaw_rad
        sin, cos, atan2, pi = math.sin, math.cos, math.atan2, math.pi

        def f(t: float) -> list:
            th = t * w
            s, c = sin(th), cos(th)
            vx, vy, axx, ayy = kvx * c, kvy * s, kax * s, kay * c
            if tangent:
                yaw = -th + (atan2(vy, vx) + th + pi) % _TWO_PI - pi
                rate = (vx * ayy - vy * axx) / (vx * vx + vy * vy)
            else:
                yaw, rate = yaw0, 0.0
            return [x0 + ax * s, y0 + ay * c, z0 - az * t, yaw, vx, vy, -az, rate, axx, ayy, 0.0]
        return f


class Segment(_TrajectoryBase):
    """Smooth point-to-point move (min-jerk quintic; zero velocity and acceleration at ends).

    ``p(t) = p0 + s(τ)(p1 − p0)``, ``s = 10τ³ − 15τ⁴ + 6τ⁵``, ``τ = t/duration_s``; yaw the
    same way between the given values (no wrapping: give ``end`` yaw as you want it flown,
    :func:`join` picks the shortest turn). Peak speed is ``1.875·|p1 − p0|/duration_s``.

    Attributes
    ----------
    start, end : tuple of 4 float
        ``(x_m, y_m, z_m, yaw_rad)``.
    duration_s : float
    """

    kind: Literal["segment"] = "segment"
    start: tuple[float, float, float, float]
    end: tuple[float, float, float, float]
    duration_s: float = Field(gt=0)

    def _eval(self, t):
        d = self.duration_s
        tau = t / d
        s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
        sd = 30.0 * tau * tau * (1.0 - tau) ** 2 / d
        sdd = 60.0 * tau * (1.0 - 3.0 * tau + 2.0 * tau * tau) / (d * d)
        p0 = np.asarray(self.start, dtype=float)
        dp = np.asarray(self.end, dtype=float) - p0
        pose = p0 + s[..., None] * dp
        vel = sd[..., None] * dp
        acc = sdd[..., None] * dp
        return pose[..., :3], vel[..., :3], acc[..., :3], pose[..., 3], vel[..., 3]

    def _make_scalar(self):
        d = self.duration_s
        x0, y0, z0, p0 = self.start
        x1, y1, z1, p1 = self.end
        dx, dy, dz, dp = x1 - x0, y1 - y0, z1 - z0, p1 - p0

        def f(t: float) -> list:
            tau = t / d
            s = tau * tau * tau * (10.0 - 15.0 * tau + 6.0 * tau * tau)
            sd = 30.0 * tau * tau * (1.0 - tau) * (1.0 - tau) / d
            sdd = 60.0 * tau * (1.0 - 3.0 * tau + 2.0 * tau * tau) / (d * d)
            return [x0 + s * dx, y0 + s * dy, z0 + s * dz, p0 + s * dp,
                    sd * dx, sd * dy, sd * dz, sd * dp, sdd * dx, sdd * dy, sdd * dz]
        return f


_DOUBLET_PEAK = 1.5 * math.sin(2.0 * math.pi / 3.0)  # max of sin a − ½ sin 2a (at a = 2π/3)


class Ident(_TrajectoryBase):
    """An identification manoeuvre: each axis excited in turn by a smooth doublet.

    Around the pose ``(x0_m, y0_m, z_m, yaw_rad)`` the reference flies, one after another
    (separated by ``gap_s``): a climb/descend doublet of ``dz_m`` (thrust), an x doublet
    and a y doublet of ``dxy_m`` (pitch and roll), and a yaw doublet of ``dyaw_rad`` (yaw).
    Each doublet is ``A·D(τ)`` with ``D = (sin a − ½ sin 2a)/1.299``, ``a = 2π τ``,
    ``τ = (t − t_i)/T_i``: out to ``+A``, back through 0 to ``−A`` and home, with zero
    velocity and acceleration at both ends (position, velocity and acceleration
    continuous; the derivatives are analytic). The defaults last 5.85 s — with a 1 m
    takeoff and the landing, inside the lab's 12 s flight time and the relay's 20 s cap
    (docs/identification.md) — and the reference moves at most 0.12 m from the start
    pose, asking for at most 0.8 m/s, 6.6 m/s² sideways and ±0.45 g vertically (the
    vehicle strays further: 0.34 m up, 11° of tilt on the nominal plant).

    Attributes
    ----------
    x0_m, y0_m, z_m, yaw_rad : float
        Start and end pose (m, NED; rad).
    dz_m, dxy_m, dyaw_rad : float
        Doublet amplitudes (m, m, rad).
    thrust_s, xy_s, yaw_s : float
        Duration of the z doublet, of each of the x and y doublets, of the yaw doublet (s).
    gap_s : float
        Hold between doublets and at the start (s).
    """

    kind: Literal["ident"] = "ident"
    x0_m: float = 0.0
    y0_m: float = 0.0
    z_m: float = -1.0
    yaw_rad: float = 0.0
    dz_m: float = Field(0.12, ge=0, le=1.0)
    dxy_m: float = Field(0.06, ge=0, le=1.0)
    dyaw_rad: float = Field(0.35, ge=0, le=1.5)
    thrust_s: float = Field(1.5, ge=0.4, le=10.0)
    xy_s: float = Field(0.9, ge=0.4, le=10.0)
    yaw_s: float = Field(1.8, ge=0.4, le=10.0)
    gap_s: float = Field(0.15, ge=0.0, le=5.0)

    def pieces(self) -> list[tuple[int, float, float, float]]:
        """The doublets as ``(channel, start_s, duration_s, amplitude)``; channels 0, 1, 2
        are x, y, z (m) and 3 is yaw (rad). The z doublet climbs first (``−dz_m``)."""
        g = self.gap_s
        out, t = [], g
        for ch, dur, amp in ((2, self.thrust_s, -self.dz_m), (0, self.xy_s, self.dxy_m),
                             (1, self.xy_s, self.dxy_m), (3, self.yaw_s, self.dyaw_rad)):
            out.append((ch, t, dur, amp))
            t += dur + g
        return out

    @property
    def duration_s(self) -> float:
        """Whole manoeuvre (s): the four doublets and five gaps."""
        return self.thrust_s + 2.0 * self.xy_s + self.yaw_s + 5.0 * self.gap_s

    def _eval(self, t):
        t = np.asarray(t, dtype=float)
        pose = np.zeros(t.shape + (4,))
        vel = np.zeros(t.shape + (4,))
        acc = np.zeros(t.shape + (4,))
        for ch, t0, dur, amp in self.pieces():
            w = _TWO_PI / dur
            a = w * np.clip(t - t0, 0.0, dur)
            k = amp / _DOUBLET_PEAK
            pose[..., ch] += k * (np.sin(a) - 0.5 * np.sin(2.0 * a))
            vel[..., ch] += k * w * (np.cos(a) - np.cos(2.0 * a))
            acc[..., ch] += k * w * w * (2.0 * np.sin(2.0 * a) - np.sin(a))
        pose += np.array([self.x0_m, self.y0_m, self.z_m, self.yaw_rad])
        return pose[..., :3], vel[..., :3], acc[..., :3], pose[..., 3], vel[..., 3]

    def _make_scalar(self):
        base = [self.x0_m, self.y0_m, self.z_m, self.yaw_rad]
        pcs = [(ch, t0, dur, amp / _DOUBLET_PEAK, _TWO_PI / dur)
               for ch, t0, dur, amp in self.pieces()]
        sin, cos = math.sin, math.cos

        def f(t: float) -> list:
            p, v, a_ = base[:], [0.0] * 4, [0.0] * 4
            for ch, t0, dur, k, w in pcs:
                if t0 < t < t0 + dur:
                    a = w * (t - t0)
                    s1, s2 = sin(a), sin(2.0 * a)
                    p[ch] += k * (s1 - 0.5 * s2)
                    v[ch] += k * w * (cos(a) - cos(2.0 * a))
                    a_[ch] += k * w * w * (2.0 * s2 - s1)
            return [p[0], p[1], p[2], p[3], v[0], v[1], v[2], v[3], a_[0], a_[1], a_[2]]
        return f


class Shifted(_TrajectoryBase):
    """A trajectory started at ``t0_s`` instead of 0 (holds its start pose before).

    ``Shifted(traj, t0_s)``: ``sample(t) = traj.sample(t − t0_s)``.
    """

    kind: Literal["shifted"] = "shifted"
    traj: Trajectory
    t0_s: float = 0.0

    def __init__(self, traj=None, t0_s: float = 0.0, **kw):
        if traj is not None:
            kw["traj"] = traj
        super().__init__(t0_s=t0_s, **kw)

    @property
    def duration_s(self) -> float | None:
        d = self.traj.duration_s
        return None if d is None else d + self.t0_s

    def sample(self, t_s) -> TrajectorySample:
        t = np.asarray(t_s, dtype=float)
        s = self.traj.sample(t - self.t0_s)
        return TrajectorySample(t, s.pos_m, s.vel_mps, s.acc_mps2, s.yaw_rad, s.yaw_rate_radps)

    def _build_fast(self):
        g, t0 = self.traj.ref_function(), self.t0_s
        return lambda t: g(t - t0)


class Chain(_TrajectoryBase):
    """Pieces flown one after another; every piece but the last needs a finite duration.

    ``Chain([a, b, c])``: ``a`` over ``[0, Da)``, ``b`` over ``[Da, Da + Db)`` (its own time
    starting at 0), then ``c``. The duration is the sum (``None`` if the last is endless).
    """

    kind: Literal["chain"] = "chain"
    parts: list[Trajectory] = Field(min_length=1)
    _starts: list = PrivateAttr(default_factory=list)

    def __init__(self, parts=None, **kw):
        if parts is not None:
            kw["parts"] = list(parts)
        super().__init__(**kw)

    def model_post_init(self, ctx) -> None:
        starts, t = [], 0.0
        for i, p in enumerate(self.parts):
            starts.append(t)
            d = p.duration_s
            if d is None:
                if i != len(self.parts) - 1:
                    raise ValueError(f"parts.{i}: only the last piece of a chain may be endless")
                break
            t += d
        self._starts = starts

    @property
    def duration_s(self) -> float | None:
        d = self.parts[-1].duration_s
        return None if d is None else self._starts[-1] + d

    def sample(self, t_s) -> TrajectorySample:
        t = np.asarray(t_s, dtype=float)
        idx = np.clip(np.searchsorted(np.asarray(self._starts), t, side="right") - 1, 0,
                      len(self.parts) - 1)
        pos = np.zeros(t.shape + (3,))
        vel, acc = np.zeros_like(pos), np.zeros_like(pos)
        yaw, rate = np.zeros(t.shape), np.zeros(t.shape)
        for i, p in enumerate(self.parts):
            m = idx == i
            if not np.any(m):
                continue
            s = p.sample(t[m] - self._starts[i])
            pos[m], vel[m], acc[m], yaw[m], rate[m] = (s.pos_m, s.vel_mps, s.acc_mps2,
                                                       s.yaw_rad, s.yaw_rate_radps)
        return TrajectorySample(t, pos, vel, acc, yaw, rate)

    def _build_fast(self):
        fns = [p.ref_function() for p in self.parts]
        starts = list(self._starts)
        right = bisect.bisect_right

        def f(t: float) -> list:
            i = right(starts, t) - 1
            if i < 0:
                i = 0
            return fns[i](t - starts[i])
        return f


class Eased(_TrajectoryBase):
    """A trajectory flown along its own path, easing in from rest and out to rest.

    Real vehicles cannot jump to a figure-8's start speed, nor stop dead at its end: a
    reference with a velocity step makes the tracking error spike (≈ 25 cm for the thesis
    figure-8 started from hover). ``Eased`` warps time instead of changing the path: the
    reference is ``traj`` evaluated at ``σ(t)`` where the path speed ``σ'`` rises from 0 to
    1 over ``ramp_in_s`` and falls back to 0 over ``ramp_out_s`` along a min-jerk profile
    (``σ' = 10τ³ − 15τ⁴ + 6τ⁵``), so position, velocity and acceleration are continuous and
    the path flown is exactly ``traj``'s. Between the ramps the reference is ``traj``
    delayed by ``ramp_in_s / 2``; the whole flight lasts ``D + (ramp_in_s + ramp_out_s)/2``.

    Velocity is ``v(σ)σ'``, acceleration ``a(σ)σ'² + v(σ)σ''``, yaw ``ψ(σ)``, yaw rate
    ``ψ̇(σ)σ'``; peak extra acceleration ≈ ``1.875 |v| / ramp_s``.

    Attributes
    ----------
    traj : trajectory
        The trajectory to ease (an endless one has no ramp-out).
    ramp_in_s, ramp_out_s : float
        Ramp durations (s); 0 disables a ramp.
    """

    kind: Literal["eased"] = "eased"
    traj: Trajectory
    ramp_in_s: float = Field(2.0, ge=0)
    ramp_out_s: float = Field(2.0, ge=0)

    def __init__(self, traj=None, ramp_in_s: float = 2.0, ramp_out_s: float = 2.0, **kw):
        if traj is not None:
            kw["traj"] = traj
        super().__init__(ramp_in_s=ramp_in_s, ramp_out_s=ramp_out_s, **kw)

    @property
    def duration_s(self) -> float | None:
        d = self.traj.duration_s
        return None if d is None else d + 0.5 * (self.ramp_in_s + self.ramp_out_s)

    def _warp(self, t):
        """``σ, σ', σ''`` at times ``t`` (array), inside ``[0, duration_s]``."""
        ti, to = self.ramp_in_s, self.ramp_out_s
        d_in = self.traj.duration_s
        sig = t - 0.5 * ti
        sd = np.ones_like(t)
        sdd = np.zeros_like(t)
        if ti > 0:
            m = t < ti
            tau = t[m] / ti
            sig[m] = ti * tau**4 * (2.5 - 3.0 * tau + tau * tau)
            sd[m] = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
            sdd[m] = 30.0 * tau * tau * (1.0 - tau) ** 2 / ti
        if d_in is not None and to > 0:
            ts = d_in + 0.5 * (ti - to)
            m = t > max(ts, ti if ti > 0 else -np.inf)
            u = np.clip((t[m] - ts) / to, 0.0, 1.0)
            sig[m] = d_in - 0.5 * to + to * (u - u**4 * (2.5 - 3.0 * u + u * u))
            sd[m] = 1.0 - u**3 * (10.0 - 15.0 * u + 6.0 * u * u)
            sdd[m] = -30.0 * u * u * (1.0 - u) ** 2 / to
        return sig, sd, sdd

    def _eval(self, t):
        t = np.asarray(t, dtype=float)
        flat = np.atleast_1d(t).ravel()
        sig, sd, sdd = self._warp(flat.copy())
        s = self.traj.sample(sig)
        vel = s.vel_mps * sd[:, None]
        acc = s.acc_mps2 * (sd * sd)[:, None] + s.vel_mps * sdd[:, None]
        shape = t.shape
        return (s.pos_m.reshape(shape + (3,)), vel.reshape(shape + (3,)),
                acc.reshape(shape + (3,)), s.yaw_rad.reshape(shape),
                (s.yaw_rate_radps * sd).reshape(shape))

    def _make_scalar(self):
        g = self.traj.ref_function()
        ti, to = self.ramp_in_s, self.ramp_out_s
        d_in = self.traj.duration_s
        ts = None if (d_in is None or to <= 0) else d_in + 0.5 * (ti - to)

        def f(t: float) -> list:
            if ti > 0 and t < ti:
                tau = t / ti
                sig = ti * tau**4 * (2.5 - 3.0 * tau + tau * tau)
                sd = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
                sdd = 30.0 * tau * tau * (1.0 - tau) ** 2 / ti
            elif ts is not None and t > ts:
                u = min(1.0, (t - ts) / to)
                sig = d_in - 0.5 * to + to * (u - u**4 * (2.5 - 3.0 * u + u * u))
                sd = 1.0 - u**3 * (10.0 - 15.0 * u + 6.0 * u * u)
                sdd = -30.0 * u * u * (1.0 - u) ** 2 / to
            else:
                sig, sd, sdd = t - 0.5 * ti, 1.0, 0.0
            r = g(sig)
            sd2 = sd * sd
            return [r[0], r[1], r[2], r[3], r[4] * sd, r[5] * sd, r[6] * sd, r[7] * sd,
                    r[8] * sd2 + r[4] * sdd, r[9] * sd2 + r[5] * sdd, r[10] * sd2 + r[6] * sdd]
        return f


def eased(traj: _TrajectoryBase, accel_mps2: float = 0.25, yaw_accel_radps2: float = 0.5,
          min_s: float = 1.0) -> _TrajectoryBase:
    """Wrap ``traj`` in :class:`Eased` with ramps sized for gentle accelerations.

    Each ramp lasts ``max(min_s, 1.875 |v| / accel_mps2, 1.875 |ψ̇| / yaw_accel_radps2)``
    for the speed ``v`` and yaw rate ``ψ̇`` at that end of ``traj``; an end at rest needs no
    ramp (0 s). A trajectory that starts and ends at rest is returned as it is.

    Parameters
    ----------
    traj : trajectory
    accel_mps2 : float
        Target peak extra acceleration of the ramps (m/s²).
    yaw_accel_radps2 : float
        Target peak extra yaw acceleration (rad/s²).
    min_s : float
        Shortest ramp (s) when a ramp is needed.

    Returns
    -------
    trajectory
    """
    if not accel_mps2 > 0 or not yaw_accel_radps2 > 0:
        raise TrajectoryError("accel_mps2 and yaw_accel_radps2 must be > 0")

    def ramp(r: list) -> float:
        v = math.sqrt(r[4] ** 2 + r[5] ** 2 + r[6] ** 2)
        w = abs(r[7])
        if v < 1e-6 and w < 1e-6:
            return 0.0
        return max(min_s, 1.875 * v / accel_mps2, 1.875 * w / yaw_accel_radps2)

    g = traj.ref_function()
    ti = ramp(g(0.0))
    d = traj.duration_s
    # The end of a finite trajectory: its last moving instant (after d it holds, at rest).
    to = 0.0 if d is None else ramp(g(max(0.0, d - 1e-9)))
    if ti == 0.0 and to == 0.0:
        return traj
    return Eased(traj, ramp_in_s=ti, ramp_out_s=to)


Trajectory = Annotated[
    Union[Step, Figure8, Helix, Lemniscate, Segment, Ident, Shifted, Chain, Eased],  # noqa: UP007
    Field(discriminator="kind"),
]
Shifted.model_rebuild()
Eased.model_rebuild()
Chain.model_rebuild()
_ADAPTER: TypeAdapter = TypeAdapter(Trajectory)


def _format_errors(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        loc = ".".join(str(v) for v in err.get("loc", ())) or "trajectory"
        parts.append(f"{loc}: {err.get('msg', 'invalid')}")
    return "; ".join(parts)


def parse_trajectory(d: dict) -> _TrajectoryBase:
    """Build a trajectory from a plain dict with a ``kind`` (JSON-friendly).

    Parameters
    ----------
    d : dict
        E.g. ``{"kind": "figure8", "ax_m": 2, "period_s": 10}``; missing fields take the
        thesis defaults (docs/design.md §4).

    Returns
    -------
    Step | Figure8 | Helix | Lemniscate | Segment | Ident | Shifted | Chain | Eased

    Raises
    ------
    TrajectoryError
        Unknown kind, unknown field, wrong type or value out of range; the message names
        the field (e.g. ``"figure8.period_s: Input should be greater than 0"``).
    """
    if not isinstance(d, dict):
        raise TrajectoryError(f"trajectory must be an object with a 'kind', got {type(d).__name__}")
    try:
        return _ADAPTER.validate_python(d)
    except ValidationError as exc:
        raise TrajectoryError(_format_errors(exc)) from None
    except ValueError as exc:  # model_post_init checks (e.g. chains)
        raise TrajectoryError(str(exc)) from None


def min_jerk_duration_s(start: Pose, end: Pose, speed_mps: float = 0.5,
                        yaw_rate_radps: float = 1.0, min_s: float = 1.0) -> float:
    """Duration of a min-jerk :class:`Segment` whose peak speeds stay within limits.

    Parameters
    ----------
    start, end : tuple of 4 float
        Poses ``(x, y, z, ψ)``.
    speed_mps : float
        Peak translational speed (m/s); the quintic peaks at 1.875 × the mean.
    yaw_rate_radps : float
        Peak yaw rate (rad/s).
    min_s : float
        Lower bound (s).
    """
    if not speed_mps > 0 or not yaw_rate_radps > 0:
        raise TrajectoryError("speed_mps and yaw_rate_radps must be > 0")
    dist = math.dist(start[:3], end[:3])
    dyaw = abs(end[3] - start[3])
    return max(min_s, 1.875 * dist / speed_mps, 1.875 * dyaw / yaw_rate_radps)


def join(from_pose, traj: _TrajectoryBase, speed_mps: float = 0.5,
         yaw_rate_radps: float = 1.0, min_s: float = 1.0) -> Chain:
    """Prepend a smooth :class:`Segment` from ``from_pose`` to ``traj``'s start.

    The segment's end yaw is the trajectory's start yaw shifted by a multiple of 2π so that
    the turn is the shortest one (the controller's yaw error is the shortest angle, so the
    2π step at the hand-over is harmless).

    Parameters
    ----------
    from_pose : sequence of 4 float
        Current ``(x, y, z, ψ)`` (m, rad).
    traj : trajectory
    speed_mps, yaw_rate_radps, min_s : float
        See :func:`min_jerk_duration_s`.

    Returns
    -------
    Chain
        ``Chain([Segment(from_pose → start), traj])``.
    """
    p0 = tuple(float(v) for v in from_pose)
    if len(p0) != 4 or not all(math.isfinite(v) for v in p0):
        raise TrajectoryError("from_pose must be 4 finite numbers (x_m, y_m, z_m, yaw_rad)")
    s = traj.start_pose()
    yaw1 = p0[3] + ((s[3] - p0[3] + math.pi) % _TWO_PI - math.pi)
    end = (s[0], s[1], s[2], yaw1)
    dur = min_jerk_duration_s(p0, end, speed_mps, yaw_rate_radps, min_s)
    return Chain([Segment(start=p0, end=end, duration_s=dur), traj])


#: The thesis's parameters per kind (docs/design.md §4), for the CLI and the service.
DEFAULTS: dict[str, dict] = {
    "step": {"x_m": 2.0, "y_m": 2.0, "z_m": -2.0, "yaw_rad": math.pi / 6},
    "figure8": {"ax_m": 2.0, "ay_m": 2.0, "period_s": 10.0, "z_m": -2.0},
    "helix": {"ax_m": 15.0, "ay_m": 15.0, "az_mps": 0.5, "period_s": 10.0, "z_m": -2.0,
              "duration_s": 70.0},
    "lemniscate": {"ax_m": 2.0, "ay_m": 2.0, "az_mps": 0.5, "period_s": 10.0, "z_m": -2.0,
                   "duration_s": 70.0},
    "ident": {"z_m": -1.0},
}


def make_trajectory(kind: str, **overrides) -> _TrajectoryBase:
    """A trajectory of ``kind`` with the thesis defaults, overridden where given (not None).

    Raises
    ------
    TrajectoryError
    """
    if kind not in DEFAULTS:
        raise TrajectoryError(f"unknown trajectory {kind!r}; known: {', '.join(DEFAULTS)}")
    d = dict(DEFAULTS[kind])
    d.update({k: v for k, v in overrides.items() if v is not None})
    d["kind"] = kind
    return parse_trajectory(d)


_ = N_REF  # the fill_ref buffer has N_REF entries
