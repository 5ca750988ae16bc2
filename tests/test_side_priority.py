"""``loop.side_priority``: once its loops run real-time, ``spider-hil serve`` puts the
process's other threads (Zenoh's, the query workers, the publisher) on SCHED_FIFO just
below the loop, so that a thread holding the interpreter's lock is not preempted by
ordinary work while a loop waits for that lock (docs/fleet.md, "Priorities").

Real threads in real processes: the policies asserted are the kernel's
(``sched_getscheduler`` on every thread of ``/proc/<pid>/task``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from stack import GAINS, end, serve, wait_until
from test_scheduling import kernel_grants_fifo
from test_zenoh_server import free_port

from bridge.api.client import Vehicle
from bridge.flight.config import ConfigError, load_config, load_fleet_config
from sim_backend.testing import PlantProcess

REPO = Path(__file__).resolve().parents[1]

#: A process with a "loop" thread that asks for SCHED_FIFO 10 and three idle threads;
#: then ``raise_side_threads(argv[1])`` and, after it, a thread started by the main thread.
_PROBE = r"""
import json, os, sys, threading
from spider_link.scheduling import raise_side_threads, request_fifo
spec = sys.argv[1] if sys.argv[1] == "auto" else int(sys.argv[1])
want_loop = sys.argv[2] == "loop"
drop = len(sys.argv) > 3 and sys.argv[3] == "drop"
ready, go, out = threading.Event(), threading.Event(), {}
def loop():
    out["loop_tid"] = threading.get_native_id()
    out["loop"] = request_fifo(10)[0] if want_loop else False
    ready.set(); go.wait()
threads = [threading.Thread(target=loop)] + [threading.Thread(target=go.wait) for _ in range(3)]
for t in threads:
    t.start()
ready.wait()
if drop:  # root gave the loop its priority, then the process lost the right to raise
    import resource
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    os.setgid(65534); os.setuid(65534)
out["status"] = raise_side_threads(spec)
later, seen = {}, threading.Event()
def started_later():  # stays alive until the listing below, so it is counted exactly
    later["policy"] = os.sched_getscheduler(0)
    later["priority"] = os.sched_getparam(0).sched_priority
    seen.set(); go.wait()
threading.Thread(target=started_later).start()
seen.wait()
out["later"] = later
out["threads"] = {t: [os.sched_getscheduler(int(t)), os.sched_getparam(int(t)).sched_priority]
                  for t in os.listdir("/proc/self/task")}
