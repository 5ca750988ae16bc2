"""The sensor-level state estimator (spider_hil.estimation) on simulated sensor streams.

The streams come from this file's own generator: the nonlinear model of spider_hil.model
flown closed-loop by a thesis LQR design, sensors with the noise variances of docs/drone.md
(accelerometer 0.3, 0.3, 0.5; gyro 0.002; pressure 0.001; ultrasound 0.005 m²), a
one-sample (5 ms) delay, flow at 60 Hz, ultrasound at 40 Hz, mocap at 100 Hz; seeded.
"""

from __future__ import annotations

import dataclasses
import math
import types

import numpy as np
import pytest

from spider_hil.airframe import ROLLING_SPIDER as AF
from spider_hil.conventions import State, euler_to_q_wxyz, rotation_ned_frd, wrap_to_pi
from spider_hil.design import design_tracking
from spider_hil.estimation import (
    EstimatorParams,
    SensorEstimator,
    design_steady_state,
    flow_to_body_velocity,
)
from spider_hil.model import dynamics, plant_step
from spider_hil.presets import get_preset
from spider_hil.samples import FlowSample, ImuSample, MocapPose, SensorFrame, SonarSample

T = 0.005
G_NED = np.array([0.0, 0.0, AF.g_mps2])


class SensorSim:
    """Closed-loop flight of the nonlinear model with the sensors of docs/drone.md (seeded).

    ``faults`` maps a sensor name to a callable ``(t, sample) -> sample | None`` that
    may alter or drop (None) each sample.
    """

    def __init__(self, seed: int = 0, yaw_rad: float = 0.0, mocap_hz: float = 0.0,
                 baro_bias_m: float = 0.7, faults: dict | None = None, gyro_bias=(0, 0, 0)):
        pre = get_preset("step-4")
        self.des = design_tracking(yaw_rad, pre.Q, pre.R, position_ned_m=(0.0, 0.0, -1.0))
        self.rng = np.random.default_rng(seed)
        self.mocap_every = int(round(200 / mocap_hz)) if mocap_hz else 0
        self.baro_bias = baro_bias_m
        self.gyro_bias = np.asarray(gyro_bias, dtype=float)
        self.faults = faults or {}
        self.x = np.zeros(12)
        self.x[State.YAW] = yaw_rad
        self.x_prev = self.x.copy()
        self.acc_prev = -rotation_ned_frd(*self.x[3:6]).T @ G_NED
        self.xa = np.zeros(4)
        self.u = np.zeros(4)
        self.flow_int = np.zeros(2)
        self.gyro_int = np.zeros(2)
        self.flow_t = 0.0
        self.k = 0

    def _fault(self, name, t, sample):
        f = self.faults.get(name)
        return sample if f is None else f(t, sample)

    def sensors(self) -> tuple[float, SensorFrame]:
        """The observation of this step: sensors of the previous sample (one-step delay)."""
        k, rng, xs = self.k, self.rng, self.x_prev
        t = k * T
        ts = max(t - T, 0.0)
        out = {}
        imu = ImuSample(t_s=ts, gyro_radps=xs[9:12] + self.gyro_bias
                        + rng.normal(0, math.sqrt(0.002), 3),
                        acc_mps2=self.acc_prev + rng.normal(0, np.sqrt([0.3, 0.3, 0.5])),
                        pressure_alt_m=-xs[2] + self.baro_bias
                        + rng.normal(0, math.sqrt(0.001)))
        out["imu"] = self._fault("imu", t, imu)
        if k % 5 == 0:
            d = -xs[2] / (math.cos(xs[3]) * math.cos(xs[4]))
            out["sonar"] = self._fault("sonar", t, SonarSample(
                t_s=ts, distance_m=d + rng.normal(0, math.sqrt(0.005)),
                min_m=0.2, max_m=4.0))
        h = max(-xs[2], 1e-3)
        vb = rotation_ned_frd(*xs[3:6]).T @ xs[6:9]
        self.flow_int += T * np.array([xs[9] - vb[1] / h, xs[10] + vb[0] / h])
        self.gyro_int += T * xs[9:11]
        self.flow_t += T
        if self.flow_t >= 1 / 60 - 1e-9:
            out["flow"] = self._fault("flow", t, FlowSample(
                t_s=ts, integration_s=self.flow_t,
                flow_xy_rad=self.flow_int + rng.normal(0, 0.1 * self.flow_t, 2),
                gyro_xy_rad=self.gyro_int.copy(), quality=200 if h > 0.1 else 0))
            self.flow_int[:] = 0.0
            self.gyro_int[:] = 0.0
            self.flow_t = 0.0
        if self.mocap_every and k % self.mocap_every == 0:
            out["mocap"] = self._fault("mocap", t, MocapPose(
                t_s=ts, pos_ned_m=xs[0:3] + rng.normal(0, 1e-3, 3),
                q_wxyz=euler_to_q_wxyz(*xs[3:6])))
        return t, SensorFrame(**{n: s for n, s in out.items() if s is not None})

    def control(self, x_fb: np.ndarray, ref: np.ndarray) -> np.ndarray:
        e = x_fb[[0, 1, 2, 5]].copy()
        e[3] = x_fb[5]
        self.xa += T * (ref - e)
        u = self.des.u_bar - self.des.K1 @ (x_fb - self.des.x_bar) + self.des.K2 @ self.xa
        self.u = np.clip(u, 0.0, AF.omega_sq_max)
        return self.u

    def step(self) -> None:
        x, u = self.x, self.u
        xn, _ = plant_step(x, u, T)
        landed = xn[2] >= 0.0 and not np.any(xn[6:])
        a_ned = np.zeros(3) if landed else dynamics(x, u)[6:9]
        self.acc_prev = rotation_ned_frd(*x[3:6]).T @ (a_ned - G_NED)
        self.x_prev, self.x = x, xn
        self.k += 1


