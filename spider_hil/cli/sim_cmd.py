"""``spider-hil sim``: offline closed-loop simulation with tracking metrics."""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from . import UserError

_TRAJ_FIELDS = {
    # CLI flag → trajectory field
    "ax": "ax_m", "ay": "ay_m", "az": "az_mps", "period": "period_s", "z": "z_m",
    "x": "x_m", "y": "y_m", "yaw": "yaw_rad", "x0": "x0_m", "y0": "y0_m",
    "yaw_mode": "yaw", "traj_duration": "duration_s",
}
_DEFAULT_DURATION = {"figure8": 140.0, "helix": 70.0, "lemniscate": 70.0, "step": 60.0}


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``sim`` verb."""
    from ..scenarios import DEFAULT_TABLE, SCENARIOS

    p = sub.add_parser(
        "sim", help="offline closed-loop simulation (controller + nonlinear plant)",
        description="Fly a trajectory or a thesis scenario in the offline simulator and print "
                    "tracking metrics (errors after the first loop for periodic paths).")
    p.add_argument("--gains", default=None, metavar="FILE",
                   help=f"gain table (.npz path or shipped name); default gains/{DEFAULT_TABLE}"
                        ".npz (scenarios use their own)")
    p.add_argument("--trajectory", choices=("figure8", "helix", "lemniscate", "step"),
                   default="figure8", help="reference (default figure8; thesis parameters)")
    p.add_argument("--scenario", choices=sorted(SCENARIOS), default=None, metavar="NAME",
                   help="a named thesis run: " + ", ".join(SCENARIOS))
    p.add_argument("--duration", type=float, default=None,
                   help="simulated seconds (default: 140 figure8, 70 helix/lemniscate, 60 step)")
    p.add_argument("--form", choices=("thesis", "feedforward"), default=None,
                   help="reference form (default feedforward; scenarios their own)")
    p.add_argument("--scheduling", choices=("measured_yaw", "reference_yaw"), default=None,
                   help="scheduling variable (default: the table's)")
    g = p.add_argument_group("trajectory overrides (thesis defaults, docs/design.md §4)")
    g.add_argument("--ax", type=float, help="x amplitude Ax (m)")
    g.add_argument("--ay", type=float, help="y amplitude Ay (m)")
    g.add_argument("--az", type=float, help="climb rate Az (m/s; helix, lemniscate)")
    g.add_argument("--period", type=float, help="time constant Tp (s)")
    g.add_argument("--z", type=float, help="altitude z (m, NED: −2 is 2 m up)")
    g.add_argument("--x", type=float, help="step target x (m)")
    g.add_argument("--y", type=float, help="step target y (m)")
    g.add_argument("--yaw", type=float, help="step / fixed yaw (rad)")
    g.add_argument("--x0", type=float, help="path centre x (m)")
    g.add_argument("--y0", type=float, help="path centre y (m)")
    g.add_argument("--yaw-mode", dest="yaw_mode", choices=("tangent", "fixed"))
    g.add_argument("--start", default=None, metavar="X,Y,Z,YAW",
                   help="initial pose at rest (default: step from the origin on the ground, "
                        "paths hovering at the reference start)")
    p.add_argument("--substeps", type=int, default=1,
                   help="RK4 sub-steps per 5 ms period (default 1)")
    p.add_argument("--plot", default=None, metavar="DIR", help="write figures into DIR")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--monte-carlo", dest="monte_carlo", type=int, default=0, metavar="N",
                   help="fly N perturbed vehicles at once; print success rate and percentiles")
    p.add_argument("--seed", type=int, default=0, help="Monte Carlo seed (default 0)")
    p.add_argument("--engine", choices=("auto", "numba", "numpy"), default="auto",
                   help="simulator engine: numba (compiled plant step / vehicle loop; the "
                        "'fast' extra), numpy (interpreted), or auto = numba when installed "
                        "(default); both give the same flight to rounding")
    p.set_defaults(func=run)


def _parse_start(text: str) -> tuple:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise UserError(f"--start must be X,Y,Z,YAW numbers, got {text!r}") from None
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
        raise UserError(f"--start must be 4 finite numbers X,Y,Z,YAW, got {text!r}")
    return vals


def _setup(args):
    from ..scenarios import DEFAULT_TABLE, get_scenario, load_schedule
    from ..sim import initial_state
    from ..trajectories import TrajectoryError, make_trajectory

    overrides = {f: getattr(args, a) for a, f in _TRAJ_FIELDS.items() if getattr(args, a, None)
                 is not None}
    if args.scenario:
        sc = get_scenario(args.scenario)
        traj = sc.trajectory
        if overrides:
            d = traj.model_dump()
            d.update(overrides)
            traj = _parse(d)
        sched = sc.schedule() if args.gains is None else _load(load_schedule, args.gains)
        form = args.form or sc.form
        duration = args.duration or sc.duration_s
        start = sc.start_pose
        label = f"scenario {sc.name}"
    else:
        kind = args.trajectory
        if kind == "step":
            overrides.pop("yaw", None)
        try:
            traj = make_trajectory(kind, **overrides)
        except TrajectoryError as exc:
            raise UserError(f"bad trajectory parameters: {exc}") from None
        sched = _load(load_schedule, args.gains or DEFAULT_TABLE)
        form = args.form or "feedforward"
        duration = args.duration or traj.duration_s or _DEFAULT_DURATION[kind]
        start = (0.0, 0.0, 0.0, 0.0) if kind == "step" else traj.start_pose()
        label = kind
    if args.start:
        start = _parse_start(args.start)
    if not (math.isfinite(duration) and duration > 0):
        raise UserError(f"--duration must be > 0, got {duration}")
    if duration > 3600:
        raise UserError("--duration is limited to 3600 s")
    if args.substeps < 1 or args.substeps > 100:
        raise UserError("--substeps must be in 1..100")
    return traj, sched, form, float(duration), initial_state(start), label


def _parse(d):
    from ..trajectories import TrajectoryError, parse_trajectory

    try:
        return parse_trajectory(d)
    except TrajectoryError as exc:
        raise UserError(f"bad trajectory parameters: {exc}") from None


def _load(loader, name):
    try:
        return loader(name)
    except (ValueError, OSError) as exc:
        raise UserError(str(exc)) from None


def _fmt(v):
    if v is None:
        return "not settled"
    return f"{v:.4g}"


def run(args) -> int:
    """Run the ``sim`` verb."""
    traj, sched, form, duration, x0, label = _setup(args)
    if args.monte_carlo:
        return _run_mc(args, traj, sched, form, duration, x0, label)
    from ..metrics import tracking_metrics
    from ..sim import simulate

    try:
        res = simulate(sched, traj, duration, x0=x0, form=form, scheduling=args.scheduling,
                       substeps=args.substeps, engine=args.engine)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    m = tracking_metrics(res)
    m["wall_s"] = res.wall_s
    m["realtime_factor"] = duration / res.wall_s if res.wall_s > 0 else None
    m["gains"] = sched.table_id or "?"
    m["trajectory"] = traj.kind
    m["trajectory_params"] = traj.model_dump(mode="json")  # what was flown, overrides in
    m["form"] = res.form
    m["scheduling"] = res.scheduling
    m["engine"] = res.engine
    if args.plot:
        from ..plotting import plot_result

        try:
            m["plots"] = [str(p) for p in plot_result(res, args.plot)]
        except (RuntimeError, OSError) as exc:
            raise UserError(f"cannot plot: {exc}") from None
    if args.json:
        print(json.dumps(m, default=float))
        return 0
    w0, w1 = m["window_s"]
    print(f"{label}: {duration:g} s, gains {m['gains']}, form {res.form}, "
          f"scheduling {res.scheduling}")
    print(f"  errors over t ∈ [{w0:.1f}, {w1:.1f}] s:")
    print(f"    xy  RMS {m['rms_xy_m'] * 100:.2f} cm   max {m['max_xy_m'] * 100:.2f} cm")
    for ax in ("x", "y", "z"):
        print(f"    {ax}   RMS {m[f'rms_{ax}_m'] * 100:.2f} cm   max "
              f"{m[f'max_{ax}_m'] * 100:.2f} cm")
    print(f"    yaw RMS {math.degrees(m['rms_yaw_rad']):.3f}°   max "
          f"{math.degrees(m['max_yaw_rad']):.3f}°")
    if "settling_s" in m:
        for ax in ("x", "y", "z", "yaw"):
            print(f"    step {ax:3s} settling {_fmt(m['settling_s'][ax])} s   overshoot "
                  f"{m['overshoot_pct'][ax]:.1f} %")
    print(f"  max roll {math.degrees(m['max_roll_rad']):.2f}°, pitch "
          f"{math.degrees(m['max_pitch_rad']):.2f}°, tilt {math.degrees(m['max_tilt_rad']):.2f}°")
    print(f"  rotor speed {m['omega_min_radps']:.1f} … {m['omega_max_radps']:.1f} rad/s, "
          f"saturated {m['saturation_s']:.3f} s")
    print(f"  simulated in {res.wall_s:.3f} s ({m['realtime_factor']:.0f}× real time, "
          f"{res.engine} engine)")
    for f in m.get("plots", []):
        print(f"  wrote {f}")
    return 0


def _run_mc(args, traj, sched, form, duration, x0, label) -> int:
    from ..metrics import first_loop_s
    from ..sim import monte_carlo

    n = args.monte_carlo
    if n < 1 or n > 100_000:
        raise UserError("--monte-carlo N must be in 1..100000")
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    bar = tqdm(total=int(round(duration / sched.period_s)), unit="step", file=sys.stderr,
               desc=f"{n} vehicles", leave=False) if tqdm else None
    last = [0]

    def progress(k, total):
        if bar is not None:
            bar.update(k - last[0])
            last[0] = k

    try:
        res = monte_carlo(sched, traj, duration, n, seed=args.seed, form=form, x0=x0,
                          scheduling=args.scheduling, progress=progress, engine=args.engine)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    if bar is not None:
        bar.close()
    skip = min(first_loop_s(traj), 0.75 * duration)
    win = res.t >= skip
    exy = res.err_xy_m[win]
    rms = np.sqrt(np.mean(exy**2, axis=0))
    mx = np.max(exy, axis=0)
    final = np.linalg.norm(res.x_final[:, :3] - res.ref[-1, :3], axis=1)
    ok = res.finite & (res.tilt_max_rad < 1.0) & (final < 0.5)
    pct = (50, 90, 99)
    out = {
        "n_vehicles": n, "success_rate": float(np.mean(ok)),
        "success_criteria": "finite, tilt < 1 rad, final position error < 0.5 m",
        "rms_xy_m_percentiles": {f"p{p}": float(np.percentile(rms, p)) for p in pct},
        "max_xy_m_percentiles": {f"p{p}": float(np.percentile(mx, p)) for p in pct},
        "max_tilt_rad_percentiles": {f"p{p}": float(np.percentile(res.tilt_max_rad, p))
                                     for p in pct},
        "wall_s": res.wall_s, "vehicle_s_per_wall_s": n * duration / res.wall_s,
        "gains": sched.table_id, "trajectory": traj.kind,
        "trajectory_params": traj.model_dump(mode="json"), "form": form, "engine": res.engine,
        "window_s": [float(skip), float(res.t[-1])],
    }
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"{label}: Monte Carlo, {n} vehicles × {duration:g} s, gains {sched.table_id}, "
          f"form {form}")
    print(f"  success rate {out['success_rate'] * 100:.1f} % ({out['success_criteria']})")
    for key, name in (("rms_xy_m_percentiles", "xy RMS"), ("max_xy_m_percentiles", "xy max")):
        v = out[key]
        print(f"  {name:7s} p50 {v['p50'] * 100:.2f} cm  p90 {v['p90'] * 100:.2f} cm  "
              f"p99 {v['p99'] * 100:.2f} cm")
    v = out["max_tilt_rad_percentiles"]
    print(f"  max tilt p50 {math.degrees(v['p50']):.1f}°  p90 {math.degrees(v['p90']):.1f}°  "
          f"p99 {math.degrees(v['p99']):.1f}°")
    print(f"  simulated in {res.wall_s:.2f} s ({out['vehicle_s_per_wall_s']:.0f} vehicle-s/s, "
          f"{res.engine} engine)")
    return 0
