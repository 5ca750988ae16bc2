"""Zenoh plumbing of the service edge: real zenoh sessions on loopback, scouting off.

Behind the edge is the real ``bridge.flight.service.FlightService`` on a lockstep software plant
(tests/service_fixtures.py): one plant and services spider1/spider2 per module, a fresh
``ZenohServer`` per test; replies, errors, events and telemetry are the production ones.
What reached the service is read from what it shows: its replies, ``status()`` (the
command counters, ``setpoints``), its mode, its events and telemetry.
"""

from __future__ import annotations

import json
import math
import threading
import time

import pytest
import service_fixtures as sf
import zenoh
from stack import wait_until  # noqa: F401  (imported from here by other tests)

from bridge.api.client import CommandRejected, Vehicle, VehicleUnavailable
from bridge.api.security import session_config, to_json5
from bridge.api.server import ServerError, ZenohServer
from bridge.flight.commands import COMMAND_MODELS
from bridge.flight.config import load_config
from bridge.wire import Outbox, to_json_bytes
from spider_link.udp import free_port as _free_port

pytestmark = pytest.mark.timeout(60)

# the module's plant and services (tests/service_fixtures.py)
plant_vehicles, service, service2 = sf.plant_vehicles, sf.service, sf.service2
served = sf.served
counts, hover, zenoh_edge = sf.counts, sf.hover, sf.zenoh_edge


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    return _free_port("tcp")


