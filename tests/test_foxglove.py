"""Flights in Foxglove (issue 14): ``spider-hil foxglove`` live over Foxglove's WebSocket
protocol during a real lockstep flight, and ``log export --format mcap`` read back.

Real parts: the plant, ``spider-hil serve`` and ``spider-hil foxglove`` as subprocesses,
Zenoh on loopback, and a client that speaks the Foxglove WebSocket protocol itself
(``websockets``: subprotocol ``foxglove.sdk.v1``, ``serverInfo``/``advertise`` JSON,
``subscribe``, binary message frames ``0x01 | u32 subscription | u64 log time | payload``).
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import stack
from test_zenoh_server import free_port, wait_until

from bridge.api.client import Vehicle
from sim_backend.testing import PlantProcess

pytest.importorskip("foxglove", reason="the foxglove extra (dev installs it)")
websockets_sync = pytest.importorskip("websockets.sync.client")

pytestmark = pytest.mark.timeout(240)
REPO = Path(__file__).resolve().parent.parent
EXE = [sys.executable, "-m", "spider_hil"]
STATE_HZ = 50

CHANNELS = {  # topic → schema name (what a layout binds to)
    "/tf": "foxglove.FrameTransform",
    "/spider1/pose": "foxglove.PoseInFrame",
    "/spider1/reference_pose": "foxglove.PoseInFrame",
    "/spider1/state": "spider_hil.State",
    "/spider1/rotors": "spider_hil.Rotors",
    "/spider1/mode": "spider_hil.Mode",
    "/spider1/events": "foxglove.Log",
    "/spider1/loop": "spider_hil.Loop",
    "/spider1/bridge": "spider_hil.BridgeStats",
}


def _connect(fox: subprocess.Popen, port: int) -> FoxgloveClient:
    """A client of ``spider-hil foxglove`` once its WebSocket server is up."""
    def attempt():
        assert fox.poll() is None, fox.stderr.read()
        try:
            return FoxgloveClient(f"ws://127.0.0.1:{port}")
        except OSError:
            return None
    return wait_until(attempt, 30, "foxglove server up")


def _serve(tmp: Path, plant_port: int, zport: int, recorder: bool = False):
    extra = f"[telemetry]\nstate_hz = {STATE_HZ}\n" + \
        ('[recorder]\ndirectory = "flights"\n' if recorder else "")
    return stack.serve(tmp, stack.service_config(
        f"sim+udp://127.0.0.1:{plant_port}?lockstep=1", zport, extra))


_stop = stack.stop


class FoxgloveClient:
    """A minimal Foxglove WebSocket client: channels, subscribe, collect messages."""

    def __init__(self, url: str):
        self._cm = websockets_sync.connect(url, subprotocols=["foxglove.sdk.v1"],
                                           open_timeout=10, max_size=None)
        self.ws = self._cm.__enter__()
        self.server_info = None
        self.channels: dict[int, dict] = {}
        self.by_sub: dict[int, str] = {}
        self.messages: dict[str, list[tuple[int, bytes]]] = {}
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                m = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - closed
                return
            if isinstance(m, str):
                d = json.loads(m)
                if d.get("op") == "serverInfo":
                    self.server_info = d
                elif d.get("op") == "advertise":
                    for ch in d["channels"]:
                        self.channels[ch["id"]] = ch
            elif m and m[0] == 0x01:
                sub, log_ns = struct.unpack_from("<IQ", m, 1)
                self.messages.setdefault(self.by_sub[sub], []).append((log_ns, m[13:]))

    def subscribe_all(self):
        subs = []
        for i, (cid, ch) in enumerate(sorted(self.channels.items())):
            self.by_sub[i + 1] = ch["topic"]
            subs.append({"id": i + 1, "channelId": cid})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def close(self):
        self._stop.set()
        self._cm.__exit__(None, None, None)
        self._t.join(5)


def test_live_channels_schemas_and_rates_during_a_lockstep_flight(tmp_path):
    with PlantProcess(["--lockstep", "--quiet"]) as plant:
        zport, fport = free_port(), free_port()
        serve = _serve(tmp_path, plant.addresses[0][1], zport)
        ep = f"tcp/127.0.0.1:{zport}"
        fox = None
        client = None
        try:
            # a client opened before the service listens fails its handshake: retry
            with stack.client_when_listening(zport, serve, tmp_path / "serve.log") as v:
                stack.wait_running(v, serve, tmp_path / "serve.log")
                fox = subprocess.Popen([*EXE, "foxglove", "--connect", ep, "--vehicle",
                                        "spider1", "--listen", f"127.0.0.1:{fport}"],
                                       cwd=tmp_path, stderr=subprocess.PIPE,
                                       stdout=subprocess.PIPE, text=True)

                client = _connect(fox, fport)
                wait_until(lambda: len(client.channels) >= len(CHANNELS), 10, "advertise")
                assert client.server_info is not None
                got = {ch["topic"]: ch["schemaName"] for ch in client.channels.values()}
                assert got == CHANNELS, got
                enc = {ch["topic"]: ch["encoding"] for ch in client.channels.values()}
                assert enc["/spider1/state"] == "json" and enc["/tf"] == "protobuf"
                client.subscribe_all()
                time.sleep(0.3)  # the subscription reaches the server
                assert v.arm()["ok"] and v.takeoff(1.0)["ok"]
                v.wait_for_mode("HOLD", timeout_s=60)
                assert v.land()["ok"]
                v.wait_for_mode("DISARMED", timeout_s=60)
                time.sleep(1.5)  # the last samples and a bridge-stats message arrive
                # the client stops receiving first: the idle loop goes on publishing, and a
                # sample put between this count and the client's close was one too many
                client.close()
                closed, client = client, None
                published = v.status()["zenoh"]["state_published"]
        finally:
            if client is not None:
                client.close()
            if fox is not None:
                _stop(fox)
            rc = _stop(serve)
        assert rc == 0
    msgs = closed.messages
    states = [json.loads(p) for _, p in msgs["/spider1/state"]]
    every = 200 // STATE_HZ  # telemetry decimation: a sample every 4 ticks
    seqs = [s["seq"] for s in states]
    steps = [b - a for a, b in zip(seqs, seqs[1:], strict=False)]
    assert steps and min(steps) == every and all(d % every == 0 for d in steps), steps[:10]
    assert len(states) <= published
    # the service's rate in vehicle time: 50 Hz (the samples' seq span, ±1 sample)
    span = states[-1]["t_s"] - states[0]["t_s"]
    assert abs((seqs[-1] - seqs[0]) / every - span * STATE_HZ) <= 1.0, (seqs[-1], span)
    # nothing dropped silently: in lockstep (~30× real time, 1,500 samples/s on 2 CPUs)
    # zenoh's DROP congestion control may shed samples, and every one the client misses
    # is one the bridge counted (the WebSocket leg itself lost none); at least most arrive
    client_gaps = sum(d // every - 1 for d in steps)
    stats = json.loads(msgs["/spider1/bridge"][-1][1])
    assert client_gaps <= stats["seq_gaps"], (client_gaps, stats)
    assert len(states) >= 0.5 * ((seqs[-1] - seqs[0]) / every + 1)
    # pose, reference and tf with every state; rotors too
    # (the telemetry goes on after the landing, so the client stops in the middle of one
    # sample's messages — each channel its own WebSocket message: one sample either way)
    n = len(states)
    for ch, per in (("/spider1/pose", 1), ("/spider1/reference_pose", 1),
                    ("/spider1/rotors", 1), ("/tf", 2)):
        assert abs(len(msgs[ch]) - per * n) <= per, (ch, len(msgs[ch]), n)
    # the mode channel follows the 50 Hz state samples: HOLD and LANDING last seconds;
    # ARMED lasts from `arm` to the take-off being applied, which in lockstep can be under
    # one sample (4 ticks) — it is required on the events channel instead
    assert {json.loads(p)["mode"] for _, p in msgs["/spider1/mode"]} >= {"HOLD", "LANDING"}
    assert len(msgs["/spider1/events"]) >= 4  # arm, takeoff, hold, land, landed
    armed = "→ ARMED:".encode()  # the event's Log message, "DISARMED → ARMED: arm command"
    assert any(armed in (p if isinstance(p, bytes) else p.encode())
               for _, p in msgs["/spider1/events"]), msgs["/spider1/events"][:3]
    # the state JSON names its units; altitude is −z; hovering at 1 m
    hold = [s for s in states if s["mode"] == "HOLD"]
    assert hold and abs(hold[-1]["altitude_m"] - 1.0) < 0.05
    assert set(hold[-1]) >= {"t_s", "x_m", "z_m", "yaw_rad", "vz_mps", "ref", "error_m"}
    # the bridge reports what it did: every sample received was published
    assert stats["bad_samples"] == 0 and stats["published"] == stats["received"]


def test_mcap_export_has_the_live_channels_in_vehicle_time(tmp_path):
    from mcap.reader import make_reader

    from bridge.flight.recorder import read_flight

    with PlantProcess(["--lockstep", "--quiet"]) as plant:
        zport = free_port()
        serve = _serve(tmp_path, plant.addresses[0][1], zport, recorder=True)
        try:
            with stack.client_when_listening(zport, serve, tmp_path / "serve.log") as v:
                stack.wait_running(v, serve, tmp_path / "serve.log")
                assert v.arm()["ok"] and v.takeoff(0.8)["ok"]
                v.wait_for_mode("HOLD", timeout_s=60)
                assert v.land()["ok"]
                v.wait_for_mode("DISARMED", timeout_s=60)
        finally:
            assert _stop(serve) == 0
    (flight,) = sorted((tmp_path / "flights").glob("*.flight"))
    out = tmp_path / "f.mcap"
    r = subprocess.run([*EXE, "log", "export", str(flight), "--format", "mcap", "-o", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    fl = read_flight(flight)
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics = {c.topic: summary.schemas[c.schema_id].name
                  for c in summary.channels.values()}
        for topic, schema in CHANNELS.items():
            if topic not in ("/spider1/loop", "/spider1/bridge"):  # live-only
                assert topics.get(topic) == schema, (topic, topics)
        states = [(m.log_time, json.loads(m.data))
                  for _s, _c, m in reader.iter_messages(topics=["/spider1/state"])]
        logs = list(reader.iter_messages(topics=["/spider1/events"]))
    assert len(states) == fl.rows.size
    # log time = vehicle time (ns), the same clock as the CSV and the summary
    assert [t for t, _ in states] == [round(float(t) * 1e9) for t in fl.rows["t_s"]]
    assert states[0][1]["t_s"] == pytest.approx(float(fl.rows["t_s"][0]))
    assert len(logs) >= 4


def test_shipped_layout_binds_only_to_channels_the_bridge_makes():
    import re

    layout = json.loads((REPO / "docs" / "foxglove-layout.json").read_text())
    text = json.dumps(layout["configById"])
    topics = set(re.findall(r'"(/[A-Za-z0-9_/]+?)(?:\.|\[|")', text))
    topics = {t for t in topics if t.count("/") >= 1 and not t.startswith("//")}
    assert topics and topics <= set(CHANNELS), topics - set(CHANNELS)
    # the panels a controls engineer expects: 3D, x/y/altitude/yaw plots, rotors, events
    kinds = {k.split("!")[0] for k in layout["configById"]}
    assert {"3D", "Plot", "RosOut"} <= kinds
    paths = {p["value"] for c in layout["configById"].values() for p in c.get("paths", [])}
    assert {"/spider1/state.x_m", "/spider1/state.y_m", "/spider1/state.altitude_m",
            "/spider1/state.yaw_rad"} <= paths
    assert sum("rotors.omega_radps" in p for p in paths) == 4


def test_ned_to_enu_frames():
    import math

    from bridge.tools.foxglove import ned_to_enu_pose

    # north is ENU +y, down is −z; a vehicle facing north (ψ = 0) has its FLU x along +y
    p, q = ned_to_enu_pose((1.0, 2.0, -3.0), 0.0, 0.0, 0.0)
    assert p == (2.0, 1.0, 3.0)
    assert q == pytest.approx((0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)), abs=1e-12)
    # facing east (ψ = π/2): FLU x along ENU +x, the identity
    _, q = ned_to_enu_pose((0, 0, 0), 0.0, 0.0, math.pi / 2)
    assert q == pytest.approx((0.0, 0.0, 0.0, 1.0), abs=1e-12)
    # facing east, nose up 0.3 rad (FRD pitch +0.3) = −0.3 rad about the left (+y) axis
    _, q = ned_to_enu_pose((0, 0, 0), 0.0, 0.3, math.pi / 2)
    assert q[1] == pytest.approx(-math.sin(0.15), abs=1e-12) and q[0] == pytest.approx(0)


@pytest.mark.serial  # a router, two services, a plant and the bridge: more than one CPU
def test_also_bridges_several_vehicles_through_a_router(tmp_path):
    """``spider-hil foxglove --vehicle spider1 --also spider2`` through a ``spider-hil
    router``: both vehicles' channel sets are advertised, and each vehicle's states reach
    its own channels only (the one that flies shows altitude, the other stays on the floor).
    """
    with PlantProcess(["--lockstep", "--vehicles", "2", "--quiet"]) as plant:
        rport, fport = free_port(), free_port()
        router = subprocess.Popen([*EXE, "router", "--listen", f"tcp/127.0.0.1:{rport}"],
                                  stderr=subprocess.PIPE, text=True)
        ep = f"tcp/127.0.0.1:{rport}"
        procs, client, fox = [], None, None
        try:
            for i, name in enumerate(("spider1", "spider2")):
                d = tmp_path / name
                d.mkdir()
                h, p = plant.addresses[i]
                cfg = (f'vehicle = "{name}"\nbackend = "sim+udp://{h}:{p}?lockstep=1"\n'
                       f'gains = "{stack.GAINS}"\n[telemetry]\nstate_hz = {STATE_HZ}\n'
                       f'[zenoh]\nlisten = []\nconnect = ["{ep}"]\n')
                procs.append((name, d, stack.serve(d, cfg)))
            for name, d, proc in procs:
                with stack.client_when_listening(rport, proc, d / "serve.log",
                                                 vehicle=name) as v:
                    stack.wait_running(v, proc, d / "serve.log")
            fox = subprocess.Popen([*EXE, "foxglove", "--connect", ep, "--vehicle", "spider1",
                                    "--also", "spider2", "--listen", f"127.0.0.1:{fport}"],
                                   cwd=tmp_path, stderr=subprocess.PIPE,
                                   stdout=subprocess.PIPE, text=True)
            client = _connect(fox, fport)
            want = set(CHANNELS) | {t.replace("/spider1/", "/spider2/") for t in CHANNELS}
            wait_until(lambda: {c["topic"] for c in client.channels.values()} >= want, 10,
                       "both vehicles advertised")
            client.subscribe_all()
            time.sleep(0.3)  # the subscription reaches the server
            with Vehicle("spider2", connect=ep, timeout_s=5.0) as v2:
                stack.hover(v2, 1.0)
                time.sleep(0.5)  # samples in HOLD reach the client
            msgs = client.messages
            s1 = [json.loads(p) for _, p in msgs.get("/spider1/state", [])]
            s2 = [json.loads(p) for _, p in msgs.get("/spider2/state", [])]
        finally:
            if client is not None:
                client.close()
            stack.end(fox, *(p for _n, _d, p in procs), router)
    assert s1 and s2, (len(s1), len(s2))
    assert max(s["altitude_m"] for s in s2) > 0.9          # spider2 flew
    assert max(s["altitude_m"] for s in s1) < 0.05         # spider1 stayed on the floor
    assert {s["mode"] for s in s1} == {"DISARMED"}
