"""FlightService in-process against the real software plant (subprocess, real UDP).

Lockstep runs are deterministic and faster than real time; one short real-time run checks
behaviour only (no timing claims: those live in bench/bench_loop.py).
"""

from __future__ import annotations

import math
import os
import signal
import time

import numpy as np
import pytest

from bridge.backends import BackendError, create_backend
from bridge.flight.config import load_config
from bridge.flight.recorder import read_events, read_flight
from bridge.flight.service import FlightService
from sim_backend.testing import PlantProcess
from spider_hil.gaintable import GainTableError
from spider_hil.metrics import tracking_metrics


def wait_for(pred, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(0.005)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def mode_is(svc, mode):
    return lambda: svc.status()["mode"] == mode


#: lockstep runs put the plant and the loop thread on one CPU (the recommended placement,
#: see spider_link.scheduling); real-time runs stay unpinned
PIN_CPU = min(os.sched_getaffinity(0))


def make_service(addr, lockstep=True, recorder=None, **safety) -> FlightService:
    q = "?lockstep=1" if lockstep else ""
    over = {"backend": f"sim+udp://{addr[0]}:{addr[1]}{q}", "vehicle": "t1",
            "recorder.directory": str(recorder) if recorder else None,
            "loop.cpu": PIN_CPU if lockstep else None}
    # a generous link timeout: a loaded test machine can starve the plant for a while; the
    # link-loss test sets its own
    safety.setdefault("link_timeout_s", 2.0)
    over.update({f"safety.{k}": v for k, v in safety.items()})
    return FlightService(load_config(None, over, env={}))


@pytest.fixture
def lockstep_plant():
    with PlantProcess(["--lockstep", "--quiet", f"--cpu={PIN_CPU}"]) as p:
        yield p


class _Rows:
    """Flight-file rows as a tracking_metrics result."""

    def __init__(self, rows):
        self.t = rows["t_s"].astype(float)
        self.x = rows["x_est"].astype(float)
        self.u = rows["u"].astype(float)
        self.ref = rows["ref"].astype(float)


def test_lockstep_figure8_flight_with_bad_commands_rejected(lockstep_plant, tmp_path):
    svc = make_service(lockstep_plant.addresses[0], recorder=tmp_path)
    with svc:
        svc.start(timeout_s=20)
        st = svc.status()
        assert st["mode"] == "DISARMED" and st["gains"]["sha256"] and st["link"]["fresh"]
        assert st["loop"]["cpu"] == str(PIN_CPU)
        assert svc.submit("arm")["ok"]
        assert svc.submit("takeoff", b'{"altitude_m": 2}')["ok"]
        wait_for(mode_is(svc, "HOLD"), 60, "HOLD after takeoff")
        assert svc.status()["position_ned_m"][2] == pytest.approx(-2.0, abs=0.05)
        res = svc.submit("trajectory", {"kind": "figure8", "ax_m": 2, "ay_m": 2,
                                        "period_s": 10, "z_m": -2})
        assert res["ok"] and res["mode"] == "TRACKING", res
        # bad commands mid-flight: each refused with a reason, the flight goes on
        bad = [
            ("goto", b"{bad json", None),
            ("goto", b'{"x_m": "1", "y_m": 0, "z_m": -1}', "x_m"),
            ("takeoff", b'{"altitude_m": NaN}', "altitude_m"),
            ("goto", {"x_m": 0.0, "y_m": 0.0, "z_m": -9.0}, "z_m"),  # outside the geofence
            ("trajectory", {"kind": "figure8", "ax_m": 8}, "ax_m"),  # leaves the geofence
            ("arm", None, None),  # wrong state
            ("disarm", None, None),  # in flight
            ("takeoff", None, None),  # wrong state
            ("gains", {"path": "gains/exact.npz"}, None),  # only while DISARMED
            ("frobnicate", None, "verb"),
            ("goto", b"x" * 10000, None),  # oversized
        ]
        for verb, payload, field in bad:
            r = svc.submit(verb, payload)
            assert r["ok"] is False and r["error"], (verb, r)
            if field is not None:
                assert r["field"] == field, (verb, r)
            assert svc.status()["mode"] == "TRACKING", (verb, r)
        assert svc.put_setpoint(b'{"x_m": 1}')["ok"] is False
        wait_for(mode_is(svc, "HOLD"), 120, "HOLD after the figure-8")
        assert any(e["reason"].startswith("trajectory complete") for e in svc.events)
        assert svc.submit("land")["ok"]
        wait_for(mode_is(svc, "DISARMED"), 60, "DISARMED after landing")
        assert svc.status()["position_ned_m"][2] == pytest.approx(0.0, abs=0.02)
        stats = svc.loop_stats()
        assert stats["ticks"] > 60.0 / 0.005 and stats["lockstep"] is True
        assert stats["stale_observations"] <= stats["ticks"] // 100
        flight_path = svc.status()["recorder"]["file"]
        rejected = [e for e in svc.events if e.get("rejected")]
        assert {e["rejected"] for e in rejected} >= {"arm", "disarm", "takeoff", "gains"}
    fl = read_flight(flight_path)
    evs = read_events(flight_path)
    assert [e["to"] for e in evs if not e.get("rejected")] == [
        "ARMED", "TAKEOFF", "HOLD", "TRACKING", "HOLD", "LANDING", "DISARMED"]
    assert any(e.get("rejected") == "arm" for e in evs)
    modes = np.array(fl.modes)
    assert modes[0] == "ARMED" and modes[-1] == "DISARMED"
    tracking = fl.rows[modes == "TRACKING"]
    # one figure-8 loop (2π·10 s) plus the joining segment (and easing, when the supervisor
    # eases in/out): every tick recorded, as long as the reply said
    assert res["duration_s"] >= 2 * math.pi * 10
    assert len(tracking) * 0.005 == pytest.approx(res["duration_s"], abs=0.1)
    fresh = (fl.rows["flags"] & 1) == 1
    assert np.all(np.diff(fl.rows["t_s"]) >= 0)
    assert np.all(np.diff(fl.rows["t_s"][fresh]) > 0)  # one row per plant step
    assert np.count_nonzero(~fresh) <= fl.rows.size // 100
    m = tracking_metrics(_Rows(tracking), skip_s=5.0)
    # tolerance: the feedforward form tracks the thesis figure-8 to ~1-2 cm on the same
    # plant offline; 5 cm RMS / 15 cm max leaves room for float32 on the wire
    assert m["rms_xy_m"] < 0.05, m
    assert m["max_xy_m"] < 0.15, m
    assert m["rms_z_m"] < 0.05, m


@pytest.mark.safety  # docs/lab-guide.md §7, "Where each row is proved"
def test_kill_mid_air_cuts_motors_at_once(lockstep_plant):
    svc = make_service(lockstep_plant.addresses[0])
    with svc:
        svc.start(timeout_s=20)
        svc.submit("arm")
        svc.submit("takeoff", {"altitude_m": 1.0})
        wait_for(lambda: svc.status()["position_ned_m"][2] < -0.5, 60, "climb")
        res = svc.submit("kill")
        assert res["ok"] and res["mode"] == "KILLED"
        st = svc.status()
        assert st["mode"] == "KILLED" and st["armed"] is False
        wait_for(lambda: any(t["mode"] == "KILLED" for t in list(svc.telemetry)), 10,
                 "KILLED telemetry")
        killed = [t for t in list(svc.telemetry) if t["mode"] == "KILLED"]
        assert all(u == 0.0 for t in killed for u in t["u"])
        # it falls to the floor (plant ground contact)
        wait_for(lambda: svc.status()["position_ned_m"][2] > -0.01, 20, "fall to the ground")
        ev = [e for e in svc.events if e["to"] == "KILLED"]
        assert ev and ev[0]["reason"] == "kill command"
        assert svc.submit("disarm")["ok"] and svc.status()["mode"] == "DISARMED"
        # restart the plant's run at a new pose (COMMAND_LONG reset), then fly again
        assert svc.reset_vehicle((1.0, -1.0, 0.0, 0.5))["ok"]
        wait_for(lambda: svc.status()["position_ned_m"][:2] == [1.0, -1.0], 10, "reset pose")
        assert svc.status()["yaw_rad"] == pytest.approx(0.5, abs=1e-6)  # float32 wire
        assert svc.submit("arm")["ok"]
        assert not svc.reset_vehicle()["ok"]  # not while armed
        assert svc.submit("takeoff", {"altitude_m": 0.5})["ok"]
        wait_for(mode_is(svc, "HOLD"), 60, "HOLD after the reset")


@pytest.mark.safety  # docs/lab-guide.md §7, "Where each row is proved"
def test_plant_killed_mid_flight_failsafe_within_link_timeout():
    with PlantProcess(["--lockstep", "--quiet"]) as plant:
        # a 1.5 m ceiling keeps the backstop short: (1.5 + 0.15) / 0.4 + 0.3 + 1 = 5.4 s
        svc = make_service(plant.addresses[0], link_timeout_s=0.5, failsafe_disarm_s=1.0,
                           geofence_min_ned_m=(-5.0, -5.0, -1.5))
        with svc:
            svc.start(timeout_s=20)
            svc.submit("arm")
            svc.submit("takeoff", {"altitude_m": 1.0})
            wait_for(mode_is(svc, "HOLD"), 60, "HOLD")
            plant.proc.send_signal(signal.SIGKILL)
            plant.proc.wait(10)
            t_kill = time.monotonic()
            wait_for(mode_is(svc, "FAILSAFE"), 10, "FAILSAFE")
            # a safety deadline, on the wall clock because no other clock moves: the plant
            # is dead, so lockstep vehicle time stops and the link rule runs on the wall.
            # The rule fires at link_timeout_s (0.5 s) after the last observation; 2 s
            # more is the loaded-machine margin for scheduling
            assert time.monotonic() - t_kill < 2.5
            ev = [e for e in svc.events if e["to"] == "FAILSAFE"][0]
            assert "no observation" in ev["reason"] and ev["from"] == "HOLD"
            assert svc.status()["link"]["fresh"] is False
            # no estimate at all (the plant is gone): the backstop timer, a landing from
            # the ceiling + 1 s, not failsafe_disarm_s
            backstop = svc.config.safety.failsafe_backstop_s
            wait_for(mode_is(svc, "DISARMED"), backstop + 5, "DISARMED by the backstop")
            # wall clock again (no vehicle time): the backstop did not fire early (a lower
            # bound, which a slow host cannot fail); 0.5 s for the FAILSAFE detection time
            assert time.monotonic() - t_kill > backstop - 0.5
            assert "no estimate" in svc.events[-1]["reason"]
            assert svc.loop_stats()["stale_observations"] > 0
            # the service is still answering
            assert svc.submit("arm")["ok"] is False


@pytest.mark.realtime
def test_realtime_takeoff_hold_land():
    with PlantProcess(["--quiet"]) as plant:
        svc = make_service(plant.addresses[0], lockstep=False)
        with svc:
            svc.start(timeout_s=20)
            assert svc.status()["loop"]["lockstep"] is False
            assert svc.submit("arm")["ok"]
            assert svc.submit("takeoff", {"altitude_m": 0.8})["ok"]
            wait_for(mode_is(svc, "HOLD"), 30, "HOLD")
            wait_for(lambda: abs(svc.status()["position_ned_m"][2] + 0.8) < 0.1, 10,
                     "hover at 0.8 m")
            assert svc.submit("land")["ok"]
            wait_for(mode_is(svc, "DISARMED"), 30, "DISARMED")
            st = svc.loop_stats()
            # loop time is wall time here: takeoff (1.6 s) + landing (2 s) at least
            assert st["t_s"] > 3.5 and st["lockstep"] is False and st["ticks"] > 0


def test_start_errors_are_clear(tmp_path):
    with pytest.raises(BackendError, match="unknown backend scheme"):
        FlightService(load_config(None, {"backend": "tcp+x://127.0.0.1:1"}, env={}))
    with pytest.raises(BackendError, match="unknown parameter"):
        create_backend("sim+udp://127.0.0.1:14560?lockstep=1&speed=9")
    with pytest.raises(BackendError, match="lockstep"):
        create_backend("sim+udp://127.0.0.1:14560?lockstep=maybe")
    # nobody at that port: a clear message within the timeout
    import socket

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    svc = make_service(("127.0.0.1", port))
    t0 = time.monotonic()
    with pytest.raises(BackendError, match=f"no plant answering at 127.0.0.1:{port} within"):
        svc.start(timeout_s=0.5)
    # wall clock: the claim is that start() gives up at its timeout (0.5 s) instead of
    # hanging; 10 s is 20x that, for a loaded host
    assert time.monotonic() - t0 < 10
    svc.stop()
    svc.stop()  # idempotent
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a table")
    svc = FlightService(load_config(None, {"backend": f"sim+udp://127.0.0.1:{port}",
                                           "gains": str(bad)}, env={}))
    with pytest.raises(GainTableError):
        svc.start(timeout_s=0.5)
    svc.stop()
    assert svc.submit("arm")["ok"] is False


def test_a_lockstep_poll_reads_up_to_the_new_state_and_no_further():
    # A lockstep plant answers each command with one state, so a lockstep read stops at
    # the first new state: emptying the socket would end every read in an EAGAIN. What
    # is ahead of it (HEARTBEATs, a re-sent copy of the state already handed out) is read
    # through in the same call: a backlog left for later polls would grow with every
    # lockstep re-send (fifty vehicles in one loop lost their flights that way). The
    # plant here is a scripted peer on a real socket, so that every datagram is queued
    # before the poll (loopback delivers a datagram before sendto returns).
    import socket
    import threading

    from spider_link import codec as C

    codec = C.MavCodec(1, C.PLANT_COMPONENT_ID)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as plant:
        plant.bind(("127.0.0.1", 0))
        plant.settimeout(10)
        be = create_backend(f"sim+udp://127.0.0.1:{plant.getsockname()[1]}?lockstep=1")
        opened = threading.Thread(target=be.open, kwargs={"timeout_s": 10})
        opened.start()
        _hb, service = plant.recvfrom(2048)  # its greeting: answer with the state at t = 0
        plant.sendto(codec.encode(C.odometry(0, np.zeros(12))), service)
        opened.join(15)
        with be:
            assert be.poll() is not None  # the state of the handshake
            link = be._link  # noqa: SLF001 - its counters are the observable here
            queued = [C.heartbeat(), C.odometry(0, np.zeros(12)), C.heartbeat(),
                      C.odometry(5000, np.zeros(12)), C.heartbeat(),
                      C.odometry(5000, np.zeros(12))]
            for m in queued:
                plant.sendto(codec.encode(m), service)
            before = link.stats.rx_datagrams
            obs = be.poll()
            assert obs is not None and obs.t_s == pytest.approx(0.005)
            assert link.stats.rx_datagrams == before + 4  # up to the new state
            assert be.poll() is None  # a HEARTBEAT and a copy of the state handed out
            assert link.stats.rx_datagrams == before + 6
            assert be.poll() is None and link.stats.rx_datagrams == before + 6


def test_lossy_lockstep_link_never_stalls():
    # 10 % of datagrams dropped each way: the backend re-sends its command, the plant
    # re-sends its state; the flight proceeds deterministically in plant time
    with PlantProcess(["--lockstep", "--quiet", "--faults", "drop=10", "--seed", "3"]) as plant:
        svc = make_service(plant.addresses[0])
        with svc:
            svc.start(timeout_s=20)
            assert svc.submit("arm")["ok"]
            assert svc.submit("takeoff", {"altitude_m": 1.0})["ok"]
            wait_for(mode_is(svc, "HOLD"), 60, "HOLD over a lossy link")
            assert svc.status()["position_ned_m"][2] == pytest.approx(-1.0, abs=0.05)
            assert svc.backend.retransmits > 10
            assert not any(e["to"] == "FAILSAFE" for e in svc.events)


def test_signed_link(tmp_path):
    from spider_link.keys import write_key

    key = tmp_path / "k.hex"
    write_key(key)
    other = tmp_path / "other.hex"
    write_key(other)
    with PlantProcess(["--lockstep", "--quiet", "--sign", str(key)]) as plant:
        h, p = plant.addresses[0]
        cfg = load_config(None, {"backend": f"sim+udp://{h}:{p}?lockstep=1&sign={key}"},
                          env={})
        with FlightService(cfg) as svc:
            svc.start(timeout_s=20)
            assert svc.submit("arm")["ok"]
            assert svc.submit("takeoff", {"altitude_m": 0.5})["ok"]
            wait_for(mode_is(svc, "HOLD"), 60, "HOLD over a signed link")
        bad = load_config(None, {"backend": f"sim+udp://{h}:{p}?lockstep=1&sign={other}"},
                          env={})
        svc = FlightService(bad)
        with pytest.raises(BackendError, match="no plant answering.*signing key"):
            svc.start(timeout_s=1.0)
        svc.stop()
        with pytest.raises(BackendError, match="signing key"):
            FlightService(load_config(None, {
                "backend": f"sim+udp://{h}:{p}?sign={tmp_path / 'missing'}"}, env={})).start(1)


@pytest.mark.realtime
def test_clock_mode_mismatch_is_refused_at_open():
    with PlantProcess(["--quiet"]) as rt:
        h, p = rt.addresses[0]
        with pytest.raises(BackendError, match="runs in real time"):
            create_backend(f"sim+udp://{h}:{p}?lockstep=1").open(5.0)
    with PlantProcess(["--lockstep", "--quiet"]) as ls:
        h, p = ls.addresses[0]
        with pytest.raises(BackendError, match="add \\?lockstep=1"):
            create_backend(f"sim+udp://{h}:{p}").open(5.0)


def _takeoff_rows(tmp_path, name):
    """One lockstep flight: arm, take off to 1 m, hold; the flight file's TAKEOFF rows."""
    with PlantProcess(["--lockstep", "--quiet", f"--cpu={PIN_CPU}"]) as plant:
        svc = make_service(plant.addresses[0], recorder=tmp_path / name)
        with svc:
            svc.start(timeout_s=20)
            assert svc.submit("arm")["ok"]
            assert svc.submit("takeoff", {"altitude_m": 1.0})["ok"]
            wait_for(mode_is(svc, "HOLD"), 60, "HOLD")
            path = svc.status()["recorder"]["file"]
    fl = read_flight(path)
    return fl.rows[np.array(fl.modes) == "TAKEOFF"]


def test_lockstep_flights_are_deterministic(tmp_path):
    # The loop runs on plant time: the same commands give the same flight, tick for tick,
    # however the wall clock (or the machine's load) went. Arming happens at a different
    # plant time in each run (the disarmed loop is paced by the wall clock), so the flights
    # are compared from the take-off on.
    a, b = _takeoff_rows(tmp_path, "a"), _takeoff_rows(tmp_path, "b")
    assert len(a) == len(b) > 200
    # tick spacing on the plant's clock (whole µs: differences of float seconds carry
    # roundoff that depends on where the flight started)
    np.testing.assert_array_equal(np.diff(np.rint(a["t_s"] * 1e6).astype(np.int64)),
                                  np.diff(np.rint(b["t_s"] * 1e6).astype(np.int64)))
    if a["t_s"][0] == b["t_s"][0]:  # armed at the same plant time: bit for bit
        np.testing.assert_array_equal(a["x_obs"], b["x_obs"])
        np.testing.assert_array_equal(a["u"], b["u"])
    else:  # the reference is evaluated at t − t0 of another t0: last bits only (float32
        # wire: 1e-6 m/rad; ω² ~3.5e6 rad²/s²: 1e-3)
        np.testing.assert_allclose(a["x_obs"], b["x_obs"], rtol=0, atol=1e-6)
        np.testing.assert_allclose(a["u"], b["u"], rtol=1e-9, atol=1e-3)
    assert np.ptp(a["x_obs"][:, 2]) > 0.5  # it did climb


def test_gains_path_is_looked_up_next_to_the_table_flown_now(lockstep_plant, tmp_path,
                                                             monkeypatch):
    """A client does not know the service's working directory: a bare table name is found
    beside the table in use (the shipped tables' folder)."""
    monkeypatch.chdir(tmp_path)  # the service runs somewhere else than the repository
    svc = make_service(lockstep_plant.addresses[0])
    with svc:
        svc.start(timeout_s=20)
        r = svc.submit("gains", {"path": "sched-pi12-vel.npz"})
        assert r["ok"] and r["gains"]["id"] == "sched-pi12-vel", r
        r = svc.submit("gains", {"path": "no-such-table.npz"})
        assert not r["ok"] and r["field"] == "path"
