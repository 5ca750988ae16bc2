"""A real-time loop's overruns say where the late round went (bridge/flight/cputime.py,
docs/fleet.md "Why a round is late").

A real-time plant hosting two vehicles and two services on one shared real-time loop in
this process. Two faults are injected into the running loop:

- a tick that computes for 8 ms of its thread's CPU: a *computing* overrun, with at
  least that much CPU in the overrun's split;
- another thread holding the interpreter's lock for about 20 ms, three times (one C call,
  ``sum`` over a ``range``, which never lets the lock go): overruns whose own CPU stayed
  under a period, the loop having waited *elsewhere*; none of them counts as computing.
"""

from __future__ import annotations

import time

import pytest
import service_fixtures as sf
from stack import wait_until

from bridge.flight.scheduler import SharedLoop
from sim_backend.testing import PlantProcess

pytestmark = [pytest.mark.timeout(120), pytest.mark.realtime, pytest.mark.serial]

PERIOD_NS = 5_000_000


def _burn_cpu(ns: int) -> None:
    """Compute for ``ns`` of this thread's CPU time (whatever the wall time)."""
    end = time.thread_time_ns() + ns
    while time.thread_time_ns() < end:
        pass


def _items_for(target_s: float) -> int:
    """How long a ``range`` ``sum`` walks in about ``target_s`` (the fastest of three
    timings: a timing that was preempted would make the stall short)."""
    per_item = []
    for _ in range(3):
        t = time.perf_counter()
        sum(range(200_000))
        per_item.append((time.perf_counter() - t) / 200_000)
    return int(target_s / max(1e-9, min(per_item)))


def _gil_stall(n: int) -> float:
    """Hold the interpreter's lock through one C call over ``n`` items; its wall time (s)."""
    t = time.perf_counter()
    sum(range(n))
    return time.perf_counter() - t


def test_an_overrun_is_split_into_computing_and_waiting(tmp_path):
    stall_items = _items_for(0.020)
    with PlantProcess(["--vehicles", "2", "--quiet"]) as plant:
        shared = SharedLoop()
        svcs = sf.started_on_shared_loop(plant.addresses, "o", shared)
        try:
            stats = [svc._loop.stats for svc in svcs]
            wait_until(lambda: shared.rounds > 20, timeout_s=10, what="rounds")

            # 1. one tick of vehicle 0 computes for 8 ms of CPU (1.6 periods)
            lp = svcs[0]._loop
            tick, burned = lp.tick_polled, []

            def long_tick(*a, **k):
                if not burned:
                    burned.append(True)
                    _burn_cpu(8_000_000)
                return tick(*a, **k)
            lp.tick_polled = long_tick
            wait_until(lambda: stats[1].overruns_computing >= 1, timeout_s=10,
                       what="the computing overrun")
            lp.tick_polled = tick
            for st in stats:  # the round was both vehicles' tick
                assert st.overruns_computing >= 1 and st.overruns >= 1
                assert st.overrun_cpu_ns >= 8_000_000, st.overrun_cpu_ns

            # 2. the interpreter's lock held elsewhere, three times
            before = [(st.overruns, st.overruns_computing, st.overrun_elsewhere_ns)
                      for st in stats]
            stalls_s = []
            for _ in range(3):
                r = shared.rounds
                wait_until(lambda r=r: shared.rounds > r + 3, timeout_s=10, what="rounds")
                stalls_s.append(_gil_stall(stall_items))
            r = shared.rounds
            wait_until(lambda r=r: shared.rounds > r + 3, timeout_s=10, what="rounds")
        finally:
            for svc in svcs:
                svc.stop()
    # each stall beyond a period is at least one overrun spent waiting; the loop's slack
    # (a period less a round of two ticks, ≈ 0.3 ms) absorbs less than a period of each
    late_s = sum(max(0.0, s - PERIOD_NS * 1e-9) for s in stalls_s)
    assert late_s > 0.02, stalls_s  # the stalls did hold the lock (≈ 20 ms each)
    for st, (n0, c0, e0) in zip(stats, before, strict=True):
        assert st.overruns - n0 >= 3, (st.overruns, n0, stalls_s)
        assert st.overruns_computing == c0, "a round that waited counted as computing"
        # the waiting went to "elsewhere" (the lock), at least half of the stalls' excess
        # over a period: tolerance for the rounds' own CPU and run-queue time in the split
        assert (st.overrun_elsewhere_ns - e0) * 1e-9 >= 0.5 * late_s, (
            (st.overrun_elsewhere_ns - e0) * 1e-9, late_s)
        snap = st.snapshot()
        assert snap["overruns_computing"] == st.overruns_computing
        assert snap["overrun_ms"]["elsewhere"] == pytest.approx(
            st.overrun_elsewhere_ns * 1e-6, abs=1e-3)
