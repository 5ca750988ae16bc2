"""End to end: plant subprocess (lockstep) + ``spider-hil serve`` subprocess + Zenoh client.

Real UDP MAVLink between plant and service, real zenoh on loopback (free ports, scouting
off, usrpwd + access control on), real ``spider-hil`` processes.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import stack
from test_zenoh_server import free_port, wait_until

from bridge.api.client import AccessDenied, CommandRejected, Vehicle

pytestmark = pytest.mark.timeout(120)

EXE = [sys.executable, "-m", "spider_hil"]
REPO = Path(__file__).resolve().parent.parent


def start_plant(tmp: Path, name: str = "plant") -> tuple[subprocess.Popen, int]:
    """``spider-hil plant --lockstep`` on a free port; returns (process, port)."""
    log = open(tmp / f"{name}.log", "w+")
    proc = subprocess.Popen([*EXE, "plant", "--bind", "127.0.0.1:0", "--lockstep"],
                            stderr=log, stdout=subprocess.DEVNULL, cwd=REPO)

    def port():
        log.seek(0)
        m = re.search(r"listening 127\.0\.0\.1:(\d+)", log.read())
        if proc.poll() is not None:
            raise AssertionError(f"plant exited: {(tmp / f'{name}.log').read_text()}")
        return int(m.group(1)) if m else None

    return proc, wait_until(port, timeout_s=30, what="plant listening")


def write_config(tmp: Path, plant_port: int, zenoh_port: int) -> Path:
    (tmp / "users.txt").write_text("alice:op-pw\nbob:obs-pw\n")
    cfg = tmp / "service.toml"
    cfg.write_text(f"""
vehicle = "spider1"
backend = "sim+udp://127.0.0.1:{plant_port}?lockstep=1"
gains = "{REPO / 'gains' / 'sched-1deg-vel.npz'}"

[zenoh]
listen = ["tcp/127.0.0.1:{zenoh_port}"]
users_file = "users.txt"
users = [{{name = "alice", role = "operator"}}, {{name = "bob", role = "observer"}}]

[telemetry]
state_hz = 50

