"""The sensors profile: what the real drone's onboard relay would send (docs/drone.md).

Per plant step one ``HIGHRES_IMU`` (specific force incl. gravity in FRD, gyro, pressure
altitude) and one ``DISTANCE_SENSOR`` (downward ultrasound), and ``OPTICAL_FLOW_RAD`` at
60 Hz; seeded white Gaussian noise with the variances of docs/drone.md and a one-sample delay.
Field conventions: ``docs/protocol.md``.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from spider_hil.conventions import rotation_ned_frd
from spider_link.codec import mavlink

__all__ = ["SensorParams", "SensorModel", "IMU_FIELDS_UPDATED"]

#: The IMU's full scale (MPU-6050 at ±16 g, ±2000 °/s): readings saturate there.
IMU_ACC_FULL_SCALE_MPS2 = 16 * 9.80665
IMU_GYRO_FULL_SCALE_RADPS = math.radians(2000.0)
#: ``HIGHRES_IMU.fields_updated``: accelerometer, gyro and pressure altitude.
IMU_FIELDS_UPDATED = (mavlink.HIGHRES_IMU_UPDATED_XACC | mavlink.HIGHRES_IMU_UPDATED_YACC
                      | mavlink.HIGHRES_IMU_UPDATED_ZACC | mavlink.HIGHRES_IMU_UPDATED_XGYRO
                      | mavlink.HIGHRES_IMU_UPDATED_YGYRO | mavlink.HIGHRES_IMU_UPDATED_ZGYRO
                      | mavlink.HIGHRES_IMU_UPDATED_PRESSURE_ALT)


class SensorParams(BaseModel):
    """Noise and geometry of the emulated sensors (defaults: docs/drone.md).

    Attributes
    ----------
    accel_var_m2ps4 : tuple of 3 float
        Accelerometer noise variance per FRD axis ((m/s²)²).
    gyro_var_rad2ps2 : float
        Gyro noise variance per axis ((rad/s)²).
    baro_var_m2 : float
        Pressure-altitude noise variance (m²).
    sonar_var_cm2 : float
        Ultrasound noise variance (cm²; the MIT toolbox's "50 raw units" read as cm²,
        docs/drone.md).
    flow_var_rad2ps2 : float
        Optical-flow rate noise variance per axis ((rad/s)²); our choice.
    flow_rate_hz : float
        ``OPTICAL_FLOW_RAD`` rate (Hz).
    sonar_min_cm, sonar_max_cm : int
        Valid ultrasound range (cm).
    delay_steps : int
        Sensor delay in plant steps (docs/drone.md: one sample).
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    accel_var_m2ps4: tuple[float, float, float] = (0.3, 0.3, 0.5)
    gyro_var_rad2ps2: float = Field(0.002, ge=0)
    baro_var_m2: float = Field(0.001, ge=0)
    sonar_var_cm2: float = Field(50.0, ge=0)
    flow_var_rad2ps2: float = Field(1e-4, ge=0)
    flow_rate_hz: float = Field(60.0, gt=0, le=200.0)
    sonar_min_cm: int = Field(20, ge=0)
    sonar_max_cm: int = Field(400, gt=0, le=65535)
    delay_steps: int = Field(1, ge=0, le=100)


