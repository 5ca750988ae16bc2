"""The plant as a subprocess in lockstep, driven over real UDP by pymavlink peers."""

from __future__ import annotations

import os
import pathlib
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim_backend.driver import LockstepDriver
from sim_backend.testing import PlantProcess, parse_stats_line
from spider_hil.airframe import ROLLING_SPIDER as AF
from spider_hil.model import plant_step
from spider_link import codec as C
from spider_link.codec import MavCodec
from spider_link.netem import LinkImpairment, NetemParams
from spider_link.udp import UdpLink

pytestmark = pytest.mark.timeout(120)

HOVER = AF.hover_omega_sq / AF.omega_sq_max


def _commands(n: int) -> np.ndarray:
    """A wiggly, climbing command sequence (normalised ω², float32 like the wire)."""
    k = np.arange(n)[:, None]
    base = HOVER * (1.03 + 0.02 * np.sin(2 * np.pi * k / 80.0))
    diff = 0.004 * np.sin(2 * np.pi * k / 37.0 + np.arange(4)[None, :])
    return (base + diff).astype(np.float32)


def _offline(x0: np.ndarray, cmds: np.ndarray) -> np.ndarray:
    """The offline simulator: spider_hil.model.plant_step over the same commands."""
    xs = [x0]
    x = x0
    for c in cmds:
        x, _ = plant_step(x, c.astype(float) * AF.omega_sq_max, 0.005, AF)
        xs.append(x)
    return np.array(xs)


@pytest.fixture
def plant():
    # one plant per test: each test's clients are new sockets, and a vehicle stays its
    # previous client's for 2 s after it went quiet (one controller per vehicle)
    with PlantProcess(["--lockstep", "--vehicles", "2"]) as p:
        yield p


def test_hover_stays_put_and_trajectory_matches_offline(plant):
    with LockstepDriver(plant.addresses[0]) as d:
        d.handshake()
        assert d.reset(0.0, 0.0, -1.0, 0.3) == mavlink.MAV_RESULT_ACCEPTED
        assert d.t_usec == 0
        for _ in range(200):  # 1 s of open-loop hover
            d.step([HOVER] * 4)
        assert d.t_usec == 200 * 5000
        # float32 hover command: thrust off by < 1e-7 relative → < 1e-5 m in 1 s
        np.testing.assert_allclose(d.x[:3], [0.0, 0.0, -1.0], atol=1e-5)
        np.testing.assert_allclose(d.x[5], 0.3, atol=1e-6)
        np.testing.assert_allclose(d.x[6:], 0.0, atol=1e-4)

        cmds = _commands(400)
        assert d.reset(0.5, -0.2, 0.0, 0.0) == mavlink.MAV_RESULT_ACCEPTED
        got = [d.x.copy()]
        for c in cmds:
            d.step(c)
            got.append(d.x.copy())
        assert d.t_usec == 400 * 5000
        ref = _offline(np.array([0.5, -0.2, 0.0] + [0.0] * 9), cmds)
        assert ref[-1, 2] < -0.1  # it took off and climbed, so the test means something
        # wire is float32: 2e-6 absolute on values of order 1 (state tolerance)
        np.testing.assert_allclose(np.array(got), ref, atol=2e-6, rtol=1e-6)


def test_duplicate_and_lost_packets_neither_stall_nor_double_step():
    # plant drops/duplicates/reorders what it receives and sends; the driver's link too
    faults = "drop=8,dup=8,reorder=3,reorder_ms=3"
    with PlantProcess(["--lockstep", "--faults", faults, "--seed", "4",
                       "--resend-timeout-ms", "10"]) as p:
        imp = LinkImpairment(tx=NetemParams(drop_pct=5, dup_pct=10),
                             rx=NetemParams(drop_pct=5, dup_pct=10), seed=9)
        with LockstepDriver(p.addresses[0], impairment=imp, retry_s=0.01) as d:
            d.handshake()
            cmds = _commands(300)
            t_expected = 0
            for c in cmds:
                t = d.step(c)
                t_expected += 5000
                assert t == t_expected  # exactly one step per command, never two
            ref = _offline(np.zeros(12), cmds)
            np.testing.assert_allclose(d.x, ref[-1], atol=2e-6, rtol=1e-6)
            assert d.retries > 0  # losses really happened and were recovered
        stats = p.stop()
    assert stats["returncode"] == 0
    assert stats["steps"] == 300
    assert stats["dup"] > 0 and stats["resend"] > 0


