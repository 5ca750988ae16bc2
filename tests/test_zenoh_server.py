"""Zenoh plumbing of the service edge: real zenoh sessions on loopback, scouting off.

The service here is a stand-in with FlightService's methods (the flight itself is covered
by tests/test_e2e_flight.py with the real service); it validates payloads with the real
``bridge.commands`` models, so replies and errors are the production ones.
"""

from __future__ import annotations

import collections
import json
import threading
import time

import pytest
import zenoh

from bridge.client import CommandRejected, Vehicle, VehicleUnavailable
from bridge.commands import COMMAND_MODELS, CommandError, parse_payload
from bridge.config import load_config
from bridge.security import session_config, to_json5
from bridge.zenoh_server import ServerError, ZenohServer, to_json_bytes
from spider_link.udp import free_port as _free_port

pytestmark = pytest.mark.timeout(60)


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    return _free_port("tcp")


def wait_until(cond, timeout_s: float = 10.0, what: str = "condition"):
    """Poll ``cond()`` until truthy (returned) or fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.01)
    raise AssertionError(f"timed out waiting for {what}")


class StandInService:
    """Same surface as bridge.service.FlightService; records what reached it."""

    def __init__(self, vehicle: str = "spider1") -> None:
        self.vehicle_id = vehicle
        self.telemetry: collections.deque = collections.deque(maxlen=1000)
        self.events: collections.deque = collections.deque(maxlen=1000)
        self.submitted: list[tuple[str, object]] = []
        self.setpoints: list[bytes] = []
        self.mode = "DISARMED"
        self._lock = threading.Lock()

    def submit(self, verb, payload):
        try:
            cmd = parse_payload(verb, payload)
        except CommandError as exc:
            return exc.as_reply()
        with self._lock:
            self.submitted.append((verb, cmd))
            if verb == "arm":
                if self.mode != "DISARMED":
                    return {"ok": False, "error": f"arm refused in {self.mode}", "field": None}
                self._transition("ARMED", "arm command")
            elif verb == "kill":
                self._transition("KILLED", "kill command")
        return {"ok": True, "verb": verb, "mode": self.mode}

    def _transition(self, to: str, reason: str) -> None:
        self.events.append({"seq": len(self.submitted), "t": 0.0, "from": self.mode,
                            "to": to, "reason": reason})
        self.mode = to

    def put_setpoint(self, payload):
        self.setpoints.append(bytes(payload))
        return None

    def status(self):
        return {"mode": self.mode, "armed": self.mode not in ("DISARMED", "KILLED")}

    def loop_stats(self):
        return {"ticks": 1, "overruns": 0}


def make_config(port: int, vehicle: str = "spider1", **zenoh_over):
    over = {"vehicle": vehicle, "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], **zenoh_over}}
    return load_config(None, overrides=over, env={})


@pytest.fixture
def served():
    """(service, server, endpoint) with a running ZenohServer on a free port."""
    port = free_port()
    svc = StandInService()
    server = ZenohServer(svc, make_config(port))
    server.start()
    try:
        yield svc, server, f"tcp/127.0.0.1:{port}"
    finally:
        server.stop()


def test_status_schema_and_liveliness(served):
    svc, server, ep = served
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        st = v.status()
        assert st["mode"] == "DISARMED" and st["vehicle"] == "spider1"
        assert "zenoh" in st  # the edge's own counters ride along
        schema = v.schema()
        assert set(schema) == set(COMMAND_MODELS)
        assert schema["takeoff"]["properties"]["altitude_m"]["type"] == "number"
        assert v.alive()
    server.stop()
    with pytest.raises(VehicleUnavailable, match="nothing is listening"):
        Vehicle("spider1", connect=ep, timeout_s=1.0).open()


def test_token_gone_after_stop():
    port = free_port()
    svc = StandInService()
    server = ZenohServer(svc, make_config(port))
    server.start()
    other = free_port()
    # A second server (spider2) connects to the first, so an observer stays connected.
    svc2 = StandInService("spider2")
    s2 = ZenohServer(svc2, make_config(other, "spider2",
                                       connect=[f"tcp/127.0.0.1:{port}"]))
    s2.start()
    try:
        with Vehicle("spider2", connect=f"tcp/127.0.0.1:{port}", timeout_s=5.0) as v2:
            assert wait_until(lambda: v2.alive(timeout_s=1.0), what="spider2 alive via peer")
            s2.stop()
            wait_until(lambda: not v2.alive(timeout_s=0.5), what="spider2 token removed")
            with pytest.raises(VehicleUnavailable, match="spider2"):
                v2.status(timeout_s=0.5)
    finally:
        s2.stop()
        server.stop()


def test_commands_ok_and_rejected(served):
    svc, server, ep = served
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        r = v.arm()
        assert r["ok"] is True and r["mode"] == "ARMED"
        # wrong state: the service's refusal comes back as CommandRejected
        with pytest.raises(CommandRejected, match="arm refused in ARMED"):
            v.arm()
        n = len(svc.submitted)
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
        assert len(svc.submitted) == n  # nothing invalid reached the vehicle's state
        # trajectory payload is flat, kind-tagged
        assert v.trajectory("figure8", ax_m=2, ay_m=2, period_s=10, duration_s=62.8)["ok"]


def test_wildcard_query_never_triggers_commands(served):
    svc, server, ep = served
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        for selector in ("spider/spider1/cmd/*", "spider/**"):
            replies = list(v.session.get(selector, payload=b"{}", timeout=5.0))
            errs = [json.loads(r.err.payload.to_bytes()) for r in replies if r.err]
            oks = [json.loads(r.ok.payload.to_bytes()) for r in replies if r.ok]
            assert len(errs) == 10  # every command queryable answered, all refused
            assert all("addressed exactly" in e["error"] for e in errs)
            if selector == "spider/**":
                assert len(oks) == 2 and "DISARMED" in {o.get("mode") for o in oks}  # status+schema
        assert svc.submitted == [] and svc.mode == "DISARMED"
        assert server.stats()["rejected_wildcard"] == 20


def test_oversized_payload_refused_before_parsing(served):
    svc, server, ep = served
    calls = []
    orig = svc.submit
    svc.submit = lambda verb, payload: (calls.append(verb), orig(verb, payload))[1]
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        with pytest.raises(CommandRejected, match="too large"):
            v.command_raw("arm", b"{" + b" " * 10000 + b"}")
        assert calls == []
        assert server.stats()["rejected_oversize"] == 1
        assert v.arm()["ok"]  # and the edge still works
        assert calls == ["arm"]


def test_telemetry_events_and_loop_published(served):
    svc, server, ep = served
    got = []
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        v.subscribe_state(got.append)
        # subscriptions propagate asynchronously: publish until the first sample lands
        seq = 0

        def publish_one():
            nonlocal seq
            seq += 1
            svc.telemetry.append({"t": seq * 0.02, "x": [0.0] * 12, "ref": [0, 0, -1, 0],
                                  "u": [1.0, 1.0, 1.0, float("nan")], "mode": "HOLD",
                                  "seq": seq})
            return got

        wait_until(publish_one, what="first telemetry sample")
        s = got[-1]
        assert s["mode"] == "HOLD" and len(s["x"]) == 12
        assert s["u"][3] is None  # NaN is not JSON: published as null
        assert v.latest_state()["seq"] == s["seq"]
        v.arm()  # the stand-in appends an event
        ev = next(v.events(timeout_s=5.0))
        assert ev["to"] == "ARMED" and ev["reason"] == "arm command"
        v.wait_for_mode("HOLD", timeout_s=5.0)
    # loop stats at 1 Hz on their own key
    loops = []
    cfg = session_config("client", connect=[ep], connect_timeout_s=5.0)
    with zenoh.open(zenoh.Config.from_json5(to_json5(cfg))) as s:
        sub = s.declare_subscriber("spider/spider1/telemetry/loop",
                                   lambda smp: loops.append(json.loads(smp.payload.to_bytes())))
        wait_until(lambda: loops, timeout_s=10.0, what="telemetry/loop")
        sub.undeclare()
    assert loops[0] == {"ticks": 1, "overruns": 0}


def test_setpoint_reaches_service(served):
    svc, server, ep = served
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        wait_until(lambda: (v.send_setpoint(x_m=1.0, y_m=0.0, z_m=-1.0), svc.setpoints)[1],
                   what="setpoint delivered")
    assert json.loads(svc.setpoints[0]) == {"x_m": 1.0, "y_m": 0.0, "z_m": -1.0}


def test_unavailable_messages_name_key_and_endpoint(served):
    svc, server, ep = served
    port = free_port()
    with pytest.raises(VehicleUnavailable, match=f"tcp/127.0.0.1:{port}.*nothing is listening"):
        Vehicle("spider1", connect=f"tcp/127.0.0.1:{port}", timeout_s=0.5).open()
    with Vehicle("nosuch", connect=ep, timeout_s=0.5) as v:
        with pytest.raises(VehicleUnavailable, match="spider/nosuch/cmd/arm") as ei:
            v.arm()
        assert ep in str(ei.value)


def test_port_in_use_is_a_clear_error(served):
    svc, server, ep = served
    port = int(ep.rsplit(":", 1)[1])
    other = ZenohServer(StandInService("spider2"), make_config(port, "spider2"))
    with pytest.raises(ServerError, match="address already in use"):
        other.start()


def test_slow_command_does_not_delay_status(served):
    """A command waiting for the loop never delays status; commands stay in order."""
    svc, server, ep = served
    gate = threading.Event()
    orig = svc.submit

    def slow(verb, payload):
        if verb == "hold":
            gate.wait(10.0)
        return orig(verb, payload)

    svc.submit = slow
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        results = []
        t = threading.Thread(target=lambda: results.append(v.hold()), daemon=True)
        t.start()
        wait_until(lambda: server.counters["queries"] >= 1, what="hold taken by the worker")
        assert v.status(timeout_s=2.0)["mode"] == "DISARMED"  # answered while hold waits
        assert t.is_alive()
        gate.set()
        t.join(5.0)
        assert results and results[0]["ok"]


def test_to_json_bytes_strict():
    import numpy as np

    out = json.loads(to_json_bytes({"x": np.array([1.0, np.inf]), "k": np.float64(2.5)}))
    assert out == {"x": [1.0, None], "k": 2.5}


def test_process_exits_without_explicit_close(tmp_path):
    """Forgetting close() must not hang the process at exit (zenoh threads; FIELD-NOTES)."""
    import pathlib
    import subprocess
    import sys

    here = pathlib.Path(__file__).resolve().parent
    script = tmp_path / "forget.py"
    script.write_text(f"""
