"""The simulators' hot loops compiled with numba (optional: ``spider-hil[fast]``).

- :func:`batch_step` — :func:`spider_hil.sim.simulate_batch` with ``engine="numba"`` (the
  default ``"auto"`` when numba is installed) runs one control period of every vehicle in
  one call: the per-vehicle part of the tracking law, the rotor limits and motor lag, RK4,
  the floor and the metrics. What all vehicles share (the reference, the feedforward x̄
  and ū) is still computed once a step in Python by
  :meth:`spider_hil.sim._BatchController.shared`, so both engines take it from one place.
- :func:`rk4_scalar` — :func:`spider_hil.sim.simulate`'s plant step (the controller stays
  interpreted: it is the service's code).

Both fly :mod:`spider_hil.model`'s own scalar physics, compiled: the vector field
(:func:`~spider_hil.model.dynamics_scalar`), the RK4 (:func:`~spider_hil.model.rk4_scalar`)
and the floor (:func:`~spider_hil.model.ground_contact_scalar`) each have one scalar
source, which the interpreted single run and the software plant run as it is.

Why: the numpy batch is bound by numpy's per-call overhead (~190 calls a step) and
scalar-libm sin/cos, the interpreted single run by Python's float arithmetic; compiled,
only the sin/cos are left (``python -m bench core`` and ``python -m bench instructions``
measure both engines). Results: the single run is bit for bit the interpreted one here;
the batch agrees with the numpy engine to rounding (tests: 1e-9 m with offsets, forces,
per-vehicle airframes, motor lag, take-off; saturation alike).

Compiled code is cached (``cache=True``: the physics next to ``model.py``, the batch
next to this file); the first call in a fresh install compiles for a few seconds.
:func:`warm_up` does that outside any timed region and checks the kernels against the
interpreted physics: numba's cache tracks a function's own file only, so after an edit of
:mod:`spider_hil.model` a stale batch kernel (which holds a compiled copy of the physics)
is recompiled, not flown.
"""

from __future__ import annotations

import math
import types
from collections import namedtuple

import numpy as np

from .model import dynamics_scalar, ground_contact_scalar
from .model import rk4_scalar as _model_rk4_scalar

try:  # optional dependency
    import numba
except ImportError:  # pragma: no cover - exercised where numba is absent
    numba = None

__all__ = ["available", "batch_step", "rk4_scalar", "constants", "constants_rows", "warm_up",
           "N_CONST_ROWS"]

_TWO_PI = 2.0 * math.pi
_INV_TWO_PI = 1.0 / _TWO_PI

#: the PlantConstants float fields dynamics_scalar reads, as a numba-friendly named tuple
_Consts = namedtuple("_Consts", "ka_m kad_ixx kad_iyy km_izz g a_p a_q a_r m")
#: rows of the per-vehicle constants array: the 9 fields above, then ka (N per rad²/s²)
N_CONST_ROWS = len(_Consts._fields) + 1


def available() -> bool:
    """numba is importable (``pip install 'spider-hil[fast]'``)."""
    return numba is not None


def constants_rows(pc, ka, n: int) -> np.ndarray:
    """Per-vehicle constants ``(10, n)``: PlantConstants' float fields, then ``ka``.

    Parameters
    ----------
    pc : PlantConstants
        Floats or ``(n,)`` arrays.
    ka : float or ndarray, shape (n,)
        Thrust coefficient (N per rad²/s²), for the floor's thrust-versus-weight rule.
    n : int
    """
    rows = [getattr(pc, f) for f in _Consts._fields] + [ka]
    return np.ascontiguousarray(np.array([np.broadcast_to(np.asarray(r, float), (n,))
                                          for r in rows]))


def _bound(fn, **compiled):
    """``fn``'s own code with some of the functions it calls (its globals) replaced by
    their compiled versions: how one interpreted source becomes a kernel (numba resolves a
    function's globals when it compiles it, and a plain Python callee does not compile)."""
    g = dict(fn.__globals__)
    g.update(compiled)
    f = types.FunctionType(fn.__code__, g, fn.__name__, fn.__defaults__, fn.__closure__)
    f.__qualname__, f.__module__, f.__doc__ = fn.__qualname__, fn.__module__, fn.__doc__
    return f


