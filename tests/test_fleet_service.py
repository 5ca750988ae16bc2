"""Several vehicles in one ``spider-hil serve`` process (``[[vehicles]]`` in its config, one
Zenoh session): the configuration's rules, and each vehicle as its own failure domain
through real processes (two lockstep plants, one service process, one client session)."""

from __future__ import annotations

import re
import signal
import subprocess
import time

import pytest
import stack
from stack import GAINS, REPO, wait_until

from bridge.api.client import Vehicle
from bridge.flight.config import ConfigError, load_config, load_fleet_config
from sim_backend.testing import PlantProcess
from spider_link.udp import free_port

pytestmark = pytest.mark.timeout(240)


def _fleet_text(backends: dict[str, str], zport: int, extra: str = "") -> str:
    tables = "".join(f'\n[[vehicles]]\nvehicle = "{v}"\nbackend = "{b}"\n'
                     for v, b in backends.items())
    return (f'gains = "{GAINS}"\n{extra}\n[zenoh]\nlisten = ["tcp/127.0.0.1:{zport}"]\n'
            f'[safety]\nmax_tilt_rad = 0.6\n{tables}')


# ------------------------------------------------------------------------- the config
def test_a_fleet_file_gives_each_vehicle_the_top_level_defaults_and_its_own_table(tmp_path):
    p = tmp_path / "fleet.toml"
    p.write_text(_fleet_text({"a": "sim+udp://127.0.0.1:1", "b": "sim+udp://127.0.0.1:2"}, 7)
                 + '[vehicles.safety]\nmax_tilt_rad = 0.3\n[vehicles.recorder]\n'
                   'directory = "b-flights"\n')
    fleet = load_fleet_config(p, env={})
    a, b = fleet.vehicles
    assert (a.vehicle, b.vehicle) == ("a", "b")
    assert a.safety.max_tilt_rad == 0.6 and b.safety.max_tilt_rad == 0.3  # table wins
    assert b.recorder.directory == tmp_path / "b-flights"  # relative to the file
    assert a.gains == b.gains == GAINS
    assert fleet.zenoh.listen == ["tcp/127.0.0.1:7"] == a.zenoh.listen == b.zenoh.listen
    # a file without [[vehicles]] is a fleet of one, the same as load_config's
    one = tmp_path / "one.toml"
    one.write_text(stack.service_config("sim+udp://127.0.0.1:1", 7))
    assert load_fleet_config(one, env={}).vehicles == (load_config(one, env={}),)
    with pytest.raises(ConfigError, match=r"names a fleet \(\[\[vehicles\]\]\)"):
        load_config(p, env={})


def test_the_documented_fleet_example_loads():
    """config/fleet-example.toml (README, docs/fleet.md): three vehicles on the ports a
    ``plant --bind 127.0.0.1:14560 --vehicles 3`` binds (vehicle i on port + i), the
    shipped gain table, spider3's own altitude limit."""
    f = load_fleet_config(REPO / "config" / "fleet-example.toml", env={})
    assert [v.vehicle for v in f.vehicles] == ["spider1", "spider2", "spider3"]
    assert [v.backend for v in f.vehicles] == [f"sim+udp://127.0.0.1:{14560 + i}"
                                               for i in range(3)]
    assert all(v.gains.resolve() == GAINS.resolve() for v in f.vehicles)
    assert [v.safety.max_altitude_m for v in f.vehicles][2] == 1.5
    assert f.vehicles[0].safety.max_altitude_m != 1.5