go.set()
print(json.dumps(out))
"""


def _probe(*args: str) -> dict:
    out = subprocess.run([sys.executable, "-c", _PROBE, *args], capture_output=True,
                         text=True, timeout=60, cwd=REPO, check=True).stdout
    return json.loads(out)


def _others(out: dict) -> list[list[int]]:
    return [p for tid, p in out["threads"].items() if int(tid) != out["loop_tid"]]


def test_auto_raises_every_other_thread_one_below_the_loop_and_later_threads_inherit():
    out = _probe("auto", "loop")
    if not kernel_grants_fifo():  # no real-time loop here: nothing raised, the status says so
        assert out["loop"] is False
        assert out["status"] == "normal (no loop of this process runs real-time)"
        assert all(p[0] == os.SCHED_OTHER for p in _others(out)), out
        return
    assert out["loop"] is True
    assert out["threads"][str(out["loop_tid"])] == [os.SCHED_FIFO, 10]  # the loop untouched
    others = _others(out)  # the main thread, three idle ones, and the one started later
    assert len(others) == 5 and all(p == [os.SCHED_FIFO, 9] for p in others), out
    # the main thread and the three idle ones were raised (the loop was not)
    assert out["status"] == "SCHED_FIFO 9 (4 threads raised)"
    # a thread started after the raise, by a raised thread, inherits its priority
    assert out["later"] == {"policy": os.SCHED_FIFO, "priority": 9}


def test_off_no_loop_and_a_priority_not_below_the_loop_leave_the_threads_alone():
    may = kernel_grants_fifo()
    off = _probe("0", "loop")
    assert off["status"] == "off"
    assert all(p[0] == os.SCHED_OTHER for p in _others(off)), off
    no_loop = _probe("auto", "none")
    assert no_loop["status"] == "normal (no loop of this process runs real-time)"
    assert all(p[0] == os.SCHED_OTHER for p in _others(no_loop)), no_loop
    above = _probe("12", "loop")
    if may:
        assert above["status"] == ("normal (side_priority 12 is not below the lowest loop "
                                   "priority, 10)")
    else:
        assert above["status"] == "normal (no loop of this process runs real-time)"
    assert all(p[0] == os.SCHED_OTHER for p in _others(above)), above
    explicit = _probe("4", "loop")
    if may:
        assert explicit["status"] == "SCHED_FIFO 4 (4 threads raised)"
        assert all(p == [os.SCHED_FIFO, 4] for p in _others(explicit)), explicit


def test_a_refused_raise_says_why_and_changes_nothing():
    """The loop got its priority, then the process lost the right to give more (as a
    service dropping to an unprivileged user would): the status names the limit."""
    if not (kernel_grants_fifo() and os.geteuid() == 0):
        # only root can grant first and then lose the right; elsewhere nothing is granted
        out = _probe("auto", "loop")
        assert out["status"] == "normal (no loop of this process runs real-time)"
        return
    out = _probe("auto", "loop", "drop")
    assert out["threads"][str(out["loop_tid"])] == [os.SCHED_FIFO, 10]
    assert out["status"].startswith("normal (SCHED_FIFO 9 refused: PermissionError"), out
    assert "RLIMIT_RTPRIO is 0" in out["status"]
    assert all(p[0] == os.SCHED_OTHER for p in _others(out)), out


def test_side_priority_config_is_checked_at_the_edge(tmp_path):
    ok = load_config(None, {"loop.realtime_priority": 20, "loop.side_priority": 19}, env={})
    assert ok.loop.side_priority == 19
    assert load_config(None, {}, env={}).loop.side_priority == "auto"
    for over, word in (({"loop.realtime_priority": "auto", "loop.side_priority": 10}, "(10)"),
                       ({"loop.realtime_priority": 5, "loop.side_priority": 7}, "(5)"),
                       ({"loop.realtime_priority": 0, "loop.side_priority": 3}, "(0)"),
                       ({"loop.side_priority": 99}, "less than or equal to 98"),
                       ({"loop.side_priority": "high"}, "side_priority")):
        with pytest.raises(ConfigError) as exc:
            load_config(None, over, env={})
        assert word in str(exc.value), (over, str(exc.value))
    fleet = tmp_path / "fleet.toml"
    fleet.write_text('[[vehicles]]\nvehicle = "a"\nbackend = "sim+udp://127.0.0.1:1"\n'
                     '[[vehicles]]\nvehicle = "b"\nbackend = "sim+udp://127.0.0.1:2"\n'
                     '[vehicles.loop]\nside_priority = 0\n')
    with pytest.raises(ConfigError) as exc:
        load_fleet_config(fleet)
    assert "loop.side_priority = 0" in str(exc.value) and "set it once" in str(exc.value)


def _policies(pid: int) -> dict[int, tuple[int, int]]:
    found = {}
    for t in os.listdir(f"/proc/{pid}/task"):
        try:
            found[int(t)] = (os.sched_getscheduler(int(t)),
                             os.sched_getparam(int(t)).sched_priority)
        except ProcessLookupError:
            continue
    return found


@pytest.mark.realtime
@pytest.mark.timeout(180)
@pytest.mark.parametrize("side", ['"auto"', "0"])
def test_serve_raises_its_side_threads_below_its_loop(tmp_path, side):
    """A real-time ``spider-hil serve`` of two vehicles on one shared loop
    (``loop.realtime_priority = "auto"``): with the default, every thread but the loop runs
    at SCHED_FIFO 9, the threads Zenoh starts for later queries too; with
    ``side_priority = 0`` none does. Each vehicle's ``status.loop`` says which, and that
    its ticks run at SCHED_FIFO 10 (the second vehicle's too: it joined the first's
    thread)."""
    may = kernel_grants_fifo()
    with PlantProcess(["--vehicles", "2"]) as plant:
        zport = free_port()
        vehicles = "".join(f'[[vehicles]]\nvehicle = "s{i}"\nbackend = "sim+udp://{h}:{p}"\n'
                           for i, (h, p) in enumerate(plant.addresses))
        proc = serve(tmp_path, f'gains = "{GAINS}"\n[zenoh]\n'
                               f'listen = ["tcp/127.0.0.1:{zport}"]\n'
                               '[loop]\nrealtime_priority = "auto"\nscheduler = "shared"\n'
                               f'side_priority = {side}\n{vehicles}')
        try:
            log = tmp_path / "serve.log"
            wait_until(lambda: proc.poll() is not None or log.read_text().count("ready on") == 2,
                       timeout_s=120, what="serve ready")
            assert proc.poll() is None, log.read_text()
            with Vehicle("s0", connect=f"tcp/127.0.0.1:{zport}", timeout_s=10.0) as v0, \
                    Vehicle("s1", session=v0.session, timeout_s=10.0) as v1:
                for _ in range(10):  # queries after the raise, served by Zenoh's threads
                    loops = [v0.status()["loop"], v1.status()["loop"]]
                time.sleep(0.2)
                policies = _policies(proc.pid)
            fifo10 = [t for t, pp in policies.items() if pp == (os.SCHED_FIFO, 10)]
            others = [pp for t, pp in policies.items() if t not in fifo10]
            if not may:
                for loop in loops:
                    assert loop["realtime_priority"].startswith("normal ("), loop
                    assert loop["side_priority"] == ("off" if side == "0" else
                                                     "normal (no loop of this process runs "
                                                     "real-time)")
                assert not fifo10 and all(pp[0] == os.SCHED_OTHER for pp in others)
                return
            assert [lp["realtime_priority"] for lp in loops] == ["SCHED_FIFO 10"] * 2, loops
            assert [lp["scheduler"] for lp in loops] == ["shared"] * 2, loops
            assert len(fifo10) == 1, policies  # the one loop thread
            assert len(others) >= 10, policies  # Zenoh's runtime, the workers, the main one
            for loop in loops:
                if side != "0":
                    assert loop["side_priority"].startswith("SCHED_FIFO 9 ("), loop
                else:
                    assert loop["side_priority"] == "off", loop
            if side != "0":
                assert all(pp == (os.SCHED_FIFO, 9) for pp in others), policies
            else:
                assert all(pp[0] == os.SCHED_OTHER for pp in others), policies
        finally:
            end(proc)
    assert proc.returncode == 0, (tmp_path / "serve.log").read_text()
