"""The ``gains`` verb: ``spider-hil gains build FILE.toml [-o OUT]`` and ``gains show FILE``."""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

from . import UserError


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``gains build`` and ``gains show`` to the ``spider-hil`` parser."""
    p = sub.add_parser("gains", help="build and inspect yaw gain tables (docs/gain-tables.md)",
                       description="Build gain tables from TOML specs in gains/ and inspect "
                                   "table files.")
    gsub = p.add_subparsers(dest="gains_cmd", metavar="ACTION")
    b = gsub.add_parser("build", help="design every point of a spec and write the table",
                        description="Design a gain table from a TOML spec and write it "
                                    "(default: the spec's path with .npz).")
    b.add_argument("spec", type=Path, help="table spec, e.g. gains/sched-1deg-vel.toml")
    b.add_argument("-o", "--output", type=Path, default=None,
                   help="output table file (default: the spec's path with suffix .npz)")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    b.set_defaults(func=_build)
    s = gsub.add_parser("show", help="summarise a table file (validates it first)",
                        description="Load (and so validate) a table, print its grid, "
                                    "spectral radius range, worst δ1/δ2 and margins.")
    s.add_argument("table", type=Path, help="table file, e.g. gains/sched-1deg-vel.npz")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=_show)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _build(args: argparse.Namespace) -> int:
    from spider_hil.design import DesignError
    from spider_hil.gaintable import GainTableError, build_schedule, load_spec, save_table

    try:
        spec = load_spec(args.spec)
    except GainTableError as exc:
        raise UserError(str(exc)) from None
    out = args.output or args.spec.with_suffix(".npz")
    if not out.parent.is_dir():
        raise UserError(f"output directory {out.parent} does not exist")
    t0 = time.perf_counter()
    try:
        sched = build_schedule(spec, progress=not args.no_progress)
    except DesignError as exc:
        raise UserError(f"{args.spec}: not written: table {spec.name!r}: {exc}") from None
    wall = time.perf_counter() - t0
    worst = max(float(np.max(sched.spectral_radius)), float(np.max(sched.spectral_radius_mid)))
    if worst >= 1.0:
        where = "a grid point" if np.max(sched.spectral_radius) >= 1.0 else "a midpoint"
        raise UserError(f"{args.spec}: not written: the closed loop is unstable at {where} "
                        f"(spectral radius {worst:.6f} ≥ 1); use a finer spacing")
    digest = save_table(out, sched, spec)
    print(f"wrote {out}: {spec.kind}, {sched.n_points} design(s) in {wall:.2f} s, "
          f"spectral radius ≤ {float(np.max(sched.spectral_radius_mid)):.6f} "
          f"(grid and midpoints), sha256 {digest}")
    return 0


def summarize(sched) -> dict:
    """Summary figures of a loaded table (what ``gains show`` prints)."""
    from spider_hil.robustness import margins_from_deltas

    d1 = float(np.min(sched.delta1))
    d2 = float(np.min(sched.delta2))
    ugm, lgm, pm = margins_from_deltas(d1, d2)
    grid = ("equivariant (exact at every yaw from one design at ψ = 0)"
            if sched.kind == "equivariant" else
            f"{sched.n_points} points, Δ = {math.degrees(sched.spacing_rad):.6g}°")

    def fin(v):
        return v if math.isfinite(v) else None

    return {
        "table_id": sched.table_id, "kind": sched.kind, "n_points": sched.n_points,
        "spacing_deg": math.degrees(sched.spacing_rad), "grid": grid,
        "period_s": sched.period_s, "scheduling": sched.scheduling,
        "spectral_radius_min": float(np.min(sched.spectral_radius)),
        "spectral_radius_max": float(np.max(sched.spectral_radius)),
        "spectral_radius_mid_max": float(np.max(sched.spectral_radius_mid)),
        "delta1_min": d1, "delta2_min": d2,
        "delta1_max": float(np.max(sched.delta1)), "delta2_max": float(np.max(sched.delta2)),
        "ugm_db": fin(ugm), "lgm_db": fin(lgm), "pm_deg": pm,
        "sha256": sched.sha256,
        "description": sched.spec.description if sched.spec is not None else "",
    }


def _show(args: argparse.Namespace) -> int:
    import json

    from spider_hil.gaintable import GainTableError, load_table

    try:
        sched = load_table(args.table)
    except GainTableError as exc:
        raise UserError(str(exc)) from None
    s = summarize(sched)
    if args.json:
        print(json.dumps(s, allow_nan=False))
        return 0
    w = sys.stdout.write
    w(f"table      {args.table} ({s['table_id']}): {s['description']}\n")
    w(f"grid       {s['grid']}, T = {s['period_s'] * 1e3:g} ms, scheduled on "
      f"{s['scheduling']}\n")
    w(f"ρ(Φ_cl)    grid {s['spectral_radius_min']:.6f} … {s['spectral_radius_max']:.6f}, "
      f"midpoints ≤ {s['spectral_radius_mid_max']:.6f}\n")
    w(f"δ1, δ2     worst over the circle {s['delta1_min']:.4f}, {s['delta2_min']:.4f} "
      f"(best {s['delta1_max']:.4f}, {s['delta2_max']:.4f})\n")
    ugm = "∞" if s["ugm_db"] is None else f"{s['ugm_db']:.2f} dB"
    lgm = "−∞" if s["lgm_db"] is None else f"{s['lgm_db']:.2f} dB"
    w(f"margins    UGM ≥ {ugm}, LGM ≤ {lgm}, PM ≥ {s['pm_deg']:.2f}° (worst δ)\n")
    w(f"sha256     {s['sha256']}\n")
    return 0