def test_garbage_and_bad_commands_are_rejected_not_integrated(plant):
    addr = plant.addresses[1]
    with LockstepDriver(addr) as d:
        d.handshake()
        d.reset(0.0, 0.0, -1.0, 0.0)
        d.step([HOVER] * 4)
        x_before, t_before = d.x.copy(), d.t_usec
        rng = np.random.default_rng(0)
        peer = MavCodec(255, 190)
        good = peer.encode(C.hil_actuator_controls(t_before, [HOVER] * 4, True, True))
        junk = [b"", b"\xfd", bytes(rng.integers(0, 256, 300, dtype=np.uint8)),
                good[:-3], good[:5] + bytes([good[5] ^ 0xFF]) + good[6:],
                b"\xfd\xff\x00\x00" * 50, os.urandom(2000)]
        bad_cmds = [[float("nan")] + [HOVER] * 3, [1.5] + [HOVER] * 3, [-0.1] * 4,
                    [float("inf")] * 4]
        for data in junk:
            d.link.send(data)
        for u in bad_cmds:
            d.link.send(peer.encode(C.hil_actuator_controls(t_before, u, True, True)))
        # wrong lockstep flag
        d.link.send(peer.encode(C.hil_actuator_controls(t_before, [HOVER] * 4, True, False)))
        # it is alive, did not step on any of that, and still steps on a good command
        assert plant.alive()
        assert d.handshake() == t_before
        np.testing.assert_allclose(d.x, x_before, atol=0)
        assert d.step([HOVER] * 4) == t_before + 5000
    # every rejection is visible in the plant's stats line
    deadline = time.monotonic() + 15
    seen = {}
    while time.monotonic() < deadline:
        lines = [ln for ln in plant.lines if ln.startswith("plant v=")]
        seen = parse_stats_line(lines[-1]) if lines else {}
        if seen.get("rejected", 0) >= 5 and seen.get("dropped", 0) >= 3:
            break
        time.sleep(0.05)
    assert seen["rejected"] >= 5 and seen["dropped"] >= 3, seen


def test_reset_denies_bad_pose_and_multi_vehicle_independence(plant):
    a, b = plant.addresses
    with LockstepDriver(a) as da, LockstepDriver(b) as db:
        da.handshake()
        db.handshake()
        assert da.reset(0.0, 0.0, 1.0, 0.0) == mavlink.MAV_RESULT_DENIED  # below the floor
        assert da.reset(1.0, 2.0, 0.0, 0.5) == mavlink.MAV_RESULT_ACCEPTED
        assert db.reset(0.0, 0.0, -2.0, 0.0) == mavlink.MAV_RESULT_ACCEPTED
        assert da.t_usec == 0 and db.t_usec == 0
        np.testing.assert_allclose(da.x[[0, 1, 2, 5]], [1.0, 2.0, 0.0, 0.5], atol=1e-6)
        for _ in range(100):
            da.step([HOVER * 1.2] * 4)
        # vehicle b did not move in time or space while a flew
        assert db.handshake() == 0
        np.testing.assert_allclose(db.x[:3], [0.0, 0.0, -2.0], atol=1e-6)
        assert da.x[2] < -0.05
        # b falls when disarmed (motors off), a's time is untouched by b's steps
        for _ in range(40):
            db.step([HOVER] * 4, armed=False)
        assert db.x[8] > 1.5  # ~ g * 0.2 s = 1.96 m/s
        assert da.handshake() == 100 * 5000
        assert db.msgs[0].get_srcSystem() == 2 and da.msgs[0].get_srcSystem() == 1


