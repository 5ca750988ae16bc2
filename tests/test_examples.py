"""``make demo`` and the examples/ scripts, run as a user runs them (real subprocesses,
real UDP, real Zenoh on loopback)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from spider_link.udp import free_port

ROOT = Path(__file__).resolve().parents[1]
EXE = [sys.executable, "-m", "spider_hil"]


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie still answers kill(0); read its state.
    try:
        state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"


def test_demo_flies_figure8_and_writes_report(tmp_path):
    out = tmp_path / "demo"
    res = subprocess.run([sys.executable, "-m", "bridge.tools.demo", "--out", str(out)], cwd=ROOT,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "report written to" in res.stdout
    summary = json.loads((out / "summary.json").read_text())
    # One full figure-8 loop (62.8 s) was flown in TRACKING, then it landed and disarmed.
    assert summary["tracking_s"] > 62.0
    assert {"TAKEOFF", "HOLD", "TRACKING", "LANDING", "DISARMED"} <= set(summary["modes"])
    # Feedforward form over the whole tracking phase (joining segment included): 10 cm.
    assert summary["rms_xy_m"] < 0.10
    assert summary["max_tilt_rad"] < 0.5
    for fig in ("xy.png", "axes.png", "rotors.png", "timing.png"):
        assert (out / fig).stat().st_size > 1000
    assert "rms_xy_m" in (out / "report.md").read_text()


@pytest.mark.serial  # a plant and a service flying three vehicles in lockstep: both CPUs
def test_fleet_demo_flies_every_vehicle_and_reports_each(tmp_path):
    """``FLEET=3 make demo``: three vehicles, one plant and one service process; the report
    has one row and one report per vehicle, and the figure of every track."""
    out = tmp_path / "demo"
    res = subprocess.run([sys.executable, "-m", "bridge.tools.demo", "--out", str(out),
                          "--fleet", "3"], cwd=ROOT, capture_output=True, text=True,
                         timeout=600)
    assert res.returncode == 0, res.stdout + res.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert sorted(summary["vehicles"]) == ["demo1", "demo2", "demo3"]
    for name, s in summary["vehicles"].items():
        assert s["tracking_s"] > 62.0, name  # one whole figure-8 loop each
        assert {"TRACKING", "LANDING", "DISARMED"} <= set(s["modes"]), name
        assert s["rms_xy_m"] < 0.10, name  # the one-vehicle demo's bound
        assert (out / name / "report.md").exists()
    report = (out / "report.md").read_text()
    assert all(f"| {n} |" in report for n in summary["vehicles"]), report
    assert (out / "tracks.png").stat().st_size > 1000
    # one service process served them all
    assert (out / "service.log").read_text().count(" ready on ") == 3


@pytest.mark.realtime
@pytest.mark.parametrize("when", ["arming", "tracking"])
def test_demo_stops_every_process_on_ctrl_c(tmp_path, when):
    """Ctrl-C stops the demo (exit 130) and every process it started, whether it comes as
    the demo arms or in the middle of the figure-8. A KeyboardInterrupt raised while the
    demo's main thread was inside a Zenoh query came back as a query error, which the demo's
    waits retried: it flew on until its 246 s wait ran out. That depends on where the signal
    lands (inside the query or in the 20 ms sleep between queries), so the ``tracking`` case
    does not fail every time on the old demo; a Ctrl-C 3 s or 8 s into a real-time demo did,
    3 of 3 (2026-12-20).
    """
    out = tmp_path / "demo"
    proc = subprocess.Popen([sys.executable, "-m", "bridge.tools.demo", "--out", str(out),
                             "--realtime", "--no-plots"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        # Wait until it has started both children and is flying.
        line, endpoint = "", None
        deadline = time.monotonic() + 120
        while "arm → take off" not in line and time.monotonic() < deadline:
            line = proc.stdout.readline()
            assert line or proc.poll() is None, proc.stderr.read()
            if "service on " in line:
                endpoint = line.rsplit("service on ", 1)[1].strip()
        kids = _children(proc.pid)
        assert len(kids) == 2, kids
        if when == "tracking":
            from bridge.api.client import Vehicle
            from bridge.tools.demo import VEHICLE

            with Vehicle(VEHICLE, connect=endpoint, timeout_s=5.0) as v:
                v.wait_for_mode("TRACKING", timeout_s=60)
        proc.send_signal(signal.SIGINT)
        try:
            rc = proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            # where it is stuck: bridge.tools.demo prints every thread's stack on SIGUSR1
            proc.send_signal(signal.SIGUSR1)
            time.sleep(2.0)  # the stacks reach the pipe
            proc.kill()
            raise AssertionError("the demo did not exit within 60 s of Ctrl-C:\n"
                                 + proc.communicate()[1][-8000:]) from None
        assert rc == 130, proc.stderr.read()
        deadline = time.monotonic() + 15
        while any(_alive(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.05)  # polling for the children to be reaped
        assert not any(_alive(k) for k in kids)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.fixture
def stack(tmp_path, request):
    """A plant and a service as subprocesses; lockstep unless the test says real time."""
    lockstep = getattr(request, "param", True)
    udp, tcp = free_port("udp"), free_port("tcp")
    env = dict(os.environ, SPIDER_HIL_RECORDER__DIRECTORY=str(tmp_path / "flights"))
    plant = subprocess.Popen(EXE + ["plant", "--bind", f"127.0.0.1:{udp}"]
                             + (["--lockstep"] if lockstep else []), env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    uri = f"sim+udp://127.0.0.1:{udp}" + ("?lockstep=1" if lockstep else "")
    service = subprocess.Popen(EXE + ["serve", "--vehicle", "ex", "--backend", uri, "--listen",
                                      f"tcp/127.0.0.1:{tcp}"], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            assert service.poll() is None, service.stderr.read().decode()
            r = subprocess.run(EXE + ["cmd", "--vehicle", "ex", "--connect",
                                      f"tcp/127.0.0.1:{tcp}", "--timeout", "2", "status"],
                               capture_output=True, text=True)
            if r.returncode == 0 and '"running": true' in r.stdout:
                break
            time.sleep(0.2)  # retry interval while the service starts
        else:
            pytest.fail("service did not come up")
        yield f"tcp/127.0.0.1:{tcp}"
    finally:
        for p in (service, plant):
            p.terminate()
        for p in (service, plant):
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_example_fly_figure8(stack):
    res = subprocess.run([sys.executable, str(ROOT / "examples" / "fly_figure8.py"),
                          "--vehicle", "ex", "--connect", stack, "--loops", "0.5"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "xy error RMS" in res.stdout


@pytest.mark.realtime
@pytest.mark.parametrize("stack", [False], indirect=True)
def test_example_stream_setpoints(stack):
    res = subprocess.run([sys.executable, str(ROOT / "examples" / "stream_setpoints.py"),
                          "--vehicle", "ex", "--connect", stack, "--seconds", "3"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "stream stopped → HOLD" in res.stdout
