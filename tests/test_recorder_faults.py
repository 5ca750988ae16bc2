"""Flight recorder faults (issue 12): checked before arming, short and failing writes
handled, a defined state when it fails mid-flight, and only flights make flight files.

Real parts: the software plant (subprocess), the service (in-process, or ``spider-hil
serve`` as a subprocess whose file-size limit makes the kernel refuse writes — a full disk
without filling the machine's disk: the writes that cross the limit come back short, then
fail with EFBIG, exactly the paths a full disk takes).
"""

from __future__ import annotations

import os
import resource
import shutil
import signal
from pathlib import Path

import pytest
import stack
from test_zenoh_server import free_port, wait_until

from bridge.api.client import Vehicle
from bridge.flight.config import load_config
from bridge.flight.recorder import FlightRecorder, read_flight
from bridge.flight.service import FlightService
from sim_backend.testing import PlantProcess

pytestmark = pytest.mark.timeout(180)
REPO = Path(__file__).resolve().parent.parent


def _service(addr, flights: Path, **over) -> FlightService:
    o = {"backend": f"sim+udp://{addr[0]}:{addr[1]}?lockstep=1", "vehicle": "rec1",
         "recorder.directory": str(flights), "safety.link_timeout_s": 2.0, **over}
    return FlightService(load_config(None, o, env={}))


def test_arm_is_refused_when_the_recorder_cannot_record(tmp_path):
    flights = tmp_path / "flights"
    with PlantProcess(["--lockstep", "--quiet"]) as plant:
        svc = _service(plant.addresses[0], flights)
        with svc:
            svc.start(timeout_s=20)
            # the folder vanishes after start-up and a file takes its place
            shutil.rmtree(flights)
            flights.write_text("not a folder")
            r = svc.submit("arm")
            assert not r["ok"] and r["error"].startswith("recorder not ready: cannot write")
            assert svc.status()["mode"] == "DISARMED" and not svc.status()["armed"]
            # every arm says so, and nothing was ever armed
            assert not svc.submit("arm")["ok"]
            assert not any(e["to"] == "ARMED" for e in svc.events)
            flights.unlink()
            assert svc.submit("arm")["ok"]  # fixed: arms
            assert svc.submit("disarm")["ok"]
        # not enough free space for a flight
        svc = _service(plant.addresses[0], flights, **{"recorder.min_free_mb": 1e12})
        with svc:
            svc.start(timeout_s=20)
            r = svc.submit("arm")
            assert not r["ok"] and "MB free" in r["error"] and "min_free_mb" in r["error"]


def test_kill_while_disarmed_makes_no_flight_file(tmp_path):
    flights = tmp_path / "flights"
    with PlantProcess(["--lockstep", "--quiet"]) as plant:
        svc = _service(plant.addresses[0], flights)
        with svc:
            svc.start(timeout_s=20)
            assert svc.submit("arm")["ok"] and svc.submit("takeoff", {"altitude_m": 1.0})["ok"]
            wait_until(lambda: svc.status()["mode"] == "HOLD", 60, "HOLD")
            assert svc.submit("land")["ok"]
            wait_until(lambda: svc.status()["mode"] == "DISARMED", 60, "DISARMED")
            wait_until(lambda: not svc.status()["recorder"]["active"], 5, "flight closed")
            assert svc.submit("kill")["ok"]  # the operator's reflex, on the ground
            ticks = svc.status()["loop"]["ticks"]
            wait_until(lambda: svc.status()["loop"]["ticks"] > ticks + 100, 10, "ticks")
            assert svc.submit("disarm")["ok"]
    files = sorted(flights.glob("*.flight"))
    assert len(files) == 1, files  # only the flight
    f = read_flight(files[0])
    assert "HOLD" in f.modes and f.rows.size > 100


