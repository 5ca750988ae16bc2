"""A fleet split over processes by ``loop.processes`` (bridge/tools/shares.py,
docs/fleet.md "Several processes"): the split rule, the config's rules, and through real
processes (a lockstep plant, the parent ``serve``, its children, one client session at
the parent's endpoint) what each kind of stop does to the vehicles."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import time
from pathlib import Path

import pytest
import stack
from stack import GAINS, wait_until

from bridge.api.client import Vehicle
from bridge.flight.config import ConfigError, load_fleet_config
from bridge.tools.shares import process_count, split
from sim_backend.testing import PlantProcess
from spider_link.udp import free_port

pytestmark = pytest.mark.timeout(240)


def _fleet_text(ports: list[int], zport: int, processes: str = "2",
                extra_zenoh: str = "") -> str:
    tables = "".join(f'\n[[vehicles]]\nvehicle = "v{i}"\n'
                     f'backend = "sim+udp://127.0.0.1:{p}?lockstep=1"\n'
                     for i, p in enumerate(ports))
    return (f'gains = "{GAINS}"\n[zenoh]\nlisten = ["tcp/127.0.0.1:{zport}"]\n{extra_zenoh}'
            f'[recorder]\ndirectory = "flights"\n'
            f'[loop]\nscheduler = "shared"\nprocesses = {processes}\n{tables}')


# ------------------------------------------------------------------------- the rules
@pytest.mark.parametrize(("n", "k", "sizes"), [
    (4, 2, [2, 2]), (5, 2, [3, 2]), (20, 3, [7, 7, 6]), (3, 5, [1, 1, 1]), (7, 1, [7])])
def test_a_fleet_is_split_in_order_into_shares_that_differ_by_one_at_most(n, k, sizes):
    items = list(range(n))
    shares = split(items, k)
    assert [len(s) for s in shares] == sizes
    assert [x for s in shares for x in s] == items  # every vehicle once, in the file's order


def test_auto_is_one_process_per_cpu_and_never_more_than_the_vehicles():
    assert process_count("auto", 20, cpus=2) == 2
    assert process_count("auto", 1, cpus=8) == 1
    assert process_count(3, 2, cpus=8) == 2
    assert process_count(1, 20, cpus=8) == 1
    assert process_count("auto", 20) == min(20, len(os.sched_getaffinity(0)))


@pytest.mark.parametrize(("text", "message"), [
    ('[loop]\nprocesses = 2\n[[vehicles]]\nvehicle = "a"\nbackend = "sim+udp://127.0.0.1:1"\n'
     '[[vehicles]]\nvehicle = "b"\nbackend = "sim+udp://127.0.0.1:2"\n[vehicles.loop]\n'
     'processes = 3\n', "vehicles[1] (b): loop.processes = 3, but a's is 2"),
    ('[zenoh]\nusers_file = "u.txt"\n[loop]\nprocesses = "auto"\n[[vehicles]]\nvehicle = "a"\n'
     'backend = "sim+udp://127.0.0.1:1"\n', "cannot be used with zenoh.users"),
    ('[loop]\nprocesses = 0\n[[vehicles]]\nvehicle = "a"\nbackend = "sim+udp://127.0.0.1:1"\n',
     "loop.processes"),
])
def test_a_split_the_fleet_cannot_honour_is_refused_with_the_reason(tmp_path, text, message):
    (tmp_path / "u.txt").write_text("alice:pw\n")
    cfg = tmp_path / "fleet.toml"
    cfg.write_text(text)
    with pytest.raises(ConfigError, match=re.escape(message)):
        load_fleet_config(cfg, env={})


# ------------------------------------------------------------------------- the processes
@contextlib.contextmanager
def _fleet(tmp_path: Path, vehicles: int, processes: str = "2"):
    """A lockstep plant of ``vehicles``, ``serve`` of them in ``processes``, a client of
    each at the config's one endpoint (all running): ``(serve, its log, clients)``."""
    plant = PlantProcess(["--lockstep", "--vehicles", str(vehicles)]).start()
    svc, vs = None, []
    try:
        zport = free_port("tcp")
        svc = stack.serve(tmp_path, _fleet_text([p for _h, p in plant.addresses], zport,
                                                processes))
        log = tmp_path / "serve.log"
        vs.append(stack.client_when_listening(zport, svc, log, vehicle="v0"))
        vs += [Vehicle(f"v{i}", session=vs[0].session, timeout_s=3.0).open()
               for i in range(1, vehicles)]
        for v in vs:
            stack.wait_running(v, svc, log)
        yield svc, log, vs
    finally:
        for v in reversed(vs):
            v.close()
        stack.end(svc)
        plant.kill()


