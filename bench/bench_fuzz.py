"""The Zenoh edge under a fuzz of hostile payloads while hovering (issue 12).

The real-time software plant (truth profile) and the service with its Zenoh server (this
process, as ``spider-hil serve`` runs them) hover at 1 m; a client sends ``--n`` payloads
(default 12,000) from :mod:`bench.fuzzing` — each invalid by construction — round-robin
over every ``cmd/<verb>`` (queries, one at a time) and the ``setpoint`` / ``mocap`` streams
(puts). A quiet window of the same length comes first.

Reported: payloads, accepted (must be 0), refused, unanswered (must be 0), streamed and
counted as rejected, the loop's overruns and period error p99 in the quiet and the fuzz
windows, and whether mode and position moved. Goal: the fuzz window's overruns at most
``max(5, 3 × quiet)`` (the quiet window's noise; moved here from
``tests/test_command_fuzz.py``, issue 18).

``python -m bench fuzz [--n N] [--seed S]``.
"""

from __future__ import annotations

import argparse
import time

from bench.fuzzing import hostile_payloads, new_tally, send_payload
from bridge.api.client import CommandRejected, Vehicle
from bridge.api.server import ZenohServer
from bridge.flight.config import load_config
from bridge.flight.service import FlightService
from sim_backend.testing import PlantProcess
from spider_link.udp import free_port


def _loop(v: Vehicle) -> dict:
    lp = v.status()["loop"]
    return {"ticks": lp["ticks"], "overruns": lp["overruns"],
            "p99_ms": lp["period_error_ms"]["p99"], "max_ms": lp["period_error_ms"]["max"]}


def _delta(a: dict, b: dict, seconds: float) -> dict:
    return {"seconds": round(seconds, 2), "ticks": b["ticks"] - a["ticks"],
            "overruns": b["overruns"] - a["overruns"], "period_error_p99_ms": b["p99_ms"],
            "period_error_max_ms_recent": b["max_ms"]}


def main(argv: list[str]) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench fuzz")
    ap.add_argument("--n", type=int, default=12000)
    ap.add_argument("--seed", type=int, default=2026)
    args = ap.parse_args(argv)
    payloads = hostile_payloads(args.seed, args.n)
    zport = free_port("tcp")
    with PlantProcess(["--quiet"]) as plant:
        h, p = plant.addresses[0]
        cfg = load_config(None, {"backend": f"sim+udp://{h}:{p}", "vehicle": "spider1",
                                 "zenoh.listen": [f"tcp/127.0.0.1:{zport}"]}, env={})
        svc = FlightService(cfg)
        server = ZenohServer(svc, cfg)
        server.start()
        try:
            svc.start(timeout_s=30)
            with Vehicle("spider1", connect=f"tcp/127.0.0.1:{zport}", timeout_s=5.0) as v:
                deadline = time.monotonic() + 20
                while True:
                    try:
                        if v.arm()["ok"]:
                            break
                    except CommandRejected:
                        if time.monotonic() > deadline:
                            raise
                        time.sleep(0.1)
                v.takeoff(1.0)
                v.wait_for_mode("HOLD", timeout_s=30)
                time.sleep(2.0)
                st0 = v.status()
                # a 200-payload probe sets the quiet window's length to the fuzz's
                probe_t = time.monotonic()
                tally = new_tally()

                def send(target, raw):
                    send_payload(v, target, raw, tally)
                for target, _k, raw in payloads[:200]:
                    send(target, raw)
                per = (time.monotonic() - probe_t) / 200
                quiet_s = per * (len(payloads) - 200)
                a = _loop(v)
                t0 = time.monotonic()
                time.sleep(quiet_s)
                quiet = _delta(a, _loop(v), time.monotonic() - t0)
                a = _loop(v)
                t0 = time.monotonic()
                for target, _k, raw in payloads[200:]:
                    send(target, raw)
                fuzz = _delta(a, _loop(v), time.monotonic() - t0)
                st = v.status()
                v.land()
                v.wait_for_mode("DISARMED", timeout_s=30)
        finally:
            svc.stop()
            server.stop()
    moved = max(abs(x - y) for x, y in zip(st["position_ned_m"], st0["position_ned_m"],
                                           strict=True))
    res = {"payloads": len(payloads), **tally,
           "setpoints_rejected": st["setpoints"]["rejected"],
           "mocap_rejected": st["zenoh"]["mocap_rejected"],
           "oversize_rejected": st["zenoh"]["rejected_oversize"],
           "quiet": quiet, "fuzz": fuzz, "mode_before": st0["mode"], "mode_after": st["mode"],
           "position_change_m": moved, "loop_faults": st["loop"]["faults"]}
    print(f"{res['payloads']} payloads: accepted {tally['accepted']}, refused "
          f"{tally['refused']}, unanswered {tally['unanswered']}, streamed {tally['streamed']}"
          f" (setpoints rejected {res['setpoints_rejected']}, mocap rejected "
          f"{res['mocap_rejected']}, oversize {res['oversize_rejected']})")
    for name in ("quiet", "fuzz"):
        w = res[name]
        print(f"{name:5s}: {w['seconds']} s, {w['ticks']} ticks, overruns {w['overruns']}, "
              f"period error p99 {w['period_error_p99_ms']:.3f} ms (last 8192 ticks)")
    goal = max(5, 3 * quiet["overruns"])
    res["overruns_goal_max"] = goal
    res["overruns_goal_met"] = fuzz["overruns"] <= goal
    print(f"overruns under fuzz {fuzz['overruns']} (goal <= max(5, 3 × quiet {quiet['overruns']})"
          f" = {goal}): {'met' if res['overruns_goal_met'] else 'MISSED'}")
    print(f"mode {res['mode_before']} → {res['mode_after']}, position change "
          f"{moved * 100:.2f} cm, loop faults {res['loop_faults']}")
    return res


if __name__ == "__main__":  # pragma: no cover
    import sys

    main(sys.argv[1:])
