"""``spider+udp://`` against the real software plant (sensors profile, lockstep) over UDP.

A small in-test UDP proxy sits between backend and plant where a test needs the path
itself to misbehave: it drops one message type (sensor dropout), goes silent (link loss)
or injects packets signed with the wrong key from the plant's address (a bad-signature
flood). Everything else is the real thing: plant subprocess, pymavlink encoding, signing.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from bridge.backends.base import BackendError, create_backend
from bridge.backends.spider_udp import RTT_BURST_S
from sim_backend.testing import HostileProxy, PlantProcess
from spider_hil.airframe import ROLLING_SPIDER as AF
from spider_hil.design import design_tracking
from spider_hil.presets import get_preset
from spider_link import codec as mc
from spider_link.keys import write_key

DES = design_tracking(0.0, get_preset("step-4").Q, get_preset("step-4").R,
                      position_ned_m=(0.0, 0.0, -1.0))
OPTICAL_FLOW_RAD_ID = 106


@pytest.fixture(scope="module")
def keyfile(tmp_path_factory):
    p = tmp_path_factory.mktemp("key") / "link.key"
    write_key(p)
    return p


@pytest.fixture
def plant(keyfile):
    """A plant per test: the plant has one owner at a time, so a backend of the previous
    test would own it for 2 s more (docs/protocol.md, "Control authority")."""
    with PlantProcess(["--lockstep", "--profile", "sensors", "--emit-truth", "--seed", "5",
                       "--sign", str(keyfile), "--quiet"]) as p:
        yield p


def _split_packets(data: bytes) -> list[bytes]:
    """Split a datagram into raw MAVLink 2 packets (signatures kept byte for byte)."""
    out, i = [], 0
    while i + 12 <= len(data) and data[i] == 0xFD:
        n = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        out.append(data[i:i + n])
        i += n
    return out


class Proxy(HostileProxy):
    """backend ⇄ proxy ⇄ plant, with switchable misbehaviour on the plant → backend side:
    drop one message type, go silent, or add frames signed with a wrong key."""

    def __init__(self, target):
        self.drop_msgid: int | None = None
        self.forge_per_datagram = 0
        self._forger = mc.MavCodec(1, 1, bytes(32 * [9]))
        super().__init__(target, transform=self._misbehave)

    def _misbehave(self, data: bytes) -> list[bytes]:
        if self.drop_msgid is not None:
            data = b"".join(p for p in _split_packets(data)
                            if int.from_bytes(p[7:10], "little") != self.drop_msgid)
        forged = mc.hil_actuator_controls(0, (1, 1, 1, 1), True, True)
        return [data] + [self._forger.encode(forged) for _ in range(self.forge_per_datagram)]


def _hover_controller():
    xa = np.zeros(4)

    def ctrl(x_hat, t, ref=(0.0, 0.0, -1.0, 0.0)):
        xa[:] += 0.005 * (np.asarray(ref) - x_hat[[0, 1, 2, 5]])
        return np.clip(DES.u_bar - DES.K1 @ (x_hat - DES.x_bar) + DES.K2 @ xa, 0,
                       AF.omega_sq_max)

    return ctrl


def _fly(b, est, seconds, ctrl, u, on_obs=None):
    """Closed loop on the estimate for ``seconds`` of plant time; returns errors vs truth."""
    errs = []
    t_end = None
    while True:
        obs = b.wait(2.0)
        assert obs is not None, "the plant stopped answering"
        t_end = obs.t_s + seconds if t_end is None else t_end
        x_hat = est.update(obs, u)
        truth = obs.sensors.truth
        if truth is not None:
            errs.append(x_hat - truth)
        if on_obs is not None:
            on_obs(obs)
        u[:] = ctrl(x_hat, obs.t_s)
        b.send(obs.t_s, u, True)
        if obs.t_s >= t_end:
            return np.array(errs)


def _fly_until(b, est, ctrl, u, cond, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "condition not reached"
        _fly(b, est, 0.1, ctrl, u)


def test_uri_validation(keyfile):
    with pytest.raises(BackendError, match="signing is required"):
        create_backend("spider+udp://127.0.0.1:14560")
    with pytest.raises(BackendError, match="exclude each other"):
        create_backend(f"spider+udp://127.0.0.1:1?sign={keyfile}&unsigned=1")
    with pytest.raises(BackendError, match="unknown parameter"):
        create_backend("spider+udp://127.0.0.1:1?unsigned=1&colour=red")
    with pytest.raises(BackendError, match="max_rtt_ms must be"):
        create_backend("spider+udp://127.0.0.1:1?unsigned=1&max_rtt_ms=-3")
    with pytest.raises(BackendError, match="loopback only"):
        create_backend("spider+udp://192.168.1.1:14560?unsigned=1&mocap=truth")
    with pytest.raises(BackendError, match="watchdog_ms must be"):
        create_backend("spider+udp://127.0.0.1:1?unsigned=1&watchdog_ms=0")
    b = create_backend(f"spider+udp://127.0.0.1:1?sign={keyfile}&lockstep=1")
    assert b.lockstep and b.key_path == str(keyfile)  # constructed, nothing opened
    assert b.watchdog_s == 0.1   # the plant's default (the relay cuts at 50 ms and reports it)
    b = create_backend("spider+udp://127.0.0.1:1?unsigned=1&watchdog_ms=250")
    assert b.watchdog_s == 0.25                        # a relay started --cmd-timeout-ms 250
    with pytest.raises(BackendError, match="not open"):
        b.poll()


def test_wrong_key_does_not_open(plant, tmp_path):
    other = tmp_path / "other.key"
    write_key(other)
    h, p = plant.addresses[0]
    b = create_backend(f"spider+udp://{h}:{p}?sign={other}&lockstep=1")
    with pytest.raises(BackendError, match="no vehicle answering.*same signing key"):
        b.open(timeout_s=1.0)


def test_takeoff_hover_on_estimate_with_link_measured(plant, keyfile):
    h, p = plant.addresses[0]
    with create_backend(f"spider+udp://{h}:{p}?sign={keyfile}&lockstep=1&truth=1") as b:
        b.open(10.0)
        b.reset(np.zeros(12))
        est = b.make_estimator()
        est.reset(np.zeros(12))
        u = np.zeros(4)
        errs = _fly(b, est, 4.0, _hover_controller(), u)
        truth = b.truth
        assert -1.6 < truth[2] < -0.7    # took off toward 1 m (step-4 overshoots ~40 %)
        late = errs[len(errs) // 2:]
        rms = np.sqrt(np.mean(late**2, axis=0))
        assert np.all(rms[0:3] < 0.05), rms                     # position (m)
        assert np.all(rms[3:6] < 0.02), rms                     # attitude (rad)
        assert np.all(rms[6:9] < 0.06), rms                     # velocity (m/s)
        s = b.link_stats()
        assert s["loss_pct"] == 0.0 and s["rtt_samples"] > 10 and s["rtt_p95_ms"] < 500
        assert s["bad_sig_per_s"] == 0 and b.health().connected
        ok, why = b.arm_allowed()
        assert ok, why
        h_ = b.health()
        assert h_.rx_packets > 500 and h_.bad_signatures == 0


@pytest.mark.safety  # docs/lab-guide.md §7, "Where each row is proved"
def test_failsafes_flood_dropout_and_link_loss(plant, keyfile):
    proxy = Proxy(plant.addresses[0])
    try:
        h, p = proxy.addr
        uri = f"spider+udp://{h}:{p}?sign={keyfile}&lockstep=1&truth=1&retransmit_ms=5"
        with create_backend(uri) as b:
            b.open(10.0)
            b.reset(np.zeros(12))
            est = b.make_estimator()
            est.reset(np.zeros(12))
            u = np.zeros(4)
            ctrl = _hover_controller()
            _fly(b, est, 3.0, ctrl, u)                   # take off, settle at 1 m
            assert b.arm_allowed()[0] and not b.distrust_reason

            # 1. a bad-signature flood: forged packets never act and never distrust the
            # link (only the loss of authentic data may start a failsafe); arming is refused
            proxy.forge_per_datagram = 1
            seen = []
            _fly(b, est, 0.5, ctrl, u, on_obs=lambda o: seen.append((o.recv_ns,
                                                                     o.link_trusted)))
            assert len(seen) > 50 and len(set(seen)) == len(seen)  # arrival time moves on
            assert all(trusted for _, trusted in seen)            # and the link is trusted
            assert b.distrust_reason == ""
            ok, why = b.arm_allowed()
            assert not ok and "bad-signature" in why
            assert b.health().bad_signatures > 50
            assert any("bad signature" in n for n in b.pop_notices())
            proxy.forge_per_datagram = 0
            # the flood is over: arming allowed again within its 1 s window (wall time)
            _fly_until(b, est, ctrl, u, lambda: b.arm_allowed()[0], timeout_s=5.0)

            # 2. sensor dropout: the flow disappears in flight
            proxy.drop_msgid = OPTICAL_FLOW_RAD_ID
            _fly_until(b, est, ctrl, u, lambda: "estimator unhealthy" in b.distrust_reason)
            assert "no velocity source" in b.distrust_reason
            seen.clear()
            _fly(b, est, 0.2, ctrl, u, on_obs=lambda o: seen.append((o.recv_ns,
                                                                     o.link_trusted)))
            # still handed out (the landing flies on them), each at its arrival, distrusted
            assert len(seen) > 20 and len({r for r, _ in seen}) == len(seen)
            assert not any(trusted for _, trusted in seen)
            assert est.health()["sensors"]["flow"]["status"] == "silent"

            # 3. link loss: nothing arrives, the backend hands out nothing
            proxy.drop_msgid = None
            _fly_until(b, est, ctrl, u, lambda: not b.distrust_reason)
            proxy.silent = True
            deadline = time.monotonic() + 5.0
            while b.wait(0.1) is not None and time.monotonic() < deadline:
                pass  # what was already in flight
            assert b.wait(0.3) is None
            ok, why = b.arm_allowed()
            assert not ok and "no sensor data" in why
    finally:
        proxy.close()


@pytest.mark.safety  # docs/lab-guide.md §7, "Where each row is proved"
def test_service_failsafes_on_spider_link(plant, keyfile):
    """Through the whole service: a forged flood changes nothing; flow dropout and link
    loss each → FAILSAFE."""
    from bridge.flight.config import load_config
    from bridge.flight.service import FlightService

    proxy = Proxy(plant.addresses[0])
    h, p = proxy.addr
    uri = f"spider+udp://{h}:{p}?sign={keyfile}&lockstep=1&require_rtt=0&retransmit_ms=5"
    over = {"backend": uri, "vehicle": "fs1", "safety.failsafe_disarm_s": 0.5,
            "safety.takeoff_speed_mps": 1.0, "safety.link_timeout_s": 0.4}
    svc = FlightService(load_config(None, over, env={}))

    b = svc.backend

    def wait_mode(*modes, timeout_s=60.0):
        deadline = time.monotonic() + timeout_s
        while svc.status()["mode"] not in modes:
            if time.monotonic() > deadline:
                for e in svc.events:
                    print(e["t"], e["to"], e["reason"])
                raise AssertionError(f"mode {svc.status()['mode']}, want {modes}; "
                                     f"distrust: {b.distrust_reason!r}")
            time.sleep(0.01)

    def wait_ground_and_link(timeout_s=20.0):
        deadline = time.monotonic() + timeout_s
        while True:
            st = svc.status()
            if st["link"]["fresh"] and st["position_ned_m"][2] > -0.02:
                return
            assert time.monotonic() < deadline, (st["link"], st["position_ned_m"],
                                                 [e["reason"] for e in list(svc.events)[-6:]])
            time.sleep(0.01)

    def fly_up():
        # The backend refuses to arm until it has measured the link (≥ 10 samples in the
        # last second): wait until it is ready and the estimate is on the ground, then arm.
        deadline = time.monotonic() + 20.0
        while not (b.arm_allowed()[0] and svc.status()["position_ned_m"][2] > -0.02):
            assert time.monotonic() < deadline, (b.arm_allowed(), svc.status())
            time.sleep(0.05)
        r = svc.submit("arm")
        while not r["ok"] and "not level" in r["error"] and time.monotonic() < deadline:
            r = svc.submit("arm")  # still rocking from the touchdown: a moment more
        assert r["ok"], (r, svc.status()["mode"], svc.status()["link"])
        assert svc.submit("takeoff", {"altitude_m": 0.8})["ok"]
        wait_mode("HOLD")

    def failsafe_after(n_events):
        wait_mode("FAILSAFE", "LANDING", "DISARMED")
        new = list(svc.events)[n_events:]
        assert any(e["to"] == "FAILSAFE" for e in new), new
        wait_mode("DISARMED")

    try:
        with svc:
            svc.start(timeout_s=20)
            b = svc.backend
            assert svc.reset_vehicle()["ok"]
            fly_up()
            n = len(svc.events)
            p0 = np.array(svc.status()["position_ned_m"])
            proxy.forge_per_datagram = 1                       # 1. bad-signature flood
            deadline = time.monotonic() + 3.0                  # 3 s of forged frames
            while time.monotonic() < deadline:
                assert svc.status()["mode"] == "HOLD", list(svc.events)[n:]
                time.sleep(0.05)
            st = svc.status()
            proxy.forge_per_datagram = 0
            # still hovering where it was (10 cm: the sensor-level hover's own drift over
            # 3 s is ~4 cm; the failsafe landing of before moved it 0.8 m), counted, reported
            assert np.max(np.abs(np.array(st["position_ned_m"]) - p0)) < 0.1, (p0, st)
            assert st["link"]["bad_signatures"] > 100 and st["link"]["fresh"]
            new = list(svc.events)[n:]
            assert any("bad signature" in e["reason"] for e in new), new
            assert not any(e["to"] != "HOLD" for e in new), new
            assert svc.submit("land")["ok"]
            wait_mode("DISARMED")
            wait_ground_and_link()
            fly_up()
            n = len(svc.events)
            proxy.drop_msgid = OPTICAL_FLOW_RAD_ID             # 2. sensor dropout (flow)
            failsafe_after(n)
            assert "flow silent" in b.distrust_reason
            proxy.drop_msgid = None
            wait_ground_and_link()
            fly_up()
            n = len(svc.events)
            proxy.silent = True                                # 3. link loss
            failsafe_after(n)
    finally:
        proxy.close()


def test_external_mocap_reaches_the_estimator(plant, keyfile):
    """``feed_mocap`` (e.g. from a Zenoh subscriber) goes into the next observation."""
    h, p = plant.addresses[0]
    with create_backend(f"spider+udp://{h}:{p}?sign={keyfile}&lockstep=1") as b:
        b.open(10.0)
        b.reset(np.zeros(12))
        obs = b.wait(2.0)
        b.send(obs.t_s, np.zeros(4), False)
        b.feed_mocap(obs.t_s, (0.5, -0.25, 0.0), (1.0, 0.0, 0.0, 0.0))
        obs2 = b.wait(2.0)
        assert obs2.sensors.mocap.pos_ned_m == (0.5, -0.25, 0.0)
        b.send(obs2.t_s, np.zeros(4), False)
        assert b.wait(2.0).sensors.mocap is None  # used once


# ------------------------------------------------- the RTT arming gate (real time, TIMESYNC)
TIMESYNC_ID = 111


class SlowTimesync(HostileProxy):
    """Holds back the plant's next ``n`` TIMESYNC answers to requests sent after
    ``after_ns`` (the backend's monotonic clock: same process) by ``delay_s``: authentic,
    signed, late — what a host busy for a moment at the loop's start looks like."""

    def __init__(self, target, n: int, delay_s: float):
        self.n, self.delay_s, self.after_ns, self.held = n, delay_s, None, 0
        super().__init__(target, transform=self._hold)

    def _hold(self, data: bytes) -> list[bytes]:
        if self.after_ns is None or self.held >= self.n:
            return [data]
        keep = []
        for pkt in _split_packets(data):
            # MAVLink 2 drops a payload's trailing zero bytes: pad before reading ts1
            payload = pkt[10:10 + pkt[1]].ljust(16, b"\0")
            ts1 = int.from_bytes(payload[8:16], "little", signed=True)
            if (int.from_bytes(pkt[7:10], "little") == TIMESYNC_ID
                    and ts1 > self.after_ns and self.held < self.n):
                self.held += 1
                threading.Timer(self.delay_s, self.inject, [[pkt]]).start()
            else:
                keep.append(pkt)
        return [b"".join(keep)]


@pytest.mark.realtime
@pytest.mark.parametrize(("slow", "delay_s"), [(1, 0.2), (2, 0.2), (10**9, 0.15)],
                         ids=["one-late", "two-late", "every-late"])
def test_rtt_gate_judges_a_p95_of_twenty_answers_and_more(slow, delay_s):
    """``spider+udp`` in real time: after ``loop_started`` TIMESYNC goes at 100 Hz until the
    window holds 50 answers; arming waits for 20 ("RTT being measured (k of 20 answers)"),
    then judges the nearest-rank p95 of what the window holds.

    - one answer 200 ms late among twenty does not set the p95 (the largest; the p95 is the
      19th smallest): arm is allowed;
    - two late answers set the p95 of twenty (refused, "RTT p95"), not of forty: the burst
      goes on and arm is allowed before the window is full (a host busy for a moment at
      the loop's start, the cause of the "arm within 1 s" failures);
    - every answer 150 ms late is a slow link: refused, and still refused with the window
      full.

    The arming limit is 100 ms here (``max_rtt_ms``, 30 by default): a loaded test machine
    delays an answer now and then by tens of milliseconds, and a third slow answer among
    fifty would set the p95 of the two-late case on its own.

    Unsigned on purpose: a signed answer held back arrives behind newer ones and signing
    drops it as a replay (which is right, and tested elsewhere); the gate is the same."""
    with PlantProcess(["--profile", "sensors", "--quiet"]) as plant:
        proxy = SlowTimesync(plant.addresses[0], n=slow, delay_s=delay_s)
        try:
            h, p = proxy.addr
            with create_backend(f"spider+udp://{h}:{p}?unsigned=1&max_rtt_ms=100") as b:
                b.open(10.0)
                b.loop_started()
                # the backend ignores answers to requests of the loop's first 100 ms
                proxy.after_ns = time.monotonic_ns() + 120_000_000
                # each pass: (answers in the window, how many of them over the limit, the
                # gate's verdict); "over the limit" is read from the window itself (white
                # box): the held answers arrive 10 ms apart, so the window may hold one of
                # two for a pass, and a busy host may add a slow answer of its own
                passes: list[tuple[int, int, bool, str]] = []
                t0 = t_allowed = None  # plant time (s): first sample, judged allowed
                while True:
                    obs = b.wait(2.0)
                    assert obs is not None, "the plant stopped answering"
                    t0 = obs.t_s if t0 is None else t0
                    b.send(obs.t_s, np.zeros(4), False)
                    ok, why = b.arm_allowed()
                    s = b.link_stats()
                    n_over = sum(r > 100.0 for r in b._rtts_ms)
                    passes.append((s["rtt_samples"], n_over, ok, why))
                    if s["rtt_samples"] >= 50:  # the window is full: judge
                        break
                    if slow < 10 and ok and n_over == slow and s["rtt_max_ms"] >= 200:
                        t_allowed = obs.t_s
                        break  # allowed with every late answer in the window: judge
                refusals = {w.split(" (")[0].split(" p95")[0] for _, _, k, w in passes if not k}
                assert "RTT being measured" in refusals, refusals
                # while both late answers sit among 20 to 39, they are the p95 (nearest rank)
                set_by_two = [(n, k, w) for n, m, k, w in passes if m == 2 and 20 <= n < 40]
                if slow == 1:
                    assert ok and s["rtt_max_ms"] >= 200, (why, s)
                    assert "RTT" not in refusals, refusals  # never refused for the p95
                elif slow == 2:
                    assert ok and s["rtt_max_ms"] >= 200, (why, s)
                    assert set_by_two, passes  # the window held both among fewer than 40
                    assert all(not k and w.startswith("RTT p95") for _, k, w in set_by_two), \
                        set_by_two  # refused while twenty (to 39) held them
                    assert s["rtt_samples"] < 50, s  # outvoted within the burst
                    # ... in plant time, within the burst's 2 s (+0.5 s margin: the first
                    # answers come 0.1 s after the start); the old 20-answer burst, then
                    # 2 Hz, took 10 s to outvote them
                    assert t_allowed - t0 < RTT_BURST_S + 0.5, (t0, t_allowed, s)
                else:
                    assert not ok and why.startswith("RTT p95"), (why, s)
                    assert s["rtt_p95_ms"] >= 150, s
        finally:
            proxy.close()
