"""The plant in real time (subprocess): it streams at its own clock, holds the command,
and its watchdog cuts the motors when commands stop; the sensors profile over the wire."""

from __future__ import annotations

import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim_backend.driver import LockstepDriver
from sim_backend.testing import PlantProcess
from spider_hil.airframe import ROLLING_SPIDER as AF
from spider_link import codec as C
from spider_link.codec import MavCodec
from spider_link.udp import UdpLink

pytestmark = pytest.mark.timeout(120)
HOVER = AF.hover_omega_sq / AF.omega_sq_max


class _Peer:
    def __init__(self, addr):
        self.link = UdpLink(remote=addr).open()
        self.codec = MavCodec(C.SERVICE_SYSTEM_ID, C.SERVICE_COMPONENT_ID)
        self.t_usec = -1
        self.x = None
        self.acks = []

    def poll(self, timeout_s=0.05) -> bool:
        new = False
        for data, _ in self.link.recv(timeout_s):
            for m in self.codec.decode(data):
                if m.get_type() == "ODOMETRY" and m.time_usec > self.t_usec:
                    self.t_usec, self.x, new = m.time_usec, C.odometry_to_x(m), True
                elif m.get_type() == "COMMAND_ACK":
                    self.acks.append(m)
        return new

    def send(self, msg):
        self.link.send(self.codec.encode(msg))


def _peer_reset_to_1m(p) -> _Peer:
    """A peer that has seen the plant's state and reset its run to 1 m up (ack received);
    it then takes the new run's states."""
    peer = _Peer(p.addresses[0])
    peer.send(C.heartbeat(mavlink.MAV_TYPE_GCS))
    deadline = time.monotonic() + 10
    while not peer.poll() and time.monotonic() < deadline:
        pass
    assert peer.x is not None
    peer.send(C.reset_command(0.0, 0.0, -1.0, 0.0))
    deadline = time.monotonic() + 10
    while not peer.acks and time.monotonic() < deadline:
        peer.poll()
    assert peer.acks and peer.acks[0].result == mavlink.MAV_RESULT_ACCEPTED
    peer.t_usec = -1
    return peer


@pytest.mark.realtime
def test_realtime_streams_holds_command_and_watchdog_cuts_motors():
    with PlantProcess(["--watchdog-ms", "100"]) as p:
        peer = _peer_reset_to_1m(p)
        # fly 0.5 s of plant time on hover commands sent against each new state
        # (until the first command lands the motors are off and it sinks a little; the
        # checks below are on velocity *changes*, so a slow, loaded machine passes too)
        deadline = time.monotonic() + 20
        t_start = vz_start = None
        while time.monotonic() < deadline:
            if peer.poll(0.02):
                peer.send(C.hil_actuator_controls(peer.t_usec, [HOVER] * 4, True, False))
                if t_start is None:
                    t_start = peer.t_usec + 50_000  # judge from 50 ms after the first command
                elif vz_start is None and peer.t_usec >= t_start:
                    vz_start = peer.x[8]
                elif vz_start is not None and peer.t_usec - t_start >= 500_000:
                    break
        assert vz_start is not None and peer.t_usec - t_start >= 500_000
        # holding hover: the vertical speed did not change (free fall would add 4.9 m/s)
        assert abs(peer.x[8] - vz_start) < 0.5
        # stop commanding: the plant keeps streaming and, 100 ms later, cuts the motors
        t_stop, vz_stop = peer.t_usec, peer.x[8]
        deadline = time.monotonic() + 20
        while peer.t_usec - t_stop < 400_000 and time.monotonic() < deadline:
            peer.poll()
        assert peer.t_usec - t_stop >= 400_000  # it streams on its own clock
        # cut after 0.1 s → ≥ 0.2 s of free fall (+2 m/s) unless it hit the floor first
        assert peer.x[8] - vz_stop > 1.0 or peer.x[2] == 0.0
        stats = p.stop()
    assert stats["returncode"] == 0
    assert stats["wd"] >= 1


