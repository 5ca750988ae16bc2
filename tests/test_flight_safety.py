"""Flight safety on a bad day (issue 11): hostile link input, tick faults, a dying loop,
vehicle restarts (battery swaps), readiness and failsafes that end on the ground.

Everything real: the software plant as a subprocess (``sensors`` profile = the drone's own
messages, or ``truth``), MAVLink 2 over UDP on 127.0.0.1 with signing, the service as a
``spider-hil serve`` subprocess behind Zenoh on a free port (scouting off) or in-process
where the test must reach into the loop. The only thing in the middle is a small UDP proxy
that plays the hostile part of the network: it injects datagrams *as if from the vehicle*
(the address the service is talking to), which is what a buggy relay or an attacker on the
Bluetooth PAN can do.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import socket
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import stack
from test_zenoh_server import free_port, wait_until

from bridge.api.client import CommandRejected, Vehicle
from bridge.flight.config import load_config
from bridge.flight.service import FlightService
from sim_backend.testing import HostileProxy, PlantProcess
from spider_link import codec as mc
from spider_link.keys import write_key
from spider_link.udp import free_port as free_udp_port

pytestmark = [pytest.mark.timeout(180), pytest.mark.safety]

REPO = Path(__file__).resolve().parent.parent
EXE = [sys.executable, "-m", "spider_hil"]
mav = mc.mavlink


@pytest.fixture(scope="module")
def keyfile(tmp_path_factory):
    p = tmp_path_factory.mktemp("key") / "link.key"
    write_key(p)
    return p


def _mocap(codec, q, pos=(0.0, 0.0, -1.0)) -> bytes:
    return codec.encode(mav.MAVLink_att_pos_mocap_message(int(time.time() * 1e6) & (2**63 - 1),
                                                          list(q), *pos))


def _imu(codec, acc) -> bytes:
    return codec.encode(mav.MAVLink_highres_imu_message(
        10**12, *acc, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0x3F, 0))


def _serve(tmp: Path, backend: str, zport: int, extra: str = ""):
    return stack.serve(tmp, stack.service_config(backend, zport,
                                                 "[safety]\nlink_timeout_s = 0.5\n" + extra))


_stop = stack.stop


@pytest.mark.realtime
def test_ready_means_ready_and_hostile_link_input_never_stops_the_loop(tmp_path, keyfile):
    """spider+udp (the drone's messages, signed, real time) through ``spider-hil serve``:

    - after ``running: true``, arm is refused only by the link's own measurements (RTT,
      loss: in progress, or the first p95), and then accepted (the RTT window starts with
      the loop);
    - ATT_POS_MOCAP with a NaN or an all-zero quaternion or a NaN position, and an IMU
      sample of 1e30 m/s², all authentic, from the vehicle's address: dropped at the edge,
      counted per type, reported as an event; the loop never faults and the vehicle holds;
    - forty 64 KB datagrams of 0xFD from the vehicle's address (dropped unread, counted)
      and forty from another loopback address with the vehicle's port (never reach us).
    """
    with PlantProcess(["--profile", "sensors", "--sign", str(keyfile), "--quiet"]) as plant:
        proxy = HostileProxy(plant.addresses[0])
        zport = free_port()
        ph, pp = proxy.addr
        serve = _serve(tmp_path, f"spider+udp://{ph}:{pp}?sign={keyfile}", zport)
        try:
            # a client opened before the service listens fails its handshake: retry
            with stack.client_when_listening(zport, serve, tmp_path / "serve.log") as v:
                stack.wait_running(v, serve, tmp_path / "serve.log")
                t_running = time.monotonic()
                # ready means ready: once the service reports running, nothing stands
                # between the operator and arming but the link's own measurements, which
                # start with the loop (a TIMESYNC burst for the RTT, ten samples for the
                # loss). No wall-clock bound here (a loaded CI box stretches any): every
                # refusal must be one of those measurements, in progress or judged. (The bound is
                # well under a second on this VM: the accepted try's time is in ``tries``.)
                tries: list[tuple[float, str]] = []
                try:
                    wait_until(lambda: _try_arm(v, tries, t_running), timeout_s=15.0,
                               what="arm after running")
                except AssertionError:
                    # the link's own view, for the record: what the RTT window holds, the
                    # restarts seen, the TIMESYNC answers counted
                    raise AssertionError(f"arm after running: {tries[-5:]} (of {len(tries)}); "
                                         f"link {v.status()['link']}") from None
                # (a loaded machine delays the first answers: the burst's p95 may refuse
                # for a moment, a verdict of the same measurement, until it fills)
                measuring = ("loss not measured yet", "RTT not measured", "RTT being measured",
                             "RTT p95")
                other = [(t, why) for t, why in tries[:-1]
                         if not any(m in why for m in measuring)]
                assert not other, other
                assert v.takeoff(1.0)["ok"]
                v.wait_for_mode("HOLD", timeout_s=30)
                st0 = v.status()
                assert st0["loop"]["faults"] == 0

                forger = mc.MavCodec(1, 197, keyfile.read_text().strip() and
                                     bytes.fromhex(keyfile.read_text().strip()))
                proxy.inject([_mocap(forger, (math.nan, 0.0, 0.0, 0.0)),
                              _mocap(forger, (0.0, 0.0, 0.0, 0.0)),
                              _mocap(forger, (1.0, 0.0, 0.0, 0.0), (math.nan, 0.0, -1.0)),
                              _imu(forger, (1e30, 0.0, -9.8))])
                proxy.inject([b"\xfd" * 65000] * 40)
                evil = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                evil.bind(("127.0.0.2", pp))  # another host, the vehicle's port number
                client = proxy.client
                for _ in range(40):
                    evil.sendto(b"\xfd" * 65000, client)
                evil.close()

                def counted():
                    link = v.status()["link"]
                    return (link["rejected"].get("ATT_POS_MOCAP", 0) >= 3
                            and link["rejected"].get("HIGHRES_IMU", 0) >= 1
                            # 40 sent back to back: what fits in the socket's receive
                            # buffer is read truncated and counted, the kernel drops the
                            # rest (~30 of 40 reach us here), and those are counted too
                            and link["rx_oversize"] + link["rx_kernel_drops"] >= 40) and link
                try:
                    link = wait_until(counted, timeout_s=5, what="hostile input counted")
                except AssertionError:
                    raise AssertionError(v.status()["link"]) from None
                assert link["rx_foreign"] == 0  # the kernel kept those from our socket
                st = v.status()
                assert st["running"] and st["mode"] == "HOLD", st
                assert st["loop"]["faults"] == 0 and st["loop"]["estimator_faults"] == 0
                assert st["loop"]["ticks"] > st0["loop"]["ticks"]
                assert abs(st["position_ned_m"][2] + 1.0) < 0.2  # still hovering at 1 m
                assert "quaternion" in (link["last_rejected"] or "") or \
                    "accelerometer" in (link["last_rejected"] or "")
                assert v.land()["ok"]
                v.wait_for_mode("DISARMED", timeout_s=30)
        finally:
            rc = _stop(serve)
            proxy.close()
        log = (tmp_path / "serve.log").read_text()
        assert rc == 0, log
        assert "control loop stopped" not in log


def _try_arm(v: Vehicle, tries: list[tuple[float, str]], t0: float) -> bool:
    """Send ``arm``; record (seconds after ``t0``, outcome) in ``tries`` either way."""
    try:
        ok = v.arm()["ok"]
        tries.append((round(time.monotonic() - t0, 3), "accepted"))
        return ok
    except CommandRejected as e:
        tries.append((round(time.monotonic() - t0, 3), e.error))
        return False
    except Exception as e:  # a query that timed out, for the record, then fail the test
        tries.append((round(time.monotonic() - t0, 3), repr(e)))
        raise


# ------------------------------------------------------------------ tick faults, dying loop
def _lockstep_service(addr, **safety) -> FlightService:
    over = {"backend": f"sim+udp://{addr[0]}:{addr[1]}?lockstep=1", "vehicle": "t1",
            "safety.link_timeout_s": 2.0,
            **{f"safety.{k}": v for k, v in safety.items()}}
    return FlightService(load_config(None, over, env={}))


def _wait(pred, timeout_s, what):
    return wait_until(pred, timeout_s=timeout_s, what=what)


@contextlib.contextmanager
def _hovering_in_lockstep(**safety):
    """A lockstep plant and an in-process service hovering at 1 m (HOLD)."""
    with PlantProcess(["--lockstep", "--quiet"]) as plant:
        svc = _lockstep_service(plant.addresses[0], **safety)
        with svc:
            svc.start(timeout_s=20)
            assert svc.submit("arm")["ok"] and svc.submit("takeoff", {"altitude_m": 1.0})["ok"]
            _wait(lambda: svc.status()["mode"] == "HOLD", 60, "HOLD")
            yield svc


def test_a_raising_tick_is_caught_counted_and_persisting_ends_in_failsafe_then_kill():
    from bridge.flight.loop import FAULT_FAILSAFE_TICKS, FAULT_KILL_TICKS

    with _hovering_in_lockstep() as svc:
        ctrl = svc._loop.controller
        real_step = ctrl.step
        fail = {"n": 0}

        def flaky(x, ref):
            if fail["n"] > 0:
                fail["n"] -= 1
                raise FloatingPointError("injected controller fault")
            return real_step(x, ref)
        ctrl.step = flaky
        # one raising tick: caught, counted, reported; the vehicle flies on
        fail["n"] = 1
        _wait(lambda: svc.status()["loop"]["faults"] == 1, 10, "fault counted")
        st = svc.status()
        assert st["running"] and st["mode"] == "HOLD"
        assert "injected controller fault" in st["loop"]["last_fault"]
        assert any("loop fault" in e["reason"] for e in svc.events)
        # a persisting fault: FAILSAFE after FAULT_FAILSAFE_TICKS, motors off (KILLED)
        # after FAULT_KILL_TICKS: nothing can fly it
        fail["n"] = 10**9
        _wait(lambda: svc.status()["mode"] == "KILLED", 30, "KILLED")
        reasons = [e["reason"] for e in svc.events]
        assert any(f"{FAULT_FAILSAFE_TICKS} ticks in a row raised" in r for r in reasons)
        assert any(f"{FAULT_KILL_TICKS} ticks in a row raised" in r for r in reasons)
        modes = [e["to"] for e in svc.events]
        assert modes.index("FAILSAFE") < modes.index("KILLED")
        assert svc.status()["running"]  # still ticking, still answering
        fail["n"] = 0


def test_when_the_loop_thread_ends_its_last_act_is_motors_off_and_kill_is_obeyed():
    with _hovering_in_lockstep() as svc:
        b = svc.backend
        sent = []
        real_send, real_wait = b.send, b.wait
        b.send = lambda t, u, armed: (sent.append((u.copy(), armed)),
                                      real_send(t, u, armed))[1]

        def dying_wait(timeout_s):
            raise SystemExit("injected: the loop thread must end")  # not an Exception
        b.wait = dying_wait
        _wait(lambda: not svc.running, 10, "loop ended")
        assert sent and sent[-1][1] is False and not np.any(sent[-1][0])  # motors off
        st = svc.status()
        assert st["running"] is False and "injected" in st["loop_error"]
        b.wait = real_wait
        n = len(sent)
        r = svc.submit("kill")
        assert r["ok"] and "motors off sent" in r["note"]
        assert len(sent) == n + 1 and sent[-1][1] is False


@pytest.mark.realtime
def test_send_errors_are_link_faults_not_loop_crashes(monkeypatch):
    """ENETDOWN (the Bluetooth interface dropped) on every send: counted in the link's
    stats, the loop keeps running, the link timeout's FAILSAFE follows. (The interface is
    the one absent piece of hardware: the socket's send raises as the kernel would.)"""
    import errno

    with PlantProcess(["--quiet"]) as plant:
        h, p = plant.addresses[0]
        over = {"backend": f"sim+udp://{h}:{p}", "vehicle": "t1",
                "safety.link_timeout_s": 0.3,
                "safety.geofence_min_ned_m": (-5.0, -5.0, -1.5)}
        svc = FlightService(load_config(None, over, env={}))
        with svc:
            svc.start(timeout_s=20)
            assert svc.submit("arm")["ok"] and svc.submit("takeoff", {"altitude_m": 1.0})["ok"]
            _wait(lambda: svc.status()["mode"] == "HOLD", 30, "HOLD")
            link = svc.backend._link
            real = link._sock

            class Down:
                def __getattr__(self, name):
                    return getattr(real, name)

                def send(self, data):
                    raise OSError(errno.ENETDOWN, "Network is down")

                sendto = send
            link._sock = Down()
            _wait(lambda: svc.status()["mode"] in ("FAILSAFE", "DISARMED"), 10, "FAILSAFE")
            st = svc.status()
            assert st["running"] and st["loop"]["faults"] == 0
            assert st["link"]["tx_errors"] > 0 and st["link"]["last_tx_error"] == "ENETDOWN"
            link._sock = real