@pytest.mark.parametrize(("text", "match"), [
    (_fleet_text({"a": "sim+udp://127.0.0.1:1", "b": "sim+udp://127.0.0.1:1"}, 7),
     r"vehicles\[1\] \(b\): backend endpoint 127.0.0.1:1 is also a's"),
    (_fleet_text({"a": "sim+udp://127.0.0.1:1"}, 7)
     + '[[vehicles]]\nvehicle = "a"\nbackend = "sim+udp://127.0.0.1:2"\n',
     r"vehicles\[1\]: vehicle id 'a' is also vehicles\[0\]'s"),
    (_fleet_text({"a": "sim+udp://127.0.0.1:1"}, 7) + '[vehicles.zenoh]\nlisten = []\n',
     r"vehicles\[0\] \(a\): a zenoh section of its own"),
    (_fleet_text({"a": "sim+udp://127.0.0.1:1"}, 7) + '[[vehicles]]\nvehicle = "b"\n',
     r"vehicles\[1\] \(b\): backend missing"),
    (_fleet_text({"a": "sim+udp://127.0.0.1:1", "b": "sim+udp://127.0.0.1:2"}, 7,
                 '[loop]\nscheduler = "shared"\n') + '[vehicles.loop]\nspin_us = 100\n',
     r"vehicles\[1\] \(b\): a \[loop\] of its own, but the vehicles of a shared loop \(a"),
    (_fleet_text({"a": "sim+udp://127.0.0.1:1"}, 7) + '[vehicles.safety]\nmax_tilt_rad = -1\n',
     r"vehicles\[0\] \(a\): safety.max_tilt_rad: Input should be greater than 0"),
])
def test_a_fleet_file_that_breaks_a_rule_is_refused_with_the_vehicle_named(tmp_path, text,
                                                                           match):
    p = tmp_path / "fleet.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_fleet_config(p, env={})


def test_an_override_that_names_one_vehicle_is_refused_for_a_fleet(tmp_path):
    p = tmp_path / "fleet.toml"
    p.write_text(_fleet_text({"a": "sim+udp://127.0.0.1:1", "b": "sim+udp://127.0.0.1:2"}, 7))
    with pytest.raises(ConfigError, match="vehicle is set for the whole fleet"):
        load_fleet_config(p, overrides={"vehicle": "x"}, env={})
    with pytest.raises(ConfigError, match="SPIDER_HIL_BACKEND"):
        load_fleet_config(p, env={"SPIDER_HIL_BACKEND": "sim+udp://127.0.0.1:3"})
    # fleet-wide sections still override every vehicle
    f = load_fleet_config(p, overrides={"safety.max_tilt_rad": 0.4}, env={})
    assert [v.safety.max_tilt_rad for v in f.vehicles] == [0.4, 0.4]


# ------------------------------------------------------------------------- the process
def _plant(vehicles: int) -> tuple[PlantProcess, list[int]]:
    """A lockstep plant hosting ``vehicles`` vehicles, started; its UDP ports."""
    plant = PlantProcess(["--lockstep", "--vehicles", str(vehicles)]).start()
    return plant, [p for _h, p in plant.addresses]