if numba is not None:
    # The physics are spider_hil.model's own scalar functions, compiled: the vector field,
    # the RK4 and the floor each have one scalar source, interpreted elsewhere (simulate,
    # the software plant) and compiled here. Their caches live next to model.py and follow
    # its edits; batch_step's cache (next to this file) holds copies of them, which
    # warm_up checks against the interpreted functions.
    _dyn = numba.njit(cache=True, inline="always")(dynamics_scalar)
    _floor = numba.njit(cache=True, inline="always")(ground_contact_scalar)
    #: One plant step of the single-vehicle simulator, compiled:
    #: :func:`spider_hil.model.rk4_scalar` itself (same signature; ``c`` is
    #: :func:`constants` of the airframe, ``x`` and ``u`` tuples of floats). Bit for bit
    #: the interpreted function here (tests/test_sim.py).
    rk4_scalar = numba.njit(cache=True)(_bound(_model_rk4_scalar, dynamics_scalar=_dyn))
    # the same function inlined into batch_step (a call per vehicle costs it ~5 % of its
    # instructions: python -m bench instructions)
    _rk4 = numba.njit(inline="always")(_bound(_model_rk4_scalar, dynamics_scalar=_dyn))

    @numba.njit(cache=True)
    def batch_step(x, xa, w, u_out, cs, force, umax_plant, sat_level, alpha, lagged, gext, g0,
                   xbar_pos, dxbar_pos, xbar_sh, ubv, ref, s_ref, flags, n_pts, inv_spacing,
                   period, u_max, h, substeps, k, err_xy, err_z, cos_tilt_min, wmin, wmax,
                   sat_steps):
        """One control period for every vehicle (states advanced in place).

        The controller part is a copy of
        :meth:`spider_hil.controller.TrackingController.step_list`'s per-vehicle law for
        speed (a compiled loop cannot call the interpreted controller): kept equal by
        tests/test_sim.py::test_batch_equals_single_runs,
        ::test_batch_with_equivariant_and_reference_scheduling and
        ::test_numba_engine_equals_numpy_engine. The physics are the model's own scalar
        functions, compiled.

        Parameters
        ----------
        x : ndarray, shape (12, N)
            States, component first; overwritten with the states one period later.
        xa : ndarray, shape (4, N)
            Controller integrators; updated (anti-windup as the scalar controller).
        w : ndarray, shape (4, N)
            Rotor speeds of the motor lag (rad/s); used and updated where ``lagged``.
        u_out : ndarray, shape (4, N)
            Written with the ω² command after the plant's limits (rad²/s²).
        cs : ndarray, shape (10, N)
            :func:`constants_rows`.
        force : ndarray, shape (3, N)
            Constant external force (N, NED).
        umax_plant, sat_level, alpha : ndarray, shape (N,)
            Plant ω² limit, the level counted as saturated, motor-lag blend per period.
        lagged : ndarray of bool, shape (N,)
            The vehicle's motor has a lag (``motor_tau_s > 0``).
        gext : ndarray, shape (P, 8, 16)
            Table gains ``[G_i; G_{i+1} − G_i]`` with ``G = [K1, −K2]``.
        g0 : ndarray, shape (4, 16)
            The equivariant schedule's gain at ψ = 0.
        xbar_pos, dxbar_pos : ndarray, shape (P, 3)
            Designed x̄ position per grid point and its difference to the next.
        xbar_sh : ndarray, shape (12,)
            The shared x̄ of this step (thesis form: zeros but ψ̄).
        ubv : ndarray, shape (4,)
            ū per rotor (yaw-acceleration feedforward included).
        ref : ndarray, shape (11,)
            This step's reference (Ref order).
        s_ref : float
            Reference yaw mod 2π (the scheduling variable when not measured).
        flags : ndarray of bool, shape (3,)
            ``[equivariant, thesis form, measured-yaw scheduling]``.
        n_pts : int
        inv_spacing, period, u_max, h : float
            1/grid spacing (1/rad), T (s), the controller's ω² limit, RK4 step (s).
        substeps : int
        k : int
            Step index (row of ``err_xy``/``err_z``).
        err_xy, err_z : ndarray, shape (n, N)
            Squared horizontal error and vertical error, row ``k`` written.
        cos_tilt_min, wmin, wmax, sat_steps : ndarray, shape (N,)
            Running metrics, updated.
        """
        equivariant, thesis, measured = flags[0], flags[1], flags[2]
        n = x.shape[1]
        # numba checks no bounds: every shape the loop relies on, once
        if (x.shape[0] != 12 or xa.shape != (4, n) or w.shape != (4, n)
                or u_out.shape != (4, n) or cs.shape != (N_CONST_ROWS, n)
                or force.shape != (3, n) or umax_plant.shape[0] != n
                or sat_level.shape[0] != n or alpha.shape[0] != n or lagged.shape[0] != n
                or cos_tilt_min.shape[0] != n or wmin.shape[0] != n or wmax.shape[0] != n
                or sat_steps.shape[0] != n or err_xy.shape[1] != n or err_z.shape[1] != n
                or not 0 <= k < min(err_xy.shape[0], err_z.shape[0])
                or xbar_sh.shape[0] != 12 or ubv.shape[0] != 4 or ref.shape[0] < 4
                or flags.shape[0] != 3 or substeps < 1 or n_pts < 1
                or g0.shape != (4, 16) or gext.shape[1:] != (8, 16)
                or (not equivariant and gext.shape[0] < n_pts)
                or xbar_pos.shape[0] < (1 if equivariant else n_pts)
                or dxbar_pos.shape[0] < (1 if equivariant else n_pts)):
            raise ValueError("batch_step: inconsistent array shapes")
        e = np.empty(16)
        u = np.empty(4)
        for j in range(n):
            x0, x1, x2, x3, x4, x5 = x[0, j], x[1, j], x[2, j], x[3, j], x[4, j], x[5, j]
            xs = (x0, x1, x2, x3, x4, x5, x[6, j], x[7, j], x[8, j], x[9, j], x[10, j],
                  x[11, j])
            # ---- controller (TrackingController's law, per vehicle)
            if measured:
                s = np.floor(x5 * _INV_TWO_PI) * -_TWO_PI + x5  # a float, as numpy's
            else:
                s = s_ref
            i = 0
            c = 0.0
            if not equivariant:
                f = s * inv_spacing
                if not f >= 0.0:  # NaN: a vehicle already lost (its outputs are NaN)
                    f = 0.0
                i = int(f) if f < n_pts else n_pts - 1
                c = f - i
            for m in range(12):
                e[m] = xs[m] - xbar_sh[m]
            if thesis:
                if equivariant:
                    for m in range(3):
                        e[m] -= xbar_pos[0, m]
                else:
                    for m in range(3):
                        e[m] -= xbar_pos[i, m] + c * dxbar_pos[i, m]
            e[5] -= _TWO_PI * np.rint(e[5] * _INV_TWO_PI)
            for m in range(4):
                e[12 + m] = xa[m, j]
            if equivariant:
                cz, sz = math.cos(s), math.sin(s)
                for a in (0, 6, 12):
                    ea, eb = e[a], e[a + 1]
                    e[a] = ea * cz + sz * eb
                    e[a + 1] = eb * cz - sz * ea
                for r in range(4):
                    acc = 0.0
                    for m in range(16):
                        acc += g0[r, m] * e[m]
                    u[r] = ubv[r] - acc
            else:
                for r in range(4):
                    acc = 0.0
                    dacc = 0.0
                    for m in range(16):
                        acc += gext[i, r, m] * e[m]
                        dacc += gext[i, r + 4, m] * e[m]
                    u[r] = ubv[r] - (acc + dacc * c)
            lo = min(min(u[0], u[1]), min(u[2], u[3]))
            hi = max(max(u[0], u[1]), max(u[2], u[3]))
            sat = lo < 0.0 or hi > u_max
            umx = min(u_max, umax_plant[j])
            for r in range(4):
                u[r] = min(max(u[r], 0.0), umx)
                u_out[r, j] = u[r]
            if not sat:
                xa[0, j] += (ref[0] - x0) * period
                xa[1, j] += (ref[1] - x1) * period
                xa[2, j] += (ref[2] - x2) * period
                xa[3, j] += -e[5] * period
            # ---- metrics of the state at the step's start
            dx, dy = x0 - ref[0], x1 - ref[1]
            err_xy[k, j] = dx * dx + dy * dy
            err_z[k, j] = x2 - ref[2]
            # running extremes propagate NaN like numpy's minimum/maximum (a lost vehicle
            # reports NaN metrics on both engines)
            ct = math.cos(x3) * math.cos(x4)
            if ct < cos_tilt_min[j] or ct != ct:
                cos_tilt_min[j] = ct
            ulo = min(min(u[0], u[1]), min(u[2], u[3]))
            uhi = max(max(u[0], u[1]), max(u[2], u[3]))
            if u[0] != u[0] or u[1] != u[1] or u[2] != u[2] or u[3] != u[3]:
                ulo = uhi = math.nan
            if ulo < wmin[j] or ulo != ulo:
                wmin[j] = ulo
            if uhi > wmax[j] or uhi != uhi:
                wmax[j] = uhi
            if ulo <= 0.0 or uhi >= sat_level[j]:
                sat_steps[j] += 1.0
            # ---- plant: motor lag, RK4, floor
            if lagged[j]:
                aj = alpha[j]
                for r in range(4):
                    wc = math.sqrt(u[r])
                    if k == 0:  # the lag starts at the first command
                        w[r, j] = wc
                    wn = w[r, j] + aj * (wc - w[r, j])
                    u[r] = (0.5 * (w[r, j] + wn)) ** 2
                    w[r, j] = wn
            ut = (u[0], u[1], u[2], u[3])
            cj = _Consts(cs[0, j], cs[1, j], cs[2, j], cs[3, j], cs[4, j], cs[5, j],
                         cs[6, j], cs[7, j], cs[8, j])
            fx, fy, fz = force[0, j], force[1, j], force[2, j]
            xn = _rk4(xs, ut, cj, h, substeps, fx, fy, fz)
            xn = _floor(xs, xn, ut, cs[9, j], cs[8, j], cs[4, j], fz)
            for m in range(12):
                x[m, j] = xn[m]
