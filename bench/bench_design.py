"""Design benchmarks: 1° gain-table build and H∞ norms, beside python-control.

``python -m bench design`` (or ``main([])``). Figures are wall-clock medians of a few
repeats plus CPU time (``time.process_time``), so a loaded machine shows up as wall ≫ CPU.

- ``table_build_1deg``: :func:`spider_hil.gaintable.build_schedule` for the shipped spec
  ``gains/sched-1deg-vel.toml`` (360 designs covering the circle; the thesis's 361st point
  at 2π is the first one), including δ1/δ2 per point and the midpoint stability check.
- ``gains_only_1deg``: the same designs without robustness figures.
- ``control_dlqr_loop``: per grid point ``control.c2d`` + ``control.dlqr(method='scipy')``
  (python-control's default slycot backend fails on these weights, docs/platform-notes.md).
- ``scipy_dare_loop``: per grid point our discretisation + ``scipy.linalg.solve_discrete_are``
  (scaled inputs) + gain, no refinement.
- ``hinf``: one ‖H1‖∞ of preset step-4: ours vs ``control.norm(sys, p='inf')`` (its scipy
  method, Hamiltonian bisection; slycot is not installed), with both relative errors against
  a dense refined frequency sweep.

On a shared machine run it as ``OPENBLAS_NUM_THREADS=1 python -m bench design``: with
OpenBLAS's default threads and other processes on the cores, scipy's DARE (QZ on a 36×36
pencil) slowed down ~10× in our runs, which distorts the python-control/scipy reference
figures far more than ours. The environment value and the load average are recorded.
"""

from __future__ import annotations

import math
import os
import statistics
import time
from pathlib import Path

import numpy as np


def _timed(fn, repeat: int) -> tuple[float, float]:
    walls, cpus = [], []
    for _ in range(repeat):
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus)