@pytest.mark.serial  # two plants and a service flying three vehicles: more than one CPU
@pytest.mark.safety
def test_one_service_flies_three_vehicles_and_contains_a_broken_one(tmp_path):
    """docs/fleet.md: a vehicle whose link dies goes to FAILSAFE alone, ``kill`` acts on
    its vehicle only, and SIGTERM lands every airborne vehicle before the process exits."""
    procs: list[subprocess.Popen | None] = []
    plants: list[PlantProcess] = []
    try:
        pa, (p1, p2) = _plant(2)
        pb, (p3,) = _plant(1)
        plants += [pa, pb]
        zport = free_port("tcp")
        names = ("spider1", "spider2", "spider3")
        text = _fleet_text({n: f"sim+udp://127.0.0.1:{p}?lockstep=1"
                            for n, p in zip(names, (p1, p2, p3), strict=True)}, zport)
        svc = stack.serve(tmp_path, text)
        procs.insert(0, svc)
        log = tmp_path / "serve.log"
        v1 = stack.client_when_listening(zport, svc, log)
        v2 = Vehicle("spider2", session=v1.session, timeout_s=3.0)
        v3 = Vehicle("spider3", session=v1.session, timeout_s=3.0)
        with v1, v2, v3:
            for v in (v1, v2, v3):
                stack.wait_running(v, svc, log)
            # one process, one session: every vehicle's status names the same pid
            pids = {v.status()["service"]["pid"] for v in (v1, v2, v3)}
            assert pids == {svc.pid}
            for v in (v1, v2, v3):
                stack.hover(v, 0.8)
            # spider3's link dies (its plant is SIGKILLed): it alone goes to FAILSAFE
            pb.kill()
            v3.wait_for_mode("FAILSAFE", timeout_s=30)
            t1, t2 = v1.status()["t_s"], v2.status()["t_s"]
            time.sleep(1.0)  # let the healthy vehicles fly on (vehicle time, below)
            s1, s2 = v1.status(), v2.status()
            assert s1["mode"] == s2["mode"] == "HOLD"
            # their loops still tick: vehicle time moved on (lockstep: faster than wall)
            assert s1["t_s"] > t1 + 0.5 and s2["t_s"] > t2 + 0.5, (t1, t2, s1["t_s"],
                                                                   s2["t_s"])
            for s in (s1, s2):
                assert s["position_ned_m"][2] == pytest.approx(-0.8, abs=0.1)  # m: hover
            # kill acts on its vehicle only
            assert v2.kill()["ok"]
            assert v2.status()["mode"] == "KILLED"
            assert v1.status()["mode"] == "HOLD"
            assert v3.kill()["ok"]
            # SIGTERM: spider1 lands and disarms, the killed ones are on the ground: exit 0
            svc.send_signal(signal.SIGTERM)
            assert svc.wait(60) == 0, log.read_text()
        text = log.read_text()
        assert re.search(r"spider1: SIGTERM while (HOLD|LANDING): landing before exit", text), \
            text  # (the mode the landing request left it in)
        assert "spider1: landed and disarmed; exiting" in text, text
        assert "spider2: SIGTERM in KILLED: on the ground; exiting" in text, text
    finally:
        stack.end(*procs)
        for plant in plants:
            plant.kill()


@pytest.mark.serial  # a plant and a service flying two vehicles: more than one CPU
@pytest.mark.safety
def test_a_fleet_s_shared_session_applies_the_roles_to_every_vehicle(tmp_path):
    """docs/fleet.md: the fleet's one session guards ``spider/*``. An observer reads every
    vehicle and commands none of them (``kill`` included); an operator commands each."""
    from bridge.api.client import AccessDenied

    pa, ports = _plant(2)
    svc = None
    try:
        (tmp_path / "users.txt").write_text("alice:op-pw\nbob:obs-pw\n")
        zport = free_port("tcp")
        text = _fleet_text({n: f"sim+udp://127.0.0.1:{p}?lockstep=1"
                            for n, p in zip(("spider1", "spider2"), ports, strict=True)},
                           zport)
        text = text.replace("[zenoh]\n", '[zenoh]\nusers_file = "users.txt"\nusers = [{name = '
                            '"alice", role = "operator"}, {name = "bob", role = "observer"}]\n')
        svc = stack.serve(tmp_path, text)
        log = tmp_path / "serve.log"
        ep = f"tcp/127.0.0.1:{zport}"

        def as_user(name: str, user: str, pw: str) -> Vehicle | None:
            try:
                return Vehicle(name, connect=ep, timeout_s=3.0, user=user, password=pw).open()
            except Exception:  # noqa: BLE001 - not listening yet: retried
                assert svc.poll() is None, log.read_text()
                return None

        bob1 = wait_until(lambda: as_user("spider1", "bob", "obs-pw"), timeout_s=60,
                          what="an observer session")
        bob2 = Vehicle("spider2", session=bob1.session, timeout_s=3.0).open()
        alice2 = wait_until(lambda: as_user("spider2", "alice", "op-pw"), timeout_s=30,
                            what="an operator session")
        with bob1, bob2, alice2:
            for v in (bob1, bob2):
                stack.wait_running(v, svc, log)  # reads allowed on every vehicle
            for v in (bob1, bob2):
                with pytest.raises(AccessDenied):
                    v.kill()
                with pytest.raises(AccessDenied):
                    v.arm()
            assert bob1.status()["mode"] == bob2.status()["mode"] == "DISARMED"
            stack.hover(alice2, 0.5)  # the operator commands spider2
            assert bob2.status()["mode"] == "HOLD" and bob1.status()["mode"] == "DISARMED"
            assert alice2.land()["ok"]
            alice2.wait_for_mode("DISARMED", timeout_s=60)
    finally:
        stack.end(svc)
        pa.kill()


