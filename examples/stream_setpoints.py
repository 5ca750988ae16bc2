"""Stream external setpoints (a planner or a joystick would) on ``spider/<vehicle>/setpoint``.

Takes off, streams a slow circle at 50 Hz for a few seconds with velocity feedforward, then
stops streaming: after the service's ``safety.setpoint_timeout_s`` it falls back to HOLD
by itself. Then it lands. Run against a real-time service (setpoint timeouts are in vehicle
time, so a lockstep service outruns a wall-clock stream)::

    spider-hil plant --bind 127.0.0.1:14560 &
    spider-hil serve --backend sim+udp://127.0.0.1:14560 &
    python examples/stream_setpoints.py --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from bridge.api.client import ClientError, Vehicle


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--vehicle", default="spider1")
    ap.add_argument("--connect", default="tcp/127.0.0.1:7447")
    ap.add_argument("--seconds", type=float, default=4.0, help="how long to stream (s)")
    ap.add_argument("--radius", type=float, default=0.3, help="circle radius (m)")
    ap.add_argument("--altitude", type=float, default=1.0, help="m above the ground")
    args = ap.parse_args(argv)
    rate_hz, omega = 50.0, 0.5  # stream rate (Hz), angular speed on the circle (rad/s)
    try:
        with Vehicle(args.vehicle, connect=args.connect, timeout_s=5.0) as v:
            v.arm()
            v.takeoff(altitude_m=args.altitude)
            hold = v.wait_for_mode("HOLD", timeout_s=60)
            x0, y0, z0 = hold["x"][0], hold["x"][1], -args.altitude
            modes = set()
            t0 = time.monotonic()
            next_t = t0
            while (t := time.monotonic() - t0) < args.seconds:
                a = omega * t
                # Start at the current position: a circle through it, centred r to the south.
                v.send_setpoint(x_m=x0 - args.radius + args.radius * math.cos(a),
                                y_m=y0 + args.radius * math.sin(a), z_m=z0,
                                vx_mps=-args.radius * omega * math.sin(a),
                                vy_mps=args.radius * omega * math.cos(a))
                s = v.latest_state()
                if s:
                    modes.add(s["mode"])
                next_t += 1.0 / rate_hz
                time.sleep(max(0.0, next_t - time.monotonic()))
            # Stop streaming: the service falls back to HOLD after its setpoint timeout.
            v.wait_for_mode("HOLD", timeout_s=30)
            print(f"streamed {args.seconds:g} s of setpoints; modes seen: {sorted(modes)}; "
                  "stream stopped → HOLD")
            v.land()
            v.wait_for_mode("DISARMED", timeout_s=60)
    except ClientError as exc:
        print(f"stream_setpoints: {exc}", file=sys.stderr)
        return 1
    return 0 if "TRACKING" in modes else 1


if __name__ == "__main__":
    sys.exit(main())
