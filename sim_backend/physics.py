"""Scalar fast path of :func:`spider_hil.model.plant_step` for one vehicle.

The dynamics are :func:`spider_hil.model.dynamics_scalar` (the one source of truth); this
module only strings it into the same RK4, rotor-limit, motor-lag and ground-contact steps as
:func:`spider_hil.model.plant_step`, on plain floats (about 5× faster for one vehicle). A
test checks both agree to 1e-12 on random states, with and without motor lag and ground
contact.
"""

from __future__ import annotations

import math

import numpy as np

from spider_hil.airframe import ROLLING_SPIDER, Airframe
from spider_hil.model import PlantConstants, dynamics_scalar, plant_step

__all__ = ["ScalarPhysics", "ReferencePhysics", "make_physics"]


class ScalarPhysics:
    """One-vehicle plant step on Python floats.

    Parameters
    ----------
    af : Airframe
    substeps : int
        RK4 sub-steps per step (≥ 1).
    """

    def __init__(self, af: Airframe = ROLLING_SPIDER, substeps: int = 1):
        self.af = af
        self.c = PlantConstants(af)
        self.substeps = int(substeps)
        self.u_max = af.omega_sq_max
        self.tau_s = af.motor_tau_s
        self.ka = af.ka
        self.mg = af.mass_kg * af.g_mps2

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
        c = self.c
        h = dt_s / self.substeps
        xs = x
        f = dynamics_scalar
        hh = 0.5 * h
        h6 = h / 6.0
        for _ in range(self.substeps):
            k1 = f(xs, u, c, fx, fy, fz)
            k2 = f(_axpy(xs, hh, k1), u, c, fx, fy, fz)
            k3 = f(_axpy(xs, hh, k2), u, c, fx, fy, fz)
            k4 = f(_axpy(xs, h, k3), u, c, fx, fy, fz)
            xs = _rk4_sum(xs, h6, k1, k2, k3, k4)
        # ground contact, as spider_hil.model.ground_contact
        thrust = self.ka * (u[0] + u[1] + u[2] + u[3])
        weight = self.mg + fz
        stays = x[2] >= -1e-9 and thrust <= weight
        if stays or xs[2] > 0.0:
            src = x if stays else xs
            xs = [src[0], src[1], 0.0, 0.0, 0.0, src[5], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        return xs, wn


def _axpy(x, a: float, k) -> list:
    """``x + a k`` for 12-vectors (unrolled: the hot path)."""
    x0, x1, x2, x3, x4, x5, x6, x7, x8, x9, x10, x11 = x
    k0, k1, k2, k3, k4, k5, k6, k7, k8, k9, k10, k11 = k
    return [x0 + a * k0, x1 + a * k1, x2 + a * k2, x3 + a * k3, x4 + a * k4, x5 + a * k5,
            x6 + a * k6, x7 + a * k7, x8 + a * k8, x9 + a * k9, x10 + a * k10, x11 + a * k11]


def _rk4_sum(x, h6: float, k1, k2, k3, k4) -> list:
    """``x + h/6 (k1 + 2 k2 + 2 k3 + k4)``, in :func:`spider_hil.model.rk4_step`'s order."""
    return [a + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
            for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True)]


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
    """``"fast"`` → :class:`ScalarPhysics`, ``"reference"`` → :class:`ReferencePhysics`."""
    if kind == "fast":
        return ScalarPhysics(af, substeps)
    if kind == "reference":
        return ReferencePhysics(af, substeps)
    raise ValueError(f"unknown physics {kind!r} (fast or reference)")
