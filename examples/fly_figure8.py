"""Fly the thesis's figure-8 through the Python client, then land and print a summary.

Start a plant and a service first (``make demo`` does it all for you), e.g.::

    spider-hil plant --bind 127.0.0.1:14560 --lockstep &
    spider-hil serve --backend 'sim+udp://127.0.0.1:14560?lockstep=1' &
    python examples/fly_figure8.py --connect tcp/127.0.0.1:7447

The tracking error is measured here, from the service's own telemetry (``telemetry/state``:
``x`` is the state in the order of docs/model.md §1, ``ref`` is ``[x, y, z, yaw]``).
"""

from __future__ import annotations

import argparse
import math
import sys

from bridge.api.client import ClientError, Vehicle


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicle", default="spider1")
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447")
    ap.add_argument("--loops", type=float, default=1.0, help="figure-8 loops (62.8 s each)")
    ap.add_argument("--altitude", type=float, default=2.0, help="m above the ground")
    args = ap.parse_args(argv)

    errors_m: list[float] = []

    def on_state(s: dict) -> None:
        if s.get("mode") == "TRACKING":
            x, r = s["x"], s["ref"]
            errors_m.append(math.hypot(x[0] - r[0], x[1] - r[1]))

    try:
        with Vehicle(args.vehicle, connect=args.connect, timeout_s=5.0) as v:
            print("status:", v.status()["mode"])
            v.arm()
            v.takeoff(altitude_m=args.altitude)
            v.wait_for_mode("HOLD", timeout_s=120)
            unsubscribe = v.subscribe_state(on_state)
            duration_s = args.loops * 2 * math.pi * 10.0
            v.trajectory(kind="figure8", ax_m=2.0, ay_m=2.0, period_s=10.0,
                         z_m=-args.altitude, duration_s=duration_s)
            v.wait_for_mode("TRACKING", timeout_s=30)
            v.wait_for_mode("HOLD", timeout_s=60 + 2 * duration_s)
            unsubscribe()
            v.land()
            v.wait_for_mode("DISARMED", timeout_s=120)
    except ClientError as exc:
        print(f"fly_figure8: {exc}", file=sys.stderr)
        return 1
    if not errors_m:
        print("fly_figure8: no TRACKING telemetry received", file=sys.stderr)
        return 1
    rms = math.sqrt(sum(e * e for e in errors_m) / len(errors_m))
    print(f"figure-8: {len(errors_m)} telemetry samples while tracking; "
          f"xy error RMS {rms * 100:.2f} cm, max {max(errors_m) * 100:.2f} cm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