def main(argv: list[str]) -> dict:
    import control
    import scipy.linalg
    import scipy.optimize

    from spider_hil.design import (
        augmented_model,
        design_tracking,
        discretized_at_yaw,
        yaw_rotation_aug,
    )
    from spider_hil.gaintable import build_schedule, load_spec
    from spider_hil.presets import PRESETS
    from spider_hil.robustness import hinf_norm, sigma_max_discrete

    repeat = 1 if "--quick" in argv else 3
    spec = load_spec(Path(__file__).resolve().parent.parent / "gains" / "sched-1deg-vel.toml")
    grid = spec.grid
    q, r = np.diag(spec.q_diag), np.diag(spec.r_diag)
    pos = spec.position_ned_m
    res: dict = {"n_designs": int(grid.size),
                 "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "unset"),
                 "loadavg_1min_before": os.getloadavg()[0]}

    build_schedule(spec)  # warm caches / imports
    res["table_build_1deg_s"], res["table_build_1deg_cpu_s"] = _timed(
        lambda: build_schedule(spec), repeat)

    rot = yaw_rotation_aug(-(grid[1] - grid[0]))

    def gains_only():  # the build's design loop: Newton from the rotated neighbour
        k = None
        for p in grid:
            k = design_tracking(float(p), q, r, position_ned_m=pos,
                                k_init=None if k is None else k @ rot).K
    res["gains_only_1deg_s"], res["gains_only_1deg_cpu_s"] = _timed(gains_only, repeat)

    # The baselines can fail on some BLAS kernels (QZ reordering, docs/platform-notes.md): such a
    # point is counted, not fatal, so the timing still compares like with like.
    fails = {"control": 0, "scipy": 0}

    def control_loop():
        fails["control"] = 0
        for p in grid:
            a, b = augmented_model(float(p))
            sysd = control.c2d(control.ss(a, b, np.eye(16), 0), spec.period_s, "zoh")
            try:
                control.dlqr(sysd.A, sysd.B, q, r, method="scipy")
            except (ValueError, np.linalg.LinAlgError):
                fails["control"] += 1
    res["control_dlqr_loop_s"], res["control_dlqr_loop_cpu_s"] = _timed(control_loop, repeat)

    def scipy_loop():
        fails["scipy"] = 0
        for p in grid:
            phi, gamma = discretized_at_yaw(float(p))
            s = 3.5e6
            gv = gamma * s
            try:
                pm = scipy.linalg.solve_discrete_are(phi, gv, q, r * s * s)
            except (ValueError, np.linalg.LinAlgError):
                fails["scipy"] += 1
                continue
            np.linalg.solve(r * s * s + gv.T @ pm @ gv, gv.T @ pm @ phi)
    res["scipy_dare_loop_s"], res["scipy_dare_loop_cpu_s"] = _timed(scipy_loop, repeat)
    res["control_dlqr_failures"] = fails["control"]
    res["scipy_dare_failures"] = fails["scipy"]

    def cold_presets():  # every thesis design from scratch: the doubling start + Newton
        for pr in PRESETS.values():
            design_tracking(pr.yaw_rad, pr.Q, pr.R, position_ned_m=pr.position_ned_m)
    res["cold_presets_s"], res["cold_presets_cpu_s"] = _timed(cold_presets, repeat)
    res["OPENBLAS_CORETYPE"] = os.environ.get("OPENBLAS_CORETYPE", "unset")

    res["ratio_build_vs_control_dlqr"] = res["table_build_1deg_s"] / res["control_dlqr_loop_s"]
    res["ratio_gains_only_vs_control_dlqr"] = (res["gains_only_1deg_s"]
                                               / res["control_dlqr_loop_s"])
    res["ratio_gains_only_vs_scipy_dare"] = res["gains_only_1deg_s"] / res["scipy_dare_loop_s"]
    res["cpu_ratio_build_vs_control_dlqr"] = (res["table_build_1deg_cpu_s"]
                                              / res["control_dlqr_loop_cpu_s"])
    res["cpu_ratio_gains_only_vs_control_dlqr"] = (res["gains_only_1deg_cpu_s"]
                                                   / res["control_dlqr_loop_cpu_s"])
    res["cpu_ratio_gains_only_vs_scipy_dare"] = (res["gains_only_1deg_cpu_s"]
                                                 / res["scipy_dare_loop_cpu_s"])

    # H∞ norm of H1 for step-4.
    pr = PRESETS["step-4"]
    d = design_tracking(pr.yaw_rad, pr.Q, pr.R)
    s = float(d.u_bar[0])
    a, b, c = d.phi_cl, d.gamma * s, d.K / s
    dd = np.zeros((4, 4))
    th = np.concatenate([[0.0], np.geomspace(1e-7, math.pi, 40000)])
    sv = np.concatenate([sigma_max_discrete(a, b, c, dd, th[i:i + 4000])
                         for i in range(0, th.size, 4000)])
    i = int(np.argmax(sv))
    opt = scipy.optimize.minimize_scalar(
        lambda t: -float(sigma_max_discrete(a, b, c, dd, t)),
        bounds=(th[max(i - 1, 0)], th[min(i + 1, th.size - 1)]), method="bounded",
        options={"xatol": 1e-13})
    ref = max(float(sv[i]), -float(opt.fun))
    n_rep = 20
    ours = hinf_norm(a, b, c, dd, d.period_s)
    w_ours, c_ours = _timed(lambda: [hinf_norm(a, b, c, dd, d.period_s)
                                     for _ in range(n_rep)], repeat)
    sysd = control.ss(a, b, c, dd, d.period_s)
    try:
        theirs = float(control.norm(sysd, p="inf"))
        w_th, c_th = _timed(lambda: [control.norm(sysd, p="inf") for _ in range(n_rep)],
                            repeat)
        res["hinf_control_ms"] = 1e3 * w_th / n_rep
        res["hinf_control_rel_err"] = abs(theirs - ref) / ref
        res["hinf_control_method"] = "control.norm(p='inf'), scipy method (no slycot)"
    except Exception as exc:  # pragma: no cover - depends on the installed backend
        res["hinf_control_error"] = f"{type(exc).__name__}: {exc}"
    res["hinf_ours_ms"] = 1e3 * w_ours / n_rep
    res["hinf_ours_rel_err"] = abs(ours - ref) / ref
    if "hinf_control_ms" in res:
        res["ratio_hinf_ours_vs_control"] = res["hinf_ours_ms"] / res["hinf_control_ms"]

    print(f"1° table ({grid.size} designs + δ1/δ2 + midpoint check): "
          f"{res['table_build_1deg_s']:.3f} s wall, {res['table_build_1deg_cpu_s']:.3f} s CPU "
          f"(goal ≤ 2 s)")
    print(f"gains only: {res['gains_only_1deg_s']:.3f} s; control.c2d+dlqr(scipy) loop "
          f"{res['control_dlqr_loop_s']:.3f} s; scipy DARE loop {res['scipy_dare_loop_s']:.3f} s")
    print(f"baseline failures on this BLAS kernel ({res['OPENBLAS_CORETYPE']}): "
          f"control.dlqr {res['control_dlqr_failures']}/{grid.size}, scipy DARE "
          f"{res['scipy_dare_failures']}/{grid.size}; {len(PRESETS)} presets cold: "
          f"{res['cold_presets_s']:.3f} s")
    print(f"ratios: build/control {res['ratio_build_vs_control_dlqr']:.2f}, "
          f"gains-only/control {res['ratio_gains_only_vs_control_dlqr']:.2f}, "
          f"gains-only/scipy {res['ratio_gains_only_vs_scipy_dare']:.2f} (wall); CPU: "
          f"{res['cpu_ratio_build_vs_control_dlqr']:.2f}, "
          f"{res['cpu_ratio_gains_only_vs_control_dlqr']:.2f}, "
          f"{res['cpu_ratio_gains_only_vs_scipy_dare']:.2f}")
    if "hinf_control_ms" in res:
        print(f"H∞ (step-4 H1): ours {res['hinf_ours_ms']:.2f} ms (rel err "
              f"{res['hinf_ours_rel_err']:.1e}), control.norm {res['hinf_control_ms']:.2f} ms "
              f"(rel err {res['hinf_control_rel_err']:.1e}); ratio "
              f"{res['ratio_hinf_ours_vs_control']:.2f}")
    else:
        print(f"H∞: ours {res['hinf_ours_ms']:.2f} ms; control.norm failed: "
              f"{res['hinf_control_error']}")
    return res


if __name__ == "__main__":  # pragma: no cover
    import sys

    main(sys.argv[1:])
