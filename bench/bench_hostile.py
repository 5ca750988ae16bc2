"""The control loop under a hostile link flood, against a quiet window of the same run.

The real-time software plant (``sensors`` profile, signed: the drone's own messages) and
the service (in this process, ``spider+udp``) hover at 1 m. The hostile part of the network
runs in a *separate process* (so it takes no GIL from the loop): a proxy between service
and plant that, during the flood window, sends bursts toward the service from the vehicle's
address — 64 KB datagrams of 0xFD, random bytes, frames signed with a wrong key — plus 64 KB
datagrams from another loopback host using the vehicle's port. Quiet window first, flood
window second, same length, same hover.

Reported per window: tick period error and compute time (p50, p99, max, ms), overruns,
stale observations; for the flood, what was sent and what the service counted, and that
the mode and position did not change.

``python -m bench hostile [--window S] [--rate HZ]`` (defaults 20 s, 100 bursts/s).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import socket
import tempfile
import time

import numpy as np

from bridge.flight.config import load_config
from bridge.flight.service import FlightService
from sim_backend.testing import PlantProcess


def _proxy_proc(target, addr_q, flood, stop, rate_hz: float, key: bytes, counts) -> None:
    """Child process: the proxy, and the flood while ``flood`` is set."""
    from sim_backend.testing import HostileProxy, hostile_burst
    from spider_link import codec as mc

    proxy = HostileProxy(target)
    addr_q.put(proxy.addr)
    rng = np.random.default_rng(1)
    forger = mc.MavCodec(1, 1, bytes(b ^ 0x5A for b in key))
    evil = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    evil.bind(("127.0.0.2", proxy.addr[1]))
    period = 1.0 / rate_hz
    nxt = time.monotonic()
    try:
        while not stop.is_set():
            if flood.is_set() and proxy.client is not None:
                burst = hostile_burst(rng, forger)
                proxy.inject(burst)
                for _ in range(4):
                    try:
                        evil.sendto(b"\xfd" * 65000, proxy.client)
                    except OSError:
                        pass
                counts[0] += len(burst)
                counts[1] += 4
                nxt += period
                time.sleep(max(0.0, nxt - time.monotonic()))
            else:
                nxt = time.monotonic()
                time.sleep(0.01)
    finally:
        evil.close()
        proxy.close()


def _window(svc: FlightService, seconds: float) -> dict:
    st = svc._loop.stats
    k0, ov0, stale0 = st.ticks, st.overruns, st.stale
    time.sleep(seconds)
    k1 = st.ticks
    n = min(k1 - k0, st.window)
    idx = np.arange(k1 - n, k1) % st.window
    err = np.abs(np.frombuffer(st._err, dtype=np.int64)[idx]) * 1e-6
    cpu = np.frombuffer(st._cpu, dtype=np.int64)[idx] * 1e-6

    def pct(a):
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                "max": float(a.max())}
    return {"ticks": int(k1 - k0), "overruns": int(st.overruns - ov0),
            "stale": int(st.stale - stale0), "period_error_ms": pct(err),
            "compute_ms": pct(cpu)}


def main(argv: list[str]) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench hostile")
    ap.add_argument("--window", type=float, default=20.0, help="seconds per window")
    ap.add_argument("--rate", type=float, default=100.0, help="hostile bursts per second")
    args = ap.parse_args(argv)
    from spider_link.keys import load_key, write_key

    tmp = tempfile.mkdtemp(prefix="bench-hostile-")
    key_path = f"{tmp}/link.key"
    write_key(key_path)
    key = load_key(key_path)
    ctx = mp.get_context("spawn")
    with PlantProcess(["--profile", "sensors", "--sign", key_path, "--quiet"]) as plant:
        addr_q, flood, stop = ctx.Queue(), ctx.Event(), ctx.Event()
        counts = ctx.Array("q", 2)
        child = ctx.Process(target=_proxy_proc, args=(plant.addresses[0], addr_q, flood, stop,
                                                      args.rate, key, counts), daemon=True)
        child.start()
        h, p = addr_q.get(timeout=30)
        cfg = load_config(None, {"backend": f"spider+udp://{h}:{p}?sign={key_path}",
                                 "vehicle": "hostile"}, env={})
        svc = FlightService(cfg)
        try:
            with svc:
                svc.start(timeout_s=30)
                deadline = time.monotonic() + 20
                while not svc.submit("arm")["ok"]:
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"arm refused: {svc.submit('arm')}")
                    time.sleep(0.1)
                svc.submit("takeoff", {"altitude_m": 1.0})
                while svc.status()["mode"] != "HOLD":
                    time.sleep(0.05)
                time.sleep(2.0)  # settle
                st0 = svc.status()
                quiet = _window(svc, args.window)
                flood.set()
                flooded = _window(svc, args.window)
                flood.clear()
                st1 = svc.status()
                svc.submit("land")
                deadline = time.monotonic() + 30
                while svc.status()["mode"] != "DISARMED" and time.monotonic() < deadline:
                    time.sleep(0.05)
        finally:
            stop.set()
            child.join(10)
    link = st1["link"]
    res = {
        "window_s": args.window, "bursts_per_s": args.rate,
        "quiet": quiet, "flood": flooded,
        "sent_via_vehicle_address": int(counts[0]), "sent_from_foreign_host": int(counts[1]),
        "counted": {k: link.get(k) for k in ("rx_oversize", "rx_foreign", "bad_signatures",
                                             "crc_errors", "parse_errors", "rejected")},
        "mode_before": st0["mode"], "mode_after": st1["mode"],
        "position_change_m": float(np.max(np.abs(np.subtract(st1["position_ned_m"],
                                                             st0["position_ned_m"])))),
        "loop_faults": st1["loop"]["faults"],
    }
    for name in ("quiet", "flood"):
        w = res[name]
        print(f"{name:5s}: {w['ticks']} ticks, overruns {w['overruns']}, stale {w['stale']}, "
              f"period error p50/p99/max {w['period_error_ms']['p50']:.3f}/"
              f"{w['period_error_ms']['p99']:.3f}/{w['period_error_ms']['max']:.3f} ms, "
              f"compute p50/p99/max {w['compute_ms']['p50']:.3f}/{w['compute_ms']['p99']:.3f}/"
              f"{w['compute_ms']['max']:.3f} ms")
    print(f"flood: {res['sent_via_vehicle_address']} datagrams via the vehicle's address, "
          f"{res['sent_from_foreign_host']} from 127.0.0.2; counted {res['counted']}; mode "
          f"{res['mode_before']} → {res['mode_after']}, position change "
          f"{res['position_change_m']:.3f} m, loop faults {res['loop_faults']}")
    return res


if __name__ == "__main__":  # pragma: no cover
    import sys

    main(sys.argv[1:])
