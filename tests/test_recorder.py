"""Flight recorder: round trip, torn tail, SIGKILL of a real service process, log verbs."""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from bridge.flight.recorder import MAGIC, RECORD_DTYPE, FlightRecorder, read_flight
from bridge.flight.supervisor import Mode
from bridge.tools import log as log_cli
from sim_backend.testing import PlantProcess

ROOT = Path(__file__).resolve().parent.parent


def _write_flight(directory: Path, n: int = 1000) -> Path:
    rec = FlightRecorder(directory, "v1", meta={"period_s": 0.005, "gains": {"id": "g"}},
                         flush_interval_s=0.1, block_rows=64)
    path = rec.begin()
    x = np.zeros(12)
    ref = np.zeros(11)
    u = np.full(4, 3.5e6)
    modes = [Mode.ARMED, Mode.TAKEOFF, Mode.TRACKING, Mode.LANDING]
    for i in range(n):
        t = i * 0.005
        ref[0], ref[1], ref[2] = np.sin(t), np.cos(t), -1.0
        x[:3] = ref[:3] + 0.01  # 1 cm off on each axis
        mode = modes[min(3, i * 4 // n)]
        rec.record(t, 100.0 + t, t, i % 10 != 0, x, x, ref, u, list(Mode).index(mode),
                   1500, 80_000, i % 7 == 0)
        rec.service()
    rec.close()
    assert rec.rows == n and rec.dropped_rows == 0
    return path


def test_round_trip(tmp_path):
    path = _write_flight(tmp_path, 1000)
    fl = read_flight(path)
    assert fl.rows.dtype == RECORD_DTYPE and fl.rows.size == 1000 and fl.torn_bytes == 0
    assert fl.header["vehicle"] == "v1" and fl.header["gains"] == {"id": "g"}
    assert np.allclose(fl.rows["t_s"], np.arange(1000) * 0.005)  # float64: exact to 1e-12
    assert fl.modes[0] == "ARMED" and fl.modes[-1] == "LANDING"
    assert fl.rows["compute_us"][3] == pytest.approx(80.0)
    assert list(fl.rows["flags"][:2]) == [2, 1]  # row 0: stale + saturated; row 1: fresh
    # float32 payload: 1e-6 relative
    assert np.allclose(fl.rows["x_est"][:, 0] - fl.rows["ref"][:, 0], 0.01, atol=1e-6)


def test_torn_last_record_is_ignored(tmp_path):
    path = _write_flight(tmp_path, 100)
    with open(path, "ab") as f:
        f.write(b"\x01" * (RECORD_DTYPE.itemsize // 2))
    fl = read_flight(path)
    assert fl.rows.size == 100 and fl.torn_bytes == RECORD_DTYPE.itemsize // 2


def test_not_a_flight_file(tmp_path):
    p = tmp_path / "x.flight"
    p.write_bytes(b"hello world, not a flight")
    with pytest.raises(ValueError, match="bad magic"):
        read_flight(p)
    hdr = json.dumps({"format": 99, "record_size": RECORD_DTYPE.itemsize}).encode()
    p.write_bytes(MAGIC + len(hdr).to_bytes(4, "little") + hdr)
    with pytest.raises(ValueError, match="format 99"):
        read_flight(p)


def test_log_summary_export_plot(tmp_path, capsys):
    path = _write_flight(tmp_path / "flights", 800)
    s = log_cli.summarize(read_flight(path))
    assert s["rows"] == 800
    assert set(s["modes"]) == {"ARMED", "TAKEOFF", "TRACKING", "LANDING"}
    assert s["modes"]["TRACKING"] == pytest.approx(1.0)  # 200 rows × 5 ms
    # 1 cm on x and y → √2 cm in the plane (float32 tolerance)
    assert s["tracking"]["rms_xy_m"] == pytest.approx(0.01 * np.sqrt(2), rel=1e-4)
    assert s["timing"]["compute_ms"]["p50"] == pytest.approx(0.08)
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    log_cli.register(sub)
    args = parser.parse_args(["log", "summary", str(tmp_path / "flights"), "--json"])
    assert args.func(args) == 0
    assert json.loads(capsys.readouterr().out)["rows"] == 800
    out = tmp_path / "f.csv"
    args = parser.parse_args(["log", "export", str(path), "--out", str(out)])
    assert args.func(args) == 0
    rows = list(csv.DictReader(io.StringIO(out.read_text())))
    assert len(rows) == 800 and rows[-1]["mode"] == "LANDING"
    assert float(rows[10]["est_x"]) == pytest.approx(float(rows[10]["ref_x"]) + 0.01, abs=1e-6)
    args = parser.parse_args(["log", "plot", str(path), "--out", str(tmp_path / "plots")])
    assert args.func(args) == 0
    pngs = sorted((tmp_path / "plots").glob("*.png"))
    assert len(pngs) == 3 and all(p.stat().st_size > 1000 for p in pngs)
    from spider_hil.cli import UserError

    with pytest.raises(UserError, match="no .flight files"):
        log_cli.resolve_flight(tmp_path / "plots")
    # t_s without float noise: whole microseconds, as the vehicle's clock counts them
    assert rows[3]["t_s"] == "0.015000" and rows[799]["t_s"] == "3.995000"
    assert "u1_omega_sq_rad2ps2" in rows[0] and "u1_radps2" not in rows[0]


def test_plot_data_uses_vehicle_time_and_draws_no_reference_where_none_is_flown(tmp_path):
    """The plots' clock is the CSV's, the summary's and the events' (vehicle time, not the
    file's start); the reference is not drawn on the ground (ARMED) and never below the
    floor (the landing segment aims 0.15 m under it)."""
    rec = FlightRecorder(tmp_path, "v2", flush_interval_s=0.05, block_rows=16)
    rec.begin()
    x, u = np.zeros(12), np.full(4, 3.5e6)
    for i in range(300):
        t = 42.0 + i * 0.005  # a flight that starts 42 s into the plant's run
        mode = Mode.ARMED if i < 100 else Mode.LANDING
        ref = np.zeros(11)
        ref[2] = -0.5 + i * 0.002 if mode == Mode.LANDING else 0.0  # ends 0.1 m below
        rec.record(t, t, t, True, x, x, ref, u, list(Mode).index(mode), 0, 0, False)
        rec.service()
    rec.close()
    fl = read_flight(rec.flights[0])
    d = log_cli.plot_data(fl)
    assert d["t_s"][0] == pytest.approx(42.0) and np.array_equal(d["t_s"], fl.rows["t_s"])
    assert np.all(np.isnan(d["ref"][:100])) and np.all(np.isfinite(d["ref"][100:, 2]))
    assert np.nanmax(d["ref"][:, 2]) <= 0.0  # never under the floor
    assert d["omega_radps"][0, 0] == pytest.approx(np.sqrt(3.5e6), rel=1e-6)


def test_the_recorders_of_a_process_share_one_writer_that_hand_overs_do_not_wake(tmp_path):
    """One writer thread serves every recorder of the process (a fleet's fifty hand over
    200 blocks a second): a hand-over does not wake it, its period writes the block, and
    one recorder's failing disk leaves the others' rows whole."""
    from tests.stack import wait_until

    recs = [FlightRecorder(tmp_path / f"r{i}", f"v{i}", flush_interval_s=3600, block_rows=8)
            for i in range(3)]
    try:
        assert len({r._writer for r in recs}) == 1
        w = recs[0]._writer
        paths = [r.begin() for r in recs]
        for r in recs:
            assert r.drain()
        x, ref, u = np.zeros(12), np.zeros(11), np.full(4, 3.5e6)
        # r0's file is put on a full disk: its next write fails (ENOSPC)
        full = os.open("/dev/full", os.O_WRONLY)
        try:
            os.dup2(full, recs[0]._fds[recs[0]._flight])
        finally:
            os.close(full)
        size0 = paths[1].stat().st_size
        for i in range(8):  # one whole block each: handed over, and nothing woken
            for r in recs:
                r.record(i * 0.005, 0.0, 0.0, True, x, x, ref, u, 1, 0, 0, False)
        assert not w._wake.is_set()
        # written at the writer's next period, with no drain to wake it
        wait_until(lambda: paths[1].stat().st_size == size0 + 8 * RECORD_DTYPE.itemsize, 10,
                   "r1's block written by the period")
        for r in recs:
            r.end("test")
            assert r.drain()
        assert "No space left" in (recs[0].error or "") and recs[0].dropped_rows == 8
        for p in paths[1:]:
            fl = read_flight(p)
            assert fl.rows.size == 8 and fl.torn_bytes == 0
            assert np.array_equal(fl.rows["t_s"], np.arange(8) * 0.005)
    finally:
        for r in recs:
            r.close()


_WRITER_LIFE = textwrap.dedent("""
    import sys, threading
    from pathlib import Path
    from bridge.flight.recorder import FlightRecorder
    def writers():
        return [t for t in threading.enumerate() if t.name == "flight-recorder"]
    assert writers() == []
    a, b = (FlightRecorder(Path(sys.argv[1]) / n, n) for n in "ab")
    assert len(writers()) == 1, writers()
    thread = writers()[0]
    a.close()
    assert writers() == [thread]  # b still open
    b.close()
    thread.join(5)
    assert not thread.is_alive() and writers() == []
    c = FlightRecorder(Path(sys.argv[1]) / "c", "c")
    assert len(writers()) == 1 and writers()[0] is not thread
    c.close()
    print("ok")
""")


def test_the_writer_thread_starts_with_the_first_recorder_and_ends_with_the_last(tmp_path):
    """In a process of its own (no other test's recorder in it)."""
    out = subprocess.run([sys.executable, "-c", _WRITER_LIFE, str(tmp_path)], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


_CHILD = textwrap.dedent("""
    import sys, time
    from bridge.flight.config import load_config
    from bridge.flight.service import FlightService
    cfg = load_config(None, {"backend": sys.argv[1], "recorder.directory": sys.argv[2],
                             "recorder.flush_interval_s": 0.25,
                             "safety.link_timeout_s": 2.0}, env={})
    svc = FlightService(cfg)
    svc.start(timeout_s=20)
    assert svc.submit("arm")["ok"]
    assert svc.submit("takeoff", {"altitude_m": 1.0})["ok"]
    while True:
        st = svc.status()
        print(time.monotonic(), st["mode"], st["recorder"]["rows"], flush=True)
        time.sleep(0.02)
""")


def test_recorder_survives_sigkill_of_the_service(tmp_path):
    with PlantProcess(["--lockstep", "--quiet"]) as plant:
        host, port = plant.addresses[0]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        child = subprocess.Popen(
            [sys.executable, "-c", _CHILD, f"sim+udp://{host}:{port}?lockstep=1",
             str(tmp_path)], stdout=subprocess.PIPE, text=True, env=env, cwd=ROOT)
        try:
            deadline = time.monotonic() + 60
            first = None
            for line in child.stdout:
                wall, mode, rows = line.split()
                if mode in ("TAKEOFF", "HOLD") and first is None:
                    first = float(wall)
                if first is not None and float(wall) - first > 1.5:
                    break
                assert time.monotonic() < deadline, "service did not fly"
            t_kill = time.monotonic()
            child.send_signal(signal.SIGKILL)
            child.wait(10)
        finally:
            if child.poll() is None:
                child.kill()
                child.wait(10)
    files = list(tmp_path.glob("*.flight"))
    assert len(files) == 1
    fl = read_flight(files[0])
    assert fl.rows.size > 200
    assert fl.modes[0] == "ARMED"
    assert {"TAKEOFF"} <= set(fl.modes)
    # lost at most the last second: a safety claim on the wall clock, the recorder's own
    # flush clock (flush_interval_s 0.25 s, wall time; monotonic is system-wide); 1 s is 4x
    # the flush interval for a loaded host
    assert t_kill - float(fl.rows["wall_s"][-1]) < 1.0
    assert np.all(np.diff(fl.rows["t_s"][(fl.rows["flags"] & 1) == 1]) > 0)
