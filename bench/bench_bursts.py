"""Bursts of client requests against a real-time fleet: how long does each stretch the loop?

One software plant hosts N vehicles (real time), one ``spider-hil serve`` flies them on a
shared real-time loop (``loop.scheduler = "shared"``), and they hover at 1 m. Then, for each
kind of request, N client threads send one request each at the same moment (one per
vehicle, as a ground station that polls every vehicle does), three times, 1.5 s apart:

- ``none``: no request (a 30 ms pause): the host's own noise, the baseline;
- ``status``, ``schema``: the read queries;
- ``arm`` (refused in the loop: already armed), ``takeoff`` (accepted: a new hold target):
  commands that the loop applies, with their events.

For each burst the bench reads every vehicle's flight file: the longest gap between two
ticks from the burst's start to 0.3 s after its end (5 ms when nothing delays the loop),
and how many ticks came more than half a period late. The vehicles' 100 ms command watchdog
cuts the motors of a vehicle whose loop stalls longer than that.

``python -m bench bursts [--vehicles=20] [--loop-set=K=V,…] [--rt-priority=auto|0|P]`` —
``--rt-priority`` is ``loop.realtime_priority`` (the shipped container configs: ``auto``).
Docs: docs/fleet.md, "Turns".
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.bench_fleet import EXE, _fleet_toml, _open, _running
from bench.host import wait_for
from bridge.api.client import CommandRejected, Vehicle
from bridge.flight.recorder import read_flight
from sim_backend.testing import PlantProcess
from spider_link.udp import free_port

KINDS = ("none", "status", "schema", "arm", "takeoff")
REPEATS = 3


def _request(v: Vehicle, kind: str) -> None:
    try:
        if kind == "status":
            v.status(timeout_s=10.0)
        elif kind == "schema":
            v.schema(timeout_s=10.0)
        elif kind == "arm":
            v.arm()
        elif kind == "takeoff":
            v.takeoff(1.0)
        else:
            time.sleep(0.03)
    except CommandRejected:
        pass  # (arm while armed: refused by the loop, which is the point)


def _burst(vs: list[Vehicle], kind: str) -> tuple[float, float]:
    """One request per vehicle at once; (start, end) in ``time.monotonic`` seconds."""
    threads = [threading.Thread(target=_request, args=(v, kind)) for v in vs]
    t0 = time.monotonic()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return t0, time.monotonic()


def _gaps(rows: list[np.ndarray], t0: float, t1: float, period_s: float) -> tuple[float, int]:
    """The longest gap between ticks in [t0, t1 + 0.3 s] over every vehicle (s), and the
    ticks more than half a period late."""
    worst, late = 0.0, 0
    for r in rows:
        w = r["wall_s"]
        sel = w[(w > t0 - 0.02) & (w < t1 + 0.3)]
        if len(sel) > 1:
            d = np.diff(sel)
            worst = max(worst, float(d.max()))
            late += int((d > 1.5 * period_s).sum())
    return worst, late


def main(argv: list[str]) -> dict:
    ap = argparse.ArgumentParser(prog="bench bursts")
    ap.add_argument("--vehicles", type=int, default=20)
    ap.add_argument("--loop-set", default="", metavar="K=V,…",
                    help="more [loop] settings (integers), e.g. switch_interval_us=200")
    ap.add_argument("--rt-priority", default="auto",
                    help='loop.realtime_priority: "auto" (the shipped configs), 0 or 1-99')
    a = ap.parse_args(argv)
    n = a.vehicles
    marks: list[tuple[str, float, float]] = []
    with tempfile.TemporaryDirectory() as tmp_s, \
            PlantProcess(["--vehicles", str(n), "--quiet", "--battery-minutes=0"]) as plant:
        tmp = Path(tmp_s)
        rec = tmp / "flights"
        rec.mkdir()
        zport = free_port("tcp")
        backends = [f"sim+udp://{h}:{p}" for h, p in plant.addresses]
        (tmp / "fleet.toml").write_text(_fleet_toml(backends, zport, rec, False, "shared",
                                                    a.loop_set, rt_priority=a.rt_priority))
        log = open(tmp / "serve.log", "w")
        srv = subprocess.Popen([*EXE, "serve", "--config", str(tmp / "fleet.toml")], cwd=tmp,
                               stdout=subprocess.DEVNULL, stderr=log)
        try:
            names = [f"f{i:02d}" for i in range(n)]
            first = _open(names[0], [f"tcp/127.0.0.1:{zport}"], timeout_s=60)
            vs = [first] + [Vehicle(nm, session=first.session, timeout_s=10.0).open()
                            for nm in names[1:]]
            for v in vs:
                wait_for(lambda v=v: _running(v), 120, f"{v.vehicle} running")
            for v in vs:  # one at a time: the take-offs are not what is measured
                wait_for(lambda v=v: _armed(v), 60, f"{v.vehicle} armed")
                v.takeoff(1.0)
            wait_for(lambda: all(v.status(timeout_s=10.0)["mode"] == "HOLD" for v in vs),
                     120, "every vehicle in HOLD")
            time.sleep(2.0)
            prio_status = vs[0].status(timeout_s=10.0)["loop"].get("realtime_priority")
            for kind in KINDS:
                for _ in range(REPEATS):
                    marks.append((kind, *_burst(vs, kind)))
                    time.sleep(1.5)
            modes = [v.status(timeout_s=10.0)["mode"] for v in vs]
            for v in vs:
                try:
                    v.land()
                except CommandRejected:
                    pass
            for v in reversed(vs):
                v.close()
        finally:
            srv.terminate()
            try:
                srv.wait(60)
            except subprocess.TimeoutExpired:
                srv.kill()
            log.close()
        rows = [read_flight(f).rows for f in sorted(rec.glob("*.flight"))]
    period_s = 0.005
    res: dict = {"vehicles": n, "realtime_priority": prio_status, "loop_set": a.loop_set,
                 "lost": sum(m != "HOLD" for m in modes), "kinds": {}}
    print(f"N={n} shared real time, loop scheduling {prio_status}"
          + (f", {a.loop_set}" if a.loop_set else "") + ":")
    for kind in KINDS:
        got = [(_gaps(rows, t0, t1, period_s), t1 - t0) for k, t0, t1 in marks if k == kind]
        gaps_ms = [g[0] * 1e3 for g, _d in got]
        late = [g[1] for g, _d in got]
        took = [d * 1e3 for _g, d in got]
        res["kinds"][kind] = {"worst_gap_ms": [round(x, 1) for x in gaps_ms],
                              "late_ticks": late, "burst_ms": [round(x, 1) for x in took]}
        print(f"  {kind:8s} longest gap between ticks {', '.join(f'{x:5.1f}' for x in gaps_ms)}"
              f" ms (median {statistics.median(gaps_ms):5.1f}); ticks > 7.5 ms apart "
              f"{', '.join(map(str, late))}; the {n} replies took "
              f"{statistics.median(took):.0f} ms")
    if res["lost"]:
        print(f"  {res['lost']} of {n} vehicles were no longer in HOLD after the bursts")
    return res


def _armed(v: Vehicle) -> bool:
    try:
        v.arm()
        return True
    except CommandRejected:
        time.sleep(0.2)
        return False
