"""The service's control loop end to end against the real plant (subprocess, UDP loopback).

1. Lockstep speed: arm, take off to 2 m, one thesis figure-8 loop (2π·10 s), land — plant
   seconds per wall second for the figure-8 part, and for the whole flight.
2. Real time at 200 Hz with telemetry at 200 Hz: take off, fly figure-8s for ``--duration``
   seconds (default 60; the issue's 10-minute run is ``--duration 600``), land — deadline
   error p50/p99/max, overruns, stale observations, compute per tick, and the loop
   thread's CPU per tick (``pthread_getcpuclockid``).

3. The floor, in the same run after the lockstep flights (:func:`floor`): a bare UDP
   ping-pong, the plant with a minimal driver, the plant's physics step interpreted and
   compiled; and each lockstep flight's tick split into the service's compute, the plant
   with the transport, and the rest (:func:`_profile`).

``python -m bench loop [--duration=S] [--skip-realtime] [--skip-lockstep] [--skip-floor]
[--cpu=N] [--lockstep-runs=K]`` — lockstep flights alternate between the plant and the loop
thread on any CPU and both pinned to CPU ``N`` (``spider-hil plant --cpu N``,
``loop.cpu = N``).
"""

from __future__ import annotations

import argparse
import math
import pathlib
import tempfile
import threading
import time

import numpy as np

from bench.host import cpu_times, steal_share, wait_for
from bridge.flight.config import load_config
from bridge.flight.recorder import read_flight
from bridge.flight.service import FlightService
from sim_backend.testing import PlantProcess


def _mode(svc: FlightService) -> str:
    return svc._supervisor.mode.value


def _thread_cpu_s(thread: threading.Thread) -> float:
    return time.clock_gettime(time.pthread_getcpuclockid(thread.ident))


def lockstep_speed(recorder_dir: str | None, cpu: int | None = None) -> dict:
    """One lockstep flight; ``cpu`` pins the plant and the loop thread to that CPU, None
    leaves both unpinned (both then busy-poll)."""
    pin = "off" if cpu is None else cpu
    with PlantProcess(["--lockstep", "--quiet", f"--cpu={pin}"]) as plant:
        h, p = plant.addresses[0]
        cfg = load_config(None, {"backend": f"sim+udp://{h}:{p}?lockstep=1",
                                 "recorder.directory": recorder_dir, "loop.cpu": pin},
                          env={})
        svc = FlightService(cfg)
        with svc:
            svc.start(timeout_s=30)
            w0, t0 = time.monotonic(), svc._loop.t_s
            svc.submit("arm")
            svc.submit("takeoff", {"altitude_m": 2.0})
            wait_for(lambda: _mode(svc) == "HOLD", 120, "HOLD")
            w1, t1 = time.monotonic(), svc._loop.t_s
            res = svc.submit("trajectory", {"kind": "figure8", "ax_m": 2, "ay_m": 2,
                                            "period_s": 10, "z_m": -2})
            assert res["ok"], res
            wait_for(lambda: _mode(svc) == "HOLD", 300, "figure-8 end")
            w2, t2 = time.monotonic(), svc._loop.t_s
            svc.submit("land")
            wait_for(lambda: _mode(svc) == "DISARMED", 120, "DISARMED")
            w3, t3 = time.monotonic(), svc._loop.t_s
            st = svc.loop_stats()
            cpu = _thread_cpu_s(svc._thread)
            ticks = st["ticks"]
    return {
        "figure8_plant_s": round(t2 - t1, 3), "figure8_wall_s": round(w2 - w1, 3),
        "figure8_speed_x": round((t2 - t1) / (w2 - w1), 2),
        "flight_plant_s": round(t3 - t0, 3), "flight_wall_s": round(w3 - w0, 3),
        "flight_speed_x": round((t3 - t0) / (w3 - w0), 2),
        "compute_ms": st["compute_ms"], "loop_cpu_us_per_tick": round(cpu / ticks * 1e6, 1),
        "ticks": ticks, "stale_observations": st["stale_observations"],
        "recorder": recorder_dir is not None, "cpu": cpu,
    }


