"""Software plant benchmarks: lockstep speed, real-time step timing, vehicles per core.

``python -m bench plant`` (defaults: 20 000 lockstep steps, 60 s real time, vehicles
1,10,25,50,75,100 for 5 s each); ``--quick`` for a smoke run; ``--only=fifo --rt-seconds=600``
for the 10-minute timing run (options need ``=``: the bench runner takes bare words for
benchmark names). The plant always runs as a subprocess (``spider-hil plant``); the
driver/peers run in this process with bare ``pymavlink`` encoding via ``spider_link``.

Figures (returned dict):

- ``lockstep.speedup_x``: simulated time / wall time, one vehicle, minimal driver;
- ``realtime.period_err_ms``: |interval between step wake-ups − 5 ms| percentiles and max;
  ``realtime.lateness_ms``: wake-up after the absolute deadline;
- ``vehicles``: per N, plant CPU share of one core, CPU µs per vehicle-step, timing p99;
  ``vehicles_per_core_est`` = 5 ms / (CPU per vehicle-step) at the largest N run.
- ``spin``: plant CPU share of one core in lockstep against a paced peer (a command every
  10 ms, beyond the 2 ms spin window; goal < 10 %: spinning through each window would cost
  >= 20 %) and against a peer answering at once (the plant spins: goal > the paced share);
  ``--only=spin``, moved here from ``tests/test_plant_lockstep.py`` (issue 18);
- ``cpu_ref_us``: time of a fixed Python loop (``sum(range(1000))``), to compare runs made
  on a busy machine (≈ 10 µs on an idle core of this class).
"""

from __future__ import annotations

import argparse
import json
import os
import select
import tempfile
import time

import numpy as np

from bench.host import cpu_ref_us
from sim_backend.testing import PlantProcess
from spider_hil.airframe import ROLLING_SPIDER as AF
from spider_link import codec as C
from spider_link.codec import MavCodec, mavlink
from spider_link.udp import UdpLink

HOVER = AF.hover_omega_sq / AF.omega_sq_max
PERIOD_S = 0.005


def _proc_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _pct(a, qs=(50, 99, 99.9)) -> dict:
    a = np.asarray(a, dtype=float)
    if a.size == 0:
        return {}
    d = {f"p{q:g}": float(np.percentile(a, q)) for q in qs}
    d["max"] = float(a.max())
    return d


# ---------------------------------------------------------------------- spin
def bench_spin(paced_steps: int = 100, fast_s: float = 1.0, repeats: int = 3) -> dict:
    """Plant CPU share (of one core) in lockstep, paced peer (10 ms) vs a peer at once.

    Parameters
    ----------
    paced_steps : int
        Commands sent 10 ms apart (the plant's spin window is 2 ms).
    fast_s : float
        Seconds of back-to-back steps.
    repeats : int
        Plants started, one measurement each.

    Returns
    -------
    dict
        ``runs`` (``paced_cpu_share``, ``fast_cpu_share``, ``fast_steps``), the worst paced
        share, the best fast share and whether the goals held.
    """
    from sim_backend.driver import LockstepDriver

    runs = []
    for _ in range(repeats):
        with PlantProcess(["--lockstep", "--quiet", "--lockstep-spin-us=2000"]) as p, \
                LockstepDriver(p.addresses[0]) as d:
            d.handshake()
            pid = p.proc.pid
            c0, w0 = _proc_cpu_s(pid), time.monotonic()
            for _ in range(paced_steps):
                d.step([HOVER] * 4)
                time.sleep(0.01)
            paced = (_proc_cpu_s(pid) - c0) / (time.monotonic() - w0)
            c0, w0, n = _proc_cpu_s(pid), time.monotonic(), 0
            while time.monotonic() - w0 < fast_s:
                d.step([HOVER] * 4)
                n += 1
            fast = (_proc_cpu_s(pid) - c0) / (time.monotonic() - w0)
            runs.append({"paced_cpu_share": paced, "fast_cpu_share": fast, "fast_steps": n})
    worst_paced = max(r["paced_cpu_share"] for r in runs)
    best_fast = max(r["fast_cpu_share"] for r in runs)
    return {"runs": runs, "paced_cpu_share_max": worst_paced, "fast_cpu_share_max": best_fast,
            "goal_paced_lt": 0.10, "goal_met": worst_paced < 0.10 and all(
                r["fast_cpu_share"] > r["paced_cpu_share"] for r in runs)}