def make_config(port: int, vehicle: str = "spider1", **zenoh_over):
    over = {"vehicle": vehicle, "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], **zenoh_over}}
    return load_config(None, overrides=over, env={})


def test_status_schema_and_liveliness(served):
    svc, server, ep = served
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        st = v.status()
        assert st["mode"] == "DISARMED" and st["vehicle"] == "spider1"
        assert st["running"] is True and st["backend"] == svc.config.backend
        assert "zenoh" in st  # the edge's own counters ride along
        schema = v.schema()
        assert set(schema) == set(COMMAND_MODELS)
        assert schema["takeoff"]["properties"]["altitude_m"]["type"] == "number"
        assert v.alive()
    server.stop()
    with pytest.raises(VehicleUnavailable, match="nothing is listening"):
        Vehicle("spider1", connect=ep, timeout_s=1.0).open()


def test_token_gone_after_stop(service, service2):
    port = free_port()
    # A second server (spider2) connects to the first, so an observer stays connected.
    with zenoh_edge(service, port):
        s2 = ZenohServer(service2, make_config(free_port(), "spider2",
                                               connect=[f"tcp/127.0.0.1:{port}"]))
        s2.start()
        try:
            with Vehicle("spider2", connect=f"tcp/127.0.0.1:{port}", timeout_s=5.0) as v2:
                assert wait_until(lambda: v2.alive(timeout_s=1.0),
                                  what="spider2 alive via peer")
                s2.stop()
                wait_until(lambda: not v2.alive(timeout_s=0.5), what="spider2 token removed")
                with pytest.raises(VehicleUnavailable, match="spider2"):
                    v2.status(timeout_s=0.5)
        finally:
            s2.stop()
    assert service2.running  # the edge went away, the service did not


def test_commands_ok_and_rejected(served):
    svc, server, ep = served
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        r = v.arm()
        assert r["ok"] is True and r["mode"] == "ARMED"
        # wrong state: the service's refusal comes back as CommandRejected
        with pytest.raises(CommandRejected, match=r"only DISARMED accepts arm \(mode is ARMED\)"):
            v.arm()
        accepted, rejected = counts(svc)
        with pytest.raises(CommandRejected) as ei:
            v.command_raw("takeoff", b'{"altitude_m": ')
        assert "malformed JSON" in ei.value.error
        with pytest.raises(CommandRejected) as ei:
            v.command_raw("takeoff", b'{"altitude_m": NaN}')
        assert ei.value.field == "altitude_m"
        with pytest.raises(CommandRejected) as ei:
            v.command("takeoff", {"altitude_m": "high"})
        assert ei.value.field == "altitude_m"
        with pytest.raises(CommandRejected) as ei:
            v.command("goto", {"x_m": 1, "y_m": 0, "z_m": -1, "speed": 3})
        assert ei.value.field == "speed" and "unknown field" in ei.value.error
        # nothing invalid reached the vehicle's state: the service refused all four at its
        # validator, accepted none, and is still ARMED on the ground
        assert counts(svc) == (accepted, rejected + 4)
        assert v.status()["mode"] == "ARMED" and svc.mode == "ARMED"
        # trajectory payload is flat, kind-tagged (accepted from a hover)
        assert v.takeoff(1.0)["ok"]
        v.wait_for_mode("HOLD", timeout_s=30.0)
        r = v.trajectory("figure8", ax_m=2, ay_m=2, period_s=10, duration_s=62.8)
        assert r["ok"] and r["kind"] == "figure8" and r["mode"] == "TRACKING"


def test_wildcard_query_never_triggers_commands(served):
    svc, server, ep = served
    before = counts(svc)
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        for selector in ("spider/spider1/cmd/*", "spider/**"):
            replies = list(v.session.get(selector, payload=b"{}", timeout=5.0))
            errs = [json.loads(r.err.payload.to_bytes()) for r in replies if r.err]
            oks = [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok]
            assert len(errs) == 10  # every command queryable answered, all refused
            assert all("addressed exactly" in e["error"] for e in errs)
            if selector == "spider/**":
                assert len(oks) == 2 and "DISARMED" in {o.get("mode") for o in oks}  # status+schema
        # no command reached the service (not even its validator), and nothing moved
        assert counts(svc) == before and svc.mode == "DISARMED"
        assert server.stats()["rejected_wildcard"] == 20


def test_oversized_payload_refused_before_parsing(served):
    svc, server, ep = served
    before = counts(svc)
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        with pytest.raises(CommandRejected, match="too large"):
            v.command_raw("arm", b"{" + b" " * 10000 + b"}")
        assert counts(svc) == before  # the service never saw it (its parser would count it)
        assert svc.mode == "DISARMED"
        assert server.stats()["rejected_oversize"] == 1
        assert v.arm()["ok"]  # and the edge still works
        assert counts(svc) == (before[0] + 1, before[1])


def test_telemetry_events_and_loop_published(served):
    svc, server, ep = served
    got = []
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        v.subscribe_state(got.append)
        # subscriptions propagate asynchronously; the service's loop publishes all along
        wait_until(lambda: got, what="first telemetry sample")
        s = got[-1]
        assert s["mode"] == "DISARMED" and len(s["x"]) == 12 and len(s["u"]) == 4
        assert v.latest_state()["seq"] >= s["seq"]
        # NaN is not JSON: published as null. The loop publishes no NaN on a healthy
        # plant, so one sample with a NaN goes into the deque the loop appends to (the
        # publisher's input), marked by a seq the loop never uses.
        svc.telemetry.append({"t": s["t"], "x": [0.0] * 12, "ref": [0.0, 0.0, 0.0, 0.0],
                              "u": [1.0, 1.0, 1.0, math.nan], "mode": "DISARMED", "seq": -1})
        marked = wait_until(lambda: [g for g in got if g["seq"] == -1], what="the NaN sample")
        assert marked[0]["u"] == [1.0, 1.0, 1.0, None]
        v.arm()
        ev = next(v.events(timeout_s=5.0))
        assert ev["to"] == "ARMED" and ev["reason"] == "arm command"
        assert v.takeoff(1.0)["ok"]
        st = v.wait_for_mode("HOLD", timeout_s=30.0)
        assert st["mode"] == "HOLD" and st["x"][2] == pytest.approx(-1.0, abs=0.05)
        assert [e["to"] for e in v.events(timeout_s=1.0)][:2] == ["TAKEOFF", "HOLD"]
    # loop stats at 1 Hz on their own key
    loops = []
    cfg = session_config("client", connect=[ep], connect_timeout_s=5.0)
    with zenoh.open(zenoh.Config.from_json5(to_json5(cfg))) as s:
        sub = s.declare_subscriber("spider/spider1/telemetry/loop",
                                   lambda smp: loops.append(json.loads(smp.payload.to_bytes())))
        wait_until(lambda: loops, timeout_s=10.0, what="telemetry/loop")
        sub.undeclare()
    now = svc.loop_stats()
    assert set(loops[0]) == set(now) and loops[0]["lockstep"] is True
    assert 0 < loops[0]["ticks"] <= now["ticks"]


def test_setpoint_reaches_service(served):
    svc, server, ep = served
    refs = []
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        hover(v)
        v.subscribe_state(lambda st: refs.append(st["ref"]))
        # 0.3 m from the hold pose (a larger jump is refused: safety.max_setpoint_jump_m)
        wait_until(lambda: (v.send_setpoint(x_m=0.3, y_m=0.0, z_m=-1.0),
                            svc.status()["setpoints"]["applied"])[1],
                   what="setpoint applied")
        # the payload arrived intact: the loop tracks exactly that reference
        wait_until(lambda: [r for r in refs if r[:3] == [0.3, 0.0, -1.0]],
                   what="the setpoint as the reference")
        sp = svc.status()["setpoints"]
        assert sp["rejected"] == 0 and sp["malformed"] == 0
        assert server.stats()["setpoints"] >= sp["applied"]


def test_unavailable_messages_name_key_and_endpoint(served):
    svc, server, ep = served
    port = free_port()
    with pytest.raises(VehicleUnavailable, match=f"tcp/127.0.0.1:{port}.*nothing is listening"):
        Vehicle("spider1", connect=f"tcp/127.0.0.1:{port}", timeout_s=0.5).open()
    with Vehicle("nosuch", connect=ep, timeout_s=0.5) as v:
        with pytest.raises(VehicleUnavailable, match="spider/nosuch/cmd/arm") as ei:
            v.arm()
        assert ep in str(ei.value)


def test_port_in_use_is_a_clear_error(served, service2):
    svc, server, ep = served
    port = int(ep.rsplit(":", 1)[1])
    other = ZenohServer(service2, make_config(port, "spider2"))
    with pytest.raises(ServerError, match="address already in use"):
        other.start()
    assert service2.running and server.session is not None


def test_slow_command_does_not_delay_status(served, monkeypatch):
    """A command waiting for the loop never delays status; commands stay in order."""
    svc, server, ep = served
    gate = threading.Event()
    orig = svc.submit

    # The real service answers arm within a tick; to hold a command in the edge's command
    # worker the gate delays the real service's answer (as a loop slow to take it would).
    def slow(verb, payload=None):
        if verb == "arm":
            gate.wait(10.0)
        return orig(verb, payload)

    monkeypatch.setattr(svc, "submit", slow)
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        results = []
        t = threading.Thread(target=lambda: results.append(v.arm()), daemon=True)
        t.start()
        wait_until(lambda: server.counters["queries"] >= 1, what="arm taken by the worker")
        assert v.status(timeout_s=2.0)["mode"] == "DISARMED"  # answered while arm waits
        assert t.is_alive()
        gate.set()
        t.join(5.0)
        assert results and results[0]["ok"] and results[0]["mode"] == "ARMED"
        assert v.status()["mode"] == "ARMED"


def test_to_json_bytes_strict():
    import numpy as np

    out = json.loads(to_json_bytes({"x": np.array([1.0, np.inf]), "k": np.float64(2.5)}))
    assert out == {"x": [1.0, None], "k": 2.5}


def test_process_exits_without_explicit_close(tmp_path, plant_vehicles):
    """Forgetting close() must not hang the process at exit (zenoh threads; docs/platform-notes.md):
    a real service on its own plant vehicle, its edge, a router and a client, none of
    them stopped."""
    import pathlib
    import subprocess
    import sys

    here = pathlib.Path(__file__).resolve().parent
    script = tmp_path / "forget.py"
    script.write_text(f"""
import sys
sys.path.insert(0, {str(here)!r})
from service_fixtures import start_service
from test_zenoh_server import make_config
from bridge.api.client import Vehicle
from bridge.api.router import Router
from bridge.api.server import ZenohServer
port = {free_port()}
svc = start_service({tuple(plant_vehicles[2])!r})
ZenohServer(svc, make_config(port)).start()
Router(["tcp/127.0.0.1:{free_port()}"]).start()
v = Vehicle("spider1", connect=f"tcp/127.0.0.1:{{port}}", timeout_s=5.0).open()
v.subscribe_state(lambda s: None)
print(v.status()["mode"])
""")
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "DISARMED"


def test_flood_of_bad_commands_all_answered(served):
    """300 malformed commands at once: every one is answered (error or busy), none applied."""
    svc, server, ep = served
    replies: list = []
    lock = threading.Lock()
    before = counts(svc)

    def on_reply(reply):
        with lock:
            replies.append(json.loads(reply.err.payload.to_bytes()) if reply.err else None)

    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        for i in range(300):
            v.session.get("spider/spider1/cmd/goto", on_reply, payload=b'{"x_m": NaN' + bytes(i),
                          timeout=10.0)
        wait_until(lambda: len(replies) >= 300, timeout_s=30, what="all 300 replies")
        assert all(r is not None and r["ok"] is False and r["error"] for r in replies)
        # every one the edge did not answer "busy" was refused by the service's validator;
        # none was accepted
        busy = sum(r["error"] == "service busy, retry" for r in replies)
        assert busy == server.stats()["busy"]
        assert counts(svc) == (before[0], before[1] + 300 - busy)
        assert v.status()["mode"] == "DISARMED" and v.arm()["ok"]  # still fully working


def test_the_service_s_outboxes_wake_the_publisher_whatever_starts_first(service,
                                                                        plant_vehicles):
    """The service makes its telemetry and event outboxes (bridge.wire.Outbox) at its
    construction; a server started before it (as `spider-hil serve` does) or after it
    waits on them, nothing is swapped."""
    svc = sf.flight_service(plant_vehicles[2])  # not started, as `spider-hil serve` has it
    try:
        svc.telemetry.append({"seq": 0})
        before = svc.telemetry
        server = ZenohServer(svc, make_config(free_port())).start()
        try:
            assert svc.telemetry is before and isinstance(before, Outbox)
            # the sample already queued went out (nobody subscribes: unheard, not put)
            wait_until(lambda: server.stats()["state_published"]
                       + server.stats()["state_unheard"] == 1, what="drained")
            assert list(svc.telemetry) == []
            # a service already flying: the publisher waits on its outboxes too
            keep = service.telemetry
            assert service.running
            with zenoh_edge(service) as (edge, _ep):
                assert service.telemetry is keep and edge._wake is service.ready
        finally:
            server.stop()
    finally:
        svc.stop()


def test_unknown_verb_gets_an_error_naming_the_known_ones(served):
    svc, server, ep = served
    before = counts(svc)
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        with pytest.raises(CommandRejected, match="unknown command 'frobnicate'; known: arm"):
            v.command("frobnicate", {})
        # A known verb still gets exactly one answer (the catch-all stays silent for it).
        replies = list(v.session.get("spider/spider1/cmd/arm", payload=b"{}", timeout=5.0))
        assert len(replies) == 1 and replies[0].ok is not None
    # the unknown verb never reached the service; the arm did, once
    assert counts(svc) == (before[0] + 1, before[1]) and svc.mode == "ARMED"


def test_mocap_poses_reach_the_backend_and_bad_ones_are_dropped():
    """The real drone's backend (spider+udp, which fuses mocap) on the sensors plant: the
    valid pose reaches its estimator, the malformed ones are dropped at the edge."""
    from sim_backend.testing import PlantProcess

    with PlantProcess([*sf.PLANT_ARGS, "--profile", "sensors"]) as plant:
        h, p = plant.addresses[0]
        svc = sf.start_service(plant.addresses[0], "spider1",
                            backend=f"spider+udp://{h}:{p}?unsigned=1&lockstep=1&require_rtt=0")
        try:
            with zenoh_edge(svc) as (server, ep), \
                    Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
                mocap = lambda: svc.status()["estimator"]["sensors"]["mocap"]  # noqa: E731
                assert mocap()["accepted"] == 0
                # where the vehicle is (on the ground at the origin, level), now
                good = {"t_s": svc.status()["t_s"], "pos_ned_m": [0.0, 0.0, 0.0],
                        "q_wxyz": [1, 0, 0, 0]}
                bad = [b"not json", b'{"t_s": 1}', json.dumps({**good, "q_wxyz": [2, 0, 0, 0]}),
                       b'{"t_s": NaN, "pos_ned_m": [0,0,0], "q_wxyz": [1,0,0,0]}']
                for b in bad:
                    v.session.put("spider/spider1/mocap", b)
                v.session.put("spider/spider1/mocap", json.dumps(good))
                wait_until(lambda: server.stats()["mocap"] == 1, what="the pose delivered")
                wait_until(lambda: server.stats()["mocap_rejected"] == len(bad),
                           what="rejections")
                # the estimator fused exactly the one valid pose
                wait_until(lambda: mocap()["accepted"] == 1, what="the pose fused")
                assert mocap()["rejected"] == 0
                assert server.stats()["mocap_ignored"] == 0
        finally:
            svc.stop()


def test_valid_mocap_on_a_backend_without_mocap_is_ignored_not_rejected(served):
    """sim+udp has no mocap input (its truth is the pose): a valid pose is counted as
    ignored — the docs say so — and a malformed one is still rejected."""
    svc, server, ep = served
    from bridge.backends.sim_udp import SimUdpBackend

    assert isinstance(svc.backend, SimUdpBackend)
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        good = {"t_s": 1.5, "pos_ned_m": [0.1, -0.2, -1.0], "q_wxyz": [1, 0, 0, 0]}
        v.session.put("spider/spider1/mocap", json.dumps(good))
        v.session.put("spider/spider1/mocap", b"\x0b")
        wait_until(lambda: server.stats()["mocap_ignored"] == 1, what="ignored")
        wait_until(lambda: server.stats()["mocap_rejected"] == 1, what="rejected")
    assert server.stats()["mocap"] == 0
    assert not SimUdpBackend.mocap_input


def test_a_fleet_shares_one_publisher_and_leaves_no_thread_behind(plant_vehicles, tmp_path):
    """Vehicles of one process whose outboxes share a ``ready`` event (as `spider-hil
    serve` builds them) are published by one thread, and each vehicle's samples still go
    out on its own key; a vehicle with an event of its own gets a publisher of its own.
    Stopping ends every thread the fleet started: the idle query workers block with no
    timeout and are woken by the stop."""
    from bridge.api.server import FleetServer
    from bridge.flight.config import load_fleet_config
    from bridge.flight.service import FlightService

    port = free_port()
    backends = [f"sim+udp://{plant_vehicles[2][0]}:{plant_vehicles[2][1]}?lockstep=1",
                "sim+udp://127.0.0.1:9?lockstep=1", "sim+udp://127.0.0.1:11?lockstep=1"]
    text = f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\n' + "".join(
        f'[[vehicles]]\nvehicle = "p{i}"\nbackend = "{b}"\n' for i, b in enumerate(backends))
    (tmp_path / "fleet.toml").write_text(text)
    fleet = load_fleet_config(tmp_path / "fleet.toml", env={})
    ready = threading.Event()
    # p0 and p1 share an event, p2 has its own; none is started (nothing is flown here)
    svcs = [FlightService(c, ready=ready if i < 2 else None)
            for i, c in enumerate(fleet.vehicles)]
    before = set(threading.enumerate())
    server = FleetServer(svcs, fleet).start()
    got: dict[str, list] = {"p0": [], "p1": [], "p2": []}
    try:
        mine = set(threading.enumerate()) - before
        pubs = sorted(t.name for t in mine if t.name.startswith("zenoh-publisher"))
        assert pubs == ["zenoh-publisher-p0+1", "zenoh-publisher-p2"]
        assert len([t for t in mine if t.name.startswith("zenoh-")]) == 3 * 3 + 2
        cfg = session_config("client", connect=[f"tcp/127.0.0.1:{port}"],
                             connect_timeout_s=5.0)
        with zenoh.open(zenoh.Config.from_json5(to_json5(cfg))) as s:
            sub = s.declare_subscriber(
                "spider/*/telemetry/state",
                lambda smp: got[str(smp.key_expr).split("/")[1]].append(
                    json.loads(smp.payload.to_bytes())))
            # every vehicle's samples go out while the others' do (DROP congestion control
            # may drop some of a burst: each vehicle's arrive in order, on its own key)
            seq = 0
            while not all(len(v) >= 20 for v in got.values()):
                assert seq < 2000, {k: len(v) for k, v in got.items()}
                for i, svc in enumerate(svcs):
                    svc.telemetry.append({"seq": seq, "who": f"p{i}"})
                seq += 1
                time.sleep(0.005)
            sub.undeclare()
        for key, samples in got.items():
            assert {smp["who"] for smp in samples} == {key}
            seqs = [smp["seq"] for smp in samples]
            assert seqs == sorted(set(seqs))
        # one vehicle's server stopped on its own (the interpreter's exit ends the servers
        # and the fleet in any order): the shared publisher passes it by, quietly, and
        # publishes the others
        errors = server.servers[1].counters["errors"]
        server.servers[0].stop()
        with zenoh.open(zenoh.Config.from_json5(to_json5(cfg))) as s:
            more: list = []
            sub = s.declare_subscriber(
                "spider/p1/telemetry/state",
                lambda smp: more.append(json.loads(smp.payload.to_bytes())))
            wait_until(lambda: _subscribed(svcs[1], more),
                       timeout_s=10.0, what="p1 published with p0 stopped")
            sub.undeclare()
        assert server.servers[0].counters["errors"] == 0
        assert server.servers[1].counters["errors"] == errors
    finally:
        server.stop()
        for svc in svcs:
            svc.stop()
    # (zenoh's own callback threads, "pyo3-closure", are the session's, not the fleet's)
    left = [t.name for t in mine if t.is_alive() and t.name.startswith("zenoh-")]
    assert left == []


def _subscribed(svc, got: list) -> bool:
    """Append a sample to ``svc``'s telemetry; True once one has reached ``got``."""
    if not got:
        svc.telemetry.append({"seq": -1})
    return bool(got)

