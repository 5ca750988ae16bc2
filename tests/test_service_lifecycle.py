"""The vehicle's life around a flight (issue 17): stopping the service lands the vehicle
first, clients notice a service that went away, and a vehicle id names one service.

Everything real: the software plant and ``spider-hil serve`` as subprocesses, MAVLink over
UDP on 127.0.0.1, Zenoh on free loopback ports with scouting off, the client in-process.
Each test cites the line of docs/lab-guide.md ("Stopping the service", the failsafes
table) or docs/zenoh-api.md it proves.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import stack
from test_zenoh_server import free_port, wait_until

from bridge.api.client import ServiceGone, Vehicle
from sim_backend.testing import PlantProcess

pytestmark = [pytest.mark.timeout(240), pytest.mark.safety]

EXE = [sys.executable, "-m", "spider_hil"]


def _events(v: Vehicle) -> list[dict]:
    return list(v.events(timeout_s=0.0))


def _log(tmp: Path) -> str:
    p = tmp / "serve.log"
    return p.read_text(errors="replace") if p.exists() else ""


def test_sigint_and_sigterm_together_while_hovering_land_then_exit_0(tmp_path):
    """lab-guide "Stopping the service": the first signal while airborne lands the vehicle
    (the loop keeps running), disarms on touchdown, then exits 0; SIGINT and SIGTERM sent
    together (a terminal, a process manager) are one request."""
    with PlantProcess(["--lockstep", "--quiet"]) as plant:
        h, p = plant.addresses[0]
        zport = free_port()
        proc = stack.serve(tmp_path, stack.service_config(f"sim+udp://{h}:{p}?lockstep=1",
                                                          zport))
        try:
            with stack.client_when_listening(zport, proc, tmp_path / "serve.log") as v:
                stack.wait_running(v, proc, tmp_path / "serve.log")
                stack.hover(v, 1.0)
                _events(v)  # drain
                proc.send_signal(signal.SIGINT)
                proc.send_signal(signal.SIGTERM)
                rc = proc.wait(60)
                evs = _events(v)
                last = v.latest_state()
        finally:
            stack.end(proc, sig=signal.SIGKILL)
        log = _log(tmp_path)
        assert rc == 0, log
        assert "landing before exit; signal again to cut the motors now" in log, log
        assert "landed and disarmed; exiting" in log, log
        reasons = [(e["to"], e["reason"]) for e in evs]
        assert ("LANDING", "service stopping (SIGINT): landing before exit") in reasons, reasons
        assert any(to == "DISARMED" and "landed" in r for to, r in reasons), reasons
        assert not any(to == "KILLED" for to, _r in reasons), reasons
        # it came down: the last state published is on the floor (landed_z_m = 2 cm)
        assert last is not None and last["x"][2] > -0.02, last


@pytest.mark.realtime
def test_second_signal_after_a_second_cuts_the_motors_at_once(tmp_path):
    """lab-guide "Stopping the service": a signal more than 1 s after the first is not the
    same request: it cuts the motors at once and the service exits 1."""
    with PlantProcess(["--quiet"]) as plant:                       # real time
        h, p = plant.addresses[0]
        zport = free_port()
        proc = stack.serve(tmp_path, stack.service_config(f"sim+udp://{h}:{p}", zport))
        try:
            with stack.client_when_listening(zport, proc, tmp_path / "serve.log") as v:
                stack.wait_running(v, proc, tmp_path / "serve.log")
                stack.hover(v, 1.0)
                _events(v)
                proc.send_signal(signal.SIGTERM)
                v.wait_for_mode("LANDING", timeout_s=5)
                # not the same request: more than SAME_REQUEST_S (1 s) after the first, and
                # well before the 2.8 s landing from 1 m ends
                time.sleep(1.3)
                proc.send_signal(signal.SIGTERM)
                rc = proc.wait(30)
                evs = _events(v)
        finally:
            stack.end(proc, sig=signal.SIGKILL)
        log = _log(tmp_path)
        assert rc == 1, log
        assert "SIGTERM again: motors cut" in log, log
        assert any(e["to"] == "KILLED" for e in evs), evs


def test_signal_when_armed_disarms_and_on_the_ground_exits_at_once(tmp_path):
    """lab-guide "Stopping the service": from ARMED it disarms; on the ground it exits at
    once (exit 0 both)."""
    with PlantProcess(["--lockstep", "--quiet"]) as plant:
        h, p = plant.addresses[0]
        backend = f"sim+udp://{h}:{p}?lockstep=1"
        for arm in (True, False):
            zport = free_port()
            proc = stack.serve(tmp_path, stack.service_config(backend, zport))
            try:
                with stack.client_when_listening(zport, proc, tmp_path / "serve.log") as v:
                    stack.wait_running(v, proc, tmp_path / "serve.log")
                    if arm:
                        wait_until(lambda v=v: stack.accepted(v.arm), 20, "arm")
                    _events(v)
                    proc.send_signal(signal.SIGTERM)
                    rc = proc.wait(30)
                    evs = _events(v)
            finally:
                stack.end(proc, sig=signal.SIGKILL)
            log = _log(tmp_path)
            assert rc == 0, log
            if arm:
                assert any(e["to"] == "DISARMED" and "service stopping" in e["reason"]
                           for e in evs), evs
                assert "disarmed on the ground; exiting" in log, log
            else:
                assert "in DISARMED: on the ground; exiting" in log, log


@pytest.mark.realtime
def test_fly_exits_when_the_service_goes_away(tmp_path):
    """zenoh-api "Liveliness": ``spider-hil fly`` (and the Python client) see the vehicle's
    ``alive`` token vanish and exit non-zero saying the service is gone — within about 2 s
    of the service process ending (its session closes with it), not after the trajectory's
    own timeout (248 s before this was fixed)."""
    with PlantProcess(["--quiet"]) as plant:                       # real time
        h, p = plant.addresses[0]
        zport = free_port()
        proc = stack.serve(tmp_path, stack.service_config(f"sim+udp://{h}:{p}", zport))
        fly = None
        try:
            with stack.client_when_listening(zport, proc, tmp_path / "serve.log") as v:
                stack.wait_running(v, proc, tmp_path / "serve.log")
                fly = subprocess.Popen(
                    [*EXE, "fly", "figure8", "--connect", f"tcp/127.0.0.1:{zport}", "--ax",
                     "0.5", "--ay", "0.5", "--period", "10", "--altitude", "0.5"],
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                v.wait_for_mode("TRACKING", timeout_s=60)
                proc.kill()                                   # the service dies mid-flight
                t_kill = time.monotonic()
                with pytest.raises(ServiceGone):
                    wait_until(lambda: v.check_alive(), 5, "python client noticing")
                out, err = fly.communicate(timeout=30)
                # the safety claim: the pilot's tool says so within seconds (generous for a
                # loaded CI box; the token goes with the process's TCP session at once)
                assert time.monotonic() - t_kill < 10.0
        finally:
            stack.end(proc, fly, sig=signal.SIGKILL)
        assert fly.returncode != 0, (out, err)
        assert "is gone" in err, err


def _serve_cfg(backend: str, zport: int | None = None, connect: int | None = None,
               vehicle: str = "spider1") -> str:
    listen = f'listen = ["tcp/127.0.0.1:{zport}"]\n' if zport else "listen = []\n"
    conn = f'connect = ["tcp/127.0.0.1:{connect}"]\n' if connect else ""
    return (f'vehicle = "{vehicle}"\nbackend = "{backend}"\ngains = "{stack.GAINS}"\n'
            f"[zenoh]\n{listen}{conn}")


@pytest.mark.parametrize("topology", ["router", "direct"])
def test_a_vehicle_id_served_already_refuses_to_start(tmp_path, topology):
    """zenoh-api "One vehicle id, one service": a second service for an id whose ``alive``
    token already exists exits non-zero with one line naming the clash and where it was
    seen — through a ``spider-hil router`` (services as peers behind it) and connected
    directly; ``spider-hil cmd list`` shows the one vehicle with its one service."""
    with PlantProcess(["--lockstep", "--vehicles", "2", "--quiet"]) as plant:
        (h1, p1), (h2, p2) = plant.addresses
        router = None
        rport = free_port()
        if topology == "router":
            router = subprocess.Popen([*EXE, "router", "--listen", f"tcp/127.0.0.1:{rport}"],
                                      stderr=subprocess.PIPE, text=True)
            time.sleep(0.5)
            first_cfg = _serve_cfg(f"sim+udp://{h1}:{p1}?lockstep=1", connect=rport)
            second_cfg = _serve_cfg(f"sim+udp://{h2}:{p2}?lockstep=1", connect=rport)
            endpoint = rport
        else:
            first_cfg = _serve_cfg(f"sim+udp://{h1}:{p1}?lockstep=1", zport=rport)
            second_cfg = _serve_cfg(f"sim+udp://{h2}:{p2}?lockstep=1", connect=rport)
            endpoint = rport
        d1, d2 = tmp_path / "one", tmp_path / "two"
        d1.mkdir()
        d2.mkdir()
        first = stack.serve(d1, first_cfg)
        second = None
        try:
            with stack.client_when_listening(endpoint, first, d1 / "serve.log") as v:
                stack.wait_running(v, first, d1 / "serve.log")
                second = stack.serve(d2, second_cfg)
                rc = second.wait(60)
                listed = subprocess.run(
                    [*EXE, "cmd", "--connect", f"tcp/127.0.0.1:{endpoint}", "list"],
                    capture_output=True, text=True, timeout=60)
                assert first.poll() is None  # the first one still serves
                assert v.status()["backend"].endswith(f":{p1}?lockstep=1")
        finally:
            stack.end(second, first, router)
        log = _log(d2)
        assert rc != 0, log
        lines = [ln for ln in log.splitlines() if "already served" in ln]
        assert len(lines) == 1, log
        assert "spider/spider1/alive" in lines[0] and f"127.0.0.1:{rport}" in lines[0], log
        assert "backend sim+udp://" in lines[0], log  # names the other service
        import json

        assert listed.returncode == 0, listed.stderr
        vehicles = json.loads(listed.stdout)
        assert [x["vehicle"] for x in vehicles] == ["spider1"], vehicles
        assert vehicles[0]["services"] == 1, vehicles