def test_sensors_profile_with_truth_over_the_wire():
    with PlantProcess(["--lockstep", "--profile", "sensors", "--emit-truth",
                       "--seed", "3"]) as p:
        with LockstepDriver(p.addresses[0]) as d:
            d.handshake()
            d.reset(0.0, 0.0, -1.0, 0.0)
            n_flow = 0
            zacc = []
            for _ in range(200):
                d.step([HOVER] * 4)
                types = [m.get_type() for m in d.msgs]
                assert types[:2] == ["HIGHRES_IMU", "DISTANCE_SENSOR"]
                assert types[-1] == "ODOMETRY"
                truth = d.msgs[-1]
                assert truth.get_srcComponent() == C.TRUTH_COMPONENT_ID
                assert d.msgs[0].get_srcComponent() == C.PLANT_COMPONENT_ID
                assert d.msgs[0].time_usec == d.t_usec == truth.time_usec
                n_flow += "OPTICAL_FLOW_RAD" in types
                zacc.append(d.msgs[0].zacc)
            assert abs(n_flow - 60) <= 1  # 1 s at 60 Hz
            # hovering: specific force ≈ (0, 0, -g); noise var 0.5 → 5 sigma of 200 samples
            assert abs(np.mean(zacc) + AF.g_mps2) < 5 * np.sqrt(0.5 / 200)
            assert d.msgs[1].signal_quality == 100
            assert abs(d.msgs[1].current_distance - 100) < 40
            np.testing.assert_allclose(d.x[2], -1.0, atol=1e-4)
            first = [m.xacc for m in d.msgs if m.get_type() == "HIGHRES_IMU"]
            # a reset re-seeds: the rerun is identical
            d.reset(0.0, 0.0, -1.0, 0.0)
            for _ in range(200):
                d.step([HOVER] * 4)
            assert [m.xacc for m in d.msgs if m.get_type() == "HIGHRES_IMU"] == first


@pytest.mark.realtime
def test_realtime_rejects_delayed_and_reordered_commands():
    """A late datagram (older than the held command, or for a state older than the
    watchdog) is rejected as stale: it neither replaces the newer command nor keeps the
    watchdog from firing."""
    with PlantProcess(["--watchdog-ms", "100"]) as p:
        peer = _peer_reset_to_1m(p)
        deadline = time.monotonic() + 20
        sent = []
        while time.monotonic() < deadline and len(sent) < 60:
            if peer.poll(0.02):
                peer.send(C.hil_actuator_controls(peer.t_usec, [HOVER] * 4, True, False))
                sent.append(peer.t_usec)
        assert len(sent) == 60
        # Motors-off commands stamped with older times: a reordered one (older than the
        # newest accepted) and a delayed one (for a state 0.3 s old).
        peer.send(C.hil_actuator_controls(sent[-5], [0.0] * 4, False, False))
        peer.send(C.hil_actuator_controls(max(0, peer.t_usec - 300_000), [0.0] * 4, False,
                                          False))
        # Keep hovering a little: had a stale motors-off command been applied, it would
        # fall (≥ 2 m/s within the 0.1 s until the next command... here we just look for it
        # being counted and not applied).
        vz0 = peer.x[8]
        n = 0
        while time.monotonic() < deadline and n < 20:
            if peer.poll(0.02):
                peer.send(C.hil_actuator_controls(peer.t_usec, [HOVER] * 4, True, False))
                n += 1
        assert abs(peer.x[8] - vz0) < 0.5
        stats = p.stop()
    assert stats["returncode"] == 0
    assert stats["stale"] >= 2


@pytest.mark.realtime
def test_realtime_plant_reads_its_links_at_its_steps_only():
    """In real time the plant handles what arrived just before each step, as the onboard
    relay reads its link in its 5 ms hook, and never on arrival: no datagram wakes it, so a
    service sending a fleet's commands never pays for waking it. In-process, real UDP: every
    datagram is handled at the very instant (``now_ns``) of a step, and each of twenty
    TIMESYNC requests sent at scattered moments is answered."""
    import random
    import threading

    from sim_backend.plant import Plant, PlantConfig

    cfg = PlantConfig(port=0, vehicles=2)
    with Plant(cfg) as plant:
        handled, stepped = [], set()
        receive, vehicles = plant._receive, plant.vehicles  # noqa: SLF001
        plant._receive = lambda i, now_ns: (handled.append(now_ns), receive(i, now_ns))[1]
        for v in vehicles:
            step = v.realtime_step
            v.realtime_step = lambda now_ns, step=step: (stepped.add(now_ns), step(now_ns))[1]
        stop = threading.Event()
        th = threading.Thread(target=plant.serve_forever, args=(stop,), daemon=True)
        th.start()
        peers = [UdpLink(remote=a).open() for a in plant.addresses]
        codec = MavCodec(C.SERVICE_SYSTEM_ID, C.SERVICE_COMPONENT_ID)
        rng = random.Random(7)
        answers: set[int] = set()  # the requests' ts1, echoed
        try:
            for k in range(20):
                time.sleep(rng.uniform(0.0, 0.013))  # scattered over the 5 ms period
                peers[k % 2].send(codec.encode(mavlink.MAVLink_timesync_message(0, k + 1)))
            deadline = time.monotonic() + 10.0
            while len(answers) < 20 and time.monotonic() < deadline:
                for p in peers:
                    for data, _ in p.recv(0.02):
                        answers |= {m.ts1 for m in codec.decode(data)
                                    if m.get_type() == "TIMESYNC"}
        finally:
            stop.set()
            th.join(10)
            for p in peers:
                p.close()
    assert answers == set(range(1, 21))
    assert len(handled) >= 20 and stepped
    assert set(handled) <= stepped, sorted(set(handled) - stepped)[:5]  # only at steps