# ----------------------------------------------------------- faults inside one vehicle
def _fleet_services(tmp_path, ports: list[int], scheduler: str, lockstep: bool):
    from bridge.flight.scheduler import SharedLoop
    from bridge.flight.service import FlightService

    shared = SharedLoop() if scheduler == "shared" else None
    q = "?lockstep=1" if lockstep else ""
    return [FlightService(load_config(None, {
        "vehicle": f"v{i}", "backend": f"sim+udp://127.0.0.1:{p}{q}",
        "recorder.directory": str(tmp_path / f"v{i}"), "recorder.on_failure": "land",
        "recorder.flush_interval_s": 0.05, "loop.scheduler": scheduler}, env={}),
        scheduler=shared) for i, p in enumerate(ports)]


@pytest.mark.serial  # a plant and three vehicles in this process: more than one CPU
@pytest.mark.safety
@pytest.mark.parametrize(("scheduler", "lockstep"), [
    ("own", True), ("shared", True),
    pytest.param("shared", False, marks=pytest.mark.realtime)])
def test_a_vehicle_whose_tick_raises_or_whose_recorder_fails_stops_no_other(
        tmp_path, scheduler, lockstep):
    """docs/fleet.md, failure domains: three vehicles of one process fly; v0's every tick
    raises (its controller is broken), v1's flight file is on a full disk (its descriptor
    now writes to /dev/full: ENOSPC). v0 ends KILLED by the fault rule, v1 lands by its
    recorder policy — and v2 flies on, untouched, whether each vehicle has a loop thread of
    its own or all three share one."""
    import os

    from bridge.flight.scheduler import SharedLoop

    plant = PlantProcess([*(["--lockstep"] if lockstep else []), "--quiet", "--vehicles",
                          "3"]).start()
    services = _fleet_services(tmp_path, [p for _h, p in plant.addresses], scheduler,
                               lockstep)
    try:
        for svc in services:
            svc.start(timeout_s=30)
        assert {svc.loop_stats()["scheduler"] for svc in services} == {scheduler}
        if scheduler == "shared":  # one thread ticks all three
            assert isinstance(services[0].scheduler, SharedLoop)
            assert {svc.loop_thread for svc in services} == {services[0].scheduler.thread}
        else:
            assert len({svc.loop_thread for svc in services}) == 3
        for svc in services:
            wait_until(lambda s=svc: s.submit("arm")["ok"], 20, "arm accepted")
            assert svc.submit("takeoff", {"altitude_m": 0.8})["ok"]
        for svc in services:
            wait_until(lambda s=svc: s.mode == "HOLD", 60, "HOLD")
        v0, v1, v2 = services
        before = v2.status()

        def boom(x, ref):
            raise RuntimeError("injected: controller broken")
        v0._loop.controller.step = boom
        full = os.open("/dev/full", os.O_WRONLY)
        try:
            rec = v1._recorder  # its flight file, once the writer has created it
            os.dup2(full, wait_until(lambda: rec._fds.get(rec._flight), 10, "flight file"))
        finally:
            os.close(full)
        wait_until(lambda: v0.mode == "KILLED", 60, "v0 KILLED by its faults")
        wait_until(lambda: v1.mode == "DISARMED", 90, "v1 landed by its recorder policy")
        st0, st1 = v0.status(), v1.status()
        assert st0["loop"]["faults"] >= 200 and "injected" in st0["loop"]["last_fault"]
        assert "No space left" in st1["recorder"]["error"], st1["recorder"]
        assert st1["loop"]["faults"] == 0
        reasons = [e["reason"] for e in v1.events]
        assert any("flight recorder failed" in r and "land" in r for r in reasons), reasons
        after = v2.status()
        # v2: still in HOLD at 0.8 m, every tick its own, none of the others' faults
        assert after["mode"] == "HOLD", after["mode"]
        assert after["position_ned_m"][2] == pytest.approx(-0.8, abs=0.1)  # m: hover band
        assert after["loop"]["faults"] == 0 and after["recorder"]["error"] is None
        assert after["loop"]["ticks"] > before["loop"]["ticks"] + 200
        assert after["t_s"] > before["t_s"] + 1.0  # v0 ticked ≥ 200 times meanwhile: ≥ 1 s
        assert v2.submit("land")["ok"]
        wait_until(lambda: v2.mode == "DISARMED", 60, "v2 landed")
    finally:
        for svc in services:
            svc.stop()
        plant.kill()
    for svc in services:
        assert not svc.running


