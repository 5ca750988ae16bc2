"""``spider-hil fit FLIGHT --mass-kg M``: identify the airframe from a flight file.

Reads a ``.flight`` file (or a folder's newest) with the flight recorder's reader, fits the
identifiable ratios (:mod:`spider_hil.identify`), prints them with their uncertainties and
what the flight did not excite, and optionally writes an ``[airframe]`` TOML (``--out``)
and a report folder (``--report``: markdown, plus residual plots with the ``plot`` extra).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from . import UserError

#: Modes in which the controller flies the vehicle (rows the fit may use).
_FLYING = ("TAKEOFF", "HOLD", "TRACKING", "LANDING", "FAILSAFE")
#: Plausible weighed masses (kg): a minidrone, not grams typed as kilograms.
_MASS_RANGE_KG = (0.005, 5.0)


def register(sub: argparse._SubParsersAction) -> None:
    """Add the ``fit`` verb."""
    from ..airframe import ROLLING_SPIDER as RS

    p = sub.add_parser(
        "fit", help="identify the airframe (thrust and control effectiveness) from a flight",
        description="Fit what a flight can identify — ka/m, ka·d/Ixx, ka·d/Iyy, km/Izz and "
                    "the motor time constant — with moving-block bootstrap uncertainties, "
                    "and derive an [airframe] TOML from them and the weighed mass "
                    "(docs/identification.md). Fly `spider-hil fly ident` to excite every "
                    "axis; a hover identifies the thrust balance only.")
    p.add_argument("flight", help="a .flight file, or a folder (its newest flight)")
    p.add_argument("--mass-kg", dest="mass_kg", type=float, required=True,
                   help="the vehicle's weighed mass (kg), e.g. 0.068")
    p.add_argument("--out", type=Path, default=None, metavar="FILE.toml",
                   help="write the identified [airframe] table here")
    p.add_argument("--report", type=Path, default=None, metavar="DIR",
                   help="write report.md (and residual plots with matplotlib) into DIR")
    p.add_argument("--arm-m", dest="arm_m", type=float, default=RS.arm_m,
                   help=f"rotor lever arm d (m; default nominal {RS.arm_m})")
    p.add_argument("--rotor-radius-m", dest="rotor_radius_m", type=float,
                   default=RS.rotor_radius_m,
                   help=f"rotor radius (m; default nominal {RS.rotor_radius_m})")
    p.add_argument("--air-density", dest="air_density_kgpm3", type=float,
                   default=RS.air_density_kgpm3,
                   help=f"air density (kg/m³; default nominal {RS.air_density_kgpm3})")
    p.add_argument("--source", choices=("auto", "truth", "estimate"), default="auto",
                   help="state to fit: the observation (truth links), the estimate, or auto "
                        "(the observation when the flight has it)")
    p.add_argument("--delay-ticks", dest="delay_ticks", default="auto", metavar="D|auto",
                   help="command-to-effect delay in ticks (a multiple of 0.5 within -1…3), "
                        "or auto (default): the one with the smallest residual. It trades "
                        "off against the motor lag on noisy data: give it for an estimate")
    p.add_argument("--no-motor-tau", dest="motor_tau", action="store_false",
                   help="assume no motor lag (do not fit τ)")
    p.add_argument("--n-boot", dest="n_boot", type=int, default=100,
                   help="bootstrap replicates (default 100: ~6 s of CPU for a 10 s flight)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def flight_data(flight, source: str = "auto"):
    """:class:`spider_hil.identify.FlightData` of a flight read by ``bridge.flight.recorder``.

    Parameters
    ----------
    flight : bridge.flight.recorder.Flight
    source : {"auto", "truth", "estimate"}

    Returns
    -------
    FlightData
    """
    from ..identify import FlightData

    r = flight.rows
    if r.size == 0:
        raise UserError(f"{flight.path}: the flight has no rows")
    names = flight.header.get("modes", [])
    modes = np.asarray([names[i] if i < len(names) else "?" for i in r["mode"]])
    flying = np.isin(modes, _FLYING) & ((r["flags"] & 1) == 1)
    x_obs = r["x_obs"].astype(float)
    obs_ok = bool(np.any(flying)) and bool(np.all(np.isfinite(x_obs[flying])))
    if source == "auto":
        source = "truth" if obs_ok else "estimate"
    if source == "truth" and not obs_ok:
        raise UserError(f"{flight.path}: no observation state (a sensor link): use "
                        "--source estimate")
    state = x_obs if source == "truth" else r["x_est"].astype(float)
    fields = r.dtype.names or ()
    acc = r["imu_acc"].astype(float) if "imu_acc" in fields else None
    gyro = r["imu_gyro"].astype(float) if "imu_gyro" in fields else None
    bv = r["battery_v"].astype(float) if "battery_v" in fields else None
    period = float(flight.header.get("period_s", 0.005))
    return FlightData(t_s=r["t_s"].astype(float), state=state, u=r["u"].astype(float),
                      valid=flying & np.all(np.isfinite(state), axis=1), period_s=period,
                      source=source, battery_v=bv, imu_acc_mps2=acc, imu_gyro_radps=gyro)


def _check_args(args) -> None:
    lo, hi = _MASS_RANGE_KG
    m = args.mass_kg
    if not (math.isfinite(m) and lo <= m <= hi):
        raise UserError(f"--mass-kg {m:g}: the weighed mass in kg must be within "
                        f"{lo:g}…{hi:g} (a Rolling Spider weighs about 0.068 kg)")
    for flag, v in (("--arm-m", args.arm_m), ("--rotor-radius-m", args.rotor_radius_m),
                    ("--air-density", args.air_density_kgpm3)):
        if not (math.isfinite(v) and v > 0):
            raise UserError(f"{flag} must be a positive number, got {v:g}")
    if args.delay_ticks != "auto":
        try:
            d = float(args.delay_ticks)
        except ValueError:
            d = math.nan
        if not (-1.0 <= d <= 3.0 and (2 * d).is_integer()):
            raise UserError(f"--delay-ticks {args.delay_ticks}: a multiple of 0.5 within "
                            "-1…3, or auto")
    if args.n_boot < 20 or args.n_boot > 10000:
        raise UserError("--n-boot must be within 20…10000")
    if args.out is not None and not args.out.parent.is_dir():
        raise UserError(f"--out: directory {args.out.parent} does not exist")


def run(args: argparse.Namespace) -> int:
    """Run the ``fit`` verb."""
    _check_args(args)
    from bridge.flight.recorder import read_flight
    from bridge.tools.log import resolve_flight  # lazily: the core imports no bridge code

    from ..identify import airframe_toml_text, derive_airframe, identify

    path = resolve_flight(args.flight)
    try:
        flight = read_flight(path)
    except (ValueError, OSError) as exc:
        raise UserError(str(exc)) from None
    data = flight_data(flight, args.source)
    geo = {"arm_m": args.arm_m, "rotor_radius_m": args.rotor_radius_m,
           "air_density_kgpm3": args.air_density_kgpm3}
    try:
        delay = None if args.delay_ticks == "auto" else float(args.delay_ticks)
        ident = identify(data, args.mass_kg, fit_motor_tau=args.motor_tau, n_boot=args.n_boot,
                         seed=args.seed, delay_ticks=delay, **geo)
        derived = derive_airframe(ident, args.mass_kg, **geo)
    except ValueError as exc:
        raise UserError(f"{path}: {exc}") from None
    toml_text = airframe_toml_text(derived, ident, source=str(path))
    if args.out is not None:
        args.out.write_text(toml_text, encoding="utf-8")
    report_files: list[str] = []
    if args.report is not None:
        report_files = write_report(args.report, ident, derived, toml_text, str(path))
    if args.json:
        print(json.dumps(summary(ident, derived, str(path), args.out, report_files)))
        return 0
    print(f"{path}: {ident.n_rows} rows of {ident.source} state fitted "
          f"(thrust from {ident.thrust_source}, delay {ident.delay_ticks} tick(s), "
          f"{ident.n_boot} bootstrap replicates of {ident.block_s:g} s blocks)")
    for e in ident.ratios.values():
        print(f"  {e.name:12s} {e.text()}")
    for name in ("ct", "ixx_kgm2", "iyy_kgm2", "izz_kgm2", "motor_tau_s"):
        e = derived["fields"][name]
        txt = (f"{e.value:.5g} ± {e.std:.2g}" if e.identified else
               f"not identified (nominal {e.value:.5g} kept)")
        print(f"  → {name:12s} {txt}")
    nid = ident.not_identified
    print("  not identified: " + (", ".join(nid) if nid else "none (every axis excited)"))
    print(f"  voltage: {ident.voltage['treatment']}")
    print("  residual RMS: " + ", ".join(
        f"{ax} {v:.3g}" for ax, v in ident.residual_rms.items()))
    if args.out is not None:
        print(f"wrote {args.out}")
    for f in report_files:
        print(f"wrote {f}")
    return 0


def summary(ident, derived, path: str, out, report_files) -> dict:
    """JSON-ready summary of a fit."""
    def est(e):
        return {"value": e.value, "std": e.std, "lo": e.lo, "hi": e.hi,
                "identified": e.identified, "note": e.note, "unit": e.unit}

    return {"flight": path, "source": ident.source, "rows": ident.n_rows,
            "thrust_source": ident.thrust_source, "delay_ticks": ident.delay_ticks,
            "n_boot": ident.n_boot, "block_s": ident.block_s, "window_s": ident.window_s,
            "ratios": {k: est(e) for k, e in ident.ratios.items()},
            "airframe": {k: est(e) for k, e in derived["fields"].items()},
            "not_identified": ident.not_identified, "excitation": ident.excitation,
            "residual_rms": ident.residual_rms, "signal_rms": ident.signal_rms,
            "voltage": ident.voltage, "out": None if out is None else str(out),
            "report": report_files}


_AXIS_UNIT = {"thrust": "m/s²", "roll": "rad/s²", "pitch": "rad/s²", "yaw": "rad/s²"}


def write_report(directory: Path, ident, derived, toml_text: str, path: str) -> list[str]:
    """Write ``report.md`` (and ``fit-axes.png``, ``fit-voltage.png`` with matplotlib).

    Returns
    -------
    list of str
        The files written.
    """
    from ..identify import AXES

    directory = Path(directory)
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--report {directory}: {exc.strerror or exc}") from None
    files: list[str] = []
    plots, plot_note = _plots(directory, ident)
    lines = [f"# Airframe identification: {Path(path).name}", "",
             f"Flight `{path}`: {ident.n_rows} rows of the {ident.source} state "
             f"(thrust from the {ident.thrust_source}), Savitzky–Golay window "
             f"{ident.window_s * 1e3:.0f} ms, command delay {ident.delay_ticks} tick(s) "
             f"(chosen by the data). Uncertainties: ±1 std (and 95 % percentile intervals) "
             f"of a moving-block bootstrap, {ident.n_boot} replicates of {ident.block_s:g} s "
             "blocks.", "",
             "## Identified ratios", "",
             "| ratio | value | ±1 std | 95 % interval | unit |", "|---|---|---|---|---|"]
    for e in ident.ratios.values():
        if e.identified:
            lines.append(f"| `{e.name}` | {e.value:.5g} | {e.std:.2g} | [{e.lo:.5g}, "
                         f"{e.hi:.5g}] | {e.unit} |")
        else:
            lines.append(f"| `{e.name}` | **not identified** | — | — | {e.note} |")
    lines += ["", "## Airframe (`[airframe]` TOML)", "",
              "Derived with the weighed mass, the stated lever arm, rotor radius and air "
              "density, and Cq = Ct·sqrt(Ct/2):", "",
              "| field | value | ±1 std | note |", "|---|---|---|---|"]
    for e in derived["fields"].values():
        std = "—" if e.std is None else f"{e.std:.2g}"
        lines.append(f"| `{e.name}` | {e.value:.6g} | {std} | "
                     f"{e.note if e.identified else '**not identified**: ' + e.note} |")
    nid = ident.not_identified
    lines += ["", "## What the flight did not excite", "",
              ("Nothing: every ratio is identified." if not nid else
               "; ".join(f"`{n}`: {ident.ratios[n].note}" for n in nid) + "."), "",
              "Input spread per axis (std of the axis's command over the mean per-rotor ω²): "
              + ", ".join(f"{ax} {v * 100:.2g} %" for ax, v in ident.excitation.items())
              + ".", "",
              "## Battery voltage", "", ident.voltage["treatment"][:1].upper()
              + ident.voltage["treatment"][1:] + ".", "",
              "## Residuals", "", "| axis | residual RMS | signal RMS | unit |",
              "|---|---|---|---|"]
    for ax in AXES:
        lines.append(f"| {ax} | {ident.residual_rms[ax]:.3g} | {ident.signal_rms[ax]:.3g} | "
                     f"{_AXIS_UNIT[ax]} |")
    lines += [""]
    if plots:
        lines += [f"![{p.stem}]({p.name})" for p in plots] + [""]
    else:
        lines += [plot_note, ""]
    lines += ["## The TOML", "", "```toml", toml_text.rstrip(), "```", ""]
    md = directory / "report.md"
    md.write_text("\n".join(lines), encoding="utf-8")
    files.append(str(md))
    files += [str(p) for p in plots]
    return files


def _plots(directory: Path, ident) -> tuple[list[Path], str]:
    """Residual plots; ``([], why)`` without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return [], ("No plots: matplotlib is not installed (`pip install "
                    "'spider-hil[plot]'`); the figures above are the whole report.")
    from ..identify import AXES

    s = ident.series
    t = s["t_s"]
    out = []
    fig, axs = plt.subplots(4, 2, figsize=(12, 10), sharex=True)
    for j, ax in enumerate(AXES):
        a = axs[j, 0]
        a.plot(t, s["measured"][:, j], ".", ms=1.5, label="measured")
        a.plot(t, s["fitted"][:, j], "-", lw=0.8, label="fitted")
        a.set_ylabel(f"{ax} ({_AXIS_UNIT[ax]})")
        r = axs[j, 1]
        r.plot(t, s["fitted"][:, j] - s["measured"][:, j], ".", ms=1.5, color="C3")
        r.set_ylabel(f"residual ({_AXIS_UNIT[ax]})")
    axs[0, 0].legend(loc="upper right")
    axs[-1, 0].set_xlabel("t (s)")
    axs[-1, 1].set_xlabel("t (s)")
    fig.tight_layout()
    p = directory / "fit-axes.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    out.append(p)
    bv = s.get("battery_v")
    if bv is not None and np.any(np.isfinite(bv)):
        fig, a = plt.subplots(figsize=(6, 4))
        rel = (s["fitted"][:, 0] - s["measured"][:, 0]) / np.maximum(
            np.abs(s["fitted"][:, 0]), 1e-9)
        a.plot(bv, rel * 100, ".", ms=2)
        a.set_xlabel("battery voltage (V)")
        a.set_ylabel("thrust residual (% of fitted)")
        a.set_title("thrust residual against voltage")
        fig.tight_layout()
        p = directory / "fit-voltage.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        out.append(p)
    return out, ""
