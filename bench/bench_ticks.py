"""Where a vehicle-tick goes as one shared lockstep loop holds more vehicles.

For each fleet size N: one lockstep plant process hosting N vehicles (``--physics
compiled``, ``--battery-minutes 0``: at 70× real time a real battery empties within the
measurement), and in this process N ``FlightService`` s on one ``SharedLoop``
(``loop.scheduler = "shared"``) with their flight recorders, no Zenoh: a thread empties
their telemetry and event outboxes every 2 ms, as the publisher does. Every vehicle is
armed and hovers at 1 m; then, for ``--duration`` seconds, each stage of every tick is
timed (wall time, ``perf_counter_ns`` around the call):

- ``poll``: the backend reads its socket and decodes the state;
- ``tick``: the whole tick on that state (``ControlLoop._tick``), of which ``send`` (encode
  the command, ``sendto``), ``controller`` (``TrackingController.step``), ``supervisor``
  (``Supervisor.tick`` + ``fill_ref``) and ``recorder`` (``FlightRecorder.record``);

with the loop thread's CPU per vehicle-tick (its CPU clock) and the speed (vehicle seconds
per wall second, the median vehicle). The wrappers add about 0.3 µs a call. A stage that
costs more per call at larger N, with the same code and the same number of calls, is the
caches: the vehicles' objects no longer stay in them between two of their ticks.

``--realtime`` flies the same hover with a real-time plant and loop (rounds at 200 Hz)
and adds the share of rounds that overran, the first and the last vehicle of a round
(compute p50: the first ticks on caches the pause cooled; deadline error p50: the round's
length ahead of the last), and the garbage collections while measured
(``gc.callbacks``: count, p50, max per generation).

``python -m bench ticks [--sizes=5,50] [--duration=8] [--realtime]``
"""

from __future__ import annotations

import argparse
import gc
import statistics
import tempfile
import threading
import time
from collections import deque
from pathlib import Path

from bench.bench_fleet import _fleet_toml
from bridge.flight.config import load_fleet_config
from bridge.flight.scheduler import SharedLoop
from bridge.flight.service import FlightService
from sim_backend.testing import PlantProcess
from spider_link.udp import free_port

#: (stage, object of the loop, method): the stages timed
_STAGES = (("poll", "backend", "poll"), ("send", "backend", "send"),
           ("controller", "controller", "step"), ("supervisor", "sup", "tick"),
           ("supervisor", "sup", "fill_ref"), ("recorder", "recorder", "record"),
           ("tick", None, "_tick"))


def _timed(obj, name: str, acc: list) -> None:
    """Wrap ``obj.name`` so that its calls add their wall time (ns) and count to ``acc``."""
    f = getattr(obj, name)
    clock = time.perf_counter_ns

    def timed(*args, **kwargs):
        t = clock()
        try:
            return f(*args, **kwargs)
        finally:
            acc[0] += clock() - t
            acc[1] += 1
    setattr(obj, name, timed)


def _drain(services: list[FlightService], stop: threading.Event,
           last_events: dict[str, deque] | None = None) -> None:
    """Empty the outboxes as the Zenoh publisher would (every 2 ms); keep each vehicle's
    last events' reasons in ``last_events`` (to say why a vehicle left its hover)."""
    while not stop.is_set():
        for svc in services:
            for box in (svc.telemetry, svc.events):
                while box:
                    try:
                        item = box.popleft()
                    except IndexError:
                        break
                    if box is svc.events and last_events is not None:
                        last_events.setdefault(svc.vehicle_id, deque(maxlen=3)).append(
                            item.get("reason"))
        time.sleep(0.002)


