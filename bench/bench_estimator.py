"""Estimator benchmark and the real-drone "must show" flights against the software plant.

1. Cost of one :meth:`SensorEstimator.update_sensors` call (µs, p50/p99) on a synthetic
   200 Hz stream with flow at 60 Hz and mocap at 100 Hz.
2. Flights through the whole service (``FlightService``: loop, supervisor, controller)
   against the plant in lockstep: take off to 1 m, hover 30 s, 1 m step, thesis figure-8
   (2 m × 2 m, Tp 10 s, one loop), land — three times:
   ``truth``  — ``sim+udp`` (the controller sees the plant's true state);
   ``mocap``  — ``spider+udp`` sensors profile + motion capture at 100 Hz (emulated from
   the plant's truth, 1 mm noise);
   ``flow``   — ``spider+udp`` sensors profile only (IMU, pressure, ultrasound, flow).
   Reported per phase: RMS tracking error of the *true* position against the reference,
   and the estimator's own RMS error against the truth (plant ``--emit-truth``).

``python -m bench estimator`` (add ``--quick`` for a 5 s hover and a half loop,
``--no-flights`` for the timing only).
"""

from __future__ import annotations

import math
import tempfile
import time

import numpy as np

from spider_hil.conventions import euler_to_q_wxyz, wrap_to_pi
from spider_hil.estimation import SensorEstimator
from spider_hil.samples import FlowSample, ImuSample, MocapPose, SensorFrame, SonarSample


def _timing(n: int = 4000) -> dict:
    est = SensorEstimator()
    x0 = np.zeros(12)
    x0[2] = -1.0
    est.reset(x0)
    u = np.full(4, est.af.hover_omega_sq)
    rng = np.random.default_rng(0)
    dts = []
    for k in range(n):
        t = k * 0.005
        s = SensorFrame(
            imu=ImuSample(t_s=t, gyro_radps=rng.normal(0, 0.045, 3),
                          acc_mps2=(0.0, 0.0, -9.81) + rng.normal(0, 0.6, 3),
                          pressure_alt_m=1.0 + rng.normal(0, 0.03)),
            sonar=SonarSample(t_s=t, distance_m=1.0 + rng.normal(0, 0.07), min_m=0.2,
                              max_m=4.0))
        if k % 3 == 0:
            s.flow = FlowSample(t_s=t, integration_s=1 / 60, flow_xy_rad=(0.0, 0.0),
                                gyro_xy_rad=(0.0, 0.0), quality=255)
        if k % 2 == 0:
            s.mocap = MocapPose(t_s=t, pos_ned_m=(0.0, 0.0, -1.0),
                                q_wxyz=euler_to_q_wxyz(0.0, 0.0, 0.0))
        t0 = time.perf_counter_ns()
        est.update_sensors(t, s, u)
        dts.append(time.perf_counter_ns() - t0)
    d = np.array(dts[200:]) * 1e-3
    return {"update_us_p50": float(np.percentile(d, 50)),
            "update_us_p99": float(np.percentile(d, 99)),
            "update_us_max": float(d.max())}


class _Recorder:
    """Wraps the loop's estimator: records (t, phase, x̂, truth, ref) every tick."""

    def __init__(self, inner, loop):
        self.inner, self.loop = inner, loop
        self.rows: list = []
        self.phase = "idle"

    def reset(self, x0=None):
        self.inner.reset(x0)

    def health(self):
        return self.inner.health()

    def update(self, obs, u_prev):
        x = self.inner.update(obs, u_prev)
        truth = obs.x if obs.x is not None else obs.sensors.truth
        if truth is not None:
            self.rows.append((obs.t_s, self.phase, np.array(x[:12]), np.array(truth),
                              self.loop.ref[:4].copy()))
        return x


class FlightAborted(RuntimeError):
    """The supervisor left the flight plan (failsafe, breach); the message has its events."""


def _wait(pred, timeout_s, what, svc=None, ok_modes=()):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        if svc is not None and svc.status()["mode"] not in ok_modes:
            ev = "; ".join(f"t={e['t']:.2f} {e['to']}: {e['reason']}" for e in svc.events)
            raise FlightAborted(f"{what}: mode {svc.status()['mode']} ({ev})")
        time.sleep(0.01)
    raise RuntimeError(f"timed out waiting for {what}")


