"""The Rolling Spider's battery: a 1S LiPo (550 mAh) that lasts ``battery_minutes`` of hover.

Pure (no sockets, no clock): the plant keeps each vehicle's remaining charge (C) and, every
plant step, asks this model for the current drawn by the rotor speeds of that step, the
charge left after the step and the voltage to report in ``SYS_STATUS``. It runs in *plant*
time, so a lockstep run drains it as fast as it simulates.

Model (SI units)
----------------
- Current: ``I = I_idle + I_hover · (Σω² / Σω²_hover)^1.5``. Rotor aerodynamic power is
  ``P = Q·ω ∝ ω³`` (drag torque ``Q ∝ ω²``); at a nearly constant pack voltage the current
  follows the power, and for four equal rotors ``(Σω²/Σω²_hover)^1.5 = (ω/ω_hover)³``.
  With unequal rotors this is an approximation (``Σω³`` would be exact; the difference is
  second order in the rotor spread, which stays small in flight).
- Capacity: chosen so that hovering from full to empty takes ``endurance_s``:
  ``Q = (I_idle + I_hover) · endurance_s``. With the defaults (4.1 A, 8 min) that is
  1968 C = 547 mAh: the stock 550 mAh pack, consistent with Parrot's ~8 min flight time.
- Open-circuit voltage: a typical 1S LiPo discharge curve, linearly interpolated in the
  state of charge (SoC = remaining / capacity): 4.20 V full, ~3.77 V at half, a plateau
  down to ~3.6 V at 10 % and a knee to 3.30 V at empty.
- Terminal voltage (what ``SYS_STATUS.voltage_battery`` reports): ``V = OCV(SoC) − R·I``
  (sag under load).
- Empty = charge 0 (the knee, 3.3 V open circuit): the plant cuts the motors there
  (``CUT_BATTERY``), standing in for the drone's low-voltage cut-off.
- **Thrust does not depend on the voltage** in this model: the commands are rotor speeds
  squared (``ω²``, like the real drone's motor command) and the motor controllers are
  assumed to hold them to the end; a real sagging pack would lower the reachable ``ω_max``
  near empty. Not modelled either: temperature, ageing, recovery after load, Peukert.
- ``endurance_s = 0`` is an *ideal* battery: it never runs down and does not sag (always
  4.20 V and 100 %); the current is still reported.

Assumptions (the constants below and why)
-----------------------------------------
- ``hover_current_a = 4.0`` A for the rotors at hover and ``idle_current_a = 0.1`` A for the
  electronics (SoC, IMU, radio): 550 mAh over ~8 min is 4.1 A on average, and the
  electronics of a 68 g drone draw a few hundred mW.
- ``internal_resistance_ohm = 0.05`` Ω: a small 1S 550 mAh cell with its connector, a few
  tens of mΩ; ≈ 0.2 V of sag at hover, what such packs show.
"""

from __future__ import annotations

import bisect

from pydantic import BaseModel, ConfigDict, Field, model_validator

__all__ = ["Battery", "LIPO_1S_SOC", "LIPO_1S_OCV_V"]

#: State of charge (fraction of capacity) of the open-circuit voltage table, increasing.
LIPO_1S_SOC = (0.0, 0.05, 0.10, 0.20, 0.30, 0.40, 0.50, 0.60, 0.70, 0.80, 0.90, 1.0)
#: Open-circuit voltage (V) of a 1S LiPo at :data:`LIPO_1S_SOC`: a typical discharge curve.
LIPO_1S_OCV_V = (3.30, 3.48, 3.58, 3.66, 3.70, 3.73, 3.77, 3.82, 3.89, 3.97, 4.06, 4.20)


