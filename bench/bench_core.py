"""Core hot paths: controller step, single-vehicle and batched closed-loop simulation, each
beside python-control doing the same work in the same run.

``python -m bench core [--quick]``. Goals (issue 2): controller step median ≤ 20 µs; a 140 s
figure-8 in ≤ 0.7 s (≥ 200× real time); batched ≥ 5,000 vehicle-s per wall-s with 1,000
vehicles. Also records the figure-8 tracking quality table (xy RMS after the first loop for
every shipped table, thesis and feedforward forms).
"""

from __future__ import annotations

import statistics
import time

import numpy as np


def _median_us(fn, n: int, repeat: int = 5) -> float:
    """Median over ``repeat`` batches of the per-call time of ``fn`` (µs)."""
    per = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        per.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(per)


def _pc_schedule(sched):
    """The yaw table as python-control's gain schedule ``(gains, points)`` on the augmented
    state ``[x, ∫y]`` (16).

    python-control 0.10.2's gain-scheduled controller with ``integral_action`` fails (the
    interpolated gain comes back (1, 4, 16) and its column slice is taken on the wrong
    axis), so the integrators go into the plant instead: states ``[x, ξ]`` with ``ξ̇ = C x``
    and desired ``ξ_d = ∫ r dt``; then ``u = ū − K ([x, ξ] − [x_d, ξ_d])`` is exactly the
    thesis law with ``xa = −(ξ − ξ_d)``. Interpolation is ``interp1d`` over the yaw grid
    (no wrap-around: outside [0, 359°] python-control falls back to the nearest point).
    """
    k = [np.hstack([sched.K1[i], sched.K2[i]]) for i in range(sched.n_points)]
    return k, list(sched.psi_grid_rad)