# ------------------------------------------------------------------ vehicle restarts
def _restartable_plant(args: list[str], port: int) -> PlantProcess:
    return PlantProcess(["--bind", f"127.0.0.1:{port}", "--quiet", *args]).start()


@pytest.mark.realtime
@pytest.mark.parametrize("backend", ["sim+udp", "spider+udp"])
def test_battery_swap_needs_no_service_restart(backend, keyfile):
    """Kill the vehicle mid-flight (the battery comes out), start a new one on the same
    address: connected turns false while it is gone, the service notices the new run
    (event), ends DISARMED, and accepts arm within 5 s of the vehicle's return."""
    port = free_udp_port()
    args = ["--sign", str(keyfile)] + (["--profile", "sensors"] if backend == "spider+udp"
                                       else [])
    uri = f"{backend}://127.0.0.1:{port}?sign={keyfile}"
    plant = _restartable_plant(args, port)
    over = {"backend": uri, "vehicle": "bs1", "safety.link_timeout_s": 0.5,
            "safety.geofence_min_ned_m": (-5.0, -5.0, -1.5)}
    svc = FlightService(load_config(None, over, env={}))
    try:
        with svc:
            svc.start(timeout_s=20)
            # a precondition, not the claim (arming checks fill on a busy box: 10 s timed
            # out once with a second suite running): generous
            _wait(lambda: svc.submit("arm")["ok"], 30, "first arm")
            assert svc.submit("takeoff", {"altitude_m": 1.0})["ok"]
            _wait(lambda: svc.status()["mode"] == "HOLD", 30, "HOLD")
            n_events = len(svc.events)
            plant.kill()                                       # battery out, mid-air
            _wait(lambda: svc.status()["link"]["connected"] is False, 3, "connected false")
            _wait(lambda: svc.status()["mode"] in ("FAILSAFE", "DISARMED"), 3, "FAILSAFE")
            plant = _restartable_plant(args, port)             # new battery, same address
            t_back = time.monotonic()
            # a safety deadline, on the wall clock: the operator's claim is "arm again
            # within 5 s of a battery swap"; a new real-time plant's own clock restarts at
            # 0, the service's loop time is wall time, so no slower clock exists to use
            _wait(lambda: svc.submit("arm")["ok"], 5.0, "arm within 5 s of the return")
            assert time.monotonic() - t_back < 5.0
            st = svc.status()
            assert st["link"]["connected"] and st["loop"]["vehicle_restarts"] == 1
            assert st["link"]["run_id"] == 1
            new = list(svc.events)[n_events:]
            # the restart is reported before the new run's arm, even when the failsafe had
            # already disarmed (then only the backend's notice reports it: it used to wait
            # for the loop's next batch of notices, 100 ms, and came after the arm)
            restart = [i for i, e in enumerate(new) if "vehicle restarted" in e["reason"]]
            armed = [i for i, e in enumerate(new) if e["to"] == "ARMED"]
            assert restart and armed and restart[0] < armed[-1], \
                [(e["from"], e["to"], e["reason"]) for e in new]
            assert svc.submit("takeoff", {"altitude_m": 0.5})["ok"]  # and it flies again
            _wait(lambda: svc.status()["mode"] == "HOLD", 30, "HOLD after the swap")
            assert abs(svc.status()["position_ned_m"][2] + 0.5) < 0.15
    finally:
        plant.kill()