def realtime(duration_s: float, recorder_dir: str | None, priority: int = 0,
             switch_us: int | None = None) -> dict:
    with PlantProcess(["--quiet"]) as plant:
        h, p = plant.addresses[0]
        cfg = load_config(None, {"backend": f"sim+udp://{h}:{p}", "telemetry.state_hz": 200,
                                 "recorder.directory": recorder_dir,
                                 "safety.max_flight_time_s": duration_s + 600,
                                 "loop.realtime_priority": priority,
                                 **({} if switch_us is None else
                                    {"loop.switch_interval_us": switch_us})}, env={})
        svc = FlightService(cfg)
        with svc:
            svc.start(timeout_s=30)
            drained = [0]
            stop = threading.Event()

            def drain():  # a consumer like the Zenoh publisher: pops telemetry as it comes
                while not stop.wait(0.005):
                    while svc.telemetry:
                        svc.telemetry.popleft()
                        drained[0] += 1

            th = threading.Thread(target=drain, daemon=True)
            th.start()
            svc.submit("arm")
            svc.submit("takeoff", {"altitude_m": 1.0})
            wait_for(lambda: _mode(svc) == "HOLD", 60, "HOLD")
            # measure from here: steady flight
            svc._loop.stats.reset()
            cpu0, w0 = _thread_cpu_s(svc._thread), time.monotonic()
            host0 = cpu_times()
            end = w0 + duration_s
            loops = 0
            while time.monotonic() < end:
                left = end - time.monotonic()
                per = 5.0
                dur = min(2 * math.pi * per, max(1.0, left))
                svc.submit("trajectory", {"kind": "figure8", "ax_m": 1, "ay_m": 1,
                                          "period_s": per, "z_m": -1, "duration_s": dur})
                wait_for(lambda: _mode(svc) != "TRACKING", dur + 30, "figure-8 end")
                if _mode(svc) != "HOLD":
                    raise RuntimeError(f"flight ended in {_mode(svc)}: {list(svc.events)[-1]}")
                loops += 1
            wall = time.monotonic() - w0
            cpu = _thread_cpu_s(svc._thread) - cpu0
            steal = steal_share(host0, cpu_times())
            st = svc.loop_stats()
            w_end = time.monotonic()
            svc.submit("land")
            wait_for(lambda: _mode(svc) == "DISARMED", 60, "DISARMED")
            stop.set()
            th.join(1)
    ticks = st["ticks"]
    stalls = _late_ticks(recorder_dir, w0, w_end) if recorder_dir else None
    return {"duration_s": round(wall, 2), "ticks": ticks, "expected_ticks": int(wall / 0.005),
            "host_steal_share": steal, "late_ticks": stalls,
            "overruns": st["overruns"], "stale_observations": st["stale_observations"],
            "period_error_ms": st["period_error_ms"], "compute_ms": st["compute_ms"],
            "loop_cpu_us_per_tick": round(cpu / max(1, ticks) * 1e6, 1),
            "loop_cpu_pct_of_core": round(100 * cpu / wall, 1),
            "telemetry_samples": drained[0], "figure8_segments": loops,
            "realtime_priority": st["realtime_priority"],
            "recorder": recorder_dir is not None}


_ECHO = """
import socket, sys
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.bind(("127.0.0.1", 0))
s.setblocking(False)
print(s.getsockname()[1], flush=True)
while True:  # busy-polls, as the lockstep plant and backend do
    try:
        data, addr = s.recvfrom(2048)
    except BlockingIOError:
        continue
    if data == b"end":
        break
    s.sendto(data, addr)
"""


def _spin_recv(sock, timeout_s: float = 0.05) -> bytes | None:
    end = time.perf_counter() + timeout_s
    while True:
        try:
            return sock.recv(65535)
        except BlockingIOError:
            if time.perf_counter() > end:
                return None


