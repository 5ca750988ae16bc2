"""The nominal gain table against non-nominal airframes (``spider-hil plant --airframe``).

The demo flight (take-off to 2 m → one 2 m × 2 m figure-8 loop of period 10 s → landing,
:func:`bridge.tools.demo.fly`), flown by the real FlightService over loopback Zenoh on one
lockstep plant (``--airframe`` once per vehicle, plant and loop on one CPU), for:

- ``nominal``: the Rolling Spider, the nominal table (``gains/sched-1deg-vel.npz``);
- ``heavier``: mass +15 %, Izz +20 % (hover ω² ×1.15), the nominal table;
- ``heavy``: ``examples/airframe-heavy.toml`` (mass +15 %, Ct −10 %, Izz +20 %: hover ω²
  ×1.278), the nominal table;
- ``heavy-own-table``: the same airframe with a table built from the nominal spec
  (``gains/sched-1deg-vel.toml``) for that airframe (what an identified airframe buys).

Figures: xy RMS / max and z RMS of the tracking error while TRACKING (``spider-hil log
summary``'s), and whether the vehicle left the ground. Lockstep flights are deterministic
but for the plant time at which each command arrives (wall-clock dependent): repeated
runs agree within ~1 % (one run each).

``python -m bench airframe [--loops N]``
"""

from __future__ import annotations

import argparse
import pathlib
import tempfile
import time

import numpy as np

from bench.host import wait_for
from bridge.api.client import Vehicle
from bridge.api.server import ZenohServer
from bridge.flight.config import DEFAULT_GAINS, load_config
from bridge.flight.recorder import read_flight
from bridge.flight.service import FlightService
from bridge.tools.demo import ChildProcesses, fly
from bridge.tools.log import summarize
from sim_backend.testing import PlantProcess
from spider_hil.airframe import Airframe, airframe_toml, load_airframe_toml
from spider_hil.gaintable import build_schedule, load_spec, save_table
from spider_link.udp import free_port

REPO = pathlib.Path(__file__).resolve().parent.parent
HEAVY = REPO / "examples" / "airframe-heavy.toml"
NOMINAL_SPEC = REPO / "gains" / "sched-1deg-vel.toml"


def _fly(addr: tuple[str, int], name: str, gains: pathlib.Path, tmp: pathlib.Path,
         loops: int) -> dict:
    """The demo flight of plant vehicle ``addr`` with ``gains``; its tracking figures."""
    flights = tmp / name
    zport = free_port("tcp")
    cfg = load_config(None, {"backend": f"sim+udp://{addr[0]}:{addr[1]}?lockstep=1",
                             "vehicle": name, "loop.cpu": "auto", "gains": str(gains),
                             "recorder.directory": str(flights),
                             "zenoh": {"listen": [f"tcp/127.0.0.1:{zport}"]}}, env={})
    svc = FlightService(cfg)
    svc.start(timeout_s=20)
    t0 = time.monotonic()
    try:
        wait_for(lambda: svc.status()["link"]["fresh"], 20, "a fresh link")
        server = ZenohServer(svc, cfg).start()
        try:
            with ChildProcesses(tmp) as none, \
                    Vehicle(name, connect=f"tcp/127.0.0.1:{zport}", timeout_s=5.0) as v:
                fly(v, none, 2.0, loops, 10.0, 2.0, timeout_s=60.0)
        finally:
            server.stop()
    finally:
        svc.stop()
    wall = time.monotonic() - t0
    f = read_flight(sorted(flights.glob("*.flight"))[-1])
    s = summarize(f)
    tr = s["tracking"]
    z_max = float(-np.min(f.rows["x_est"][:, 2]))
    return {"rms_xy_cm": tr["rms_xy_m"] * 100, "max_xy_cm": tr["max_xy_m"] * 100,
            "rms_z_cm": tr["rms_z_m"] * 100, "highest_m": z_max, "left_ground": z_max > 0.5,
            "tracking_s": s["modes"].get("TRACKING", 0.0), "wall_s": wall}


def main(argv: list[str]) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench airframe")
    ap.add_argument("--loops", type=int, default=1, help="figure-8 loops (62.8 s each)")
    args = ap.parse_args(argv)
    heavy = load_airframe_toml(HEAVY)
    heavier = Airframe(mass_kg=heavy.mass_kg, izz_kgm2=heavy.izz_kgm2)
    with tempfile.TemporaryDirectory() as d:
        tmp = pathlib.Path(d)
        t0 = time.monotonic()
        spec = load_spec(NOMINAL_SPEC)
        own = spec.model_copy(update={"name": "sched-1deg-vel-heavy", "airframe": heavy})
        own_table = tmp / "sched-1deg-vel-heavy.npz"
        save_table(own_table, build_schedule(own), own)
        print(f"built {own_table.name} for {HEAVY.name} in {time.monotonic() - t0:.1f} s")
        files = []
        for name, af in (("nominal", Airframe()), ("heavier", heavier)):
            p = tmp / f"{name}.toml"
            p.write_text(airframe_toml(af))
            files.append(p)
        files += [HEAVY, HEAVY]
        runs = [("nominal", DEFAULT_GAINS), ("heavier", DEFAULT_GAINS),
                ("heavy", DEFAULT_GAINS), ("heavy-own-table", own_table)]
        res: dict = {}
        with PlantProcess(["--lockstep", "--quiet", "--cpu", "auto", "--battery-minutes", "0",
                           "--vehicles", str(len(files)),
                           *(a for f in files for a in ("--airframe", str(f)))]) as plant:
            for (name, gains), addr in zip(runs, plant.addresses, strict=True):
                r = _fly(addr, name, gains, tmp, args.loops)
                res[name] = {"gains": gains.name, **r}
                note = "" if r["left_ground"] else " (never left the ground)"
                print(f"{name:16s} {gains.name:26s} xy RMS {r['rms_xy_cm']:7.3f} cm, max "
                      f"{r['max_xy_cm']:7.3f} cm, z RMS {r['rms_z_cm']:7.3f} cm, highest "
                      f"{max(r['highest_m'], 0.0):.2f} m{note} ({r['wall_s']:.1f} s wall)",
                      flush=True)
    return res
