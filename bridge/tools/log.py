"""``spider-hil log summary|plot|export FLIGHT``: read flight-recorder files.

``FLIGHT`` is a ``.flight`` file, or a directory (its newest ``.flight`` file is used).

- ``summary`` — duration, time per mode, tracking metrics
  (:func:`spider_hil.metrics.tracking_metrics` over the TRACKING ticks, or the airborne
  ones when there were none), loop timing; ``--json`` for one JSON object.
- ``export`` — every tick as CSV (``--out FILE``, default stdout).
- ``plot`` — thesis-style figures (xy path against the reference, per-axis responses,
  rotor speeds) as PNG files in ``--out DIR`` (matplotlib, imported only here).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import numpy as np

from bridge.flight.recorder import Flight, read_events, read_flight

__all__ = ["register", "summarize", "export_csv", "plot_flight", "resolve_flight"]

_STATE_NAMES = ["x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz", "p", "q", "r"]
_REF_NAMES = ["x", "y", "z", "yaw", "vx", "vy", "vz", "yaw_rate", "ax", "ay", "az"]


def resolve_flight(path: str | Path) -> Path:
    """A flight file path (a directory → its newest ``.flight``)."""
    from spider_hil.cli import UserError

    p = Path(path)
    if p.is_dir():
        files = sorted(p.glob("*.flight"), key=lambda f: f.stat().st_mtime)
        if not files:
            raise UserError(f"no .flight files in {p}")
        return files[-1]
    if not p.exists():
        raise UserError(f"{p}: no such flight file")
    return p


def _load(path) -> Flight:
    from spider_hil.cli import UserError

    try:
        return read_flight(resolve_flight(path))
    except ValueError as exc:
        raise UserError(str(exc)) from None


class _Run:
    def __init__(self, rows):
        self.t = rows["t_s"].astype(float)
        self.x = rows["x_est"].astype(float)
        self.u = rows["u"].astype(float)
        self.ref = rows["ref"].astype(float)


def _pct(a: np.ndarray) -> dict:
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(a, [50, 99])
    return {"p50": round(float(p50), 4), "p99": round(float(p99), 4),
            "max": round(float(np.max(a)), 4)}


def summarize(flight: Flight) -> dict:
    """Summary of a flight as a JSON-ready dict.

    Returns
    -------
    dict
        ``file``, ``vehicle``, ``gains``, ``rows``, ``torn_bytes``, ``duration_s``
        (vehicle time), ``wall_s``, ``modes`` (seconds per mode), ``max_altitude_m``,
        ``tracking`` (metrics or None), ``timing`` (period error and compute time, ms).
    """
    from spider_hil.metrics import tracking_metrics

    r = flight.rows
    h = flight.header
    out: dict = {"file": str(flight.path), "vehicle": h.get("vehicle"),
                 "started_utc": h.get("started_utc"), "gains": h.get("gains"),
                 "lockstep": h.get("lockstep"), "rows": int(r.size),
                 "torn_bytes": flight.torn_bytes}
    if r.size == 0:
        out.update(duration_s=0.0, wall_s=0.0, modes={}, tracking=None, timing=None)
        return out
    period = float(h.get("period_s", 0.005))
    out["duration_s"] = round(float(r["t_s"][-1] - r["t_s"][0]) + period, 4)
    out["wall_s"] = round(float(r["wall_s"][-1] - r["wall_s"][0]), 4)
    names = h.get("modes", [])
    counts = np.bincount(r["mode"], minlength=len(names))
    out["modes"] = {names[i]: round(int(c) * period, 3) for i, c in enumerate(counts) if c}
    out["max_altitude_m"] = round(float(-np.min(r["x_est"][:, 2])), 4)
    out["stale_ticks"] = int(np.count_nonzero((r["flags"] & 1) == 0))
    modes = np.asarray(flight.modes)
    sel = modes == "TRACKING"
    if not np.any(sel):
        sel = np.isin(modes, ["HOLD", "TRACKING", "TAKEOFF", "LANDING"])
    tracking = None
    if np.count_nonzero(sel) >= 2:
        m = tracking_metrics(_Run(r[sel]), skip_s=0.0, step=False)
        tracking = dict(m)
        tracking["ticks"] = int(np.count_nonzero(sel))
    out["tracking"] = tracking
    out["timing"] = {"period_error_ms": _pct(np.abs(r["period_err_us"]) * 1e-3),
                     "compute_ms": _pct(r["compute_us"] * 1e-3)}
    out["events"] = read_events(flight.path)
    return out


def export_csv(flight: Flight, fh) -> int:
    """Write every row as CSV to ``fh``; returns the number of rows."""
    r = flight.rows
    names = flight.header.get("modes", [])
    cols = (["t_s", "wall_s", "obs_t_s"] + [f"obs_{n}" for n in _STATE_NAMES]
            + [f"est_{n}" for n in _STATE_NAMES] + [f"ref_{n}" for n in _REF_NAMES]
            + [f"u{i}_omega_sq_rad2ps2" for i in range(1, 5)]
            + ["period_err_us", "compute_us", "mode", "fresh", "saturated", "battery_v"]
            + [f"imu_a{a}_mps2" for a in "xyz"] + [f"imu_{a}_radps" for a in "pqr"])
    w = csv.writer(fh)
    w.writerow(cols)
    for row in r:
        # vehicle times are whole microseconds: written as such (no float noise)
        w.writerow([f"{float(row['t_s']):.6f}", f"{float(row['wall_s']):.6f}",
                    f"{float(row['obs_t_s']):.6f}"]
                   + [f"{v:.7g}" for v in row["x_obs"]] + [f"{v:.7g}" for v in row["x_est"]]
                   + [f"{v:.7g}" for v in row["ref"]] + [f"{v:.7g}" for v in row["u"]]
                   + [f"{row['period_err_us']:.6g}", f"{row['compute_us']:.6g}",
                      names[row["mode"]], int(row["flags"] & 1), int((row["flags"] >> 1) & 1),
                      f"{row['battery_v']:.4g}"]
                   + [f"{v:.7g}" for v in row["imu_acc"]] + [f"{v:.7g}" for v in row["imu_gyro"]])
    return int(r.size)


#: Modes in which the reference is flown (elsewhere it means nothing and is not drawn).
_CONTROLLED = ("TAKEOFF", "HOLD", "TRACKING", "LANDING", "FAILSAFE")
_MODE_COLORS = {"ARMED": "#dddddd", "TAKEOFF": "#cfe8ff", "HOLD": "#e6f5d0",
                "TRACKING": "#fff2cc", "LANDING": "#ffd9b3", "FAILSAFE": "#f4cccc",
                "KILLED": "#e06666", "DISARMED": "#ffffff"}


def plot_data(flight: Flight) -> dict:
    """What :func:`plot_flight` draws, as arrays (for tests and other plotters).

    Returns
    -------
    dict
        ``t_s`` (vehicle time, the CSV's and the summary's clock), ``x`` (N, 12) with yaw
        unwrapped onto the reference's branch, ``ref`` (N, 11) with NaN where the mode does
        not fly a reference (ARMED, DISARMED, KILLED: no spike at the ends), ``modes`` (N,),
        ``omega_radps`` (N, 4), ``error_m`` (N,) position tracking error (m); the
        reference's z is clipped at the floor.
    """
    r = flight.rows
    t = r["t_s"].astype(float)
    x, u = r["x_est"].astype(float), r["u"].astype(float)
    ref = r["ref"].astype(float).copy()
    modes = np.asarray(flight.modes)
    ref[~np.isin(modes, _CONTROLLED)] = np.nan
    # the landing segment aims 0.15 m below the floor to settle on it: the floor is the
    # reference the vehicle can reach (no dip, no error spike at touchdown)
    np.minimum(ref[:, 2], 0.0, out=ref[:, 2], where=np.isfinite(ref[:, 2]))
    # The vehicle reports yaw in [-π, π); references are continuous. Unwrap the flown yaw
    # and put it on the reference's branch so the two curves are comparable.
    yaw = np.unwrap(x[:, 5])
    ok = np.flatnonzero(np.isfinite(ref[:, 3]))
    if len(yaw) and ok.size:
        k = ok[0]
        yaw += 2 * np.pi * np.round((ref[k, 3] - yaw[k]) / (2 * np.pi))
    x[:, 5] = yaw
    err = np.linalg.norm(x[:, 0:3] - ref[:, 0:3], axis=1)
    return {"t_s": t, "x": x, "ref": ref, "modes": modes,
            "omega_radps": np.sqrt(np.maximum(u, 0.0)), "error_m": err}


def _shade_modes(ax, t, modes) -> None:
    if not len(t):
        return
    start = 0
    for i in range(1, len(t) + 1):
        if i == len(t) or modes[i] != modes[start]:
            m = str(modes[start])
            if m != "DISARMED":
                ax.axvspan(t[start], t[min(i, len(t) - 1)], color=_MODE_COLORS.get(m, "#eeeeee"),
                           alpha=0.6, lw=0, zorder=0)
            start = i


def plot_flight(flight: Flight, out_dir: Path, prefix: str | None = None) -> list[Path]:
    """Thesis-style figures as PNGs in ``out_dir``; returns the files written.

    Files are ``<prefix>xy.png`` (path), ``<prefix>axes.png`` (x, y, altitude, yaw and the
    tracking error against vehicle time, mode shading), ``<prefix>rotors.png`` (the four
    rotor speeds, each with ω_hover and ω_max); the prefix defaults to the flight file's
    stem and a dash. The time axis is vehicle time — the same clock as the CSV, the summary
    and the events.
    """
    try:
        import matplotlib
    except ImportError:
        from spider_hil.cli import UserError

        raise UserError("plots need matplotlib: pip install 'spider-hil[plot]' "
                        "(summary and export work without it)") from None

    matplotlib.use("Agg")
    import matplotlib.patches as mpatches
    import matplotlib.pyplot as plt

    from spider_hil.airframe import ROLLING_SPIDER
    from spider_hil.model import hover_equilibrium

    out_dir.mkdir(parents=True, exist_ok=True)
    d = plot_data(flight)
    t, x, ref, modes = d["t_s"], d["x"], d["ref"], d["modes"]
    stem = flight.path.stem
    prefix = f"{stem}-" if prefix is None else prefix
    files = []
    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(ref[:, 1], ref[:, 0], "k--", lw=1, label="reference")
    ax.plot(x[:, 1], x[:, 0], "b", lw=1, label="flown")
    ax.set_xlabel("y east (m)")
    ax.set_ylabel("x north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend()
    ax.set_title(f"{stem}: path")
    files.append(out_dir / f"{prefix}xy.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    fig, axs = plt.subplots(5, 1, figsize=(9, 11), sharex=True)
    panels = [("x north (m)", x[:, 0], ref[:, 0]), ("y east (m)", x[:, 1], ref[:, 1]),
              ("altitude (m) = −z", -x[:, 2], -ref[:, 2]), ("yaw (rad)", x[:, 5], ref[:, 3]),
              ("tracking error (m)", d["error_m"], None)]
    for ax, (label, flown, want) in zip(axs, panels, strict=True):
        _shade_modes(ax, t, modes)
        if want is not None:
            ax.plot(t, want, "k--", lw=1, label="reference")
        ax.plot(t, flown, "b", lw=1, label="flown" if want is not None else "|x − r|")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axs[0].legend(loc="upper right")
    present = [m for m in _MODE_COLORS if m in set(modes.tolist()) and m != "DISARMED"]
    axs[-1].legend(handles=[mpatches.Patch(color=_MODE_COLORS[m], label=m) for m in present],
                   loc="upper right", ncol=min(4, max(1, len(present))), fontsize=8,
                   title="mode")
    axs[-1].set_xlabel("vehicle time t (s)")
    axs[0].set_title(f"{stem}: responses")
    fig.tight_layout()
    files.append(out_dir / f"{prefix}axes.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    af = ROLLING_SPIDER
    w_hover = float(np.sqrt(hover_equilibrium(0.0, (0.0, 0.0, -1.0), af)[1][0]))
    w_max = float(np.sqrt(af.omega_sq_max))
    fig, axs = plt.subplots(2, 2, figsize=(10, 6), sharex=True, sharey=True)
    for i, ax in enumerate(axs.flat):
        _shade_modes(ax, t, modes)
        ax.plot(t, d["omega_radps"][:, i], lw=1, color=f"C{i}", label=f"ω{i + 1}")
        ax.axhline(w_hover, color="k", ls=":", lw=1, label=f"ω_hover {w_hover:.0f}")
        ax.axhline(w_max, color="r", ls="--", lw=1, label=f"ω_max {w_max:.0f}")
        ax.set_title(f"rotor {i + 1}")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    for ax in axs[-1]:
        ax.set_xlabel("vehicle time t (s)")
    for ax in axs[:, 0]:
        ax.set_ylabel("ω (rad/s)")
    fig.tight_layout()
    files.append(out_dir / f"{prefix}rotors.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files


def _cmd_summary(args) -> int:
    s = summarize(_load(args.flight))
    if args.json:
        print(json.dumps(s, default=float))
        return 0
    print(f"flight {s['file']}  vehicle {s['vehicle']}  rows {s['rows']}"
          + (f"  (torn tail {s['torn_bytes']} B ignored)" if s["torn_bytes"] else ""))
    print(f"  duration {s.get('duration_s', 0):.2f} s (vehicle time), wall "
          f"{s.get('wall_s', 0):.2f} s, max altitude {s.get('max_altitude_m', 0):.2f} m")
    print("  modes: " + ", ".join(f"{k} {v:.2f} s" for k, v in s.get("modes", {}).items()))
    tr = s.get("tracking")
    if tr:
        print(f"  tracking ({tr['ticks']} ticks): rms xy {tr['rms_xy_m'] * 100:.2f} cm, max xy "
              f"{tr['max_xy_m'] * 100:.2f} cm, rms z {tr['rms_z_m'] * 100:.2f} cm, rms yaw "
              f"{tr['rms_yaw_rad']:.4f} rad, max tilt {tr['max_tilt_rad']:.3f} rad")
    for e in s.get("events", []):
        print(f"  t={e.get('t', 0):9.3f} s  {e.get('from')} -> {e.get('to')}: {e.get('reason')}")
    tm = s.get("timing")
    if tm:
        pe, pc = tm["period_error_ms"], tm["compute_ms"]
        print(f"  timing: period error p50/p99/max {pe['p50']}/{pe['p99']}/{pe['max']} ms, "
              f"compute p50/p99/max {pc['p50']}/{pc['p99']}/{pc['max']} ms")
    return 0


def _cmd_export(args) -> int:
    fl = _load(args.flight)
    if getattr(args, "format", "csv") == "mcap":
        if args.out in (None, "-"):
            raise SystemExit("spider-hil log export: --format mcap needs -o FILE.mcap")
        try:
            from bridge.tools.foxglove import export_mcap
        except ModuleNotFoundError as exc:
            raise SystemExit(f"spider-hil log export: {exc.name} is not installed: pip "
                             "install 'spider-hil[foxglove]'") from None
        stats = export_mcap(fl, args.out)
        print(f"wrote {stats['published']} states and {stats['events']} events to "
              f"{args.out} (MCAP, log time = vehicle time)", file=sys.stderr)
        return 0
    if args.out in (None, "-"):
        try:
            export_csv(fl, sys.stdout)
            sys.stdout.flush()
        except BrokenPipeError:  # e.g. `| head`: the reader left; not an error
            import os

            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    else:
        with open(args.out, "w", newline="") as fh:
            n = export_csv(fl, fh)
        print(f"wrote {n} rows to {args.out}", file=sys.stderr)
    return 0


def _cmd_plot(args) -> int:
    fl = _load(args.flight)
    for f in plot_flight(fl, Path(args.out)):
        print(f)
    return 0


def register(sub) -> None:
    """Add the ``log`` verb to the ``spider-hil`` sub-parsers."""
    p = sub.add_parser("log", help="read flight-recorder files (summary, plot, export)",
                       description=__doc__.split("\n\n")[1] if __doc__ else None,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    lsub = p.add_subparsers(dest="log_verb", metavar="ACTION", required=True)
    s = lsub.add_parser("summary", help="duration, modes, tracking metrics, timing")
    s.add_argument("flight", help=".flight file or a directory (newest file)")
    s.add_argument("--json", action="store_true", help="one JSON object")
    s.set_defaults(func=_cmd_summary)
    e = lsub.add_parser("export", help="every tick as CSV, or MCAP for Foxglove")
    e.add_argument("flight")
    e.add_argument("--format", choices=("csv", "mcap"), default="csv",
                   help="csv (default; columns in docs/flight-files.md) or mcap (the live "
                        "Foxglove channels, log time = vehicle time)")
    e.add_argument("--out", "-o", default=None, help="output file (CSV default: stdout)")
    e.set_defaults(func=_cmd_export)
    g = lsub.add_parser("plot", help="xy path, per-axis responses, rotor speeds (PNG)")
    g.add_argument("flight")
    g.add_argument("--out", "-o", default="out/plots", help="directory (default out/plots)")
    g.set_defaults(func=_cmd_plot)
