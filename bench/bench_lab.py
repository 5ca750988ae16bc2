"""``spider-hil lab check`` against the C relay's host build on loopback: link figures.

The relay (``firmware/``, ``make host``; signed, answers TIMESYNC, 200 Hz sensor clock)
runs as a subprocess; :func:`bridge.tools.lab.check.run_check` runs ``--repeats`` times against
it (``--duration`` seconds of TIMESYNC each). Reported per run: TIMESYNC loss, RTT median
and p95, IMU rate. Goals (loopback; moved here from ``tests/test_lab.py``, issue 18): RTT
p95 < 30 ms (the check's own limit), IMU > 150 Hz (a 200 Hz relay clock, the check's own
floor), loss < 5 %.

``python -m bench lab [--duration=S] [--repeats=N]``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys
import tempfile

from bridge.tools.lab.check import run_check
from spider_link.keys import write_key
from spider_link.udp import free_port

ROOT = pathlib.Path(__file__).resolve().parents[1]
GOALS = {"rtt_p95_ms_lt": 30.0, "imu_hz_gt": 150.0, "loss_pct_lt": 5.0}


def main(argv: list[str]) -> dict:
    """Build the host relay, run the lab check against it; print and return the figures.

    Parameters
    ----------
    argv : list of str
        ``--duration=S`` (TIMESYNC burst per run, default 1) and ``--repeats=N`` (default 5).

    Returns
    -------
    dict
        ``runs`` (per run: ``loss_pct``, ``rtt_ms``, ``rtt_p95_ms``, ``imu_hz``), ``goals``
        and ``goal_met``.
    """
    ap = argparse.ArgumentParser(prog="python -m bench lab")
    ap.add_argument("--duration", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp)
        subprocess.run(["make", "-s", "-C", str(ROOT / "firmware"), f"BUILD={out}",
                        f"PYTHON={sys.executable}", "host"], check=True, capture_output=True,
                       timeout=240)
        key = write_key(out / "drone.key")
        runs = []
        for _ in range(a.repeats):
            port = free_port()
            proc = subprocess.Popen([str(out / "relay_host"), "--listen", f"127.0.0.1:{port}",
                                     "--key", key.hex()], stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
            try:
                rep = run_check("127.0.0.1", port, key, duration_s=a.duration)
            finally:
                proc.terminate()
                proc.communicate(timeout=10)
            items = {i.name: i for i in rep.items}
            r = {**items["rtt/loss"].values,
                 "imu_hz": items["sensor stream"].values["imu_hz"], "ok": rep.ok}
            runs.append(r)
            print(f"lab check, {a.duration:g} s: loss {r['loss_pct']:.1f} % (goal < 5), RTT "
                  f"median {r['rtt_ms']:.2f} ms, p95 {r['rtt_p95_ms']:.2f} ms (goal < 30), "
                  f"IMU {r['imu_hz']:.0f} Hz (goal > 150), check ok {r['ok']}", flush=True)
    met = all(r["rtt_p95_ms"] < GOALS["rtt_p95_ms_lt"] and r["imu_hz"] > GOALS["imu_hz_gt"]
              and r["loss_pct"] < GOALS["loss_pct_lt"] for r in runs)
    print(f"lab link goals {'met' if met else 'MISSED'} in {len(runs)} runs")
    return {"runs": runs, "goals": GOALS, "goal_met": met}


if __name__ == "__main__":  # pragma: no cover
    print(json.dumps(main(sys.argv[1:]), indent=2, default=float))
