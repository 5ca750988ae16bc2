"""CPU placement: CPU lists parse strictly, pinning applies to the calling thread, and the
plant and the service refuse CPUs they may not use with a message naming the option."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import pytest

from bridge.flight.config import ConfigError, load_config
from bridge.flight.service import FlightService
from spider_link.scheduling import parse_cpus, pin_cpus, placement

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


def test_loop_cpu_setting_validates():
    assert load_config(None, {}, env={}).loop.cpu == "off"
    assert load_config(None, {"loop.cpu": "auto"}, env={}).loop.cpu == "auto"
    assert load_config(None, {}, env={"SPIDER_HIL_LOOP__CPU": str(FIRST)}).loop.cpu == FIRST
    for bad in ("fast", -1, 5000):
        with pytest.raises(ConfigError, match=r"loop\.cpu"):
            load_config(None, {"loop.cpu": bad}, env={})


def _plant_line(args):
    """Start a plant, return its 'plant listening' line, stop it."""
    from sim_backend.testing import PlantProcess

    with PlantProcess(["--quiet", *args]) as p:
        return next(line for line in p.lines if "plant listening" in line)


@pytest.mark.realtime
def test_auto_puts_lockstep_plant_and_loop_on_the_lowest_cpu():
    from sim_backend.testing import PlantProcess

    allowed = ",".join(str(c) for c in sorted(ALLOWED))
    assert f"cpus {FIRST}, " in _plant_line(["--lockstep", "--cpu", "auto"])
    assert f"cpus {allowed}, " in _plant_line(["--cpu", "auto"])  # real time: not pinned
    assert f"cpus {allowed}, " in _plant_line(["--lockstep"])  # default off
    with PlantProcess(["--lockstep", "--quiet", "--cpu", "auto"]) as plant:
        h, port = plant.addresses[0]
        for setting, want in (("auto", str(FIRST)), ("off", "any")):
            svc = FlightService(load_config(None, {
                "backend": f"sim+udp://{h}:{port}?lockstep=1", "loop.cpu": setting},
                env={}))
            with svc:
                svc.start(timeout_s=20)
                assert svc.status()["loop"]["cpu"] == want
                # pinned: the backend does not busy-poll (it would starve the plant)
                assert (svc.backend.spin_ns == 0) == (setting == "auto")


def test_placement_resolves_off_auto_and_lists():
    assert placement("off", True) is None and placement("OFF", False) is None
    assert placement("auto", True) == {FIRST}  # lockstep: the lowest CPU
    assert placement(" Auto ", False) is None  # real time: not pinned
    assert placement(FIRST, False) == {FIRST} and placement(str(FIRST), True) == {FIRST}
    with pytest.raises(ValueError, match="not available"):
        placement("4095", True)


_FIFO_PROBE = """
import json, os, resource, sys
from spider_link.scheduling import request_fifo
if sys.argv[1] == "unprivileged":
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    if os.geteuid() == 0:
        os.setgid(65534)
        os.setuid(65534)   # nobody: no CAP_SYS_NICE
print(json.dumps(request_fifo(7)))
"""


_KERNEL_PROBE = """
import os
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(7))
    print("granted")
except OSError:
    print("refused")
"""


def kernel_grants_fifo() -> bool:
    """Whether the kernel grants SCHED_FIFO 7 to a process started like this one, asked
    directly in a child (root with CAP_SYS_NICE, as on CI: yes; a user with RLIMIT_RTPRIO
    0: no)."""
    return subprocess.run([sys.executable, "-c", _KERNEL_PROBE], capture_output=True,
                          text=True, timeout=60, check=True).stdout.strip() == "granted"


def _fifo(mode: str) -> tuple[bool, str]:
    import json

    out = subprocess.run([sys.executable, "-c", _FIFO_PROBE, mode], capture_output=True,
                         text=True, timeout=60, check=True).stdout
    return tuple(json.loads(out))


def test_scheduling_status_says_what_the_kernel_granted():
    """Refused: 'normal (…refused…)' naming RLIMIT_RTPRIO; granted: the policy read back."""
    granted, status = _fifo("unprivileged")
    assert not granted
    assert status.startswith("normal (SCHED_FIFO 7 refused: PermissionError")
    assert "RLIMIT_RTPRIO is 0" in status
    # as this process runs: request_fifo must report exactly what the kernel grants here
    may = kernel_grants_fifo()
    granted, status = _fifo("as-is")
    if may:
        assert (granted, status) == (True, "SCHED_FIFO 7")
    else:
        assert not granted and status.startswith("normal (SCHED_FIFO 7 refused: "), status
