"""Zenoh telemetry: pub→sub latency on loopback at 200 Hz, and the publisher's CPU cost.

Two processes, as in the lab: a publisher process (the service side) and this process (the
subscriber, like ``spider-hil watch``), over ``tcp/127.0.0.1`` with scouting off. The send
time (``CLOCK_MONOTONIC``, shared by all processes on the machine) rides in the payload.

Modes
-----
raw
    ``Publisher.put`` of a telemetry-sized JSON payload (DROP, REAL_TIME, express), with
    the cost of each ``put`` call measured around it.
server
    The real :class:`bridge.api.server.ZenohServer` path: a stand-in loop appends state
    dicts to ``service.telemetry`` and the server's publisher thread drains and publishes
    them; latency is from the append to the subscriber's callback (includes the drain poll).

Usage: ``python -m bench zenoh`` or ``python -m bench.bench_zenoh [--duration S]
[--rate HZ] [--mode raw|server|both]``.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import zenoh

KEY = "spider/bench1/telemetry/state"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cfg(mode: str, listen=(), connect=()) -> zenoh.Config:
    from bridge.api.security import session_config, to_json5

    return zenoh.Config.from_json5(to_json5(session_config(
        mode, listen=list(listen), connect=list(connect),
        connect_timeout_s=10.0 if connect else None)))


_X = np.random.default_rng(0).normal(size=(64, 12)).round(6).tolist()


def _state(seq: int) -> dict:
    """A telemetry/state-shaped dict (12 + 4 + 4 floats), cheap to make."""
    return {"t": seq * 0.005, "x": _X[seq % 64], "ref": [0.1, 0.2, -1.0, 0.0],
            "u": [1.1e5, 1.2e5, 1.1e5, 1.2e5], "mode": "TRACKING", "seq": seq}


def _pct(v: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(v), q)) if v else float("nan")


# --------------------------------------------------------------------------- child side
def _child(mode: str, port: int, duration_s: float, rate_hz: float) -> dict:
    n = int(duration_s * rate_hz)
    period_ns = int(1e9 / rate_hz)
    put_ns: list[int] = []
    cpu0 = time.process_time()
    if mode == "raw":
        s = zenoh.open(_cfg("peer", listen=[f"tcp/127.0.0.1:{port}"]))
        pub = s.declare_publisher(KEY, encoding=zenoh.Encoding.APPLICATION_JSON,
                                  congestion_control=zenoh.CongestionControl.DROP,
                                  priority=zenoh.Priority.REAL_TIME, express=True)
        deadline = time.monotonic() + 30
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        print("READY", flush=True)
        time.sleep(0.2)
        cpu0 = time.process_time()
        nxt = time.monotonic_ns()
        for seq in range(n):
            st = _state(seq)
            nxt += period_ns
            while (d := nxt - time.monotonic_ns()) > 0:
                time.sleep(d / 1e9)
            st["sent_ns"] = time.monotonic_ns()
            body = json.dumps(st).encode()
            t0 = time.perf_counter_ns()
            pub.put(body)
            put_ns.append(time.perf_counter_ns() - t0)
        cpu = time.process_time() - cpu0
        time.sleep(0.3)
        pub.undeclare()
        s.close()
    else:
        from bridge.api.server import ZenohServer
        from bridge.flight.config import load_config
        from bridge.wire import Outbox

        class Svc:  # the service's outboxes wake the publisher, as FlightService's do
            vehicle_id = "bench1"
            ready = threading.Event()
            telemetry = Outbox(512, ready)
            events = Outbox(512, ready)

            def submit(self, verb, payload):
                return {"ok": True}

            def put_setpoint(self, payload):
                return None

            def status(self):
                return {"mode": "TRACKING"}

            def loop_stats(self):
                return {}

        cfg = load_config(None, env={}, overrides={
            "vehicle": "bench1", "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]},
            "telemetry": {"state_hz": rate_hz}})
        svc = Svc()
        server = ZenohServer(svc, cfg, verbs=[], schemas=dict).start()
        pub = server._pubs["state"]
        deadline = time.monotonic() + 30
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        print("READY", flush=True)
        time.sleep(0.2)
        cpu0 = time.process_time()
        nxt = time.monotonic_ns()
        for seq in range(n):
            st = _state(seq)
            nxt += period_ns
            while (d := nxt - time.monotonic_ns()) > 0:
                time.sleep(d / 1e9)
            st["sent_ns"] = time.monotonic_ns()
            svc.telemetry.append(st)
        cpu = time.process_time() - cpu0
        time.sleep(0.3)
        server.stop()
    out = {"sent": n, "cpu_pct_of_core": 100.0 * cpu / duration_s}
    if put_ns:
        us = [v / 1e3 for v in put_ns]
        out.update(put_us_p50=_pct(us, 50), put_us_p99=_pct(us, 99), put_us_max=max(us))
    return out


# --------------------------------------------------------------------------- parent side
def _run(mode: str, duration_s: float, rate_hz: float) -> dict:
    port = _free_port()
    child = subprocess.Popen(
        [sys.executable, "-m", "bench.bench_zenoh", "--child", mode, "--port", str(port),
         "--duration", str(duration_s), "--rate", str(rate_hz)],
        stdout=subprocess.PIPE, text=True,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    lat_us: list[float] = []
    seqs: list[int] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        now = time.monotonic_ns()
        st = json.loads(sample.payload.to_bytes())
        with lock:
            lat_us.append((now - st["sent_ns"]) / 1e3)
            seqs.append(st["seq"])

    # the child listens; connect with retries until it is up
    s = None
    deadline = time.monotonic() + 30
    while s is None:
        try:
            s = zenoh.open(_cfg("client", connect=[f"tcp/127.0.0.1:{port}"]))
        except Exception:
            if time.monotonic() > deadline:
                child.kill()
                raise
            time.sleep(0.1)
    sub = s.declare_subscriber(KEY, on_sample)
    try:
        assert child.stdout is not None
        line = child.stdout.readline()
        assert line.strip() == "READY", line
        rest = child.stdout.read()
        child.wait(60)
        child_res = json.loads(rest.strip().splitlines()[-1])
    finally:
        sub.undeclare()
        s.close()
    with lock:
        lat = list(lat_us)
    res = {"mode": mode, "rate_hz": rate_hz, "duration_s": duration_s,
           "received": len(lat), **child_res,
           "latency_us_p50": _pct(lat, 50), "latency_us_p99": _pct(lat, 99),
           "latency_us_max": max(lat) if lat else float("nan"),
           "payload_bytes": len(json.dumps({**_state(1), "sent_ns": time.monotonic_ns()}))}
    return res


def main(argv: list[str]) -> dict:
    ap = argparse.ArgumentParser(prog="bench_zenoh")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=200.0)
    ap.add_argument("--mode", choices=("raw", "server", "both"), default="both")
    ap.add_argument("--child", choices=("raw", "server"), default=None)
    ap.add_argument("--port", type=int, default=0)
    a = ap.parse_args(argv)
    if a.child:
        res = _child(a.child, a.port, a.duration, a.rate)
        print(json.dumps(res), flush=True)
        return res
    out = {}
    for mode in (("raw", "server") if a.mode == "both" else (a.mode,)):
        r = _run(mode, a.duration, a.rate)
        out[mode] = r
        line = (f"{mode:6}: {r['received']}/{r['sent']} received at {a.rate:g} Hz, "
                f"{r['payload_bytes']} B; latency p50 {r['latency_us_p50']:.0f} µs, "
                f"p99 {r['latency_us_p99']:.0f} µs, max {r['latency_us_max']:.0f} µs; "
                f"publisher CPU {r['cpu_pct_of_core']:.1f} % of a core")
        if "put_us_p50" in r:
            line += (f"; Publisher.put p50 {r['put_us_p50']:.1f} µs, "
                     f"p99 {r['put_us_p99']:.1f} µs")
        print(line, flush=True)
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
