"""Airframe parameters of the Rolling Spider (docs/model.md §2) as a frozen, validated model, and
the ``[airframe]`` TOML table that gain-table specs and ``spider-hil plant --airframe`` share
(:func:`airframe_from_table`, :func:`load_airframe_toml`, :func:`airframe_toml`)."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, computed_field

__all__ = ["Airframe", "ROLLING_SPIDER", "MOTOR_CMD_MAX", "OMEGA_SQ_PER_CMD",
           "AirframeFileError", "airframe_from_table", "load_airframe_toml", "airframe_toml",
           "validation_message"]

#: Real drone: the educational firmware's ``motors_speed`` range is 0…500 (docs/drone.md).
MOTOR_CMD_MAX = 500
#: Real drone: ω² = 13840.8 · cmd (rad²/s² per command unit, docs/drone.md).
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
        Rotor-to-centre lever arm d (m), "+" torque model of docs/model.md §3.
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


#: The default airframe (docs/model.md §2).
ROLLING_SPIDER = Airframe()


class AirframeFileError(ValueError):
    """An ``[airframe]`` table or file that cannot be used; the message is one line."""


def validation_message(exc: ValidationError, whole: str = "airframe") -> str:
    """One line naming every invalid field of a pydantic validation error (``whole`` for
    an error of the model as a whole)."""
    return "; ".join(f"{'.'.join(str(p) for p in e['loc']) or whole}: {e['msg']}"
                     for e in exc.errors())


def airframe_from_table(table: object, base: Airframe = ROLLING_SPIDER) -> Airframe:
    """An :class:`Airframe` from the contents of an ``[airframe]`` TOML table.

    The keys and units are the :class:`Airframe` fields (SI: ``mass_kg``, ``ct``,
    ``izz_kgm2`` …), exactly as in the ``[airframe]`` table of a gain-table spec
    (``gains/*.toml``); keys left out keep ``base``'s values.

    Parameters
    ----------
    table : dict
        The table (``{"mass_kg": 0.0782, ...}``).
    base : Airframe
        Values of the fields the table leaves out (default: the Rolling Spider).

    Returns
    -------
    Airframe

    Raises
    ------
    AirframeFileError
        Not a table, an unknown key, or a value that is not a finite number within the
        field's range (``mass_kg`` must be > 0 …); the message names the keys.
    """
    if not isinstance(table, dict):
        raise AirframeFileError(f"[airframe] must be a table, got {type(table).__name__}")
    fields = set(Airframe.model_fields)
    unknown = sorted(set(table) - fields)
    if unknown:
        raise AirframeFileError(f"unknown [airframe] key(s) {', '.join(unknown)} (known: "
                                f"{', '.join(sorted(fields))})")
    try:
        return Airframe.model_validate({**base.fingerprint(), **table})
    except ValidationError as exc:
        raise AirframeFileError(f"invalid [airframe]: {validation_message(exc)}") from None


def load_airframe_toml(path: str | Path, base: Airframe = ROLLING_SPIDER) -> Airframe:
    """Read the ``[airframe]`` table of a TOML file (:func:`airframe_from_table`).

    The file may be an airframe file (``examples/airframe-heavy.toml``) or a gain-table
    spec (``gains/*.toml``): only its ``[airframe]`` table is read. An airframe key at the
    top level (the table header forgotten) is an error, not silently ignored.

    Parameters
    ----------
    path : str or Path
    base : Airframe
        Values of the fields the table leaves out (default: the Rolling Spider).

    Returns
    -------
    Airframe

    Raises
    ------
    AirframeFileError
        The file cannot be read, is not TOML, has no ``[airframe]`` table, or the table is
        invalid; the message is one line and does not repeat the path.
    """
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise AirframeFileError(f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise AirframeFileError("not valid TOML: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise AirframeFileError(f"not valid TOML: {exc}") from None
    stray = sorted(set(data) & set(Airframe.model_fields))
    if stray:
        raise AirframeFileError(f"{', '.join(stray)} outside the [airframe] table (put "
                                "them under an [airframe] header)")
    if "airframe" not in data:
        raise AirframeFileError("no [airframe] table")
    return airframe_from_table(data["airframe"], base)


def airframe_toml(af: Airframe, header: str = "") -> str:
    """``af`` as an ``[airframe]`` TOML table that :func:`load_airframe_toml` reads back to
    an equal airframe (every input field, ``repr`` precision).

    Parameters
    ----------
    af : Airframe
    header : str
        Comment lines put before the table (``#`` added where missing).
    """
    lines = [ln if ln.startswith("#") else f"# {ln}" for ln in header.splitlines()]
    lines.append("[airframe]")
    lines += [f"{k} = {float(v)!r}" for k, v in af.fingerprint().items()]
    return "\n".join(lines) + "\n"
