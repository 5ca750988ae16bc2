"""Airframe parameters of the Rolling Spider (SPEC §2) as a frozen, validated model."""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field, computed_field

__all__ = ["Airframe", "ROLLING_SPIDER", "MOTOR_CMD_MAX", "OMEGA_SQ_PER_CMD"]

#: Real drone: the educational firmware's ``motors_speed`` range is 0…500 (SPEC §9).
MOTOR_CMD_MAX = 500
#: Real drone: ω² = 13840.8 · cmd (rad²/s² per command unit, SPEC §9).
OMEGA_SQ_PER_CMD = 13840.8


class Airframe(BaseModel):
    """Physical parameters of a quadrotor, SI units (defaults: the Rolling Spider).

    All fields are validated (finite, positive where physical) and the model is frozen, so
    an airframe can be hashed, compared and stored beside the gains designed for it.

    Attributes
    ----------
    ct : float
        Thrust coefficient (dimensionless).
    rotor_radius_m : float
        Rotor radius r (m).
    air_density_kgpm3 : float
        Air density ρ (kg/m³).
    g_mps2 : float
        Gravity (m/s²).
    ixx_kgm2, iyy_kgm2, izz_kgm2 : float
        Diagonal inertia (kg·m²).
    arm_m : float
        Rotor-to-centre lever arm d (m), "+" torque model of SPEC §3.
    mass_kg : float
        Mass m (kg).
    omega_max_radps : float
        Rotor speed limit ω_max (rad/s); motor command 500 on the real drone.
    motor_tau_s : float
        First-order motor time constant (s); 0 means no lag.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    ct: float = Field(0.0107, gt=0)
    rotor_radius_m: float = Field(0.033, gt=0)
    air_density_kgpm3: float = Field(1.184, gt=0)
    g_mps2: float = Field(9.81, gt=0)
    ixx_kgm2: float = Field(0.0686e-3, gt=0)
    iyy_kgm2: float = Field(0.092e-3, gt=0)
    izz_kgm2: float = Field(0.1366e-3, gt=0)
    arm_m: float = Field(0.0624, gt=0)
    mass_kg: float = Field(0.068, gt=0)
    omega_max_radps: float = Field(math.sqrt(OMEGA_SQ_PER_CMD * MOTOR_CMD_MAX), gt=0)
    motor_tau_s: float = Field(0.0, ge=0)

    @computed_field  # type: ignore[prop-decorator]
    @property
    def cq(self) -> float:
        """Torque coefficient Cq = Ct·sqrt(Ct/2) (dimensionless)."""
        return self.ct * math.sqrt(self.ct / 2.0)

    @computed_field  # type: ignore[prop-decorator]
    @property
    def rotor_area_m2(self) -> float:
        """Rotor disc area A = π r² (m²)."""
        return math.pi * self.rotor_radius_m**2

    @computed_field  # type: ignore[prop-decorator]
    @property
    def ka(self) -> float:
        """Thrust per ω², ka = Ct ρ A r² (N per (rad/s)²)."""
        return self.ct * self.air_density_kgpm3 * self.rotor_area_m2 * self.rotor_radius_m**2

    @computed_field  # type: ignore[prop-decorator]
    @property
    def km(self) -> float:
        """Yaw torque per ω², km = Cq ρ A r³ (N·m per (rad/s)²)."""
        return self.cq * self.air_density_kgpm3 * self.rotor_area_m2 * self.rotor_radius_m**3

    @computed_field  # type: ignore[prop-decorator]
    @property
    def hover_omega_sq(self) -> float:
        """Per-rotor ω² at hover, m g / (4 ka) (rad²/s²)."""
        return self.mass_kg * self.g_mps2 / (4.0 * self.ka)

    @property
    def hover_omega_radps(self) -> float:
        """Per-rotor speed at hover (rad/s); ≈ 1879.7 for the Rolling Spider."""
        return math.sqrt(self.hover_omega_sq)

    @property
    def omega_sq_max(self) -> float:
        """Upper limit of each input, ω_max² (rad²/s²)."""
        return self.omega_max_radps**2

    def fingerprint(self) -> dict:
        """The input fields only (what a gain table stores and compares)."""
        return self.model_dump(exclude={"cq", "rotor_area_m2", "ka", "km", "hover_omega_sq"})


#: The default airframe (SPEC §2).
ROLLING_SPIDER = Airframe()