def test_short_writes_are_completed_not_misaligned(tmp_path):
    """A write the kernel takes only partly is finished, so every later record stays
    aligned (before, the rest of a short write was lost and every later row shifted)."""
    rec = FlightRecorder(tmp_path, "sw", block_rows=8, flush_interval_s=0.01)
    real_write = os.write
    calls = {"n": 0}

    def short_write(fd, data):
        calls["n"] += 1
        return real_write(fd, bytes(data)[:max(1, len(data) // 3)])  # what a pipe/disk may do
    import numpy as np

    os.write = short_write
    try:
        rec.begin()
        for i in range(40):
            rec.record(i * 0.005, 0.0, 0.0, True, np.zeros(12), np.full(12, i), np.zeros(11),
                       np.zeros(4), 2, 0, 0, False)
            rec.service()
        rec.close()
    finally:
        os.write = real_write
    f = read_flight(rec.flights[0])
    assert calls["n"] > 5 and f.torn_bytes == 0
    assert f.rows.size == 40 and list(f.rows["x_est"][:, 0]) == list(range(40))
    assert rec.write_errors == 0 and rec.error is None


def _serve_with_file_limit(tmp: Path, plant_port: int, zport: int, on_failure: str,
                           limit_bytes: int):
    extra = ('[recorder]\ndirectory = "flights"\nflush_interval_s = 0.05\nmin_free_mb = 0\n'
             f'on_failure = "{on_failure}"\n')

    def limit():  # the kernel refuses writes past this size: EFBIG (SIGXFSZ ignored)
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))
    return stack.serve(tmp, stack.service_config(
        f"sim+udp://127.0.0.1:{plant_port}?lockstep=1", zport, extra), preexec_fn=limit)


@pytest.mark.parametrize("policy,end_mode", [("continue", "HOLD"), ("land", "DISARMED"),
                                             ("kill", "KILLED")])
def test_recorder_failing_mid_flight_goes_to_the_configured_state(tmp_path, policy, end_mode):
    with PlantProcess(["--lockstep", "--quiet"]) as plant:
        zport = free_port()
        # room for the header and ~1 s of rows: the disk "fills" in the hover
        serve = _serve_with_file_limit(tmp_path, plant.addresses[0][1], zport, policy, 60_000)
        try:
            # a client opened before the service listens fails its handshake: retry
            with stack.client_when_listening(zport, serve, tmp_path / "serve.log") as v:
                stack.wait_running(v, serve, tmp_path / "serve.log")
                watcher = Vehicle("spider1", connect=f"tcp/127.0.0.1:{zport}", timeout_s=5.0)
                watcher.open()  # its own event queue (wait_for_mode consumes v's)
                assert v.arm()["ok"] and v.takeoff(1.0)["ok"]

                def failed():
                    return v.status()["recorder"]["error"]
                err = wait_until(failed, 60, "the recorder's failure reported")
                assert "File too large" in err or "no progress" in err, err
                st = v.status()
                assert st["recorder"]["write_errors"] >= 1 and st["recorder"]["dropped_rows"] > 0
                assert st["running"] and st["loop"]["faults"] == 0
                v.wait_for_mode(end_mode, timeout_s=60)
                reasons = [e["reason"] for e in watcher.events(timeout_s=0.5)]
                watcher.close()
                assert any("flight recorder failed" in r and policy in r for r in reasons), \
                    reasons
                if policy == "continue":
                    v.land()
                    v.wait_for_mode("DISARMED", timeout_s=60)
        finally:
            serve.send_signal(signal.SIGTERM)
            rc = serve.wait(20)
        assert rc == 0, (tmp_path / "serve.log").read_text()
    (f,) = sorted((tmp_path / "flights").glob("*.flight"))
    fl = read_flight(f)  # what was written is whole, aligned rows
    assert fl.rows.size > 0 and fl.torn_bytes == 0
    assert os.path.getsize(f) <= 60_000


def test_failures_are_charged_to_their_own_flight_and_a_failed_begin_leaves_no_file(
        tmp_path, monkeypatch):
    """(review) Every failure of the flight being recorded counts (the same message twice
    is two failures, so the policy acts twice); a late write error of a previous flight
    does not count against the new one; a header that cannot be written leaves no file."""
    import bridge.flight.recorder as recmod

    rec = FlightRecorder(tmp_path, "ff", flush_interval_s=0.01)
    real = recmod._write_all

    def refuse(fd, data):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(recmod, "_write_all", refuse)
    # the writer creates the file: begin() never touches the disk (the loop thread)
    for n in (1, 2):
        rec.begin()
        assert rec.drain()
        assert rec.flight_failures == n and "No space left" in rec.error
    assert list(tmp_path.glob("*.flight")) == []  # no headerless files
    monkeypatch.setattr(recmod, "_write_all", real)
    path = rec.begin()
    assert rec.drain() and rec.error is None and path.exists() and path in rec.flights
    before = rec.flight_failures
    rec._fail("write failed: EIO", flight=1)  # another (a previous) flight's error
    assert rec.flight_failures == before and rec.write_errors == 3
    rec._fail("write failed: EIO", flight=rec._flight)
    assert rec.flight_failures == before + 1
    rec.close()


def test_the_folder_checks_of_vehicles_arming_side_by_side_never_collide(tmp_path):
    """A fleet's vehicles share a flights folder, and their ``arm`` checks run side by
    side (each in its Zenoh worker): each probe file has a name of its own, so one check
    never deletes another's probe (with one name per process, ``FLEET=3 make demo`` had an
    arm refused: "No such file or directory")."""
    import threading

    from bridge.flight.recorder import write_problem

    problems: list = []

    def check():
        for _ in range(100):
            problems.append(write_problem(tmp_path / "flights"))
    threads = [threading.Thread(target=check) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(problems) == 800 and set(problems) == {None}
    assert list((tmp_path / "flights").iterdir()) == []  # every probe removed


def test_a_flight_whose_rows_fail_to_write_keeps_its_events(tmp_path, monkeypatch):
    """(review) A write error stops a flight's rows, not its events: the sidecar still
    gets the events that say what happened (the recorder's failure among them)."""
    import numpy as np

    import bridge.flight.recorder as recmod
    from bridge.flight.recorder import read_events

    rec = FlightRecorder(tmp_path, "ev", flush_interval_s=0.01, block_rows=4)
    path = rec.begin()
    assert rec.drain() and path.exists()
    real = recmod._write_all

    def refuse(fd, data):
        if len(data) % recmod.RECORD_DTYPE.itemsize == 0:  # rows, not the header
            raise OSError(28, "No space left on device")
        real(fd, data)
    monkeypatch.setattr(recmod, "_write_all", refuse)
    for i in range(8):
        rec.record(i * 0.005, 0.0, 0.0, True, np.zeros(12), np.zeros(12), np.zeros(11),
                   np.zeros(4), 2, 0, 0, False)
    assert rec.drain() and rec.flight_failures >= 1 and "No space left" in rec.error
    rec.note_event({"reason": "flight recorder failed (continue)"})
    rec.end("test")
    assert rec.drain()
    reasons = [e["reason"] for e in read_events(path)]
    assert reasons == ["flight recorder failed (continue)"]
    rec.close()


def test_a_flight_file_that_cannot_be_created_is_charged_to_its_flight_however_fast_the_writer(
        tmp_path, monkeypatch):
    """(review) The writer may try to create the file before ``begin`` has returned: the
    failure still counts against that flight (its number is set before the writer is
    asked). Here every hand-over waits until the writer has done it — the fastest writer."""
    import threading

    import bridge.flight.recorder as recmod

    rec = FlightRecorder(tmp_path, "fast", flush_interval_s=0.01)

    class Synchronous:  # the recorder's queue, each put done by the writer before it returns
        def __init__(self, q):
            self.q = q

        def put(self, item):
            self.q.put(item)
            if item is not None and item[0] != "mark":
                done = threading.Event()
                self.q.put(("mark", done))
                rec._writer.wake()
                assert done.wait(5)

        def get_nowait(self):
            return self.q.get_nowait()

        def qsize(self):
            return self.q.qsize()
    rec._todo = Synchronous(rec._todo)

    def refuse(fd, data):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(recmod, "_write_all", refuse)
    rec.begin()
    assert rec.flight_failures == 1 and "No space left" in (rec.error or "")
    rec.close()


def test_a_close_that_times_out_on_a_stalled_disk_loses_nothing_handed_over(
        tmp_path, monkeypatch):
    """(review) The writer stalls in a write (a hung disk) while the recorder's flight ends
    and it is closed: ``close`` returns at its timeout, and the writer still finishes the
    recorder's work once the disk answers — the rows, the end of the flight (its file
    closed), and then it lets go of the recorder."""
    import threading
    import time

    import numpy as np

    import bridge.flight.recorder as recmod

    rec = FlightRecorder(tmp_path, "stall", flush_interval_s=3600, block_rows=8)
    path = rec.begin()
    assert rec.drain()
    stuck, release = threading.Event(), threading.Event()
    write_all = recmod._write_all

    def hung(fd, data):
        stuck.set()
        assert release.wait(30)
        write_all(fd, data)
    monkeypatch.setattr(recmod, "_write_all", hung)
    x, ref, u = np.zeros(12), np.zeros(11), np.full(4, 3.5e6)
    for i in range(8):  # one block, handed over
        rec.record(i * 0.005, 0.0, 0.0, True, x, x, ref, u, 1, 0, 0, False)
    rec._writer.wake()
    assert stuck.wait(10)
    rec.end("test")
    t0 = time.monotonic()
    rec.close(timeout_s=0.2)  # the writer is stuck: close returns at its timeout
    assert time.monotonic() - t0 >= 0.2 and not rec._done.is_set()
    writer = rec._writer
    assert rec in writer.recorders  # not let go with its work undone
    release.set()
    wait_until(rec._done.is_set, 10, "the close done once the disk answered")
    wait_until(lambda: rec not in writer.recorders, 10, "the writer let go of it")
    assert rec._fds == {} and rec.write_errors == 0
    fl = read_flight(path)
    assert fl.rows.size == 8 and np.array_equal(fl.rows["t_s"], np.arange(8) * 0.005)