def fly(est, sim: SensorSim, ref_fn, duration_s: float, feed_estimate: bool = False,
        on_step=None):
    """Fly; returns times (n,) and estimation errors x̂ − x (n, 12)."""
    est.reset(sim.x)
    n = int(round(duration_s / T))
    ts, errs = np.empty(n), np.empty((n, 12))
    for i in range(n):
        t, sens = sim.sensors()
        xh = est.update(types.SimpleNamespace(t_s=t, sensors=sens), sim.u)
        err = xh - sim.x
        err[State.YAW] = wrap_to_pi(float(err[State.YAW]))
        ts[i], errs[i] = t, err
        sim.control(xh if feed_estimate else sim.x, ref_fn(t))
        if on_step is not None:
            on_step(t, est)
        sim.step()
    return ts, errs


def _step_ref(yaw=0.0):
    return lambda t: np.array([0.5 if t > 6 else 0.0, 0.0, -1.0, yaw])


def _rms(errs, ts, t0=2.0):
    return np.sqrt(np.mean(errs[ts > t0] ** 2, axis=0))


@pytest.fixture(scope="module")
def est():
    return SensorEstimator()


def test_flow_only_output_feedback_flight(est):
    """Take-off, hover, 0.5 m step, the estimate in the loop, no mocap."""
    sim = SensorSim(seed=1)
    ts, errs = fly(est, sim, _step_ref(), 12.0, feed_estimate=True)
    rms = _rms(errs, ts)
    # tolerances: ~2-3x the RMS seen with these seeds (position drifts by integration)
    assert np.all(rms[0:2] < 0.08), rms          # x, y (m)
    assert rms[2] < 0.04, rms                     # z (m)
    assert np.all(rms[3:6] < 0.015), rms         # angles (rad)
    assert np.all(rms[6:9] < 0.07), rms          # velocities (m/s)
    assert np.all(rms[9:12] < 0.05), rms         # rates (rad/s)
    assert abs(sim.x[0] - 0.5) < 0.2 and abs(sim.x[2] + 1.0) < 0.1  # it flew the step
    h = est.health()
    assert h["ok"], h
    assert h["velocity_source"] == "flow"


def test_mocap_fusion_at_any_yaw(est):
    """Mocap at 100 Hz pins the pose (mm level); a yaw of 2.5 rad changes nothing."""
    sim = SensorSim(seed=2, yaw_rad=2.5, mocap_hz=100)
    ts, errs = fly(est, sim, _step_ref(2.5), 10.0)
    rms = _rms(errs, ts)
    assert np.all(rms[0:3] < 0.004), rms        # position (m), mocap σ = 1 mm
    assert np.all(rms[3:6] < 0.004), rms        # attitude (rad)
    assert np.all(rms[6:9] < 0.03), rms         # velocity (m/s)
    assert est.health()["velocity_source"] == "mocap"


