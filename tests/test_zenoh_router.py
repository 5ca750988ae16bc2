"""Several vehicles behind one Python zenoh router, one client; the policy in the router.

Behind each edge is a real FlightService (spider1, spider2: two vehicles of one lockstep
plant, tests/service_fixtures.py); what reached it is read from its counters and mode.
"""

from __future__ import annotations

import pytest
import service_fixtures as sf
from test_zenoh_server import free_port, make_config, wait_until

from bridge.api.client import AccessDenied, AuthenticationFailed, Vehicle, VehicleUnavailable
from bridge.api.router import Router, RouterError
from bridge.api.server import ZenohServer
from bridge.flight.config import load_config

pytestmark = pytest.mark.timeout(90)

# the module's plant and services (tests/service_fixtures.py)
plant_vehicles, service, service2 = sf.plant_vehicles, sf.service, sf.service2
settled2 = sf.settled2
counts = sf.counts


def _service_behind(svc, router_ep: str, **zenoh_over) -> tuple:
    """``svc`` served through the router only: ``(svc, server)``."""
    cfg = make_config(free_port(), svc.vehicle_id, connect=[router_ep], listen=[], **zenoh_over)
    return svc, ZenohServer(svc, cfg).start()


def test_two_vehicles_one_client_via_router(settled2):
    ep = f"tcp/127.0.0.1:{free_port()}"
    with Router([ep]):
        a, sa = _service_behind(settled2[0], ep)
        b, sb = _service_behind(settled2[1], ep)
        try:
            with Vehicle("spider1", connect=ep, timeout_s=5.0) as v1:
                with Vehicle("spider2", session=v1.session, timeout_s=5.0) as v2:
                    wait_until(lambda: v1.alive(0.5) and v2.alive(0.5), what="both alive")
                    # telemetry through the router: the service sees its subscriber behind
                    # it (it puts no sample nobody subscribes to, docs/zenoh-api.md)
                    wait_until(v1.latest_state, what="spider1's telemetry via the router")
                    assert sa.stats()["state_published"] > 0
                    assert v1.arm()["ok"]
                    assert v2.status()["mode"] == "DISARMED"  # namespaces are separate
                    assert v2.kill()["ok"]
                    assert (a.mode, b.mode) == ("ARMED", "KILLED")
                # closing the borrowing client leaves the shared session usable
                assert v1.status()["mode"] == "ARMED"
            assert v1._session is None
        finally:
            sa.stop()
            sb.stop()


def test_router_enforces_roles(tmp_path, settled2):
    users = tmp_path / "users.txt"
    users.write_text("svc1:s-pw\nalice:a-pw\nbob:b-pw\n")
    ep = f"tcp/127.0.0.1:{free_port()}"
    rcfg = load_config(None, env={}, overrides={"zenoh": {
        "users_file": str(users),
        "users": [{"name": "svc1", "role": "service", "vehicle": "spider1"},
                  {"name": "alice", "role": "operator"}, {"name": "bob", "role": "observer"}]}})
    with Router([ep], zenoh_config=rcfg.zenoh):
        svc, srv = _service_behind(settled2[0], ep, service_user="svc1", service_password="s-pw")
        before = counts(svc)
        try:
            with Vehicle("spider1", connect=ep, timeout_s=2.0, user="bob",
                         password="b-pw") as obs:
                wait_until(lambda: obs.alive(0.5), what="alive via router")
                assert obs.status()["mode"] == "DISARMED"
                with pytest.raises(AccessDenied):
                    obs.arm()
            with Vehicle("spider1", connect=ep, timeout_s=5.0, user="alice",
                         password="a-pw") as op:
                assert op.arm()["ok"]
            # the observer's arm never reached the service; the operator's did
            assert counts(svc) == (before[0] + 1, before[1]) and svc.mode == "ARMED"
            with pytest.raises(AuthenticationFailed):
                Vehicle("spider1", connect=ep, timeout_s=1.0, user="alice",
                        password="bad").open()
        finally:
            srv.stop()


def test_router_port_in_use():
    ep = f"tcp/127.0.0.1:{free_port()}"
    with Router([ep]), pytest.raises(RouterError, match="address already in use"):
        Router([ep]).start()


def test_two_vehicles_without_router_peer_client(settled2):
    """No router: a peer-mode client connects to both services' endpoints at once."""
    p1, p2 = free_port(), free_port()
    a, b = settled2
    s1 = ZenohServer(a, make_config(p1, "spider1")).start()
    s2 = ZenohServer(b, make_config(p2, "spider2")).start()
    try:
        eps = [f"tcp/127.0.0.1:{p1}", f"tcp/127.0.0.1:{p2}"]
        with Vehicle("spider1", connect=eps, mode="peer", timeout_s=5.0) as v1, \
                Vehicle("spider2", session=v1.session, timeout_s=5.0) as v2:
            wait_until(lambda: v1.alive(0.5) and v2.alive(0.5), what="both alive")
            assert v1.arm()["ok"] and v2.kill()["ok"]
        assert (a.mode, b.mode) == ("ARMED", "KILLED")
    finally:
        s1.stop()
        s2.stop()