class SensorModel:
    """Turns the plant's true states into noisy, delayed sensor messages.

    Parameters
    ----------
    params : SensorParams
    seed : int or sequence of int
        Seed of the noise generator (``numpy.random.default_rng``).
    g_mps2 : float
        Gravity (m/s²).
    """

    def __init__(self, params: SensorParams, seed, g_mps2: float = 9.81):
        self.p = params
        self.g = float(g_mps2)
        self._seed = seed
        sd = np.sqrt(np.array([*params.accel_var_m2ps4, params.gyro_var_rad2ps2,
                               params.gyro_var_rad2ps2, params.gyro_var_rad2ps2,
                               params.baro_var_m2, params.sonar_var_cm2,
                               params.flow_var_rad2ps2, params.flow_var_rad2ps2]))
        self._sd = sd
        self.reset(None)

    def reset(self, x0) -> None:
        """Re-seed and forget the history; ``x0`` (12,) is the state at t = 0."""
        self._rng = np.random.default_rng(self._seed)
        self._queue: list = []
        self._flow_acc = [0.0] * 5
        self._flow_t0_usec = 0
        self._flow_slot = 0
        self._x_prev = None if x0 is None else list(x0)

    def _measure(self, t_usec: int, x, x_prev, dt_s: float) -> tuple:
        """Noisy measurement of state ``x`` (with the step ``x_prev → x`` for acceleration)."""
        phi, th, psi = x[3], x[4], x[5]
        r = rotation_ned_frd(phi, th, psi)
        if x_prev is None or dt_s <= 0.0:
            a_ned = (0.0, 0.0, 0.0)
        else:
            a_ned = ((x[6] - x_prev[6]) / dt_s, (x[7] - x_prev[7]) / dt_s,
                     (x[8] - x_prev[8]) / dt_s)
        # specific force in FRD: R^T (a - g), g = (0, 0, g) NED
        sx, sy, sz = a_ned[0], a_ned[1], a_ned[2] - self.g
        f_b = (r[0, 0] * sx + r[1, 0] * sy + r[2, 0] * sz,
               r[0, 1] * sx + r[1, 1] * sy + r[2, 1] * sz,
               r[0, 2] * sx + r[1, 2] * sy + r[2, 2] * sz)
        vx, vy, vz = x[6], x[7], x[8]
        v_b = (r[0, 0] * vx + r[1, 0] * vy + r[2, 0] * vz,
               r[0, 1] * vx + r[1, 1] * vy + r[2, 1] * vz)
        n = self._rng.standard_normal(10) * self._sd
        ct = math.cos(phi) * math.cos(th)
        h_true = -x[2] / ct if ct > 0.1 else math.inf
        range_cm = 100.0 * h_true + n[7] if math.isfinite(h_true) else math.inf
        h = max(h_true, 0.05)
        flow_x = x[9] - v_b[1] / h + n[8]
        flow_y = x[10] + v_b[0] / h + n[9]
        return (t_usec, f_b[0] + n[0], f_b[1] + n[1], f_b[2] + n[2], x[9] + n[3],
                x[10] + n[4], x[11] + n[5], -x[2] + n[6], range_cm, flow_x, flow_y,
                h_true >= 0.05, x[9], x[10], x[11])

    def messages(self, t_usec: int, x, dt_s: float) -> list:
        """The sensor messages stamped ``t_usec`` for the true state ``x`` at that time.

        Call once per plant step, in order (t = 0 first, after :meth:`reset`).

        Returns
        -------
        list of MAVLink_message
            ``HIGHRES_IMU``, ``DISTANCE_SENSOR`` and, when due, ``OPTICAL_FLOW_RAD``.
        """
        p = self.p
        m = self._measure(t_usec, x, self._x_prev, dt_s if self._x_prev is not None else 0.0)
        self._x_prev = list(x)
        q = self._queue
        q.append(m)
        if len(q) > p.delay_steps + 1:
            del q[0]
        d = q[0]  # the measurement delay_steps old (or the oldest there is)
        (_, ax, ay, az, gx, gy, gz, alt, range_cm, fx, fy, flow_ok, tp, tq, tr) = d
        # the MPU-6050 saturates at its full scale (±16 g, ±2000 °/s): a touchdown's spike
        # reads as full scale, as on the drone
        a_fs, g_fs = IMU_ACC_FULL_SCALE_MPS2, IMU_GYRO_FULL_SCALE_RADPS
        ax, ay, az = (min(max(v, -a_fs), a_fs) for v in (ax, ay, az))
        gx, gy, gz = (min(max(v, -g_fs), g_fs) for v in (gx, gy, gz))
        out = [mavlink.MAVLink_highres_imu_message(
            int(t_usec), ax, ay, az, gx, gy, gz, 0.0, 0.0, 0.0, 0.0, 0.0, alt, 0.0,
            IMU_FIELDS_UPDATED, 0)]
        valid = p.sonar_min_cm <= range_cm <= p.sonar_max_cm
        dist_cm = int(min(max(range_cm, 0.0), 65535.0)) if math.isfinite(range_cm) else 65535
        out.append(mavlink.MAVLink_distance_sensor_message(
            int(t_usec // 1000) & 0xFFFFFFFF, p.sonar_min_cm, p.sonar_max_cm, dist_cm,
            mavlink.MAV_DISTANCE_SENSOR_ULTRASOUND, 0, mavlink.MAV_SENSOR_ROTATION_PITCH_270,
            min(int(p.sonar_var_cm2), 254), 0.0, 0.0, (0.0, 0.0, 0.0, 0.0),
            100 if valid else 1))
        # optical flow: integrate every step, emit at the first step after each 1/rate s
        acc = self._flow_acc
        if flow_ok:
            acc[0] += fx * dt_s
            acc[1] += fy * dt_s
        acc[2] += tp * dt_s
        acc[3] += tq * dt_s
        acc[4] += tr * dt_s
        slot = int(t_usec * p.flow_rate_hz // 1_000_000)
        if slot > self._flow_slot:
            self._flow_slot = slot
            out.append(mavlink.MAVLink_optical_flow_rad_message(
                int(t_usec), 0, int(t_usec - self._flow_t0_usec), acc[0], acc[1], acc[2],
                acc[3], acc[4], 0, 255 if flow_ok else 0, 0,
                range_cm / 100.0 if valid else -1.0))
            self._flow_t0_usec = int(t_usec)
            self._flow_acc = [0.0] * 5
        return out
