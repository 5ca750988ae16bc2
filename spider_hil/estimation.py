"""State estimation for the real drone (output feedback): sensors → the 12-state estimate.

The real Rolling Spider has no position sensor (docs/drone.md). This module fuses what its
onboard hook sees — gyro, accelerometer, pressure altitude, ultrasound, optical flow — and,
when present, an external motion-capture pose, into ``x̂ = [x, y, z, φ, θ, ψ, ẋ, ẏ, ż, p, q,
r]`` (docs/model.md §1 order) for the controller. Pure math: no sockets, no MAVLink; the
backend (:mod:`bridge.backends.spider_udp`) turns packets into the samples of
:mod:`spider_hil.samples`, one :class:`~spider_hil.samples.SensorFrame` per observation.

Design (assumptions, stated once)
---------------------------------
- **Model.** The linearisation of docs/model.md §3 at hover (small roll and pitch, any
  yaw), ZOH at T = 5 ms, augmented with four random-walk states: the external specific
  force ``d = (dx, dy, dz)`` (m/s², NED; wind, thrust-model error, motor lag) and the
  pressure altitude bias ``b`` (m). 16 states; the last command ``u_prev`` (ω²) is a known
  input. Only yaw enters the linearisation, through the (ẋ, ẏ) rows, and the model is
  exactly equivariant under yaw rotation (docs/design.md §3), so one design at ψ = 0 serves
  every yaw: the horizontal pairs are rotated into the heading frame for prediction and
  back.
- **What each sensor tells.** Gyro → p, q, r. Accelerometer (specific force, body FRD) →
  the disturbance ``d`` and, on the ground only, roll and pitch from gravity: for this
  model (thrust along body −z, no rotor drag) a flying quadrotor's accelerometer reads
  ``(0, 0, −T/m)`` plus external forces whatever its tilt, so tilt in flight is observed
  through the horizontal velocity (ẋ = −g θ in the heading frame) that the flow measures.
  Pressure altitude → −z + b. Ultrasound → −z (tilt-corrected, inside its valid range).
  Optical flow (angular rate minus gyro, times the height estimate) → body horizontal
  velocity. Motion capture → x, y, z, φ, θ, ψ. Position without mocap is the integral of
  the velocity (it drifts; its variance says so).
- **Gains.** Steady-state Kalman design from the linearised model with the noise variances
  of docs/drone.md (accelerometer 0.3, 0.3, 0.5 (m/s²)²; gyro 0.002 (rad/s)²; pressure
  altitude 0.001 m²; ultrasound 50 taken as cm², i.e. 0.005 m²), computed with python-control's
  :func:`control.dlqe` (:func:`design_steady_state`). The sensors arrive at different rates
  (IMU 200 Hz, flow 60 Hz, mocap 100 Hz) and come and go (ultrasound out of range, flow
  lost), so the filter carries its covariance and recomputes the gain per sample — it
  starts from the steady-state covariance and, at a fixed sensor set, converges to the
  steady-state gain (a test checks it); this is the same design, exact under multi-rate and
  dropouts.
- **Health.** Every measurement passes a χ² innovation gate (99.99 %); a rejected sample is
  not used. A sensor that is rejected for longer than ``jump_window_s`` has *jumped*: the
  pressure bias re-anchors, motion capture re-anchors the pose, flow and ultrasound stay
  excluded until they agree again. A sensor older than its timeout is *silent*. Without
  flow and mocap a weak zero-velocity pseudo-measurement keeps the filter bounded and
  ``health()['ok']`` is False.
- **Gyro bias.** Calibrated on the floor with the motors off (the rates are zero there):
  an exponential mean over ``gyro_cal_tau_s`` starting from zero, subtracted from every
  gyro sample, held in flight (without a magnetometer the yaw-rate bias is not observable
  in flight) and kept across :meth:`SensorEstimator.reset` (it belongs to the sensor).
  Let the drone sit a few seconds before arming.
- **The floor.** Landed (height below 3 cm with thrust ≤ weight, or motors below half of
  the weight while the accelerometer feels 1 g, i.e. resting wherever the estimate
  thought it was): velocity and vertical disturbance pinned to zero, the height to the
  floor (z = 0, the plant's and the lab's flat floor), tilt from gravity. Flow below
  15 cm and ultrasound out of range are alive but unused.
- **Delay.** Samples are applied at their own time stamps; the returned estimate is
  propagated with ``u_prev`` to the observation time, which absorbs the one-sample sensor
  delay of docs/drone.md when the link stamps it.

Sensor frame (only new samples; each one optional)
--------------------------------------------------
:class:`~spider_hil.samples.SensorFrame`: ``imu`` (:class:`~spider_hil.samples.ImuSample`:
specific force and rates, FRD, optional pressure altitude), ``sonar``
(:class:`~spider_hil.samples.SonarSample`), ``flow`` (:class:`~spider_hil.samples.FlowSample`,
MAVLink ``OPTICAL_FLOW_RAD`` convention), ``mocap`` (:class:`~spider_hil.samples.MocapPose`).
Its ``truth`` is never read here.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from .airframe import ROLLING_SPIDER, Airframe
from .conventions import N_STATES, SAMPLE_TIME_S, State, q_wxyz_to_euler, wrap_to_pi
from .design import discretize_zoh
from .model import jacobians
from .samples import FlowSample, ImuSample, MocapPose, SensorFrame, SonarSample

__all__ = [
    "EstimatorParams",
    "SensorEstimator",
    "design_steady_state",
    "flow_to_body_velocity",
    "N_EST",
    "SENSORS",
]

#: Estimator state size: 12 states + disturbance specific force (3) + pressure bias (1).
N_EST = 16
_DX, _DY, _DZ, _BARO = 12, 13, 14, 15
# the NED pairs that rotate with yaw: (x, y), (ẋ, ẏ), (dx, dy)
_PAIR_A = np.array([0, 6, _DX])
_PAIR_B = np.array([1, 7, _DY])
#: Sensors the estimator knows, in health-report order.
SENSORS = ("gyro", "accel", "baro", "sonar", "flow", "mocap")
# χ² 99.99 % quantiles by degrees of freedom (scipy.stats.chi2.ppf(0.9999, k)).
_CHI2_9999 = {1: 15.137, 2: 18.421, 3: 21.108, 6: 27.856}


class EstimatorParams(BaseModel):
    """Noise model and health limits of :class:`SensorEstimator` (SI units).

    Measurement variances default to docs/drone.md's (the MIT toolbox's simulation values);
    process noise is a per-step standard deviation (T = 5 ms) chosen for model mismatch.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    accel_var_mps2_sq: tuple[float, float, float] = (0.3, 0.3, 0.5)
    gyro_var_radps_sq: float = Field(0.002, gt=0)
    baro_var_m2: float = Field(0.001, gt=0)
    sonar_var_m2: float = Field(0.005, gt=0)
    #: Variance of the flow angular rate after gyro compensation ((rad/s)²).
    flow_rate_var_radps_sq: float = Field(0.01, gt=0)
    mocap_pos_var_m2: float = Field(1e-6, gt=0)
    mocap_att_var_rad2: float = Field(7.6e-5, gt=0)
    #: Process noise: standard deviation per 5 ms step.
    pos_step_std_m: float = Field(1e-5, ge=0)
    angle_step_std_rad: float = Field(2e-4, ge=0)
    vel_step_std_mps: float = Field(2e-3, ge=0)
    rate_step_std_radps: float = Field(0.02, ge=0)
    dist_step_std_mps2: float = Field(0.02, ge=0)
    baro_bias_step_std_m: float = Field(1e-4, ge=0)
    #: Weak zero-velocity pseudo-measurement when neither flow nor mocap is usable.
    leash_vel_var_mps2: float = Field(4.0, gt=0)
    #: Flow below this quality (0…255) or below this height is not used.
    flow_min_quality: int = Field(10, ge=0, le=255)
    flow_min_height_m: float = Field(0.15, ge=0)
    #: A sensor older than this (s, sensor time) after it has been seen is silent.
    timeout_s: dict[str, float] = Field(default_factory=lambda: {
        "gyro": 0.05, "accel": 0.05, "baro": 0.1, "sonar": 0.3, "flow": 0.25, "mocap": 0.1})
    #: Rejected continuously for this long (s) → the sensor has jumped.
    jump_window_s: float = Field(0.25, gt=0)
    #: Longest gap (s) the filter predicts over in one call; longer gaps are clipped.
    max_gap_s: float = Field(0.5, gt=0)
    #: Landed: estimated height below this (m) with thrust below weight.
    ground_height_m: float = Field(0.03, ge=0)
    #: Gyro bias calibration on the floor with the motors off: averaging time (s).
    gyro_cal_tau_s: float = Field(2.0, gt=0)


