"""Client conveniences: async twin, wait_for_mode, events, watch view, fly summary math.

Against the real FlightService on a lockstep plant (tests/service_fixtures.py).
"""

from __future__ import annotations

import asyncio
import io
import math
import re

import pytest
import service_fixtures as sf
from test_zenoh_server import make_config, wait_until

from bridge.api.client import AsyncVehicle, CommandRejected, Vehicle
from bridge.api.server import ZenohServer
from bridge.tools.cli import tracking_summary
from bridge.tools.watch import format_state, watch

pytestmark = pytest.mark.timeout(60)

# the module's plant and service (tests/service_fixtures.py)
plant_vehicles, service, served = sf.plant_vehicles, sf.service, sf.served


def test_async_vehicle(served):
    svc, _server, ep = served

    async def fly() -> tuple[dict, dict]:
        async with AsyncVehicle("spider1", connect=ep, timeout_s=5.0) as v:
            st = await v.status()
            r = await v.arm()
            with pytest.raises(CommandRejected):
                await v.arm()
            return st, r

    st, r = asyncio.run(fly())
    assert st["mode"] == "DISARMED" and r["mode"] == "ARMED"
    assert svc.mode == "ARMED"


def test_wait_for_mode_times_out_with_last_mode(served):
    _svc, _server, ep = served
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        with pytest.raises(TimeoutError, match="HOLD not reached.*last mode DISARMED"):
            v.wait_for_mode("HOLD", timeout_s=0.6)
        assert v.wait_for_mode(("ARMED", "DISARMED"), timeout_s=5)["mode"] == "DISARMED"


def test_client_rejects_non_finite_locally(served):
    svc, server, ep = served
    before = sf.counts(svc)
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        with pytest.raises(ValueError, match="x_m must be finite"):
            v.goto(math.nan, 0, -1)
        with pytest.raises(ValueError):
            v.command("takeoff", {"altitude_m": math.inf})
    # nothing was sent: the service counted no command (not even a refused one)
    assert sf.counts(svc) == before and server.stats()["queries"] == 0


def test_watch_plain_lines(served):
    svc, _server, ep = served
    out = io.StringIO()
    samples: dict[str, dict] = {}  # by the time watch prints (t to 0.01 s; 50 Hz: unique)
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        v.subscribe_state(lambda st: samples.setdefault(f"{st['t']:.2f}", st))
        sf.hover(v)
        assert v.goto(1.0, 0.5, -1.2)["ok"]
        v.wait_for_mode("HOLD", timeout_s=30.0)  # holding the goto's end
        assert watch([v], out=out, refresh_s=0.05, duration_s=20, plain=True,
                     stop=lambda: "HOLD" in out.getvalue()) == 0
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("spider1")
    hold = [ln for ln in lines if "HOLD" in ln][0]
    m = re.search(r"t= *(\d+\.\d\d) s +pos=\( *([-+]\d+\.\d\d), *([-+]\d+\.\d\d), *"
                  r"([-+]\d+\.\d\d)\) m.*err= *(\d+\.\d\d) m", hold)
    assert m, hold
    t, (x, y, z, err) = m.group(1), (float(g) for g in m.groups()[1:])
    # near the goto's end (when its reference ends the vehicle still lags it by ~0.1 m)
    assert (x, y, z) == pytest.approx((1.0, 0.5, -1.2), abs=0.15), hold
    # the line shows the real sample of that time: its position and its tracking error
    st = samples[t]
    assert (x, y, z) == pytest.approx(st["x"][:3], abs=0.0051), hold
    assert err == pytest.approx(math.dist(st["x"][:3], st["ref"][:3]), abs=0.0051), hold


def test_format_state_handles_missing():
    assert "waiting" in format_state("spider2", None)
    line = format_state("s", {"mode": "DISARMED", "t": None, "x": None, "ref": None},
                        last_event={"from": "ARMED", "to": "DISARMED", "reason": "disarm"})
    assert "DISARMED" in line and "n/a" in line and "ARMED→DISARMED: disarm" in line