import sys
sys.path.insert(0, {str(here)!r})
from test_zenoh_server import StandInService, make_config
from bridge.client import Vehicle
from bridge.router import Router
from bridge.zenoh_server import ZenohServer
port = {free_port()}
ZenohServer(StandInService(), make_config(port)).start()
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

    def on_reply(reply):
        with lock:
            replies.append(json.loads(reply.err.payload.to_bytes()) if reply.err else None)

    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        for i in range(300):
            v.session.get("spider/spider1/cmd/goto", on_reply, payload=b'{"x_m": NaN' + bytes(i),
                          timeout=10.0)
        wait_until(lambda: len(replies) >= 300, timeout_s=30, what="all 300 replies")
        assert all(r is not None and r["ok"] is False and r["error"] for r in replies)
        assert svc.submitted == []
        assert v.status()["mode"] == "DISARMED" and v.arm()["ok"]  # still fully working


def test_deques_swapped_for_notifying_ones_before_start():
    svc = StandInService()
    svc.telemetry.append({"seq": 0})
    before = svc.telemetry
    server = ZenohServer(svc, make_config(free_port())).start()
    try:
        assert svc.telemetry is not before and list(svc.telemetry) in ([{"seq": 0}], [])
        assert svc.telemetry.maxlen == before.maxlen
        running = StandInService()
        running.running = True  # a service already flying keeps its deques (publisher polls)
        keep = running.telemetry
        s2 = ZenohServer(running, make_config(free_port(), "spider2")).start()
        assert running.telemetry is keep
        s2.stop()
    finally:
        server.stop()