def _fly(uri: str, hover_s: float, fig8_s: float) -> dict:
    from bridge.flight.config import load_config
    from bridge.flight.service import FlightService

    cfg = load_config(None, {"backend": uri, "vehicle": "bench"}, env={})
    svc = FlightService(cfg)
    t_wall = time.perf_counter()
    with svc:
        svc.start(timeout_s=30)
        loop = svc._loop
        rec = _Recorder(loop.estimator, loop)
        loop.estimator = rec

        def mode():
            return svc.status()["mode"]

        def t_s():
            return loop.t_s

        def cmd(verb, payload=None):
            r = svc.submit(verb, payload)
            if not r.get("ok"):
                raise RuntimeError(f"{verb} refused: {r}")

        rec.phase = "takeoff"
        # the backend arms only once it has measured the link (≥ 10 samples in 1 s)
        _wait(lambda: svc.submit("arm").get("ok"), 30, "arm (link measured)", svc,
              ("DISARMED", "ARMED"))
        cmd("takeoff", {"altitude_m": 1.0})
        fly = ("ARMED", "TAKEOFF", "HOLD", "TRACKING")
        _wait(lambda: mode() == "HOLD", 300, "HOLD after takeoff", svc, fly)
        rec.phase = "hover"
        t0 = t_s()
        _wait(lambda: t_s() >= t0 + hover_s, 600, "hover", svc, fly)
        rec.phase = "step"
        cmd("trajectory", {"kind": "step", "x_m": 1.0, "y_m": 0.0, "z_m": -1.0,
                           "duration_s": 10.0})
        _wait(lambda: mode() == "HOLD", 300, "HOLD after the step", svc, fly)
        rec.phase = "figure8"
        cmd("trajectory", {"kind": "figure8", "ax_m": 2.0, "ay_m": 2.0, "period_s": 10.0,
                           "z_m": -1.0, "duration_s": fig8_s})
        _wait(lambda: mode() == "HOLD", 900, "HOLD after the figure-8", svc, fly)
        rec.phase = "land"
        cmd("land")
        _wait(lambda: mode() == "DISARMED", 300, "DISARMED after landing")
        rows = list(rec.rows)
        health = rec.health()
    wall = time.perf_counter() - t_wall
    out: dict = {"wall_s": round(wall, 1), "sim_s": round(rows[-1][0], 1)}
    for phase in ("hover", "step", "figure8"):
        sel = [r for r in rows if r[1] == phase]
        if phase == "figure8":  # the joining segment is part of the phase; score the loop
            sel = sel[len(sel) // 10:]
        xh = np.array([r[2] for r in sel])
        tr = np.array([r[3] for r in sel])
        ref = np.array([r[4] for r in sel])
        trk = tr[:, 0:3] - ref[:, 0:3]
        err = xh - tr
        err[:, 5] = wrap_to_pi(err[:, 5])
        out[phase] = {
            "track_rms_m": float(np.sqrt(np.mean(np.sum(trk**2, axis=1)))),
            "track_rms_xyz_m": np.sqrt(np.mean(trk**2, axis=0)).round(4).tolist(),
            "est_pos_rms_m": float(np.sqrt(np.mean(np.sum(err[:, 0:3] ** 2, axis=1)))),
            "est_vel_rms_mps": float(np.sqrt(np.mean(np.sum(err[:, 6:9] ** 2, axis=1)))),
            "est_att_rms_rad": float(np.sqrt(np.mean(np.sum(err[:, 3:6] ** 2, axis=1)))),
            "est_tilt_rms_rad": float(np.sqrt(np.mean(np.sum(err[:, 3:5] ** 2, axis=1)))),
            "est_yaw_rms_rad": float(np.sqrt(np.mean(err[:, 5] ** 2))),
        }
    out["estimator_ok_at_end"] = bool(health.get("ok", True))
    return out


def _flights(quick: bool) -> dict:
    from sim_backend.testing import PlantProcess
    from spider_link.keys import write_key

    hover_s, fig8_s = (5.0, 31.4) if quick else (30.0, 2 * math.pi * 10.0)
    res = {}
    with tempfile.TemporaryDirectory() as d:
        key = f"{d}/bench.key"
        write_key(key)
        with PlantProcess(["--lockstep", "--quiet", "--seed", "1"]) as plant:
            h, p = plant.addresses[0]
            res["truth"] = _fly(f"sim+udp://{h}:{p}?lockstep=1", hover_s, fig8_s)
        for name, extra in (("mocap", "&mocap=truth&mocap_hz=100"), ("flow", "")):
            with PlantProcess(["--lockstep", "--quiet", "--seed", "1", "--profile", "sensors",
                               "--emit-truth", "--sign", key]) as plant:
                h, p = plant.addresses[0]
                uri = (f"spider+udp://{h}:{p}?sign={key}&lockstep=1&truth=1&require_rtt=0"
                       + extra)
                try:
                    res[name] = _fly(uri, hover_s, fig8_s)
                except FlightAborted as exc:
                    res[name] = {"aborted": str(exc)}
    return res


def main(argv: list[str]) -> dict:
    quick = "--quick" in argv
    out = {"timing": _timing()}
    t = out["timing"]
    print(f"estimator update: p50 {t['update_us_p50']:.0f} µs, p99 {t['update_us_p99']:.0f} µs")
    if "--no-flights" not in argv:
        out["flights"] = _flights(quick)
        print(f"{'run':6} {'phase':8} {'track RMS m':>12} {'est pos m':>10} {'est vel m/s':>12}"
              f" {'est tilt rad':>12} {'est yaw rad':>12}")
        for run, r in out["flights"].items():
            if "aborted" in r:
                print(f"{run:6} ABORTED: {r['aborted']}")
                continue
            for ph in ("hover", "step", "figure8"):
                m = r[ph]
                print(f"{run:6} {ph:8} {m['track_rms_m']:12.4f} {m['est_pos_rms_m']:10.4f} "
                      f"{m['est_vel_rms_mps']:12.4f} {m['est_tilt_rms_rad']:12.4f} "
                      f"{m['est_yaw_rms_rad']:12.4f}")
            print(f"{run:6} sim {r['sim_s']} s in {r['wall_s']} s wall")
    return out


if __name__ == "__main__":  # pragma: no cover
    import sys

    main(sys.argv[1:])