def test_silent_flow_is_flagged_and_bounded(est):
    dead_after = 5.0
    sim = SensorSim(seed=3, faults={"flow": lambda t, s: None if t > dead_after else s})
    seen = {}

    def watch(t, e):
        if 4.0 < t < 4.1:
            seen["before"] = e.health()
        if t > 6.0 and "after" not in seen:
            seen["after"] = e.health()

    ts, errs = fly(est, sim, lambda t: np.array([0.0, 0.0, -1.0, 0.0]), 7.0, on_step=watch)
    assert seen["before"]["ok"] and seen["before"]["sensors"]["flow"]["status"] == "ok"
    after = seen["after"]
    assert not after["ok"]
    assert after["sensors"]["flow"]["status"] == "silent"
    assert "no velocity source" in after["reason"]
    # a hover without flow: velocity held near zero by the leash (m/s), altitude unaffected
    assert np.max(np.abs(errs[ts > dead_after][:, 6:8])) < 0.3
    assert np.max(np.abs(errs[ts > dead_after][:, 2])) < 0.06


def test_pressure_jump_is_flagged_and_absorbed(est):
    """A +2 m pressure-altitude step: rejected by the gate, then the bias re-anchors."""
    def jump(t, s):
        if t > 4.0:
            s = dataclasses.replace(s, pressure_alt_m=s.pressure_alt_m + 2.0)
        return s

    sim = SensorSim(seed=4, faults={"imu": jump})
    ts, errs = fly(est, sim, lambda t: np.array([0.0, 0.0, -1.0, 0.0]), 6.0)
    h = est.health()
    assert h["sensors"]["baro"]["jumps"] == 1
    assert h["sensors"]["baro"]["rejected"] > 10
    assert h["sensors"]["baro"]["status"] == "ok"       # re-anchored, in use again
    assert any("baro jumped" in e for e in h["events"])
    assert abs(h["baro_bias_m"] - 2.7) < 0.1            # the new offset (m)
    assert np.max(np.abs(errs[ts > 2.0][:, 2])) < 0.06  # altitude never followed it (m)


def test_sonar_spikes_rejected_and_mocap_jump_reanchors(est):
    def spikes(t, s):  # every 10th ultrasound sample reads 1.5 m too far (an echo)
        if int(round(t / T)) % 50 == 0 and t > 3.0:
            s = dataclasses.replace(s, distance_m=s.distance_m + 1.5)
        return s

    def shift(t, s):  # the mocap origin moves by 0.5 m north at t = 5 s
        if t > 5.0:
            s = dataclasses.replace(s, pos_ned_m=np.asarray(s.pos_ned_m) + [0.5, 0.0, 0.0])
        return s

    sim = SensorSim(seed=5, mocap_hz=100, faults={"sonar": spikes, "mocap": shift})
    ts, errs = fly(est, sim, lambda t: np.array([0.0, 0.0, -1.0, 0.0]), 7.0)
    h = est.health()
    assert h["sensors"]["sonar"]["rejected"] >= 5
    assert h["sensors"]["mocap"]["jumps"] == 1
    assert np.max(np.abs(errs[(ts > 2) & (ts < 5)][:, 2])) < 0.01  # spikes ignored (m)
    # after the re-anchor the estimate follows the (shifted) mocap frame
    assert abs(errs[-1, 0] - 0.5) < 0.01


def test_converges_to_steady_state_design():
    """Single-rate sensors at hover: the filter's covariance → the dlqe design's."""
    p = EstimatorParams()
    idx, k_ss, p_ss = design_steady_state(p, flow_height_m=1.0)
    est = SensorEstimator(p)
    x0 = np.zeros(12)
    x0[2] = -1.0
    est.reset(x0)
    u = np.full(4, AF.hover_omega_sq)
    rng = np.random.default_rng(0)
    for k in range(3000):
        t = k * T
        sens = SensorFrame(
            imu=ImuSample(t_s=t, gyro_radps=rng.normal(0, 0.04, 3),
                          acc_mps2=np.array([0, 0, -AF.g_mps2]) + rng.normal(0, 0.5, 3),
                          pressure_alt_m=1.0 + rng.normal(0, 0.03)),
            sonar=SonarSample(t_s=t, distance_m=1.0 + rng.normal(0, 0.07),
                              min_m=0.2, max_m=4.0),
            flow=FlowSample(t_s=t, integration_s=T, flow_xy_rad=rng.normal(0, 5e-4, 2),
                            gyro_xy_rad=np.zeros(2), quality=255))
        # the filter's covariance right after the predict step is the a-priori one
        est.update_sensors(t, sens, u)
    pf = est.covariance
    # the filter's a-posteriori covariance vs the design's: P⁺ = (I − K H) P⁻
    h_rows = k_ss.shape[1]
    assert h_rows == 10  # gyro 3, accel 3, baro, sonar, flow 2
    d_ss = np.diag(p_ss)
    phi = est._phi0[np.ix_(idx, idx)]
    p_prior_filter = phi @ pf[np.ix_(idx, idx)] @ phi.T + est._q[np.ix_(idx, idx)]
    rel = np.abs(np.diag(p_prior_filter) - d_ss) / d_ss
    # tolerance 5 %: the filter relinearises the yaw rotation and the sonar tilt each step
    assert np.max(rel) < 0.05, rel


