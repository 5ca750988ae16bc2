"""Airframe identification end to end: fly ident on a perturbed plant, fit, re-design, fly.

For each link profile (``truth``: ``sim+udp``, the service sees the plant's state;
``sensors``: ``spider+udp`` sensors profile, the service flies its estimate):

1. the software plant (lockstep) flies a perturbed airframe (``PERTURBED`` below, written
   to a TOML and given as ``spider-hil plant --airframe``), no wind, no gusts; the service
   flies it with the *nominal* gains (``gains/exact-vel.npz``): arm, take off to 1 m,
   ``ident``, land — a flight file;
2. ``spider-hil fit FLIGHT --mass-kg M --out fitted.toml --report DIR`` (the command as a
   user types it), checked against the true airframe: thrust balance ``ka/m`` within 2 %,
   control effectiveness ``ka·d/Ixx``, ``ka·d/Iyy``, ``km/Izz`` within 10 %;
3. ``spider-hil gains build`` of ``gains/exact-vel.toml``'s weights for the fitted
   airframe (equivariant: one design, fast);
4. the same tracking flight (take off to 1 m, hover 3 s, figure-8 1 m × 1 m with
   Tp 4 s for one loop, land) with the nominal and with the fitted table, on the same
   plant in the same run; tracking error of the *true* position against the reference.

The examples/airframe-heavy.toml airframe (mass ×1.15, Ct ×0.90) is not used: it lifts off
late with the nominal gains (the take-off's integrators build the missing thrust on the
ground), and the bench's milder perturbation keeps every axis inside the fit's tolerances
from the first flight.

``python -m bench ident`` (``--quick``: truth profile only).
"""

from __future__ import annotations

import math
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

from spider_hil.airframe import ROLLING_SPIDER, Airframe, airframe_toml, load_airframe_toml

#: The plant's airframe: heavier, weaker rotors, other inertias, a motor lag.
PERTURBED = ROLLING_SPIDER.model_copy(update={
    "mass_kg": 0.068 * 1.05, "ct": 0.0107 * 0.97, "ixx_kgm2": 0.0686e-3 * 0.90,
    "iyy_kgm2": 0.092e-3 * 1.10, "izz_kgm2": 0.1366e-3 * 1.20, "motor_tau_s": 0.015})
PERTURBED = Airframe.model_validate(PERTURBED.fingerprint())
NOMINAL_TABLE = Path("gains/exact-vel.npz")
NOMINAL_SPEC = Path("gains/exact-vel.toml")
TOL = {"ka_m": 0.02, "kad_ixx": 0.10, "kad_iyy": 0.10, "km_izz": 0.10}


def ratios(af: Airframe) -> dict:
    """The identifiable combinations of an airframe."""
    return {"ka_m": af.ka / af.mass_kg, "kad_ixx": af.ka * af.arm_m / af.ixx_kgm2,
            "kad_iyy": af.ka * af.arm_m / af.iyy_kgm2, "km_izz": af.km / af.izz_kgm2,
            "motor_tau_s": af.motor_tau_s}


def _cli(*args: str) -> str:
    cmd = [sys.executable, "-m", "spider_hil", *args]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: exit {p.returncode}: {p.stderr.strip()}")
    return p.stdout


def _wait(pred, timeout_s: float, what: str) -> None:
    t0 = time.monotonic()
    while not pred():
        if time.monotonic() - t0 > timeout_s:
            raise RuntimeError(f"timed out waiting for {what}")
        time.sleep(0.01)


def _fly(uri: str, gains: Path, recdir: Path, plan: str):
    """One flight through the service; returns its flight file and the recorded rows
    ``(t, phase, x̂, truth, ref[:4])`` (the truth from the plant on either link)."""
    from bench.bench_estimator import _Recorder
    from bridge.flight.config import load_config
    from bridge.flight.service import FlightService

    recdir.mkdir(parents=True, exist_ok=True)
    cfg = load_config(None, {"backend": uri, "vehicle": "bench", "gains": str(gains),
                             "recorder.directory": str(recdir), "loop.cpu": "auto"}, env={})
    svc = FlightService(cfg)
    with svc:
        svc.start(timeout_s=30)
        loop = svc._loop
        rec = _Recorder(loop.estimator, loop)
        loop.estimator = rec

        def cmd(verb, payload=None):
            r = svc.submit(verb, payload)
            if not r.get("ok"):
                ev = "; ".join(f"t={e['t']:.2f} {e.get('to')}: {e.get('reason')}"
                               for e in list(svc.events)[-4:])
                raise RuntimeError(f"{verb} refused: {r.get('error')} (events: {ev})")

        _wait(lambda: svc.submit("arm").get("ok"), 30, "arm (link measured)")
        cmd("takeoff", {"altitude_m": 1.0})
        _wait(lambda: svc.mode == "HOLD", 120, "HOLD after takeoff")
        if plan == "ident":
            cmd("trajectory", {"kind": "ident"})
        else:
            t0 = svc._loop.t_s
            rec.phase = "hover"
            _wait(lambda: svc._loop.t_s >= t0 + 3.0, 120, "hover")
            rec.phase = "fig8"
            cmd("trajectory", {"kind": "figure8", "ax_m": 1.0, "ay_m": 1.0, "period_s": 4.0,
                               "z_m": -1.0, "duration_s": round(2 * math.pi * 4.0, 6)})
        _wait(lambda: svc.mode == "TRACKING", 60, "TRACKING")
        _wait(lambda: svc.mode == "HOLD", 300, "HOLD after the trajectory")
        rec.phase = "land"
        cmd("land")
        _wait(lambda: svc.mode == "DISARMED", 120, "DISARMED")
    files = sorted(recdir.glob("*.flight"), key=lambda f: f.stat().st_mtime)
    return files[-1], list(rec.rows)


