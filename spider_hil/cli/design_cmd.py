"""The ``design`` verb: one LQR tracking design, its gains and robustness (docs/design.md §1–§2).

``spider-hil design --preset step-4 [--psi RAD] [--q 16 floats] [--r 4 floats] [--json]``
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings

import numpy as np

from . import UserError


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``design`` verb to the ``spider-hil`` parser."""
    from spider_hil.presets import PRESETS

    p = sub.add_parser(
        "design", help="LQR tracking design: gains, spectral radius, δ1, δ2, margins",
        description="Digital LQR tracking design at hover (docs/design.md §1) and its "
                    "stability robustness (§2). Presets: " + ", ".join(PRESETS) + ".")
    p.add_argument("--preset", default="step-4", help="named thesis design (default step-4)")
    p.add_argument("--psi", type=float, default=None, metavar="RAD",
                   help="linearisation yaw ψ in rad (default: the preset's, π/6)")
    p.add_argument("--q", default=None, metavar="Q1,…,Q16",
                   help="16 comma-separated Q diagonal entries (12 states, 4 integrators)")
    p.add_argument("--r", default=None, metavar="R1,…,R4",
                   help="4 comma-separated R diagonal entries")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def parse_diag(text: str, n: int, name: str, positive: bool) -> list[float]:
    """Parse ``n`` comma-separated finite floats (≥ 0, or > 0 with ``positive``)."""
    parts = [s.strip() for s in text.split(",")]
    if len(parts) != n:
        raise UserError(f"--{name} needs {n} comma-separated numbers, got {len(parts)}")
    vals = []
    for i, s in enumerate(parts, 1):
        try:
            v = float(s)
        except ValueError:
            raise UserError(f"--{name} entry {i} is not a number: {s!r}") from None
        if not math.isfinite(v):
            raise UserError(f"--{name} entry {i} must be finite, got {s!r}")
        if v < 0 or (positive and v == 0):
            raise UserError(f"--{name} entry {i} must be {'> 0' if positive else '≥ 0'}, "
                            f"got {v:g}")
        vals.append(v)
    return vals


def run(args: argparse.Namespace) -> int:
    """Design, then print the summary (or JSON)."""
    from spider_hil.design import design_tracking
    from spider_hil.presets import get_preset
    from spider_hil.robustness import robustness

    try:
        preset = get_preset(args.preset)
    except KeyError as exc:
        raise UserError(exc.args[0]) from None
    q = parse_diag(args.q, 16, "q", False) if args.q is not None else list(preset.q_diag)
    r = parse_diag(args.r, 4, "r", True) if args.r is not None else list(preset.r_diag)
    psi = preset.yaw_rad if args.psi is None else args.psi
    if not math.isfinite(psi):
        raise UserError("--psi must be finite")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # scipy's DARE chatter
            d = design_tracking(psi, q, r, position_ned_m=preset.position_ned_m)
    except (ValueError, np.linalg.LinAlgError) as exc:
        given = [flag for flag, v in (("--q", args.q), ("--r", args.r), ("--psi", args.psi))
                 if v is not None]
        what = f"preset {preset.name}" + (f" with {', '.join(given)}" if given else "")
        raise UserError(f"design failed ({what}): {exc}") from None
    rb = robustness(d)
    out = {
        "preset": preset.name, "psi_rad": psi, "period_s": d.period_s,
        "q_diag": q, "r_diag": r,
        **rb.to_json_dict(),
        "dare_residual": d.dare_residual,
        "K1": d.K1.tolist(), "K2": d.K2.tolist(),
        "x_bar": d.x_bar.tolist(), "u_bar": d.u_bar.tolist(),
    }
    if args.json:
        print(json.dumps(out, allow_nan=False))
        return 0
    w = sys.stdout.write
    w(f"design     preset {preset.name} at ψ = {psi:.6g} rad ({math.degrees(psi):.4g}°), "
      f"T = {d.period_s * 1e3:g} ms\n")
    w(f"weights    Q diag {_fmt(q)}\n           R diag {_fmt(r)}\n")
    w(f"gains      ‖K1‖ = {np.linalg.norm(d.K1):.6g}, ‖K2‖ = {np.linalg.norm(d.K2):.6g} "
      f"(rad²/s² per state unit); DARE residual {d.dare_residual:.1e}\n")
    with np.printoptions(precision=4, suppress=False, linewidth=120):
        w(f"K1 =\n{d.K1}\nK2 =\n{d.K2}\n")
    w(f"stability  spectral radius ρ(Φ − ΓK) = {rb.spectral_radius:.8f}\n")
    w(f"robustness δ1 = {rb.delta1:.6f} (‖H1‖∞ = {rb.hinf_h1:.6f}), "
      f"δ2 = {rb.delta2:.6f} (‖H2‖∞ = {rb.hinf_h2:.6f})\n")
    ugm = "∞" if not math.isfinite(rb.ugm_db) else f"{rb.ugm_db:.2f} dB"
    lgm = "−∞" if not math.isfinite(rb.lgm_db) else f"{rb.lgm_db:.2f} dB"
    w(f"margins    UGM ≥ {ugm}, LGM ≤ {lgm}, PM ≥ {rb.pm_deg:.2f}°\n")
    return 0


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:g}" for x in v) + "]"
