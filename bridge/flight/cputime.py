"""Where a real-time loop's late round went: its own CPU, a run queue, or elsewhere.

A round that ends after the next deadline is an overrun (``TimingStats.overruns``). On a
small shared machine most of them are not the loop's work: the round would have fitted
had its thread been running. To tell the two apart, the loop thread reads its own
scheduler figures at the top of each round and at its end (:class:`ThreadTimes`, two
``pread`` of ``/proc/thread-self/schedstat``, about 2 µs each on this repository's VM),
and an overrun is split into (docs/fleet.md, "Why a round is late"):

- **computing**: the thread's time on a CPU (Linux's ``sum_exec_runtime``: with the
  hypervisor's steal time accounted, as on this VM, a stolen slice is not in it);
- **run queue**: the thread was runnable, but another thread of this machine had the CPU
  (Linux's ``run_delay``: a wake-up onto a busy CPU, a preemption);
- **elsewhere**: the rest of the round's wall time from its deadline: the thread waited
  for the interpreter's lock, for a turn (turns.py), or its virtual CPU was not running
  (the hypervisor's steal).

An overrun whose own CPU reached a period is *computing-bound*
(``TimingStats.overruns_computing``): no host would have saved it. Where the schedstat
file cannot be read (not Linux), the CPU time comes from ``time.thread_time_ns`` and the
run-queue wait counts as elsewhere.
"""

from __future__ import annotations

import os
import time


class ThreadTimes:
    """The calling thread's time on a CPU and its run-queue wait, both in ns.

    Open it in the thread it measures (``/proc/thread-self`` names the opener); a context
    manager. Reads never raise: a file that fails once is given up for
    ``time.thread_time_ns``.
    """

    def __init__(self) -> None:
        self._fd: int | None = None

    def __enter__(self) -> ThreadTimes:
        try:
            self._fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
        except OSError:
            self._fd = None
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Release the file (idempotent)."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)

    def read(self) -> tuple[int, int]:
        """``(on_cpu_ns, run_queue_ns)`` of the thread since it started (the second is 0
        when the schedstat file is not there)."""
        fd = self._fd
        if fd is not None:
            try:
                on_cpu, run_queue = os.pread(fd, 64, 0).split()[:2]
                return int(on_cpu), int(run_queue)
            except (OSError, ValueError):
                self.close()
        return time.thread_time_ns(), 0
