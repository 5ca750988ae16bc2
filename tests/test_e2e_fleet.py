"""Two vehicles on one machine: one plant process hosting two vehicles, two service
processes, one ``spider-hil router``, one client session seeing both namespaces."""

from __future__ import annotations

import re
import subprocess

import pytest
from test_e2e_flight import EXE, REPO, stop_proc
from test_zenoh_server import free_port, wait_until

from bridge.api.client import Vehicle

pytestmark = pytest.mark.timeout(120)


@pytest.mark.serial  # a router, two services, a plant and a watcher: more than one CPU
def test_two_vehicles_behind_one_router(tmp_path):
    procs: list[subprocess.Popen] = []
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    try:
        procs.append(subprocess.Popen([*EXE, "router", "--listen", router_ep], cwd=REPO,
                                      stderr=open(tmp_path / "router.log", "w")))
        log = open(tmp_path / "plant.log", "w+")
        procs.append(subprocess.Popen([*EXE, "plant", "--bind", "127.0.0.1:0", "--lockstep",
                                       "--vehicles", "2"], stderr=log, cwd=REPO,
                                      stdout=subprocess.DEVNULL))

        def ports():
            log.seek(0)
            found = re.findall(r"127\.0\.0\.1:(\d+)", log.read().split("\n")[0])
            return [int(p) for p in found] if len(found) == 2 else None

        pports = wait_until(ports, timeout_s=30, what="plant with two vehicles")
        for name, port in zip(("spider1", "spider2"), pports, strict=True):
            procs.append(subprocess.Popen(
                [*EXE, "serve", "--vehicle", name,
                 "--backend", f"sim+udp://127.0.0.1:{port}?lockstep=1",
                 "--listen", f"tcp/127.0.0.1:{free_port()}", "--connect", router_ep],
                cwd=REPO, stderr=open(tmp_path / f"{name}.log", "w")))

        def ready(v: Vehicle) -> bool:
            try:
                return v.status(timeout_s=1.0)["running"]
            except Exception:
                return False

        v1 = wait_until(lambda: _try_open(router_ep), timeout_s=30, what="router up")
        with v1, Vehicle("spider2", session=v1.session, timeout_s=5.0) as v2:
            wait_until(lambda: ready(v1) and ready(v2), timeout_s=60, what="both services")
            assert v1.arm()["ok"]
            assert v1.takeoff(0.8)["ok"]
            v1.wait_for_mode("HOLD", timeout_s=60)
            # separate namespaces, separate plants: spider2 is untouched
            s2 = v2.status()
            assert s2["mode"] == "DISARMED" and s2["position_ned_m"][2] == pytest.approx(0.0,
                                                                                        abs=0.01)
            assert v1.status()["position_ned_m"][2] == pytest.approx(-0.8, abs=0.1)  # m
            assert v2.kill()["ok"] and v1.status()["mode"] == "HOLD"
            out = subprocess.run([*EXE, "watch", "--connect", router_ep, "--vehicle", "spider1",
                                  "--also", "spider2", "--plain", "--duration", "4.0"],
                                 capture_output=True, text=True, cwd=REPO, timeout=60)
            assert out.returncode == 0, out.stderr
            # 4 s of lines (wall clock, from the watcher's start): its Zenoh session and the
            # first samples through the router take a second or more on a loaded host
            lines = out.stdout.splitlines()
            assert any(ln.startswith("spider1") and "HOLD" in ln for ln in lines), out.stdout
            assert any(ln.startswith("spider2") and "KILLED" in ln for ln in lines), out.stdout
            assert v1.land()["ok"]
    finally:
        for p in reversed(procs):
            stop_proc(p)


def _try_open(ep: str) -> Vehicle | None:
    try:
        return Vehicle("spider1", connect=ep, timeout_s=5.0).open()
    except Exception:
        return None