def _gone(pid: int) -> bool:
    """The process has exited (reaped, or a zombie nobody has reaped yet)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


@pytest.mark.serial  # a plant, a parent and two children flying four vehicles
@pytest.mark.safety
def test_a_fleet_in_two_processes_answers_at_one_endpoint_and_lands_on_sigterm(tmp_path):
    """docs/fleet.md "Several processes": four vehicles, ``processes = 2``: two children
    (neither the parent) fly two each, every vehicle answers at the config's one endpoint,
    a second copy of the fleet started by mistake exits 2 and flies nothing, ``kill`` acts
    on its vehicle only, and SIGTERM to the parent lands every airborne vehicle (one in each
    child) before it exits 0."""
    with _fleet(tmp_path, 4) as (svc, log, vs):
        pids = [v.status()["service"]["pid"] for v in vs]
        assert pids[0] == pids[1] != pids[2] == pids[3], pids  # in the file's order
        assert svc.pid not in pids
        # a peer-mode client (bench fleet's, a peer of a lab's mesh) reaches both shares too
        with Vehicle("v3", connect=vs[0].endpoints, mode="peer", timeout_s=5.0) as peer:
            assert peer.status()["service"]["pid"] == pids[3]
        stack.hover(vs[0], 0.8)
        stack.hover(vs[3], 0.8)
        # a second copy of the fleet started by mistake flies none of its vehicles
        (tmp_path / "again").mkdir()
        second = stack.serve(tmp_path / "again", (tmp_path / "service.toml").read_text())
        assert second.wait(60) == 2
        assert "address already in use" in (tmp_path / "again" / "serve.log").read_text()
        assert vs[2].kill()["ok"]
        assert [v.status()["mode"] for v in vs] == ["HOLD", "DISARMED", "KILLED", "HOLD"]
        svc.send_signal(signal.SIGTERM)
        assert svc.wait(90) == 0, log.read_text()
        text = log.read_text()
        for name in ("v0", "v3"):
            assert re.search(rf"{name}: SIGTERM while (HOLD|LANDING): landing before exit",
                             text), text
            assert f"{name}: landed and disarmed; exiting" in text, text
        assert "v2: SIGTERM in KILLED: on the ground; exiting" in text, text
        assert "4 vehicles in 2 processes" in text, text
        assert all(_gone(p) for p in set(pids)), pids


@pytest.mark.serial  # a plant, a parent and two children flying four vehicles
@pytest.mark.safety
def test_a_dead_child_harms_no_other_share_and_a_dead_parent_lands_the_rest(tmp_path):
    """docs/fleet.md "Several processes": a child SIGKILLed in flight takes only its own
    vehicles; the other child flies on and the parent says what happened. Then the parent
    is SIGKILLed: the remaining child reads end-of-file on its standard input and lands its
    airborne vehicle, as on a signal."""
    with _fleet(tmp_path, 4) as (svc, log, vs):
        pids = [v.status()["service"]["pid"] for v in vs]
        stack.hover(vs[0], 0.8)
        stack.hover(vs[2], 0.8)
        os.kill(pids[2], signal.SIGKILL)
        wait_until(lambda: "exited with code -9 unasked" in log.read_text(), timeout_s=10,
                   what="the parent's report of its dead child")
        t0 = vs[0].status()["t_s"]
        time.sleep(1.0)  # let v0 fly on (vehicle time, below)
        s0 = vs[0].status()
        assert s0["mode"] == "HOLD" and s0["t_s"] > t0 + 0.5, (t0, s0["t_s"])
        assert s0["position_ned_m"][2] == pytest.approx(-0.8, abs=0.1)  # m: the hover
        svc.kill()
        svc.wait(10)
        try:
            wait_until(lambda: _gone(pids[0]), timeout_s=60, what="the orphaned child's exit")
        finally:
            if not _gone(pids[0]):
                os.kill(pids[0], signal.SIGKILL)  # no orphan outlives the test
        text = log.read_text()
        assert re.search(r"v0: the parent serve gone while (HOLD|LANDING): landing before "
                         r"exit", text), text
        assert "v0: landed and disarmed; exiting" in text, text
        assert "v1: the parent serve gone in DISARMED: on the ground; exiting" in text, text


@pytest.mark.serial  # a parent and two children starting
def test_a_share_that_cannot_start_stops_the_fleet_with_its_reason(tmp_path):
    """A child whose plant does not answer fails to start: its message names the vehicle,
    the parent stops the other child and exits 2 naming the process."""
    plant = PlantProcess(["--lockstep", "--vehicles", "1"]).start()
    svc = None
    try:
        dead = free_port("udp")  # nobody answers there
        text = _fleet_text([plant.addresses[0][1], dead], free_port("tcp"))
        svc = stack.serve(tmp_path, text)
        assert svc.wait(120) == 2
        text = (tmp_path / "serve.log").read_text()
        assert f"v1: no plant answering at sim+udp://127.0.0.1:{dead}" in text, text
        assert re.search(r"process 2/2 \(v1, pid \d+\) failed to start", text), text
    finally:
        stack.end(svc)
        plant.kill()
