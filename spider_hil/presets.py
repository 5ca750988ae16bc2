"""The thesis's six published designs as named presets (docs/design.md §1)."""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

__all__ = ["DesignPreset", "PRESETS", "get_preset"]

_Z6 = [0.0] * 6
_Z3 = [0.0] * 3
_Z12 = [0.0] * 12


class DesignPreset(BaseModel):
    """One design of the thesis: diagonal weights and the linearisation point.

    Attributes
    ----------
    name : str
    q_diag : list of 16 float
        Diagonal of Q (12 states, then the integrators of x, y, z, ψ).
    r_diag : list of 4 float
        Diagonal of R (per (rad²/s²)²).
    yaw_rad : float
        Linearisation yaw (rad); the thesis uses π/6.
    position_ned_m : tuple of 3 float
        Linearisation position (m, NED); the thesis uses (2, 2, −2).
    description : str
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    name: str
    q_diag: tuple[float, ...] = Field(min_length=16, max_length=16)
    r_diag: tuple[float, ...] = Field(min_length=4, max_length=4)
    yaw_rad: float = math.pi / 6
    position_ned_m: tuple[float, float, float] = (2.0, 2.0, -2.0)
    description: str = ""

    @property
    def Q(self) -> np.ndarray:
        """Q (16×16)."""
        return np.diag(self.q_diag)

    @property
    def R(self) -> np.ndarray:
        """R (4×4)."""
        return np.diag(self.r_diag)


def _p(name, q, r, desc):
    return DesignPreset(name=name, q_diag=tuple(q), r_diag=(r,) * 4, description=desc)


PRESETS: dict[str, DesignPreset] = {
    p.name: p
    for p in (
        _p("step-1", _Z12 + [100.0] * 4, 0.01, "integrators only, slow (needs ~200 s)"),
        _p("step-2", _Z6 + [1e5, 1e5, 1e3] + _Z3 + [1e4, 1e4, 1e6, 1e6], 0.01,
           "velocity penalties, moderate integrator weights"),
        _p("step-3", _Z6 + [1e6, 1e6, 1e4] + _Z3 + [1e4, 1e4, 1e6, 1e6], 0.001,
           "heavier velocity penalties, cheaper inputs"),
        _p("step-4", _Z6 + [1e6, 1e6, 1e4] + _Z3 + [1e6, 1e6, 1e8, 1e8], 0.001,
           "the thesis's final step design"),
        _p("schedule", _Z12 + [1e6, 1e6, 1e8, 1e8], 0.001,
           "gain-schedule design without velocity penalties"),
        _p("schedule-penalties", _Z6 + [1e6, 1e6, 1e4] + _Z3 + [1e6, 1e6, 1e8, 1e8], 0.001,
           "gain-schedule design with velocity penalties (same weights as step-4)"),
    )
}


def get_preset(name: str) -> DesignPreset:
    """Look a preset up by name, with an error that lists the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}") from None