@pytest.mark.realtime  # one of the two plants runs in real time
def test_a_shared_loop_refuses_a_vehicle_with_another_kind_of_link(tmp_path):
    """docs/fleet.md: the vehicles of a shared loop have one period and one kind of link.
    A real-time vehicle joining a lockstep one's loop is refused at start, with the reason,
    and the lockstep vehicle flies on."""
    from bridge.flight.config import ConfigError
    from bridge.flight.scheduler import SharedLoop
    from bridge.flight.service import FlightService

    shared = SharedLoop()
    with PlantProcess(["--lockstep", "--quiet"]) as ls, PlantProcess(["--quiet"]) as rt:
        a = FlightService(load_config(None, {
            "vehicle": "a", "backend": f"sim+udp://127.0.0.1:{ls.addresses[0][1]}?lockstep=1",
            "loop.scheduler": "shared"}, env={}), scheduler=shared)
        b = FlightService(load_config(None, {
            "vehicle": "b", "backend": f"sim+udp://127.0.0.1:{rt.addresses[0][1]}",
            "loop.scheduler": "shared"}, env={}), scheduler=shared)
        with a, b:
            a.start(timeout_s=30)
            with pytest.raises(ConfigError, match=r"loop.scheduler: a shared loop ticks one "
                                                  r"period and one kind of link: this vehicle "
                                                  r"has 5 ms real time, the loop 5 ms lockstep"):
                b.start(timeout_s=30)
            assert not b.running and a.running
            t = a.loop_stats()["t_s"]
            wait_until(lambda: a.loop_stats()["t_s"] > t, 10, "a's loop ticks on")


@pytest.mark.serial  # a plant and two vehicles in this process
def test_a_vehicle_that_fails_to_join_a_shared_loop_or_whose_idle_link_raises_harms_no_other(
        tmp_path):
    """(review) A vehicle whose first step in a shared loop raises (its backend's
    ``loop_started``) leaves alone with motors off, its ``start`` fails, and the vehicle
    already in the loop flies on. A DISARMED vehicle whose ``poll`` raises is faulted once
    a period, as a loop of its own would be, not at every pass of the shared loop."""
    import time as _time

    plant = PlantProcess(["--lockstep", "--quiet", "--vehicles", "3"]).start()
    a, b, c = _fleet_services(tmp_path, [p for _h, p in plant.addresses], "shared", True)
    try:
        a.start(timeout_s=30)

        def refuse():
            raise OSError("injected: loop_started failed")
        b.backend.loop_started = refuse
        with pytest.raises(RuntimeError, match="did not start ticking"):
            b.start(timeout_s=3)
        assert not b.running and "injected" in str(b._loop.error)
        assert any("loop crashed" in e["reason"] and "injected" in e["reason"]
                   for e in b.events)
        t = a.loop_stats()["t_s"]
        wait_until(lambda: a.loop_stats()["t_s"] > t + 0.1, 10, "a ticks on")
        assert a.running and a.mode == "DISARMED"

        c.start(timeout_s=30)

        def broken():
            raise OSError("injected: poll failed")
        c.backend.poll = broken
        w0 = _time.monotonic()
        wait_until(lambda: c.loop_stats()["faults"] >= 20, 30, "c's faults counted")
        elapsed = _time.monotonic() - w0
        faults = c.loop_stats()["faults"]
        # paced at the 5 ms period: at most one fault a period (+ the ticks of 0.1 s of
        # slack); a pass-rate fault would be orders of magnitude more (an upper bound: a
        # slow machine only lowers it)
        assert faults <= (elapsed + 0.1) / 0.005, (faults, elapsed)
        assert a.running and a.loop_stats()["faults"] == 0
    finally:
        for svc in (a, b, c):
            svc.stop()
        plant.kill()


