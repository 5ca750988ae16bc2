"""The flight recorder's per-tick cost on the loop thread (``FlightRecorder.record``).

Calls ``record`` as the loop does (a row of float64 arrays, a reused block, the writer
thread writing full blocks to a temporary folder; format 3: a truth link's rows without,
a sensor link's with the IMU sample), ``--rows`` times (default 200,000:
1000 s of flight at 200 Hz), best of ``--repeat``; and the loop's share of the raw IMU
(format 3: looking up the observation's IMU sample and copying it into the loop's arrays).
Run from a checkout of an older format to compare: the row's arguments follow its
``FORMAT_VERSION``.

``python -m bench recorder [--rows N] [--repeat K]``
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from bridge.flight import recorder as R
from spider_hil.samples import ImuSample, SensorFrame


def _record_ns(rows: int, imu: bool) -> float:
    """ns per ``record`` call (one flight of ``rows`` rows)."""
    x, ref, u = np.linspace(0, 1, 12), np.linspace(0, 1, 11), np.full(4, 3.5e6)
    acc, gyro = (0.1, -0.2, -9.8), (0.01, 0.02, -0.03)  # as spider_udp hands them
    with tempfile.TemporaryDirectory() as d:
        rec = R.FlightRecorder(Path(d), "bench")
        rec.begin()
        record = rec.record
        t0 = time.perf_counter_ns()
        if imu:
            for i in range(rows):
                record(i * 0.005, 1.0, i * 0.005, True, x, x, ref, u, 3, 0, 50_000, False,
                       3.9, acc, gyro)
        else:
            for i in range(rows):
                record(i * 0.005, 1.0, i * 0.005, True, x, x, ref, u, 3, 0, 50_000, False,
                       3.9)
        dt = time.perf_counter_ns() - t0
        rec.end()
        rec.close()
    return dt / rows


def _imu_copy_ns(n: int) -> dict:
    """ns per tick of the loop's IMU step: a sensor link's sample kept (its two tuples, no
    copy), a truth link's absent ``sensors`` looked at."""
    newest = (None, None)
    sensed = SensorFrame(imu=ImuSample(0.0, (0.1, -0.2, -9.8), (0.0, 0.1, 0.2)))
    out = {}
    for name, sensors in (("sensors", sensed), ("truth", None)):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            if sensors is not None and (imu := sensors.imu) is not None:
                newest = (imu.acc_mps2, imu.gyro_radps)  # bridge/flight/loop.py keeps it
        out[name] = (time.perf_counter_ns() - t0) / n
    assert newest[0] is not None
    return out


def main(argv: list[str]) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench recorder")
    ap.add_argument("--rows", type=int, default=200_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    imu = R.FORMAT_VERSION >= 3
    res = {"format": R.FORMAT_VERSION, "record_size": R.RECORD_DTYPE.itemsize}
    for link, with_imu in (("truth", False), ("sensors", True)) if imu else (("any", False),):
        ns = min(_record_ns(args.rows, with_imu) for _ in range(args.repeat))
        res[f"record_ns_{link}"] = ns
        print(f"format {R.FORMAT_VERSION} ({R.RECORD_DTYPE.itemsize}-byte rows), {link} link: "
              f"record {ns:.0f} ns a row (best of {args.repeat} × {args.rows} rows)")
    if imu:
        c = [_imu_copy_ns(args.rows) for _ in range(args.repeat)]
        res["imu_copy_ns"] = {k: min(x[k] for x in c) for k in c[0]}
        print("loop's IMU step: {sensors:.0f} ns a tick on a sensor link, {truth:.0f} ns on "
              "a truth link".format(**res["imu_copy_ns"]))
    return res