def test_raw_pymavlink_peer_and_heartbeat(plant):
    """A bare pymavlink MAVLink object (no spider_link codec) can drive the plant."""
    mav = mavlink.MAVLink(None, 255, 190)
    with UdpLink(remote=plant.addresses[0]) as link:
        link.send(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3).pack(mav))
        odo = None
        deadline = time.monotonic() + 10
        while odo is None and time.monotonic() < deadline:
            for data, _ in link.recv(0.1):
                for m in mav.parse_buffer(data) or []:
                    if m.get_type() == "ODOMETRY":
                        odo = m
        assert odo is not None
        t = odo.time_usec
        mav.seq = 1
        link.send(mavlink.MAVLink_hil_actuator_controls_message(
            t, [HOVER] * 4 + [0.0] * 12, 128 | 1, 1).pack(mav))  # extra mode bits ignored
        new = None
        deadline = time.monotonic() + 10
        while new is None and time.monotonic() < deadline:
            for data, _ in link.recv(0.1):
                for m in mav.parse_buffer(data) or []:
                    if m.get_type() == "ODOMETRY" and m.time_usec > t:
                        new = m
        assert new is not None and new.time_usec == t + 5000
        # the plant's own 1 Hz heartbeat arrives
        hb = None
        deadline = time.monotonic() + 10
        while hb is None and time.monotonic() < deadline:
            for data, _ in link.recv(0.2):
                for m in mav.parse_buffer(data) or []:
                    if m.get_type() == "HEARTBEAT":
                        hb = m
        assert hb is not None and hb.type == mavlink.MAV_TYPE_QUADROTOR


def _voluntary_switches(pid: int) -> int:
    """Voluntary context switches of all of ``pid``'s threads (each sleep in select is one;
    a busy poll makes none)."""
    n = 0
    for status in pathlib.Path(f"/proc/{pid}/task").glob("*/status"):
        for line in status.read_text().splitlines():
            if line.startswith("voluntary_ctxt_switches:"):
                n += int(line.split()[1])
    return n


def test_busy_poll_only_while_the_peer_answers_fast():
    # A paced peer (one command every 10 ms, beyond the 2 ms spin window) must not make
    # the plant spin: it sleeps in select, one voluntary context switch per command. A peer
    # answering at once gets a spinning plant: it finds the next command by busy-polling,
    # without sleeping. Counted in context switches, not CPU shares, so a busy host cannot
    # fail it; the CPU shares (the performance figure) are `python -m bench plant
    # --only=spin`.
    with PlantProcess(["--lockstep", "--quiet", "--lockstep-spin-us=2000"]) as p, \
            LockstepDriver(p.addresses[0]) as d:
        d.handshake()
        pid = p.proc.pid
        v0 = _voluntary_switches(pid)
        for _ in range(100):
            d.step([HOVER] * 4)
            time.sleep(0.01)
        paced = (_voluntary_switches(pid) - v0) / 100
        # measured 1.00 per command (3 runs): each one found the plant asleep. A slower host
        # only lengthens the gaps; a plant that kept spinning would sleep ~0 times
        assert paced >= 0.9, f"plant slept for {paced:.0%} of a paced peer's commands"
        v0, t0, n = _voluntary_switches(pid), d.t_usec, 0
        w0 = time.monotonic()
        while time.monotonic() - w0 < 1.0:
            d.step([HOVER] * 4)
            n += 1
        fast = (_voluntary_switches(pid) - v0) / n
        assert d.t_usec == t0 + n * 5000  # it stepped throughout
        # measured 0.001-0.006 sleeps per step (3 runs, ~6,000 steps/s): the driver answers
        # in ~0.15 ms, well inside the 2 ms window. The bound (half the steps) is a timing
        # assumption: it fails only if the driver took > 2 ms for most of ~5,000 steps
        assert fast < 0.5, f"plant slept on {fast:.0%} of a fast peer's commands"