def test_tilted_on_the_ground_reads_tilt(est):
    """Landed on a 0.1 rad slope: the accelerometer gives the roll (the arming check)."""
    est.reset()
    rng = np.random.default_rng(7)
    roll = 0.1
    acc = -rotation_ned_frd(roll, 0.0, 0.0).T @ G_NED
    for k in range(400):
        t = k * T
        xh = est.update_sensors(t, SensorFrame(imu=ImuSample(
            t_s=t, gyro_radps=rng.normal(0, 0.04, 3), acc_mps2=acc + rng.normal(0, 0.5, 3),
            pressure_alt_m=12.0)), np.zeros(4))
    assert abs(xh[State.ROLL] - roll) < 0.02     # rad
    assert abs(xh[State.PITCH]) < 0.02
    assert abs(xh[State.Z]) < 1e-9 and np.all(np.abs(xh[6:9]) < 1e-3)
    assert est.health()["landed"]


def test_flow_convention_roundtrip():
    vx, vy = flow_to_body_velocity((0.1 - 0.4 * 0.02, 0.2 + 0.3 * 0.02), (0.1, 0.2), 0.02, 2.0)
    # flow about x is −vy/h, about y +vx/h (MAVLink OPTICAL_FLOW_RAD)
    assert vx == pytest.approx(0.6) and vy == pytest.approx(0.8)


def test_reset_rejects_bad_state(est):
    with pytest.raises(ValueError, match="12 finite"):
        est.reset(np.full(12, np.nan))
    with pytest.raises(ValueError, match="12 finite"):
        est.reset(np.zeros(3))


def test_motor_cut_fall_rest_and_takeoff_again(est):
    """Motors cut at ~1 m (a failsafe): the fall, the impact and the rest on the floor must
    not leave a bogus disturbance behind — the next take-off is estimated normally."""
    sim = SensorSim(seed=8)
    est.reset(sim.x)
    errs = []

    def run(duration_s, u_fn):
        for _ in range(int(round(duration_s / T))):
            t, sens = sim.sensors()
            xh = est.update(types.SimpleNamespace(t_s=t, sensors=sens), sim.u)
            errs.append(xh - sim.x)
            if u_fn is None:
                sim.control(xh, np.array([0.0, 0.0, -1.0, 0.0]))
            else:
                sim.u = u_fn()
            sim.step()

    run(3.0, None)                                    # up to ~1 m
    run(1.5, lambda: np.zeros(4))                     # cut: fall, hit the floor, rest
    assert sim.x[2] == 0.0 and est.health()["landed"]
    n = len(errs)
    run(0.6, lambda: np.full(4, 1.1 * AF.hover_omega_sq))  # take off again
    e = np.array(errs[n:])
    assert sim.x[2] < -0.05                            # it did lift off (m)
    assert np.max(np.abs(e[:, 2])) < 0.05             # altitude (m)
    assert np.max(np.abs(e[:, 8])) < 0.15             # vertical speed (m/s)


def test_gyro_bias_calibrated_on_the_floor():
    """A biased gyro (MPU-6050: a few °/s): 10 s on the floor with the motors off calibrate
    it; the following flight keeps its attitude and yaw."""
    bias = np.array([0.03, -0.02, 0.04])  # rad/s
    sim = SensorSim(seed=9, gyro_bias=bias)
    est = SensorEstimator()  # its own: the calibration survives reset()
    est.reset(sim.x)
    for _ in range(int(10.0 / T)):  # sitting on the floor (5 τ)
        t, sens = sim.sensors()
        est.update(types.SimpleNamespace(t_s=t, sensors=sens), sim.u)
        sim.step()
    cal = np.array(est.health()["gyro_bias_radps"])
    assert np.all(np.abs(cal - bias) < 0.003), cal   # 99 % after 5 τ, noise ≈ 1.6 mrad/s
    ts, errs = fly(est, sim, lambda t: np.array([0.0, 0.0, -1.0, 0.0]), 8.0,
                   feed_estimate=True)
    rms = _rms(errs, ts, t0=0.5)
    assert np.all(rms[3:5] < 0.02), rms            # roll, pitch (rad)
    assert abs(errs[-1, 5]) < 0.03, errs[-1]       # yaw after 8 s (rad)
