"""End to end in real time: plant (wall clock) + service + client; plant killed → FAILSAFE."""

from __future__ import annotations

import re
import signal
import subprocess
import time

import pytest
from test_e2e_flight import EXE, REPO, stop_proc, write_config
from test_zenoh_server import free_port, wait_until

from bridge.api.client import Vehicle

pytestmark = pytest.mark.timeout(120)


@pytest.mark.realtime
def test_realtime_flight_then_plant_loss(tmp_path):
    log = open(tmp_path / "plant.log", "w+")
    plant = subprocess.Popen([*EXE, "plant", "--bind", "127.0.0.1:0"], stderr=log,
                             stdout=subprocess.DEVNULL, cwd=REPO)
    serve = None
    try:
        def port():
            log.seek(0)
            m = re.search(r"listening 127\.0\.0\.1:(\d+)", log.read())
            return int(m.group(1)) if m else None

        pport = wait_until(port, timeout_s=30, what="plant listening")
        zport = free_port()
        cfg = write_config(tmp_path, pport, zport)
        text = cfg.read_text().replace("?lockstep=1", "")
        cfg.write_text(text)
        serve = subprocess.Popen([*EXE, "serve", "--config", str(cfg)], cwd=REPO,
                                 stderr=open(tmp_path / "serve.log", "w"),
                                 stdout=subprocess.DEVNULL)
        ep = f"tcp/127.0.0.1:{zport}"

        def ready():
            assert serve.poll() is None, (tmp_path / "serve.log").read_text()
            try:
                with Vehicle("spider1", connect=ep, timeout_s=1.0, user="alice",
                             password="op-pw") as v:
                    return v.status()["running"]
            except Exception:
                return False

        wait_until(ready, timeout_s=60, what="service ready")
        with Vehicle("spider1", connect=ep, timeout_s=5.0, user="alice",
                     password="op-pw") as v:
            st = v.status()
            assert st["loop"]["lockstep"] is False
            assert v.arm()["ok"]
            assert v.takeoff(0.5)["ok"]
            v.wait_for_mode("HOLD", timeout_s=30)
            t0 = v.wait_for_state()["t"]
            wall0 = time.monotonic()
            assert v.goto(0.3, 0.0, -0.5, duration_s=2.0)["ok"]
            v.wait_for_mode("TRACKING", timeout_s=10)
            v.wait_for_mode("HOLD", timeout_s=30)
            s = v.wait_for_state()
            # Wall clock on purpose: this is what "real time" means (vehicle time advances
            # like the wall clock), the claim of this test, not a performance goal. ±50 %
            # (+0.5 s for the two status round trips) so a loaded 2-core box passes while a
            # lockstep or a stalled plant (vehicle time 0x or >> 1x the wall) fails.
            dt_vehicle, dt_wall = s["t"] - t0, time.monotonic() - wall0
            assert 0.5 * dt_wall < dt_vehicle < 1.5 * dt_wall + 0.5, (dt_vehicle, dt_wall)
            # and it settles at the target (within 0.1 m)
            wait_until(lambda: (lambda x: abs(x[0] - 0.3) < 0.1 and abs(x[2] + 0.5) < 0.1)(
                v.wait_for_state()["x"]), timeout_s=20, what="settled at the goto target")
            # The plant dies mid-flight: the service goes FAILSAFE (link timeout 0.25 s).
            list(v.events(timeout_s=0.2))
            plant.send_signal(signal.SIGKILL)
            plant.wait(10)
            ev = next(e for e in v.events(timeout_s=10.0) if e.get("to") == "FAILSAFE")
            assert "link" in ev["reason"].lower() or "observation" in ev["reason"].lower(), ev
            assert v.status()["link"]["fresh"] is False
            assert v.status()["mode"] in ("FAILSAFE", "DISARMED")
    finally:
        if serve is not None:
            assert stop_proc(serve) == 0, (tmp_path / "serve.log").read_text()
        stop_proc(plant)
