"""Suite-wide rules: which tests run in real time, and how ``make test`` places them.

``make test`` runs the suite in two phases (see the Makefile):

1. everything not marked ``realtime``, on two pytest-xdist workers, each pinned to a CPU
   of its own (``gw0`` → the first CPU this process may use, ``gw1`` → the second, …). A
   lockstep plant and service started with ``--cpu auto`` land on their worker's CPU, so
   two lockstep flights never share a core, and a lockstep run's result does not depend on
   how fast it goes;
2. the ``realtime`` tests, one at a time and unpinned: a real-time plant (a 200 Hz vehicle
   in wall time), the relay or the real-time demo competes with nothing of the suite's own;
   with them the ``serial`` tests, whose many processes (a router, two services, a plant, a
   watcher) would all inherit their worker's one CPU — on a loaded host enough to starve a
   lockstep service past its wall-clock link timeout.

The marks cannot drift: a test that starts a real-time plant (``spider-hil plant`` without
``--lockstep``, an in-process :class:`sim_backend.plant.Plant` with ``lockstep=False``), the
relay (``relay_host``) or ``bridge.tools.demo --realtime`` without the ``realtime`` mark fails at
that call, naming the mark.
"""

from __future__ import annotations

import os
import subprocess
from collections.abc import Sequence

import pytest

from sim_backend.plant import Plant

#: the current test, while it runs (set by the hook below)
_CURRENT: list[pytest.Item] = []


def _realtime_reason(args: object) -> str | None:
    """What makes a command line a real-time process of ours, or None."""
    if isinstance(args, (str, bytes, os.PathLike)):
        argv = [os.fsdecode(args)]
    elif isinstance(args, Sequence):
        argv = [os.fsdecode(a) if isinstance(a, (bytes, os.PathLike)) else str(a)
                for a in args]
    else:
        return None
    if argv and os.path.basename(argv[0]) == "relay_host":
        return "the relay (relay_host) runs in real time"
    for i, a in enumerate(argv[:-1]):
        if a in ("spider_hil", "spider-hil") or a.endswith("/spider-hil"):
            if argv[i + 1] == "plant" and "--lockstep" not in argv:
                return "a real-time plant (spider-hil plant without --lockstep)"
        if a == "bridge.tools.demo" and "--realtime" in argv:
            return "the real-time demo (bridge.tools.demo --realtime)"
    return None


def _check(reason: str | None) -> None:
    if reason is None or not _CURRENT:
        return
    item = _CURRENT[-1]
    if item.get_closest_marker("realtime") is None:
        raise pytest.fail.Exception(
            f"{item.nodeid} starts {reason} but is not marked @pytest.mark.realtime: "
            "mark it (make test runs real-time tests one at a time, outside the parallel "
            "phase)", pytrace=False)


_popen_init = subprocess.Popen.__init__


def _guarded_popen_init(self, args, *a, **kw):
    _check(_realtime_reason(args))
    _popen_init(self, args, *a, **kw)


subprocess.Popen.__init__ = _guarded_popen_init  # type: ignore[method-assign]


_plant_open = Plant.open


def _guarded_plant_open(self, *a, **kw):
    if not self.cfg.lockstep:
        _check("a real-time in-process plant (Plant with lockstep=False)")
    return _plant_open(self, *a, **kw)


Plant.open = _guarded_plant_open  # type: ignore[method-assign]


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item, nextitem):
    _CURRENT.append(item)
    try:
        return (yield)
    finally:
        _CURRENT.pop()


def pytest_configure(config) -> None:
    """Pin an xdist worker to a CPU of its own (children inherit it)."""
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    if worker.startswith("gw") and hasattr(os, "sched_setaffinity"):
        cpus = sorted(os.sched_getaffinity(0))
        n = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
        if len(cpus) >= n > 1:
            os.sched_setaffinity(0, {cpus[int(worker[2:]) % len(cpus)]})
