"""The in-memory gain schedule: what the controller interpolates (docs/design.md §3).

A :class:`GainSchedule` is plain arrays, validated on construction. Gain-table *files*
(:mod:`spider_hil.gaintable`) load into one; the controller (:mod:`spider_hil.controller`)
consumes one. Two kinds:

``grid``
    Designs on a uniform yaw grid ``ψ_i = i Δ``, ``i = 0 … N−1``, ``N Δ = 2π``; linear
    interpolation with wrap-around (``ψ_N ≡ 2π`` is ``ψ_0``).
``equivariant``
    One design at ψ = 0 (``N = 1``), valid for equal x/y weights:
    ``K(ψ) = K(0) · T(ψ)⁻¹`` with ``T(ψ)`` rotating the (x, y), (ẋ, ẏ) and (∫x, ∫y) pairs
    by ψ — exact, no interpolation error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .airframe import ROLLING_SPIDER, Airframe
from .conventions import N_INPUTS, N_OUTPUTS, N_STATES, SAMPLE_TIME_S

__all__ = ["GainSchedule", "ScheduleKind", "SchedulingVariable"]

ScheduleKind = Literal["grid", "equivariant"]
#: What indexes the schedule at run time: the measured yaw (thesis) or the reference yaw.
SchedulingVariable = Literal["measured_yaw", "reference_yaw"]


@dataclass(frozen=True)
class GainSchedule:
    """Gains over the yaw circle.

    Attributes
    ----------
    kind : {"grid", "equivariant"}
    psi_grid_rad : ndarray, shape (N,)
        ``i Δ`` for ``grid`` (ascending, uniform, covering [0, 2π)); ``[0.0]`` for
        ``equivariant``.
    K1 : ndarray, shape (N, 4, 12)
    K2 : ndarray, shape (N, 4, 4)
        Thesis sign convention: ``u = ū − K1 (x − x̄) + K2 xa``, ``xa += T (r − y)``.
    x_bar : ndarray, shape (N, 12)
        Design equilibria (position as designed, yaw ``ψ_i``).
    u_bar : ndarray, shape (4,)
        Hover ω² (rad²/s²).
    period_s : float
        Sample time T (s).
    airframe : Airframe
        The airframe the gains were designed for.
    scheduling : {"measured_yaw", "reference_yaw"}
        The default scheduling variable recorded by the table's spec.
    spectral_radius : ndarray, shape (N,)
        Closed-loop spectral radius per grid point.
    table_id : str
        Name of the table (e.g. its spec's stem).
    sha256 : str
        Checksum of the table file it came from ("" if built in memory).
    """

    kind: ScheduleKind
    psi_grid_rad: np.ndarray
    K1: np.ndarray
    K2: np.ndarray
    x_bar: np.ndarray
    u_bar: np.ndarray
    period_s: float = SAMPLE_TIME_S
    airframe: Airframe = ROLLING_SPIDER
    scheduling: SchedulingVariable = "measured_yaw"
    spectral_radius: np.ndarray = field(default_factory=lambda: np.zeros(0))
    table_id: str = ""
    sha256: str = ""

    def __post_init__(self) -> None:
        n = self.psi_grid_rad.shape[0] if self.psi_grid_rad.ndim == 1 else -1
        if n < 1:
            raise ValueError("psi_grid_rad must be a non-empty 1-D array")
        expect = {"K1": (n, N_INPUTS, N_STATES), "K2": (n, N_INPUTS, N_OUTPUTS),
                  "x_bar": (n, N_STATES), "u_bar": (N_INPUTS,)}
        for name, shape in expect.items():
            arr = getattr(self, name)
            if arr.shape != shape:
                raise ValueError(f"{name} has shape {arr.shape}, expected {shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} has NaN or infinite entries")
        if self.kind == "equivariant":
            if n != 1 or self.psi_grid_rad[0] != 0.0:
                raise ValueError("an equivariant schedule holds exactly one design, at yaw 0")
        elif self.kind == "grid":
            spacing = 2.0 * math.pi / n
            want = np.arange(n) * spacing
            if not np.allclose(self.psi_grid_rad, want, rtol=0.0, atol=1e-9):
                raise ValueError(
                    f"yaw grid must be uniform over [0, 2π): expected {n} points spaced "
                    f"{spacing:.6g} rad starting at 0")
        else:
            raise ValueError(f"unknown schedule kind {self.kind!r}")
        if not self.period_s > 0:
            raise ValueError("period_s must be > 0")

    @property
    def n_points(self) -> int:
        """Number of designs N."""
        return int(self.psi_grid_rad.shape[0])

    @property
    def spacing_rad(self) -> float:
        """Grid spacing Δ (rad); 0 for ``equivariant``."""
        return 2.0 * math.pi / self.n_points if self.kind == "grid" else 0.0