def _fly_retry(*args, attempts: int = 3):
    """:func:`_fly`, again on a failure (a loaded host can starve the sensors link into
    FAILSAFE); returns ``(result, failures)``."""
    failures = []
    for _ in range(attempts):
        try:
            return _fly(*args), failures
        except RuntimeError as exc:
            failures.append(str(exc))
    raise RuntimeError(f"{attempts} attempts failed: {failures}")


def _tracking(flown) -> dict:
    """True-position tracking over the figure-8 (its first tenth, the joining segment,
    excluded) and the altitude error over the 3 s hover before it."""
    _, rows = flown

    def phase(name):
        sel = [r for r in rows if r[1] == name]
        return (np.array([r[3] for r in sel]), np.array([r[4] for r in sel]),
                np.array([r[2] for r in sel]))

    truth, ref, est = phase("fig8")
    # Scored in the frame the flight started in: a sensor link's estimate starts at its own
    # origin wherever the previous flight (on the same plant vehicle) left the vehicle, and
    # flies its reference there; the truth is shifted by that start offset (zero on the
    # truth link, where the estimate is the truth).
    off = np.zeros(3)
    off[:2] = np.asarray(rows[0][3][:2], float) - np.asarray(rows[0][2][:2], float)
    truth = truth - np.concatenate([off, np.zeros(truth.shape[1] - 3)])
    n = len(truth)
    e = truth[n // 10:, 0:3] - ref[n // 10:, 0:3]
    ee = est[n // 10:, 0:2] - truth[n // 10:, 0:2]  # the estimate's own xy error
    ht, hr, _ = phase("hover")
    return {"fig8_rms_xy_m": float(np.sqrt(np.mean(np.sum(e[:, :2] ** 2, axis=1)))),
            "fig8_rms_z_m": float(np.sqrt(np.mean(e[:, 2] ** 2))),
            "fig8_max_xy_m": float(np.max(np.linalg.norm(e[:, :2], axis=1))),
            "hover_mean_z_err_m": float(np.mean(ht[:, 2] - hr[:, 2])),
            "fig8_est_rms_xy_m": float(np.sqrt(np.mean(np.sum(ee ** 2, axis=1))))}


def _profile(name: str, work: Path, af_file: Path, key: str) -> dict:
    from sim_backend.testing import PlantProcess

    plant_args = ["--lockstep", "--quiet", "--seed", "1", "--cpu", "auto",
                  "--airframe", str(af_file)]
    if name == "sensors":
        plant_args += ["--profile", "sensors", "--emit-truth", "--sign", key]
    out: dict = {}
    with PlantProcess(plant_args) as plant:
        h, p = plant.addresses[0]
        uri = (f"sim+udp://{h}:{p}?lockstep=1" if name == "truth" else
               f"spider+udp://{h}:{p}?sign={key}&lockstep=1&truth=1&require_rtt=0")
        t0 = time.perf_counter()
        (flight, _), fails = _fly_retry(uri, NOMINAL_TABLE, work / name / "ident", "ident")
        out["failed_attempts"] = list(fails)
        fitted = work / name / "fitted.toml"
        fit_cmd = ["fit", str(flight), "--mass-kg", repr(PERTURBED.mass_kg), "--out",
                   str(fitted), "--report", str(work / name / "report"), "--json"]
        if name == "sensors":
            fit_cmd += ["--source", "estimate"]
        import json

        s = json.loads(_cli(*fit_cmd))
        out["fit_command"] = "spider-hil " + " ".join(fit_cmd[:4]) + " --out fitted.toml"
        true = ratios(PERTURBED)
        nom = ratios(ROLLING_SPIDER)
        rows = {}
        for k, tv in true.items():
            e = s["ratios"][k]
            v = e["value"]
            rel = None if v is None or tv == 0 else v / tv - 1.0
            rows[k] = {"true": tv, "nominal": nom[k], "fitted": v, "std": e["std"],
                       "lo": e["lo"], "hi": e["hi"], "identified": e["identified"],
                       "rel_err": rel, "note": e["note"],
                       "within_tol": (None if k not in TOL else
                                      (rel is not None and abs(rel) <= TOL[k]))}
        out["ratios"] = rows
        out["source"] = s["source"]
        out["thrust_source"] = s["thrust_source"]
        out["delay_ticks"] = s["delay_ticks"]
        out["voltage"] = s["voltage"]["treatment"]
        out["residual_rms"] = s["residual_rms"]
        out["all_within_tol"] = all(r["within_tol"] for k, r in rows.items() if k in TOL)
        fitted_af = load_airframe_toml(fitted)
        out["fitted_airframe"] = fitted_af.fingerprint()
        # a table for the fitted airframe: exact-vel's weights, equivariant
        spec = tomllib.loads(NOMINAL_SPEC.read_text())
        lines = [f'name = "fitted-{name}"', 'kind = "equivariant"',
                 f"period_s = {spec['period_s']!r}",
                 f"equilibrium_altitude_m = {spec['equilibrium_altitude_m']!r}",
                 f'scheduling = "{spec["scheduling"]}"',
                 f"q_diag = {list(spec['q_diag'])!r}", f"r_diag = {list(spec['r_diag'])!r}",
                 "", airframe_toml(fitted_af)]
        spec_path = work / name / "fitted-gains.toml"
        spec_path.write_text("\n".join(lines) + "\n")
        table = work / name / "fitted-gains.npz"
        _cli("gains", "build", str(spec_path), "-o", str(table), "--no-progress")
        for label, tab in (("nominal", NOMINAL_TABLE), ("fitted", table)):
            # each tracking flight on a fresh plant (the same seed, the same start): on a
            # sensor link a second flight of one plant vehicle drifted about twice as far
            # as the first, whichever table flew it (measured 2026-12-20, both orders)
            with PlantProcess(plant_args) as fresh:
                fh, fp = fresh.addresses[0]
                flown, fails = _fly_retry(uri.replace(f"{h}:{p}", f"{fh}:{fp}"), tab,
                                          work / name / label, "fig8")
            out[f"tracking_{label}"] = _tracking(flown)
            out["failed_attempts"] += fails
        out["wall_s"] = round(time.perf_counter() - t0, 1)
    return out


def main(argv: list[str]) -> dict:
    from spider_link.keys import write_key

    quick = "--quick" in argv
    res: dict = {"plant_airframe": PERTURBED.fingerprint(), "tolerances": TOL}
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        af_file = work / "perturbed.toml"
        af_file.write_text(airframe_toml(PERTURBED, "bench ident: the perturbed plant"))
        key = str(work / "bench.key")
        write_key(key)
        for name in (("truth",) if quick else ("truth", "sensors")):
            try:
                res[name] = _profile(name, work, af_file, key)
            except RuntimeError as exc:
                res[name] = {"failed": str(exc)}
            _print(name, res[name])
    return res


def _print(name: str, r: dict) -> None:
    print(f"-- {name}")
    if "failed" in r:
        print(f"   FAILED: {r['failed']}")
        return
    print(f"   fit: {r['source']} state, thrust from {r['thrust_source']}, delay "
          f"{r['delay_ticks']} tick(s)")
    for k, v in r["ratios"].items():
        if v["fitted"] is None:
            print(f"   {k:12s} true {v['true']:.5g}: not identified ({v['note']})")
            continue
        rel = "" if v["rel_err"] is None else f" ({v['rel_err'] * 100:+.2f} %)"
        ok = "" if v["within_tol"] is None else (" ok" if v["within_tol"] else " OUT")
        print(f"   {k:12s} true {v['true']:.5g} nominal {v['nominal']:.5g} fitted "
              f"{v['fitted']:.5g} ± {v['std']:.2g}{rel}{ok}")
    print(f"   voltage: {r['voltage']}")
    for f in r.get("failed_attempts", []):
        print(f"   (a failed attempt, flown again: {f})")
    for t in ("tracking_nominal", "tracking_fitted"):
        m = r[t]
        print(f"   {t}: figure-8 xy RMS {m['fig8_rms_xy_m'] * 100:.2f} cm, z RMS "
              f"{m['fig8_rms_z_m'] * 100:.2f} cm, max xy {m['fig8_max_xy_m'] * 100:.2f} cm; "
              f"hover mean z error {m['hover_mean_z_err_m'] * 100:+.2f} cm; the estimate's "
              f"own xy RMS error {m['fig8_est_rms_xy_m'] * 100:.2f} cm")
