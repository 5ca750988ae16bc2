"""The onboard relay (firmware/, C99): its C unit tests, and the host build on real UDP.

The Makefile generates the MAVLink C headers with pymavlink's mavgen into a temporary
build directory, builds with gcc and runs the C unit tests; the host build then talks to
pymavlink through spider_link's codec (signing both ways) on loopback.
"""

from __future__ import annotations

import json
import pathlib
import shutil
import subprocess
import sys
import time

import pytest

from spider_link import codec as mc
from spider_link.udp import UdpLink

ROOT = pathlib.Path(__file__).resolve().parents[1]
KEY = bytes(range(1, 33))
mav = mc.mavlink

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None and shutil.which("cc") is None,
                                reason="needs a C compiler")


@pytest.fixture(scope="module")
def build(tmp_path_factory):
    out = tmp_path_factory.getbasetemp() / "firmware-build"  # shared with test_lab
    out.mkdir(exist_ok=True)
    res = subprocess.run(["make", "-s", "-C", str(ROOT / "firmware"), f"BUILD={out}",
                          f"PYTHON={sys.executable}", "test", "host"],
                         capture_output=True, text=True, timeout=240)
    return out, res


def test_relay_unit_tests_pass(build):
    out, res = build
    assert res.returncode == 0, res.stdout + res.stderr
    assert "relay unit tests:" in res.stdout and ", 0 failed" in res.stdout
    # nothing generated lands in the source tree
    assert not (ROOT / "firmware" / "build").exists()


class RelayHost:
    """``relay_host`` subprocess on a loopback port, and a service-side codec + socket."""

    def __init__(self, build_dir, *args, key=KEY):
        self.link = UdpLink(("127.0.0.1", 0)).open()
        port = self._free_port()
        cmd = [str(build_dir / "relay_host"), "--listen", f"127.0.0.1:{port}", *args]
        cmd += ["--key", key.hex()] if key is not None else ["--unsigned"]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True)
        self.link.remote = ("127.0.0.1", port)
        self.codec = mc.MavCodec(mc.SERVICE_SYSTEM_ID, mc.SERVICE_COMPONENT_ID, KEY)
        self.msgs: list = []

    @staticmethod
    def _free_port() -> int:
        with UdpLink(("127.0.0.1", 0)) as probe:
            return probe.local_addr[1]

    def send(self, msg, codec=None) -> None:
        self.link.send((codec or self.codec).encode(msg))

    def pump(self, timeout_s=0.01) -> list:
        got = []
        for data, _ in self.link.recv(timeout_s):
            got.extend(self.codec.decode(data))
        self.msgs.extend(got)
        return got

    def wait_for(self, pred, timeout_s=10.0, feed=None):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if feed is not None:
                feed()
            for m in self.pump(0.005):
                if pred(m):
                    return m
        raise AssertionError("timed out waiting for the relay")

    def stop(self) -> dict:
        self.proc.terminate()
        out, err = self.proc.communicate(timeout=10)
        self.link.close()
        return json.loads(out.strip().splitlines()[-1])


def _servo(m):
    return m.get_type() == "SERVO_OUTPUT_RAW"


def test_host_relay_signed_link_arm_timeout_and_forgery(build):
    out, res = build
    assert res.returncode == 0, res.stderr
    r = RelayHost(out)
    try:
        hb = mc.heartbeat(mav.MAV_TYPE_GCS, autopilot=mav.MAV_AUTOPILOT_INVALID)
        # the relay answers only after an authentic packet; its signatures verify here
        imu = r.wait_for(lambda m: m.get_type() == "HIGHRES_IMU", feed=lambda: r.send(hb))
        assert imu.get_signed()
        assert imu.zacc == pytest.approx(-9.81, abs=1e-5)
        t_cmd = [0]

        def command(armed=True, controls=(0.5, 0.5, 0.5, 0.5)):
            t_cmd[0] += 5000
            r.send(mc.hil_actuator_controls(t_cmd[0], controls, armed, False))

        # armed commands at ~200 Hz → motors at 250 (= 0.5 · ω_max² / 13840.8)
        s = r.wait_for(lambda m: _servo(m) and m.servo1_raw == 250, feed=command)
        assert s.port & 3 == 1  # ARMED
        # a flood of forged commands (wrong key, far-future timestamps) does nothing
        forger = mc.MavCodec(mc.SERVICE_SYSTEM_ID, mc.SERVICE_COMPONENT_ID, bytes(32 * [7]))
        for _ in range(200):
            r.send(mc.hil_actuator_controls(10**12, (1, 1, 1, 1), True, False), codec=forger)
        # the link goes silent → cut within 50 ms of relay time (generous wall deadline)
        s = r.wait_for(lambda m: _servo(m) and m.port & 3 == 2, timeout_s=5.0)
        assert s.servo1_raw == 0 and (s.port >> 2) & 0x01  # RELAY_CUT_LINK_TIMEOUT
        # still latched while armed commands come back, until a disarmed one
        for _ in range(5):
            command()
            r.pump(0.005)
        command(armed=False)
        s = r.wait_for(lambda m: _servo(m) and m.port & 3 == 0,
                       feed=lambda: command(armed=False))
        # TIMESYNC: the relay answers with its clock, echoing ours
        r.send(mav.MAVLink_timesync_message(0, 123456789))
        ts = r.wait_for(lambda m: m.get_type() == "TIMESYNC")
        assert ts.ts1 == 123456789 and ts.tc1 > 0
    finally:
        stats = r.stop()
    assert stats["bad_signature"] >= 200
    assert stats["cmd_accepted"] >= 3
    assert stats["timesync_replies"] == 1


