"""Scalar fast path of :func:`spider_hil.model.plant_step` for one vehicle.

The physics are :mod:`spider_hil.model`'s scalar functions — the vector field
(:func:`~spider_hil.model.dynamics_scalar`), the RK4 (:func:`~spider_hil.model.rk4_scalar`)
and the floor (:func:`~spider_hil.model.ground_contact_scalar`), the very functions the
offline simulator runs and numba compiles; this module adds only the plant's rotor limits
and motor lag, on plain floats (about 5× faster for one vehicle than the array
:func:`~spider_hil.model.plant_step`). tests/test_plant_physics.py checks the two agree to
1e-12 on random states, with and without motor lag and ground contact.
"""

from __future__ import annotations

import math

import numpy as np

from spider_hil.airframe import ROLLING_SPIDER, Airframe
from spider_hil.model import PlantConstants, ground_contact_scalar, plant_step, rk4_scalar

__all__ = ["ScalarPhysics", "ReferencePhysics", "make_physics"]


class ScalarPhysics:
    """One-vehicle plant step on Python floats.

    Parameters
    ----------
    af : Airframe
    substeps : int
        RK4 sub-steps per step (≥ 1).
    compiled : bool
        Run :func:`spider_hil.kernels.rk4_scalar` (numba) in place of the interpreted
        :func:`spider_hil.model.rk4_scalar`: the same function, compiled (bit for bit here:
        tests/test_plant_physics.py); ValueError without numba.
    """

    def __init__(self, af: Airframe = ROLLING_SPIDER, substeps: int = 1,
                 compiled: bool = False):
        self.af = af
        self.c = PlantConstants(af)
        self.substeps = int(substeps)
        self._rk4, self._rk4_c = rk4_scalar, self.c
        if compiled:
            from spider_hil import kernels

            if not kernels.available():
                raise ValueError("physics 'compiled' needs numba (pip install "
                                 "'spider-hil[fast]'); 'fast' runs the same RK4 interpreted")
            kernels.warm_up("scalar")  # compiled or loaded from its cache, and checked
            self._rk4, self._rk4_c = kernels.rk4_scalar, kernels.constants(self.c)
        self.u_max = af.omega_sq_max
        self.tau_s = af.motor_tau_s
        self.ka = af.ka
        self.mass = af.mass_kg
        self.g = af.g_mps2

    def step(self, x: list, u_cmd, dt_s: float, force_ned_n=(0.0, 0.0, 0.0),
             omega_radps: list | None = None) -> tuple[list, list]:
        """:func:`spider_hil.model.plant_step` for one vehicle.

        Parameters
        ----------
        x : list of 12 float
            State (not modified).
        u_cmd : sequence of 4 float
            Commanded ω² (rad²/s²); clipped to ``[0, ω_max²]``.
        dt_s : float
            Step (s).
        force_ned_n : sequence of 3 float
            External force (N, NED), constant over the step.
        omega_radps : list of 4 float, optional
            Rotor speeds before the step (motor-lag state).

        Returns
        -------
        x_next : list of 12 float
        omega_next_radps : list of 4 float
        """
        umax = self.u_max
        u1, u2, u3, u4 = u_cmd
        uc = [0.0 if u1 < 0.0 else (umax if u1 > umax else float(u1)),
              0.0 if u2 < 0.0 else (umax if u2 > umax else float(u2)),
              0.0 if u3 < 0.0 else (umax if u3 > umax else float(u3)),
              0.0 if u4 < 0.0 else (umax if u4 > umax else float(u4))]
        sq = math.sqrt
        wc = [sq(uc[0]), sq(uc[1]), sq(uc[2]), sq(uc[3])]
        if self.tau_s > 0.0 and omega_radps is not None:
            alpha = 1.0 - math.exp(-dt_s / self.tau_s)
            wn = [w + alpha * (c - w) for w, c in zip(omega_radps, wc, strict=True)]
            u = [(0.5 * (w + n)) ** 2 for w, n in zip(omega_radps, wn, strict=True)]
        else:
            wn = wc
            u = uc
        fx, fy, fz = force_ned_n
        fx, fy, fz = float(fx), float(fy), float(fz)
        xs = self._rk4(tuple(x), tuple(u), self._rk4_c, dt_s / self.substeps, self.substeps,
                       fx, fy, fz)
        xs = ground_contact_scalar(x, xs, u, self.ka, self.mass, self.g, fz)
        return list(xs), wn


class ReferencePhysics:
    """The same interface over :func:`spider_hil.model.plant_step` itself (numpy)."""

    def __init__(self, af: Airframe = ROLLING_SPIDER, substeps: int = 1):
        self.af = af
        self.substeps = int(substeps)

    def step(self, x, u_cmd, dt_s, force_ned_n=(0.0, 0.0, 0.0), omega_radps=None):
        xn, wn = plant_step(np.asarray(x, dtype=float), np.asarray(u_cmd, dtype=float), dt_s,
                            self.af, self.substeps, np.asarray(force_ned_n, dtype=float),
                            None if omega_radps is None else np.asarray(omega_radps))
        return xn.tolist(), np.asarray(wn, dtype=float).tolist()


def make_physics(kind: str, af: Airframe = ROLLING_SPIDER, substeps: int = 1):
    """``"fast"`` → :class:`ScalarPhysics`, ``"compiled"`` → the same with its RK4
    compiled (numba: :func:`spider_hil.kernels.rk4_scalar`, bit for bit the interpreted
    one), ``"reference"`` → :class:`ReferencePhysics`."""
    if kind in ("fast", "compiled"):
        return ScalarPhysics(af, substeps, compiled=kind == "compiled")
    if kind == "reference":
        return ReferencePhysics(af, substeps)
    raise ValueError(f"unknown physics {kind!r} (fast, compiled or reference)")