else:  # pragma: no cover - exercised where numba is absent
    batch_step = rk4_scalar = None


def constants(pc) -> tuple:
    """The float fields of a :class:`~spider_hil.model.PlantConstants` as the named tuple
    the compiled kernels take."""
    return _Consts(*(float(getattr(pc, f)) for f in _Consts._fields))


_FORCE_PROBE_N = (0.01, -0.02, 0.03)


def _probe(kernel: str) -> tuple[np.ndarray, np.ndarray]:
    """One period of a tumbling vehicle under a force by a compiled kernel — ``"batch"``:
    :func:`batch_step` with zero gains (``u = ū`` open loop), beside a second vehicle that
    sinks through the floor; ``"scalar"``: :func:`rk4_scalar` — and by the interpreted
    :func:`spider_hil.model.rk4_scalar` and :func:`spider_hil.model.ground_contact_scalar`:
    ``(kernel, reference)``."""
    from . import model

    c = model.PlantConstants()
    af = model.ROLLING_SPIDER
    u_sq = (3.3e6, 3.7e6, 3.4e6, 3.6e6)
    x0 = (0.1, -0.2, -1.5, 0.3, -0.2, 1.0, 0.5, -0.4, 0.2, 2.0, -1.5, 0.7)
    want = np.array(model.rk4_scalar(x0, u_sq, c, 0.005, 1, *_FORCE_PROBE_N))
    if kernel == "scalar":
        return np.array(rk4_scalar(x0, u_sq, constants(c), 0.005, 1, *_FORCE_PROBE_N)), want
    x1 = (0.2, 0.3, -0.001, 0.1, 0.1, 0.5, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0)  # ends below z = 0
    sunk = model.ground_contact_scalar(
        x1, model.rk4_scalar(x1, u_sq, c, 0.005, 1, *_FORCE_PROBE_N), u_sq, af.ka,
        af.mass_kg, af.g_mps2, _FORCE_PROBE_N[2])
    want = np.stack([want, np.array(sunk)], axis=1)
    z = np.zeros
    x = np.array([x0, x1]).T.copy()
    big = np.full(2, 1e12)
    batch_step(x, z((4, 2)), z((4, 2)), z((4, 2)), constants_rows(c, af.ka, 2),
               np.tile(np.array(_FORCE_PROBE_N).reshape(3, 1), (1, 2)), big, big.copy(),
               z(2), np.zeros(2, dtype=np.bool_), z((1, 8, 16)), z((4, 16)), z((1, 3)),
               z((1, 3)), z(12), np.array(u_sq), z(11), 0.0, np.zeros(3, dtype=np.bool_), 1,
               1.0, 0.005, 1e12, 0.005, 1, 1, z((2, 2)), z((2, 2)), np.ones(2), np.ones(2),
               np.ones(2), z(2))
    return x, want


