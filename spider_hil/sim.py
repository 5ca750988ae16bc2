"""Offline closed-loop simulation: :class:`~spider_hil.controller.TrackingController` + the
nonlinear plant of :mod:`spider_hil.model` (the one source of physics).

- :func:`simulate` — one vehicle on a pure-Python fast path: the controller's
  :meth:`~spider_hil.controller.TrackingController.step_list`, the trajectory's scalar
  :attr:`fast_ref`, and the model's scalar step — :func:`spider_hil.model.rk4_scalar`
  (``substeps`` sub-steps per control period; compiled under numba) and the floor
  :func:`spider_hil.model.ground_contact_scalar` — with rotor limits and the optional
  first-order motor lag (the same exact-exponential update as
  :func:`spider_hil.model.plant_step`).
- :func:`simulate_batch` — N vehicles at once (Monte Carlo over airframe uncertainty,
  initial offsets, constant disturbance forces), on one of two engines that agree to
  rounding: ``"numpy"``, vectorised in a component-first layout ``(12, N)`` with the
  model's array RK4 (:class:`spider_hil.model.RowsRK4`) and floor
  (:func:`spider_hil.model.ground_contact_rows`), and ``"numba"``
  (:mod:`spider_hil.kernels`, the ``fast`` extra), a compiled vehicle loop over the model's
  scalar physics; the default picks numba when installed. The controller's per-vehicle law
  is copied into both engines for speed (:class:`_BatchController`,
  :func:`spider_hil.kernels.batch_step`; the tests keep the copies equal).
- :func:`monte_carlo` — draws those perturbations and runs the batch.
- :func:`design_schedule` — an in-memory gain schedule straight from
  :func:`spider_hil.design.design_tracking` (when no table file is at hand).
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from .airframe import Airframe
from .controller import TrackingController
from .conventions import N_INPUTS, N_REF, N_STATES, SAMPLE_TIME_S, State
from .design import design_tracking
from .model import (
    PlantConstants,
    RowsRK4,
    ground_contact_rows,
    ground_contact_scalar,
    plant_constants,
    rk4_scalar,
)
from .presets import get_preset
from .schedule import GainSchedule

__all__ = [
    "SimResult",
    "BatchResult",
    "simulate",
    "simulate_batch",
    "resolve_engine",
    "ENGINES",
    "monte_carlo",
    "design_schedule",
    "initial_state",
]

_TWO_PI = 2.0 * math.pi
_INV_TWO_PI = 1.0 / _TWO_PI


@dataclass
class SimResult:
    """One closed-loop run, sampled every control period.

    Attributes
    ----------
    t : ndarray, shape (n,)
        Time of each control step (s), ``k T``.
    x : ndarray, shape (n, 12)
        Plant state at ``t`` (before the step's command acts).
    u : ndarray, shape (n, 4)
        ω² commanded at ``t`` (rad²/s², clipped to the plant's limits).
    ref : ndarray, shape (n, 11)
        Reference at ``t`` (Ref order).
    trajectory : object
        The trajectory flown.
    airframe : Airframe
        The plant's airframe.
    form, scheduling : str
    wall_s : float
    engine : {"numba", "numpy"}
        The engine the plant step ran on.
        Wall-clock seconds spent in the simulation loop (set-up excluded).
    x_final : ndarray, shape (12,)
        State after the last step.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    ref: np.ndarray
    trajectory: object = None
    airframe: Airframe | None = None
    form: str = "feedforward"
    scheduling: str = "measured_yaw"
    wall_s: float = 0.0
    x_final: np.ndarray = field(default_factory=lambda: np.zeros(N_STATES))
    engine: str = "numpy"

    @property
    def omega_radps(self) -> np.ndarray:
        """Rotor speeds ``sqrt(u)`` (n, 4) (rad/s; signs not applied)."""
        return np.sqrt(np.maximum(self.u, 0.0))


def design_schedule(preset: str = "schedule-penalties", n_points: int | None = 360,
                    position_ned_m=(0.0, 0.0, -2.0), airframe: Airframe | None = None,
                    scheduling: str = "measured_yaw") -> GainSchedule:
    """Design a gain schedule in memory (no file) from a named preset's Q, R.

    Parameters
    ----------
    preset : str
        A :mod:`spider_hil.presets` name (e.g. ``"schedule-penalties"``).
    n_points : int or None
        Grid points over [0, 2π) (360 → Δ = 1°, 6 → π/3); ``None`` builds the exact
        ``equivariant`` schedule (one design at ψ = 0).
    position_ned_m : sequence of 3 float
        Equilibrium position x̄ (m, NED).
    airframe : Airframe, optional
    scheduling : {"measured_yaw", "reference_yaw"}

    Returns
    -------
    GainSchedule
    """
    from .airframe import ROLLING_SPIDER

    af = airframe or ROLLING_SPIDER
    p = get_preset(preset)
    if n_points is None:
        psis = np.zeros(1)
        kind = "equivariant"
    else:
        if n_points < 1:
            raise ValueError("n_points must be >= 1")
        psis = np.arange(n_points) * (_TWO_PI / n_points)
        kind = "grid"
    designs = [design_tracking(float(s), p.Q, p.R, af, SAMPLE_TIME_S, position_ned_m)
               for s in psis]
    return GainSchedule(
        kind=kind, psi_grid_rad=psis, K1=np.stack([d.K1 for d in designs]),
        K2=np.stack([d.K2 for d in designs]), x_bar=np.stack([d.x_bar for d in designs]),
        u_bar=designs[0].u_bar, period_s=SAMPLE_TIME_S, airframe=af, scheduling=scheduling,
        spectral_radius=np.array([d.spectral_radius for d in designs]),
        table_id=f"{preset}-{'exact' if n_points is None else n_points}")


def initial_state(pose=(0.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    """A state at rest, level, at ``pose = (x, y, z, ψ)`` (m, rad); shape (12,)."""
    x = np.zeros(N_STATES)
    x[State.X], x[State.Y], x[State.Z], x[State.YAW] = (float(v) for v in pose)
    return x


def _check_duration(duration_s: float, period_s: float) -> int:
    if not (isinstance(duration_s, int | float) and math.isfinite(duration_s)
            and duration_s > 0):
        raise ValueError(f"duration_s must be a positive number, got {duration_s!r}")
    return max(1, int(round(duration_s / period_s)))


def simulate(schedule: GainSchedule, trajectory, duration_s: float, *, x0=None,
             form: str = "feedforward", scheduling: str | None = None,
             airframe: Airframe | None = None, substeps: int = 1, force_ned_n=None,
             meas_noise_std=None, seed: int | None = None,
             controller: TrackingController | None = None, engine: str = "auto") -> SimResult:
    """Closed-loop run of one vehicle (pure-Python fast path).

    Parameters
    ----------
    schedule : GainSchedule
        The controller's gains.
    trajectory : trajectory (:mod:`spider_hil.trajectories`)
        Reference; ``t = 0`` is its start.
    duration_s : float
        Simulated time (s).
    x0 : array_like, shape (12,), optional
        Initial state; default hovering at rest at the trajectory's start pose.
    form : {"feedforward", "thesis"}
    scheduling : {"measured_yaw", "reference_yaw"} or None
        ``None`` takes ``schedule.scheduling``.
    airframe : Airframe, optional
        The plant's airframe (default: the schedule's design airframe).
    substeps : int
        RK4 sub-steps per control period T.
    force_ned_n : array_like, shape (3,), optional
        Constant external force (N, NED).
    meas_noise_std : array_like, shape (12,), optional
        White noise (per state unit) on the state the controller sees.
    seed : int, optional
        Seed of that noise.
    controller : TrackingController, optional
        Use (and keep the state of) this controller instead of a new one.
    engine : {"auto", "numba", "numpy"}
        The plant's RK4, :func:`spider_hil.model.rk4_scalar`: compiled
        (:func:`spider_hil.kernels.rk4_scalar`, the ``fast`` extra) or interpreted;
        ``"auto"``: compiled when numba is installed. One source, so the same arithmetic in
        the same order (tests: equal to 1e-12 m). The controller runs interpreted either
        way.

    Returns
    -------
    SimResult
    """
    if substeps < 1:
        raise ValueError("substeps must be >= 1")
    ctrl = controller or TrackingController(schedule, form, scheduling)
    af = airframe or schedule.airframe
    period = schedule.period_s
    n = _check_duration(duration_s, period)
    pc = PlantConstants(af)
    ref_fn = trajectory.fast_ref
    xs = (initial_state(trajectory.start_pose()) if x0 is None
          else np.asarray(x0, dtype=float).reshape(N_STATES)).tolist()
    if not all(math.isfinite(v) for v in xs):
        raise ValueError("x0 has NaN or infinite entries")
    fx, fy, fz = (0.0, 0.0, 0.0) if force_ned_n is None else (
        float(v) for v in np.asarray(force_ned_n, dtype=float).reshape(3))
    floor, ka, mass, g = ground_contact_scalar, af.ka, af.mass_kg, af.g_mps2
    noise = None
    if meas_noise_std is not None:
        std = np.asarray(meas_noise_std, dtype=float).reshape(N_STATES)
        noise = (np.random.default_rng(seed).standard_normal((n, N_STATES)) * std).tolist()
    umax = af.omega_sq_max
    tau = af.motor_tau_s
    lag = tau > 0.0
    alpha = 1.0 - math.exp(-period / tau) if lag else 0.0
    w = None
    h = period / substeps
    step = ctrl.step_list
    sqrt = math.sqrt
    log_x, log_u, log_r = [None] * n, [None] * n, [None] * n
    # the plant step: compiled or interpreted, the same signature and arithmetic
    compiled = _use_kernel(engine, "scalar")
    if compiled:
        from . import kernels

        rk4, consts = kernels.rk4_scalar, kernels.constants(pc)
    else:
        rk4, consts = rk4_scalar, pc
    xs = tuple(xs)

    t_start = time.perf_counter()
    for k in range(n):
        t = k * period
        rs = ref_fn(t)
        if noise is None:
            uc = step(xs, rs)
        else:
            uc = step([a + b for a, b in zip(xs, noise[k], strict=False)], rs)
        u0, u1, u2, u3 = uc
        # the plant's own rotor limits (the plant may differ from the design airframe)
        u0 = 0.0 if u0 < 0.0 else (umax if u0 > umax else u0)
        u1 = 0.0 if u1 < 0.0 else (umax if u1 > umax else u1)
        u2 = 0.0 if u2 < 0.0 else (umax if u2 > umax else u2)
        u3 = 0.0 if u3 < 0.0 else (umax if u3 > umax else u3)
        ucmd = (u0, u1, u2, u3)  # a tuple: what both plant steps take
        log_x[k], log_u[k], log_r[k] = xs, ucmd, rs
        if lag:
            wc = [sqrt(u0), sqrt(u1), sqrt(u2), sqrt(u3)]
            if w is None:
                w = wc
            wn = [a + alpha * (b - a) for a, b in zip(w, wc, strict=False)]
            u = tuple((0.5 * (a + b)) ** 2 for a, b in zip(w, wn, strict=False))
            w = wn
        else:
            u = ucmd
        x = rk4(xs, u, consts, h, substeps, fx, fy, fz)
        if xs[2] >= -1e-9 or x[2] > 0.0:  # the floor rule's precondition: a call saved
            x = floor(xs, x, u, ka, mass, g, fz)
        xs = x
    wall = time.perf_counter() - t_start

    return SimResult(t=np.arange(n) * period, x=np.array(log_x), u=np.array(log_u),
                     ref=np.array(log_r), trajectory=trajectory, airframe=af, form=ctrl.form,
                     scheduling=ctrl.scheduling, wall_s=wall, x_final=np.array(xs),
                     engine="numba" if compiled else "numpy")


# --------------------------------------------------------------------------------------
# batched
# --------------------------------------------------------------------------------------
class _BatchAirframe:
    """Per-vehicle airframe numbers as arrays of shape (N,) (duck-types Airframe for
    :func:`spider_hil.model.dynamics` and :func:`spider_hil.model.ground_contact`)."""

    _FIELDS = ("ka", "km", "arm_m", "mass_kg", "ixx_kgm2", "iyy_kgm2", "izz_kgm2", "g_mps2",
               "omega_sq_max", "motor_tau_s")

    def __init__(self, airframes: list[Airframe]):
        for name in self._FIELDS:
            setattr(self, name, np.array([float(getattr(a, name)) for a in airframes]))


@dataclass
class BatchResult:
    """N vehicles flown at once.

    Attributes
    ----------
    t : ndarray, shape (n,)
    ref : ndarray, shape (n, 11)
        The common reference.
    x : ndarray, shape (n, N, 12) or None
        States (only with ``store=True``).
    u : ndarray, shape (n, N, 4) or None
    err_xy_m : ndarray, shape (n, N)
        Horizontal tracking error at each step (always stored).
    err_z_m : ndarray, shape (n, N)
        Vertical error (signed, z − r_z).
    tilt_max_rad : ndarray, shape (N,)
    omega_min_radps, omega_max_radps : ndarray, shape (N,)
    saturation_s : ndarray, shape (N,)
        Time with any rotor at a limit.
    x_final : ndarray, shape (N, 12)
    finite : ndarray of bool, shape (N,)
        The run stayed finite.
    wall_s : float
    trajectory : object
    engine : {"numba", "numpy"}
        The engine the batch ran on.
    """

    t: np.ndarray
    ref: np.ndarray
    x: np.ndarray | None
    u: np.ndarray | None
    err_xy_m: np.ndarray
    err_z_m: np.ndarray
    tilt_max_rad: np.ndarray
    omega_min_radps: np.ndarray
    omega_max_radps: np.ndarray
    saturation_s: np.ndarray
    x_final: np.ndarray
    finite: np.ndarray
    wall_s: float
    trajectory: object = None
    engine: str = "numpy"

    @property
    def n_vehicles(self) -> int:
        """N."""
        return int(self.x_final.shape[0])


class _BatchController:
    """:class:`TrackingController`'s law vectorised over N vehicles (same schedule).

    Copy of :meth:`TrackingController.step_list`'s per-vehicle law for speed (the numpy
    engine; :func:`spider_hil.kernels.batch_step` is the compiled one): kept equal by
    tests/test_sim.py::test_batch_equals_single_runs and
    ::test_batch_with_equivariant_and_reference_scheduling. What every vehicle shares
    (:meth:`shared`) is the scalar controller's own code.

    Works in the component-first layout of the batched simulator: states ``(12, N)``,
    inputs ``(4, N)``, every row N contiguous floats. For a grid schedule the per-vehicle
    gain pair ``[G_i; G_{i+1} − G_i]`` is cached as (8, 16, N) and re-gathered only for the
    vehicles whose grid cell changed.
    """

    def __init__(self, schedule: GainSchedule, form: str, scheduling: str | None,
                 n: int):
        ref_ctrl = TrackingController(schedule, form, scheduling)  # validates the options
        self.form, self.scheduling = ref_ctrl.form, ref_ctrl.scheduling
        self.ctrl = ref_ctrl
        self.period_s = schedule.period_s
        self.u_max = schedule.airframe.omega_sq_max
        g = np.concatenate([schedule.K1, -schedule.K2], axis=2)
        self.equivariant = schedule.kind == "equivariant"
        self.n_pts = schedule.n_points
        if self.equivariant:
            self.g0 = np.ascontiguousarray(g[0])  # (4, 16)
        else:
            self.inv_spacing = 1.0 / schedule.spacing_rad
            ext = np.concatenate([g, np.roll(g, -1, axis=0) - g], axis=1)  # (P, 8, 16)
            self.ext = np.ascontiguousarray(ext)  # (P, 8, 16), the compiled engine's
            self.ext_t = np.ascontiguousarray(ext.transpose(1, 2, 0))  # (8, 16, P)
            self.gcache = np.zeros((8, 16, n))
            self.icache = np.full(n, -1, dtype=np.intp)
        self.xbar = np.asarray(schedule.x_bar[:, :3], dtype=float)
        self.dxbar = np.roll(self.xbar, -1, axis=0) - self.xbar
        self.xa = np.zeros((4, n))
        self.e = np.zeros((16, n))
        self.de = np.zeros((4, n))
        self.s = np.empty(n)
        self.xbar_vec = np.zeros((N_STATES, 1))
        self.ref_vec = np.zeros((3, 1))
        self.saturated = np.zeros(n, dtype=bool)
        self.lo, self.hi = np.empty(n), np.empty(n)
        self.pair = np.empty((2, n))
        self.ub_vec = np.empty((4, 1))
        self.prev_yaw_rate = None
        self.prev_att = None

    def shared(self, rs: list) -> tuple[np.ndarray, np.ndarray]:
        """What every vehicle shares this step: x̄ ``(12, 1)`` and ū per rotor ``(4, 1)``.

        Feedforward form: x̄/ū of the reference (the scalar controller's own arithmetic),
        the yaw-acceleration feedforward folded into ū; thesis form: x̄ = 0 but ψ̄ (its
        designed position is per vehicle), ū = hover. Advances the feedforward's memory
        (previous attitude and yaw rate): call once per step.
        """
        rpsi = rs[3]
        xbar, ubv = self.xbar_vec, self.ub_vec
        if self.form == "feedforward":
            bx, by, bz, bphi, bth, bvx, bvy, bvz, br, ub = self.ctrl._ff_bar(rs)
            bp, bq = self.ctrl.rate_ff(self.prev_att, bphi, bth, rs[7])
            self.prev_att = (bphi, bth)
            xbar[:, 0] = (bx, by, bz, bphi, bth, rpsi, bvx, bvy, bvz, bp, bq, br)
            ubv[:, 0] = ub
            prev, self.prev_yaw_rate = self.prev_yaw_rate, rs[7]
            if prev is not None:
                dz = self.ctrl.yaw_acc_ff(prev, rs[7])
                ubv[0::2, 0] += dz
                ubv[1::2, 0] -= dz
        else:
            xbar[:, 0] = 0.0
            xbar[5, 0] = rpsi
            ubv[:, 0] = float(self.ctrl._u_hover)
        return xbar, ubv

    def step(self, x: np.ndarray, rs: list) -> np.ndarray:
        """``u`` (4, N) for states ``x`` (12, N) and one shared reference (list of 11)."""
        rpsi = rs[3]
        e = self.e
        xt = e[:12]
        psi = x[State.YAW]
        s = self.s
        if self.scheduling == "measured_yaw":
            np.multiply(psi, _INV_TWO_PI, out=s)  # s = ψ mod 2π in [0, 2π); np.mod is slow
            np.floor(s, out=s)
            s *= -_TWO_PI
            s += psi
        else:
            s.fill(rpsi % _TWO_PI)
        if not self.equivariant:
            f = s * self.inv_spacing
            with np.errstate(invalid="ignore"):  # NaN: a vehicle already lost
                i = f.astype(np.intp)
            np.clip(i, 0, self.n_pts - 1, out=i)
            c = f - i
            changed = i != self.icache
            if changed.any():
                idx = np.flatnonzero(changed)
                ii = i[idx]
                self.gcache[:, :, idx] = self.ext_t[:, :, ii]
                self.icache[idx] = ii
        xbar, ubv = self.shared(rs)
        np.subtract(x, xbar, out=xt)
        if self.form == "thesis":
            # x̄ position as designed (interpolated over the grid)
            if self.equivariant:
                xt[0:3] -= self.xbar[0][:, None]
            else:
                xt[0:3] -= (self.xbar[i] + c[:, None] * self.dxbar[i]).T
        e[5] -= _TWO_PI * np.rint(e[5] * _INV_TWO_PI)  # shortest angle, [−π, π]
        e[12:16] = self.xa
        if self.equivariant:
            cs, ss = np.cos(s), np.sin(s)
            for a, b in ((0, 1), (6, 7), (12, 13)):
                ea = e[a].copy()
                e[a] *= cs
                e[a] += ss * e[b]
                e[b] *= cs
                e[b] -= ss * ea
            u = self.g0 @ e
            np.subtract(ubv, u, out=u)
        else:
            v = np.einsum("ijn,jn->in", self.gcache, e)
            u = v[:4]
            v[4:] *= c
            u += v[4:]
            np.subtract(ubv, u, out=u)
        pair = self.pair
        np.minimum(u[0:2], u[2:4], out=pair)
        lo = np.minimum(pair[0], pair[1], out=self.lo)
        np.maximum(u[0:2], u[2:4], out=pair)
        hi = np.maximum(pair[0], pair[1], out=self.hi)
        sat = np.less(lo, 0.0, out=self.saturated)
        sat |= hi > self.u_max
        np.maximum(u, 0.0, out=u)
        np.minimum(u, self.u_max, out=u)
        de = self.de
        rv = self.ref_vec
        rv[:, 0] = rs[0:3]
        np.subtract(rv, x[0:3], out=de[0:3])
        np.negative(e[5], out=de[3])  # ψ_ref − ψ, shortest: exactly −e[5] (rint is odd)
        if sat.any():
            de[:, sat] = 0.0
        de *= self.period_s
        self.xa += de
        return u


ENGINES = ("auto", "numba", "numpy")


def resolve_engine(engine: str = "auto") -> str:
    """The simulators' engine: ``"numba"`` or ``"numpy"`` (``"auto"``: numba when
    installed). An unknown name, or ``"numba"`` without numba, is a ValueError saying so."""
    from . import kernels

    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(ENGINES)}, not {engine!r}")
    if engine == "auto":
        return "numba" if kernels.available() else "numpy"
    if engine == "numba" and not kernels.available():
        raise ValueError("engine 'numba' needs numba: pip install 'spider-hil[fast]'")
    return engine


def _use_kernel(engine: str, kernel: str) -> bool:
    """Resolve ``engine``; for numba, compile/load and check the kernel (``"batch"`` or
    ``"scalar"``) before any clock starts. Under ``"auto"`` a kernel that fails to build
    or check falls back to numpy with a RuntimeWarning; asked for by name, it raises."""
    if resolve_engine(engine) != "numba":
        return False
    from . import kernels

    try:
        kernels.warm_up(kernel)
    except Exception as exc:  # numba's typing/lowering errors have many types
        if engine != "auto":
            raise
        warnings.warn(f"the compiled {kernel} kernel is unavailable ({exc}); using the "
                      "numpy engine", RuntimeWarning, stacklevel=3)
        return False
    return True


def simulate_batch(schedule: GainSchedule, trajectory, duration_s: float, *,
                   n_vehicles: int | None = None, x0=None, airframes=None, force_ned_n=None,
                   form: str = "feedforward", scheduling: str | None = None,
                   substeps: int = 1, store: bool = False, progress=None,
                   engine: str = "auto") -> BatchResult:
    """Closed-loop runs of N vehicles at once (vectorised over vehicles).

    Internally component-first (states ``(12, N)``): the numpy engine integrates with
    :class:`spider_hil.model.RowsRK4` (over :func:`spider_hil.model.dynamics_rows`, the
    array implementation behind :func:`spider_hil.model.dynamics`), the rotor forcing
    computed once per step.

    Parameters
    ----------
    schedule : GainSchedule
    trajectory : trajectory
        The reference all vehicles fly.
    duration_s : float
    n_vehicles : int, optional
        N; inferred from ``x0``/``airframes``/``force_ned_n`` if omitted.
    x0 : array_like, shape (N, 12) or (12,), optional
        Initial states; default at rest at the trajectory's start pose.
    airframes : Airframe or list of N Airframe, optional
        Plant airframes (default: the schedule's).
    force_ned_n : array_like, shape (N, 3) or (3,), optional
        Constant disturbance force per vehicle (N, NED).
    form, scheduling :
        As :func:`simulate`.
    substeps : int
        RK4 sub-steps per period.
    store : bool
        Keep full state/input histories (memory ``n × N × 16`` floats).
    progress : callable, optional
        Called as ``progress(k, n)`` every 100 steps.
    engine : {"auto", "numba", "numpy"}
        ``"numba"``: one compiled call a step (:mod:`spider_hil.kernels`, needs the
        ``fast`` extra); ``"numpy"``: vectorised numpy; ``"auto"``: numba when installed.
        Both agree to rounding.

    Returns
    -------
    BatchResult
    """
    if substeps < 1:
        raise ValueError("substeps must be >= 1")
    sizes = [len(np.atleast_2d(a)) for a in (x0, force_ned_n) if a is not None]
    if isinstance(airframes, list | tuple):
        sizes.append(len(airframes))
    if n_vehicles is None:
        n_vehicles = max(sizes) if sizes else 1
    nv = int(n_vehicles)
    if nv < 1 or any(s not in (1, nv) for s in sizes):
        raise ValueError(f"inconsistent vehicle counts {sizes} for n_vehicles={nv}")
    if airframes is None:
        afs = [schedule.airframe] * nv
    elif isinstance(airframes, Airframe):
        afs = [airframes] * nv
    else:
        afs = list(airframes) * (nv if len(airframes) == 1 else 1)
    # identical airframes: plain floats (fewer array operations in the dynamics)
    baf = afs[0] if all(a == afs[0] for a in afs) else _BatchAirframe(afs)
    pc = plant_constants(baf).tiled(nv)
    mass = np.broadcast_to(np.asarray(baf.mass_kg, dtype=float), (nv,))
    omega_sq_max = np.broadcast_to(np.asarray(baf.omega_sq_max, dtype=float), (nv,))
    taus = np.broadcast_to(np.asarray(baf.motor_tau_s, dtype=float), (nv,))
    period = schedule.period_s
    n = _check_duration(duration_s, period)
    if x0 is None:
        x_rows = np.tile(initial_state(trajectory.start_pose()), (nv, 1))
    else:
        x_rows = np.broadcast_to(np.asarray(x0, dtype=float), (nv, N_STATES))
    if not np.all(np.isfinite(x_rows)):
        raise ValueError("x0 has NaN or infinite entries")
    x = np.ascontiguousarray(x_rows.T)  # (12, N)
    force = (None if force_ned_n is None
             else np.broadcast_to(np.asarray(force_ned_n, dtype=float), (nv, 3)).T)  # (3, N)
    ctrl = _BatchController(schedule, form, scheduling, nv)
    compiled = _use_kernel(engine, "batch")  # after the arguments are known to be good
    ref_fn = trajectory.fast_ref
    sat_level = omega_sq_max * (1 - 1e-12)
    lagged = taus > 0.0
    lag, all_lagged = bool(np.any(lagged)), bool(np.all(lagged))
    if lag:
        with np.errstate(divide="ignore"):
            alpha = np.where(lagged,
                             1.0 - np.exp(-period / np.maximum(taus, 1e-300)),
                             1.0)[None, :]
    h = period / substeps
    refs = np.empty((n, N_REF))
    err_xy = np.empty((n, nv))
    err_z = np.empty((n, nv))
    cos_tilt_min = np.ones(nv)  # tilt = arccos(cos φ cos θ), taken at the end
    wmin = np.full(nv, np.inf)
    wmax = np.zeros(nv)
    sat_steps = np.zeros(nv)
    xs_log = np.empty((n, nv, N_STATES)) if store else None
    us_log = np.empty((n, nv, N_INPUTS)) if store else None
    if compiled:
        from . import kernels as bk

        # the arguments that stay the same every step, in batch_step's order — fresh
        # C-ordered writable copies: numba types a read-only (broadcast) array apart, and
        # each new type would compile inside the timed loop
        fixed = tuple(np.array(a, order="C") for a in (
            bk.constants_rows(pc, np.asarray(baf.ka, dtype=float), nv),
            np.zeros((3, nv)) if force is None else force,
            np.asarray(omega_sq_max, dtype=float), np.asarray(sat_level, dtype=float),
            np.broadcast_to(alpha[0], (nv,)) if lag else np.zeros(nv), lagged,
            np.zeros((1, 8, 16)) if ctrl.equivariant else ctrl.ext,
            ctrl.g0 if ctrl.equivariant else np.zeros((4, 16)), ctrl.xbar, ctrl.dxbar))
        flags = np.array([ctrl.equivariant, ctrl.form == "thesis",
                          ctrl.scheduling == "measured_yaw"])
        inv_spacing = 1.0 if ctrl.equivariant else ctrl.inv_spacing
        x = np.array(x, order="C")  # advanced in place
        w_lag = np.zeros((4, nv))
        u_k = np.empty((4, nv))
        t_start = time.perf_counter()
        for k in range(n):
            rs = ref_fn(k * period)
            refs[k] = rs
            if store:
                xs_log[k] = x.T
            xbar, ubv = ctrl.shared(rs)
            bk.batch_step(x, ctrl.xa, w_lag, u_k, *fixed, xbar.ravel(), ubv.ravel(),
                          np.asarray(rs), rs[3] % _TWO_PI, flags, ctrl.n_pts, inv_spacing,
                          period, ctrl.u_max, h, substeps, k, err_xy, err_z, cos_tilt_min,
                          wmin, wmax, sat_steps)
            if store:
                us_log[k] = u_k.T
            if progress is not None and k % 100 == 0:
                progress(k, n)
        wall = time.perf_counter() - t_start
    else:
        force_z = None if force is None else np.ascontiguousarray(force[2])
        acc_f = None if force is None else force / mass  # (3, N): F/m of model.dynamics
        umax = omega_sq_max[None, :] if np.ndim(baf.omega_sq_max) else float(baf.omega_sq_max)
        per_vehicle_umax = np.ndim(baf.omega_sq_max) > 0 or (
            float(baf.omega_sq_max) != ctrl.u_max)
        rk4 = RowsRK4((nv,), pc, acc_f)
        dxy = np.empty((2, nv))
        r_xy = np.empty((2, 1))
        w = None  # rotor speeds of the motor lag

        t_start = time.perf_counter()
        for k in range(n):
            rs = ref_fn(k * period)
            refs[k] = rs
            u = ctrl.step(x, rs)
            if per_vehicle_umax:
                np.minimum(u, umax, out=u)
                umin_k, umax_k = u.min(axis=0), u.max(axis=0)
            else:  # the controller's own clip; its pre-clip extremes, clipped the same way
                umin_k = np.minimum(np.maximum(ctrl.lo, 0.0, out=ctrl.lo), umax, out=ctrl.lo)
                umax_k = np.minimum(np.maximum(ctrl.hi, 0.0, out=ctrl.hi), umax, out=ctrl.hi)
            r_xy[:, 0] = rs[0:2]
            np.subtract(x[0:2], r_xy, out=dxy)
            dxy *= dxy
            np.add(dxy[0], dxy[1], out=err_xy[k])  # squared; the root is taken at the end
            np.subtract(x[2], rs[2], out=err_z[k])
            np.minimum(wmin, umin_k, out=wmin)
            np.maximum(wmax, umax_k, out=wmax)
            sat_steps += (umin_k <= 0.0) | (umax_k >= sat_level)
            if store:
                xs_log[k] = x.T
                us_log[k] = u.T
            if lag:
                wc = np.sqrt(u)
                if w is None:
                    w = wc
                wn = w + alpha * (wc - w)
                ua = (0.5 * (w + wn)) ** 2
                if not all_lagged:  # vehicles without a lag fly the command itself
                    ua = np.where(lagged, ua, u)
                w = wn
            else:
                ua = u
            x_prev = x
            x = rk4.step(x, ua, h, substeps)
            # tilt of the state at the step's start (from the first stage's cos φ, cos θ)
            np.minimum(cos_tilt_min, rk4.cos_tilt, out=cos_tilt_min)
            landed = ground_contact_rows(x_prev, x, ua, baf, force_z)
            if landed is not None:
                x = landed
            if progress is not None and k % 100 == 0:
                progress(k, n)
        wall = time.perf_counter() - t_start

    np.sqrt(err_xy, out=err_xy)
    x_final = np.ascontiguousarray(x.T)
    finite = np.all(np.isfinite(x_final), axis=1) & np.all(np.isfinite(err_xy), axis=0)
    return BatchResult(
        t=np.arange(n) * period, ref=refs, x=xs_log, u=us_log, err_xy_m=err_xy, err_z_m=err_z,
        tilt_max_rad=np.arccos(np.clip(cos_tilt_min, -1.0, 1.0)),
        omega_min_radps=np.sqrt(np.maximum(wmin, 0.0)),
        omega_max_radps=np.sqrt(wmax), saturation_s=sat_steps * period, x_final=x_final,
        finite=finite, wall_s=wall, trajectory=trajectory,
        engine="numba" if compiled else "numpy")


def monte_carlo(schedule: GainSchedule, trajectory, duration_s: float, n_vehicles: int, *,
                seed: int = 0, mass_rel: float = 0.1, inertia_rel: float = 0.1,
                ct_rel: float = 0.05, offset_m: float = 0.3, offset_yaw_rad: float = 0.2,
                force_n: float = 0.02, form: str = "feedforward",
                scheduling: str | None = None, x0=None, progress=None,
                engine: str = "auto"):
    """Monte Carlo over airframe uncertainty, initial offsets and constant disturbances.

    Each vehicle gets mass, inertias and thrust coefficient scaled by ``1 + U(−rel, rel)``,
    an initial position offset ``U(−offset_m, offset_m)`` per axis and yaw offset
    ``U(−offset_yaw_rad, offset_yaw_rad)`` from ``x0`` (default: at rest at the trajectory's
    start; never below the floor), and a constant force ``U(−force_n, force_n)`` per NED
    axis.

    Returns
    -------
    BatchResult
    """
    rng = np.random.default_rng(seed)
    base = schedule.airframe

    def scale(rel):
        return 1.0 + rng.uniform(-rel, rel, n_vehicles)

    ms, ixs, iys, izs, cts = (scale(mass_rel), scale(inertia_rel), scale(inertia_rel),
                              scale(inertia_rel), scale(ct_rel))
    afs = [base.model_copy(update={"mass_kg": base.mass_kg * ms[j],
                                   "ixx_kgm2": base.ixx_kgm2 * ixs[j],
                                   "iyy_kgm2": base.iyy_kgm2 * iys[j],
                                   "izz_kgm2": base.izz_kgm2 * izs[j],
                                   "ct": base.ct * cts[j]})
           for j in range(n_vehicles)]
    base_x = initial_state(trajectory.start_pose()) if x0 is None else np.asarray(x0, float)
    x0 = np.tile(base_x.reshape(N_STATES), (n_vehicles, 1))
    x0[:, 0:3] += rng.uniform(-offset_m, offset_m, (n_vehicles, 3))
    x0[:, State.YAW] += rng.uniform(-offset_yaw_rad, offset_yaw_rad, n_vehicles)
    x0[:, State.Z] = np.minimum(x0[:, State.Z], 0.0)
    force = rng.uniform(-force_n, force_n, (n_vehicles, 3))
    return simulate_batch(schedule, trajectory, duration_s, n_vehicles=n_vehicles, x0=x0,
                          airframes=afs, force_ned_n=force, form=form, scheduling=scheduling,
                          progress=progress, engine=engine)
