"""Sanity checks of decoded MAVLink values at the edge, before anything reaches an estimator.

A packet with a good CRC (and signature) can still carry NaN, an all-zero quaternion or an
acceleration of 1e30: a buggy or hostile peer's values. Each check returns the cleaned
values or raises :class:`ValueError` with a reason (the caller counts and drops the
message); nothing here is trusted later without having passed one of them.

Ranges are the physical limits of the Rolling Spider's sensors, with margin: the MPU-6050
reads ±16 g and ±2000 °/s; the lab is a room, not a continent.
"""

from __future__ import annotations

import math

__all__ = ["ACC_MAX_MPS2", "GYRO_MAX_RADPS", "POS_MAX_M", "VEL_MAX_MPS", "unit_quaternion",
           "finite_within", "check_imu", "check_flow", "check_pose"]

ACC_MAX_MPS2 = 16 * 9.80665 * 1.25  # ±16 g full scale, 25 % margin (m/s²)
GYRO_MAX_RADPS = math.radians(2000.0) * 1.25  # ±2000 °/s full scale (rad/s)
POS_MAX_M = 1000.0  # |x|, |y|, |z| in the local frame (m)
VEL_MAX_MPS = 100.0  # |v| per axis (m/s)
BARO_ALT_RANGE_M = (-1000.0, 10000.0)  # pressure altitude (m)
FLOW_MAX_RAD = 100.0  # integrated flow / gyro per sample (rad)
QUAT_NORM_TOL = 1e-2  # |‖q‖ − 1| of a "unit" quaternion: float32 MAVLink and JSON mocap alike


def finite_within(values, limit: float, what: str) -> tuple[float, ...]:
    """``values`` as floats, each finite with ``|v| ≤ limit``.

    Raises
    ------
    ValueError
        Naming ``what`` and the offending value.
    """
    out = tuple(float(v) for v in values)
    for v in out:
        if not (math.isfinite(v) and -limit <= v <= limit):
            raise ValueError(f"{what}: {v!r} not finite within ±{limit:g}")
    return out


def unit_quaternion(q) -> tuple[float, float, float, float]:
    """A quaternion ``[w, x, y, z]`` of norm 1 ± 1e-2, renormalised.

    Raises
    ------
    ValueError
        Not 4 finite values, or not of unit norm (all-zero included).
    """
    if len(q) != 4:
        raise ValueError(f"quaternion needs 4 values, got {len(q)}")
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n):
        raise ValueError("quaternion holds non-finite values")
    if abs(n - 1.0) > QUAT_NORM_TOL:
        raise ValueError(f"quaternion norm {n:.4g} is not 1")
    return w / n, x / n, y / n, z / n


def check_imu(acc, gyro, pressure_alt_m: float | None = None
              ) -> tuple[tuple[float, ...], tuple[float, ...], float | None]:
    """Accelerometer (m/s²), gyro (rad/s) and optional pressure altitude (m), checked."""
    a = finite_within(acc, ACC_MAX_MPS2, "accelerometer")
    g = finite_within(gyro, GYRO_MAX_RADPS, "gyro")
    alt = None
    if pressure_alt_m is not None:
        alt = float(pressure_alt_m)
        lo, hi = BARO_ALT_RANGE_M
        if not (math.isfinite(alt) and lo <= alt <= hi):
            raise ValueError(f"pressure altitude {alt!r} outside [{lo:g}, {hi:g}] m")
    return a, g, alt


def check_flow(integration_us: int, flow_xy, gyro_xy) -> None:
    """Integrated optical flow sample: a positive integration time ≤ 1 s, finite angles."""
    if not 0 < int(integration_us) <= 1_000_000:
        raise ValueError(f"flow integration time {integration_us} µs outside (0, 1e6]")
    finite_within(flow_xy, FLOW_MAX_RAD, "integrated flow")
    finite_within(gyro_xy, FLOW_MAX_RAD, "integrated flow gyro")


def check_pose(pos_ned_m, q_wxyz) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """A motion-capture pose: position within ±1000 m, a unit quaternion (renormalised)."""
    return finite_within(pos_ned_m, POS_MAX_M, "position"), unit_quaternion(q_wxyz)