def test_failsafe_lands_from_the_top_and_disarms_on_the_ground(keyfile):
    """A distrusted link (the optical flow drops out: no trusted sample) while hovering at
    the highest allowed altitude: the estimate still moves, so FAILSAFE lands and disarms on
    touchdown — not in the air on a timer."""
    from test_spider_backend import OPTICAL_FLOW_RAD_ID, Proxy

    with PlantProcess(["--lockstep", "--profile", "sensors", "--emit-truth", "--seed", "3",
                       "--sign", str(keyfile), "--quiet"]) as plant:
        proxy = Proxy(plant.addresses[0])
        h, p = proxy.addr
        uri = f"spider+udp://{h}:{p}?sign={keyfile}&lockstep=1&require_rtt=0&retransmit_ms=5"
        over = {"backend": uri, "vehicle": "fs2", "safety.link_timeout_s": 0.4,
                "safety.failsafe_disarm_s": 0.5, "safety.max_altitude_m": 1.8,
                "safety.geofence_min_ned_m": (-5.0, -5.0, -2.0)}
        svc = FlightService(load_config(None, over, env={}))
        try:
            with svc:
                svc.start(timeout_s=20)
                assert svc.reset_vehicle()["ok"]
                _wait(lambda: svc.submit("arm")["ok"], 20, "arm")
                top = svc.config.safety.max_altitude_m  # the highest takeoff allowed
                assert svc.submit("takeoff", {"altitude_m": top})["ok"]
                _wait(lambda: svc.status()["mode"] == "HOLD", 60, "HOLD at the top")
                assert svc.status()["position_ned_m"][2] < -top + 0.15
                n = len(svc.events)
                proxy.drop_msgid = OPTICAL_FLOW_RAD_ID
                _wait(lambda: svc.status()["mode"] == "DISARMED", 60, "DISARMED")
                new = list(svc.events)[n:]
                assert [e["to"] for e in new if e["to"] != e["from"]] == \
                    ["FAILSAFE", "DISARMED"], new
                assert new[-1]["reason"] == "landed (FAILSAFE)"
                # the plant's truth: on the ground when the motors stopped
                truth = svc.backend.truth
                assert truth is not None and truth[2] > -0.05, truth
        finally:
            proxy.close()


