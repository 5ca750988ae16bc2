"""``spider-hil lab check`` on loopback: against the C relay's host build (signed, answers
TIMESYNC, locked until its session challenge is answered) and against the software plant's
sensors profile; and its refusals."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys
import time

import pytest

from bridge.tools.lab.check import run_check
from sim_backend.testing import PlantProcess
from spider_hil.cli import main
from spider_link.keys import write_key
from spider_link.udp import free_port

ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def relay_bin(tmp_path_factory):
    out = tmp_path_factory.getbasetemp() / "firmware-build"  # shared with test_firmware
    out.mkdir(exist_ok=True)
    subprocess.run(["make", "-s", "-C", str(ROOT / "firmware"), f"BUILD={out}",
                    f"PYTHON={sys.executable}", "host"], check=True, capture_output=True,
                   timeout=240)
    return out / "relay_host"


@pytest.fixture(scope="module")
def key(tmp_path_factory):
    p = tmp_path_factory.mktemp("labkey") / "drone.key"
    return p, write_key(p)


def _relay(relay_bin, key_bytes, *extra):
    port = free_port()
    proc = subprocess.Popen([str(relay_bin), "--listen", f"127.0.0.1:{port}", "--key",
                             key_bytes.hex(), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, port


def _stop(proc) -> dict:
    """Stop relay_host; its exit statistics (one JSON line)."""
    proc.terminate()
    out, _ = proc.communicate(timeout=10)
    return json.loads(out.strip().splitlines()[-1])


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "spider_hil", "lab", "check", *args],
                          capture_output=True, text=True, timeout=60)


@pytest.mark.realtime
def test_check_relay_ready_json(relay_bin, key):
    path, k = key
    proc, port = _relay(relay_bin, k)
    try:
        res = _cli("--drone", f"127.0.0.1:{port}", "--sign", str(path), "--duration", "1",
                   "--json")
        # a second check at once: the relay is still the first check's (it answered the
        # challenge; silent for less than 2 s): reported as owned, nothing taken from it
        again = run_check("127.0.0.1", port, k, duration_s=0.3)
        # 2 s after the first check went silent (motors off) the relay is free again and
        # re-locks with a fresh challenge, which a third check answers
        time.sleep(2.5)
        third = run_check("127.0.0.1", port, k, duration_s=0.3)
    finally:
        stats = _stop(proc)
    assert res.returncode == 0, res.stdout + res.stderr
    rep = json.loads(res.stdout)
    items = {i["name"]: i for i in rep["items"]}
    # A ready relay passes every item. That includes the check's own link limits (RTT p95
    # < 30 ms, loss < 5 %, IMU >= 150 Hz): they are the product's definition of a usable
    # link, met here by ~6x (loopback). The figures themselves and their goals are
    # `python -m bench lab` (measured: RTT p95 4.7-5.3 ms, IMU 200 Hz, docs/BENCHMARKS.md).
    assert rep["ok"] and all(i["status"] == "PASS" for i in rep["items"]), rep
    rtt = items["rtt/loss"]["values"]
    assert 0 < rtt["rtt_ms"] <= rtt["rtt_p95_ms"] <= rtt["rtt_max_ms"], rtt
    assert items["battery"]["values"]["battery_v"] == pytest.approx(3.9)
    # the relay started locked; the check answered its challenge and it unlocked
    assert items["session"]["values"]["challenges_answered"] >= 1
    assert "established" in items["session"]["detail"]
    control = {i.name: i for i in again.items}["control"]
    assert control.status == "WARN" and "another controller" in control.detail, again
    assert control.values["owner_armed"] is False and "session" not in \
        {i.name for i in again.items}
    session = {i.name: i for i in third.items}["session"]
    assert third.ok and session.status == "PASS" and "established" in session.detail, third
    assert stats["locked"] == 0 and stats["challenge_bad"] == 0
    # ... and nothing was armed: no command was ever sent
    assert stats["mode"] == 0 and stats["cmd_accepted"] == 0 and stats["cmd_locked"] == 0


@pytest.mark.realtime
def test_check_tilted_drone_and_wrong_key_fail(relay_bin, key, tmp_path):
    path, k = key
    proc, port = _relay(relay_bin, k, "--tilt-deg", "25", "--battery-v", "3.4")
    try:
        rep = run_check("127.0.0.1", port, k, duration_s=1.2)  # SYS_STATUS comes at 1 Hz
        items = {i.name: i for i in rep.items}
        assert not rep.ok
        assert items["sensor sanity"].status == "FAIL" and "not level" in \
            items["sensor sanity"].detail
        assert items["battery"].status == "FAIL"
        other = tmp_path / "other.key"
        wrong = write_key(other)
        rep = run_check("127.0.0.1", port, wrong, duration_s=0.5, reach_timeout_s=0.5)
        assert not rep.ok and rep.items[0].name == "reachability"
        assert "same key" in rep.items[0].detail
    finally:
        proc.terminate()
        proc.communicate(timeout=10)


@pytest.mark.realtime
def test_check_relay_without_boot_nonce_fails(relay_bin, key):
    """A relay whose HAL gave no entropy (nonce 0) stays locked: the check says so."""
    path, k = key
    proc, port = _relay(relay_bin, k, "--nonce", "0")
    try:
        rep = run_check("127.0.0.1", port, k, duration_s=0.5)
    finally:
        stats = _stop(proc)
    items = {i.name: i for i in rep.items}
    assert not rep.ok and items["session"].status == "FAIL"
    assert "still locked" in items["session"].detail and "no challenge" in \
        items["session"].detail
    # everything else still works against a locked relay (TIMESYNC, sensors)
    assert items["rtt/loss"].status == "PASS" and items["sensor sanity"].status == "PASS"
    assert stats["locked"] == 1 and stats["challenge_sent"] == 0


@pytest.mark.realtime
def test_check_plant_sensors_profile(capsys):
    with PlantProcess(["--profile", "sensors", "--quiet"]) as plant:
        h, p = plant.addresses[0]
        rc = main(["lab", "check", "--drone", f"{h}:{p}", "--unsigned", "--duration", "1"])
    out = capsys.readouterr().out
    assert rc == 0, out  # WARNs only: ready
    assert "PASS  reachability" in out and "PASS  sensor sanity" in out
    # The plant answers TIMESYNC (plant time), so RTT and loss are measured on loopback.
    assert "PASS  rtt/loss" in out and "TIMESYNC answered" in out
    assert "=> ready" in out
    assert "session" not in out  # not a relay: no session to check


def test_check_nobody_there_and_bad_arguments(capsys):
    port = free_port()
    rep = run_check("127.0.0.1", port, None, duration_s=0.2, reach_timeout_s=0.3)
    assert not rep.ok and "nothing received" in rep.items[0].detail
    for argv, msg in ((["--drone", "not-a-port", "--unsigned"], "--drone"),
                      (["--drone", "127.0.0.1:14560"], "--sign KEYFILE"),
                      (["--drone", "127.0.0.1:14560", "--sign", "/nonexistent.key"],
                       "does not exist"),
                      (["--drone", "127.0.0.1:14560", "--unsigned", "--rate", "0"], "--rate")):
        assert main(["lab", "check", *argv]) == 2
        assert msg in capsys.readouterr().err