def floor(steps: int = 4000) -> dict:
    """What one lockstep tick cannot go below, measured now (µs per tick), both ends
    busy-polling as the lockstep plant and backend do:

    - ``udp_pingpong_us``: a bare UDP round trip on loopback to an echo process (Python at
      both ends, an ODOMETRY-sized datagram): the transport alone;
    - ``plant_round_trip_us``: the software plant with a minimal driver (encode a command,
      the plant's decode, step, encode, decode the state, nothing else): the plant's side
      of a tick with the transport;
    - ``plant_step_us``: the plant's physics step alone (interpreted scalar RK4, what
      ``spider-hil plant`` runs by default) and ``compiled_step_us`` the same RK4 compiled
      (``--physics compiled``; None without numba).
    """
    import socket
    import subprocess
    import sys

    from sim_backend.physics import ScalarPhysics
    from spider_hil import kernels
    from spider_hil.airframe import ROLLING_SPIDER as AF
    from spider_link import codec as C
    from spider_link.codec import MavCodec, mavlink

    echo = subprocess.Popen([sys.executable, "-c", _ECHO], stdout=subprocess.PIPE, text=True)
    try:
        port = int(echo.stdout.readline())
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.connect(("127.0.0.1", port))
        s.setblocking(False)
        msg = bytes(245)  # an ODOMETRY frame's size
        rtt = []
        for _ in range(steps):
            a = time.perf_counter_ns()
            s.send(msg)
            while _spin_recv(s) is None:
                s.send(msg)
            rtt.append(time.perf_counter_ns() - a)
        s.send(b"end")
        s.close()
    finally:
        echo.wait(5)
    with PlantProcess(["--lockstep", "--quiet"]) as plant:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.connect(plant.addresses[0])
        s.setblocking(False)
        codec = MavCodec(C.SERVICE_SYSTEM_ID, C.SERVICE_COMPONENT_ID)
        hover = AF.hover_omega_sq / AF.omega_sq_max
        cmd = C.hil_actuator_controls(0, [hover] * 4, True, True)
        s.send(codec.encode(C.reset_command(0.0, 0.0, -1.0, 0.0)))
        t = None
        deadline = time.monotonic() + 10
        while t is None and time.monotonic() < deadline:
            data = _spin_recv(s)
            for m in codec.decode(data) if data else ():
                if m.get_msgId() == mavlink.MAVLINK_MSG_ID_ODOMETRY and m.time_usec == 0:
                    t = 0
        if t is None:
            raise RuntimeError("plant did not answer the reset")
        a = time.perf_counter_ns()
        for _ in range(steps):
            cmd.time_usec = t
            s.send(codec.encode(cmd))
            while True:
                data = _spin_recv(s)
                if data is None:
                    s.send(codec.encode(cmd))
                    continue
                ms = codec.decode(data)
                if ms and ms[0].get_msgId() == mavlink.MAVLINK_MSG_ID_ODOMETRY \
                        and ms[0].time_usec > t:
                    t = ms[0].time_usec
                    C.odometry_to_x(ms[0])
                    break
        plant_us = (time.perf_counter_ns() - a) / steps * 1e-3
        s.close()
    phys = ScalarPhysics(AF)
    x = [0.0, 0.0, -1.0] + [0.0] * 9
    u = [AF.hover_omega_sq] * 4
    om = [math.sqrt(AF.hover_omega_sq)] * 4
    a = time.perf_counter_ns()
    for _ in range(steps):
        phys.step(x, u, 0.005, (0.0, 0.0, 0.0), om)
    step_us = (time.perf_counter_ns() - a) / steps * 1e-3
    compiled = None
    if kernels.available():
        fast = ScalarPhysics(AF, compiled=True)
        a = time.perf_counter_ns()
        for _ in range(steps):
            fast.step(x, u, 0.005, (0.0, 0.0, 0.0), om)
        compiled = round((time.perf_counter_ns() - a) / steps * 1e-3, 2)
    return {"udp_pingpong_us": round(float(np.median(rtt)) * 1e-3, 1),
            "plant_round_trip_us": round(plant_us, 1),
            "plant_speed_x": round(5000.0 / plant_us, 1),
            "plant_step_us": round(step_us, 2), "compiled_step_us": compiled}


def _profile(speed_x: float, compute_ms: float, fl: dict) -> dict:
    """Where a lockstep tick's wall time goes (µs): the service's tick compute, the
    plant's side with the transport (its round trip with a minimal driver), the rest (the
    service's wait and decode of the state, scheduling)."""
    total = 5000.0 / speed_x
    tick = compute_ms * 1e3
    plant = fl["plant_round_trip_us"]
    return {"tick_us": round(total, 1), "service_tick_compute_us": round(tick, 1),
            "plant_and_transport_us": plant,
            "rest_us": round(total - tick - plant, 1),
            "ceiling_x": round(5000.0 / (plant + tick), 1)}


def _late_ticks(recorder_dir: str, w0: float, w1: float) -> dict | None:
    """Classify the ticks that ended past the next deadline, from the flight file.

    A tick is late when its wake-up error plus its compute time exceed the 5 ms period.
    ``wake`` counts those whose wake-up alone was > 1 ms late (the thread was not run at its
    deadline), ``compute`` those whose ~0.1 ms of work took > 1 ms (the thread was stopped
    mid-tick): on an otherwise idle machine both mean the VM was not running.
    """
    files = sorted(pathlib.Path(recorder_dir).glob("*.flight"), key=lambda p: p.stat().st_mtime)
    if not files:
        return None
    rows = read_flight(files[-1]).rows
    rows = rows[(rows["wall_s"] >= w0) & (rows["wall_s"] <= w1)]
    err, cpu = np.abs(rows["period_err_us"].astype(float)), rows["compute_us"].astype(float)
    late = err + cpu > 5000.0
    gaps = np.diff(rows["wall_s"].astype(float))
    return {"ticks": int(len(rows)), "late": int(late.sum()),
            "late_by_wake_gt_1ms": int((late & (err > 1000)).sum()),
            "late_by_compute_gt_1ms": int((late & (cpu > 1000)).sum()),
            "compute_us_p50_p99": [round(float(np.percentile(cpu, q)), 1) for q in (50, 99)]
            if len(cpu) else None,
            "longest_gap_between_ticks_ms": round(float(gaps.max()) * 1e3, 2)
            if len(gaps) else None}