def _matches_interpreted_physics(kernel: str) -> bool:
    """The compiled kernel flies :func:`~spider_hil.model.dynamics_scalar` as it is now
    (numba's cache tracks this file only: a kernel compiled before an edit of the model
    would otherwise be loaded with the old physics inlined)."""
    got, want = _probe(kernel)
    return bool(np.allclose(got, want, rtol=1e-12, atol=1e-12))


def warm_up(kernel: str = "batch") -> None:
    """Compile (or load from the cache) one kernel (``"batch"``: :func:`batch_step`,
    ``"scalar"``: :func:`rk4_scalar`) and check it against the interpreted physics,
    recompiling a stale cache entry, so that the first real call neither pays for
    compiling nor flies an old model. A kernel that still disagrees is a RuntimeError."""
    if numba is None:
        raise RuntimeError("numba is not installed: pip install 'spider-hil[fast]'")
    if kernel in _checked:
        return
    if not _matches_interpreted_physics(kernel):
        (batch_step if kernel == "batch" else rk4_scalar).recompile()
        if not _matches_interpreted_physics(kernel):
            raise RuntimeError(f"the compiled {kernel} kernel disagrees with "
                               "spider_hil.model.dynamics_scalar")
    _checked.add(kernel)


_checked: set[str] = set()