class Battery(BaseModel):
    """Parameters of a vehicle's battery and the (pure) functions of its state.

    The state is one number, the remaining charge ``charge_c`` (C, from :attr:`capacity_c`
    when full down to 0 when empty), kept by the caller.

    Attributes
    ----------
    endurance_s : float
        Hover time from full to empty (s); 0 = an ideal battery that never runs down.
    hover_omega_sq_sum : float
        ``Σω²`` of the four rotors at hover (rad²/s²; ``4 · Airframe.hover_omega_sq``).
    hover_current_a : float
        Rotor current at hover (A).
    idle_current_a : float
        Electronics current, drawn with the motors off too (A).
    internal_resistance_ohm : float
        Internal resistance (Ω): the sag under load.
    soc_points, ocv_points_v : tuple of float
        Open-circuit voltage curve: state of charge (increasing, 0 … 1) and voltage (V,
        non-decreasing), linearly interpolated.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    endurance_s: float = Field(480.0, ge=0.0)
    hover_omega_sq_sum: float = Field(gt=0.0)
    hover_current_a: float = Field(4.0, gt=0.0)
    idle_current_a: float = Field(0.1, ge=0.0)
    internal_resistance_ohm: float = Field(0.05, ge=0.0)
    soc_points: tuple[float, ...] = LIPO_1S_SOC
    ocv_points_v: tuple[float, ...] = LIPO_1S_OCV_V

    @model_validator(mode="after")
    def _check_curve(self) -> Battery:
        s, v = self.soc_points, self.ocv_points_v
        if len(s) != len(v) or len(s) < 2:
            raise ValueError("soc_points and ocv_points_v need the same length, >= 2")
        if s[0] != 0.0 or s[-1] != 1.0 or any(b <= a for a, b in zip(s[:-1], s[1:], strict=True)):
            raise ValueError("soc_points must increase from 0 to 1")
        if any(b < a for a, b in zip(v[:-1], v[1:], strict=True)) or v[0] <= 0.0:
            raise ValueError("ocv_points_v must be positive and non-decreasing")
        return self

    # ------------------------------------------------------------------ derived
    @property
    def ideal(self) -> bool:
        """True for an ideal battery (``endurance_s == 0``): no discharge, no sag."""
        return self.endurance_s == 0.0

    @property
    def capacity_c(self) -> float:
        """Charge of a full battery (C): hover current × endurance (inf when ideal)."""
        if self.ideal:
            return float("inf")
        return (self.idle_current_a + self.hover_current_a) * self.endurance_s

    @property
    def full_voltage_v(self) -> float:
        """Open-circuit voltage when full (V)."""
        return self.ocv_points_v[-1]

    @property
    def current_coefficients(self) -> tuple[float, float]:
        """``(I_idle, k)`` of ``I = I_idle + k · (Σω²)^1.5`` (A, A/(rad²/s²)^1.5): what
        :meth:`current_a` computes, for a caller's inner loop."""
        return self.idle_current_a, self.hover_current_a / self.hover_omega_sq_sum ** 1.5

    # ------------------------------------------------------------------ functions
    def current_a(self, omega_sq_sum: float) -> float:
        """Current drawn (A) at rotor speeds with ``Σω² = omega_sq_sum`` (rad²/s²)."""
        idle, k = self.current_coefficients
        if omega_sq_sum <= 0.0:
            return idle
        return idle + k * omega_sq_sum * omega_sq_sum ** 0.5

    def discharge(self, charge_c: float, current_a: float, dt_s: float) -> float:
        """Charge left (C, ≥ 0) after drawing ``current_a`` (A) for ``dt_s`` (s)."""
        if self.ideal:
            return charge_c
        q = charge_c - current_a * dt_s
        return q if q > 0.0 else 0.0

    def soc(self, charge_c: float) -> float:
        """State of charge (fraction 0 … 1) of ``charge_c`` (C)."""
        if self.ideal:
            return 1.0
        s = charge_c / self.capacity_c
        return 0.0 if s < 0.0 else (1.0 if s > 1.0 else s)

    def ocv_v(self, soc: float) -> float:
        """Open-circuit voltage (V) at state of charge ``soc`` (0 … 1, clipped)."""
        s, v = self.soc_points, self.ocv_points_v
        if soc <= 0.0:
            return v[0]
        if soc >= 1.0:
            return v[-1]
        i = bisect.bisect_right(s, soc)
        a = (soc - s[i - 1]) / (s[i] - s[i - 1])
        return v[i - 1] + a * (v[i] - v[i - 1])

    def voltage_v(self, charge_c: float, current_a: float) -> float:
        """Terminal voltage (V) with ``charge_c`` (C) left, drawing ``current_a`` (A)."""
        if self.ideal:
            return self.full_voltage_v
        return self.ocv_v(self.soc(charge_c)) - self.internal_resistance_ohm * current_a

    def remaining_pct(self, charge_c: float) -> int:
        """Remaining charge in whole percent, rounded (0 … 100; 0 only when empty), for
        ``SYS_STATUS.battery_remaining``."""
        if self.ideal:
            return 100
        if charge_c <= 0.0:
            return 0
        return max(1, min(100, round(100.0 * self.soc(charge_c))))