def test_router_scopes_each_service_to_its_vehicle_and_refuses_unscoped(tmp_path, settled2):
    """svc1 may act for spider1 only: its queryables/telemetry under spider2 are dropped by
    the router, so a client of spider2 never reaches it; svc2 serves spider2."""
    users = tmp_path / "users.txt"
    users.write_text("svc1:s1\nsvc2:s2\nalice:a-pw\n")
    ep = f"tcp/127.0.0.1:{free_port()}"
    rcfg = load_config(None, env={}, overrides={"zenoh": {
        "users_file": str(users),
        "users": [{"name": "svc1", "role": "service", "vehicle": "spider1"},
                  {"name": "svc2", "role": "service", "vehicle": "spider2"},
                  {"name": "alice", "role": "operator"}]}})
    with Router([ep], zenoh_config=rcfg.zenoh):
        # svc1 poses as spider2's service: everything it declares there is dropped (the
        # real spider2 service, behind an edge presenting svc1's identity)
        rogue, srogue = _service_behind(settled2[1], ep, service_user="svc1",
                                        service_password="s1")
        before = counts(rogue)
        try:
            with Vehicle("spider2", connect=ep, timeout_s=1.5, user="alice",
                         password="a-pw") as op:
                assert not op.alive(0.5)
                with pytest.raises((AccessDenied, VehicleUnavailable)):
                    op.kill()
            assert counts(rogue) == before and rogue.mode == "DISARMED"  # nothing reached it
        finally:
            srogue.stop()
        real, sreal = _service_behind(settled2[1], ep, service_user="svc2",
                                      service_password="s2")
        try:
            with Vehicle("spider2", connect=ep, timeout_s=5.0, user="alice",
                         password="a-pw") as op:
                wait_until(lambda: op.alive(0.5), what="spider2 alive via its own service")
                assert op.kill()["ok"]
            assert counts(real) == (before[0] + 1, before[1]) and real.mode == "KILLED"
        finally:
            sreal.stop()
    bad = load_config(None, env={}, overrides={"zenoh": {
        "users_file": str(users), "service_user": "svc1",
        "users": [{"name": "alice", "role": "operator"}]}})
    with pytest.raises(RouterError, match="role = \"service\" and vehicle"):
        Router([f"tcp/127.0.0.1:{free_port()}"], zenoh_config=bad.zenoh).start()


def test_router_policy_takes_two_identities_for_one_vehicle_and_a_vehicle_named_all(tmp_path,
                                                                                   settled2):
    """(review) One rule per vehicle, ids that cannot collide: zenoh refused the policy
    ('Rule id must be unique') with two service users for one vehicle, or a vehicle 'all'."""
    users = tmp_path / "users.txt"
    users.write_text("a:1\nb:2\nc:3\nop:4\n")
    ep = f"tcp/127.0.0.1:{free_port()}"
    rcfg = load_config(None, env={}, overrides={"zenoh": {
        "users_file": str(users),
        "users": [{"name": "a", "role": "service", "vehicle": "spider1"},
                  {"name": "b", "role": "service", "vehicle": "spider1"},
                  {"name": "c", "role": "service", "vehicle": "all"},
                  {"name": "op", "role": "operator"}]}})
    with Router([ep], zenoh_config=rcfg.zenoh):
        svc, srv = _service_behind(settled2[0], ep, service_user="b", service_password="2")
        try:
            with Vehicle("spider1", connect=ep, timeout_s=5.0, user="op", password="4") as v:
                wait_until(lambda: v.alive(0.5), what="spider1 via its second identity")
                assert v.arm()["ok"]
        finally:
            srv.stop()


def test_a_subscriber_waiting_before_the_service_starts_gets_its_telemetry(settled2):
    """(review) A ground station already subscribed when the service (re)starts behind the
    router: the service learns of it after it starts, from its matching listener, and its
    loop makes state samples again from then on — whichever of the listener's call and
    the first look at the matching status comes first. Then the service stops and starts
    again, and the waiting subscriber gets telemetry again."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    got: list = []
    with Router([ep]):
        with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:  # a session via the router
            sub = v.session.declare_subscriber("spider/*/telemetry/state",
                                               lambda s: got.append(s.key_expr))
            try:
                for _ in range(2):
                    svc, srv = _service_behind(settled2[0], ep)
                    try:
                        n = len(got)
                        wait_until(lambda n=n: len(got) > n + 20, what="telemetry")
                        assert svc.telemetry.heard and srv.stats()["state_published"] > 0
                    finally:
                        srv.stop()
                    assert svc.telemetry.heard  # no server: the outbox's default again
            finally:
                sub.undeclare()