def test_unknown_verb_gets_an_error_naming_the_known_ones(served):
    svc, server, ep = served
    with Vehicle("spider1", connect=ep, timeout_s=5.0) as v:
        with pytest.raises(CommandRejected, match="unknown command 'frobnicate'; known: arm"):
            v.command("frobnicate", {})
        # A known verb still gets exactly one answer (the catch-all stays silent for it).
        replies = list(v.session.get("spider/spider1/cmd/arm", payload=b"{}", timeout=5.0))
        assert len(replies) == 1 and replies[0].ok is not None
    assert [verb for verb, _ in svc.submitted] == ["arm"]


def test_mocap_poses_reach_the_backend_and_bad_ones_are_dropped():
    port = free_port()
    svc = StandInService()

    class _Backend:
        poses: list = []

        def feed_mocap(self, t_s, pos, q):
            self.poses.append((t_s, pos, q))

    svc.backend = _Backend()
    server = ZenohServer(svc, make_config(port))
    server.start()
    try:
        with Vehicle("spider1", connect=f"tcp/127.0.0.1:{port}", timeout_s=5.0) as v:
            good = {"t_s": 1.5, "pos_ned_m": [0.1, -0.2, -1.0], "q_wxyz": [1, 0, 0, 0]}
            bad = [b"not json", b'{"t_s": 1}', json.dumps({**good, "q_wxyz": [2, 0, 0, 0]}),
                   b'{"t_s": NaN, "pos_ned_m": [0,0,0], "q_wxyz": [1,0,0,0]}']
            for b in bad:
                v.session.put("spider/spider1/mocap", b)
            v.session.put("spider/spider1/mocap", json.dumps(good))
            wait_until(lambda: server.stats()["mocap"] == 1, what="the pose delivered")
            wait_until(lambda: server.stats()["mocap_rejected"] == len(bad), what="rejections")
        assert svc.backend.poses == [(1.5, (0.1, -0.2, -1.0), (1.0, 0.0, 0.0, 0.0))]
    finally:
        server.stop()


def test_valid_mocap_on_a_backend_without_mocap_is_ignored_not_rejected():
    """sim+udp has no mocap input (its truth is the pose): a valid pose is counted as
    ignored — the docs say so — and a malformed one is still rejected."""
    port = free_port()
    svc = StandInService()

    class _NoMocap:  # like SimUdpBackend: no feed_mocap
        pass

    svc.backend = _NoMocap()
    server = ZenohServer(svc, make_config(port))
    server.start()
    try:
        with Vehicle("spider1", connect=f"tcp/127.0.0.1:{port}", timeout_s=5.0) as v:
            good = {"t_s": 1.5, "pos_ned_m": [0.1, -0.2, -1.0], "q_wxyz": [1, 0, 0, 0]}
            v.session.put("spider/spider1/mocap", json.dumps(good))
            v.session.put("spider/spider1/mocap", b"\x0b")
            wait_until(lambda: server.stats()["mocap_ignored"] == 1, what="ignored")
            wait_until(lambda: server.stats()["mocap_rejected"] == 1, what="rejected")
        assert server.stats()["mocap"] == 0
    finally:
        server.stop()
    from bridge.backends.sim_udp import SimUdpBackend
    assert not hasattr(SimUdpBackend, "feed_mocap")
