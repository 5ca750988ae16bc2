"""One controller per vehicle, a service that stalled, the battery — the service's side
(issue 17), through real processes: the software plant and ``spider-hil serve`` as
subprocesses, MAVLink over UDP on 127.0.0.1, Zenoh on free loopback ports.

Each test cites the line of docs/lab-guide.md's failsafes table (or docs/zenoh-api.md's
``status`` fields) it proves.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

import pytest
import stack
from test_zenoh_server import free_port, wait_until

from bridge.api.client import CommandRejected, Vehicle
from sim_backend.testing import PlantProcess

pytestmark = [pytest.mark.timeout(240), pytest.mark.safety]


def _serve(tmp: Path, name: str, backend: str, zport: int, extra: str = ""):
    d = tmp / name
    d.mkdir()
    return d, stack.serve(d, stack.service_config(backend, zport, extra))


def _open_when_listening(zport: int, proc, d: Path) -> Vehicle:
    return stack.client_when_listening(zport, proc, d / "serve.log")


@pytest.mark.realtime
@pytest.mark.parametrize("profile", ["truth", "sensors"])
def test_a_second_service_never_touches_the_vehicle_another_one_flies(tmp_path, profile):
    """failsafes table, "a second controller speaks to the vehicle": a second service
    started against a hovering vehicle starts (it does not mistake the silence for a
    lockstep plant), sends no actuator command at all, refuses ``arm`` naming the owner,
    says so in ``status.link.control``; the vehicle does not move; once the first service
    has landed and left, the second one takes over and flies."""
    with PlantProcess(["--profile", profile, "--quiet"]) as plant:        # real time
        h, p = plant.addresses[0]
        backend = f"sim+udp://{h}:{p}" if profile == "truth" else \
            f"spider+udp://{h}:{p}?unsigned=1&require_rtt=0"
        za, zb = free_port(), free_port()
        da, a = _serve(tmp_path, "a", backend, za)
        b = None
        try:
            with _open_when_listening(za, a, da) as va:
                stack.wait_running(va, a, da / "serve.log")
                stack.hover(va, 1.0)
                a_port = va.status()["link"]["control"]["identity"]["port"]
                db, b = _serve(tmp_path, "b", backend, zb)
                vb = _open_when_listening(zb, b, db)
                stack.wait_running(vb, b, db / "serve.log")
                st = wait_until(lambda: (s := vb.status())["link"]["control"]["state"] ==
                                "other" and s, 10, "B sees the vehicle owned")
                ctl = st["link"]["control"]
                assert f"port {a_port}" in ctl["owner"], ctl
                assert ctl["owner_armed"] is True, ctl
                with pytest.raises(CommandRejected) as rej:
                    vb.arm()
                assert "controlled by another controller" in rej.value.error
                assert f"port {a_port}" in rej.value.error
                # while B runs, A's vehicle holds its hover. Tolerance: the hover's own
                # wander — about 1 cm on truth; flown on the estimate (sensors) 3.8–6.3 cm
                # on an idle machine and once 15.3 cm in a clean-clone CI run on a busy
                # one (2026-12-21) — with a margin; far below what a second service did
                # before (a 0.75 m drop and 0.44 m of drift on sensors, > 1 m on truth).
                tol = 0.05 if profile == "truth" else 0.25
                t_end = time.monotonic() + 3.0
                while time.monotonic() < t_end:
                    sa = va.status()
                    assert sa["mode"] == "HOLD", sa["mode"]
                    pos = sa["position_ned_m"]
                    assert max(abs(pos[0]), abs(pos[1]), abs(pos[2] + 1.0)) < tol, pos
                    time.sleep(0.2)
                # A lands and leaves (SIGTERM lands first); B takes over once the vehicle
                # is free (motors off, owner silent 2 s)
                a.send_signal(signal.SIGTERM)
                assert a.wait(60) == 0, (da / "serve.log").read_text()
                wait_until(lambda: stack.accepted(vb.arm), 20, "B arms once the vehicle is free")
                assert vb.status()["link"]["control"]["state"] == "ours"
                vb.takeoff(0.3)  # and its commands fly the vehicle (SIGTERM lands it below)
                vb.wait_for_mode("HOLD", timeout_s=60)
                vb.close()
        finally:
            stack.end(b, a)
        final = plant.stop()
        # B never sent one actuator command while A owned the vehicle: the plant counted
        # no command from a non-owner
        assert final.get("not_owner", 0) == 0, final


@pytest.mark.realtime
def test_a_stalled_service_never_flies_the_fallen_vehicle_back_up(tmp_path):
    """failsafes table, "the service stalls": frozen 2 s mid-hover (SIGSTOP/SIGCONT), the
    plant's 100 ms watchdog cuts the motors (latched); on resume the service goes to
    DISARMED with an event naming the stall and never climbs by itself; a fresh ``arm``
    flies again."""
    with PlantProcess(["--quiet"]) as plant:                              # real time
        h, p = plant.addresses[0]
        zport = free_port()
        d, proc = _serve(tmp_path, "s", f"sim+udp://{h}:{p}", zport)
        try:
            with _open_when_listening(zport, proc, d) as v:
                stack.wait_running(v, proc, d / "serve.log")
                stack.hover(v, 1.0)
                list(v.events(timeout_s=0.0))
                proc.send_signal(signal.SIGSTOP)
                time.sleep(2.0)
                proc.send_signal(signal.SIGCONT)
                ev = wait_until(lambda: next((e for e in v.events(timeout_s=0.1)
                                              if e["to"] == "DISARMED"), None), 10,
                                "DISARMED after the stall")
                assert "stalled" in ev["reason"] or "cut" in ev["reason"], ev
                # from now on the vehicle only falls or rests: its altitude never grows by
                # more than the estimate's noise (the truth profile: none; 2 cm margin)
                heights = []
                t_end = time.monotonic() + 2.0
                while time.monotonic() < t_end:
                    st = v.latest_state()
                    if st is not None and st["t"] >= ev["t"]:
                        heights.append(-st["x"][2])
                    time.sleep(0.02)
                assert heights, "no telemetry after the stall"
                assert max(heights) <= heights[0] + 0.02, heights
                assert heights[-1] < 0.05, heights[-1]          # on the floor
                assert v.status()["mode"] == "DISARMED"
                stack.hover(v, 0.5)                                   # a fresh arm flies
        finally:
            stack.end(proc)


def test_low_battery_warns_refuses_arm_and_lands_before_empty(tmp_path):
    """failsafes table, "battery low": a hover on a battery that lasts 2 minutes
    (lockstep, plant time; the landing from 1 m, 3.2 s, then takes 2.7 % of the charge as
    an 8-minute pack's landing from the 4 m ceiling, 10.7 s, takes 2.2 %): below
    ``battery_warn_v`` an event, below ``battery_land_v`` it lands on its own (the reason
    names the battery) and disarms on the ground before the plant's battery is empty (no
    ``battery empty`` cut); then ``arm`` is refused naming the battery; ``status.battery``
    and the flight file carry the voltage."""
    from bridge.flight.recorder import read_flight

    flights = tmp_path / "flights"
    with PlantProcess(["--lockstep", "--battery-minutes", "2", "--quiet"]) as plant:
        h, p = plant.addresses[0]
        zport = free_port()
        d, proc = _serve(tmp_path, "s", f"sim+udp://{h}:{p}?lockstep=1", zport,
                         f'[recorder]\ndirectory = "{flights}"\n')
        try:
            with _open_when_listening(zport, proc, d) as v:
                stack.wait_running(v, proc, d / "serve.log")
                st0 = wait_until(lambda: (s := v.status())["battery"]["voltage_v"] and s, 10,
                                 "a battery report")
                assert st0["battery"]["remaining_pct"] >= 99, st0["battery"]
                stack.hover(v, 1.0)
                v.wait_for_mode("LANDING", timeout_s=120)
                v.wait_for_mode("DISARMED", timeout_s=60)
                evs = list(v.events(timeout_s=0.5))
                # a report at rest (the one before may still be from the landing, loaded)
                st = wait_until(lambda: (s := v.status())["battery"]["current_a"] < 0.5 and s,
                                10, "a battery report at rest")
                with pytest.raises(CommandRejected) as rej:
                    v.arm()
        finally:
            stack.end(proc)
    reasons = [(e["to"], e["reason"]) for e in evs]
    i_warn = next(i for i, (_to, r) in enumerate(reasons) if "safety.battery_warn_v" in r)
    i_land = next(i for i, (to, r) in enumerate(reasons)
                  if to == "LANDING" and "safety.battery_land_v" in r)
    i_down = next(i for i, (to, r) in enumerate(reasons) if to == "DISARMED" and "landed" in r)
    assert i_warn < i_land < i_down, reasons
    assert not any("battery empty" in r for _to, r in reasons), reasons
    assert st["link"]["vehicle_cut"] is None, st["link"]
    b = st["battery"]
    # on the ground after the landing: below the arming threshold (3.62 V at rest), above
    # the pack's empty 3.30 V (the landing left charge in it)
    assert 3.30 < b["voltage_v"] < 3.62 and 0 < b["remaining_pct"] < 15, b
    assert "battery" in rej.value.error and "battery_refuse_arm_v" in rej.value.error
    (flight,) = sorted(flights.glob("*.flight"))
    rows = read_flight(flight).rows
    volts = rows["battery_v"][~(rows["battery_v"] != rows["battery_v"])]  # reported ones
    assert volts.size > 0.9 * rows.size and volts[0] > volts[-1] + 0.3, (volts[0], volts[-1])


@pytest.mark.realtime
def test_lab_check_observes_a_flying_vehicle_without_taking_it(tmp_path):
    """docs/protocol.md, "Control authority": ``spider-hil lab check`` against a vehicle a
    service is flying reports the owner (item ``control``) and takes nothing from it: the
    service keeps the vehicle, its hover and its sensor stream."""
    import json
    import subprocess
    import sys

    with PlantProcess(["--profile", "sensors", "--quiet"]) as plant:       # real time
        h, p = plant.addresses[0]
        zport = free_port()
        d, proc = _serve(tmp_path, "s", f"spider+udp://{h}:{p}?unsigned=1&require_rtt=0",
                         zport)
        try:
            with _open_when_listening(zport, proc, d) as v:
                stack.wait_running(v, proc, d / "serve.log")
                stack.hover(v, 1.0)
                port = v.status()["link"]["control"]["identity"]["port"]
                res = subprocess.run(
                    [sys.executable, "-m", "spider_hil", "lab", "check", "--drone",
                     f"{h}:{p}", "--unsigned", "--duration", "1", "--json"],
                    capture_output=True, text=True, timeout=120)
                st = v.status()
        finally:
            stack.end(proc)
    rep = json.loads(res.stdout)
    items = {i["name"]: i for i in rep["items"]}
    assert items["control"]["status"] == "WARN", rep
    assert f"port {port}" in items["control"]["detail"], rep
    assert items["control"]["values"]["owner_armed"] is True, rep
    assert "sensor stream" not in items, rep        # skipped: the stream is the owner's
    assert st["mode"] == "HOLD" and st["link"]["control"]["state"] == "ours", st["link"]
    assert st["link"]["vehicle_cut"] is None and st["link"]["fresh"], st["link"]
    # still hovering at 1 m: the altitude is the sonar's (a few cm); the horizontal
    # position is integrated optical flow, whose drift grows with the flight's length and
    # with late ticks on a loaded host (0.20 m measured 2026-12-20 with the host at load 5)
    pos = st["position_ned_m"]
    assert abs(pos[2] + 1.0) < 0.15 and max(abs(pos[0]), abs(pos[1])) < 0.5, pos


def test_a_cut_the_service_did_not_command_ends_in_disarmed_and_arm_flies_again(tmp_path):
    """failsafes table, "the vehicle reports a cut we did not command": another key holder
    sends the kill to a vehicle the service flies; the plant cuts (latched) and reports it;
    the service goes to DISARMED naming the reason (never flies on against a cut), its
    disarmed commands clear the latch, and a fresh ``arm`` flies again."""
    from sim_backend.testing import PlantClient
    from spider_link import control as K

    with PlantProcess(["--lockstep", "--quiet"]) as plant:
        h, p = plant.addresses[0]
        zport = free_port()
        d, proc = _serve(tmp_path, "s", f"sim+udp://{h}:{p}?lockstep=1", zport)
        try:
            with _open_when_listening(zport, proc, d) as v, \
                    PlantClient(plant.addresses[0], lockstep=True) as other:
                stack.wait_running(v, proc, d / "serve.log")
                stack.hover(v, 1.0)
                list(v.events(timeout_s=0.0))
                ack = other.send_command(K.kill_command())    # not the owner: obeyed anyway
                assert ack.result == K.mavlink.MAV_RESULT_ACCEPTED
                ev = wait_until(lambda: next((e for e in v.events(timeout_s=0.1)
                                              if e["to"] == "DISARMED"), None), 10,
                                "DISARMED after the vehicle's cut")
                assert "the vehicle reports its motors cut (kill command)" in ev["reason"], ev
                wait_until(lambda: v.status()["link"]["vehicle_cut"] is None, 10,
                           "the latch cleared by our disarmed commands")
                stack.hover(v, 0.5)                           # a fresh arm flies again
        finally:
            stack.end(proc)