@pytest.mark.serial  # two plants and two vehicles in this process
def test_a_shared_lockstep_loop_reads_only_the_links_that_have_data(tmp_path):
    """docs/fleet.md: one ``poll`` of every vehicle's socket a pass says which have data.
    A vehicle whose plant is silent (SIGSTOPped) is read only when its lockstep re-send
    is due (every ``loop.lockstep_retransmit_s``), not at every pass, while the other
    vehicle ticks on; once its plant answers again it ticks again."""
    import os

    pa = PlantProcess(["--lockstep", "--quiet"]).start()
    pb = PlantProcess(["--lockstep", "--quiet"]).start()
    a, b = _fleet_services(tmp_path, [pa.addresses[0][1], pb.addresses[0][1]], "shared",
                           True)
    try:
        a.start(timeout_s=30)
        b.start(timeout_s=30)
        reads = [0]
        poll = b.backend.poll

        def counted():
            reads[0] += 1
            return poll()
        b.backend.poll = counted
        late_s = b.config.loop.lockstep_retransmit_s
        os.kill(pb.proc.pid, signal.SIGSTOP)
        try:
            shared = a.scheduler
            assert shared is b.scheduler
            time.sleep(late_s * 2)  # what b's plant had sent before it stopped is read
            r0, n0, w0 = shared.rounds, reads[0], time.monotonic()
            t_a = a.loop_stats()["t_s"]
            wait_until(lambda: shared.rounds > r0 + 2000, 30, "2000 passes")
            elapsed = time.monotonic() - w0
            passes, n = shared.rounds - r0, reads[0] - n0
            assert a.loop_stats()["t_s"] > t_a  # a ticks on
            # b is read once per re-send (+ 2 of slack at the window's edges), not per pass
            assert n <= elapsed / late_s + 2 and n < passes / 10, (n, passes, elapsed)
        finally:
            os.kill(pb.proc.pid, signal.SIGCONT)
        ticks = b.loop_stats()["ticks"]
        wait_until(lambda: b.loop_stats()["ticks"] > ticks + 100, 30, "b ticks again")
    finally:
        for svc in (a, b):
            svc.stop()
        pa.kill()
        pb.kill()


@pytest.mark.serial  # a plant and two vehicles in this process
def test_an_idle_shared_lockstep_loop_naps_while_a_state_waits_for_its_period(
        tmp_path, monkeypatch):
    """(review) DISARMED lockstep vehicles tick once a period, and their plant answers at
    once: the answer waits in the socket until the vehicle is due, so the socket stays
    readable. The loop must nap then (it must not take a core for a fleet at rest), not
    wake at once from a ``poll`` on it. With the post-tick spin off, every pass that ticks
    nothing sleeps ``_NAP_S``: passes are bounded by the wall time (an upper bound, which
    a slow machine only lowers)."""
    import bridge.flight.scheduler as sched

    monkeypatch.setattr(sched, "_SPIN_S", 0.0)
    plant = PlantProcess(["--lockstep", "--quiet", "--vehicles", "2"]).start()
    a, b = _fleet_services(tmp_path, [p for _h, p in plant.addresses], "shared", True)
    try:
        a.start(timeout_s=30)
        b.start(timeout_s=30)
        assert a.mode == b.mode == "DISARMED"
        shared = a.scheduler
        r0, w0 = shared.rounds, time.monotonic()
        ka0 = a.loop_stats()["ticks"]
        k0 = ka0 + b.loop_stats()["ticks"]
        wait_until(lambda: a.loop_stats()["ticks"] > ka0 + 200, 30, "200 idle ticks")
        passes, elapsed = shared.rounds - r0, time.monotonic() - w0
        ticks = a.loop_stats()["ticks"] + b.loop_stats()["ticks"] - k0
        assert passes <= elapsed / sched._NAP_S + ticks + 50, (passes, elapsed, ticks)
    finally:
        for svc in (a, b):
            svc.stop()
        plant.kill()