def test_tracking_summary():
    states = [{"t": 0.1 * i, "x": [0.0, 0.0, -1.0], "ref": [0.3, 0.4, -1.0]} for i in range(11)]
    states.append({"t": 1.1, "x": None, "ref": None})  # ignored
    s = tracking_summary(states)
    assert s["samples"] == 11
    assert s["rms_error_m"] == pytest.approx(0.5)  # 3-4-5 triangle, exact to 1e-4 rounding
    assert s["rms_z_error_m"] == 0.0 and s["duration_s"] == pytest.approx(1.1)
    assert tracking_summary([]) == {"samples": 0}


def test_wait_for_mode_prefers_state_samples(plant_vehicles):
    # A service whose edge is up before its loop (as `spider-hil serve` starts them):
    # status answers, no telemetry yet. Its own plant vehicle (a fresh start).
    svc = sf.flight_service(plant_vehicles[2])
    port = sf.free_port("tcp")
    try:
        with ZenohServer(svc, make_config(port)), \
                Vehicle("spider1", connect=f"tcp/127.0.0.1:{port}", timeout_s=5.0) as v:
            # no telemetry yet: the status reply answers
            st = v.wait_for_mode("DISARMED", timeout_s=5)
            assert "x" not in st and st["running"] is False
            svc.start(timeout_s=20)
            wait_until(v.latest_state, what="telemetry")
            st = v.wait_for_mode("DISARMED", timeout_s=5)
            # a state sample, so callers can read the pose (on the ground at the origin)
            assert len(st["x"]) == 12 and st["x"][:3] == pytest.approx([0.0, 0.0, 0.0])
    finally:
        svc.stop()


def test_a_client_subscribes_to_telemetry_only_once_it_asks_for_it(served):
    """A client that commands and reads ``status`` only is not a subscriber of
    ``telemetry/state``: the service's state publisher matches nobody, and the loop makes
    no sample (nothing to encode, nothing put on the network). The first telemetry call
    subscribes it; closing it undeclares that again, and a client opened again subscribes
    again."""
    svc, server, ep = served
    state_pub = server._pubs["state"]
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        assert v.status()["running"]
        assert v.arm()["ok"] and v.command("disarm")["ok"]
        assert not state_pub.matching_status.matching
        # nobody listens: the loop makes no sample, the server encodes and puts none
        wait_until(lambda: not svc.telemetry.heard, what="the loop told nobody listens")
        p0, u0 = server.stats()["state_published"], server.stats()["state_unheard"]
        ticks = svc.loop_stats()["ticks"]
        wait_until(lambda: svc.loop_stats()["ticks"] > ticks + 200, what="200 more ticks")
        assert server.stats()["state_published"] == p0 and len(svc.telemetry) == 0
        assert server.stats()["state_unheard"] == u0  # none made, so none dropped either
        wait_until(v.latest_state, what="telemetry after the first latest_state()")
        assert state_pub.matching_status.matching
        p1 = server.stats()["state_published"]
        wait_until(lambda: server.stats()["state_published"] > p1 + 10, what="samples put")
    wait_until(lambda: not state_pub.matching_status.matching, what="unsubscribed on close")
    wait_until(lambda: not svc.telemetry.heard, what="the loop told again")
    v = Vehicle("spider1", connect=ep, timeout_s=5.0)
    try:
        assert v.wait_for_state(timeout_s=10)["mode"] == "DISARMED"
        assert state_pub.matching_status.matching
    finally:
        v.close()


def test_a_service_that_answers_too_late_is_unavailable_not_a_rejection():
    """A queryable that holds the query past the client's timeout (a service still
    starting, or stalled): Zenoh itself replies ``Timeout``, and the client raises
    ``VehicleUnavailable`` naming that, not a ``CommandRejected`` of an undecodable reply
    (what ``bench fleet`` met while twenty service processes started)."""
    import zenoh

    from bridge.api.client import VehicleUnavailable
    from bridge.api.security import session_config, to_json5
    from spider_link.udp import free_port

    ep = f"tcp/127.0.0.1:{free_port('tcp')}"
    srv = zenoh.open(zenoh.Config.from_json5(to_json5(session_config("peer", listen=[ep]))))
    held: list = []
    try:
        srv.declare_queryable("spider/slow/status", held.append)
        with Vehicle("slow", connect=ep, timeout_s=0.5) as v:
            with pytest.raises(VehicleUnavailable, match="did not answer within 0.5 s"):
                v.status()
        assert held, "the query never reached the queryable"
    finally:
        for q in held:
            q.drop()
        srv.close()