def bench_controller(quick: bool) -> dict:
    import control as ct

    from spider_hil.controller import TrackingController
    from spider_hil.design import augmented_model
    from spider_hil.scenarios import load_schedule
    from spider_hil.trajectories import Figure8

    n = 2000 if quick else 20000
    out = {}
    ref = np.array(Figure8().ref_list(12.3))
    x = np.zeros(12)
    x[:3] = (0.3, 0.1, -2.05)
    x[5] = 1.234
    for table in ("sched-1deg-vel", "exact-vel"):
        sched = load_schedule(table)
        for form in ("thesis", "feedforward"):
            c = TrackingController(sched, form)
            c.step(x, ref)
            out[f"step_us[{table},{form}]"] = _median_us(lambda c=c: c.step(x, ref), n)
    # python-control: the gain-scheduled state-feedback controller with integral action
    sched = load_schedule("sched-1deg-vel")
    a, b = augmented_model(0.0)
    plant = ct.ss(a, b, np.eye(16), np.zeros((16, 4)))
    gains, points = _pc_schedule(sched)
    ctrl, _ = ct.create_statefbk_iosystem(plant, (gains, points),
                                          gainsched_indices=[16 + 4 + 5])
    xd = np.zeros(16)
    xd[:3], xd[5], xd[6:9] = ref[:3], ref[3], ref[4:7]
    inp = np.concatenate([xd, sched.u_bar, x, np.zeros(4)])
    ctrl.output(0.0, np.zeros(0), inp)
    pc = _median_us(lambda: ctrl.output(0.0, np.zeros(0), inp), max(200, n // 10))
    out["python_control_output_us"] = pc
    ours = out["step_us[sched-1deg-vel,thesis]"]
    out["ratio_python_control_over_ours"] = pc / ours
    out["goal_step_us"] = 20.0
    return out


def bench_single(quick: bool) -> dict:
    import control as ct

    from spider_hil.conventions import C_OUTPUT
    from spider_hil.kernels import available
    from spider_hil.model import dynamics
    from spider_hil.scenarios import load_schedule
    from spider_hil.sim import simulate
    from spider_hil.trajectories import Figure8

    f8 = Figure8()
    engines = ["numba", "numpy"] if available() else ["numpy"]
    out = {"engines": engines, "default_engine": engines[0]}
    dur = 140.0
    for table in ("sched-1deg-vel", "exact-vel"):
        sched = load_schedule(table)
        for engine in engines:
            walls, cpus = [], []
            for _ in range(1 if quick else 3):
                c0 = time.process_time()
                walls.append(simulate(sched, f8, dur, form="feedforward", engine=engine).wall_s)
                cpus.append(time.process_time() - c0)
            key = f"{table},{engine}"
            out[f"figure8_140s_wall_s[{key}]"] = min(walls)
            out[f"figure8_140s_cpu_s[{key}]"] = min(cpus)  # incl. ~10 ms set-up/conversion
            out[f"realtime_factor[{key}]"] = dur / min(walls)
    # python-control: the same closed loop (nonlinear plant + gain-scheduled LQR with
    # integral action, interconnected by create_statefbk_iosystem) through
    # input_output_response (solve_ivp), over a short horizon, scaled to 140 s
    sched = load_schedule("sched-1deg-vel")
    def upd(t, xx, uu, params):
        return np.concatenate([dynamics(xx[:12], uu), C_OUTPUT @ xx[:12]])

    plant = ct.nlsys(upd, None, states=16, inputs=4, outputs=16, name="plant")
    gains, points = _pc_schedule(sched)
    _, clsys = ct.create_statefbk_iosystem(plant, (gains, points),
                                           gainsched_indices=[16 + 4 + 5])
    horizon = 1.0 if quick else 3.0
    t = np.arange(0.0, horizon, sched.period_s)
    s = f8.sample(t)
    xd = np.zeros((16, t.size))
    xd[0:3], xd[5], xd[6:9] = s.pos_m.T, s.yaw_rad, s.vel_mps.T
    r = np.vstack([s.pos_m.T, s.yaw_rad])
    xd[12:16] = np.cumsum(r, axis=1) * sched.period_s  # ξ_d = ∫ r dt
    u = np.vstack([xd, np.tile(sched.u_bar[:, None], (1, t.size))])
    x0 = xd[:, 0].copy()
    t0 = time.perf_counter()
    ct.input_output_response(clsys, t, u, x0)
    pc_wall = time.perf_counter() - t0
    out["python_control_horizon_s"] = horizon
    out["python_control_wall_s_scaled_to_140s"] = pc_wall * dur / horizon
    out["ratio_python_control_over_ours"] = (
        out["python_control_wall_s_scaled_to_140s"]
        / out[f"figure8_140s_wall_s[sched-1deg-vel,{engines[0]}]"])
    out["goal_wall_s"] = 0.7
    return out


def batch_case(trajectory, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The "offsets + forces" batch of the benches: ``n`` vehicles at rest at the
    trajectory's start, offset by U(±0.3 m) per axis, each under a constant U(±0.02 N)
    force per axis (seed 0). Returns ``x0 (n, 12)`` and ``force (n, 3)``."""
    rng = np.random.default_rng(0)
    pose = trajectory.start_pose()
    x0 = np.tile(np.r_[pose[:3], 0, 0, pose[3], np.zeros(6)], (n, 1))
    x0[:, :3] += rng.uniform(-0.3, 0.3, (n, 3))
    return x0, rng.uniform(-0.02, 0.02, (n, 3))


def bench_batch(quick: bool) -> dict:
    from spider_hil.kernels import available
    from spider_hil.scenarios import load_schedule
    from spider_hil.sim import monte_carlo, simulate_batch
    from spider_hil.trajectories import Figure8

    n = 1000
    dur = 2.0 if quick else 5.0
    f8 = Figure8()
    engines = ["numba", "numpy"] if available() else ["numpy"]
    out = {"n_vehicles": n, "sim_s": dur, "engines": engines, "default_engine": engines[0]}
    x0, force = batch_case(f8, n)
    for table in ("sched-1deg-vel", "exact-vel"):
        sched = load_schedule(table)
        for engine in engines:
            for label, run in (
                    ("offsets+forces", lambda sc=sched, x0=x0, fo=force, e=engine: simulate_batch(
                        sc, f8, dur, x0=x0, force_ned_n=fo, engine=e)),
                    ("monte_carlo", lambda sc=sched, e=engine: monte_carlo(
                        sc, f8, dur, n, seed=1, engine=e))):
                walls, cpus = [], []
                for _ in range(1 if quick else 2):
                    c0 = time.process_time()
                    walls.append(run().wall_s)
                    cpus.append(time.process_time() - c0)
                out[f"vehicle_s_per_wall_s[{table},{label},{engine}]"] = n * dur / min(walls)
                out[f"vehicle_s_per_cpu_s[{table},{label},{engine}]"] = n * dur / min(cpus)
    out["goal_vehicle_s_per_wall_s"] = 5000.0
    return out


def tracking_table() -> list[dict]:
    """Figure-8 xy RMS after the first loop, every shipped table × form."""
    from spider_hil.metrics import tracking_metrics
    from spider_hil.scenarios import TABLES, load_schedule
    from spider_hil.sim import simulate
    from spider_hil.trajectories import Figure8

    f8 = Figure8()
    rows = []
    for name in TABLES:
        sched = load_schedule(name)
        row = {"table": name}
        for form in ("thesis", "feedforward"):
            m = tracking_metrics(simulate(sched, f8, 140.0, form=form))
            row[f"rms_xy_m[{form}]"] = m["rms_xy_m"]
            row[f"max_xy_m[{form}]"] = m["max_xy_m"]
        rows.append(row)
    return rows


def main(argv: list[str]) -> dict:
    quick = "--quick" in argv
    import os

    res = {"load_average_at_start": list(os.getloadavg())}
    res["controller"] = bench_controller(quick)
    res["single"] = bench_single(quick)
    res["batch"] = bench_batch(quick)
    if "--no-quality" not in argv:
        res["figure8_quality"] = tracking_table()
    res["load_average_at_end"] = list(os.getloadavg())
    pc_rate = 140.0 / res["single"]["python_control_wall_s_scaled_to_140s"]  # vehicle-s/s
    res["batch"]["python_control_vehicle_s_per_wall_s"] = pc_rate
    res["batch"]["ratio_over_python_control"] = (
        res["batch"]["vehicle_s_per_wall_s[sched-1deg-vel,monte_carlo,"
                     f"{res['batch']['default_engine']}]"] / pc_rate)
    c, s, b = res["controller"], res["single"], res["batch"]
    print(f"load average {res['load_average_at_start'][0]:.2f} → "
          f"{res['load_average_at_end'][0]:.2f} (2 cores shared: timings inflate with load)")
    print("controller step (median µs):")
    for k, v in c.items():
        if k.startswith("step_us"):
            print(f"  {k:45s} {v:7.2f}")
    print(f"  python-control create_statefbk_iosystem output(): "
          f"{c['python_control_output_us']:.1f} µs "
          f"({c['ratio_python_control_over_ours']:.1f}× ours)")
    print("single vehicle, 140 s figure-8:")
    for k, v in s.items():
        if k.startswith(("figure8", "realtime")):
            print(f"  {k:45s} {v:8.3f}")
    print(f"  python-control input_output_response ({s['python_control_horizon_s']:g} s, "
          f"scaled): {s['python_control_wall_s_scaled_to_140s']:.1f} s "
          f"({s['ratio_python_control_over_ours']:.0f}× ours)")
    print(f"batched, {b['n_vehicles']} vehicles × {b['sim_s']:g} s (engines: "
          f"{', '.join(b['engines'])}; default {b['default_engine']}):")
    for k, v in b.items():
        if k.startswith("vehicle_s"):
            print(f"  {k:55s} {v:8.0f}")
    print(f"  python-control (one vehicle, input_output_response): {pc_rate:.1f} vehicle-s/s; "
          f"Monte Carlo batch ({b['default_engine']}) {b['ratio_over_python_control']:.0f}× that")
    if "figure8_quality" in res:
        print("figure-8 xy RMS after the first loop (cm): table | thesis | feedforward")
        for r in res["figure8_quality"]:
            print(f"  {r['table']:16s} {r['rms_xy_m[thesis]'] * 100:8.2f} "
                  f"{r['rms_xy_m[feedforward]'] * 100:8.3f}")
    return res


if __name__ == "__main__":  # pragma: no cover
    import sys

    main(sys.argv[1:])
