"""Command paths of the real service that had no test (issue 18): ``hold`` and ``stop``
in flight, ``land`` while ARMED (docs/zenoh-api.md: it disarms), ``kill`` while already
KILLED, ``disarm`` from KILLED. The real ``FlightService`` on a real lockstep plant
(subprocess), MAVLink over UDP on loopback."""

from __future__ import annotations

import math

import pytest
from test_zenoh_server import wait_until

from bridge.flight.config import load_config
from bridge.flight.service import FlightService
from sim_backend.testing import PlantProcess

pytestmark = [pytest.mark.timeout(180), pytest.mark.safety]


@pytest.fixture
def service():
    with PlantProcess(["--lockstep", "--quiet"]) as plant:
        h, p = plant.addresses[0]
        svc = FlightService(load_config(None, {"backend": f"sim+udp://{h}:{p}?lockstep=1",
                                               "vehicle": "paths"}, env={}))
        with svc:
            svc.start(timeout_s=20)
            yield svc


def _mode(svc, mode: str, timeout_s: float = 60.0) -> dict:
    return wait_until(lambda: (s := svc.status())["mode"] == mode and s, timeout_s, mode)


def _hover(svc, altitude_m: float = 1.0) -> None:
    wait_until(lambda: svc.submit("arm")["ok"], 20, "arm")
    assert svc.submit("takeoff", {"altitude_m": altitude_m})["ok"]
    _mode(svc, "HOLD")


def _dist(a, b) -> float:
    return math.dist(a[:3], b[:3])


def test_hold_and_stop_in_flight_hold_where_the_vehicle_is(service):
    svc = service
    _hover(svc, 1.0)
    r = svc.submit("trajectory", {"kind": "figure8", "ax_m": 1.0, "ay_m": 1.0,
                                  "period_s": 8.0, "z_m": -1.0})
    assert r["ok"] and r["mode"] == "TRACKING", r
    wait_until(lambda: _dist(svc.status()["position_ned_m"], (0, 0, -1)) > 0.2, 60,
               "the vehicle moved along the path")
    for verb in ("stop", "hold"):
        if verb == "hold":
            assert svc.submit("goto", {"x_m": 0.5, "y_m": 0.0, "z_m": -1.0})["ok"]
            wait_until(lambda: _dist(svc.status()["position_ned_m"], (0, 0, -1)) > 0.1, 60,
                       "the goto under way")
        r = svc.submit(verb)
        assert r["ok"] and r["mode"] == "HOLD", r
        # it holds the pose it had when the command was applied (the reply names it) …
        hold = r["hold"]
        st = svc.status()
        assert st["supervisor"]["reference"] == "hold" and st["supervisor"]["hold"] == hold
        # … and settles there. Measured (2026-12-18): stopped at speed on the figure-8 the
        # vehicle overshoots by 15 cm and is within 1 cm after 5 s, 0.3 cm after 6 s; the
        # bounds give that a margin: never 25 cm away, within 2 cm after 6 s of vehicle time
        t0 = st["t_s"]
        worst = 0.0
        while (st := svc.status())["t_s"] < t0 + 6.0:
            worst = max(worst, _dist(st["position_ned_m"], hold))
            assert st["mode"] == "HOLD", st["mode"]
        assert worst < 0.25, worst
        assert _dist(st["position_ned_m"], hold) < 0.02, (st["position_ned_m"], hold)


def test_land_while_armed_disarms_and_kill_twice_then_disarm(service):
    svc = service
    wait_until(lambda: svc.submit("arm")["ok"], 20, "arm")
    r = svc.submit("land")                                   # ARMED: on the ground already
    assert r["ok"] and r["mode"] == "DISARMED", r
    assert any(e["to"] == "DISARMED" and "land command while on the ground" in e["reason"]
               for e in svc.events)
    _hover(svc, 0.5)
    r = svc.submit("kill")
    assert r["ok"] and r["mode"] == "KILLED" and r["from"] == "HOLD", r
    n_killed = sum(e["to"] == "KILLED" for e in svc.events)
    r = svc.submit("kill")                                   # already KILLED: still ok
    assert r["ok"] and r["mode"] == "KILLED" and r["from"] == "KILLED", r
    assert sum(e["to"] == "KILLED" for e in svc.events) == n_killed  # no second transition
    assert svc.status()["supervisor"]["motors"] == "OFF"
    wait_until(lambda: svc.status()["position_ned_m"][2] > -0.02, 30, "fallen to the floor")
    r = svc.submit("disarm")                                 # KILLED → DISARMED
    assert r["ok"] and r["mode"] == "DISARMED", r
    _hover(svc, 0.5)                                         # and it flies again


def test_max_flight_time_lands_through_the_service():
    """failsafes table, "max flight time": the service lands at ``max_flight_time_s``
    (vehicle time since arming) and disarms on the ground."""
    with PlantProcess(["--lockstep", "--quiet"]) as plant:
        h, p = plant.addresses[0]
        svc = FlightService(load_config(None, {"backend": f"sim+udp://{h}:{p}?lockstep=1",
                                               "vehicle": "mft",
                                               "safety.max_flight_time_s": 6.0}, env={}))
        with svc:
            svc.start(timeout_s=20)
            _hover(svc, 0.5)
            st = _mode(svc, "LANDING")
            _mode(svc, "DISARMED")
            evs = list(svc.events)
    arm_t = next(e["t"] for e in evs if e["to"] == "ARMED")
    land = next(e for e in evs if e["to"] == "LANDING")
    assert "max flight time 6 s reached" in land["reason"], land
    # at 6 s of vehicle time after arming, to the tick (5 ms)
    assert abs(land["t"] - arm_t - 6.0) <= 0.005, (land["t"], arm_t)
    assert st["position_ned_m"][2] < -0.3  # it was flying when the landing began
