"""Smoke run of the relay's host build cross-compiled for 32-bit ARM, under qemu-arm.

``python firmware/tests/arm_smoke.py RELAY_HOST_ARM [QEMU]`` starts the ARM binary (signed,
a fixed test key and nonce, loopback only) and talks to it as the service does: the
challenge is answered, the relay unlocks, TIMESYNC is answered, the sensor stream comes to
us (the owner), an armed command spins the motors (``SERVO_OUTPUT_RAW``), a disarmed one
stops them. Prints one line and exits 0 when all of that held, 1 otherwise. Everything the
unit tests do not cover on the drone's kind of CPU: the POSIX transport, the addresses,
the signing of real datagrams.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from spider_link import codec as mc  # noqa: E402

KEY = bytes(range(1, 33))
NONCE = 4242424242


def main(argv: list[str]) -> int:
    relay, qemu = argv[0], (argv[1] if len(argv) > 1 else "qemu-arm")
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    proc = subprocess.Popen([qemu, relay, "--listen", f"127.0.0.1:{port}", "--key", KEY.hex(),
                             "--nonce", str(NONCE), "--duration", "20"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    codec = mc.MavCodec(mc.SERVICE_SYSTEM_ID, mc.SERVICE_COMPONENT_ID, KEY, link_id=3)
    mav = mc.mavlink
    s.settimeout(0.05)
    seen = {"unlocked": False, "timesync": False, "imu": 0, "spun": False, "stopped": False}
    t_imu = 0
    deadline = time.monotonic() + 15.0  # qemu's start-up on a busy box: a bound, not a goal
    next_hb = 0.0
    phase = "unlock"
    try:
        while time.monotonic() < deadline and not seen["stopped"]:
            now = time.monotonic()
            if now >= next_hb:
                s.sendto(codec.encode(mc.heartbeat(mav.MAV_TYPE_GCS,
                                                   autopilot=mav.MAV_AUTOPILOT_INVALID)),
                         ("127.0.0.1", port))
                s.sendto(codec.encode(mav.MAVLink_timesync_message(0, time.monotonic_ns())),
                         ("127.0.0.1", port))
                next_hb = now + 0.1
            try:
                data, _ = s.recvfrom(4096)
            except TimeoutError:
                continue
            for m in codec.decode(data):
                t = m.get_type()
                if t == "TIMESYNC" and m.tc1 == 0 and m.ts1 == NONCE:
                    s.sendto(codec.encode(mav.MAVLink_timesync_message(
                        max(1, time.monotonic_ns()), NONCE)), ("127.0.0.1", port))
                elif t == "TIMESYNC" and m.tc1 != 0:
                    seen["timesync"] = True
                elif t == "HIGHRES_IMU":
                    seen["imu"] += 1
                    t_imu = int(m.time_usec)
                elif t == "SERVO_OUTPUT_RAW":
                    seen["unlocked"] = not (m.port & 0x40)
                    if phase == "spin" and m.servo1_raw > 0:
                        seen["spun"], phase = True, "stop"
                    elif phase == "stop" and m.servo1_raw == 0 and seen["spun"]:
                        seen["stopped"] = True
            if seen["unlocked"] and phase == "unlock" and seen["imu"] > 10:
                phase = "spin"
            if phase in ("spin", "stop"):
                armed = phase == "spin"
                s.sendto(codec.encode(mc.hil_actuator_controls(t_imu, [0.3] * 4, armed, False)),
                         ("127.0.0.1", port))
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=20)
    stats = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
    ok = all(seen[k] for k in ("unlocked", "timesync", "spun", "stopped")) and seen["imu"] > 10
    print(f"arm smoke: {'ok' if ok else 'FAILED'}: {seen}, relay ticks {stats.get('ticks')}, "
          f"commands accepted {stats.get('cmd_accepted')}" + ("" if ok else f"; {err[-500:]}"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