def main(argv: list[str]) -> dict:
    ap = argparse.ArgumentParser(prog="bench loop")
    ap.add_argument("--duration", type=float, default=60.0, help="real-time run (s)")
    ap.add_argument("--skip-realtime", action="store_true")
    ap.add_argument("--skip-lockstep", action="store_true")
    ap.add_argument("--no-recorder", action="store_true")
    ap.add_argument("--skip-floor", action="store_true",
                    help="no floor profile after the lockstep flights")
    ap.add_argument("--keep", default=None, metavar="DIR",
                    help="write the flight-recorder files here (default: a temporary dir)")
    ap.add_argument("--cpu", type=int, default=0,
                    help="CPU for the pinned lockstep runs (plant --cpu and loop.cpu)")
    ap.add_argument("--lockstep-runs", type=int, default=2,
                    help="lockstep flights per placement (alternating)")
    ap.add_argument("--switch-us", type=int, default=None,
                    help="loop.switch_interval_us for the real-time run (default: config's)")
    ap.add_argument("--priority", type=int, default=0,
                    help="SCHED_FIFO priority of the loop thread (0 = normal scheduling)")
    args = ap.parse_args(argv)
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        rec = None if args.no_recorder else (args.keep or tmp)
        if not args.skip_lockstep:
            # alternate the placements so both see the same host load
            runs: dict = {"spread": [], "pinned": []}
            for _ in range(args.lockstep_runs):
                runs["spread"].append(lockstep_speed(rec))
                runs["pinned"].append(lockstep_speed(rec, args.cpu))
            for name, rs in runs.items():
                r = max(rs, key=lambda d: d["flight_speed_x"])
                r["flight_speed_x_all"] = [d["flight_speed_x"] for d in rs]
                out["lockstep" if name == "spread" else "lockstep_pinned"] = r
                where = ("plant and loop thread on CPU " f"{args.cpu}" if name == "pinned"
                         else "plant and loop on any CPU")
                print(f"lockstep ({where}; best of {len(rs)}): figure-8 "
                      f"{r['figure8_plant_s']} s plant time in {r['figure8_wall_s']} s wall = "
                      f"{r['figure8_speed_x']}x real time; whole flight {r['flight_speed_x']}x "
                      f"(all runs {r['flight_speed_x_all']}); compute p50 "
                      f"{r['compute_ms']['p50']} ms/tick; loop CPU "
                      f"{r['loop_cpu_us_per_tick']} us/tick", flush=True)
        if not args.skip_lockstep and not args.skip_floor:
            fl = floor()
            out["floor"] = fl
            print(f"floor (this run): bare UDP ping-pong {fl['udp_pingpong_us']} us; plant + "
                  f"minimal driver {fl['plant_round_trip_us']} us a step "
                  f"({fl['plant_speed_x']}x); plant physics step {fl['plant_step_us']} us "
                  f"interpreted, {fl['compiled_step_us']} us compiled", flush=True)
            for name in ("lockstep", "lockstep_pinned"):
                r = out[name]
                prof = _profile(r["flight_speed_x"], r["compute_ms"]["p50"], fl)
                r["profile"] = prof
                print(f"  {name}: a tick {prof['tick_us']} us = service tick compute "
                      f"{prof['service_tick_compute_us']} + plant and transport "
                      f"{prof['plant_and_transport_us']} + rest {prof['rest_us']} "
                      f"(the service's wait and decode, scheduling); with no rest: "
                      f"{prof['ceiling_x']}x", flush=True)
        if not args.skip_realtime:
            r = realtime(args.duration, rec, args.priority, args.switch_us)
            out["realtime"] = r
            pe, pc = r["period_error_ms"], r["compute_ms"]
            print(f"real time {r['duration_s']} s: {r['ticks']} ticks, overruns "
                  f"{r['overruns']}, stale {r['stale_observations']}, period error p50/p99/max "
                  f"{pe['p50']}/{pe['p99_all']}/{pe['max_all']} ms, compute p50/p99/max "
                  f"{pc['p50']}/{pc['p99_all']}/{pc['max_all']} ms, loop CPU "
                  f"{r['loop_cpu_us_per_tick']} us/tick ({r['loop_cpu_pct_of_core']} % of a "
                  f"core), telemetry {r['telemetry_samples']} samples, scheduling "
                  f"{r['realtime_priority']}", flush=True)
            if r["host_steal_share"] is not None:
                print(f"  host steal during the run {r['host_steal_share'] * 100:.1f} % of CPU "
                      f"time; late ticks {r['late_ticks']}", flush=True)
    return out


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