# ---------------------------------------------------------------------- lockstep
def bench_lockstep(steps: int, repeats: int = 3, rt_priority: int = 0) -> dict:
    """One vehicle in lockstep, a minimal driver: send command, wait for the next state.

    With ``rt_priority`` both the plant and this driver run under SCHED_FIFO.
    """
    if rt_priority:
        old = (os.sched_getscheduler(0), os.sched_getparam(0))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
        try:
            return _bench_lockstep(steps, repeats, rt_priority) | {"rt_priority": rt_priority}
        finally:
            os.sched_setscheduler(0, old[0], old[1])
    return _bench_lockstep(steps, repeats, rt_priority)


def _bench_lockstep(steps: int, repeats: int, rt_priority: int) -> dict:
    runs = []
    extra = ["--rt-priority", str(rt_priority)] if rt_priority else []
    with PlantProcess(["--lockstep", "--quiet", *extra]) as plant:
        link = UdpLink(remote=plant.addresses[0]).open()
        sock = link._sock  # noqa: SLF001 - the minimal driver talks to the socket directly
        dest = plant.addresses[0]
        codec = MavCodec(C.SERVICE_SYSTEM_ID, C.SERVICE_COMPONENT_ID)
        cmd = C.hil_actuator_controls(0, [HOVER] * 4, True, True)
        sock.sendto(codec.encode(C.reset_command(0.0, 0.0, -1.0, 0.0)), dest)
        t = None
        deadline = time.monotonic() + 10
        while t is None and time.monotonic() < deadline:
            select.select([sock], [], [], 0.05)
            try:
                data, _ = sock.recvfrom(65535)
            except BlockingIOError:
                continue
            for m in codec.decode(data):
                if m.get_msgId() == mavlink.MAVLINK_MSG_ID_ODOMETRY and m.time_usec == 0:
                    t = 0
        if t is None:
            raise RuntimeError("plant did not answer the reset")
        retries = 0
        for _ in range(repeats):
            rtts = []
            t0 = time.perf_counter()
            for _ in range(steps // repeats):
                cmd.time_usec = t
                pkt = codec.encode(cmd)
                a = time.perf_counter()
                sock.sendto(pkt, dest)
                while True:
                    r, _, _ = select.select([sock], [], [], 0.05)
                    if not r:
                        retries += 1
                        sock.sendto(codec.encode(cmd), dest)
                        continue
                    data, _ = sock.recvfrom(65535)
                    ms = codec.decode(data)
                    if ms and ms[0].get_msgId() == mavlink.MAVLINK_MSG_ID_ODOMETRY \
                            and ms[0].time_usec > t:
                        break
                rtts.append(time.perf_counter() - a)
                x = C.odometry_to_x(ms[0])
                t = ms[0].time_usec
            wall = time.perf_counter() - t0
            runs.append({"steps": steps // repeats, "wall_s": wall,
                         "speedup_x": steps // repeats * PERIOD_S / wall,
                         "step_us": wall / (steps // repeats) * 1e6,
                         "rtt_us_p50": float(np.median(rtts) * 1e6)})
        link.close()
        assert abs(x[2] + 1.0) < 1e-2  # hovered all along (sanity)
        plant.stop()
    sp = [r["speedup_x"] for r in runs]
    return {"runs": runs, "speedup_x": max(sp), "speedup_x_median": float(np.median(sp)),
            "retries": retries}


# ---------------------------------------------------------------------- real time
def _realtime_run(n_vehicles: int, seconds: float, rt_priority: int = 0) -> dict:
    """Real-time plant with N vehicles; every vehicle answered by a peer each state."""
    with tempfile.TemporaryDirectory() as tmp:
        log = os.path.join(tmp, "timing.json")
        extra = ["--rt-priority", str(rt_priority)]
        # an ideal battery: a run of 600 s outlasts the default 8-minute one (timing only)
        with PlantProcess(["--vehicles", str(n_vehicles), "--timing-log", log,
                           "--battery-minutes", "0", "--quiet", *extra]) as plant:
            links = [UdpLink(remote=a).open() for a in plant.addresses]
            codecs = [MavCodec(C.SERVICE_SYSTEM_ID, C.SERVICE_COMPONENT_ID)
                      for _ in plant.addresses]
            cmds = [C.hil_actuator_controls(0, [HOVER] * 4, True, False) for _ in links]
            socks = {lk.fileno(): i for i, lk in enumerate(links)}
            for lk, cd in zip(links, codecs, strict=True):
                lk.send(cd.encode(C.heartbeat(mavlink.MAV_TYPE_GCS)))
            cpu0 = _proc_cpu_s(plant.proc.pid)
            w0 = time.monotonic()
            answered = 0
            end = w0 + seconds
            while time.monotonic() < end:
                r, _, _ = select.select(list(socks), [], [], 0.05)
                for fd in r:
                    i = socks[fd]
                    for data, _ in links[i].recv_all():
                        for m in codecs[i].decode(data):
                            if m.get_msgId() == mavlink.MAVLINK_MSG_ID_ODOMETRY:
                                cmds[i].time_usec = m.time_usec
                                links[i].send(codecs[i].encode(cmds[i]))
                                answered += 1
            cpu1 = _proc_cpu_s(plant.proc.pid)
            w1 = time.monotonic()
            for lk in links:
                lk.close()
            plant.stop()
        with open(log) as f:
            tl = json.load(f)
    period_ns = tl["period_ns"]
    wake = np.asarray(tl["step_times_ns"], dtype=np.int64)
    late = np.asarray(tl["lateness_ns"], dtype=np.int64)
    skip = min(200, wake.size // 10)  # first second: start-up (imports settle, peers join)
    wake, late = wake[skip:], late[skip:]
    err = np.abs(np.diff(wake) - period_ns) * 1e-6
    st = tl["stats"]
    cpu_share = (cpu1 - cpu0) / (w1 - w0)
    steps_per_vehicle = (w1 - w0) / PERIOD_S
    return {"vehicles": n_vehicles, "rt_priority": rt_priority, "seconds": w1 - w0,
            "wakeups": int(wake.size),
            "period_err_ms": _pct(err), "lateness_ms": _pct(late * 1e-6),
            "late_steps": st["late_steps"], "skipped": st["skipped"],
            "watchdog": st["watchdog"], "answered": answered,
            "plant_cpu_share": cpu_share,
            "cpu_us_per_vehicle_step": cpu_share * (w1 - w0) / (steps_per_vehicle
                                                                  * n_vehicles) * 1e6}


def main(argv: list[str]) -> dict:
    ap = argparse.ArgumentParser(prog="bench plant")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--lockstep-steps", type=int, default=20000)
    ap.add_argument("--rt-seconds", type=float, default=60.0)
    ap.add_argument("--vehicles", default="1,10,25,50,75,100")
    ap.add_argument("--vehicle-seconds", type=float, default=5.0)
    ap.add_argument("--only", default="lockstep,spin,realtime,fifo,vehicles",
                    help="comma list of parts to run (lockstep, spin, realtime, fifo, "
                         "vehicles)")
    ap.add_argument("--rt-priority", type=int, default=10,
                    help="also run the real-time timing under SCHED_FIFO at this priority "
                         "(0: skip)")
    a = ap.parse_args(argv)
    if a.quick:
        a.lockstep_steps, a.rt_seconds, a.vehicles, a.vehicle_seconds = 3000, 5.0, "1,10", 3.0
    parts = set(a.only.split(","))
    res: dict = {"cpu_ref_us_before": cpu_ref_us(), "load_avg_before": os.getloadavg()}
    if "lockstep" in parts:
        ls = bench_lockstep(a.lockstep_steps)
        res["lockstep"] = ls
        print(f"lockstep, 1 vehicle: {ls['speedup_x']:.1f}x real time (best of "
              f"{len(ls['runs'])}; median {ls['speedup_x_median']:.1f}x; "
              f"rtt p50 {ls['runs'][0]['rtt_us_p50']:.0f} us)", flush=True)
        if a.rt_priority:
            lf = bench_lockstep(a.lockstep_steps, rt_priority=a.rt_priority)
            res["lockstep_fifo"] = lf
            print(f"lockstep, 1 vehicle, plant and driver SCHED_FIFO {a.rt_priority}: "
                  f"{lf['speedup_x']:.1f}x real time (median {lf['speedup_x_median']:.1f}x)",
                  flush=True)
    if "spin" in parts:
        sp = bench_spin()
        res["spin"] = sp
        for r in sp["runs"]:
            print(f"lockstep spin window 2 ms: plant CPU {100 * r['paced_cpu_share']:.1f} % of "
                  f"a core for a peer paced at 10 ms (goal < 10 %), "
                  f"{100 * r['fast_cpu_share']:.1f} % for a peer at once ({r['fast_steps']} "
                  "steps/s; goal: above the paced share)", flush=True)
        print(f"spin goals {'met' if sp['goal_met'] else 'MISSED'}", flush=True)
    for part, prio in (("realtime", 0), ("fifo", a.rt_priority)):
        if part not in parts or (part == "fifo" and not prio):
            continue
        rt = _realtime_run(1, a.rt_seconds, prio)
        res["realtime" if not prio else "realtime_fifo"] = rt
        pe, la = rt["period_err_ms"], rt["lateness_ms"]
        print(f"real time {rt['seconds']:.0f} s, 1 vehicle, "
              f"{'SCHED_FIFO ' + str(prio) if prio else 'normal scheduling'}: "
              f"|period error| p50 {pe['p50']:.3f} p99 {pe['p99']:.3f} p99.9 "
              f"{pe['p99.9']:.3f} max {pe['max']:.2f} ms; lateness p99 {la['p99']:.3f} max "
              f"{la['max']:.2f} ms; late {rt['late_steps']} skipped {rt['skipped']}",
              flush=True)
    if "vehicles" in parts:
        vs = []
        for n in (int(v) for v in a.vehicles.split(",")):
            r = _realtime_run(n, a.vehicle_seconds, a.rt_priority)
            vs.append(r)
            print(f"vehicles {n:4d} (fifo {a.rt_priority}): plant CPU "
                  f"{100 * r['plant_cpu_share']:5.1f} % of a core, "
                  f"{r['cpu_us_per_vehicle_step']:.0f} us/vehicle-step, period err p99 "
                  f"{r['period_err_ms']['p99']:.3f} ms, lateness p99 "
                  f"{r['lateness_ms']['p99']:.3f} ms, late {r['late_steps']}, skipped "
                  f"{r['skipped']}", flush=True)
        res["vehicles"] = vs
        ok = [r for r in vs if r["lateness_ms"].get("p99", 1e9) <= 0.5 and r["skipped"] == 0]
        res["max_vehicles_p99_ok"] = max(r["vehicles"] for r in ok) if ok else 0
        best = max(ok, key=lambda r: r["vehicles"]) if ok else vs[-1]
        res["vehicles_per_core_est"] = PERIOD_S * 1e6 / best["cpu_us_per_vehicle_step"]
        print(f"vehicles per core: largest N run with lateness p99 <= 0.5 ms: "
              f"{res['max_vehicles_p99_ok']}; CPU estimate 5 ms / (CPU per vehicle-step at "
              f"N={best['vehicles']}) = {res['vehicles_per_core_est']:.0f}", flush=True)
    res["cpu_ref_us_after"] = cpu_ref_us()
    res["load_avg_after"] = os.getloadavg()
    print(f"cpu_ref {res['cpu_ref_us_before']:.1f}/{res['cpu_ref_us_after']:.1f} us "
          f"(idle ≈ 10); load {res['load_avg_before'][0]:.1f}/{res['load_avg_after'][0]:.1f}",
          flush=True)
    return res


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