def measure(n: int, duration_s: float, realtime: bool = False) -> dict:
    """One fleet size: µs per call of each stage, loop CPU per vehicle-tick, speed.

    Parameters
    ----------
    n : int
        Vehicles on the shared loop.
    duration_s : float
        Hover measured (s, wall time).
    realtime : bool
        A real-time plant and loop (200 Hz rounds) instead of lockstep.

    Returns
    -------
    dict
        ``stage_us`` (stage → µs per vehicle-tick), ``loop_cpu_us`` (the loop thread's CPU
        per vehicle-tick, µs), ``passes_per_tick`` (the shared loop's passes over its
        vehicles per vehicle-tick), ``vehicle_ticks_per_s``, ``speed_x``; real time also
        ``overrun_rounds_pct`` (rounds that ended past the next deadline, % of rounds),
        ``first``/``last`` (the first and the last vehicle of a round: compute p50 and
        deadline error p50, ms) and ``gc_ms`` (the process's garbage collections while
        measured, per generation: count, p50 and max, ms).
    """
    with tempfile.TemporaryDirectory() as tmp, PlantProcess(
            ["--vehicles", str(n), "--quiet", "--physics=compiled", "--battery-minutes=0"]
            + ([] if realtime else ["--lockstep"])) as plant:
        tmp_p = Path(tmp)
        backends = [f"sim+udp://{h}:{p}" for h, p in plant.addresses]
        cfg = tmp_p / "fleet.toml"
        cfg.write_text(_fleet_toml(backends, free_port("tcp"), tmp_p / "flights",
                                   not realtime, "shared"))
        shared = SharedLoop()
        ready = threading.Event()
        services = [FlightService(c, scheduler=shared, ready=ready)
                    for c in load_fleet_config(cfg).vehicles]
        stop = threading.Event()
        try:
            for svc in services:
                svc.start(timeout_s=30)
            last_events: dict[str, deque] = {}
            threading.Thread(target=_drain, args=(services, stop, last_events), daemon=True,
                             name="bench-drain").start()
            for svc in services:
                end = time.monotonic() + 20
                while not svc.submit("arm").get("ok"):
                    if time.monotonic() > end:
                        raise RuntimeError(f"{svc.vehicle_id}: arm refused")
                    time.sleep(0.1)
                if not svc.submit("takeoff", {"altitude_m": 1.0}).get("ok"):
                    raise RuntimeError(f"{svc.vehicle_id}: takeoff refused")
            end = time.monotonic() + 120
            while any(svc.mode != "HOLD" for svc in services):
                if time.monotonic() > end:
                    raise RuntimeError("not every vehicle reached HOLD")
                time.sleep(0.2)
            acc: dict[str, list] = {}
            for svc in services:
                lp = svc._loop
                for stage, attr, meth in _STAGES:
                    obj = lp if attr is None else getattr(lp, attr)
                    if obj is not None:
                        _timed(obj, meth, acc.setdefault(stage, [0, 0]))
            clk = time.pthread_getcpuclockid(shared.thread.ident)
            for a in acc.values():
                a[:] = [0, 0]
            t0 = [svc.loop_stats()["t_s"] for svc in services]
            r0 = shared.rounds
            ov0 = [svc._loop.stats.overruns for svc in services]
            collections: dict[int, list[int]] = {}
            gc_start = [0]

            def on_gc(phase: str, info: dict) -> None:
                if phase == "start":
                    gc_start[0] = time.perf_counter_ns()
                else:
                    collections.setdefault(info["generation"], []).append(
                        time.perf_counter_ns() - gc_start[0])
            gc.callbacks.append(on_gc)
            c0, w0 = time.clock_gettime(clk), time.monotonic()
            try:
                time.sleep(duration_s)
            finally:
                c1, w1 = time.clock_gettime(clk), time.monotonic()
                gc.callbacks.remove(on_gc)
            passes = shared.rounds - r0
            overrun_rounds = max(svc._loop.stats.overruns - o
                                 for svc, o in zip(services, ov0, strict=True))
            stats1 = [svc.loop_stats() for svc in services]
            t1 = [st["t_s"] for st in stats1]
            ends = (stats1[0], stats1[-1])
            got = {k: tuple(v) for k, v in acc.items()}
            left = {svc.vehicle_id: svc.mode for svc in services if svc.mode != "HOLD"}
            if left:
                first = next(iter(left))
                raise RuntimeError(f"vehicles left HOLD while measured: {left}; the last "
                                   f"events of {first}: {list(last_events.get(first, ()))}")
        finally:
            stop.set()
            for svc in services:
                svc.stop()
    ticks = got["tick"][1]
    extra = {}
    if realtime:
        extra = {"overrun_rounds_pct": round(100.0 * overrun_rounds / max(1, passes), 3),
                 **{k: {"compute_p50_ms": e["compute_ms"]["p50"],
                        "deadline_error_p50_ms": e["period_error_ms"]["p50"]}
                    for k, e in zip(("first", "last"), ends, strict=True)},
                 "gc_ms": {g: {"count": len(v), "p50": round(sorted(v)[len(v) // 2] * 1e-6, 3),
                               "max": round(max(v) * 1e-6, 3)}
                           for g, v in sorted(collections.items())}}
    return {"n": n, "vehicle_ticks_per_s": round(ticks / (w1 - w0)),
            "speed_x": round(statistics.median((b - a) / (w1 - w0)
                                               for a, b in zip(t0, t1, strict=True)), 2),
            "loop_cpu_us": round((c1 - c0) / ticks * 1e6, 1),
            "passes_per_tick": round(passes / ticks, 2),
            "stage_us": {k: round(ns / ticks * 1e-3, 1) for k, (ns, _c) in got.items()},
            **extra}


def main(argv: list[str]) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench ticks")
    ap.add_argument("--sizes", default="5,50")
    ap.add_argument("--duration", type=float, default=8.0, help="hover measured (s)")
    ap.add_argument("--realtime", action="store_true",
                    help="a real-time plant and loop: also overrun rounds, the first and last "
                         "vehicle of a round, and the garbage collections")
    args = ap.parse_args(argv)
    out = {}
    for n in (int(s) for s in args.sizes.split(",")):
        r = measure(n, args.duration, args.realtime)
        out[str(n)] = r
        st = r["stage_us"]
        print(f"N={n:3d}: {r['speed_x']}x real time, {r['vehicle_ticks_per_s']} vehicle-ticks/s, "
              f"loop CPU {r['loop_cpu_us']} us a vehicle-tick, {r['passes_per_tick']} passes a "
              f"vehicle-tick; us a tick: poll {st['poll']}, "
              f"tick {st['tick']} (send {st['send']}, controller {st['controller']}, "
              f"supervisor {st['supervisor']}, recorder {st['recorder']})", flush=True)
        if args.realtime:
            gcs = ", ".join(f"gen{g} x{v['count']} p50 {v['p50']} max {v['max']} ms"
                            for g, v in r["gc_ms"].items()) or "none"
            print(f"       real time: overrun rounds {r['overrun_rounds_pct']} %; first vehicle "
                  f"compute p50 {r['first']['compute_p50_ms']} ms, last vehicle's deadline "
                  f"error p50 {r['last']['deadline_error_p50_ms']} ms; collections: {gcs}",
                  flush=True)
    return out