def test_config_backstop_and_relay_cap_are_documented_numbers():
    s = load_config(None, {}, env={}).safety
    assert s.failsafe_backstop_s == pytest.approx(s.landing_time_s() + 1.0)
    assert s.landing_time_s() == pytest.approx((4.0 + 0.15) / 0.4 + 0.3)
    text = (REPO / "docs" / "protocol.md").read_text() + \
        (REPO / "docs" / "lab-guide.md").read_text()
    for needle in ("landing from the ceiling", "RECV_BATCH", "vehicle restart"):
        assert re.search(needle, text, re.I), needle
    assert os.path.exists(REPO / "docs" / "relay-session.md")


def test_restart_detector_never_takes_a_duplicate_for_a_new_run():
    from bridge.backends.mavlink_udp import RestartDetector

    d = RestartDetector()
    newest, last_rx, now = 2_880_000, 1_000, 1_000 + 2_000_000_000  # 2 s of silence
    assert not d.restarted(newest, newest, last_rx, now)  # the plant's re-sent state
    assert not d.restarted(newest - 400_000, newest, last_rx, now)  # < 0.5 s back
    assert d.restarted(0, newest, last_rx, now)  # a new run starts near 0
    d.reset()
    assert [d.restarted(t, 60_000_000, now, now) for t in range(0, 25_000, 5_000)] == \
        [False, False, False, False, True]  # no silence: 5 increasing samples


def test_a_stalled_loop_in_lockstep_is_not_a_vehicle_restart():
    """(review) The service stalls 0.6 s mid-hover (a GC pause, a slow disk); meanwhile
    the lockstep plant re-sends its newest state. That is not a restart: the vehicle keeps
    flying (it was cut and fell before)."""
    with _hovering_in_lockstep() as svc:
        ctrl = svc._loop.controller
        real = ctrl.step
        once = {"n": 1}

        def stall(x, ref):
            if once["n"]:
                once["n"] = 0
                time.sleep(0.6)
            return real(x, ref)
        ctrl.step = stall
        t0 = svc.status()["t_s"]
        _wait(lambda: svc.status()["t_s"] > t0 + 2.0, 30, "2 s more of flight")
        st = svc.status()
        assert st["mode"] == "HOLD" and st["loop"]["vehicle_restarts"] == 0, \
            [e["reason"] for e in svc.events][-5:]
        assert abs(st["position_ned_m"][2] + 1.0) < 0.05