[recorder]
directory = "flights"
""")
    return cfg


stop_proc = stack.stop


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """Running plant + service; yields (endpoint, tmp dir, service process)."""
    tmp = tmp_path_factory.mktemp("e2e")
    plant, pport = start_plant(tmp)
    zport = free_port()
    cfg = write_config(tmp, pport, zport)
    serve_log = open(tmp / "serve.log", "w")
    serve = subprocess.Popen([*EXE, "serve", "--config", str(cfg)], cwd=REPO,
                             stderr=serve_log, stdout=subprocess.DEVNULL)
    ep = f"tcp/127.0.0.1:{zport}"
    try:
        def ready():
            if serve.poll() is not None:
                raise AssertionError(f"serve exited: {(tmp / 'serve.log').read_text()}")
            try:
                with Vehicle("spider1", connect=ep, timeout_s=1.0, user="bob",
                             password="obs-pw") as v:
                    return v.status()["running"]
            except Exception:
                return False

        wait_until(ready, timeout_s=60, what="service ready")
        yield ep, tmp, serve
    finally:
        rc = stop_proc(serve)
        stop_proc(plant)
        assert rc == 0, (tmp / "serve.log").read_text()


def arm_when_settled(v: Vehicle) -> dict:
    """Arm; right after a landing the vehicle may still be settling ("not on the ground")."""
    def attempt():
        try:
            return v.arm()
        except CommandRejected as exc:
            if "not on the ground" in exc.error or "not level" in exc.error:
                return None
            raise

    return wait_until(attempt, timeout_s=30, what="arm accepted")


def operator(ep: str, timeout_s: float = 5.0) -> Vehicle:
    return Vehicle("spider1", connect=ep, timeout_s=timeout_s, user="alice", password="op-pw")


def test_status_schema_liveliness(stack):
    ep, _tmp, _serve = stack
    with operator(ep) as v:
        assert v.alive()
        st = v.status()
        assert st["mode"] == "DISARMED" and st["armed"] is False
        assert st["gains"]["id"] == "sched-1deg-vel" and len(st["gains"]["sha256"]) == 64
        assert st["link"]["connected"] is True
        assert {"arm", "takeoff", "trajectory", "kill"} <= set(v.schema())
        s = v.wait_for_state(timeout_s=10)
        assert len(s["x"]) == 12 and len(s["ref"]) == 4 and len(s["u"]) == 4


def test_figure8_with_bad_commands_while_flying(stack):
    ep, _tmp, _serve = stack
    states: list[dict] = []
    events: list[dict] = []
    with operator(ep, timeout_s=10.0) as v, \
            Vehicle("spider1", connect=ep, timeout_s=2.0, user="bob",
                    password="obs-pw") as obs:
        v.subscribe_state(states.append)
        assert v.arm()["ok"]
        assert v.takeoff(1.0)["ok"]
        v.wait_for_mode("HOLD", timeout_s=60)
        # One figure-8 loop: 2π·Tp s of vehicle time (lockstep: faster than real time).
        period = 10.0
        duration = 2 * math.pi * period
        reply = v.trajectory("figure8", ax_m=2, ay_m=2, period_s=period, duration_s=duration)
        assert reply["ok"]
        # Flown eased in from rest and out to rest (plus a short joining turn to the
        # path's tangent yaw): the reply says how long the whole reference lasts.
        assert reply["duration_s"] > duration
        duration = reply["duration_s"]
        v.wait_for_mode("TRACKING", timeout_s=30)
        # Bad commands while flying: each rejected with a reason; the flight goes on.
        bad = [
            (lambda: v.command_raw("goto", b'{"x_m": 1, '), None, "malformed JSON"),
            (lambda: v.command("takeoff", {"altitude_m": "up"}), "altitude_m", ""),
            (lambda: v.command_raw("goto", b'{"x_m": NaN, "y_m": 0, "z_m": -1}'), "x_m",
             "finite"),
            (lambda: v.goto(50.0, 0.0, -1.0), None, ""),  # outside the geofence
            (lambda: v.arm(), None, ""),  # wrong state
            (lambda: v.command("trajectory", {"kind": "spiral"}), "kind", "unknown"),
        ]
        for call, field, text in bad:
            with pytest.raises(CommandRejected) as ei:
                call()
            assert ei.value.error, "a rejection always carries a reason"
            if field is not None:
                assert ei.value.field == field, ei.value
            assert text in ei.value.error
        # An observer's kill has no effect (dropped by the access policy).
        with pytest.raises(AccessDenied):
            obs.kill()
        assert v.status()["mode"] == "TRACKING"
        n = len(states)
        wait_until(lambda: len(states) > n + 10, what="telemetry keeps flowing")
        # Wait for the end of the loop: TRACKING → HOLD.
        v.wait_for_mode("HOLD", timeout_s=duration * 3 + 30)
        assert v.land()["ok"]
        v.wait_for_mode("DISARMED", timeout_s=60)
        events = list(v.events(timeout_s=0.5))
    tracking = [s for s in states if s["mode"] == "TRACKING"]
    # ≥ 60 % of one loop's 50 Hz samples arrived (DROP congestion may lose a few).
    assert len(tracking) >= 0.6 * duration * 50
    span = tracking[-1]["t"] - tracking[0]["t"]
    assert span == pytest.approx(duration, abs=2.0)  # flew the whole loop (±2 s)
    err = [math.dist(s["x"][:3], s["ref"][:3]) for s in tracking]
    rms = math.sqrt(sum(e * e for e in err) / len(err))
    # Thesis-size figure-8 (2 m, Tp 10 s), feedforward form, eased: measured 0.267-0.270 cm
    # rms / 1.354 cm max (2026-12-18, 2 runs; the telemetry samples that arrive vary).
    # Bounds 0.5 cm rms / 2 cm max: ~1.5-1.9x the measured figures, for the sampling.
    assert rms < 0.005 and max(err) < 0.02, (rms, max(err))
    seqs = [s["seq"] for s in states]
    assert seqs == sorted(seqs)
    reasons = [e.get("to") for e in events]
    assert "LANDING" in reasons and "DISARMED" in reasons


def test_fly_cli_prints_tracking_summary(stack):
    ep, _tmp, _serve = stack
    env = {**os.environ, "SPIDER_HIL_ZENOH_USER": "alice", "SPIDER_HIL_ZENOH_PASSWORD": "op-pw"}
    out = subprocess.run([*EXE, "fly", "figure8", "--connect", ep, "--ax", "1", "--ay", "1",
                          "--period", "3", "--loops", "1", "--json", "--timeout", "10"],
                         capture_output=True, text=True, env=env, cwd=REPO, timeout=100)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["ended_in"] == "HOLD" and summary["landed"] is True
    assert summary["samples"] > 300  # ~18.8 s at 50 Hz, minus a few dropped
    # 1 m figure-8 at Tp 3 s: measured 0.81-0.89 cm rms, 1.72 cm max (2026-12-18, 5 runs;
    # the client's 50 Hz samples vary). Bounds ~1.5-1.7x those, for the sampling.
    assert summary["rms_error_m"] < 0.015 and summary["max_error_m"] < 0.025, summary


def test_cmd_cli_errors_are_one_line(stack):
    ep, _tmp, _serve = stack
    env = {**os.environ, "SPIDER_HIL_ZENOH_USER": "alice", "SPIDER_HIL_ZENOH_PASSWORD": "op-pw"}
    r = subprocess.run([*EXE, "cmd", "--connect", ep, "takeoff", "1"], capture_output=True,
                       text=True, env=env, cwd=REPO, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "spider-hil cmd: error: takeoff rejected: only ARMED accepts takeoff "
        "(mode is DISARMED)"]
    env["SPIDER_HIL_ZENOH_PASSWORD"] = "wrong"
    r = subprocess.run([*EXE, "cmd", "--connect", ep, "--timeout", "1", "status"],
                       capture_output=True, text=True, env=env, cwd=REPO, timeout=60)
    assert r.returncode == 2 and "wrong user or password" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_setpoint_stream_then_timeout_to_hold(stack):
    ep, _tmp, _serve = stack
    with operator(ep) as v:
        assert arm_when_settled(v)["ok"]
        assert v.takeoff(1.0)["ok"]
        v.wait_for_mode("HOLD", timeout_s=60)

        def stream_until_there():
            v.send_setpoint(x_m=0.4, y_m=0.0, z_m=-1.0)
            st = v.wait_for_state(timeout_s=5)
            return st["mode"] == "TRACKING" and abs(st["x"][0] - 0.4) < 0.1

        # Streamed setpoints move the vehicle (within 0.1 m of the setpoint) ...
        wait_until(stream_until_there, timeout_s=60, what="vehicle follows the setpoints")
        assert v.status()["setpoints"]["applied"] > 0
        # ... and when the stream stops it falls back to HOLD (setpoint_timeout_s, wall).
        v.wait_for_mode("HOLD", timeout_s=30)
        assert v.land()["ok"]
        v.wait_for_mode("DISARMED", timeout_s=60)


def test_kill_from_flight(stack):
    ep, _tmp, _serve = stack
    with operator(ep) as v:
        assert arm_when_settled(v)["ok"]
        assert v.takeoff(1.0)["ok"]
        v.wait_for_mode("TAKEOFF", timeout_s=10)
        r = v.kill()
        assert r["ok"] and r["mode"] == "KILLED"
        st = v.wait_for_mode("KILLED", timeout_s=10)
        assert st["mode"] == "KILLED"
        # motors are cut: state samples in KILLED command zero rotor speed
        s = wait_until(lambda: (lambda x: x if x["mode"] == "KILLED" else None)(
            v.wait_for_state(timeout_s=10)), what="a KILLED state sample")
        assert all(u == 0 for u in s["u"]), s["u"]
        kills = [e for e in v.events(timeout_s=0.5) if e.get("to") == "KILLED"]
        assert kills and kills[0]["reason"] == "kill command"
        # once on the ground it can be disarmed and armed again
        wait_until(lambda: v.status()["position_ned_m"][2] > -0.05, timeout_s=30,
                   what="on the ground")
        assert v.disarm()["ok"]
        assert v.status()["mode"] == "DISARMED"


def test_serve_errors_are_one_line(tmp_path):
    def serve(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([*EXE, "serve", *args], capture_output=True, text=True,
                              cwd=REPO, timeout=60)

    r = serve("--config", str(tmp_path / "nope.toml"))
    assert r.returncode == 2 and "nope.toml" in r.stderr and "cannot read" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    bad = tmp_path / "bad.toml"
    bad.write_text("[safety]\nmax_tilt_rad = -1\n")
    r = serve("--config", str(bad))
    assert r.returncode == 2 and "safety.max_tilt_rad" in r.stderr
    r = serve("--gains", str(tmp_path / "missing.npz"), "--listen",
              f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode == 2 and "gain table" in r.stderr and "missing.npz" in r.stderr
    # zenoh port in use
    import socket

    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen()
        r = serve("--listen", f"tcp/127.0.0.1:{held.getsockname()[1]}")
    assert r.returncode == 2 and "address already in use" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    # no plant answering: a free UDP port nobody serves
    zp = free_port()
    r = serve("--backend", f"sim+udp://127.0.0.1:{free_port()}?lockstep=1",
              "--listen", f"tcp/127.0.0.1:{zp}", "--start-timeout", "1")
    assert r.returncode == 2 and "no plant answering" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