# --------------------------------------------------------------------------- the model


def _model(af: Airframe, period_s: float):
    """Discrete heading-frame model (ψ = 0): Φ (16, 16), Γ (16, 4) per rad²/s² of u − ū."""
    a12, b12 = jacobians(0.0, af)
    a = np.zeros((N_EST, N_EST))
    a[:N_STATES, :N_STATES] = a12
    a[State.VX, _DX] = a[State.VY, _DY] = a[State.VZ, _DZ] = 1.0
    b = np.zeros((N_EST, 4))
    b[:N_STATES] = b12
    return discretize_zoh(a, b, period_s)


def _process_noise(p: EstimatorParams) -> np.ndarray:
    q = np.zeros(N_EST)
    q[0:3] = p.pos_step_std_m**2
    q[3:6] = p.angle_step_std_rad**2
    q[6:9] = p.vel_step_std_mps**2
    q[9:12] = p.rate_step_std_radps**2
    q[12:15] = p.dist_step_std_mps2**2
    q[_BARO] = p.baro_bias_step_std_m**2
    return np.diag(q)


def _rows(*idx: int) -> np.ndarray:
    h = np.zeros((len(idx), N_EST))
    for r, i in enumerate(idx):
        h[r, i] = 1.0
    return h


def design_steady_state(params: EstimatorParams | None = None,
                        af: Airframe = ROLLING_SPIDER, *, flow_height_m: float = 1.0,
                        mocap: bool = False, period_s: float = SAMPLE_TIME_S
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Steady-state Kalman design (python-control :func:`control.dlqe`) at hover, ψ = 0.

    All sensors are taken at the control rate (gyro, accelerometer, pressure, ultrasound,
    flow at ``flow_height_m``; mocap if asked). Without mocap the horizontal position is
    and the yaw are not detectable (pure integrals of the flow velocity and of the gyro), so
    the design is made on the other states and those rows are left to the time-varying
    filter.

    Parameters
    ----------
    params : EstimatorParams, optional
    af : Airframe
    flow_height_m : float
        Height (m) at which the flow's velocity noise is evaluated (σ_v = h σ_flow).
    mocap : bool
        Include the motion-capture pose measurement.
    period_s : float
        Sample time (s).

    Returns
    -------
    idx : ndarray of int
        The estimator states the design covers (16, or 13 without mocap).
    K : ndarray, shape (n, m)
        Filter-form (a posteriori) gain ``P Hᵀ (H P Hᵀ + R)⁻¹`` over those states.
    P : ndarray, shape (n, n)
        A-priori steady-state covariance (the DARE solution).
    """
    import control

    p = params or EstimatorParams()
    phi, _ = _model(af, period_s)
    h_list, r_list = [_rows(9, 10, 11)], [np.full(3, p.gyro_var_radps_sq)]
    h_list.append(_rows(_DX, _DY, _DZ))
    r_list.append(np.array(p.accel_var_mps2_sq))
    hb = np.zeros((1, N_EST))
    hb[0, State.Z], hb[0, _BARO] = -1.0, 1.0
    h_list.append(hb)
    r_list.append([p.baro_var_m2])
    hs = np.zeros((1, N_EST))
    hs[0, State.Z] = -1.0
    h_list.append(hs)
    r_list.append([p.sonar_var_m2])
    h_list.append(_rows(State.VX, State.VY))
    r_list.append(np.full(2, flow_height_m**2 * p.flow_rate_var_radps_sq))
    if mocap:
        h_list.append(_rows(0, 1, 2, 3, 4, 5))
        r_list.append([p.mocap_pos_var_m2] * 3 + [p.mocap_att_var_rad2] * 3)
    h = np.vstack(h_list)
    r = np.diag(np.concatenate([np.asarray(v, dtype=float) for v in r_list]))
    q = _process_noise(p)
    idx = (np.arange(N_EST) if mocap
           else np.array([i for i in range(N_EST) if i not in (0, 1, State.YAW)]))
    phi_r, h_r, q_r = phi[np.ix_(idx, idx)], h[:, idx], q[np.ix_(idx, idx)]
    _, p_prior, _ = control.dlqe(phi_r, np.eye(len(idx)), h_r, q_r, r, method="scipy")
    p_prior = 0.5 * (p_prior + p_prior.T)
    k = p_prior @ h_r.T @ np.linalg.inv(h_r @ p_prior @ h_r.T + r)
    return idx, k, p_prior


def flow_to_body_velocity(flow_xy_rad, gyro_xy_rad, integration_s: float,
                          height_m: float) -> tuple[float, float]:
    """Body horizontal velocity from one optical-flow sample (MAVLink OPTICAL_FLOW_RAD).

    Parameters
    ----------
    flow_xy_rad, gyro_xy_rad : sequence of 2 float
        Integrated flow and integrated gyro about the sensor x and y axes (rad).
    integration_s : float
        Integration time (s), > 0.
    height_m : float
        Height of the camera above the ground along the optical axis (m).

    Returns
    -------
    (vx_mps, vy_mps) : tuple of float
        Velocity along body x (forward) and y (right).
    """
    wx = (flow_xy_rad[0] - gyro_xy_rad[0]) / integration_s
    wy = (flow_xy_rad[1] - gyro_xy_rad[1]) / integration_s
    return height_m * wy, -height_m * wx


# --------------------------------------------------------------------------- the filter


class _SensorHealth:
    __slots__ = ("last_t", "accepted", "rejected", "reject_since", "jumps", "nis_avg",
                 "excluded")

    def __init__(self) -> None:
        self.last_t: float | None = None
        self.accepted = 0
        self.rejected = 0
        self.reject_since: float | None = None
        self.jumps = 0
        self.nis_avg = 0.0
        self.excluded = False


class SensorEstimator:
    """Kalman filter from the drone's sensors to the 12-state estimate.

    Satisfies the ``Estimator`` protocol of :mod:`bridge.backends.base` (``reset``,
    ``update(obs, u_prev)``, ``health``) by duck typing: ``obs`` needs ``t_s`` and
    ``sensors`` (a :class:`~spider_hil.samples.SensorFrame`). See the module docstring for
    the model.

    Parameters
    ----------
    params : EstimatorParams, optional
    af : Airframe
    period_s : float
        Prediction step (s); the model's ZOH step.
    """

    def __init__(self, params: EstimatorParams | None = None, af: Airframe = ROLLING_SPIDER,
                 period_s: float = SAMPLE_TIME_S) -> None:
        self.params = params or EstimatorParams()
        self.af = af
        self.period_s = float(period_s)
        self._phi0, self._gam0 = _model(af, self.period_s)
        self._q = _process_noise(self.params)
        self._u_hover = af.hover_omega_sq
        self._ka_m = af.ka / af.mass_kg
        idx, _, p_ss = design_steady_state(self.params, af, period_s=self.period_s)
        self._p_init = np.zeros((N_EST, N_EST))
        self._p_init[np.ix_(idx, idx)] = p_ss
        self._p_init[0, 0] = self._p_init[1, 1] = 1e-4
        self._p_init[State.YAW, State.YAW] = 1e-4
        self._h_gyro = _rows(9, 10, 11)
        self._t_rot = np.eye(N_EST)
        self._h_acc = np.zeros((3, N_EST))
        self._h_acc[2, _DZ] = 1.0
        self._r_gyro = np.eye(3) * self.params.gyro_var_radps_sq
        self._r_acc = np.diag(self.params.accel_var_mps2_sq)
        self._h_baro = np.zeros((1, N_EST))
        self._h_baro[0, State.Z], self._h_baro[0, _BARO] = -1.0, 1.0
        self._h_sonar = np.zeros((1, N_EST))
        self._h_sonar[0, State.Z] = -1.0
        self._h_mocap = _rows(0, 1, 2, 3, 4, 5)
        self._r_mocap = np.diag([self.params.mocap_pos_var_m2] * 3
                                + [self.params.mocap_att_var_rad2] * 3)
        self._h_tilt = _rows(3, 4)
        self._r_tilt = np.diag(self.params.accel_var_mps2_sq[:2]) / af.g_mps2**2
        self._h_vel0 = _rows(6, 7, 8)
        self._gyro_bias = np.zeros(3)  # kept across reset(): a property of the sensor
        self._gyro_cal_s = 0.0
        # on the floor: at rest and no vertical disturbance; dx, dy stay free (on a slope
        # the floor's reaction has a horizontal part that balances the tilt in the model)
        self._i_ground = [6, 7, 8, _DZ]
        self._h_ground = _rows(*self._i_ground)
        self._r_ground = np.diag([1e-8] * 3 + [1e-2])
        self.reset()

    # ------------------------------------------------------------------ protocol

    def reset(self, x0: np.ndarray | None = None) -> None:
        """Forget everything; start from ``x0`` (12,) (default: landed at the origin)."""
        self._x = np.zeros(N_EST)
        if x0 is not None:
            x0 = np.asarray(x0, dtype=float)
            if x0.shape != (N_STATES,) or not np.all(np.isfinite(x0)):
                raise ValueError("x0 must be 12 finite floats (docs/model.md §1 order)")
            self._x[:N_STATES] = x0
        self._P = self._p_init.copy()
        self._t: float | None = None
        self._baro_init = False
        self._landed = self._x[State.Z] > -self.params.ground_height_m
        if self._landed and x0 is None:  # on the ground, tilt unknown until the accel tells
            self._P[3, 3] = self._P[4, 4] = 0.1**2
        self._leash = False
        self._sens = {name: _SensorHealth() for name in SENSORS}
        self._out = np.zeros(N_STATES)
        self._events: list[str] = []

    def update(self, obs, u_prev: np.ndarray) -> np.ndarray:
        """Fold in one observation (``obs.t_s``, ``obs.sensors``) and return x̂ (12,).

        Parameters
        ----------
        obs : Observation-like
            ``t_s`` (s) and ``sensors`` (:class:`~spider_hil.samples.SensorFrame`).
        u_prev : ndarray, shape (4,)
            The command (ω², rad²/s²) applied since the previous call.

        Returns
        -------
        ndarray, shape (12,)
            The estimate at ``obs.t_s`` (a view that the next call overwrites; copy it to
            keep it).
        """
        return self.update_sensors(float(obs.t_s), obs.sensors, u_prev)

    def update_sensors(self, t_s: float, sensors: SensorFrame, u_prev) -> np.ndarray:
        """:meth:`update` with plain arguments (see there)."""
        du = np.asarray(u_prev, dtype=float) - self._u_hover
        thrust_sum = float(np.sum(u_prev))
        imu = sensors.imu
        t_meas = imu.t_s if imu is not None else t_s
        if self._t is None:
            self._t = float(t_meas)
        self._predict_to(float(t_meas), du, thrust_sum)
        weight = self.af.mass_kg * self.af.g_mps2
        thrust = self.af.ka * thrust_sum
        self._landed = (self._x[State.Z] > -self.params.ground_height_m and thrust <= weight)
        resting = False
        if imu is not None and thrust < 0.5 * weight:
            # Motors (nearly) off yet the accelerometer feels ~1 g: something holds the
            # vehicle up — it is on the ground, wherever the estimate thought it was.
            a = imu.acc_mps2
            a_norm = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
            resting = abs(a_norm - self.af.g_mps2) < 0.2 * self.af.g_mps2
        if resting:
            self._update("ground", self._h_sonar, np.zeros(1), np.eye(1) * 1e-4,
                         np.array([-self._x[State.Z]]), gate=False)
            self._landed = True
        if imu is not None:
            self._imu(imu, thrust_sum)
        if sensors.sonar is not None:
            self._sonar(sensors.sonar)
        if sensors.flow is not None:
            self._flow(sensors.flow)
        if sensors.mocap is not None:
            self._mocap(sensors.mocap)
        now = self._t
        if self._landed:
            # on the floor: at rest, and the floor's reaction is not a disturbance force
            self._update("ground", self._h_ground, np.zeros(4), self._r_ground,
                         self._x[self._i_ground].copy(), gate=False)
            if self._x[State.Z] > 0.0:
                self._x[State.Z] = 0.0
        self._leash = not (self._fresh("flow", now) or self._fresh("mocap", now))
        if self._leash and not self._landed:
            self._update("leash", self._h_vel0[:2], np.zeros(2),
                         np.eye(2) * self.params.leash_vel_var_mps2, self._x[6:8].copy(),
                         gate=False)
        self._P = 0.5 * (self._P + self._P.T)
        out = self._out
        out[:] = self._x[:N_STATES]
        lead = t_s - self._t
        if lead > 1e-9 and not self._landed:
            steps = min(int(round(lead / self.period_s)), 4)
            xs = self._x.copy()
            for _ in range(steps):
                xs = self._step_mean(xs, du)
            out[:] = xs[:N_STATES]
        out[State.YAW] = wrap_to_pi(float(out[State.YAW]))
        return out

    def health(self) -> dict:
        """Estimator health: per-sensor status, the mode, position uncertainty.

        Returns
        -------
        dict
            ``kind``, ``ok`` (bool), ``reason`` (str, empty when ok), ``landed``,
            ``velocity_source`` (flow | mocap | none), ``pos_std_m`` (3), ``sensors``:
            name → {``status`` (ok | silent | rejecting | jumped | excluded | absent),
            ``age_s``, ``accepted``, ``rejected``, ``jumps``, ``nis_avg``}.
        """
        now = self._t if self._t is not None else 0.0
        sens = {}
        for name, h in self._sens.items():
            sens[name] = {"status": self._status(name, now),
                          "age_s": None if h.last_t is None else now - h.last_t,
                          "accepted": h.accepted, "rejected": h.rejected, "jumps": h.jumps,
                          "nis_avg": round(h.nis_avg, 3)}
        reasons = []
        if sens["gyro"]["status"] in ("silent", "absent"):
            reasons.append(f"imu {sens['gyro']['status']}")
        vel = ("mocap" if sens["mocap"]["status"] == "ok"
               else "flow" if sens["flow"]["status"] == "ok" else "none")
        if vel == "none" and not self._landed:
            reasons.append("no velocity source (flow and mocap not usable)")
        if not self._landed and all(sens[s]["status"] != "ok"
                                    for s in ("baro", "sonar", "mocap")):
            reasons.append("no altitude source")
        for s in ("baro", "sonar", "flow", "mocap"):
            if sens[s]["status"] in ("jumped", "silent"):
                reasons.append(f"{s} {sens[s]['status']}")
        return {"kind": "spider-kf", "ok": not reasons, "reason": "; ".join(reasons),
                "landed": bool(self._landed), "velocity_source": vel,
                "pos_std_m": [float(math.sqrt(max(self._P[i, i], 0.0))) for i in range(3)],
                "baro_bias_m": float(self._x[_BARO]),
                "gyro_bias_radps": self._gyro_bias.tolist(),
                "gyro_cal_s": round(self._gyro_cal_s, 3),
                "events": list(self._events[-10:]), "sensors": sens}

    @property
    def state16(self) -> np.ndarray:
        """The full filter state (16,): x̂ (12), disturbance d (3, m/s², NED), baro bias."""
        return self._x.copy()

    @property
    def covariance(self) -> np.ndarray:
        """The filter covariance (16, 16)."""
        return self._P.copy()

    # ------------------------------------------------------------------ internals

    def _rot(self) -> np.ndarray:
        """T(ψ̂) (16, 16): rotates the NED pairs (x,y), (ẋ,ẏ), (dx,dy) by ψ̂."""
        c, s = math.cos(self._x[State.YAW]), math.sin(self._x[State.YAW])
        t = self._t_rot
        for i, j in ((0, 1), (6, 7), (_DX, _DY)):
            t[i, i], t[i, j], t[j, i], t[j, j] = c, -s, s, c
        return t

    def _step_mean(self, x: np.ndarray, du: np.ndarray) -> np.ndarray:
        """Mean prediction: rotate into the heading frame, Φ0 x + Γ0 du, rotate back."""
        c, s = math.cos(x[State.YAW]), math.sin(x[State.YAW])
        ia, ib = _PAIR_A, _PAIR_B
        xa, xb = x[ia], x[ib]
        xh = x.copy()
        xh[ia] = c * xa + s * xb
        xh[ib] = c * xb - s * xa
        xh = self._phi0 @ xh + self._gam0 @ du
        xa, xb = xh[ia], xh[ib]
        xn = xh.copy()
        xn[ia] = c * xa - s * xb
        xn[ib] = s * xa + c * xb
        return xn

    def _predict_to(self, t_s: float, du: np.ndarray, thrust_sum: float) -> None:
        gap = t_s - self._t
        if gap <= 0.5 * self.period_s:
            return
        gap = min(gap, self.params.max_gap_s)
        steps = max(1, int(round(gap / self.period_s)))
        for _ in range(steps):
            t = self._rot()
            phi = t @ self._phi0 @ t.T
            self._x = self._step_mean(self._x, du)
            self._P = phi @ self._P @ phi.T + self._q
            if self._x[State.Z] > 0.0:  # the floor (NED: z ≤ 0)
                self._x[State.Z] = 0.0
                self._x[State.VZ] = min(self._x[State.VZ], 0.0)
        np.minimum(self._P, 1e8, out=self._P)
        self._t = t_s

    def _fresh(self, name: str, now: float) -> bool:
        return self._status(name, now) == "ok"

    def _status(self, name: str, now: float) -> str:
        h = self._sens[name]
        if h.last_t is None:
            return "absent"
        if now - h.last_t > self.params.timeout_s.get(name, 0.25):
            return "silent"
        if h.excluded:
            return "jumped"
        if h.reject_since is not None:
            return "rejecting"
        return "ok"

    def _update(self, name: str, h: np.ndarray, y: np.ndarray, r: np.ndarray,
                y_pred: np.ndarray, gate: bool = True, t_s: float | None = None) -> bool:
        """One Kalman measurement update; returns True when accepted."""
        nu = y - y_pred
        ph = self._P @ h.T
        s = h @ ph + r
        m = len(y)
        if m == 1:
            if not s[0, 0] > 0.0:
                return False
            s_inv = 1.0 / s
        elif m == 2:
            det = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]
            if not det > 0.0:
                return False
            s_inv = np.array([[s[1, 1], -s[0, 1]], [-s[1, 0], s[0, 0]]]) / det
        else:
            try:
                s_inv = np.linalg.inv(s)
            except np.linalg.LinAlgError:
                return False
        nis = float(nu @ s_inv @ nu)
        sh = self._sens.get(name)
        if sh is not None:
            sh.last_t = self._t if t_s is None else t_s
            if gate and nis > _CHI2_9999[len(y)]:
                sh.rejected += 1
                if sh.reject_since is None:
                    sh.reject_since = sh.last_t
                elif sh.last_t - sh.reject_since > self.params.jump_window_s:
                    self._jumped(name, y)
                return False
            sh.accepted += 1
            sh.reject_since = None
            sh.excluded = False
            sh.nis_avg += 0.02 * (nis / len(y) - sh.nis_avg)
        k = ph @ s_inv
        self._x += k @ nu
        self._P -= k @ ph.T
        return True

    def _jumped(self, name: str, y: np.ndarray) -> None:
        """A sensor rejected for longer than the jump window: flag it and handle it."""
        sh = self._sens[name]
        if not sh.excluded:
            sh.jumps += 1
            self._events.append(f"t={self._t:.3f} {name} jumped")
        sh.excluded = True
        sh.reject_since = None
        if name == "baro":  # a pressure step (door, weather): re-anchor the bias
            self._x[_BARO] = float(y[0]) + self._x[State.Z]
            self._P[_BARO, :] = self._P[:, _BARO] = 0.0
            self._P[_BARO, _BARO] = self.params.baro_var_m2
            sh.excluded = False
        elif name == "mocap":  # the mocap frame moved or the estimate is lost: re-anchor
            self._x[0:3] = y[0:3]
            self._x[3:6] = y[3:6]
            for i in range(6):
                self._P[i, :] = self._P[:, i] = 0.0
                self._P[i, i] = self._r_mocap[i, i] * 4.0
            sh.excluded = False

    def _alive_unusable(self, name: str, t_s: float) -> None:
        """A sample that cannot be used here (out of range, too low): alive, and any
        rejection run or jump exclusion ends (there is nothing to disagree with)."""
        sh = self._sens[name]
        sh.last_t = t_s
        sh.reject_since = None
        sh.excluded = False

    # ------------------------------------------------------------------ sensors

    def _imu(self, imu: ImuSample, thrust_sum: float) -> None:
        t_s = float(imu.t_s)
        gyro = np.asarray(imu.gyro_radps, dtype=float)
        acc = np.asarray(imu.acc_mps2, dtype=float)
        if gyro.shape == (3,) and np.all(np.isfinite(gyro)):
            if self._landed and thrust_sum == 0.0 and float(gyro @ gyro) < 0.04:
                # motors off on the floor: the rates are zero, the gyro reads its bias
                self._gyro_cal_s += self.period_s
                a = self.period_s / self.params.gyro_cal_tau_s  # EMA from 0: no jump
                self._gyro_bias += a * (gyro - self._gyro_bias)
            gyro = gyro - self._gyro_bias
            self._update("gyro", self._h_gyro, gyro, self._r_gyro, self._x[9:12].copy(),
                         t_s=t_s)
        if acc.shape == (3,) and np.all(np.isfinite(acc)):
            if self._landed:
                # On the ground the accelerometer reads gravity: tilt, not force.
                g = self.af.g_mps2
                roll = math.atan2(-acc[1], -acc[2]) if acc[2] < 0 else 0.0
                pitch = math.asin(max(-1.0, min(1.0, acc[0] / g)))
                self._sens["accel"].last_t = t_s
                self._update("tilt", self._h_tilt, np.array([roll, pitch]),
                             self._r_tilt, self._x[3:5].copy(), gate=False)
            else:
                c, s = math.cos(self._x[State.YAW]), math.sin(self._x[State.YAW])
                h = self._h_acc
                h[0, _DX], h[0, _DY] = c, s
                h[1, _DX], h[1, _DY] = -s, c
                dx, dy = self._x[_DX], self._x[_DY]
                y_pred = np.array([c * dx + s * dy, -s * dx + c * dy,
                                   self._x[_DZ] - self._ka_m * thrust_sum])
                self._update("accel", h, acc, self._r_acc, y_pred, t_s=t_s)
        alt = imu.pressure_alt_m
        if alt is not None and math.isfinite(alt):
            if not self._baro_init:
                self._x[_BARO] = float(alt) + self._x[State.Z]
                self._baro_init = True
            y_pred = np.array([-self._x[State.Z] + self._x[_BARO]])
            self._update("baro", self._h_baro, np.array([float(alt)]),
                         np.array([[self.params.baro_var_m2]]), y_pred, t_s=t_s)

    def _sonar(self, so: SonarSample) -> None:
        d = float(so.distance_m)
        t_s = float(so.t_s)
        if not (math.isfinite(d) and so.min_m < d < so.max_m):
            self._alive_unusable("sonar", t_s)  # alive, out of range: nothing to use
            return
        tilt = math.cos(self._x[State.ROLL]) * math.cos(self._x[State.PITCH])
        y = np.array([d * tilt])
        self._update("sonar", self._h_sonar, y, np.array([[self.params.sonar_var_m2]]),
                     np.array([-self._x[State.Z]]), t_s=t_s)

    def _flow(self, fl: FlowSample) -> None:
        t_s = float(fl.t_s)
        height = -float(self._x[State.Z])
        dt = float(fl.integration_s)
        if (fl.quality < self.params.flow_min_quality or dt <= 0.0
                or height < self.params.flow_min_height_m):
            self._alive_unusable("flow", t_s)
            return
        tilt = math.cos(self._x[State.ROLL]) * math.cos(self._x[State.PITCH])
        vbx, vby = flow_to_body_velocity(fl.flow_xy_rad, fl.gyro_xy_rad, dt,
                                         height / max(tilt, 0.5))
        if not (math.isfinite(vbx) and math.isfinite(vby)):
            return
        c, s = math.cos(self._x[State.YAW]), math.sin(self._x[State.YAW])
        h = np.zeros((2, N_EST))
        h[0, 6], h[0, 7] = c, s
        h[1, 6], h[1, 7] = -s, c
        vx, vy = self._x[6], self._x[7]
        y_pred = np.array([c * vx + s * vy, -s * vx + c * vy])
        var = max(height, 0.2) ** 2 * self.params.flow_rate_var_radps_sq
        self._update("flow", h, np.array([vbx, vby]), np.eye(2) * var, y_pred, t_s=t_s)

    def _mocap(self, mc: MocapPose) -> None:
        pos = np.asarray(mc.pos_ned_m, dtype=float)
        roll, pitch, yaw = q_wxyz_to_euler(mc.q_wxyz)
        y = np.array([pos[0], pos[1], pos[2], roll, pitch, yaw])
        if not np.all(np.isfinite(y)):
            return
        y_pred = self._x[0:6].copy()
        # yaw: compare on the circle, keep the filter's yaw continuous
        y[5] = y_pred[5] + wrap_to_pi(float(yaw - y_pred[5]))
        self._update("mocap", self._h_mocap, y, self._r_mocap, y_pred,
                     t_s=float(mc.t_s))