def test_host_relay_refuses_unsigned_and_tilted(build):
    out, _ = build
    r = RelayHost(out, "--tilt-deg", "20")
    try:
        hb = mc.heartbeat(mav.MAV_TYPE_GCS, autopilot=mav.MAV_AUTOPILOT_INVALID)
        r.wait_for(lambda m: m.get_type() == "HIGHRES_IMU", feed=lambda: r.send(hb))
        plain = mc.MavCodec(mc.SERVICE_SYSTEM_ID, mc.SERVICE_COMPONENT_ID)
        for _ in range(20):
            r.send(mc.hil_actuator_controls(5000, (0.5,) * 4, True, False), codec=plain)
        t = [0]

        def command():
            t[0] += 5000
            r.send(mc.hil_actuator_controls(t[0], (0.5,) * 4, True, False))

        # 20° tilt at arming: refused and latched (RELAY_CUT_NOT_LEVEL), motors never on
        s = r.wait_for(lambda m: _servo(m) and m.port & 3 == 2, feed=command)
        assert (s.port >> 2) & 0x02 and s.servo1_raw == 0
        assert all(m.servo1_raw == 0 for m in r.msgs if _servo(m))
    finally:
        stats = r.stop()
    assert stats["unsigned_dropped"] >= 20


def test_whole_path_backend_relay_plant(build, tmp_path):
    """spider+udp backend ⇄ (signed UDP) ⇄ C relay ⇄ stub HAL fed by the plant (sensors
    profile, real time): the whole physical path except the radio."""
    import numpy as np

    from bridge.backends.base import create_backend
    from sim_backend.testing import PlantProcess
    from spider_hil.airframe import ROLLING_SPIDER as AF
    from spider_link.keys import write_key

    out, _ = build
    keyfile = tmp_path / "drone.key"
    key = write_key(keyfile)
    with PlantProcess(["--profile", "sensors", "--quiet"]) as plant:
        h, p = plant.addresses[0]
        relay = RelayHost(out, "--plant", f"{h}:{p}", key=key)
        relay.link.close()  # the backend is the service here
        port = relay.link.remote[1]
        try:
            with create_backend(f"spider+udp://127.0.0.1:{port}?sign={keyfile}") as b:
                b.open(10.0)
                alt0 = None
                t_end = time.monotonic() + 1.0
                while time.monotonic() < t_end:  # 1.3 × hover thrust for ~1 s
                    o = b.wait(0.1)
                    if o is None:
                        continue
                    alt = o.sensors["imu"]["pressure_alt_m"]
                    alt0 = alt if alt0 is None else alt0
                    b.send(o.t_s, np.full(4, 1.3 * AF.hover_omega_sq), True)
                assert alt - alt0 > 0.3          # it climbed (pressure altitude, m)
                assert b.relay_mode == "ARMED"
                assert b.relay_motors == (332,) * 4  # 1.3 · ū / 13840.8, rounded
                assert b.link_stats()["rtt_samples"] > 0
                deadline = time.monotonic() + 5.0    # silence → the relay cuts by itself
                while b.relay_mode != "CUT":
                    assert time.monotonic() < deadline, b.relay_mode
                    b.wait(0.05)
                assert b.relay_cut == ["link timeout"] and b.relay_motors == (0,) * 4
                ok, why = b.arm_allowed()
                assert not ok and "relay cut" in why
        finally:
            relay.proc.terminate()
            relay.proc.communicate(timeout=10)
