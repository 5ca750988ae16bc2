"""CPU placement: CPU lists parse strictly, pinning applies to the calling thread, and the
plant and the service refuse CPUs they may not use with a message naming the option."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import pytest

from bridge.config import ConfigError, load_config
from bridge.service import FlightService
from spider_link.scheduling import parse_cpus, pin_cpus

ALLOWED = os.sched_getaffinity(0)
FIRST = min(ALLOWED)


def test_cpu_lists_parse_strictly():
    assert parse_cpus(str(FIRST)) == {FIRST}
    assert parse_cpus(FIRST) == {FIRST}
    assert parse_cpus([FIRST]) == {FIRST}
    assert parse_cpus(f"{FIRST}-{FIRST}") == {FIRST}
    if len(ALLOWED) > 1:
        a, b = sorted(ALLOWED)[:2]
        assert parse_cpus(f"{a},{b}") == {a, b}
    for bad, why in (("x", "not a number"), ("", "empty entry"), ("0,", "empty entry"),
                     ("-1", "not a number"), ("3-1", "runs backwards"),
                     ("4095", "not available")):
        with pytest.raises(ValueError, match=why):
            parse_cpus(bad)


def test_pinning_applies_to_the_calling_thread_only():
    seen = {}

    def worker():
        seen["pinned"] = pin_cpus(FIRST)
        seen["mask"] = os.sched_getaffinity(0)

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen["pinned"] == {FIRST} and seen["mask"] == {FIRST}
    assert os.sched_getaffinity(0) == ALLOWED  # this thread untouched


def test_plant_refuses_a_cpu_it_cannot_use():
    r = subprocess.run([sys.executable, "-m", "spider_hil", "plant", "--lockstep",
                        "--bind", "127.0.0.1:0", "--cpu", "4095"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    assert "--cpu" in r.stderr and "not available" in r.stderr


def test_service_refuses_a_cpu_it_cannot_use():
    cfg = load_config(None, {"loop.cpu": 4095}, env={})
    svc = FlightService(cfg)
    with pytest.raises(ConfigError, match=r"loop\.cpu: CPU\(s\) \[4095\] not available"):
        svc.start(timeout_s=0.5)
    svc.stop()
